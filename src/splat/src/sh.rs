//! Real spherical harmonics up to degree 3, as the reference 3DGS evaluates view-dependent colour,
//! and their backward pass.
//!
//! Colour of one channel: `max(0, sum_k basis_k(dir) * sh[3k + c] + 0.5)` with `dir` the unit
//! vector from the camera centre to the Gaussian, `k < (degree+1)²`. Basis functions and their
//! order (and signs) are those of the reference (`computeColorFromSH`). A clamped channel (sum
//! below zero) passes no gradient.

use super::model::{SH_COEFFS, SH_STRIDE};

pub const C0: f32 = 0.282_094_791_773_878_14_f64 as f32;
pub const C1: f32 = 0.488_602_511_902_919_9_f64 as f32;
pub const C2: [f32; 5] = [
    1.092_548_430_592_079_2_f64 as f32,
    -1.092_548_430_592_079_2_f64 as f32,
    0.315_391_565_252_520_05_f64 as f32,
    -1.092_548_430_592_079_2_f64 as f32,
    0.546_274_215_296_039_6_f64 as f32,
];
pub const C3: [f32; 7] = [
    -0.590_043_589_926_643_5_f64 as f32,
    2.890_611_442_640_554_f64 as f32,
    -0.457_045_799_464_465_8_f64 as f32,
    0.373_176_332_590_115_4_f64 as f32,
    -0.457_045_799_464_465_8_f64 as f32,
    1.445_305_721_320_277_f64 as f32,
    -0.590_043_589_926_643_5_f64 as f32,
];

/// Number of coefficients per channel used at `degree` (`(degree+1)²`, degree clamped to 3).
pub const fn num_coeffs(degree: u32) -> usize {
    let d = if degree > 3 { 3 } else { degree } as usize;
    (d + 1) * (d + 1)
}

/// SH DC coefficient whose degree-0 colour is `rgb` (the reference's `RGB2SH`).
pub fn rgb_to_sh_dc(rgb: f32) -> f32 {
    (rgb - 0.5) / C0
}

/// Basis values at the unit direction `d`; entries beyond `num_coeffs(degree)` are zero.
pub fn basis(degree: u32, d: [f32; 3]) -> [f32; SH_COEFFS] {
    let [x, y, z] = d;
    let mut b = [0.0; SH_COEFFS];
    b[0] = C0;
    if degree >= 1 {
        b[1] = -C1 * y;
        b[2] = C1 * z;
        b[3] = -C1 * x;
    }
    if degree >= 2 {
        let (xx, yy, zz) = (x * x, y * y, z * z);
        b[4] = C2[0] * x * y;
        b[5] = C2[1] * y * z;
        b[6] = C2[2] * (2.0 * zz - xx - yy);
        b[7] = C2[3] * x * z;
        b[8] = C2[4] * (xx - yy);
        if degree >= 3 {
            b[9] = C3[0] * y * (3.0 * xx - yy);
            b[10] = C3[1] * x * y * z;
            b[11] = C3[2] * y * (4.0 * zz - xx - yy);
            b[12] = C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
            b[13] = C3[4] * x * (4.0 * zz - xx - yy);
            b[14] = C3[5] * z * (xx - yy);
            b[15] = C3[6] * x * (xx - 3.0 * yy);
        }
    }
    b
}

/// Partial derivatives of [`basis`] with respect to the direction components `(x, y, z)`
/// (treated as independent): `out[k] = d basis_k / d(x, y, z)`.
pub fn basis_grad(degree: u32, d: [f32; 3]) -> [[f32; 3]; SH_COEFFS] {
    let [x, y, z] = d;
    let mut g = [[0.0; 3]; SH_COEFFS];
    if degree >= 1 {
        g[1] = [0.0, -C1, 0.0];
        g[2] = [0.0, 0.0, C1];
        g[3] = [-C1, 0.0, 0.0];
    }
    if degree >= 2 {
        g[4] = [C2[0] * y, C2[0] * x, 0.0];
        g[5] = [0.0, C2[1] * z, C2[1] * y];
        g[6] = [-2.0 * C2[2] * x, -2.0 * C2[2] * y, 4.0 * C2[2] * z];
        g[7] = [C2[3] * z, 0.0, C2[3] * x];
        g[8] = [2.0 * C2[4] * x, -2.0 * C2[4] * y, 0.0];
        if degree >= 3 {
            let (xx, yy, zz) = (x * x, y * y, z * z);
            g[9] = [6.0 * C3[0] * x * y, C3[0] * (3.0 * xx - 3.0 * yy), 0.0];
            g[10] = [C3[1] * y * z, C3[1] * x * z, C3[1] * x * y];
            g[11] = [-2.0 * C3[2] * x * y, C3[2] * (4.0 * zz - xx - 3.0 * yy), 8.0 * C3[2] * y * z];
            g[12] = [-6.0 * C3[3] * x * z, -6.0 * C3[3] * y * z, C3[3] * (6.0 * zz - 3.0 * xx - 3.0 * yy)];
            g[13] = [C3[4] * (4.0 * zz - 3.0 * xx - yy), -2.0 * C3[4] * x * y, 8.0 * C3[4] * x * z];
            g[14] = [2.0 * C3[5] * x * z, -2.0 * C3[5] * y * z, C3[5] * (xx - yy)];
            g[15] = [C3[6] * (3.0 * xx - 3.0 * yy), -6.0 * C3[6] * x * y, 0.0];
        }
    }
    g
}

/// Unit vector of `v` and `|v|`; a zero vector gives `([0; 3], 0)` (then only the DC term acts).
fn normalize(v: [f32; 3]) -> ([f32; 3], f32) {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if n > 0.0 {
        ([v[0] / n, v[1] / n, v[2] / n], n)
    } else {
        ([0.0; 3], 0.0)
    }
}

/// Colour of one Gaussian seen along `view_dir` (camera centre → Gaussian, any length), from its
/// 48 SH floats. Returns the clamped colour and which channels were clamped at zero.
pub fn eval_color(degree: u32, sh: &[f32], view_dir: [f32; 3]) -> ([f32; 3], [bool; 3]) {
    debug_assert!(sh.len() >= SH_STRIDE);
    let (d, _) = normalize(view_dir);
    let b = basis(degree, d);
    let n = num_coeffs(degree);
    let mut rgb = [0.0; 3];
    let mut clamped = [false; 3];
    for c in 0..3 {
        let mut s = 0.0;
        for k in 0..n {
            s += b[k] * sh[3 * k + c];
        }
        let v = s + 0.5;
        clamped[c] = v < 0.0;
        // Not `max(0)`: a NaN must stay NaN so that projection culls the Gaussian.
        rgb[c] = if clamped[c] { 0.0 } else { v };
    }
    (rgb, clamped)
}

/// Backward of [`eval_color`]: given dL/d(colour), writes dL/d(sh) into `v_sh` (48 floats,
/// overwritten; zero beyond the active degree) and returns dL/d(view_dir).
pub fn eval_color_backward(
    degree: u32,
    sh: &[f32],
    view_dir: [f32; 3],
    v_color: [f32; 3],
    v_sh: &mut [f32],
) -> [f32; 3] {
    let (d, len) = normalize(view_dir);
    let b = basis(degree, d);
    let n = num_coeffs(degree);
    let (_, clamped) = eval_color(degree, sh, view_dir);
    let vc = [
        if clamped[0] { 0.0 } else { v_color[0] },
        if clamped[1] { 0.0 } else { v_color[1] },
        if clamped[2] { 0.0 } else { v_color[2] },
    ];
    v_sh[..SH_STRIDE].fill(0.0);
    for k in 0..n {
        for c in 0..3 {
            v_sh[3 * k + c] = b[k] * vc[c];
        }
    }
    if degree == 0 || len == 0.0 {
        return [0.0; 3];
    }
    // dL/d(unit dir).
    let bg = basis_grad(degree, d);
    let mut v_d = [0.0f32; 3];
    for k in 1..n {
        let s = sh[3 * k] * vc[0] + sh[3 * k + 1] * vc[1] + sh[3 * k + 2] * vc[2];
        for a in 0..3 {
            v_d[a] += bg[k][a] * s;
        }
    }
    // Through normalisation: (I - d d^T) / |v|.
    let dot = d[0] * v_d[0] + d[1] * v_d[1] + d[2] * v_d[2];
    [(v_d[0] - d[0] * dot) / len, (v_d[1] - d[1] * dot) / len, (v_d[2] - d[2] * dot) / len]
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn degree_zero_colour_is_c0_dc_plus_half() {
        let mut sh = [0.0f32; SH_STRIDE];
        sh[0] = 1.0;
        sh[1] = -0.5;
        sh[2] = -10.0;
        sh[5] = 7.0; // a degree-1 coefficient: ignored at degree 0
        let (rgb, clamped) = eval_color(0, &sh, [0.3, -0.2, 1.0]);
        assert!((rgb[0] - (C0 + 0.5)).abs() < 1e-7);
        assert!((rgb[1] - (0.5 - 0.5 * C0)).abs() < 1e-7);
        assert_eq!(rgb[2], 0.0);
        assert_eq!(clamped, [false, false, true]);
        assert!((rgb_to_sh_dc(0.8) * C0 + 0.5 - 0.8).abs() < 1e-6);
    }

    #[test]
    fn basis_matches_known_values() {
        // Along +z only the zonal terms are non-zero: Y_2 = C1, Y_6 = 2 C2[2], Y_12 = 2 C3[3].
        let b = basis(3, [0.0, 0.0, 1.0]);
        let mut want = [0.0f32; 16];
        want[0] = C0;
        want[2] = C1;
        want[6] = 2.0 * C2[2];
        want[12] = 2.0 * C3[3];
        for k in 0..16 {
            assert!((b[k] - want[k]).abs() < 1e-7, "k={k}: {} vs {}", b[k], want[k]);
        }
        assert_eq!(num_coeffs(0), 1);
        assert_eq!(num_coeffs(1), 4);
        assert_eq!(num_coeffs(2), 9);
        assert_eq!(num_coeffs(3), 16);
        // Orthonormality spot check: the integral of Y_k^2 over the sphere is 1 (Monte Carlo,
        // 20k seeded samples, 5 % tolerance).
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut acc = [0.0f64; 16];
        let n = 20_000;
        for _ in 0..n {
            let z: f32 = rng.gen_range(-1.0..1.0);
            let phi: f32 = rng.gen_range(0.0..std::f32::consts::TAU);
            let r = (1.0 - z * z).sqrt();
            let b = basis(3, [r * phi.cos(), r * phi.sin(), z]);
            for k in 0..16 {
                acc[k] += (b[k] as f64).powi(2);
            }
        }
        for (k, a) in acc.iter().enumerate() {
            let integral = a / n as f64 * 4.0 * std::f64::consts::PI;
            assert!((integral - 1.0).abs() < 0.05, "k={k}: {integral}");
        }
    }

    #[test]
    fn colour_backward_matches_finite_differences() {
        // Random SH and direction; L = v_color . colour. Relative error < 1e-3 for dL/dsh and
        // dL/ddir (central differences, eps 1e-3, f64 accumulation).
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for degree in 0..=3u32 {
            let mut sh = [0.0f32; SH_STRIDE];
            for (k, v) in sh.iter_mut().enumerate() {
                *v = if k < 3 { rng.gen_range(0.5..1.0) } else { rng.gen_range(-0.2..0.2) };
            }
            let dir = [rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(1.0..2.0f32)];
            let vc = [0.7f32, -1.3, 0.4];
            let loss = |sh: &[f32], dir: [f32; 3]| -> f64 {
                let (c, _) = eval_color(degree, sh, dir);
                (0..3).map(|i| (vc[i] * c[i]) as f64).sum()
            };
            let mut v_sh = [0.0f32; SH_STRIDE];
            let v_dir = eval_color_backward(degree, &sh, dir, vc, &mut v_sh);
            let eps = 1e-3f32;
            for k in 0..SH_STRIDE {
                let (mut p, mut m) = (sh, sh);
                p[k] += eps;
                m[k] -= eps;
                let fd = (loss(&p, dir) - loss(&m, dir)) / (2.0 * eps as f64);
                assert!((v_sh[k] as f64 - fd).abs() < 1e-3 * fd.abs().max(0.1), "deg {degree} sh[{k}]");
            }
            for a in 0..3 {
                let (mut p, mut m) = (dir, dir);
                p[a] += eps;
                m[a] -= eps;
                let fd = (loss(&sh, p) - loss(&sh, m)) / (2.0 * eps as f64);
                assert!(
                    (v_dir[a] as f64 - fd).abs() < 1e-3 * fd.abs().max(0.1),
                    "deg {degree} dir[{a}]: {} vs {fd}",
                    v_dir[a]
                );
            }
        }
    }

    #[test]
    fn clamped_channel_has_no_gradient() {
        let mut sh = [0.0f32; SH_STRIDE];
        sh[0] = -5.0;
        let mut v_sh = [1.0f32; SH_STRIDE];
        eval_color_backward(3, &sh, [0.0, 0.0, 1.0], [1.0, 1.0, 1.0], &mut v_sh);
        assert!(v_sh.iter().step_by(3).all(|&v| v == 0.0));
        assert!(v_sh[1] > 0.0);
    }
}
