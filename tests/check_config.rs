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
        ("steps = 2000", "steps = 2000\ndownscale = 0.5", "pipeline.downscale", "must be a number >= 1"),
        ("steps = 2000", "steps = 2000\nmax_resolution = 8", "pipeline.max_resolution", "at least 16"),
        ("level = \"info\"", "level = \"wheat3dgs=loud\"", "logging.level", "expected a tracing filter"),
        ("exposure_us = 2000.0", "exposure_us = -5.0", "capture.exposure_us", "positive"),
        (
            "timeout_ms = 2000\nretries = 2\n",
            "timeout_ms = 2000\nretries = 2\n\n[capture.quality]\nmax_exposure_stops = 0.0\n",
            "capture.quality.max_exposure_stops",
            "(0, 10] stops",
        ),
        (
            "mock = { speed_m_per_s = 0.5,",
            "mock = { fail_move_rate = 2.0, speed_m_per_s = 0.5,",
            "rig.motion.mock.fail_move_rate",
            "[0, 1]",
        ),
        ("timezone = \"Europe/Zurich\"", "timezone = \"Zurich\"", "schedule.timezone", "IANA"),
        (
            "keepalive_s = 30\n",
            "keepalive_s = 30\n[mqtt.homeassistant]\nenabled = true\ndiscovery_prefix = \"ha/#\"\n",
            "mqtt.homeassistant.discovery_prefix",
            "wildcards",
        ),
        (
            "keepalive_s = 30\n",
            "keepalive_s = 30\n[processing]\nbackend = \"slurm\"\n",
            "processing.slurm",
            "required with processing.backend",
        ),
        (
            "keepalive_s = 30\n",
            "keepalive_s = 30\n[processing.slurm]\nshared_dir = \"/shared\"\ntime = \"2 hours\"\n",
            "processing.slurm.time",
            "not a Slurm time limit",
        ),
        (
            "keepalive_s = 30\n",
            "keepalive_s = 30\n[processing.slurm]\nshared_dir = \"relative/dir\"\n",
            "processing.slurm.shared_dir",
            "absolute path",
        ),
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
    let text = demo().replacen("steps = 2000", "steps = 0", 1).replacen(
        "seed = 1\n",
        "seed = 1\nmax_concurrent = 0\neval_every = 1\n",
        1,
    );
    let (code, out, _) = run(&text);
    assert_eq!(code, 2);
    assert_eq!(out.lines().count(), 3, "{out}");
    assert!(out.contains("pipeline.steps") && out.contains("pipeline.max_concurrent"), "{out}");
    assert!(
        out.contains("pipeline.eval_every: expected 0 (the default rule) or an interval >= 2, found 1"),
        "{out}"
    );
}

/// One error in every section, `[pipeline.perceive]` included: every one is reported, one line
/// each, exit 2 (a bad detector setting must not wait for the night's first plot).
#[test]
fn one_error_in_each_section_all_reported() {
    let edits: &[(&str, &str, &str)] = &[
        ("tolerance_m = 0.005", "tolerance_m = -1.0", "rig.motion.tolerance_m"),
        ("number = 2\n", "number = 1\n", "rig.cameras[1].number"),
        ("window_end = \"05:00\"", "window_end = \"5 am\"", "schedule.window_end"),
        ("exposure_us = 2000.0", "exposure_us = -5.0", "capture.exposure_us"),
        ("steps = 2000", "steps = 0", "pipeline.steps"),
        ("url = \"mqtt://127.0.0.1:1883\"", "url = \"http://x\"", "mqtt.url"),
        ("min_free_gb = 1.0", "min_free_gb = -1.0", "storage.min_free_gb"),
        ("preset = \"small\"", "preset = \"huge\"", "simulation.preset"),
        ("level = \"info\"", "level = \"wheat3dgs=loud\"", "logging.level"),
    ];
    let mut text = demo();
    for (from, to, _) in edits {
        assert!(text.contains(from), "fixture lost {from:?}");
        text = text.replacen(from, to, 1);
    }
    text.push_str(
        "\n[pipeline.perceive]\ndetector = \"yolov5-onnx\"\n[pipeline.perceive.classical]\nmin_score = 1.5\n",
    );
    let (code, out, err) = run(&text);
    assert_eq!(code, 2, "{out}{err}");
    let mut keys: Vec<&str> = edits.iter().map(|e| e.2).collect();
    keys.extend(["pipeline.perceive.yolo.model", "pipeline.perceive.classical.min_score"]);
    for key in &keys {
        assert!(out.lines().any(|l| l.contains(key)), "no line names {key}: {out}");
    }
    assert_eq!(out.lines().count(), keys.len(), "{out}");
}

/// A model file the chosen detector needs is checked before any capture.
#[test]
fn missing_perceive_model_file_is_a_config_error() {
    let text = format!(
        "{}\n[pipeline.perceive]\ndetector = \"yolov5-onnx\"\n[pipeline.perceive.yolo]\nmodel = \"/nonexistent/yolo.onnx\"\n",
        demo()
    );
    let (code, out, _) = run(&text);
    assert_eq!(code, 2, "{out}");
    let line =
        out.lines().find(|l| l.contains("pipeline.perceive.yolo.model")).unwrap_or_else(|| panic!("{out}"));
    assert!(line.contains("/nonexistent/yolo.onnx") && line.contains("not found"), "{line}");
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

/// Guards issue 17: an integer too large for its key (beyond u32, beyond TOML's i64, negative
/// for an unsigned key) names the key path like every other config error.
#[test]
fn integers_out_of_range_name_their_key_path() {
    for (from, to, key) in [
        ("steps = 2000", "steps = 5000000000", "pipeline.steps"),
        ("steps = 2000", "steps = 99999999999999999999", "pipeline.steps"),
        ("keepalive_s = 30", "keepalive_s = 99999999999999999999", "mqtt.keepalive_s"),
        ("keepalive_s = 30", "keepalive_s = -1", "mqtt.keepalive_s"),
        ("timeout_ms = 2000", "timeout_ms = 1e99", "capture.timeout_ms"),
    ] {
        let text = demo();
        assert!(text.contains(from), "fixture lost {from:?}");
        let (code, out, err) = run(&text.replacen(from, to, 1));
        assert_eq!(code, 2, "{to}: {out}{err}");
        assert_eq!(out.lines().count(), 1, "{out}");
        assert!(out.contains(&format!(": {key}: ")), "{to}: expected {key} in {out}");
    }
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

/// Guards issue 17's password leak and restart loop: a password in `mqtt.url` is refused
/// (pointing at `mqtt.password_file`) without being echoed, and a `password_file` that is
/// missing or empty is an error found by `check-config`, not by the daemon at every start.
#[test]
fn credentials_in_the_url_and_missing_password_files_are_config_errors() {
    let url = "url = \"mqtt://127.0.0.1:1883\"";
    let text = demo().replacen(url, "url = \"mqtt://rig:s3cret@127.0.0.1:1883\"", 1);
    let (code, out, err) = run(&text);
    assert_eq!(code, 2, "{out}{err}");
    assert!(out.contains("mqtt.url") && out.contains("mqtt.password_file"), "{out}");
    assert!(!out.contains("s3cret") && !err.contains("s3cret"), "the password is never shown: {out}{err}");

    let dir = tempfile::tempdir().unwrap();
    let pw = dir.path().join("mqtt-password");
    let with_file = |extra: &str| demo().replacen(url, &format!("{url}\nusername = \"rig\"\n{extra}"), 1);
    let text = with_file(&format!("password_file = {:?}", pw.to_str().unwrap()));
    let (code, out, _) = run(&text);
    assert_eq!(code, 2, "{out}");
    let line = out.lines().find(|l| l.contains("mqtt.password_file")).unwrap_or_else(|| panic!("{out}"));
    assert!(line.contains("cannot read") && line.contains("mqtt-password"), "{line}");
    std::fs::write(&pw, "\n").unwrap();
    let (code, out, _) = run(&text);
    assert_eq!(code, 2, "{out}");
    assert!(out.contains("mqtt.password_file") && out.contains("is empty"), "{out}");
    std::fs::write(&pw, "s3cret\n").unwrap();
    let (code, out, err) = run(&text);
    assert_eq!(code, 0, "{out}{err}");
    assert!(!out.contains("s3cret"), "{out}");
    let no_user = demo().replacen(url, &format!("{url}\npassword_file = {:?}", pw.to_str().unwrap()), 1);
    let (code, out, _) = run(&no_user);
    assert_eq!(code, 2, "{out}");
    assert!(out.contains("mqtt.username") && out.contains("required"), "{out}");
}
