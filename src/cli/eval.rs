//! `wheatd eval traits|masks|budget`: agreement of traits and of novel-view masks with a
//! reference, and the error budget of a simulated plot.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;

use super::usage;

#[derive(clap::Subcommand)]
pub enum EvalCommand {
    /// Agreement of per-head traits with a reference: Pearson rho (p), MAE, MAPE per instance
    /// and per row average, before and after the MCD failure-case filter.
    Traits(TraitsArgs),
    /// Novel-view instance masks against ground truth on the held-out views (cameras 11, 12):
    /// pixel IoU/precision/recall/F1, instance precision/recall, merged and split heads.
    Masks(MasksArgs),
    /// Error budget of a simulated plot: the same plot measured with ground truth substituted
    /// stage by stage (exact surfaces; a model built from the ground truth + gt masks; the
    /// trained model + gt masks; the pipeline's own heads), each with every trait method:
    /// heads recovered, precision, per-trait median bias, MAPE and rho, row-mean errors.
    /// Writes OUT/budget.json and OUT/<stage>-<method>/heads.csv; prints the table.
    Budget(Box<BudgetArgs>),
}

#[derive(clap::Args)]
pub struct TraitsArgs {
    /// Estimated `heads.csv`.
    #[arg(long = "pred")]
    pub pred: PathBuf,
    /// Reference `heads.csv` (e.g. the simulator's `gt/heads.csv`).
    #[arg(long = "ref")]
    pub reference: PathBuf,
    /// Pair heads by `id` or by nearest `centre`.
    #[arg(long = "match", default_value = "centre", value_parser = ["id", "centre"])]
    pub match_by: String,
    /// Largest centre distance of a match, cm (`--match centre`).
    #[arg(long, default_value_t = 2.0)]
    pub tolerance_cm: f64,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct MasksArgs {
    /// The dataset folder (with gt/masks/).
    pub dataset: PathBuf,
    /// The result folder whose gaussians.ply has `instance` (from `wheatd segment`).
    pub result: PathBuf,
    /// IoU at which a rendered head matches a ground-truth head.
    #[arg(long, default_value_t = 0.5)]
    pub iou: f64,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct BudgetArgs {
    /// The simulated dataset folder (with gt/).
    pub dataset: PathBuf,
    /// Output folder: budget.json, <stage>-<method>/heads.csv and the pipeline's result/
    /// (created).
    #[arg(long)]
    pub out: PathBuf,
    /// A `wheatd process` result of the dataset to measure; default: the pipeline runs into
    /// OUT/result with the options below.
    #[arg(long)]
    pub result: Option<PathBuf>,
    /// Trait methods to measure every stage with, comma-separated: reference, extent.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "reference,extent")]
    pub method: Vec<wheat3dgs::phenotype::TraitMethod>,
    /// Print budget.json instead of the table.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub process: wheat3dgs::pipeline::cli::ProcessArgs,
}

pub fn run(what: EvalCommand) -> anyhow::Result<ExitCode> {
    match what {
        EvalCommand::Traits(TraitsArgs { pred, reference, match_by, tolerance_cm, json }) => {
            eval_traits(&pred, &reference, &match_by, tolerance_cm, json)
        }
        EvalCommand::Budget(a) => eval_budget(*a),
        EvalCommand::Masks(MasksArgs { dataset, result, iou, json }) => {
            eval_masks(&dataset, &result, iou, json)
        }
    }
}

fn eval_traits(
    pred: &Path,
    reference: &Path,
    match_by: &str,
    tolerance_cm: f64,
    json: bool,
) -> anyhow::Result<ExitCode> {
    use wheat3dgs::phenotype::agreement::{agreement, AgreementParams, MatchBy, Metrics};
    if !(tolerance_cm > 0.0 && tolerance_cm.is_finite()) {
        return Err(usage(format!("--tolerance-cm must be > 0, found {tolerance_cm}")));
    }
    let est = wheat3dgs::store::heads::read_heads_csv(pred)?;
    let refs = wheat3dgs::store::heads::read_heads_csv(reference)?;
    let params = AgreementParams {
        match_by: if match_by == "id" { MatchBy::Id } else { MatchBy::Centre },
        tolerance_m: tolerance_cm / 100.0,
        ..Default::default()
    };
    let report = agreement(&refs, &est, &params)?;
    if report.pairs.is_empty() {
        let how = match params.match_by {
            MatchBy::Id => "by id".to_string(),
            MatchBy::Centre => format!("by centre within {tolerance_cm} cm"),
        };
        anyhow::bail!(
            "no head of {} ({} heads) matched one of {} ({} heads) {how}: nothing to compare",
            pred.display(),
            report.n_estimate,
            reference.display(),
            report.n_reference
        );
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "matched {} of {} reference and {} estimated heads ({} unmatched reference, {} unmatched estimated)",
        report.pairs.len(),
        report.n_reference,
        report.n_estimate,
        report.unmatched_reference_ids.len(),
        report.unmatched_estimate_ids.len()
    );
    let f = |x: Option<f64>, prec: usize| x.map_or("-".to_string(), |v| format!("{v:.prec$}"));
    let line = |name: &str, m: &Metrics| {
        println!(
            "  {name:<22} n={:<4} rho={:<7} p={:<9} MAE={:<8} MAPE={}%",
            m.n,
            f(m.rho, 3),
            m.p.map_or("-".into(), |p| format!("{p:.2e}")),
            f(m.mae, 3),
            f(m.mape, 1)
        )
    };
    for t in &report.traits {
        println!("{}:", t.trait_.column());
        line("per instance", &t.all.per_instance);
        line("per row", &t.all.per_row);
        match &t.filtered {
            Some(fm) => {
                line("per instance, MCD", &fm.per_instance);
                line("per row, MCD", &fm.per_row);
                println!("  MCD filter dropped {} pairs", t.dropped_reference_ids.len());
            }
            None => println!("  MCD filter not applied: {}", t.filter_error.as_deref().unwrap_or("unknown")),
        }
    }
    Ok(ExitCode::SUCCESS)
}
fn eval_masks(dataset: &Path, result: &Path, iou: f64, json: bool) -> anyhow::Result<ExitCode> {
    use wheat3dgs::segment3d::{evaluate_result_dir, EvalParams};
    if !(iou > 0.0 && iou <= 1.0) {
        return Err(usage(format!("--iou: expected 0 < iou <= 1, found {iou}")));
    }
    let params = EvalParams { iou_threshold: iou, ..Default::default() };
    let report = evaluate_result_dir(dataset, result, &params).with_context(|| {
        format!("evaluating the masks of {} against {}", result.display(), dataset.display())
    })?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        report.summary_lines().iter().for_each(|l| println!("{l}"));
    }
    Ok(ExitCode::SUCCESS)
}

fn eval_budget(a: BudgetArgs) -> anyhow::Result<ExitCode> {
    use wheat3dgs::pipeline::{budget, cli, PipelineError};
    let process = cli::options_from_args(&a.process).map_err(|e| usage(e.to_string()))?;
    let opts = budget::BudgetOptions { result: a.result, process, methods: a.method };
    let report = budget::budget(&a.dataset, &a.out, &opts).map_err(|e| match e {
        e @ PipelineError::Options(_) => usage(e.to_string()),
        e => anyhow::Error::new(e).context(format!("error budget of {}", a.dataset.display())),
    })?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        report.table().iter().for_each(|l| println!("{l}"));
        println!("{}: budget.json", a.out.display());
    }
    Ok(ExitCode::SUCCESS)
}
