//! `wheatd cluster check`: is the Slurm cluster of `[processing.slurm]` usable from here.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use wheat3dgs::config::Config;

use super::usage;

#[derive(clap::Subcommand)]
pub enum ClusterCommand {
    /// sbatch/squeue reachable, the shared folder writable, and a tiny test job run on a node
    /// (`wheatd --version` there). Exit 0 when every step passed, 1 otherwise.
    Check(CheckArgs),
}

#[derive(clap::Args)]
pub struct CheckArgs {
    /// The daemon's TOML config file (its `[processing.slurm]` table).
    #[arg(long)]
    pub config: PathBuf,
    /// Seconds the test job may take, queueing included.
    #[arg(long, default_value_t = 300.0)]
    pub wait_s: f64,
    /// Print the steps as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(c: ClusterCommand) -> anyhow::Result<ExitCode> {
    match c {
        ClusterCommand::Check(a) => {
            let cfg = Config::load(&a.config).map_err(|e| usage(e.to_string()))?;
            if !(a.wait_s.is_finite() && a.wait_s > 0.0) {
                return Err(usage(format!(
                    "--wait-s must be a positive number of seconds, found {}",
                    a.wait_s
                )));
            }
            let steps =
                wheat3dgs::daemon::cluster::check(&cfg, Duration::from_secs_f64(a.wait_s)).map_err(usage)?;
            let ok = steps.iter().all(|s| s.ok) && steps.len() == 4;
            if a.json {
                super::print_json(&serde_json::json!({ "ok": ok, "steps": steps }))?;
            } else {
                for s in &steps {
                    println!("{:<10} {}  {}", s.step, if s.ok { "ok  " } else { "FAIL" }, s.detail);
                }
            }
            Ok(if ok { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
    }
}
