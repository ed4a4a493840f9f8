//! Rasterization core: projection with near-plane clipping, screen triangles with edge
//! functions and the top-left fill rule, tile binning, a per-tile multi-sample z-buffer, and
//! single-sample coverage counting (head silhouettes, shadow maps).
//!
//! Sample positions are fixed offsets inside each pixel; sample 0 is the pixel centre, so labels
//! and depth come from exactly the ray through `(i + 0.5, j + 0.5)`. Within a tile triangles are
//! processed in submission order and the depth test is strict, so ties go to the earlier
//! triangle whatever the thread schedule.

use std::ops::Range;

use nalgebra::Vector3;

use super::mesh::TriMesh;
use wheat3dgs_core::geometry::View;

/// Tile side in pixels.
pub(crate) const TILE: usize = 32;
/// Samples per pixel.
pub(crate) const N_SAMPLES: usize = 9;
/// Sample offsets within a pixel: the centre, then the 8-sample pattern of Direct3D 11 (in
/// sixteenths of a pixel around the centre).
pub(crate) const SAMPLES: [[f64; 2]; N_SAMPLES] = {
    const D3D8: [[i32; 2]; 8] = [[1, -3], [-1, 3], [5, 1], [-3, -5], [-5, 5], [-7, -1], [3, 7], [7, -7]];
    let mut out = [[0.5, 0.5]; N_SAMPLES];
    let mut i = 0;
    while i < 8 {
        out[i + 1] = [0.5 + D3D8[i][0] as f64 / 16.0, 0.5 + D3D8[i][1] as f64 / 16.0];
        i += 1;
    }
    out
};
/// Near clipping plane, metres in front of the camera.
pub(crate) const ZNEAR: f64 = 1e-3;
/// Screen coordinates are clamped to this magnitude so that near-plane vertices cannot overflow.
const SCREEN_LIMIT: f64 = 1e8;

/// A triangle in screen space, oriented so that its doubled area is positive.
#[derive(Clone, Copy, Debug)]
pub(crate) struct ScreenTri {
    /// Pixel coordinates of the corners.
    pub p: [[f64; 2]; 3],
    /// Per corner: `1 / z_camera` for perspective triangles, the depth itself for affine ones.
    pub w: [f64; 3],
    pub inv_area2: f64,
    /// Whether the edge opposite each corner owns samples exactly on it (top-left rule).
    pub top_left: [bool; 3],
    /// Source mesh and triangle index.
    pub mesh: u32,
    pub tri: u32,
    /// Corners 1 and 2 swapped relative to the source triangle.
    pub swapped: bool,
    /// Index into [`Projected::clip`] when the triangle was cut by the near plane.
    pub clip: u32,
    /// Pixel bounds `[x0, y0, x1, y1]` (inclusive) of the pixels it may cover, not clipped to
    /// the image.
    pub bbox: [i64; 4],
}

const NO_CLIP: u32 = u32::MAX;

#[inline]
fn edge(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
}

impl ScreenTri {
    /// Builds a screen triangle; `None` when degenerate. Also says whether corners 1 and 2 were
    /// swapped to make the area positive.
    fn new(mut p: [[f64; 2]; 3], mut w: [f64; 3], mesh: u32, tri: u32) -> Option<(Self, bool)> {
        for q in &mut p {
            q[0] = q[0].clamp(-SCREEN_LIMIT, SCREEN_LIMIT);
            q[1] = q[1].clamp(-SCREEN_LIMIT, SCREEN_LIMIT);
        }
        let mut area2 = edge(p[0], p[1], p[2]);
        let swapped = area2 < 0.0;
        if swapped {
            p.swap(1, 2);
            w.swap(1, 2);
            area2 = -area2;
        }
        if area2.is_nan() || area2 <= 1e-12 {
            return None;
        }
        let mut top_left = [false; 3];
        for (i, tl) in top_left.iter_mut().enumerate() {
            let a = p[(i + 1) % 3];
            let b = p[(i + 2) % 3];
            let nx = -(b[1] - a[1]);
            let ny = b[0] - a[0];
            *tl = nx > 0.0 || (nx == 0.0 && ny > 0.0);
        }
        let xs = [p[0][0], p[1][0], p[2][0]];
        let ys = [p[0][1], p[1][1], p[2][1]];
        let min = |v: [f64; 3]| v[0].min(v[1]).min(v[2]);
        let max = |v: [f64; 3]| v[0].max(v[1]).max(v[2]);
        let bbox =
            [min(xs).floor() as i64, min(ys).floor() as i64, max(xs).floor() as i64, max(ys).floor() as i64];
        Some((
            ScreenTri { p, w, inv_area2: 1.0 / area2, top_left, mesh, tri, swapped, clip: NO_CLIP, bbox },
            swapped,
        ))
    }

    /// An orthographic triangle: `d` is interpolated affinely (see [`ScreenTri::affine`]).
    pub fn orthographic(p: [[f64; 2]; 3], d: [f64; 3], mesh: u32, tri: u32) -> Option<Self> {
        Self::new(p, d, mesh, tri).map(|(t, _)| t)
    }

    /// Screen-space barycentric coordinates of `q` if it is inside (fill rule applied).
    #[inline]
    pub fn inside(&self, q: [f64; 2]) -> Option<[f64; 3]> {
        let mut l = [0.0; 3];
        for i in 0..3 {
            let e = edge(self.p[(i + 1) % 3], self.p[(i + 2) % 3], q);
            if e < 0.0 || (e == 0.0 && !self.top_left[i]) {
                return None;
            }
            l[i] = e * self.inv_area2;
        }
        Some(l)
    }

    /// Screen-space barycentric coordinates of `q` (no inside test).
    #[inline]
    pub fn bary(&self, q: [f64; 2]) -> [f64; 3] {
        let mut l = [0.0; 3];
        for (i, li) in l.iter_mut().enumerate() {
            *li = edge(self.p[(i + 1) % 3], self.p[(i + 2) % 3], q) * self.inv_area2;
        }
        l
    }

    /// Perspective depth (camera z) at screen barycentrics `l`.
    #[inline]
    pub fn depth(&self, l: &[f64; 3]) -> f64 {
        1.0 / (l[0] * self.w[0] + l[1] * self.w[1] + l[2] * self.w[2])
    }

    /// Affinely interpolated `w` (orthographic depth) at `l`.
    #[inline]
    pub fn affine(&self, l: &[f64; 3]) -> f64 {
        l[0] * self.w[0] + l[1] * self.w[1] + l[2] * self.w[2]
    }

    /// Barycentric coordinates in the source triangle of the point at screen barycentrics `l`
    /// (perspective-correct).
    pub fn source_bary(&self, l: &[f64; 3], clip: &[[[f64; 3]; 3]]) -> [f64; 3] {
        let q = [l[0] * self.w[0], l[1] * self.w[1], l[2] * self.w[2]];
        let s = q[0] + q[1] + q[2];
        let b = [q[0] / s, q[1] / s, q[2] / s];
        if let Some(m) = clip.get(self.clip as usize) {
            let mut out = [0.0; 3];
            for k in 0..3 {
                for j in 0..3 {
                    out[j] += b[k] * m[k][j];
                }
            }
            out
        } else if self.swapped {
            [b[0], b[2], b[1]]
        } else {
            b
        }
    }
}

/// The screen triangles of a list of meshes in one view.
#[derive(Debug, Default)]
pub(crate) struct Projected {
    pub tris: Vec<ScreenTri>,
    /// Source barycentrics of the corners of clipped triangles (rows in screen-corner order).
    pub clip: Vec<[[f64; 3]; 3]>,
    /// Range of `tris` belonging to each mesh.
    pub ranges: Vec<Range<usize>>,
}

/// Projects `meshes` into `view` (perspective, depth = camera z), clipping at [`ZNEAR`].
pub(crate) fn project(meshes: &[&TriMesh], view: &View) -> Projected {
    let k = &view.intrinsics;
    let pose = &view.pose;
    let mut out = Projected::default();
    for (mi, m) in meshes.iter().enumerate() {
        let start = out.tris.len();
        let cam: Vec<Vector3<f64>> = m.vertices.iter().map(|v| pose.world_to_cam(v)).collect();
        let to_screen = |c: &Vector3<f64>| [k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy];
        for (ti, t) in m.triangles.iter().enumerate() {
            let c = [cam[t[0] as usize], cam[t[1] as usize], cam[t[2] as usize]];
            let n_front = c.iter().filter(|v| v.z >= ZNEAR).count();
            if n_front == 3 {
                let p = [to_screen(&c[0]), to_screen(&c[1]), to_screen(&c[2])];
                if let Some((st, _)) =
                    ScreenTri::new(p, [1.0 / c[0].z, 1.0 / c[1].z, 1.0 / c[2].z], mi as u32, ti as u32)
                {
                    out.tris.push(st);
                }
            } else if n_front > 0 {
                for (pos, bary) in clip_near(&c) {
                    let p = [to_screen(&pos[0]), to_screen(&pos[1]), to_screen(&pos[2])];
                    let w = [1.0 / pos[0].z, 1.0 / pos[1].z, 1.0 / pos[2].z];
                    if let Some((mut st, swapped)) = ScreenTri::new(p, w, mi as u32, ti as u32) {
                        let mut rows = bary;
                        if swapped {
                            rows.swap(1, 2);
                        }
                        st.clip = out.clip.len() as u32;
                        out.clip.push(rows);
                        out.tris.push(st);
                    }
                }
            }
        }
        out.ranges.push(start..out.tris.len());
    }
    out
}

/// Clips a camera-space triangle against `z >= ZNEAR` (Sutherland-Hodgman) and fans the result;
/// each output triangle carries the source barycentrics of its corners.
fn clip_near(c: &[Vector3<f64>; 3]) -> Vec<([Vector3<f64>; 3], [[f64; 3]; 3])> {
    let unit = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let mut poly: Vec<(Vector3<f64>, [f64; 3])> = Vec::with_capacity(4);
    for i in 0..3 {
        let (a, ba) = (c[i], unit[i]);
        let (b, bb) = (c[(i + 1) % 3], unit[(i + 1) % 3]);
        let (ina, inb) = (a.z >= ZNEAR, b.z >= ZNEAR);
        if ina {
            poly.push((a, ba));
        }
        if ina != inb {
            let t = (ZNEAR - a.z) / (b.z - a.z);
            let p = a + (b - a) * t;
            let bary =
                [ba[0] + (bb[0] - ba[0]) * t, ba[1] + (bb[1] - ba[1]) * t, ba[2] + (bb[2] - ba[2]) * t];
            poly.push((Vector3::new(p.x, p.y, ZNEAR), bary));
        }
    }
    (1..poly.len().saturating_sub(1))
        .map(|k| ([poly[0].0, poly[k].0, poly[k + 1].0], [poly[0].1, poly[k].1, poly[k + 1].1]))
        .collect()
}

/// Triangles overlapping each tile, in submission order.
#[derive(Debug)]
pub(crate) struct Bins {
    pub tiles_x: usize,
    pub bins: Vec<Vec<u32>>,
}

/// Bins triangles (indices into `tris`) into [`TILE`]-sized tiles of a `width x height` image.
pub(crate) fn bin(
    tris: &[ScreenTri],
    indices: impl Iterator<Item = usize>,
    width: usize,
    height: usize,
) -> Bins {
    let tiles_x = width.div_ceil(TILE);
    let tiles_y = height.div_ceil(TILE);
    let mut bins = vec![Vec::new(); tiles_x * tiles_y];
    for i in indices {
        let b = tris[i].bbox;
        if b[2] < 0 || b[3] < 0 || b[0] >= width as i64 || b[1] >= height as i64 {
            continue;
        }
        let tx0 = b[0].max(0) as usize / TILE;
        let ty0 = b[1].max(0) as usize / TILE;
        let tx1 = (b[2] as usize).min(width - 1) / TILE;
        let ty1 = (b[3] as usize).min(height - 1) / TILE;
        for ty in ty0..=ty1 {
            for tx in tx0..=tx1 {
                bins[ty * tiles_x + tx].push(i as u32);
            }
        }
    }
    Bins { tiles_x, bins }
}

/// Multi-sample z-buffer of one tile: per pixel [`N_SAMPLES`] samples (depth, triangle).
#[derive(Debug)]
pub(crate) struct TileBuffer {
    pub x0: usize,
    pub y0: usize,
    pub w: usize,
    pub h: usize,
    pub depth: Vec<f32>,
    pub tri: Vec<u32>,
}

/// No triangle at this sample.
pub(crate) const EMPTY: u32 = u32::MAX;

impl TileBuffer {
    pub fn new() -> Self {
        Self {
            x0: 0,
            y0: 0,
            w: 0,
            h: 0,
            depth: vec![f32::INFINITY; TILE * TILE * N_SAMPLES],
            tri: vec![EMPTY; TILE * TILE * N_SAMPLES],
        }
    }

    fn reset(&mut self, x0: usize, y0: usize, w: usize, h: usize) {
        self.x0 = x0;
        self.y0 = y0;
        self.w = w;
        self.h = h;
        self.depth.fill(f32::INFINITY);
        self.tri.fill(EMPTY);
    }

    /// Index of sample `s` of tile pixel `(x, y)`.
    #[inline]
    pub fn at(&self, x: usize, y: usize, s: usize) -> usize {
        (y * TILE + x) * N_SAMPLES + s
    }
}

/// Rasterizes the triangles `bin` (indices into `tris`) into the tile at `(x0, y0)` of size
/// `w x h` with perspective depth and all samples.
pub(crate) fn raster_tile(
    tris: &[ScreenTri],
    bin: &[u32],
    x0: usize,
    y0: usize,
    w: usize,
    h: usize,
    buf: &mut TileBuffer,
) {
    buf.reset(x0, y0, w, h);
    let (tx1, ty1) = ((x0 + w) as i64 - 1, (y0 + h) as i64 - 1);
    for &ti in bin {
        let t = &tris[ti as usize];
        let px0 = t.bbox[0].max(x0 as i64);
        let py0 = t.bbox[1].max(y0 as i64);
        let px1 = t.bbox[2].min(tx1);
        let py1 = t.bbox[3].min(ty1);
        for py in py0..=py1 {
            for px in px0..=px1 {
                let base = buf.at(px as usize - x0, py as usize - y0, 0);
                for (s, off) in SAMPLES.iter().enumerate() {
                    let q = [px as f64 + off[0], py as f64 + off[1]];
                    if let Some(l) = t.inside(q) {
                        let z = t.depth(&l) as f32;
                        if z < buf.depth[base + s] {
                            buf.depth[base + s] = z;
                            buf.tri[base + s] = ti;
                        }
                    }
                }
            }
        }
    }
}

/// Margin in pixels around the image within which silhouettes are counted.
pub(crate) const SILHOUETTE_MARGIN: i64 = 1024;

/// Number of pixels whose centre is covered by at least one of `tris[range]`, counted over the
/// triangles' own bounding box, also outside a `width x height` image up to
/// [`SILHOUETTE_MARGIN`] pixels beyond its border.
pub(crate) fn centre_coverage(tris: &[ScreenTri], range: Range<usize>, width: usize, height: usize) -> u64 {
    let sel = &tris[range];
    let Some(first) = sel.first() else { return 0 };
    let mut b = first.bbox;
    for t in sel {
        b = [b[0].min(t.bbox[0]), b[1].min(t.bbox[1]), b[2].max(t.bbox[2]), b[3].max(t.bbox[3])];
    }
    let m = SILHOUETTE_MARGIN;
    let b = [b[0].max(-m), b[1].max(-m), b[2].min(width as i64 + m), b[3].min(height as i64 + m)];
    if b[2] < b[0] || b[3] < b[1] {
        return 0;
    }
    let w = (b[2] - b[0] + 1) as usize;
    let h = (b[3] - b[1] + 1) as usize;
    let mut hit = vec![false; w * h];
    for t in sel {
        for py in t.bbox[1].max(b[1])..=t.bbox[3].min(b[3]) {
            for px in t.bbox[0].max(b[0])..=t.bbox[2].min(b[2]) {
                let q = [px as f64 + 0.5, py as f64 + 0.5];
                if t.inside(q).is_some() {
                    hit[(py - b[1]) as usize * w + (px - b[0]) as usize] = true;
                }
            }
        }
    }
    hit.iter().filter(|&&h| h).count() as u64
}

#[cfg(test)]
mod tests {
    use super::*;
    use wheat3dgs_core::geometry::{Intrinsics, Pose};

    fn view(w: u32, h: u32) -> View {
        View {
            name: "t".into(),
            camera: 1,
            position: 1,
            intrinsics: Intrinsics {
                width: w,
                height: h,
                fx: 100.0,
                fy: 100.0,
                cx: w as f64 / 2.0,
                cy: h as f64 / 2.0,
                dist: [0.0; 5],
            },
            pose: Pose::identity(),
        }
    }

    fn quad(z: f64, half: f64) -> TriMesh {
        TriMesh {
            vertices: vec![
                Vector3::new(-half, -half, z),
                Vector3::new(half, -half, z),
                Vector3::new(half, half, z),
                Vector3::new(-half, half, z),
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    #[test]
    fn shared_edges_cover_each_sample_once() {
        // Two triangles of a quad: every sample inside is owned by exactly one of them.
        let m = quad(1.0, 0.3);
        let v = view(64, 64);
        let p = project(&[&m], &v);
        assert_eq!(p.tris.len(), 2);
        for py in 0..64 {
            for px in 0..64 {
                for off in SAMPLES {
                    let q = [px as f64 + off[0], py as f64 + off[1]];
                    let n = p.tris.iter().filter(|t| t.inside(q).is_some()).count();
                    let inside = (q[0] - 32.0).abs() < 30.0 && (q[1] - 32.0).abs() < 30.0;
                    if inside {
                        assert_eq!(n, 1, "sample {q:?}");
                    } else if (q[0] - 32.0).abs() > 30.0 || (q[1] - 32.0).abs() > 30.0 {
                        assert_eq!(n, 0, "sample {q:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn near_plane_clipping_keeps_the_visible_part() {
        // A triangle reaching behind the camera: the part in front still rasterizes, and the
        // source barycentrics of clipped corners reproduce camera-space positions.
        let m = TriMesh {
            vertices: vec![
                Vector3::new(-1.0, -1.0, 2.0),
                Vector3::new(1.0, -1.0, 2.0),
                Vector3::new(0.0, 1.0, -1.0),
            ],
            triangles: vec![[0, 1, 2]],
        };
        let v = view(64, 64);
        let p = project(&[&m], &v);
        assert!(!p.tris.is_empty());
        for t in &p.tris {
            assert_ne!(t.clip, NO_CLIP);
            for k in 0..3 {
                let mut l = [0.0; 3];
                l[k] = 1.0;
                let b = t.source_bary(&l, &p.clip);
                let pos = m.vertices[0] * b[0] + m.vertices[1] * b[1] + m.vertices[2] * b[2];
                assert!((pos.z - t.depth(&l)).abs() < 1e-9);
                assert!(pos.z >= ZNEAR - 1e-12);
            }
        }
        let bins = bin(&p.tris, 0..p.tris.len(), 64, 64);
        let mut buf = TileBuffer::new();
        raster_tile(&p.tris, &bins.bins[0], 0, 0, 32, 32, &mut buf);
        assert!(buf.tri.iter().any(|&t| t != EMPTY));
    }

    #[test]
    fn centre_coverage_of_axis_aligned_square() {
        // A 0.6 x 0.6 square at z = 1 with f = 100 spans 60 x 60 pixels: centres at x + 0.5
        // inside (2, 62) -> exactly 60 x 60.
        let m = quad(1.0, 0.3);
        let p = project(&[&m], &view(64, 64));
        assert_eq!(centre_coverage(&p.tris, p.ranges[0].clone(), 64, 64), 3600);
        // Counted beyond the image border too: the same square seen by a 16 x 16 image.
        let p = project(&[&m], &view(16, 16));
        assert_eq!(centre_coverage(&p.tris, p.ranges[0].clone(), 16, 16), 3600);
    }

    #[test]
    fn nearer_triangle_wins_and_ties_go_to_the_first() {
        let far = quad(2.0, 1.0);
        let near = quad(1.0, 0.1);
        let v = view(32, 32);
        let p = project(&[&far, &near, &near], &v);
        let bins = bin(&p.tris, 0..p.tris.len(), 32, 32);
        let mut buf = TileBuffer::new();
        raster_tile(&p.tris, &bins.bins[0], 0, 0, 32, 32, &mut buf);
        let centre = buf.tri[buf.at(16, 16, 0)] as usize;
        assert_eq!(p.tris[centre].mesh, 1, "the first of two coincident meshes wins");
        assert!((buf.depth[buf.at(16, 16, 0)] - 1.0).abs() < 1e-6);
        let corner = buf.tri[buf.at(1, 1, 0)] as usize;
        assert_eq!(p.tris[corner].mesh, 0);
    }
}
