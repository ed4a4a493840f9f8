//! `wheatd run`, `wheatd scan` and `wheatd demo`: the daemon, one scan now, a simulated night.

use std::path::PathBuf;
use std::process::ExitCode;

use super::usage;

#[derive(clap::Args)]
pub struct RunArgs {
    /// The TOML config file.
    #[arg(long)]
    pub config: PathBuf,
    /// Broker URL overriding mqtt.url, e.g. mqtt://127.0.0.1:18830.
    #[arg(long)]
    pub mqtt: Option<String>,
}

#[derive(clap::Args)]
pub struct ScanArgs {
    /// The TOML config file.
    #[arg(long)]
    pub config: PathBuf,
    /// Scan only this plot id.
    #[arg(long)]
    pub plot: Option<String>,
    /// Broker URL overriding mqtt.url.
    #[arg(long)]
    pub mqtt: Option<String>,
}

#[derive(clap::Args)]
pub struct DemoArgs {
    /// Broker URL; default: the embedded broker (cargo feature `embedded-broker`).
    #[arg(long)]
    pub mqtt: Option<String>,
    /// Output folder: keep the storage root (scans, results, state) here (default: a temporary
    /// folder, removed at the end).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Training steps (default 500: the whole night in minutes on 2 cores; a real night uses the
    /// config's pipeline.steps).
    #[arg(long)]
    pub steps: Option<u32>,
}

pub fn run(a: RunArgs) -> anyhow::Result<ExitCode> {
    exit(wheat3dgs::daemon::cli_run(&a.config, a.mqtt))
}

pub fn scan(a: ScanArgs) -> anyhow::Result<ExitCode> {
    let report = match wheat3dgs::daemon::cli_scan(&a.config, a.plot, a.mqtt) {
        Ok(r) => r,
        Err(e) => return exit(Err(e)),
    };
    report.lines().iter().for_each(|l| println!("{l}"));
    let failed = report.failed_plots();
    if !failed.is_empty() {
        anyhow::bail!("scan {}: plots {failed:?} did not complete", report.scan_id);
    }
    Ok(ExitCode::SUCCESS)
}

pub fn demo(a: DemoArgs) -> anyhow::Result<ExitCode> {
    use wheat3dgs::daemon::demo::{demo_blocking, DemoOptions};
    let say = std::sync::Arc::new(|line: &str| println!("{line}"));
    exit(demo_blocking(DemoOptions { mqtt_url: a.mqtt, out: a.out, steps: a.steps, say }))
}

/// Maps a daemon result to the exit codes (config and usage errors: 2).
fn exit(r: Result<(), wheat3dgs::daemon::DaemonError>) -> anyhow::Result<ExitCode> {
    match r {
        Ok(()) => Ok(ExitCode::SUCCESS),
        Err(e) if e.is_usage() => Err(usage(e.to_string())),
        Err(e) => Err(e.into()),
    }
}
