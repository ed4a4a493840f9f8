//! Cleaning of a per-head point cloud before trait extraction (reference pipeline steps 1-3):
//! seeded random subsampling, HDBSCAN main-cluster extraction, robust statistical outlier
//! removal (SOR).
//!
//! HDBSCAN is the `hdbscan` crate (it implements `min_samples`, `cluster_selection_epsilon`
//! and `allow_single_cluster` like the Python `hdbscan` package of the reference); the k-NN
//! queries of the SOR filter use `kiddo`'s immutable k-d tree.

use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::seq::index;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::params::TraitParams;
use super::stats::{median, percentile_sorted};

/// Scale that turns a median absolute deviation into a standard deviation for normal data.
pub const MAD_TO_SD: f64 = 1.4826;

/// What cleaning did to one cloud (point counts after each step).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CleanStats {
    /// Points given.
    pub n_input: usize,
    /// Points after subsampling.
    pub n_subsampled: usize,
    /// Non-noise clusters HDBSCAN found (0 when HDBSCAN is disabled).
    pub n_clusters: usize,
    /// Points HDBSCAN labelled noise.
    pub n_noise: usize,
    /// Points in the kept (largest) cluster, or all points when HDBSCAN is disabled.
    pub n_cluster: usize,
    /// Whether the SOR filter ran (only with more than `sor_k` points).
    pub sor_applied: bool,
    /// Points the SOR filter removed.
    pub n_sor_removed: usize,
    /// Points left for trait extraction.
    pub n_final: usize,
}

/// `max_points` points drawn at random without replacement (seeded), in their original order;
/// all points when there are no more than `max_points`.
pub fn subsample(points: &[[f64; 3]], max_points: usize, seed: u64) -> Vec<[f64; 3]> {
    if points.len() <= max_points {
        return points.to_vec();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut idx = index::sample(&mut rng, points.len(), max_points).into_vec();
    idx.sort_unstable();
    idx.into_iter().map(|i| points[i]).collect()
}

/// HDBSCAN labels of `points`: `Some(label)` per point (labels 0..n_clusters) or `None` for
/// noise. Needs at least 2 points; returns all-noise for fewer.
pub fn hdbscan_labels(points: &[[f64; 3]], params: &TraitParams) -> Vec<Option<usize>> {
    let n = points.len();
    if n < 2 {
        return vec![None; n];
    }
    let data: Vec<Vec<f64>> = points.iter().map(|p| p.to_vec()).collect();
    // The Python hdbscan package counts min_samples neighbours besides the point itself (it
    // queries min_samples + 1 neighbours, clamped to n); the crate counts the point itself.
    let k = params.hdbscan_min_samples.min(n - 1) + 1;
    let hp = hdbscan::HdbscanHyperParams::builder()
        .min_cluster_size(params.hdbscan_min_cluster_size.max(2))
        .min_samples(k)
        .epsilon(params.hdbscan_epsilon_m)
        .allow_single_cluster(params.hdbscan_allow_single_cluster)
        .build();
    match hdbscan::Hdbscan::new(&data, hp).cluster() {
        Ok(labels) => labels.into_iter().map(|l| usize::try_from(l).ok()).collect(),
        // The crate only fails on empty, ragged or infinite data, which callers rule out; treat
        // a failure as "no structure found" rather than aborting the head.
        Err(_) => vec![None; n],
    }
}

/// Indices of the largest non-noise HDBSCAN cluster (ties: the lowest label), the number of
/// clusters and of noise points. `None` for the indices when every point is noise.
pub fn largest_cluster(labels: &[Option<usize>]) -> (Option<Vec<usize>>, usize, usize) {
    let n_clusters = labels.iter().flatten().max().map_or(0, |m| m + 1);
    let n_noise = labels.iter().filter(|l| l.is_none()).count();
    let mut counts = vec![0usize; n_clusters];
    for l in labels.iter().flatten() {
        counts[*l] += 1;
    }
    let best = counts.iter().enumerate().max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(&a.0))).map(|(l, _)| l);
    let idx = best.map(|b| (0..labels.len()).filter(|&i| labels[i] == Some(b)).collect());
    (idx, n_clusters, n_noise)
}

/// Mean distance of every point to its `k` nearest other points.
pub fn mean_knn_distances(points: &[[f64; 3]], k: usize) -> Vec<f64> {
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(points);
    let want = (k + 1).min(points.len());
    let Some(want_nz) = NonZeroUsize::new(want) else {
        return vec![0.0; points.len()];
    };
    points
        .iter()
        .map(|p| {
            let nn = tree.nearest_n::<SquaredEuclidean>(p, want_nz);
            // The nearest hit is the point itself (or an exact duplicate: same distance, 0).
            let d: f64 = nn.iter().skip(1).map(|h| h.distance.sqrt()).sum();
            d / (nn.len().saturating_sub(1)).max(1) as f64
        })
        .collect()
}

/// Robust statistical outlier removal: keeps the points whose mean distance to their `k`
/// nearest neighbours is at most `median + std_ratio * 1.4826 * MAD` of those means.
///
/// Returns the kept points (in order) and the number removed. The reference keeps points
/// strictly below the threshold; `<=` is used here so that a cloud whose MAD is 0 (a regular
/// grid) is not cut in half.
pub fn statistical_outlier_removal(points: &[[f64; 3]], k: usize, std_ratio: f64) -> (Vec<[f64; 3]>, usize) {
    if points.len() < 2 {
        return (points.to_vec(), 0);
    }
    let d = mean_knn_distances(points, k);
    let mut sorted = d.clone();
    sorted.sort_by(f64::total_cmp);
    let med = percentile_sorted(&sorted, 50.0).unwrap_or(0.0);
    let abs_dev: Vec<f64> = d.iter().map(|x| (x - med).abs()).collect();
    let mad = median(&abs_dev).unwrap_or(0.0);
    let threshold = med + std_ratio * MAD_TO_SD * mad;
    let kept: Vec<[f64; 3]> =
        points.iter().zip(&d).filter(|(_, di)| **di <= threshold).map(|(p, _)| *p).collect();
    let removed = points.len() - kept.len();
    (kept, removed)
}

/// Runs subsampling, HDBSCAN (largest non-noise cluster) and SOR as configured.
///
/// Returns the cleaned points and what each step did; the points are `None` when HDBSCAN
/// labels every point noise.
pub fn clean(points: &[[f64; 3]], params: &TraitParams, seed: u64) -> (Option<Vec<[f64; 3]>>, CleanStats) {
    let mut stats = CleanStats { n_input: points.len(), ..CleanStats::default() };
    let sub = subsample(points, params.subsample_max_points, seed);
    stats.n_subsampled = sub.len();
    let cluster = if params.hdbscan_enabled {
        let labels = hdbscan_labels(&sub, params);
        let (idx, n_clusters, n_noise) = largest_cluster(&labels);
        stats.n_clusters = n_clusters;
        stats.n_noise = n_noise;
        match idx {
            Some(idx) => idx.into_iter().map(|i| sub[i]).collect(),
            None => return (None, stats),
        }
    } else {
        sub
    };
    stats.n_cluster = cluster.len();
    let cleaned = if cluster.len() > params.sor_k {
        stats.sor_applied = true;
        let (kept, removed) = statistical_outlier_removal(&cluster, params.sor_k, params.sor_std_ratio);
        stats.n_sor_removed = removed;
        kept
    } else {
        cluster
    };
    stats.n_final = cleaned.len();
    (Some(cleaned), stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;

    #[test]
    fn subsample_is_seeded_and_without_replacement() {
        let pts: Vec<[f64; 3]> = (0..100).map(|i| [i as f64, 0.0, 0.0]).collect();
        let a = subsample(&pts, 30, 7);
        let b = subsample(&pts, 30, 7);
        let c = subsample(&pts, 30, 8);
        assert_eq!(a.len(), 30);
        assert_eq!(a, b);
        assert_ne!(a, c);
        let mut xs: Vec<f64> = a.iter().map(|p| p[0]).collect();
        xs.dedup();
        assert_eq!(xs.len(), 30, "no point drawn twice, order kept");
        assert_eq!(subsample(&pts, 200, 1), pts);
    }

    #[test]
    fn largest_cluster_ignores_noise_even_when_noise_is_the_majority() {
        let labels = [None, None, None, None, Some(0), Some(1), Some(1), Some(0), Some(1)];
        let (idx, n_clusters, n_noise) = largest_cluster(&labels);
        assert_eq!(idx, Some(vec![5, 6, 8]));
        assert_eq!((n_clusters, n_noise), (2, 4));
        assert_eq!(largest_cluster(&[None, None]).0, None);
        // Ties go to the lowest label.
        assert_eq!(largest_cluster(&[Some(1), Some(0)]).0, Some(vec![1]));
    }

    #[test]
    fn hdbscan_separates_a_head_from_a_detached_leaf_and_scattered_noise() {
        let mut rng = shapes::rng(3);
        let head = shapes::ellipsoid_surface(&mut rng, 3000, [0.04, 0.005, 0.004], [0.0, 0.0, 0.5]);
        // A smaller detached blob (a leaf piece) 6 cm away and uniform noise in a 12 cm box.
        let leaf = shapes::ellipsoid_surface(&mut rng, 400, [0.01, 0.01, 0.002], [0.0, 0.06, 0.5]);
        let noise = shapes::uniform_box(&mut rng, 300, [0.06, 0.06, 0.06], [0.0, 0.0, 0.5]);
        let all: Vec<[f64; 3]> = head.iter().chain(&leaf).chain(&noise).copied().collect();
        let labels = hdbscan_labels(&all, &TraitParams::reference());
        let (idx, n_clusters, _) = largest_cluster(&labels);
        let idx = idx.unwrap();
        assert_eq!(n_clusters, 2, "head and leaf");
        let head_kept = idx.iter().filter(|&&i| i < 3000).count();
        assert!(head_kept >= 2970, "head points kept: {head_kept} of 3000");
        // No leaf point joins the head. Noise points may: a selected HDBSCAN cluster keeps
        // every point that was in it when it split from the leaf (the SOR filter removes those
        // later, see traits::tests). They must be nearer to the head than to the leaf.
        assert!(idx.iter().all(|&i| !(3000..3400).contains(&i)), "a leaf point is in the head cluster");
        let dist = |a: &[f64; 3], b: &[f64; 3]| {
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        };
        let nearest =
            |p: &[f64; 3], set: &[[f64; 3]]| set.iter().map(|q| dist(p, q)).fold(f64::INFINITY, f64::min);
        for &i in idx.iter().filter(|&&i| i >= 3400) {
            assert!(
                nearest(&all[i], &head) < nearest(&all[i], &leaf),
                "noise point {:?} nearer the leaf kept",
                all[i]
            );
        }
        let noise_kept = idx.iter().filter(|&&i| i >= 3400).count();
        assert!(noise_kept <= 60, "{noise_kept} of 300 noise points kept");
    }

    #[test]
    fn sor_removes_planted_outliers_and_keeps_the_surface() {
        let mut rng = shapes::rng(5);
        let mut pts = shapes::ellipsoid_surface(&mut rng, 2000, [0.04, 0.005, 0.004], [0.0; 3]);
        // 40 isolated points 2-4 cm off the surface.
        let outliers = shapes::shell(&mut rng, 40, 0.06, 0.08);
        pts.extend(&outliers);
        let (kept, removed) = statistical_outlier_removal(&pts, 200, 3.0);
        let outliers_kept = kept.iter().filter(|p| outliers.contains(p)).count();
        assert_eq!(outliers_kept, 0, "every planted outlier removed");
        // With k = 200 of 2000 points the neighbourhoods of the tips are one-sided, so some tip
        // points go too: at most 5 % of the surface.
        assert!((40..=40 + 100).contains(&removed), "removed {removed}");
    }

    #[test]
    fn sor_keeps_a_regular_grid_whole() {
        // Interior grid points all have the same mean k-NN distance: MAD = 0.
        let pts: Vec<[f64; 3]> = (0..1000)
            .map(|i| [(i % 10) as f64 * 0.001, ((i / 10) % 10) as f64 * 0.001, (i / 100) as f64 * 0.001])
            .collect();
        let (kept, removed) = statistical_outlier_removal(&pts, 6, 3.0);
        // Corner/edge points have larger mean distances and may go; the bulk must stay.
        assert!(kept.len() >= 500, "kept {} removed {removed}", kept.len());
    }

    #[test]
    fn clean_reports_every_step() {
        let mut rng = shapes::rng(9);
        let mut pts = shapes::ellipsoid_surface(&mut rng, 6000, [0.04, 0.005, 0.004], [0.0; 3]);
        pts.extend(shapes::uniform_box(&mut rng, 200, [0.1, 0.1, 0.1], [0.0; 3]));
        let (out, st) = clean(&pts, &TraitParams::reference(), 1);
        let out = out.unwrap();
        assert_eq!(st.n_input, 6200);
        assert_eq!(st.n_subsampled, 5000);
        assert!(st.n_clusters >= 1 && st.n_noise > 0);
        assert!(st.sor_applied);
        assert_eq!(st.n_final, out.len());
        assert_eq!(st.n_cluster, st.n_final + st.n_sor_removed);
        assert!(st.n_cluster + st.n_noise <= st.n_subsampled);
        // Most box-noise points fall outside the head cluster (uniform in a 10 cm box).
        assert!(st.n_noise + st.n_sor_removed >= 100, "{st:?}");
        // Deterministic for a seed.
        assert_eq!(clean(&pts, &TraitParams::reference(), 1).0.unwrap(), out);
    }
}
