//! `wheatd bench-splat`: training-step benchmark of the Vulkan and CPU backends.

use std::process::ExitCode;

#[derive(clap::Args)]
pub struct Args {
    /// Gaussian counts to run, comma-separated.
    #[arg(long, default_value = "5000,20000", value_delimiter = ',')]
    pub gaussians: Vec<usize>,
    /// Image width and height.
    #[arg(long, default_value_t = 320)]
    pub width: u32,
    #[arg(long, default_value_t = 240)]
    pub height: u32,
    /// Timed steps per backend and scene, after one warm-up step (default 10: enough for a
    /// stable steps/s; a benchmark, not a training run).
    #[arg(long, default_value_t = 10)]
    pub steps: u32,
    /// Vulkan device of the Vulkan runs: auto (the default), an index or a name substring.
    #[arg(long)]
    pub device: Option<String>,
    /// Skip the CPU backend.
    #[arg(long)]
    pub no_cpu: bool,
    /// Benchmark the training of this dataset folder (COLMAP or nerfstudio) instead of a
    /// synthetic scene: `--steps` steps of the real training loop on each backend (default
    /// 10 steps; try 500), with the held-out PSNR reached. `--gaussians` then caps the model
    /// (`--max-gaussians` of `train`) when one count is given.
    #[arg(long, value_name = "DIR")]
    pub scene: Option<std::path::PathBuf>,
    /// Print the figures as one JSON document (`device`, `device_error`, `rows`, `peak_rss_bytes`).
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    // The Vulkan backend always runs (the CPU one too unless --no-cpu): --device always applies.
    let device = a.device.as_deref().unwrap_or("auto");
    let report = match &a.scene {
        Some(dir) => {
            let cap = match a.gaussians.as_slice() {
                [n] => Some(*n),
                _ => None,
            };
            wheat3dgs::splat::bench::run_scene(dir, a.steps, cap, device, !a.no_cpu)?
        }
        None => wheat3dgs::splat::bench::run(&a.gaussians, a.width, a.height, a.steps, device, !a.no_cpu)?,
    };
    if a.json {
        super::print_json(&report)?;
        return Ok(ExitCode::SUCCESS);
    }
    print!("{report}");
    Ok(ExitCode::SUCCESS)
}
