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
    /// Print the scan report (schema `wheat3dgs.scan-report/1`: every plot's status and
    /// summary, the failed plots, the stage timings) as JSON and nothing else.
    #[arg(long)]
    pub json: bool,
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
    /// Print what the demo measured (schema `wheat3dgs.demo-report/1`: the scan report, the
    /// summary the broker delivered, each row against the ground truth) as JSON and nothing
    /// else; the MQTT messages and tables are not printed.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: RunArgs) -> anyhow::Result<ExitCode> {
    exit(wheat3dgs::daemon::cli_run(&a.config, a.mqtt))
}

pub fn scan(a: ScanArgs) -> anyhow::Result<ExitCode> {
    let report = match wheat3dgs::daemon::cli_scan(&a.config, a.plot, a.mqtt) {
        Ok(r) => r,
        Err(e) => return exit(Err(e)),
    };
    if a.json {
        super::print_json(&report.doc())?;
    } else {
        report.lines().iter().for_each(|l| println!("{l}"));
    }
    let failed = report.failed_plots();
    if !failed.is_empty() {
        anyhow::bail!("scan {}: plots {failed:?} did not complete", report.scan_id);
    }
    Ok(ExitCode::SUCCESS)
}

pub fn demo(a: DemoArgs) -> anyhow::Result<ExitCode> {
    use wheat3dgs::daemon::demo::{demo_blocking, DemoOptions};
    let json = a.json;
    let say = std::sync::Arc::new(move |line: &str| {
        if !json {
            println!("{line}")
        }
    });
    match demo_blocking(DemoOptions { mqtt_url: a.mqtt, out: a.out, steps: a.steps, say }) {
        Ok(report) => {
            if json {
                super::print_json(&report)?;
            }
            Ok(ExitCode::SUCCESS)
        }
        Err(e) => exit(Err(e)),
    }
}

/// Maps a daemon result to the exit codes (config and usage errors: 2).
fn exit(r: Result<(), wheat3dgs::daemon::DaemonError>) -> anyhow::Result<ExitCode> {
    match r {
        Ok(()) => Ok(ExitCode::SUCCESS),
        Err(e) if e.is_usage() => Err(usage(e.to_string())),
        Err(e) => Err(e.into()),
    }
}
