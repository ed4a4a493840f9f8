//! Plant organ geometry: bent head spines, closed spindle-shaped head meshes around a spine,
//! tubes (stems, awns) and folded leaf blades. Pure geometry; no randomness lives here.

use nalgebra::{Rotation3, Unit, Vector3};

use super::mesh::TriMesh;

/// The centre line of a wheat head from its base (top of the stem) to its tip, metres.
#[derive(Clone, Debug, PartialEq)]
pub struct Spine {
    pub points: Vec<Vector3<f64>>,
}

impl Spine {
    /// A spine of arc length `length` starting at `base` in direction `dir`, bending about
    /// `axis` (perpendicular to `dir`) so that the tangent has turned by
    /// `bend * (s / length)^exponent` radians at arc length `s`. `exponent = 1` gives a circular
    /// arc; larger exponents bend more towards the tip. Segments are of equal length, so the
    /// polyline's arc length is `length` up to rounding.
    pub fn bent(
        base: Vector3<f64>,
        dir: Vector3<f64>,
        axis: Vector3<f64>,
        length: f64,
        bend: f64,
        exponent: f64,
        n_points: usize,
    ) -> Spine {
        let n = n_points.max(2);
        let h = length / (n - 1) as f64;
        let dir = dir.normalize();
        let axis = Unit::new_normalize(axis);
        let mut points = Vec::with_capacity(n);
        let mut p = base;
        points.push(p);
        for i in 0..n - 1 {
            let s = (i as f64 + 0.5) * h;
            let angle = bend * (s / length).powf(exponent);
            let d = Rotation3::from_axis_angle(&axis, angle) * dir;
            p += d * h;
            points.push(p);
        }
        Spine { points }
    }

    /// Arc length of the polyline.
    pub fn arc_length(&self) -> f64 {
        self.points.windows(2).map(|w| (w[1] - w[0]).norm()).sum()
    }

    /// Tip minus base.
    pub fn chord_vector(&self) -> Vector3<f64> {
        match (self.points.first(), self.points.last()) {
            (Some(a), Some(b)) => b - a,
            _ => Vector3::zeros(),
        }
    }

    /// Arc length / chord (>= 1); 1 for a degenerate spine.
    pub fn curvature(&self) -> f64 {
        let chord = self.chord_vector().norm();
        if chord > 0.0 {
            self.arc_length() / chord
        } else {
            1.0
        }
    }

    /// Angle between the chord and the vertical in degrees, in `[0, 90]` (the chord's sign is
    /// ignored, as for a principal axis).
    pub fn inclination_deg(&self) -> f64 {
        let c = self.chord_vector();
        let n = c.norm();
        if n == 0.0 {
            return 0.0;
        }
        (c.z.abs() / n).clamp(0.0, 1.0).acos().to_degrees()
    }

    /// Normalised arc-length parameter `t in [0, 1]` of every point.
    pub fn arc_params(&self) -> Vec<f64> {
        let mut acc = 0.0;
        let mut out = vec![0.0];
        for w in self.points.windows(2) {
            acc += (w[1] - w[0]).norm();
            out.push(acc);
        }
        let total = acc.max(f64::MIN_POSITIVE);
        out.iter_mut().for_each(|s| *s /= total);
        out
    }
}

/// A mesh with per-vertex texture coordinates (`u` along the organ, `v` around or across it).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OrganMesh {
    pub mesh: TriMesh,
    pub uv: Vec<[f32; 2]>,
}

/// Unit tangents of a polyline (central differences inside, one-sided at the ends).
fn tangents(points: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
    let n = points.len();
    (0..n)
        .map(|i| {
            let a = points[i.saturating_sub(1)];
            let b = points[(i + 1).min(n - 1)];
            let d = b - a;
            if d.norm() > 0.0 {
                d.normalize()
            } else {
                Vector3::z()
            }
        })
        .collect()
}

/// Rotation-minimising normals along a polyline (parallel transport of a first normal).
fn transported_normals(t: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
    let mut out = Vec::with_capacity(t.len());
    let Some(t0) = t.first() else { return out };
    let reference = if t0.z.abs() < 0.9 { Vector3::z() } else { Vector3::x() };
    let mut n = t0.cross(&reference).normalize();
    for ti in t {
        let projected = n - ti * ti.dot(&n);
        if projected.norm() > 1e-9 {
            n = projected.normalize();
        }
        out.push(n);
    }
    out
}

/// A closed spindle around `spine`: one ring of `segments` vertices at every interior spine
/// point, with radius `radius(t)` (`t` = normalised arc length), closed by apex vertices at the
/// two spine ends. Wound outward. Returns the mesh and the radius of every ring.
pub fn spindle(spine: &Spine, radius: impl Fn(f64) -> f64, segments: usize) -> (OrganMesh, Vec<f64>) {
    let seg = segments.max(3);
    let pts = &spine.points;
    let k = pts.len();
    let params = spine.arc_params();
    let tan = tangents(pts);
    let nor = transported_normals(&tan);
    let mut mesh = TriMesh::default();
    let mut uv = Vec::new();
    let mut radii = Vec::new();
    mesh.vertices.push(pts[0]);
    uv.push([0.0, 0.0]);
    for i in 1..k.saturating_sub(1) {
        let r = radius(params[i]).max(0.0);
        radii.push(r);
        let b = tan[i].cross(&nor[i]);
        for j in 0..seg {
            let phi = std::f64::consts::TAU * j as f64 / seg as f64;
            mesh.vertices.push(pts[i] + r * (phi.cos() * nor[i] + phi.sin() * b));
            uv.push([params[i] as f32, j as f32 / seg as f32]);
        }
    }
    mesh.vertices.push(pts[k - 1]);
    uv.push([1.0, 0.0]);
    let rings = radii.len() as u32;
    let seg = seg as u32;
    let tip = mesh.vertices.len() as u32 - 1;
    if rings == 0 {
        return (OrganMesh { mesh, uv }, radii);
    }
    let v = |ring: u32, j: u32| 1 + ring * seg + (j % seg);
    for j in 0..seg {
        mesh.triangles.push([0, v(0, j + 1), v(0, j)]);
    }
    for i in 0..rings - 1 {
        for j in 0..seg {
            let (a, b, c, d) = (v(i, j), v(i, j + 1), v(i + 1, j), v(i + 1, j + 1));
            mesh.triangles.push([a, b, d]);
            mesh.triangles.push([a, d, c]);
        }
    }
    for j in 0..seg {
        mesh.triangles.push([tip, v(rings - 1, j), v(rings - 1, j + 1)]);
    }
    (OrganMesh { mesh, uv }, radii)
}

/// A tube of `segments` sides along `line` with radius `radius(t)`; with `caps`, closed by flat
/// discs at both ends (then wound outward).
pub fn tube(line: &[Vector3<f64>], radius: impl Fn(f64) -> f64, segments: usize, caps: bool) -> OrganMesh {
    let seg = segments.max(3);
    let k = line.len();
    let mut out = OrganMesh::default();
    if k < 2 {
        return out;
    }
    let params = Spine { points: line.to_vec() }.arc_params();
    let tan = tangents(line);
    let nor = transported_normals(&tan);
    for i in 0..k {
        let r = radius(params[i]).max(0.0);
        let b = tan[i].cross(&nor[i]);
        for j in 0..seg {
            let phi = std::f64::consts::TAU * j as f64 / seg as f64;
            out.mesh.vertices.push(line[i] + r * (phi.cos() * nor[i] + phi.sin() * b));
            out.uv.push([params[i] as f32, j as f32 / seg as f32]);
        }
    }
    let seg = seg as u32;
    let v = |ring: u32, j: u32| ring * seg + (j % seg);
    for i in 0..k as u32 - 1 {
        for j in 0..seg {
            let (a, b, c, d) = (v(i, j), v(i, j + 1), v(i + 1, j), v(i + 1, j + 1));
            out.mesh.triangles.push([a, b, d]);
            out.mesh.triangles.push([a, d, c]);
        }
    }
    if caps {
        let start = out.mesh.vertices.len() as u32;
        out.mesh.vertices.push(line[0]);
        out.uv.push([0.0, 0.0]);
        out.mesh.vertices.push(line[k - 1]);
        out.uv.push([1.0, 0.0]);
        let last = k as u32 - 1;
        for j in 0..seg {
            out.mesh.triangles.push([start, v(0, j + 1), v(0, j)]);
            out.mesh.triangles.push([start + 1, v(last, j), v(last, j + 1)]);
        }
    }
    out
}

/// A leaf blade along `centre` with full widths `widths` (one per centre point), spread along
/// `lateral` (one unit vector per point, perpendicular to the centre line). The cross-section is
/// a shallow V: the midrib sits `fold * width` below the edges along the blade normal.
/// Single-layered (render double-sided); `u` runs along the blade, `v` across it (0..1).
pub fn leaf_blade(centre: &[Vector3<f64>], widths: &[f64], lateral: &[Vector3<f64>], fold: f64) -> OrganMesh {
    let k = centre.len().min(widths.len()).min(lateral.len());
    let mut out = OrganMesh::default();
    if k < 2 {
        return out;
    }
    let params = Spine { points: centre[..k].to_vec() }.arc_params();
    let tan = tangents(&centre[..k]);
    for i in 0..k {
        let half = 0.5 * widths[i];
        let up = tan[i].cross(&lateral[i]);
        let up = if up.norm() > 0.0 { up.normalize() } else { Vector3::z() };
        let u = params[i] as f32;
        out.mesh.vertices.push(centre[i] - lateral[i] * half);
        out.mesh.vertices.push(centre[i] - up * (fold * widths[i]));
        out.mesh.vertices.push(centre[i] + lateral[i] * half);
        out.uv.extend_from_slice(&[[u, 0.0], [u, 0.5], [u, 1.0]]);
    }
    for i in 0..k as u32 - 1 {
        let a = 3 * i;
        let b = 3 * (i + 1);
        for s in 0..2 {
            out.mesh.triangles.push([a + s, b + s, b + s + 1]);
            out.mesh.triangles.push([a + s, b + s + 1, a + s + 1]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn arc_length_of_sampled_circular_arc() {
        // Points on a circular arc of radius R spanning alpha: the inscribed polyline is shorter
        // than R*alpha by about R*alpha^3 / (24 (K-1)^2), i.e. < 1e-5 relative for K = 201.
        let (r, alpha, k) = (0.2, 1.2, 201);
        let points = (0..k)
            .map(|i| {
                let a = alpha * i as f64 / (k - 1) as f64;
                Vector3::new(r * a.sin(), 0.0, r * (1.0 - a.cos()))
            })
            .collect();
        let spine = Spine { points };
        let want = r * alpha;
        assert!(((spine.arc_length() - want) / want).abs() < 1e-5);
        let chord = 2.0 * r * (alpha / 2.0).sin();
        assert!((spine.curvature() - want / chord).abs() < 1e-4);
    }

    #[test]
    fn bent_spine_with_constant_bend_is_a_circular_arc() {
        let (len, bend) = (0.1, 0.8);
        let s = Spine::bent(Vector3::zeros(), Vector3::z(), Vector3::y(), len, bend, 1.0, 65);
        assert!((s.arc_length() - len).abs() < 1e-12);
        // Smooth arc of radius len/bend: chord 2 R sin(bend/2); the polyline approximates it to
        // O(h^2): within 1e-4 relative.
        let chord = 2.0 * len / bend * (bend / 2.0).sin();
        assert!(((s.chord_vector().norm() - chord) / chord).abs() < 1e-4);
        // Bending about +y turns +z towards +x; inclination of the chord is half the bend.
        assert!(s.points.last().unwrap().x > 0.0);
        assert!((s.inclination_deg() - (bend / 2.0).to_degrees()).abs() < 0.05);
    }

    #[test]
    fn straight_spine_has_unit_curvature_and_zero_inclination() {
        let s = Spine::bent(Vector3::zeros(), Vector3::z(), Vector3::x(), 0.08, 0.0, 1.0, 9);
        assert!((s.curvature() - 1.0).abs() < 1e-12);
        assert!(s.inclination_deg().abs() < 1e-9);
        let tilted =
            Spine::bent(Vector3::zeros(), Vector3::new(1.0, 0.0, 1.0), Vector3::y(), 0.08, 0.0, 1.0, 9);
        assert!((tilted.inclination_deg() - 45.0).abs() < 1e-9);
    }

    fn ellipsoid_profile(r: f64) -> impl Fn(f64) -> f64 {
        move |t: f64| r * (1.0 - (2.0 * t - 1.0).powi(2)).max(0.0).sqrt()
    }

    #[test]
    fn spindle_volume_matches_ellipsoid_of_revolution() {
        // Fine tessellation: the polygonal cross-section loses (2 pi / N)^2 / 6 = 1e-4 and the
        // piecewise-linear profile about 2e-4: within 0.1 %.
        let (len, r) = (0.1, 0.007);
        let spine = Spine::bent(Vector3::new(0.3, 0.2, 0.7), Vector3::z(), Vector3::x(), len, 0.0, 1.0, 801);
        let (m, radii) = spindle(&spine, ellipsoid_profile(r), 256);
        assert!(m.mesh.is_closed());
        let exact = 4.0 / 3.0 * PI * (len / 2.0) * r * r;
        let rel = (m.mesh.volume() - exact) / exact;
        assert!(rel.abs() < 1e-3, "relative volume error {rel}");
        let max_r = radii.iter().cloned().fold(0.0, f64::max);
        assert!((2.0 * max_r - 2.0 * r).abs() < 1e-6);
        assert_eq!(m.uv.len(), m.mesh.vertices.len());
    }

    #[test]
    fn bent_spindle_keeps_its_volume() {
        // Pappus: a tube of circular cross-sections normal to a planar spine whose bend radius
        // exceeds the tube radius has the volume of the straight one. Within 0.3 %.
        let (len, r) = (0.1, 0.007);
        let spine = Spine::bent(Vector3::zeros(), Vector3::z(), Vector3::x(), len, 1.0, 1.0, 801);
        let (m, _) = spindle(&spine, ellipsoid_profile(r), 256);
        assert!(m.mesh.is_closed());
        let exact = 4.0 / 3.0 * PI * (len / 2.0) * r * r;
        let rel = (m.mesh.volume() - exact) / exact;
        assert!(rel.abs() < 3e-3, "relative volume error {rel}");
    }

    #[test]
    fn capped_tube_is_closed_cylinder() {
        let line: Vec<_> = (0..5).map(|i| Vector3::new(0.0, 0.0, i as f64 * 0.25)).collect();
        let t = tube(&line, |_| 0.01, 64, true);
        assert!(t.mesh.is_closed());
        let exact = PI * 0.01f64.powi(2) * 1.0;
        let polygon = 64.0 / (2.0 * PI) * (2.0 * PI / 64.0).sin();
        assert!((t.mesh.volume() - exact * polygon).abs() / exact < 1e-9);
    }

    #[test]
    fn leaf_blade_spans_its_width() {
        let centre: Vec<_> = (0..4).map(|i| Vector3::new(i as f64 * 0.05, 0.0, 0.5)).collect();
        let widths = vec![0.01, 0.012, 0.01, 0.0];
        let lateral = vec![Vector3::y(); 4];
        let b = leaf_blade(&centre, &widths, &lateral, 0.1);
        assert_eq!(b.mesh.triangles.len(), 3 * 4);
        let (lo, hi) = b.mesh.bounds().unwrap();
        assert!((hi.y - lo.y - 0.012).abs() < 1e-12);
        assert!(b.mesh.area() > 0.0);
    }
}
