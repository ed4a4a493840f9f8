//! A simulated night end to end against a real Mosquitto: `wheatd scan` on the `tiny` plot
//! (mock rig, 12 mock cameras fed by the simulator) captures 3 positions, processes the
//! dataset and publishes; a late subscriber gets the retained summary with the contract's
//! schema and plausible traits, `status` ends `stopped`, and the dataset holds every frame
//! with its metadata. Then SIGTERM stops a running `wheatd run` gracefully.

#[path = "daemon_support/mod.rs"]
mod support;

use std::process::Stdio;

use support::*;

#[test]
fn a_simulated_night_publishes_a_retained_summary() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &broker.url(), FAST_CAPTURE);
    let live = Recorder::start(broker.port);
    let out = wheatd().args(["scan", "--config"]).arg(&config).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "wheatd scan failed: {stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("published"), "{stdout}");

    // A subscriber that connects afterwards gets the retained summary and status.
    let late = Recorder::start(broker.port);
    let summary = late.wait("retained summary", "plot/sim-tiny-5/summary", |m| m.retained);
    let v = summary.json();
    check_summary(&v);
    assert_eq!(v["n_views"], 36, "{v}");
    assert_eq!(v["quality"]["cameras_missing"], serde_json::json!([]));
    let status = late.wait("retained status", "status", |m| m.retained);
    assert_eq!(status.payload, "stopped");

    // Live: the state machine went through its phases, events told the story.
    let phases: Vec<String> =
        live.on("state").iter().map(|m| m.json()["phase"].as_str().unwrap_or_default().to_string()).collect();
    // `state` is latest-wins, so short phases (moving, publishing) may be coalesced.
    for p in ["capturing", "processing", "idle"] {
        assert!(phases.iter().any(|x| x == p), "phase {p} never published: {phases:?}");
    }
    assert_eq!(live.events("scan_started").len(), 1);
    assert_eq!(live.events("scan_finished").len(), 1);

    // The dataset: 36 images, cameras, plot, capture metadata with trigger spread and exposure.
    let scan_id = v["scan_id"].as_str().unwrap();
    let ds = dir.path().join("store/scans").join(scan_id).join("sim-tiny-5");
    assert_eq!(std::fs::read_dir(ds.join("images")).unwrap().count(), 36);
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ds.join("capture.json")).unwrap()).unwrap();
    let positions = meta["positions"].as_array().unwrap();
    assert_eq!(positions.len(), 3);
    for p in positions {
        assert_eq!(p["frames"].as_array().unwrap().len(), 12);
        assert!(p["trigger_spread_ms"].as_f64().unwrap() >= 0.0);
        assert_eq!(p["frames"][0]["exposure_us"], 2000.0);
    }
    assert!(ds.join("sparse/0/images.txt").is_file() && ds.join("plot.json").is_file());
    let db = state_db(dir.path());
    let status: String = db.query_row("SELECT status FROM plot_scans", [], |r| r.get(0)).unwrap();
    assert_eq!(status, "published");
}

#[test]
fn sigterm_stops_the_daemon_gracefully() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &broker.url(), FAST_CAPTURE);
    let rec = Recorder::start(broker.port);
    let mut child = wheatd().args(["run", "--config"]).arg(&config).stderr(Stdio::null()).spawn().unwrap();
    rec.wait("online", "status", |m| m.payload == "online");
    rec.wait("idle state with the next scan", "state", |m| m.json()["next_scan"].is_string());
    let pid = child.id().to_string();
    assert!(std::process::Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let mut code = None;
    wait_for("exit after SIGTERM", WAIT, || {
        code = child.try_wait().unwrap();
        code.is_some()
    });
    assert!(code.unwrap().success(), "{code:?}");
    rec.wait("stopped", "status", |m| m.payload == "stopped");
}
