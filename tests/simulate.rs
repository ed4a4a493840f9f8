//! `wheatd simulate`: a complete dataset, byte-identical for the same seed, readable by the
//! dataset reader, with one-line errors for bad usage.

use std::path::Path;
use std::process::Command;

use wheat3dgs::store::dataset::Dataset;

#[path = "files/mod.rs"]
mod files;

fn simulate(out: &Path, seed: u64) {
    let st = Command::new(env!("CARGO_BIN_EXE_wheatd"))
        .args(["simulate", "--preset", "tiny", "--seed", &seed.to_string(), "--out"])
        .arg(out)
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
}

#[test]
fn same_seed_gives_byte_identical_datasets() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (dir.path().join("a"), dir.path().join("b"), dir.path().join("c"));
    simulate(&a, 7);
    simulate(&b, 7);
    simulate(&c, 8);
    let (ta, tb, tc) = (files::tree(&a), files::tree(&b), files::tree(&c));
    assert_eq!(ta.keys().collect::<Vec<_>>(), tb.keys().collect::<Vec<_>>());
    for (k, v) in &ta {
        assert!(v == &tb[k], "{k} differs between two runs with the same seed");
    }
    for required in [
        "plot.json",
        "transforms.json",
        "sparse/0/cameras.txt",
        "sparse/0/images.txt",
        "sparse/0/points3D.txt",
        "gt/heads.csv",
        "images/p1_c01.png",
        "gt/masks/p3_c12.json",
    ] {
        assert!(ta.contains_key(required), "missing {required}");
    }
    assert_ne!(ta["images/p1_c01.png"], tc["images/p1_c01.png"], "another seed must give another plot");
    assert_ne!(ta["gt/heads.csv"], tc["gt/heads.csv"]);
}

#[test]
fn the_dataset_reads_back_with_36_views_and_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    simulate(dir.path(), 1);
    let ds = Dataset::open(dir.path()).unwrap();
    assert_eq!(ds.views.len(), 36);
    assert_eq!(ds.held_out_views().count(), 6);
    let plot = ds.plot.as_ref().expect("plot.json");
    assert_eq!(plot.rows.len(), 6);
    assert!(!ds.points3d.is_empty());
    let heads = ds.gt_heads().unwrap().expect("gt/heads.csv");
    assert!(heads.len() >= 20, "tiny has tens of heads, found {}", heads.len());
    for v in &ds.views {
        let img = ds.load_image(&v.name).unwrap();
        assert_eq!((img.width(), img.height()), (v.intrinsics.width, v.intrinsics.height));
        let masks = ds.gt_masks(&v.name).unwrap().expect("gt masks for every view");
        for inst in &masks.instances {
            assert!(heads.iter().any(|h| h.id == inst.id), "mask id {} is not a head", inst.id);
        }
    }
    let samples = ds.gt_head_samples(heads[0].id).unwrap().expect("gt/heads/<id>.ply");
    assert!(samples.len() > 100);
}

#[test]
fn bad_preset_is_a_usage_error() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_wheatd"))
        .args(["simulate", "--preset", "huge", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("huge") && err.contains("tiny"), "{err}");
}

#[test]
fn unwritable_output_is_a_one_line_runtime_error() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a-file");
    std::fs::write(&file, b"x").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_wheatd"))
        .args(["simulate", "--preset", "tiny", "--out"])
        .arg(file.join("sub"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("a-file"), "{err}");
}
