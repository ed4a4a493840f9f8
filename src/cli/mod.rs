//! The commands of `wheatd`, one file each: its clap arguments and a `run` that calls the
//! libraries and prints. Only this layer prints; exit codes (DESIGN.md §5): 0 ok, 1 runtime
//! failure, 2 bad usage or bad config ([`UsageError`]).

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use wheat3dgs::config::Config;

mod bench;
mod cameras;
mod check_config;
mod cluster;
mod daemon;
mod detect;
mod eval;
mod process;
mod reprocess;
mod season;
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
    /// Warnings and errors only, and no progress bars (RUST_LOG, when set, wins).
    #[arg(short, long, global = true, conflicts_with = "verbose", display_order = 1000)]
    quiet: bool,
    /// More log: -v debug, -vv trace, of wheatd's own crates (RUST_LOG, when set, wins).
    #[arg(short, long, global = true, action = clap::ArgAction::Count, display_order = 1001)]
    verbose: u8,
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
    /// Per-genotype trait trajectories over the nights the daemon scanned (from its state
    /// database): one value per night with its 95 % interval, heads per night, skipped,
    /// degraded and jumping nights; `--report DIR` draws the growth curves.
    Season(season::Args),
    /// Process a season's scans again (captured --from..--to) into new result folders
    /// `<storage.root>/reprocess/<run>/`, here or as one Slurm job array; the summaries name the
    /// run and go out on plot/<id>/reprocessed with their own msg_ids.
    Reprocess(reprocess::Args),
    /// The Slurm cluster of `[processing.slurm]` (`processing.backend = "slurm"`).
    Cluster {
        #[command(subcommand)]
        what: cluster::ClusterCommand,
    },
}

impl Cli {
    /// Whether the command runs the daemon (`run`, `scan`, `demo`: MQTT over sockets), as
    /// opposed to a one-shot command that prints and exits.
    pub fn is_daemon(&self) -> bool {
        matches!(self.command, Command::Run(_) | Command::Scan(_) | Command::Demo(_))
    }
}

/// An error that maps to exit code 2 (bad usage or bad config).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(String);

pub fn usage(msg: impl Into<String>) -> anyhow::Error {
    UsageError(msg.into()).into()
}

/// The log filter: `RUST_LOG` if set, else `-q` (warnings and errors) or `-v`/`-vv` (debug /
/// trace of wheatd's own crates, the others at info / debug), else `[logging] level` of the
/// config that `run` / `scan` are given (a config that does not load is reported by the command
/// itself), else the default.
pub fn log_filter(cli: &Cli) -> tracing_subscriber::EnvFilter {
    if let Ok(f) = tracing_subscriber::EnvFilter::try_from_default_env() {
        return f;
    }
    // Target directives match by prefix: `wheat3dgs` covers every `wheat3dgs_*` crate.
    let flags = match (cli.quiet, cli.verbose) {
        (true, _) => Some("warn,rumqttd=off"),
        (false, 0) => None,
        (false, 1) => Some("info,wheat3dgs=debug,wheatd=debug,rumqttd=off"),
        (false, _) => Some("debug,wheat3dgs=trace,wheatd=trace,rumqttd=off"),
    };
    if let Some(f) = flags {
        return tracing_subscriber::EnvFilter::new(f);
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
        Command::Cluster { what } => cluster::run(what),
        Command::Reprocess(a) => reprocess::run(a),
        Command::Train(a) => train::run(a, cli.quiet),
        Command::BenchSplat(a) => bench::run(a),
        Command::Detect(a) => detect::run(a),
        Command::Segment(a) => segment::run(a),
        Command::Process(a) => process::run(a),
        Command::Run(a) => daemon::run(a),
        Command::Scan(a) => daemon::scan(a),
        Command::Demo(a) => daemon::demo(a),
        Command::CheckConfig(a) => check_config::run(a),
        Command::Cameras(a) => cameras::run(a),
        Command::Season(a) => season::run(a),
    }
}

/// Whether stderr gets ANSI colour: never when `NO_COLOR` is set and non-empty
/// (<https://no-color.org>), always when `CLICOLOR_FORCE` is set to anything but `0`, else only
/// on a terminal.
pub fn stderr_colour() -> bool {
    if std::env::var_os("NO_COLOR").is_some_and(|v| !v.is_empty()) {
        return false;
    }
    if std::env::var_os("CLICOLOR_FORCE").is_some_and(|v| !v.is_empty() && v != "0") {
        return true;
    }
    std::io::IsTerminal::is_terminal(&std::io::stderr())
}

/// The Vulkan device that `--device` names for a command whose backend is `backend` (`cpu`,
/// `vulkan` or `auto`): `auto` when absent; a usage error when given with `cpu`.
pub fn vulkan_device(
    backend: &str,
    device: Option<&str>,
) -> anyhow::Result<wheat3dgs::splat::vulkan::DeviceSelector> {
    match device {
        Some(_) if backend == "cpu" => {
            Err(usage(format!("--device applies to the vulkan backend; --backend {backend} was chosen")))
        }
        Some(d) => Ok(d.parse().unwrap_or_else(|e: std::convert::Infallible| match e {})),
        None => Ok(wheat3dgs::splat::vulkan::DeviceSelector::Auto),
    }
}

/// A loss (or any figure) to 4 significant digits: `0.01235`, `0.1235`, `1.235`, `12.35`;
/// below 1e-4 or from 1e6 in scientific notation (`1.235e-5`).
pub fn sig4(x: f64) -> String {
    wheat3dgs::text::significant(x, 4)
}

/// Prints `value` as the one JSON document on stdout (`--json`).
pub fn print_json(value: &impl serde::Serialize) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string_pretty(value)?);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sig4_gives_four_significant_digits() {
        let cases: &[(f64, &str)] = &[
            (0.012345678, "0.01235"),
            (0.1, "0.1000"),
            (1.23456, "1.235"),
            (12.3456, "12.35"),
            (-0.5, "-0.5000"),
            (0.00012346, "0.0001235"),
            (0.000012346, "1.235e-5"),
        ];
        for &(x, want) in cases {
            assert_eq!(sig4(x), want, "{x}");
        }
    }

    #[test]
    fn device_is_refused_for_the_cpu_backend_only() {
        use wheat3dgs::splat::vulkan::DeviceSelector;
        let e = vulkan_device("cpu", Some("0")).unwrap_err();
        assert!(e.downcast_ref::<UsageError>().is_some());
        assert_eq!(e.to_string(), "--device applies to the vulkan backend; --backend cpu was chosen");
        assert_eq!(vulkan_device("cpu", None).unwrap(), DeviceSelector::Auto);
        assert_eq!(vulkan_device("vulkan", Some("1")).unwrap(), DeviceSelector::Index(1));
        assert_eq!(vulkan_device("vulkan", None).unwrap(), DeviceSelector::Auto);
        assert_eq!(vulkan_device("auto", Some("nvidia")).unwrap(), DeviceSelector::Name("nvidia".into()));
    }
}
