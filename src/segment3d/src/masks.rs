//! Binary masks as association handles them: cropped to their tight box ([`MaskBits`]), decoded
//! straight from COCO RLE without a full-image bitmap, compared by IoU and precision, and
//! painted into per-view label images for kernel S1 ([`label_layers`]).
//!
//! Overlapping masks (SAM masks of neighbouring heads may overlap) cannot share one label
//! image, so a view's masks are split greedily, in order, into layers of pairwise disjoint
//! masks; layer 0 also labels every other pixel as background (label 0), which gives the
//! view's total weight per Gaussian in the same pass.

use wheat3dgs_core::store::masks::{MaskError, Rle};

use super::kernels::NO_LABEL;

/// A binary mask cropped to its tight box.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MaskBits {
    /// Top-left pixel of the box.
    pub x0: u32,
    pub y0: u32,
    /// Box size (0 x 0 for an empty mask).
    pub w: u32,
    pub h: u32,
    /// Row-major over the box.
    pub bits: Vec<bool>,
    /// Number of set pixels.
    pub area: u64,
}

impl MaskBits {
    /// An empty mask.
    pub fn empty() -> Self {
        Self { x0: 0, y0: 0, w: 0, h: 0, bits: Vec::new(), area: 0 }
    }

    /// Decodes a COCO RLE (column-major runs) directly into its box.
    pub fn from_rle(rle: &Rle) -> Result<Self, MaskError> {
        rle.validate()?;
        let h = u64::from(rle.height());
        if rle.width() == 0 {
            return Ok(Self::empty());
        }
        let Some([x0, y0, x1, y1]) = rle.bounds() else {
            return Ok(Self::empty());
        };
        let (x0, y0) = (u64::from(x0), u64::from(y0));
        let (bw, bh) = ((u64::from(x1) - x0 + 1) as usize, (u64::from(y1) - y0 + 1) as usize);
        let mut bits = vec![false; bw * bh];
        let mut area = 0u64;
        for (s, e) in rle.one_runs() {
            for i in s..e {
                let (x, y) = (i / h, i % h);
                bits[(y - y0) as usize * bw + (x - x0) as usize] = true;
                area += 1;
            }
        }
        Ok(Self { x0: x0 as u32, y0: y0 as u32, w: bw as u32, h: bh as u32, bits, area })
    }

    /// The mask `value > threshold` of a row-major image patch at `(px, py)` of size `pw x ph`.
    pub fn from_threshold(values: &[f32], px: u32, py: u32, pw: u32, ph: u32, threshold: f32) -> Self {
        let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0u32, 0u32);
        for y in 0..ph {
            for x in 0..pw {
                if values[(y * pw + x) as usize] > threshold {
                    x0 = x0.min(x);
                    x1 = x1.max(x);
                    y0 = y0.min(y);
                    y1 = y1.max(y);
                }
            }
        }
        if x0 == u32::MAX {
            return Self::empty();
        }
        let (bw, bh) = (x1 - x0 + 1, y1 - y0 + 1);
        let mut bits = vec![false; (bw * bh) as usize];
        let mut area = 0;
        for y in 0..bh {
            for x in 0..bw {
                if values[((y0 + y) * pw + x0 + x) as usize] > threshold {
                    bits[(y * bw + x) as usize] = true;
                    area += 1;
                }
            }
        }
        Self { x0: px + x0, y0: py + y0, w: bw, h: bh, bits, area }
    }

    /// One mask per nonzero label of a row-major label image `width` wide, by label (ascending).
    pub fn split_labels(labels: &[u32], width: u32) -> Vec<(u32, MaskBits)> {
        let w = width.max(1) as usize;
        let mut boxes: std::collections::BTreeMap<u32, [u32; 4]> = std::collections::BTreeMap::new();
        for (p, &l) in labels.iter().enumerate() {
            if l == 0 {
                continue;
            }
            let (x, y) = ((p % w) as u32, (p / w) as u32);
            let b = boxes.entry(l).or_insert([x, y, x, y]);
            b[0] = b[0].min(x);
            b[1] = b[1].min(y);
            b[2] = b[2].max(x);
            b[3] = b[3].max(y);
        }
        boxes
            .into_iter()
            .map(|(l, [x0, y0, x1, y1])| {
                let (bw, bh) = (x1 - x0 + 1, y1 - y0 + 1);
                let mut bits = vec![false; (bw * bh) as usize];
                let mut area = 0;
                for y in 0..bh {
                    for x in 0..bw {
                        if labels[(y0 + y) as usize * w + (x0 + x) as usize] == l {
                            bits[(y * bw + x) as usize] = true;
                            area += 1;
                        }
                    }
                }
                (l, MaskBits { x0, y0, w: bw, h: bh, bits, area })
            })
            .collect()
    }

    pub fn is_empty(&self) -> bool {
        self.area == 0
    }

    /// Whether pixel `(x, y)` is set.
    pub fn get(&self, x: u32, y: u32) -> bool {
        x >= self.x0
            && y >= self.y0
            && x < self.x0 + self.w
            && y < self.y0 + self.h
            && self.bits[((y - self.y0) * self.w + (x - self.x0)) as usize]
    }

    /// Whether the two boxes share a pixel.
    pub fn boxes_overlap(&self, o: &MaskBits) -> bool {
        !self.is_empty()
            && !o.is_empty()
            && self.x0 < o.x0 + o.w
            && o.x0 < self.x0 + self.w
            && self.y0 < o.y0 + o.h
            && o.y0 < self.y0 + self.h
    }

    /// Number of pixels set in both.
    pub fn intersection(&self, o: &MaskBits) -> u64 {
        if !self.boxes_overlap(o) {
            return 0;
        }
        let (x0, x1) = (self.x0.max(o.x0), (self.x0 + self.w).min(o.x0 + o.w));
        let (y0, y1) = (self.y0.max(o.y0), (self.y0 + self.h).min(o.y0 + o.h));
        let mut n = 0;
        for y in y0..y1 {
            let a = &self.bits[((y - self.y0) * self.w + x0 - self.x0) as usize..][..(x1 - x0) as usize];
            let b = &o.bits[((y - o.y0) * o.w + x0 - o.x0) as usize..][..(x1 - x0) as usize];
            n += a.iter().zip(b).filter(|(&p, &q)| p && q).count() as u64;
        }
        n
    }

    /// Intersection over union (0 when both are empty).
    pub fn iou(&self, o: &MaskBits) -> f64 {
        let i = self.intersection(o);
        let u = self.area + o.area - i;
        if u == 0 {
            0.0
        } else {
            i as f64 / u as f64
        }
    }

    /// Sets every pixel of this mask to `value` in a row-major image `width` wide.
    pub fn paint(&self, img: &mut [u32], width: u32, value: u32) {
        for y in 0..self.h {
            for x in 0..self.w {
                if self.bits[(y * self.w + x) as usize] {
                    img[((self.y0 + y) * width + self.x0 + x) as usize] = value;
                }
            }
        }
    }
}

/// Label images for kernel S1 of one `width x height` view: masks split greedily, in order,
/// into layers of pairwise disjoint masks. Mask `k` gets label `k + 1`; layer 0 labels every
/// other pixel 0 (background), later layers [`NO_LABEL`]. Empty masks are left out.
pub fn label_layers(masks: &[MaskBits], width: u32, height: u32) -> Vec<Vec<u32>> {
    let n = width as usize * height as usize;
    let mut layers: Vec<Vec<u32>> = vec![vec![0; n]];
    let free = |img: &[u32], m: &MaskBits, bg: u32| {
        (0..m.h).all(|y| {
            (0..m.w).all(|x| {
                !m.bits[(y * m.w + x) as usize] || img[((m.y0 + y) * width + m.x0 + x) as usize] == bg
            })
        })
    };
    for (k, m) in masks.iter().enumerate() {
        if m.is_empty() {
            continue;
        }
        let mut placed = false;
        for (li, layer) in layers.iter_mut().enumerate() {
            let bg = if li == 0 { 0 } else { NO_LABEL };
            if free(layer, m, bg) {
                m.paint(layer, width, k as u32 + 1);
                placed = true;
                break;
            }
        }
        if !placed {
            let mut layer = vec![NO_LABEL; n];
            m.paint(&mut layer, width, k as u32 + 1);
            layers.push(layer);
        }
    }
    layers
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rle_decoding_matches_the_store_decoder() {
        let (w, h) = (13u32, 9u32);
        for (name, f) in [
            (
                "disc",
                Box::new(|x: u32, y: u32| (x as i32 - 6).pow(2) + (y as i32 - 4).pow(2) < 10)
                    as Box<dyn Fn(u32, u32) -> bool>,
            ),
            ("two blobs across columns", Box::new(|x: u32, y: u32| (x < 3 && y > 5) || (x > 9 && y < 2))),
            ("empty", Box::new(|_, _| false)),
            ("full", Box::new(|_, _| true)),
        ] {
            let rle = Rle::from_fn(w, h, &f);
            let m = MaskBits::from_rle(&rle).unwrap();
            assert_eq!(m.area, rle.area(), "{name}");
            let bb = rle.bbox();
            if m.area > 0 {
                assert_eq!([m.x0 as f64, m.y0 as f64, m.w as f64, m.h as f64], bb, "{name}");
            }
            for y in 0..h {
                for x in 0..w {
                    assert_eq!(m.get(x, y), f(x, y), "{name} at ({x}, {y})");
                }
            }
        }
        let bad = Rle { size: [3, 3], counts: vec![2, 2] };
        assert!(MaskBits::from_rle(&bad).is_err());
    }

    #[test]
    fn iou_matches_the_store_iou() {
        let (w, h) = (20u32, 16u32);
        let a = Rle::from_fn(w, h, |x, y| x > 3 && x < 12 && y > 2 && y < 10);
        let b = Rle::from_fn(w, h, |x, y| x > 7 && x < 17 && (y + x) % 3 != 0);
        let (ma, mb) = (MaskBits::from_rle(&a).unwrap(), MaskBits::from_rle(&b).unwrap());
        assert_eq!(ma.intersection(&mb), a.intersection(&b).unwrap());
        assert!((ma.iou(&mb) - a.iou(&b).unwrap()).abs() < 1e-12);
        assert_eq!(ma.iou(&MaskBits::empty()), 0.0);
    }

    #[test]
    fn threshold_masks_are_cropped_and_offset() {
        let vals = [0.0, 0.6, 0.0, 0.0, 0.9, 0.7];
        let m = MaskBits::from_threshold(&vals, 10, 20, 3, 2, 0.5);
        assert_eq!((m.x0, m.y0, m.w, m.h, m.area), (11, 20, 2, 2, 3));
        assert!(m.get(11, 20) && m.get(11, 21) && m.get(12, 21) && !m.get(12, 20));
    }

    #[test]
    fn label_images_split_into_one_mask_per_label() {
        let labels = [0, 3, 3, 0, 0, 3, 5, 0, 0];
        let m = MaskBits::split_labels(&labels, 3);
        assert_eq!(m.len(), 2);
        assert_eq!((m[0].0, m[0].1.x0, m[0].1.y0, m[0].1.w, m[0].1.h, m[0].1.area), (3, 1, 0, 2, 2, 3));
        assert_eq!((m[1].0, m[1].1.x0, m[1].1.y0, m[1].1.area), (5, 0, 2, 1));
    }

    #[test]
    fn overlapping_masks_go_to_separate_layers() {
        let (w, h) = (10u32, 6u32);
        let a = MaskBits::from_rle(&Rle::from_fn(w, h, |x, _| x < 5)).unwrap();
        let b = MaskBits::from_rle(&Rle::from_fn(w, h, |x, _| (4..8).contains(&x))).unwrap();
        let c = MaskBits::from_rle(&Rle::from_fn(w, h, |x, _| x >= 8)).unwrap();
        let layers = label_layers(&[a, MaskBits::empty(), b, c], w, h);
        assert_eq!(layers.len(), 2);
        assert_eq!(layers[0][0], 1);
        assert_eq!(layers[0][4], 1);
        assert_eq!(layers[0][9], 4);
        assert_eq!(layers[0][w as usize + 6], 0, "background");
        assert_eq!(layers[1][4], 3);
        assert_eq!(layers[1][0], NO_LABEL);
    }
}
