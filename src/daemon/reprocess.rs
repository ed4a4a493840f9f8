//! `wheatd reprocess`: a season's scans processed again (a new model, new settings), here or as
//! one Slurm job array, each into a new result folder
//! `<storage.root>/reprocess/<run>/<scan>/<plot>/`, its summary naming the run
//! (`result_version`, `msg_id` `<rig>:<scan>:<plot>:<run>`) and published through the outbox on
//! `plot/<plot>/reprocessed` (QoS 1, not retained: the retained `summary` stays the latest
//! night's). `run.json` in the run's folder lists every plot scan and what became of it.
//!
//! The night's own results and summaries are never touched; raw frames pruned by retention
//! cannot be reprocessed (those scans are listed as skipped).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::Serialize;
use time::OffsetDateTime;

use crate::cluster::{Slurm, SlurmError};
use crate::config::{Config, ProcessingBackend};
use crate::publish::{PlotSummary, Publisher, PublisherOptions};

use super::process::{JobHost, ProcessJob, Processor};
use super::state::{PlotScan, StateDb};
use super::DaemonError;

/// What to reprocess.
#[derive(Clone, Debug)]
pub struct ReprocessOptions {
    /// Captured on or after this day (UTC).
    pub from: time::Date,
    /// Captured on or before this day (UTC).
    pub to: time::Date,
    pub plot: Option<String>,
    pub backend: ProcessingBackend,
    /// How long to wait for the broker to take the summaries.
    pub publish_wait: Duration,
}

/// One plot scan of a run.
#[derive(Clone, Debug, Serialize)]
pub struct ReprocessItem {
    pub scan_id: String,
    pub plot_id: String,
    /// `published` (in the outbox; sent once the broker takes it), `failed` or `skipped`.
    pub status: String,
    pub result: Option<PathBuf>,
    pub msg_id: Option<String>,
    pub n_heads: Option<usize>,
    pub error: Option<String>,
}

/// `run.json`.
#[derive(Clone, Debug, Serialize)]
pub struct ReprocessReport {
    pub schema: &'static str,
    pub run: String,
    pub backend: &'static str,
    pub from: String,
    pub to: String,
    /// The Slurm array job, with the slurm backend.
    pub array_job: Option<String>,
    pub items: Vec<ReprocessItem>,
    /// Summaries the broker had not acknowledged when the command ended (they stay in the
    /// outbox; the daemon sends them at its next connect).
    pub unacknowledged: usize,
}

/// `r<UTC time>`: the run id (a valid id for topics and `msg_id`s).
pub fn run_id(now: OffsetDateTime) -> String {
    let t = now.to_offset(time::UtcOffset::UTC);
    format!(
        "r{:04}{:02}{:02}T{:02}{:02}{:02}Z",
        t.year(),
        u8::from(t.month()),
        t.day(),
        t.hour(),
        t.minute(),
        t.second()
    )
}

fn captured_day(s: &PlotScan) -> Option<time::Date> {
    let t = s.captured_at.as_deref()?;
    let t = OffsetDateTime::parse(t, &time::format_description::well_known::Rfc3339).ok()?;
    Some(t.to_offset(time::UtcOffset::UTC).date())
}

fn job_for(cfg: &Config, s: &PlotScan, run: &str, result: PathBuf) -> ProcessJob {
    let captured_at = s
        .captured_at
        .as_deref()
        .and_then(|t| OffsetDateTime::parse(t, &time::format_description::well_known::Rfc3339).ok())
        .unwrap_or(OffsetDateTime::UNIX_EPOCH);
    ProcessJob {
        rig_id: cfg.rig.id.clone(),
        scan_id: s.scan_id.clone(),
        plot_id: s.plot_id.clone(),
        dataset: s.dataset.clone(),
        result,
        captured_at,
        cameras_missing: s.cameras_missing.clone(),
        frames_rejected: super::process::rejected_frames_of(&s.dataset),
        warnings: s.warnings.clone(),
        result_version: Some(run.to_string()),
    }
}

fn item(job: &ProcessJob, r: Result<PlotSummary, String>) -> (ReprocessItem, Option<PlotSummary>) {
    let base = ReprocessItem {
        scan_id: job.scan_id.clone(),
        plot_id: job.plot_id.clone(),
        status: String::new(),
        result: Some(job.result.clone()),
        msg_id: None,
        n_heads: None,
        error: None,
    };
    match r {
        Ok(s) => (
            ReprocessItem {
                status: "published".into(),
                msg_id: Some(s.msg_id.clone()),
                n_heads: Some(s.n_heads),
                ..base
            },
            Some(s),
        ),
        Err(e) => (ReprocessItem { status: "failed".into(), error: Some(e), ..base }, None),
    }
}

/// The jobs of a Slurm array: every plot staged, one task per line of `tasks.txt`; waits for
/// the array to end and fetches every result that verifies.
fn run_on_slurm(
    cfg: &Config,
    run_dir_shared: &Path,
    jobs: &[ProcessJob],
) -> Result<(String, Vec<Result<PlotSummary, String>>), String> {
    let s = cfg.processing.slurm.as_ref().ok_or("--backend slurm needs a [processing.slurm] table")?;
    let slurm = Slurm::new(s.command_prefix.clone(), Duration::from_secs_f64(s.command_timeout_s));
    let mut stages = Vec::new();
    for job in jobs {
        let dir = run_dir_shared.join(&job.scan_id).join(&job.plot_id);
        super::cluster::write_stage_files(cfg, s, job, &dir)?;
        stages.push(dir);
    }
    let tasks = run_dir_shared.join("tasks.txt");
    let text: String = stages.iter().map(|d| format!("{}\n", d.display())).collect();
    crate::store::atomic::write_text(&tasks, &text).map_err(|e| e.to_string())?;
    let script = run_dir_shared.join("array.sh");
    let wheatd = super::cluster::wheatd_path(s);
    crate::store::atomic::write_text(
        &script,
        &crate::cluster::script::array_script(s, &wheatd, run_dir_shared, &tasks, "wheat3dgs-reprocess"),
    )
    .map_err(|e| e.to_string())?;
    let array = format!("--array=0-{}%{}", jobs.len() - 1, s.array_parallel);
    let id = slurm.submit(&script, &[array]).map_err(|e| e.to_string())?;
    tracing::info!(job_id = %id, tasks = jobs.len(), "reprocessing array submitted");
    let mut unreachable_since: Option<Instant> = None;
    loop {
        match slurm.queue_of(&id) {
            Ok(0) => break,
            Ok(_) => unreachable_since = None,
            Err(e @ SlurmError::Unreachable(_)) => {
                let since = *unreachable_since.get_or_insert_with(Instant::now);
                if since.elapsed().as_secs_f64() >= s.fallback_after_s.max(s.command_timeout_s) {
                    return Err(format!("array job {id}: {e} for {:.0} s", since.elapsed().as_secs_f64()));
                }
            }
            Err(e) => return Err(format!("array job {id}: {e}")),
        }
        std::thread::sleep(Duration::from_secs_f64(s.poll_interval_s));
    }
    let states = slurm.array_states(&id).unwrap_or_default();
    let results = jobs
        .iter()
        .zip(&stages)
        .enumerate()
        .map(|(k, (job, dir))| {
            if dir.join("result.sha256").is_file() {
                super::cluster::fetch_result(dir, job)
            } else {
                let state =
                    states.iter().find(|(t, _)| *t as usize == k).map_or("UNKNOWN", |(_, s)| s.name());
                let line = super::cluster::last_output_line(run_dir_shared, &format!("{id}_{k}"));
                Err(format!(
                    "task {id}_{k} ended {state}{}",
                    line.map(|l| format!(": {l}")).unwrap_or_default()
                ))
            }
        })
        .collect();
    Ok((id, results))
}

/// Reprocesses every processed plot scan captured in `[from, to]` and publishes the new
/// summaries; `run.json` is written into `<storage.root>/reprocess/<run>/`.
pub async fn run(cfg: Config, o: ReprocessOptions) -> Result<ReprocessReport, DaemonError> {
    if o.from > o.to {
        return Err(DaemonError::Usage(format!("--from {} is after --to {}", o.from, o.to)));
    }
    if o.backend == ProcessingBackend::Slurm && cfg.processing.slurm.is_none() {
        return Err(DaemonError::Usage(
            "--backend slurm needs a [processing.slurm] table in the config".into(),
        ));
    }
    let root = cfg.storage.root.clone();
    let db_path = root.join("state/wheatd.sqlite");
    if !db_path.is_file() {
        return Err(DaemonError::Usage(format!(
            "{}: no state database (the daemon has not scanned with this storage.root)",
            db_path.display()
        )));
    }
    let db = StateDb::open(&db_path)?;
    let scans: Vec<PlotScan> = db
        .plot_scans()?
        .into_iter()
        .filter(|s| s.summary.is_some())
        .filter(|s| o.plot.as_ref().is_none_or(|p| &s.plot_id == p))
        .filter(|s| captured_day(s).is_some_and(|d| o.from <= d && d <= o.to))
        .collect();
    drop(db);
    // Two runs within one second get their own folders all the same.
    let base = run_id(OffsetDateTime::now_utc());
    let mut run = base.clone();
    let mut n = 1;
    while root.join("reprocess").join(&run).exists() {
        n += 1;
        run = format!("{base}_{n}");
    }
    let run_dir = root.join("reprocess").join(&run);
    std::fs::create_dir_all(&run_dir)
        .map_err(|e| DaemonError::Storage { path: run_dir.clone(), msg: format!("cannot create: {e}") })?;
    let mut items = Vec::new();
    let mut jobs = Vec::new();
    for s in &scans {
        let images = s.dataset.join("images");
        let has_images = std::fs::read_dir(&images).map(|mut d| d.next().is_some()).unwrap_or(false);
        if s.raw_pruned || !has_images {
            items.push(ReprocessItem {
                scan_id: s.scan_id.clone(),
                plot_id: s.plot_id.clone(),
                status: "skipped".into(),
                result: None,
                msg_id: None,
                n_heads: None,
                error: Some("its raw frames are gone (storage retention)".into()),
            });
            continue;
        }
        jobs.push(job_for(&cfg, s, &run, run_dir.join(&s.scan_id).join(&s.plot_id)));
    }
    tracing::info!(run = %run, plots = jobs.len(), skipped = items.len(), "reprocessing");
    let cfg = std::sync::Arc::new(cfg);
    let (array_job, results) = if jobs.is_empty() {
        (None, Vec::new())
    } else {
        let (c, j, r) = (cfg.clone(), jobs.clone(), run.clone());
        let backend = o.backend;
        let db_path = db_path.clone();
        tokio::task::spawn_blocking(move || match backend {
            ProcessingBackend::Local => {
                let host = JobHost::offline(db_path);
                let p = super::process::PipelineProcessor;
                Ok((None, j.iter().map(|job| p.process(&c, job, &host).map(|d| d.summary)).collect()))
            }
            ProcessingBackend::Slurm => {
                let s = c.processing.slurm.as_ref().expect("checked above");
                let shared = s.shared_dir.join(&c.rig.id).join("reprocess").join(&r);
                run_on_slurm(&c, &shared, &j).map(|(id, r)| (Some(id), r))
            }
        })
        .await
        .map_err(|e| DaemonError::Failed(format!("reprocessing panicked: {e}")))?
        .map_err(DaemonError::Failed)?
    };
    let mut summaries = Vec::new();
    for (job, r) in jobs.iter().zip(results) {
        let (it, s) = item(job, r);
        items.push(it);
        summaries.extend(s);
    }
    let mut unacknowledged = 0;
    if !summaries.is_empty() {
        let mut popts =
            PublisherOptions::from_config(&cfg.mqtt, &cfg.rig.id, root.join("state/outbox.sqlite"))
                .map_err(|e| DaemonError::Usage(e.to_string()))?;
        popts.credentials = super::ops::load_credentials(&cfg.mqtt)?;
        popts.client_id = format!("{}-reprocess", popts.client_id);
        popts.announce = false;
        let (publisher, _commands) = Publisher::start(popts)?;
        for s in &summaries {
            publisher.publish_summary(s).await?;
        }
        let mut link = publisher.link();
        let drained = matches!(
            tokio::time::timeout(o.publish_wait, link.wait_for(|l| l.outbox_len == 0)).await,
            Ok(Ok(_))
        );
        if !drained {
            unacknowledged = link.borrow().outbox_len;
            tracing::warn!(
                unacknowledged,
                "the broker has not acknowledged every summary; they stay in the outbox"
            );
        }
        let _ = publisher.shutdown().await;
    }
    let report = ReprocessReport {
        schema: "wheat3dgs.reprocess-run/1",
        run,
        backend: match o.backend {
            ProcessingBackend::Local => "local",
            ProcessingBackend::Slurm => "slurm",
        },
        from: o.from.to_string(),
        to: o.to.to_string(),
        array_job,
        items,
        unacknowledged,
    };
    crate::store::atomic::write_json(run_dir.join("run.json"), &report)
        .map_err(|e| DaemonError::Failed(e.to_string()))?;
    Ok(report)
}

/// Builds a runtime and runs [`run`] (what `wheatd reprocess` calls).
pub fn run_blocking(cfg: Config, o: ReprocessOptions) -> Result<ReprocessReport, DaemonError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("wheatd-reprocess")
        .build()
        .map_err(DaemonError::Runtime)?;
    rt.block_on(run(cfg, o))
}

#[cfg(test)]
mod tests {
    #[test]
    fn run_ids_are_utc_and_valid_ids() {
        let t = time::macros::datetime!(2026-12-22 01:02:03 +02:00);
        let id = super::run_id(t);
        assert_eq!(id, "r20261221T230203Z");
        wheat3dgs_core::ids::check_id("run", &id).unwrap();
    }
}
