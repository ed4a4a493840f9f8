//! 2D perception (paper §3.1): wheat head detection and per-head segmentation in every view of
//! a dataset, written as `masks/<view>.json` (DESIGN.md §4) plus an overlay PNG per view
//! (`masks/overlay/<view>.png`).
//!
//! Owns: the [`Detector`] and [`Segmenter`] traits and their implementations — `yolov5-onnx`
//! ([`yolo`]) and `sam-onnx` ([`sam`]) through ONNX Runtime ([`runtime`]), and the model-free
//! `classical` pair ([`classical`]); boxes, NMS and cross-tile merging ([`boxes`]); letterbox,
//! SAM resize and tiling ([`letterbox`]); overlays ([`overlay`]); scoring against ground-truth
//! masks ([`eval`]); and the dataset driver [`detect_dataset`] that `wheatd detect` and
//! `process` use.
//!
//! Configuration is [`PerceiveConfig`] (TOML table `[perceive]`, every key optional):
//! ```toml
//! [perceive]
//! detector = "yolov5-onnx"          # or "classical" (default)
//! segmenter = "sam-onnx"            # or "classical" (default)
//! overlay = true
//! [perceive.runtime]
//! onnxruntime_library = "/usr/lib/libonnxruntime.so.1.28.0"   # else ORT_DYLIB_PATH
//! execution_providers = ["cuda", "cpu"]                        # tried in order
//! [perceive.yolo]
//! model = "yolov5x_gwhd.onnx"
//! confidence = 0.5
//! iou = 0.45
//! tiling = "auto"
//! [perceive.sam]
//! encoder = "sam_vit_b_encoder.onnx"
//! decoder = "sam_vit_b_decoder.onnx"
//! ```
//! Every error is one line naming the file, model or key concerned ([`PerceiveError`]).
//!
//! Model exports that work:
//! - detector: YOLOv5 `export.py --include onnx` (input `images` `1x3xSxS`, output
//!   `1xNx(5+classes)`; fixed or dynamic S), e.g. the Global Wheat Challenge 2021 YOLOv5x at 800.
//!   YOLOv8 and later exports (no objectness column, `1x(4+classes)xN`) do not.
//! - segmenter: SAM's official decoder export (`scripts/export_onnx_model.py`, with or without
//!   `--return-single-mask`) with its `image_encoder` exported on its own (`1x3x1024x1024` →
//!   `1x256x64x64`); the same for variants that keep that interface, notably
//!   **MobileSAM** (its repository ships the same export script). **EfficientSAM**'s export has
//!   another interface (`batched_images`, `batched_point_coords`, 5-D `output_masks`) and is
//!   rejected with a message saying so.
//! - runtime: the `onnxruntime` wheel 1.28.0 (`pip install onnxruntime==1.28.0`; `.ci/test` does
//!   this and exports `ORT_DYLIB_PATH`). CUDA / TensorRT execution providers are passed through
//!   to a library that has them (`onnxruntime-gpu`), untested here.
//!
//! Measured on the build machine (2 cores, release): the classical detector takes about 0.4 s
//! per view (frames wider than 480 px are detected at 480); its precision / recall / mean mask
//! IoU against ground truth (heads >= 50 % visible, IoU >= 0.5) on datasets it was not fitted on
//! are 0.81 / 0.59 / 0.71 on `small` seed 1, 0.79 / 0.45 / 0.71 on seed 3 and 0.78 / 0.48 / 0.68
//! on `plot` seed 1. It misses most heads smaller than 40 pixels;
//! see [`classical`] for what it assumes.

pub mod boxes;
pub mod classical;
pub mod eval;
pub mod letterbox;
pub mod overlay;
pub mod runtime;
pub mod sam;
pub mod yolo;

use std::path::{Path, PathBuf};
use std::time::Instant;

use image::RgbImage;
use serde::{Deserialize, Serialize};

use wheat3dgs_core::store::coco::CocoFile;
use wheat3dgs_core::store::dataset::{Dataset, DatasetWriter};
use wheat3dgs_core::store::masks::{Instance, Rle, ViewMasks};
use wheat3dgs_core::store::StoreError;
use wheat3dgs_core::ConfigIssue;

pub use boxes::BBox;
pub use classical::{ClassicalConfig, ClassicalDetector, ClassicalSegmenter};
pub use eval::MatchStats;
pub use runtime::{ExecutionProviderKind, RuntimeConfig, ORT_WHEEL_VERSION};
pub use sam::{SamConfig, SamSegmenter};
pub use yolo::{Tiling, YoloConfig, YoloV5Detector};

/// Errors of the perception stage; every message is one line.
#[derive(Debug, thiserror::Error)]
pub enum PerceiveError {
    #[error(
        "ONNX Runtime library not found: {detail}; install it with `pip install onnxruntime=={}` and set \
         ORT_DYLIB_PATH (or perceive.runtime.onnxruntime_library) to \
         <site-packages>/onnxruntime/capi/libonnxruntime.so.{}",
        ORT_WHEEL_VERSION,
        ORT_WHEEL_VERSION
    )]
    RuntimeMissing { detail: String },
    #[error("cannot load ONNX Runtime from {}: {msg}", path.display())]
    RuntimeLoad { path: PathBuf, msg: String },
    #[error("execution providers [{requested}]: {msg}")]
    ExecutionProvider { requested: String, msg: String },
    #[error("{role} model {}: file not found", path.display())]
    ModelMissing { role: &'static str, path: PathBuf },
    #[error("{role} model {}: ONNX Runtime cannot load it: {msg}", path.display())]
    ModelLoad { role: &'static str, path: PathBuf, msg: String },
    #[error("{role} model {}: {what} do not match: expected {expected}; found {found}", path.display())]
    Signature { role: &'static str, path: PathBuf, what: &'static str, expected: String, found: String },
    #[error("{role} model {}: inference failed: {msg}", path.display())]
    Inference { role: &'static str, path: PathBuf, msg: String },
    #[error("perception config: {0}")]
    Config(String),
    #[error("classical model {file}: {msg}")]
    ClassicalModel { file: String, msg: String },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("masks: {0}")]
    Mask(#[from] wheat3dgs_core::store::masks::MaskError),
}

/// One detected head: its box (pixel edges, `[x0, y0, x1, y1]`), score, class, and — for
/// detectors that segment while detecting — a mask.
#[derive(Clone, Debug, PartialEq)]
pub struct Detection {
    pub bbox: BBox,
    pub score: f32,
    pub class: u32,
    pub mask: Option<LocalMask>,
}

/// A binary mask over the window `[x, x + w) x [y, y + h)` of an image (row-major `bits`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LocalMask {
    pub x: u32,
    pub y: u32,
    pub w: u32,
    pub h: u32,
    pub bits: Vec<bool>,
}

impl LocalMask {
    pub fn area(&self) -> usize {
        self.bits.iter().filter(|&&b| b).count()
    }

    pub fn get(&self, x: u32, y: u32) -> bool {
        x >= self.x
            && y >= self.y
            && x < self.x + self.w
            && y < self.y + self.h
            && self.bits[((y - self.y) * self.w + (x - self.x)) as usize]
    }

    /// COCO RLE of this mask in a `width x height` image (parts outside are cut off).
    pub fn to_rle(&self, width: u32, height: u32) -> Rle {
        let (h, n) = (u64::from(height), u64::from(width) * u64::from(height));
        let mut counts: Vec<u32> = Vec::new();
        let mut end = 0u64;
        let x_end = (self.x + self.w).min(width);
        let y_end = (self.y + self.h).min(height);
        for x in self.x..x_end {
            let mut y = self.y;
            while y < y_end {
                if !self.get(x, y) {
                    y += 1;
                    continue;
                }
                let y0 = y;
                while y < y_end && self.get(x, y) {
                    y += 1;
                }
                let start = u64::from(x) * h + u64::from(y0);
                if !counts.is_empty() && start == end {
                    *counts.last_mut().expect("not empty") += y - y0;
                } else {
                    counts.push((start - end) as u32);
                    counts.push(y - y0);
                }
                end = start + u64::from(y - y0);
            }
        }
        if end < n || counts.is_empty() {
            counts.push((n - end) as u32);
        }
        Rle { size: [height, width], counts }
    }
}

/// Finds wheat heads in an image.
pub trait Detector: Send {
    /// The name used on the command line (`classical`, `yolov5-onnx`).
    fn name(&self) -> &'static str;
    /// Detections by descending score, boxes in the image's pixels.
    fn detect(&mut self, img: &RgbImage) -> Result<Vec<Detection>, PerceiveError>;
    /// [`Detector::detect`]'s detections and, when the detector has one, a recall-oriented
    /// superset of them (down to a lower score, with masks) that only weights the training loss
    /// (`masks/weight/<view>.json`); the default has none.
    fn detect_with_weights(
        &mut self,
        img: &RgbImage,
    ) -> Result<(Vec<Detection>, Option<Vec<Detection>>), PerceiveError> {
        Ok((self.detect(img)?, None))
    }
}

/// Turns detections into per-head masks.
pub trait Segmenter: Send {
    /// The name used on the command line (`classical`, `sam-onnx`).
    fn name(&self) -> &'static str;
    /// One mask per detection, in order (possibly empty).
    fn segment(&mut self, img: &RgbImage, dets: &[Detection]) -> Result<Vec<LocalMask>, PerceiveError>;
}

/// Which detector to use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum DetectorKind {
    #[serde(rename = "classical")]
    Classical,
    #[serde(rename = "yolov5-onnx")]
    YoloV5Onnx,
}

impl std::str::FromStr for DetectorKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "classical" => Ok(Self::Classical),
            "yolov5-onnx" => Ok(Self::YoloV5Onnx),
            _ => Err(format!("unknown detector {s:?}: expected classical or yolov5-onnx")),
        }
    }
}

/// Which segmenter to use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum SegmenterKind {
    #[serde(rename = "classical")]
    Classical,
    #[serde(rename = "sam-onnx")]
    SamOnnx,
}

impl std::str::FromStr for SegmenterKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "classical" => Ok(Self::Classical),
            "sam-onnx" => Ok(Self::SamOnnx),
            _ => Err(format!("unknown segmenter {s:?}: expected classical or sam-onnx")),
        }
    }
}

/// Settings of the perception stage (TOML table `[perceive]`; see the module doc).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerceiveConfig {
    pub detector: DetectorKind,
    pub segmenter: SegmenterKind,
    /// Write `masks/overlay/<view>.png`.
    pub overlay: bool,
    pub runtime: RuntimeConfig,
    pub yolo: YoloConfig,
    pub sam: SamConfig,
    pub classical: ClassicalConfig,
}

impl Default for PerceiveConfig {
    fn default() -> Self {
        Self {
            detector: DetectorKind::Classical,
            segmenter: SegmenterKind::Classical,
            overlay: true,
            runtime: RuntimeConfig::default(),
            yolo: YoloConfig::default(),
            sam: SamConfig::default(),
            classical: ClassicalConfig::default(),
        }
    }
}

impl PerceiveConfig {
    /// Reads a TOML file: its `[perceive]` table when it has one, else the whole file.
    pub fn load(path: &Path) -> Result<Self, PerceiveError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| PerceiveError::Store(StoreError::io(path, "cannot read config", e)))?;
        let value: toml::Table = text.parse().map_err(|e: toml::de::Error| {
            PerceiveError::Config(format!("{}: {}", path.display(), one_line(e)))
        })?;
        let table = match value.get("perceive") {
            Some(toml::Value::Table(t)) => t.clone(),
            _ => value,
        };
        table.try_into().map_err(|e: toml::de::Error| {
            PerceiveError::Config(format!("{}: {}", path.display(), one_line(e)))
        })
    }
}

impl PerceiveConfig {
    /// Every problem of this table, key paths relative to it (`yolo.iou`, `sam.encoder`); the
    /// daemon's config puts them under `pipeline.perceive`. Model files the chosen detector and
    /// segmenter need must be set and exist (a missing one is found by `check-config`, not after
    /// the night's first capture).
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut v = Vec::new();
        let keyed = |msg: String| match msg.split_once(' ') {
            Some((key, rest)) if key.contains('.') && !key.contains(' ') => {
                ConfigIssue::new(key.trim_end_matches(':'), rest)
            }
            _ => ConfigIssue::new("", msg),
        };
        if let Err(e) = self.yolo.validate() {
            v.push(keyed(e));
        }
        if let Err(e) = self.classical.validate() {
            v.push(keyed(e));
        }
        let s = &self.sam;
        if !(0.0..1.0).contains(&s.tile_overlap) {
            v.push(ConfigIssue::new(
                "sam.tile_overlap",
                format!("must be in [0, 1), found {}", s.tile_overlap),
            ));
        }
        if !(s.box_margin >= 0.0 && s.box_margin.is_finite()) {
            v.push(ConfigIssue::new("sam.box_margin", format!("must be >= 0, found {}", s.box_margin)));
        }
        if !s.mask_threshold.is_finite() {
            v.push(ConfigIssue::new(
                "sam.mask_threshold",
                format!("must be finite, found {}", s.mask_threshold),
            ));
        }
        let mut file = |key: &str, path: &Option<PathBuf>, required: Option<&str>| match (path, required) {
            (None, Some(why)) => v.push(ConfigIssue::new(key, format!("required by {why}"))),
            (Some(p), _) if !p.is_file() => {
                v.push(ConfigIssue::new(key, format!("{}: file not found", p.display())))
            }
            _ => {}
        };
        let yolo = (self.detector == DetectorKind::YoloV5Onnx).then_some("detector = \"yolov5-onnx\"");
        let sam = (self.segmenter == SegmenterKind::SamOnnx).then_some("segmenter = \"sam-onnx\"");
        file("yolo.model", &self.yolo.model, yolo);
        file("sam.encoder", &self.sam.encoder, sam);
        file("sam.decoder", &self.sam.decoder, sam);
        file("classical.model", &self.classical.model, None);
        file("runtime.onnxruntime_library", &self.runtime.library, None);
        v
    }
}

fn one_line(s: impl std::fmt::Display) -> String {
    s.to_string().split('\n').map(str::trim).filter(|l| !l.is_empty()).collect::<Vec<_>>().join("; ")
}

/// The detector `cfg` asks for.
pub fn build_detector(cfg: &PerceiveConfig) -> Result<Box<dyn Detector>, PerceiveError> {
    Ok(match cfg.detector {
        DetectorKind::Classical => Box::new(ClassicalDetector::new(cfg.classical.clone())?),
        DetectorKind::YoloV5Onnx => Box::new(YoloV5Detector::open(&cfg.yolo, &cfg.runtime)?),
    })
}

/// The segmenter `cfg` asks for.
pub fn build_segmenter(cfg: &PerceiveConfig) -> Result<Box<dyn Segmenter>, PerceiveError> {
    Ok(match cfg.segmenter {
        SegmenterKind::Classical => Box::new(ClassicalSegmenter::new(cfg.classical.clone())?),
        SegmenterKind::SamOnnx => Box::new(SamSegmenter::open(&cfg.sam, &cfg.runtime)?),
    })
}

/// Detects and segments one image: instances with id 1, 2, ... by descending score, bbox and
/// area from the mask; detections whose mask is empty are dropped.
pub fn detect_image(
    detector: &mut dyn Detector,
    segmenter: &mut dyn Segmenter,
    view: &str,
    img: &RgbImage,
) -> Result<(ViewMasks, ViewTimings), PerceiveError> {
    let (vm, _, timings) = detect_image_with_weights(detector, segmenter, view, img)?;
    Ok((vm, timings))
}

/// [`detect_image`], plus the detector's recall-oriented set ([`Detector::detect_with_weights`])
/// as masks when it has one (detections without a mask are left out of it).
pub fn detect_image_with_weights(
    detector: &mut dyn Detector,
    segmenter: &mut dyn Segmenter,
    view: &str,
    img: &RgbImage,
) -> Result<(ViewMasks, Option<ViewMasks>, ViewTimings), PerceiveError> {
    let t0 = Instant::now();
    let (dets, weight) = detector.detect_with_weights(img)?;
    let t1 = Instant::now();
    let masks = segmenter.segment(img, &dets)?;
    let t2 = Instant::now();
    let (w, h) = img.dimensions();
    let view_masks = |pairs: Vec<(f32, &LocalMask)>| {
        let mut instances = Vec::with_capacity(pairs.len());
        for (score, m) in pairs {
            let rle = m.to_rle(w, h);
            if rle.area() == 0 {
                continue;
            }
            instances.push(Instance::from_rle(instances.len() as u32 + 1, rle, f64::from(score)));
        }
        ViewMasks { view: view.to_string(), width: w, height: h, instances }
    };
    let vm = view_masks(dets.iter().zip(&masks).map(|(d, m)| (d.score, m)).collect());
    let weight =
        weight.map(|ws| view_masks(ws.iter().filter_map(|d| Some((d.score, d.mask.as_ref()?))).collect()));
    let timings = ViewTimings {
        detect_s: (t1 - t0).as_secs_f64(),
        segment_s: (t2 - t1).as_secs_f64(),
        n_detections: dets.len(),
    };
    Ok((vm, weight, timings))
}

/// Time spent on one view.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ViewTimings {
    pub detect_s: f64,
    pub segment_s: f64,
    pub n_detections: usize,
}

/// What [`detect_dataset`] did for one view.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewReport {
    pub view: String,
    pub n_instances: usize,
    pub timings: ViewTimings,
    /// Against `gt/masks/<view>.json` when the dataset has it (simulator), see [`eval`].
    pub score: Option<MatchStats>,
}

/// What [`detect_dataset`] did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DetectReport {
    pub detector: String,
    pub segmenter: String,
    pub views: Vec<ViewReport>,
    /// Sum over views of those scored.
    pub score: Option<MatchStats>,
    pub total_s: f64,
}

/// Name of the COCO file of a detection (`<root>/masks.coco.json`, beside `masks/`).
pub const COCO_FILE: &str = "masks.coco.json";

/// The `file_name` of `view` in a COCO file: the dataset's image file name.
pub fn image_file_name(ds: &Dataset, view: &str) -> String {
    ds.image_path(view)
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| format!("{view}.png"))
}

/// Writes `masks/<view>.json` of the dataset at `root` from a COCO file (an annotation tool's
/// export, or our own `masks.coco.json`) instead of detecting: every image of the file must be
/// a view of the dataset (by `file_name` stem) of the view's size. Views the file does not list
/// keep their masks; an imported view's `masks/weight/` is removed (it belonged to a detector).
/// Returns (views, instances) imported.
pub fn import_coco(root: &Path, coco: &Path) -> Result<(usize, usize), PerceiveError> {
    let ds = Dataset::open(root)?;
    let views = CocoFile::read(coco)?.to_views(coco)?;
    for vm in &views {
        let v = ds.view(&vm.view).ok_or_else(|| {
            StoreError::invalid(
                coco,
                format!("image {:?} is not a view of the dataset {}", vm.view, root.display()),
            )
        })?;
        if (vm.width, vm.height) != (v.intrinsics.width, v.intrinsics.height) {
            return Err(StoreError::invalid(
                coco,
                format!(
                    "image {:?} is {}x{}, the dataset's view is {}x{}",
                    vm.view, vm.width, vm.height, v.intrinsics.width, v.intrinsics.height
                ),
            )
            .into());
        }
    }
    let writer = DatasetWriter::create(root)?;
    for vm in &views {
        writer.write_masks(vm)?;
        writer.remove_weight_masks(&vm.view)?;
    }
    Ok((views.len(), views.iter().map(|v| v.instances.len()).sum()))
}

/// Runs detection and segmentation on every view of the dataset at `root`: writes
/// `masks/<view>.json` (replacing earlier ones), the detector's recall-oriented set as
/// `masks/weight/<view>.json` when it has one (removing an earlier one when not) and, with
/// `cfg.overlay`, `masks/overlay/<view>.png`, and all the masks as one COCO file,
/// `masks.coco.json` ([`COCO_FILE`]).
/// Views are processed in the dataset's order, one after another (the ONNX sessions and the
/// classical detector are parallel inside), so the output is deterministic.
pub fn detect_dataset(root: &Path, cfg: &PerceiveConfig) -> Result<DetectReport, PerceiveError> {
    detect_into(&Dataset::open(root)?, root, cfg)
}

/// [`detect_dataset`] on an opened dataset `ds`, writing its `masks/` under `masks_root`
/// (the dataset's root, or a folder of its own: what `wheatd process` and `detect --out` do,
/// the dataset is then only read). Detection runs on the images at the dataset's working
/// resolution ([`Dataset::with_resolution`]); the masks files and the COCO file are at the
/// cameras' own resolution, overlays at the working one.
pub fn detect_into(
    ds: &Dataset,
    masks_root: &Path,
    cfg: &PerceiveConfig,
) -> Result<DetectReport, PerceiveError> {
    let t0 = Instant::now();
    let root = ds.root.as_path();
    let mut detector = build_detector(cfg)?;
    let mut segmenter = build_segmenter(cfg)?;
    let writer =
        if masks_root == root { DatasetWriter::create(root)? } else { DatasetWriter::masks_at(masks_root) };
    let mut views = Vec::with_capacity(ds.views.len());
    let mut all = Vec::with_capacity(ds.views.len());
    let mut total: Option<MatchStats> = None;
    for v in &ds.views {
        let img = ds.load_image(&v.name)?;
        let (vm, weight, timings) =
            detect_image_with_weights(detector.as_mut(), segmenter.as_mut(), &v.name, &img)?;
        let native = ds.masks_to_native(&vm)?;
        writer.write_masks(&native)?;
        match &weight {
            Some(wm) => writer.write_weight_masks(&ds.masks_to_native(wm)?)?,
            None => writer.remove_weight_masks(&v.name)?,
        }
        if cfg.overlay {
            let path = masks_root.join("masks/overlay").join(format!("{}.png", v.name));
            overlay::write_overlay(&path, &img, &vm)?;
        }
        let score = match ds.gt_masks(&v.name)? {
            Some(gt) => Some(eval::match_view(&vm, &gt, eval::MIN_VISIBILITY, eval::IOU_MATCH)?),
            None => None,
        };
        if let Some(s) = &score {
            total = Some(total.map_or(*s, |t| t.add(s)));
        }
        tracing::info!(view = %v.name, instances = vm.instances.len(), "detected");
        views.push(ViewReport { view: v.name.clone(), n_instances: vm.instances.len(), timings, score });
        all.push(native);
    }
    // The same masks as one COCO file, for pycocotools, CVAT and Label Studio.
    let coco = CocoFile::from_views(&all, |view| image_file_name(ds, view));
    coco.write(masks_root.join(COCO_FILE))?;
    Ok(DetectReport {
        detector: detector.name().to_string(),
        segmenter: segmenter.name().to_string(),
        views,
        score: total,
        total_s: t0.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_mask_rle_matches_full_image_encoding() {
        // 3 x 2 window at (2, 1) of a 6 x 5 image, plus a window that sticks out of the image.
        let m = LocalMask { x: 2, y: 1, w: 3, h: 2, bits: vec![true, false, true, true, true, false] };
        let rle = m.to_rle(6, 5);
        let full = Rle::from_fn(6, 5, |x, y| m.get(x, y));
        assert_eq!(rle, full);
        assert_eq!(rle.area(), 4);
        assert_eq!(rle.bbox(), [2.0, 1.0, 3.0, 2.0]);
        let out = LocalMask { x: 4, y: 3, w: 3, h: 3, bits: vec![true; 9] };
        assert_eq!(out.to_rle(6, 5), Rle::from_fn(6, 5, |x, y| x >= 4 && y >= 3));
        let empty = LocalMask { x: 0, y: 0, w: 2, h: 2, bits: vec![false; 4] };
        assert_eq!(empty.to_rle(6, 5).counts, vec![30]);
        // Runs continuing across a column boundary join (column 0 ends with ones, column 1
        // starts with them).
        let m = LocalMask { x: 0, y: 0, w: 2, h: 2, bits: vec![false, true, true, true] };
        assert_eq!(m.to_rle(2, 2), Rle::from_fn(2, 2, |x, y| m.get(x, y)));
        assert_eq!(m.to_rle(2, 2).counts, vec![1, 3]);
    }

    #[test]
    fn config_from_toml_with_and_without_table() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        std::fs::write(&p, "[perceive]\ndetector = \"yolov5-onnx\"\n[perceive.yolo]\nconfidence = 0.4\n")
            .unwrap();
        let c = PerceiveConfig::load(&p).unwrap();
        assert_eq!((c.detector, c.yolo.confidence, c.yolo.iou), (DetectorKind::YoloV5Onnx, 0.4, 0.45));
        std::fs::write(&p, "segmenter = \"sam-onnx\"\n[runtime]\nonnxruntime_library = \"/x.so\"\n").unwrap();
        let c = PerceiveConfig::load(&p).unwrap();
        assert_eq!(c.segmenter, SegmenterKind::SamOnnx);
        assert_eq!(c.runtime.library, Some(PathBuf::from("/x.so")));
        std::fs::write(&p, "[perceive]\ndetektor = \"x\"\n").unwrap();
        let msg = PerceiveConfig::load(&p).unwrap_err().to_string();
        assert!(msg.contains("c.toml") && msg.contains("detektor") && !msg.contains('\n'), "{msg}");
    }
}
