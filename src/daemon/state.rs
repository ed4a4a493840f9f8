//! The daemon's durable state: one SQLite database (WAL, `synchronous = FULL`) at
//! `<storage.root>/state/wheatd.sqlite`. The publish outbox is its own database beside it
//! (`state/outbox.sqlite`, owned by `publish`).
//!
//! Tables:
//! - `runs`: one row per started run (scheduled, catch-up or manual); `occurrence` is the
//!   schedule start it belongs to, so a restart inside the window does not start it again.
//! - `plot_scans`: one row per (scan, plot) — the scan state machine and its processing job:
//!   `capturing` → `captured` → `processing` → `processed` (summary stored here) →
//!   `published` (in the outbox); or `failed` / `refused`. `process_attempts` counts starts of
//!   processing.
//! - `positions`: one row per rig position whose frames are all on disk (committed after the
//!   images are written and fsynced), with the capture metadata as JSON.
//! - `cluster_jobs`: one row per Slurm submission of a plot scan (`processing.backend =
//!   "slurm"`): attempt, job id, staged folder and the last state seen, so that a restarted
//!   daemon tracks the job it submitted instead of submitting again.
//!
//! Every state change is one transaction, so a SIGKILL leaves either the old or the new state.

use std::path::{Path, PathBuf};

use rusqlite::{params, Connection, OptionalExtension};
use serde::{Deserialize, Serialize};

use super::DaemonError;

/// Steps from each older schema to the current one (`crate::sqlite::open_migrated`): version 2
/// records which plots a run asked for, so that a manual scan cut short by a crash resumes.
/// Version 3 records the Slurm jobs of plot scans (`cluster_jobs`).
const MIGRATIONS: &[&str] = &["ALTER TABLE runs ADD COLUMN plots TEXT;", CLUSTER_JOBS];

/// The `cluster_jobs` table (a macro, so that `CREATE` can `concat!` it).
macro_rules! cluster_jobs_sql {
    () => {
        "
CREATE TABLE cluster_jobs (
    scan_id      TEXT NOT NULL,
    plot_id      TEXT NOT NULL,
    attempt      INTEGER NOT NULL,
    job_id       TEXT NOT NULL,
    stage        TEXT NOT NULL,
    state        TEXT NOT NULL,
    detail       TEXT,
    submitted_at TEXT NOT NULL,
    updated_at   TEXT NOT NULL,
    PRIMARY KEY (scan_id, plot_id, attempt)
);"
    };
}
const CLUSTER_JOBS: &str = cluster_jobs_sql!();

const CREATE: &str = concat!(
    "
CREATE TABLE runs (
    scan_id     TEXT PRIMARY KEY,
    occurrence  TEXT,
    trigger     TEXT NOT NULL,
    started_at  TEXT NOT NULL,
    window_end  TEXT,
    finished_at TEXT,
    plots       TEXT
);
CREATE TABLE plot_scans (
    scan_id          TEXT NOT NULL,
    plot_id          TEXT NOT NULL,
    status           TEXT NOT NULL,
    dataset          TEXT NOT NULL,
    result           TEXT NOT NULL,
    captured_at      TEXT,
    cameras_missing  TEXT NOT NULL DEFAULT '[]',
    warnings         TEXT NOT NULL DEFAULT '[]',
    error            TEXT,
    summary          TEXT,
    process_attempts INTEGER NOT NULL DEFAULT 0,
    raw_pruned       INTEGER NOT NULL DEFAULT 0,
    created_at       TEXT NOT NULL,
    updated_at       TEXT NOT NULL,
    PRIMARY KEY (scan_id, plot_id)
);
CREATE TABLE positions (
    scan_id     TEXT NOT NULL,
    plot_id     TEXT NOT NULL,
    position    INTEGER NOT NULL,
    captured_at TEXT NOT NULL,
    meta        TEXT NOT NULL,
    PRIMARY KEY (scan_id, plot_id, position)
);
",
    cluster_jobs_sql!()
);

/// One Slurm submission of a plot scan (a row of `cluster_jobs`).
#[derive(Clone, Debug, PartialEq)]
pub struct ClusterJob {
    pub scan_id: String,
    pub plot_id: String,
    /// 1 for the first submission.
    pub attempt: u32,
    pub job_id: String,
    /// The staged folder on the shared file system.
    pub stage: PathBuf,
    /// The last state seen (`PENDING`, `RUNNING`, `COMPLETED`, `FAILED`, `CANCELLED`, ...).
    pub state: String,
    /// Why it ended, when it failed.
    pub detail: Option<String>,
}

/// States after which a cluster job will not change any more (Slurm's terminal states, and
/// `FETCHED` once its result is home).
pub fn cluster_state_is_final(state: &str) -> bool {
    !matches!(state, "PENDING" | "RUNNING" | "COMPLETING")
}

/// Where a plot scan is in its life.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScanStatus {
    Capturing,
    Captured,
    Processing,
    Processed,
    Published,
    Failed,
    Refused,
}

impl ScanStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            ScanStatus::Capturing => "capturing",
            ScanStatus::Captured => "captured",
            ScanStatus::Processing => "processing",
            ScanStatus::Processed => "processed",
            ScanStatus::Published => "published",
            ScanStatus::Failed => "failed",
            ScanStatus::Refused => "refused",
        }
    }

    fn parse(s: &str) -> Option<ScanStatus> {
        [
            ScanStatus::Capturing,
            ScanStatus::Captured,
            ScanStatus::Processing,
            ScanStatus::Processed,
            ScanStatus::Published,
            ScanStatus::Failed,
            ScanStatus::Refused,
        ]
        .into_iter()
        .find(|x| x.as_str() == s)
    }

    /// Work remains (capture, processing or publishing).
    pub fn is_open(self) -> bool {
        matches!(
            self,
            ScanStatus::Capturing | ScanStatus::Captured | ScanStatus::Processing | ScanStatus::Processed
        )
    }
}

/// One row of `plot_scans`.
#[derive(Clone, Debug, PartialEq)]
pub struct PlotScan {
    pub scan_id: String,
    pub plot_id: String,
    pub status: ScanStatus,
    pub dataset: PathBuf,
    pub result: PathBuf,
    /// RFC 3339 UTC time of the first frame.
    pub captured_at: Option<String>,
    pub cameras_missing: Vec<u32>,
    pub warnings: Vec<String>,
    pub error: Option<String>,
    /// The plot summary JSON once processed.
    pub summary: Option<String>,
    pub process_attempts: u32,
    pub raw_pruned: bool,
    pub created_at: String,
}

/// The daemon's state database.
#[derive(Debug)]
pub struct StateDb {
    conn: Connection,
    path: PathBuf,
}

/// Now as RFC 3339 UTC with exactly three fractional digits, so that the text sorts in time order
/// (`ORDER BY created_at`): a variable-length fraction would put `…:00Z` after `…:00.005Z`.
pub fn now_rfc3339() -> String {
    let now = jiff::Timestamp::now().round(jiff::Unit::Millisecond).unwrap_or(jiff::Timestamp::now());
    format!("{now:.3}")
}

/// A run that a previous process started and did not finish ([`StateDb::unfinished_runs`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UnfinishedRun {
    pub scan_id: String,
    /// RFC 3339: after it the run is not resumed (a night's window end; a manual scan's resume
    /// limit).
    pub window_end: Option<String>,
    /// Started by `cmd/scan` or `wheatd scan`, not by the schedule.
    pub manual: bool,
    /// The plot ids it asked for (`None`: every configured plot).
    pub plots: Option<Vec<String>>,
}

impl StateDb {
    /// Opens (creating if needed) the database at `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<StateDb, DaemonError> {
        let path = path.as_ref().to_path_buf();
        let conn =
            crate::sqlite::open_migrated(&path, CREATE, MIGRATIONS, "plot_scans", "a wheatd state database")
                .map_err(|msg| DaemonError::State { path: path.clone(), msg })?;
        Ok(StateDb { conn, path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn err(&self, op: &str, e: rusqlite::Error) -> DaemonError {
        DaemonError::State { path: self.path.clone(), msg: format!("{op}: {e}") }
    }

    /// Records a started run; false if `scan_id` was already recorded. `plots` are the plot
    /// ids it asked for (`None`: every configured plot).
    pub fn start_run(
        &self,
        scan_id: &str,
        occurrence: Option<&str>,
        trigger: &str,
        window_end: Option<&str>,
        plots: Option<&[String]>,
    ) -> Result<bool, DaemonError> {
        let plots = plots.map(|p| serde_json::to_string(p).unwrap_or_default());
        let n = self
            .conn
            .execute(
                "INSERT OR IGNORE INTO runs (scan_id, occurrence, trigger, started_at, window_end, plots)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                params![scan_id, occurrence, trigger, now_rfc3339(), window_end, plots],
            )
            .map_err(|e| self.err("cannot record run", e))?;
        Ok(n > 0)
    }

    /// Marks a run finished.
    pub fn finish_run(&self, scan_id: &str) -> Result<(), DaemonError> {
        self.conn
            .execute("UPDATE runs SET finished_at = ?2 WHERE scan_id = ?1", params![scan_id, now_rfc3339()])
            .map_err(|e| self.err("cannot update run", e))?;
        Ok(())
    }

    /// The latest schedule occurrence a run was started for (RFC 3339).
    pub fn last_occurrence(&self) -> Result<Option<String>, DaemonError> {
        self.conn
            .query_row("SELECT max(occurrence) FROM runs WHERE occurrence IS NOT NULL", [], |r| r.get(0))
            .map_err(|e| self.err("cannot read runs", e))
    }

    /// Runs started but not finished, oldest first.
    pub fn unfinished_runs(&self) -> Result<Vec<UnfinishedRun>, DaemonError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT scan_id, window_end, occurrence IS NULL, plots FROM runs
                 WHERE finished_at IS NULL ORDER BY started_at",
            )
            .map_err(|e| self.err("cannot read runs", e))?;
        let rows = st
            .query_map([], |r| {
                let plots: Option<String> = r.get(3)?;
                Ok(UnfinishedRun {
                    scan_id: r.get(0)?,
                    window_end: r.get(1)?,
                    manual: r.get(2)?,
                    plots: plots.and_then(|p| serde_json::from_str(&p).ok()),
                })
            })
            .map_err(|e| self.err("cannot read runs", e))?
            .collect::<rusqlite::Result<Vec<_>>>()
            .map_err(|e| self.err("cannot read runs", e))?;
        Ok(rows)
    }

    /// Creates the row of a new plot scan in `capturing` (no-op if it exists).
    pub fn create_plot_scan(
        &self,
        scan_id: &str,
        plot_id: &str,
        dataset: &Path,
        result: &Path,
    ) -> Result<(), DaemonError> {
        let now = now_rfc3339();
        self.conn
            .execute(
                "INSERT OR IGNORE INTO plot_scans (scan_id, plot_id, status, dataset, result, created_at, updated_at)
                 VALUES (?1, ?2, 'capturing', ?3, ?4, ?5, ?5)",
                params![scan_id, plot_id, dataset.to_string_lossy(), result.to_string_lossy(), now],
            )
            .map_err(|e| self.err("cannot create plot scan", e))?;
        Ok(())
    }

    /// Sets the status (and optionally the error) of a plot scan.
    pub fn set_status(
        &self,
        scan_id: &str,
        plot_id: &str,
        status: ScanStatus,
        error: Option<&str>,
    ) -> Result<(), DaemonError> {
        self.conn
            .execute(
                "UPDATE plot_scans SET status = ?3, error = coalesce(?4, error), updated_at = ?5
                 WHERE scan_id = ?1 AND plot_id = ?2",
                params![scan_id, plot_id, status.as_str(), error, now_rfc3339()],
            )
            .map_err(|e| self.err("cannot update plot scan", e))?;
        Ok(())
    }

    /// Capture finished: first-frame time, missing cameras, warnings; status `captured`.
    pub fn set_captured(
        &self,
        scan_id: &str,
        plot_id: &str,
        captured_at: &str,
        cameras_missing: &[u32],
        warnings: &[String],
    ) -> Result<(), DaemonError> {
        let missing = serde_json::to_string(cameras_missing).unwrap_or_else(|_| "[]".into());
        let warnings = serde_json::to_string(warnings).unwrap_or_else(|_| "[]".into());
        self.conn
            .execute(
                "UPDATE plot_scans SET status = 'captured', captured_at = ?3, cameras_missing = ?4,
                     warnings = ?5, updated_at = ?6 WHERE scan_id = ?1 AND plot_id = ?2",
                params![scan_id, plot_id, captured_at, missing, warnings, now_rfc3339()],
            )
            .map_err(|e| self.err("cannot update plot scan", e))?;
        Ok(())
    }

    /// Processing starts: status `processing`, one more attempt.
    pub fn start_processing(&self, scan_id: &str, plot_id: &str) -> Result<(), DaemonError> {
        self.conn
            .execute(
                "UPDATE plot_scans SET status = 'processing', process_attempts = process_attempts + 1,
                     updated_at = ?3 WHERE scan_id = ?1 AND plot_id = ?2",
                params![scan_id, plot_id, now_rfc3339()],
            )
            .map_err(|e| self.err("cannot update plot scan", e))?;
        Ok(())
    }

    /// Processing done: the summary JSON is stored; status `processed`.
    pub fn set_processed(&self, scan_id: &str, plot_id: &str, summary_json: &str) -> Result<(), DaemonError> {
        self.conn
            .execute(
                "UPDATE plot_scans SET status = 'processed', summary = ?3, updated_at = ?4
                 WHERE scan_id = ?1 AND plot_id = ?2",
                params![scan_id, plot_id, summary_json, now_rfc3339()],
            )
            .map_err(|e| self.err("cannot update plot scan", e))?;
        Ok(())
    }

    /// Raw images of a plot scan were deleted by the retention policy.
    pub fn set_raw_pruned(&self, scan_id: &str, plot_id: &str) -> Result<(), DaemonError> {
        self.conn
            .execute(
                "UPDATE plot_scans SET raw_pruned = 1, updated_at = ?3 WHERE scan_id = ?1 AND plot_id = ?2",
                params![scan_id, plot_id, now_rfc3339()],
            )
            .map_err(|e| self.err("cannot update plot scan", e))?;
        Ok(())
    }

    fn row(r: &rusqlite::Row<'_>) -> rusqlite::Result<(PlotScan, String, String, String)> {
        let status: String = r.get(2)?;
        Ok((
            PlotScan {
                scan_id: r.get(0)?,
                plot_id: r.get(1)?,
                status: ScanStatus::Failed,
                dataset: PathBuf::from(r.get::<_, String>(3)?),
                result: PathBuf::from(r.get::<_, String>(4)?),
                captured_at: r.get(5)?,
                cameras_missing: Vec::new(),
                warnings: Vec::new(),
                error: r.get(8)?,
                summary: r.get(9)?,
                process_attempts: r.get(10)?,
                raw_pruned: r.get::<_, i64>(11)? != 0,
                created_at: r.get(12)?,
            },
            status,
            r.get(6)?,
            r.get(7)?,
        ))
    }

    fn finish_row(
        &self,
        (mut p, status, missing, warnings): (PlotScan, String, String, String),
    ) -> Result<PlotScan, DaemonError> {
        let bad = |what: &str, v: &str| DaemonError::State {
            path: self.path.clone(),
            msg: format!("plot scan {}/{}: unreadable {what} {v:?}", p.scan_id, p.plot_id),
        };
        p.status = ScanStatus::parse(&status).ok_or_else(|| bad("status", &status))?;
        p.cameras_missing = serde_json::from_str(&missing).map_err(|_| bad("cameras_missing", &missing))?;
        p.warnings = serde_json::from_str(&warnings).map_err(|_| bad("warnings", &warnings))?;
        Ok(p)
    }

    const COLUMNS: &'static str =
        "scan_id, plot_id, status, dataset, result, captured_at, cameras_missing, warnings,
        error, summary, process_attempts, raw_pruned, created_at";

    /// One plot scan.
    pub fn plot_scan(&self, scan_id: &str, plot_id: &str) -> Result<Option<PlotScan>, DaemonError> {
        let sql = format!("SELECT {} FROM plot_scans WHERE scan_id = ?1 AND plot_id = ?2", Self::COLUMNS);
        let raw = self
            .conn
            .query_row(&sql, params![scan_id, plot_id], Self::row)
            .optional()
            .map_err(|e| self.err("cannot read plot scan", e))?;
        raw.map(|r| self.finish_row(r)).transpose()
    }

    /// Every plot scan, oldest first.
    pub fn plot_scans(&self) -> Result<Vec<PlotScan>, DaemonError> {
        let sql = format!("SELECT {} FROM plot_scans ORDER BY created_at, scan_id, plot_id", Self::COLUMNS);
        let mut st = self.conn.prepare(&sql).map_err(|e| self.err("cannot read plot scans", e))?;
        let rows = st
            .query_map([], Self::row)
            .map_err(|e| self.err("cannot read plot scans", e))?
            .collect::<rusqlite::Result<Vec<_>>>()
            .map_err(|e| self.err("cannot read plot scans", e))?;
        rows.into_iter().map(|r| self.finish_row(r)).collect()
    }

    /// Runs started before `scan_id` (all runs if it is not recorded).
    pub fn runs_before(&self, scan_id: &str) -> Result<u32, DaemonError> {
        self.conn
            .query_row(
                "SELECT count(*) FROM runs WHERE started_at < coalesce((SELECT started_at FROM runs WHERE scan_id = ?1), '9999')
                 OR (started_at = (SELECT started_at FROM runs WHERE scan_id = ?1) AND scan_id < ?1)",
                params![scan_id],
                |r| r.get(0),
            )
            .map_err(|e| self.err("cannot read runs", e))
    }

    /// The plot ids with at least one plot scan, sorted.
    pub fn scanned_plots(&self) -> Result<Vec<String>, DaemonError> {
        let mut st = self
            .conn
            .prepare("SELECT DISTINCT plot_id FROM plot_scans ORDER BY plot_id")
            .map_err(|e| self.err("cannot read plot scans", e))?;
        let rows = st
            .query_map([], |r| r.get(0))
            .map_err(|e| self.err("cannot read plot scans", e))?
            .collect::<rusqlite::Result<Vec<String>>>()
            .map_err(|e| self.err("cannot read plot scans", e))?;
        Ok(rows)
    }

    /// The nights of `plot_id`'s season (`wheatd season`, the `season` topic): every run that
    /// asked for the plot, from the one that first scanned it on, with its summary or the
    /// reason it has none. Runs still in progress for the plot (capturing, processing, or
    /// not reached yet in a run that has not finished) are left out: they are not a night yet.
    /// Records a submission, or a new state of one (same scan, plot and attempt).
    pub fn save_cluster_job(&self, j: &ClusterJob) -> Result<(), DaemonError> {
        let now = now_rfc3339();
        self.conn
            .execute(
                "INSERT INTO cluster_jobs (scan_id, plot_id, attempt, job_id, stage, state, detail, submitted_at, updated_at)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?8)
                 ON CONFLICT (scan_id, plot_id, attempt) DO UPDATE SET
                     job_id = excluded.job_id, state = excluded.state, detail = excluded.detail,
                     updated_at = excluded.updated_at",
                params![
                    j.scan_id,
                    j.plot_id,
                    j.attempt,
                    j.job_id,
                    j.stage.to_string_lossy(),
                    j.state,
                    j.detail,
                    now
                ],
            )
            .map_err(|e| self.err("cannot record cluster job", e))?;
        Ok(())
    }

    /// Every submission of a plot scan, first attempt first.
    pub fn cluster_jobs(&self, scan_id: &str, plot_id: &str) -> Result<Vec<ClusterJob>, DaemonError> {
        let mut stmt = self
            .conn
            .prepare(
                "SELECT scan_id, plot_id, attempt, job_id, stage, state, detail FROM cluster_jobs
                 WHERE scan_id = ?1 AND plot_id = ?2 ORDER BY attempt",
            )
            .map_err(|e| self.err("cannot read cluster jobs", e))?;
        let rows = stmt
            .query_map(params![scan_id, plot_id], |r| {
                Ok(ClusterJob {
                    scan_id: r.get(0)?,
                    plot_id: r.get(1)?,
                    attempt: r.get(2)?,
                    job_id: r.get(3)?,
                    stage: PathBuf::from(r.get::<_, String>(4)?),
                    state: r.get(5)?,
                    detail: r.get(6)?,
                })
            })
            .map_err(|e| self.err("cannot read cluster jobs", e))?;
        rows.collect::<Result<Vec<_>, _>>().map_err(|e| self.err("cannot read cluster jobs", e))
    }

    pub fn season_nights(
        &self,
        plot_id: &str,
    ) -> Result<Vec<crate::pipeline::season::NightInput>, DaemonError> {
        use crate::pipeline::season::{NightInput, NightResult};
        let first: Option<String> = self
            .conn
            .query_row(
                "SELECT min(r.started_at) FROM runs r JOIN plot_scans p ON p.scan_id = r.scan_id WHERE p.plot_id = ?1",
                params![plot_id],
                |r| r.get(0),
            )
            .map_err(|e| self.err("cannot read runs", e))?;
        let Some(first) = first else { return Ok(Vec::new()) };
        let mut st = self
            .conn
            .prepare(
                "SELECT r.scan_id, r.trigger, r.started_at, r.finished_at IS NOT NULL, r.plots,
                        p.status, p.error, p.summary
                 FROM runs r LEFT JOIN plot_scans p ON p.scan_id = r.scan_id AND p.plot_id = ?1
                 WHERE r.started_at >= ?2 ORDER BY r.started_at, r.scan_id",
            )
            .map_err(|e| self.err("cannot read runs", e))?;
        type Raw =
            (String, String, String, bool, Option<String>, Option<String>, Option<String>, Option<String>);
        let rows = st
            .query_map(params![plot_id, first], |r| {
                Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?, r.get(5)?, r.get(6)?, r.get(7)?))
            })
            .map_err(|e| self.err("cannot read runs", e))?
            .collect::<rusqlite::Result<Vec<Raw>>>()
            .map_err(|e| self.err("cannot read runs", e))?;
        let mut out = Vec::new();
        for (scan_id, trigger, started_at, finished, plots, status, error, summary) in rows {
            let asked = match plots.as_deref().map(serde_json::from_str::<Vec<String>>) {
                None => true,
                Some(Ok(p)) => p.iter().any(|p| p == plot_id),
                Some(Err(_)) => true,
            };
            if !asked {
                continue;
            }
            let started_at =
                time::OffsetDateTime::parse(&started_at, &time::format_description::well_known::Rfc3339)
                    .map_err(|e| DaemonError::State {
                        path: self.path.clone(),
                        msg: format!("run {scan_id}: started_at {started_at:?}: {e}"),
                    })?;
            let status = status.as_deref().and_then(ScanStatus::parse);
            let result =
                match (status, summary) {
                    (Some(ScanStatus::Processed | ScanStatus::Published), Some(json)) => {
                        match crate::publish::PlotSummary::from_json(json.as_bytes()) {
                            Ok(s) => NightResult::Measured(Box::new(s)),
                            Err(e) => NightResult::Skipped(format!("its stored summary is unreadable: {e}")),
                        }
                    }
                    (Some(s @ (ScanStatus::Failed | ScanStatus::Refused)), _) => NightResult::Skipped(
                        format!("{}: {}", s.as_str(), error.unwrap_or_else(|| "no reason recorded".into())),
                    ),
                    (Some(_), _) => continue,
                    (None, _) if !finished => continue,
                    (None, _) => NightResult::Skipped(
                        "not scanned (the night window closed or the run was cut short)".into(),
                    ),
                };
            out.push(NightInput { scan_id, started_at, trigger, result });
        }
        Ok(out)
    }

    /// Commits a captured position (its frames are on disk).
    pub fn commit_position<T: Serialize>(
        &self,
        scan_id: &str,
        plot_id: &str,
        position: u32,
        captured_at: &str,
        meta: &T,
    ) -> Result<(), DaemonError> {
        let meta = serde_json::to_string(meta).map_err(|e| DaemonError::State {
            path: self.path.clone(),
            msg: format!("cannot encode position metadata: {e}"),
        })?;
        self.conn
            .execute(
                "INSERT OR REPLACE INTO positions (scan_id, plot_id, position, captured_at, meta)
                 VALUES (?1, ?2, ?3, ?4, ?5)",
                params![scan_id, plot_id, position, captured_at, meta],
            )
            .map_err(|e| self.err("cannot commit position", e))?;
        Ok(())
    }

    /// The committed positions of a plot scan: (position, metadata JSON), in order.
    /// The metadata of `position` of `plot_id` in the `limit` latest other scans than
    /// `scan_id`, newest first (the quality gate's own focus references).
    pub fn recent_positions(
        &self,
        plot_id: &str,
        position: u32,
        scan_id: &str,
        limit: u32,
    ) -> Result<Vec<String>, DaemonError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT meta FROM positions WHERE plot_id = ?1 AND position = ?2 AND scan_id != ?3
                 ORDER BY captured_at DESC LIMIT ?4",
            )
            .map_err(|e| self.err("cannot read positions", e))?;
        let rows = st
            .query_map(params![plot_id, position, scan_id, limit], |r| r.get(0))
            .map_err(|e| self.err("cannot read positions", e))?
            .collect::<rusqlite::Result<Vec<String>>>()
            .map_err(|e| self.err("cannot read positions", e))?;
        Ok(rows)
    }

    pub fn positions(&self, scan_id: &str, plot_id: &str) -> Result<Vec<(u32, String)>, DaemonError> {
        let mut st = self
            .conn
            .prepare(
                "SELECT position, meta FROM positions WHERE scan_id = ?1 AND plot_id = ?2 ORDER BY position",
            )
            .map_err(|e| self.err("cannot read positions", e))?;
        let rows = st
            .query_map(params![scan_id, plot_id], |r| Ok((r.get(0)?, r.get(1)?)))
            .map_err(|e| self.err("cannot read positions", e))?
            .collect::<rusqlite::Result<Vec<_>>>()
            .map_err(|e| self.err("cannot read positions", e))?;
        Ok(rows)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Guards the sort order of stored timestamps (a flaky retention test found it).
    #[test]
    fn timestamps_have_a_fixed_width_so_text_order_is_time_order() {
        let a = now_rfc3339();
        assert_eq!(a.len(), "2026-12-13T15:10:00.000Z".len(), "{a}");
        assert!(a.ends_with('Z') && a.as_bytes()[19] == b'.', "{a}");
        let t: jiff::Timestamp = a.parse().unwrap();
        assert_eq!(format!("{t:.3}"), a);
    }

    /// Guards the schema change of version 3: a version 2 file (no `cluster_jobs`) opens, keeps
    /// its rows, and records cluster jobs afterwards.
    #[test]
    fn version_2_state_gains_cluster_jobs() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("wheatd.sqlite");
        let v2 = CREATE.replace(CLUSTER_JOBS, "");
        assert!(!v2.contains("cluster_jobs"));
        let c = rusqlite::Connection::open(&path).unwrap();
        c.execute_batch(&format!("{v2} PRAGMA user_version = 2;")).unwrap();
        c.execute(
            "INSERT INTO runs (scan_id, occurrence, trigger, started_at, window_end) VALUES ('old', 'o', 'schedule', '2000-01-01T00:00:00.000Z', 'w')",
            [],
        )
        .unwrap();
        drop(c);
        let db = StateDb::open(&path).unwrap();
        assert_eq!(db.runs_before("zzz").unwrap(), 1, "the old run is kept");
        let mut j = ClusterJob {
            scan_id: "s".into(),
            plot_id: "p".into(),
            attempt: 1,
            job_id: "17".into(),
            stage: "/shared/r/s/p".into(),
            state: "PENDING".into(),
            detail: None,
        };
        db.save_cluster_job(&j).unwrap();
        j.state = "CANCELLED".into();
        j.detail = Some("CANCELLED".into());
        db.save_cluster_job(&j).unwrap();
        let second = ClusterJob {
            attempt: 2,
            job_id: "18".into(),
            state: "RUNNING".into(),
            detail: None,
            ..j.clone()
        };
        db.save_cluster_job(&second).unwrap();
        assert_eq!(db.cluster_jobs("s", "p").unwrap(), [j, second]);
        assert!(cluster_state_is_final("CANCELLED") && cluster_state_is_final("FETCHED"));
        assert!(!cluster_state_is_final("RUNNING") && !cluster_state_is_final("PENDING"));
    }

    /// Guards the schema change of version 2: a state file written by version 1 (no
    /// `runs.plots`) opens, keeps its rows, and its unfinished runs mean every plot.
    #[test]
    fn version_1_state_is_migrated_and_manual_runs_keep_their_plots() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("wheatd.sqlite");
        let v1 = CREATE.replace(CLUSTER_JOBS, "").replace(",\n    plots       TEXT\n", "\n");
        assert!(!v1.contains("plots") && !v1.contains("cluster_jobs"), "{v1}");
        let c = rusqlite::Connection::open(&path).unwrap();
        c.execute_batch(&format!("{v1} PRAGMA user_version = 1;")).unwrap();
        c.execute(
            "INSERT INTO runs (scan_id, occurrence, trigger, started_at, window_end) VALUES ('old', 'o', 'schedule', '2000-01-01T00:00:00.000Z', 'w')",
            [],
        )
        .unwrap();
        drop(c);
        let db = StateDb::open(&path).unwrap();
        let plots = ["plot_2".to_string()];
        assert!(db.start_run("m", None, "manual", Some("z"), Some(&plots)).unwrap());
        let runs = db.unfinished_runs().unwrap();
        assert_eq!(
            runs,
            [
                UnfinishedRun {
                    scan_id: "old".into(),
                    window_end: Some("w".into()),
                    manual: false,
                    plots: None
                },
                UnfinishedRun {
                    scan_id: "m".into(),
                    window_end: Some("z".into()),
                    manual: true,
                    plots: Some(vec!["plot_2".into()])
                },
            ]
        );
        db.finish_run("m").unwrap();
        assert_eq!(db.unfinished_runs().unwrap().len(), 1);
    }

    #[test]
    fn recent_positions_are_the_latest_other_scans_of_the_plot_and_position() {
        let dir = tempfile::tempdir().unwrap();
        let db = StateDb::open(dir.path().join("state/wheatd.sqlite")).unwrap();
        for (scan, plot, pos, at) in [
            ("s1", "p1", 1, "2026-06-10T01:00:00.000Z"),
            ("s2", "p1", 1, "2026-06-11T01:00:00.000Z"),
            ("s3", "p1", 1, "2026-06-12T01:00:00.000Z"),
            ("s3", "p1", 2, "2026-06-12T01:01:00.000Z"),
            ("s3", "p2", 1, "2026-06-12T01:02:00.000Z"),
            ("now", "p1", 1, "2026-06-13T01:00:00.000Z"),
        ] {
            db.commit_position(scan, plot, pos, at, &serde_json::json!({ "scan": scan })).unwrap();
        }
        let got = db.recent_positions("p1", 1, "now", 2).unwrap();
        assert_eq!(got, [r#"{"scan":"s3"}"#, r#"{"scan":"s2"}"#], "newest first, the current scan left out");
        assert_eq!(db.recent_positions("p1", 3, "now", 5).unwrap().len(), 0);
    }

    #[test]
    fn plot_scan_life_cycle_survives_reopening() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state/wheatd.sqlite");
        {
            let db = StateDb::open(&path).unwrap();
            assert!(db.start_run("s1", Some("2026-06-12T20:00:00Z"), "schedule", None, None).unwrap());
            assert!(
                !db.start_run("s1", Some("2026-06-12T20:00:00Z"), "schedule", None, None).unwrap(),
                "once"
            );
            db.create_plot_scan("s1", "p1", Path::new("/d"), Path::new("/r")).unwrap();
            db.commit_position("s1", "p1", 1, "t1", &serde_json::json!({"frames": 12})).unwrap();
            db.commit_position("s1", "p1", 1, "t1", &serde_json::json!({"frames": 12})).unwrap();
        }
        let db = StateDb::open(&path).unwrap();
        assert_eq!(db.last_occurrence().unwrap().as_deref(), Some("2026-06-12T20:00:00Z"));
        let p = db.plot_scan("s1", "p1").unwrap().unwrap();
        assert_eq!(p.status, ScanStatus::Capturing);
        assert_eq!(db.positions("s1", "p1").unwrap(), vec![(1, "{\"frames\":12}".to_string())], "once");
        db.set_captured("s1", "p1", "t0", &[7], &["camera 7 lost".into()]).unwrap();
        db.start_processing("s1", "p1").unwrap();
        db.set_processed("s1", "p1", "{}").unwrap();
        let p = db.plot_scan("s1", "p1").unwrap().unwrap();
        assert_eq!(
            (p.status, p.cameras_missing.as_slice(), p.process_attempts, p.summary.as_deref()),
            (ScanStatus::Processed, &[7][..], 1, Some("{}"))
        );
        assert!(p.status.is_open());
        db.set_status("s1", "p1", ScanStatus::Published, None).unwrap();
        assert!(!db.plot_scans().unwrap()[0].status.is_open());
        let mode: String = db.conn.pragma_query_value(None, "journal_mode", |r| r.get(0)).unwrap();
        assert_eq!(mode, "wal");
    }

    #[test]
    fn not_a_database_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("wheatd.sqlite");
        std::fs::write(&path, "plain text that is long enough to be read as a header by sqlite").unwrap();
        let e = StateDb::open(&path).unwrap_err().to_string();
        assert!(e.contains(&path.display().to_string()), "{e}");
    }
}
