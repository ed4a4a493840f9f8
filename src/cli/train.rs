//! `wheatd train`: 3D Gaussian Splatting on a dataset (`gaussians.ply`, `metrics.json`, renders).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use super::usage;

#[derive(clap::Args)]
pub struct Args {
    /// The dataset folder (images/, sparse/0, optional plot.json).
    pub dataset: PathBuf,
    /// Output folder (created; existing files are overwritten).
    #[arg(long)]
    pub out: PathBuf,
    /// Training steps (default 15000: the reference's full schedule). Shorter runs compress
    /// the schedules' phases by steps/15000 (densification window, opacity-reset and SH-degree
    /// intervals, position learning-rate decay); densification stays every 100 steps.
    #[arg(long, default_value_t = wheat3dgs::splat::train::REFERENCE_STEPS)]
    pub steps: u64,
    /// Compute backend: `auto` (the default: a GPU if the machine has one, else `cpu`; a CPU
    /// Vulkan device such as lavapipe counts as none), `cpu` (the reference implementation)
    /// or `vulkan` (the whole step on any Vulkan device, lavapipe included; without one it
    /// falls back to `cpu` with a warning). A device lost mid-training is an error.
    #[arg(long, default_value = "auto")]
    pub backend: String,
    /// Vulkan device for `--backend vulkan` or `auto` (an error with `cpu`): `auto` (the
    /// default; prefers a discrete GPU), an index or a name substring as listed in the error
    /// for a wrong value; with `--backend auto` it must be a GPU.
    #[arg(long)]
    pub device: Option<String>,
    /// Hard cap on the number of Gaussians (edge memory budget); densification keeps the
    /// highest-gradient candidates that fit. No cap by default.
    #[arg(long)]
    pub max_gaussians: Option<usize>,
    /// Seed of the random initial points, the view order and the split samples.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// RAM budget for decoded training images, MiB (least recently used ones are dropped).
    #[arg(long, default_value_t = 1024)]
    pub image_cache_mb: u64,
    /// Hold out one view in N (by name, starting with the first) for evaluation, as Brush and
    /// gsplat do. Default: cameras 11 and 12 of every rig position for rig view names
    /// (`p<pos>_c<cam>`), else one view in 8.
    #[arg(long)]
    pub eval_every: Option<u32>,
    /// Print metrics.json (the figures of the summary line) instead of the summary.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub resolution: wheat3dgs::pipeline::cli::ResolutionArgs,
}

/// `quiet` (`-q`): no progress bar.
pub fn run(args: Args, quiet: bool) -> anyhow::Result<ExitCode> {
    let Args {
        dataset,
        out,
        steps,
        backend,
        device,
        max_gaussians,
        seed,
        image_cache_mb,
        eval_every,
        json,
        resolution,
    } = args;
    let resolution = resolution.resolve(wheat3dgs::geometry::Resolution::FULL).map_err(usage)?;
    let (dataset, out) = (dataset.as_path(), out.as_path());
    use wheat3dgs::splat::train::{self, BackendKind, TrainConfig, TrainProgress};
    let backend: BackendKind = backend.parse().map_err(|e: train::TrainError| usage(e.to_string()))?;
    let device = super::vulkan_device(backend.name(), device.as_deref())?;
    let config = TrainConfig {
        seed,
        max_gaussians,
        image_cache_bytes: image_cache_mb.saturating_mul(1 << 20),
        ..TrainConfig::for_steps(steps)
    };
    config.validate().map_err(|e| usage(e.to_string()))?;
    let mut ds = wheat3dgs::store::dataset::Dataset::open(dataset)
        .with_context(|| format!("training on {}", dataset.display()))?
        .with_resolution(resolution);
    if let Some(n) = eval_every {
        let split =
            wheat3dgs::geometry::EvalSplit::every(n).map_err(|e| usage(format!("--eval-every: {e}")))?;
        ds = ds.with_eval_split(split);
    }
    let held: Vec<&str> = ds.held_out_views().map(|v| v.name.as_str()).collect();
    if !json {
        println!(
            "held out ({}): {} of {} views: {}",
            ds.eval_split(),
            held.len(),
            ds.views.len(),
            held.join(" ")
        );
        if ds.is_scaled() {
            let r = wheat3dgs::splat::train::ResolutionReport::of(&ds);
            println!(
                "working at {}: {}x{} of {}x{} (masks and results written at full resolution)",
                r.rule, r.working[0], r.working[1], r.native[0], r.native[1]
            );
        }
    }
    let mut progress = (!quiet).then(|| TrainProgress::new(steps));
    let result = train::train_dataset(ds, out, &config, backend, &device, |s| {
        progress.iter_mut().for_each(|p| p.update(s))
    });
    progress.iter().for_each(TrainProgress::finish);
    let m = result.with_context(|| format!("training on {}", dataset.display()))?;
    if json {
        super::print_json(&m)?;
        return Ok(ExitCode::SUCCESS);
    }
    let fmt = |v: Option<f32>, d: usize| v.map_or_else(|| "n/a".to_string(), |x| format!("{x:.d$}"));
    println!(
        "{}: {} steps ({} backend, seed {}) in {:.1} s ({:.2} steps/s): {} Gaussians, final loss {}, \
         held-out PSNR {} dB SSIM {}, peak memory {}",
        out.display(),
        m.steps,
        m.backend,
        m.seed,
        m.time_s.train_s,
        m.steps_per_s,
        m.gaussians,
        super::sig4(m.final_loss.into()),
        fmt(m.psnr, 2),
        fmt(m.ssim, 3),
        m.peak_rss_bytes.map_or_else(|| "n/a".to_string(), train::memory::human_bytes)
    );
    Ok(ExitCode::SUCCESS)
}
