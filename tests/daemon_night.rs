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
fn a_small_night_measures_plausible_traits_in_every_row() {
    // The `small` plot (480x363 views, 120 heads, 20 per row) with 300 head-weighted training
    // steps and detected masks: heads are found and measured on their hulls (`pipeline.head_cloud
    // = hull`, the default). Measured with `wheatd process` (release, seed 1, the same pipeline
    // settings): 14 heads measured, 5 matched to ground truth (a 300-step model is blurred and
    // its instances are fragments: row means of length 3.3-7.9 cm). Asserted: at least 3 heads,
    // and traits of simulated wheat in every row that has any.
    const MIN_HEADS: u64 = 3;
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let config =
        write_preset_config(wheat3dgs::sim::Preset::Small, 1, dir.path(), &broker.url(), FAST_CAPTURE);
    let text = std::fs::read_to_string(&config).unwrap();
    let text = text.replace(
        "[pipeline]\nsplat_backend = \"cpu\"\nsteps = 200\nmax_gaussians = 4000",
        "[pipeline]\nsplat_backend = \"cpu\"\nsteps = 300\nmax_gaussians = 20000",
    );
    assert!(text.contains("steps = 300"), "the simulated config's [pipeline] changed: {text}");
    std::fs::write(&config, text).unwrap();
    let out = wheatd().args(["scan", "--json", "--config"]).arg(&config).output().unwrap();
    assert!(out.status.success(), "wheatd scan failed: {}", String::from_utf8_lossy(&out.stderr));
    let late = Recorder::start(broker.port);
    let v = late.wait("retained summary", "plot/sim-small-1/summary", |m| m.retained).json();
    check_summary(&v);
    // `--json`: stdout is the scan report and nothing else; its summary is the one published.
    let report: wheat3dgs::daemon::ScanReportDoc = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("scan --json: {e}: {}", String::from_utf8_lossy(&out.stdout)));
    assert_eq!(report.schema, wheat3dgs::daemon::SCAN_REPORT_SCHEMA);
    assert_eq!(report.failed, Vec::<String>::new());
    assert_eq!(report.plots.len(), 1, "{report:?}");
    assert_eq!(report.plots[0].plot, "sim-small-1");
    assert_eq!(report.plots[0].status, wheat3dgs::daemon::state::ScanStatus::Published);
    let published: wheat3dgs::publish::PlotSummary = serde_json::from_value(v.clone()).unwrap();
    assert_eq!(
        report.plots[0].summary.as_ref(),
        Some(&published),
        "the report's summary is the retained one"
    );
    assert_eq!(report.scan_id, published.scan_id);
    let captures =
        report.timings.iter().filter(|t| t.stage.starts_with("capture sim-small-1 position")).count();
    assert_eq!(captures, 3, "one capture timing per rig position: {:?}", report.timings);
    assert!(report.timings.iter().any(|t| t.stage == "train" && t.seconds > 0.0), "{:?}", report.timings);
    let n = v["n_heads"].as_u64().unwrap();
    eprintln!("small night: {n} heads measured, held-out PSNR {}", v["quality"]["psnr"]);
    assert!(n >= MIN_HEADS, "{n} heads measured, expected at least {MIN_HEADS}: {v}");
    let mut rows_with_heads = 0;
    for r in v["rows"].as_array().unwrap() {
        if r["n_heads"].as_u64().unwrap() == 0 {
            continue;
        }
        rows_with_heads += 1;
        // The simulator's genotypes: mean head length 6.5-11.7 cm, width 0.9-1.7 cm, volume
        // 2.9-14.4 cm3 (gt/sim.json); bounds allow the low-resolution estimate's error.
        let l = r["length_cm"]["mean"].as_f64().unwrap();
        let w = r["width_cm"]["mean"].as_f64().unwrap();
        let vol = r["volume_cm3"]["mean"].as_f64().unwrap();
        assert!((3.0..20.0).contains(&l), "length {l} cm in {r}");
        assert!((0.4..4.0).contains(&w), "width {w} cm in {r}");
        assert!((0.5..60.0).contains(&vol), "volume {vol} cm3 in {r}");
    }
    assert!(rows_with_heads >= 1, "{v}");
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
