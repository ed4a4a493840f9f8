//! Camera faults injected through the mock cameras of the config (`rig.cameras[i].faults`):
//! a camera missing from the start, one dropping off the bus mid-scan, one losing frames.
//! The scan goes on degraded, says so on `events`, records the missing cameras in the
//! summary, and never hangs; with too few cameras left it fails cleanly. A Vulkan device lost
//! while the plot trains (injected with `WHEAT3DGS_VK_FAULT`) retrains it on the CPU and says
//! so with a `gpu_fallback` event.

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

/// The night's plot trains with `splat_backend = "vulkan"` (lavapipe) and its device is lost
/// after 40 submissions: the plot is trained again on the CPU, the scan is published as ever,
/// the summary carries `gpu_fallback` and its warning, and a `gpu_fallback` warning event
/// (best effort, no msg_id) is on `events`.
#[test]
fn a_lost_vulkan_device_retrains_on_the_cpu_and_publishes_a_gpu_fallback_event() {
    if std::env::var("WHEAT_SKIP_VULKAN").as_deref() == Ok("1") {
        eprintln!("note: WHEAT_SKIP_VULKAN=1, skipping this Vulkan test");
        return;
    }
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &broker.url(), FAST_CAPTURE);
    let text = std::fs::read_to_string(&config).unwrap();
    assert!(text.contains("splat_backend = \"cpu\""), "the simulated config's [pipeline] changed: {text}");
    std::fs::write(&config, text.replace("splat_backend = \"cpu\"", "splat_backend = \"vulkan\"")).unwrap();
    let rec = Recorder::start(broker.port);
    let out = wheatd()
        .args(["scan", "--config"])
        .arg(&config)
        .env("WHEAT3DGS_VK_FAULT", "device_lost_after_submits:40")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("ERROR_DEVICE_LOST")
            && stderr.contains("training again from the start on the CPU backend"),
        "{stderr}"
    );
    let summary = rec.wait("summary", "plot/sim-tiny-5/summary", |_| true).json();
    check_summary(&summary);
    let device = summary["gpu_fallback"]["device"].as_str().unwrap_or_default().to_string();
    assert!(device.contains("llvmpipe"), "{summary}");
    let warned = summary["warnings"].as_array().unwrap().iter().any(|w| {
        w.as_str()
            .is_some_and(|w| w.contains("lost at step") && w.ends_with("trained again on the cpu backend"))
    });
    assert!(warned, "{summary}");
    rec.wait("the gpu_fallback event", "events", |m| m.json()["kind"] == "gpu_fallback");
    let events = rec.events("gpu_fallback");
    assert_eq!(events.len(), 1, "{events:?}");
    let e = &events[0];
    assert_eq!(e["severity"], "warning", "{e}");
    assert!(e.get("msg_id").is_none(), "best effort: {e}");
    let msg = e["message"].as_str().unwrap();
    assert!(
        msg.contains("plot sim-tiny-5")
            && msg.contains(&format!("{device:?}"))
            && msg.contains("trained again on the CPU"),
        "{msg}"
    );
    assert_eq!(rec.events("scan_finished").len(), 1);
    let status: String =
        state_db(dir.path()).query_row("SELECT status FROM plot_scans", [], |r| r.get(0)).unwrap();
    assert_eq!(status, "published");
}
