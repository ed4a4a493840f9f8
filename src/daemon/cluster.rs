//! `processing.backend = "slurm"`: each captured plot is processed by a Slurm job.
//!
//! A plot scan's life on the cluster ([`SlurmProcessor::process`]):
//! 1. the dataset is staged to `<shared_dir>/<rig>/<scan>/<plot>/dataset` with its SHA-256
//!    manifest (atomic; the raw frames the gate rejected stay home), beside `job.json` (the
//!    scan's ids, capture time, missing cameras, rejected frames, warnings), `pipeline.toml`
//!    (the config's `[pipeline]` table and rig id, nothing else — no credentials travel) and
//!    `job.sh`;
//! 2. `sbatch job.sh`; the job id and each state seen go into the state database
//!    (`cluster_jobs`), so a restarted daemon tracks the job it submitted;
//! 3. the job checks the manifest, runs `wheatd process --job job.json`, and renames
//!    `result/` + `result.sha256` into place;
//! 4. `COMPLETED` and a result whose manifest verifies: it is copied home (verified again,
//!    renamed over the result folder) and its `summary.json` is the night's summary, published
//!    through the same outbox as a local one;
//! 5. a job that failed, was cancelled, timed out or vanished is submitted again, at most
//!    `max_attempts` times in all (a `cluster_job_failed` event each time), then the plot
//!    fails with `scan_failed`;
//! 6. while Slurm cannot be reached the job waits; after `fallback_after_s` of it the local
//!    backend processes the plot (`cluster_unreachable` event).

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::cluster::{stage, JobState, Slurm, SlurmConfig, SlurmError};
use crate::config::Config;
use crate::pipeline::job::{JobFile, JOB_SCHEMA};
use crate::publish::{PlotSummary, Severity};

use super::process::{JobHost, ProcessDone, ProcessJob, Processor};
use super::state::{cluster_state_is_final, ClusterJob, StateDb};

/// Event kinds of the cluster backend (best effort, like `retry`).
pub mod kinds {
    pub const SUBMITTED: &str = "cluster_job_submitted";
    pub const FAILED: &str = "cluster_job_failed";
    pub const UNREACHABLE: &str = "cluster_unreachable";
}

/// How long the cluster has been out of reach, on any clock: `observe` each command's outcome
/// with the time in seconds; [`Reachability::give_up`] once it has been unreachable for
/// `after_s` without a success in between. Shared by every job of the processor.
#[derive(Clone, Debug, Default)]
pub struct Reachability {
    since: Option<f64>,
}

impl Reachability {
    /// Records a command's outcome at `now_s`.
    pub fn observe(&mut self, reachable: bool, now_s: f64) {
        if reachable {
            self.since = None;
        } else if self.since.is_none() {
            self.since = Some(now_s);
        }
    }

    /// Unreachable for at least `after_s` at `now_s`.
    pub fn give_up(&self, now_s: f64, after_s: f64) -> bool {
        self.since.is_some_and(|t| now_s - t >= after_s)
    }

    /// Seconds unreachable so far.
    pub fn for_s(&self, now_s: f64) -> f64 {
        self.since.map_or(0.0, |t| now_s - t)
    }
}

/// The staged folder of a plot scan: `<shared_dir>/<rig>/<scan>/<plot>`.
pub fn stage_dir(cfg: &SlurmConfig, rig_id: &str, scan_id: &str, plot_id: &str) -> PathBuf {
    cfg.shared_dir.join(rig_id).join(scan_id).join(plot_id)
}

/// The `wheatd` the nodes run: `processing.slurm.wheatd`, else this executable.
pub fn wheatd_path(cfg: &SlurmConfig) -> PathBuf {
    cfg.wheatd.clone().unwrap_or_else(|| std::env::current_exe().unwrap_or_else(|_| PathBuf::from("wheatd")))
}

/// `pipeline.toml` of a job: the rig id and the config's `[pipeline]` table (no other section).
pub fn pipeline_toml(cfg: &Config) -> String {
    let mut t = format!("[rig]\nid = {}\n\n", toml::Value::String(cfg.rig.id.clone()));
    t += if cfg.pipeline_toml.is_empty() { "[pipeline]\n" } else { &cfg.pipeline_toml };
    t
}

/// Writes everything a job needs beside its staged dataset, and the script; returns the script.
pub(super) fn write_stage_files(
    cfg: &Config,
    s: &SlurmConfig,
    job: &ProcessJob,
    dir: &Path,
) -> Result<PathBuf, String> {
    use crate::store::atomic::{write_json, write_text};
    stage::stage(&job.dataset, dir, "dataset", &["rejected"]).map_err(|e| format!("staging: {e}"))?;
    let file = JobFile {
        schema: JOB_SCHEMA.into(),
        rig_id: job.rig_id.clone(),
        scan_id: job.scan_id.clone(),
        plot_id: job.plot_id.clone(),
        captured_at: job.captured_at,
        cameras_missing: job.cameras_missing.clone(),
        frames_rejected: job.frames_rejected.clone(),
        warnings: job.warnings.clone(),
        result_version: job.result_version.clone(),
    };
    write_json(dir.join("job.json"), &file).map_err(|e| format!("staging: {e}"))?;
    write_text(dir.join("pipeline.toml"), &pipeline_toml(cfg)).map_err(|e| format!("staging: {e}"))?;
    let script = dir.join("job.sh");
    let name = format!("wheat3dgs-{}", job.plot_id);
    write_text(&script, &crate::cluster::script::plot_script(s, &wheatd_path(s), dir, &name))
        .map_err(|e| format!("staging: {e}"))?;
    Ok(script)
}

/// The last non-empty line of a job's output file `dir/slurm-<job_id>.out` (what a failure
/// says), if any; an array task's `job_id` is `<array>_<task>`.
pub(super) fn last_output_line(dir: &Path, job_id: &str) -> Option<String> {
    let text = std::fs::read_to_string(dir.join(format!("slurm-{job_id}.out"))).ok()?;
    text.lines().rev().map(str::trim).find(|l| !l.is_empty()).map(crate::text::escape_controls)
}

/// Takes a finished job's result home: verified, renamed over `job.result`, its summary read
/// and checked to be this scan's and plot's.
pub(super) fn fetch_result(dir: &Path, job: &ProcessJob) -> Result<PlotSummary, String> {
    stage::fetch(dir, "result", &job.result).map_err(|e| format!("result: {e}"))?;
    let s = PlotSummary::read(job.result.join("summary.json")).map_err(|e| format!("result: {e}"))?;
    if s.scan_id != job.scan_id || s.plot_id != job.plot_id {
        return Err(format!(
            "result: summary.json is of {}/{}, expected {}/{}",
            s.scan_id, s.plot_id, job.scan_id, job.plot_id
        ));
    }
    Ok(s)
}

/// The cluster backend: a [`Processor`] that runs each plot as a Slurm job, and `local` when
/// the cluster stays unreachable.
pub struct SlurmProcessor {
    cfg: SlurmConfig,
    slurm: Slurm,
    local: std::sync::Arc<dyn Processor>,
    reach: Mutex<Reachability>,
    epoch: Instant,
}

impl SlurmProcessor {
    pub fn new(cfg: SlurmConfig, local: std::sync::Arc<dyn Processor>) -> SlurmProcessor {
        let slurm = Slurm::new(cfg.command_prefix.clone(), Duration::from_secs_f64(cfg.command_timeout_s));
        SlurmProcessor {
            cfg,
            slurm,
            local,
            reach: Mutex::new(Reachability::default()),
            epoch: Instant::now(),
        }
    }

    fn now_s(&self) -> f64 {
        self.epoch.elapsed().as_secs_f64()
    }

    /// Records a command's outcome; true when the local backend should take over.
    fn observe<T>(&self, r: &Result<T, SlurmError>) -> bool {
        let now = self.now_s();
        let mut reach = self.reach.lock().unwrap_or_else(|e| e.into_inner());
        let unreachable = matches!(r, Err(SlurmError::Unreachable(_)));
        reach.observe(!unreachable, now);
        reach.give_up(now, self.cfg.fallback_after_s)
    }

    fn unreachable_for(&self) -> f64 {
        self.reach.lock().unwrap_or_else(|e| e.into_inner()).for_s(self.now_s())
    }

    fn sleep(&self) {
        std::thread::sleep(Duration::from_secs_f64(self.cfg.poll_interval_s));
    }

    fn fall_back(
        &self,
        cfg: &Config,
        job: &ProcessJob,
        host: &JobHost,
        why: &str,
    ) -> Result<ProcessDone, String> {
        host.event(
            kinds::UNREACHABLE,
            Severity::Warning,
            format!(
                "cluster unreachable for {:.0} s ({why}): plot {} of scan {} is processed here",
                self.unreachable_for(),
                job.plot_id,
                job.scan_id
            ),
        );
        let mut done = self.local.process(cfg, job, host)?;
        done.summary.warnings.push(format!("processed locally: the Slurm cluster was unreachable ({why})"));
        crate::store::atomic::write_json(job.result.join("summary.json"), &done.summary)
            .map_err(|e| e.to_string())?;
        Ok(done)
    }
}

impl Processor for SlurmProcessor {
    fn process(&self, cfg: &Config, job: &ProcessJob, host: &JobHost) -> Result<ProcessDone, String> {
        let t0 = Instant::now();
        let dir = stage_dir(&self.cfg, &job.rig_id, &job.scan_id, &job.plot_id);
        let db = StateDb::open(&host.db_path).map_err(|e| e.to_string())?;
        let record = |j: &ClusterJob| {
            if let Err(e) = db.save_cluster_job(j) {
                tracing::warn!(error = %e, "cluster job state not recorded");
            }
        };
        let previous = db.cluster_jobs(&job.scan_id, &job.plot_id).map_err(|e| e.to_string())?;
        let mut attempts = previous.last().map_or(0, |j| j.attempt);
        // A job submitted before a restart is tracked, not submitted again.
        let mut current: Option<ClusterJob> =
            previous.into_iter().last().filter(|j| !cluster_state_is_final(&j.state));
        if let Some(j) = &current {
            tracing::info!(job_id = %j.job_id, attempt = j.attempt, "tracking the cluster job submitted before the restart");
        }
        let mut last_failure = String::new();
        loop {
            let mut cj = match current.take() {
                Some(j) => j,
                None => {
                    if attempts >= self.cfg.max_attempts {
                        return Err(format!(
                            "cluster job failed {attempts} time(s), the last: {last_failure}"
                        ));
                    }
                    let script = write_stage_files(cfg, &self.cfg, job, &dir)?;
                    let r = self.slurm.submit(&script, &[]);
                    if self.observe(&r) {
                        return self.fall_back(
                            cfg,
                            job,
                            host,
                            &r.err().map(|e| e.to_string()).unwrap_or_default(),
                        );
                    }
                    match r {
                        Err(SlurmError::Unreachable(e)) => {
                            tracing::warn!(error = %e, "cannot submit yet");
                            self.sleep();
                            continue;
                        }
                        Err(e @ SlurmError::Refused(_)) => return Err(e.to_string()),
                        Ok(id) => {
                            attempts += 1;
                            let cj = ClusterJob {
                                scan_id: job.scan_id.clone(),
                                plot_id: job.plot_id.clone(),
                                attempt: attempts,
                                job_id: id,
                                stage: dir.clone(),
                                state: "PENDING".into(),
                                detail: None,
                            };
                            record(&cj);
                            host.event(
                                kinds::SUBMITTED,
                                Severity::Info,
                                format!(
                                    "plot {} of scan {}: Slurm job {} submitted (attempt {}/{})",
                                    job.plot_id, job.scan_id, cj.job_id, attempts, self.cfg.max_attempts
                                ),
                            );
                            cj
                        }
                    }
                }
            };
            // Track it until it ends.
            let state = loop {
                let r = self.slurm.state(&cj.job_id);
                if self.observe(&r) {
                    // The job may still run; it is left to the cluster, its result unused.
                    return self.fall_back(
                        cfg,
                        job,
                        host,
                        &r.err().map(|e| e.to_string()).unwrap_or_default(),
                    );
                }
                match r {
                    Ok(s) if s.is_terminal() => break s,
                    Ok(s) => {
                        if s.name() != cj.state {
                            cj.state = s.name().to_string();
                            record(&cj);
                        }
                    }
                    Err(e) => tracing::warn!(error = %e, job_id = %cj.job_id, "cannot read the job's state"),
                }
                self.sleep();
            };
            // A job Slurm no longer knows may still have finished: its files say.
            let finished = dir.join("result.sha256").is_file();
            let outcome = match (&state, finished) {
                (JobState::Completed, _) | (JobState::Unknown, true) => fetch_result(&dir, job),
                (s, _) => Err(match last_output_line(&dir, &cj.job_id) {
                    Some(line) => format!("{}: {line}", s.name()),
                    None => s.name().to_string(),
                }),
            };
            match outcome {
                Ok(summary) => {
                    cj.state = "FETCHED".into();
                    record(&cj);
                    let secs = t0.elapsed().as_secs_f64();
                    tracing::info!(job_id = %cj.job_id, seconds = secs, "cluster result fetched and verified");
                    return Ok(ProcessDone { summary, stages: vec![("slurm".into(), secs)] });
                }
                Err(why) => {
                    cj.state = state.name().to_string();
                    cj.detail = Some(why.clone());
                    record(&cj);
                    let again = attempts < self.cfg.max_attempts;
                    host.event(
                        kinds::FAILED,
                        Severity::Warning,
                        format!(
                            "plot {} of scan {}: Slurm job {} (attempt {}/{}) ended {why}{}",
                            job.plot_id,
                            job.scan_id,
                            cj.job_id,
                            cj.attempt,
                            self.cfg.max_attempts,
                            if again { "; submitting again" } else { "" }
                        ),
                    );
                    last_failure = format!("job {} {why}", cj.job_id);
                }
            }
        }
    }
}

/// One finding of [`check`].
#[derive(Clone, Debug, serde::Serialize)]
pub struct CheckStep {
    pub step: &'static str,
    pub ok: bool,
    pub detail: String,
}

/// `wheatd cluster check`: Slurm's commands answer (`sinfo`, `squeue`), the shared folder is
/// writable and reads back, and a tiny job (the plot jobs' account, partition, module and
/// container; `wheatd --version` on a node) completes within `wait`. Stops at the first
/// failed step.
pub fn check(cfg: &Config, wait: Duration) -> Result<Vec<CheckStep>, String> {
    let s = cfg
        .processing
        .slurm
        .as_ref()
        .ok_or_else(|| "the config has no [processing.slurm] table".to_string())?;
    let slurm = Slurm::new(s.command_prefix.clone(), Duration::from_secs_f64(s.command_timeout_s));
    let mut steps = Vec::new();
    let mut push = |step: &'static str, r: Result<String, String>| {
        let ok = r.is_ok();
        steps.push(CheckStep { step, ok, detail: r.unwrap_or_else(|e| e) });
        ok
    };
    if !push("sinfo", slurm.info().map(|i| i.replace('\n', "; ")).map_err(|e| e.to_string())) {
        return Ok(steps);
    }
    if !push("squeue", slurm.queue_len().map(|n| format!("{n} job(s) queued")).map_err(|e| e.to_string())) {
        return Ok(steps);
    }
    let dir = s.shared_dir.join(&cfg.rig.id).join(format!(".check-{}", std::process::id()));
    let probe = (|| -> Result<String, String> {
        std::fs::create_dir_all(&dir).map_err(|e| format!("{}: cannot create: {e}", dir.display()))?;
        let p = dir.join("probe");
        let token = format!("wheat3dgs check {}", std::process::id());
        crate::store::atomic::write_atomic(&p, token.as_bytes()).map_err(|e| e.to_string())?;
        let back = std::fs::read_to_string(&p).map_err(|e| format!("{}: {e}", p.display()))?;
        if back != token {
            return Err(format!("{}: read back {back:?}", p.display()));
        }
        Ok(format!("{} writable", s.shared_dir.display()))
    })();
    if !push("shared_dir", probe) {
        return Ok(steps);
    }
    let job = (|| -> Result<String, String> {
        let script = dir.join("check.sh");
        let wheatd = wheatd_path(s);
        crate::store::atomic::write_text(&script, &crate::cluster::script::check_script(s, &wheatd, &dir))
            .map_err(|e| e.to_string())?;
        let t = Instant::now();
        let id = slurm.submit(&script, &[]).map_err(|e| e.to_string())?;
        let state = loop {
            match slurm.state(&id) {
                Ok(st) if st.is_terminal() => break st,
                Ok(_) => {}
                Err(e) => return Err(format!("job {id}: {e}")),
            }
            if t.elapsed() >= wait {
                let _ = slurm.cancel(&id);
                return Err(format!(
                    "job {id} did not finish within {:.0} s (cancelled)",
                    wait.as_secs_f64()
                ));
            }
            std::thread::sleep(Duration::from_millis(250).min(wait));
        };
        let version = std::fs::read_to_string(dir.join("version.txt")).unwrap_or_default();
        let mut lines = version.lines();
        match (state, lines.next(), lines.next()) {
            (JobState::Completed, Some(v), Some(host)) if v.starts_with("wheatd") => Ok(format!(
                "job {id} ran `{}` on {host} in {:.1} s",
                crate::text::escape_controls(v),
                t.elapsed().as_secs_f64()
            )),
            (st, _, _) => Err(format!(
                "job {id} ended {}{}",
                st.name(),
                last_output_line(&dir, &id).map(|l| format!(": {l}")).unwrap_or_default()
            )),
        }
    })();
    push("test_job", job);
    let _ = std::fs::remove_dir_all(&dir);
    Ok(steps)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reachability_gives_up_only_after_an_unbroken_outage_of_the_configured_length() {
        // Simulated seconds: unreachable from 10 s, a success at 100 s resets it.
        let mut r = Reachability::default();
        r.observe(true, 0.0);
        assert!(!r.give_up(0.0, 60.0));
        r.observe(false, 10.0);
        r.observe(false, 50.0);
        assert!(!r.give_up(50.0, 60.0));
        assert_eq!(r.for_s(50.0), 40.0);
        r.observe(false, 70.0);
        assert!(r.give_up(70.0, 60.0));
        r.observe(true, 100.0);
        assert!(!r.give_up(100.0, 60.0));
        r.observe(false, 120.0);
        assert!(!r.give_up(170.0, 60.0));
        assert!(r.give_up(180.0, 60.0));
        // fallback_after_s = 0: the first unreachable answer hands over.
        let mut r = Reachability::default();
        r.observe(false, 5.0);
        assert!(r.give_up(5.0, 0.0));
    }

    #[test]
    fn pipeline_toml_carries_the_pipeline_table_and_the_rig_id_only() {
        let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/demo.toml")).unwrap();
        let cfg = Config::parse(&text).unwrap();
        let t = pipeline_toml(&cfg);
        let back: toml::Table = t.parse().unwrap();
        assert_eq!(back.keys().collect::<Vec<_>>(), ["pipeline", "rig"]);
        assert_eq!(back["rig"]["id"].as_str(), Some(cfg.rig.id.as_str()));
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("pipeline.toml"), &t).unwrap();
        let (p, rig) = crate::pipeline::cli::read_pipeline_table(&d.path().join("pipeline.toml")).unwrap();
        assert_eq!((p.steps, rig.as_deref()), (cfg.pipeline.steps, Some(cfg.rig.id.as_str())));
    }
}
