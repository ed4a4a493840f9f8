//! The length curve: a smoothing curve y(x) through 2D points, with scipy `splrep`'s residual
//! budget `s` (unit weights), sampled as a polyline.
//!
//! `splrep(x, y, s)` (FITPACK `curfit`) returns the smoothest cubic spline whose sum of squared
//! residuals is at most `s`; "smoothest" is measured by the jumps of the third derivative at the
//! knots, so when the least-squares cubic *polynomial* (no interior knots, zero jumps) already
//! meets the budget, that polynomial is the result. For a wheat head (a few cm long, residuals of
//! millimetres) with the reference's s = 1 m² this is always the case — checked against scipy
//! 1.17: `splrep(..., s=1)` returns only the 8 boundary knots and agrees with `numpy.polyfit(x,
//! y, 3)` to 1e-15 m. So the curve is, first, the least-squares cubic.
//!
//! When the cubic misses the budget (a small `s`), FITPACK adds knots until the residual drops
//! to `s`. Here, instead, a cubic smoothing spline (`csaps`, de Boor's algorithm) is used with its
//! smoothing parameter p solved (bisection in logit(p)) so that the residual equals `s`: the
//! same residual constraint, with csaps' roughness measure (the integral of f''^2) in place of
//! FITPACK's knot jumps. The two are different spline families, so in that regime lengths agree
//! with scipy only approximately.

use csaps::CubicSmoothingSpline;
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// Which curve was fitted.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum CurveKind {
    /// Least-squares cubic polynomial (the budget `s` was met).
    Cubic,
    /// csaps smoothing spline with smoothing parameter `p` (x rescaled to unit mean spacing).
    Smoothing { p: f64 },
}

/// A fitted curve sampled on `[x_lo, x_hi]`.
#[derive(Clone, Debug, PartialEq)]
pub struct CurveSamples {
    pub kind: CurveKind,
    /// Sum of squared residuals of the fit at the data points.
    pub residual_ss: f64,
    /// The samples `(x, y(x))`, x evenly spaced from `x_lo` to `x_hi`.
    pub samples: Vec<[f64; 2]>,
}

/// Why no curve could be fitted.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum CurveError {
    #[error("need at least 4 distinct x values for a cubic, found {0}")]
    TooFewDistinct(usize),
    #[error("x and y have different lengths ({0} and {1})")]
    Mismatch(usize, usize),
    #[error("smoothing spline failed: {0}")]
    Spline(String),
}

/// Least-squares cubic y = c0 + c1 t + c2 t^2 + c3 t^3 in the scaled variable
/// t = (x - shift) / scale (for conditioning).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Cubic {
    c: [f64; 4],
    shift: f64,
    scale: f64,
}

impl Cubic {
    fn eval(&self, x: f64) -> f64 {
        let t = (x - self.shift) / self.scale;
        self.c[0] + t * (self.c[1] + t * (self.c[2] + t * self.c[3]))
    }
}

fn fit_cubic(x: &[f64], y: &[f64]) -> Result<Cubic, CurveError> {
    let n = x.len();
    let shift = x.iter().sum::<f64>() / n as f64;
    let scale = x.iter().map(|v| (v - shift).abs()).fold(0.0, f64::max);
    if scale.is_nan() || scale <= 0.0 {
        return Err(CurveError::TooFewDistinct(1));
    }
    let a = DMatrix::from_fn(n, 4, |i, j| ((x[i] - shift) / scale).powi(j as i32));
    let b = DVector::from_column_slice(y);
    let svd = a.svd(true, true);
    let smax = svd.singular_values.max();
    let smin = svd.singular_values.min();
    if smin.is_nan() || smin <= 1e-10 * smax {
        return Err(CurveError::TooFewDistinct(count_distinct(x)));
    }
    let sol = svd.solve(&b, 0.0).map_err(|e| CurveError::Spline(e.to_string()))?;
    Ok(Cubic { c: [sol[0], sol[1], sol[2], sol[3]], shift, scale })
}

fn count_distinct(x: &[f64]) -> usize {
    let mut s = x.to_vec();
    s.sort_by(f64::total_cmp);
    s.dedup();
    s.len()
}

fn linspace(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if n == 1 {
        return vec![lo];
    }
    (0..n).map(|i| lo + (hi - lo) * i as f64 / (n - 1) as f64).collect()
}

/// Fits the curve to `(x, y)` with residual budget `s` and samples it at `n_samples` evenly
/// spaced x in `[x_lo, x_hi]`.
pub fn fit_and_sample(
    x: &[f64],
    y: &[f64],
    s: f64,
    x_lo: f64,
    x_hi: f64,
    n_samples: usize,
) -> Result<CurveSamples, CurveError> {
    if x.len() != y.len() {
        return Err(CurveError::Mismatch(x.len(), y.len()));
    }
    if x.len() < 4 {
        return Err(CurveError::TooFewDistinct(count_distinct(x)));
    }
    let xs = linspace(x_lo, x_hi, n_samples);
    let cubic = fit_cubic(x, y)?;
    let ss_cubic: f64 = x.iter().zip(y).map(|(xi, yi)| (yi - cubic.eval(*xi)).powi(2)).sum();
    if ss_cubic <= s {
        let samples = xs.iter().map(|&xi| [xi, cubic.eval(xi)]).collect();
        return Ok(CurveSamples { kind: CurveKind::Cubic, residual_ss: ss_cubic, samples });
    }
    smoothing_spline(x, y, s, &xs)
}

/// Distinct x (ascending) with their counts as weights and the mean y of each.
fn merge_duplicates(x: &[f64], y: &[f64]) -> (Vec<f64>, Vec<f64>, Vec<f64>, f64) {
    let mut idx: Vec<usize> = (0..x.len()).collect();
    idx.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let (mut ux, mut uy, mut w) = (Vec::new(), Vec::new(), Vec::new());
    let mut groups: Vec<Vec<f64>> = Vec::new();
    for i in idx {
        if ux.last() == Some(&x[i]) {
            if let Some(g) = groups.last_mut() {
                g.push(y[i]);
            }
        } else {
            ux.push(x[i]);
            groups.push(vec![y[i]]);
        }
    }
    let mut within = 0.0;
    for g in &groups {
        let m = g.iter().sum::<f64>() / g.len() as f64;
        within += g.iter().map(|v| (v - m).powi(2)).sum::<f64>();
        uy.push(m);
        w.push(g.len() as f64);
    }
    (ux, uy, w, within)
}

fn smoothing_spline(x: &[f64], y: &[f64], s: f64, xs: &[f64]) -> Result<CurveSamples, CurveError> {
    let (ux, uy, w, within) = merge_duplicates(x, y);
    let m = ux.len();
    if m < 4 {
        return Err(CurveError::TooFewDistinct(m));
    }
    // Rescale x to unit mean spacing so that the useful range of p is not crushed against 1.
    let x0 = ux[0];
    let h = (ux[m - 1] - x0) / (m - 1) as f64;
    let t: Vec<f64> = ux.iter().map(|v| (v - x0) / h).collect();
    let ts: Vec<f64> = xs.iter().map(|v| (v - x0) / h).collect();
    let target = (s - within).max(0.0);

    let fit = |p: f64| -> Result<f64, CurveError> {
        let sp = CubicSmoothingSpline::new(&t, &uy)
            .with_weights(&w)
            .with_smooth(p)
            .make()
            .map_err(|e| CurveError::Spline(e.to_string()))?;
        let at_data = sp.evaluate(&t).map_err(|e| CurveError::Spline(e.to_string()))?;
        Ok(at_data.iter().zip(&uy).zip(&w).map(|((f, yi), wi)| wi * (yi - f).powi(2)).sum())
    };
    // Residual falls monotonically from the straight line (p -> 0) to interpolation (p = 1).
    let logistic = |z: f64| 1.0 / (1.0 + (-z).exp());
    let (mut lo, mut hi) = (-35.0f64, 35.0f64);
    let mut best_p = logistic(hi);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        let ss = fit(logistic(mid))?;
        if ss > target {
            lo = mid;
        } else {
            hi = mid;
            best_p = logistic(mid);
        }
        if (ss - target).abs() <= 1e-6 * target.max(f64::MIN_POSITIVE) || hi - lo < 1e-9 {
            break;
        }
    }
    let sp = CubicSmoothingSpline::new(&t, &uy)
        .with_weights(&w)
        .with_smooth(best_p)
        .make()
        .map_err(|e| CurveError::Spline(e.to_string()))?;
    let ys = sp.evaluate(&ts).map_err(|e| CurveError::Spline(e.to_string()))?;
    let ss = fit(best_p)?;
    let samples = xs.iter().zip(ys.iter()).map(|(a, b)| [*a, *b]).collect();
    Ok(CurveSamples { kind: CurveKind::Smoothing { p: best_p }, residual_ss: ss + within, samples })
}

/// Length of the polyline through `pts`.
pub fn polyline_length(pts: &[[f64; 2]]) -> f64 {
    pts.windows(2).map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt()).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn cubic_data_is_reproduced_exactly() {
        let x: Vec<f64> = (0..50).map(|i| -0.05 + 0.1 * i as f64 / 49.0).collect();
        let f = |x: f64| 0.01 + 0.2 * x - 3.0 * x * x + 40.0 * x * x * x;
        let y: Vec<f64> = x.iter().map(|&v| f(v)).collect();
        let c = fit_and_sample(&x, &y, 1.0, -0.04, 0.04, 11).unwrap();
        assert_eq!(c.kind, CurveKind::Cubic);
        assert!(c.residual_ss < 1e-25);
        assert_eq!(c.samples.len(), 11);
        for [xi, yi] in &c.samples {
            assert!((yi - f(*xi)).abs() < 1e-14, "{xi}: {yi} vs {}", f(*xi));
        }
        assert!((c.samples[0][0] + 0.04).abs() < 1e-15 && (c.samples[10][0] - 0.04).abs() < 1e-15);
    }

    #[test]
    fn parabola_arc_length_matches_the_closed_form() {
        // y = k x^2 on [-a, a]: L = a sqrt(1 + 4k^2a^2) + asinh(2ka) / (2k).
        let (k, a) = (5.0f64, 0.05f64);
        let exact = a * (1.0 + 4.0 * k * k * a * a).sqrt() + (2.0 * k * a).asinh() / (2.0 * k);
        let mut rng = crate::shapes::rng(2);
        let x: Vec<f64> = (0..5000).map(|_| rng.gen_range(-a..a)).collect();
        let y: Vec<f64> = x.iter().map(|v| k * v * v + rng.gen_range(-0.003..0.003)).collect();
        let c = fit_and_sample(&x, &y, 1.0, -a, a, 1000).unwrap();
        assert_eq!(c.kind, CurveKind::Cubic);
        let l = polyline_length(&c.samples);
        // 1000-point polyline + noisy fit: within 0.2 % of the exact length.
        assert!((l - exact).abs() < 2e-3 * exact, "L = {l}, exact {exact}");
    }

    #[test]
    fn small_budget_switches_to_a_smoothing_spline_meeting_it() {
        // A sine wave is not a cubic: with s below the cubic's residual the spline must be used
        // and its residual must equal s (to the bisection tolerance).
        let x: Vec<f64> = (0..400).map(|i| i as f64 / 399.0).collect();
        let mut rng = crate::shapes::rng(4);
        let y: Vec<f64> = x.iter().map(|v| (6.0 * v).sin() * 0.1 + rng.gen_range(-0.01..0.01)).collect();
        let s = 0.02;
        let c = fit_and_sample(&x, &y, s, 0.0, 1.0, 200).unwrap();
        let CurveKind::Smoothing { p } = c.kind else {
            panic!("expected the smoothing spline, got {:?}", c.kind)
        };
        assert!(p > 0.0 && p < 1.0);
        assert!((c.residual_ss - s).abs() < 1e-4 * s, "residual {} vs budget {s}", c.residual_ss);
        // The fitted curve follows the sine: max deviation well below its amplitude.
        for [xi, yi] in &c.samples {
            assert!((yi - (6.0 * xi).sin() * 0.1).abs() < 0.02, "at {xi}: {yi}");
        }
    }

    #[test]
    fn duplicate_x_values_are_merged_for_the_spline() {
        let mut x = Vec::new();
        let mut y = Vec::new();
        for i in 0..100 {
            let v = i as f64 / 99.0;
            for d in [-0.01, 0.01] {
                x.push(v);
                y.push((5.0 * v).sin() + d);
            }
        }
        // The within-group residual is 200 * 0.01^2 = 0.02; ask for a little more.
        let c = fit_and_sample(&x, &y, 0.03, 0.0, 1.0, 50).unwrap();
        assert!(matches!(c.kind, CurveKind::Smoothing { .. }));
        assert!((c.residual_ss - 0.03).abs() < 1e-5, "{}", c.residual_ss);
    }

    #[test]
    fn too_few_distinct_x_is_an_error_not_a_panic() {
        assert_eq!(
            fit_and_sample(&[1.0, 1.0, 2.0, 2.0, 3.0], &[0.0; 5], 1.0, 1.0, 3.0, 10),
            Err(CurveError::TooFewDistinct(3))
        );
        assert!(fit_and_sample(&[1.0; 10], &[0.0; 10], 1.0, 1.0, 1.0, 10).is_err());
        assert!(fit_and_sample(&[1.0, 2.0], &[0.0, 1.0], 1.0, 1.0, 2.0, 10).is_err());
        assert!(fit_and_sample(&[1.0, 2.0, 3.0, 4.0], &[0.0], 1.0, 1.0, 2.0, 10).is_err());
    }

    #[test]
    fn polyline_length_of_a_unit_square_path() {
        assert_eq!(polyline_length(&[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]), 3.0);
        assert_eq!(polyline_length(&[[0.0, 0.0]]), 0.0);
    }
}
