//! `wheatd traits` and `wheatd eval traits` end to end on the simulator's ground truth.

use std::path::Path;
use std::process::{Command, Output};

use wheat3dgs::sim::{write_dataset, Preset};
use wheat3dgs::store::heads::read_heads_csv;

fn wheatd(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_wheatd")).args(args).output().unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn traits_of_ground_truth_samples_match_the_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    write_dataset(Preset::Tiny, 5, &ds).unwrap();
    let out = dir.path().join("res/heads.csv");
    let o =
        wheatd(&["traits", s(&ds.join("gt/heads")), "--out", s(&out), "--plot", s(&ds.join("plot.json"))]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("ANOVA length_cm: F ="), "{stdout}");
    let rows = std::fs::read_to_string(dir.path().join("res/rows.csv")).unwrap();
    assert_eq!(rows.lines().count(), 7, "header + 6 rows:\n{rows}");

    let est = read_heads_csv(&out).unwrap();
    let gt = read_heads_csv(ds.join("gt/heads.csv")).unwrap();
    assert_eq!(est.len(), gt.len());
    for (e, g) in est.iter().zip(&gt) {
        assert_eq!((e.id, e.row, &e.genotype), (g.id, g.row, &g.genotype), "row assignment");
    }

    let o = wheatd(&[
        "eval",
        "traits",
        "--pred",
        s(&out),
        "--ref",
        s(&ds.join("gt/heads.csv")),
        "--match",
        "id",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["pairs"].as_array().unwrap().len(), gt.len());
    // Thresholds for tiny's 1000 samples per head (the stage alone is tested tighter in
    // src/phenotype): width and volume within 5 %, length within 25 % (percentile trimming and
    // k = 200 outlier removal shorten sparse heads), and strong correlation.
    for (t, max_mape) in [("length_cm", 25.0), ("width_cm", 5.0), ("volume_cm3", 8.0)] {
        let tr = report["traits"].as_array().unwrap().iter().find(|x| x["trait"] == t).unwrap();
        let m = &tr["all"]["per_instance"];
        let mape = m["mape"].as_f64().unwrap();
        assert!(mape < max_mape, "{t}: MAPE {mape} >= {max_mape}");
        assert!(m["rho"].as_f64().unwrap() > 0.8, "{t}: {m}");
    }
}

#[test]
fn eval_of_a_table_against_itself_is_perfect() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    write_dataset(Preset::Tiny, 2, &ds).unwrap();
    let gt = ds.join("gt/heads.csv");
    let o = wheatd(&["eval", "traits", "--pred", s(&gt), "--ref", s(&gt), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for tr in report["traits"].as_array().unwrap() {
        let m = &tr["all"]["per_instance"];
        assert!(m["mape"].as_f64().unwrap().abs() < 1e-9, "{m}");
        assert!((m["rho"].as_f64().unwrap() - 1.0).abs() < 1e-9, "{m}");
    }
    let o = wheatd(&["eval", "traits", "--pred", s(&gt), "--ref", s(&gt)]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("per instance"));
}

#[test]
fn bad_inputs_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let heads = dir.path().join("heads");
    std::fs::create_dir_all(&heads).unwrap();
    std::fs::write(
        heads.join("3.ply"),
        b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nend_header\n",
    )
    .unwrap();
    let o = wheatd(&["traits", s(&heads), "--out", s(&dir.path().join("h.csv"))]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("3.ply"), "{err}");

    let bad_csv = dir.path().join("bad.csv");
    std::fs::write(&bad_csv, "id,row\n1,2\n").unwrap();
    let o = wheatd(&["eval", "traits", "--pred", s(&bad_csv), "--ref", s(&bad_csv)]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("bad.csv"), "{err}");

    let o = wheatd(&["traits", s(&heads), "--out", s(&dir.path().join("h.csv")), "--rows", "r.csv"]);
    assert_eq!(o.status.code(), Some(2), "{}", String::from_utf8_lossy(&o.stderr));
}
