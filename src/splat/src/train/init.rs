//! The initial model (the reference's `create_from_pcd`): one Gaussian per sparse COLMAP point,
//! or, when the dataset has none, seeded random points inside the plot bounds (the reference)
//! or plane-sweep stereo points on the visible surfaces ([`super::stereo`],
//! [`NoPointsInit::Stereo`]; rig scans have calibrated poses but no SfM points).
//!
//! Each Gaussian: isotropic scale `sqrt(mean squared distance to its 3 nearest neighbours)`
//! (squared distance clamped at 1e-7, as `distCUDA2`; k-NN by `kiddo`), identity rotation,
//! opacity [`TrainConfig::init_opacity`] (0.1), SH DC from the point colour
//! ([`sh::rgb_to_sh_dc`]), higher SH zero. Random points get the reference's near-grey colour
//! (SH DC uniform in `[0, 1/255)`). With a Gaussian budget smaller than the point count, a
//! seeded random subset of the points (in their original order) is used.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::seq::index;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::model::{inverse_sigmoid, Gaussian, Gaussians};
use crate::sh;
use wheat3dgs_core::store::dataset::Dataset;

use super::config::TrainConfig;
use super::TrainError;

/// Where the initial Gaussians came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InitSource {
    /// The dataset's sparse points (`sparse/0/points3D`).
    Points3d,
    /// Uniform random points inside `plot.json`'s bounds.
    Random,
    /// Plane-sweep stereo points from the calibrated training views.
    Stereo,
}

/// The initialisation of a dataset without sparse points.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NoPointsInit {
    /// Seeded uniform random points in the plot bounds (the reference).
    #[default]
    Random,
    /// Plane-sweep stereo on the training views ([`super::stereo`]); random when it finds
    /// fewer than 100 points.
    Stereo,
}

impl InitSource {
    pub fn name(self) -> &'static str {
        match self {
            InitSource::Points3d => "points3d",
            InitSource::Random => "random",
            InitSource::Stereo => "stereo",
        }
    }
}

/// The initial model and its origin.
#[derive(Clone, Debug, PartialEq)]
pub struct InitialModel {
    pub gaussians: Gaussians,
    pub source: InitSource,
    /// Points available before any subsampling to the budget.
    pub points_available: usize,
}

/// Seed stream of the initialisation (view order and splits use others).
const INIT_STREAM: u64 = 1;

/// The initial model of `ds` under `cfg` (module docs).
pub fn initial_gaussians(ds: &Dataset, cfg: &TrainConfig) -> Result<InitialModel, TrainError> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    rng.set_stream(INIT_STREAM);
    let cap = cfg.max_gaussians.unwrap_or(usize::MAX);
    let (xyz, rgb, source, available): (Vec<[f32; 3]>, Vec<[f32; 3]>, _, _) = if !ds.points3d.is_empty() {
        let n = ds.points3d.len();
        let keep: Vec<usize> = if n > cap {
            let mut v = index::sample(&mut rng, n, cap).into_vec();
            v.sort_unstable();
            v
        } else {
            (0..n).collect()
        };
        let pts = keep.iter().map(|&i| &ds.points3d[i]);
        let xyz = pts.clone().map(|p| [p.xyz[0] as f32, p.xyz[1] as f32, p.xyz[2] as f32]).collect();
        let rgb = pts.map(|p| p.rgb.map(|c| c as f32 / 255.0)).collect();
        (xyz, rgb, InitSource::Points3d, n)
    } else if let Some((xyz, rgb)) = stereo_points(ds, cfg)? {
        let n = xyz.len();
        if n > cap {
            let mut keep = index::sample(&mut rng, n, cap).into_vec();
            keep.sort_unstable();
            (
                keep.iter().map(|&i| xyz[i]).collect(),
                keep.iter().map(|&i| rgb[i]).collect(),
                InitSource::Stereo,
                n,
            )
        } else {
            (xyz, rgb, InitSource::Stereo, n)
        }
    } else {
        let plot = ds.plot.as_ref().ok_or_else(|| TrainError::NoInitialPoints { root: ds.root.clone() })?;
        let n = cfg.random_init_points.min(cap);
        let (lo, hi) = (plot.bounds.min, plot.bounds.max);
        let mut xyz = Vec::with_capacity(n);
        let mut rgb = Vec::with_capacity(n);
        for _ in 0..n {
            xyz.push([0, 1, 2].map(|a| rng.gen_range(lo[a]..hi[a]) as f32));
            // The reference's random colours: SH DC uniform in [0, 1/255).
            let dc: [f32; 3] = [0; 3].map(|_| rng.gen_range(0.0..1.0f32) / 255.0);
            rgb.push(dc.map(|d| d * sh::C0 + 0.5));
        }
        (xyz, rgb, InitSource::Random, cfg.random_init_points)
    };
    let gaussians = from_points(&xyz, &rgb, cfg.init_opacity);
    Ok(InitialModel { gaussians, source, points_available: available })
}

/// The stereo points of `ds` when `cfg` asks for them and the sweep finds at least 100.
#[allow(clippy::type_complexity)]
fn stereo_points(
    ds: &Dataset,
    cfg: &TrainConfig,
) -> Result<Option<(Vec<[f32; 3]>, Vec<[f32; 3]>)>, TrainError> {
    let (NoPointsInit::Stereo, Some(plot)) = (cfg.no_points_init, ds.plot.as_ref()) else {
        return Ok(None);
    };
    let train: Vec<usize> = (0..ds.views.len()).filter(|&i| !ds.is_held_out(i)).collect();
    if train.len() < 2 {
        return Ok(None);
    }
    let params = super::stereo::SweepParams::default();
    let (xyz, rgb) = super::stereo::sweep_points(ds, &train, &plot.bounds, &params, cfg.seed)?;
    if xyz.len() < 100 {
        tracing::warn!(
            points = xyz.len(),
            "stereo initialisation found too few points; random points instead"
        );
        return Ok(None);
    }
    Ok(Some((xyz, rgb)))
}

/// Gaussians at `xyz` with colours `rgb` (0..1) and opacity `opacity` (module docs).
pub fn from_points(xyz: &[[f32; 3]], rgb: &[[f32; 3]], opacity: f32) -> Gaussians {
    let scales = knn_scales(xyz);
    let logit = inverse_sigmoid(opacity);
    let mut g = Gaussians::default();
    g.reserve(xyz.len());
    for ((p, c), s) in xyz.iter().zip(rgb).zip(scales) {
        let mut gi =
            Gaussian { position: *p, log_scale: [s.ln(); 3], opacity_logit: logit, ..Gaussian::default() };
        for ch in 0..3 {
            gi.sh[ch] = sh::rgb_to_sh_dc(c[ch]);
        }
        g.push(&gi);
    }
    g
}

/// Smallest squared neighbour distance used for the scales (`distCUDA2`'s clamp).
pub const MIN_DIST2: f32 = 1e-7;

/// Per point, `sqrt(max(1e-7, mean squared distance to its 3 nearest other points))`; fewer
/// neighbours are averaged when there are fewer points, and a lone point gets `sqrt(1e-7)`.
pub fn knn_scales(xyz: &[[f32; 3]]) -> Vec<f32> {
    let want = 4.min(xyz.len());
    let Some(want) = NonZeroUsize::new(want) else {
        return Vec::new();
    };
    let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(xyz);
    xyz.iter()
        .map(|p| {
            let nn = tree.nearest_n::<SquaredEuclidean>(p, want);
            // The nearest hit is the point itself (or a duplicate at distance 0).
            let others = nn.len().saturating_sub(1);
            let mean = if others == 0 {
                0.0
            } else {
                nn.iter().skip(1).map(|h| h.distance).sum::<f32>() / others as f32
            };
            mean.max(MIN_DIST2).sqrt()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scales_are_the_rms_distance_to_three_neighbours() {
        // A line of points 0.1 apart: the end point's neighbours are at 0.1, 0.2, 0.3.
        let xyz: Vec<[f32; 3]> = (0..6).map(|i| [0.1 * i as f32, 0.0, 0.0]).collect();
        let s = knn_scales(&xyz);
        let end = ((0.01f32 + 0.04 + 0.09) / 3.0).sqrt();
        assert!((s[0] - end).abs() < 1e-5, "{} vs {end}", s[0]);
        // An inner point: 0.1, 0.1, 0.2.
        let inner = ((0.01f32 + 0.01 + 0.04) / 3.0).sqrt();
        assert!((s[2] - inner).abs() < 1e-5, "{} vs {inner}", s[2]);
        // Duplicates are clamped, a lone point too, and nothing is NaN.
        let dup = vec![[1.0f32, 2.0, 3.0]; 40];
        assert!(knn_scales(&dup).iter().all(|&v| (v - MIN_DIST2.sqrt()).abs() < 1e-9));
        assert_eq!(knn_scales(&[[0.0; 3]]), vec![MIN_DIST2.sqrt()]);
        assert!(knn_scales(&[]).is_empty());
    }

    #[test]
    fn points_become_gaussians_with_the_reference_initial_values() {
        let xyz = [[0.0f32, 0.0, 0.0], [0.0, 0.2, 0.0]];
        let rgb = [[1.0f32, 0.5, 0.0], [0.2, 0.4, 0.6]];
        let g = from_points(&xyz, &rgb, 0.1);
        assert_eq!(g.len(), 2);
        assert!((g.opacity(0) - 0.1).abs() < 1e-6);
        assert!((g.scale(1)[2] - 0.2).abs() < 1e-6);
        assert_eq!(g.get(0).rotation, [1.0, 0.0, 0.0, 0.0]);
        // Degree-0 colour is the point colour.
        for (i, c) in rgb.iter().enumerate() {
            for ch in 0..3 {
                assert!((g.sh[48 * i + ch] * sh::C0 + 0.5 - c[ch]).abs() < 1e-6);
            }
        }
        assert!(g.sh[3..48].iter().all(|&v| v == 0.0));
    }
}
