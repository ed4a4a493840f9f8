//! Heads as the model renders them: each 3D instance's solid carved from its own rendered
//! silhouettes (a visual hull of the instance), the cloud the `hull` head-cloud measures.
//!
//! Why: a head's Gaussians reproduce its silhouette in every view (rendered into held-out views
//! the instances match the true masks), but their centres, or samples drawn near them, sit on
//! the lit, near-nadir side of a thin shell: a cloud read from them is too narrow, too thin and
//! short at the tips. What the model does get right is the footprint, so the head is measured
//! from the footprints: the solid of points that project inside the instance's rendered
//! silhouette in every training view that sees them.
//!
//! # Method ([`carve_head`])
//! 1. The instance alone (its Gaussians gathered into a model of their own, so nothing else
//!    occludes it) is rendered in each camera with the splat renderer's stages 1–4 and kernel
//!    S2 ([`render_selection`]): its accumulated opacity `1 − Π(1 − αᵢ)` over the tiles it
//!    touches.
//! 2. A voxel grid covers the union of the Gaussians' 3σ boxes (each Gaussian's box capped at
//!    [`MAX_BOX_HALF_M`] so a stray giant does not inflate the grid), [`HULL_VOXELS`] voxels
//!    along its longest side.
//! 3. Each voxel's score is the minimum over the views it projects into (in front of the
//!    camera, inside the image) of `α − HULL_ALPHA`, `α` read bilinearly between pixel centres;
//!    a voxel seen by fewer than [`MIN_VIEWS`] views scores −∞. Voxels scoring ≥ 0 are inside.
//!    The score is a strict intersection: a view carves every voxel outside its silhouette.
//!    Free space is carved too: a voxel in front of the near end of the Gaussian at which a
//!    view's accumulated opacity of the whole model reaches 1/2 (that Gaussian's depth less
//!    [`BOX_SIGMA`] standard deviations along the ray; [`render_median_depth`],
//!    [`hull_views`]) is seen past and scores `−HULL_ALPHA`. The rig's cameras are all within
//!    ~22° of nadir, so silhouettes alone leave a head's extent along the view direction to
//!    the grid; free space bounds it from the cameras' side.
//! 4. The largest 6-connected component of inside voxels is the head (specks of stray
//!    Gaussians fall away); its volume is its voxel count × the voxel volume.
//! 5. The surface cloud: on every face between an inside voxel and an outside one, one point
//!    where the linearly interpolated score crosses zero (sub-voxel), so extents read from it
//!    are not quantised to the grid.
//!
//! Deterministic: no randomness; the same model, labels and cameras give the same points.

use rayon::prelude::*;

use wheat3dgs_splat::camera::SplatCamera;
use wheat3dgs_splat::model::Gaussians;
use wheat3dgs_splat::render::RenderOptions;

use super::kernels::{render_median_depth, render_selection, ViewBuffers};
use super::SegmentError;

/// The silhouette: pixels where the instance's accumulated opacity reaches this.
pub const HULL_ALPHA: f32 = 0.5;
/// Voxels along the longest side of a head's box.
pub const HULL_VOXELS: usize = 128;
/// A voxel seen by fewer views is not part of the hull (nothing constrains it).
pub const MIN_VIEWS: usize = 3;
/// Half-size cap of one Gaussian's 3σ box, metres.
pub const MAX_BOX_HALF_M: f64 = 0.02;
/// Standard deviations of a Gaussian's box (the renderer's footprint ends at 3σ).
pub const BOX_SIGMA: f64 = 3.0;
/// A hull is only a measurement when it is at least this many pixels across in the median
/// view ([`HeadHull::width_px`]): a head a pixel or two across renders as a blurred stroke
/// whose alpha-0.5 outlines, intersected, shave it away (on the `tiny` preset, ~1.5 px per
/// head, hulls lose most of their width and volume; on `small`, 3-5 px, they are within a
/// few per cent). The pipeline measures such heads from their Gaussians instead
/// ([`HeadHull::resolved`]).
pub const MIN_WIDTH_PX: f32 = 2.5;

/// One head's hull.
#[derive(Clone, Debug, PartialEq)]
pub struct HeadHull {
    /// Points on the hull's surface (metres).
    pub surface: Vec<[f64; 3]>,
    /// Volume of the hull, m³.
    pub volume_m3: f64,
    /// Edge of one voxel, metres.
    pub voxel_m: f64,
    /// Views that constrained the hull (rendered the instance).
    pub n_views: usize,
    /// The hull's width across the view in pixels, the median over its views: per view the
    /// minor axis of the solid in the image plane (`2 √(5 λ_min)` of the inside voxels'
    /// covariance projected on the camera's x and y axes: the full width of a solid
    /// ellipsoid) times `fx` over the depth of its centroid. Read from the carved solid, not
    /// the silhouettes (those are widened by the splats' blur), so a hull shaved thin by
    /// outlines only a pixel or two across reads thin too.
    pub width_px: f32,
}

impl HeadHull {
    /// Whether the head was resolved finely enough for its hull to measure it
    /// ([`MIN_WIDTH_PX`]).
    pub fn resolved(&self) -> bool {
        self.width_px >= MIN_WIDTH_PX
    }
}

/// A camera the hulls are carved in, with the whole model's median depth image
/// ([`render_median_depth`]) when free space is carved too.
#[derive(Clone, Debug)]
pub struct HullView {
    pub camera: SplatCamera,
    /// `W * H` row-major, `+∞` where nothing opaque is seen.
    pub depth: Option<Vec<f32>>,
}

impl HullView {
    /// The smallest median depth of the 2 × 2 pixels around image point `(u, v)` (pixel-centre
    /// coordinates); `−∞` (nothing is free space) without a depth image.
    fn nearest_depth(&self, u: f32, v: f32) -> f32 {
        let Some(d) = &self.depth else { return f32::NEG_INFINITY };
        let (w, h) = (self.camera.width as i64, self.camera.height as i64);
        let (ix, iy) = ((u - 0.5).floor() as i64, (v - 0.5).floor() as i64);
        let mut best = f32::INFINITY;
        for y in iy..=iy + 1 {
            for x in ix..=ix + 1 {
                if x >= 0 && y >= 0 && x < w && y < h {
                    best = best.min(d[(y * w + x) as usize]);
                }
            }
        }
        best
    }
}

/// The instance's opacity in one view over the pixel rectangle `x0, y0, w, h`.
struct Footprint<'a> {
    view: &'a HullView,
    x0: i64,
    y0: i64,
    w: i64,
    h: i64,
    alpha: Vec<f32>,
}

impl Footprint<'_> {
    /// Opacity at pixel `(px, py)`, 0 outside the rendered rectangle.
    fn at(&self, px: i64, py: i64) -> f32 {
        let (x, y) = (px - self.x0, py - self.y0);
        if x < 0 || y < 0 || x >= self.w || y >= self.h {
            0.0
        } else {
            self.alpha[(y * self.w + x) as usize]
        }
    }

    /// Bilinear opacity at world point `p` (0 when the view sees past `p`: free space), `None`
    /// when `p` is behind the camera or projects outside the image (the view says nothing
    /// about it).
    fn sample(&self, p: [f32; 3], near: f32) -> Option<f32> {
        let cam = &self.view.camera;
        let c = cam.world_to_cam(p);
        if c[2] <= near {
            return None;
        }
        let u = cam.fx * c[0] / c[2] + cam.cx;
        let v = cam.fy * c[1] / c[2] + cam.cy;
        if !(u >= 0.0 && v >= 0.0 && u < cam.width as f32 && v < cam.height as f32) {
            return None;
        }
        if c[2] < self.view.nearest_depth(u, v) {
            return Some(0.0);
        }
        // Pixel centres sit at +0.5.
        let (fx, fy) = (u - 0.5, v - 0.5);
        let (ix, iy) = (fx.floor(), fy.floor());
        let (tx, ty) = (fx - ix, fy - iy);
        let (ix, iy) = (ix as i64, iy as i64);
        let a = self.at(ix, iy) * (1.0 - tx) + self.at(ix + 1, iy) * tx;
        let b = self.at(ix, iy + 1) * (1.0 - tx) + self.at(ix + 1, iy + 1) * tx;
        Some(a * (1.0 - ty) + b * ty)
    }
}

/// The hull of the Gaussians `members` of `g` seen by `cameras` (module docs). `None` when
/// fewer than [`MIN_VIEWS`] cameras render the instance or nothing survives carving.
pub fn carve_head(
    g: &Gaussians,
    members: &[u32],
    cameras: &[HullView],
    opts: &RenderOptions,
) -> Result<Option<HeadHull>, SegmentError> {
    let sub = g.gather(members);
    let Some((lo, hi)) = box_of(&sub) else { return Ok(None) };
    let mut views = Vec::new();
    let all = vec![true; sub.len()];
    let ids: Vec<u32> = (0..sub.len() as u32).collect();
    for view in cameras {
        let cam = &view.camera;
        let vb = ViewBuffers::new(&sub, cam, opts).map_err(SegmentError::Model)?;
        let Some(rect) = vb.bounding_tiles(&ids) else { continue };
        let alpha = render_selection(&vb, &all, opts, rect);
        let (x0, y0, w, h) = rect.pixels(&vb.grid);
        views.push(Footprint {
            view,
            x0: i64::from(x0),
            y0: i64::from(y0),
            w: i64::from(w),
            h: i64::from(h),
            alpha,
        });
    }
    if views.len() < MIN_VIEWS {
        return Ok(None);
    }
    let longest = (0..3).map(|k| hi[k] - lo[k]).fold(0.0f64, f64::max);
    if !(longest > 0.0 && longest.is_finite()) {
        return Ok(None);
    }
    let voxel = longest / HULL_VOXELS as f64;
    let dims: [usize; 3] = std::array::from_fn(|k| (((hi[k] - lo[k]) / voxel).ceil() as usize).max(1) + 2);
    // Grid origin: one voxel of margin below `lo`, so the box's faces are carved too.
    let origin: [f64; 3] = std::array::from_fn(|k| lo[k] - voxel);
    let centre = |i: usize, j: usize, k: usize| -> [f64; 3] {
        [
            origin[0] + (i as f64 + 0.5) * voxel,
            origin[1] + (j as f64 + 0.5) * voxel,
            origin[2] + (k as f64 + 0.5) * voxel,
        ]
    };
    let n = dims[0] * dims[1] * dims[2];
    // Score per voxel, one z-slab per task.
    let slab = dims[0] * dims[1];
    let mut score = vec![f32::NEG_INFINITY; n];
    score.par_chunks_mut(slab).enumerate().for_each(|(k, chunk)| {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let c = centre(i, j, k);
                let p = [c[0] as f32, c[1] as f32, c[2] as f32];
                let mut best = f32::INFINITY;
                let mut seen = 0usize;
                for v in &views {
                    if let Some(a) = v.sample(p, opts.near) {
                        seen += 1;
                        best = best.min(a - HULL_ALPHA);
                        if best < 0.0 {
                            break;
                        }
                    }
                }
                chunk[j * dims[0] + i] =
                    if seen >= MIN_VIEWS || best < 0.0 { best } else { f32::NEG_INFINITY };
            }
        }
    });
    let idx = |i: usize, j: usize, k: usize| (k * dims[1] + j) * dims[0] + i;
    let inside = largest_component(&score, dims);
    let count = inside.iter().filter(|&&b| b).count();
    if count == 0 {
        return Ok(None);
    }
    let mut surface = Vec::new();
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                if !inside[idx(i, j, k)] {
                    continue;
                }
                let c = centre(i, j, k);
                let s_in = f64::from(score[idx(i, j, k)]);
                for (axis, step) in [(0usize, -1i64), (0, 1), (1, -1), (1, 1), (2, -1), (2, 1)] {
                    let mut q = [i as i64, j as i64, k as i64];
                    q[axis] += step;
                    let out_of_grid = q.iter().zip(&dims).any(|(&v, &d)| v < 0 || v >= d as i64);
                    let neighbour = (!out_of_grid).then(|| idx(q[0] as usize, q[1] as usize, q[2] as usize));
                    if neighbour.is_some_and(|nb| inside[nb]) {
                        continue;
                    }
                    // Where the score crosses zero between the two centres (half way when the
                    // outside one has no finite score).
                    let s_out = neighbour.map_or(f64::NEG_INFINITY, |nb| f64::from(score[nb]));
                    let t = if s_out.is_finite() && s_in - s_out > 0.0 {
                        (s_in / (s_in - s_out)).clamp(0.0, 1.0)
                    } else {
                        0.5
                    };
                    let mut p = c;
                    p[axis] += step as f64 * t * voxel;
                    surface.push(p);
                }
            }
        }
    }
    // Mean and covariance of the inside voxels' centres.
    let (mut mean, mut cov) = ([0.0f64; 3], [[0.0f64; 3]; 3]);
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                if inside[idx(i, j, k)] {
                    let c = centre(i, j, k);
                    for a in 0..3 {
                        mean[a] += c[a];
                        for b in 0..3 {
                            cov[a][b] += c[a] * c[b];
                        }
                    }
                }
            }
        }
    }
    let nf = count as f64;
    mean = mean.map(|v| v / nf);
    for a in 0..3 {
        for b in 0..3 {
            cov[a][b] = cov[a][b] / nf - mean[a] * mean[b];
        }
    }
    let mut widths: Vec<f32> = views.iter().map(|v| width_in_view(&v.view.camera, mean, &cov)).collect();
    widths.sort_by(f32::total_cmp);
    Ok(Some(HeadHull {
        surface,
        volume_m3: count as f64 * voxel.powi(3),
        voxel_m: voxel,
        n_views: views.len(),
        width_px: widths[widths.len() / 2],
    }))
}

/// The width in pixels of a solid with centroid `mean` and covariance `cov` seen by `cam`
/// ([`HeadHull::width_px`]).
fn width_in_view(cam: &SplatCamera, mean: [f64; 3], cov: &[[f64; 3]; 3]) -> f32 {
    let row = |r: usize| [0, 1, 2].map(|c| f64::from(cam.rotation[3 * r + c]));
    let (x, y) = (row(0), row(1));
    let q = |u: [f64; 3], v: [f64; 3]| -> f64 {
        (0..3).map(|a| (0..3).map(|b| u[a] * cov[a][b] * v[b]).sum::<f64>()).sum()
    };
    let (cxx, cyy, cxy) = (q(x, x), q(y, y), q(x, y));
    let disc = (0.25 * (cxx - cyy).powi(2) + cxy * cxy).sqrt();
    let minor = (0.5 * (cxx + cyy) - disc).max(0.0);
    let z = f64::from(cam.world_to_cam(mean.map(|v| v as f32))[2]);
    if z <= 0.0 {
        return 0.0;
    }
    (2.0 * (5.0 * minor).sqrt() * f64::from(cam.fx) / z) as f32
}

/// Union of the Gaussians' 3σ axis-aligned boxes (each capped at [`MAX_BOX_HALF_M`]); `None`
/// for a model without a finite Gaussian.
fn box_of(g: &Gaussians) -> Option<([f64; 3], [f64; 3])> {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for i in 0..g.len() {
        let Some(r) = g.rotation_matrix(i) else { continue };
        let s = g.scale(i).map(f64::from);
        let p = &g.positions[3 * i..3 * i + 3];
        if p.iter().any(|v| !v.is_finite()) || s.iter().any(|v| !v.is_finite()) {
            continue;
        }
        for row in 0..3 {
            // Σ_rr = Σ_k R_rk² s_k².
            let var: f64 = (0..3).map(|k| (f64::from(r[row][k]) * s[k]).powi(2)).sum();
            let half = (BOX_SIGMA * var.sqrt()).min(MAX_BOX_HALF_M);
            lo[row] = lo[row].min(f64::from(p[row]) - half);
            hi[row] = hi[row].max(f64::from(p[row]) + half);
        }
    }
    lo.iter().all(|v| v.is_finite()).then_some((lo, hi))
}

/// The largest 6-connected set of voxels scoring ≥ 0.
fn largest_component(score: &[f32], dims: [usize; 3]) -> Vec<bool> {
    let n = score.len();
    let mut comp = vec![u32::MAX; n];
    let mut best = (0usize, u32::MAX);
    let mut stack = Vec::new();
    let mut next = 0u32;
    for start in 0..n {
        if comp[start] != u32::MAX || score[start] < 0.0 {
            continue;
        }
        let id = next;
        next += 1;
        let mut size = 0usize;
        comp[start] = id;
        stack.push(start);
        while let Some(v) = stack.pop() {
            size += 1;
            let i = v % dims[0];
            let j = (v / dims[0]) % dims[1];
            let k = v / (dims[0] * dims[1]);
            let mut visit = |w: usize| {
                if comp[w] == u32::MAX && score[w] >= 0.0 {
                    comp[w] = id;
                    stack.push(w);
                }
            };
            if i > 0 {
                visit(v - 1);
            }
            if i + 1 < dims[0] {
                visit(v + 1);
            }
            if j > 0 {
                visit(v - dims[0]);
            }
            if j + 1 < dims[1] {
                visit(v + dims[0]);
            }
            if k > 0 {
                visit(v - dims[0] * dims[1]);
            }
            if k + 1 < dims[2] {
                visit(v + dims[0] * dims[1]);
            }
        }
        if size > best.0 {
            best = (size, id);
        }
    }
    comp.iter().map(|&c| c == best.1 && best.0 > 0).collect()
}

/// The views of `cameras` with the median depth image of the whole model `g` in each (free
/// space carving); views run one after another, each in parallel over its rows.
pub fn hull_views(
    g: &Gaussians,
    cameras: &[SplatCamera],
    opts: &RenderOptions,
) -> Result<Vec<HullView>, SegmentError> {
    cameras
        .iter()
        .map(|cam| {
            let vb = ViewBuffers::new(g, cam, opts).map_err(SegmentError::Model)?;
            // The camera's viewing axis in world coordinates: the third row of R.
            let d = [cam.rotation[6], cam.rotation[7], cam.rotation[8]].map(f64::from);
            let depth: Vec<f32> = (0..g.len())
                .map(|i| {
                    let p = &g.positions[3 * i..3 * i + 3];
                    let z = cam.world_to_cam([p[0], p[1], p[2]])[2];
                    // σ along the ray: dᵀ Σ d = Σ_k (d · R_k)² s_k².
                    let Some(r) = g.rotation_matrix(i) else { return z };
                    let s = g.scale(i).map(f64::from);
                    let var: f64 = (0..3)
                        .map(|k| {
                            let dk: f64 = (0..3).map(|row| d[row] * f64::from(r[row][k])).sum();
                            (dk * s[k]).powi(2)
                        })
                        .sum();
                    z - (BOX_SIGMA * var.sqrt()) as f32
                })
                .collect();
            Ok(HullView { camera: *cam, depth: Some(render_median_depth(&vb, &depth, opts)) })
        })
        .collect()
}

/// The hull of every labelled head of `g` (`labels[i]` = head of Gaussian `i`, 0 = none) in the
/// views of `cameras`, in ascending id order; heads without a hull map to `None`. Heads run in
/// parallel.
pub fn carve_heads(
    g: &Gaussians,
    labels: &[u32],
    cameras: &[HullView],
    opts: &RenderOptions,
) -> Result<Vec<(u32, Option<HeadHull>)>, SegmentError> {
    if labels.len() != g.len() {
        return Err(SegmentError::Input(format!(
            "expected one instance label per Gaussian ({}), found {}",
            g.len(),
            labels.len()
        )));
    }
    let mut members: std::collections::BTreeMap<u32, Vec<u32>> = Default::default();
    for (i, &l) in labels.iter().enumerate() {
        if l != 0 {
            members.entry(l).or_default().push(i as u32);
        }
    }
    let members: Vec<(u32, Vec<u32>)> = members.into_iter().collect();
    members.par_iter().map(|(id, m)| Ok((*id, carve_head(g, m, cameras, opts)?))).collect()
}

/// The cameras' mean viewing direction (world, unit; `[0, 0, -1]` for none or when they cancel).
pub fn mean_view_axis(cameras: &[SplatCamera]) -> [f64; 3] {
    let mut m = [0.0f64; 3];
    for c in cameras {
        for (k, v) in m.iter_mut().enumerate() {
            *v += f64::from(c.rotation[6 + k]);
        }
    }
    let n = (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]).sqrt();
    if n > 1e-9 {
        m.map(|v| v / n)
    } else {
        [0.0, 0.0, -1.0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wheat3dgs_splat::model::Gaussian;

    /// Pinhole camera at `pos` looking at `target` (OpenCV axes: x right, y down, z forward).
    fn look_at(pos: [f64; 3], target: [f64; 3], size: u32, f: f32) -> SplatCamera {
        let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
        let cross = |a: [f64; 3], b: [f64; 3]| {
            [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
        };
        let norm = |a: [f64; 3]| {
            let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
            [a[0] / n, a[1] / n, a[2] / n]
        };
        let z = norm(sub(target, pos));
        let up = if z[2].abs() > 0.99 { [0.0, 1.0, 0.0] } else { [0.0, 0.0, 1.0] };
        let x = norm(cross(z, up));
        let y = cross(z, x);
        let r = [x, y, z];
        let mut rotation = [0.0f32; 9];
        let mut translation = [0.0f32; 3];
        for row in 0..3 {
            for col in 0..3 {
                rotation[3 * row + col] = r[row][col] as f32;
            }
            translation[row] = -(r[row][0] * pos[0] + r[row][1] * pos[1] + r[row][2] * pos[2]) as f32;
        }
        SplatCamera {
            width: size,
            height: size,
            fx: f,
            fy: f,
            cx: size as f32 / 2.0,
            cy: size as f32 / 2.0,
            rotation,
            translation,
        }
    }

    /// An ellipsoid with semi-axes `axes` at the origin as opaque flat Gaussians tangent to its
    /// surface (σ 0.4 mm in the tangent plane, 0.02 mm along the normal) on a ~0.6 mm grid: a
    /// crisp silhouette, as a trained model has.
    fn ellipsoid_model(axes: [f64; 3]) -> Gaussians {
        use nalgebra::{Rotation3, UnitQuaternion, Vector3};
        let mut g = Gaussians::default();
        let (nu, nv) = (400usize, 120usize);
        for i in 0..nv {
            let theta = std::f64::consts::PI * (i as f64 + 0.5) / nv as f64;
            let ring = (nu as f64 * theta.sin()).ceil().max(6.0) as usize;
            for j in 0..ring {
                let phi = std::f64::consts::TAU * j as f64 / ring as f64;
                let p = Vector3::new(
                    axes[0] * theta.cos(),
                    axes[1] * theta.sin() * phi.cos(),
                    axes[2] * theta.sin() * phi.sin(),
                );
                let n = Vector3::new(p.x / axes[0].powi(2), p.y / axes[1].powi(2), p.z / axes[2].powi(2))
                    .normalize();
                let r = Rotation3::rotation_between(&Vector3::z(), &n).unwrap_or_else(Rotation3::identity);
                let q = UnitQuaternion::from_rotation_matrix(&r);
                g.push(&Gaussian {
                    position: [p.x as f32, p.y as f32, p.z as f32],
                    log_scale: [4e-4f32.ln(), 4e-4f32.ln(), 2e-5f32.ln()],
                    rotation: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
                    opacity_logit: 4.0,
                    ..Gaussian::default()
                });
            }
        }
        g
    }

    /// 31 cameras 0.4 m away: one above, and rings at ±30, ±55 and ±80° elevation.
    fn cameras_around() -> Vec<SplatCamera> {
        cameras_around_with_focal(1000.0)
    }

    fn cameras_around_with_focal(f: f32) -> Vec<SplatCamera> {
        let mut cams = vec![look_at([0.0, 0.0, 0.4], [0.0; 3], 400, f)];
        for (elev, n) in [(30.0f64, 5usize), (55.0, 5), (80.0, 5), (-30.0, 5), (-55.0, 5), (-80.0, 5)] {
            for k in 0..n {
                let az = std::f64::consts::TAU * (k as f64 + 0.3 * elev / 30.0) / n as f64;
                let (e, a) = (elev.to_radians(), az);
                let pos = [0.4 * e.cos() * a.cos(), 0.4 * e.cos() * a.sin(), 0.4 * e.sin()];
                cams.push(look_at(pos, [0.0; 3], 400, f));
            }
        }
        cams
    }

    fn plain(cams: &[SplatCamera]) -> Vec<HullView> {
        cams.iter().map(|c| HullView { camera: *c, depth: None }).collect()
    }

    fn extents(p: &[[f64; 3]]) -> [f64; 3] {
        std::array::from_fn(|k| {
            let (lo, hi) =
                p.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), q| (a.min(q[k]), b.max(q[k])));
            hi - lo
        })
    }

    /// Seen from all around (31 views, elevations ±30–90°), the hull of a 9 × 1.6 × 1.2 cm
    /// ellipsoid contains it and hugs it: each axis's extent at least the truth less 2 % and
    /// at most 25 % over it, and the volume between 1.0 and 1.4 of it (a visual hull of
    /// finitely many views keeps the corners between their tangent planes; measured: extents
    /// +2.2, +5.4, +18.5 %, volume 1.27).
    #[test]
    fn the_hull_of_an_ellipsoid_seen_from_around_hugs_it() {
        let axes = [0.045, 0.008, 0.006];
        let g = ellipsoid_model(axes);
        let cams = cameras_around();
        let ids: Vec<u32> = (0..g.len() as u32).collect();
        let h = carve_head(&g, &ids, &plain(&cams), &RenderOptions::default()).unwrap().unwrap();
        assert_eq!(h.n_views, cams.len());
        let e = extents(&h.surface);
        for k in 0..3 {
            let rel = e[k] / (2.0 * axes[k]) - 1.0;
            assert!(
                (-0.02..0.25).contains(&rel),
                "axis {k}: extent {} vs {} ({rel:+.3})",
                e[k],
                2.0 * axes[k]
            );
        }
        let truth = 4.0 / 3.0 * std::f64::consts::PI * axes[0] * axes[1] * axes[2];
        let ratio = h.volume_m3 / truth;
        assert!((1.0..1.4).contains(&ratio), "volume ratio {ratio}");
    }

    /// Free-space carving with the model's own median depth removes only hull excess: the
    /// volume drops below the silhouette-only hull's but stays at least the truth's (measured:
    /// silhouettes 1.27, with free space 1.12 of the truth).
    #[test]
    fn free_space_carving_removes_hull_excess_but_not_the_head() {
        let axes = [0.045, 0.008, 0.006];
        let g = ellipsoid_model(axes);
        let cams = cameras_around();
        let ids: Vec<u32> = (0..g.len() as u32).collect();
        let opts = RenderOptions::default();
        let silhouettes = carve_head(&g, &ids, &plain(&cams), &opts).unwrap().unwrap();
        let views = hull_views(&g, &cams, &opts).unwrap();
        assert!(views.iter().all(|v| v.depth.as_ref().is_some_and(|d| d.iter().any(|x| x.is_finite()))));
        let free = carve_head(&g, &ids, &views, &opts).unwrap().unwrap();
        let truth = 4.0 / 3.0 * std::f64::consts::PI * axes[0] * axes[1] * axes[2];
        assert!(free.volume_m3 <= silhouettes.volume_m3 * 1.0001);
        assert!(free.volume_m3 < silhouettes.volume_m3, "{} vs {}", free.volume_m3, silhouettes.volume_m3);
        assert!(free.volume_m3 >= truth, "{} vs {truth}", free.volume_m3);
    }

    /// The median depth of one opaque Gaussian is its centre's depth where it covers the pixel
    /// and +∞ where nothing is seen.
    #[test]
    fn median_depth_is_the_opaque_gaussians_depth_and_infinite_elsewhere() {
        let mut g = Gaussians::default();
        g.push(&Gaussian {
            position: [0.0, 0.0, 0.0],
            log_scale: [0.01f32.ln(); 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
            opacity_logit: 6.0,
            ..Gaussian::default()
        });
        let cam = look_at([0.0, 0.0, 0.5], [0.0; 3], 64, 200.0);
        let opts = RenderOptions::default();
        let vb = ViewBuffers::new(&g, &cam, &opts).unwrap();
        let d = render_median_depth(&vb, &[0.5], &opts);
        assert_eq!(d[32 * 64 + 32], 0.5);
        assert_eq!(d[0], f32::INFINITY);
    }

    /// Too few views constrain nothing: no hull. A label per Gaussian is required.
    #[test]
    fn too_few_views_give_no_hull_and_labels_must_match_the_model() {
        let g = ellipsoid_model([0.045, 0.008, 0.006]);
        let cams = cameras_around();
        let ids: Vec<u32> = (0..g.len() as u32).collect();
        let two = plain(&cams[..2]);
        assert_eq!(carve_head(&g, &ids, &two, &RenderOptions::default()).unwrap(), None);
        let err =
            carve_heads(&g, &vec![1; g.len() - 1], &plain(&cams), &RenderOptions::default()).unwrap_err();
        assert!(err.to_string().contains("one instance label per Gaussian"), "{err}");
    }

    /// The hull's width in pixels tells a resolved head from a blurred stroke: at f = 1000 px
    /// and 0.4 m the 1.2–1.6 cm wide head spans 30–40 px (width_px within 25–45, resolved); at
    /// f = 40 px it spans 1.2–1.6 px (`tiny`'s heads), and its hull is either gone or not
    /// resolved (measured: 40.8 px; 2.2 px).
    #[test]
    fn silhouette_width_in_pixels_tells_a_resolved_hull_from_a_blurred_stroke() {
        let g = ellipsoid_model([0.045, 0.008, 0.006]);
        let ids: Vec<u32> = (0..g.len() as u32).collect();
        let opts = RenderOptions::default();
        let fine = carve_head(&g, &ids, &plain(&cameras_around()), &opts).unwrap().unwrap();
        assert!((25.0..45.0).contains(&fine.width_px), "width {} px", fine.width_px);
        assert!(fine.resolved());
        let coarse = carve_head(&g, &ids, &plain(&cameras_around_with_focal(40.0)), &opts).unwrap();
        if let Some(h) = &coarse {
            assert!(h.width_px < MIN_WIDTH_PX, "width {} px", h.width_px);
            assert!(!h.resolved());
        }
    }

    #[test]
    fn mean_view_axis_of_nadir_cameras_points_down() {
        let cams = [
            look_at([0.1, 0.0, 1.0], [0.1, 0.0, 0.0], 32, 50.0),
            look_at([0.0, 0.0, 1.0], [0.0; 3], 32, 50.0),
        ];
        let a = mean_view_axis(&cams);
        assert!((a[2] + 1.0).abs() < 1e-6, "{a:?}");
        assert_eq!(mean_view_axis(&[]), [0.0, 0.0, -1.0]);
    }
}
