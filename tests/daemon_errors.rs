//! Clear errors, nothing corrupted: a bad config (exit 2, the key path named), an unknown
//! `--plot` (exit 2), an unwritable storage root (exit 1, the path named), a disk too full for
//! a scan (refused with a `disk_low` event), and bad `cmd/scan` payloads (rejected with an
//! event, the daemon keeps running).

#[path = "daemon_support/mod.rs"]
mod support;

use std::process::Stdio;

use support::*;

#[test]
fn bad_config_and_bad_plot_are_usage_errors() {
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), "mqtt://127.0.0.1:1", "[capture]\nmin_cameras = 13\n");
    let out = wheatd().args(["run", "--config"]).arg(&config).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("capture.min_cameras: must be 1..=12"), "{e}");

    let config = write_config(dir.path(), "mqtt://127.0.0.1:1", "");
    let text = std::fs::read_to_string(&config)
        .unwrap()
        .replace("timezone = \"UTC\"", "timezone = \"Mars/Olympus\"");
    std::fs::write(&config, text).unwrap();
    let out = wheatd().args(["scan", "--config"]).arg(&config).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("schedule.timezone") && e.contains("Mars/Olympus"), "{e}");

    let config = write_config(dir.path(), "mqtt://127.0.0.1:1", "");
    let out = wheatd().args(["scan", "--plot", "nope", "--config"]).arg(&config).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--plot \"nope\""));
    assert!(!dir.path().join("store/state").exists(), "nothing written for a usage error");
}

#[test]
fn unwritable_storage_root_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let blocker = dir.path().join("store");
    std::fs::write(&blocker, "a file where the storage root should be").unwrap();
    let config = write_config(dir.path(), "mqtt://127.0.0.1:1", "");
    let out = wheatd().args(["scan", "--config"]).arg(&config).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let e = String::from_utf8_lossy(&out.stderr);
    let line = e.lines().find(|l| l.starts_with("error: ")).unwrap_or_else(|| panic!("no error line: {e}"));
    assert!(line.contains(&format!("storage root {}", blocker.display())), "{e}");
    assert_eq!(std::fs::read_to_string(&blocker).unwrap(), "a file where the storage root should be");
}

#[test]
fn a_scan_that_does_not_fit_on_the_disk_is_refused() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &broker.url(), "");
    let text =
        std::fs::read_to_string(&config).unwrap().replace("min_free_gb = 0.0", "min_free_gb = 1000000000.0");
    std::fs::write(&config, text).unwrap();
    let rec = Recorder::start(broker.port);
    let out = wheatd().args(["scan", "--config"]).arg(&config).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let ev = rec.events("disk_low");
    assert_eq!(ev.len(), 1);
    assert!(ev[0]["message"].as_str().unwrap().contains("refused"), "{ev:?}");
    assert!(!dir.path().join("store/scans").exists(), "nothing captured");
    let status: String =
        state_db(dir.path()).query_row("SELECT status FROM plot_scans", [], |r| r.get(0)).unwrap();
    assert_eq!(status, "refused");
}

#[test]
fn bad_scan_commands_are_rejected_with_events() {
    let broker = Broker::start();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &broker.url(), "");
    let rec = Recorder::start(broker.port);
    let mut child = wheatd().args(["run", "--config"]).arg(&config).stderr(Stdio::null()).spawn().unwrap();
    rec.wait("online", "status", |m| m.payload == "online");
    std::thread::sleep(std::time::Duration::from_millis(500));
    let topic = format!("{PREFIX}/cmd/scan");
    for payload in ["scan!", "[]", "{\"plot\": 3}", "{\"plot\": \"nope\"}", "{\"force\": true}"] {
        let ok = std::process::Command::new("mosquitto_pub")
            .args(["-h", "127.0.0.1", "-p", &broker.port.to_string(), "-q", "1", "-t", &topic, "-m", payload])
            .status()
            .unwrap();
        assert!(ok.success());
    }
    wait_for("five rejections", WAIT, || rec.events("command_rejected").len() >= 5);
    let msgs: Vec<String> =
        rec.events("command_rejected").iter().map(|e| e["message"].as_str().unwrap().to_string()).collect();
    assert!(msgs.iter().any(|m| m.contains("no plot \"nope\"")), "{msgs:?}");
    assert!(rec.events("scan_started").is_empty(), "nothing scanned");
    let pid = child.id().to_string();
    assert!(std::process::Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let mut code = None;
    wait_for("exit", WAIT, || {
        code = child.try_wait().unwrap();
        code.is_some()
    });
    assert!(code.unwrap().success());
}

/// Guards `[logging] level`: without RUST_LOG the config's filter decides what `scan` logs.
#[test]
fn the_configured_log_level_is_applied_when_rust_log_is_unset() {
    let broker = Broker::start();
    let run = |level: &str| {
        let dir = tempfile::tempdir().unwrap();
        let config = write_config(dir.path(), &broker.url(), &format!("[logging]\nlevel = \"{level}\"\n"));
        // A scan refused for lack of disk: it logs its start and the refusal, then exits 1.
        let text = std::fs::read_to_string(&config)
            .unwrap()
            .replace("min_free_gb = 0.0", "min_free_gb = 1000000000.0");
        std::fs::write(&config, text).unwrap();
        let out = wheatd().env_remove("RUST_LOG").args(["scan", "--config"]).arg(&config).output().unwrap();
        assert_eq!(out.status.code(), Some(1), "{out:?}");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let info = run("info");
    assert!(info.contains(" INFO "), "info level shows INFO lines: {info}");
    let error = run("error");
    assert!(!error.contains(" INFO ") && !error.contains(" WARN "), "error level hides them: {error}");
    assert!(error.lines().any(|l| l.starts_with("error: ")), "the one-line error stays: {error}");
}

/// Guards issue 17's restart loop and password leak at start-up: configuration errors the
/// daemon finds when it starts exit 2 (the unit's `RestartPreventExitStatus=2`), a password
/// file deleted after `check-config` included, and a URL with a password (`--mqtt`) is refused
/// without the password in the error line.
#[test]
fn start_up_config_errors_exit_2_and_never_show_the_password() {
    let dir = tempfile::tempdir().unwrap();
    let pw = dir.path().join("pw");
    let extra = format!("[mqtt]\nusername = \"rig\"\npassword_file = {:?}\n", pw.to_str().unwrap());
    let config = write_config(dir.path(), "mqtt://127.0.0.1:1", "");
    // The simulated config has its own [mqtt] table: add the keys to it.
    let text = std::fs::read_to_string(&config).unwrap();
    let text = text.replacen("[mqtt]\n", &extra, 1);
    std::fs::write(&config, &text).unwrap();
    let out = wheatd().args(["run", "--config"]).arg(&config).output().unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{e}");
    assert!(e.contains("mqtt.password_file") && e.contains("cannot read"), "{e}");

    std::fs::write(&pw, "s3cret\n").unwrap();
    let out = wheatd()
        .args(["run", "--mqtt", "mqtt://rig:s3cret@127.0.0.1:1", "--config"])
        .arg(&config)
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{e}");
    assert!(e.contains("mqtt.password_file") && !e.contains("s3cret"), "{e}");
}
