//! Camera faults injected through the mock cameras of the config (`rig.cameras[i].faults`):
//! a camera missing from the start, one dropping off the bus mid-scan, one losing frames.
//! The scan goes on degraded, says so on `events`, records the missing cameras in the
//! summary, and never hangs; with too few cameras left it fails cleanly.

#[path = "daemon_support/mod.rs"]
mod support;

use std::path::Path;

use support::*;

fn inject(config: &Path, camera: u32, faults: &str) {
    let text = std::fs::read_to_string(config).unwrap();
    let serial = format!("serial = \"SIM-{camera:04}\"\n");
    assert!(text.contains(&serial));
    std::fs::write(config, text.replace(&serial, &format!("{serial}faults = {{ {faults} }}\n"))).unwrap();
}

#[test]
fn degraded_scan_with_missing_dropping_and_lossy_cameras() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &broker.url(), FAST_CAPTURE);
    inject(&config, 5, "disconnect_after_frames = 0");
    inject(&config, 3, "disconnect_after_frames = 1");
    inject(&config, 7, "timeout_rate = 0.5, seed = 3");
    let rec = Recorder::start(broker.port);
    let out = wheatd().args(["scan", "--config"]).arg(&config).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let lost: Vec<String> =
        rec.events("camera_lost").iter().map(|e| e["message"].as_str().unwrap().to_string()).collect();
    assert!(lost.iter().any(|m| m.starts_with("camera 5 offline")), "{lost:?}");
    assert!(lost.iter().any(|m| m.starts_with("camera 3 offline")), "{lost:?}");
    assert!(!rec.events("degraded_scan").is_empty());
    // Camera 7 loses half its frames: retries were needed (seeded, so they happen).
    assert!(rec.events("retry").iter().any(|e| e["message"].as_str().unwrap().starts_with("camera 7")));

    let summary = rec.wait("summary", "plot/sim-tiny-5/summary", |_| true).json();
    check_summary(&summary);
    let missing: Vec<u64> =
        summary["quality"]["cameras_missing"].as_array().unwrap().iter().filter_map(|v| v.as_u64()).collect();
    assert!(missing.contains(&5) && missing.contains(&3), "{missing:?}");
    assert!(!summary["warnings"].as_array().unwrap().is_empty());
    // Camera 5 delivered nothing: 3 views fewer, camera 3 only at position 1.
    let n_views = summary["n_views"].as_u64().unwrap();
    assert!(n_views <= 36 - 3 - 2, "{n_views}");
}

#[test]
fn too_few_cameras_fail_the_scan_without_hanging() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let capture = FAST_CAPTURE.replace("min_cameras = 9", "min_cameras = 12");
    let config = write_config(dir.path(), &broker.url(), &capture);
    inject(&config, 2, "disconnect_after_frames = 0");
    let rec = Recorder::start(broker.port);
    let out = wheatd().args(["scan", "--config"]).arg(&config).output().unwrap();
    assert_eq!(out.status.code(), Some(1), "{}", String::from_utf8_lossy(&out.stderr));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("did not complete"), "{stderr}");
    let failed = rec.events("scan_failed");
    assert_eq!(failed.len(), 1, "{failed:?}");
    let msg = failed[0]["message"].as_str().unwrap();
    assert!(msg.contains("only 11 of 12 cameras") && msg.contains("capture.min_cameras"), "{msg}");
    assert!(rec.on("plot/sim-tiny-5/summary").is_empty());
    let status: String =
        state_db(dir.path()).query_row("SELECT status FROM plot_scans", [], |r| r.get(0)).unwrap();
    assert_eq!(status, "failed");
}
