//! 2D perception against the real ONNX Runtime (the `onnxruntime` wheel's library, found through
//! `ORT_DYLIB_PATH` as `.ci/test` sets it) with the tiny models of `tests/models` (see
//! `make_tiny_models.py` there for what each computes), the classical detector against the
//! simulator's ground truth, `wheatd detect` end to end, and the one-line errors for bad inputs.

use std::path::{Path, PathBuf};
use std::process::Command;

use image::{Rgb, RgbImage};
use wheat3dgs::perceive::boxes::BBox;
use wheat3dgs::perceive::{
    detect_dataset, eval, Detection, Detector, PerceiveConfig, RuntimeConfig, SamConfig, SamSegmenter,
    Segmenter, Tiling, YoloConfig, YoloV5Detector,
};
use wheat3dgs::sim::Preset;
use wheat3dgs::store::dataset::Dataset;
use wheat3dgs::store::masks::ViewMasks;

fn model(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/models").join(name)
}

fn yolo(cfg: YoloConfig) -> YoloV5Detector {
    let cfg = YoloConfig { model: Some(model("yolo_tiny.onnx")), ..cfg };
    YoloV5Detector::open(&cfg, &RuntimeConfig::default()).unwrap_or_else(|e| panic!("{e}"))
}

fn sam(cfg: SamConfig) -> SamSegmenter {
    let cfg = SamConfig {
        encoder: Some(model("sam_tiny_encoder.onnx")),
        decoder: Some(model("sam_tiny_decoder.onnx")),
        ..cfg
    };
    SamSegmenter::open(&cfg, &RuntimeConfig::default()).unwrap_or_else(|e| panic!("{e}"))
}

/// Paints the 8x8 cell (row, col) of the tiny YOLO's grid (image pixels, 64x64 at scale 1).
fn paint(img: &mut RgbImage, x0: u32, y0: u32, w: u32, h: u32, c: [u8; 3]) {
    for y in y0..y0 + h {
        for x in x0..x0 + w {
            img.put_pixel(x, y, Rgb(c));
        }
    }
}

fn assert_box(b: &BBox, e: [f32; 4], tol: f32) {
    let got = [b.x0, b.y0, b.x1, b.y1];
    assert!(got.iter().zip(&e).all(|(g, e)| (g - e).abs() <= tol), "box {got:?}, expected {e:?} (tol {tol})");
}

fn sorted(mut d: Vec<Detection>) -> Vec<Detection> {
    d.sort_by(|a, b| a.bbox.y0.total_cmp(&b.bbox.y0).then(a.bbox.x0.total_cmp(&b.bbox.x0)));
    d
}

#[test]
fn yolo_decode_hand_computed_through_the_runtime() {
    let mut det = yolo(YoloConfig::default());
    assert_eq!(det.input_size(), 64);
    let mut img = RgbImage::new(64, 64);
    // Cell (row 2, col 3): R 1.0, G 0.8, B 0.2 → obj 1, class 0.8, score 0.8, w = h = 8 + 3.2,
    // centre (28, 20).
    paint(&mut img, 24, 16, 8, 8, [255, 204, 51]);
    // Cell (5, 6): score 1.0 * 0.4 = 0.4, below 0.5.
    paint(&mut img, 48, 40, 8, 8, [255, 102, 0]);
    let d = det.detect(&img).unwrap();
    assert_eq!(d.len(), 1, "{d:?}");
    assert_box(&d[0].bbox, [22.4, 14.4, 33.6, 25.6], 1e-3);
    assert!((d[0].score - 0.8).abs() < 1e-4, "{}", d[0].score);
    assert_eq!((d[0].class, det.runs), (0, 1));
    // At confidence 0.3 the second cell (0.4) is found too, below the first.
    let mut det = yolo(YoloConfig { confidence: 0.3, ..Default::default() });
    let d = det.detect(&img).unwrap();
    assert_eq!(d.len(), 2);
    assert!((d[1].score - 0.4).abs() < 1e-4);
    assert_box(&d[1].bbox, [48.0, 40.0, 56.0, 48.0], 1e-3);
}

#[test]
fn yolo_two_classes_take_the_best_class() {
    let cfg = YoloConfig { model: Some(model("yolo_tiny_2cls.onnx")), ..Default::default() };
    let mut det = YoloV5Detector::open(&cfg, &RuntimeConfig::default()).unwrap();
    let mut img = RgbImage::new(64, 64);
    // R 1, G 0.2, B 0.9: class 0 score 0.2, class 1 score 0.9; w = 8 + 14.4.
    paint(&mut img, 0, 0, 8, 8, [255, 51, 230]);
    let d = det.detect(&img).unwrap();
    assert_eq!(d.len(), 1);
    assert_eq!(d[0].class, 1);
    assert!((d[0].score - 230.0 / 255.0).abs() < 1e-4, "{}", d[0].score);
    // Centre (4, 4), half size (8 + 16 * 230/255) / 2 = 11.216, clipped to the frame at 0.
    let half = (8.0 + 16.0 * 230.0 / 255.0) / 2.0;
    assert_box(&d[0].bbox, [0.0, 0.0, 4.0 + half, 4.0 + half], 1e-3);
}

#[test]
fn yolo_nms_hand_computed_through_the_runtime() {
    // Neighbouring cells (2, 3) and (2, 4), 8 px apart. With B = 1 the boxes are 24 px wide:
    // IoU = 16*24 / (2*576 - 384) = 0.5 > 0.45, so the weaker (G 0.9) goes.
    let mut img = RgbImage::new(64, 64);
    paint(&mut img, 24, 16, 8, 8, [255, 255, 255]);
    paint(&mut img, 32, 16, 8, 8, [255, 230, 255]);
    let d = yolo(YoloConfig::default()).detect(&img).unwrap();
    assert_eq!(d.len(), 1, "{d:?}");
    assert_box(&d[0].bbox, [16.0, 8.0, 40.0, 32.0], 1e-3);
    // At IoU threshold 0.55 both stay.
    assert_eq!(yolo(YoloConfig { iou: 0.55, ..Default::default() }).detect(&img).unwrap().len(), 2);
    // With B = 128/255 the boxes are 16.03 px: IoU = 0.334, both stay at 0.45 ...
    let mut img = RgbImage::new(64, 64);
    paint(&mut img, 24, 16, 8, 8, [255, 255, 128]);
    paint(&mut img, 32, 16, 8, 8, [255, 230, 128]);
    assert_eq!(yolo(YoloConfig::default()).detect(&img).unwrap().len(), 2);
    // ... and the weaker goes at 0.3.
    assert_eq!(yolo(YoloConfig { iou: 0.3, ..Default::default() }).detect(&img).unwrap().len(), 1);
    // max_detections keeps the best.
    let d = yolo(YoloConfig { max_detections: 1, ..Default::default() }).detect(&img).unwrap();
    assert_eq!(d.len(), 1);
    assert!((d[0].score - 1.0).abs() < 1e-4);
}

#[test]
fn yolo_letterbox_maps_boxes_back_exactly() {
    // 128 x 64 frame, left half yellow (R = G = 1, B = 0), right half black. Letterboxed to 64:
    // scale 0.5, content rows 16..48 (padding gray 114: score 0.2), left half = cells columns
    // 0..4 of rows 2..6. Each cell (r, c) is the source box [16c, 16(r - 2), 16c + 16, ...].
    let mut img = RgbImage::new(128, 64);
    paint(&mut img, 0, 0, 64, 64, [255, 255, 0]);
    let d = sorted(yolo(YoloConfig { tiling: Tiling::Off, ..Default::default() }).detect(&img).unwrap());
    assert_eq!(d.len(), 16, "{:?}", d.iter().map(|d| d.bbox).collect::<Vec<_>>());
    for (k, det) in d.iter().enumerate() {
        let (r, c) = ((k / 4) as f32, (k % 4) as f32);
        assert_box(&det.bbox, [16.0 * c, 16.0 * r, 16.0 * c + 16.0, 16.0 * r + 16.0], 1e-3);
        // Column 3 borders the black half: the resize blends its last pixel column.
        assert!(det.score > 0.9 && det.score <= 1.0 + 1e-6, "{}", det.score);
    }
}

#[test]
fn yolo_tiles_are_merged_across_overlaps() {
    // 160 x 96 frame, tiles of 64 with 16 px overlap: x starts 0, 48, 96; y starts 0, 32 (all
    // multiples of 8, so every tile's cells lie on one global grid). Block A [64, 80) x
    // [40, 56) lies inside tiles (48, 0) and (48, 32); block B [56, 72) x [8, 24) is cut by the
    // border of tile (0, 0) at x = 64 and whole in tile (48, 0). Each cell is one box; the
    // copies seen by several tiles merge into one.
    let mut img = RgbImage::new(160, 96);
    paint(&mut img, 64, 40, 16, 16, [255, 255, 0]);
    paint(&mut img, 56, 8, 16, 16, [255, 255, 0]);
    let mut det = yolo(YoloConfig { tile_overlap: 0.25, ..Default::default() });
    let d = sorted(det.detect(&img).unwrap());
    assert_eq!(det.runs, 6);
    let expected = [
        [56.0, 8.0, 64.0, 16.0],
        [64.0, 8.0, 72.0, 16.0],
        [56.0, 16.0, 64.0, 24.0],
        [64.0, 16.0, 72.0, 24.0],
        [64.0, 40.0, 72.0, 48.0],
        [72.0, 40.0, 80.0, 48.0],
        [64.0, 48.0, 72.0, 56.0],
        [72.0, 48.0, 80.0, 56.0],
    ];
    assert_eq!(d.len(), expected.len(), "{:?}", d.iter().map(|d| d.bbox).collect::<Vec<_>>());
    for (det, e) in d.iter().zip(expected) {
        assert_box(&det.bbox, e, 1e-3);
        assert!((det.score - 1.0).abs() < 1e-4);
    }
    // Letterboxing the whole frame instead runs the model once (at scale 0.4 the 16 px blocks
    // cover no 8 px cell enough to score above 0.5).
    let mut det = yolo(YoloConfig { tiling: Tiling::Off, ..Default::default() });
    assert!(det.detect(&img).unwrap().is_empty());
    assert_eq!(det.runs, 1);
}

#[test]
fn yolo_twelve_megapixel_frame_is_tiled() {
    // 3912 x 2960 (the rig's frames) in tiles of 800 source pixels, 20 % overlap: 6 x 5 tiles,
    // each scaled 0.08 to the model's 64 (one cell = 100 source pixels). A 300 x 300 yellow
    // block is found where it is and nowhere else.
    let mut img = RgbImage::new(3912, 2960);
    paint(&mut img, 1800, 1300, 300, 300, [255, 255, 0]);
    let mut det = yolo(YoloConfig { tile_size: 800, ..Default::default() });
    let d = det.detect(&img).unwrap();
    assert_eq!(det.runs, 30);
    assert!(!d.is_empty());
    for x in &d {
        let b = x.bbox;
        assert!(b.x0 >= 1700.0 && b.y0 >= 1200.0 && b.x1 <= 2200.0 && b.y1 <= 1700.0, "{b:?}");
    }
    let covered: f32 =
        d.iter().map(|x| x.bbox.intersection(&BBox::new(1800.0, 1300.0, 2100.0, 1600.0))).sum();
    assert!(covered >= 0.3 * 300.0 * 300.0, "boxes cover {covered} px of the block");
}

#[test]
fn yolo_flip_tta_runs_four_passes_and_agrees() {
    let mut img = RgbImage::new(64, 64);
    paint(&mut img, 24, 16, 8, 8, [255, 204, 51]);
    let mut det = yolo(YoloConfig { tta: true, ..Default::default() });
    let d = det.detect(&img).unwrap();
    assert_eq!(det.runs, 4);
    // The flipped passes see the cell at (2, 4), (5, 3), (5, 4); un-flipped, all four boxes
    // coincide and NMS keeps one.
    assert_eq!(d.len(), 1, "{d:?}");
    assert_box(&d[0].bbox, [22.4, 14.4, 33.6, 25.6], 1e-3);
}

/// 256 x 128, left half red (R 255), right half black.
fn half_red() -> RgbImage {
    let mut img = RgbImage::new(256, 128);
    paint(&mut img, 0, 0, 128, 128, [255, 0, 0]);
    img
}

fn det(b: [f32; 4]) -> Detection {
    Detection { bbox: BBox::new(b[0], b[1], b[2], b[3]), score: 0.9, class: 0, mask: None }
}

#[test]
fn sam_hand_computed_through_the_runtime() {
    // The tiny decoder's mask is the box ∩ {embedding channel 0 > 0} = box ∩ {red}: the box
    // [100, 20, 180, 90] gives pixels x 100..128, y 20..90 = 28 x 70 = 1960 px.
    let mut seg = sam(SamConfig::default());
    let img = half_red();
    let m = seg.segment(&img, &[det([100.0, 20.0, 180.0, 90.0]), det([10.0, 10.0, 30.0, 40.0])]).unwrap();
    let rle = m[0].to_rle(256, 128);
    assert_eq!(rle.area(), 1960);
    assert_eq!(rle.bbox(), [100.0, 20.0, 28.0, 70.0]);
    assert_eq!(m[1].to_rle(256, 128).area(), 20 * 30);
    // One encoder pass for the image, one decoder pass per box.
    assert_eq!((seg.encoder_runs, seg.decoder_runs), (1, 2));
    // A box over the black half only: empty mask.
    let m = seg.segment(&img, &[det([150.0, 20.0, 200.0, 90.0])]).unwrap();
    assert_eq!(m[0].area(), 0);
    assert_eq!(seg.encoder_runs, 2, "each image is encoded once");
}

#[test]
fn sam_tiles_encode_once_per_tile_used() {
    // Tiles of 128 with 25 % overlap over 256 x 128: x starts 0, 64, 128. The box [100, 20,
    // 120, 90] fits tiles 0 and 64 and is prompted in 64 (wider margin); [10, 10, 30, 30] fits
    // tile 0 only; [20, 15, 40, 35] fits tile 0 too: its embedding is reused.
    let mut seg = sam(SamConfig { tile_size: 128, ..Default::default() });
    let img = half_red();
    let boxes =
        [det([100.0, 20.0, 120.0, 90.0]), det([10.0, 10.0, 30.0, 30.0]), det([20.0, 15.0, 40.0, 35.0])];
    let m = seg.segment(&img, &boxes).unwrap();
    assert_eq!((seg.encoder_runs, seg.decoder_runs), (2, 3));
    assert_eq!(m[0].to_rle(256, 128).area(), 20 * 70);
    assert_eq!(m[0].to_rle(256, 128).bbox(), [100.0, 20.0, 20.0, 70.0]);
    assert_eq!(m[1].to_rle(256, 128).area(), 20 * 20);
    assert_eq!(m[2].to_rle(256, 128).bbox(), [20.0, 15.0, 20.0, 20.0]);
}

fn err_of<T>(r: Result<T, wheat3dgs::perceive::PerceiveError>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => {
            let msg = e.to_string();
            assert!(!msg.contains('\n'), "not one line: {msg:?}");
            msg
        }
    }
}

fn assert_has(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "expected {p:?} in {msg:?}");
    }
}

#[test]
fn bad_models_give_one_line_errors() {
    let rt = RuntimeConfig::default();
    let open = |p: PathBuf| YoloV5Detector::open(&YoloConfig { model: Some(p), ..Default::default() }, &rt);
    let msg = err_of(open(model("no_such_model.onnx")));
    assert_has(&msg, &["detector model", "no_such_model.onnx", "file not found"]);
    let msg = err_of(open(model("yolo_bad_output.onnx")));
    assert_has(
        &msg,
        &["outputs do not match", "expected output 0: f32[1,N,5+classes]", "found output: f32[1,3,64,64]"],
    );
    let msg = err_of(open(model("sam_tiny_decoder.onnx")));
    assert_has(
        &msg,
        &["inputs do not match", "expected one input `images`: f32[1,3,S,S]", "found image_embeddings"],
    );
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.onnx");
    std::fs::write(&junk, b"this is not a protobuf").unwrap();
    let msg = err_of(open(junk.clone()));
    assert_has(&msg, &["detector model", "junk.onnx", "ONNX Runtime cannot load it"]);
    let msg = err_of(YoloV5Detector::open(&YoloConfig::default(), &rt));
    assert_has(&msg, &["needs a model file"]);

    let sam_open = |e: &str, d: &str| {
        SamSegmenter::open(
            &SamConfig { encoder: Some(model(e)), decoder: Some(model(d)), ..Default::default() },
            &rt,
        )
    };
    let msg = err_of(sam_open("yolo_tiny.onnx", "sam_tiny_decoder.onnx"));
    assert_has(
        &msg,
        &["SAM encoder model", "expected one input f32[1,3,1024,1024]", "found images: f32[1,3,64,64]"],
    );
    let msg = err_of(sam_open("sam_tiny_encoder.onnx", "yolo_tiny.onnx"));
    assert_has(
        &msg,
        &["SAM decoder model", "expected image_embeddings f32[1,256,64,64], point_coords", "found images"],
    );
    let msg = err_of(sam_open("sam_tiny_encoder.onnx", "missing_decoder.onnx"));
    assert_has(&msg, &["SAM decoder model", "missing_decoder.onnx", "file not found"]);
}

#[test]
fn execution_provider_missing_from_the_library() {
    let cuda_only = RuntimeConfig {
        execution_providers: vec![wheat3dgs::perceive::ExecutionProviderKind::Cuda],
        ..Default::default()
    };
    let cfg = YoloConfig { model: Some(model("yolo_tiny.onnx")), ..Default::default() };
    let msg = err_of(YoloV5Detector::open(&cfg, &cuda_only));
    assert_has(&msg, &["execution providers [cuda]", "lacks cuda", "onnxruntime-gpu"]);
    // With CPU as a fallback it works.
    let with_cpu = RuntimeConfig {
        execution_providers: vec![
            wheat3dgs::perceive::ExecutionProviderKind::Cuda,
            wheat3dgs::perceive::ExecutionProviderKind::Cpu,
        ],
        ..Default::default()
    };
    assert!(YoloV5Detector::open(&cfg, &with_cpu).is_ok());
}

fn wheatd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_wheatd"))
}

fn simulate(preset: Preset, dir: &Path) {
    wheat3dgs::sim::write_dataset(preset, 3, dir).unwrap();
}

fn one_line_failure(out: &std::process::Output, code: i32, parts: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    let last: Vec<&str> = err.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(out.status.code(), Some(code), "{err}");
    assert_eq!(last.len(), 1, "{err}");
    for p in parts {
        assert!(last[0].contains(p), "expected {p:?} in {:?}", last[0]);
    }
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn cli_errors_for_runtime_library_and_images() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    simulate(Preset::Tiny, &ds);
    let yolo_args = ["--detector", "yolov5-onnx", "--model"];
    // No ONNX Runtime where ORT_DYLIB_PATH points.
    let out = wheatd()
        .arg("detect")
        .arg(&ds)
        .args(yolo_args)
        .arg(model("yolo_tiny.onnx"))
        .env("ORT_DYLIB_PATH", dir.path().join("nowhere/libonnxruntime.so"))
        .output()
        .unwrap();
    one_line_failure(
        &out,
        1,
        &[
            "ONNX Runtime library not found",
            "nowhere/libonnxruntime.so (from ORT_DYLIB_PATH) does not exist",
            "pip install onnxruntime==1.28.0",
        ],
    );
    // A file that is not a library, given by the flag.
    let fake = dir.path().join("libfake.so");
    std::fs::write(&fake, b"not a shared object").unwrap();
    let out = wheatd()
        .arg("detect")
        .arg(&ds)
        .args(yolo_args)
        .arg(model("yolo_tiny.onnx"))
        .arg("--ort-lib")
        .arg(&fake)
        .output()
        .unwrap();
    one_line_failure(&out, 1, &["cannot load ONNX Runtime from", "libfake.so"]);
    // Unknown detector: bad usage.
    let out = wheatd().arg("detect").arg(&ds).args(["--detector", "rcnn"]).output().unwrap();
    one_line_failure(&out, 2, &["unknown detector \"rcnn\": expected classical or yolov5-onnx"]);
    // An image that does not decode.
    let view = Dataset::open(&ds).unwrap().views[1].name.clone();
    let img = ds.join("images").join(format!("{view}.png"));
    std::fs::write(&img, b"\x89PNG broken").unwrap();
    let out = wheatd().arg("detect").arg(&ds).output().unwrap();
    one_line_failure(&out, 1, &[&format!("{view}.png"), "cannot decode image"]);
}

#[test]
fn cli_detect_with_onnx_models_writes_masks_and_overlays() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    simulate(Preset::Tiny, &ds);
    let out = wheatd()
        .arg("detect")
        .arg(&ds)
        .args(["--detector", "yolov5-onnx", "--model"])
        .arg(model("yolo_tiny.onnx"))
        .args(["--segmenter", "sam-onnx", "--encoder"])
        .arg(model("sam_tiny_encoder.onnx"))
        .arg("--decoder")
        .arg(model("sam_tiny_decoder.onnx"))
        .args(["--ep", "cpu", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["detector"], "yolov5-onnx");
    assert_eq!(report["segmenter"], "sam-onnx");
    let data = Dataset::open(&ds).unwrap();
    assert_eq!(report["views"].as_array().unwrap().len(), data.views.len());
    for v in &data.views {
        let m = data.masks(&v.name).unwrap().expect("masks written for every view");
        m.validate().unwrap();
        assert!(ds.join("masks/overlay").join(format!("{}.png", v.name)).is_file());
        let o = image::open(ds.join("masks/overlay").join(format!("{}.png", v.name))).unwrap();
        assert_eq!((o.width(), o.height()), (v.intrinsics.width, v.intrinsics.height));
    }
}

#[test]
fn cli_classical_detect_is_deterministic_and_scored() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    simulate(Preset::Tiny, &ds);
    let run = || {
        let out = wheatd().arg("detect").arg(&ds).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).to_string()
    };
    let text = run();
    assert!(
        text.contains("instances (classical + classical)") && text.contains("against gt/masks"),
        "{text}"
    );
    let data = Dataset::open(&ds).unwrap();
    let read_all = || {
        data.views
            .iter()
            .flat_map(|v| ["masks", "masks/weight"].map(|d| ds.join(d).join(format!("{}.json", v.name))))
            .map(|p| std::fs::read(p).unwrap())
            .collect::<Vec<_>>()
    };
    let first = read_all();
    run();
    assert_eq!(first, read_all(), "same input, same masks and weight masks bytes");
    let total: usize = data
        .views
        .iter()
        .map(|v| ViewMasks::read(ds.join("masks").join(format!("{}.json", v.name))).unwrap().instances.len())
        .sum();
    assert!(total > 0);
}

/// The classical detector on the `small` preset (seed 3, not one of the datasets its built-in
/// model was fitted on: `small` seeds 0 and 2, `plot` seed 0), all 36 views, against `gt/masks`:
/// heads at least half visible must be found with mask IoU >= 0.5; predictions on less visible
/// heads are ignored. Measured at this commit: precision 0.787, recall 0.451, mean IoU 0.682 (tp
/// 1737, fp 469, fn 2115; 0.707 before masks grew to the tips); the colour-threshold detector before the pixel and region forests:
/// precision 0.700, recall 0.212. The thresholds below leave room for small changes of the
/// simulator (0.05 precision, 0.03 recall, 0.05 IoU), not for a worse detector.
#[test]
fn classical_detector_on_small_preset_meets_precision_and_recall() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("small");
    simulate(Preset::Small, &ds);
    let report = detect_dataset(&ds, &PerceiveConfig { overlay: false, ..Default::default() }).unwrap();
    let s = report.score.expect("the simulator writes gt/masks");
    assert_eq!(report.views.len(), 36);
    let (p, r, iou) = (s.precision(), s.recall(), s.mean_iou());
    eprintln!("classical on small: precision {p:.3} recall {r:.3} mean IoU {iou:.3} ({s:?})");
    assert!(p >= PRECISION_MIN, "precision {p:.3} < {PRECISION_MIN} ({s:?})");
    assert!(r >= RECALL_MIN, "recall {r:.3} < {RECALL_MIN} ({s:?})");
    assert!(iou >= IOU_MIN, "mean IoU of matches {iou:.3} < {IOU_MIN}");
    // The same protocol by hand on one view agrees with the report.
    let data = Dataset::open(&ds).unwrap();
    let v = &data.views[0].name;
    let one = eval::match_view(
        &data.masks(v).unwrap().unwrap(),
        &data.gt_masks(v).unwrap().unwrap(),
        eval::MIN_VISIBILITY,
        eval::IOU_MATCH,
    )
    .unwrap();
    assert_eq!(Some(one), report.views[0].score);

    // The recall-oriented set that weights training (`masks/weight/`): a superset of the
    // instances' pixels that covers more of the heads' pixels.
    let union = |vm: &ViewMasks| {
        let mut u = vec![false; (vm.width * vm.height) as usize];
        for inst in &vm.instances {
            for (i, inside) in inst.segmentation.decode().unwrap().into_iter().enumerate() {
                u[i] |= inside;
            }
        }
        u
    };
    let (mut head_px, mut in_masks, mut in_weight, mut weight_px) = (0u64, 0u64, 0u64, 0u64);
    for v in &data.views {
        let masks = union(&data.masks(&v.name).unwrap().unwrap());
        let weight = union(&data.weight_masks(&v.name).unwrap().expect("classical writes masks/weight/"));
        let gt = union(&data.gt_masks(&v.name).unwrap().unwrap());
        assert!(
            masks.iter().zip(&weight).all(|(m, w)| !m || *w),
            "{}: weight masks miss mask pixels",
            v.name
        );
        for ((g, m), w) in gt.iter().zip(&masks).zip(&weight) {
            head_px += u64::from(*g);
            in_masks += u64::from(*g && *m);
            in_weight += u64::from(*g && *w);
            weight_px += u64::from(*w);
        }
    }
    let (rm, rw) = (in_masks as f64 / head_px as f64, in_weight as f64 / head_px as f64);
    let pw = in_weight as f64 / weight_px as f64;
    eprintln!("head pixels covered: masks {rm:.3}, weight masks {rw:.3} (their precision {pw:.3})");
    assert!(rw >= rm + WEIGHT_RECALL_GAIN_MIN, "weight masks cover {rw:.3} of head pixels, masks {rm:.3}");
    assert!(pw >= WEIGHT_PRECISION_MIN, "weight masks' pixel precision {pw:.3}");
}

/// Thresholds of the classical detector on `small` seed 3 (measured values in the test's doc).
const PRECISION_MIN: f64 = 0.74;
const RECALL_MIN: f64 = 0.42;
const IOU_MIN: f64 = 0.65;
/// Head pixels the weight masks cover beyond the masks (measured on seed 3: 0.607 against 0.509,
/// 0.633 of the weight masks' pixels on heads), and the least fraction of their pixels on heads.
const WEIGHT_RECALL_GAIN_MIN: f64 = 0.05;
const WEIGHT_PRECISION_MIN: f64 = 0.55;

#[test]
fn tiny_models_match_their_generator() {
    let out = Command::new("python3")
        .arg(model("make_tiny_models.py"))
        .arg("--check")
        .output()
        .expect("python3 runs tests/models/make_tiny_models.py (.ci/test installs its onnx package)");
    assert!(
        out.status.success(),
        "tests/models/*.onnx differ from make_tiny_models.py, or `onnx` is missing (pip install onnx==1.20.1): {}",
        String::from_utf8_lossy(&out.stderr)
    );
}
