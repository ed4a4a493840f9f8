//! The capture quality gate end to end (issue 20): mock cameras of the simulated `tiny` rig
//! inject blur, underexposure and wind (`rig.cameras[i].faults`, seeded); `wheatd scan` re-shoots
//! the failing cameras at the same position, leaves a camera that stays bad out of the dataset
//! (its frames under `rejected/`), marks the plot degraded with an event naming the camera and
//! the reason, and records every decision in `capture.json` and the summary's `quality`.

#[path = "daemon_support/mod.rs"]
mod support;

use std::path::{Path, PathBuf};

use serde_json::Value;
use support::*;

fn inject(config: &Path, camera: u32, faults: &str) {
    let text = std::fs::read_to_string(config).unwrap();
    let serial = format!("serial = \"SIM-{camera:04}\"\n");
    assert!(text.contains(&serial));
    std::fs::write(config, text.replace(&serial, &format!("{serial}faults = {{ {faults} }}\n"))).unwrap();
}

/// The one dataset folder `store/scans/<scan>/<plot>` of a single scan.
fn dataset(root: &Path, plot: &str) -> PathBuf {
    let scans = root.join("store/scans");
    let mut found: Vec<PathBuf> = std::fs::read_dir(&scans)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path().join(plot))
        .filter(|p| p.is_dir())
        .collect();
    assert_eq!(found.len(), 1, "{found:?}");
    found.remove(0)
}

fn decision(capture: &Value, position: u64, camera: u64) -> &Value {
    let pos = capture["positions"].as_array().unwrap().iter().find(|p| p["position"] == position).unwrap();
    pos["gate"]["decisions"]
        .as_array()
        .unwrap()
        .iter()
        .find(|d| d["camera"] == camera)
        .unwrap_or_else(|| panic!("no decision for camera {camera} at position {position}: {}", pos["gate"]))
}

#[test]
fn failing_cameras_are_reshot_and_one_that_stays_bad_is_dropped() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let capture = format!("{FAST_CAPTURE}\n[capture.quality]\nmax_retries = 2\n");
    let config = write_config(dir.path(), &broker.url(), &capture);
    // Blurred, then windy on their first burst only (2 frames): re-shot once, then clean.
    inject(&config, 4, "blur_rate = 1.0, image_fault_frames = 2, seed = 1");
    inject(&config, 9, "wind_rate = 1.0, wind_shift_px = 2.0, image_fault_frames = 2, seed = 2");
    // Underexposed on every frame: rejected at every position.
    inject(&config, 6, "underexpose_rate = 1.0, seed = 3");
    let rec = Recorder::start(broker.port);
    let out = wheatd().args(["scan", "--config"]).arg(&config).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    let ds = dataset(dir.path(), "sim-tiny-5");
    let capture: Value = serde_json::from_slice(&std::fs::read(ds.join("capture.json")).unwrap()).unwrap();
    assert_eq!(capture["degraded"], true, "{capture}");
    let rejected = capture["frames_rejected"].as_array().unwrap();
    let got: Vec<(u64, u64, u64)> = rejected
        .iter()
        .map(|f| {
            (f["position"].as_u64().unwrap(), f["camera"].as_u64().unwrap(), f["attempts"].as_u64().unwrap())
        })
        .collect();
    assert_eq!(got, [(1, 6, 3), (2, 6, 3), (3, 6, 3)], "{rejected:?}");
    for f in rejected {
        let reasons: Vec<&str> = f["reasons"].as_array().unwrap().iter().filter_map(Value::as_str).collect();
        assert!(reasons.iter().any(|r| r.starts_with("underexposed: ")), "{reasons:?}");
    }

    // Re-shot once and passed, the failed shot and its reason recorded.
    for (camera, kind) in [(4, "blur: "), (9, "wind: ")] {
        let d = decision(&capture, 1, camera);
        assert_eq!(d["passed"], true, "{d}");
        assert_eq!(d["attempts"], 2, "{d}");
        let shots = d["shots"].as_array().unwrap();
        let first: Vec<&str> =
            shots[0]["reasons"].as_array().unwrap().iter().filter_map(Value::as_str).collect();
        assert!(first.iter().any(|r| r.starts_with(kind)), "camera {camera}: {first:?}");
        assert!(shots[1]["reasons"].as_array().unwrap().is_empty());
        for pos in [2, 3] {
            assert_eq!(decision(&capture, pos, camera)["attempts"], 1, "camera {camera} position {pos}");
        }
    }
    // Clean cameras are never rejected nor re-shot; the thresholds in force are recorded.
    for pos in 1..=3u64 {
        let p = capture["positions"].as_array().unwrap().iter().find(|p| p["position"] == pos).unwrap();
        assert_eq!(p["gate"]["thresholds"]["max_retries"], 2);
        assert_eq!(p["gate"]["rejected"], serde_json::json!([6]));
        assert!(p["gate"]["gate_ms"].as_f64().unwrap() >= p["gate"]["metrics_ms"].as_f64().unwrap());
        for cam in (1..=12u64).filter(|c| ![4, 6, 9].contains(c)) {
            let d = decision(&capture, pos, cam);
            assert_eq!((d["passed"].as_bool(), d["attempts"].as_u64()), (Some(true), Some(1)), "{d}");
            assert_eq!(d["reference"]["kind"], "cameras", "a first scan has no own reference");
            let m = &d["shots"][0]["metrics"];
            assert_eq!(m["motion_px"].as_f64(), Some(0.0), "a still scene: {m}");
        }
        // The rejected camera's frames are not in the dataset; its last shot is kept aside.
        assert!(!ds.join(format!("images/p{pos}_c06.png")).exists());
        assert!(ds.join(format!("rejected/p{pos}_c06.png")).is_file());
        assert!(ds.join(format!("images/p{pos}_c04.png")).is_file());
        let frames: Vec<u64> =
            p["frames"].as_array().unwrap().iter().filter_map(|f| f["camera"].as_u64()).collect();
        assert!(!frames.contains(&6) && frames.len() == 11, "{frames:?}");
    }
    let images = std::fs::read_to_string(ds.join("sparse/0/images.txt")).unwrap();
    assert!(!images.contains("_c06") && images.contains("p1_c04"), "cameras written by finalize_capture");

    // Events: the re-shoots, and the degraded plot naming the camera and the reason.
    let retries: Vec<String> =
        rec.events("retry").iter().map(|e| e["message"].as_str().unwrap().to_string()).collect();
    assert!(
        retries.iter().any(|m| m.starts_with("camera 4 at position 1 failed the quality gate (blur: ")),
        "{retries:?}"
    );
    // A sub-pixel shift also smooths the frame a little, so `blur` may come with `wind`.
    assert!(
        retries.iter().any(
            |m| m.starts_with("camera 9 at position 1 failed the quality gate (") && m.contains("wind: ")
        ),
        "{retries:?}"
    );
    let degraded: Vec<String> =
        rec.events("degraded_scan").iter().map(|e| e["message"].as_str().unwrap().to_string()).collect();
    for pos in 1..=3 {
        assert!(
            degraded
                .iter()
                .any(|m| m.contains(&format!("position {pos}: quality gate rejected cameras [6]"))
                    && m.contains("camera 6 after 3 shots: underexposed: ")),
            "{degraded:?}"
        );
    }

    let summary = rec.wait("summary", "plot/sim-tiny-5/summary", |_| true).json();
    check_summary(&summary);
    assert_eq!(summary["quality"]["degraded"], true, "{summary}");
    assert_eq!(summary["quality"]["cameras_missing"], serde_json::json!([]));
    let in_summary: Vec<(u64, u64)> = summary["quality"]["frames_rejected"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| (f["position"].as_u64().unwrap(), f["camera"].as_u64().unwrap()))
        .collect();
    assert_eq!(in_summary, [(1, 6), (2, 6), (3, 6)]);
    assert_eq!(summary["n_views"], 33);
    let warnings = summary["warnings"].as_array().unwrap();
    assert!(warnings
        .iter()
        .any(|w| w.as_str().unwrap().starts_with("camera 6 at position 1 rejected by the quality gate")));
}

#[test]
fn quality_config_is_validated_with_key_paths() {
    let dir = tempfile::tempdir().unwrap();
    let extra = "[capture.quality]\nmax_retries = 11\nmin_focus_ratio = 1.5\nmax_motion_px = 0\nreference_scans = 0\n";
    let config = write_config(dir.path(), "mqtt://127.0.0.1:1883", extra);
    let out = wheatd().args(["check-config"]).arg(&config).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let all = format!("{stdout}{stderr}");
    for key in [
        "capture.quality.max_retries",
        "capture.quality.min_focus_ratio",
        "capture.quality.max_motion_px",
        "capture.quality.reference_scans",
    ] {
        assert!(all.contains(key), "{key} not reported: {all}");
    }
    // Unknown keys are refused with their path; the picture faults of a mock camera too.
    std::fs::write(
        &config,
        std::fs::read_to_string(&config).unwrap().replace("max_retries = 11", "max_retry = 1"),
    )
    .unwrap();
    let out = wheatd().args(["check-config"]).arg(&config).output().unwrap();
    let all = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(all.contains("max_retry") && all.contains("capture.quality"), "{all}");
    let config = write_config(dir.path(), "mqtt://127.0.0.1:1883", "");
    inject(&config, 2, "blur_rate = 2.0, wind_shift_px = -1");
    let out = wheatd().args(["check-config"]).arg(&config).output().unwrap();
    let all = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(all.contains("faults.blur_rate") && all.contains("faults.wind_shift_px"), "{all}");
}

/// The gate through `Hardware::capture_position` itself (no broker, no processing): a camera's
/// own reference from an earlier scan takes over from the cameras' median, and
/// `capture.quality.enabled = false` keeps every frame as before.
#[test]
fn own_reference_takes_over_and_the_gate_can_be_turned_off() {
    use std::sync::Arc;
    use wheat3dgs::config::Config;
    use wheat3dgs::daemon::capture::{own_brightness_references, own_focus_references, GateInput, Hardware};
    use wheat3dgs::daemon::gate::ReferenceKind;
    use wheat3dgs::store::dataset::DatasetWriter;

    let dir = tempfile::tempdir().unwrap();
    let text = wheat3dgs::daemon::demo::simulated_config_toml(
        wheat3dgs::sim::Preset::Tiny,
        5,
        &dir.path().join("store"),
        "mqtt://127.0.0.1:1",
    );
    let mut cfg = Config::parse(&text).unwrap();
    cfg.capture.quality.max_retries = 0;
    // Four cameras are rejected in the second scan: the position still counts with 8 of 12.
    cfg.capture.min_cameras = 8;
    cfg.rig.cameras[1].faults =
        Some(wheat3dgs_hal::MockCameraFaults { blur_rate: 1.0, ..Default::default() });
    // Two stops under (gain 0.25): dim, but it blackens too few pixels for the dark fraction;
    // only the level sees it.
    cfg.rig.cameras[4].faults = Some(wheat3dgs_hal::MockCameraFaults {
        underexpose_rate: 1.0,
        underexpose_gain: 0.25,
        ..Default::default()
    });
    let cfg = Arc::new(cfg);
    let plot = cfg.plots[0].clone();
    let mut hw = Hardware::open(cfg.clone()).unwrap();
    let writer = DatasetWriter::create(dir.path().join("a")).unwrap();
    let mut events = Vec::new();

    // First scan: no own reference; camera 2 is blurred and camera 5 dim against the cameras'
    // median.
    let first = hw.capture_position(&plot, 1, &writer, &GateInput::default(), &mut events).unwrap();
    let gate = first.gate.as_ref().unwrap();
    assert_eq!(gate.rejected, [2, 5]);
    assert!(gate.decisions.iter().all(|d| d.reference.unwrap().kind == ReferenceKind::Cameras));
    assert!(gate.decisions.iter().all(|d| d.level_reference.unwrap().kind == ReferenceKind::Cameras));
    let c5 = gate.decisions.iter().find(|d| d.camera == 5).unwrap();
    assert_eq!(c5.reasons().len(), 1, "{c5:?}");
    assert!(
        c5.reasons()[0].starts_with("underexposed: mean level ")
            && c5.reasons()[0].contains("below the median of the cameras fired with it"),
        "{c5:?}"
    );
    assert_eq!(first.frames.len(), 10);
    assert!(!writer.root().join("images/p1_c02.png").exists());
    assert!(writer.root().join("rejected/p1_c02.png").is_file());

    // A later scan: each camera against its own passing frames; camera 3's reference made 10x
    // sharper than it is, so it reads as blurred against its own reference only.
    let mut own = own_focus_references(std::slice::from_ref(&first), 5);
    assert!(!own.contains_key(&2), "a rejected frame makes no reference");
    *own.get_mut(&3).unwrap() *= 10.0;
    // Camera 4's level reference made 4x its level: two stops under its own reference.
    let mut own_levels = own_brightness_references(std::slice::from_ref(&first), 5);
    assert!(!own_levels.contains_key(&5), "a rejected frame makes no level reference");
    *own_levels.get_mut(&4).unwrap() *= 4.0;
    let input = GateInput { own_focus: own, own_brightness: own_levels, retry_deadline: None };
    let writer = DatasetWriter::create(dir.path().join("b")).unwrap();
    let second = hw.capture_position(&plot, 1, &writer, &input, &mut events).unwrap();
    let gate = second.gate.as_ref().unwrap();
    assert_eq!(gate.rejected, [2, 3, 4, 5]);
    for d in &gate.decisions {
        let own_or_cameras =
            if [2, 5].contains(&d.camera) { ReferenceKind::Cameras } else { ReferenceKind::Own };
        assert_eq!(d.reference.unwrap().kind, own_or_cameras, "{d:?}");
        assert_eq!(d.level_reference.unwrap().kind, own_or_cameras, "{d:?}");
    }
    let c3 = gate.decisions.iter().find(|d| d.camera == 3).unwrap();
    assert!(c3.reasons()[0].starts_with("blur: ") && c3.reasons()[0].contains("its own reference"), "{c3:?}");
    let c4 = gate.decisions.iter().find(|d| d.camera == 4).unwrap();
    assert_eq!(c4.reasons().len(), 1, "{c4:?}");
    let reason = &c4.reasons()[0];
    assert!(
        reason.starts_with("underexposed: mean level ") && reason.contains("stops below its own reference"),
        "{c4:?}"
    );
    // Its frames differ from the first scan's by sensor noise only: 2 stops to +-0.05.
    let stops: f64 =
        reason.split(" DN is ").nth(1).and_then(|r| r.split(' ').next()).unwrap().parse().unwrap();
    assert!((stops - 2.0).abs() < 0.05, "{reason}");

    // Gate off: one frame per camera, the blurred one included, no decisions.
    let mut off = (*cfg).clone();
    off.capture.quality.enabled = false;
    let mut hw = Hardware::open(Arc::new(off)).unwrap();
    let writer = DatasetWriter::create(dir.path().join("c")).unwrap();
    let r = hw.capture_position(&plot, 1, &writer, &GateInput::default(), &mut events).unwrap();
    assert_eq!((r.frames.len(), r.gate.is_none()), (12, true));
    assert!(writer.root().join("images/p1_c02.png").is_file());
}
