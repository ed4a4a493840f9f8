//! CLI consistency of `wheatd`: `--json` (one JSON document on stdout), `--device` refused with
//! the CPU backend, `NO_COLOR`, `-q`/`-v`, and the loss to 4 significant digits. Every run is
//! small: the `tiny` preset and a few training steps.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use serde_json::Value;

/// `wheatd ARGS` with `env` set and the caller's logging and colour variables removed.
fn wheatd_env(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_wheatd"));
    c.args(args);
    for v in ["RUST_LOG", "NO_COLOR", "CLICOLOR_FORCE"] {
        c.env_remove(v);
    }
    c.envs(env.iter().copied()).output().unwrap()
}

fn wheatd(args: &[&str]) -> Output {
    wheatd_env(args, &[])
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Stdout as exactly one JSON document (`from_str` refuses anything after it).
fn one_json(o: &Output) -> Value {
    serde_json::from_str(&text(&o.stdout))
        .unwrap_or_else(|e| panic!("stdout is not one JSON document ({e}): {}", text(&o.stdout)))
}

/// `tiny` seed 1, written once per test binary by `wheatd simulate --json`, and that run's output.
fn tiny() -> &'static (PathBuf, Output) {
    static T: OnceLock<(PathBuf, Output)> = OnceLock::new();
    T.get_or_init(|| {
        let p = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli-tiny-seed1");
        let o =
            wheatd(&["simulate", "--preset", "tiny", "--seed", "1", "--json", "--out", p.to_str().unwrap()]);
        assert!(o.status.success(), "{}", text(&o.stderr));
        (p, o)
    })
}

fn tiny_dir() -> &'static str {
    tiny().0.to_str().unwrap()
}

fn demo_config() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/demo.toml")).unwrap()
}

/// Significant digits of a decimal or scientific number as printed (`0.01235` has 4).
fn significant_digits(s: &str) -> usize {
    let mantissa = s.trim_start_matches('-').split(['e', 'E']).next().unwrap_or("");
    let digits: String = mantissa.chars().filter(|c| *c != '.').collect();
    digits.trim_start_matches('0').len()
}

#[test]
fn simulate_json_is_the_summary() {
    let (dir, o) = tiny();
    let v = one_json(o);
    assert_eq!(v["info"]["preset"], "tiny");
    assert_eq!(v["info"]["seed"], 1);
    assert_eq!(v["info"]["n_views"], 36);
    assert!(v["info"]["n_heads"].as_u64().unwrap() > 0, "{v}");
    assert_eq!(v["timings"]["render_s"].as_array().unwrap().len(), 36);
    assert!(v["timings"]["total_s"].as_f64().unwrap() > 0.0);
    assert!(dir.join("sparse/0").is_dir());
}

/// Data-driven: each command with `--json` prints one document whose fields (JSON pointer,
/// expected value) are the figures of its human output.
#[test]
fn json_commands_print_one_document_with_their_figures() {
    let tmp = tempfile::tempdir().unwrap();
    let out = |n: &str| tmp.path().join(n).to_str().unwrap().to_string();
    let (train_out, process_out) = (out("train"), out("process"));
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/demo.toml");
    let cases: Vec<(Vec<&str>, Vec<(&str, Value)>)> = vec![
        (
            vec![
                "train",
                tiny_dir(),
                "--out",
                &train_out,
                "--steps",
                "20",
                "--seed",
                "2",
                "--backend",
                "cpu",
                "--json",
            ],
            vec![
                ("/steps", 20.into()),
                ("/seed", 2.into()),
                ("/backend", "cpu".into()),
                ("/eval_split", "rig cameras 11 and 12 at every position".into()),
            ],
        ),
        (
            vec!["process", tiny_dir(), "--out", &process_out, "--steps", "20", "--seed", "1", "--json"],
            vec![
                ("/stages/0/stage", "detect".into()),
                ("/stages/0/status", "ran".into()),
                ("/summary/schema", "wheat3dgs.plot-summary/1".into()),
                ("/metrics/train/steps", 20.into()),
                ("/result_dir", process_out.as_str().into()),
            ],
        ),
        (
            vec!["check-config", config.to_str().unwrap(), "--json"],
            vec![
                ("/valid", true.into()),
                ("/errors", Value::Array(vec![])),
                ("/rig", "sim-rig".into()),
                ("/file", config.to_str().unwrap().into()),
            ],
        ),
    ];
    for (args, fields) in cases {
        let o = wheatd(&args);
        assert!(o.status.success(), "{args:?}: {}", text(&o.stderr));
        let v = one_json(&o);
        for (ptr, want) in fields {
            assert_eq!(v.pointer(ptr), Some(&want), "{args:?} {ptr}: {v}");
        }
    }
    // The train document is metrics.json as written.
    let m: Value =
        serde_json::from_slice(&std::fs::read(Path::new(&train_out).join("metrics.json")).unwrap()).unwrap();
    let o = wheatd(&[
        "train",
        tiny_dir(),
        "--out",
        &train_out,
        "--steps",
        "20",
        "--seed",
        "2",
        "--backend",
        "cpu",
        "--json",
        "-q",
    ]);
    let v = one_json(&o);
    assert_eq!(v["held_out"], m["held_out"]);
    assert_eq!(v["final_loss"], m["final_loss"]);
}

/// Data-driven: (what to change in demo.toml, the key path the error must name).
#[test]
fn check_config_json_names_each_bad_key_and_exits_2() {
    let cases = [
        ("url = \"mqtt://127.0.0.1:1883\"", "url = \"http://x\"", "mqtt.url"),
        ("steps = 2000", "steps = 0", "pipeline.steps"),
        ("tolerance_m = 0.005", "tolerance_m = -1.0", "rig.motion.tolerance_m"),
    ];
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("wheatd.toml");
    for (from, to, key) in cases {
        let text_in = demo_config();
        assert!(text_in.contains(from), "fixture lost {from:?}");
        std::fs::write(&path, text_in.replacen(from, to, 1)).unwrap();
        let o = wheatd(&["check-config", path.to_str().unwrap(), "--json"]);
        assert_eq!(o.status.code(), Some(2), "{key}: {}", text(&o.stderr));
        let v = one_json(&o);
        assert_eq!(v["valid"], false, "{v}");
        assert_eq!(v["file"], path.to_str().unwrap());
        assert_eq!(v["rig"], Value::Null);
        let errors = v["errors"].as_array().unwrap();
        let e = errors.iter().find(|e| e["path"] == key).unwrap_or_else(|| panic!("no error at {key}: {v}"));
        assert!(!e["message"].as_str().unwrap().is_empty(), "{v}");
    }
    // A file that does not exist: invalid, exit 2, still one document.
    let o = wheatd(&["check-config", dir.path().join("nope.toml").to_str().unwrap(), "--json"]);
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(one_json(&o)["valid"], false);
}

/// Data-driven: `--device` with a backend that has no device is a one-line usage error, found
/// before any input is read.
#[test]
fn device_with_the_cpu_backend_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("o");
    let out = out.to_str().unwrap();
    let nope = dir.path().join("nope");
    let nope = nope.to_str().unwrap();
    let want = "--device applies to the vulkan backend; --backend cpu was chosen";
    let cases: Vec<Vec<&str>> = vec![
        vec!["train", nope, "--out", out, "--backend", "cpu", "--device", "0"],
        vec!["segment", nope, nope, "--backend", "cpu", "--device", "0"],
        // cpu is segment's default backend (train's and process's is auto, which takes --device).
        vec!["segment", nope, nope, "--device", "gpu"],
        vec!["process", nope, "--out", out, "--backend", "cpu", "--device", "0"],
    ];
    for args in cases {
        let o = wheatd(&args);
        let err = text(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert_eq!(err.trim_end(), format!("error: {want}"), "{args:?}");
        assert!(o.stdout.is_empty(), "{args:?}");
    }
    assert!(!Path::new(out).exists());
}

/// Data-driven: (environment, whether stderr may hold ANSI escapes). `CLICOLOR_FORCE` makes the
/// non-terminal stderr of a test colour what `NO_COLOR` must then turn off.
#[test]
fn no_color_turns_off_ansi_on_stderr() {
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/demo.toml");
    let cases: &[(&[(&str, &str)], bool)] = &[
        (&[], false),
        (&[("CLICOLOR_FORCE", "1")], true),
        (&[("CLICOLOR_FORCE", "1"), ("NO_COLOR", "1")], false),
        // Set but empty: no effect (no-color.org).
        (&[("CLICOLOR_FORCE", "1"), ("NO_COLOR", "")], true),
        (&[("NO_COLOR", "1")], false),
    ];
    for &(env, ansi) in cases {
        let o = wheatd_env(&["-v", "check-config", config.to_str().unwrap()], env);
        assert!(o.status.success(), "{env:?}");
        let err = text(&o.stderr);
        assert!(err.contains("DEBUG") && err.contains("wheatd"), "{env:?}: no log line: {err}");
        assert_eq!(err.contains("\x1b["), ansi, "{env:?}: {err:?}");
    }
}

/// Data-driven: (flags, environment, whether a debug line shows, whether an info line shows).
#[test]
fn quiet_and_verbose_set_the_log_level_unless_rust_log_is_set() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("o");
    let out = out.to_str().unwrap();
    let cases: &[(&[&str], &[(&str, &str)], bool, bool)] = &[
        (&[], &[], false, true),
        (&["-q"], &[], false, false),
        (&["--quiet"], &[], false, false),
        (&["-v"], &[], true, true),
        (&["-vv"], &[], true, true),
        (&["-v"], &[("RUST_LOG", "warn")], false, false),
        (&["-q"], &[("RUST_LOG", "debug")], true, false),
    ];
    for &(flags, env, debug, info) in cases {
        let mut args = flags.to_vec();
        args.extend(["train", tiny_dir(), "--out", out, "--steps", "10"]);
        let o = wheatd_env(&args, env);
        let err = text(&o.stderr);
        assert!(o.status.success(), "{args:?}: {err}");
        assert_eq!(err.contains("DEBUG"), debug, "{args:?} {env:?}: {err}");
        // Without a terminal the progress goes to the info log, and -q drops it altogether.
        assert_eq!(err.contains(" INFO ") && err.contains("steps/s"), info, "{args:?} {env:?}: {err}");
        if flags.contains(&"-q") || flags.contains(&"--quiet") {
            assert!(!err.contains("steps/s"), "{args:?} {env:?}: {err}");
        }
        // The summary on stdout is not a log line: -q keeps it.
        assert!(text(&o.stdout).contains("final loss"), "{args:?}");
    }
    let o = wheatd(&["-q", "-v", "check-config", "x.toml"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o.stderr));
}

#[test]
fn loss_is_printed_to_4_significant_digits() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("o");
    let o = wheatd(&["train", tiny_dir(), "--out", out.to_str().unwrap(), "--steps", "20", "-q"]);
    let stdout = text(&o.stdout);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let figure = stdout
        .split("final loss ")
        .nth(1)
        .and_then(|r| r.split(',').next())
        .unwrap_or_else(|| panic!("no final loss: {stdout}"));
    assert_eq!(significant_digits(figure), 4, "{figure:?} in {stdout}");
    let printed: f64 = figure.parse().unwrap();
    let m: Value = serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    let exact = m["final_loss"].as_f64().unwrap();
    assert!(exact > 0.0 && ((printed - exact) / exact).abs() < 5e-4, "{printed} vs {exact}");
}

#[test]
fn significant_digits_counts_as_written() {
    for (s, n) in [("0.01235", 4), ("1.235", 4), ("12.35", 4), ("0.0123", 3), ("1.235e-5", 4), ("0.12345", 5)]
    {
        assert_eq!(significant_digits(s), n, "{s}");
    }
}

/// Regression: `println!` panicked ("failed printing to stdout: Broken pipe", with a
/// backtrace under RUST_BACKTRACE) when stdout was a pipe its reader had closed
/// (`wheatd check-config F --json | head -c 1`). A one-shot command now ends on SIGPIPE, quietly.
#[test]
fn a_closed_stdout_ends_a_command_quietly_not_with_a_panic() {
    use std::os::unix::process::ExitStatusExt;
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/demo.toml");
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let o = Command::new(env!("CARGO_BIN_EXE_wheatd"))
        .args(["check-config", config.to_str().unwrap(), "--json"])
        .env("RUST_BACKTRACE", "1")
        .stdout(writer)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("panicked") && !err.contains("Broken pipe"), "{err}");
    assert_eq!(o.status.signal(), Some(libc::SIGPIPE), "{:?}: {err}", o.status);
}

/// `bench-splat --scene` (issue 19): the real training loop of a dataset folder on both
/// backends (lavapipe here), one row each with its held-out PSNR; a folder that is not a
/// dataset is a one-line error.
#[test]
fn bench_splat_benchmarks_a_dataset_folder() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("tiny");
    let ds_s = ds.to_str().unwrap();
    let o = wheatd(&["simulate", "--preset", "tiny", "--seed", "2", "--out", ds_s]);
    assert!(o.status.success());
    let o = wheatd(&["bench-splat", "--steps", "3", "--gaussians", "3000", "--json", "--scene", ds_s]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let v = one_json(&o);
    let rows = v["rows"].as_array().unwrap();
    let backends: Vec<&str> = rows.iter().map(|r| r["backend"].as_str().unwrap()).collect();
    // With a Vulkan device (lavapipe in CI) a Vulkan row, then the CPU's.
    assert_eq!(backends.last(), Some(&"cpu"), "{v}");
    assert_eq!(rows.len(), if v["device"].is_string() { 2 } else { 1 }, "{v}");
    for r in rows {
        assert_eq!(
            (r["steps"].as_u64(), r["width"].as_u64(), r["height"].as_u64()),
            (Some(3), Some(160), Some(121))
        );
        assert!(r["steps_per_s"].as_f64().unwrap() > 0.0 && r["psnr"].as_f64().unwrap() > 5.0, "{r}");
        assert!(r["gaussians"].as_u64().unwrap() <= 3000);
    }
    let o = wheatd(&["bench-splat", "--steps", "3", "--scene", dir.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    let err = text(&o.stderr);
    let errors: Vec<&str> = err.lines().filter(|l| l.starts_with("error")).collect();
    assert!(errors.len() == 1 && errors[0].contains("sparse/0"), "{err}");
}

/// `scripts/gpu-bench.sh` (issue 19) end to end with this build's binary, on a small scene and
/// a short training: one JSON file with the bench rows, the training's figures and the device
/// (lavapipe here, or none: then its error and the CPU's rows).
#[test]
fn gpu_bench_script_writes_one_json_of_its_figures() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("gpu.json");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/gpu-bench.sh");
    let o = Command::new("bash")
        .arg(&script)
        .arg(&out)
        .env("WHEATD", env!("CARGO_BIN_EXE_wheatd"))
        .envs([("PRESET", "tiny"), ("STEPS", "20"), ("GAUSSIANS", "2000"), ("MAX_GAUSSIANS", "5000")])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}{}", text(&o.stdout), text(&o.stderr));
    let v: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(v["schema"], "wheat3dgs.gpu-bench/1");
    let rows = v["bench_splat"].as_array().unwrap();
    assert!(
        !rows.is_empty()
            && rows.iter().all(|r| r["gaussians"] == 2000 && r["steps_per_s"].as_f64().unwrap() > 0.0)
    );
    assert!(v["vulkan_device"].is_string() != v["vulkan_error"].is_string(), "a device or why not: {v}");
    assert_eq!(v["train"]["steps"], 20);
    assert!(v["train"]["psnr"].as_f64().unwrap() > 0.0, "{v}");
    assert!(text(&o.stdout).contains("steps/s, held-out PSNR"), "{}", text(&o.stdout));
}
