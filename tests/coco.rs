//! COCO export and import (issue 18 item 6): `wheatd detect` writes `masks.coco.json` that the
//! real `pycocotools` (pip, installed by .ci/test) loads with every mask decoding to the pixels of
//! our `masks/<view>.json`; `wheatd detect --import-coco` reads such a file back into
//! `masks/<view>.json`; a file an importer cannot use is a one-line error that writes nothing;
//! `wheatd detect --out DIR` writes all of it under DIR.

use std::path::Path;
use std::process::Command;

use wheat3dgs::sim::Preset;
use wheat3dgs::store::dataset::Dataset;
use wheat3dgs::store::masks::ViewMasks;

#[path = "files/mod.rs"]
mod files;

fn wheatd(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_wheatd")).args(args).env("RUST_LOG", "error").output().unwrap()
}

fn masks_of(ds: &Path) -> Vec<ViewMasks> {
    let d = Dataset::open(ds).unwrap();
    d.views.iter().map(|v| d.masks(&v.name).unwrap().unwrap_or_else(|| panic!("{} masks", v.name))).collect()
}

#[test]
fn detections_as_coco_load_in_pycocotools_and_import_back_to_the_same_masks() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("tiny");
    wheat3dgs::sim::write_dataset(Preset::Tiny, 3, &ds).unwrap();
    let o = wheatd(&["detect", ds.to_str().unwrap(), "--no-overlay"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let coco = ds.join("masks.coco.json");
    let ours = masks_of(&ds);
    let total: usize = ours.iter().map(|v| v.instances.len()).sum();
    assert!(total > 0, "the detector found something to export");

    // pycocotools: the file loads; one image per view, every annotation decodes to its area.
    let script = r#"
import json, sys
from pycocotools.coco import COCO
c = COCO(sys.argv[1])
out = {"images": {}, "cats": [c.cats[k]["name"] for k in sorted(c.cats)]}
for img_id, img in c.imgs.items():
    anns = c.loadAnns(c.getAnnIds(imgIds=[img_id]))
    out["images"][img["file_name"]] = [[int(c.annToMask(a).sum()), a["area"]] for a in anns]
print(json.dumps(out))
"#;
    let py = Command::new("python3").args(["-c", script]).arg(&coco).output().expect("python3");
    assert!(py.status.success(), "pycocotools: {}", String::from_utf8_lossy(&py.stderr));
    // COCO() prints its progress to stdout first; the JSON is the last line.
    let stdout = String::from_utf8_lossy(&py.stdout);
    let v: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap_or_default()).unwrap();
    assert_eq!(v["cats"], serde_json::json!(["wheat_head"]));
    let images = v["images"].as_object().unwrap();
    assert_eq!(images.len(), ours.len());
    for vm in &ours {
        let anns = images[&format!("{}.png", vm.view)].as_array().unwrap();
        assert_eq!(anns.len(), vm.instances.len(), "{}", vm.view);
        for (a, inst) in anns.iter().zip(&vm.instances) {
            let decoded = a[0].as_u64().unwrap();
            assert_eq!(decoded, inst.area, "{}: pycocotools decodes the mask to its pixels", vm.view);
            assert_eq!(a[1].as_f64().unwrap(), inst.area as f64);
        }
    }

    // Import into a copy without masks: the same masks (ids renumbered 1.., in the same order).
    let copy = dir.path().join("copy");
    wheat3dgs::sim::write_dataset(Preset::Tiny, 3, &copy).unwrap();
    let o = wheatd(&["detect", copy.to_str().unwrap(), "--import-coco", coco.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains(&format!("36 views, {total} instances imported from")), "{out}");
    let back = masks_of(&copy);
    for (a, b) in ours.iter().zip(&back) {
        assert_eq!(a.instances.len(), b.instances.len(), "{}", a.view);
        for (x, y) in a.instances.iter().zip(&b.instances) {
            assert_eq!((x.segmentation.clone(), x.area, x.bbox), (y.segmentation.clone(), y.area, y.bbox));
            assert!((x.score - y.score).abs() < 1e-12);
        }
    }
}

/// DESIGN §4 round 2: `wheatd detect DATASET --out DIR` writes the masks, overlays and COCO
/// file under DIR and leaves the dataset as it was.
#[test]
fn detect_with_out_writes_under_it_and_leaves_the_dataset_alone() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("tiny");
    wheat3dgs::sim::write_dataset(Preset::Tiny, 3, &ds).unwrap();
    let before = files::tree(&ds);
    let out = dir.path().join("detections");
    let o = wheatd(&["detect", ds.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(files::tree(&ds), before, "nothing written into the dataset");
    for f in ["masks.coco.json", "masks/p1_c01.json", "masks/overlay/p1_c01.png", "masks/p3_c12.json"] {
        assert!(out.join(f).is_file(), "{f}");
    }
}

#[test]
fn unusable_coco_files_are_one_line_errors_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("tiny");
    wheat3dgs::sim::write_dataset(Preset::Tiny, 3, &ds).unwrap();
    let write = |name: &str, v: serde_json::Value| {
        let p = dir.path().join(name);
        std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
        p
    };
    let image = serde_json::json!({"id": 1, "file_name": "p1_c01.png", "width": 160, "height": 121});
    let ann = |seg: serde_json::Value| serde_json::json!({"id": 7, "image_id": 1, "category_id": 1, "segmentation": seg, "area": 1.0, "bbox": [0, 0, 1, 1], "iscrowd": 0});
    let cats = serde_json::json!([{"id": 1, "name": "wheat_head"}]);
    let cases = [
        (
            write(
                "poly.json",
                serde_json::json!({"images": [image], "annotations": [ann(serde_json::json!([[0, 0, 5, 0, 5, 5]]))], "categories": cats}),
            ),
            "annotation 7: polygon segmentation is not supported; export the masks as RLE",
        ),
        (
            write(
                "other.json",
                serde_json::json!({"images": [{"id": 1, "file_name": "IMG_1.jpg", "width": 160, "height": 121}], "annotations": [], "categories": cats}),
            ),
            "image \"IMG_1\" is not a view of the dataset",
        ),
        (
            write(
                "size.json",
                serde_json::json!({"images": [{"id": 1, "file_name": "p1_c01.png", "width": 80, "height": 60}], "annotations": [], "categories": cats}),
            ),
            "image \"p1_c01\" is 80x60, the dataset's view is 160x121",
        ),
        (write("junk.json", serde_json::json!({"images": 3})), "junk.json"),
    ];
    for (file, want) in cases {
        let o = wheatd(&["detect", ds.to_str().unwrap(), "--import-coco", file.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains(want), "{err}\nwanted: {want}");
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(!ds.join("masks").exists(), "nothing written for {}", file.display());
    }
}
