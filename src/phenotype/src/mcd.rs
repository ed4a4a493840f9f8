//! Minimum Covariance Determinant (FastMCD, Rousseeuw & Van Driessen 1999) for 2D points, and
//! the failure-case filter of the paper's supplement: fit a robust 2D Gaussian to the
//! (reference, estimate) pairs of a trait and drop pairs whose squared Mahalanobis distance
//! exceeds the chi-square quantile with 2 degrees of freedom (0.95 -> 5.991).
//!
//! Estimates follow scikit-learn's `MinCovDet`: raw MCD of h = ceil((n + 3) / 2) points, a
//! consistency correction, then reweighting with the points whose corrected d² < χ²₂(0.975).
//! The correction is selectable ([`Consistency`]): scikit-learn 1.5 (the version the reference
//! code pins) scales the raw covariance by median(d²) / χ²₂(0.5) and leaves the reweighted one
//! as it is; newer scikit-learn (1.9) uses Pison et al. (2002)'s factors α / F_χ²₄(χ²₂(α)) for
//! both (α = h / n, then 0.975). The raw MCD search is FastMCD:
//! `n_trials` random 3-point starts grown by C-steps (2 each), the `n_best` lowest
//! determinants iterated to convergence. No crate offers MCD, so this is hand-written; for 2
//! dimensions the χ² quantiles are exact: χ²₂(q) = -2 ln(1 - q).

use rand::seq::index;
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{PhenotypeError, Result};

/// Quantile of the chi-square distribution with 2 degrees of freedom.
pub fn chi2_2dof_quantile(q: f64) -> f64 {
    -2.0 * (1.0 - q).ln()
}

/// How raw and reweighted MCD covariances are made consistent at the normal distribution.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Consistency {
    /// scikit-learn <= 1.5: raw covariance x median(d²) / χ²₂(0.5); reweighted uncorrected.
    #[default]
    Median,
    /// scikit-learn 1.9: Pison et al. (2002) factors on both raw and reweighted covariances.
    Pison,
}

/// Pison et al. (2002) consistency factor for 2 dimensions: α / F_χ²₄(χ²₂(α)), with the
/// closed forms χ²₂(α) = -2 ln(1 - α) and F_χ²₄(x) = 1 - e^(-x/2) (1 + x/2).
fn pison_factor(alpha: f64) -> f64 {
    let q = chi2_2dof_quantile(alpha);
    alpha / (1.0 - (-q / 2.0).exp() * (1.0 + q / 2.0))
}

/// FastMCD search parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct McdParams {
    /// Random starts. Default 500 (Rousseeuw & Van Driessen).
    pub n_trials: usize,
    /// Starts kept after 2 C-steps and iterated to convergence. Default 10.
    pub n_best: usize,
    /// Fraction of points in the raw MCD subset; `None` = (n + 3) / 2 (maximal breakdown).
    pub support_fraction: Option<f64>,
    /// Consistency correction.
    pub consistency: Consistency,
    /// Seed of the random starts.
    pub seed: u64,
}

impl Default for McdParams {
    fn default() -> Self {
        Self { n_trials: 500, n_best: 10, support_fraction: None, consistency: Consistency::Median, seed: 0 }
    }
}

/// Location and covariance of a 2D Gaussian.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Gaussian2 {
    pub location: [f64; 2],
    pub covariance: [[f64; 2]; 2],
}

impl Gaussian2 {
    fn det(&self) -> f64 {
        let c = &self.covariance;
        c[0][0] * c[1][1] - c[0][1] * c[1][0]
    }

    /// Whether the covariance is positive definite (determinant > 0).
    fn is_regular(&self) -> bool {
        self.det() > 0.0
    }

    /// Squared Mahalanobis distance of `p`; infinite when the covariance is singular.
    pub fn mahalanobis_sq(&self, p: &[f64; 2]) -> f64 {
        if !self.is_regular() {
            return f64::INFINITY;
        }
        let det = self.det();
        let c = &self.covariance;
        let (dx, dy) = (p[0] - self.location[0], p[1] - self.location[1]);
        (c[1][1] * dx * dx - 2.0 * c[0][1] * dx * dy + c[0][0] * dy * dy) / det
    }

    fn scaled(&self, f: f64) -> Self {
        let c = &self.covariance;
        Gaussian2 {
            location: self.location,
            covariance: [[c[0][0] * f, c[0][1] * f], [c[1][0] * f, c[1][1] * f]],
        }
    }

    /// Mean and (1/n) covariance of the points selected by `idx`.
    fn of(points: &[[f64; 2]], idx: &[usize]) -> Self {
        let n = idx.len().max(1) as f64;
        let (mut mx, mut my) = (0.0, 0.0);
        for &i in idx {
            mx += points[i][0];
            my += points[i][1];
        }
        mx /= n;
        my /= n;
        let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
        for &i in idx {
            let (dx, dy) = (points[i][0] - mx, points[i][1] - my);
            sxx += dx * dx;
            sxy += dx * dy;
            syy += dy * dy;
        }
        Gaussian2 { location: [mx, my], covariance: [[sxx / n, sxy / n], [sxy / n, syy / n]] }
    }
}

/// The result of [`min_cov_det`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Mcd {
    /// Raw MCD estimate (consistency-corrected covariance).
    pub raw: Gaussian2,
    /// Points of the raw MCD subset.
    pub raw_support: Vec<bool>,
    /// Reweighted estimate (what distances are measured with).
    pub reweighted: Gaussian2,
    /// Points used for the reweighted estimate.
    pub support: Vec<bool>,
}

/// Indices of the `h` points closest to `g` (ties broken by index).
fn closest(points: &[[f64; 2]], g: &Gaussian2, h: usize) -> Vec<usize> {
    let d: Vec<f64> = points.iter().map(|p| g.mahalanobis_sq(p)).collect();
    let mut idx: Vec<usize> = (0..points.len()).collect();
    idx.select_nth_unstable_by(h - 1, |&a, &b| d[a].total_cmp(&d[b]).then(a.cmp(&b)));
    idx.truncate(h);
    idx.sort_unstable();
    idx
}

/// The h-subset closest to `start`, then up to `max_steps` C-steps while the determinant
/// decreases. Returns the final estimate and its subset.
fn c_steps(points: &[[f64; 2]], start: &Gaussian2, h: usize, max_steps: usize) -> (Gaussian2, Vec<usize>) {
    let mut idx = closest(points, start, h);
    let mut g = Gaussian2::of(points, &idx);
    for _ in 0..max_steps {
        if !g.is_regular() {
            break;
        }
        let next_idx = closest(points, &g, h);
        let next = Gaussian2::of(points, &next_idx);
        // A C-step never increases the determinant; stop when it no longer decreases.
        if next.det().is_nan() || next.det() >= g.det() {
            break;
        }
        g = next;
        idx = next_idx;
    }
    (g, idx)
}

/// Robust location and covariance of 2D points by FastMCD, corrected and reweighted as
/// scikit-learn's `MinCovDet`.
///
/// Errors on fewer than 4 points, non-finite values, or when more than half of the points lie
/// on one line (the MCD covariance is singular: an "exact fit").
pub fn min_cov_det(points: &[[f64; 2]], params: &McdParams) -> Result<Mcd> {
    let n = points.len();
    if n < 4 {
        return Err(PhenotypeError::InvalidInput(format!("MCD needs at least 4 points, found {n}")));
    }
    if let Some(p) = points.iter().find(|p| !(p[0].is_finite() && p[1].is_finite())) {
        return Err(PhenotypeError::InvalidInput(format!("MCD needs finite values, found {p:?}")));
    }
    let h = match params.support_fraction {
        Some(f) if f > 0.0 && f <= 1.0 => ((f * n as f64) as usize).clamp(3, n),
        Some(f) => {
            return Err(PhenotypeError::InvalidParam {
                key: "support_fraction".into(),
                message: format!("must be in (0, 1], found {f}"),
            })
        }
        None => (n + 3).div_ceil(2),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let mut starts: Vec<(f64, Gaussian2)> = Vec::with_capacity(params.n_trials.max(1));
    for _ in 0..params.n_trials.max(1) {
        // A random 3-point subset, grown with further random points while its covariance is
        // singular.
        let mut idx = index::sample(&mut rng, n, 3).into_vec();
        let mut g = Gaussian2::of(points, &idx);
        while !g.is_regular() && idx.len() < n {
            let j = rng.gen_range(0..n);
            if !idx.contains(&j) {
                idx.push(j);
                g = Gaussian2::of(points, &idx);
            }
        }
        if !g.is_regular() {
            continue;
        }
        let (g2, _) = c_steps(points, &g, h, 2);
        starts.push((g2.det(), g2));
    }
    starts.sort_by(|a, b| a.0.total_cmp(&b.0));
    starts.truncate(params.n_best.max(1));
    let mut best: Option<(f64, Gaussian2, Vec<usize>)> = None;
    for (_, g) in starts {
        let (g, idx) = c_steps(points, &g, h, 100);
        let det = g.det();
        if best.as_ref().is_none_or(|b| det < b.0) {
            best = Some((det, g, idx));
        }
    }
    let Some((_, raw, raw_idx)) = best else {
        return Err(PhenotypeError::InvalidInput("MCD: all points lie on one line".into()));
    };
    if !raw.is_regular() {
        return Err(PhenotypeError::InvalidInput(format!(
            "MCD: {h} of {n} points lie on one line (singular covariance)"
        )));
    }
    let mut raw_support = vec![false; n];
    for &i in &raw_idx {
        raw_support[i] = true;
    }

    // Consistency correction of the raw estimate.
    let mut d2: Vec<f64> = points.iter().map(|p| raw.mahalanobis_sq(p)).collect();
    let correction = match params.consistency {
        Consistency::Median => super::stats::median(&d2).unwrap_or(1.0) / chi2_2dof_quantile(0.5),
        Consistency::Pison => pison_factor(h as f64 / n as f64),
    };
    let raw_corrected = raw.scaled(correction);
    for d in &mut d2 {
        *d /= correction;
    }
    // Reweighting with the points inside the 97.5 % ellipse.
    let cut = chi2_2dof_quantile(0.975);
    let keep: Vec<usize> = (0..n).filter(|&i| d2[i] < cut).collect();
    let mut reweighted = Gaussian2::of(points, &keep);
    if params.consistency == Consistency::Pison {
        reweighted = reweighted.scaled(pison_factor(0.975));
    }
    if !reweighted.is_regular() {
        return Err(PhenotypeError::InvalidInput("MCD: reweighted covariance is singular".into()));
    }
    let mut support = vec![false; n];
    for &i in &keep {
        support[i] = true;
    }
    Ok(Mcd { raw: raw_corrected, raw_support, reweighted, support })
}

/// The MCD failure-case filter of one trait.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct McdFilter {
    /// Squared Mahalanobis distance of each pair under the reweighted MCD Gaussian.
    pub d2: Vec<f64>,
    /// The threshold on d² (χ²₂ at the chosen quantile).
    pub threshold: f64,
    /// Pairs kept (d² <= threshold).
    pub inlier: Vec<bool>,
}

/// Fits the MCD to `points` and keeps those with d² <= χ²₂(`quantile`).
pub fn mcd_filter(points: &[[f64; 2]], quantile: f64, params: &McdParams) -> Result<McdFilter> {
    if !(quantile > 0.0 && quantile < 1.0) {
        return Err(PhenotypeError::InvalidParam {
            key: "chi2_quantile".into(),
            message: format!("must be in (0, 1), found {quantile}"),
        });
    }
    let mcd = min_cov_det(points, params)?;
    let threshold = chi2_2dof_quantile(quantile);
    let d2: Vec<f64> = points.iter().map(|p| mcd.reweighted.mahalanobis_sq(p)).collect();
    let inlier = d2.iter().map(|d| *d <= threshold).collect();
    Ok(McdFilter { d2, threshold, inlier })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, StandardNormal};

    /// Correlated Gaussian pairs: reference ~ N(10, 1), estimate = 0.9 ref + 1 + N(0, 0.3).
    fn pairs(n: usize, seed: u64) -> Vec<[f64; 2]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let a: f64 = StandardNormal.sample(&mut rng);
                let b: f64 = StandardNormal.sample(&mut rng);
                let r = 10.0 + a;
                [r, 0.9 * r + 1.0 + 0.3 * b]
            })
            .collect()
    }

    #[test]
    fn chi2_quantiles_for_two_dof() {
        assert!((chi2_2dof_quantile(0.95) - 5.991_464_547_107_979).abs() < 1e-12);
        assert!((chi2_2dof_quantile(0.5) - 2.0 * 2f64.ln()).abs() < 1e-15);
    }

    #[test]
    fn planted_outliers_are_removed_and_inliers_kept() {
        let mut pts = pairs(200, 1);
        // 20 failure cases: the estimate is far off (a reconstruction failure), some of them
        // inside the marginal ranges of both traits, so only the joint fit exposes them.
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut planted = Vec::new();
        for k in 0..20 {
            let r = 9.0 + rng.gen_range(0.0..2.0);
            let e = if k % 2 == 0 {
                0.9 * r + 1.0 + rng.gen_range(2.5..4.0)
            } else {
                0.9 * r + 1.0 - rng.gen_range(2.5..4.0)
            };
            planted.push(pts.len());
            pts.push([r, e]);
        }
        let f = mcd_filter(&pts, 0.95, &McdParams::default()).unwrap();
        assert!((f.threshold - 5.991).abs() < 1e-3);
        for &i in &planted {
            assert!(!f.inlier[i], "planted outlier {i} at {:?} kept (d2 {})", pts[i], f.d2[i]);
        }
        // Inliers: the 95 % ellipse drops about 5 % of clean Gaussian data; allow up to 9 %.
        let dropped_clean = (0..200).filter(|&i| !f.inlier[i]).count();
        assert!(dropped_clean <= 18, "{dropped_clean} of 200 clean pairs dropped");
        // Deterministic for a seed.
        assert_eq!(mcd_filter(&pts, 0.95, &McdParams::default()).unwrap(), f);
    }

    #[test]
    fn mcd_location_resists_a_third_of_gross_outliers() {
        let mut pts = pairs(100, 3);
        pts.extend((0..45).map(|i| [30.0 + (i % 5) as f64, -20.0 - (i / 5) as f64]));
        let m = min_cov_det(&pts, &McdParams::default()).unwrap();
        let [lx, ly] = m.reweighted.location;
        assert!((lx - 10.0).abs() < 0.3 && (ly - 10.0).abs() < 0.3, "location {lx}, {ly}");
        assert!(m.support[100..].iter().all(|s| !s), "no gross outlier in the reweighted support");
    }

    #[test]
    fn mcd_matches_scikit_learn_on_a_fixed_sample() {
        // sklearn.covariance.MinCovDet(random_state=0).fit(X) for the 12 points below gives
        // location_ = [2.4375, 2.125] (the mean of the 8 clustered points; 4 outliers dropped)
        // and the support of those 8, raw and reweighted.
        let pts = [
            [2.0, 2.0],
            [2.5, 2.0],
            [3.0, 2.5],
            [2.0, 1.5],
            [2.5, 2.5],
            [3.0, 2.0],
            [2.0, 2.5],
            [2.5, 2.0],
            [9.0, 0.0],
            [-5.0, 8.0],
            [8.0, 9.0],
            [-4.0, -6.0],
        ];
        let support = [true, true, true, true, true, true, true, true, false, false, false, false];
        // scikit-learn 1.5.2: covariance_ = [[0.15234375, 0.0390625], [0.0390625, 0.109375]]
        // (the 1/n covariance of the 8 points); 1.9.1: [[0.16825879, 0.04314328],
        // [0.04314328, 0.12080118]] (the same x the Pison factor at 0.975).
        for (consistency, want, tol) in [
            (Consistency::Median, [0.15234375, 0.0390625, 0.109375], 1e-12),
            (Consistency::Pison, [0.16825879, 0.04314328, 0.12080118], 1e-7),
        ] {
            let m = min_cov_det(&pts, &McdParams { consistency, ..McdParams::default() }).unwrap();
            let [lx, ly] = m.reweighted.location;
            assert!((lx - 2.4375).abs() < 1e-12 && (ly - 2.125).abs() < 1e-12, "{lx} {ly}");
            assert_eq!(m.support, support);
            assert_eq!(m.raw_support, support);
            let c = m.reweighted.covariance;
            for (got, want) in [c[0][0], c[0][1], c[1][1]].into_iter().zip(want) {
                assert!((got - want).abs() < tol, "{consistency:?}: {c:?}");
            }
        }
    }

    #[test]
    fn bad_inputs_are_errors() {
        assert!(min_cov_det(&[[0.0, 0.0]; 3], &McdParams::default()).is_err());
        let line: Vec<[f64; 2]> = (0..20).map(|i| [i as f64, 2.0 * i as f64]).collect();
        assert!(min_cov_det(&line, &McdParams::default()).is_err());
        let mut p = pairs(10, 4);
        p[3][1] = f64::NAN;
        assert!(min_cov_det(&p, &McdParams::default()).is_err());
        assert!(mcd_filter(&pairs(10, 4), 1.5, &McdParams::default()).is_err());
        let bad = McdParams { support_fraction: Some(0.0), ..McdParams::default() };
        assert!(min_cov_det(&pairs(10, 4), &bad).is_err());
    }
}
