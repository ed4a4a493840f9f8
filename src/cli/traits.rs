//! `wheatd traits`: measure every per-head point cloud of a folder, or every head of a segmented
//! `gaussians.ply`, with the pipeline's own traits stage.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use super::usage;

#[derive(clap::Args)]
pub struct Args {
    /// Folder of per-head point clouds, or a `gaussians.ply` with instance labels.
    pub heads_dir: PathBuf,
    /// For a `gaussians.ply`: each head's cloud is its Gaussian centres (`centres`, the
    /// reference), points drawn from its splats (`splats`), `auto` (centres when there are
    /// enough for the clustering) or the surface of its visual hull in the training views
    /// (`hull`, needs `--dataset`). Default: `hull` with `--dataset`, else `auto`.
    #[arg(long, value_enum)]
    pub head_cloud: Option<wheat3dgs::phenotype::HeadCloud>,
    /// The dataset whose training cameras the `hull` cloud is carved in (needed by it only).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Output file: the `heads.csv` to write.
    #[arg(long)]
    pub out: PathBuf,
    /// `plot.json` for row/genotype assignment (rows.csv and ANOVA need it).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Output `rows.csv` (default: `rows.csv` beside `--out`; written only with `--plot`).
    #[arg(long)]
    pub rows: Option<PathBuf>,
    /// Seed of the per-head subsampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Trait method: reference (the paper's code) or extent (tip to tip, widest cross-section,
    /// sum of slice ellipses; the default).
    #[arg(long, value_enum, default_value_t = wheat3dgs::phenotype::TraitMethod::Extent)]
    pub method: wheat3dgs::phenotype::TraitMethod,
    /// Print `{heads_csv, heads, unmeasured, rows_csv, rows, anova}` as JSON instead of the
    /// text lines (the files are written all the same).
    #[arg(long)]
    pub json: bool,
}

/// What `wheatd traits --json` prints.
#[derive(serde::Serialize)]
struct TraitsJson<'a> {
    heads_csv: &'a Path,
    heads: &'a [wheat3dgs::store::heads::HeadRecord],
    /// Heads without traits, and why.
    unmeasured: Vec<Unmeasured>,
    rows_csv: Option<PathBuf>,
    rows: Vec<wheat3dgs::phenotype::rows::RowSummary>,
    anova: Option<wheat3dgs::phenotype::rows::AnovaByTrait>,
}

#[derive(serde::Serialize)]
struct Unmeasured {
    id: u32,
    reason: String,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let Args { heads_dir, head_cloud, dataset, out, plot, rows, seed, method, json } = args;
    let head_cloud = head_cloud.unwrap_or(if dataset.is_some() {
        wheat3dgs::phenotype::HeadCloud::Hull
    } else {
        wheat3dgs::phenotype::HeadCloud::Auto
    });
    traits(&heads_dir, head_cloud, dataset, &out, plot, rows, seed, method, json)
}

#[allow(clippy::too_many_arguments)]
fn traits(
    heads_dir: &Path,
    head_cloud: wheat3dgs::phenotype::HeadCloud,
    dataset: Option<PathBuf>,
    out: &Path,
    plot: Option<PathBuf>,
    rows: Option<PathBuf>,
    seed: u64,
    method: wheat3dgs::phenotype::TraitMethod,
    json: bool,
) -> anyhow::Result<ExitCode> {
    use wheat3dgs::phenotype::{batch, rows as prow, TraitParams};
    if rows.is_some() && plot.is_none() {
        return Err(usage("--rows needs --plot (rows come from plot.json)"));
    }
    let plot = plot.map(|p| wheat3dgs::store::plot::PlotInfo::read(&p)).transpose()?;
    let t = std::time::Instant::now();
    let params = TraitParams { method, ..TraitParams::default() };
    let measured = if heads_dir.is_file() {
        let ply = wheat3dgs::splat::ply::load_ply(heads_dir)?;
        let Some(inst) = ply.instances else {
            anyhow::bail!(
                "{}: expected an `instance` property (a model labelled by `wheatd segment`), found none",
                heads_dir.display()
            );
        };
        if dataset.is_none() && head_cloud == wheat3dgs::phenotype::HeadCloud::Hull {
            return Err(usage("--head-cloud hull needs --dataset (the cameras the hull is carved in)"));
        }
        let ds = dataset.as_deref().map(wheat3dgs::store::dataset::Dataset::open).transpose()?;
        let seg_path = heads_dir.with_file_name("segmentation.json");
        let seg: Option<wheat3dgs::segment3d::SegmentationReport> =
            if seg_path.is_file() { Some(wheat3dgs::store::atomic::read_json(&seg_path)?) } else { None };
        wheat3dgs::pipeline::measure_heads(
            &ply.gaussians,
            &inst.labels,
            heads_dir,
            seg.as_ref(),
            head_cloud,
            ds.as_ref(),
            &params,
            plot.as_ref(),
            seed,
        )?
    } else {
        batch::measure_folder(heads_dir, &params, plot.as_ref(), seed)?
    };
    let records: Vec<_> = measured.iter().map(|m| m.record.clone()).collect();
    wheat3dgs::store::heads::write_heads_csv(out, &records)?;
    let unmeasured: Vec<Unmeasured> = measured
        .iter()
        .filter_map(|m| m.reason().map(|r| Unmeasured { id: m.record.id, reason: r.to_string() }))
        .collect();
    let table = match &plot {
        Some(plot) => {
            let rows_path = rows.unwrap_or_else(|| out.with_file_name("rows.csv"));
            let summaries = prow::row_summaries(&records, Some(plot));
            prow::write_rows_csv(&rows_path, &summaries)?;
            Some((rows_path, summaries, prow::anova_by_trait(&records)))
        }
        None => None,
    };
    if json {
        let (rows_csv, rows, anova) = match table {
            Some((p, r, a)) => (Some(p), r, Some(a)),
            None => (None, Vec::new(), None),
        };
        super::print_json(&TraitsJson {
            heads_csv: out,
            heads: &records,
            unmeasured,
            rows_csv,
            rows,
            anova,
        })?;
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{}: {} heads, {} measured, in {:.2} s",
        out.display(),
        measured.len(),
        measured.len() - unmeasured.len(),
        t.elapsed().as_secs_f64()
    );
    for u in &unmeasured {
        println!("  head {}: no traits: {}", u.id, u.reason);
    }
    if let Some((rows_path, summaries, anova)) = &table {
        println!("{}: {} rows", rows_path.display(), summaries.len());
        for tr in [prow::Trait::Length, prow::Trait::Width, prow::Trait::Volume] {
            match anova.get(tr) {
                Some(a) => println!("  ANOVA {}: F = {:.2}, p = {:.3e}", tr.column(), a.f, a.p),
                None => println!("  ANOVA {}: not computable", tr.column()),
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
