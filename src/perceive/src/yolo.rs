//! The `yolov5-onnx` detector: a YOLOv5 ONNX export (input `images` `1x3xSxS`, RGB in `0..1`,
//! letterboxed with gray 114; output `1xNx(5+classes)` rows `[cx, cy, w, h, objectness,
//! class scores...]` in letterboxed pixels), decoded as YOLOv5's `non_max_suppression` does:
//! keep rows with objectness `> confidence`, score = objectness x best class score, keep scores
//! `> confidence`, at most `max_nms` candidates by score, per-class NMS at IoU `iou`, at most
//! `max_detections`.
//!
//! Large frames are tiled ([`Tiling`]): overlapping square tiles of `tile_size` source pixels
//! (default: the model's input size, i.e. native resolution), each letterboxed to the model's
//! size and run separately; detections are mapped back to the frame and merged across tiles
//! with [`merge_tiles`] (a head seen by two tiles, or cut by a tile border, becomes one box).
//!
//! Test-time augmentation (`tta = true`) runs each letterboxed input four times, as is, flipped
//! left-right, flipped up-down and both (the flips of YOLOv5's `--augment` and of the Global Wheat
//! Challenge solutions; YOLOv5's additional 0.83x / 0.67x rescaled passes are not done, because a
//! fixed-size export cannot take them unpadded), un-flips the boxes and joins all candidates
//! before NMS, as YOLOv5's augmented forward does.

use std::path::PathBuf;

use image::RgbImage;
use ort::value::{TensorElementType, TensorRef};
use serde::{Deserialize, Serialize};

use super::boxes::{merge_tiles, nms, BBox, ScoredBox, TileBox};
use super::letterbox::{flip_chw, tiles, to_chw, Letterbox};
use super::runtime::{run_error, shape_fits, tensor_sig, Model, RuntimeConfig};
use super::{Detection, Detector, PerceiveError};

/// When to tile a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Tiling {
    /// Tile when the frame is larger than one tile in either direction, else letterbox it whole.
    Auto,
    /// Always letterbox the whole frame to the model's size.
    Off,
    /// Always tile (a frame smaller than a tile is one tile).
    On,
}

/// Settings of the YOLOv5 ONNX detector (config table `[perceive.yolo]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct YoloConfig {
    /// The `.onnx` export.
    pub model: Option<PathBuf>,
    /// Model input side S when the export's input size is dynamic; 0 = the export's fixed size
    /// (800 when it has none). A fixed export must agree.
    pub input_size: u32,
    /// Objectness and score threshold (YOLOv5 `conf_thres`).
    pub confidence: f32,
    /// NMS IoU threshold (YOLOv5 `iou_thres`).
    pub iou: f32,
    /// At most this many detections per frame (YOLOv5 `max_det`).
    pub max_detections: usize,
    /// At most this many candidates into NMS per tile (YOLOv5 `max_nms`).
    pub max_nms: usize,
    /// Class-agnostic NMS.
    pub agnostic: bool,
    pub tiling: Tiling,
    /// Tile side in source pixels; 0 = the model's input size (tiles at native resolution).
    pub tile_size: u32,
    /// Overlap of neighbouring tiles as a fraction of the tile side.
    pub tile_overlap: f32,
    /// Cross-tile merge: intersection over the smaller box above which two boxes of different
    /// tiles are one head.
    pub merge_ios: f32,
    /// Flip test-time augmentation (4 passes per input).
    pub tta: bool,
}

impl Default for YoloConfig {
    fn default() -> Self {
        Self {
            model: None,
            input_size: 0,
            confidence: 0.5,
            iou: 0.45,
            max_detections: 1000,
            max_nms: 30000,
            agnostic: false,
            tiling: Tiling::Auto,
            tile_size: 0,
            tile_overlap: 0.2,
            merge_ios: 0.6,
            tta: false,
        }
    }
}

impl YoloConfig {
    /// Checks value ranges; `Err` names the key.
    pub fn validate(&self) -> Result<(), String> {
        let unit = |v: f32, k: &str| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(format!("yolo.{k} must be in [0, 1], found {v}"))
            }
        };
        unit(self.confidence, "confidence")?;
        unit(self.iou, "iou")?;
        unit(self.merge_ios, "merge_ios")?;
        if !(0.0..0.9).contains(&self.tile_overlap) {
            return Err(format!("yolo.tile_overlap must be in [0, 0.9), found {}", self.tile_overlap));
        }
        if self.max_detections == 0 || self.max_nms == 0 {
            return Err("yolo.max_detections and yolo.max_nms must be > 0".into());
        }
        Ok(())
    }
}

/// Decodes YOLOv5 output rows (`cols = 5 + classes` values each, letterboxed pixels): rows with
/// objectness `> conf` whose score (objectness x best class score) is `> conf`, class = the best
/// class (the first of equal ones).
pub fn decode_yolov5(out: &[f32], cols: usize, conf: f32) -> Vec<ScoredBox> {
    let mut v = Vec::new();
    if cols < 6 {
        return v;
    }
    for r in out.chunks_exact(cols) {
        let obj = r[4];
        if !(obj > conf) {
            continue;
        }
        let (mut best, mut class) = (f32::NEG_INFINITY, 0u32);
        for (j, &c) in r[5..].iter().enumerate() {
            if c * obj > best {
                best = c * obj;
                class = j as u32;
            }
        }
        if best > conf {
            v.push(ScoredBox { bbox: BBox::from_cxcywh(r[0], r[1], r[2], r[3]), score: best, class });
        }
    }
    v
}

/// The YOLOv5 ONNX detector.
pub struct YoloV5Detector {
    model: Model,
    input_name: String,
    cfg: YoloConfig,
    size: u32,
    /// Model runs so far (one per tile and augmentation).
    pub runs: usize,
}

impl std::fmt::Debug for YoloV5Detector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("YoloV5Detector").field("model", &self.model).field("size", &self.size).finish()
    }
}

impl YoloV5Detector {
    /// Opens the export named by `cfg.model` and checks its layout.
    pub fn open(cfg: &YoloConfig, rt: &RuntimeConfig) -> Result<Self, PerceiveError> {
        cfg.validate().map_err(PerceiveError::Config)?;
        let path = cfg.model.as_ref().ok_or_else(|| {
            PerceiveError::Config("detector yolov5-onnx needs a model file (--model or yolo.model)".into())
        })?;
        let model = Model::open("detector", path, rt)?;
        const EXPECT_IN: &str = "one input `images`: f32[1,3,S,S]";
        const EXPECT_OUT: &str = "output 0: f32[1,N,5+classes] (YOLOv5 layout, at least 6 columns)";
        let inputs = model.session.inputs();
        let Some((name, ty, shape)) = inputs.first().and_then(tensor_sig).filter(|_| inputs.len() == 1)
        else {
            return Err(model.mismatch("inputs", EXPECT_IN));
        };
        if ty != TensorElementType::Float32 || !shape_fits(&shape, &[Some(1), Some(3), None, None]) {
            return Err(model.mismatch("inputs", EXPECT_IN));
        }
        let (h, w) = (shape[2], shape[3]);
        if h > 0 && w > 0 && h != w {
            return Err(model.mismatch("inputs", format!("{EXPECT_IN} (square)")));
        }
        let fixed = (h > 0).then_some(h).or((w > 0).then_some(w));
        let size = match (fixed, cfg.input_size) {
            (Some(f), 0) => f as u32,
            (Some(f), s) if i64::from(s) == f => s,
            (Some(_), s) => {
                return Err(model.mismatch("inputs", format!("{EXPECT_IN} with S = {s} (yolo.input_size)")))
            }
            (None, 0) => 800,
            (None, s) => s,
        };
        let name = name.to_string();
        if name != "images" {
            tracing::warn!(model = %path.display(), input = %name, "YOLOv5 exports name their input `images`");
        }
        let out_ok = model.session.outputs().first().and_then(tensor_sig).is_some_and(|(_, ty, s)| {
            ty == TensorElementType::Float32
                && shape_fits(&s, &[Some(1), None, None])
                && (s[2] < 0 || s[2] >= 6)
        });
        if !out_ok {
            return Err(model.mismatch("outputs", EXPECT_OUT));
        }
        Ok(Self { model, input_name: name, cfg: cfg.clone(), size, runs: 0 })
    }

    /// The model's input side S.
    pub fn input_size(&self) -> u32 {
        self.size
    }

    /// Runs the model on one `1x3xSxS` tensor; decoded candidates in letterboxed pixels.
    pub fn infer(&mut self, chw: &[f32]) -> Result<Vec<ScoredBox>, PerceiveError> {
        let s = self.size as usize;
        let input =
            TensorRef::from_array_view(([1usize, 3, s, s], chw)).map_err(|e| self.model.run_error(e))?;
        self.runs += 1;
        let Model { session, role, path } = &mut self.model;
        let (role, path) = (*role, path.as_path());
        let outputs = session
            .run(ort::inputs![self.input_name.as_str() => input])
            .map_err(|e| run_error(role, path, e))?;
        let (shape, data) = outputs[0].try_extract_tensor::<f32>().map_err(|e| run_error(role, path, e))?;
        if shape.len() != 3 || shape[0] != 1 || shape[2] < 6 {
            let found: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
            return Err(PerceiveError::Signature {
                role,
                path: path.to_path_buf(),
                what: "outputs",
                expected: "output 0 of shape [1,N,5+classes] at run time".into(),
                found: format!("[{}]", found.join(",")),
            });
        }
        Ok(decode_yolov5(data, shape[2] as usize, self.cfg.confidence))
    }

    /// Detections of one image letterboxed whole (with TTA when configured), in its pixels.
    pub fn detect_letterboxed(&mut self, img: &RgbImage) -> Result<Vec<ScoredBox>, PerceiveError> {
        let lb = Letterbox::new(img.width(), img.height(), self.size);
        let base = to_chw(&lb.apply(img), [0.0; 3], [255.0; 3]);
        let flips: &[(bool, bool)] = if self.cfg.tta {
            &[(false, false), (true, false), (false, true), (true, true)]
        } else {
            &[(false, false)]
        };
        let s = self.size as f32;
        let mut cands = Vec::new();
        for &(fh, fv) in flips {
            let mut t;
            let input = if fh || fv {
                t = base.clone();
                flip_chw(&mut t, self.size as usize, fh, fv);
                &t
            } else {
                &base
            };
            for mut b in self.infer(input)? {
                if fh {
                    (b.bbox.x0, b.bbox.x1) = (s - b.bbox.x1, s - b.bbox.x0);
                }
                if fv {
                    (b.bbox.y0, b.bbox.y1) = (s - b.bbox.y1, s - b.bbox.y0);
                }
                cands.push(b);
            }
        }
        cands.sort_by(|a, b| b.score.total_cmp(&a.score));
        cands.truncate(self.cfg.max_nms);
        let kept = nms(&cands, self.cfg.iou, self.cfg.agnostic, self.cfg.max_detections);
        Ok(kept
            .into_iter()
            .map(|b| ScoredBox { bbox: lb.box_to_source(&b.bbox), ..b })
            .filter(|b| b.bbox.area() > 0.0)
            .collect())
    }

    /// Tile side in source pixels.
    pub fn tile_size(&self) -> u32 {
        if self.cfg.tile_size == 0 {
            self.size
        } else {
            self.cfg.tile_size
        }
    }

    /// Detections of a frame: letterboxed whole or tiled and merged (see [`Tiling`]).
    pub fn detect_boxes(&mut self, img: &RgbImage) -> Result<Vec<ScoredBox>, PerceiveError> {
        let t = self.tile_size();
        let tile = match self.cfg.tiling {
            Tiling::Off => false,
            Tiling::On => true,
            Tiling::Auto => img.width() > t || img.height() > t,
        };
        if !tile {
            return self.detect_letterboxed(img);
        }
        let mut all = Vec::new();
        for (i, tl) in tiles(img.width(), img.height(), t, self.cfg.tile_overlap).into_iter().enumerate() {
            for b in self.detect_letterboxed(&tl.crop(img))? {
                all.push(TileBox {
                    b: ScoredBox { bbox: b.bbox.translate(tl.x as f32, tl.y as f32), ..b },
                    tile: i,
                });
            }
        }
        Ok(merge_tiles(&all, self.cfg.iou, self.cfg.merge_ios, self.cfg.max_detections))
    }
}

impl Detector for YoloV5Detector {
    fn name(&self) -> &'static str {
        "yolov5-onnx"
    }

    fn detect(&mut self, img: &RgbImage) -> Result<Vec<Detection>, PerceiveError> {
        Ok(self
            .detect_boxes(img)?
            .into_iter()
            .map(|b| Detection { bbox: b.bbox, score: b.score, class: b.class, mask: None })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decode_hand_computed() {
        #[rustfmt::skip]
        let out = [
            // obj 0.9, cls 0.8 → 0.72 kept.
            28.0, 20.0, 8.0, 4.0, 0.9, 0.8,
            // obj 0.9, cls 0.5 → 0.45 below 0.5.
            10.0, 10.0, 2.0, 2.0, 0.9, 0.5,
            // obj 0.5 is not > 0.5.
            10.0, 10.0, 2.0, 2.0, 0.5, 1.0,
            // obj 1.0, cls 0.51 → 0.51 kept.
            0.0, 0.0, 4.0, 6.0, 1.0, 0.51,
        ];
        let d = decode_yolov5(&out, 6, 0.5);
        assert_eq!(d.len(), 2);
        assert_eq!(d[0].bbox, BBox::new(24.0, 18.0, 32.0, 22.0));
        assert!((d[0].score - 0.72).abs() < 1e-6);
        assert_eq!(d[1].bbox, BBox::new(-2.0, -3.0, 2.0, 3.0));
        // Two classes: the best one wins.
        let out2 = [5.0, 5.0, 2.0, 2.0, 0.8, 0.7, 0.9];
        let d = decode_yolov5(&out2, 7, 0.5);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].class, 1);
        assert!((d[0].score - 0.72).abs() < 1e-6);
        assert!(decode_yolov5(&out2, 5, 0.5).is_empty(), "fewer than 6 columns decode to nothing");
    }

    #[test]
    fn config_ranges() {
        assert!(YoloConfig::default().validate().is_ok());
        let c = YoloConfig { confidence: 1.5, ..Default::default() };
        assert!(c.validate().unwrap_err().contains("yolo.confidence"));
        let c = YoloConfig { tile_overlap: 0.95, ..Default::default() };
        assert!(c.validate().unwrap_err().contains("yolo.tile_overlap"));
    }
}
