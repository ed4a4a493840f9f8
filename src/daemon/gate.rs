//! The capture quality gate (issue 20): the image metrics of one frame and the gate's verdict.
//!
//! Pure functions on RGB images, no state: [`frame_metrics`] measures
//! - **focus**: the variance of the 4-neighbour Laplacian of the frame's luma divided by the
//!   variance of the luma itself (dimensionless: a wrong exposure or gain scales both alike, so
//!   it does not read as blur, while blur removes Laplacian energy far faster than contrast),
//!   judged as a ratio against a reference — the camera's own running median at the same plot and position
//!   when it has one (kept by the daemon from earlier scans), else the median of the cameras
//!   fired together at this position (a first scan has nothing else);
//! - **exposure**: the fraction of clipped pixels (a channel at 255) and of dark pixels (every
//!   channel at or below [`DARK_LEVEL`]), and the **level**: the frame's mean luma (linear in
//!   exposure time and gain until pixels clip), judged in stops (`log2` of the ratio) against a
//!   reference found like the focus's — the camera's own running median at the same plot and
//!   position, else the median of the cameras fired together. An exposure off by a stop or two
//!   clips or blackens nothing on a night-lit canopy, so only the level sees it;
//! - **motion** (wind): each camera takes a burst of two frames `capture.quality.burst_interval_ms`
//!   apart; a static scene gives identical frames up to sensor noise, a moving canopy does not.
//!   The motion is the RMS normal flow between them in pixels: `sqrt(2 (E[It²] - 2σ²) / (E[|∇I|²] - σ²))`,
//!   `It` the frame difference, `∇I` the central-difference gradient of their mean, σ the sensor
//!   noise estimated from the frame itself (Immerkær's operator; texture makes it an
//!   over-estimate, so the noise correction only ever lowers the motion). For a shift of `d`
//!   pixels of an isotropic texture this is `|d|`.
//!
//! [`judge`] turns metrics and thresholds (`[capture.quality]`, [`QualityConfig`]) into the
//! reasons a frame fails, each one line starting with its kind (`blur`, `overexposed`,
//! `underexposed`, `wind`; a level off its reference is `overexposed` or `underexposed` too). The re-shooting and the records are in `capture.rs`.

use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::config::QualityConfig;

/// A pixel whose channels are all at or below this (8-bit DN) counts as dark.
pub const DARK_LEVEL: u8 = 16;
/// A pixel with a channel at this value counts as clipped.
pub const CLIP_LEVEL: u8 = 255;

/// The luma (Rec. 601) of an image, row-major, f32 DN.
#[derive(Clone, Debug, PartialEq)]
pub struct Luma {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Luma {
    /// The luma of `img`.
    pub fn of(img: &RgbImage) -> Luma {
        let data = img
            .pixels()
            .map(|p| 0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]))
            .collect();
        Luma { width: img.width() as usize, height: img.height() as usize, data }
    }

    fn at(&self, x: usize, y: usize) -> f64 {
        f64::from(self.data[y * self.width + x])
    }
}

/// What the gate measured on one frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameMetrics {
    /// Variance of the Laplacian of the luma over the variance of the luma (0 for a flat frame).
    pub focus: f64,
    /// Sensor noise estimated from the frame, DN (an upper bound on textured frames).
    pub noise_dn: f64,
    /// Fraction of pixels with a channel at 255.
    pub clipped: f64,
    /// Fraction of pixels with every channel <= [`DARK_LEVEL`].
    pub dark: f64,
    /// RMS motion between the frame and its burst partner, pixels; `None` without a partner
    /// (or a flat frame, where motion cannot be seen).
    pub motion_px: Option<f64>,
    /// Mean luma (Rec. 601), DN; 0 in records made before the level was measured.
    #[serde(default)]
    pub brightness: f64,
}

/// Variance of the 4-neighbour Laplacian over the interior pixels; 0 for images under 3x3.
pub fn laplacian_variance(l: &Luma) -> f64 {
    if l.width < 3 || l.height < 3 {
        return 0.0;
    }
    let (mut s, mut s2, mut n) = (0.0, 0.0, 0.0);
    for y in 1..l.height - 1 {
        for x in 1..l.width - 1 {
            let v = l.at(x - 1, y) + l.at(x + 1, y) + l.at(x, y - 1) + l.at(x, y + 1) - 4.0 * l.at(x, y);
            s += v;
            s2 += v * v;
            n += 1.0;
        }
    }
    let mean = s / n;
    (s2 / n - mean * mean).max(0.0)
}

/// The sensor noise of a frame, DN: the median absolute response to Immerkær's
/// difference-of-Laplacians kernel `N` (1996; `N` cancels a locally planar image, and white
/// noise of sd σ comes out with sd 6σ), divided by 0.6745 · 6. The median rather than
/// Immerkær's mean keeps texture (edges, the tail of the response) from inflating it; on
/// textured frames it is still an upper bound.
pub fn noise_sigma(l: &Luma) -> f64 {
    if l.width < 3 || l.height < 3 {
        return 0.0;
    }
    let mut r = Vec::with_capacity((l.width - 2) * (l.height - 2));
    for y in 1..l.height - 1 {
        for x in 1..l.width - 1 {
            let v = l.at(x - 1, y - 1) + l.at(x + 1, y - 1) + l.at(x - 1, y + 1) + l.at(x + 1, y + 1)
                - 2.0 * (l.at(x, y - 1) + l.at(x, y + 1) + l.at(x - 1, y) + l.at(x + 1, y))
                + 4.0 * l.at(x, y);
            r.push(v.abs());
        }
    }
    let mid = r.len() / 2;
    let (_, m, _) = r.select_nth_unstable_by(mid, f64::total_cmp);
    *m / (0.6745 * 6.0)
}

/// Fractions of clipped and dark pixels of `img` (0 for an empty image).
pub fn exposure_fractions(img: &RgbImage) -> (f64, f64) {
    let n = (img.width() as usize * img.height() as usize).max(1) as f64;
    let (mut clipped, mut dark) = (0usize, 0usize);
    for p in img.pixels() {
        if p.0.contains(&CLIP_LEVEL) {
            clipped += 1;
        }
        if p.0.iter().all(|&c| c <= DARK_LEVEL) {
            dark += 1;
        }
    }
    (clipped as f64 / n, dark as f64 / n)
}

/// RMS normal flow between `a` and `b` in pixels (see the module docs), with the noise
/// `sigma` (DN) of one frame removed; `None` when the sizes differ, the frames are under 3x3,
/// or the frames are too flat (gradient energy under 1 DN² above the noise) to see motion.
pub fn motion_px(a: &Luma, b: &Luma, sigma: f64) -> Option<f64> {
    if a.width != b.width || a.height != b.height || a.width < 3 || a.height < 3 {
        return None;
    }
    let (mut it2, mut g2, mut n) = (0.0, 0.0, 0.0);
    let m = |x: usize, y: usize| 0.5 * (a.at(x, y) + b.at(x, y));
    for y in 1..a.height - 1 {
        for x in 1..a.width - 1 {
            let it = b.at(x, y) - a.at(x, y);
            let gx = 0.5 * (m(x + 1, y) - m(x - 1, y));
            let gy = 0.5 * (m(x, y + 1) - m(x, y - 1));
            it2 += it * it;
            g2 += gx * gx + gy * gy;
            n += 1.0;
        }
    }
    let (it2, g2) = (it2 / n, g2 / n);
    // The gradient of the mean of two frames carries noise variance sigma²/4 per axis.
    let g = g2 - 0.5 * sigma * sigma;
    if g < 1.0 {
        return None;
    }
    Some((2.0 * (it2 - 2.0 * sigma * sigma).max(0.0) / g).sqrt())
}

/// Mean of the luma values, DN (0 for an empty image).
pub fn luma_mean(l: &Luma) -> f64 {
    l.data.iter().map(|&v| f64::from(v)).sum::<f64>() / l.data.len().max(1) as f64
}

/// Variance of the luma values, DN² (0 for an empty image).
pub fn luma_variance(l: &Luma) -> f64 {
    let mean = luma_mean(l);
    l.data.iter().map(|&v| (f64::from(v) - mean).powi(2)).sum::<f64>() / l.data.len().max(1) as f64
}

/// The focus measure: [`laplacian_variance`] over [`luma_variance`]; 0 for a flat frame.
pub fn focus_measure(l: &Luma) -> f64 {
    let v = luma_variance(l);
    if v < 1e-9 {
        0.0
    } else {
        laplacian_variance(l) / v
    }
}

/// Every metric of frame `a`, with its burst partner `b` when there is one.
pub fn frame_metrics(a: &RgbImage, b: Option<&RgbImage>) -> FrameMetrics {
    let la = Luma::of(a);
    let noise = noise_sigma(&la);
    let (clipped, dark) = exposure_fractions(a);
    let motion = b.and_then(|b| motion_px(&la, &Luma::of(b), noise));
    FrameMetrics {
        focus: focus_measure(&la),
        noise_dn: noise,
        clipped,
        dark,
        motion_px: motion,
        brightness: luma_mean(&la),
    }
}

/// What a frame's focus is compared with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReferenceKind {
    /// The running median of this camera's passing frames at this plot and position.
    Own,
    /// The median of the cameras fired together at this position (no own reference yet).
    Cameras,
}

impl ReferenceKind {
    /// The reference as a reason names it.
    fn whose(self) -> &'static str {
        match self {
            ReferenceKind::Own => "its own reference",
            ReferenceKind::Cameras => "the median of the cameras fired with it",
        }
    }
}

/// The focus reference of a frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FocusReference {
    pub kind: ReferenceKind,
    /// The reference's focus measure.
    pub focus: f64,
}

/// The level reference of a frame: what its mean luma is compared with.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BrightnessReference {
    pub kind: ReferenceKind,
    /// The reference's mean luma, DN.
    pub brightness: f64,
}

/// A frame's mean luma below this (DN) is taken as this when its level is judged, so a black
/// frame reads as many stops under its reference rather than minus infinity.
const MIN_BRIGHTNESS_DN: f64 = 0.5;

/// The reasons `m` fails the gate under `cfg` (empty: it passes), each one line starting with
/// its kind: `blur`, `overexposed`, `underexposed` or `wind`. Focus is judged only against a
/// focus reference and the level only against a level reference.
pub fn judge(
    m: &FrameMetrics,
    reference: Option<FocusReference>,
    level: Option<BrightnessReference>,
    cfg: &QualityConfig,
) -> Vec<String> {
    let mut reasons = Vec::new();
    if let Some(r) = reference.filter(|r| r.focus > 0.0) {
        let (min, key) = match r.kind {
            ReferenceKind::Own => (cfg.min_focus_ratio, "min_focus_ratio"),
            ReferenceKind::Cameras => (cfg.min_focus_ratio_cameras, "min_focus_ratio_cameras"),
        };
        let ratio = m.focus / r.focus;
        if ratio < min {
            let whose = r.kind.whose();
            reasons.push(format!(
                "blur: focus {:.3} is {ratio:.2} of {whose} ({:.3}), below capture.quality.{key} = {min}",
                m.focus, r.focus
            ));
        }
    }
    if m.clipped > cfg.max_clipped_fraction {
        reasons.push(format!(
            "overexposed: {:.1} % of pixels clipped, above capture.quality.max_clipped_fraction = {}",
            m.clipped * 100.0,
            cfg.max_clipped_fraction
        ));
    }
    if m.dark > cfg.max_dark_fraction {
        reasons.push(format!(
            "underexposed: {:.1} % of pixels dark, above capture.quality.max_dark_fraction = {}",
            m.dark * 100.0,
            cfg.max_dark_fraction
        ));
    }
    if let Some(r) = level.filter(|r| r.brightness > 0.0) {
        let (max, key) = match r.kind {
            ReferenceKind::Own => (cfg.max_exposure_stops, "max_exposure_stops"),
            ReferenceKind::Cameras => (cfg.max_exposure_stops_cameras, "max_exposure_stops_cameras"),
        };
        let whose = r.kind.whose();
        let stops = (m.brightness.max(MIN_BRIGHTNESS_DN) / r.brightness).log2();
        if stops.abs() > max {
            let (kind, side) = if stops > 0.0 { ("overexposed", "above") } else { ("underexposed", "below") };
            reasons.push(format!(
                "{kind}: mean level {:.1} DN is {:.2} stops {side} {whose} ({:.1} DN), more than capture.quality.{key} = {max}",
                m.brightness,
                stops.abs(),
                r.brightness
            ));
        }
    }
    if let Some(px) = m.motion_px.filter(|&px| px > cfg.max_motion_px) {
        reasons.push(format!(
            "wind: {px:.2} px of motion within the burst, above capture.quality.max_motion_px = {}",
            cfg.max_motion_px
        ));
    }
    reasons
}

/// The median of `values` (`None` when empty; NaNs sort last).
pub fn median(values: &[f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) })
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    fn checkerboard(w: u32, h: u32, cell: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            if (x / cell + y / cell).is_multiple_of(2) {
                Rgb([200; 3])
            } else {
                Rgb([50; 3])
            }
        })
    }

    /// Separable Gaussian blur with clamped edges.
    fn gaussian_blur(img: &RgbImage, sigma: f64) -> RgbImage {
        let r = (3.0 * sigma).ceil() as i64;
        let k: Vec<f64> = (-r..=r).map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp()).collect();
        let ks: f64 = k.iter().sum();
        let (w, h) = (img.width() as i64, img.height() as i64);
        let pass = |src: &RgbImage, dx: i64, dy: i64| {
            RgbImage::from_fn(w as u32, h as u32, |x, y| {
                let mut acc = [0.0; 3];
                for (j, kv) in k.iter().enumerate() {
                    let o = j as i64 - r;
                    let sx = (x as i64 + o * dx).clamp(0, w - 1) as u32;
                    let sy = (y as i64 + o * dy).clamp(0, h - 1) as u32;
                    let p = src.get_pixel(sx, sy);
                    for c in 0..3 {
                        acc[c] += kv * f64::from(p[c]);
                    }
                }
                Rgb(acc.map(|a| (a / ks).round().clamp(0.0, 255.0) as u8))
            })
        };
        pass(&pass(img, 1, 0), 0, 1)
    }

    fn shifted(img: &RgbImage, dx: i64) -> RgbImage {
        let w = img.width() as i64;
        RgbImage::from_fn(img.width(), img.height(), |x, y| {
            *img.get_pixel((x as i64 - dx).clamp(0, w - 1) as u32, y)
        })
    }

    #[test]
    fn laplacian_variance_of_a_checkerboard_and_its_blur() {
        // A 2-px checkerboard: every pixel's Laplacian is ±(4·150 - ... ); exact value.
        let sharp = checkerboard(64, 48, 1);
        let l = Luma::of(&sharp);
        // Each pixel differs from its 4 neighbours by ±150: Laplacian ±600, variance 600².
        let v = laplacian_variance(&l);
        assert!((v - 600.0f64.powi(2)).abs() < 1.0, "{v}");
        let cb = checkerboard(96, 96, 4);
        let s = laplacian_variance(&Luma::of(&cb));
        let b = laplacian_variance(&Luma::of(&gaussian_blur(&cb, 1.5)));
        assert!(b < 0.1 * s, "blur keeps {b} of {s}");
        // A flat image has no focus energy; tiny images are 0, not a panic.
        assert_eq!(laplacian_variance(&Luma::of(&RgbImage::from_pixel(8, 8, Rgb([90; 3])))), 0.0);
        assert_eq!(laplacian_variance(&Luma::of(&RgbImage::new(2, 2))), 0.0);
    }

    #[test]
    fn noise_estimate_is_zero_on_smooth_images_and_near_sigma_on_noise() {
        let ramp = RgbImage::from_fn(40, 30, |x, _| Rgb([(x * 5) as u8; 3]));
        assert!(noise_sigma(&Luma::of(&ramp)) < 1e-3);
        // Seeded discrete uniform noise of -4..=4 DN on mid grey (sd 2.58 DN).
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let noisy = RgbImage::from_fn(200, 150, |_, _| Rgb([128u8.wrapping_add(rng.gen_range(0..9)) - 4; 3]));
        let s = noise_sigma(&Luma::of(&noisy));
        let want = (80.0f64 / 12.0).sqrt(); // discrete uniform on 9 values
        assert!((s - want).abs() < 0.15 * want, "{s} vs {want}");
    }

    #[test]
    fn saturated_and_dark_fractions() {
        let mut img = RgbImage::from_pixel(10, 10, Rgb([100, 120, 90]));
        for x in 0..10 {
            img.put_pixel(x, 0, Rgb([255, 10, 10])); // clipped (one channel)
            img.put_pixel(x, 1, Rgb([16, 3, 0])); // dark
            img.put_pixel(x, 2, Rgb([17, 3, 0])); // not dark
        }
        assert_eq!(exposure_fractions(&img), (0.1, 0.1));
        assert_eq!(exposure_fractions(&RgbImage::from_pixel(4, 4, Rgb([255; 3]))), (1.0, 0.0));
        assert_eq!(exposure_fractions(&RgbImage::new(4, 4)), (0.0, 1.0));
        assert_eq!(exposure_fractions(&RgbImage::new(0, 0)), (0.0, 0.0));
    }

    #[test]
    fn motion_is_zero_for_identical_frames_and_near_the_shift_for_shifted_ones() {
        let base = gaussian_blur(&checkerboard(120, 90, 6), 1.5);
        let l = Luma::of(&base);
        assert_eq!(motion_px(&l, &l, 0.0), Some(0.0));
        // A 1-px shift of a vertical-edge pattern moves along x only: the estimate reads sqrt(2)
        // x |d| for a one-dimensional texture; for the checkerboard both axes carry gradient.
        for d in [1, 2] {
            let m = motion_px(&l, &Luma::of(&shifted(&base, d)), 0.0).expect("textured");
            assert!(m > 0.5 * d as f64 && m < 2.5 * d as f64, "shift {d}: {m}");
        }
        let small = motion_px(&l, &Luma::of(&shifted(&base, 1)), 0.0).unwrap_or(0.0);
        let big = motion_px(&l, &Luma::of(&shifted(&base, 2)), 0.0).unwrap_or(0.0);
        assert!(big > small, "{big} > {small}");
        // Mismatched sizes and flat frames give no motion, never a panic.
        assert_eq!(motion_px(&l, &Luma::of(&RgbImage::new(10, 10)), 0.0), None);
        let flat = Luma::of(&RgbImage::from_pixel(20, 20, Rgb([80; 3])));
        assert_eq!(motion_px(&flat, &flat, 0.0), None);
    }

    fn cfg() -> QualityConfig {
        QualityConfig::default()
    }

    #[test]
    fn judge_names_each_failure_with_its_kind() {
        let ok = FrameMetrics {
            focus: 100.0,
            noise_dn: 1.0,
            clipped: 0.0,
            dark: 0.0,
            motion_px: Some(0.0),
            brightness: 80.0,
        };
        let own = |f| Some(FocusReference { kind: ReferenceKind::Own, focus: f });
        assert!(judge(&ok, own(100.0), None, &cfg()).is_empty());
        assert!(judge(&ok, None, None, &cfg()).is_empty(), "no reference: focus is not judged");
        let blurred = FrameMetrics { focus: 10.0, ..ok.clone() };
        let r = judge(&blurred, own(100.0), None, &cfg());
        assert_eq!(r.len(), 1);
        assert!(r[0].starts_with("blur: focus 10.000 is 0.10 of its own reference (100.000)"), "{}", r[0]);
        let r = judge(
            &blurred,
            Some(FocusReference { kind: ReferenceKind::Cameras, focus: 100.0 }),
            None,
            &cfg(),
        );
        assert!(r[0].contains("min_focus_ratio_cameras"), "{}", r[0]);
        let bad = FrameMetrics {
            focus: 100.0,
            noise_dn: 1.0,
            clipped: 0.5,
            dark: 0.9,
            motion_px: Some(3.0),
            brightness: 80.0,
        };
        let reasons = judge(&bad, own(100.0), None, &cfg());
        let kinds: Vec<&str> = reasons.iter().map(|r| r.split(':').next().unwrap_or("")).collect();
        assert_eq!(kinds, ["overexposed", "underexposed", "wind"]);
    }

    /// Stops are log2 of the level ratio; the limit is inclusive, each reference kind has its
    /// own key, and a black frame is many stops under, not a NaN or an infinity.
    #[test]
    fn level_is_judged_in_stops_against_its_reference() {
        let at = |b: f64| FrameMetrics {
            focus: 100.0,
            noise_dn: 1.0,
            clipped: 0.0,
            dark: 0.0,
            motion_px: None,
            brightness: b,
        };
        let cfg = QualityConfig { max_exposure_stops: 1.0, max_exposure_stops_cameras: 1.5, ..cfg() };
        let own = |b| Some(BrightnessReference { kind: ReferenceKind::Own, brightness: b });
        let cams = |b| Some(BrightnessReference { kind: ReferenceKind::Cameras, brightness: b });
        // Exactly one stop either way passes against the own reference; a little more does not.
        for b in [50.0, 100.0, 200.0] {
            assert!(judge(&at(b), None, own(100.0), &cfg).is_empty(), "{b}");
        }
        let r = judge(&at(40.0), None, own(100.0), &cfg);
        assert_eq!(r.len(), 1, "{r:?}");
        assert!(
            r[0].starts_with("underexposed: mean level 40.0 DN is 1.32 stops below its own reference (100.0 DN), more than capture.quality.max_exposure_stops = 1"),
            "{}",
            r[0]
        );
        let r = judge(&at(250.0), None, own(100.0), &cfg);
        assert!(r[0].starts_with("overexposed: mean level 250.0 DN is 1.32 stops above"), "{}", r[0]);
        // The cameras' median allows 1.5 stops.
        assert!(judge(&at(40.0), None, cams(100.0), &cfg).is_empty());
        let r = judge(&at(30.0), None, cams(100.0), &cfg);
        assert!(
            r[0].contains("the median of the cameras fired with it")
                && r[0].contains("max_exposure_stops_cameras"),
            "{}",
            r[0]
        );
        // Black frame: finite stops; no reference, or a reference of 0 (an old record): not judged.
        let r = judge(&at(0.0), None, own(100.0), &cfg);
        assert!(r[0].starts_with("underexposed: mean level 0.0 DN is 7.64 stops below"), "{}", r[0]);
        assert!(judge(&at(5.0), None, None, &cfg).is_empty());
        assert!(judge(&at(5.0), None, own(0.0), &cfg).is_empty());
        // A level recorded before it was measured reads as 0 (serde default), not an error.
        let old: FrameMetrics =
            serde_json::from_str(r#"{"focus":1.0,"noise_dn":1.0,"clipped":0.0,"dark":0.0,"motion_px":null}"#)
                .unwrap();
        assert_eq!(old.brightness, 0.0);
    }

    #[test]
    fn frame_metrics_of_a_sharp_frame_its_blur_and_a_shifted_partner() {
        let sharp = checkerboard(80, 60, 3);
        let m = frame_metrics(&sharp, Some(&sharp));
        assert_eq!(m.motion_px, Some(0.0));
        assert_eq!((m.clipped, m.dark), (0.0, 0.0));
        let blurred = gaussian_blur(&sharp, 2.0);
        let mb = frame_metrics(&blurred, None);
        // Blur of 2 px on 3-px cells also lowers the contrast, which the measure divides by.
        assert!(mb.focus < 0.2 * m.focus, "{} vs {}", mb.focus, m.focus);
        // A gain does not read as blur: the focus measure is contrast-normalised.
        let dim = RgbImage::from_fn(80, 60, |x, y| Rgb(sharp.get_pixel(x, y).0.map(|v| v / 5)));
        let md = frame_metrics(&dim, None);
        assert!((md.focus / m.focus - 1.0).abs() < 0.01, "{} vs {}", md.focus, m.focus);
        // ... but the level does: the checkerboard's cells are 200 and 50 DN, half each.
        assert!((m.brightness - 125.0).abs() < 1.0, "{}", m.brightness);
        assert!((md.brightness - 25.0).abs() < 1.0, "{}", md.brightness);
        assert_eq!(focus_measure(&Luma::of(&RgbImage::from_pixel(9, 9, Rgb([70; 3])))), 0.0);
        assert_eq!(mb.motion_px, None);
        let mw = frame_metrics(&blurred, Some(&shifted(&blurred, 2)));
        assert!(mw.motion_px.is_some_and(|p| p > 1.0), "{:?}", mw.motion_px);
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0]), Some(2.5));
        assert_eq!(median(&[]), None);
    }
}
