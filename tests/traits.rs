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

    // --json: the same heads and rows as the files, one document on stdout.
    let o = wheatd(&[
        "traits",
        s(&ds.join("gt/heads")),
        "--out",
        s(&out),
        "--plot",
        s(&ds.join("plot.json")),
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["heads"].as_array().unwrap().len(), est.len());
    assert_eq!(v["heads"][0]["id"], est[0].id);
    assert_eq!(v["rows"].as_array().unwrap().len(), 6);
    assert!(v["anova"]["length_cm"]["F"].as_f64().unwrap() > 0.0, "{v}");
    assert!(v["unmeasured"].as_array().unwrap().is_empty());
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

#[test]
fn traits_of_a_labelled_model_use_centres_or_splat_samples() {
    use wheat3dgs::splat::ply::{save_ply, InstanceType, Instances};
    use wheat3dgs::splat::{Gaussian, Gaussians};
    // Two ground-truth heads of `tiny` as models: one 1 mm Gaussian per surface sample, labelled
    // with the head's id, plus unlabelled ground.
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    write_dataset(Preset::Tiny, 5, &ds).unwrap();
    let mut g = Gaussians::default();
    let mut labels = Vec::new();
    for id in [3u32, 8] {
        let pts = wheat3dgs::store::ply::read_ply_points(ds.join(format!("gt/heads/{id}.ply"))).unwrap();
        for p in pts {
            g.push(&Gaussian {
                position: p,
                log_scale: [0.001f32.ln(); 3],
                opacity_logit: 2.0,
                ..Gaussian::default()
            });
            labels.push(id);
        }
    }
    for i in 0..200 {
        let x = i as f32 * 0.003;
        g.push(&Gaussian { position: [x, 0.2, 0.0], log_scale: [0.01f32.ln(); 3], ..Gaussian::default() });
        labels.push(0);
    }
    let model = dir.path().join("gaussians.ply");
    save_ply(&model, &g, Some(&Instances { labels, ty: InstanceType::U32 })).unwrap();
    let mut lengths = Vec::new();
    for cloud in ["centres", "splats"] {
        let out = dir.path().join(format!("{cloud}.csv"));
        let o = wheatd(&["traits", s(&model), "--head-cloud", cloud, "--out", s(&out)]);
        assert!(o.status.success(), "{cloud}: {}", String::from_utf8_lossy(&o.stderr));
        let est = read_heads_csv(&out).unwrap();
        assert_eq!(est.iter().map(|h| h.id).collect::<Vec<_>>(), [3, 8], "{cloud}");
        lengths.push(est.iter().map(|h| h.length_cm.expect("measured")).collect::<Vec<_>>());
    }
    // Against the ground truth: the 1 000 centres come out short as in the test above (within
    // 25 %); the 5 000 splat samples lose less to trimming and outlier removal (within 12 %).
    let gt = read_heads_csv(ds.join("gt/heads.csv")).unwrap();
    for (k, id) in [3u32, 8].iter().enumerate() {
        let truth = gt.iter().find(|h| h.id == *id).unwrap().length_cm.unwrap();
        let (c, sp) = (lengths[0][k], lengths[1][k]);
        eprintln!("head {id}: length gt {truth:.2} cm, centres {c:.2}, splats {sp:.2}");
        assert!((c - truth).abs() <= 0.25 * truth, "head {id}: centres {c} cm vs gt {truth}");
        assert!((sp - truth).abs() <= 0.12 * truth, "head {id}: splats {sp} cm vs gt {truth}");
    }
    // A model without instance labels: one line saying what was expected.
    let plain = dir.path().join("plain.ply");
    save_ply(&plain, &g, None).unwrap();
    let o = wheatd(&["traits", s(&plain), "--out", s(&dir.path().join("x.csv"))]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("expected an `instance` property") && err.trim().lines().count() == 1, "{err}");
}

/// Guards issue 17: `eval traits` with nothing to compare (no shared id, every centre 10 m
/// away, a header-only table) is a one-line error and exit 1, not an empty report that passes.
#[test]
fn eval_traits_with_no_matched_head_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    write_dataset(Preset::Tiny, 2, &ds).unwrap();
    let gt = ds.join("gt/heads.csv");
    let mut moved = read_heads_csv(&gt).unwrap();
    for h in &mut moved {
        h.id += 10_000;
        h.centre[0] += 10.0;
    }
    let far = dir.path().join("far.csv");
    wheat3dgs::store::heads::write_heads_csv(&far, &moved).unwrap();
    let header_only = dir.path().join("empty.csv");
    std::fs::write(&header_only, format!("{}\n", wheat3dgs::store::heads::HEADS_CSV_HEADER)).unwrap();
    for (pred, by) in [(&far, "id"), (&far, "centre"), (&header_only, "centre")] {
        for json in [false, true] {
            let mut args = vec!["eval", "traits", "--pred", s(pred), "--ref", s(&gt), "--match", by];
            if json {
                args.push("--json");
            }
            let o = wheatd(&args);
            let err = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(1), "{args:?}: {err}");
            assert_eq!(err.trim().lines().count(), 1, "{err}");
            assert!(err.contains("matched") && err.contains(s(pred)), "{err}");
            assert!(o.stdout.is_empty(), "no report for nothing: {}", String::from_utf8_lossy(&o.stdout));
        }
    }
}
