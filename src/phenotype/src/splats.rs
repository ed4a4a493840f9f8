//! Head clouds from a head's Gaussians: either their centres (the reference's input) or points
//! drawn from the Gaussians themselves, for reconstructions too coarse to give a head enough
//! centres.
//!
//! The reference code measures the *centres* of a head's Gaussians, subsampled to 5 000, and
//! its HDBSCAN needs 250 of them to form a cluster. That holds for its 12 MP images, where a
//! head spans thousands of pixels per view. At the resolutions an edge budget or the simulator's
//! `small` preset trains on, a head covers ~40 pixels per view and gets a few dozen Gaussians:
//! every head would be dropped as "too few points". [`HeadCloud::Splats`] draws the cloud from
//! the splats instead: each Gaussian gets samples in proportion to `opacity × s1 × s2` (the area
//! of its footprint: `s1`, `s2` its two largest scales), drawn from its 3D normal distribution
//! truncated at [`TRUNCATE_SIGMA`] standard deviations (Mahalanobis radius), so the cloud is a
//! uniform-density sample of the reconstructed surface. [`HeadCloud::Auto`] (the default) keeps
//! the reference's centres whenever a head has at least 4 × `hdbscan_min_cluster_size` of them.
//!
//! Everything is seeded per head; the same model, head and seed give the same cloud.

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use wheat3dgs_splat::Gaussians;

/// Mahalanobis radius at which splat samples are truncated. A Gaussian's rendered footprint
/// fades out around 2σ; 1.5σ keeps the cloud's extent close to the visible surface (measured on
/// the `small` preset, see the closing note of issue 7), where 3σ would widen every head by
/// its splats' size.
pub const TRUNCATE_SIGMA: f64 = 1.5;

/// Where a head's point cloud comes from (`[pipeline] head_cloud`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum HeadCloud {
    /// The Gaussian centres, as the reference does.
    Centres,
    /// Points drawn from the Gaussians (see the module documentation).
    Splats,
    /// Centres when the head has at least `4 × hdbscan_min_cluster_size` Gaussians, else splats.
    Auto,
    /// The surface of the solid carved from the instance's own rendered silhouettes in every
    /// training view (`segment3d::hull`); needs the dataset's cameras, so it is built by the
    /// pipeline, not here ([`measure_gaussian_heads`](crate::batch::measure_gaussian_heads)
    /// refuses it). A head the hull cannot measure (seen in too few views, or narrower than
    /// `segment3d::hull::MIN_WIDTH_PX` in its images) is measured as `auto`. The default.
    #[default]
    Hull,
}

impl HeadCloud {
    /// The name used in the config and in `heads.csv` notes.
    pub fn name(self) -> &'static str {
        match self {
            HeadCloud::Centres => "centres",
            HeadCloud::Splats => "splats",
            HeadCloud::Auto => "auto",
            HeadCloud::Hull => "hull",
        }
    }

    /// Whether a head with `n_gaussians` is measured on splat samples.
    pub fn uses_splats(self, n_gaussians: usize, min_cluster_size: usize) -> bool {
        match self {
            HeadCloud::Centres => false,
            HeadCloud::Splats => true,
            HeadCloud::Auto | HeadCloud::Hull => n_gaussians < 4 * min_cluster_size.max(1),
        }
    }
}

/// Centres of the Gaussians `members` of `g` (metres).
pub fn centres(g: &Gaussians, members: &[usize]) -> Vec<[f64; 3]> {
    members
        .iter()
        .map(|&i| {
            let p = &g.positions[3 * i..3 * i + 3];
            [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]
        })
        .collect()
}

/// `n` points drawn from the Gaussians `members` of `g`: Gaussian `i` is chosen with probability
/// proportional to `opacity × s1 × s2`, then a point is drawn from its normal distribution
/// truncated at `truncate_sigma` (rejection; values below 1 are taken as 1, so the rejection
/// loop always accepts ~20 % of its draws). Gaussians with a non-finite or zero weight, or a
/// degenerate rotation, are skipped; with none left the result is empty.
pub fn sample_splats(
    g: &Gaussians,
    members: &[usize],
    n: usize,
    truncate_sigma: f64,
    seed: u64,
) -> Vec<[f64; 3]> {
    struct Splat {
        mean: [f64; 3],
        /// Columns: the rotation's axes scaled by the Gaussian's scales.
        axes: [[f64; 3]; 3],
    }
    let mut splats = Vec::with_capacity(members.len());
    let mut cumulative = Vec::with_capacity(members.len());
    let mut total = 0.0f64;
    for &i in members {
        let Some(r) = g.rotation_matrix(i) else { continue };
        let s = g.scale(i).map(f64::from);
        let mut sorted = s;
        sorted.sort_by(|a, b| b.total_cmp(a));
        let w = f64::from(g.opacity(i)) * sorted[0] * sorted[1];
        if !(w.is_finite() && w > 0.0) || s.iter().any(|v| !v.is_finite()) {
            continue;
        }
        let p = &g.positions[3 * i..3 * i + 3];
        let mean = [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])];
        if mean.iter().any(|v| !v.is_finite()) {
            continue;
        }
        // World offset = R · diag(s) · z: column k of R scaled by s[k].
        let mut axes = [[0.0; 3]; 3];
        for (k, axis) in axes.iter_mut().enumerate() {
            for (row, a) in axis.iter_mut().enumerate() {
                *a = f64::from(r[row][k]) * s[k];
            }
        }
        total += w;
        cumulative.push(total);
        splats.push(Splat { mean, axes });
    }
    if splats.is_empty() || n == 0 {
        return Vec::new();
    }
    // NaN and values below 1 become 1: a radius near 0 would make the rejection loop endless.
    let limit = truncate_sigma.max(1.0).powi(2);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        let u = rng.gen::<f64>() * total;
        let k = cumulative.partition_point(|&c| c <= u).min(splats.len() - 1);
        let z = loop {
            let z: [f64; 3] =
                [rng.sample(StandardNormal), rng.sample(StandardNormal), rng.sample(StandardNormal)];
            if z[0] * z[0] + z[1] * z[1] + z[2] * z[2] <= limit {
                break z;
            }
        };
        let sp = &splats[k];
        let mut p = sp.mean;
        for (axis, zk) in sp.axes.iter().zip(z) {
            for d in 0..3 {
                p[d] += axis[d] * zk;
            }
        }
        out.push(p);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use wheat3dgs_splat::Gaussian;

    fn gaussian(pos: [f32; 3], scale: [f32; 3], opacity: f32) -> Gaussian {
        Gaussian {
            position: pos,
            log_scale: scale.map(f32::ln),
            rotation: [1.0, 0.0, 0.0, 0.0],
            opacity_logit: wheat3dgs_splat::model::inverse_sigmoid(opacity),
            ..Gaussian::default()
        }
    }

    fn model(gs: &[Gaussian]) -> Gaussians {
        let mut g = Gaussians::default();
        for x in gs {
            g.push(x);
        }
        g
    }

    #[test]
    fn samples_follow_the_splat_footprints_and_stay_inside_the_truncation() {
        // Two flat splats 10 cm apart; the second has 4x the footprint area, so ~4/5 of the samples.
        let g = model(&[
            gaussian([0.0, 0.0, 0.0], [0.01, 0.01, 0.001], 0.9),
            gaussian([0.1, 0.0, 0.0], [0.02, 0.02, 0.001], 0.9),
        ]);
        let pts = sample_splats(&g, &[0, 1], 5000, 1.5, 7);
        assert_eq!(pts.len(), 5000);
        let second = pts.iter().filter(|p| p[0] > 0.05).count() as f64 / 5000.0;
        assert!((second - 0.8).abs() < 0.03, "share of the larger splat {second}, expected 0.8 ± 0.03");
        for p in &pts {
            let (c, s) = if p[0] > 0.05 { (0.1, 0.02) } else { (0.0, 0.01) };
            let m = ((p[0] - c) / s).powi(2) + (p[1] / s).powi(2) + (p[2] / 0.001).powi(2);
            assert!(m <= 1.5 * 1.5 + 1e-6, "sample {p:?} outside 1.5 sigma (m2 = {m})");
        }
    }

    #[test]
    fn rotation_orients_the_samples() {
        // Long axis x rotated 90 degrees about z: the spread must be along y.
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let mut s = gaussian([0.0; 3], [0.03, 0.002, 0.002], 0.8);
        s.rotation = [h, 0.0, 0.0, h];
        let pts = sample_splats(&model(&[s]), &[0], 2000, 2.0, 1);
        let var = |d: usize| pts.iter().map(|p| p[d] * p[d]).sum::<f64>() / pts.len() as f64;
        assert!(var(1) > 50.0 * var(0), "var x {} y {}", var(0), var(1));
    }

    #[test]
    fn same_seed_same_cloud_and_degenerate_splats_are_skipped() {
        let mut bad = gaussian([0.0; 3], [0.01; 3], 0.5);
        bad.rotation = [0.0; 4];
        let mut transparent = gaussian([0.0; 3], [0.01; 3], 0.5);
        transparent.opacity_logit = -200.0; // sigmoid underflows to exactly 0
        let g = model(&[gaussian([0.0; 3], [0.01; 3], 0.5), bad, transparent]);
        let a = sample_splats(&g, &[0, 1, 2], 300, 1.5, 3);
        assert_eq!(a, sample_splats(&g, &[0, 1, 2], 300, 1.5, 3));
        assert_ne!(a, sample_splats(&g, &[0, 1, 2], 300, 1.5, 4));
        assert!(sample_splats(&g, &[1, 2], 300, 1.5, 3).is_empty(), "only degenerate splats: no samples");
        assert!(sample_splats(&g, &[], 300, 1.5, 3).is_empty());
    }

    #[test]
    fn auto_keeps_centres_for_densely_reconstructed_heads() {
        assert!(!HeadCloud::Auto.uses_splats(1000, 250));
        assert!(HeadCloud::Auto.uses_splats(999, 250));
        assert!(HeadCloud::Splats.uses_splats(100_000, 250));
        assert!(!HeadCloud::Centres.uses_splats(3, 250));
        let g = model(&[gaussian([1.0, 2.0, 3.0], [0.01; 3], 0.5)]);
        assert_eq!(centres(&g, &[0]), vec![[1.0, 2.0, 3.0]]);
    }
}
