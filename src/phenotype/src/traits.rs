//! Trait extraction from one head's point cloud: PCA, length, width, volume, curvature and
//! inclination (paper §3.5, reference `traits_extraction_functions.py`), and [`measure_head`],
//! which cleans a raw cloud first and turns degenerate clouds into a [`Degenerate`] reason.
//!
//! - PCA of the centred points (eigen-decomposition of the 3x3 covariance); PC1 >= PC2 >= PC3.
//! - Length: the curve y(x) of [`spline`](super::spline) through the points' (PC1, PC2)
//!   coordinates, sampled `spline_samples` times between the `length_percentiles` of PC1;
//!   length = polyline length. Curvature = length / chord (first to last sample).
//! - Width: 2 x the `width_percentile` of |PC3 coordinate| (distance to the PC1-PC2 plane).
//! - Volume: convex hull volume ([`hull`](super::hull)).
//! - Inclination: angle between PC1 and the vertical (Z), folded into 0..=90 degrees (a
//!   principal axis has no sign; the reference's arccos(PC1 . z) can exceed 90).

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use serde::{Deserialize, Serialize};

use super::clean::{clean, CleanStats};
use super::hull::convex_hull_volume;
use super::params::{TraitMethod, TraitParams};
use super::spline::{fit_and_sample, polyline_length, CurveKind};
use super::stats::percentile_sorted;
use super::{PhenotypeError, Result};

/// Relative spread below which a principal direction counts as flat: a cloud whose second
/// (third) principal standard deviation is below this fraction of the first is collinear
/// (planar).
pub const FLAT_RATIO: f64 = 1e-6;
/// Clouds whose first principal standard deviation is below this (metres) are one point.
pub const MIN_EXTENT_M: f64 = 1e-9;

/// The traits of one head, SI units.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeadTraits {
    /// Arc length of the central curve, metres.
    pub length_m: f64,
    /// 2 x robust max distance to the PC1-PC2 plane, metres.
    pub width_m: f64,
    /// Convex hull volume, cubic metres.
    pub volume_m3: f64,
    /// Length / chord (>= 1).
    pub curvature: f64,
    /// Angle between PC1 and the vertical, degrees, 0..=90.
    pub inclination_deg: f64,
}

/// Why a head has no traits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, thiserror::Error)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Degenerate {
    #[error("too few points {stage}: {n} (need at least 4)")]
    TooFewPoints { stage: String, n: usize },
    #[error("HDBSCAN labelled all {n} points noise")]
    AllNoise { n: usize },
    #[error("all points coincide (spread {spread_m:e} m)")]
    Coincident { spread_m: f64 },
    #[error("points are collinear (principal spreads {sd_m:?} m)")]
    Collinear { sd_m: [f64; 3] },
    #[error("points are planar (principal spreads {sd_m:?} m)")]
    Planar { sd_m: [f64; 3] },
    #[error("no length curve: {message}")]
    Curve { message: String },
    #[error("no extent along the main axis between the length percentiles")]
    NoLength,
    #[error("no convex hull: {message}")]
    Hull { message: String },
}

/// Principal axes of a cloud.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pca {
    pub mean: [f64; 3],
    /// Unit principal directions, by decreasing variance.
    pub axes: [[f64; 3]; 3],
    /// Standard deviations along `axes` (population, 1/n).
    pub sd: [f64; 3],
}

impl Pca {
    /// Coordinates of `p` in the principal frame.
    pub fn project(&self, p: &[f64; 3]) -> [f64; 3] {
        let d = [p[0] - self.mean[0], p[1] - self.mean[1], p[2] - self.mean[2]];
        let dot = |a: &[f64; 3]| a[0] * d[0] + a[1] * d[1] + a[2] * d[2];
        [dot(&self.axes[0]), dot(&self.axes[1]), dot(&self.axes[2])]
    }
}

/// PCA of `points` (at least 1 point).
pub fn pca(points: &[[f64; 3]]) -> Pca {
    let n = points.len().max(1) as f64;
    let mut mean = [0.0; 3];
    for p in points {
        for k in 0..3 {
            mean[k] += p[k] / n;
        }
    }
    let mut cov = Matrix3::<f64>::zeros();
    for p in points {
        let d = Vector3::new(p[0] - mean[0], p[1] - mean[1], p[2] - mean[2]);
        cov += d * d.transpose();
    }
    cov /= n;
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut axes = [[0.0; 3]; 3];
    let mut sd = [0.0; 3];
    for (slot, &i) in order.iter().enumerate() {
        let v = eig.eigenvectors.column(i);
        let norm = v.norm();
        axes[slot] = [v[0] / norm, v[1] / norm, v[2] / norm];
        sd[slot] = eig.eigenvalues[i].max(0.0).sqrt();
    }
    Pca { mean, axes, sd }
}

/// Extra results of trait extraction, for diagnostics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraitDetails {
    /// Which curve gave the length.
    pub curve: CurveKind,
    /// Principal standard deviations, metres.
    pub sd_m: [f64; 3],
}

/// Traits of an already cleaned cloud (metres). Degenerate clouds give the reason.
pub fn extract_traits(
    points: &[[f64; 3]],
    params: &TraitParams,
) -> Result<(HeadTraits, TraitDetails), Degenerate> {
    extract_traits_with_raw(points, None, params)
}

/// [`extract_traits`] with the head's cloud before cleaning (same frame): the `extent` method
/// follows the central curve into it to reach the tips that cleaning trimmed (see
/// [`extent`](super::extent)); the reference method ignores it.
pub fn extract_traits_with_raw(
    points: &[[f64; 3]],
    raw: Option<&[[f64; 3]]>,
    params: &TraitParams,
) -> Result<(HeadTraits, TraitDetails), Degenerate> {
    if points.len() < 4 {
        return Err(Degenerate::TooFewPoints { stage: "for trait extraction".into(), n: points.len() });
    }
    let pc = pca(points);
    let sd = pc.sd;
    if sd[0] < MIN_EXTENT_M {
        return Err(Degenerate::Coincident { spread_m: sd[0] });
    }
    if sd[1] < FLAT_RATIO * sd[0] {
        return Err(Degenerate::Collinear { sd_m: sd });
    }
    if sd[2] < FLAT_RATIO * sd[0] {
        return Err(Degenerate::Planar { sd_m: sd });
    }
    let local: Vec<[f64; 3]> = points.iter().map(|p| pc.project(p)).collect();
    let inclination = pc.axes[0][2].abs().clamp(0.0, 1.0).acos().to_degrees();
    if params.method == TraitMethod::Extent {
        let raw_local: Option<Vec<[f64; 3]>> = raw.map(|r| r.iter().map(|p| pc.project(p)).collect());
        let across = params.view_axis.and_then(|v| {
            // The view axis in the principal frame; the slices' offsets are in its (PC2, PC3)
            // plane, and the observed width runs perpendicular to the view's trace there.
            let (vy, vz) = (
                pc.axes[1].iter().zip(&v).map(|(a, b)| a * b).sum::<f64>(),
                pc.axes[2].iter().zip(&v).map(|(a, b)| a * b).sum::<f64>(),
            );
            let n = (vy * vy + vz * vz).sqrt();
            (n > super::extent::MIN_VIEW_TRACE).then(|| [-vz / n, vy / n])
        });
        let e = super::extent::extent_with_tips_across(&local, raw_local.as_deref(), across)?;
        let traits = HeadTraits {
            length_m: e.length_m,
            width_m: e.width_m,
            volume_m3: e.volume_m3,
            curvature: e.length_m / e.chord_m,
            inclination_deg: inclination,
        };
        return Ok((traits, TraitDetails { curve: CurveKind::Cubic, sd_m: sd }));
    }

    // Length and curvature.
    let x: Vec<f64> = local.iter().map(|p| p[0]).collect();
    let y: Vec<f64> = local.iter().map(|p| p[1]).collect();
    let mut xs = x.clone();
    xs.sort_by(f64::total_cmp);
    let [q_lo, q_hi] = params.length_percentiles;
    let (x_lo, x_hi) = match (percentile_sorted(&xs, q_lo), percentile_sorted(&xs, q_hi)) {
        (Some(a), Some(b)) => (a, b),
        _ => return Err(Degenerate::NoLength),
    };
    if x_hi <= x_lo {
        return Err(Degenerate::NoLength);
    }
    let curve = fit_and_sample(&x, &y, params.spline_s, x_lo, x_hi, params.spline_samples)
        .map_err(|e| Degenerate::Curve { message: e.to_string() })?;
    let length = polyline_length(&curve.samples);
    let (first, last) = (curve.samples[0], curve.samples[curve.samples.len() - 1]);
    let chord = ((last[0] - first[0]).powi(2) + (last[1] - first[1]).powi(2)).sqrt();
    if !(length > 0.0 && chord > 0.0) {
        return Err(Degenerate::NoLength);
    }

    // Width.
    let mut dz: Vec<f64> = local.iter().map(|p| p[2].abs()).collect();
    dz.sort_by(f64::total_cmp);
    let width = 2.0 * percentile_sorted(&dz, params.width_percentile).unwrap_or(0.0);

    // Volume (of the centred cloud, same as of the original).
    let volume = convex_hull_volume(&local).map_err(|e| Degenerate::Hull { message: e.to_string() })?;

    let traits = HeadTraits {
        length_m: length,
        width_m: width,
        volume_m3: volume,
        curvature: length / chord,
        inclination_deg: inclination,
    };
    Ok((traits, TraitDetails { curve: curve.kind, sd_m: sd }))
}

/// Everything measured on one head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeadMeasurement {
    /// Mean of the cleaned points (of all input points when cleaning left none), metres.
    pub centre: [f64; 3],
    /// Points the traits were computed from.
    pub n_points: usize,
    /// What cleaning did.
    pub clean: CleanStats,
    /// The traits; `None` when the head is degenerate.
    pub traits: Option<HeadTraits>,
    /// Diagnostics of trait extraction (with `traits`).
    pub details: Option<TraitDetails>,
    /// Why `traits` is `None`.
    pub degenerate: Option<Degenerate>,
}

impl HeadMeasurement {
    /// The reason string of a degenerate head.
    pub fn reason(&self) -> Option<String> {
        self.degenerate.as_ref().map(|d| d.to_string())
    }
}

/// Cleans a raw head cloud (metres) and extracts its traits.
///
/// Errors only on bad input (a NaN or infinite coordinate) or invalid parameters; a degenerate
/// head (fewer than 4 points, all noise, collinear or planar) gives a measurement with
/// `traits: None` and the reason in `degenerate`. `seed` drives the subsampling.
pub fn measure_head(points: &[[f64; 3]], params: &TraitParams, seed: u64) -> Result<HeadMeasurement> {
    params.check()?;
    if let Some((index, p)) = points.iter().enumerate().find(|(_, p)| p.iter().any(|v| !v.is_finite())) {
        return Err(PhenotypeError::NonFinitePoint { index, point: *p });
    }
    let mean_of = |pts: &[[f64; 3]]| {
        let n = pts.len().max(1) as f64;
        let mut m = [0.0; 3];
        for p in pts {
            for k in 0..3 {
                m[k] += p[k] / n;
            }
        }
        m
    };
    let input_mean = mean_of(points);
    let degenerate = |centre, n_points, clean, d| HeadMeasurement {
        centre,
        n_points,
        clean,
        traits: None,
        details: None,
        degenerate: Some(d),
    };
    if points.len() < 4 {
        let clean = CleanStats { n_input: points.len(), ..CleanStats::default() };
        let d = Degenerate::TooFewPoints { stage: "in the input".into(), n: points.len() };
        return Ok(degenerate(input_mean, points.len(), clean, d));
    }
    // Work relative to the input mean (plot coordinates can be hundreds of metres).
    let local: Vec<[f64; 3]> =
        points.iter().map(|p| [p[0] - input_mean[0], p[1] - input_mean[1], p[2] - input_mean[2]]).collect();
    let (cleaned, stats) = clean(&local, params, seed);
    let Some(cleaned) = cleaned else {
        let n = stats.n_subsampled;
        return Ok(degenerate(input_mean, 0, stats, Degenerate::AllNoise { n }));
    };
    let m = mean_of(&cleaned);
    let centre = [m[0] + input_mean[0], m[1] + input_mean[1], m[2] + input_mean[2]];
    if cleaned.len() < 4 {
        let d = Degenerate::TooFewPoints { stage: "after cleaning".into(), n: cleaned.len() };
        return Ok(degenerate(centre, cleaned.len(), stats, d));
    }
    match extract_traits_with_raw(&cleaned, Some(&local), params) {
        Ok((traits, details)) => Ok(HeadMeasurement {
            centre,
            n_points: cleaned.len(),
            clean: stats,
            traits: Some(traits),
            details: Some(details),
            degenerate: None,
        }),
        Err(d) => Ok(degenerate(centre, cleaned.len(), stats, d)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;
    use crate::stats::percentile;
    use std::f64::consts::PI;

    fn no_clean() -> TraitParams {
        TraitParams { hdbscan_enabled: false, sor_k: usize::MAX - 1, ..TraitParams::reference() }
    }

    #[test]
    fn ellipsoid_length_width_volume() {
        // A wheat-head-sized ellipsoid: semi-axes 4 cm, 6 mm, 5 mm, tilted and far from the origin.
        let (a, b, c) = (0.04, 0.006, 0.005);
        let mut rng = shapes::rng(11);
        let base = shapes::ellipsoid_surface(&mut rng, 5000, [a, b, c], [0.0; 3]);
        // Expected trimmed length and width from the sample in its own (known) frame.
        let xs: Vec<f64> = base.iter().map(|p| p[0]).collect();
        let exp_len = percentile(&xs, 99.5).unwrap() - percentile(&xs, 0.5).unwrap();
        let zs: Vec<f64> = base.iter().map(|p| p[2].abs()).collect();
        let exp_width = 2.0 * percentile(&zs, 99.0).unwrap();
        let mut pts = base.clone();
        shapes::rotate_translate(&mut pts, [0.0, 0.6, 0.8], 0.5, [3.2, 41.7, 0.55]);

        // Geometry alone (no cleaning): tight tolerances.
        let (t, _) = extract_traits(&pts, &no_clean()).unwrap();
        // Length: the percentile-trimmed extent along the long axis, to 0.5 %; by the trimming
        // never longer than the axis (2a), at most 5 % shorter for this shape.
        assert!((t.length_m - exp_len).abs() < 5e-3 * exp_len, "length {} vs {exp_len}", t.length_m);
        assert!(t.length_m < 2.0 * a && t.length_m > 0.95 * 2.0 * a, "length {}", t.length_m);
        // Width: 2 x P99 |PC3| of the sample, to 1 %; within 3 % below the smallest axis 2c.
        assert!((t.width_m - exp_width).abs() < 1e-2 * exp_width, "width {} vs {exp_width}", t.width_m);
        assert!(t.width_m <= 2.0 * c && t.width_m > 0.97 * 2.0 * c, "width {}", t.width_m);
        // Hull of 5000 surface samples: within 1.5 % below the solid's volume.
        let vol = 4.0 / 3.0 * PI * a * b * c;
        assert!(t.volume_m3 <= vol && t.volume_m3 > 0.985 * vol, "volume {} vs {vol}", t.volume_m3);
        // Symmetric shape: straight curve.
        assert!(t.curvature >= 1.0 && t.curvature < 1.002, "curvature {}", t.curvature);
        // PC1 is the x axis rotated by 0.5 rad about (0, 0.6, 0.8): z-component of R e_x.
        // Rodrigues with k = (0, 0.6, 0.8), v = e_x (k . v = 0): z = (k x v)_z sin = -0.6 sin 0.5.
        let ez = -0.6 * 0.5f64.sin();
        let incl = ez.abs().acos().to_degrees();
        assert!((t.inclination_deg - incl).abs() < 0.5, "inclination {} vs {incl}", t.inclination_deg);

        // The full chain: SOR (k = 200) sees one-sided neighbourhoods at the tips and trims
        // some of them, as the reference does: the length drops by at most 2.5 %, width and
        // volume by at most 1 %.
        let m = measure_head(&pts, &TraitParams::reference(), 0).unwrap();
        let f = m.traits.unwrap_or_else(|| panic!("degenerate: {:?}", m.degenerate));
        assert!(f.length_m <= t.length_m && f.length_m > 0.975 * t.length_m, "length {}", f.length_m);
        assert!((f.width_m - t.width_m).abs() < 0.01 * t.width_m, "width {}", f.width_m);
        assert!(f.volume_m3 <= t.volume_m3 && f.volume_m3 > 0.99 * t.volume_m3, "volume {}", f.volume_m3);
        assert!(m.clean.n_sor_removed > 0 && m.clean.n_sor_removed < 150, "{:?}", m.clean);
        // Centre: the ellipsoid centre, to 0.5 mm (tip trimming need not be symmetric).
        for (got, want) in m.centre.iter().zip([3.2, 41.7, 0.55]) {
            assert!((got - want).abs() < 5e-4, "centre {:?}", m.centre);
        }
        assert_eq!(m.n_points, m.clean.n_final);
    }

    #[test]
    fn bent_spindle_length_width() {
        // 10 cm spindle bent along a 15 cm radius arc (38 degrees of arc), max radius 5 mm.
        let (len, radius, r_max) = (0.10, 0.15, 0.005);
        let mut rng = shapes::rng(12);
        let base = shapes::bent_spindle(&mut rng, 5000, len, radius, r_max);
        let mut pts = base.clone();
        shapes::rotate_translate(&mut pts, [1.0, 0.0, 0.0], 0.3, [1.0, 2.0, 0.6]);
        let (t, _) = extract_traits(&pts, &no_clean()).unwrap();

        // Expected: arc length of the centre line between the chord-coordinate percentiles.
        let xs: Vec<f64> = base.iter().map(|p| p[0]).collect();
        let (x_lo, x_hi) = (percentile(&xs, 0.5).unwrap(), percentile(&xs, 99.5).unwrap());
        let exp_len = radius * ((x_hi / radius).asin() - (x_lo / radius).asin());
        assert!((t.length_m - exp_len).abs() < 1e-2 * exp_len, "length {} vs {exp_len}", t.length_m);
        // The percentile trimming of pointed tips: within 10 % below the true arc length.
        assert!(t.length_m < len && t.length_m > 0.90 * len, "length {}", t.length_m);
        // Curvature: arc / chord of a 38-degree arc is 1.018 (trimmed arc: slightly less).
        let half = len / 2.0 / radius;
        let full_curv = (2.0 * half) / (2.0 * half.sin());
        assert!(
            t.curvature > 1.01 && t.curvature <= full_curv,
            "curvature {} (full arc {full_curv})",
            t.curvature
        );
        // Width: out-of-plane spread 2 r(s) |sin(phi)|, P99 within 10 % below 2 r_max.
        assert!(t.width_m <= 2.0 * r_max && t.width_m > 0.9 * 2.0 * r_max, "width {}", t.width_m);
        // Inclination: chord along x, tilted about x: PC1 stays horizontal.
        assert!(t.inclination_deg > 89.0, "inclination {}", t.inclination_deg);

        // The full chain: SOR trims the pointed tips (one-sided, thin neighbourhoods), which
        // shortens the length by up to 8 % more -- a property of the reference method.
        let m = measure_head(&pts, &TraitParams::reference(), 0).unwrap();
        let f = m.traits.unwrap_or_else(|| panic!("degenerate: {:?}", m.degenerate));
        assert!(
            f.length_m <= t.length_m && f.length_m > 0.92 * t.length_m,
            "length {} vs {}",
            f.length_m,
            t.length_m
        );
        assert!((f.width_m - t.width_m).abs() < 0.01 * t.width_m, "width {}", f.width_m);
    }

    #[test]
    fn noise_and_outliers_are_removed_by_cleaning() {
        let (a, b, c) = (0.04, 0.006, 0.005);
        let mut rng = shapes::rng(13);
        let mut head = shapes::ellipsoid_surface(&mut rng, 4600, [a, b, c], [0.0; 3]);
        shapes::jitter(&mut rng, &mut head, 0.0003);
        // The same head without clutter, through the same chain (SOR trims the same tips).
        let clean_t = measure_head(&head, &TraitParams::reference(), 3).unwrap().traits.unwrap();
        // 300 points of uniform clutter in a 16 cm box and 100 far outliers 10-20 cm away.
        let clutter = shapes::uniform_box(&mut rng, 300, [0.08, 0.08, 0.08], [0.0; 3]);
        let far = shapes::shell(&mut rng, 100, 0.1, 0.2);
        let planted: Vec<[f64; 3]> = clutter.iter().chain(&far).copied().collect();
        let pts: Vec<[f64; 3]> = head.iter().chain(&planted).copied().collect();

        // Without cleaning the outliers ruin the volume.
        let dirty = extract_traits(&pts, &no_clean()).unwrap().0;
        assert!(dirty.volume_m3 > 10.0 * clean_t.volume_m3);

        // 5000 points: no subsampling, so cleaned points are exact copies of input points.
        let (cleaned, st) = clean(&pts, &TraitParams::reference(), 3);
        let cleaned = cleaned.unwrap();
        let survivors = cleaned.iter().filter(|p| planted.contains(p)).count();
        let head_removed = head.len() - cleaned.iter().filter(|p| head.contains(p)).count();
        assert_eq!(st.n_subsampled, 5000);
        assert!(survivors <= 3, "{survivors} of 400 planted points survive cleaning: {st:?}");
        assert!(head_removed <= 138, "{head_removed} of 4600 head points removed (3 % allowed)");
        assert!(st.n_subsampled - st.n_final >= 397, "{st:?}");

        let m = measure_head(&pts, &TraitParams::reference(), 3).unwrap();
        let t = m.traits.unwrap();
        assert_eq!(m.n_points, cleaned.len());
        for (got, want, what) in [
            (t.length_m, clean_t.length_m, "length"),
            (t.width_m, clean_t.width_m, "width"),
            (t.volume_m3, clean_t.volume_m3, "volume"),
        ] {
            assert!((got - want).abs() < 0.02 * want, "{what}: cleaned {got} vs clean cloud {want}");
        }
    }

    #[test]
    fn degenerate_inputs_give_reasons_not_panics() {
        let p = TraitParams::reference();
        let three = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        let m = measure_head(&three, &p, 0).unwrap();
        assert!(m.traits.is_none());
        assert!(matches!(m.degenerate, Some(Degenerate::TooFewPoints { n: 3, .. })), "{:?}", m.degenerate);
        assert!(m.reason().unwrap().contains("too few points"));
        assert!(measure_head(&[], &p, 0).unwrap().traits.is_none());

        let line: Vec<[f64; 3]> = (0..600).map(|i| [i as f64 * 1e-4, 2e-4 * i as f64, 0.5]).collect();
        let m = measure_head(&line, &no_clean(), 0).unwrap();
        assert!(matches!(m.degenerate, Some(Degenerate::Collinear { .. })), "{:?}", m.degenerate);

        let plane: Vec<[f64; 3]> =
            (0..900).map(|i| [(i % 30) as f64 * 1e-3, (i / 30) as f64 * 1e-3, 0.5]).collect();
        let m = measure_head(&plane, &no_clean(), 0).unwrap();
        assert!(matches!(m.degenerate, Some(Degenerate::Planar { .. })), "{:?}", m.degenerate);

        let same = vec![[0.1, 0.2, 0.3]; 50];
        let m = measure_head(&same, &no_clean(), 0).unwrap();
        assert!(matches!(m.degenerate, Some(Degenerate::Coincident { .. })), "{:?}", m.degenerate);
        // The same inputs through the full cleaning chain never panic either, nor do many
        // exact duplicates (k-d tree buckets, zero distances in HDBSCAN, MAD = 0 in SOR).
        let many_same = vec![[0.1, 0.2, 0.3]; 600];
        let mut two_spots = vec![[0.0, 0.0, 0.0]; 300];
        two_spots.extend(vec![[0.01, 0.0, 0.0]; 300]);
        for pts in [&line, &plane, &same, &many_same, &two_spots] {
            let m = measure_head(pts, &p, 0).unwrap();
            assert!(m.traits.is_none() && m.degenerate.is_some(), "{:?}", m.degenerate);
        }
    }

    #[test]
    fn all_noise_gives_a_reason() {
        // 200 scattered points: fewer than min_cluster_size and no dense core. With
        // allow_single_cluster, HDBSCAN keeps only points that join the root within epsilon:
        // none when they are 5 cm apart on average.
        let mut rng = shapes::rng(21);
        let pts = shapes::uniform_box(&mut rng, 200, [0.5, 0.5, 0.5], [0.0; 3]);
        let m = measure_head(&pts, &TraitParams::reference(), 0).unwrap();
        assert!(matches!(m.degenerate, Some(Degenerate::AllNoise { n: 200 })), "{:?}", m.degenerate);
        assert_eq!(m.reason().unwrap(), "HDBSCAN labelled all 200 points noise");
    }

    #[test]
    fn non_finite_points_are_errors() {
        let mut pts = vec![[0.0, 0.0, 0.0]; 10];
        pts[7] = [0.0, f64::NAN, 1.0];
        let err = measure_head(&pts, &TraitParams::reference(), 0).unwrap_err();
        assert!(matches!(err, PhenotypeError::NonFinitePoint { index: 7, .. }), "{err}");
        pts[7] = [f64::INFINITY, 0.0, 1.0];
        assert!(measure_head(&pts, &TraitParams::reference(), 0).is_err());
    }

    #[test]
    fn invalid_params_are_errors() {
        let p = TraitParams { width_percentile: 150.0, ..TraitParams::reference() };
        let err = measure_head(&[[0.0; 3]; 5], &p, 0).unwrap_err().to_string();
        assert!(err.contains("width_percentile"), "{err}");
    }

    #[test]
    fn measurement_is_deterministic_for_a_seed() {
        let mut rng = shapes::rng(30);
        let pts = shapes::ellipsoid_surface(&mut rng, 7000, [0.04, 0.006, 0.005], [0.0; 3]);
        let a = measure_head(&pts, &TraitParams::reference(), 5).unwrap();
        let b = measure_head(&pts, &TraitParams::reference(), 5).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.clean.n_subsampled, 5000);
    }

    #[test]
    fn simulated_heads_match_ground_truth() {
        // Dense area-weighted surface samples of the simulator's closed head meshes (the `tiny`
        // plot: 36 heads, 6 genotypes), 4000 per head as in the `plot` preset, through the whole
        // chain. Ground truth: spine arc length, largest ring diameter, enclosed mesh volume.
        use rayon::prelude::*;
        use wheat3dgs_sim::{Preset, Scene};
        let scene = Scene::generate(Preset::Tiny, 7);
        assert!(scene.heads.len() >= 30);
        let errs: Vec<[f64; 3]> = scene
            .heads
            .par_iter()
            .map(|h| {
                let pts: Vec<[f64; 3]> = h
                    .surface_samples(4000, 7)
                    .iter()
                    .map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])])
                    .collect();
                let m = measure_head(&pts, &TraitParams::reference(), u64::from(h.id)).unwrap();
                let t = m.traits.unwrap_or_else(|| panic!("head {}: {:?}", h.id, m.degenerate));
                [
                    (t.length_m - h.length_m) / h.length_m,
                    (t.width_m - h.width_m) / h.width_m,
                    (t.volume_m3 - h.volume_m3) / h.volume_m3,
                ]
            })
            .collect();
        let mape = |k: usize| 100.0 * errs.iter().map(|e| e[k].abs()).sum::<f64>() / errs.len() as f64;
        let (l, w, v) = (mape(0), mape(1), mape(2));
        // Observed (seed 7): L 7.7 %, W 1.6 %, V 1.0 %. Length is biased short by design of the
        // reference method: the curve spans the 0.5-99.5 percentiles of PC1 (-5 % on these
        // pointed heads) and the SOR filter (k = 200) trims tip points.
        assert!(l < 12.0, "length MAPE {l:.2} %");
        assert!(w < 3.0, "width MAPE {w:.2} %");
        assert!(v < 2.0, "volume MAPE {v:.2} %");
        let mean_signed_l = errs.iter().map(|e| e[0]).sum::<f64>() / errs.len() as f64;
        assert!(mean_signed_l < 0.0, "length bias is towards shorter heads");
    }
}
