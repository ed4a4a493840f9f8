//! Stage 1 (one GPU thread per Gaussian): projection, culling and SH colour, and its backward.
//!
//! Forward, per Gaussian `i` (the reference's `preprocessCUDA` / gsplat's projection):
//! 1. camera-space mean `t = R p + t_cam`; culled when `t.z <= near` (behind the camera);
//! 2. 3D covariance `Σ = R(q) S S R(q)^T`, `S = diag(exp(log_scale))`, `q` normalised;
//! 3. 2D covariance `J W Σ W^T J^T + dilation·I` with the perspective Jacobian `J` evaluated at
//!    `t` whose `x/z`, `y/z` are clamped to 1.3× the field of view (as the reference);
//! 4. conic = inverse 2D covariance, stored `(a, b, c)`: `power = -0.5 (a dx² + c dy²) - b dx dy`;
//! 5. reference radius `ceil(3 sqrt(λ_max))` (the 3-sigma extent densification reads) and the
//!    per-axis half-extents of the ellipse on which `alpha = alpha_min` (tile intersection);
//! 6. colour from SH (direction camera centre → Gaussian), opacity `sigmoid(logit)`.
//!
//! Culled Gaussians (radius 0, every output zero): any non-finite parameter, a scale that
//! under- or overflows (`exp(log_scale)` zero or infinite), a zero quaternion, behind the near
//! plane, a non-positive or non-finite 2D determinant, opacity below `alpha_min` (it could never
//! contribute), a non-finite colour, or an alpha ellipse entirely off the image.
//!
//! Backward recomputes these intermediates from the parameters (nothing but [`Projected`] is
//! stored between passes) and applies the chain rule to dL/d(mean2d, conic, colour, opacity).

use rayon::prelude::*;

use super::camera::SplatCamera;
use super::model::{normalize_quat, quat_to_rotmat, quat_to_rotmat_backward, sigmoid, Gaussians, SH_STRIDE};
use super::render::RenderOptions;
use super::sh;
use super::tiles::ellipse_level;

/// How far outside the field of view (as a multiple of the half-FOV tangent) the Jacobian's
/// evaluation point is clamped (reference: 1.3).
pub const FOV_CLAMP: f32 = 1.3;

/// Output of stage 1, one entry per Gaussian (SoA; each field is one GPU buffer).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Projected {
    /// `[2i..2i+2]`: projected mean in pixels.
    pub means2d: Vec<f32>,
    /// `[3i..3i+3]`: conic `(a, b, c)` (inverse of the dilated 2D covariance).
    pub conics: Vec<f32>,
    /// `[i]`: camera-space z.
    pub depths: Vec<f32>,
    /// `[i]`: reference 3-sigma radius in pixels, `ceil(3 sqrt(λ_max))`; 0 = culled.
    pub radii: Vec<u32>,
    /// `[2i..2i+2]`: half-width and half-height (pixels) of the bounding box of the ellipse where
    /// `opacity * G = alpha_min` (infinite when `alpha_min == 0`).
    pub extents: Vec<f32>,
    /// `[3i..3i+3]`: RGB from SH, clamped at 0.
    pub colors: Vec<f32>,
    /// `[i]`: `sigmoid(logit)`.
    pub opacities: Vec<f32>,
}

impl Projected {
    pub fn len(&self) -> usize {
        self.depths.len()
    }

    pub fn is_empty(&self) -> bool {
        self.depths.is_empty()
    }

    /// Gaussian `i` survived culling.
    pub fn is_visible(&self, i: usize) -> bool {
        self.radii[i] > 0
    }

    /// Number of Gaussians that survived culling.
    pub fn num_visible(&self) -> usize {
        self.radii.iter().filter(|&&r| r > 0).count()
    }
}

/// Forward intermediates of one Gaussian (recomputed in the backward pass).
struct Fwd {
    t: [f32; 3],
    s: [f32; 3],
    qn: [f32; 4],
    qnorm: f32,
    r: [[f32; 3]; 3],
    sigma: [[f32; 3]; 3],
    tmat: [[f32; 3]; 2],
    tx_c: f32,
    ty_c: f32,
    clamped_x: bool,
    clamped_y: bool,
    conic: [f32; 3],
    mean2d: [f32; 2],
    opacity: f32,
    view_dir: [f32; 3],
    color: [f32; 3],
    radius: u32,
    extent: [f32; 2],
}

fn row(cam: &SplatCamera, r: usize) -> [f32; 3] {
    [cam.rotation[3 * r], cam.rotation[3 * r + 1], cam.rotation[3 * r + 2]]
}

fn forward_one(
    g: &Gaussians,
    i: usize,
    cam: &SplatCamera,
    opts: &RenderOptions,
    campos: [f32; 3],
) -> Option<Fwd> {
    let p = [g.positions[3 * i], g.positions[3 * i + 1], g.positions[3 * i + 2]];
    if !p.iter().all(|v| v.is_finite()) {
        return None;
    }
    let t = cam.world_to_cam(p);
    if !t.iter().all(|v| v.is_finite()) || t[2] <= opts.near {
        return None;
    }
    let opacity = sigmoid(g.opacity_logits[i]);
    if !opacity.is_finite() || opacity < opts.alpha_min || opacity <= 0.0 {
        return None;
    }
    let s = g.scale(i);
    if !s.iter().all(|&v| v > 0.0 && v.is_finite()) {
        return None;
    }
    let q = [g.rotations[4 * i], g.rotations[4 * i + 1], g.rotations[4 * i + 2], g.rotations[4 * i + 3]];
    let (qn, qnorm) = normalize_quat(q)?;
    let r = quat_to_rotmat(qn);
    // Σ = M M^T, M = R diag(s).
    let mut m = [[0.0f32; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            m[a][b] = r[a][b] * s[b];
        }
    }
    let mut sigma = [[0.0f32; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            sigma[a][b] = m[a][0] * m[b][0] + m[a][1] * m[b][1] + m[a][2] * m[b][2];
        }
    }
    // Perspective Jacobian at the clamped point.
    let (w, h) = (cam.width as f32, cam.height as f32);
    let tan_fovx = 0.5 * w / cam.fx;
    let tan_fovy = 0.5 * h / cam.fy;
    let lim_x_pos = (w - cam.cx) / cam.fx + (FOV_CLAMP - 1.0) * tan_fovx;
    let lim_x_neg = cam.cx / cam.fx + (FOV_CLAMP - 1.0) * tan_fovx;
    let lim_y_pos = (h - cam.cy) / cam.fy + (FOV_CLAMP - 1.0) * tan_fovy;
    let lim_y_neg = cam.cy / cam.fy + (FOV_CLAMP - 1.0) * tan_fovy;
    let rz = 1.0 / t[2];
    let (txz, tyz) = (t[0] * rz, t[1] * rz);
    let clamped_x = txz < -lim_x_neg || txz > lim_x_pos;
    let clamped_y = tyz < -lim_y_neg || tyz > lim_y_pos;
    let tx_c = t[2] * txz.clamp(-lim_x_neg, lim_x_pos);
    let ty_c = t[2] * tyz.clamp(-lim_y_neg, lim_y_pos);
    let j = [[cam.fx * rz, 0.0, -cam.fx * tx_c * rz * rz], [0.0, cam.fy * rz, -cam.fy * ty_c * rz * rz]];
    // T = J W.
    let wrows = [row(cam, 0), row(cam, 1), row(cam, 2)];
    let mut tmat = [[0.0f32; 3]; 2];
    for a in 0..2 {
        for b in 0..3 {
            tmat[a][b] = j[a][0] * wrows[0][b] + j[a][1] * wrows[1][b] + j[a][2] * wrows[2][b];
        }
    }
    // cov2 = T Σ T^T + dilation I.
    let mut ts = [[0.0f32; 3]; 2];
    for a in 0..2 {
        for b in 0..3 {
            ts[a][b] = tmat[a][0] * sigma[0][b] + tmat[a][1] * sigma[1][b] + tmat[a][2] * sigma[2][b];
        }
    }
    let dot3 = |u: [f32; 3], v: [f32; 3]| u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
    let ca = dot3(ts[0], tmat[0]) + opts.dilation;
    let cb = dot3(ts[0], tmat[1]);
    let cc = dot3(ts[1], tmat[1]) + opts.dilation;
    let det = ca * cc - cb * cb;
    if ![det, ca, cb, cc].iter().all(|v| v.is_finite()) || det <= MIN_DET || ca <= 0.0 || cc <= 0.0 {
        return None;
    }
    let conic = [cc / det, -cb / det, ca / det];
    if !conic.iter().all(|v| v.is_finite()) {
        return None;
    }
    let mean2d = [cam.fx * t[0] * rz + cam.cx, cam.fy * t[1] * rz + cam.cy];
    let mid = 0.5 * (ca + cc);
    let lambda_max = mid + (mid * mid - det).max(0.1).sqrt();
    let radius_f = (3.0 * lambda_max.sqrt()).ceil();
    let radius = if radius_f >= u32::MAX as f32 { u32::MAX } else { (radius_f as u32).max(1) };
    let k2 = ellipse_level(opacity, opts.alpha_min);
    let extent = [(k2 * ca).sqrt(), (k2 * cc).sqrt()];
    let on_image = mean2d[0] + extent[0] >= 0.5
        && mean2d[0] - extent[0] <= w - 0.5
        && mean2d[1] + extent[1] >= 0.5
        && mean2d[1] - extent[1] <= h - 0.5;
    if !on_image {
        return None;
    }
    let view_dir = [p[0] - campos[0], p[1] - campos[1], p[2] - campos[2]];
    let (color, _) = sh::eval_color(opts.sh_degree, &g.sh[SH_STRIDE * i..SH_STRIDE * (i + 1)], view_dir);
    if !color.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(Fwd {
        t,
        s,
        qn,
        qnorm,
        r,
        sigma,
        tmat,
        tx_c,
        ty_c,
        clamped_x,
        clamped_y,
        conic,
        mean2d,
        opacity,
        view_dir,
        color,
        radius,
        extent,
    })
}

/// Smallest 2D covariance determinant (pixels⁴) that is not culled as degenerate. With the
/// default 0.3 px dilation the determinant is at least 0.09, so this only acts when the
/// dilation is configured away.
pub const MIN_DET: f32 = 1e-12;

/// Stage 1 forward for every Gaussian (rayon over Gaussians). The model and options must be
/// valid (see [`super::render::render`], which checks them).
pub fn project(g: &Gaussians, cam: &SplatCamera, opts: &RenderOptions) -> Projected {
    let n = g.len();
    let campos = cam.centre();
    let recs: Vec<Option<Rec>> = (0..n)
        .into_par_iter()
        .map(|i| {
            forward_one(g, i, cam, opts, campos).map(|f| Rec {
                mean2d: f.mean2d,
                conic: f.conic,
                depth: f.t[2],
                radius: f.radius,
                extent: f.extent,
                color: f.color,
                opacity: f.opacity,
            })
        })
        .collect();
    let mut out = Projected {
        means2d: vec![0.0; 2 * n],
        conics: vec![0.0; 3 * n],
        depths: vec![0.0; n],
        radii: vec![0; n],
        extents: vec![0.0; 2 * n],
        colors: vec![0.0; 3 * n],
        opacities: vec![0.0; n],
    };
    for (i, rec) in recs.iter().enumerate() {
        if let Some(r) = rec {
            out.means2d[2 * i..2 * i + 2].copy_from_slice(&r.mean2d);
            out.conics[3 * i..3 * i + 3].copy_from_slice(&r.conic);
            out.depths[i] = r.depth;
            out.radii[i] = r.radius;
            out.extents[2 * i..2 * i + 2].copy_from_slice(&r.extent);
            out.colors[3 * i..3 * i + 3].copy_from_slice(&r.color);
            out.opacities[i] = r.opacity;
        }
    }
    out
}

/// Stage-1 output of one Gaussian.
struct Rec {
    mean2d: [f32; 2],
    conic: [f32; 3],
    depth: f32,
    radius: u32,
    extent: [f32; 2],
    color: [f32; 3],
    opacity: f32,
}

/// Gradients of the loss with respect to the outputs of stage 1 (what the rasterizer's backward
/// produces), one entry per Gaussian, SoA.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ProjectedGrads {
    /// `[2i..2i+2]` dL/d(mean2d).
    pub means2d: Vec<f32>,
    /// `[3i..3i+3]` dL/d(a, b, c) of the conic (b counted once, as stored).
    pub conics: Vec<f32>,
    /// `[3i..3i+3]` dL/d(colour).
    pub colors: Vec<f32>,
    /// `[i]` dL/d(opacity) (activated).
    pub opacities: Vec<f32>,
}

impl ProjectedGrads {
    pub fn zeros(n: usize) -> Self {
        Self {
            means2d: vec![0.0; 2 * n],
            conics: vec![0.0; 3 * n],
            colors: vec![0.0; 3 * n],
            opacities: vec![0.0; n],
        }
    }
}

/// Per-Gaussian parameter gradient (one backward thread's output).
struct OneGrad {
    pos: [f32; 3],
    log_scale: [f32; 3],
    rot: [f32; 4],
    logit: f32,
    sh: [f32; SH_STRIDE],
}

fn backward_one(
    g: &Gaussians,
    i: usize,
    cam: &SplatCamera,
    opts: &RenderOptions,
    campos: [f32; 3],
    pg: &ProjectedGrads,
) -> Option<OneGrad> {
    let f = forward_one(g, i, cam, opts, campos)?;
    let v_mean = [pg.means2d[2 * i], pg.means2d[2 * i + 1]];
    let v_conic = [pg.conics[3 * i], pg.conics[3 * i + 1], pg.conics[3 * i + 2]];
    let v_color = [pg.colors[3 * i], pg.colors[3 * i + 1], pg.colors[3 * i + 2]];
    let v_opacity = pg.opacities[i];

    let logit = v_opacity * f.opacity * (1.0 - f.opacity);

    let mut v_sh = [0.0f32; SH_STRIDE];
    let v_dir = sh::eval_color_backward(
        opts.sh_degree,
        &g.sh[SH_STRIDE * i..SH_STRIDE * (i + 1)],
        f.view_dir,
        v_color,
        &mut v_sh,
    );
    let mut v_pos = v_dir;

    // Conic Q = cov2^-1: dL/dcov2 = -Q G_Q Q, with G_Q the symmetric matrix gradient.
    let [qa, qb, qc] = f.conic;
    let q = [[qa, qb], [qb, qc]];
    let gq = [[v_conic[0], 0.5 * v_conic[1]], [0.5 * v_conic[1], v_conic[2]]];
    let mul2 = |x: [[f32; 2]; 2], y: [[f32; 2]; 2]| {
        let mut z = [[0.0f32; 2]; 2];
        for a in 0..2 {
            for b in 0..2 {
                z[a][b] = x[a][0] * y[0][b] + x[a][1] * y[1][b];
            }
        }
        z
    };
    let qgq = mul2(mul2(q, gq), q);
    let gs2 = [[-qgq[0][0], -qgq[0][1]], [-qgq[1][0], -qgq[1][1]]];

    // cov2 = T Σ T^T: G_Σ = T^T G T, G_T = 2 G T Σ.
    let tm = &f.tmat;
    let mut g_sigma = [[0.0f32; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            let mut acc = 0.0;
            for k in 0..2 {
                for l in 0..2 {
                    acc += tm[k][a] * gs2[k][l] * tm[l][b];
                }
            }
            g_sigma[a][b] = acc;
        }
    }
    let mut g_t = [[0.0f32; 3]; 2];
    for a in 0..2 {
        // (G T)[a][k]
        let gt_row = [
            gs2[a][0] * tm[0][0] + gs2[a][1] * tm[1][0],
            gs2[a][0] * tm[0][1] + gs2[a][1] * tm[1][1],
            gs2[a][0] * tm[0][2] + gs2[a][1] * tm[1][2],
        ];
        for b in 0..3 {
            g_t[a][b] =
                2.0 * (gt_row[0] * f.sigma[0][b] + gt_row[1] * f.sigma[1][b] + gt_row[2] * f.sigma[2][b]);
        }
    }
    // T = J W: G_J = G_T W^T, i.e. G_J[a][c] = sum_k G_T[a][k] W[c][k].
    let wrows = [row(cam, 0), row(cam, 1), row(cam, 2)];
    let mut g_j = [[0.0f32; 3]; 2];
    for a in 0..2 {
        for c in 0..3 {
            g_j[a][c] = g_t[a][0] * wrows[c][0] + g_t[a][1] * wrows[c][1] + g_t[a][2] * wrows[c][2];
        }
    }
    // J = [[fx/z, 0, -fx x_c/z²], [0, fy/z, -fy y_c/z²]]; x_c = x unless clamped (then z·lim).
    let (fx, fy) = (cam.fx, cam.fy);
    let rz = 1.0 / f.t[2];
    let (rz2, rz3) = (rz * rz, rz * rz * rz);
    let mut v_t = [0.0f32; 3];
    v_t[2] += -fx * rz2 * g_j[0][0] - fy * rz2 * g_j[1][1];
    if f.clamped_x {
        v_t[2] += fx * f.tx_c * rz3 * g_j[0][2];
    } else {
        v_t[0] += -fx * rz2 * g_j[0][2];
        v_t[2] += 2.0 * fx * f.tx_c * rz3 * g_j[0][2];
    }
    if f.clamped_y {
        v_t[2] += fy * f.ty_c * rz3 * g_j[1][2];
    } else {
        v_t[1] += -fy * rz2 * g_j[1][2];
        v_t[2] += 2.0 * fy * f.ty_c * rz3 * g_j[1][2];
    }
    // mean2d = (fx x/z + cx, fy y/z + cy).
    v_t[0] += v_mean[0] * fx * rz;
    v_t[1] += v_mean[1] * fy * rz;
    v_t[2] -= (v_mean[0] * fx * f.t[0] + v_mean[1] * fy * f.t[1]) * rz2;
    let vw = cam.rotate_to_world(v_t);
    for a in 0..3 {
        v_pos[a] += vw[a];
    }

    // Σ = M M^T, M = R diag(s): G_M = 2 G_Σ M.
    let mut g_m = [[0.0f32; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            let mut acc = 0.0;
            for k in 0..3 {
                acc += g_sigma[a][k] * f.r[k][b] * f.s[b];
            }
            g_m[a][b] = 2.0 * acc;
        }
    }
    let mut log_scale = [0.0f32; 3];
    let mut g_r = [[0.0f32; 3]; 3];
    for b in 0..3 {
        let mut v_s = 0.0;
        for a in 0..3 {
            v_s += g_m[a][b] * f.r[a][b];
            g_r[a][b] = g_m[a][b] * f.s[b];
        }
        log_scale[b] = v_s * f.s[b];
    }
    let rot = quat_to_rotmat_backward(f.qn, f.qnorm, &g_r);
    Some(OneGrad { pos: v_pos, log_scale, rot, logit, sh: v_sh })
}

/// Stage 1 backward (rayon over Gaussians, each writes only its own entries): parameter
/// gradients from dL/d(stage-1 outputs). `means2d` of the result is `pg.means2d` (zeroed for
/// culled Gaussians).
pub fn project_backward(
    g: &Gaussians,
    cam: &SplatCamera,
    opts: &RenderOptions,
    pg: &ProjectedGrads,
) -> super::model::GaussianGrads {
    let n = g.len();
    let campos = cam.centre();
    let per: Vec<Option<OneGrad>> =
        (0..n).into_par_iter().map(|i| backward_one(g, i, cam, opts, campos, pg)).collect();
    let mut out = super::model::GaussianGrads::zeros(n);
    for (i, one) in per.iter().enumerate() {
        if let Some(o) = one {
            out.positions[3 * i..3 * i + 3].copy_from_slice(&o.pos);
            out.log_scales[3 * i..3 * i + 3].copy_from_slice(&o.log_scale);
            out.rotations[4 * i..4 * i + 4].copy_from_slice(&o.rot);
            out.opacity_logits[i] = o.logit;
            out.sh[SH_STRIDE * i..SH_STRIDE * (i + 1)].copy_from_slice(&o.sh);
            out.means2d[2 * i..2 * i + 2].copy_from_slice(&pg.means2d[2 * i..2 * i + 2]);
        }
    }
    out
}
