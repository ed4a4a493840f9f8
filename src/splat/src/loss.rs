//! Photometric losses of the reference trainer and their gradients: L1, SSIM (11x11 Gaussian
//! window, sigma 1.5, zero padding, C1 = 0.01², C2 = 0.03², as `utils/loss_utils.py`),
//! `loss = (1 - λ) L1 + λ (1 - SSIM)` with λ = 0.2, and PSNR.
//!
//! Images are `[3 (y W + x) + c]` RGB `f32` (the renderer's layout), values nominally in 0..1.
//! Means are accumulated in `f64`; per-pixel arithmetic is `f32` like the GPU's.

use rayon::prelude::*;

/// SSIM window side (pixels).
pub const SSIM_WINDOW: usize = 11;
/// SSIM window Gaussian sigma (pixels).
pub const SSIM_SIGMA: f32 = 1.5;
/// SSIM stabilisers, `(0.01 L)²` and `(0.03 L)²` for dynamic range `L = 1`.
pub const SSIM_C1: f32 = 0.01 * 0.01;
pub const SSIM_C2: f32 = 0.03 * 0.03;
/// Weight of the D-SSIM term in the reference loss.
pub const LAMBDA_DSSIM: f32 = 0.2;

/// Images of mismatched or impossible size.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LossError {
    #[error("{what}: expected {expected} floats ({width}x{height} RGB), found {found}")]
    Size { what: &'static str, expected: usize, found: usize, width: u32, height: u32 },
}

fn check(what: &'static str, img: &[f32], width: u32, height: u32) -> Result<(), LossError> {
    let expected = 3 * width as usize * height as usize;
    if img.len() != expected || expected == 0 {
        return Err(LossError::Size { what, expected, found: img.len(), width, height });
    }
    Ok(())
}

/// Mean absolute difference over all pixels and channels.
pub fn l1(img: &[f32], target: &[f32], width: u32, height: u32) -> Result<f32, LossError> {
    check("image", img, width, height)?;
    check("target", target, width, height)?;
    let s: f64 = img.iter().zip(target).map(|(a, b)| (a - b).abs() as f64).sum();
    Ok((s / img.len() as f64) as f32)
}

/// Mean squared error, as `f64`.
fn mse(img: &[f32], target: &[f32]) -> f64 {
    let s: f64 = img.iter().zip(target).map(|(a, b)| ((a - b) as f64).powi(2)).sum();
    s / img.len() as f64
}

/// PSNR in dB for signals in 0..1: `20 log10(1 / sqrt(MSE))` (infinite for identical images).
pub fn psnr(img: &[f32], target: &[f32], width: u32, height: u32) -> Result<f32, LossError> {
    check("image", img, width, height)?;
    check("target", target, width, height)?;
    Ok((-10.0 * mse(img, target).log10()) as f32)
}

/// The normalised 1D window (the 2D window is its outer product).
pub fn gaussian_window() -> [f32; SSIM_WINDOW] {
    let mut w = [0.0f32; SSIM_WINDOW];
    let half = (SSIM_WINDOW / 2) as f32;
    for (i, v) in w.iter_mut().enumerate() {
        let x = i as f32 - half;
        *v = (-(x * x) / (2.0 * SSIM_SIGMA * SSIM_SIGMA)).exp();
    }
    let s: f32 = w.iter().sum();
    w.iter_mut().for_each(|v| *v /= s);
    w
}

/// Separable 11x11 Gaussian filter of one plane, zero padding, same size (PyTorch's
/// `conv2d(padding = 5)`); its own adjoint since the window is symmetric.
fn blur(src: &[f32], w: usize, h: usize, win: &[f32; SSIM_WINDOW]) -> Vec<f32> {
    let r = SSIM_WINDOW / 2;
    let mut tmp = vec![0.0f32; w * h];
    for y in 0..h {
        let row = &src[y * w..(y + 1) * w];
        for x in 0..w {
            let mut s = 0.0;
            for (k, &wk) in win.iter().enumerate() {
                let xx = x as isize + k as isize - r as isize;
                if xx >= 0 && (xx as usize) < w {
                    s += wk * row[xx as usize];
                }
            }
            tmp[y * w + x] = s;
        }
    }
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut s = 0.0;
            for (k, &wk) in win.iter().enumerate() {
                let yy = y as isize + k as isize - r as isize;
                if yy >= 0 && (yy as usize) < h {
                    s += wk * tmp[yy as usize * w + x];
                }
            }
            out[y * w + x] = s;
        }
    }
    out
}

fn plane(img: &[f32], c: usize) -> Vec<f32> {
    img.iter().skip(c).step_by(3).copied().collect()
}

/// SSIM of one channel: the sum of the SSIM map and, if asked, dSum/dx (per pixel of `x`).
fn ssim_plane(x: &[f32], y: &[f32], w: usize, h: usize, want_grad: bool) -> (f64, Option<Vec<f32>>) {
    let win = gaussian_window();
    let xx: Vec<f32> = x.iter().map(|v| v * v).collect();
    let yy: Vec<f32> = y.iter().map(|v| v * v).collect();
    let xy: Vec<f32> = x.iter().zip(y).map(|(a, b)| a * b).collect();
    let mx = blur(x, w, h, &win);
    let my = blur(y, w, h, &win);
    let exx = blur(&xx, w, h, &win);
    let eyy = blur(&yy, w, h, &win);
    let exy = blur(&xy, w, h, &win);
    let n = w * h;
    let mut sum = 0.0f64;
    let (mut g_m, mut g_xx, mut g_xy) = if want_grad {
        (vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n])
    } else {
        (vec![], vec![], vec![])
    };
    for p in 0..n {
        let (ux, uy) = (mx[p], my[p]);
        let sx = exx[p] - ux * ux;
        let sy = eyy[p] - uy * uy;
        let sxy = exy[p] - ux * uy;
        let a1 = 2.0 * ux * uy + SSIM_C1;
        let a2 = 2.0 * sxy + SSIM_C2;
        let b1 = ux * ux + uy * uy + SSIM_C1;
        let b2 = sx + sy + SSIM_C2;
        let d = b1 * b2;
        let s = a1 * a2 / d;
        sum += s as f64;
        if want_grad {
            // dS/dmu_x, dS/dE[x²], dS/dE[xy] with sx = E[x²] - mu_x², sxy = E[xy] - mu_x mu_y.
            let dn = 2.0 * uy * (a2 - a1);
            let dd = 2.0 * ux * (b2 - b1);
            g_m[p] = (dn - s * dd) / d;
            g_xx[p] = -s * b1 / d;
            g_xy[p] = 2.0 * a1 / d;
        }
    }
    if !want_grad {
        return (sum, None);
    }
    let bm = blur(&g_m, w, h, &win);
    let bxx = blur(&g_xx, w, h, &win);
    let bxy = blur(&g_xy, w, h, &win);
    let grad = (0..n).map(|p| bm[p] + 2.0 * x[p] * bxx[p] + y[p] * bxy[p]).collect();
    (sum, Some(grad))
}

/// Mean SSIM over all pixels and the three channels.
pub fn ssim(img: &[f32], target: &[f32], width: u32, height: u32) -> Result<f32, LossError> {
    check("image", img, width, height)?;
    check("target", target, width, height)?;
    Ok(ssim_mean(img, target, width, height) as f32)
}

/// Mean SSIM accumulated in `f64` (sizes already checked).
fn ssim_mean(img: &[f32], target: &[f32], width: u32, height: u32) -> f64 {
    let (w, h) = (width as usize, height as usize);
    let sums: Vec<f64> = (0..3)
        .into_par_iter()
        .map(|c| ssim_plane(&plane(img, c), &plane(target, c), w, h, false).0)
        .collect();
    sums.iter().sum::<f64>() / (3 * w * h) as f64
}

/// The training loss and its gradient with respect to the rendered image.
#[derive(Clone, Debug, PartialEq)]
pub struct LossOutput {
    /// `(1 - λ) L1 + λ (1 - SSIM)`.
    pub loss: f32,
    pub l1: f32,
    pub ssim: f32,
    /// dLoss/d(image), same layout as the image.
    pub grad: Vec<f32>,
}

/// Reference training loss of `img` (rendered) against `target`, with gradient.
pub fn loss_and_grad(
    img: &[f32],
    target: &[f32],
    width: u32,
    height: u32,
    lambda_dssim: f32,
) -> Result<LossOutput, LossError> {
    check("image", img, width, height)?;
    check("target", target, width, height)?;
    let (w, h) = (width as usize, height as usize);
    let total = img.len();
    let per: Vec<(f64, Vec<f32>)> = (0..3)
        .into_par_iter()
        .map(|c| {
            let (s, g) = ssim_plane(&plane(img, c), &plane(target, c), w, h, true);
            (s, g.unwrap_or_default())
        })
        .collect();
    let ssim = per.iter().map(|(s, _)| s).sum::<f64>() / total as f64;
    let l1 = img.iter().zip(target).map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / total as f64;
    let k_l1 = (1.0 - lambda_dssim) / total as f32;
    let k_ssim = -lambda_dssim / total as f32;
    let mut grad = vec![0.0f32; total];
    for p in 0..w * h {
        for c in 0..3 {
            let i = 3 * p + c;
            let diff = img[i] - target[i];
            let sign = if diff > 0.0 {
                1.0
            } else if diff < 0.0 {
                -1.0
            } else {
                0.0
            };
            grad[i] = k_l1 * sign + k_ssim * per[c].1[p];
        }
    }
    let loss = (1.0 - lambda_dssim as f64) * l1 + lambda_dssim as f64 * (1.0 - ssim);
    Ok(LossOutput { loss: loss as f32, l1: l1 as f32, ssim: ssim as f32, grad })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn noise(w: u32, h: u32, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..3 * w * h).map(|_| rng.gen_range(0.0..1.0)).collect()
    }

    #[test]
    fn ssim_of_an_image_with_itself_is_one() {
        let a = noise(40, 30, 1);
        let s = ssim(&a, &a, 40, 30).unwrap();
        assert!((s - 1.0).abs() < 1e-6, "{s}");
        let out = loss_and_grad(&a, &a, 40, 30, LAMBDA_DSSIM).unwrap();
        assert!(out.loss.abs() < 1e-6);
        // A maximum: the SSIM gradient vanishes (and sign(0) = 0 for L1).
        assert!(out.grad.iter().all(|g| g.abs() < 1e-6));
    }

    #[test]
    fn ssim_drops_for_noise_and_is_symmetric() {
        let a = noise(32, 24, 2);
        let b = noise(32, 24, 3);
        let s_ab = ssim(&a, &b, 32, 24).unwrap();
        let s_ba = ssim(&b, &a, 32, 24).unwrap();
        assert!(s_ab < 0.2, "{s_ab}");
        assert!((s_ab - s_ba).abs() < 1e-6);
    }

    #[test]
    fn window_is_normalised_and_symmetric() {
        let w = gaussian_window();
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        for i in 0..SSIM_WINDOW {
            assert_eq!(w[i], w[SSIM_WINDOW - 1 - i]);
        }
        // Centre weight of the sigma-1.5 window: 1 / sum_k exp(-k²/4.5), k = -5..5.
        assert!((w[5] - 0.266_011).abs() < 1e-5, "{}", w[5]);
    }

    #[test]
    fn psnr_known_values() {
        let a = vec![0.5f32; 3 * 8 * 6];
        let b: Vec<f32> = a.iter().map(|v| v + 0.1).collect();
        // MSE 0.01 -> 20 dB.
        assert!((psnr(&a, &b, 8, 6).unwrap() - 20.0).abs() < 1e-3);
        let c: Vec<f32> = a.iter().map(|v| v - 0.01).collect();
        assert!((psnr(&a, &c, 8, 6).unwrap() - 40.0).abs() < 1e-2);
        assert!((l1(&a, &b, 8, 6).unwrap() - 0.1).abs() < 1e-6);
        assert_eq!(psnr(&a, &a, 8, 6).unwrap(), f32::INFINITY);
    }

    #[test]
    fn size_mismatch_is_an_error() {
        let a = vec![0.0f32; 3 * 4 * 4];
        let e = ssim(&a, &a[..45], 4, 4).unwrap_err().to_string();
        assert_eq!(e, "target: expected 48 floats (4x4 RGB), found 45");
        assert!(loss_and_grad(&a, &a, 4, 5, 0.2).is_err());
    }

    #[test]
    fn loss_gradient_matches_finite_differences() {
        // 16x12 random images, target offset so that |img - target| > 0.05 > eps everywhere
        // (L1 is smooth there). Central differences with eps 1e-2 on 60 random pixel channels;
        // relative error of the gradient vector < 1e-2, each entry within 5e-3 of max |fd|.
        let (w, h) = (16u32, 12u32);
        let img = noise(w, h, 4);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let target: Vec<f32> = img
            .iter()
            .map(|&v| {
                let d = rng.gen_range(0.05..0.3f32);
                if rng.gen_bool(0.5) {
                    v + d
                } else {
                    v - d
                }
            })
            .collect();
        let out = loss_and_grad(&img, &target, w, h, LAMBDA_DSSIM).unwrap();
        let f = |im: &[f32]| -> f64 {
            let l1 = im.iter().zip(&target).map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / im.len() as f64;
            0.8 * l1 + 0.2 * (1.0 - ssim_mean(im, &target, w, h))
        };
        assert!((f(&img) - out.loss as f64).abs() < 1e-6);
        let eps = 1e-2f32;
        let (mut num, mut den, mut max_fd) = (0.0f64, 0.0f64, 0.0f64);
        let mut pairs = vec![];
        for _ in 0..60 {
            let i = rng.gen_range(0..img.len());
            let (mut p, mut m) = (img.clone(), img.clone());
            p[i] += eps;
            m[i] -= eps;
            let fd = (f(&p) - f(&m)) / (2.0 * eps as f64);
            let g = out.grad[i] as f64;
            num += (g - fd).powi(2);
            den += fd.powi(2);
            max_fd = max_fd.max(fd.abs());
            pairs.push((i, g, fd));
        }
        let rel = (num / den).sqrt();
        assert!(rel < 1e-2, "relative error {rel}");
        for (i, g, fd) in pairs {
            assert!((g - fd).abs() < 5e-3 * max_fd, "pixel {i}: {g} vs fd {fd}");
        }
    }
}
