//! Triangle meshes of the simulator and the exact geometry the ground truth is computed from:
//! enclosed volume (divergence theorem), surface area, solid centroid, closedness, area-weighted
//! surface sampling and point-to-mesh distance.

use nalgebra::Vector3;
use rand::Rng;

/// An indexed triangle mesh in world coordinates (metres). Triangles of closed meshes are wound
/// counter-clockwise seen from outside (outward normals), so [`TriMesh::volume`] is positive.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    pub vertices: Vec<Vector3<f64>>,
    pub triangles: Vec<[u32; 3]>,
}

impl TriMesh {
    /// The three corners of triangle `t`.
    pub fn corners(&self, t: usize) -> [Vector3<f64>; 3] {
        let [a, b, c] = self.triangles[t];
        [self.vertices[a as usize], self.vertices[b as usize], self.vertices[c as usize]]
    }

    /// Enclosed volume by the divergence theorem: `sum(v0 . (v1 x v2)) / 6`. Exact for a closed,
    /// consistently wound mesh (positive when wound outward); meaningless for open meshes.
    pub fn volume(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.corners(t);
                a.dot(&b.cross(&c))
            })
            .sum::<f64>()
            / 6.0
    }

    /// Centroid of the enclosed solid (volume-weighted centroids of the origin tetrahedra);
    /// `None` when the volume is (numerically) zero.
    pub fn solid_centroid(&self) -> Option<Vector3<f64>> {
        let mut acc = Vector3::zeros();
        let mut vol = 0.0;
        for t in 0..self.triangles.len() {
            let [a, b, c] = self.corners(t);
            let v = a.dot(&b.cross(&c)) / 6.0;
            acc += v * (a + b + c) / 4.0;
            vol += v;
        }
        (vol.abs() > 1e-18).then(|| acc / vol)
    }

    /// Total surface area.
    pub fn area(&self) -> f64 {
        (0..self.triangles.len()).map(|t| triangle_area(&self.corners(t))).sum()
    }

    /// Axis-aligned bounds `(min, max)`; `None` for an empty mesh.
    pub fn bounds(&self) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let first = *self.vertices.first()?;
        Some(self.vertices.iter().fold((first, first), |(lo, hi), v| (lo.inf(v), hi.sup(v))))
    }

    /// True when every undirected edge is used by exactly two triangles, once in each direction
    /// (closed, manifold, consistently oriented).
    pub fn is_closed(&self) -> bool {
        let mut edges: Vec<(u32, u32)> = Vec::with_capacity(self.triangles.len() * 3);
        for tri in &self.triangles {
            for k in 0..3 {
                edges.push((tri[k], tri[(k + 1) % 3]));
            }
        }
        edges.sort_unstable();
        // Every directed edge must be unique and have its reverse present.
        if edges.windows(2).any(|w| w[0] == w[1]) {
            return false;
        }
        edges.iter().all(|&(a, b)| edges.binary_search(&(b, a)).is_ok())
    }

    /// Area-weighted vertex normals (unit length; zero for isolated vertices).
    pub fn vertex_normals(&self) -> Vec<Vector3<f64>> {
        let mut n = vec![Vector3::zeros(); self.vertices.len()];
        for (t, tri) in self.triangles.iter().enumerate() {
            let [a, b, c] = self.corners(t);
            let fn_ = (b - a).cross(&(c - a)); // length = 2 * area
            for &i in tri {
                n[i as usize] += fn_;
            }
        }
        for v in &mut n {
            let l = v.norm();
            if l > 0.0 {
                *v /= l;
            }
        }
        n
    }

    /// `n` points distributed uniformly over the surface (area-weighted triangle choice, uniform
    /// within the triangle), in the order drawn from `rng`. Empty when the mesh has no area.
    pub fn sample_surface<R: Rng>(&self, n: usize, rng: &mut R) -> Vec<Vector3<f64>> {
        let mut cumulative = Vec::with_capacity(self.triangles.len());
        let mut total = 0.0;
        for t in 0..self.triangles.len() {
            total += triangle_area(&self.corners(t));
            cumulative.push(total);
        }
        if total <= 0.0 {
            return Vec::new();
        }
        (0..n)
            .map(|_| {
                let u: f64 = rng.gen::<f64>() * total;
                let t = cumulative.partition_point(|&c| c <= u).min(cumulative.len() - 1);
                let [a, b, c] = self.corners(t);
                let (r1, r2): (f64, f64) = (rng.gen(), rng.gen());
                let s = r1.sqrt();
                a * (1.0 - s) + b * (s * (1.0 - r2)) + c * (s * r2)
            })
            .collect()
    }

    /// Distance from `p` to the nearest point of the surface (brute force over triangles);
    /// infinite for a mesh without triangles.
    pub fn distance_to(&self, p: &Vector3<f64>) -> f64 {
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c] = self.corners(t);
                (closest_point_on_triangle(p, &a, &b, &c) - p).norm()
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// Appends `other`, re-indexing its triangles.
    pub fn append(&mut self, other: &TriMesh) {
        let base = self.vertices.len() as u32;
        self.vertices.extend_from_slice(&other.vertices);
        self.triangles.extend(other.triangles.iter().map(|t| [t[0] + base, t[1] + base, t[2] + base]));
    }
}

/// Area of a triangle.
pub fn triangle_area(c: &[Vector3<f64>; 3]) -> f64 {
    0.5 * (c[1] - c[0]).cross(&(c[2] - c[0])).norm()
}

/// Closest point to `p` on triangle `abc` (Ericson, Real-Time Collision Detection, 5.1.5).
pub fn closest_point_on_triangle(
    p: &Vector3<f64>,
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    c: &Vector3<f64>,
) -> Vector3<f64> {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(&ap);
    let d2 = ac.dot(&ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return *a;
    }
    let bp = p - b;
    let d3 = ab.dot(&bp);
    let d4 = ac.dot(&bp);
    if d3 >= 0.0 && d4 <= d3 {
        return *b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return a + ab * v;
    }
    let cp = p - c;
    let d5 = ab.dot(&cp);
    let d6 = ac.dot(&cp);
    if d6 >= 0.0 && d5 <= d6 {
        return *c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return a + ac * w;
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return b + (c - b) * w;
    }
    let denom = 1.0 / (va + vb + vc);
    let v = vb * denom;
    let w = vc * denom;
    a + ab * v + ac * w
}

/// A UV sphere of radius `r` around `centre` (`stacks` >= 2, `slices` >= 3), closed and wound
/// outward. Used by the renderer tests and as a reference shape.
pub fn uv_sphere(centre: Vector3<f64>, r: f64, stacks: u32, slices: u32) -> TriMesh {
    let stacks = stacks.max(2);
    let slices = slices.max(3);
    let mut vertices = vec![centre + Vector3::new(0.0, 0.0, r)];
    for i in 1..stacks {
        let theta = std::f64::consts::PI * i as f64 / stacks as f64;
        for j in 0..slices {
            let phi = std::f64::consts::TAU * j as f64 / slices as f64;
            vertices.push(
                centre + r * Vector3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()),
            );
        }
    }
    vertices.push(centre - Vector3::new(0.0, 0.0, r));
    let south = vertices.len() as u32 - 1;
    let ring = |i: u32, j: u32| 1 + (i - 1) * slices + (j % slices);
    let mut triangles = Vec::new();
    for j in 0..slices {
        triangles.push([0, ring(1, j), ring(1, j + 1)]);
    }
    for i in 1..stacks - 1 {
        for j in 0..slices {
            let (a, b, c, d) = (ring(i, j), ring(i, j + 1), ring(i + 1, j), ring(i + 1, j + 1));
            triangles.push([a, c, d]);
            triangles.push([a, d, b]);
        }
    }
    for j in 0..slices {
        triangles.push([south, ring(stacks - 1, j + 1), ring(stacks - 1, j)]);
    }
    TriMesh { vertices, triangles }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn unit_cube() -> TriMesh {
        let v = |x: f64, y: f64, z: f64| Vector3::new(x, y, z);
        let vertices = vec![
            v(0., 0., 0.),
            v(1., 0., 0.),
            v(1., 1., 0.),
            v(0., 1., 0.),
            v(0., 0., 1.),
            v(1., 0., 1.),
            v(1., 1., 1.),
            v(0., 1., 1.),
        ];
        let triangles = vec![
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ];
        TriMesh { vertices, triangles }
    }

    #[test]
    fn cube_volume_area_centroid_closed() {
        let m = unit_cube();
        assert!(m.is_closed());
        assert!((m.volume() - 1.0).abs() < 1e-12);
        assert!((m.area() - 6.0).abs() < 1e-12);
        let c = m.solid_centroid().unwrap();
        assert!((c - Vector3::new(0.5, 0.5, 0.5)).norm() < 1e-12);
    }

    #[test]
    fn open_mesh_is_not_closed() {
        let mut m = unit_cube();
        m.triangles.pop();
        assert!(!m.is_closed());
        // Flipping one triangle breaks the consistent orientation.
        let mut m = unit_cube();
        m.triangles[0].swap(1, 2);
        assert!(!m.is_closed());
    }

    #[test]
    fn sphere_volume_converges_to_analytic() {
        // Fine UV sphere: inscribed polyhedron, volume below 4/3 pi r^3 by < 0.1 %.
        let r = 0.05;
        let m = uv_sphere(Vector3::new(0.1, 0.2, 0.3), r, 200, 400);
        assert!(m.is_closed());
        let exact = 4.0 / 3.0 * std::f64::consts::PI * r.powi(3);
        let rel = (m.volume() - exact) / exact;
        assert!((-1e-3..=0.0).contains(&rel), "relative volume error {rel}");
    }

    #[test]
    fn surface_samples_lie_on_surface_and_are_seeded() {
        let m = uv_sphere(Vector3::zeros(), 1.0, 16, 32);
        let a = m.sample_surface(500, &mut ChaCha8Rng::seed_from_u64(3));
        let b = m.sample_surface(500, &mut ChaCha8Rng::seed_from_u64(3));
        assert_eq!(a, b);
        for p in &a {
            assert!(m.distance_to(p) < 1e-9);
        }
        // Area weighting: the upper half holds about half the samples (binomial sd ~ 2.2 %).
        let upper = a.iter().filter(|p| p.z > 0.0).count() as f64 / a.len() as f64;
        assert!((upper - 0.5).abs() < 0.08, "upper fraction {upper}");
    }

    #[test]
    fn closest_point_regions() {
        let (a, b, c) = (Vector3::zeros(), Vector3::x(), Vector3::y());
        let cases = [
            (Vector3::new(0.2, 0.2, 1.0), Vector3::new(0.2, 0.2, 0.0)),
            (Vector3::new(-1.0, -1.0, 0.0), a),
            (Vector3::new(2.0, -0.5, 0.0), b),
            (Vector3::new(0.5, -1.0, 0.0), Vector3::new(0.5, 0.0, 0.0)),
            (Vector3::new(1.0, 1.0, 0.0), Vector3::new(0.5, 0.5, 0.0)),
        ];
        for (p, want) in cases {
            assert!((closest_point_on_triangle(&p, &a, &b, &c) - want).norm() < 1e-12, "{p:?}");
        }
    }
}
