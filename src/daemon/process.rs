//! Processing jobs: a captured dataset goes through the pipeline (CPU/GPU heavy, blocking, on
//! `spawn_blocking` under the daemon's semaphore of `pipeline.max_concurrent` permits), its
//! summary is stored in the state database, then handed to the publisher's outbox.
//!
//! Exactly-once rules: a job whose summary is in the state database is never processed again;
//! a job interrupted while processing is run again from the start (its partial results are
//! overwritten); a `summary.json` for the same scan and plot found in the result folder (the
//! pipeline finished but the process died before recording it) is taken as the result.

use std::path::PathBuf;
use std::sync::Arc;

use time::OffsetDateTime;
use tracing::Instrument;

use super::state::{PlotScan, ScanStatus};
use super::{Ctx, DaemonError};
use crate::publish::{Phase, PlotSummary, PublishError, ScanOutcome, Severity};

/// One dataset to process.
#[derive(Clone, Debug)]
pub struct ProcessJob {
    pub rig_id: String,
    pub scan_id: String,
    pub plot_id: String,
    pub dataset: PathBuf,
    pub result: PathBuf,
    pub captured_at: OffsetDateTime,
    pub cameras_missing: Vec<u32>,
    /// Frames the capture quality gate rejected (from the dataset's `capture.json`).
    pub frames_rejected: Vec<crate::pipeline::summary::RejectedFrame>,
    pub warnings: Vec<String>,
    /// `wheatd reprocess`'s run id (`None` for the night's own processing).
    pub result_version: Option<String>,
}

/// What a processor may use of the daemon while it works on a blocking thread: the state
/// database's path (it opens its own connection), the event channel and the stop flag. It
/// holds no reference to the daemon itself, so a stop never waits for processing.
#[derive(Clone, Debug)]
pub struct JobHost {
    pub db_path: PathBuf,
    pub events: Option<crate::publish::EventSender>,
    pub stop: Arc<std::sync::atomic::AtomicBool>,
}

impl JobHost {
    /// A host without a broker (`wheatd reprocess` publishes at the end, tests).
    pub fn offline(db_path: PathBuf) -> JobHost {
        JobHost { db_path, events: None, stop: Arc::default() }
    }

    /// Logs an event and publishes it (best effort).
    pub fn event(&self, kind: &str, severity: Severity, message: String) {
        super::log_event(kind, severity, &message);
        if let Some(tx) = &self.events {
            let _ = tx.publish_event(crate::publish::EventPayload::new(kind, severity, message));
        }
    }
}

/// The frames the quality gate rejected, as `finalize_capture` wrote them into
/// `<dataset>/capture.json` (none for a dataset without one, or from before the gate).
pub fn rejected_frames_of(dataset: &std::path::Path) -> Vec<crate::pipeline::summary::RejectedFrame> {
    #[derive(serde::Deserialize)]
    struct Capture {
        #[serde(default)]
        frames_rejected: Vec<crate::pipeline::summary::RejectedFrame>,
    }
    match crate::store::atomic::read_json::<Capture>(dataset.join("capture.json")) {
        Ok(c) => c.frames_rejected,
        Err(e) => {
            tracing::warn!(error = %e, "capture.json unreadable; no quality-gate rejections carried into the summary");
            Vec::new()
        }
    }
}

/// What processing gives back.
#[derive(Clone, Debug)]
pub struct ProcessDone {
    pub summary: PlotSummary,
    /// (stage, seconds) in order.
    pub stages: Vec<(String, f64)>,
}

/// The processing step of the daemon (the pipeline in production; tests may plug another).
pub trait Processor: Send + Sync {
    /// Processes `job.dataset` into `job.result`; the error is one line.
    fn process(
        &self,
        cfg: &crate::config::Config,
        job: &ProcessJob,
        host: &JobHost,
    ) -> Result<ProcessDone, String>;
}

/// The processor `processing.backend` asks for: the pipeline here, or a Slurm cluster with the
/// pipeline here as its fallback.
pub fn processor_for(cfg: &crate::config::Config) -> Arc<dyn Processor> {
    let local: Arc<dyn Processor> = Arc::new(PipelineProcessor);
    match (&cfg.processing.backend, &cfg.processing.slurm) {
        (crate::config::ProcessingBackend::Slurm, Some(s)) => {
            Arc::new(super::cluster::SlurmProcessor::new(s.clone(), local))
        }
        _ => local,
    }
}

fn parse_time(s: Option<&str>) -> OffsetDateTime {
    s.and_then(|s| OffsetDateTime::parse(s, &time::format_description::well_known::Rfc3339).ok())
        .unwrap_or(OffsetDateTime::UNIX_EPOCH)
}

/// A summary the pipeline already wrote for this very scan and plot.
fn finished_summary(scan: &PlotScan) -> Option<PlotSummary> {
    let s = PlotSummary::read(scan.result.join("summary.json")).ok()?;
    (s.scan_id == scan.scan_id && s.plot_id == scan.plot_id).then_some(s)
}

/// Processes (unless already done) and publishes one plot scan.
pub(crate) async fn process_and_publish(ctx: &Arc<Ctx>, scan: PlotScan) -> Result<(), DaemonError> {
    let (scan_id, plot_id) = (scan.scan_id.clone(), scan.plot_id.clone());
    let span = tracing::info_span!("process", scan_id = %scan_id, plot = %plot_id);
    process_inner(ctx, scan, scan_id, plot_id).instrument(span).await
}

async fn process_inner(
    ctx: &Arc<Ctx>,
    scan: PlotScan,
    scan_id: String,
    plot_id: String,
) -> Result<(), DaemonError> {
    let summary = match (&scan.status, &scan.summary) {
        (ScanStatus::Processed, Some(json)) => {
            PlotSummary::from_json(json.as_bytes()).map_err(PublishError::from)?
        }
        _ => {
            let _permit = ctx
                .sem
                .clone()
                .acquire_owned()
                .await
                .map_err(|_| DaemonError::Failed("processing queue closed".into()))?;
            let reuse = if scan.process_attempts > 0 { finished_summary(&scan) } else { None };
            let summary = match reuse {
                Some(s) => {
                    tracing::info!("processing had finished before the restart; using its summary.json");
                    s
                }
                None => {
                    ctx.db(|db| db.start_processing(&scan_id, &plot_id))?;
                    ctx.state(Phase::Processing, Some(&plot_id), None, Some(&scan_id), 0.0);
                    let job = ProcessJob {
                        rig_id: ctx.cfg.rig.id.clone(),
                        scan_id: scan_id.clone(),
                        plot_id: plot_id.clone(),
                        dataset: scan.dataset.clone(),
                        result: scan.result.clone(),
                        captured_at: parse_time(scan.captured_at.as_deref()),
                        cameras_missing: scan.cameras_missing.clone(),
                        frames_rejected: rejected_frames_of(&scan.dataset),
                        warnings: scan.warnings.clone(),
                        result_version: None,
                    };
                    let host = JobHost {
                        db_path: ctx.db(|db| Ok(db.path().to_path_buf()))?,
                        events: Some(ctx.publisher.event_sender()),
                        stop: ctx.stop.clone(),
                    };
                    let processor = ctx.processor.clone();
                    let cfg = ctx.cfg.clone();
                    let pspan = tracing::info_span!("pipeline");
                    let t = std::time::Instant::now();
                    let r = tokio::task::spawn_blocking(move || {
                        let _e = pspan.enter();
                        processor.process(&cfg, &job, &host)
                    })
                    .await
                    .unwrap_or_else(|e| Err(format!("processing panicked: {e}")));
                    match r {
                        Ok(done) => {
                            super::lock(&ctx.timings).extend(done.stages.iter().cloned());
                            let stages: Vec<String> =
                                done.stages.iter().map(|(s, t)| format!("{s} {t:.1} s")).collect();
                            tracing::info!(total_s = t.elapsed().as_secs_f64(), stages = %stages.join(", "), n_heads = done.summary.n_heads, "processed");
                            if let Some(m) = done.summary.gpu_fallback_message() {
                                ctx.event(crate::publish::payload::kinds::GPU_FALLBACK, Severity::Warning, m);
                            }
                            done.summary
                        }
                        Err(e) => {
                            ctx.record(
                                "scan_failed",
                                Severity::Error,
                                format!("processing {scan_id}/{plot_id} failed: {e}"),
                                super::scan_event_id(&ctx.cfg.rig.id, &scan_id, &plot_id, "scan_failed"),
                            )
                            .await;
                            ctx.db(|db| db.set_status(&scan_id, &plot_id, ScanStatus::Failed, Some(&e)))?;
                            ctx.finish_scan(&scan_id, &plot_id, ScanOutcome::Failed);
                            return Ok(());
                        }
                    }
                }
            };
            let json = String::from_utf8(summary.to_json()).unwrap_or_default();
            ctx.db(|db| db.set_processed(&scan_id, &plot_id, &json))?;
            summary
        }
    };
    ctx.state(Phase::Publishing, Some(&plot_id), None, Some(&scan_id), 1.0);
    // The summary and its `scan_finished` go into the outbox in one transaction, before the
    // status says published: a crash in between publishes both again, never one alone.
    let degraded = summary.quality.degraded || !summary.quality.cameras_missing.is_empty();
    let outcome = if degraded { ScanOutcome::Partial } else { ScanOutcome::Ok };
    let finished = ctx
        .logged_event(
            "scan_finished",
            Severity::Info,
            format!(
                "scan {scan_id} of plot {plot_id}: {} heads, summary {} queued for the broker",
                summary.n_heads, summary.msg_id
            ),
        )
        .with_msg_id(super::scan_event_id(&ctx.cfg.rig.id, &scan_id, &plot_id, "scan_finished"));
    match season_of(ctx, &plot_id) {
        Some(season) => ctx.publisher.publish_night(&summary, &season, finished).await?,
        None => ctx.publisher.publish_summary_with_event(&summary, finished).await?,
    }
    ctx.db(|db| db.set_status(&scan_id, &plot_id, ScanStatus::Published, None))?;
    ctx.finish_scan(&scan_id, &plot_id, outcome);
    ctx.state(Phase::Idle, None, None, None, 0.0);
    Ok(())
}

/// The plot's season from the state database, this night included (its summary is stored
/// before it is published), cut to its latest nights if the whole does not fit one message.
/// `None` (logged) if it cannot be read: the night's summary is published without it.
pub(super) fn season_of(ctx: &Ctx, plot_id: &str) -> Option<crate::pipeline::season::PlotSeason> {
    let nights = match ctx.db(|db| db.season_nights(plot_id)) {
        Ok(n) => n,
        Err(e) => {
            tracing::warn!(error = %e, "season not published");
            return None;
        }
    };
    match crate::pipeline::season::PlotSeason::build(&ctx.cfg.rig.id, plot_id, &nights) {
        // Room for the outbox's own limit with a margin.
        Ok(s) => Some(s.latest_within(crate::publish::MAX_PAYLOAD_BYTES - 4096)),
        Err(e) => {
            tracing::warn!(error = %e, "season not published");
            None
        }
    }
}

/// The processing the daemon runs: [`crate::pipeline::process`] (detection, training, 3D
/// instances, traits, `summary.json`, `metrics.json`, the report) with the `[pipeline]` options
/// of the config and the job's scan id, capture time, missing cameras and warnings.
#[derive(Clone, Copy, Debug, Default)]
pub struct PipelineProcessor;

impl Processor for PipelineProcessor {
    fn process(
        &self,
        cfg: &crate::config::Config,
        job: &ProcessJob,
        _host: &JobHost,
    ) -> Result<ProcessDone, String> {
        let mut opts = crate::pipeline::ProcessOptions::from_pipeline_config(&cfg.pipeline)
            .map_err(|e| e.to_string())?;
        opts.rig_id = cfg.rig.id.clone();
        opts.rig_id = job.rig_id.clone();
        opts.scan_id = Some(job.scan_id.clone());
        opts.captured_at = Some(job.captured_at);
        opts.cameras_missing = job.cameras_missing.clone();
        opts.frames_rejected = job.frames_rejected.clone();
        opts.warnings = job.warnings.clone();
        opts.result_version = job.result_version.clone();
        let out = crate::pipeline::process(&job.dataset, &job.result, &opts).map_err(|e| e.to_string())?;
        Ok(ProcessDone { stages: out.ran(), summary: out.summary })
    }
}
