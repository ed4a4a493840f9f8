//! `wheatd cameras --config FILE`: every configured camera is opened, test-triggered and
//! reported with its latency, and the synchronized rounds with their timestamp spread; a bad
//! config is exit 2 with the key path. Runs on the simulated rig of `config/demo.toml` (mock
//! cameras), so it needs no hardware; the Aravis path is covered by `hal/tests/aravis.rs`.

use std::path::Path;
use std::process::Command;

fn wheatd(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_wheatd")).args(args).output().expect("run wheatd")
}

#[test]
fn cameras_command_test_triggers_every_configured_camera() {
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/demo.toml");
    let cfg = cfg.to_str().expect("utf-8 path");
    let out = wheatd(&["cameras", "--config", cfg, "--triggers", "3", "--json"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "exit {:?}: {stderr}", out.status.code());
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON report");
    let cams = report["cameras"].as_array().expect("cameras");
    assert_eq!(cams.len(), 12, "demo.toml has 12 cameras");
    for c in cams {
        assert_eq!((c["frames"].as_u64(), c["triggers"].as_u64()), (Some(3), Some(3)), "{c}");
        assert_eq!(c["latency_us"].as_array().map(Vec::len), Some(3), "{c}");
        assert_eq!(c["frame"].as_str(), Some("480x363 rgb8"), "{c}");
        assert!(c["error"].is_null(), "{c}");
    }
    let rounds = report["sync_rounds"].as_array().expect("rounds");
    assert_eq!(rounds.len(), 3);
    assert!(rounds.iter().all(|r| r["frames"].as_u64() == Some(12)), "{rounds:?}");

    let text = wheatd(&["cameras", "--config", cfg, "--triggers", "1"]);
    assert!(text.status.success());
    let s = String::from_utf8_lossy(&text.stdout);
    assert!(s.contains("c01 serial SIM-0001") && s.contains("1/1 frames 480x363 rgb8"), "{s}");
    assert!(s.contains("synchronized rounds: 1"), "{s}");
}

#[test]
fn cameras_command_with_a_bad_config_is_exit_2_naming_the_key() {
    let dir = tempfile::tempdir().expect("tempdir");
    let src = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/demo.toml"))
        .expect("demo");
    // An `aravis` table on a mock camera is rejected with its key path.
    let bad = src.replacen("serial = \"SIM-0001\"", "serial = \"SIM-0001\"\naravis = { buffers = 4 }", 1);
    let path = dir.path().join("bad.toml");
    std::fs::write(&path, bad).expect("write");
    let out = wheatd(&["cameras", "--config", path.to_str().expect("utf-8")]);
    assert_eq!(out.status.code(), Some(2));
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("rig.cameras[0].aravis: only for backend \"aravis\""), "{e}");
}

/// `config/fake-gige.toml` against Aravis's fake camera on 127.0.0.1 (its default serial
/// GV01): it passes `check-config`, and `wheatd cameras` discovers, lists and test-triggers it.
#[cfg(feature = "aravis")]
#[test]
fn fake_gige_config_discovers_and_triggers_the_fake_camera() {
    struct Kill(std::process::Child);
    impl Drop for Kill {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let fake = Command::new("arv-fake-gv-camera-0.8")
        .args(["-i", "127.0.0.1"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("arv-fake-gv-camera-0.8 (Debian package aravis-tools)");
    let _fake = Kill(fake);
    let seen = (0..100).any(|_| {
        let found = wheat3dgs_hal::aravis::discover().expect("discovery").iter().any(|d| d.serial == "GV01");
        if !found {
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        found
    });
    assert!(seen, "fake camera GV01 never showed up in discovery");
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/fake-gige.toml");
    let cfg = cfg.to_str().expect("utf-8 path");
    let check = wheatd(&["check-config", cfg]);
    assert!(check.status.success(), "{}", String::from_utf8_lossy(&check.stderr));
    let out = wheatd(&["cameras", "--config", cfg, "--triggers", "3", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON report");
    let gv01 =
        report["discovered"].as_array().expect("discovered").iter().find(|d| d["serial"] == "GV01").cloned();
    let gv01 = gv01.expect("GV01 listed");
    assert_eq!(gv01["model"], "Fake");
    assert!(gv01["pixel_formats"].as_array().is_some_and(|f| f.iter().any(|p| p == "BayerRG8")), "{gv01}");
    let cam = &report["cameras"][0];
    assert_eq!((cam["frames"].as_u64(), cam["frame"].as_str()), (Some(3), Some("2048x2048 rgb8")), "{cam}");
}
