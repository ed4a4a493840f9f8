//! Crash safety of `wheatd run` against a real Mosquitto: SIGKILL during capture and during
//! processing, then a restart, completes the night with every frame kept, nothing captured or
//! published twice; a broker outage before the summary delays it but it arrives, once.
//!
//! The schedule is set so that its last start was a minute ago with the window still open,
//! so `wheatd run` starts the night at once (a catch-up) and the restart must not start it
//! again.

#[path = "daemon_support/mod.rs"]
mod support;

use std::path::Path;
use std::process::Child;

use support::*;

const SLOW_SETTLE: &str = "settle_ms = 2000";

fn signal(child: &mut Child, sig: &str) -> std::process::ExitStatus {
    let pid = child.id().to_string();
    assert!(std::process::Command::new("kill").args([sig, &pid]).status().unwrap().success());
    let mut st = None;
    wait_for("daemon exit", WAIT, || {
        st = child.try_wait().unwrap();
        st.is_some()
    });
    st.unwrap()
}

fn setup(settle: bool) -> (Broker, tempfile::TempDir, std::path::PathBuf) {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &broker.url(), FAST_CAPTURE);
    catch_up_now(&config);
    if settle {
        let text = std::fs::read_to_string(&config).unwrap().replace("settle_ms = 50", SLOW_SETTLE);
        std::fs::write(&config, text).unwrap();
    }
    (broker, dir, config)
}

fn count(db: &rusqlite::Connection, sql: &str) -> i64 {
    db.query_row(sql, [], |r| r.get(0)).unwrap()
}

/// After the night: one run, one plot scan published, 3 positions, 36 images, one summary.
fn check_night_complete(dir: &Path, rec: &Recorder) -> serde_json::Value {
    let summary = rec.wait("summary", "plot/sim-tiny-5/summary", |_| true).json();
    check_summary(&summary);
    assert_eq!(summary["n_views"], 36);
    let msg_id = summary["msg_id"].as_str().unwrap().to_string();
    let db = state_db(dir);
    wait_for("published", WAIT, || {
        count(&db, "SELECT count(*) FROM plot_scans WHERE status = 'published'") == 1
    });
    assert_eq!(count(&db, "SELECT count(*) FROM runs"), 1, "the night was started once");
    assert_eq!(count(&db, "SELECT count(*) FROM plot_scans"), 1);
    assert_eq!(count(&db, "SELECT count(*) FROM positions"), 3);
    let scan_id = summary["scan_id"].as_str().unwrap();
    let images = dir.join("store/scans").join(scan_id).join("sim-tiny-5/images");
    assert_eq!(std::fs::read_dir(images).unwrap().count(), 36, "every frame on disk");
    let same: Vec<_> =
        rec.on("plot/sim-tiny-5/summary").into_iter().filter(|m| m.json()["msg_id"] == msg_id).collect();
    assert_eq!(same.len(), 1, "summary {msg_id} delivered once");
    summary
}

#[test]
fn sigkill_during_capture_then_restart_completes_the_night() {
    let (broker, dir, config) = setup(true);
    let rec = Recorder::start(broker.port);
    let log = dir.path().join("wheatd.log");
    let mut first = start_daemon(&config, &log);
    rec.wait("capturing position 2", "state", |m| {
        let v = m.json();
        v["phase"] == "capturing" && v["position"] == 2
    });
    let st = signal(&mut first, "-KILL");
    assert!(!st.success());
    let db = state_db(dir.path());
    assert_eq!(count(&db, "SELECT count(*) FROM positions"), 1, "killed before position 2 was committed");
    let p1: String =
        db.query_row("SELECT captured_at FROM positions WHERE position = 1", [], |r| r.get(0)).unwrap();
    rec.wait("last will", "status", |m| m.payload == "offline");

    let mut second = start_daemon(&config, &log);
    check_night_complete(dir.path(), &rec);
    let p1_after: String =
        db.query_row("SELECT captured_at FROM positions WHERE position = 1", [], |r| r.get(0)).unwrap();
    assert_eq!(p1, p1_after, "position 1 was not captured again");
    assert_eq!(rec.events("scan_resumed").len(), 1);
    assert!(signal(&mut second, "-TERM").success());
    rec.wait("stopped", "status", |m| m.payload == "stopped");
}

#[test]
fn sigkill_during_processing_then_restart_processes_once_more_and_publishes_once() {
    let (broker, dir, config) = setup(false);
    let rec = Recorder::start(broker.port);
    let log = dir.path().join("wheatd.log");
    let mut first = start_daemon(&config, &log);
    rec.wait("processing", "state", |m| m.json()["phase"] == "processing");
    signal(&mut first, "-KILL");
    let db = state_db(dir.path());
    let (status, attempts): (String, i64) = db
        .query_row("SELECT status, process_attempts FROM plot_scans", [], |r| Ok((r.get(0)?, r.get(1)?)))
        .unwrap();
    assert_eq!((status.as_str(), attempts), ("processing", 1), "killed while processing");

    let mut second = start_daemon(&config, &log);
    check_night_complete(dir.path(), &rec);
    assert_eq!(
        count(&db, "SELECT process_attempts FROM plot_scans"),
        2,
        "the interrupted job ran again, once"
    );
    assert!(rec.events("scan_resumed").is_empty(), "capture was complete: not resumed");
    // A third start finds nothing to do: no processing, no new summary.
    assert!(signal(&mut second, "-TERM").success());
    let online = |r: &Recorder| r.on("status").iter().filter(|m| m.payload == "online").count();
    let before = online(&rec);
    let mut third = start_daemon(&config, &log);
    wait_for("online again", WAIT, || online(&rec) > before);
    std::thread::sleep(std::time::Duration::from_secs(2));
    assert!(signal(&mut third, "-TERM").success());
    assert_eq!(count(&db, "SELECT process_attempts FROM plot_scans"), 2);
    assert_eq!(rec.on("plot/sim-tiny-5/summary").len(), 1);
}

#[test]
fn broker_down_before_the_summary_then_back_delivers_it_once() {
    let (mut broker, dir, config) = setup(false);
    let port = broker.port;
    let rec = Recorder::start(port);
    let log = dir.path().join("wheatd.log");
    let mut daemon = start_daemon(&config, &log);
    rec.wait("processing", "state", |m| m.json()["phase"] == "processing");
    broker.kill();
    drop(rec);
    let db = state_db(dir.path());
    wait_for("summary in the outbox", WAIT, || {
        count(&db, "SELECT count(*) FROM plot_scans WHERE status = 'published'") == 1
    });
    let outbox = rusqlite::Connection::open(dir.path().join("store/state/outbox.sqlite")).unwrap();
    let summaries = "SELECT count(*) FROM outbox WHERE topic LIKE '%/summary'";
    assert_eq!(count(&outbox, summaries), 1, "waiting for the broker");
    // The night's record (scan_finished) waits too, rather than being lost (issue 17).
    wait_for("scan_finished in the outbox", WAIT, || {
        count(&outbox, "SELECT count(*) FROM outbox WHERE topic LIKE '%/events' AND CAST(payload AS TEXT) LIKE '%scan_finished%'") == 1
    });

    let _broker2 = Broker::start_on(port);
    let rec2 = Recorder::start(port);
    let summary = rec2.wait("summary after the outage", "plot/sim-tiny-5/summary", |_| true).json();
    check_summary(&summary);
    wait_for("outbox drained", WAIT, || count(&outbox, "SELECT count(*) FROM outbox") == 0);
    let n =
        rec2.on("plot/sim-tiny-5/summary").iter().filter(|m| m.json()["msg_id"] == summary["msg_id"]).count();
    assert_eq!(n, 1);
    assert!(signal(&mut daemon, "-TERM").success());
    rec2.wait("stopped", "status", |m| m.payload == "stopped");
}
