//! Initial points for a dataset with calibrated cameras but no SfM points — what the rig's own
//! scans are: poses come from the rig calibration and the rig position, `points3D` is empty.
//!
//! Plane-sweep stereo along sampled pixel rays: for a seeded sample of pixels of every training
//! view, the ray is cut by the plot's bounding box and [`SweepParams::depths`] depths along it
//! are tried; each hypothesis is projected into every other training view, and its cost is the
//! mean absolute colour difference of a 3x3 patch, averaged over the better half of the views
//! that see it (occlusions spoil the others). The best depth is kept when its cost is below
//! [`SweepParams::max_cost`] and at least [`SweepParams::min_views`] views saw it; its colour
//! is the reference pixel's. Images are downscaled to at most [`SweepParams::max_side`] pixels
//! so full-resolution nights need a bounded amount of memory (30 views x 0.3 MP x 12 bytes).
//!
//! Against the seeded random box the reference falls back to, this puts the initial Gaussians
//! on the visible surfaces (heads at the top of the canopy among them), so a short training
//! starts from the plot instead of from air that densification must prune.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use wheat3dgs_core::geometry::View;
use wheat3dgs_core::store::dataset::Dataset;
use wheat3dgs_core::store::plot::Bounds;

use super::TrainError;

/// Parameters of the sweep.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SweepParams {
    /// Sampled pixels per training view.
    pub pixels_per_view: usize,
    /// Depth hypotheses per ray.
    pub depths: usize,
    /// Largest accepted cost (mean absolute difference, colours in 0..1).
    pub max_cost: f32,
    /// Views (besides the reference) that must see a point.
    pub min_views: usize,
    /// Images are downscaled to at most this many pixels on their longer side.
    pub max_side: u32,
}

impl Default for SweepParams {
    fn default() -> Self {
        Self { pixels_per_view: 500, depths: 96, max_cost: 0.06, min_views: 4, max_side: 640 }
    }
}

/// One view, downscaled, as floats.
struct Img {
    view: View,
    w: u32,
    h: u32,
    rgb: Vec<f32>,
}

impl Img {
    /// Bilinear colour at `(x, y)` (pixel centres at `i + 0.5`); `None` outside.
    fn sample(&self, x: f64, y: f64) -> Option<[f32; 3]> {
        let (fx, fy) = (x - 0.5, y - 0.5);
        if fx < 0.0 || fy < 0.0 || fx > f64::from(self.w) - 1.0 || fy > f64::from(self.h) - 1.0 {
            return None;
        }
        let (x0, y0) = (fx.floor() as u32, fy.floor() as u32);
        let (x1, y1) = ((x0 + 1).min(self.w - 1), (y0 + 1).min(self.h - 1));
        let (ax, ay) = ((fx - f64::from(x0)) as f32, (fy - f64::from(y0)) as f32);
        let px = |x: u32, y: u32| {
            let i = 3 * (y as usize * self.w as usize + x as usize);
            [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
        };
        let (a, b, c, d) = (px(x0, y0), px(x1, y0), px(x0, y1), px(x1, y1));
        Some(
            [0, 1, 2]
                .map(|k| (a[k] * (1.0 - ax) + b[k] * ax) * (1.0 - ay) + (c[k] * (1.0 - ax) + d[k] * ax) * ay),
        )
    }
}

/// Where the ray `o + t d` is inside `b`: `(t0, t1)` with `t0 >= 0`, or `None`.
fn ray_box(o: &Vector3<f64>, d: &Vector3<f64>, b: &Bounds) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for a in 0..3 {
        if d[a].abs() < 1e-12 {
            if o[a] < b.min[a] || o[a] > b.max[a] {
                return None;
            }
            continue;
        }
        let (ta, tb) = ((b.min[a] - o[a]) / d[a], (b.max[a] - o[a]) / d[a]);
        t0 = t0.max(ta.min(tb));
        t1 = t1.min(ta.max(tb));
    }
    (t1 > t0).then_some((t0, t1))
}

/// Points and colours (0..1) on the visible surfaces of `ds`'s views `train_views` inside
/// `bounds` (module docs); seeded by `seed`, the same for any thread count.
pub fn sweep_points(
    ds: &Dataset,
    train_views: &[usize],
    bounds: &Bounds,
    params: &SweepParams,
    seed: u64,
) -> Result<(Vec<[f32; 3]>, Vec<[f32; 3]>), TrainError> {
    let imgs: Vec<Img> = train_views
        .iter()
        .map(|&i| {
            let v = &ds.views[i];
            let img = ds.load_image(&v.name)?;
            let s = (f64::from(params.max_side) / f64::from(img.width().max(img.height()))).min(1.0);
            let (w, h) = (
                ((f64::from(img.width()) * s).round() as u32).max(1),
                ((f64::from(img.height()) * s).round() as u32).max(1),
            );
            let img = if (w, h) == img.dimensions() {
                img
            } else {
                image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle)
            };
            let mut view = v.clone();
            view.intrinsics = v.intrinsics.scaled(w, h);
            let rgb = img.as_raw().iter().map(|&c| f32::from(c) / 255.0).collect();
            Ok(Img { view, w, h, rgb })
        })
        .collect::<Result<_, TrainError>>()?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // (reference view, x, y) of every sample, drawn up front so the result is thread-independent.
    let samples: Vec<(usize, u32, u32)> = (0..imgs.len())
        .flat_map(|r| {
            let (w, h) = (imgs[r].w, imgs[r].h);
            (0..params.pixels_per_view)
                .map(|_| (r, rng.gen_range(1..w.max(3) - 1), rng.gen_range(1..h.max(3) - 1)))
                .collect::<Vec<_>>()
        })
        .collect();
    let found: Vec<Option<([f32; 3], [f32; 3])>> =
        samples.par_iter().map(|&(r, x, y)| sweep_one(&imgs, r, x, y, bounds, params)).collect();
    let (xyz, rgb) = found.into_iter().flatten().unzip();
    Ok((xyz, rgb))
}

/// The sweep of one pixel `(x, y)` of view `r`.
fn sweep_one(
    imgs: &[Img],
    r: usize,
    x: u32,
    y: u32,
    bounds: &Bounds,
    p: &SweepParams,
) -> Option<([f32; 3], [f32; 3])> {
    let rv = &imgs[r];
    let o = rv.view.pose.centre();
    let dir_cam = rv.view.intrinsics.unproject(f64::from(x) + 0.5, f64::from(y) + 0.5);
    let d = rv.view.pose.cam_to_world(&dir_cam) - o;
    let (t0, t1) = ray_box(&o, &d, bounds)?;
    // The reference patch (3x3 around the pixel).
    let mut patch = [[0.0f32; 3]; 9];
    for (k, q) in patch.iter_mut().enumerate() {
        let (dx, dy) = ((k % 3) as f64 - 1.0, (k / 3) as f64 - 1.0);
        *q = rv.sample(f64::from(x) + 0.5 + dx, f64::from(y) + 0.5 + dy)?;
    }
    let mut best: Option<(f32, Vector3<f64>)> = None;
    let mut costs = Vec::with_capacity(imgs.len());
    for k in 0..p.depths {
        let t = t0 + (t1 - t0) * (k as f64 + 0.5) / p.depths as f64;
        let xw = o + d * t;
        costs.clear();
        for (v, img) in imgs.iter().enumerate() {
            if v == r {
                continue;
            }
            let pc = img.view.pose.world_to_cam(&xw);
            let Some([u, w]) = img.view.intrinsics.project(&pc) else { continue };
            let mut sum = 0.0f32;
            let mut ok = true;
            for (j, q) in patch.iter().enumerate() {
                let (dx, dy) = ((j % 3) as f64 - 1.0, (j / 3) as f64 - 1.0);
                match img.sample(u + dx, w + dy) {
                    Some(c) => sum += (c[0] - q[0]).abs() + (c[1] - q[1]).abs() + (c[2] - q[2]).abs(),
                    None => {
                        ok = false;
                        break;
                    }
                }
            }
            if ok {
                costs.push(sum / 27.0);
            }
        }
        if costs.len() < p.min_views {
            continue;
        }
        costs.sort_by(|a, b| a.total_cmp(b));
        let half = (costs.len() / 2).max(p.min_views);
        let c = costs[..half].iter().sum::<f32>() / half as f32;
        if best.is_none_or(|(b, _)| c < b) {
            best = Some((c, xw));
        }
    }
    let (c, xw) = best?;
    (c <= p.max_cost).then(|| ([xw.x as f32, xw.y as f32, xw.z as f32], patch[4]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_are_cut_by_the_box() {
        let b = Bounds { min: [0.0, 0.0, 0.0], max: [1.0, 1.0, 1.0] };
        let (t0, t1) = ray_box(&Vector3::new(0.5, 0.5, 3.0), &Vector3::new(0.0, 0.0, -1.0), &b).unwrap();
        assert!((t0 - 2.0).abs() < 1e-12 && (t1 - 3.0).abs() < 1e-12, "{t0} {t1}");
        assert!(ray_box(&Vector3::new(2.0, 0.5, 3.0), &Vector3::new(0.0, 0.0, -1.0), &b).is_none());
        // Starting inside: t0 = 0.
        let (t0, _) = ray_box(&Vector3::new(0.5, 0.5, 0.5), &Vector3::new(1.0, 0.0, 0.0), &b).unwrap();
        assert_eq!(t0, 0.0);
    }
}
