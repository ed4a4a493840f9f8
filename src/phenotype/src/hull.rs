//! Convex hull volume with the pure-Rust `quickhull` crate (robust predicates; no C toolchain
//! or libclang needed, unlike the `qhull` bindings, so `cargo run` works on a bare machine).
//!
//! The points are centred on their mean before the hull is built (the crate works in `f32`,
//! and centring keeps plot-frame offsets of hundreds of metres from eating the precision); the
//! volume is the sum of the signed tetrahedra spanned by each triangle and the centroid,
//! accumulated in `f64`. Relative error from the `f32` vertices is below 1e-5, far under the
//! measurement noise of a head.

use glam::Vec3A;
use quickhull::ConvexTriangleMesh;

/// Why the hull volume could not be computed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum HullError {
    #[error("convex hull needs at least 4 points, found {0}")]
    TooFewPoints(usize),
    /// The points span no volume (coplanar, collinear or coincident), or the hull failed.
    #[error("convex hull failed: {0}")]
    Flat(String),
}

/// Volume of the convex hull of `points` (same unit as the points, cubed).
pub fn convex_hull_volume(points: &[[f64; 3]]) -> Result<f64, HullError> {
    if points.len() < 4 {
        return Err(HullError::TooFewPoints(points.len()));
    }
    let n = points.len() as f64;
    let mut c = [0.0; 3];
    for p in points {
        for k in 0..3 {
            c[k] += p[k] / n;
        }
    }
    if points.iter().flatten().any(|v| !v.is_finite()) {
        return Err(HullError::Flat("non-finite coordinate".into()));
    }
    let centred: Vec<Vec3A> = points
        .iter()
        .map(|p| Vec3A::new((p[0] - c[0]) as f32, (p[1] - c[1]) as f32, (p[2] - c[2]) as f32))
        .collect();
    let mesh =
        ConvexTriangleMesh::try_from_points(&centred, None).map_err(|e| HullError::Flat(e.to_string()))?;
    let (vs, tris) = (mesh.vertices(), mesh.indices());
    if tris.len() < 4 {
        return Err(HullError::Flat(format!("the points span no volume ({} hull triangles)", tris.len())));
    }
    let extent = centred.iter().fold(0.0f64, |m, p| m.max(p.abs().max_element() as f64));
    let vol: f64 = tris
        .iter()
        .map(|t| {
            let [a, b, d] = t.map(|i| vs[i as usize].as_dvec3());
            a.dot(b.cross(d)) / 6.0
        })
        .sum::<f64>()
        .abs();
    // A flat cloud yields a sliver hull whose volume is pure roundoff.
    if vol <= 1e-9 * (2.0 * extent).powi(3) {
        return Err(HullError::Flat(format!("the points span no volume (hull volume {vol:e})")));
    }
    Ok(vol)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_cube_with_interior_points_has_volume_one() {
        let mut pts = Vec::new();
        for i in 0..8 {
            pts.push([(i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64]);
        }
        // Interior and face points must not change the hull.
        pts.push([0.5, 0.5, 0.5]);
        pts.push([0.2, 0.7, 0.1]);
        pts.push([0.5, 0.5, 0.0]);
        let v = convex_hull_volume(&pts).unwrap();
        assert!((v - 1.0).abs() < 1e-6, "{v}");
    }

    #[test]
    fn tetrahedron_far_from_the_origin() {
        // Coordinates of a plot frame (hundreds of metres) must not spoil the volume.
        let o = [412.0, -87.0, 501.0];
        let pts = [o, [o[0] + 0.02, o[1], o[2]], [o[0], o[1] + 0.03, o[2]], [o[0], o[1], o[2] + 0.04]];
        let v = convex_hull_volume(&pts).unwrap();
        let exact = 0.02 * 0.03 * 0.04 / 6.0;
        assert!((v - exact).abs() < 1e-5 * exact, "{v} vs {exact}");
    }

    #[test]
    fn flat_inputs_are_errors_not_panics() {
        assert_eq!(convex_hull_volume(&[[0.0; 3]; 3]), Err(HullError::TooFewPoints(3)));
        let planar: Vec<[f64; 3]> = (0..50).map(|i| [(i % 7) as f64, (i / 7) as f64, 0.0]).collect();
        assert!(matches!(convex_hull_volume(&planar), Err(HullError::Flat(_))));
        let line: Vec<[f64; 3]> = (0..20).map(|i| [i as f64, 2.0 * i as f64, 0.0]).collect();
        assert!(matches!(convex_hull_volume(&line), Err(HullError::Flat(_))));
        assert!(matches!(convex_hull_volume(&[[1.0, 2.0, 3.0]; 10]), Err(HullError::Flat(_))));
    }
}
