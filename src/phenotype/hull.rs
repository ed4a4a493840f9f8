//! Convex hull volume with Qhull (the `qhull` crate, which builds Qhull from source).
//!
//! The hull is triangulated (`Qt`), so every facet is a triangle; the volume is the sum of the
//! tetrahedra spanned by each facet and the centroid of the hull vertices (inside a convex
//! hull, so every tetrahedron counts positively whatever the facet orientation).

use qhull::Qh;

/// Why the hull volume could not be computed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum HullError {
    #[error("convex hull needs at least 4 points, found {0}")]
    TooFewPoints(usize),
    /// Qhull refused the input, typically because it is flat (coplanar or collinear).
    #[error("Qhull failed: {0}")]
    Qhull(String),
}

/// Volume of the convex hull of `points` (same unit as the points, cubed).
pub fn convex_hull_volume(points: &[[f64; 3]]) -> Result<f64, HullError> {
    if points.len() < 4 {
        return Err(HullError::TooFewPoints(points.len()));
    }
    // Centre the points: Qhull's roundoff estimates scale with the coordinates' magnitude.
    let n = points.len() as f64;
    let mut c = [0.0; 3];
    for p in points {
        for k in 0..3 {
            c[k] += p[k] / n;
        }
    }
    let centred: Vec<[f64; 3]> = points.iter().map(|p| [p[0] - c[0], p[1] - c[1], p[2] - c[2]]).collect();
    let qh = Qh::builder()
        .compute(true)
        .triangulate(true)
        .build_from_iter(centred.iter().map(|p| p.iter().copied()))
        .map_err(|e| HullError::Qhull(one_line(&e.to_string())))?;

    let mut tris: Vec<[[f64; 3]; 3]> = Vec::new();
    for facet in qh.facets() {
        let Some(vs) = facet.vertices() else { continue };
        let pts: Vec<[f64; 3]> = vs.iter().filter_map(|v| v.point().map(|p| [p[0], p[1], p[2]])).collect();
        if pts.len() == 3 {
            tris.push([pts[0], pts[1], pts[2]]);
        } else {
            return Err(HullError::Qhull(format!("facet with {} vertices after triangulation", pts.len())));
        }
    }
    if tris.is_empty() {
        return Err(HullError::Qhull("no facets".into()));
    }
    // Interior reference point: centroid of the distinct hull vertices.
    let mut inner = [0.0; 3];
    let mut count = 0.0;
    for v in qh.vertices() {
        if let Some(p) = v.point() {
            for k in 0..3 {
                inner[k] += p[k];
            }
            count += 1.0;
        }
    }
    if count == 0.0 {
        return Err(HullError::Qhull("no vertices".into()));
    }
    let o = [inner[0] / count, inner[1] / count, inner[2] / count];
    let vol: f64 = tris
        .iter()
        .map(|[a, b, d]| {
            let u = [a[0] - o[0], a[1] - o[1], a[2] - o[2]];
            let v = [b[0] - o[0], b[1] - o[1], b[2] - o[2]];
            let w = [d[0] - o[0], d[1] - o[1], d[2] - o[2]];
            let det = u[0] * (v[1] * w[2] - v[2] * w[1]) - u[1] * (v[0] * w[2] - v[2] * w[0])
                + u[2] * (v[0] * w[1] - v[1] * w[0]);
            det.abs() / 6.0
        })
        .sum();
    Ok(vol)
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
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
        assert!((v - 1.0).abs() < 1e-12, "{v}");
    }

    #[test]
    fn tetrahedron_far_from_the_origin() {
        // Coordinates of a plot frame (hundreds of metres) must not spoil the volume.
        let o = [412.0, -87.0, 501.0];
        let pts = [o, [o[0] + 0.02, o[1], o[2]], [o[0], o[1] + 0.03, o[2]], [o[0], o[1], o[2] + 0.04]];
        let v = convex_hull_volume(&pts).unwrap();
        let exact = 0.02 * 0.03 * 0.04 / 6.0;
        assert!((v - exact).abs() < 1e-9 * exact.max(1e-12) + 1e-15, "{v} vs {exact}");
    }

    #[test]
    fn flat_inputs_are_errors_not_panics() {
        assert_eq!(convex_hull_volume(&[[0.0; 3]; 3]), Err(HullError::TooFewPoints(3)));
        let planar: Vec<[f64; 3]> = (0..50).map(|i| [(i % 7) as f64, (i / 7) as f64, 0.0]).collect();
        assert!(matches!(convex_hull_volume(&planar), Err(HullError::Qhull(_))));
        let line: Vec<[f64; 3]> = (0..20).map(|i| [i as f64, 2.0 * i as f64, 0.0]).collect();
        assert!(matches!(convex_hull_volume(&line), Err(HullError::Qhull(_))));
        assert!(matches!(convex_hull_volume(&[[1.0, 2.0, 3.0]; 10]), Err(HullError::Qhull(_))));
    }
}
