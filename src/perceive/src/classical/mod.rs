//! The model-free `classical` detector and segmenter: per-pixel classification of colour and
//! texture features (a filter bank, as in ilastik), a hierarchy of candidate regions at several
//! probability levels with distance-transform watershed splits of touching heads, and a region
//! classifier whose best non-overlapping candidates are the instances. "Model-free" means no
//! model files: the two small classifiers it uses are compiled into the binary
//! (`model.json`, fitted on the simulator by `scripts/fit_classical.py`), and a refit on other
//! annotated images can replace them (`perceive.classical.model`).
//!
//! Steps of [`ClassicalDetector`]:
//! 0. **Working resolution**: a frame wider than `reference_width` (480 px, the `small`
//!    preset's) is resized to that width (triangle filter) and steps 1–4 run there, so the
//!    filter scales and areas mean the same on every frame size (same field of view assumed);
//!    masks are mapped back to the full frame by nearest neighbour ([`upsample_mask`]).
//! 1. **Pixel probability**: the 44 [`filters`] features of every pixel (colour, chromaticity,
//!    Gaussian-smoothed colour, gradient, Laplacian and Hessian eigenvalues at 1–8 px, brightness
//!    relative to the surroundings) go through the model's pixel [`forest`] (gradient-boosted
//!    trees): the probability that the pixel belongs to a head at least half visible. Colour
//!    alone cannot tell a shaded head from sunlit soil (their value and chromaticity ranges
//!    overlap on the simulator); texture and relative brightness can.
//! 2. **Candidates**: for every level of `levels` (0.5, 0.7, 0.85), the 8-connected components
//!    of pixels above it with at least `min_area` pixels, and — when a component's distance
//!    transform has several separated peaks (`split_min_peak`, `split_min_separation`) — the
//!    parts of its watershed ([`split_region`]). Higher levels split touching heads along the
//!    less certain pixels between them; the watershed splits those that stay joined.
//! 3. **Region score**: the [`REGION_FEATURES`] features of each candidate ([`region_features`]:
//!    area, elongation, statistics of the pixel probability, colour, contrast with a 2-pixel
//!    ring, fill of the box, level, split) go through the model's region forest: the
//!    probability that the candidate matches a head with mask IoU >= 0.5.
//! 4. **Selection**: candidates scoring at least `min_score` and no larger than `max_area`, best
//!    first; one is kept when at most `max_overlap` of its pixels belong to kept ones, and it
//!    keeps only its unclaimed pixels (instances never overlap).
//! 5. **Tips** ([`grow`]): the kept instances are the heads' most certain pixels, which stop
//!    short of the tips; each grows past its ends along its major axis, within the band it
//!    spans across that axis, into unclaimed pixels of probability >= `grow_level` (0.3), up to
//!    `grow_px` (3) steps, nearer instances first. On `small` seed 5 (not a detector fitting
//!    seed) this moved the pipeline's median head length from -5.6 % to -2.6 % and volume from
//!    -3.0 % to +2.5 % (recall 0.71 -> 0.73, precision 0.85 -> 0.87), while the per-view mask
//!    IoU fell from 0.714 to 0.691: the grown pixels reach the tips but also some leaf beyond
//!    them. Tried there and not kept: growth in every direction (length -0.8 %, width +2.9 %,
//!    volume +8.2 %), within the band only (width +2.5 %, volume +7.3 %), 6 steps (MAPEs worse).
//! 6. **Weight set** ([`Detector::detect_with_weights`], written as `masks/weight/<view>.json`):
//!    the instances of step 5 plus the candidates step 4 would also keep down to a region score
//!    of `weight_min_score` (0.1), on the pixels the grown instances left free. It only weights
//!    the training loss (`pipeline.head_weight`): a head the model does not reconstruct cannot
//!    be found in 3D, and on `small` seed 5 a model weighted with the ground-truth masks left
//!    8 of 120 heads without Gaussians against 20 with the detector's masks, whose instances
//!    cover 0.58 of the head pixels (0.62 of the head-views by more than 30 %); this set covers
//!    0.68 (0.80) at a pixel precision of 0.65 (0.73). Segmenting from it instead was tried and
//!    not kept: precision 0.84 -> 0.77 (min score 0.25) or 0.69 (0.1) at the same recall.
//!
//! Fitting (`scripts/fit_classical.py`, scikit-learn; needs only annotated images in the dataset
//! layout): pixel samples are every pixel of a required head and four times as many background
//! pixels drawn with a fixed seed; region samples are all candidates of steps 2–3 under the fitted
//! pixel forest, labelled by their best mask IoU. The built-in model (150 pixel trees of 31
//! leaves, 200 region trees of 15; 0.6 MB of JSON) was fitted on 3.9 million pixel and 79 000
//! region samples from all views of `small` seeds 0 and 2 and `plot` seed 0 (so `small` seeds 1
//! and 3 and `plot` seed 1 are held out), about 5 minutes on 2 cores:
//!
//! ```text
//! wheatd simulate --preset small --seed 0 --out small0   # also --seed 2 -> small2,
//! wheatd simulate --preset plot --seed 0 --out plot0     # and plot seed 0
//! python3 scripts/fit_classical.py --out src/perceive/classical/model.json small0 small2 plot0
//! ```
//!
//! Measured on the simulator (release build, all 36 views, heads at least half visible, a
//! match at mask IoU 0.5 or more; see `tests/detect.rs`), held-out datasets, before step 5:
//! `small` seed 1 precision 0.81, recall 0.59, mean IoU 0.71; seed 3 0.79 / 0.45 / 0.71 (with
//! step 5: 0.79 / 0.45 / 0.68); `plot` seed 1 0.78 /
//! 0.48 / 0.68; `tiny` seed 1 (heads of a few pixels) 0.41 / 0.07. The colour-threshold detector
//! it replaces gave 0.74 / 0.27, 0.70 / 0.21 and 0.82 / 0.25 (it seeded regions only at sunlit
//! pixels, and about 40 % of the heads have none). What limits recall now is size: on `small`
//! seed 3, heads of 40–160 pixels are found 0.62–0.65 of the time, heads of 20–40 pixels (45 %
//! of the required heads) 0.31, below 20 pixels 0.16; a fifth of the largest heads are found
//! only in part or merged with a neighbour (IoU < 0.5). About 0.4 s per view on 2 cores (half
//! the filter bank, half the pixel forest, which stops early where a pixel cannot reach the
//! lowest level).
//!
//! The detector returns each instance's box and mask; [`ClassicalSegmenter`] uses those masks
//! and, for boxes from another detector, keeps the largest component above the lowest level
//! inside the box.
//!
//! On real images: the built-in model knows only the simulator's heads, leaves, soil, sensor and
//! daylight; expect it to fail on real images until refitted on a few annotated real views
//! (the fitting script takes any dataset with `gt/masks`). Use the `yolov5-onnx` detector for
//! real data; this one is a fallback that needs no model files and a baseline on the simulator.

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use image::RgbImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::boxes::BBox;
use super::{Detection, Detector, LocalMask, PerceiveError, Segmenter};

pub mod filters;
pub mod fit;
pub mod forest;

use filters::{PixelFeatures, PIXEL_FEATURES};
use forest::{Forest, ForestFile};

/// Settings of the classical detector (config table `[perceive.classical]`; see the module doc).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClassicalConfig {
    /// Model file written by `scripts/fit_classical.py`; unset: the built-in model.
    pub model: Option<PathBuf>,
    /// Working width (module doc, step 0). Areas (`min_area`, `max_area`) are in pixels of a
    /// frame this wide; a narrower frame of width `w` scales them by `(w / reference_width)^2`.
    pub reference_width: u32,
    /// Probability levels of the candidate hierarchy (step 2), each in (0, 1).
    pub levels: Vec<f32>,
    pub min_area: usize,
    pub max_area: usize,
    pub split_min_peak: f32,
    pub split_min_separation: f32,
    /// Largest fraction of a candidate's pixels that may belong to kept instances (step 4).
    pub max_overlap: f32,
    /// Instances scoring below this are dropped.
    pub min_score: f32,
    /// Step 5: each kept instance grows into unclaimed pixels of probability at least
    /// `grow_level` within `grow_px` steps (8-connected, working-frame pixels) of it, nearer
    /// instances first; 0 = no growth.
    pub grow_px: u32,
    /// Probability a pixel needs to be grown into (in (0, 1)).
    pub grow_level: f32,
    /// Step 6: candidates scoring at least this (and below `min_score`) that step 4 would keep
    /// join the instances in the recall-oriented set that weights the training loss
    /// (`masks/weight/`); in `[0, min_score]`.
    pub weight_min_score: f32,
}

impl Default for ClassicalConfig {
    fn default() -> Self {
        Self {
            model: None,
            reference_width: 480,
            levels: vec![0.5, 0.7, 0.85],
            min_area: 4,
            max_area: 4000,
            split_min_peak: 2.5,
            split_min_separation: 3.5,
            max_overlap: 0.3,
            min_score: 0.5,
            grow_px: 3,
            grow_level: 0.3,
            weight_min_score: 0.1,
        }
    }
}

impl ClassicalConfig {
    /// Checks value ranges; `Err` names the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.reference_width == 0 {
            return Err("classical.reference_width must be > 0".into());
        }
        if self.levels.is_empty() {
            return Err("classical.levels must name at least one level".into());
        }
        if let Some(k) = self.levels.iter().position(|l| !(*l > 0.0 && *l < 1.0)) {
            return Err(format!("classical.levels[{k}] must be in (0, 1), found {}", self.levels[k]));
        }
        if self.min_area == 0 || self.min_area > self.max_area {
            return Err(format!(
                "classical.min_area ({}) must be >= 1 and <= classical.max_area ({})",
                self.min_area, self.max_area
            ));
        }
        for (k, v) in [("max_overlap", self.max_overlap), ("min_score", self.min_score)] {
            if !(0.0..1.0).contains(&v) {
                return Err(format!("classical.{k} must be in [0, 1), found {v}"));
            }
        }
        if !(self.weight_min_score >= 0.0 && self.weight_min_score <= self.min_score) {
            return Err(format!(
                "classical.weight_min_score must be in [0, classical.min_score = {}], found {}",
                self.min_score, self.weight_min_score
            ));
        }
        if !(self.grow_level > 0.0 && self.grow_level < 1.0) {
            return Err(format!("classical.grow_level must be in (0, 1), found {}", self.grow_level));
        }
        for (k, v) in
            [("split_min_peak", self.split_min_peak), ("split_min_separation", self.split_min_separation)]
        {
            if !(v > 0.0) {
                return Err(format!("classical.{k} must be > 0, found {v}"));
            }
        }
        Ok(())
    }
}

/// Format tag of the model file.
pub const MODEL_FORMAT: &str = "wheat3dgs-classical/1";

/// The model file (`model.json`): the two forests, rows whose scikit-learn probabilities
/// the loader's tests reproduce, and a free-form record of what it was fitted on.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelFile {
    pub format: String,
    pub pixel: ForestFile,
    /// Absent in the intermediate file of the fit (pixel forest only).
    pub region: Option<ForestFile>,
    /// `{"pixel": [[features..., probability]], "region": [[...]]}`.
    #[serde(default)]
    pub checks: Option<serde_json::Value>,
    #[serde(default)]
    pub fitted_on: Option<serde_json::Value>,
}

/// The two classifiers of the detector.
#[derive(Clone, Debug)]
pub struct ClassicalModel {
    pub pixel: Forest,
    /// `None` only for the pixel-only file of the fit (not accepted by the detector).
    pub region: Option<Forest>,
}

/// The built-in model's text.
pub const BUILTIN_MODEL: &str = include_str!("model.json");

impl ClassicalModel {
    /// Parses and checks a model file's text; `source` names it in errors.
    pub fn parse(text: &str, source: &str) -> Result<ClassicalModel, PerceiveError> {
        let err = |msg: String| PerceiveError::ClassicalModel { file: source.to_string(), msg };
        let file: ModelFile =
            serde_json::from_str(text).map_err(|e| err(format!("not a model file: {e}")))?;
        if file.format != MODEL_FORMAT {
            return Err(err(format!("expected format \"{MODEL_FORMAT}\", found \"{}\"", file.format)));
        }
        let pixel = Forest::from_file(&file.pixel).map_err(|e| err(format!("pixel forest: {e}")))?;
        if pixel.n_features() != PIXEL_FEATURES {
            return Err(err(format!(
                "pixel forest: expected {PIXEL_FEATURES} features, found {} (fitted on another feature set)",
                pixel.n_features()
            )));
        }
        let region = match &file.region {
            Some(r) => {
                let f = Forest::from_file(r).map_err(|e| err(format!("region forest: {e}")))?;
                if f.n_features() != REGION_FEATURES {
                    return Err(err(format!(
                        "region forest: expected {REGION_FEATURES} features, found {} (fitted on another \
                         feature set)",
                        f.n_features()
                    )));
                }
                Some(f)
            }
            None => None,
        };
        Ok(ClassicalModel { pixel, region })
    }

    /// Reads a model file.
    pub fn load(path: &Path) -> Result<ClassicalModel, PerceiveError> {
        let text = std::fs::read_to_string(path).map_err(|e| PerceiveError::ClassicalModel {
            file: path.display().to_string(),
            msg: format!("cannot read: {e}"),
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// The built-in model (parsed once).
    pub fn builtin() -> Result<Arc<ClassicalModel>, PerceiveError> {
        static MODEL: OnceLock<Result<Arc<ClassicalModel>, String>> = OnceLock::new();
        MODEL
            .get_or_init(|| {
                ClassicalModel::parse(BUILTIN_MODEL, "built-in").map(Arc::new).map_err(|e| e.to_string())
            })
            .clone()
            .map_err(|msg| PerceiveError::ClassicalModel { file: "built-in".into(), msg })
    }

    /// The model named by `cfg.model`, or the built-in one; with a region forest when `detector`.
    fn for_config(cfg: &ClassicalConfig, detector: bool) -> Result<Arc<ClassicalModel>, PerceiveError> {
        let m = match &cfg.model {
            Some(p) => Arc::new(Self::load(p)?),
            None => Self::builtin()?,
        };
        if detector && m.region.is_none() {
            return Err(PerceiveError::ClassicalModel {
                file: cfg.model.as_ref().map_or("built-in".into(), |p| p.display().to_string()),
                msg: "expected a region forest, found none (the fit's intermediate file?)".into(),
            });
        }
        Ok(m)
    }
}

/// `img` resized to `reference_width` when it is wider (module doc, step 0).
pub fn working_frame(img: &RgbImage, reference_width: u32) -> Option<RgbImage> {
    let (fw, fh) = img.dimensions();
    (fw > reference_width).then(|| {
        let h = ((f64::from(fh) * f64::from(reference_width) / f64::from(fw)).round() as u32).max(1);
        image::imageops::resize(img, reference_width, h, image::imageops::FilterType::Triangle)
    })
}

/// Head probability of every pixel (step 1). Where a pixel cannot reach `floor` its value is
/// some probability below `floor` (the forest stops early; see [`Forest::raw_or_below`]).
pub fn probability_map(pixel: &Forest, f: &PixelFeatures, floor: f32) -> Vec<f32> {
    const CHUNK: usize = 32 * forest::BLOCK;
    let floor = forest::logit(floor);
    let mut out = vec![0.0; f.w * f.h];
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, chunk)| {
        let mut xs = [0f32; PIXEL_FEATURES * forest::BLOCK];
        for (b, lanes) in chunk.chunks_mut(forest::BLOCK).enumerate() {
            let i0 = c * CHUNK + b * forest::BLOCK;
            // A short last block repeats its last pixel in the spare lanes.
            for l in 0..forest::BLOCK {
                let i = i0 + l.min(lanes.len() - 1);
                for k in 0..PIXEL_FEATURES {
                    xs[l * PIXEL_FEATURES + k] = f.planes[k][i];
                }
            }
            let raw = pixel.raw_block(&xs, floor);
            for (o, r) in lanes.iter_mut().zip(raw) {
                *o = forest::sigmoid(r);
            }
        }
    });
    out
}

/// The lowest level of `c` (the detector never looks at probabilities below it).
fn lowest_level(c: &ClassicalConfig) -> f32 {
    c.levels.iter().copied().fold(1.0, f32::min)
}

/// Neighbours (8-connected) of pixel `i` of a `w x h` frame.
fn neighbours(i: usize, w: usize, h: usize) -> impl Iterator<Item = usize> {
    let (x, y) = ((i % w) as i64, (i / w) as i64);
    (-1i64..=1).flat_map(move |dy| (-1i64..=1).map(move |dx| (dx, dy))).filter_map(move |(dx, dy)| {
        let (nx, ny) = (x + dx, y + dy);
        ((dx, dy) != (0, 0) && nx >= 0 && ny >= 0 && nx < w as i64 && ny < h as i64)
            .then_some((ny * w as i64 + nx) as usize)
    })
}

/// 8-connected components of `mask`, each a list of pixel indices in the order they were
/// reached, components in raster order of their first pixel.
fn components(mask: &[bool], w: usize, h: usize) -> Vec<Vec<usize>> {
    let mut seen = vec![false; mask.len()];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    for s in 0..mask.len() {
        if !mask[s] || seen[s] {
            continue;
        }
        seen[s] = true;
        stack.push(s);
        let mut comp = Vec::new();
        while let Some(i) = stack.pop() {
            comp.push(i);
            for j in neighbours(i, w, h) {
                if mask[j] && !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        comp.sort_unstable();
        out.push(comp);
    }
    out
}

/// One candidate instance (step 2): pixel indices of the working frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Candidate {
    pub pixels: Vec<usize>,
    /// The probability level it was cut at.
    pub level: f32,
    /// A part of a watershed split.
    pub split: bool,
}

/// The candidates of a probability map (step 2) of a `w x h` frame, restricted to `allowed`
/// pixels; areas below `min_px` are dropped; `split` adds the watershed parts.
pub fn candidates(
    p: &[f32],
    w: usize,
    h: usize,
    c: &ClassicalConfig,
    allowed: Option<&[bool]>,
    split: bool,
    min_px: usize,
) -> Vec<Candidate> {
    let per_level: Vec<Vec<Candidate>> = c
        .levels
        .par_iter()
        .map(|&level| {
            let mask: Vec<bool> =
                p.iter().enumerate().map(|(i, &v)| v > level && allowed.is_none_or(|a| a[i])).collect();
            let mut out = Vec::new();
            for comp in components(&mask, w, h) {
                if comp.len() < min_px {
                    continue;
                }
                if split {
                    let (x0, y0, x1, y1) = window(&comp, w);
                    let ww = x1 - x0;
                    let mut inside = vec![false; ww * (y1 - y0)];
                    for &i in &comp {
                        inside[(i / w - y0) * ww + (i % w - x0)] = true;
                    }
                    let (lab, k) =
                        split_region(&inside, ww, y1 - y0, c.split_min_peak, c.split_min_separation);
                    if k >= 2 {
                        let mut parts: Vec<Vec<usize>> = vec![Vec::new(); k as usize];
                        for (j, &l) in lab.iter().enumerate() {
                            if l > 0 {
                                parts[l as usize - 1].push((y0 + j / ww) * w + x0 + j % ww);
                            }
                        }
                        out.extend(parts.into_iter().filter(|q| q.len() >= min_px).map(|pixels| Candidate {
                            pixels,
                            level,
                            split: true,
                        }));
                    }
                }
                out.push(Candidate { pixels: comp, level, split: false });
            }
            out
        })
        .collect();
    per_level.into_iter().flatten().collect()
}

/// Number of region features.
pub const REGION_FEATURES: usize = 16;

/// Features of one candidate (step 3), in order: area (pixels of a `reference_width` frame: the
/// pixel count over `scale`), its logarithm, elongation (ratio of the principal axes' standard
/// deviations), mean, largest and lower-quartile pixel probability, mean r, g, b, mean and
/// standard deviation of the value, mean value of a 2-pixel ring around the region, contrast
/// (mean value minus ring value), fill (area over box area), the level, 1 for a watershed part.
pub fn region_features(f: &PixelFeatures, p: &[f32], cand: &Candidate, scale: f32) -> [f32; REGION_FEATURES] {
    let px = &cand.pixels;
    let n = px.len().max(1) as f64;
    let mut s = [0f64; 6];
    let mut probs: Vec<f32> = Vec::with_capacity(px.len());
    for &i in px {
        probs.push(p[i]);
        for (k, plane) in [0usize, 1, 2, 3].iter().enumerate() {
            s[k] += f64::from(f.get(i, *plane));
        }
        s[4] += f64::from(f.get(i, 3)).powi(2);
        s[5] += f64::from(p[i]);
    }
    probs.sort_by(f32::total_cmp);
    let q1 = probs.get((probs.len().saturating_sub(1)) / 4).copied().unwrap_or(0.0);
    let pmax = probs.last().copied().unwrap_or(0.0);
    let v = s[3] / n;
    let var = (s[4] / n - v * v).max(0.0);
    let ring = ring_mean(&f.planes[3], f.w, f.h, px).unwrap_or(v as f32);
    let (x0, y0, x1, y1) = window(px, f.w);
    let area = px.len() as f32 / scale;
    [
        area,
        area.ln(),
        elongation(px, f.w),
        (s[5] / n) as f32,
        pmax,
        q1,
        (s[0] / n) as f32,
        (s[1] / n) as f32,
        (s[2] / n) as f32,
        v as f32,
        var.sqrt() as f32,
        ring,
        v as f32 - ring,
        px.len() as f32 / ((x1 - x0) * (y1 - y0)) as f32,
        cand.level,
        f32::from(u8::from(cand.split)),
    ]
}

/// Mean of `val` over the pixels within 2 pixels (Chebyshev) of the region but outside it;
/// `None` when there are none.
fn ring_mean(val: &[f32], w: usize, h: usize, pixels: &[usize]) -> Option<f32> {
    let (x0, y0, x1, y1) = window(pixels, w);
    let (wx0, wy0) = (x0.saturating_sub(2), y0.saturating_sub(2));
    let (wx1, wy1) = ((x1 + 2).min(w), (y1 + 2).min(h));
    let ww = wx1 - wx0;
    let wh = wy1 - wy0;
    let mut inside = vec![false; ww * wh];
    for &i in pixels {
        inside[(i / w - wy0) * ww + (i % w - wx0)] = true;
    }
    // Dilate by 2 (separable max over a 5-pixel window).
    let mut rows = vec![false; ww * wh];
    for y in 0..wh {
        for x in 0..ww {
            rows[y * ww + x] = (x.saturating_sub(2)..(x + 3).min(ww)).any(|xx| inside[y * ww + xx]);
        }
    }
    let (mut sum, mut n) = (0f64, 0usize);
    for y in 0..wh {
        for x in 0..ww {
            let near = (y.saturating_sub(2)..(y + 3).min(wh)).any(|yy| rows[yy * ww + x]);
            if near && !inside[y * ww + x] {
                sum += f64::from(val[(wy0 + y) * w + wx0 + x]);
                n += 1;
            }
        }
    }
    (n > 0).then(|| (sum / n as f64) as f32)
}

/// Steps 1–2 of a working frame: its features and the candidates with their region features
/// (the pixel probabilities are summarised in the latter).
pub struct Analysis {
    pub features: PixelFeatures,
    /// Pixel probabilities (exact down to the lowest level or `grow_level`, whichever is lower).
    pub prob: Vec<f32>,
    pub candidates: Vec<(Candidate, [f32; REGION_FEATURES])>,
}

/// Pixels of a `w`-wide working frame per pixel of a `reference_width` frame, and `min_area` in
/// pixels of the working frame (at least 1).
fn area_scale(c: &ClassicalConfig, w: usize) -> (f32, usize) {
    let scale = (w as f32 / c.reference_width as f32).powi(2);
    (scale, ((c.min_area as f32 * scale).round() as usize).max(1))
}

/// Steps 1–3 (without the region score) of the working frame `work`.
pub fn analyse(pixel: &Forest, work: &RgbImage, c: &ClassicalConfig) -> Analysis {
    let features = PixelFeatures::new(work);
    let floor = if c.grow_px > 0 { lowest_level(c).min(c.grow_level) } else { lowest_level(c) };
    let prob = probability_map(pixel, &features, floor);
    let (scale, min_px) = area_scale(c, features.w);
    let cands = candidates(&prob, features.w, features.h, c, None, true, min_px);
    let candidates = cands
        .into_par_iter()
        .map(|cand| {
            let x = region_features(&features, &prob, &cand, scale);
            (cand, x)
        })
        .collect();
    Analysis { features, prob, candidates }
}

/// Step 5: grows the instances `kept` (best first, pixels disjoint) into unclaimed pixels with
/// `prob >= level` within `steps` 8-connected steps, breadth first so a pixel goes to the
/// nearest instance (the better one on a tie), and only past the ends of each instance along
/// its major axis, within the band its own pixels span across that axis (a head's core
/// extended to its tips, not widened).
pub fn grow(kept: &mut [(Vec<usize>, f32)], prob: &[f32], w: usize, h: usize, level: f32, steps: u32) {
    if steps == 0 {
        return;
    }
    // Per instance: centroid, unit minor axis, the band |offset along minor| <= half, and the
    // span of its pixels along the major axis.
    let bands: Vec<([f64; 2], [f64; 2], f64, [f64; 2])> = kept
        .iter()
        .map(|(pixels, _)| {
            let (_, mx, my, sxx, syy, sxy) = pixel_moments(pixels, w);
            // Major axis angle of the second moments; the minor axis is perpendicular.
            let theta = 0.5 * (2.0 * sxy).atan2(sxx - syy);
            let minor = [-theta.sin(), theta.cos()];
            let half = pixels
                .iter()
                .map(|&i| (((i % w) as f64 - mx) * minor[0] + ((i / w) as f64 - my) * minor[1]).abs())
                .fold(0.0, f64::max);
            let span = pixels.iter().fold([f64::INFINITY, f64::NEG_INFINITY], |s, &i| {
                let a = ((i % w) as f64 - mx) * minor[1] - ((i / w) as f64 - my) * minor[0];
                [s[0].min(a), s[1].max(a)]
            });
            ([mx, my], minor, half + 0.5, span)
        })
        .collect();
    // Beyond the ends of the core along its major axis, within its band.
    let in_band = |k: usize, j: usize| {
        let (c, m, half, span) = &bands[k];
        let (dx, dy) = ((j % w) as f64 - c[0], (j / w) as f64 - c[1]);
        let along = dx * m[1] - dy * m[0];
        (dx * m[0] + dy * m[1]).abs() <= *half && (along < span[0] + 0.5 || along > span[1] - 0.5)
    };
    let mut owner = vec![u32::MAX; w * h];
    let mut front: Vec<(usize, u32)> = Vec::new();
    for (k, (pixels, _)) in kept.iter().enumerate() {
        for &i in pixels {
            owner[i] = k as u32;
            front.push((i, k as u32));
        }
    }
    for _ in 0..steps {
        let mut next = Vec::new();
        for &(i, k) in &front {
            for j in neighbours(i, w, h) {
                if owner[j] == u32::MAX && prob[j] >= level && in_band(k as usize, j) {
                    owner[j] = k;
                    next.push((j, k));
                }
            }
        }
        if next.is_empty() {
            break;
        }
        for &(j, k) in &next {
            kept[k as usize].0.push(j);
        }
        front = next;
    }
    for (pixels, _) in kept.iter_mut() {
        pixels.sort_unstable();
    }
}

/// Step 4: the best candidates whose overlap with better ones is at most `max_overlap`, each
/// cut to its unclaimed pixels, as `(pixels, score)` best first.
pub fn select(
    scored: Vec<(Candidate, f32)>,
    n_px: usize,
    max_overlap: f32,
    min_px: usize,
) -> Vec<(Vec<usize>, f32)> {
    let mut scored = scored;
    scored.sort_by(|a, b| {
        b.1.total_cmp(&a.1)
            .then(a.0.pixels[0].cmp(&b.0.pixels[0]))
            .then(a.0.pixels.len().cmp(&b.0.pixels.len()))
    });
    let mut claimed = vec![false; n_px];
    let mut out = Vec::new();
    for (cand, score) in scored {
        let taken = cand.pixels.iter().filter(|&&i| claimed[i]).count();
        if taken as f32 > max_overlap * cand.pixels.len() as f32 {
            continue;
        }
        let free: Vec<usize> = cand.pixels.into_iter().filter(|&i| !claimed[i]).collect();
        if free.len() < min_px {
            continue;
        }
        for &i in &free {
            claimed[i] = true;
        }
        out.push((free, score));
    }
    out
}

/// The classical detector (module doc).
#[derive(Clone, Debug)]
pub struct ClassicalDetector {
    cfg: ClassicalConfig,
    model: Arc<ClassicalModel>,
}

impl ClassicalDetector {
    pub fn new(cfg: ClassicalConfig) -> Result<Self, PerceiveError> {
        cfg.validate().map_err(PerceiveError::Config)?;
        let model = ClassicalModel::for_config(&cfg, true)?;
        Ok(Self { cfg, model })
    }
}

impl ClassicalDetector {
    /// Steps 0-5, and with `weights` step 6: `(instances, recall-oriented superset)`.
    fn run(&self, img: &RgbImage, weights: bool) -> (Vec<Detection>, Option<Vec<Detection>>) {
        let c = &self.cfg;
        let region = self.model.region.as_ref().expect("checked in ClassicalDetector::new");
        let (fw, fh) = img.dimensions();
        let reduced = working_frame(img, c.reference_width);
        let work = reduced.as_ref().unwrap_or(img);
        let a = analyse(&self.model.pixel, work, c);
        let (w, h) = (a.features.w, a.features.h);
        let (scale, min_px) = area_scale(c, w);
        let lowest = if weights { c.weight_min_score.min(c.min_score) } else { c.min_score };
        let scored: Vec<(Candidate, f32)> = a
            .candidates
            .into_par_iter()
            .filter(|(cand, _)| cand.pixels.len() as f32 / scale <= c.max_area as f32)
            .map(|(cand, x)| {
                let s = region.prob(&x);
                (cand, s)
            })
            .filter(|(_, s)| *s >= lowest)
            .collect();
        // Selection is best first, so the instances at or above `min_score` are the same
        // whether or not the weaker candidates take part.
        let mut kept = select(scored, w * h, c.max_overlap, min_px);
        let weak = kept.split_off(kept.iter().position(|(_, s)| *s < c.min_score).unwrap_or(kept.len()));
        grow(&mut kept, &a.prob, w, h, c.grow_level, c.grow_px);
        let to_dets = |set: Vec<(Vec<usize>, f32)>| {
            let mut dets: Vec<Detection> = set
                .into_par_iter()
                .filter_map(|(pixels, score)| {
                    let m = local_mask(&pixels, w);
                    let m =
                        if reduced.is_some() { upsample_mask(&m, (w as u32, h as u32), (fw, fh)) } else { m };
                    if m.area() == 0 {
                        return None;
                    }
                    let bbox = BBox::new(m.x as f32, m.y as f32, (m.x + m.w) as f32, (m.y + m.h) as f32);
                    Some(Detection { bbox, score, class: 0, mask: Some(m) })
                })
                .collect();
            dets.sort_by(|a, b| {
                b.score
                    .total_cmp(&a.score)
                    .then(a.bbox.y0.total_cmp(&b.bbox.y0))
                    .then(a.bbox.x0.total_cmp(&b.bbox.x0))
            });
            dets
        };
        let weight = weights.then(|| {
            // Step 6: the grown instances and the weaker candidates' pixels they left free.
            let mut claimed = vec![false; w * h];
            for (pixels, _) in &kept {
                for &i in pixels {
                    claimed[i] = true;
                }
            }
            let mut set = kept.clone();
            set.extend(weak.into_iter().filter_map(|(pixels, s)| {
                let free: Vec<usize> = pixels.into_iter().filter(|&i| !claimed[i]).collect();
                (free.len() >= min_px).then_some((free, s))
            }));
            to_dets(set)
        });
        (to_dets(kept), weight)
    }
}

impl Detector for ClassicalDetector {
    fn name(&self) -> &'static str {
        "classical"
    }

    fn detect(&mut self, img: &RgbImage) -> Result<Vec<Detection>, PerceiveError> {
        Ok(self.run(img, false).0)
    }

    fn detect_with_weights(
        &mut self,
        img: &RgbImage,
    ) -> Result<(Vec<Detection>, Option<Vec<Detection>>), PerceiveError> {
        Ok(self.run(img, true))
    }
}

/// The classical segmenter (module doc).
#[derive(Clone, Debug)]
pub struct ClassicalSegmenter {
    cfg: ClassicalConfig,
    model: Arc<ClassicalModel>,
}

impl ClassicalSegmenter {
    pub fn new(cfg: ClassicalConfig) -> Result<Self, PerceiveError> {
        cfg.validate().map_err(PerceiveError::Config)?;
        let model = ClassicalModel::for_config(&cfg, false)?;
        Ok(Self { cfg, model })
    }
}

impl Segmenter for ClassicalSegmenter {
    fn name(&self) -> &'static str {
        "classical"
    }

    fn segment(&mut self, img: &RgbImage, dets: &[Detection]) -> Result<Vec<LocalMask>, PerceiveError> {
        if dets.iter().all(|d| d.mask.is_some()) {
            return Ok(dets.iter().filter_map(|d| d.mask.clone()).collect());
        }
        let c = &self.cfg;
        let (fw, fh) = img.dimensions();
        let reduced = working_frame(img, c.reference_width);
        let work = reduced.as_ref().unwrap_or(img);
        let f = PixelFeatures::new(work);
        let p = probability_map(&self.model.pixel, &f, lowest_level(c));
        let (w, h) = (f.w, f.h);
        let (sx, sy) = (w as f32 / fw as f32, h as f32 / fh as f32);
        let one = ClassicalConfig { levels: vec![lowest_level(c)], ..c.clone() };
        Ok(dets
            .iter()
            .map(|d| {
                if let Some(m) = &d.mask {
                    return m.clone();
                }
                let b = BBox::new(d.bbox.x0 * sx, d.bbox.y0 * sy, d.bbox.x1 * sx, d.bbox.y1 * sy);
                let (x0, y0, x1, y1) = b.pixel_range(w as u32, h as u32);
                let mut allowed = vec![false; w * h];
                for y in y0..y1 {
                    for x in x0..x1 {
                        allowed[y as usize * w + x as usize] = true;
                    }
                }
                let best = candidates(&p, w, h, &one, Some(&allowed), false, 1)
                    .into_iter()
                    .max_by_key(|r| (r.pixels.len(), std::cmp::Reverse(r.pixels[0])));
                match best {
                    Some(r) => {
                        let m = local_mask(&r.pixels, w);
                        if reduced.is_some() {
                            upsample_mask(&m, (w as u32, h as u32), (fw, fh))
                        } else {
                            m
                        }
                    }
                    None => LocalMask { x: x0, y: y0, w: 0, h: 0, bits: vec![] },
                }
            })
            .collect())
    }
}

/// Chamfer (3-4) distance to the region's border, in pixels, over a window.
fn distance_transform(inside: &[bool], w: usize, h: usize) -> Vec<f32> {
    const BIG: f32 = 1e9;
    let mut d: Vec<f32> = inside.iter().map(|&b| if b { BIG } else { 0.0 }).collect();
    let at = |d: &Vec<f32>, x: i64, y: i64| {
        if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
            0.0
        } else {
            d[y as usize * w + x as usize]
        }
    };
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            let i = y as usize * w + x as usize;
            if d[i] == 0.0 {
                continue;
            }
            let v = (at(&d, x - 1, y) + 1.0)
                .min(at(&d, x, y - 1) + 1.0)
                .min(at(&d, x - 1, y - 1) + 1.4)
                .min(at(&d, x + 1, y - 1) + 1.4);
            d[i] = d[i].min(v);
        }
    }
    for y in (0..h as i64).rev() {
        for x in (0..w as i64).rev() {
            let i = y as usize * w + x as usize;
            if d[i] == 0.0 {
                continue;
            }
            let v = (at(&d, x + 1, y) + 1.0)
                .min(at(&d, x, y + 1) + 1.0)
                .min(at(&d, x + 1, y + 1) + 1.4)
                .min(at(&d, x - 1, y + 1) + 1.4);
            d[i] = d[i].min(v);
        }
    }
    d
}

/// Splits one region (a window mask) by a distance-transform watershed; returns one label per
/// pixel (0 outside, 1.. per part). One part when there are not two separated peaks.
pub fn split_region(
    inside: &[bool],
    w: usize,
    h: usize,
    min_peak: f32,
    min_separation: f32,
) -> (Vec<u32>, u32) {
    let d = distance_transform(inside, w, h);
    // Local maxima (8-neighbourhood, >=) above min_peak, strongest first.
    let mut peaks: Vec<(f32, usize)> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if d[i] < min_peak {
                continue;
            }
            let mut is_max = true;
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    if (dx, dy) != (0, 0) && nx >= 0 && ny >= 0 && nx < w as i64 && ny < h as i64 {
                        is_max &= d[ny as usize * w + nx as usize] <= d[i];
                    }
                }
            }
            if is_max {
                peaks.push((d[i], i));
            }
        }
    }
    peaks.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    // Keep peaks far enough from every stronger kept peak.
    let mut seeds: Vec<(f32, usize)> = Vec::new();
    for (v, i) in peaks {
        let (x, y) = ((i % w) as f32, (i / w) as f32);
        let far = seeds.iter().all(|&(sv, s)| {
            let (sx, sy) = ((s % w) as f32, (s / w) as f32);
            ((x - sx).powi(2) + (y - sy).powi(2)).sqrt() > min_separation * v.min(sv)
        });
        // A saddle between two seeds must dip: require the straight path between them to leave
        // the core (distance below half the weaker peak) somewhere.
        let dips = seeds.iter().all(|&(sv, s)| {
            let (sx, sy) = ((s % w) as f32, (s / w) as f32);
            let steps = ((x - sx).abs().max((y - sy).abs()) as usize).max(1);
            (0..=steps).any(|k| {
                let t = k as f32 / steps as f32;
                let (px, py) = ((x + (sx - x) * t).round() as usize, (y + (sy - y) * t).round() as usize);
                d[py.min(h - 1) * w + px.min(w - 1)] < 0.6 * v.min(sv)
            })
        });
        if far && dips {
            seeds.push((v, i));
        }
    }
    let mut lab = vec![0u32; w * h];
    if seeds.len() < 2 {
        for (l, &b) in lab.iter_mut().zip(inside) {
            *l = u32::from(b);
        }
        return (lab, u32::from(inside.iter().any(|&b| b)));
    }
    // Flood from the seeds in order of decreasing distance (priority queue on quantised
    // distance, ties by pixel index: deterministic).
    let mut heap = std::collections::BinaryHeap::new();
    for (k, &(_, i)) in seeds.iter().enumerate() {
        lab[i] = k as u32 + 1;
        heap.push(((d[i] * 100.0) as i64, std::cmp::Reverse(i)));
    }
    while let Some((_, std::cmp::Reverse(i))) = heap.pop() {
        let (x, y) = (i % w, i / w);
        for dy in -1i64..=1 {
            for dx in -1i64..=1 {
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                    continue;
                }
                let j = ny as usize * w + nx as usize;
                if inside[j] && lab[j] == 0 {
                    lab[j] = lab[i];
                    heap.push(((d[j] * 100.0) as i64, std::cmp::Reverse(j)));
                }
            }
        }
    }
    (lab, seeds.len() as u32)
}

fn window(pixels: &[usize], w: usize) -> (usize, usize, usize, usize) {
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    for &i in pixels {
        let (x, y) = (i % w, i / w);
        x0 = x0.min(x);
        y0 = y0.min(y);
        x1 = x1.max(x);
        y1 = y1.max(y);
    }
    (x0, y0, x1 + 1, y1 + 1)
}

fn local_mask(pixels: &[usize], w: usize) -> LocalMask {
    let (x0, y0, x1, y1) = window(pixels, w);
    let (mw, mh) = (x1 - x0, y1 - y0);
    let mut bits = vec![false; mw * mh];
    for &i in pixels {
        bits[(i / w - y0) * mw + (i % w - x0)] = true;
    }
    LocalMask { x: x0 as u32, y: y0 as u32, w: mw as u32, h: mh as u32, bits }
}

/// Maps a mask of a `from`-sized frame onto a `to`-sized frame of the same view: a pixel of
/// `to` belongs to the mask when the `from` pixel under its centre does (nearest neighbour),
/// cropped to the pixels set.
pub fn upsample_mask(m: &LocalMask, from: (u32, u32), to: (u32, u32)) -> LocalMask {
    let (sx, sy) = (f64::from(from.0) / f64::from(to.0), f64::from(from.1) / f64::from(to.1));
    // Source column (row) under the centre of target column (row) `t`.
    let src = |t: u32, s: f64, n: u32| (((f64::from(t) + 0.5) * s) as u32).min(n.saturating_sub(1));
    let span = |lo: u32, len: u32, s: f64, n_to: u32| {
        let a = ((f64::from(lo) / s).floor() as u32).saturating_sub(1);
        let b = ((f64::from(lo + len) / s).ceil() as u32 + 1).min(n_to);
        (a.min(b), b)
    };
    let (x0, x1) = span(m.x, m.w, sx, to.0);
    let (y0, y1) = span(m.y, m.h, sy, to.1);
    let inside = |x: u32, y: u32| {
        let (u, v) = (src(x, sx, from.0), src(y, sy, from.1));
        u >= m.x
            && v >= m.y
            && u < m.x + m.w
            && v < m.y + m.h
            && m.bits[((v - m.y) * m.w + (u - m.x)) as usize]
    };
    let pixels: Vec<usize> = (y0..y1)
        .flat_map(|y| (x0..x1).map(move |x| (x, y)))
        .filter(|&(x, y)| inside(x, y))
        .map(|(x, y)| y as usize * to.0 as usize + x as usize)
        .collect();
    if pixels.is_empty() {
        return LocalMask { x: x0, y: y0, w: 0, h: 0, bits: vec![] };
    }
    local_mask(&pixels, to.0 as usize)
}

/// Second moments of pixels of a `w`-wide frame: `(n, mean x, mean y, Σdx², Σdy², Σdxdy)`,
/// the sums about the mean.
fn pixel_moments(pixels: &[usize], w: usize) -> (f64, f64, f64, f64, f64, f64) {
    let n = pixels.len() as f64;
    let (mut sx, mut sy) = (0.0, 0.0);
    for &i in pixels {
        sx += (i % w) as f64;
        sy += (i / w) as f64;
    }
    let (mx, my) = (sx / n, sy / n);
    let (mut cxx, mut cyy, mut cxy) = (0.0, 0.0, 0.0);
    for &i in pixels {
        let (dx, dy) = ((i % w) as f64 - mx, (i / w) as f64 - my);
        cxx += dx * dx;
        cyy += dy * dy;
        cxy += dx * dy;
    }
    (n, mx, my, cxx, cyy, cxy)
}

/// Elongation: ratio of the standard deviations along the principal axes.
fn elongation(pixels: &[usize], w: usize) -> f32 {
    let (n, _, _, cxx, cyy, cxy) = pixel_moments(pixels, w);
    let (a, b, c) = (cxx / n + 1.0 / 12.0, cyy / n + 1.0 / 12.0, cxy / n);
    let disc = (((a - b) / 2.0).powi(2) + c * c).sqrt();
    let (l1, l2) = ((a + b) / 2.0 + disc, ((a + b) / 2.0 - disc).max(1.0 / 12.0));
    (l1 / l2).sqrt() as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    #[test]
    fn builtin_model_reproduces_the_fit_scripts_probabilities() {
        // The fit script stores rows with scikit-learn's predict_proba; the forests here must
        // give the same probabilities (f64 sums, f32 output).
        let m = ClassicalModel::builtin().unwrap();
        let file: ModelFile = serde_json::from_str(BUILTIN_MODEL).unwrap();
        let checks = file.checks.expect("the built-in model has checks");
        let region = m.region.as_ref().unwrap();
        for (name, forest, n) in [("pixel", &m.pixel, PIXEL_FEATURES), ("region", region, REGION_FEATURES)] {
            let rows = checks[name].as_array().unwrap();
            assert!(rows.len() >= 8, "{name}: {} rows", rows.len());
            for row in rows {
                let v: Vec<f32> =
                    row.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
                assert_eq!(v.len(), n + 1);
                let p = forest.prob(&v[..n]);
                assert!((p - v[n]).abs() < 1e-5, "{name}: {p} vs scikit-learn {}", v[n]);
            }
        }
    }

    #[test]
    fn model_files_that_do_not_fit_are_one_line_errors() {
        let e = ClassicalModel::parse("{", "m.json").unwrap_err().to_string();
        assert!(e.starts_with("classical model m.json: not a model file"), "{e}");
        let mut file: ModelFile = serde_json::from_str(BUILTIN_MODEL).unwrap();
        file.format = "other/2".into();
        let e =
            ClassicalModel::parse(&serde_json::to_string(&file).unwrap(), "m.json").unwrap_err().to_string();
        assert!(e.contains("expected format \"wheat3dgs-classical/1\", found \"other/2\""), "{e}");
        let mut file: ModelFile = serde_json::from_str(BUILTIN_MODEL).unwrap();
        file.pixel.n_features = 40;
        let e =
            ClassicalModel::parse(&serde_json::to_string(&file).unwrap(), "m.json").unwrap_err().to_string();
        assert!(e.contains("pixel forest"), "{e}");
        let mut file: ModelFile = serde_json::from_str(BUILTIN_MODEL).unwrap();
        file.region = None;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("pixel-only.json");
        std::fs::write(&path, serde_json::to_string(&file).unwrap()).unwrap();
        let cfg = ClassicalConfig { model: Some(path.clone()), ..Default::default() };
        let e = ClassicalDetector::new(cfg.clone()).unwrap_err().to_string();
        assert!(e.contains("expected a region forest, found none"), "{e}");
        // The segmenter needs the pixel forest only.
        assert!(ClassicalSegmenter::new(cfg).is_ok());
        let missing = ClassicalConfig { model: Some(dir.path().join("none.json")), ..Default::default() };
        let e = ClassicalDetector::new(missing).unwrap_err().to_string();
        assert!(e.contains("none.json: cannot read"), "{e}");
        assert!(!e.contains('\n'));
    }

    /// Probability map of a 30 x 12 frame: two 9 x 6 blobs at 0.9 joined by a 2-pixel bridge at
    /// 0.6, on a background of 0.1.
    fn two_blobs() -> (Vec<f32>, usize, usize) {
        let (w, h) = (30, 12);
        let p = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                if (3..9).contains(&y) && ((4..13).contains(&x) || (15..24).contains(&x)) {
                    0.9
                } else if (5..7).contains(&y) && (13..15).contains(&x) {
                    0.6
                } else {
                    0.1
                }
            })
            .collect();
        (p, w, h)
    }

    #[test]
    fn candidate_hierarchy_splits_touching_blobs_at_higher_levels() {
        let (p, w, h) = two_blobs();
        let c = ClassicalConfig { levels: vec![0.5, 0.85], ..Default::default() };
        let cands = candidates(&p, w, h, &c, None, false, 4);
        let summary: Vec<(f32, usize)> = cands.iter().map(|c| (c.level, c.pixels.len())).collect();
        // Level 0.5: one region of 54 + 54 + 4 pixels; level 0.85: the two blobs.
        assert_eq!(summary, vec![(0.5, 112), (0.85, 54), (0.85, 54)]);
        // With the watershed, the joined region at 0.5 also gives its two parts.
        let cands = candidates(&p, w, h, &c, None, true, 4);
        let parts: Vec<usize> = cands.iter().filter(|c| c.split).map(|c| c.pixels.len()).collect();
        assert_eq!(parts.len(), 2, "{cands:?}");
        assert_eq!(parts.iter().sum::<usize>(), 112);
        // `allowed` restricts to the left half; `min_px` drops small ones.
        let left: Vec<bool> = (0..w * h).map(|i| i % w < 14).collect();
        let cands = candidates(&p, w, h, &c, Some(&left), false, 4);
        assert_eq!(cands.iter().map(|c| c.pixels.len()).collect::<Vec<_>>(), vec![56, 54]);
        assert!(candidates(&p, w, h, &c, None, false, 200).is_empty());
    }

    #[test]
    fn selection_keeps_the_best_non_overlapping_candidates() {
        let (p, w, h) = two_blobs();
        let c = ClassicalConfig { levels: vec![0.5, 0.85], ..Default::default() };
        let cands = candidates(&p, w, h, &c, None, false, 4);
        // The two blobs score above their union: both kept, the union dropped (it overlaps them
        // entirely but its 4 bridge pixels).
        let scores = [0.6, 0.9, 0.8];
        let scored: Vec<(Candidate, f32)> = cands.iter().cloned().zip(scores).collect();
        let kept = select(scored, w * h, 0.3, 4);
        assert_eq!(kept.iter().map(|k| (k.0.len(), k.1)).collect::<Vec<_>>(), vec![(54, 0.9), (54, 0.8)]);
        // The union first: it wins and the blobs inside it are dropped.
        let scores = [0.95, 0.9, 0.8];
        let scored: Vec<(Candidate, f32)> = cands.iter().cloned().zip(scores).collect();
        let kept = select(scored, w * h, 0.3, 4);
        assert_eq!(kept.iter().map(|k| (k.0.len(), k.1)).collect::<Vec<_>>(), vec![(112, 0.95)]);
        // A candidate half covered by a kept one keeps its free pixels when allowed to overlap.
        let a = Candidate { pixels: (0..10).collect(), level: 0.5, split: false };
        let b = Candidate { pixels: (5..15).collect(), level: 0.5, split: false };
        let kept = select(vec![(a.clone(), 0.9), (b.clone(), 0.8)], 20, 0.5, 1);
        assert_eq!(kept[1].0, (10..15).collect::<Vec<_>>());
        assert_eq!(select(vec![(a, 0.9), (b, 0.8)], 20, 0.3, 1).len(), 1);
    }

    /// Growth extends an instance along its major axis into probable pixels, not across it,
    /// not into improbable pixels, and a pixel between two instances goes to the nearer one.
    #[test]
    fn growth_extends_cores_along_their_axis_only() {
        let (w, h) = (20usize, 9usize);
        // A probable horizontal strip (rows 3..=5, columns 1..=18) with a probable bulge above
        // it (rows 0..=2, columns 8..=11), improbable elsewhere.
        let mut p = vec![0.1f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let strip = (3..=5).contains(&y) && (1..=18).contains(&x);
                let bulge = y <= 2 && (8..=11).contains(&x);
                if strip || bulge {
                    p[y * w + x] = 0.4;
                }
            }
        }
        // The core: rows 3..=5, columns 7..=12 (major axis horizontal).
        let core: Vec<usize> = (3..=5).flat_map(|y| (7..=12).map(move |x| y * w + x)).collect();
        let mut kept = vec![(core.clone(), 0.9)];
        grow(&mut kept, &p, w, h, 0.3, 3);
        let px = &kept[0].0;
        let has = |x: usize, y: usize| px.binary_search(&(y * w + x)).is_ok();
        // Three steps along the axis each way, within the strip.
        assert!(has(4, 4) && has(15, 4) && !has(3, 4) && !has(16, 4), "{px:?}");
        // Not across: the bulge above the core stays out.
        assert!(!has(9, 2) && !has(10, 0));
        assert_eq!(px.len(), 3 * 12);
        // Below the level nothing grows; zero steps changes nothing.
        let mut k = vec![(core.clone(), 0.9)];
        grow(&mut k, &p, w, h, 0.5, 3);
        assert_eq!(k[0].0, core);
        grow(&mut k, &p, w, h, 0.3, 0);
        assert_eq!(k[0].0, core);
        // Two cores on one strip: the pixels between them split by distance.
        let left: Vec<usize> = (3..=5).flat_map(|y| (1..=3).map(move |x| y * w + x)).collect();
        let right: Vec<usize> = (3..=5).flat_map(|y| (9..=11).map(move |x| y * w + x)).collect();
        let mut two = vec![(left, 0.9), (right, 0.8)];
        grow(&mut two, &p, w, h, 0.3, 10);
        let owns = |k: usize, x: usize| two[k].0.binary_search(&(4 * w + x)).is_ok();
        assert!(owns(0, 5) && owns(1, 7) && owns(1, 18));
        // Column 6 is 3 steps from both: the better (first) instance takes it.
        assert!(owns(0, 6) && !owns(1, 6));
    }

    #[test]
    fn region_features_hand_computed() {
        // 6 x 5 grey frame (value 0.4) with a 2 x 2 block of (0.8, 0.8, 0.4) at x 2..4, y 1..3;
        // every other pixel lies in its 2-pixel ring (value 0.4), so the contrast is 0.4.
        let img = RgbImage::from_fn(6, 5, |x, y| {
            if (2..4).contains(&x) && (1..3).contains(&y) {
                Rgb([204, 204, 102])
            } else {
                Rgb([102, 102, 102])
            }
        });
        let f = PixelFeatures::new(&img);
        let p: Vec<f32> = (0..30).map(|i| i as f32 / 100.0).collect();
        let cand = Candidate { pixels: vec![8, 9, 14, 15], level: 0.7, split: true };
        let x = region_features(&f, &p, &cand, 1.0);
        let e = [4.0, 4f32.ln(), 1.0, 0.115, 0.15, 0.08, 0.8, 0.8, 0.4, 0.8, 0.0, 0.4, 0.4, 1.0, 0.7, 1.0];
        for (k, (g, e)) in x.iter().zip(&e).enumerate() {
            assert!((g - e).abs() < 1e-4, "feature {k}: {g} vs {e}");
        }
        // Areas are in reference-frame pixels: a frame twice as wide (scale 4) sees 4 px as 1.
        assert!((region_features(&f, &p, &cand, 4.0)[0] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn a_flat_frame_has_no_heads_and_boxes_on_it_get_empty_masks() {
        let img = RgbImage::from_pixel(96, 72, Rgb([110, 95, 78]));
        assert!(ClassicalDetector::new(ClassicalConfig::default()).unwrap().detect(&img).unwrap().is_empty());
        let det = Detection { bbox: BBox::new(10.0, 10.0, 40.0, 30.0), score: 0.9, class: 0, mask: None };
        let with =
            Detection { mask: Some(LocalMask { x: 1, y: 2, w: 1, h: 1, bits: vec![true] }), ..det.clone() };
        let m =
            ClassicalSegmenter::new(ClassicalConfig::default()).unwrap().segment(&img, &[det, with]).unwrap();
        assert_eq!(m[0].area(), 0);
        assert_eq!((m[1].x, m[1].y, m[1].area()), (1, 2, 1));
    }

    #[test]
    fn config_ranges() {
        assert!(ClassicalConfig::default().validate().is_ok());
        let c = ClassicalConfig { levels: vec![0.5, 1.2], ..Default::default() };
        assert!(c.validate().unwrap_err().contains("classical.levels[1]"));
        let c = ClassicalConfig { levels: vec![], ..Default::default() };
        assert!(c.validate().unwrap_err().contains("classical.levels"));
        let c = ClassicalConfig { min_area: 10, max_area: 5, ..Default::default() };
        assert!(c.validate().unwrap_err().contains("classical.min_area"));
        let c = ClassicalConfig { max_overlap: 1.0, ..Default::default() };
        assert!(c.validate().unwrap_err().contains("classical.max_overlap"));
        let c = ClassicalConfig { grow_level: 0.0, ..Default::default() };
        assert!(c.validate().unwrap_err().contains("classical.grow_level"));
        let c = ClassicalConfig { weight_min_score: 0.6, ..Default::default() };
        assert!(c.validate().unwrap_err().contains("classical.weight_min_score"));
        let c = ClassicalConfig { weight_min_score: -0.1, ..Default::default() };
        assert!(c.validate().unwrap_err().contains("classical.weight_min_score"));
        assert!(ClassicalConfig { weight_min_score: 0.5, ..Default::default() }.validate().is_ok());
        let c = ClassicalConfig { split_min_peak: f32::NAN, ..Default::default() };
        assert!(c.validate().unwrap_err().contains("classical.split_min_peak"));
    }

    #[test]
    fn split_region_hand_made_dumbbell() {
        // Two 7x7 squares joined by a 5-pixel bridge one pixel thick: peaks 4 at x = 3 and 15.
        let (w, h) = (19, 7);
        let inside: Vec<bool> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                !(7..12).contains(&x) || y == 3
            })
            .collect();
        let (lab, k) = split_region(&inside, w, h, 2.5, 2.5);
        assert_eq!(k, 2);
        assert_ne!(lab[3 * w + 3], lab[3 * w + 15]);
        assert!(lab.iter().zip(&inside).all(|(&l, &b)| (l > 0) == b));
        // A single square has one part.
        let sq = vec![true; 49];
        assert_eq!(split_region(&sq, 7, 7, 2.0, 2.5).1, 1);
    }

    #[test]
    fn upsample_mask_hand_computed() {
        // Integer factor: a 2 x 2 block at (1, 1) of a 4 x 4 frame is the 4 x 4 block at (2, 2)
        // of an 8 x 8 frame.
        let m = LocalMask { x: 1, y: 1, w: 2, h: 2, bits: vec![true; 4] };
        let u = upsample_mask(&m, (4, 4), (8, 8));
        assert_eq!((u.x, u.y, u.w, u.h, u.area()), (2, 2, 4, 4, 16));
        // Factor 5/3: target columns 0..5 sample source columns 0, 0, 1, 2, 2 (centres 0.3, 0.9,
        // 1.5, 2.1, 2.7), so source column 1 of a 3 x 1 frame is target column 2 alone, and an
        // L of source pixels keeps its shape.
        let m = LocalMask { x: 1, y: 0, w: 1, h: 1, bits: vec![true] };
        let u = upsample_mask(&m, (3, 1), (5, 1));
        assert_eq!((u.x, u.y, u.w, u.h, u.area()), (2, 0, 1, 1, 1));
        let m = LocalMask { x: 0, y: 0, w: 2, h: 2, bits: vec![true, false, true, true] };
        let u = upsample_mask(&m, (3, 3), (5, 5));
        // Source (0, 0) -> target x, y in 0..2; (0, 1) -> x 0..2, y 2; (1, 1) -> x 2, y 2.
        assert_eq!((u.x, u.y, u.w, u.h), (0, 0, 3, 3));
        let set: Vec<bool> = u.bits.clone();
        assert_eq!(set, vec![true, true, false, true, true, false, true, true, true]);
        // An empty mask stays empty.
        let e = LocalMask { x: 0, y: 0, w: 1, h: 1, bits: vec![false] };
        assert_eq!(upsample_mask(&e, (3, 3), (5, 5)).area(), 0);
    }
}
