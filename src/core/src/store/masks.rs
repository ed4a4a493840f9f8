//! Per-view instance masks: `masks/<view>.json` and `gt/masks/<view>.json`, COCO RLE.
//!
//! RLE follows COCO: counts of alternating runs of 0 and 1 in column-major (Fortran) order,
//! starting with a run of zeros (possibly of length 0); `size` is `[height, width]`.
//! Bitmaps in this module's API are row-major (`index = y * width + x`), like images.
//!
//! Files are written with uncompressed counts (a JSON list); on read, `counts` may also be
//! pycocotools' compressed string (LEB128-like, 6 bits per character, ASCII 48..111, counts
//! after the third delta-coded against the count two before).

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use serde::{Deserialize, Deserializer, Serialize};

use super::atomic::{read_json, write_json};
use super::error::{Result, StoreError};

/// COCO run-length encoding of one binary mask.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rle {
    /// `[height, width]`.
    pub size: [u32; 2],
    /// Run lengths; on read also accepts pycocotools' compressed string.
    #[serde(deserialize_with = "deserialize_counts")]
    pub counts: Vec<u32>,
}

/// One instance in a view.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Instance {
    /// Head id for ground truth; running index for detections.
    pub id: u32,
    /// `[x, y, width, height]` in pixels (COCO convention).
    pub bbox: [f64; 4],
    pub score: f64,
    /// Number of mask pixels.
    pub area: u64,
    pub segmentation: Rle,
    /// Ground truth only: fraction of the head's unoccluded silhouette in this view that is
    /// visible (1.0 = fully visible).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub visibility: Option<f64>,
}

/// Contents of one `masks/<view>.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewMasks {
    pub view: String,
    pub width: u32,
    pub height: u32,
    pub instances: Vec<Instance>,
}

/// A mask operation on inconsistent inputs.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum MaskError {
    #[error("bitmap has {found} pixels, expected {width}x{height} = {}", u64::from(*width) * u64::from(*height))]
    BitmapSize { width: u32, height: u32, found: usize },
    #[error("RLE counts sum to {sum}, expected height x width = {expected}")]
    CountsSum { sum: u64, expected: u64 },
    #[error("masks differ in size: [h, w] = {a:?} vs {b:?}")]
    SizeMismatch { a: [u32; 2], b: [u32; 2] },
    #[error("compressed RLE string, character {pos}: {msg}")]
    CompressedString { pos: usize, msg: String },
}

/// Accumulates runs of ones in column-major order.
#[derive(Default)]
struct RunBuilder {
    counts: Vec<u32>,
    /// Column-major index just past the last run of ones.
    end: u64,
    started: bool,
}

impl RunBuilder {
    /// Adds ones at column-major indices `start..start + len` (`start >= end`).
    fn push_ones(&mut self, start: u64, len: u32) {
        if self.started && start == self.end {
            *self.counts.last_mut().expect("a run exists once started") += len;
        } else {
            self.counts.push((start - self.end) as u32);
            self.counts.push(len);
            self.started = true;
        }
        self.end = start + u64::from(len);
    }

    fn finish(mut self, width: u32, height: u32) -> Rle {
        let n = u64::from(width) * u64::from(height);
        if self.end < n || self.counts.is_empty() {
            self.counts.push((n - self.end) as u32);
        }
        Rle { size: [height, width], counts: self.counts }
    }
}

impl Rle {
    /// Encodes the mask whose pixel `(x, y)` is `f(x, y)`.
    pub fn from_fn(width: u32, height: u32, mut f: impl FnMut(u32, u32) -> bool) -> Rle {
        let mut b = RunBuilder::default();
        for x in 0..width {
            let mut y = 0;
            while y < height {
                if !f(x, y) {
                    y += 1;
                    continue;
                }
                let y0 = y;
                while y < height && f(x, y) {
                    y += 1;
                }
                b.push_ones(u64::from(x) * u64::from(height) + u64::from(y0), y - y0);
            }
        }
        b.finish(width, height)
    }

    /// The same mask at `width x height` pixels (another resolution of the same camera).
    /// Shrinking, a pixel is set when at least half of the source pixels its footprint covers
    /// are (area majority, so a mask keeps its area and outline); enlarging, the mask is
    /// interpolated bilinearly at each pixel's centre and thresholded at 1/2 (smooth outlines);
    /// along an axis that does not shrink while the other does, a pixel takes the source pixel
    /// under its centre. Run-length decoded once; `O(source + target)` pixels.
    pub fn resampled(&self, width: u32, height: u32) -> Result<Rle, MaskError> {
        let (sw, sh) = (self.width() as usize, self.height() as usize);
        if (width as usize, height as usize) == (sw, sh) {
            return Ok(self.clone());
        }
        let src = self.decode()?;
        let (tw, th) = (width as usize, height as usize);
        if sw == 0 || sh == 0 || tw == 0 || th == 0 {
            return Ok(Rle::from_fn(width, height, |_, _| false));
        }
        if tw >= sw && th >= sh {
            // Enlarging: the mask as a 0/1 field, bilinearly interpolated at each target pixel's
            // centre and thresholded at 1/2, so outlines are smooth rather than blocky.
            let at = |x: isize, y: isize| -> f32 {
                let (x, y) = (x.clamp(0, sw as isize - 1) as usize, y.clamp(0, sh as isize - 1) as usize);
                f32::from(u8::from(src[y * sw + x]))
            };
            let coord = |i: u32, n: usize, m: usize| -> (isize, f32) {
                let c = (i as f32 + 0.5) * n as f32 / m as f32 - 0.5;
                let f = c.floor();
                (f as isize, c - f)
            };
            return Ok(Rle::from_fn(width, height, |x, y| {
                let ((x0, fx), (y0, fy)) = (coord(x, sw, tw), coord(y, sh, th));
                let top = at(x0, y0) * (1.0 - fx) + at(x0 + 1, y0) * fx;
                let bottom = at(x0, y0 + 1) * (1.0 - fx) + at(x0 + 1, y0 + 1) * fx;
                top * (1.0 - fy) + bottom * fy >= 0.5
            }));
        }
        // Source index range [lo, hi) of target cell i along an axis of n -> m cells: the
        // footprint when shrinking, the one pixel under the centre otherwise.
        let span = |i: usize, n: usize, m: usize| -> (usize, usize) {
            if m < n {
                let lo = i * n / m;
                let hi = ((i + 1) * n).div_ceil(m).min(n);
                (lo, hi.max(lo + 1))
            } else {
                let c = ((2 * i + 1) * n / (2 * m)).min(n - 1);
                (c, c + 1)
            }
        };
        // Summed-area table of the source bitmap, (sw + 1) x (sh + 1).
        let stride = sw + 1;
        let mut sat = vec![0u32; stride * (sh + 1)];
        for y in 0..sh {
            let mut row = 0u32;
            for x in 0..sw {
                row += u32::from(src[y * sw + x]);
                sat[(y + 1) * stride + x + 1] = sat[y * stride + x + 1] + row;
            }
        }
        let xs: Vec<(usize, usize)> = (0..tw).map(|i| span(i, sw, tw)).collect();
        let ys: Vec<(usize, usize)> = (0..th).map(|i| span(i, sh, th)).collect();
        Ok(Rle::from_fn(width, height, |x, y| {
            let ((x0, x1), (y0, y1)) = (xs[x as usize], ys[y as usize]);
            let ones =
                sat[y1 * stride + x1] + sat[y0 * stride + x0] - sat[y0 * stride + x1] - sat[y1 * stride + x0];
            2 * ones as usize >= (x1 - x0) * (y1 - y0)
        }))
    }

    /// Encodes a row-major bitmap of `width x height` pixels.
    pub fn encode(width: u32, height: u32, mask: &[bool]) -> Result<Rle, MaskError> {
        if mask.len() as u64 != u64::from(width) * u64::from(height) {
            return Err(MaskError::BitmapSize { width, height, found: mask.len() });
        }
        let w = width as usize;
        Ok(Self::from_fn(width, height, |x, y| mask[y as usize * w + x as usize]))
    }

    pub fn height(&self) -> u32 {
        self.size[0]
    }

    pub fn width(&self) -> u32 {
        self.size[1]
    }

    /// Checks that the counts cover exactly `height x width` pixels.
    pub fn validate(&self) -> Result<(), MaskError> {
        let sum: u64 = self.counts.iter().map(|&c| u64::from(c)).sum();
        let expected = u64::from(self.size[0]) * u64::from(self.size[1]);
        if sum != expected {
            return Err(MaskError::CountsSum { sum, expected });
        }
        Ok(())
    }

    /// Runs of ones as column-major `[start, end)` intervals.
    /// The runs of mask pixels as `[start, end)` column-major pixel indices.
    pub fn one_runs(&self) -> impl Iterator<Item = (u64, u64)> + '_ {
        let mut pos = 0u64;
        self.counts.iter().enumerate().filter_map(move |(i, &c)| {
            let start = pos;
            pos += u64::from(c);
            (i % 2 == 1 && c > 0).then_some((start, pos))
        })
    }

    /// Decodes to a row-major bitmap.
    pub fn decode(&self) -> Result<Vec<bool>, MaskError> {
        self.validate()?;
        let (h, w) = (self.height() as usize, self.width() as usize);
        let mut out = vec![false; h * w];
        for (s, e) in self.one_runs() {
            for i in s as usize..e as usize {
                let (x, y) = (i / h, i % h);
                out[y * w + x] = true;
            }
        }
        Ok(out)
    }

    /// Number of mask pixels.
    pub fn area(&self) -> u64 {
        self.counts.iter().skip(1).step_by(2).map(|&c| u64::from(c)).sum()
    }

    /// Tight box `[x, y, width, height]` in pixels (COCO); `[0, 0, 0, 0]` for an empty mask.
    pub fn bbox(&self) -> [f64; 4] {
        match self.bounds() {
            Some([x0, y0, x1, y1]) => [x0 as f64, y0 as f64, (x1 - x0 + 1) as f64, (y1 - y0 + 1) as f64],
            None => [0.0; 4],
        }
    }

    /// Inclusive pixel bounds `[x0, y0, x1, y1]` of the mask; `None` when it is empty.
    pub fn bounds(&self) -> Option<[u32; 4]> {
        let h = u64::from(self.height());
        if h == 0 {
            return None;
        }
        let (mut x0, mut y0, mut x1, mut y1) = (u64::MAX, u64::MAX, 0u64, 0u64);
        for (s, e) in self.one_runs() {
            let (xs, xe) = (s / h, (e - 1) / h);
            let (ys, ye) = if xs == xe { (s % h, (e - 1) % h) } else { (0, h - 1) };
            x0 = x0.min(xs);
            x1 = x1.max(xe);
            y0 = y0.min(ys);
            y1 = y1.max(ye);
        }
        (x0 != u64::MAX).then_some([x0 as u32, y0 as u32, x1 as u32, y1 as u32])
    }

    /// Number of pixels in both masks.
    pub fn intersection(&self, other: &Rle) -> Result<u64, MaskError> {
        if self.size != other.size {
            return Err(MaskError::SizeMismatch { a: self.size, b: other.size });
        }
        let (a, b): (Vec<_>, Vec<_>) = (self.one_runs().collect(), other.one_runs().collect());
        let (mut i, mut j, mut inter) = (0, 0, 0u64);
        while i < a.len() && j < b.len() {
            let lo = a[i].0.max(b[j].0);
            let hi = a[i].1.min(b[j].1);
            inter += hi.saturating_sub(lo);
            if a[i].1 < b[j].1 {
                i += 1;
            } else {
                j += 1;
            }
        }
        Ok(inter)
    }

    /// Intersection over union; 0 when both masks are empty (as pycocotools).
    pub fn iou(&self, other: &Rle) -> Result<f64, MaskError> {
        let inter = self.intersection(other)?;
        let union = self.area() + other.area() - inter;
        Ok(if union == 0 { 0.0 } else { inter as f64 / union as f64 })
    }

    /// pycocotools' compressed string form of the counts (`rleToString`).
    pub fn to_coco_string(&self) -> String {
        let mut s = String::new();
        for (i, &c) in self.counts.iter().enumerate() {
            let mut x = i64::from(c);
            if i > 2 {
                x -= i64::from(self.counts[i - 2]);
            }
            loop {
                let mut ch = (x & 0x1f) as u8;
                x >>= 5;
                let more = if ch & 0x10 != 0 { x != -1 } else { x != 0 };
                if more {
                    ch |= 0x20;
                }
                s.push(char::from(ch + 48));
                if !more {
                    break;
                }
            }
        }
        s
    }

    /// Parses pycocotools' compressed string counts (`rleFrString`) of a `height x width` mask.
    pub fn from_coco_string(height: u32, width: u32, s: &str) -> Result<Rle, MaskError> {
        Ok(Rle { size: [height, width], counts: decode_coco_counts(s)? })
    }
}

fn decode_coco_counts(s: &str) -> Result<Vec<u32>, MaskError> {
    let bytes = s.as_bytes();
    let mut counts: Vec<u32> = Vec::new();
    let mut p = 0;
    while p < bytes.len() {
        let start = p;
        let (mut x, mut k) = (0i64, 0u32);
        loop {
            let Some(&b) = bytes.get(p) else {
                return Err(MaskError::CompressedString {
                    pos: start,
                    msg: "count ends in mid-sequence".into(),
                });
            };
            if !(48..=111).contains(&b) {
                return Err(MaskError::CompressedString {
                    pos: p,
                    msg: format!("character {:?} outside '0'..='o'", char::from(b)),
                });
            }
            if k >= 12 {
                return Err(MaskError::CompressedString {
                    pos: start,
                    msg: "count longer than 12 characters".into(),
                });
            }
            let c = i64::from(b - 48);
            x |= (c & 0x1f) << (5 * k);
            p += 1;
            k += 1;
            if c & 0x20 == 0 {
                if c & 0x10 != 0 {
                    x |= -1i64 << (5 * k);
                }
                break;
            }
        }
        let m = counts.len();
        if m > 2 {
            x += i64::from(counts[m - 2]);
        }
        let c = u32::try_from(x).map_err(|_| MaskError::CompressedString {
            pos: start,
            msg: format!("count {} decodes to {x}, outside 0..=4294967295", m + 1),
        })?;
        counts.push(c);
    }
    Ok(counts)
}

/// `counts` as a JSON list of integers or a pycocotools compressed string.
fn deserialize_counts<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u32>, D::Error> {
    struct V;
    impl<'de> serde::de::Visitor<'de> for V {
        type Value = Vec<u32>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a list of run lengths or a COCO compressed RLE string")
        }
        fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
            let mut v = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 16));
            while let Some(c) = seq.next_element::<u32>()? {
                v.push(c);
            }
            Ok(v)
        }
        fn visit_str<E: serde::de::Error>(self, s: &str) -> Result<Self::Value, E> {
            decode_coco_counts(s).map_err(E::custom)
        }
    }
    d.deserialize_any(V)
}

impl Instance {
    /// An instance with bbox and area computed from `segmentation`; no visibility.
    pub fn from_rle(id: u32, segmentation: Rle, score: f64) -> Self {
        Self {
            id,
            bbox: segmentation.bbox(),
            score,
            area: segmentation.area(),
            segmentation,
            visibility: None,
        }
    }
}

impl ViewMasks {
    /// One instance per nonzero label of a row-major label image (`labels.len() == width *
    /// height`): id = label, bbox and area from its pixels, score 1.0, no visibility. Instances are
    /// sorted by label.
    ///
    /// # Panics
    /// If `labels.len() != width * height` (a caller bug, not bad input).
    pub fn from_labels(view: impl Into<String>, width: u32, height: u32, labels: &[u32]) -> ViewMasks {
        assert_eq!(
            labels.len() as u64,
            u64::from(width) * u64::from(height),
            "label image must have width x height = {width}x{height} pixels"
        );
        let (w, h) = (width as usize, height as usize);
        let mut runs: BTreeMap<u32, RunBuilder> = BTreeMap::new();
        for x in 0..w {
            let mut y = 0;
            while y < h {
                let l = labels[y * w + x];
                let y0 = y;
                while y < h && labels[y * w + x] == l {
                    y += 1;
                }
                if l != 0 {
                    runs.entry(l).or_default().push_ones((x * h + y0) as u64, (y - y0) as u32);
                }
            }
        }
        let instances =
            runs.into_iter().map(|(id, b)| Instance::from_rle(id, b.finish(width, height), 1.0)).collect();
        ViewMasks { view: view.into(), width, height, instances }
    }

    /// The same masks at `width x height` pixels ([`Rle::resampled`]); bbox and area follow
    /// the resampled masks, ids, scores and visibility stay. An instance that vanishes at the
    /// smaller size is kept, empty, so that ids still correspond.
    pub fn resampled(&self, width: u32, height: u32) -> Result<ViewMasks, MaskError> {
        let mut instances = Vec::with_capacity(self.instances.len());
        for inst in &self.instances {
            let seg = inst.segmentation.resampled(width, height)?;
            instances.push(Instance {
                visibility: inst.visibility,
                ..Instance::from_rle(inst.id, seg, inst.score)
            });
        }
        Ok(ViewMasks { view: self.view.clone(), width, height, instances })
    }

    /// Checks that every instance is a valid mask of this view's size, with a consistent area and
    /// a unique id; `Err` says which instance is wrong.
    pub fn validate(&self) -> Result<(), String> {
        let mut ids = std::collections::BTreeSet::new();
        for (i, inst) in self.instances.iter().enumerate() {
            let at = format!("instance {i} (id {})", inst.id);
            if !ids.insert(inst.id) {
                return Err(format!("{at}: id appears twice"));
            }
            let seg = &inst.segmentation;
            if seg.size != [self.height, self.width] {
                return Err(format!(
                    "{at}: segmentation size [h, w] = {:?}, expected [{}, {}] of the view",
                    seg.size, self.height, self.width
                ));
            }
            seg.validate().map_err(|e| format!("{at}: {e}"))?;
            if seg.area() != inst.area {
                return Err(format!("{at}: area is {}, its mask has {} pixels", inst.area, seg.area()));
            }
        }
        Ok(())
    }

    /// Reads and validates a masks file.
    pub fn read(path: impl AsRef<Path>) -> Result<ViewMasks> {
        let path = path.as_ref();
        let m: ViewMasks = read_json(path)?;
        m.validate().map_err(|e| StoreError::invalid(path, e))?;
        Ok(m)
    }

    /// Validates and writes a masks file atomically.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        self.validate().map_err(|e| StoreError::invalid(path, format!("refusing to write: {e}")))?;
        write_json(path, self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resampling_keeps_area_and_outline() {
        // A disc of radius 30 in 200 x 120: halved, its area is a quarter (to the pixel ring),
        // and enlarging back gives nearly the same disc.
        let disc =
            Rle::from_fn(200, 120, |x, y| (x as f64 - 80.5).powi(2) + (y as f64 - 60.5).powi(2) < 900.0);
        let half = disc.resampled(100, 60).unwrap();
        assert_eq!(half.size, [60, 100]);
        let ratio = half.area() as f64 * 4.0 / disc.area() as f64;
        assert!((ratio - 1.0).abs() < 0.04, "area ratio {ratio}");
        let back = half.resampled(200, 120).unwrap();
        assert!(back.iou(&disc).unwrap() > 0.95, "iou {}", back.iou(&disc).unwrap());
        // Exact cases: 2x2 blocks shrink to one pixel when at least 2 of 4 are set.
        let m = Rle::encode(4, 2, &[true, true, true, false, false, false, false, false]).unwrap();
        assert_eq!(m.resampled(2, 1).unwrap().decode().unwrap(), vec![true, false]);
        // Enlarging interpolates: the edge between two pixels stays midway, and a lone pixel
        // becomes a rounded blob, not a square.
        let up = Rle::encode(2, 1, &[false, true]).unwrap().resampled(6, 3).unwrap().decode().unwrap();
        assert_eq!(up, (0..18).map(|i| i % 6 >= 3).collect::<Vec<_>>());
        let mut dot = vec![false; 25];
        dot[12] = true;
        let blob = Rle::encode(5, 5, &dot).unwrap().resampled(20, 20).unwrap();
        let b = blob.decode().unwrap();
        assert!(b[10 * 20 + 10] && !b[8 * 20 + 8] && b[8 * 20 + 10], "corners cut, sides kept");
        assert!((9..=16).contains(&blob.area()), "area {}", blob.area());
        // The same size is the same mask; a non-integer factor stays within the footprint.
        assert_eq!(disc.resampled(200, 120).unwrap(), disc);
        let odd = disc.resampled(77, 51).unwrap();
        let r = odd.area() as f64 / disc.area() as f64 / (77.0 * 51.0 / (200.0 * 120.0));
        assert!((r - 1.0).abs() < 0.06, "area ratio {r}");
    }

    #[test]
    fn resampled_view_masks_keep_ids_scores_and_visibility() {
        let mut vm = ViewMasks::from_labels("v", 8, 4, &[[0, 1, 1, 0, 0, 2, 0, 0]; 4].concat());
        vm.instances[0].visibility = Some(0.5);
        vm.instances[1].score = 0.3;
        let half = vm.resampled(4, 2).unwrap();
        half.validate().unwrap();
        assert_eq!(half.instances.iter().map(|i| i.id).collect::<Vec<_>>(), vec![1, 2]);
        assert_eq!(half.instances[0].visibility, Some(0.5));
        assert_eq!(half.instances[1].score, 0.3);
        assert_eq!(half.instances[0].bbox, [0.0, 0.0, 2.0, 2.0]);
        assert_eq!(half.instances[1].area, 2, "column 5 of 8 covers half of target column 2");
    }

    /// 3 rows x 4 columns, row-major:
    /// ```text
    /// 0 1 1 0
    /// 0 1 0 0
    /// 1 1 0 1
    /// ```
    /// Column-major: col0 = 0 0 1, col1 = 1 1 1, col2 = 1 0 0, col3 = 0 0 1
    /// → 0 0 | 1 1 1 1 1 | 0 0 0 0 | 1 → counts [2, 5, 4, 1].
    const MASK_3X4: [bool; 12] = {
        const F: bool = false;
        const T: bool = true;
        [F, T, T, F, F, T, F, F, T, T, F, T]
    };

    #[test]
    fn encode_hand_computed_3x4() {
        let rle = Rle::encode(4, 3, &MASK_3X4).unwrap();
        assert_eq!(rle, Rle { size: [3, 4], counts: vec![2, 5, 4, 1] });
        assert_eq!(rle.area(), 6);
        assert_eq!(rle.bbox(), [0.0, 0.0, 4.0, 3.0]);
        assert_eq!(rle.decode().unwrap(), MASK_3X4.to_vec());
    }

    #[test]
    fn rle_starts_with_zero_run_when_first_pixel_set_and_ends_without_padding() {
        let rle = Rle::encode(2, 2, &[true, false, true, true]).unwrap();
        // Column-major: 1 1 | 0 1 → [0, 2, 1, 1].
        assert_eq!(rle.counts, vec![0, 2, 1, 1]);
        let empty = Rle::encode(3, 2, &[false; 6]).unwrap();
        assert_eq!(empty.counts, vec![6]);
        assert_eq!(empty.bbox(), [0.0; 4]);
        let full = Rle::encode(3, 2, &[true; 6]).unwrap();
        assert_eq!(full.counts, vec![0, 6]);
        assert_eq!(full.bbox(), [0.0, 0.0, 3.0, 2.0]);
    }

    #[test]
    fn bbox_of_run_within_one_column_and_across_columns() {
        // 4x4, pixels (x=1, y=1..=2) only.
        let r = Rle::from_fn(4, 4, |x, y| x == 1 && (1..=2).contains(&y));
        assert_eq!(r.bbox(), [1.0, 1.0, 1.0, 2.0]);
        // A run from (x=1, y=3) into (x=2, y=0): rows 0..=3 in the box.
        let r = Rle::from_fn(4, 4, |x, y| (x == 1 && y == 3) || (x == 2 && y == 0));
        assert_eq!(r.counts, vec![7, 2, 7]);
        assert_eq!(r.bbox(), [1.0, 0.0, 2.0, 4.0]);
    }

    #[test]
    fn iou_against_bitmap_count() {
        let a = Rle::from_fn(7, 5, |x, y| (1..=4).contains(&x) && y <= 2);
        let b = Rle::from_fn(7, 5, |x, y| x >= 3 && y >= 1);
        // a: 4x3 = 12; b: 4x4 = 16; both: x 3..=4, y 1..=2 = 4 → 4 / 24.
        assert_eq!(a.intersection(&b).unwrap(), 4);
        assert_eq!(a.iou(&b).unwrap(), 4.0 / 24.0);
        assert_eq!(a.iou(&a).unwrap(), 1.0);
        let empty = Rle::from_fn(7, 5, |_, _| false);
        assert_eq!(empty.iou(&empty).unwrap(), 0.0);
        let other = Rle::from_fn(5, 7, |_, _| true);
        assert!(matches!(a.iou(&other), Err(MaskError::SizeMismatch { .. })));
    }

    #[test]
    fn coco_string_hand_computed_and_round_trip() {
        // 0 → '0'; 5 → '5'; 3 → '3'; 10 - 5 = 5 → '5'.
        let r = Rle { size: [3, 6], counts: vec![0, 5, 3, 10] };
        assert_eq!(r.to_coco_string(), "0535");
        // 10 → ':'; negative delta 1 - 10 = -9 → 23 + 48 = 'G'; delta 103 - 3 = 100 → 'T' '3'.
        let r = Rle { size: [1, 119], counts: vec![2, 10, 3, 1, 103] };
        assert_eq!(r.to_coco_string(), "2:3GT3");
        assert_eq!(Rle::from_coco_string(1, 119, "2:3GT3").unwrap(), r);
        // Reference strings from pycocotools 2.0 (`mask.encode`, `mask.frPyObjects`).
        assert_eq!(Rle::encode(4, 3, &MASK_3X4).unwrap().to_coco_string(), "254L");
        let big = Rle { size: [1000, 1000], counts: vec![123_456, 7, 876_000, 400, 137] };
        assert_eq!(big.to_coco_string(), "Pbh37P_gj0Y<YeXUO");
        assert_eq!(Rle::from_coco_string(1000, 1000, &big.to_coco_string()).unwrap(), big);
        assert!(Rle::from_coco_string(1, 1, "0p").is_err());
        assert!(Rle::from_coco_string(1, 1, "T").is_err(), "dangling continuation");
    }

    #[test]
    fn view_masks_from_labels() {
        // 3 rows x 4 columns; label 2 is MASK_3X4, label 5 the two corner pixels left over.
        let labels = [5, 2, 2, 0, 0, 2, 0, 0, 2, 2, 0, 2];
        let m = ViewMasks::from_labels("p1_c01", 4, 3, &labels);
        assert_eq!(m.instances.len(), 2);
        let i2 = &m.instances[0];
        assert_eq!((i2.id, i2.area, i2.score, i2.visibility), (2, 6, 1.0, None));
        assert_eq!(i2.segmentation.counts, vec![2, 5, 4, 1]);
        assert_eq!(i2.bbox, [0.0, 0.0, 4.0, 3.0]);
        let i5 = &m.instances[1];
        assert_eq!((i5.id, i5.area, i5.bbox), (5, 1, [0.0, 0.0, 1.0, 1.0]));
        assert_eq!(i5.segmentation.counts, vec![0, 1, 11]);
        // Same as encoding each label separately.
        for inst in &m.instances {
            let bits: Vec<bool> = labels.iter().map(|&l| l == inst.id).collect();
            assert_eq!(inst.segmentation, Rle::encode(4, 3, &bits).unwrap());
        }
        m.validate().unwrap();
    }

    #[test]
    fn view_masks_json_round_trip_and_compressed_read() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("p1_c01.json");
        let mut m = ViewMasks::from_labels("p1_c01", 4, 3, &[5, 2, 2, 0, 0, 2, 0, 0, 2, 2, 0, 2]);
        m.instances[0].visibility = Some(0.75);
        m.write(&p).unwrap();
        assert_eq!(ViewMasks::read(&p).unwrap(), m);
        let text = std::fs::read_to_string(&p).unwrap();
        // [2, 5, 4, 1]: delta 1 - 5 = -4 → 28 + 48 = 'L'.
        let compressed =
            text.replace("[\n          2,\n          5,\n          4,\n          1\n        ]", "\"254L\"");
        assert_ne!(compressed, text, "test must actually swap in a string");
        std::fs::write(&p, compressed).unwrap();
        assert_eq!(ViewMasks::read(&p).unwrap(), m);
    }

    #[test]
    fn invalid_masks_files_name_file_and_instance() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("v.json");
        let good = ViewMasks::from_labels("v", 4, 3, &[5, 2, 2, 0, 0, 2, 0, 0, 2, 2, 0, 2]);
        let mut sum = good.clone();
        sum.instances[1].segmentation.counts = vec![0, 1, 10];
        let mut size = good.clone();
        size.instances[0].segmentation.size = [4, 3];
        let mut area = good.clone();
        area.instances[0].area = 7;
        let mut dup = good.clone();
        dup.instances[1].id = 2;
        let cases = [
            (sum, "instance 1 (id 5): RLE counts sum to 11, expected height x width = 12"),
            (size, "instance 0 (id 2): segmentation size [h, w] = [4, 3], expected [3, 4]"),
            (area, "instance 0 (id 2): area is 7, its mask has 6 pixels"),
            (dup, "instance 1 (id 2): id appears twice"),
        ];
        for (m, fragment) in cases {
            std::fs::write(&p, serde_json::to_vec(&m).unwrap()).unwrap();
            let msg = ViewMasks::read(&p).unwrap_err().to_string();
            assert!(msg.contains("v.json") && msg.contains(fragment), "expected {fragment:?} in {msg:?}");
            assert!(m.write(&p).unwrap_err().to_string().contains("refusing to write"));
        }
        std::fs::write(
            &p,
            r#"{"view":"v","width":1,"height":1,"instances":[{"id":1,"bbox":[0,0,1,1],
            "score":1,"area":1,"segmentation":{"size":[1,1],"counts":"0~"}}]}"#,
        )
        .unwrap();
        let msg = ViewMasks::read(&p).unwrap_err().to_string();
        assert!(msg.contains("v.json: malformed JSON") && msg.contains("outside '0'..='o'"), "{msg}");
    }
}
