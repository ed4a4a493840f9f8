//! `wheatd check-config`: exit codes and one line per error naming the key path.

use std::path::Path;
use std::process::Command;

fn run(config_text: &str) -> (i32, String, String) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("wheatd.toml");
    std::fs::write(&path, config_text).unwrap();
    run_file(&path)
}

fn run_file(path: &Path) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_wheatd")).arg("check-config").arg(path).output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn demo() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/demo.toml")).unwrap()
}

#[test]
fn shipped_configs_pass() {
    for f in ["demo.toml", "fip.toml", "webcam.toml"] {
        let (code, out, err) = run_file(&Path::new(env!("CARGO_MANIFEST_DIR")).join("config").join(f));
        assert_eq!(code, 0, "{f}: {out}{err}");
        assert!(out.contains("ok (rig"), "{out}");
    }
}

/// Data-driven: (what to change in demo.toml, key path the error must name, words it must contain).
#[test]
fn each_bad_value_is_named_by_its_key_path() {
    let cases: &[(&str, &str, &str, &str)] = &[
        ("tolerance_m = 0.005", "tolerance_m = -1.0", "rig.motion.tolerance_m", "must be > 0"),
        ("cron = \"0 22 * * *\"", "cron = \"0 22 * *\"", "schedule.cron", "expected 5 fields"),
        ("window_end = \"05:00\"", "window_end = \"5 am\"", "schedule.window_end", "HH:MM"),
        ("url = \"mqtt://127.0.0.1:1883\"", "url = \"http://x\"", "mqtt.url", "mqtt://"),
        ("number = 2\n", "number = 1\n", "rig.cameras[1].number", "already used"),
        ("steps = 2000", "steps = 0", "pipeline.steps", "must be > 0"),
        ("level = \"info\"", "level = \"wheat3dgs=loud\"", "logging.level", "expected a tracing filter"),
        ("exposure_us = 2000.0", "exposure_us = -5.0", "capture.exposure_us", "positive"),
        (
            "mock = { speed_m_per_s = 0.5,",
            "mock = { fail_move_rate = 2.0, speed_m_per_s = 0.5,",
            "rig.motion.mock.fail_move_rate",
            "[0, 1]",
        ),
        ("timezone = \"Europe/Zurich\"", "timezone = \"Zurich\"", "schedule.timezone", "IANA"),
    ];
    for (from, to, key, words) in cases {
        let text = demo();
        assert!(text.contains(from), "fixture lost {from:?}");
        let (code, out, err) = run(&text.replacen(from, to, 1));
        assert_eq!(code, 2, "{key}: {out}{err}");
        let line =
            out.lines().find(|l| l.contains(key)).unwrap_or_else(|| panic!("no line names {key}: {out}"));
        assert!(line.contains(words), "{line}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

#[test]
fn several_errors_give_one_line_each() {
    let text = demo().replacen("steps = 2000", "steps = 0", 1).replacen("downscale = 1", "downscale = 0", 1);
    let (code, out, _) = run(&text);
    assert_eq!(code, 2);
    assert_eq!(out.lines().count(), 2, "{out}");
    assert!(out.contains("pipeline.steps") && out.contains("pipeline.downscale"), "{out}");
}

#[test]
fn unknown_keys_and_wrong_types_name_the_key_and_line() {
    let (code, out, _) = run(&demo().replacen("[capture]\n", "[capture]\nexposure = 3\n", 1));
    assert_eq!(code, 2);
    assert!(
        out.contains("capture") && out.contains("unknown field `exposure`") && out.contains("line"),
        "{out}"
    );
    assert_eq!(out.lines().count(), 1, "{out}");

    let (code, out, _) = run(&demo().replacen("fx = 1242.8220858895706", "fx = \"big\"", 1));
    assert_eq!(code, 2);
    assert!(out.contains("rig.cameras[0].intrinsics.fx"), "{out}");
}

#[test]
fn unreadable_and_malformed_files() {
    let (code, out, _) = run_file(Path::new("/nonexistent/wheatd.toml"));
    assert_eq!(code, 2);
    assert!(out.contains("cannot read"), "{out}");
    let (code, out, _) = run("[rig\nid = 1");
    assert_eq!(code, 2);
    assert_eq!(out.lines().count(), 1, "{out}");
}
