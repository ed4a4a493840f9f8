//! `processing.backend = "slurm"` against a real one-node Slurm (tests/slurm: munged,
//! slurmctld, slurmd from Debian's packages) and a real Mosquitto: a `tiny` plot processed on
//! the cluster end to end and its summary published; a job killed with `scancel` submitted
//! again; the daemon SIGKILLed while its job runs picks the job up after a restart; an
//! unreachable cluster hands the plot to the local backend; `wheatd cluster check`.
//!
//! Every wait is bounded (`WAIT`); none is a timing assertion.

#[path = "slurm/mod.rs"]
mod slurm;
#[path = "daemon_support/mod.rs"]
mod support;

use std::path::{Path, PathBuf};
use std::process::{Child, Command};

use slurm::SlurmCluster;
use support::*;

const PLOT: &str = "sim-tiny-5";

fn slurm_table(shared: &Path, extra: &str) -> String {
    format!(
        "[processing]\nbackend = \"slurm\"\n\n[processing.slurm]\nshared_dir = {:?}\ncpus = 1\nmem = \"1500M\"\ntime = \"20\"\npoll_interval_s = 0.3\ncommand_timeout_s = 30\nmax_attempts = 3\nfallback_after_s = 600\n{extra}\n",
        shared.display().to_string()
    )
}

fn setup(broker: &Broker, extra: &str) -> (tempfile::TempDir, PathBuf, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let shared = dir.path().join("shared");
    let config =
        write_config(dir.path(), &broker.url(), &format!("{FAST_CAPTURE}\n{}", slurm_table(&shared, extra)));
    (dir, config, shared)
}

/// `wheatd run`, killed when dropped (a failing test leaves no daemon behind).
struct Daemon(Child);

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn daemon(cluster: &SlurmCluster, config: &Path, log: &Path) -> Daemon {
    let log = std::fs::OpenOptions::new().create(true).append(true).open(log).unwrap();
    Daemon(
        wheatd()
            .env("SLURM_CONF", cluster.conf())
            .args(["run", "--config"])
            .arg(config)
            .stderr(std::process::Stdio::from(log))
            .spawn()
            .unwrap(),
    )
}

/// (attempt, job id, state) of every submission of the plot (none before the daemon has made
/// its state database).
fn cluster_jobs(root: &Path) -> Vec<(i64, String, String)> {
    let path = root.join("store/state/wheatd.sqlite");
    let Ok(db) = rusqlite::Connection::open_with_flags(&path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
    else {
        return Vec::new();
    };
    let Ok(mut st) = db.prepare("SELECT attempt, job_id, state FROM cluster_jobs ORDER BY attempt") else {
        return Vec::new();
    };
    st.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?))).unwrap().map(Result::unwrap).collect()
}

fn kill(d: &mut Daemon, sig: &str) {
    let _ = Command::new("kill").args([sig, &d.0.id().to_string()]).status();
    let _ = d.0.wait();
}

#[test]
fn tiny_plot_processed_on_slurm_and_its_summary_published() {
    let cluster = SlurmCluster::start();
    let broker = Broker::start();
    let rec = Recorder::start(broker.port);
    let (dir, config, shared) = setup(&broker, "");
    let out =
        wheatd().env("SLURM_CONF", cluster.conf()).args(["scan", "--config"]).arg(&config).output().unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "wheatd scan failed:\n{log}");
    let summary = rec.wait("summary", &format!("plot/{PLOT}/summary"), |_| true).json();
    check_summary(&summary);
    let scan_id = summary["scan_id"].as_str().unwrap().to_string();

    // One submission, fetched; its folder on the shared file system has the checked input,
    // the job's files and the result with its manifest.
    let jobs = cluster_jobs(dir.path());
    assert_eq!(jobs.len(), 1, "{jobs:?}");
    assert_eq!(jobs[0].2, "FETCHED");
    let stage = shared.join("sim-rig").join(&scan_id).join(PLOT);
    for f in ["dataset.sha256", "job.json", "pipeline.toml", "job.sh", "result.sha256", "result/summary.json"]
    {
        assert!(stage.join(f).is_file(), "{f} missing in {}", stage.display());
    }
    assert!(stage.join(format!("slurm-{}.out", jobs[0].1)).is_file());
    // No credentials or other sections travel: pipeline.toml has [rig] id and [pipeline] only.
    let ptoml: toml::Table = std::fs::read_to_string(stage.join("pipeline.toml")).unwrap().parse().unwrap();
    assert_eq!(ptoml.keys().collect::<Vec<_>>(), ["pipeline", "rig"]);
    assert_eq!(ptoml["pipeline"]["steps"].as_integer(), Some(200));
    // The dataset staged is byte for byte the one captured (its manifest checks).
    let local_ds = dir.path().join("store/scans").join(&scan_id).join(PLOT);
    let m = wheat3dgs::cluster::stage::Manifest::read(&stage.join("dataset.sha256")).unwrap();
    assert!(m.files.keys().any(|k| k.starts_with("images/")) && m.len() > 36);
    wheat3dgs::cluster::stage::verify(&local_ds, &m, false).unwrap();
    // The result came home verified, and the published summary is the cluster's.
    let local = dir.path().join("store/results").join(&scan_id).join(PLOT);
    let rm = wheat3dgs::cluster::stage::Manifest::read(&stage.join("result.sha256")).unwrap();
    wheat3dgs::cluster::stage::verify(&local, &rm, true).unwrap();
    let on_disk: serde_json::Value =
        serde_json::from_slice(&std::fs::read(local.join("summary.json")).unwrap()).unwrap();
    assert_eq!(on_disk, summary);
    assert_eq!(summary["n_views"], 36);
    // The job ran the same pipeline: the cluster's metrics name the 200 training steps.
    let metrics: serde_json::Value =
        serde_json::from_slice(&std::fs::read(local.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(metrics["train"]["steps"], 200, "{metrics}");
    let submitted = rec.events("cluster_job_submitted");
    assert_eq!(submitted.len(), 1, "{submitted:?}");
    assert!(submitted[0]["message"].as_str().unwrap().contains(&jobs[0].1));
}

#[test]
fn a_job_killed_with_scancel_is_submitted_again() {
    let cluster = SlurmCluster::start();
    let broker = Broker::start();
    let rec = Recorder::start(broker.port);
    let (dir, config, _shared) = setup(&broker, "");
    catch_up_now(&config);
    let log = dir.path().join("wheatd.log");
    let mut d = daemon(&cluster, &config, &log);
    wait_for("first job submitted", WAIT, || !cluster_jobs(dir.path()).is_empty());
    let first = cluster_jobs(dir.path())[0].1.clone();
    cluster.scancel(&first);
    let summary = rec.wait("summary", &format!("plot/{PLOT}/summary"), |_| true).json();
    check_summary(&summary);
    wait_for("fetched", WAIT, || cluster_jobs(dir.path()).last().is_some_and(|j| j.2 == "FETCHED"));
    kill(&mut d, "-TERM");
    let jobs = cluster_jobs(dir.path());
    assert_eq!(jobs.len(), 2, "{jobs:?}");
    assert_eq!((jobs[0].1.as_str(), jobs[0].2.as_str()), (first.as_str(), "CANCELLED"));
    assert_ne!(jobs[1].1, first);
    let failed = rec.events("cluster_job_failed");
    assert_eq!(failed.len(), 1, "{failed:?}");
    let msg = failed[0]["message"].as_str().unwrap();
    assert!(msg.contains(&first) && msg.contains("CANCELLED") && msg.contains("submitting again"), "{msg}");
}

#[test]
fn the_daemon_restarted_while_its_job_runs_picks_the_job_up() {
    let cluster = SlurmCluster::start();
    let broker = Broker::start();
    let rec = Recorder::start(broker.port);
    let (dir, config, _shared) = setup(&broker, "");
    catch_up_now(&config);
    let log = dir.path().join("wheatd.log");
    let mut first = daemon(&cluster, &config, &log);
    wait_for("job running", WAIT, || cluster_jobs(dir.path()).first().is_some_and(|j| j.2 == "RUNNING"));
    kill(&mut first, "-KILL");
    let job = cluster_jobs(dir.path())[0].1.clone();
    // The job goes on without the daemon.
    assert!(["RUNNING", "COMPLETING", "COMPLETED"].contains(&cluster.job_state(&job).as_str()));
    let mut second = daemon(&cluster, &config, &log);
    let summary = rec.wait("summary", &format!("plot/{PLOT}/summary"), |_| true).json();
    check_summary(&summary);
    wait_for("published", WAIT, || {
        state_db(dir.path())
            .query_row("SELECT count(*) FROM plot_scans WHERE status = 'published'", [], |r| {
                r.get::<_, i64>(0)
            })
            .unwrap()
            == 1
    });
    kill(&mut second, "-TERM");
    let jobs = cluster_jobs(dir.path());
    assert_eq!(jobs.len(), 1, "the restarted daemon submitted again: {jobs:?}");
    assert_eq!((jobs[0].1.as_str(), jobs[0].2.as_str()), (job.as_str(), "FETCHED"));
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("tracking the cluster job submitted before the restart"), "{text}");
    let msg_id = summary["msg_id"].as_str().unwrap();
    let same =
        rec.on(&format!("plot/{PLOT}/summary")).into_iter().filter(|m| m.json()["msg_id"] == msg_id).count();
    assert_eq!(same, 1, "summary {msg_id} delivered once");
}

#[test]
fn an_unreachable_cluster_hands_the_plot_to_the_local_backend() {
    // No Slurm at all: the commands run behind a prefix that does not exist.
    let broker = Broker::start();
    let rec = Recorder::start(broker.port);
    let (dir, config, _shared) = setup(&broker, "command_prefix = [\"/nonexistent/ssh\"]");
    let text =
        std::fs::read_to_string(&config).unwrap().replace("fallback_after_s = 600", "fallback_after_s = 0");
    std::fs::write(&config, text).unwrap();
    let out = wheatd().args(["scan", "--config"]).arg(&config).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary = rec.wait("summary", &format!("plot/{PLOT}/summary"), |_| true).json();
    check_summary(&summary);
    let warnings = summary["warnings"].to_string();
    assert!(warnings.contains("processed locally: the Slurm cluster was unreachable"), "{warnings}");
    let ev =
        rec.wait("cluster_unreachable event", "events", |m| m.json()["kind"] == "cluster_unreachable").json();
    assert!(ev["message"].as_str().unwrap().contains("/nonexistent/ssh"), "{ev}");
    assert!(cluster_jobs(dir.path()).is_empty());
}

#[test]
fn cluster_check_runs_a_test_job_and_names_the_failing_step() {
    let cluster = SlurmCluster::start();
    let dir = tempfile::tempdir().unwrap();
    let shared = dir.path().join("shared");
    let config = write_config(dir.path(), "mqtt://127.0.0.1:1", &slurm_table(&shared, ""));
    let out = wheatd()
        .env("SLURM_CONF", cluster.conf())
        .args(["cluster", "check", "--wait-s", "120", "--json", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}\n{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["ok"], true);
    let steps: Vec<&str> =
        v["steps"].as_array().unwrap().iter().map(|s| s["step"].as_str().unwrap()).collect();
    assert_eq!(steps, ["sinfo", "squeue", "shared_dir", "test_job"]);
    let job = v["steps"][3]["detail"].as_str().unwrap();
    assert!(job.contains("ran `wheatd ") && job.contains(" on "), "{job}");
    // A shared folder that cannot be written: the step is named, exit 1.
    std::fs::remove_dir_all(&shared).unwrap();
    std::fs::write(&shared, b"a file, not a folder").unwrap();
    let out = wheatd()
        .env("SLURM_CONF", cluster.conf())
        .args(["cluster", "check", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.lines().any(|l| l.starts_with("shared_dir") && l.contains("FAIL")), "{text}");
    // Without a controller (a config whose SLURM_CONF points nowhere): sinfo fails, one line each.
    let out = wheatd()
        .env("SLURM_CONF", dir.path().join("no-such-slurm.conf"))
        .args(["cluster", "check", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(text.lines().count(), 1, "{text}");
    assert!(text.starts_with("sinfo") && text.contains("FAIL"), "{text}");
    // A config without [processing.slurm]: a usage error naming it.
    let bare = write_config(dir.path(), "mqtt://127.0.0.1:1", "");
    let out = wheatd().args(["cluster", "check", "--config"]).arg(&bare).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("[processing.slurm]") && err.lines().count() == 1, "{err}");
}

/// `wheatd reprocess` of the days `from..=to` (UTC), its JSON report.
fn reprocess(cluster: &SlurmCluster, config: &Path, args: &[&str]) -> (i32, serde_json::Value, String) {
    let out = wheatd()
        .env("SLURM_CONF", cluster.conf())
        .args(["reprocess", "--json", "--config"])
        .arg(config)
        .args(args)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let v = serde_json::from_slice(&out.stdout).unwrap_or(serde_json::Value::Null);
    (out.status.code().unwrap_or(-1), v, stderr)
}

#[test]
fn a_season_is_reprocessed_as_a_slurm_job_array_into_new_versioned_results() {
    let cluster = SlurmCluster::start();
    let broker = Broker::start();
    let rec = Recorder::start(broker.port);
    // The nights themselves are processed here (the default backend); reprocessing goes to Slurm.
    let dir = tempfile::tempdir().unwrap();
    let shared = dir.path().join("shared");
    let table = slurm_table(&shared, "").replace("backend = \"slurm\"", "backend = \"local\"");
    let config = write_config(dir.path(), &broker.url(), &format!("{FAST_CAPTURE}\n{table}"));
    let mut nights = Vec::new();
    for _ in 0..2 {
        let out = wheatd().args(["scan", "--config"]).arg(&config).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let s = rec.wait("summary", &format!("plot/{PLOT}/summary"), |m| {
            !nights.contains(&m.json()["msg_id"].as_str().unwrap().to_string())
        });
        nights.push(s.json()["msg_id"].as_str().unwrap().to_string());
    }
    let today = time::OffsetDateTime::now_utc().date().to_string();
    let (code, run, err) =
        reprocess(&cluster, &config, &["--from", &today, "--to", &today, "--backend", "slurm"]);
    assert_eq!(code, 0, "{err}\n{run}");
    assert_eq!(run["schema"], "wheat3dgs.reprocess-run/1");
    assert_eq!(run["backend"], "slurm");
    assert!(run["array_job"].as_str().is_some_and(|j| !j.is_empty()), "{run}");
    let id = run["run"].as_str().unwrap().to_string();
    let items = run["items"].as_array().unwrap();
    assert_eq!(items.len(), 2, "{run}");
    for it in items {
        assert_eq!(it["status"], "published", "{it}");
        let (scan, plot) = (it["scan_id"].as_str().unwrap(), it["plot_id"].as_str().unwrap());
        let msg_id = it["msg_id"].as_str().unwrap();
        assert_eq!(msg_id, format!("sim-rig:{scan}:{plot}:{id}"));
        assert!(nights.contains(&format!("sim-rig:{scan}:{plot}")), "a night of ours: {it}");
        // A new result folder per run; the night's own is left as it was.
        let result = dir.path().join("store/reprocess").join(&id).join(scan).join(plot);
        assert_eq!(PathBuf::from(it["result"].as_str().unwrap()), result);
        let s: serde_json::Value =
            serde_json::from_slice(&std::fs::read(result.join("summary.json")).unwrap()).unwrap();
        assert_eq!((s["result_version"].as_str(), s["msg_id"].as_str()), (Some(id.as_str()), Some(msg_id)));
        let night: serde_json::Value = serde_json::from_slice(
            &std::fs::read(dir.path().join("store/results").join(scan).join(plot).join("summary.json"))
                .unwrap(),
        )
        .unwrap();
        assert!(night.get("result_version").is_none());
        // Published beside the nights', not retained.
        let m = rec.wait("reprocessed summary", &format!("plot/{PLOT}/reprocessed"), |m| {
            m.json()["msg_id"] == msg_id
        });
        assert!(!m.retained);
        check_summary_of_run(&m.json());
    }
    assert!(dir.path().join("store/reprocess").join(&id).join("run.json").is_file());
    // The retained summary is still the latest night's.
    let latest = Recorder::start(broker.port);
    let retained = latest.wait("retained summary", &format!("plot/{PLOT}/summary"), |m| m.retained).json();
    assert_eq!(retained["msg_id"].as_str(), nights.last().map(String::as_str));

    // The same days again, here: a second run with its own folder and ids.
    let (code, again, err) = reprocess(
        &cluster,
        &config,
        &["--from", &today, "--to", &today, "--backend", "local", "--plot", PLOT],
    );
    assert_eq!(code, 0, "{err}");
    assert_ne!(again["run"], run["run"]);
    assert_eq!(again["array_job"], serde_json::Value::Null);
    assert!(again["items"].as_array().unwrap().iter().all(|i| i["status"] == "published"), "{again}");

    // Bad input: one line, exit 2.
    for (args, want) in [
        (vec!["--from", "2026-06-02", "--to", "2026-06-01"], "is after --to"),
        (vec!["--from", "June", "--to", "2026-06-01"], "--from: expected YYYY-MM-DD"),
        (vec!["--from", &today, "--to", &today, "--backend", "pbs"], "--backend: expected local or slurm"),
    ] {
        let (code, _, err) = reprocess(&cluster, &config, &args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(want) && err.trim().lines().count() == 1, "{args:?}: {err}");
    }
    let empty = tempfile::tempdir().unwrap();
    let fresh = write_config(empty.path(), &broker.url(), "");
    let (code, _, err) = reprocess(&cluster, &fresh, &["--from", &today, "--to", &today]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("no state database"), "{err}");
}

/// A reprocessed summary is a plot summary of the contract, with its run in `msg_id`.
fn check_summary_of_run(v: &serde_json::Value) {
    let run = v["result_version"].as_str().expect("result_version");
    let mut night = v.clone();
    night["msg_id"] = v["msg_id"].as_str().unwrap().strip_suffix(&format!(":{run}")).unwrap().into();
    check_summary(&night);
}
