//! Training samples for `scripts/fit_classical.py` (through `examples/classical_fit_data.rs`):
//! the classical detector's own features of annotated frames, so the fitted forests see exactly
//! the values the detector computes.
//!
//! - [`pixel_rows`]: every pixel of a ground-truth head at least [`MIN_VISIBILITY`] visible
//!   (label 1) and `negatives_per_positive` times as many background pixels (label 0), drawn by
//!   a hash of `(seed, view, pixel)`; pixels of less visible heads are left out (the evaluation
//!   ignores them too).
//! - [`region_rows`]: every candidate of steps 1–3 under a pixel forest, with the best mask IoU
//!   of any ground-truth head (the script labels IoU >= 0.5 as positive).
//!
//! Both work on the working frame of the detector (ground truth mapped to it by nearest
//! neighbour) and return row-major `f32` rows: the features, then the label.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use image::RgbImage;

use super::filters::{PixelFeatures, PIXEL_FEATURES};
use super::forest::Forest;
use super::{analyse, working_frame, ClassicalConfig};
use crate::eval::MIN_VISIBILITY;
use crate::PerceiveError;
use wheat3dgs_core::store::masks::ViewMasks;

/// Ground-truth instance ids per pixel of a `w x h` working frame (0 = background; sampled at
/// the source pixel under each pixel's centre), and each id's visibility.
pub fn gt_labels(gt: &ViewMasks, w: usize, h: usize) -> Result<(Vec<u32>, HashMap<u32, f64>), PerceiveError> {
    let (gw, gh) = (gt.width as usize, gt.height as usize);
    if gw == 0 || gh == 0 {
        return Err(PerceiveError::Config(format!("gt masks of {}: empty frame {gw} x {gh}", gt.view)));
    }
    gt.validate().map_err(|e| PerceiveError::Config(format!("gt masks of {}: {e}", gt.view)))?;
    let mut full = vec![0u32; gw * gh];
    let mut vis = HashMap::new();
    for inst in &gt.instances {
        for (i, b) in inst.segmentation.decode()?.into_iter().enumerate() {
            if b {
                full[i] = inst.id;
            }
        }
        vis.insert(inst.id, inst.visibility.unwrap_or(1.0));
    }
    let lab = (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let sx = (((x as f64 + 0.5) * gw as f64 / w as f64) as usize).min(gw - 1);
            let sy = (((y as f64 + 0.5) * gh as f64 / h as f64) as usize).min(gh - 1);
            full[sy * gw + sx]
        })
        .collect();
    Ok((lab, vis))
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Pixel samples of one annotated frame (module doc): rows of [`PIXEL_FEATURES`] + 1 values.
pub fn pixel_rows(
    img: &RgbImage,
    gt: &ViewMasks,
    c: &ClassicalConfig,
    seed: u64,
    view: u64,
    negatives_per_positive: f64,
) -> Result<Vec<f32>, PerceiveError> {
    let reduced = working_frame(img, c.reference_width);
    let work = reduced.as_ref().unwrap_or(img);
    let f = PixelFeatures::new(work);
    let (lab, vis) = gt_labels(gt, f.w, f.h)?;
    let required = |l: u32| vis.get(&l).is_some_and(|&v| v >= MIN_VISIBILITY);
    let pos = lab.iter().filter(|&&l| l > 0 && required(l)).count();
    let neg = lab.iter().filter(|&&l| l == 0).count();
    let rate = if neg == 0 { 0.0 } else { (negatives_per_positive * pos as f64 / neg as f64).min(1.0) };
    let mut rows = Vec::new();
    for (i, &l) in lab.iter().enumerate() {
        let take = if l > 0 {
            required(l)
        } else {
            let hsh = splitmix(seed ^ splitmix(view ^ splitmix(i as u64)));
            ((hsh >> 11) as f64 / (1u64 << 53) as f64) < rate
        };
        if take {
            rows.extend((0..PIXEL_FEATURES).map(|k| f.get(i, k)));
            rows.push(f32::from(u8::from(l > 0)));
        }
    }
    Ok(rows)
}

/// Region samples of one annotated frame (module doc): rows of [`REGION_FEATURES`] + 1 values.
pub fn region_rows(
    pixel: &Forest,
    img: &RgbImage,
    gt: &ViewMasks,
    c: &ClassicalConfig,
) -> Result<Vec<f32>, PerceiveError> {
    let reduced = working_frame(img, c.reference_width);
    let work = reduced.as_ref().unwrap_or(img);
    let a = analyse(pixel, work, c);
    let (lab, _) = gt_labels(gt, a.features.w, a.features.h)?;
    let mut area: HashMap<u32, usize> = HashMap::new();
    for &l in lab.iter().filter(|&&l| l > 0) {
        *area.entry(l).or_default() += 1;
    }
    let mut rows = Vec::new();
    for (cand, x) in &a.candidates {
        let mut inter: HashMap<u32, usize> = HashMap::new();
        for &i in &cand.pixels {
            if lab[i] > 0 {
                *inter.entry(lab[i]).or_default() += 1;
            }
        }
        let best = inter
            .iter()
            .map(|(l, &n)| n as f64 / (cand.pixels.len() + area[l] - n) as f64)
            .fold(0.0, f64::max);
        rows.extend_from_slice(x);
        rows.push(best as f32);
    }
    Ok(rows)
}

/// Writes `rows` (row-major, `cols` per row) as a NumPy `.npy` file of `<f4`.
pub fn write_npy(path: &Path, rows: &[f32], cols: usize) -> std::io::Result<()> {
    let n = rows.len().checked_div(cols).unwrap_or(0);
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({n}, {cols}), }}");
    // Magic (6) + version (2) + length (2) + header, padded with spaces to a multiple of 64,
    // ending in a newline.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
    out.write_all(b"\x93NUMPY\x01\x00")?;
    out.write_all(&(header.len() as u16).to_le_bytes())?;
    out.write_all(header.as_bytes())?;
    for v in rows {
        out.write_all(&v.to_le_bytes())?;
    }
    out.flush()
}

#[cfg(test)]
mod tests {
    use super::*;
    use wheat3dgs_core::store::masks::{Instance, Rle};

    fn gt_one_head(w: u32, h: u32, vis: f64) -> ViewMasks {
        let rle = Rle::from_fn(w, h, |x, y| (4..8).contains(&x) && (2..5).contains(&y));
        let mut inst = Instance::from_rle(7, rle, 1.0);
        inst.visibility = Some(vis);
        ViewMasks { view: "v".into(), width: w, height: h, instances: vec![inst] }
    }

    #[test]
    fn labels_map_to_a_smaller_frame_by_pixel_centres() {
        let (lab, vis) = gt_labels(&gt_one_head(12, 8, 0.8), 6, 4).unwrap();
        // Working pixel (x, y) samples source (2x + 1, 2y + 1): the head (x 4..8, y 2..5) holds
        // sources x 5, 7 and y 3 only: working x 2, 3 at y 1.
        let set: Vec<usize> = (0..24).filter(|&i| lab[i] == 7).collect();
        assert_eq!(set, vec![8, 9]);
        assert_eq!(vis[&7], 0.8);
    }

    #[test]
    fn gt_masks_of_the_wrong_size_or_an_empty_frame_are_errors() {
        let mut gt = gt_one_head(12, 8, 1.0);
        gt.width = 10;
        let e = gt_labels(&gt, 6, 4).unwrap_err().to_string();
        assert!(e.contains("gt masks of v") && e.contains("expected [8, 10]"), "{e}");
        let mut gt = gt_one_head(12, 8, 1.0);
        gt.width = 0;
        gt.instances.clear();
        let e = gt_labels(&gt, 6, 4).unwrap_err().to_string();
        assert!(e.contains("empty frame 0 x 8"), "{e}");
    }

    #[test]
    fn pixel_rows_take_required_heads_and_a_seeded_share_of_background() {
        let img = RgbImage::from_pixel(12, 8, image::Rgb([100, 90, 80]));
        let c = ClassicalConfig { reference_width: 12, ..Default::default() };
        let rows = pixel_rows(&img, &gt_one_head(12, 8, 1.0), &c, 1, 0, 2.0).unwrap();
        let n = rows.len() / (PIXEL_FEATURES + 1);
        let pos = rows.chunks(PIXEL_FEATURES + 1).filter(|r| r[PIXEL_FEATURES] == 1.0).count();
        assert_eq!(pos, 12);
        // About 24 of the 84 background pixels (rate 2 x 12 / 84).
        assert!((10..=40).contains(&(n - pos)), "{}", n - pos);
        assert_eq!(rows, pixel_rows(&img, &gt_one_head(12, 8, 1.0), &c, 1, 0, 2.0).unwrap());
        assert_ne!(rows, pixel_rows(&img, &gt_one_head(12, 8, 1.0), &c, 2, 0, 2.0).unwrap());
        // A mostly hidden head is neither positive nor background.
        let rows = pixel_rows(&img, &gt_one_head(12, 8, 0.3), &c, 1, 0, 2.0).unwrap();
        assert!(rows.chunks(PIXEL_FEATURES + 1).all(|r| r[PIXEL_FEATURES] == 0.0));
    }

    #[test]
    fn npy_header_is_aligned_and_numpy_shaped() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npy");
        write_npy(&p, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 3).unwrap();
        let b = std::fs::read(&p).unwrap();
        let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        let header = std::str::from_utf8(&b[10..10 + hl]).unwrap();
        assert!(header.contains("'shape': (2, 3)") && header.ends_with('\n'));
        assert_eq!(b.len(), 10 + hl + 24);
        assert_eq!(f32::from_le_bytes(b[10 + hl + 20..].try_into().unwrap()), 6.0);
    }
}
