//! `wheatd simulate`: write a synthetic plot dataset with exact ground truth (same seed, same bytes).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use wheat3dgs::sim::Preset;

use super::usage;

#[derive(clap::Args)]
pub struct Args {
    /// Size preset: tiny, small, plot or full.
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Output folder: the dataset (created; existing files are overwritten).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the plot, the images' noise and every other random draw.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The plot on this night of its season (heads emerging and growing towards their
    /// plateau; `gt/` is that night's truth, `gt/sim.json` records the night and each
    /// genotype's heading night and growth time constant). Default: the mature plot.
    #[arg(long)]
    pub night: Option<u32>,
    /// Print the summary (dataset info and timings) as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let Args { preset, out, seed, night, json } = args;
    simulate(&preset, &out, seed, night, json)
}

fn simulate(
    preset: &str,
    out: &std::path::Path,
    seed: u64,
    night: Option<u32>,
    json: bool,
) -> anyhow::Result<ExitCode> {
    let preset: Preset = preset.parse().map_err(|e: wheat3dgs::sim::SimError| usage(e.to_string()))?;
    let summary = match night {
        Some(n) => wheat3dgs::sim::write_dataset_night(preset, seed, n, out),
        None => wheat3dgs::sim::write_dataset(preset, seed, out),
    }
    .with_context(|| format!("simulating preset {preset} into {}", out.display()))?;
    if json {
        super::print_json(&summary)?;
        return Ok(ExitCode::SUCCESS);
    }
    let i = &summary.info;
    let t = &summary.timings;
    println!(
        "{}: preset {} seed {}{}: {} heads ({} seen), {} views {}x{}, {} visible head instances, {} sparse points",
        out.display(),
        i.preset,
        i.seed,
        night.map_or(String::new(), |n| format!(" night {n}")),
        i.n_heads,
        i.heads_seen,
        i.n_views,
        i.width,
        i.height,
        i.visible_instances,
        i.n_points3d
    );
    println!(
        "time: {:.2} s total ({:.2} s scene, {:.2} s shadows, {:.2} s per view)",
        t.total_s,
        t.generate_s,
        t.shadow_map_s,
        t.mean_render_s()
    );
    Ok(ExitCode::SUCCESS)
}
