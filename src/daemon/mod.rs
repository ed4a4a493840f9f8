//! The unattended daemon behind `wheatd run`, `wheatd scan` and `wheatd demo`: the night
//! schedule, the scan state machine per plot (move, settle, fire all cameras, collect, store),
//! camera supervision, the processing queue, crash-safe state and MQTT publishing.
//!
//! Module map: [`schedule`] (cron + time zone + window, catch-up), [`capture`] (rig and
//! cameras, one position), [`state`] (SQLite state), [`storage`] (disk space, retention),
//! [`process`] (the processing job, bounded concurrency), [`ops`] (credentials, systemd
//! notify), [`demo`] (the simulated night).
//!
//! Layout under `storage.root`:
//! ```text
//! state/wheatd.sqlite          runs, plot scans, positions (WAL)
//! state/outbox.sqlite          summaries not yet acknowledged by the broker (publish)
//! scans/<scan_id>/<plot_id>/   the dataset folder of a plot scan (+ capture.json)
//! results/<scan_id>/<plot_id>/ what processing wrote (summary.json, report, ...)
//! ```
//!
//! Crash safety: a position is committed to the state database only after its images are on
//! disk (atomic writes with fsync), so a restart re-captures at most the position that was in
//! flight; a processing job whose summary was stored is never run again; summaries enter the
//! outbox (same `msg_id` every time) before they are marked published.
//!
//! Interface with the pipeline: processing goes through the [`process::Processor`] trait.
//! [`process::PipelineProcessor`] runs `wheat3dgs_pipeline::process` with the options of
//! `[pipeline]` plus the scan's id, capture time, missing cameras and warnings.

pub mod capture;
pub mod cluster;
pub mod demo;
pub mod gate;
pub mod ops;
pub mod process;
pub mod reprocess;
pub mod schedule;
pub mod state;
pub mod storage;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use jiff::Timestamp;
use time::OffsetDateTime;
use tokio::sync::{watch, Semaphore};
use tokio::task::JoinSet;
use tracing::Instrument;

use crate::config::{Config, ConfigError, PlotConfig};
use crate::publish::{
    EventPayload, LastScan, Phase, PlotSummary, PublishError, Publisher, PublisherOptions, ScanCommand,
    ScanOutcome, Severity, StatePayload, StatsPayload,
};
use crate::store::dataset::DatasetWriter;
use capture::{Hardware, PositionRecord};
use process::Processor;
use schedule::{Decision, Schedule, SystemWallClock, WallClock};
use state::{PlotScan, ScanStatus, StateDb};

/// Errors of the daemon.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The config file cannot be used (exit code 2).
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A bad command-line value (exit code 2).
    #[error("{0}")]
    Usage(String),
    /// The state database cannot be used.
    #[error("state database {}: {msg}", path.display())]
    State { path: PathBuf, msg: String },
    /// The storage root cannot be used.
    #[error("storage root {}: {msg}", path.display())]
    Storage { path: PathBuf, msg: String },
    #[error("hardware: {0}")]
    Hardware(#[from] wheat3dgs_hal::HalError),
    #[error("MQTT: {0}")]
    Publish(#[from] PublishError),
    #[error("credentials: {0}")]
    Credentials(String),
    #[error("cannot start the async runtime: {0}")]
    Runtime(std::io::Error),
    /// The scan (or demo) ran but did not succeed.
    #[error("{0}")]
    Failed(String),
}

impl DaemonError {
    /// Bad usage or bad config (credentials included: a missing or empty password is a config
    /// error found at start-up): exit code 2, which the systemd unit does not restart on.
    pub fn is_usage(&self) -> bool {
        matches!(self, DaemonError::Config(_) | DaemonError::Usage(_) | DaemonError::Credentials(_))
    }
}

/// What the daemon was started for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Mode {
    /// `wheatd run`: follow the schedule until SIGTERM.
    Run,
    /// `wheatd scan`: scan now (one plot or all), process, publish, exit.
    ScanOnce { plot: Option<String> },
}

/// How a `scan` went, plot by plot.
#[derive(Clone, Debug)]
pub struct ScanReport {
    pub scan_id: String,
    pub plots: Vec<(String, ScanStatus, Option<PlotSummary>)>,
    /// (stage, seconds): each position's capture and each processing stage, in order.
    pub timings: Vec<(String, f64)>,
}

/// Schema of [`ScanReportDoc`].
pub const SCAN_REPORT_SCHEMA: &str = "wheat3dgs.scan-report/1";

/// `wheatd scan --json` (and the `scan` of `wheatd demo --json`): a [`ScanReport`] as one
/// document.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ScanReportDoc {
    /// [`SCAN_REPORT_SCHEMA`].
    pub schema: String,
    pub scan_id: String,
    /// Every plot of the scan, in the order scanned.
    pub plots: Vec<PlotOutcome>,
    /// The plots that were neither published nor processed ([`ScanReport::failed_plots`]).
    pub failed: Vec<String>,
    /// Each position's capture and each processing stage, in order.
    pub timings: Vec<StageSeconds>,
}

/// One plot of a [`ScanReportDoc`]: where its scan ended and, if it was processed, its summary
/// (the `plot/<id>/summary` payload).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PlotOutcome {
    pub plot: String,
    pub status: ScanStatus,
    pub summary: Option<PlotSummary>,
}

/// One timed stage of a scan.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageSeconds {
    pub stage: String,
    pub seconds: f64,
}

/// Shared parts of the running daemon.
pub(crate) struct Ctx {
    pub cfg: Arc<Config>,
    pub root: PathBuf,
    pub db: Mutex<StateDb>,
    pub hw: Arc<Mutex<Hardware>>,
    pub publisher: Publisher,
    pub processor: Arc<dyn Processor>,
    pub sem: Arc<Semaphore>,
    pub stop: Arc<AtomicBool>,
    pub schedule: Schedule,
    pub clock: Arc<dyn WallClock>,
    /// Plot scans captured and waiting for (or in) processing.
    pub queue: AtomicUsize,
    pub last_scan: Mutex<Option<LastScan>>,
    /// Seconds since the epoch of the last sign of life of the main loop or a capture.
    pub heartbeat: AtomicU64,
    pub cameras_online: AtomicUsize,
    /// (stage, seconds) measured so far, for the scan report.
    pub timings: Mutex<Vec<(String, f64)>>,
}

/// Logs an event at the level of its severity (every event is also a log line).
pub(crate) fn log_event(kind: &str, severity: Severity, message: &str) {
    match severity {
        Severity::Error => tracing::error!(kind, "{message}"),
        Severity::Warning => tracing::warn!(kind, "{message}"),
        Severity::Info => tracing::info!(kind, "{message}"),
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

pub(crate) fn to_offset(t: Timestamp) -> OffsetDateTime {
    OffsetDateTime::from_unix_timestamp_nanos(t.as_nanosecond()).unwrap_or(OffsetDateTime::UNIX_EPOCH)
}

impl Ctx {
    fn beat(&self) {
        self.heartbeat.store(self.clock.now().as_second().max(0) as u64, Ordering::Relaxed);
    }

    fn db<R>(&self, f: impl FnOnce(&StateDb) -> Result<R, DaemonError>) -> Result<R, DaemonError> {
        f(&lock(&self.db))
    }

    fn event(&self, kind: &str, severity: Severity, message: impl Into<String>) {
        let event = self.logged_event(kind, severity, message.into());
        let _ = self.publisher.publish_event(event);
    }

    /// A recorded event with a stable `msg_id`, on disk in the outbox when this returns: the
    /// caller changes the scan's status only afterwards, so a crash in between repeats the
    /// step (and the event, which consumers de-duplicate on `msg_id`) instead of losing it.
    async fn record(&self, kind: &str, severity: Severity, message: String, msg_id: String) {
        let event = self.logged_event(kind, severity, message).with_msg_id(msg_id);
        if let Err(e) = self.publisher.record_event(event).await {
            tracing::warn!(kind, "event not recorded: {e}");
        }
    }

    fn logged_event(&self, kind: &str, severity: Severity, message: String) -> EventPayload {
        log_event(kind, severity, &message);
        EventPayload::new(kind, severity, message)
    }

    fn next_scan(&self) -> Option<OffsetDateTime> {
        self.schedule.next_after(self.clock.now()).map(to_offset)
    }

    fn state(
        &self,
        phase: Phase,
        plot: Option<&str>,
        position: Option<u32>,
        scan_id: Option<&str>,
        progress: f64,
    ) {
        let mut s = StatePayload::new(phase);
        s.plot = plot.map(str::to_string);
        s.position = position;
        s.scan_id = scan_id.map(str::to_string);
        s.progress = progress.clamp(0.0, 1.0);
        s.next_scan = self.next_scan();
        let status = match (plot, position) {
            (Some(p), Some(n)) => format!("{phase:?} {p} position {n}"),
            (Some(p), None) => format!("{phase:?} {p}"),
            _ => format!("{phase:?}"),
        };
        ops::notify_status(&status);
        let _ = self.publisher.publish_state(s);
    }

    fn finish_scan(&self, scan_id: &str, plot_id: &str, outcome: ScanOutcome) {
        // A night without a summary still changes the season (a skipped night); a measured one
        // is published with its summary (`process`).
        if outcome == ScanOutcome::Failed {
            if let Some(season) = process::season_of(self, plot_id) {
                let _ = self.publisher.publish_season(&season);
            }
        }
        *lock(&self.last_scan) = Some(LastScan {
            scan_id: scan_id.to_string(),
            plot_id: Some(plot_id.to_string()),
            outcome,
            finished_at: crate::publish::payload::now_utc(),
        });
        self.update_stats();
    }

    fn update_stats(&self) {
        if let Ok(hw) = self.hw.try_lock() {
            self.cameras_online.store(hw.online_count(), Ordering::Relaxed);
        }
        let stats = StatsPayload {
            cameras_online: self.cameras_online.load(Ordering::Relaxed) as u32,
            cameras_total: self.cfg.rig.cameras.len() as u32,
            queue_len: self.queue.load(Ordering::Relaxed),
            outbox_len: 0,
            disk_free_gb: storage::free_bytes(&self.root).map_or(0.0, |b| b as f64 / 1e9),
            last_scan: lock(&self.last_scan).clone(),
            at: crate::publish::payload::now_utc(),
        };
        let _ = self.publisher.set_stats(stats);
    }

    fn dataset_dir(&self, scan_id: &str, plot_id: &str) -> PathBuf {
        self.root.join("scans").join(scan_id).join(plot_id)
    }

    fn result_dir(&self, scan_id: &str, plot_id: &str) -> PathBuf {
        self.root.join("results").join(scan_id).join(plot_id)
    }
}

/// Options of [`start`] beyond the config.
pub struct StartOptions {
    /// Broker URL overriding `mqtt.url` (`--mqtt`).
    pub mqtt_url: Option<String>,
    pub processor: Arc<dyn Processor>,
    pub clock: Arc<dyn WallClock>,
}

impl StartOptions {
    /// `processor`, system clock.
    pub fn new(mqtt_url: Option<String>, processor: Arc<dyn Processor>) -> Self {
        StartOptions { mqtt_url, processor, clock: Arc::new(SystemWallClock) }
    }
}

/// Checks the storage root is a writable folder (creating it), with a clear error.
fn prepare_root(root: &Path) -> Result<(), DaemonError> {
    let bad = |msg: String| DaemonError::Storage { path: root.to_path_buf(), msg };
    std::fs::create_dir_all(root.join("state")).map_err(|e| bad(format!("cannot create state/: {e}")))?;
    let probe = root.join("state").join(".write-probe");
    std::fs::write(&probe, b"ok").map_err(|e| bad(format!("not writable: {e}")))?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// Opens everything (storage, state, hardware, MQTT) and returns the shared context and the
/// receiver of `cmd/scan` commands.
async fn open(
    cfg: Config,
    opts: StartOptions,
) -> Result<(Arc<Ctx>, tokio::sync::mpsc::Receiver<ScanCommand>), DaemonError> {
    let mut cfg = cfg;
    if let Some(url) = opts.mqtt_url {
        cfg.mqtt.url = url;
    }
    let schedule = Schedule::from_config(&cfg.schedule).map_err(|e| DaemonError::Usage(e.to_string()))?;
    let root = cfg.storage.root.clone();
    prepare_root(&root)?;
    let db = StateDb::open(root.join("state/wheatd.sqlite"))?;
    let credentials = ops::load_credentials(&cfg.mqtt)?;
    let mut popts = PublisherOptions::from_config(&cfg.mqtt, &cfg.rig.id, root.join("state/outbox.sqlite"))
        .map_err(|e| match e {
        PublishError::BadUrl { .. } => DaemonError::Usage(e.to_string()),
        e => DaemonError::Publish(e),
    })?;
    popts.credentials = credentials;
    popts.discovery = ops::discovery(&cfg).map_err(|e| DaemonError::Usage(e.to_string()))?.map(Arc::new);
    let cfg = Arc::new(cfg);
    let hw_cfg = cfg.clone();
    let hw = tokio::task::spawn_blocking(move || Hardware::open(hw_cfg))
        .await
        .map_err(|e| DaemonError::Failed(format!("opening the hardware panicked: {e}")))??;
    let online = hw.online_count();
    let (publisher, commands) = Publisher::start(popts)?;
    let ctx = Arc::new(Ctx {
        sem: Arc::new(Semaphore::new(cfg.pipeline.max_concurrent as usize)),
        cfg,
        root,
        db: Mutex::new(db),
        hw: Arc::new(Mutex::new(hw)),
        publisher,
        processor: opts.processor,
        stop: Arc::new(AtomicBool::new(false)),
        schedule,
        clock: opts.clock,
        queue: AtomicUsize::new(0),
        last_scan: Mutex::new(None),
        heartbeat: AtomicU64::new(0),
        cameras_online: AtomicUsize::new(online),
        timings: Mutex::new(Vec::new()),
    });
    ctx.beat();
    Ok((ctx, commands))
}

/// Result of capturing one plot.
enum Captured {
    /// Ready for processing.
    Done(Box<PlotScan>),
    /// Stopped by SIGTERM between positions (resumed on the next start).
    Interrupted,
    /// Failed or refused (event published).
    NotDone,
}

/// Captures (or resumes capturing) `plot` for `scan_id`.
/// `window_end`: the night window's end (no quality-gate re-shoot starts after it).
async fn scan_plot(
    ctx: &Arc<Ctx>,
    scan_id: &str,
    plot: &PlotConfig,
    window_end: Option<Timestamp>,
) -> Result<Captured, DaemonError> {
    let span = tracing::info_span!("plot", scan_id, plot = %plot.id);
    scan_plot_inner(ctx, scan_id, plot, window_end).instrument(span).await
}

async fn scan_plot_inner(
    ctx: &Arc<Ctx>,
    scan_id: &str,
    plot: &PlotConfig,
    window_end: Option<Timestamp>,
) -> Result<Captured, DaemonError> {
    let plot_id = plot.id.as_str();
    let existing = ctx.db(|db| db.plot_scan(scan_id, plot_id))?;
    if let Some(p) = &existing {
        if p.status != ScanStatus::Capturing {
            // Captured earlier: its processing is queued by `resume`, not here.
            return Ok(Captured::NotDone);
        }
    }
    let dataset = ctx.dataset_dir(scan_id, plot_id);
    let result = ctx.result_dir(scan_id, plot_id);
    if existing.is_none() {
        // Refuse a scan that would not fit on the disk.
        let need = storage::scan_bytes_estimate(&ctx.cfg);
        let floor = (ctx.cfg.storage.min_free_gb * 1e9) as u64;
        match storage::free_bytes(&ctx.root) {
            Ok(free) if free < need.saturating_add(floor) => {
                ctx.db(|db| {
                    db.create_plot_scan(scan_id, plot_id, &dataset, &result)?;
                    db.set_status(scan_id, plot_id, ScanStatus::Refused, Some("disk low"))
                })?;
                ctx.event(
                    "disk_low",
                    Severity::Error,
                    format!(
                        "scan {scan_id} of plot {plot_id} refused: {} free on {}, the scan needs {} plus storage.min_free_gb = {} GB",
                        storage::human_bytes(free),
                        ctx.root.display(),
                        storage::human_bytes(need),
                        ctx.cfg.storage.min_free_gb
                    ),
                );
                ctx.finish_scan(scan_id, plot_id, ScanOutcome::Failed);
                return Ok(Captured::NotDone);
            }
            Ok(_) => {}
            Err(e) => tracing::warn!(error = %e, "cannot read free disk space; scanning anyway"),
        }
        ctx.db(|db| db.create_plot_scan(scan_id, plot_id, &dataset, &result))?;
        ctx.event("scan_started", Severity::Info, format!("scan {scan_id} of plot {plot_id} started"));
    } else {
        ctx.event(
            "scan_resumed",
            Severity::Info,
            format!("scan {scan_id} of plot {plot_id} resumed after a restart"),
        );
    }
    let writer = DatasetWriter::create(&dataset)
        .map_err(|e| DaemonError::Storage { path: dataset.clone(), msg: e.to_string() })?;
    // A simulated season: the plot as it is on this run's night.
    let sim_night = match &ctx.cfg.simulation {
        Some(s) => s.night_of_run(ctx.db(|db| db.runs_before(scan_id))?),
        None => None,
    };
    let done: Vec<u32> = ctx.db(|db| db.positions(scan_id, plot_id))?.into_iter().map(|(p, _)| p).collect();
    let n = plot.positions.len() as u32;
    for position in 1..=n {
        if done.contains(&position) {
            continue;
        }
        if ctx.stop.load(Ordering::SeqCst) {
            return Ok(Captured::Interrupted);
        }
        ctx.beat();
        ctx.state(
            Phase::Moving,
            Some(plot_id),
            Some(position),
            Some(scan_id),
            f64::from(position - 1) / f64::from(n),
        );
        let pspan = tracing::info_span!("position", position);
        let hw = ctx.hw.clone();
        let plot_c = plot.clone();
        let writer_c = writer.clone();
        let cfg = ctx.cfg.clone();
        let limit =
            Duration::try_from_secs_f64(cfg.capture.position_timeout_s + cfg.rig.motion.timeout_s * 2.0)
                .unwrap_or(Duration::MAX);
        // The gate's own reference: this camera's passing frames at this plot and position in
        // the last `reference_scans` scans.
        let earlier: Vec<PositionRecord> = ctx
            .db(|db| db.recent_positions(plot_id, position, scan_id, cfg.capture.quality.reference_scans))?
            .iter()
            .filter_map(|m| serde_json::from_str(m).ok())
            .collect();
        let reference_scans = cfg.capture.quality.reference_scans as usize;
        let own_focus = capture::own_focus_references(&earlier, reference_scans);
        let own_brightness = capture::own_brightness_references(&earlier, reference_scans);
        let window_left = window_end.map(|end| {
            let ns = end.as_nanosecond() - ctx.clock.now().as_nanosecond();
            Duration::from_nanos(u64::try_from(ns.max(0)).unwrap_or(u64::MAX))
        });
        ctx.state(
            Phase::Capturing,
            Some(plot_id),
            Some(position),
            Some(scan_id),
            f64::from(position - 1) / f64::from(n),
        );
        let task = tokio::task::spawn_blocking(move || {
            let _e = pspan.enter();
            let mut events = Vec::new();
            let mut hw = match hw.try_lock() {
                Ok(g) => g,
                Err(std::sync::TryLockError::Poisoned(p)) => p.into_inner(),
                Err(std::sync::TryLockError::WouldBlock) => {
                    return (Err(None), events);
                }
            };
            hw.set_sim_night(sim_night);
            let gate_input = capture::GateInput {
                own_focus,
                own_brightness,
                retry_deadline: window_left.map(|left| hw.clock.now().saturating_add(left)),
            };
            let r = hw.capture_position(&plot_c, position, &writer_c, &gate_input, &mut events);
            let online = hw.online_count();
            (r.map(|rec| (rec, online)).map_err(Some), events)
        });
        let t = std::time::Instant::now();
        let outcome = tokio::time::timeout(limit, task).await;
        lock(&ctx.timings)
            .push((format!("capture {plot_id} position {position}"), t.elapsed().as_secs_f64()));
        let (r, events) = match outcome {
            Ok(Ok(x)) => x,
            Ok(Err(e)) => (
                Err(None),
                vec![EventPayload::new("fault", Severity::Error, format!("capture task panicked: {e}"))],
            ),
            Err(_) => (
                Err(None),
                vec![EventPayload::new(
                    "fault",
                    Severity::Error,
                    format!(
                        "position {position} capture did not finish within {} s (hardware hung)",
                        limit.as_secs()
                    ),
                )],
            ),
        };
        for e in events {
            ctx.event(&e.kind, e.severity, e.message);
        }
        match r {
            Ok((record, online)) => {
                ctx.cameras_online.store(online, Ordering::Relaxed);
                if !record.cameras_missing.is_empty() {
                    ctx.event(
                        "degraded_scan",
                        Severity::Warning,
                        format!(
                            "scan {scan_id} plot {plot_id} position {position}: cameras {:?} missing, continuing with {}",
                            record.cameras_missing,
                            record.frames.len()
                        ),
                    );
                }
                if let Some(g) = record.gate.as_ref().filter(|g| !g.rejected.is_empty()) {
                    let why: Vec<String> = g
                        .decisions
                        .iter()
                        .filter(|d| !d.passed)
                        .map(|d| {
                            format!(
                                "camera {} after {} shots: {}",
                                d.camera,
                                d.attempts,
                                d.reasons().join("; ")
                            )
                        })
                        .collect();
                    ctx.event(
                        "degraded_scan",
                        Severity::Warning,
                        format!(
                            "scan {scan_id} plot {plot_id} position {position}: quality gate rejected cameras {:?} ({}), continuing with {}",
                            g.rejected,
                            why.join("; "),
                            record.frames.len()
                        ),
                    );
                }
                let at = to_offset(
                    Timestamp::from_nanosecond(i128::from(record.triggered_ns))
                        .unwrap_or(Timestamp::UNIX_EPOCH),
                );
                let at = at.format(&time::format_description::well_known::Rfc3339).unwrap_or_default();
                ctx.db(|db| db.commit_position(scan_id, plot_id, position, &at, &record))?;
                tracing::info!(
                    position,
                    frames = record.frames.len(),
                    spread_ms = record.trigger_spread_ms,
                    "position captured"
                );
            }
            Err(e) => {
                let msg = match e {
                    Some(e) => e.to_string(),
                    None => "the hardware is busy or hung".to_string(),
                };
                ctx.record(
                    "scan_failed",
                    Severity::Error,
                    format!("scan {scan_id} of plot {plot_id} failed at position {position}: {msg}"),
                    scan_event_id(&ctx.cfg.rig.id, scan_id, plot_id, "scan_failed"),
                )
                .await;
                ctx.db(|db| db.set_status(scan_id, plot_id, ScanStatus::Failed, Some(&msg)))?;
                ctx.finish_scan(scan_id, plot_id, ScanOutcome::Failed);
                return Ok(Captured::NotDone);
            }
        }
    }
    finalize_capture(ctx, scan_id, plot, &writer).map(|p| Captured::Done(Box::new(p)))
}

/// Writes the dataset's cameras, plot, metadata (and simulator ground truth) once every
/// position is on disk; status `captured`.
fn finalize_capture(
    ctx: &Ctx,
    scan_id: &str,
    plot: &PlotConfig,
    writer: &DatasetWriter,
) -> Result<PlotScan, DaemonError> {
    let plot_id = plot.id.as_str();
    let rows = ctx.db(|db| db.positions(scan_id, plot_id))?;
    let mut records = Vec::new();
    for (_, meta) in rows {
        let r: PositionRecord = serde_json::from_str(&meta).map_err(|e| DaemonError::State {
            path: ctx.root.join("state/wheatd.sqlite"),
            msg: format!("position metadata of {scan_id}/{plot_id}: {e}"),
        })?;
        records.push(r);
    }
    let storage_err = |e: crate::store::error::StoreError| DaemonError::Storage {
        path: writer.root().to_path_buf(),
        msg: e.to_string(),
    };
    let views: Vec<_> = records.iter().flat_map(|r| capture::views_of(&ctx.cfg, r)).collect();
    writer.write_cameras(&views, &[]).map_err(storage_err)?;
    writer.write_plot(&plot.plot_info()).map_err(storage_err)?;
    let mut missing: Vec<u32> = records.iter().flat_map(|r| r.cameras_missing.iter().copied()).collect();
    missing.sort_unstable();
    missing.dedup();
    let mut warnings: Vec<String> =
        missing.iter().map(|c| format!("camera {c} did not deliver frames at every position")).collect();
    let rejected = capture::frames_rejected(&records);
    for f in &rejected {
        warnings.push(format!(
            "camera {} at position {} rejected by the quality gate after {} shots: {}",
            f.camera,
            f.position,
            f.attempts,
            f.reasons.join("; ")
        ));
    }
    let first_ns = records.iter().map(|r| r.triggered_ns).min().unwrap_or(0);
    let captured_at =
        to_offset(Timestamp::from_nanosecond(i128::from(first_ns)).unwrap_or(Timestamp::UNIX_EPOCH))
            .format(&time::format_description::well_known::Rfc3339)
            .unwrap_or_default();
    let meta = serde_json::json!({
        "scan_id": scan_id,
        "plot_id": plot_id,
        "rig_id": ctx.cfg.rig.id,
        "captured_at": captured_at,
        "exposure_us": ctx.cfg.capture.exposure_us,
        "gain_db": ctx.cfg.capture.gain_db,
        "cameras_missing": missing,
        "degraded": !missing.is_empty() || !rejected.is_empty(),
        "frames_rejected": rejected,
        "positions": records,
    });
    writer.write_json("capture.json", &meta).map_err(storage_err)?;
    if let Ok(hw) = ctx.hw.try_lock() {
        if let Some((scene, _)) = &hw.sim {
            let heads = scene.head_records(&crate::sim::scene::VisibilityTally::default());
            writer.write_gt_heads(&heads).map_err(storage_err)?;
        }
    }
    ctx.db(|db| db.set_captured(scan_id, plot_id, &captured_at, &missing, &warnings))?;
    ctx.event(
        "scan_captured",
        Severity::Info,
        format!("scan {scan_id} of plot {plot_id}: {} views captured", views.len()),
    );
    ctx.db(|db| db.plot_scan(scan_id, plot_id))?.ok_or_else(|| {
        DaemonError::Failed(format!("plot scan {scan_id}/{plot_id} vanished from the state database"))
    })
}

/// Queues processing + publishing of a captured plot scan on `jobs`.
fn queue_processing(ctx: &Arc<Ctx>, jobs: &mut JoinSet<()>, scan: PlotScan) {
    ctx.queue.fetch_add(1, Ordering::Relaxed);
    ctx.update_stats();
    let ctx = ctx.clone();
    jobs.spawn(async move {
        let (scan_id, plot_id) = (scan.scan_id.clone(), scan.plot_id.clone());
        if let Err(e) = process::process_and_publish(&ctx, scan).await {
            ctx.event("fault", Severity::Error, format!("processing {scan_id}/{plot_id}: {e}"));
        }
        ctx.queue.fetch_sub(1, Ordering::Relaxed);
        ctx.update_stats();
    });
}

/// Scans `plots` for `scan_id`, queueing each captured plot for processing.
async fn run_scan(
    ctx: &Arc<Ctx>,
    jobs: &mut JoinSet<()>,
    scan_id: &str,
    plots: &[PlotConfig],
    window_end: Option<Timestamp>,
) -> Result<bool, DaemonError> {
    let span = tracing::info_span!("scan", scan_id);
    run_scan_inner(ctx, jobs, scan_id, plots, window_end).instrument(span).await
}

async fn run_scan_inner(
    ctx: &Arc<Ctx>,
    jobs: &mut JoinSet<()>,
    scan_id: &str,
    plots: &[PlotConfig],
    window_end: Option<Timestamp>,
) -> Result<bool, DaemonError> {
    for plot in plots {
        if window_end.is_some_and(|end| ctx.clock.now() >= end) {
            ctx.event(
                "window_closed",
                Severity::Warning,
                format!("scan {scan_id}: night window closed, plot {} not scanned tonight", plot.id),
            );
            continue;
        }
        if ctx.stop.load(Ordering::SeqCst) {
            return Ok(false);
        }
        match scan_plot(ctx, scan_id, plot, window_end).await? {
            Captured::Done(p) => queue_processing(ctx, jobs, *p),
            Captured::Interrupted => return Ok(false),
            Captured::NotDone => {}
        }
    }
    ctx.state(Phase::Idle, None, None, None, 0.0);
    Ok(true)
}

/// Picks up what a previous process left: captures in progress, jobs not processed or not
/// published.
async fn resume(ctx: &Arc<Ctx>, jobs: &mut JoinSet<()>) -> Result<(), DaemonError> {
    let open: Vec<PlotScan> =
        ctx.db(|db| db.plot_scans())?.into_iter().filter(|p| p.status.is_open()).collect();
    for p in open {
        if p.status == ScanStatus::Capturing {
            let Some(plot) = ctx.cfg.plots.iter().find(|c| c.id == p.plot_id).cloned() else {
                let msg = format!("plot {} is no longer configured", p.plot_id);
                ctx.db(|db| db.set_status(&p.scan_id, &p.plot_id, ScanStatus::Failed, Some(&msg)))?;
                continue;
            };
            tracing::info!(scan_id = %p.scan_id, plot = %p.plot_id, "resuming an interrupted capture");
            match scan_plot(ctx, &p.scan_id, &plot, None).await? {
                Captured::Done(p) => queue_processing(ctx, jobs, *p),
                Captured::Interrupted => return Ok(()),
                Captured::NotDone => {}
            }
        } else {
            tracing::info!(scan_id = %p.scan_id, plot = %p.plot_id, status = p.status.as_str(), "resuming processing");
            queue_processing(ctx, jobs, p);
        }
    }
    // A night cut short (plots not started yet) goes on while its window is open; a manual
    // scan cut short goes on with the plots it asked for, within MANUAL_RESUME_WITHIN.
    for run in ctx.db(|db| db.unfinished_runs())? {
        let end = run.window_end.as_deref().and_then(|e| e.parse::<Timestamp>().ok());
        let scan_id = run.scan_id;
        if end.is_some_and(|e| ctx.clock.now() < e) {
            let plots: Vec<PlotConfig> = match &run.plots {
                None => ctx.cfg.plots.clone(),
                Some(ids) => ctx.cfg.plots.iter().filter(|p| ids.contains(&p.id)).cloned().collect(),
            };
            tracing::info!(scan_id, manual = run.manual, plots = plots.len(), "resuming an interrupted run");
            // A manual scan has no night window: the limit only decides whether to resume.
            let window = if run.manual { None } else { end };
            if run_scan(ctx, jobs, &scan_id, &plots, window).await? {
                ctx.db(|db| db.finish_run(&scan_id))?;
            }
        } else {
            if run.manual {
                tracing::warn!(scan_id, "manual scan interrupted too long ago: not resumed");
            }
            ctx.db(|db| db.finish_run(&scan_id))?;
        }
    }
    Ok(())
}

/// The `msg_id` of a scan's recorded event of `kind` (`<rig>:<scan>:<plot>:<kind>`): the
/// same whenever the step is repeated after a crash.
pub(crate) fn scan_event_id(rig: &str, scan_id: &str, plot_id: &str, kind: &str) -> String {
    format!("{rig}:{scan_id}:{plot_id}:{kind}")
}

/// How long after it started a manual scan cut short by a crash or a stop is still resumed
/// at the next start (with the plots it asked for); later it is recorded as finished.
pub const MANUAL_RESUME_WITHIN: Duration = Duration::from_secs(6 * 3600);

/// A new manual scan of `plots`, recorded: its id `YYYYMMDDTHHMMSSZ-m` (UTC), unique in the
/// state database.
fn manual_scan_id(ctx: &Ctx, plots: &[PlotConfig]) -> Result<String, DaemonError> {
    let now = ctx.clock.now();
    let base = now.strftime("%Y%m%dT%H%M%SZ").to_string();
    let resume_until = now
        .checked_add(jiff::SignedDuration::try_from(MANUAL_RESUME_WITHIN).unwrap_or_default())
        .unwrap_or(now)
        .to_string();
    let ids: Vec<String> = plots.iter().map(|p| p.id.clone()).collect();
    for i in 0..1000 {
        let id = if i == 0 { format!("{base}-m") } else { format!("{base}-m{i}") };
        if ctx.db(|db| db.start_run(&id, None, "manual", Some(&resume_until), Some(&ids)))? {
            return Ok(id);
        }
    }
    Err(DaemonError::Failed("cannot allocate a manual scan id".into()))
}

/// Listens for SIGTERM and SIGINT; sets `ctx.stop` and signals `tx`.
fn spawn_signal_handler(stop: Arc<AtomicBool>, tx: watch::Sender<bool>) -> Result<(), DaemonError> {
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = signal(SignalKind::terminate()).map_err(DaemonError::Runtime)?;
    let mut int = signal(SignalKind::interrupt()).map_err(DaemonError::Runtime)?;
    tokio::spawn(async move {
        tokio::select! {
            _ = term.recv() => tracing::info!("SIGTERM: stopping after the frames in flight"),
            _ = int.recv() => tracing::info!("SIGINT: stopping after the frames in flight"),
        }
        stop.store(true, Ordering::SeqCst);
        ops::notify_stopping();
        let _ = tx.send(true);
    });
    Ok(())
}

/// Periodic housekeeping: stats figures, retention, the systemd watchdog.
fn spawn_housekeeping(ctx: Arc<Ctx>) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let watchdog = ops::watchdog_interval();
        let tick = watchdog.map_or(Duration::from_secs(10), |w| (w / 2).min(Duration::from_secs(10)));
        let mut last_retention = None::<tokio::time::Instant>;
        loop {
            tokio::time::sleep(tick).await;
            ctx.update_stats();
            if let Some(w) = watchdog {
                let now = ctx.clock.now().as_second().max(0) as u64;
                let age = now.saturating_sub(ctx.heartbeat.load(Ordering::Relaxed));
                if Duration::from_secs(age) < w {
                    ops::notify_watchdog();
                } else {
                    tracing::error!(age_s = age, "main loop silent: not feeding the systemd watchdog");
                }
            }
            if last_retention.is_none_or(|t| t.elapsed() > Duration::from_secs(3600)) {
                last_retention = Some(tokio::time::Instant::now());
                let c = ctx.clone();
                let _ = tokio::task::spawn_blocking(move || storage::apply_retention(&c)).await;
            }
        }
    })
}

/// Stops: abandons processing still running (it is redone on the next start), publishes the
/// final state and `stopped`.
async fn shutdown(
    ctx: Arc<Ctx>,
    mut jobs: JoinSet<()>,
    housekeeping: tokio::task::JoinHandle<()>,
) -> Result<(), DaemonError> {
    jobs.abort_all();
    while jobs.join_next().await.is_some() {}
    housekeeping.abort();
    let _ = housekeeping.await;
    ctx.state(Phase::Idle, None, None, None, 0.0);
    let ctx = match Arc::try_unwrap(ctx) {
        Ok(c) => c,
        Err(ctx) => {
            // A housekeeping task still holds a reference: give it a moment, then drop out
            // without a clean DISCONNECT (the broker then publishes `offline`).
            tokio::time::sleep(Duration::from_millis(200)).await;
            match Arc::try_unwrap(ctx) {
                Ok(c) => c,
                Err(_) => return Err(DaemonError::Failed("shutdown: daemon context still in use".into())),
            }
        }
    };
    if let Err(e) = ctx.publisher.shutdown().await {
        tracing::warn!(error = %e, "MQTT shutdown incomplete (the broker keeps `offline`)");
    }
    Ok(())
}

/// The daemon until SIGTERM (`wheatd run`), or one scan (`wheatd scan`).
pub async fn run(cfg: Config, mode: Mode, opts: StartOptions) -> Result<Option<ScanReport>, DaemonError> {
    if let Mode::ScanOnce { plot: Some(p) } = &mode {
        if !cfg.plots.iter().any(|c| &c.id == p) {
            let known: Vec<&str> = cfg.plots.iter().map(|p| p.id.as_str()).collect();
            return Err(DaemonError::Usage(format!(
                "--plot {p:?}: no such plot in the config, expected one of {known:?}"
            )));
        }
    }
    let (ctx, mut commands) = open(cfg, opts).await?;
    let (stop_tx, mut stop_rx) = watch::channel(false);
    spawn_signal_handler(ctx.stop.clone(), stop_tx)?;
    let housekeeping = spawn_housekeeping(ctx.clone());
    // Events are best effort (sent only while connected): give the broker a moment before
    // the first scan so that its events are not lost to the connection race. Bounded; the
    // daemon works without a broker too.
    let mut link = ctx.publisher.link();
    if tokio::time::timeout(Duration::from_secs(5), link.wait_for(|l| l.connected)).await.is_err() {
        tracing::warn!(url = %crate::publish::broker::redact_userinfo(&ctx.cfg.mqtt.url), "broker not reachable yet; working offline, summaries wait in the outbox");
    }
    let mut jobs = JoinSet::new();
    ctx.state(Phase::Idle, None, None, None, 0.0);
    ops::notify_ready();
    resume(&ctx, &mut jobs).await?;

    let report = match mode {
        Mode::ScanOnce { plot } => {
            let plots: Vec<PlotConfig> = ctx
                .cfg
                .plots
                .iter()
                .filter(|p| plot.as_ref().is_none_or(|id| &p.id == id))
                .cloned()
                .collect();
            let scan_id = manual_scan_id(&ctx, &plots)?;
            run_scan(&ctx, &mut jobs, &scan_id, &plots, None).await?;
            ctx.db(|db| db.finish_run(&scan_id))?;
            // Wait for processing (or a stop signal), then for the broker to take the summaries.
            loop {
                tokio::select! {
                    j = jobs.join_next() => if j.is_none() { break },
                    _ = stop_rx.changed() => break,
                }
            }
            let mut link = ctx.publisher.link();
            let drained =
                tokio::time::timeout(Duration::from_secs(30), link.wait_for(|l| l.outbox_len == 0)).await;
            if !matches!(drained, Ok(Ok(_))) {
                tracing::warn!("the broker has not acknowledged every summary; they stay in the outbox for the next start");
            }
            let mut plots_out = Vec::new();
            for p in &plots {
                if let Some(s) = ctx.db(|db| db.plot_scan(&scan_id, &p.id))? {
                    let summary =
                        s.summary.as_deref().and_then(|j| PlotSummary::from_json(j.as_bytes()).ok());
                    plots_out.push((p.id.clone(), s.status, summary));
                }
            }
            let timings = lock(&ctx.timings).clone();
            Some(ScanReport { scan_id, plots: plots_out, timings })
        }
        Mode::Run => {
            loop {
                if ctx.stop.load(Ordering::SeqCst) {
                    break;
                }
                ctx.beat();
                let last = ctx.db(|db| db.last_occurrence())?.and_then(|s| s.parse::<Timestamp>().ok());
                let now = ctx.clock.now();
                match ctx.schedule.decide(now, last) {
                    Decision::Run { occurrence, catch_up, window_end } => {
                        let scan_id = schedule::scan_id_for(occurrence);
                        let occ = occurrence.to_string();
                        let trig = if catch_up { "catch-up" } else { "schedule" };
                        ctx.db(|db| {
                            db.start_run(&scan_id, Some(&occ), trig, Some(&window_end.to_string()), None)
                        })?;
                        if catch_up {
                            ctx.event(
                                "catch_up",
                                Severity::Info,
                                format!("run {scan_id} missed at {occ}: catching up"),
                            );
                        }
                        let plots = ctx.cfg.plots.clone();
                        if run_scan(&ctx, &mut jobs, &scan_id, &plots, Some(window_end)).await? {
                            ctx.db(|db| db.finish_run(&scan_id))?;
                        }
                        let c = ctx.clone();
                        let _ = tokio::task::spawn_blocking(move || storage::apply_retention(&c)).await;
                    }
                    Decision::Wait { until } => {
                        let sleep = ctx.clock.sleep_toward(until, Duration::from_secs(5));
                        tokio::select! {
                            _ = sleep => {}
                            _ = stop_rx.changed() => {}
                            cmd = commands.recv() => if let Some(cmd) = cmd {
                                handle_command(&ctx, &mut jobs, cmd).await?;
                            },
                            Some(_) = jobs.join_next(), if !jobs.is_empty() => {}
                        }
                    }
                }
            }
            None
        }
    };
    shutdown(ctx, jobs, housekeeping).await?;
    Ok(report)
}

/// A valid `cmd/scan`: scan now (the plot must exist).
async fn handle_command(ctx: &Arc<Ctx>, jobs: &mut JoinSet<()>, cmd: ScanCommand) -> Result<(), DaemonError> {
    let plots: Vec<PlotConfig> = match &cmd.plot {
        None => ctx.cfg.plots.clone(),
        Some(id) => match ctx.cfg.plots.iter().find(|p| &p.id == id) {
            Some(p) => vec![p.clone()],
            None => {
                ctx.event(
                    crate::publish::payload::kinds::COMMAND_REJECTED,
                    Severity::Warning,
                    format!("cmd/scan: no plot {id:?} in the config"),
                );
                return Ok(());
            }
        },
    };
    let scan_id = manual_scan_id(ctx, &plots)?;
    ctx.event(
        "command_accepted",
        Severity::Info,
        format!("cmd/scan: scan {scan_id} of {} plot(s) now", plots.len()),
    );
    if run_scan(ctx, jobs, &scan_id, &plots, None).await? {
        ctx.db(|db| db.finish_run(&scan_id))?;
    }
    Ok(())
}

/// Builds the runtime and runs [`run`] on it (what `wheatd run` / `wheatd scan` call).
pub fn run_blocking(
    config: &Path,
    mode: Mode,
    mqtt_url: Option<String>,
    processor: Option<Arc<dyn Processor>>,
) -> Result<Option<ScanReport>, DaemonError> {
    let cfg = Config::load(config)?;
    // Unless the caller plugs its own: the one `processing.backend` asks for.
    let processor = processor.unwrap_or_else(|| process::processor_for(&cfg));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("wheatd")
        .build()
        .map_err(DaemonError::Runtime)?;
    let r = rt.block_on(run(cfg, mode, StartOptions::new(mqtt_url, processor)));
    // Processing abandoned at a stop may still run on a blocking thread: do not wait for it.
    rt.shutdown_timeout(Duration::from_millis(500));
    r
}

/// `wheatd run`: the daemon until SIGTERM.
pub fn cli_run(config: &Path, mqtt_url: Option<String>) -> Result<(), DaemonError> {
    run_blocking(config, Mode::Run, mqtt_url, None).map(|_| ())
}

/// `wheatd scan`: one scan now; its report.
pub fn cli_scan(
    config: &Path,
    plot: Option<String>,
    mqtt_url: Option<String>,
) -> Result<ScanReport, DaemonError> {
    run_blocking(config, Mode::ScanOnce { plot }, mqtt_url, None)?
        .ok_or_else(|| DaemonError::Failed("the scan gave no report".into()))
}

impl ScanReport {
    /// One line per plot: its status, and views, heads and `msg_id` of its summary.
    pub fn lines(&self) -> Vec<String> {
        self.plots
            .iter()
            .map(|(plot, status, summary)| match summary {
                Some(s) => format!(
                    "scan {} plot {plot}: {} ({} views, {} heads, msg_id {})",
                    self.scan_id,
                    status.as_str(),
                    s.n_views,
                    s.n_heads,
                    s.msg_id
                ),
                None => format!("scan {} plot {plot}: {}", self.scan_id, status.as_str()),
            })
            .collect()
    }

    /// The report as one document ([`SCAN_REPORT_SCHEMA`]).
    pub fn doc(&self) -> ScanReportDoc {
        ScanReportDoc {
            schema: SCAN_REPORT_SCHEMA.to_string(),
            scan_id: self.scan_id.clone(),
            plots: self
                .plots
                .iter()
                .map(|(plot, status, summary)| PlotOutcome {
                    plot: plot.clone(),
                    status: *status,
                    summary: summary.clone(),
                })
                .collect(),
            failed: self.failed_plots(),
            timings: self
                .timings
                .iter()
                .map(|(stage, seconds)| StageSeconds { stage: stage.clone(), seconds: *seconds })
                .collect(),
        }
    }

    /// The plots that were neither published nor processed.
    pub fn failed_plots(&self) -> Vec<String> {
        self.plots
            .iter()
            .filter(|(_, status, _)| !matches!(status, ScanStatus::Published | ScanStatus::Processed))
            .map(|(plot, _, _)| plot.clone())
            .collect()
    }
}
