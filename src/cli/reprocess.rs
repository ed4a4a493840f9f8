//! `wheatd reprocess`: a season's scans processed again into new, versioned result folders,
//! here or as a Slurm job array, their summaries published on `plot/<id>/reprocessed`.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use wheat3dgs::config::{Config, ProcessingBackend};
use wheat3dgs::daemon::reprocess::{self, ReprocessOptions};

use super::usage;

#[derive(clap::Args)]
pub struct Args {
    /// The daemon's TOML config file (its storage.root holds the scans and the state database).
    #[arg(long)]
    pub config: PathBuf,
    /// First day (UTC capture date), YYYY-MM-DD.
    #[arg(long)]
    pub from: String,
    /// Last day (UTC capture date), YYYY-MM-DD, included.
    #[arg(long)]
    pub to: String,
    /// Only this plot.
    #[arg(long)]
    pub plot: Option<String>,
    /// local or slurm (one job array); default: the config's processing.backend.
    #[arg(long)]
    pub backend: Option<String>,
    /// Seconds to wait for the broker to acknowledge the summaries (they stay in the outbox
    /// otherwise, for the daemon to send).
    #[arg(long, default_value_t = 30.0)]
    pub publish_wait_s: f64,
    /// Print run.json.
    #[arg(long)]
    pub json: bool,
}

fn day(flag: &str, s: &str) -> anyhow::Result<time::Date> {
    let f = time::macros::format_description!("[year]-[month]-[day]");
    time::Date::parse(s, &f).map_err(|e| usage(format!("{flag}: expected YYYY-MM-DD, found {s:?}: {e}")))
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    let cfg = Config::load(&a.config).map_err(|e| usage(e.to_string()))?;
    let backend = match a.backend.as_deref() {
        None => cfg.processing.backend,
        Some("local") => ProcessingBackend::Local,
        Some("slurm") => ProcessingBackend::Slurm,
        Some(b) => return Err(usage(format!("--backend: expected local or slurm, found {b:?}"))),
    };
    if !(a.publish_wait_s.is_finite() && a.publish_wait_s >= 0.0) {
        return Err(usage(format!("--publish-wait-s must be >= 0, found {}", a.publish_wait_s)));
    }
    let o = ReprocessOptions {
        from: day("--from", &a.from)?,
        to: day("--to", &a.to)?,
        plot: a.plot,
        backend,
        publish_wait: Duration::from_secs_f64(a.publish_wait_s),
    };
    let report = match reprocess::run_blocking(cfg, o) {
        Ok(r) => r,
        Err(e) if e.is_usage() => return Err(usage(e.to_string())),
        Err(e) => return Err(e.into()),
    };
    let failed = report.items.iter().filter(|i| i.status == "failed").count();
    if a.json {
        super::print_json(&report)?;
    } else {
        println!(
            "run {} ({}{}): {} plot scan(s)",
            report.run,
            report.backend,
            report.array_job.as_deref().map(|j| format!(", array job {j}")).unwrap_or_default(),
            report.items.len()
        );
        for i in &report.items {
            let what = match (&i.msg_id, &i.error) {
                (Some(m), _) => format!("{} heads, {m}", i.n_heads.unwrap_or(0)),
                (None, Some(e)) => e.clone(),
                (None, None) => String::new(),
            };
            println!("  {} {} {:<9} {what}", i.scan_id, i.plot_id, i.status);
        }
        if report.unacknowledged > 0 {
            println!("{} summaries wait in the outbox for the broker", report.unacknowledged);
        }
    }
    Ok(if failed > 0 { ExitCode::from(1) } else { ExitCode::SUCCESS })
}
