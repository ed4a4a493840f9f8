//! The model-free `classical` detector and segmenter: colour segmentation of bright, pale
//! straw-to-gold (also buff, red-brown and green-gold) head pixels, region growing, splitting of
//! touching heads by a distance-transform watershed, and a logistic score of each region's
//! colour, contrast and shape.
//!
//! Steps of [`ClassicalDetector`]:
//! 0. **Working resolution**: a frame wider than `reference_width` (480 px, the `small`
//!    preset's) is resized to that width (triangle filter) and steps 1–4 run there, so every
//!    pixel-sized threshold, the growth, the 2-pixel contrast ring and the score's texture
//!    feature mean the same on every frame size (same field of view assumed); the masks are
//!    mapped back to the full frame by nearest neighbour ([`upsample_mask`]). On the `plot`
//!    preset (1024 px) this raised precision from 0.55 to 0.82 over running at full resolution
//!    (recall 0.35 to 0.25) and is four times faster; the masks are blockier (mean IoU 0.70).
//! 1. **Core pixels**: HSV hue in `[hue_min, hue_max]` degrees, saturation in
//!    `[sat_min, sat_max]`, value `>= core_value` (sRGB, 0..1): the sunlit part of a head. The
//!    hue window (20–85 degrees) is wide on purpose: it admits red-brown chaff and buff heads
//!    (hue 25–35, the soil's hue) and green-gold heads (hue up to ~80, next to senescent
//!    leaves), so colour alone does not separate heads from soil and leaves; brightness does
//!    most of the work (sunlit heads have about 1.5 times the albedo of soil and leaves) and
//!    the score (step 4) the rest. Saturated green leaves (hue > 85), grey stones (low
//!    saturation) and shadows (low value) fail it. 8-connected components of fewer than
//!    `core_min_area` pixels are dropped as noise.
//! 2. **Growing**: each core component grows for `grow_steps` one-pixel rings into neighbours
//!    whose chromaticity `(r, g) / (r + g + b)` is within `grow_chroma_tol` of the component's
//!    mean and whose value is at least `grow_value_frac` of its mean value — the shaded side of
//!    the same head, which has the head's chromaticity but is darker.
//! 3. **Splitting**: a component whose distance transform has several peaks (each at least
//!    `split_min_peak` pixels from the border and more than `split_min_separation` times the
//!    smaller peak apart) is cut by a watershed of the distance transform seeded at the peaks:
//!    two heads touching end to end or side by side become two instances.
//! 4. **Filtering and score**: instances keep when their area is in `[min_area, max_area]` and
//!    their elongation (ratio of the principal axes' standard deviations) is at most
//!    `max_elongation` (leaf strips are longer). The score is a logistic function
//!    ([`logistic_score`], `score_weights`, `score_bias`) of the ten `region_features`: area,
//!    elongation, mean hue, saturation and value, contrast with a 2-pixel ring around the
//!    region, largest value, mean chromaticity and the spread of the value (the spikelet
//!    texture). The weights were fitted by logistic regression on the candidates of steps 1–3 of
//!    the `small` preset, seeds 0 and 2 (all views; a candidate is positive when its mask IoU
//!    with a ground-truth head is >= 0.5), so seeds 1 and 3 are held out; instances scoring
//!    below `min_score` are dropped. Areas are normalised to a `reference_width`-wide frame (the
//!    `small` preset's 480 px).
//!
//! Measured on the simulator (release build, all 36 views, heads at least half visible, a match
//! at mask IoU 0.5 or more; see `tests/detect.rs`): `small` seed 1 precision 0.74, recall 0.27, mean IoU 0.70;
//! seed 3 precision 0.70, recall 0.21; `plot` seed 1 precision 0.82, recall 0.25, mean IoU
//! 0.70 (the version before gave recall 0.11–0.14 at precision 0.43–0.51 on `small` and
//! precision 0.40, recall 0.23 on `plot`). What limits recall: about 40% of the required heads have fewer than
//! four pixels as bright as `core_value` (shaded heads, heads lit only by the sky), so they never
//! become a candidate; lowering `core_value` or adding cores by local contrast merges heads with
//! the soil and leaves around them and loses more than it gains. Small heads (< 20 px) are
//! rarely found, and a candidate's mask often covers only the sunlit half of its head (IoU <
//! 0.5).
//!
//! The detector returns each instance's box and mask; [`ClassicalSegmenter`] uses those masks
//! and, for boxes from another detector, segments the box with steps 1–2 and keeps the largest
//! component.
//!
//! On real images: the thresholds and weights were chosen on the simulator (`sim` presets: heads in the
//! palette straw, gold, green-gold, buff, red-brown, still-green over brown soil and green
//! leaves, daylight). They assume daylight, an exposure where sunlit heads reach a value of
//! about 0.6 and soil stays below about 0.55, and heads at least a few pixels wide. Green
//! (unripe) heads, heads in shadow and heads as dark as the soil are missed; dry yellow leaf
//! tips, senescent leaves and pale stones in full sun can be false positives, and an
//! over-exposed frame (sunlit soil above 0.58) floods the core. Use the `yolov5-onnx` detector
//! for real data; this one is a fallback that needs no model files and a baseline on the
//! simulator.

use image::RgbImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::boxes::BBox;
use super::{Detection, Detector, LocalMask, PerceiveError, Segmenter};

/// Thresholds of the classical detector (config table `[perceive.classical]`; see the module doc).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClassicalConfig {
    pub hue_min: f32,
    pub hue_max: f32,
    pub sat_min: f32,
    pub sat_max: f32,
    pub core_value: f32,
    pub core_min_area: usize,
    pub grow_steps: usize,
    pub grow_chroma_tol: f32,
    pub grow_value_frac: f32,
    pub split_min_peak: f32,
    pub split_min_separation: f32,
    /// Working width of the detector: wider frames are resized to it (module doc, step 0).
    /// Areas (`min_area`, `max_area`, the score's area) are in pixels of a frame this wide; a
    /// narrower frame of width `w` scales them by `(w / reference_width)^2` (same field of
    /// view assumed).
    pub reference_width: u32,
    pub min_area: usize,
    pub max_area: usize,
    pub max_elongation: f32,
    /// Weights of the instance score on the [`REGION_FEATURES`] features of a region (module doc,
    /// step 4, in that order).
    pub score_weights: [f32; REGION_FEATURES],
    pub score_bias: f32,
    /// Instances scoring below this are dropped.
    pub min_score: f32,
}

impl Default for ClassicalConfig {
    fn default() -> Self {
        Self {
            hue_min: 20.0,
            hue_max: 85.0,
            sat_min: 0.12,
            sat_max: 0.5,
            core_value: 0.58,
            core_min_area: 4,
            grow_steps: 4,
            grow_chroma_tol: 0.015,
            grow_value_frac: 0.45,
            split_min_peak: 2.5,
            split_min_separation: 3.5,
            reference_width: 480,
            min_area: 5,
            max_area: 4000,
            max_elongation: 12.0,
            score_weights: [
                0.6485, 0.4375, 0.8635, 6.6895, 18.713, -1.6548, 12.7844, 184.2489, -480.7442, 47.8657,
            ],
            score_bias: 31.493,
            min_score: 0.45,
        }
    }
}

impl ClassicalConfig {
    /// Checks value ranges; `Err` names the key.
    pub fn validate(&self) -> Result<(), String> {
        let ordered = |a: f32, b: f32, ka: &str, kb: &str| {
            if a.is_finite() && b.is_finite() && a <= b {
                Ok(())
            } else {
                Err(format!("classical.{ka} ({a}) must be <= classical.{kb} ({b})"))
            }
        };
        ordered(self.hue_min, self.hue_max, "hue_min", "hue_max")?;
        ordered(self.sat_min, self.sat_max, "sat_min", "sat_max")?;
        if self.reference_width == 0 {
            return Err("classical.reference_width must be > 0".into());
        }
        if self.min_area > self.max_area {
            return Err(format!(
                "classical.min_area ({}) must be <= classical.max_area ({})",
                self.min_area, self.max_area
            ));
        }
        for (k, v) in [("core_value", self.core_value), ("grow_value_frac", self.grow_value_frac)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("classical.{k} must be in [0, 1], found {v}"));
            }
        }
        if !(0.0..1.0).contains(&self.min_score) {
            return Err(format!("classical.min_score must be in [0, 1), found {}", self.min_score));
        }
        if !(self.max_elongation >= 1.0) {
            return Err(format!("classical.max_elongation must be >= 1, found {}", self.max_elongation));
        }
        if let Some(k) = self.score_weights.iter().position(|w| !w.is_finite()) {
            return Err(format!(
                "classical.score_weights[{k}] must be finite, found {}",
                self.score_weights[k]
            ));
        }
        Ok(())
    }
}

/// Per-pixel colour features.
struct Features {
    w: usize,
    h: usize,
    hue: Vec<f32>,
    sat: Vec<f32>,
    val: Vec<f32>,
    cr: Vec<f32>,
    cg: Vec<f32>,
}

impl Features {
    fn new(img: &RgbImage) -> Self {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let px: Vec<[f32; 5]> = img
            .as_raw()
            .par_chunks_exact(3)
            .map(|p| {
                let (r, g, b) = (f32::from(p[0]) / 255.0, f32::from(p[1]) / 255.0, f32::from(p[2]) / 255.0);
                let (mx, mn) = (r.max(g).max(b), r.min(g).min(b));
                let c = mx - mn;
                let hue = if c <= 0.0 {
                    0.0
                } else if mx == r {
                    60.0 * ((g - b) / c).rem_euclid(6.0)
                } else if mx == g {
                    60.0 * ((b - r) / c + 2.0)
                } else {
                    60.0 * ((r - g) / c + 4.0)
                };
                let sat = if mx > 0.0 { c / mx } else { 0.0 };
                let sum = (r + g + b).max(1e-3);
                [hue, sat, mx, r / sum, g / sum]
            })
            .collect();
        Self {
            w,
            h,
            hue: px.iter().map(|p| p[0]).collect(),
            sat: px.iter().map(|p| p[1]).collect(),
            val: px.iter().map(|p| p[2]).collect(),
            cr: px.iter().map(|p| p[3]).collect(),
            cg: px.iter().map(|p| p[4]).collect(),
        }
    }

    fn is_core(&self, i: usize, c: &ClassicalConfig) -> bool {
        (c.hue_min..=c.hue_max).contains(&self.hue[i])
            && (c.sat_min..=c.sat_max).contains(&self.sat[i])
            && self.val[i] >= c.core_value
    }

    /// 8-neighbours of pixel `i`.
    fn neighbours(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        let (x, y) = ((i % self.w) as i64, (i / self.w) as i64);
        let (w, h) = (self.w as i64, self.h as i64);
        (-1i64..=1).flat_map(move |dy| (-1i64..=1).map(move |dx| (dx, dy))).filter_map(move |(dx, dy)| {
            let (nx, ny) = (x + dx, y + dy);
            ((dx, dy) != (0, 0) && nx >= 0 && ny >= 0 && nx < w && ny < h).then_some((ny * w + nx) as usize)
        })
    }
}

/// 8-connected components of `mask`, labelled 1.. in raster order of their first pixel; 0 =
/// background.
fn components(f: &Features, mask: &[bool]) -> (Vec<u32>, u32) {
    let mut lab = vec![0u32; mask.len()];
    let mut n = 0;
    let mut stack = Vec::new();
    for s in 0..mask.len() {
        if !mask[s] || lab[s] != 0 {
            continue;
        }
        n += 1;
        lab[s] = n;
        stack.push(s);
        while let Some(i) = stack.pop() {
            for j in f.neighbours(i) {
                if mask[j] && lab[j] == 0 {
                    lab[j] = n;
                    stack.push(j);
                }
            }
        }
    }
    (lab, n)
}

/// Grows labelled regions ring by ring into similar pixels (step 2 of the module doc). A pixel
/// claimed by two regions in the same ring goes to the lower label.
fn grow(f: &Features, lab: &mut [u32], n: u32, c: &ClassicalConfig, allowed: Option<&[bool]>) {
    let mut sum = vec![[0f64; 4]; n as usize + 1];
    for (i, &l) in lab.iter().enumerate() {
        if l > 0 {
            let s = &mut sum[l as usize];
            s[0] += f64::from(f.cr[i]);
            s[1] += f64::from(f.cg[i]);
            s[2] += f64::from(f.val[i]);
            s[3] += 1.0;
        }
    }
    let mean: Vec<[f32; 3]> = sum
        .iter()
        .map(|s| {
            if s[3] > 0.0 {
                [(s[0] / s[3]) as f32, (s[1] / s[3]) as f32, (s[2] / s[3]) as f32]
            } else {
                [0.0; 3]
            }
        })
        .collect();
    for _ in 0..c.grow_steps {
        let mut add: Vec<(usize, u32)> = Vec::new();
        for i in 0..lab.len() {
            if lab[i] != 0 || allowed.is_some_and(|a| !a[i]) {
                continue;
            }
            let best = f
                .neighbours(i)
                .filter_map(|j| (lab[j] != 0).then_some(lab[j]))
                .filter(|&l| {
                    let m = mean[l as usize];
                    (f.cr[i] - m[0]).abs() < c.grow_chroma_tol
                        && (f.cg[i] - m[1]).abs() < c.grow_chroma_tol
                        && f.val[i] >= c.grow_value_frac * m[2]
                })
                .min();
            if let Some(l) = best {
                add.push((i, l));
            }
        }
        if add.is_empty() {
            break;
        }
        for (i, l) in add {
            lab[i] = l;
        }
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

/// One candidate instance: pixel indices of the whole image.
struct Region {
    pixels: Vec<usize>,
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

/// Elongation: ratio of the standard deviations along the principal axes.
fn elongation(pixels: &[usize], w: usize) -> f32 {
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
    let (a, b, c) = (cxx / n + 1.0 / 12.0, cyy / n + 1.0 / 12.0, cxy / n);
    let disc = (((a - b) / 2.0).powi(2) + c * c).sqrt();
    let (l1, l2) = ((a + b) / 2.0 + disc, ((a + b) / 2.0 - disc).max(1.0 / 12.0));
    (l1 / l2).sqrt() as f32
}

/// Mean value inside and in a 2-pixel ring around a region.
fn contrast(f: &Features, pixels: &[usize]) -> (f32, f32) {
    let (x0, y0, x1, y1) = window(pixels, f.w);
    let (wx0, wy0) = (x0.saturating_sub(2), y0.saturating_sub(2));
    let (wx1, wy1) = ((x1 + 2).min(f.w), (y1 + 2).min(f.h));
    let ww = wx1 - wx0;
    let mut inside = vec![false; ww * (wy1 - wy0)];
    let mut vin = 0.0f64;
    for &i in pixels {
        inside[(i / f.w - wy0) * ww + (i % f.w - wx0)] = true;
        vin += f64::from(f.val[i]);
    }
    let (mut vring, mut nring) = (0.0f64, 0usize);
    for y in wy0..wy1 {
        for x in wx0..wx1 {
            if inside[(y - wy0) * ww + (x - wx0)] {
                continue;
            }
            let near = (-2i64..=2).any(|dy| {
                (-2i64..=2).any(|dx| {
                    let (nx, ny) = (x as i64 + dx - wx0 as i64, y as i64 + dy - wy0 as i64);
                    nx >= 0
                        && ny >= 0
                        && (nx as usize) < ww
                        && (ny as usize) < wy1 - wy0
                        && inside[ny as usize * ww + nx as usize]
                })
            });
            if near {
                vring += f64::from(f.val[y * f.w + x]);
                nring += 1;
            }
        }
    }
    let mean_in = (vin / pixels.len() as f64) as f32;
    let mean_ring = if nring > 0 { (vring / nring as f64) as f32 } else { mean_in };
    (mean_in, mean_in - mean_ring)
}

/// Number of region features the score weighs.
pub const REGION_FEATURES: usize = 10;

/// Features of one region, in the order of [`ClassicalConfig::score_weights`]: `[ln area (in
/// reference-frame pixels: area / scale), ln elongation, mean hue (degrees), mean saturation,
/// mean value, contrast (mean value minus the mean value of a 2-pixel ring around the region),
/// largest value, mean r chromaticity, mean g chromaticity, standard deviation of the value]`.
fn region_features(f: &Features, pixels: &[usize], scale: f32, elongation: f32) -> [f32; REGION_FEATURES] {
    let n = pixels.len().max(1) as f64;
    let mut s = [0f64; 6];
    let mut vmax = 0f32;
    for &i in pixels {
        s[0] += f64::from(f.hue[i]);
        s[1] += f64::from(f.sat[i]);
        s[2] += f64::from(f.cr[i]);
        s[3] += f64::from(f.cg[i]);
        s[4] += f64::from(f.val[i]);
        s[5] += f64::from(f.val[i]).powi(2);
        vmax = vmax.max(f.val[i]);
    }
    let (v, con) = contrast(f, pixels);
    let var = (s[5] / n - (s[4] / n).powi(2)).max(0.0);
    [
        (pixels.len() as f32 / scale).ln(),
        elongation.ln(),
        (s[0] / n) as f32,
        (s[1] / n) as f32,
        v,
        con,
        vmax,
        (s[2] / n) as f32,
        (s[3] / n) as f32,
        var.sqrt() as f32,
    ]
}

/// `1 / (1 + exp(-(bias + w . x)))`.
pub fn logistic_score(x: &[f32; REGION_FEATURES], w: &[f32; REGION_FEATURES], bias: f32) -> f32 {
    let z = bias + x.iter().zip(w).map(|(x, w)| x * w).sum::<f32>();
    1.0 / (1.0 + (-z).exp())
}

/// Regions after steps 1–3 of the module doc (no filtering), restricted to `allowed` pixels.
fn regions(f: &Features, c: &ClassicalConfig, allowed: Option<&[bool]>, split: bool) -> Vec<Region> {
    let n_px = f.w * f.h;
    let core: Vec<bool> = (0..n_px).map(|i| allowed.is_none_or(|a| a[i]) && f.is_core(i, c)).collect();
    let (mut lab, n) = components(f, &core);
    let mut area = vec![0usize; n as usize + 1];
    for &l in &lab {
        area[l as usize] += 1;
    }
    for l in lab.iter_mut() {
        if *l > 0 && area[*l as usize] < c.core_min_area {
            *l = 0;
        }
    }
    grow(f, &mut lab, n, c, allowed);
    let mut pix: Vec<Vec<usize>> = vec![Vec::new(); n as usize + 1];
    for (i, &l) in lab.iter().enumerate() {
        if l > 0 {
            pix[l as usize].push(i);
        }
    }
    pix.into_iter()
        .skip(1)
        .filter(|p| !p.is_empty())
        .par_bridge()
        .flat_map_iter(|p| {
            if !split {
                return vec![Region { pixels: p }];
            }
            let (x0, y0, x1, y1) = window(&p, f.w);
            let (ww, wh) = (x1 - x0, y1 - y0);
            let mut inside = vec![false; ww * wh];
            for &i in &p {
                inside[(i / f.w - y0) * ww + (i % f.w - x0)] = true;
            }
            let (parts, k) = split_region(&inside, ww, wh, c.split_min_peak, c.split_min_separation);
            let mut out: Vec<Vec<usize>> = vec![Vec::new(); k as usize];
            for (j, &l) in parts.iter().enumerate() {
                if l > 0 {
                    out[l as usize - 1].push((y0 + j / ww) * f.w + x0 + j % ww);
                }
            }
            out.into_iter().filter(|o| !o.is_empty()).map(|pixels| Region { pixels }).collect::<Vec<_>>()
        })
        .collect::<Vec<_>>()
        .into_iter()
        .collect()
}

/// The classical detector (module doc).
#[derive(Clone, Debug)]
pub struct ClassicalDetector {
    cfg: ClassicalConfig,
}

impl ClassicalDetector {
    pub fn new(cfg: ClassicalConfig) -> Result<Self, PerceiveError> {
        cfg.validate().map_err(PerceiveError::Config)?;
        Ok(Self { cfg })
    }
}

impl Detector for ClassicalDetector {
    fn name(&self) -> &'static str {
        "classical"
    }

    fn detect(&mut self, img: &RgbImage) -> Result<Vec<Detection>, PerceiveError> {
        let c = &self.cfg;
        // Frames wider than the reference are processed at the reference width (module doc).
        let (fw, fh) = img.dimensions();
        let reduced = (fw > c.reference_width).then(|| {
            let h = ((f64::from(fh) * f64::from(c.reference_width) / f64::from(fw)).round() as u32).max(1);
            image::imageops::resize(img, c.reference_width, h, image::imageops::FilterType::Triangle)
        });
        let work = reduced.as_ref().unwrap_or(img);
        let f = Features::new(work);
        let mut regs = regions(&f, c, None, true);
        // par_bridge does not keep order: sort by first pixel for determinism.
        regs.sort_by_key(|r| r.pixels.iter().copied().min().unwrap_or(0));
        let scale = (f.w as f32 / c.reference_width as f32).powi(2);
        let mut dets: Vec<Detection> = regs
            .par_iter()
            .filter_map(|r| {
                let a = r.pixels.len() as f32 / scale;
                let el = elongation(&r.pixels, f.w);
                if a < c.min_area as f32 || a > c.max_area as f32 || el > c.max_elongation {
                    return None;
                }
                let x = region_features(&f, &r.pixels, scale, el);
                let score = logistic_score(&x, &c.score_weights, c.score_bias);
                if score < c.min_score {
                    return None;
                }
                let m = local_mask(&r.pixels, f.w);
                let m =
                    if reduced.is_some() { upsample_mask(&m, (f.w as u32, f.h as u32), (fw, fh)) } else { m };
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
        Ok(dets)
    }
}

/// The classical segmenter (module doc).
#[derive(Clone, Debug)]
pub struct ClassicalSegmenter {
    cfg: ClassicalConfig,
}

impl ClassicalSegmenter {
    pub fn new(cfg: ClassicalConfig) -> Result<Self, PerceiveError> {
        cfg.validate().map_err(PerceiveError::Config)?;
        Ok(Self { cfg })
    }
}

impl Segmenter for ClassicalSegmenter {
    fn name(&self) -> &'static str {
        "classical"
    }

    fn segment(&mut self, img: &RgbImage, dets: &[Detection]) -> Result<Vec<LocalMask>, PerceiveError> {
        let needs_features = dets.iter().any(|d| d.mask.is_none());
        let f = needs_features.then(|| Features::new(img));
        let (w, h) = img.dimensions();
        Ok(dets
            .iter()
            .map(|d| {
                if let Some(m) = &d.mask {
                    return m.clone();
                }
                let f = f.as_ref().expect("features are computed when a mask is missing");
                let (x0, y0, x1, y1) = d.bbox.pixel_range(w, h);
                let mut allowed = vec![false; f.w * f.h];
                for y in y0..y1 {
                    for x in x0..x1 {
                        allowed[(y * w + x) as usize] = true;
                    }
                }
                let regs = regions(f, &self.cfg, Some(&allowed), false);
                match regs.into_iter().max_by_key(|r| (r.pixels.len(), std::cmp::Reverse(r.pixels[0]))) {
                    Some(r) => local_mask(&r.pixels, f.w),
                    None => LocalMask { x: x0, y: y0, w: 0, h: 0, bits: vec![] },
                }
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    /// Defaults with areas in the test images' own pixels (they are 80 px wide, not 480).
    fn test_cfg() -> ClassicalConfig {
        ClassicalConfig { reference_width: 80, ..Default::default() }
    }

    /// Soil-brown background with pale straw ellipses (heads) of the given centres and half axes.
    fn scene(heads: &[(f32, f32, f32, f32)]) -> RgbImage {
        RgbImage::from_fn(80, 60, |x, y| {
            let (xf, yf) = (x as f32 + 0.5, y as f32 + 0.5);
            let inside =
                heads.iter().any(|&(cx, cy, a, b)| ((xf - cx) / a).powi(2) + ((yf - cy) / b).powi(2) <= 1.0);
            if inside {
                Rgb([214, 200, 140])
            } else if (x + y) % 7 == 0 {
                Rgb([120, 104, 84])
            } else {
                Rgb([110, 95, 78])
            }
        })
    }

    #[test]
    fn finds_isolated_heads_with_their_masks() {
        let img = scene(&[(20.0, 20.0, 8.0, 3.0), (55.0, 40.0, 3.0, 9.0)]);
        let dets = ClassicalDetector::new(test_cfg()).unwrap().detect(&img).unwrap();
        assert_eq!(dets.len(), 2, "{dets:?}");
        let mut boxes: Vec<BBox> = dets.iter().map(|d| d.bbox).collect();
        boxes.sort_by(|a, b| a.x0.total_cmp(&b.x0));
        // Ellipse 1 covers pixel centres x in (12, 28), y in (17, 23): pixels 12..28, 17..23.
        assert_eq!(boxes[0], BBox::new(12.0, 17.0, 28.0, 23.0));
        assert_eq!(boxes[1], BBox::new(52.0, 31.0, 58.0, 49.0));
        for d in &dets {
            assert!(d.score > 0.5 && d.score < 1.0);
            let m = d.mask.as_ref().unwrap();
            assert_eq!((m.x as f32, m.y as f32), (d.bbox.x0, d.bbox.y0));
        }
    }

    #[test]
    fn splits_two_heads_touching_end_to_end() {
        // Two ellipses 7 px wide along x, 19 px apart: they touch in a 2-pixel neck at x = 29.
        let img = scene(&[(20.0, 30.0, 10.0, 3.5), (39.0, 30.0, 10.0, 3.5)]);
        let dets = ClassicalDetector::new(test_cfg()).unwrap().detect(&img).unwrap();
        assert_eq!(dets.len(), 2, "{:?}", dets.iter().map(|d| d.bbox).collect::<Vec<_>>());
        let mut xs: Vec<(f32, f32)> = dets.iter().map(|d| (d.bbox.x0, d.bbox.x1)).collect();
        xs.sort_by(|a, b| a.0.total_cmp(&b.0));
        // The cut lies near the neck at x = 29.
        assert!(xs[0].0 <= 11.0 && (26.0..=32.0).contains(&xs[0].1), "{xs:?}");
        assert!((26.0..=32.0).contains(&xs[1].0) && xs[1].1 >= 47.0, "{xs:?}");
        // Without splitting (peak threshold above any distance) they stay one region.
        let c = ClassicalConfig { split_min_peak: 100.0, ..test_cfg() };
        assert_eq!(ClassicalDetector::new(c).unwrap().detect(&img).unwrap().len(), 1);
    }

    #[test]
    fn rejects_green_leaves_and_dark_soil() {
        let img = RgbImage::from_fn(40, 30, |x, y| {
            if (10..30).contains(&x) && (12..16).contains(&y) {
                Rgb([70, 140, 50])
            } else {
                Rgb([110, 95, 78])
            }
        });
        assert!(ClassicalDetector::new(test_cfg()).unwrap().detect(&img).unwrap().is_empty());
    }

    #[test]
    fn segmenter_fills_boxes_of_other_detectors() {
        let img = scene(&[(20.0, 20.0, 8.0, 3.0)]);
        let det = Detection { bbox: BBox::new(5.0, 10.0, 35.0, 30.0), score: 0.9, class: 0, mask: None };
        let m = ClassicalSegmenter::new(test_cfg()).unwrap().segment(&img, &[det]).unwrap();
        assert_eq!((m[0].x, m[0].y, m[0].w, m[0].h), (12, 17, 16, 6));
        let empty = Detection { bbox: BBox::new(60.0, 40.0, 70.0, 50.0), score: 0.9, class: 0, mask: None };
        let m = ClassicalSegmenter::new(test_cfg()).unwrap().segment(&img, &[empty]).unwrap();
        assert_eq!(m[0].area(), 0);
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
    fn region_features_hand_computed() {
        // 6 x 5 grey frame (value 0.4) with a 2 x 2 block of (0.8, 0.8, 0.4) at x 2..4, y 1..3:
        // hue 60, saturation 0.5, value 0.8, chromaticity (0.4, 0.4), no spread; every other
        // pixel of the frame lies in its 2-pixel ring (value 0.4), so the contrast is 0.4.
        let img = RgbImage::from_fn(6, 5, |x, y| {
            if (2..4).contains(&x) && (1..3).contains(&y) {
                Rgb([204, 204, 102])
            } else {
                Rgb([102, 102, 102])
            }
        });
        let f = Features::new(&img);
        let px = [8, 9, 14, 15];
        assert!((elongation(&px, 6) - 1.0).abs() < 1e-6);
        let x = region_features(&f, &px, 1.0, 1.0);
        let e = [4f32.ln(), 0.0, 60.0, 0.5, 0.8, 0.4, 0.8, 0.4, 0.4, 0.0];
        for (k, (g, e)) in x.iter().zip(&e).enumerate() {
            assert!((g - e).abs() < 1e-4, "feature {k}: {g} vs {e}");
        }
        // The area is in reference-frame pixels: a frame twice as wide (scale 4) sees 4 px as 1.
        assert!(region_features(&f, &px, 4.0, 1.0)[0].abs() < 1e-6);
        // Half the block at value 0.4 instead: mean 0.6, spread 0.2, largest 0.8.
        let img2 = RgbImage::from_fn(6, 5, |x, y| {
            if (2..4).contains(&x) && y == 1 {
                Rgb([204, 204, 102])
            } else if (2..4).contains(&x) && y == 2 {
                Rgb([102, 102, 51])
            } else {
                Rgb([102, 102, 102])
            }
        });
        let x = region_features(&Features::new(&img2), &px, 1.0, 1.0);
        assert!((x[4] - 0.6).abs() < 1e-4 && (x[6] - 0.8).abs() < 1e-4 && (x[9] - 0.2).abs() < 1e-4, "{x:?}");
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

    #[test]
    fn logistic_score_hand_computed() {
        let mut w = [0.0; REGION_FEATURES];
        w[0] = 2.0;
        w[4] = -1.0;
        let mut x = [0.0; REGION_FEATURES];
        x[0] = 0.5;
        x[4] = 1.0;
        // z = -0 + 2 * 0.5 - 1 = 0.
        assert!((logistic_score(&x, &w, 0.0) - 0.5).abs() < 1e-7);
        // z = ln 3: 3 / 4.
        assert!((logistic_score(&x, &w, 3f32.ln()) - 0.75).abs() < 1e-6);
        assert!(logistic_score(&x, &w, -40.0) < 1e-12);
    }

    #[test]
    fn config_ranges() {
        assert!(ClassicalConfig::default().validate().is_ok());
        let c = ClassicalConfig { hue_min: 90.0, ..Default::default() };
        assert!(c.validate().unwrap_err().contains("classical.hue_min"));
        let mut w = ClassicalConfig::default().score_weights;
        w[3] = f32::NAN;
        let c = ClassicalConfig { score_weights: w, ..Default::default() };
        assert!(c.validate().unwrap_err().contains("classical.score_weights[3]"));
    }
}
