//! The pixel features of the classical detector: a fixed bank of colour and Gaussian-derivative
//! filters (the feature set of ilastik's pixel classification), computed on the working-resolution
//! frame. The pixel forest of the classical model is fitted on exactly these values
//! ([`super::fit`]), so a change here needs a refit (`scripts/fit_classical.py`).
//!
//! Features, in order ([`PIXEL_FEATURES`] = 44), with `L = (r + g + b) / 3` and `v = max(r, g, b)`
//! (sRGB, 0..1):
//! - 0–5: `r, g, b, v, r / s, g / s` with `s = r + g + b + 0.001`;
//! - for each scale sigma of [`SCALES`] (1, 2, 4, 8 px), 9 features: the Gaussian-smoothed `L`, `L`
//!   minus it, the gradient magnitude, the Laplacian of Gaussian, the smoothed `r`, `g` and `b`,
//!   and the two eigenvalues of the Hessian of the smoothed `L` (larger first);
//! - 42: `v` over its 31x31 box mean, 43: `v` over the 31x31 maximum of its 5x5 box mean (how bright
//!   a pixel is relative to the brightest surroundings: sunlit versus shaded).
//!
//! Kernels are sampled Gaussians (and their analytic first and second derivatives) truncated at
//! 4 sigma, normalised to sum 1; borders reflect (`d c b a | a b c d`). All filters are separable.

use image::RgbImage;
use rayon::prelude::*;

/// Scales of the Gaussian filters, pixels of the working frame.
pub const SCALES: [f32; 4] = [1.0, 2.0, 4.0, 8.0];
/// Number of pixel features.
pub const PIXEL_FEATURES: usize = 6 + 9 * SCALES.len() + 2;

/// Feature planes of one frame: `planes[k][y * w + x]` is feature `k` of pixel `(x, y)`.
pub struct PixelFeatures {
    pub w: usize,
    pub h: usize,
    pub planes: Vec<Vec<f32>>,
}

impl PixelFeatures {
    /// The features of every pixel of `img`.
    pub fn new(img: &RgbImage) -> Self {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let ch: Vec<Vec<f32>> = (0..3)
            .map(|c| img.as_raw().iter().skip(c).step_by(3).map(|&v| f32::from(v) / 255.0).collect())
            .collect();
        let (r, g, b) = (&ch[0], &ch[1], &ch[2]);
        let n = w * h;
        let v: Vec<f32> = (0..n).map(|i| r[i].max(g[i]).max(b[i])).collect();
        let s: Vec<f32> = (0..n).map(|i| r[i] + g[i] + b[i] + 1e-3).collect();
        let l: Vec<f32> = (0..n).map(|i| (r[i] + g[i] + b[i]) / 3.0).collect();
        let mut planes = vec![
            r.clone(),
            g.clone(),
            b.clone(),
            v.clone(),
            (0..n).map(|i| r[i] / s[i]).collect(),
            (0..n).map(|i| g[i] / s[i]).collect(),
        ];
        for &sigma in &SCALES {
            let [k0, k1, k2] = gaussian_kernels(sigma);
            let h0 = horizontal(&l, w, h, &k0);
            let h1 = horizontal(&l, w, h, &k1);
            let h2 = horizontal(&l, w, h, &k2);
            let sm = vertical(&h0, w, h, &k0);
            let gx = vertical(&h1, w, h, &k0);
            let gy = vertical(&h0, w, h, &k1);
            let gxx = vertical(&h2, w, h, &k0);
            let gyy = vertical(&h0, w, h, &k2);
            let gxy = vertical(&h1, w, h, &k1);
            planes.push(sm.clone());
            planes.push((0..n).map(|i| l[i] - sm[i]).collect());
            planes.push((0..n).map(|i| (gx[i] * gx[i] + gy[i] * gy[i]).sqrt()).collect());
            planes.push((0..n).map(|i| gxx[i] + gyy[i]).collect());
            for c in &ch {
                planes.push(vertical(&horizontal(c, w, h, &k0), w, h, &k0));
            }
            let (mut e1, mut e2) = (vec![0.0; n], vec![0.0; n]);
            for i in 0..n {
                let tr = (gxx[i] + gyy[i]) / 2.0;
                let d = (((gxx[i] - gyy[i]) / 2.0).powi(2) + gxy[i] * gxy[i]).sqrt();
                e1[i] = tr + d;
                e2[i] = tr - d;
            }
            planes.push(e1);
            planes.push(e2);
        }
        let box31 = box_mean(&v, w, h, 15);
        planes.push((0..n).map(|i| v[i] / (box31[i] + 1e-3)).collect());
        let max31 = max_filter(&box_mean(&v, w, h, 2), w, h, 15);
        planes.push((0..n).map(|i| v[i] / (max31[i] + 1e-3)).collect());
        debug_assert_eq!(planes.len(), PIXEL_FEATURES);
        Self { w, h, planes }
    }

    /// Feature `k` of pixel `i` (row-major index).
    #[inline]
    pub fn get(&self, i: usize, k: usize) -> f32 {
        self.planes[k][i]
    }
}

/// Index `i` reflected into `0..n` (half-sample symmetric: `-1 -> 0`, `n -> n - 1`), periodic
/// for offsets beyond one reflection.
#[inline]
fn reflect(i: isize, n: usize) -> usize {
    let p = 2 * n as isize;
    let i = i.rem_euclid(p);
    if i >= n as isize {
        (p - 1 - i) as usize
    } else {
        i as usize
    }
}

/// Sampled Gaussian of `sigma` truncated at `4 sigma`, normalised to sum 1, and its first and
/// second derivatives (index `k` is offset `k - radius`).
pub fn gaussian_kernels(sigma: f32) -> [Vec<f32>; 3] {
    let r = (4.0 * sigma + 0.5) as isize;
    let s2 = f64::from(sigma).powi(2);
    let g: Vec<f64> = (-r..=r).map(|x| (-(x * x) as f64 / (2.0 * s2)).exp()).collect();
    let sum: f64 = g.iter().sum();
    let g: Vec<f64> = g.iter().map(|v| v / sum).collect();
    let d1 = (-r..=r).zip(&g).map(|(x, g)| (-(x as f64) / s2 * g) as f32).collect();
    let d2 = (-r..=r).zip(&g).map(|(x, g)| (((x * x) as f64 / (s2 * s2) - 1.0 / s2) * g) as f32).collect();
    [g.iter().map(|&v| v as f32).collect(), d1, d2]
}

/// Correlates each row with `k` (centre at `k.len() / 2`).
fn horizontal(src: &[f32], w: usize, h: usize, k: &[f32]) -> Vec<f32> {
    let r = (k.len() / 2) as isize;
    let mut out = vec![0.0; w * h];
    out.par_chunks_mut(w.max(1)).enumerate().for_each(|(y, row)| {
        let s = &src[y * w..(y + 1) * w];
        for (x, o) in row.iter_mut().enumerate() {
            let mut acc = 0.0;
            if x as isize >= r && (x as isize + r) < w as isize {
                let base = x - r as usize;
                for (kk, kv) in k.iter().enumerate() {
                    acc += kv * s[base + kk];
                }
            } else {
                for (kk, kv) in k.iter().enumerate() {
                    acc += kv * s[reflect(x as isize + kk as isize - r, w)];
                }
            }
            *o = acc;
        }
    });
    out
}

/// Correlates each column with `k`.
fn vertical(src: &[f32], w: usize, h: usize, k: &[f32]) -> Vec<f32> {
    let r = (k.len() / 2) as isize;
    let mut out = vec![0.0; w * h];
    out.par_chunks_mut(w.max(1)).enumerate().for_each(|(y, row)| {
        for (kk, kv) in k.iter().enumerate() {
            let sy = reflect(y as isize + kk as isize - r, h);
            let s = &src[sy * w..(sy + 1) * w];
            for (o, v) in row.iter_mut().zip(s) {
                *o += kv * v;
            }
        }
    });
    out
}

/// Mean over the `(2r + 1)^2` box around each pixel (borders reflect).
pub fn box_mean(src: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
    let k = vec![1.0 / (2 * r + 1) as f32; 2 * r + 1];
    vertical(&horizontal(src, w, h, &k), w, h, &k)
}

/// Maximum over the `(2r + 1)^2` box around each pixel (borders reflect).
pub fn max_filter(src: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
    let r = r as isize;
    let mut tmp = vec![0.0; w * h];
    tmp.par_chunks_mut(w.max(1)).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            *o = (-r..=r).map(|d| src[y * w + reflect(x as isize + d, w)]).fold(f32::MIN, f32::max);
        }
    });
    let mut out = vec![0.0; w * h];
    out.par_chunks_mut(w.max(1)).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            *o = (-r..=r).map(|d| tmp[reflect(y as isize + d, h) * w + x]).fold(f32::MIN, f32::max);
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    #[test]
    fn reflect_is_half_sample_symmetric() {
        let got: Vec<usize> = (-3..7).map(|i| reflect(i, 4)).collect();
        assert_eq!(got, vec![2, 1, 0, 0, 1, 2, 3, 3, 2, 1]);
        assert_eq!(reflect(-5, 1), 0);
    }

    #[test]
    fn kernels_are_normalised_and_differentiate_polynomials() {
        for sigma in SCALES {
            let [g, d1, d2] = gaussian_kernels(sigma);
            let r = (g.len() / 2) as f32;
            let xs: Vec<f32> = (0..g.len()).map(|k| k as f32 - r).collect();
            assert!((g.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            // Correlating x with the derivative kernel of a Gaussian gives -1 x the slope... up to
            // truncation: sum_k d1[k] * x_k = -sum x^2 g / sigma^2 = -(variance of the sampled,
            // truncated Gaussian) / sigma^2, close to -1.
            let s1: f32 = d1.iter().zip(&xs).map(|(d, x)| d * x).sum();
            assert!((s1 + 1.0).abs() < 0.02, "sigma {sigma}: {s1}");
            // The second-derivative kernel on x^2 gives ~2 and on a constant ~0.
            let s2: f32 = d2.iter().zip(&xs).map(|(d, x)| d * x * x).sum();
            assert!((s2 - 2.0).abs() < 0.05, "sigma {sigma}: {s2}");
            assert!(d2.iter().sum::<f32>().abs() < 0.02);
        }
    }

    #[test]
    fn flat_frame_has_no_structure() {
        let img = RgbImage::from_pixel(40, 30, Rgb([120, 90, 60]));
        let f = PixelFeatures::new(&img);
        assert_eq!(f.planes.len(), PIXEL_FEATURES);
        let i = 15 * 40 + 20;
        let (r, g, b) = (120.0 / 255.0, 90.0 / 255.0, 60.0 / 255.0);
        assert!((f.get(i, 0) - r).abs() < 1e-6 && (f.get(i, 3) - r).abs() < 1e-6);
        for (k, sigma) in SCALES.iter().enumerate() {
            let base = 6 + 9 * k;
            assert!((f.get(i, base) - (r + g + b) / 3.0).abs() < 1e-5, "sigma {sigma}");
            for d in [1, 2, 3, 7, 8] {
                assert!(f.get(i, base + d).abs() < 1e-4, "sigma {sigma} feature {}", base + d);
            }
            assert!((f.get(i, base + 4) - r).abs() < 1e-5);
        }
        assert!((f.get(i, 42) - r / (r + 1e-3)).abs() < 1e-5);
    }

    #[test]
    fn ramp_gradient_and_bright_spot_hessian() {
        // L rises by 1/255 per pixel in x: gradient magnitude ~1/255 away from the borders.
        let img = RgbImage::from_fn(64, 48, |x, _| Rgb([x as u8 * 2, x as u8 * 2, x as u8 * 2]));
        let f = PixelFeatures::new(&img);
        let i = 24 * 64 + 32;
        for k in 0..SCALES.len() {
            let gm = f.get(i, 6 + 9 * k + 2);
            assert!((gm - 2.0 / 255.0).abs() < 2e-4, "scale {k}: {gm}");
        }
        // A bright dot is a maximum: both Hessian eigenvalues negative, Laplacian negative.
        let img =
            RgbImage::from_fn(41, 41, |x, y| if (x, y) == (20, 20) { Rgb([255; 3]) } else { Rgb([0; 3]) });
        let f = PixelFeatures::new(&img);
        let c = 20 * 41 + 20;
        for k in 0..SCALES.len() {
            let base = 6 + 9 * k;
            assert!(f.get(c, base + 3) < 0.0 && f.get(c, base + 7) < 0.0 && f.get(c, base + 8) < 0.0);
            assert!(f.get(c, base + 7) >= f.get(c, base + 8));
        }
    }

    #[test]
    fn max_filter_and_box_mean_hand_computed() {
        let src: Vec<f32> = (0..25).map(|i| i as f32).collect();
        let m = max_filter(&src, 5, 5, 1);
        assert_eq!(m[0], 6.0);
        assert_eq!(m[12], 18.0);
        assert_eq!(m[24], 24.0);
        let b = box_mean(&src, 5, 5, 1);
        assert!((b[12] - 12.0).abs() < 1e-5);
        // Corner (0, 0): reflected rows/cols {0, 0, 1}: mean of 0,0,1,0,0,1,5,5,6 (x3 weights).
        let e = (0.0 + 0.0 + 1.0 + 0.0 + 0.0 + 1.0 + 5.0 + 5.0 + 6.0) / 9.0;
        assert!((b[0] - e).abs() < 1e-5, "{}", b[0]);
    }
}
