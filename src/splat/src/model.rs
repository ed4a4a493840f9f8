//! The Gaussian model: flat `f32` parameter buffers (one per parameter group, the same buffers a
//! GPU backend binds), their gradients, and the activation helpers.
//!
//! # Layout (N Gaussians)
//!
//! | buffer           | floats | element `i`                              | activation                 |
//! |------------------|--------|------------------------------------------|----------------------------|
//! | `positions`      | N*3    | `[3i..3i+3]` = x, y, z (world, metres)   | none                       |
//! | `log_scales`     | N*3    | `[3i..3i+3]` = ln sx, ln sy, ln sz       | `exp`                      |
//! | `rotations`      | N*4    | `[4i..4i+4]` = w, x, y, z (unnormalised) | normalise → rotation matrix|
//! | `opacity_logits` | N      | `[i]`                                    | `sigmoid`                  |
//! | `sh`             | N*48   | `[48i + 3k + c]`, k = 0..16, c = R,G,B   | see [`super::sh`]          |
//!
//! SH coefficients are coefficient-major, channel-minor (`[N][16][3]`, like the reference's
//! `features` tensor): `k = 0` is the DC term, `k = 1..16` the 15 higher-order terms of degrees
//! 1..3. The standard 3DGS PLY stores them differently (see [`super::ply`]): `f_dc_c` is
//! `sh[48i + c]`, and with `M` rest coefficients per channel (`M = 15` at degree 3)
//! `f_rest_{c*M + (k-1)}` is `sh[48i + 3k + c]` (channel-major).
//!
//! Gradients ([`GaussianGrads`]) use exactly the same layout, plus the screen-space mean gradient
//! that densification reads.

/// Spherical-harmonic coefficients per colour channel (degree 3: (3+1)²).
pub const SH_COEFFS: usize = 16;
/// Floats of SH data per Gaussian (`SH_COEFFS * 3`).
pub const SH_STRIDE: usize = SH_COEFFS * 3;
/// Highest SH degree the model stores.
pub const MAX_SH_DEGREE: u32 = 3;

/// Inconsistent buffer lengths in a [`Gaussians`] or [`GaussianGrads`] value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error(
        "Gaussian buffer `{buffer}` has {found} floats, expected {expected} ({n} Gaussians x {per} floats)"
    )]
    BufferLength { buffer: &'static str, expected: usize, found: usize, n: usize, per: usize },
}

/// One Gaussian's parameters, for building and inspecting models (the model itself is SoA).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gaussian {
    pub position: [f32; 3],
    pub log_scale: [f32; 3],
    /// Quaternion `(w, x, y, z)`, need not be normalised.
    pub rotation: [f32; 4],
    pub opacity_logit: f32,
    /// `sh[3k + c]`, see the module docs.
    pub sh: [f32; SH_STRIDE],
}

impl Default for Gaussian {
    /// At the origin, unit scale, identity rotation, opacity 0.5, grey (all SH zero → colour 0.5).
    fn default() -> Self {
        Self {
            position: [0.0; 3],
            log_scale: [0.0; 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
            opacity_logit: 0.0,
            sh: [0.0; SH_STRIDE],
        }
    }
}

/// A set of 3D Gaussians, stored as flat parameter buffers (see the module docs for the layout).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Gaussians {
    pub positions: Vec<f32>,
    pub log_scales: Vec<f32>,
    pub rotations: Vec<f32>,
    pub opacity_logits: Vec<f32>,
    pub sh: Vec<f32>,
}

fn check_len(buffer: &'static str, v: &[f32], n: usize, per: usize) -> Result<(), ModelError> {
    if v.len() == n * per {
        Ok(())
    } else {
        Err(ModelError::BufferLength { buffer, expected: n * per, found: v.len(), n, per })
    }
}

impl Gaussians {
    /// `n` default Gaussians (see [`Gaussian::default`]).
    pub fn with_len(n: usize) -> Self {
        let mut g = Self::default();
        g.reserve(n);
        for _ in 0..n {
            g.push(&Gaussian::default());
        }
        g
    }

    /// Number of Gaussians (the length of `opacity_logits`).
    pub fn len(&self) -> usize {
        self.opacity_logits.len()
    }

    pub fn is_empty(&self) -> bool {
        self.opacity_logits.is_empty()
    }

    /// Checks that every buffer has the length its layout requires for [`Self::len`] Gaussians.
    pub fn validate(&self) -> Result<(), ModelError> {
        let n = self.len();
        check_len("positions", &self.positions, n, 3)?;
        check_len("log_scales", &self.log_scales, n, 3)?;
        check_len("rotations", &self.rotations, n, 4)?;
        check_len("sh", &self.sh, n, SH_STRIDE)
    }

    pub fn reserve(&mut self, n: usize) {
        self.positions.reserve(3 * n);
        self.log_scales.reserve(3 * n);
        self.rotations.reserve(4 * n);
        self.opacity_logits.reserve(n);
        self.sh.reserve(SH_STRIDE * n);
    }

    /// Appends one Gaussian.
    pub fn push(&mut self, g: &Gaussian) {
        self.positions.extend_from_slice(&g.position);
        self.log_scales.extend_from_slice(&g.log_scale);
        self.rotations.extend_from_slice(&g.rotation);
        self.opacity_logits.push(g.opacity_logit);
        self.sh.extend_from_slice(&g.sh);
    }

    /// The parameters of Gaussian `i` (panics if `i >= len()`, like slice indexing).
    pub fn get(&self, i: usize) -> Gaussian {
        let mut sh = [0.0; SH_STRIDE];
        sh.copy_from_slice(&self.sh[SH_STRIDE * i..SH_STRIDE * (i + 1)]);
        Gaussian {
            position: [self.positions[3 * i], self.positions[3 * i + 1], self.positions[3 * i + 2]],
            log_scale: [self.log_scales[3 * i], self.log_scales[3 * i + 1], self.log_scales[3 * i + 2]],
            rotation: [
                self.rotations[4 * i],
                self.rotations[4 * i + 1],
                self.rotations[4 * i + 2],
                self.rotations[4 * i + 3],
            ],
            opacity_logit: self.opacity_logits[i],
            sh,
        }
    }

    /// A new model holding the Gaussians `indices` (in that order, repeats allowed): the building
    /// block of pruning, cloning and splitting.
    pub fn gather(&self, indices: &[u32]) -> Gaussians {
        let mut out = Gaussians::default();
        out.reserve(indices.len());
        for &i in indices {
            out.push(&self.get(i as usize));
        }
        out
    }

    /// Appends all Gaussians of `other`.
    pub fn extend_from(&mut self, other: &Gaussians) {
        self.positions.extend_from_slice(&other.positions);
        self.log_scales.extend_from_slice(&other.log_scales);
        self.rotations.extend_from_slice(&other.rotations);
        self.opacity_logits.extend_from_slice(&other.opacity_logits);
        self.sh.extend_from_slice(&other.sh);
    }

    /// Activated scales `exp(log_scale)` of Gaussian `i`.
    pub fn scale(&self, i: usize) -> [f32; 3] {
        [self.log_scales[3 * i].exp(), self.log_scales[3 * i + 1].exp(), self.log_scales[3 * i + 2].exp()]
    }

    /// Activated opacity `sigmoid(logit)` of Gaussian `i`.
    pub fn opacity(&self, i: usize) -> f32 {
        sigmoid(self.opacity_logits[i])
    }

    /// Rotation matrix of Gaussian `i`; `None` for a zero or non-finite quaternion.
    pub fn rotation_matrix(&self, i: usize) -> Option<[[f32; 3]; 3]> {
        let q = [
            self.rotations[4 * i],
            self.rotations[4 * i + 1],
            self.rotations[4 * i + 2],
            self.rotations[4 * i + 3],
        ];
        normalize_quat(q).map(|(qn, _)| quat_to_rotmat(qn))
    }
}

/// Gradients of a scalar loss with respect to every parameter of a [`Gaussians`] model, in the
/// same layout, plus the gradient with respect to each Gaussian's projected 2D mean.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GaussianGrads {
    pub positions: Vec<f32>,
    pub log_scales: Vec<f32>,
    pub rotations: Vec<f32>,
    pub opacity_logits: Vec<f32>,
    pub sh: Vec<f32>,
    /// `[2i..2i+2]`: dL/d(mean2d) of Gaussian `i` in pixel units (zero when culled).
    pub means2d: Vec<f32>,
}

impl GaussianGrads {
    /// All-zero gradients for `n` Gaussians.
    pub fn zeros(n: usize) -> Self {
        Self {
            positions: vec![0.0; 3 * n],
            log_scales: vec![0.0; 3 * n],
            rotations: vec![0.0; 4 * n],
            opacity_logits: vec![0.0; n],
            sh: vec![0.0; SH_STRIDE * n],
            means2d: vec![0.0; 2 * n],
        }
    }

    pub fn len(&self) -> usize {
        self.opacity_logits.len()
    }

    pub fn is_empty(&self) -> bool {
        self.opacity_logits.is_empty()
    }

    /// Checks buffer lengths like [`Gaussians::validate`].
    pub fn validate(&self) -> Result<(), ModelError> {
        let n = self.len();
        check_len("positions", &self.positions, n, 3)?;
        check_len("log_scales", &self.log_scales, n, 3)?;
        check_len("rotations", &self.rotations, n, 4)?;
        check_len("sh", &self.sh, n, SH_STRIDE)?;
        check_len("means2d", &self.means2d, n, 2)
    }

    /// Adds `other` element-wise (e.g. to sum the gradients of several views, in a fixed order).
    pub fn accumulate(&mut self, other: &GaussianGrads) -> Result<(), ModelError> {
        other.validate()?;
        let n = self.len();
        check_len("positions", &other.positions, n, 3)?;
        for (a, b) in [
            (&mut self.positions, &other.positions),
            (&mut self.log_scales, &other.log_scales),
            (&mut self.rotations, &other.rotations),
            (&mut self.opacity_logits, &other.opacity_logits),
            (&mut self.sh, &other.sh),
            (&mut self.means2d, &other.means2d),
        ] {
            a.iter_mut().zip(b).for_each(|(x, y)| *x += *y);
        }
        Ok(())
    }

    /// The densification statistic of the reference: the norm of dL/d(mean2d) in NDC units
    /// (pixel gradient scaled by `width/2`, `height/2`), which the reference compares against its
    /// view-space gradient threshold (2e-4).
    pub fn viewspace_grad_norms(&self, width: u32, height: u32) -> Vec<f32> {
        let (sx, sy) = (0.5 * width as f32, 0.5 * height as f32);
        self.means2d.chunks_exact(2).map(|g| ((g[0] * sx).powi(2) + (g[1] * sy).powi(2)).sqrt()).collect()
    }
}

/// Numerically stable logistic function.
pub fn sigmoid(x: f32) -> f32 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// Inverse of [`sigmoid`] (`ln(y / (1 - y))`), for initialising logits from opacities.
pub fn inverse_sigmoid(y: f32) -> f32 {
    (y / (1.0 - y)).ln()
}

/// Normalises a quaternion `(w, x, y, z)`; returns it with its original norm, or `None` when the
/// norm is (nearly) zero or not finite.
pub fn normalize_quat(q: [f32; 4]) -> Option<([f32; 4], f32)> {
    let n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    if !n2.is_finite() || n2 <= 1e-12 {
        return None;
    }
    let n = n2.sqrt();
    Some(([q[0] / n, q[1] / n, q[2] / n, q[3] / n], n))
}

/// Rotation matrix (row-major, `R[row][col]`) of a unit quaternion `(w, x, y, z)`.
pub fn quat_to_rotmat(q: [f32; 4]) -> [[f32; 3]; 3] {
    let [w, x, y, z] = q;
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// Backward of [`quat_to_rotmat`] composed with normalisation: given dL/dR (row-major) and the
/// raw quaternion's normalised form `qn` and norm, returns dL/dq for the raw quaternion.
pub fn quat_to_rotmat_backward(qn: [f32; 4], norm: f32, v_r: &[[f32; 3]; 3]) -> [f32; 4] {
    let [w, x, y, z] = qn;
    let g = v_r;
    let vw = 2.0 * (-z * g[0][1] + y * g[0][2] + z * g[1][0] - x * g[1][2] - y * g[2][0] + x * g[2][1]);
    let vx = 2.0
        * (y * g[0][1] + z * g[0][2] + y * g[1][0] - 2.0 * x * g[1][1] - w * g[1][2]
            + z * g[2][0]
            + w * g[2][1]
            - 2.0 * x * g[2][2]);
    let vy = 2.0
        * (-2.0 * y * g[0][0] + x * g[0][1] + w * g[0][2] + x * g[1][0] + z * g[1][2] - w * g[2][0]
            + z * g[2][1]
            - 2.0 * y * g[2][2]);
    let vz = 2.0
        * (-2.0 * z * g[0][0] - w * g[0][1] + x * g[0][2] + w * g[1][0] - 2.0 * z * g[1][1]
            + y * g[1][2]
            + x * g[2][0]
            + y * g[2][1]);
    let vn = [vw, vx, vy, vz];
    // qn = q / |q|: dL/dq = (vn - qn (qn . vn)) / |q|.
    let dot = qn[0] * vn[0] + qn[1] * vn[1] + qn[2] * vn[2] + qn[3] * vn[3];
    [
        (vn[0] - qn[0] * dot) / norm,
        (vn[1] - qn[1] * dot) / norm,
        (vn[2] - qn[2] * dot) / norm,
        (vn[3] - qn[3] * dot) / norm,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matmul_t(r: &[[f32; 3]; 3]) -> [[f32; 3]; 3] {
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|k| r[i][k] * r[j][k]).sum();
            }
        }
        m
    }

    #[test]
    fn rotation_matrix_is_orthonormal_and_identity_for_unit_w() {
        let g = {
            let mut g = Gaussians::with_len(2);
            g.rotations[4..8].copy_from_slice(&[0.3, -1.2, 0.7, 2.0]);
            g
        };
        let id = g.rotation_matrix(0).unwrap();
        assert_eq!(id, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        let r = g.rotation_matrix(1).unwrap();
        let rrt = matmul_t(&r);
        for i in 0..3 {
            for j in 0..3 {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((rrt[i][j] - want).abs() < 1e-6, "R R^T[{i}][{j}] = {}", rrt[i][j]);
            }
        }
        // 90 degrees about z maps x to y.
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let rz = quat_to_rotmat([h, 0.0, 0.0, h]);
        assert!((rz[1][0] - 1.0).abs() < 1e-6 && rz[0][0].abs() < 1e-6);
    }

    #[test]
    fn degenerate_quaternions_have_no_rotation() {
        assert!(normalize_quat([0.0; 4]).is_none());
        assert!(normalize_quat([f32::NAN, 0.0, 0.0, 1.0]).is_none());
        assert!(normalize_quat([f32::INFINITY, 0.0, 0.0, 1.0]).is_none());
    }

    #[test]
    fn quaternion_backward_matches_finite_differences() {
        // L = sum(W .* R(normalize(q))) for a fixed W; relative error < 1e-3.
        let wm = [[0.3, -0.5, 0.8], [0.1, 0.9, -0.4], [-0.7, 0.2, 0.6]];
        let loss = |q: [f32; 4]| -> f64 {
            let (qn, _) = normalize_quat(q).unwrap();
            let r = quat_to_rotmat(qn);
            (0..9).map(|k| (wm[k / 3][k % 3] * r[k / 3][k % 3]) as f64).sum()
        };
        let q = [0.8f32, -0.3, 0.5, 1.1];
        let (qn, n) = normalize_quat(q).unwrap();
        let g = quat_to_rotmat_backward(qn, n, &wm);
        let eps = 1e-3;
        for k in 0..4 {
            let (mut qp, mut qm) = (q, q);
            qp[k] += eps;
            qm[k] -= eps;
            let fd = (loss(qp) - loss(qm)) / (2.0 * eps as f64);
            assert!((g[k] as f64 - fd).abs() <= 1e-3 * fd.abs().max(0.1), "q[{k}]: {} vs fd {fd}", g[k]);
        }
    }

    #[test]
    fn sigmoid_is_stable_and_inverts() {
        assert_eq!(sigmoid(-200.0), 0.0);
        assert_eq!(sigmoid(200.0), 1.0);
        assert!((sigmoid(0.0) - 0.5).abs() < 1e-7);
        for y in [0.005f32, 0.1, 0.5, 0.9] {
            assert!((sigmoid(inverse_sigmoid(y)) - y).abs() < 1e-6);
        }
    }

    #[test]
    fn validate_names_the_bad_buffer() {
        let mut g = Gaussians::with_len(3);
        assert!(g.validate().is_ok());
        g.sh.pop();
        let e = g.validate().unwrap_err().to_string();
        assert!(e.contains("`sh` has 143 floats, expected 144"), "{e}");
    }

    #[test]
    fn gather_and_extend_keep_layout() {
        let mut g = Gaussians::with_len(3);
        for i in 0..3 {
            g.positions[3 * i] = i as f32;
            g.sh[SH_STRIDE * i + 5] = 10.0 + i as f32;
        }
        let h = g.gather(&[2, 0, 2]);
        assert_eq!(h.len(), 3);
        assert_eq!(h.positions[0], 2.0);
        assert_eq!(h.positions[3], 0.0);
        assert_eq!(h.sh[SH_STRIDE + 5], 10.0);
        assert_eq!(h.sh[2 * SH_STRIDE + 5], 12.0);
        let mut k = g.clone();
        k.extend_from(&h);
        assert_eq!(k.len(), 6);
        assert!(k.validate().is_ok());
        assert_eq!(k.get(3), g.get(2));
    }

    #[test]
    fn viewspace_norm_uses_ndc_units() {
        let mut gr = GaussianGrads::zeros(1);
        gr.means2d.copy_from_slice(&[1e-6, 0.0]);
        let n = gr.viewspace_grad_norms(400, 300);
        assert!((n[0] - 2e-4).abs() < 1e-10);
    }
}
