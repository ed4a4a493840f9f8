//! The `extent` trait method: length, width and volume read from the whole extent of a head's
//! cloud along a central curve, beside the reference method of [`traits`](super::traits).
//!
//! - Central curve: least-squares cubics y(x) and z(x) of the PC2 and PC3 coordinates over the
//!   PC1 coordinate (a 3D curve: a head bent out of its PC1-PC2 plane keeps its length).
//! - Length: arc length of the curve between the smallest and the largest PC1 coordinate of the
//!   cleaned cloud — tip to tip — then followed into the cloud *before* cleaning: cleaning's
//!   outlier removal drops the sparse points of a tapering tip, so at each end the curve is
//!   extended along its tangent over the raw points that lie within a tube of the end's
//!   half-width around it, as long as they run on without a gap wider than [`TIP_GAP_M`]. The
//!   reference samples between the 0.5 and 99.5 percentiles of the cleaned cloud, which cuts
//!   both tips (on the simulator's exact surfaces it reads 9 % short).
//! - Cross-sections: the cloud is cut into [`SLICES`] slices of equal PC1 extent; in each, the
//!   offsets from the curve have two principal directions, and the slice's extent along each is
//!   its `P99.5 - P0.5` (robust to a stray point). The major extent is the slice's diameter
//!   across the head, the minor one its thickness.
//! - Width: the largest major extent over the slices (the head's widest diameter, as a
//!   caliper across the head would read it). The reference's `2 x P99 |PC3|` is the thickness
//!   of the whole cloud, which a reconstruction that misses the head's unlit side halves.
//! - Volume: sum over slices of the ellipse area `pi/4 x major x minor` times the slice's arc
//!   length (the reference: convex hull, which bridges concavities and the space between blobs).
//! - Clouds whose extent along the cameras' view is not observed (the `hull` head cloud: a rig
//!   whose cameras all look within ~22° of nadir bounds a head's silhouette, not its
//!   thickness along the view) are read with the view axis ([`extent_with_tips_across`]):
//!   each section's width is its extent across the view, and the section is taken as round
//!   (area `pi/4 x width²`). That is an assumption about the unseen side, not a measurement of
//!   it: a head whose section has aspect `a:b` across/along the view gets volume `a/b` times
//!   its own.
//!
//! Nothing here is fitted to the simulator: every quantity is a geometric reading of the cloud.

use nalgebra::{DMatrix, DVector, Matrix2, SymmetricEigen};

use super::stats::percentile_sorted;
use super::traits::Degenerate;

/// Number of cross-section slices along the head.
pub const SLICES: usize = 24;
/// Samples of the central curve for the arc length.
pub const CURVE_SAMPLES: usize = 1000;
/// A slice with fewer points contributes no cross-section (too few to read an extent).
pub const MIN_SLICE_POINTS: usize = 8;
/// Percentiles of a slice's offsets that bound its extent.
pub const SLICE_PERCENTILES: [f64; 2] = [0.5, 99.5];

/// Largest gap between successive raw points along an end's tangent that the tip search
/// crosses, metres.
pub const TIP_GAP_M: f64 = 0.003;
/// The tube around an end's tangent: at least this radius, metres.
pub const TIP_MIN_RADIUS_M: f64 = 0.002;

/// What the extent method read from a cloud (metres).
#[derive(Clone, Debug, PartialEq)]
pub struct Extent {
    pub length_m: f64,
    pub chord_m: f64,
    pub width_m: f64,
    pub volume_m3: f64,
    /// (major, minor) extent of every slice, metres (0 for slices with too few points).
    pub slices: Vec<[f64; 2]>,
    /// How far the tip search extended the curve beyond the cleaned cloud at (low, high) end.
    pub tips_m: [f64; 2],
}

/// Least-squares cubic of `v` over `u` (u rescaled to [-1, 1] for conditioning); the
/// coefficients apply to the rescaled `t = (u - c) / h`.
fn cubic(u: &[f64], v: &[f64], c: f64, h: f64) -> Option<[f64; 4]> {
    let n = u.len();
    let a = DMatrix::from_fn(n, 4, |i, j| ((u[i] - c) / h).powi(j as i32));
    let b = DVector::from_column_slice(v);
    let svd = a.svd(true, true);
    let x = svd.solve(&b, 1e-12).ok()?;
    Some([x[0], x[1], x[2], x[3]])
}

fn eval(k: &[f64; 4], t: f64) -> f64 {
    k[0] + t * (k[1] + t * (k[2] + t * k[3]))
}

/// Reads length, width and volume of a cleaned cloud given in its principal frame
/// (`local[i] = [PC1, PC2, PC3]` coordinates).
pub fn extent(local: &[[f64; 3]]) -> Result<Extent, Degenerate> {
    extent_with_tips(local, None)
}

/// [`extent`], the length extended into `raw` (the cloud before cleaning, same frame).
pub fn extent_with_tips(local: &[[f64; 3]], raw: Option<&[[f64; 3]]>) -> Result<Extent, Degenerate> {
    extent_with_tips_across(local, raw, None)
}

/// A view axis whose trace in the slices' plane is shorter than this (the head points along
/// the view) leaves the sections to their principal extents.
pub const MIN_VIEW_TRACE: f64 = 0.3;

/// [`extent_with_tips`]; with `across` (a unit direction in the slices' (PC2, PC3) plane: the
/// one across the cameras' view) every section's width is its extent along `across` and the
/// section is taken as round, for clouds whose extent along the view is not observed.
pub fn extent_with_tips_across(
    local: &[[f64; 3]],
    raw: Option<&[[f64; 3]]>,
    across: Option<[f64; 2]>,
) -> Result<Extent, Degenerate> {
    let x: Vec<f64> = local.iter().map(|p| p[0]).collect();
    let (lo, hi) = x.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
    if !(hi > lo) {
        return Err(Degenerate::NoLength);
    }
    let (c, h) = (0.5 * (lo + hi), 0.5 * (hi - lo));
    let y: Vec<f64> = local.iter().map(|p| p[1]).collect();
    let z: Vec<f64> = local.iter().map(|p| p[2]).collect();
    let curve_err =
        || Degenerate::Curve { message: "the central curve's least-squares system is singular".into() };
    let ky = cubic(&x, &y, c, h).ok_or_else(curve_err)?;
    let kz = cubic(&x, &z, c, h).ok_or_else(curve_err)?;
    let at = |u: f64| {
        let t = (u - c) / h;
        [u, eval(&ky, t), eval(&kz, t)]
    };
    let dist = |a: [f64; 3], b: [f64; 3]| {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    let arc = |u0: f64, u1: f64, n: usize| {
        let mut s = 0.0;
        let mut prev = at(u0);
        for i in 1..=n {
            let p = at(u0 + (u1 - u0) * i as f64 / n as f64);
            s += dist(prev, p);
            prev = p;
        }
        s
    };
    let length = arc(lo, hi, CURVE_SAMPLES);
    let chord = dist(at(lo), at(hi));
    if !(length > 0.0 && chord > 0.0) {
        return Err(Degenerate::NoLength);
    }

    // Offsets from the curve, by slice.
    let mut by_slice: Vec<Vec<[f64; 2]>> = vec![Vec::new(); SLICES];
    for p in local {
        let k = (((p[0] - lo) / (hi - lo)) * SLICES as f64).floor().clamp(0.0, (SLICES - 1) as f64) as usize;
        let q = at(p[0]);
        by_slice[k].push([p[1] - q[1], p[2] - q[2]]);
    }
    let mut slices = Vec::with_capacity(SLICES);
    let mut volume = 0.0;
    let step = (hi - lo) / SLICES as f64;
    for (k, off) in by_slice.iter().enumerate() {
        let ext = match across {
            Some(a) => {
                let w = extent_along(off, a);
                [w, w]
            }
            None => slice_extent(off),
        };
        let u0 = lo + step * k as f64;
        volume += std::f64::consts::FRAC_PI_4 * ext[0] * ext[1] * arc(u0, u0 + step, 16);
        slices.push(ext);
    }
    let width = slices.iter().map(|s| s[0]).fold(0.0, f64::max);
    let mut tips_m = [0.0; 2];
    if let Some(raw) = raw {
        let first = slices.iter().find(|s| s[0] > 0.0).map_or(0.0, |s| s[0]);
        let last = slices.iter().rev().find(|s| s[0] > 0.0).map_or(0.0, |s| s[0]);
        for (k, (u, inward, half)) in [(lo, lo + 1e-3 * (hi - lo), first), (hi, hi - 1e-3 * (hi - lo), last)]
            .into_iter()
            .map(|(u, w, s)| (u, w, 0.5 * s))
            .enumerate()
        {
            let (e, w) = (at(u), at(inward));
            let d = [e[0] - w[0], e[1] - w[1], e[2] - w[2]];
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if n > 0.0 {
                let d = [d[0] / n, d[1] / n, d[2] / n];
                tips_m[k] = tip_run(raw, e, d, half.max(TIP_MIN_RADIUS_M), length);
            }
        }
    }
    let length = length + tips_m[0] + tips_m[1];
    let chord = chord + tips_m[0] + tips_m[1];
    Ok(Extent { length_m: length, chord_m: chord, width_m: width, volume_m3: volume, slices, tips_m })
}

/// How far the raw points run on beyond the end `e` along the outward unit tangent `d`: points
/// at axial distance `0 < s <= max_s` within `radius` of the tangent line, walked outward while
/// successive distances differ by at most [`TIP_GAP_M`].
fn tip_run(raw: &[[f64; 3]], e: [f64; 3], d: [f64; 3], radius: f64, max_s: f64) -> f64 {
    let mut s: Vec<f64> = raw
        .iter()
        .filter_map(|p| {
            let v = [p[0] - e[0], p[1] - e[1], p[2] - e[2]];
            let along = v[0] * d[0] + v[1] * d[1] + v[2] * d[2];
            let perp2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2] - along * along;
            (along > 0.0 && along <= max_s && perp2 <= radius * radius).then_some(along)
        })
        .collect();
    s.sort_by(f64::total_cmp);
    let mut reach = 0.0;
    for v in s {
        if v - reach > TIP_GAP_M {
            break;
        }
        reach = v;
    }
    reach
}

/// `P99.5 - P0.5` of the offsets along the unit direction `a` (0 with too few points).
fn extent_along(off: &[[f64; 2]], a: [f64; 2]) -> f64 {
    if off.len() < MIN_SLICE_POINTS {
        return 0.0;
    }
    let mut proj: Vec<f64> = off.iter().map(|p| p[0] * a[0] + p[1] * a[1]).collect();
    proj.sort_by(f64::total_cmp);
    let [lo, hi] = SLICE_PERCENTILES;
    match (percentile_sorted(&proj, lo), percentile_sorted(&proj, hi)) {
        (Some(l), Some(h)) => h - l,
        _ => 0.0,
    }
}

/// (major, minor) extent of one slice's offsets from the curve.
fn slice_extent(off: &[[f64; 2]]) -> [f64; 2] {
    if off.len() < MIN_SLICE_POINTS {
        return [0.0; 2];
    }
    let n = off.len() as f64;
    let m = off.iter().fold([0.0; 2], |a, p| [a[0] + p[0] / n, a[1] + p[1] / n]);
    let mut cov = Matrix2::zeros();
    for p in off {
        let d = nalgebra::Vector2::new(p[0] - m[0], p[1] - m[1]);
        cov += d * d.transpose();
    }
    let e = SymmetricEigen::new(cov / n);
    let mut ext = [0.0; 2];
    for (slot, j) in [0usize, 1].into_iter().enumerate() {
        let v = e.eigenvectors.column(j);
        let mut proj: Vec<f64> = off.iter().map(|p| p[0] * v[0] + p[1] * v[1]).collect();
        proj.sort_by(f64::total_cmp);
        let [a, b] = SLICE_PERCENTILES;
        ext[slot] = match (percentile_sorted(&proj, a), percentile_sorted(&proj, b)) {
            (Some(lo), Some(hi)) => hi - lo,
            _ => 0.0,
        };
    }
    if ext[1] > ext[0] {
        ext.swap(0, 1);
    }
    ext
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;
    use crate::traits::pca;
    use std::f64::consts::PI;

    fn local(pts: &[[f64; 3]]) -> Vec<[f64; 3]> {
        let pc = pca(pts);
        pts.iter().map(|p| pc.project(p)).collect()
    }

    /// A prolate ellipsoid's surface: length 2a, width 2b, volume 4/3 pi a b c — within the
    /// tolerances the slicing allows (24 slices, percentile extents).
    #[test]
    fn ellipsoid_surface_extent_is_true_to_size() {
        let (a, b, c) = (0.04, 0.006, 0.005);
        let mut rng = shapes::rng(3);
        let mut pts = shapes::ellipsoid_surface(&mut rng, 20000, [a, b, c], [0.0; 3]);
        shapes::rotate_translate(&mut pts, [0.0, 0.6, 0.8], 0.5, [3.2, 41.7, 0.55]);
        let e = extent(&local(&pts)).unwrap();
        // Length: tip to tip, within 1 %.
        assert!((e.length_m - 2.0 * a).abs() < 0.01 * 2.0 * a, "length {}", e.length_m);
        // Width: the widest diameter 2b, within 3 %.
        assert!((e.width_m - 2.0 * b).abs() < 0.03 * 2.0 * b, "width {}", e.width_m);
        // Volume: within 6 % (slices of a curved surface, percentile extents).
        let v = 4.0 / 3.0 * PI * a * b * c;
        assert!((e.volume_m3 - v).abs() < 0.06 * v, "volume {} vs {v}", e.volume_m3);
    }

    /// A head missing its unlit half (only points facing +z): the width across it is kept.
    /// A hull stretched along the view (here Z: a 8 x 1.2 x 3.2 cm ellipsoid, its thickness
    /// along the view 2.7 times its width): read across the view the width is the true 1.2 cm
    /// within 3 % and the volume that of the round section of it within 6 %, where the principal
    /// extents read the stretched 3.2 cm.
    #[test]
    fn read_across_the_view_a_stretched_hull_gives_the_observed_width_and_a_round_section() {
        use crate::params::TraitParams;
        let (a, b, c) = (0.04, 0.006, 0.016);
        let mut rng = shapes::rng(13);
        let pts = shapes::ellipsoid_surface(&mut rng, 20000, [a, b, c], [0.2, 0.3, 0.7]);
        let params = TraitParams { method: crate::params::TraitMethod::Extent, ..TraitParams::default() };
        let (free, _) = crate::traits::extract_traits(&pts, &params).unwrap();
        assert!(free.width_m > 0.9 * 2.0 * c, "{free:?}");
        let across = TraitParams { view_axis: Some([0.0, 0.0, -1.0]), ..params };
        let (t, _) = crate::traits::extract_traits(&pts, &across).unwrap();
        assert!((t.width_m - 2.0 * b).abs() < 0.03 * 2.0 * b, "{t:?}");
        let round = 4.0 / 3.0 * PI * a * b * b;
        assert!((t.volume_m3 / round - 1.0).abs() < 0.06, "{} vs {round}", t.volume_m3);
        assert!((t.length_m - 2.0 * a).abs() < 0.02 * 2.0 * a, "{t:?}");
    }

    #[test]
    fn half_shell_keeps_the_width_across() {
        let (a, b) = (0.04, 0.006);
        let mut rng = shapes::rng(5);
        let pts: Vec<[f64; 3]> = shapes::ellipsoid_surface(&mut rng, 20000, [a, b, b], [0.0; 3])
            .into_iter()
            .filter(|p| p[2] >= 0.0)
            .collect();
        let e = extent(&local(&pts)).unwrap();
        assert!((e.width_m - 2.0 * b).abs() < 0.03 * 2.0 * b, "width {}", e.width_m);
        assert!((e.length_m - 2.0 * a).abs() < 0.02 * 2.0 * a, "length {}", e.length_m);
    }

    /// Cleaning trimmed both tips: the tip search follows the curve into the raw cloud and
    /// reaches them, but not a stray point off the axis or beyond a gap.
    #[test]
    fn tips_trimmed_by_cleaning_are_reached_in_the_raw_cloud() {
        let (a, b) = (0.04, 0.006);
        let mut rng = shapes::rng(9);
        let mut raw = shapes::ellipsoid_surface(&mut rng, 20000, [a, b, b], [0.0; 3]);
        let cleaned: Vec<[f64; 3]> = raw.iter().copied().filter(|p| p[0].abs() < 0.85 * a).collect();
        // Strays: one off the axis beside a tip, one on the axis beyond a 1 cm gap.
        raw.push([0.9 * a, 3.0 * b, 0.0]);
        raw.push([a + 0.01, 0.0, 0.0]);
        let pc = pca(&cleaned);
        let local: Vec<[f64; 3]> = cleaned.iter().map(|p| pc.project(p)).collect();
        let raw_local: Vec<[f64; 3]> = raw.iter().map(|p| pc.project(p)).collect();
        let trimmed = extent(&local).unwrap();
        assert!(trimmed.length_m < 0.9 * 2.0 * a, "{}", trimmed.length_m);
        let e = extent_with_tips(&local, Some(&raw_local)).unwrap();
        assert!((e.length_m - 2.0 * a).abs() < 0.015 * 2.0 * a, "length {} tips {:?}", e.length_m, e.tips_m);
    }

    #[test]
    fn a_bent_head_keeps_its_arc_length() {
        // A pointed spindle bent along a circular arc (8 cm long, radius 10 cm: 0.8 rad), tilted.
        let (len, bend, r) = (0.08, 0.1, 0.006);
        let mut rng = shapes::rng(4);
        let mut pts = shapes::bent_spindle(&mut rng, 20000, len, bend, r);
        shapes::rotate_translate(&mut pts, [0.6, 0.0, 0.8], 0.7, [1.0, 2.0, 0.4]);
        let e = extent(&local(&pts)).unwrap();
        assert!((e.length_m - len).abs() < 0.015 * len, "length {} vs {len}", e.length_m);
        assert!((e.width_m - 2.0 * r).abs() < 0.03 * 2.0 * r, "width {}", e.width_m);
        assert!(e.length_m > e.chord_m);
    }
}
