//! `wheatd eval budget`: the error budget on the simulator's `tiny` preset — every stage and
//! trait method present, each stage's figures against ground truth within the tolerances below
//! (so a change that reintroduces a bias fails), the table and JSON, and bad input.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use wheat3dgs::phenotype::{Trait, TraitMethod};
use wheat3dgs::pipeline::budget::{budget, BudgetOptions, BudgetReport, StageBudget};
use wheat3dgs::pipeline::ProcessOptions;
use wheat3dgs::sim::Preset;

/// Training steps of the test's pipeline run (`tiny` trains 1 000 in about a minute; at 300 its
/// heads of a few pixels are not reconstructed yet and stages c and d find almost none).
const STEPS: u64 = 1000;

fn tmp_root() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| tempfile::tempdir().unwrap()).path()
}

fn tiny() -> &'static Path {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| {
        let p = tmp_root().join("tiny");
        wheat3dgs::sim::write_dataset(Preset::Tiny, 2, &p).unwrap();
        p
    })
}

fn run() -> &'static BudgetReport {
    static R: OnceLock<BudgetReport> = OnceLock::new();
    R.get_or_init(|| {
        let opts = BudgetOptions {
            result: None,
            process: ProcessOptions::new(STEPS, 2),
            methods: vec![TraitMethod::Reference, TraitMethod::Extent],
        };
        budget(tiny(), &tmp_root().join("budget"), &opts).unwrap()
    })
}

fn stage<'a>(r: &'a BudgetReport, name: &str, m: TraitMethod) -> &'a StageBudget {
    r.stages.iter().find(|s| s.stage == name && s.method == m).unwrap_or_else(|| panic!("no {name} {m:?}"))
}

fn bias(s: &StageBudget, t: Trait) -> f64 {
    s.traits.iter().find(|x| x.trait_ == t).and_then(|x| x.median_bias_pct).expect("bias")
}

fn mape(s: &StageBudget, t: Trait) -> f64 {
    s.traits.iter().find(|x| x.trait_ == t).and_then(|x| x.mape).expect("mape")
}

#[test]
fn budget_has_every_stage_and_method_and_writes_its_files() {
    let r = run();
    let names: Vec<(&str, TraitMethod)> = r.stages.iter().map(|s| (s.stage.as_str(), s.method)).collect();
    for st in ["a_surface", "b_gt_model", "c_trained_gt_masks", "d_pipeline"] {
        for m in [TraitMethod::Reference, TraitMethod::Extent] {
            assert!(names.contains(&(st, m)), "{st} {m:?} missing: {names:?}");
            let csv = tmp_root().join("budget").join(format!("{st}-{}", m.name())).join("heads.csv");
            assert!(csv.is_file(), "{}", csv.display());
        }
    }
    let back: BudgetReport =
        serde_json::from_slice(&std::fs::read(tmp_root().join("budget/budget.json")).unwrap()).unwrap();
    let key = |b: &BudgetReport| -> Vec<(String, TraitMethod, usize, usize)> {
        b.stages.iter().map(|s| (s.stage.clone(), s.method, s.heads, s.matched)).collect()
    };
    assert_eq!(key(&back), key(r));
    let report = std::fs::read_to_string(r.result.join("report.html")).unwrap();
    assert!(report.contains("Error budget") && report.contains("c_trained_gt_masks"));
    let table = r.table();
    assert_eq!(table.len(), r.stages.len() + 2, "{table:?}");
}

/// Stage a (exact surfaces): every head measured and matched by id. The reference method reads
/// short (its percentile-trimmed curve: -9 % on `small`, -20 % on `tiny`'s coarser samples);
/// the extent method must be true to size: |median bias| < 3 % length, < 4 % width, < 8 %
/// volume (measured on tiny seed 2: -2.2, -1.1, -3.7 %).
#[test]
fn exact_surfaces_are_measured_true_to_size_by_the_extent_method() {
    let r = run();
    let a = stage(r, "a_surface", TraitMethod::Reference);
    assert_eq!((a.recall, a.precision), (1.0, 1.0));
    assert!((-25.0..-3.0).contains(&bias(a, Trait::Length)), "{a:?}");
    let e = stage(r, "a_surface", TraitMethod::Extent);
    assert!(bias(e, Trait::Length).abs() < 3.0, "{e:?}");
    assert!(mape(e, Trait::Length) < 3.0, "{e:?}");
    assert!(bias(e, Trait::Width).abs() < 4.0, "{e:?}");
    assert!(bias(e, Trait::Volume).abs() < 8.0, "{e:?}");
}

/// Stage b (a model built from the ground truth, lifted with gt masks). On `tiny` (heads of a
/// few pixels) the association finds ~70 % of the heads (0.69 recall, 0.60 precision measured)
/// and lifting loses their tips (length -45 %), but the extent method reads their width true
/// (-1.7 % measured): guarded at recall and precision >= 0.5, |width bias| < 10 %, length bias
/// above -60 %.
#[test]
fn ground_truth_model_heads_are_found_and_their_width_is_true() {
    let r = run();
    let b = stage(r, "b_gt_model", TraitMethod::Extent);
    assert!(b.recall >= 0.5 && b.precision >= 0.5, "{b:?}");
    assert!(bias(b, Trait::Width).abs() < 10.0, "{b:?}");
    assert!(bias(b, Trait::Length) > -60.0, "{b:?}");
}

/// Stages c and d run on the trained model: they find heads, every matched head is measured,
/// and the figures are finite (their accuracy on `small` is the README's table, not a test).
/// Measured on tiny seed 2, 1 000 steps: c (gt masks) 12 of 36 heads matched, precision 0.86
/// (7 and 0.50 when training does not weight the detector's recall-oriented `masks/weight/`,
/// so this guards them); d (detected masks, recall 0.06 on heads this small) 3 matched,
/// precision 0.60. Guarded at c recall >= 0.25 and precision >= 0.6, d >= 2 matched.
#[test]
fn trained_model_stages_find_and_measure_heads() {
    let r = run();
    let c = stage(r, "c_trained_gt_masks", TraitMethod::Extent);
    assert!(c.recall >= 0.25 && c.precision >= 0.6, "{c:?}");
    let d = stage(r, "d_pipeline", TraitMethod::Extent);
    assert!(d.matched >= 2, "{d:?}");
    for s in [c, d] {
        assert!(s.heads >= s.matched, "{s:?}");
        assert!(s.traits.iter().all(|t| t.mape.is_some_and(f64::is_finite)), "{s:?}");
    }
}

fn wheatd(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_wheatd")).args(args).output().unwrap()
}

#[test]
fn budget_refuses_a_dataset_without_ground_truth_in_one_line() {
    let d = tmp_root().join("no-gt");
    wheat3dgs::sim::write_dataset(Preset::Tiny, 3, &d).unwrap();
    std::fs::remove_dir_all(d.join("gt")).unwrap();
    let out =
        wheatd(&["eval", "budget", d.to_str().unwrap(), "--out", tmp_root().join("x").to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("not a simulated dataset") && err.trim().lines().count() == 1, "{err}");
}

#[test]
fn budget_refuses_a_folder_that_is_not_a_result() {
    let empty = tmp_root().join("not-a-result");
    std::fs::create_dir_all(&empty).unwrap();
    let out = wheatd(&[
        "eval",
        "budget",
        tiny().to_str().unwrap(),
        "--out",
        tmp_root().join("y").to_str().unwrap(),
        "--result",
        empty.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("not a `wheatd process` result") && err.trim().lines().count() == 1, "{err}");
}
