//! `wheatd process`: the whole pipeline on one dataset.

use std::path::PathBuf;
use std::process::ExitCode;

use super::usage;

#[derive(clap::Args)]
pub struct Args {
    /// The dataset folder (images/, sparse/0, plot.json; gt/ for simulated plots).
    pub dataset: PathBuf,
    /// Output folder: the result (created; stages whose outputs are current are kept).
    #[arg(long)]
    pub out: PathBuf,
    /// Print the outcome as JSON: the result folder, each stage's status and seconds,
    /// summary.json and metrics.json.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub args: wheat3dgs::pipeline::cli::ProcessArgs,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    use wheat3dgs::pipeline::{self, cli};
    let Args { dataset, out, json, args } = a;
    let opts = cli::options_from_args(&args).map_err(|e| usage(e.to_string()))?;
    let outcome = pipeline::process(&dataset, &out, &opts).map_err(|e| match e {
        e @ pipeline::PipelineError::Options(_) => usage(e.to_string()),
        e => anyhow::Error::new(e).context(format!("processing {}", dataset.display())),
    })?;
    if json {
        super::print_json(&serde_json::json!({
            "result_dir": outcome.result_dir,
            "stages": outcome.stages,
            "summary": outcome.summary,
            "metrics": outcome.metrics,
        }))?;
        return Ok(ExitCode::SUCCESS);
    }
    for line in cli::outcome_lines(&outcome) {
        println!("{line}");
    }
    Ok(ExitCode::SUCCESS)
}
