//! Head-weighted training: the loss gradient of pixels inside a view's detected wheat-head
//! masks is multiplied by `head_weight` (`TrainConfig::head_weight`), so the splats that draw
//! heads get larger gradients, win densification and are fitted first.
//!
//! The point of the reconstruction is to measure heads; at edge resolutions a head covers a few
//! dozen pixels per view (2 % of the `small` preset's pixels) and an unweighted loss spends the
//! Gaussian budget on soil and leaves. The masks are those of the detection stage
//! (`masks/<view>.json`), which runs before training. A view's mask is a row-major bitset
//! (bit `y W + x` of word `(y W + x) / 32`), the layout both backends read: the CPU reference
//! in [`apply`], the Vulkan backend in its SSIM backward kernel.

use wheat3dgs_core::store::masks::ViewMasks;

/// The union of a view's head masks as a row-major bitset.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HeadMask {
    pub width: u32,
    pub height: u32,
    /// `ceil(width * height / 32)` words.
    pub bits: Vec<u32>,
}

impl HeadMask {
    /// An empty mask of `width x height`.
    pub fn empty(width: u32, height: u32) -> HeadMask {
        let n = (width as usize * height as usize).div_ceil(32);
        HeadMask { width, height, bits: vec![0; n] }
    }

    /// The union of every instance of `masks`; `None` when the masks are of another size than
    /// `width x height` (the caller names the view).
    pub fn from_view_masks(masks: &ViewMasks, width: u32, height: u32) -> Option<HeadMask> {
        let mut m = HeadMask::empty(width, height);
        let h = u64::from(height);
        for inst in &masks.instances {
            let rle = &inst.segmentation;
            if rle.width() != width || rle.height() != height {
                return None;
            }
            // COCO runs are column-major: index i is pixel (x = i / h, y = i % h).
            for (s, e) in rle.one_runs() {
                for i in s..e.min(u64::from(width) * h) {
                    let (x, y) = (i / h, i % h);
                    m.set((y * u64::from(width) + x) as usize);
                }
            }
        }
        Some(m)
    }

    fn set(&mut self, p: usize) {
        self.bits[p / 32] |= 1 << (p % 32);
    }

    /// Whether pixel `p = y W + x` is inside a head.
    pub fn contains(&self, p: usize) -> bool {
        self.bits.get(p / 32).is_some_and(|w| w >> (p % 32) & 1 == 1)
    }

    /// Pixels inside a head.
    pub fn count(&self) -> u64 {
        self.bits.iter().map(|w| u64::from(w.count_ones())).sum()
    }
}

/// A head mask and its weight, as the backends get it for the next training steps.
#[derive(Clone, Debug, PartialEq)]
pub struct PixelWeights {
    pub mask: std::sync::Arc<HeadMask>,
    /// Factor of the gradient of masked pixels (> 0; 1 = no effect).
    pub weight: f32,
}

/// Multiplies the gradient `grad` (`[3 (y W + x) + c]`) of every masked pixel by `weight`: the
/// gradient of the loss in which head pixels count `weight` times.
pub fn apply(grad: &mut [f32], w: &PixelWeights) {
    for (p, px) in grad.chunks_exact_mut(3).enumerate() {
        if w.mask.contains(p) {
            for g in px {
                *g *= w.weight;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wheat3dgs_core::store::masks::{Instance, Rle};

    #[test]
    fn the_union_of_column_major_runs_becomes_a_row_major_bitset() {
        let (w, h) = (37u32, 5u32);
        let a = Rle::from_fn(w, h, |x, y| x == 3 && y >= 1); // a column
        let b = Rle::from_fn(w, h, |x, y| y == 4 && (30..37).contains(&x)); // a row to the edge
        let vm = ViewMasks {
            view: "v".into(),
            width: w,
            height: h,
            instances: vec![Instance::from_rle(1, a, 1.0), Instance::from_rle(2, b, 1.0)],
        };
        let m = HeadMask::from_view_masks(&vm, w, h).unwrap();
        for y in 0..h {
            for x in 0..w {
                let inside = (x == 3 && y >= 1) || (y == 4 && x >= 30);
                assert_eq!(m.contains((y * w + x) as usize), inside, "pixel ({x}, {y})");
            }
        }
        assert_eq!(m.count(), 4 + 7);
        assert_eq!(m.bits.len(), (37 * 5usize).div_ceil(32));
        assert!(HeadMask::from_view_masks(&vm, w + 1, h).is_none(), "size mismatch");
    }

    #[test]
    fn apply_scales_only_masked_pixels() {
        let mut m = HeadMask::empty(4, 1);
        m.set(2);
        let w = PixelWeights { mask: std::sync::Arc::new(m), weight: 3.0 };
        let mut g: Vec<f32> = (0..12).map(|i| i as f32).collect();
        apply(&mut g, &w);
        let expect: Vec<f32> =
            (0..12).map(|i| if (6..9).contains(&i) { 3.0 * i as f32 } else { i as f32 }).collect();
        assert_eq!(g, expect);
    }
}
