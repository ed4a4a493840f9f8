//! Statistics used by phenotyping: descriptive statistics, numpy-style percentiles, one-way
//! ANOVA, Pearson correlation with its p-value, MAE and MAPE.
//!
//! p-values use the regularised incomplete beta function of `statrs` directly (the F and
//! Student-t tails written as beta integrals), which keeps small p-values accurate.

use serde::{Deserialize, Serialize};
use statrs::function::beta::beta_reg;

use super::{PhenotypeError, Result};

/// Arithmetic mean; `None` for an empty slice.
pub fn mean(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        None
    } else {
        Some(v.iter().sum::<f64>() / v.len() as f64)
    }
}

/// Sample standard deviation (n - 1 in the denominator); `None` for fewer than 2 values.
pub fn sample_sd(v: &[f64]) -> Option<f64> {
    if v.len() < 2 {
        return None;
    }
    let m = mean(v)?;
    let ss: f64 = v.iter().map(|x| (x - m) * (x - m)).sum();
    Some((ss / (v.len() - 1) as f64).sqrt())
}

/// Median (mean of the two middle values for even counts); `None` for an empty slice.
pub fn median(v: &[f64]) -> Option<f64> {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    percentile_sorted(&s, 50.0)
}

/// Percentile `q` (0..=100) of ascending `sorted` values with linear interpolation between
/// closest ranks (numpy's default `linear` method); `None` for an empty slice.
pub fn percentile_sorted(sorted: &[f64], q: f64) -> Option<f64> {
    let n = sorted.len();
    if n == 0 {
        return None;
    }
    let pos = (q.clamp(0.0, 100.0) / 100.0) * (n - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(n - 1);
    let frac = pos - lo as f64;
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * frac)
}

/// Percentile `q` of unsorted values (see [`percentile_sorted`]).
pub fn percentile(v: &[f64], q: f64) -> Option<f64> {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    percentile_sorted(&s, q)
}

/// Result of a one-way analysis of variance.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Anova {
    /// F statistic: mean square between groups / mean square within groups.
    #[serde(rename = "F")]
    pub f: f64,
    /// Upper-tail probability of F under the null hypothesis (equal group means).
    pub p: f64,
    /// Degrees of freedom between groups (k - 1).
    pub df_between: usize,
    /// Degrees of freedom within groups (N - k).
    pub df_within: usize,
}

/// One-way ANOVA of `groups` (empty groups are ignored).
///
/// Errors when fewer than 2 non-empty groups remain or when there are no within-group degrees
/// of freedom (N <= k). When every group is constant but the means differ, F is infinite and
/// p = 0; when all values are equal, F is NaN and p is NaN.
pub fn one_way_anova(groups: &[Vec<f64>]) -> Result<Anova> {
    let groups: Vec<&Vec<f64>> = groups.iter().filter(|g| !g.is_empty()).collect();
    let k = groups.len();
    let n: usize = groups.iter().map(|g| g.len()).sum();
    if k < 2 {
        return Err(PhenotypeError::InvalidInput(format!(
            "ANOVA needs at least 2 non-empty groups, found {k}"
        )));
    }
    if n <= k {
        return Err(PhenotypeError::InvalidInput(format!(
            "ANOVA needs more values than groups, found {n} values in {k} groups"
        )));
    }
    if let Some(x) = groups.iter().flat_map(|g| g.iter()).find(|x| !x.is_finite()) {
        return Err(PhenotypeError::InvalidInput(format!("ANOVA values must be finite, found {x}")));
    }
    let grand = groups.iter().flat_map(|g| g.iter()).sum::<f64>() / n as f64;
    let mut ssb = 0.0;
    let mut ssw = 0.0;
    for g in &groups {
        let m = g.iter().sum::<f64>() / g.len() as f64;
        ssb += g.len() as f64 * (m - grand) * (m - grand);
        ssw += g.iter().map(|x| (x - m) * (x - m)).sum::<f64>();
    }
    let (d1, d2) = ((k - 1) as f64, (n - k) as f64);
    let f = (ssb / d1) / (ssw / d2);
    let p = if f.is_nan() {
        f64::NAN
    } else if f.is_infinite() {
        0.0
    } else {
        // P(F > f) = I_{d2 / (d2 + d1 f)}(d2 / 2, d1 / 2).
        beta_reg(d2 / 2.0, d1 / 2.0, d2 / (d2 + d1 * f))
    };
    Ok(Anova { f, p, df_between: k - 1, df_within: n - k })
}

/// Pearson correlation and its two-sided p-value (t test with n - 2 degrees of freedom, as
/// `scipy.stats.pearsonr`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pearson {
    pub r: f64,
    pub p: f64,
    pub n: usize,
}

/// Pearson correlation of paired values. Errors on mismatched lengths, fewer than 3 pairs,
/// non-finite values, or a constant input (correlation undefined).
pub fn pearson(x: &[f64], y: &[f64]) -> Result<Pearson> {
    check_pairs(x, y, 3, "Pearson correlation")?;
    let n = x.len();
    let (mx, my) = (x.iter().sum::<f64>() / n as f64, y.iter().sum::<f64>() / n as f64);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx) * (a - mx);
        syy += (b - my) * (b - my);
    }
    if sxx == 0.0 || syy == 0.0 {
        return Err(PhenotypeError::InvalidInput(
            "Pearson correlation is undefined for a constant input".into(),
        ));
    }
    let r = (sxy / (sxx.sqrt() * syy.sqrt())).clamp(-1.0, 1.0);
    let df = (n - 2) as f64;
    let one_minus_r2 = (1.0 - r * r).max(0.0);
    // Two-sided P(|T| > |t|) with t^2 = df r^2 / (1 - r^2) equals I_{1 - r^2}(df / 2, 1 / 2).
    let p = if one_minus_r2 == 0.0 { 0.0 } else { beta_reg(df / 2.0, 0.5, one_minus_r2) };
    Ok(Pearson { r, p, n })
}

/// Mean absolute error of `estimate` against `reference`.
pub fn mae(estimate: &[f64], reference: &[f64]) -> Result<f64> {
    check_pairs(estimate, reference, 1, "MAE")?;
    Ok(estimate.iter().zip(reference).map(|(e, r)| (e - r).abs()).sum::<f64>() / estimate.len() as f64)
}

/// Mean absolute percentage error, in percent: mean of |estimate - reference| / |reference|.
/// Pairs whose reference is 0 are left out; errors when none remain.
pub fn mape(estimate: &[f64], reference: &[f64]) -> Result<f64> {
    check_pairs(estimate, reference, 1, "MAPE")?;
    let terms: Vec<f64> = estimate
        .iter()
        .zip(reference)
        .filter(|(_, r)| **r != 0.0)
        .map(|(e, r)| ((e - r) / r).abs())
        .collect();
    if terms.is_empty() {
        return Err(PhenotypeError::InvalidInput("MAPE needs at least one non-zero reference value".into()));
    }
    Ok(100.0 * terms.iter().sum::<f64>() / terms.len() as f64)
}

fn check_pairs(a: &[f64], b: &[f64], min: usize, what: &str) -> Result<()> {
    if a.len() != b.len() {
        return Err(PhenotypeError::InvalidInput(format!(
            "{what} needs paired values, found {} and {}",
            a.len(),
            b.len()
        )));
    }
    if a.len() < min {
        return Err(PhenotypeError::InvalidInput(format!(
            "{what} needs at least {min} pairs, found {}",
            a.len()
        )));
    }
    if let Some(v) = a.iter().chain(b).find(|v| !v.is_finite()) {
        return Err(PhenotypeError::InvalidInput(format!("{what} values must be finite, found {v}")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * b.abs().max(1e-300)
    }

    #[test]
    fn descriptive_statistics_of_a_small_sample() {
        let v = [2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0];
        assert_eq!(mean(&v), Some(5.0));
        // Sum of squares 32 over n - 1 = 7.
        assert!(close(sample_sd(&v).unwrap(), (32.0f64 / 7.0).sqrt(), 1e-15));
        assert_eq!(median(&v), Some(4.5));
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(mean(&[]), None);
        assert_eq!(sample_sd(&[1.0]), None);
    }

    #[test]
    fn percentile_matches_numpy_linear() {
        // numpy.percentile([1, 2, 3, 4, 10], q) for q = 0, 10, 50, 99, 100.
        let s = [1.0, 2.0, 3.0, 4.0, 10.0];
        for (q, want) in [(0.0, 1.0), (10.0, 1.4), (50.0, 3.0), (99.0, 9.76), (100.0, 10.0)] {
            assert!(close(percentile_sorted(&s, q).unwrap(), want, 1e-12), "q={q}");
        }
        assert_eq!(percentile(&[5.0, 1.0], 50.0), Some(3.0));
    }

    #[test]
    fn anova_of_a_textbook_example() {
        // Three groups; by hand: grand mean 5, SSB = 5*(3-5)^2 + 5*(5-5)^2 + 5*(7-5)^2 = 40,
        // SSW = 10 + 10 + 10 = 30 (each group has deviations -2,-1,0,1,2), df = (2, 12),
        // F = (40 / 2) / (30 / 12) = 8. p = P(F(2, 12) > 8) = (1 + 2*8/12)^(-6) for d1 = 2.
        let g =
            vec![vec![1.0, 2.0, 3.0, 4.0, 5.0], vec![3.0, 4.0, 5.0, 6.0, 7.0], vec![5.0, 6.0, 7.0, 8.0, 9.0]];
        let a = one_way_anova(&g).unwrap();
        assert_eq!((a.df_between, a.df_within), (2, 12));
        assert!(close(a.f, 8.0, 1e-12), "F = {}", a.f);
        let p_exact = (1.0f64 + 2.0 * 8.0 / 12.0).powf(-6.0);
        assert!(close(a.p, p_exact, 1e-9), "p = {} want {p_exact}", a.p);
        assert!(close(a.p, 0.006_196_397_759_436_967_5, 1e-9), "p = {} (scipy f_oneway)", a.p);
        // Same ANOVA, with an empty group that must be ignored.
        let mut g2 = g.clone();
        g2.push(vec![]);
        assert_eq!(one_way_anova(&g2).unwrap(), a);
    }

    #[test]
    fn anova_against_scipy_f_oneway() {
        // scipy.stats.f_oneway([6, 8, 4, 5, 3, 4], [8, 12, 9, 11, 6, 8], [13, 9, 11, 8, 7, 12])
        // -> F = 9.264705882352942, p = 0.0023987773293929083 (hand check: SSB = 84,
        // SSW = 68, df = (2, 15), F = 42 / (68 / 15)).
        let g = vec![
            vec![6.0, 8.0, 4.0, 5.0, 3.0, 4.0],
            vec![8.0, 12.0, 9.0, 11.0, 6.0, 8.0],
            vec![13.0, 9.0, 11.0, 8.0, 7.0, 12.0],
        ];
        let a = one_way_anova(&g).unwrap();
        assert!(close(a.f, 42.0 / (68.0 / 15.0), 1e-12), "F = {}", a.f);
        assert!(close(a.p, 0.002_398_777_329_392_908_3, 1e-7), "p = {}", a.p);
    }

    #[test]
    fn anova_rejects_too_little_data() {
        assert!(one_way_anova(&[vec![1.0, 2.0]]).is_err());
        assert!(one_way_anova(&[vec![1.0], vec![2.0]]).is_err());
        assert!(one_way_anova(&[vec![1.0, f64::NAN], vec![2.0, 3.0]]).is_err());
        let a = one_way_anova(&[vec![1.0, 1.0], vec![2.0, 2.0]]).unwrap();
        assert!(a.f.is_infinite() && a.p == 0.0);
    }

    #[test]
    fn pearson_against_hand_computed_values() {
        // x = 1..5, y = [2, 4, 5, 4, 5]: sxy = 6, sxx = 10, syy = 6, r = 6 / sqrt(60).
        // scipy.stats.pearsonr gives r = 0.7745966692414835, p = 0.1240270626575546.
        let x = [1.0, 2.0, 3.0, 4.0, 5.0];
        let y = [2.0, 4.0, 5.0, 4.0, 5.0];
        let p = pearson(&x, &y).unwrap();
        let r = 6.0 / 60f64.sqrt();
        assert!(close(p.r, r, 1e-14), "r = {}", p.r);
        // For df = 3 the t-distribution tail has a closed form:
        // P(|T| > t) = 1 - (2/pi) (atan(t/sqrt3) + sqrt3 t / (3 + t^2)).
        let t = r * (3.0 / (1.0 - r * r)).sqrt();
        let s3 = 3f64.sqrt();
        let p_exact = 1.0 - 2.0 / std::f64::consts::PI * ((t / s3).atan() + s3 * t / (3.0 + t * t));
        assert!(close(p.p, p_exact, 1e-9), "p = {} want {p_exact}", p.p);
        assert!(close(p.p, 0.124_027_062_657_554_6, 1e-9), "p = {}", p.p);
        assert_eq!(p.n, 5);
        // Perfect (anti-)correlation: r = -1 and p = 0 up to rounding.
        let q = pearson(&x, &[5.0, 4.0, 3.0, 2.0, 1.0]).unwrap();
        assert!((q.r + 1.0).abs() < 1e-12 && q.p < 1e-12, "{q:?}");
    }

    #[test]
    fn pearson_rejects_bad_input() {
        assert!(pearson(&[1.0, 2.0], &[1.0, 2.0]).is_err());
        assert!(pearson(&[1.0, 2.0, 3.0], &[1.0, 2.0]).is_err());
        assert!(pearson(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]).is_err());
        assert!(pearson(&[1.0, f64::INFINITY, 3.0], &[1.0, 2.0, 3.0]).is_err());
    }

    #[test]
    fn mae_and_mape_by_hand() {
        let est = [1.1, 1.8, 3.3];
        let refv = [1.0, 2.0, 3.0];
        assert!(close(mae(&est, &refv).unwrap(), (0.1 + 0.2 + 0.3) / 3.0, 1e-12));
        assert!(close(mape(&est, &refv).unwrap(), 10.0, 1e-12));
        // A zero reference is left out of MAPE.
        assert!(close(mape(&[1.0, 5.0], &[0.0, 4.0]).unwrap(), 25.0, 1e-12));
        assert!(mape(&[1.0], &[0.0]).is_err());
        assert!(mae(&[], &[]).is_err());
    }
}
