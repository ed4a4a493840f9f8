//! The commands of `wheatd`, one file each: its clap arguments and a `run` that calls the
//! libraries and prints. Only this layer prints; exit codes (DESIGN.md §5): 0 ok, 1 runtime
//! failure, 2 bad usage or bad config ([`UsageError`]).

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use wheat3dgs::config::Config;

mod bench;
mod cameras;
mod check_config;
mod daemon;
mod detect;
mod eval;
mod process;
mod segment;
mod simulate;
mod train;
mod traits;

#[derive(Parser)]
#[command(
    name = "wheatd",
    version,
    about = "Edge daemon of a wheat phenotyping rig: capture, 3D Gaussian Splatting, wheat head traits, MQTT"
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a synthetic plot dataset with exact ground truth (same seed, same bytes).
    Simulate(simulate::Args),
    /// Measure every per-head point cloud (`<id>.ply` or `<id>.txt` xyz, metres) of a folder, or
    /// every head of a segmented `gaussians.ply` (its `instance` property).
    Traits(traits::Args),
    /// Metrics against a reference (ground truth or another measurement).
    Eval {
        #[command(subcommand)]
        what: eval::EvalCommand,
    },
    /// Train 3D Gaussian Splatting on a dataset: writes gaussians.ply, metrics.json (held-out
    /// PSNR/SSIM, time, memory) and renders/<view>.png of the held-out views (cameras 11, 12).
    Train(train::Args),
    /// Benchmark of 3DGS training steps, Vulkan and CPU backends on the same synthetic scenes:
    /// steps/s, peak memory and GPU time per stage (release builds only give useful figures).
    BenchSplat(bench::Args),
    /// 2D wheat head detection and segmentation of every view: writes DATASET/masks/<view>.json
    /// (COCO RLE, bbox, score) and DATASET/masks/overlay/<view>.png; scores against gt/masks when
    /// the dataset has them (simulator).
    Detect(detect::Args),
    /// 3D wheat head instances from per-view masks and RESULT/gaussians.ply (FlashSplat lifting,
    /// match-and-fine-tune association): rewrites RESULT/gaussians.ply with `instance` and writes
    /// heads/<id>.ply, instance_masks/<view>.json (held-out views), segmentation.csv and .json.
    Segment(segment::Args),
    /// The whole pipeline on a dataset: detection -> splats -> instances -> traits -> report.
    /// Writes the result folder (gaussians.ply, heads/, heads.csv, rows.csv, summary.json,
    /// metrics.json, report.html); stages whose outputs are current are not redone.
    Process(process::Args),
    /// The daemon (what systemd starts): nightly scans on the schedule, processing, MQTT.
    Run(daemon::RunArgs),
    /// One scan now (every plot, or --plot), its processing and publishing, then exit.
    Scan(daemon::ScanArgs),
    /// A simulated night of one `small` plot (mock rig and cameras), published over MQTT
    /// (embedded broker unless --mqtt), with a table of per-row traits against ground truth.
    Demo(daemon::DemoArgs),
    /// Validate a config file; every error names its key path (exit 2 on errors).
    CheckConfig(check_config::Args),
    /// Discover and list cameras (Aravis, V4L2), test-trigger each configured camera and print the
    /// trigger-to-frame latency and the timestamp spread across cameras.
    Cameras(cameras::Args),
}

/// An error that maps to exit code 2 (bad usage or bad config).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(String);

pub fn usage(msg: impl Into<String>) -> anyhow::Error {
    UsageError(msg.into()).into()
}

/// The log filter: `RUST_LOG` if set, else `[logging] level` of the config that `run` / `scan` are
/// given (a config that does not load is reported by the command itself), else the default.
pub fn log_filter(cli: &Cli) -> tracing_subscriber::EnvFilter {
    if let Ok(f) = tracing_subscriber::EnvFilter::try_from_default_env() {
        return f;
    }
    let config = match &cli.command {
        Command::Run(a) => Some(&a.config),
        Command::Scan(a) => Some(&a.config),
        _ => None,
    };
    config
        .and_then(|path| Config::load(path).ok())
        .and_then(|cfg| cfg.logging.filter().ok())
        .unwrap_or_else(|| tracing_subscriber::EnvFilter::new(wheat3dgs::config::DEFAULT_LOG_FILTER))
}

pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Simulate(a) => simulate::run(a),
        Command::Traits(a) => traits::run(a),
        Command::Eval { what } => eval::run(what),
        Command::Train(a) => train::run(a),
        Command::BenchSplat(a) => bench::run(a),
        Command::Detect(a) => detect::run(a),
        Command::Segment(a) => segment::run(a),
        Command::Process(a) => process::run(a),
        Command::Run(a) => daemon::run(a),
        Command::Scan(a) => daemon::scan(a),
        Command::Demo(a) => daemon::demo(a),
        Command::CheckConfig(a) => check_config::run(a),
        Command::Cameras(a) => cameras::run(a),
    }
}
