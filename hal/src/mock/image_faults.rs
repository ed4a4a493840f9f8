//! The picture faults a [`MockCamera`](super::MockCamera) injects (`blur_rate`,
//! `overexpose_rate`, `underexpose_rate`, `wind_rate` of [`MockCameraFaults`](crate::MockCameraFaults)):
//! pure functions on a frame's 8-bit pixels, any number of interleaved channels.
//!
//! - [`blur`]: separable Gaussian of `sigma` pixels, edges clamped — a lens out of focus.
//! - [`gain`]: every value times `factor`, rounded and clipped to 0..=255 — an exposure or
//!   gain that is wrong for the scene (light changed, auto-exposure failed).
//! - [`shift`]: the picture displaced by `(dx, dy)` pixels, bilinear, edges clamped — the canopy
//!   moved by the wind between this exposure and the one before or after it. The quality gate
//!   shoots each camera twice in a burst and sees exactly this difference between them.

use crate::camera::FrameData;

/// `frame` blurred by a Gaussian of standard deviation `sigma` pixels (kernel radius 3 sigma);
/// unchanged for `sigma <= 0`.
pub fn blur(frame: &mut FrameData, sigma: f64) {
    if !(sigma > 0.0 && sigma.is_finite()) {
        return;
    }
    let r = (3.0 * sigma).ceil().min(256.0) as i64;
    let k: Vec<f64> = (-r..=r).map(|i| (-((i * i) as f64) / (2.0 * sigma * sigma)).exp()).collect();
    let ks: f64 = k.iter().sum();
    let k: Vec<f64> = k.iter().map(|v| v / ks).collect();
    let (w, h, c) = (frame.width as i64, frame.height as i64, frame.format.bytes_per_pixel() as i64);
    if w == 0 || h == 0 || frame.data.len() as i64 != w * h * c {
        return;
    }
    let src: Vec<f64> = frame.data.iter().map(|&v| f64::from(v)).collect();
    let mut tmp = vec![0.0; src.len()];
    for y in 0..h {
        for x in 0..w {
            for ch in 0..c {
                let mut acc = 0.0;
                for (j, kv) in k.iter().enumerate() {
                    let sx = (x + j as i64 - r).clamp(0, w - 1);
                    acc += kv * src[((y * w + sx) * c + ch) as usize];
                }
                tmp[((y * w + x) * c + ch) as usize] = acc;
            }
        }
    }
    for y in 0..h {
        for x in 0..w {
            for ch in 0..c {
                let mut acc = 0.0;
                for (j, kv) in k.iter().enumerate() {
                    let sy = (y + j as i64 - r).clamp(0, h - 1);
                    acc += kv * tmp[((sy * w + x) * c + ch) as usize];
                }
                frame.data[((y * w + x) * c + ch) as usize] = acc.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

/// Every value of `frame` times `factor`, rounded and clipped to 0..=255.
pub fn gain(frame: &mut FrameData, factor: f64) {
    for v in &mut frame.data {
        *v = (f64::from(*v) * factor).round().clamp(0.0, 255.0) as u8;
    }
}

/// `frame` displaced by `(dx, dy)` pixels: output pixel `(x, y)` is the input at
/// `(x - dx, y - dy)`, bilinear, edges clamped.
pub fn shift(frame: &mut FrameData, dx: f64, dy: f64) {
    let (w, h, c) = (frame.width as usize, frame.height as usize, frame.format.bytes_per_pixel());
    if w == 0 || h == 0 || frame.data.len() != w * h * c || !(dx.is_finite() && dy.is_finite()) {
        return;
    }
    let src = frame.data.clone();
    let at = |x: i64, y: i64, ch: usize| -> f64 {
        let x = x.clamp(0, w as i64 - 1) as usize;
        let y = y.clamp(0, h as i64 - 1) as usize;
        f64::from(src[(y * w + x) * c + ch])
    };
    for y in 0..h {
        for x in 0..w {
            let sx = x as f64 - dx;
            let sy = y as f64 - dy;
            let (x0, y0) = (sx.floor(), sy.floor());
            let (fx, fy) = (sx - x0, sy - y0);
            let (x0, y0) = (x0 as i64, y0 as i64);
            for ch in 0..c {
                let v = (1.0 - fy) * ((1.0 - fx) * at(x0, y0, ch) + fx * at(x0 + 1, y0, ch))
                    + fy * ((1.0 - fx) * at(x0, y0 + 1, ch) + fx * at(x0 + 1, y0 + 1, ch));
                frame.data[(y * w + x) * c + ch] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::PixelFormat;

    fn mono(w: u32, h: u32, f: impl Fn(u32, u32) -> u8) -> FrameData {
        let data = (0..h).flat_map(|y| (0..w).map(move |x| (x, y))).map(|(x, y)| f(x, y)).collect();
        FrameData::new(w, h, PixelFormat::Mono8, data).expect("frame")
    }

    #[test]
    fn blur_keeps_flat_frames_and_smooths_edges() {
        let mut flat = mono(8, 8, |_, _| 77);
        blur(&mut flat, 2.0);
        assert!(flat.data.iter().all(|&v| v == 77));
        let mut step = mono(16, 4, |x, _| if x < 8 { 0 } else { 200 });
        blur(&mut step, 1.0);
        let row: Vec<u8> = step.data[..16].to_vec();
        assert!(row[0] == 0 && row[15] == 200 && row[7] > 0 && row[8] < 200, "{row:?}");
        assert!(row.windows(2).all(|p| p[0] <= p[1]), "monotone: {row:?}");
        let before = step.clone();
        blur(&mut step, 0.0);
        assert_eq!(step, before, "sigma 0 changes nothing");
    }

    #[test]
    fn gain_scales_and_clips() {
        let mut f = mono(4, 1, |x, _| [0, 10, 100, 200][x as usize]);
        gain(&mut f, 2.0);
        assert_eq!(f.data, [0, 20, 200, 255]);
        gain(&mut f, 0.1);
        assert_eq!(f.data, [0, 2, 20, 26]);
    }

    #[test]
    fn shift_by_whole_pixels_moves_the_picture() {
        let mut f = mono(5, 1, |x, _| (x * 10) as u8);
        shift(&mut f, 2.0, 0.0);
        assert_eq!(f.data, [0, 0, 0, 10, 20]);
        let mut g = mono(5, 1, |x, _| (x * 10) as u8);
        shift(&mut g, 0.5, 0.0);
        assert_eq!(g.data, [0, 5, 15, 25, 35]);
        let rgb_data: Vec<u8> = (0..2 * 2 * 3).map(|i| i as u8).collect();
        let mut rgb = FrameData::new(2, 2, PixelFormat::Rgb8, rgb_data).expect("rgb");
        shift(&mut rgb, 0.0, 1.0);
        assert_eq!(&rgb.data[6..12], &[0, 1, 2, 3, 4, 5], "row 1 is the old row 0");
    }
}
