//! Sensor pixel formats of GenICam cameras ([`SensorFormat`], named as in PFNC) and their
//! conversion to the HAL's [`PixelFormat`]s: bilinear demosaicing of 8-bit Bayer mosaics,
//! `Mono16` to `Mono8`, and grey/RGB conversion. Pure functions, always compiled, tested
//! without hardware.

use std::fmt;
use std::str::FromStr;

use crate::camera::{FrameData, PixelFormat};
use crate::error::HalError;

/// The pixel layout a camera's sensor delivers (GenICam `PixelFormat` names).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SensorFormat {
    /// 8-bit grey.
    Mono8,
    /// 16-bit grey, little endian (the significant bits at the top).
    Mono16,
    /// 8-bit RGB, R first (`RGB8`, formerly `RGB8Packed`).
    Rgb8,
    /// 8-bit Bayer mosaic whose top-left 2x2 cell is R G / G B.
    BayerRg8,
    /// 8-bit Bayer mosaic whose top-left 2x2 cell is G R / B G.
    BayerGr8,
    /// 8-bit Bayer mosaic whose top-left 2x2 cell is G B / R G.
    BayerGb8,
    /// 8-bit Bayer mosaic whose top-left 2x2 cell is B G / G R.
    BayerBg8,
}

/// All sensor formats this backend converts, in preference order for colour output.
pub const SENSOR_FORMATS: [SensorFormat; 7] = [
    SensorFormat::BayerRg8,
    SensorFormat::BayerGr8,
    SensorFormat::BayerGb8,
    SensorFormat::BayerBg8,
    SensorFormat::Rgb8,
    SensorFormat::Mono8,
    SensorFormat::Mono16,
];

impl SensorFormat {
    /// The GenICam / PFNC name (`BayerRG8`, `Mono8`, ...).
    pub fn genicam_name(self) -> &'static str {
        match self {
            SensorFormat::Mono8 => "Mono8",
            SensorFormat::Mono16 => "Mono16",
            SensorFormat::Rgb8 => "RGB8",
            SensorFormat::BayerRg8 => "BayerRG8",
            SensorFormat::BayerGr8 => "BayerGR8",
            SensorFormat::BayerGb8 => "BayerGB8",
            SensorFormat::BayerBg8 => "BayerBG8",
        }
    }

    /// The PFNC 32-bit code, as Aravis reports it.
    pub fn pfnc_code(self) -> u32 {
        match self {
            SensorFormat::Mono8 => 0x0108_0001,
            SensorFormat::Mono16 => 0x0110_0007,
            SensorFormat::Rgb8 => 0x0218_0014,
            SensorFormat::BayerGr8 => 0x0108_0008,
            SensorFormat::BayerRg8 => 0x0108_0009,
            SensorFormat::BayerGb8 => 0x0108_000A,
            SensorFormat::BayerBg8 => 0x0108_000B,
        }
    }

    /// The format with PFNC code `code`, if this backend converts it.
    pub fn from_pfnc_code(code: u32) -> Option<SensorFormat> {
        SENSOR_FORMATS.into_iter().find(|f| f.pfnc_code() == code)
    }

    /// Bytes per pixel of the raw payload.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            SensorFormat::Mono16 => 2,
            SensorFormat::Rgb8 => 3,
            _ => 1,
        }
    }

    /// Whether the sensor sees colour (so RGB output is the natural one).
    pub fn is_colour(self) -> bool {
        !matches!(self, SensorFormat::Mono8 | SensorFormat::Mono16)
    }

    /// The colour at `(x, y)` of a Bayer mosaic: 0 = R, 1 = G, 2 = B; `None` for non-Bayer.
    fn cfa_channel(self, x: usize, y: usize) -> Option<usize> {
        // Channel of the top-left 2x2 cell, row-major: [(0,0), (1,0), (0,1), (1,1)].
        let cell: [usize; 4] = match self {
            SensorFormat::BayerRg8 => [0, 1, 1, 2],
            SensorFormat::BayerGr8 => [1, 0, 2, 1],
            SensorFormat::BayerGb8 => [1, 2, 0, 1],
            SensorFormat::BayerBg8 => [2, 1, 1, 0],
            _ => return None,
        };
        Some(cell[(y % 2) * 2 + (x % 2)])
    }
}

impl fmt::Display for SensorFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.genicam_name())
    }
}

/// Why a sensor format name was not accepted.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown sensor pixel format {found:?}; expected one of {expected}")]
pub struct UnknownSensorFormat {
    /// The name that was given.
    pub found: String,
    /// The accepted names, comma separated.
    pub expected: String,
}

impl FromStr for SensorFormat {
    type Err = UnknownSensorFormat;

    /// Parses a GenICam name, case-insensitively; `RGB8Packed` is accepted for `RGB8`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.eq_ignore_ascii_case("RGB8Packed") {
            return Ok(SensorFormat::Rgb8);
        }
        SENSOR_FORMATS.into_iter().find(|f| f.genicam_name().eq_ignore_ascii_case(s)).ok_or_else(|| {
            UnknownSensorFormat {
                found: s.to_string(),
                expected: SENSOR_FORMATS.map(|f| f.genicam_name()).join(", "),
            }
        })
    }
}

/// Bilinear demosaicing of an 8-bit Bayer mosaic of `width` x `height` into RGB8.
///
/// Each missing colour is the mean of the nearest samples of that colour (the 2 or 4
/// neighbours); at the border the mosaic is mirrored, so a uniform scene gives a uniform
/// image everywhere and a linear ramp is reproduced exactly away from the border.
pub fn debayer_bilinear(
    raw: &[u8],
    width: usize,
    height: usize,
    format: SensorFormat,
) -> Result<Vec<u8>, HalError> {
    if format.cfa_channel(0, 0).is_none() {
        return Err(HalError::not_supported(format!("{format} is not a Bayer format")));
    }
    if width < 2 || height < 2 {
        return Err(HalError::invalid_config(format!(
            "a Bayer mosaic needs at least 2x2 pixels, found {width}x{height}"
        )));
    }
    if raw.len() != width * height {
        return Err(HalError::incomplete(format!(
            "a {width}x{height} {format} payload should be {} bytes, found {}",
            width * height,
            raw.len()
        )));
    }
    // Mirror index: -1 -> 1, n -> n - 2 (keeps the colour parity of the mosaic).
    let mirror = |i: isize, n: usize| -> usize {
        if i < 0 {
            (-i) as usize
        } else if i as usize >= n {
            2 * (n - 1) - i as usize
        } else {
            i as usize
        }
    };
    let mut out = vec![0u8; width * height * 3];
    for y in 0..height {
        for x in 0..width {
            let mut sum = [0u32; 3];
            let mut n = [0u32; 3];
            for dy in -1isize..=1 {
                for dx in -1isize..=1 {
                    let sx = mirror(x as isize + dx, width);
                    let sy = mirror(y as isize + dy, height);
                    // Channel by the unmirrored parity: mirroring by an even step keeps it.
                    let c = format.cfa_channel(sx, sy).unwrap_or(1);
                    sum[c] += u32::from(raw[sy * width + sx]);
                    n[c] += 1;
                }
            }
            let own = format.cfa_channel(x, y).unwrap_or(1);
            let px = &mut out[(y * width + x) * 3..(y * width + x) * 3 + 3];
            for c in 0..3 {
                // The 3x3 window holds 2 or 4 samples of each missing colour (green at R/B
                // sites: the 4 edge neighbours; R/B: 2 edge or 4 diagonal neighbours). The
                // mean of at most 255-valued samples fits a byte.
                px[c] = if c == own { raw[y * width + x] } else { ((sum[c] + n[c] / 2) / n[c].max(1)) as u8 };
            }
        }
    }
    Ok(out)
}

/// Converts one raw sensor payload of `width` x `height` in `sensor` layout to a frame in
/// `output` layout. Bayer is demosaiced ([`debayer_bilinear`]), `Mono16` keeps its high byte,
/// colour to grey uses Rec. 601 luma (as [`FrameData::to_format`]). `Incomplete` when the
/// payload length does not match.
pub fn convert_raw(
    raw: &[u8],
    width: u32,
    height: u32,
    sensor: SensorFormat,
    output: PixelFormat,
) -> Result<FrameData, HalError> {
    let (w, h) = (width as usize, height as usize);
    let expected = w.checked_mul(h).and_then(|n| n.checked_mul(sensor.bytes_per_pixel()));
    if expected != Some(raw.len()) {
        return Err(HalError::incomplete(format!(
            "a {width}x{height} {sensor} payload should be {} bytes, found {}",
            expected.map_or_else(|| "more than usize::MAX".to_string(), |n| n.to_string()),
            raw.len()
        )));
    }
    let native = match sensor {
        SensorFormat::Mono8 => FrameData::new(width, height, PixelFormat::Mono8, raw.to_vec())?,
        SensorFormat::Mono16 => {
            let data = raw.chunks_exact(2).map(|p| p[1]).collect();
            FrameData::new(width, height, PixelFormat::Mono8, data)?
        }
        SensorFormat::Rgb8 => FrameData::new(width, height, PixelFormat::Rgb8, raw.to_vec())?,
        bayer => FrameData::new(width, height, PixelFormat::Rgb8, debayer_bilinear(raw, w, h, bayer)?)?,
    };
    native.to_format(output)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::ErrorKind;

    const BAYERS: [SensorFormat; 4] =
        [SensorFormat::BayerRg8, SensorFormat::BayerGr8, SensorFormat::BayerGb8, SensorFormat::BayerBg8];

    /// Samples an RGB scene `f(x, y)` through the colour filter array of `format`.
    fn mosaic(format: SensorFormat, w: usize, h: usize, f: impl Fn(usize, usize) -> [u8; 3]) -> Vec<u8> {
        let mut raw = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                raw.push(f(x, y)[format.cfa_channel(x, y).expect("bayer")]);
            }
        }
        raw
    }

    #[test]
    fn names_codes_and_parsing_round_trip() {
        for f in SENSOR_FORMATS {
            assert_eq!(f.genicam_name().parse::<SensorFormat>(), Ok(f));
            assert_eq!(f.genicam_name().to_lowercase().parse::<SensorFormat>(), Ok(f));
            assert_eq!(SensorFormat::from_pfnc_code(f.pfnc_code()), Some(f));
        }
        assert_eq!("RGB8Packed".parse::<SensorFormat>(), Ok(SensorFormat::Rgb8));
        let e = "YUV422".parse::<SensorFormat>().expect_err("unknown");
        assert!(e.to_string().contains("\"YUV422\"") && e.to_string().contains("BayerRG8"), "{e}");
        assert_eq!(SensorFormat::from_pfnc_code(0x0110_000C), None);
    }

    #[test]
    fn cfa_layouts_match_their_names() {
        // The name spells the top-left 2x2 cell row by row.
        for (f, cell) in [
            (SensorFormat::BayerRg8, "RGGB"),
            (SensorFormat::BayerGr8, "GRBG"),
            (SensorFormat::BayerGb8, "GBRG"),
            (SensorFormat::BayerBg8, "BGGR"),
        ] {
            let got: String = [(0, 0), (1, 0), (0, 1), (1, 1)]
                .iter()
                .map(|&(x, y)| ['R', 'G', 'B'][f.cfa_channel(x, y).expect("bayer")])
                .collect();
            assert_eq!(got, cell, "{f}");
            // The pattern repeats every 2 pixels.
            assert_eq!(f.cfa_channel(4, 6), f.cfa_channel(0, 0));
        }
    }

    #[test]
    fn uniform_colour_is_reproduced_exactly_everywhere() {
        for f in BAYERS {
            for (w, h) in [(2, 2), (5, 3), (8, 6)] {
                let raw = mosaic(f, w, h, |_, _| [200, 90, 30]);
                let rgb = debayer_bilinear(&raw, w, h, f).expect("valid");
                assert!(rgb.chunks_exact(3).all(|p| p == [200, 90, 30]), "{f} {w}x{h}: {rgb:?}");
            }
        }
    }

    #[test]
    fn linear_ramps_are_exact_away_from_the_border() {
        // Bilinear interpolation is exact on functions linear in x and y; rounding is to the
        // nearest integer and the ramps have even steps, so the interior must match exactly.
        let scene = |x: usize, y: usize| [(10 * x) as u8, (4 * x + 6 * y) as u8, (200 - 8 * y) as u8];
        for f in BAYERS {
            let (w, h) = (10, 8);
            let rgb = debayer_bilinear(&mosaic(f, w, h, scene), w, h, f).expect("valid");
            for y in 1..h - 1 {
                for x in 1..w - 1 {
                    let got = &rgb[(y * w + x) * 3..(y * w + x) * 3 + 3];
                    assert_eq!(got, scene(x, y), "{f} at ({x}, {y})");
                }
            }
        }
    }

    #[test]
    fn measured_samples_are_kept_unchanged() {
        // A noisy mosaic: whatever the interpolation does, each site keeps its own sample.
        let raw: Vec<u8> = (0..48u32).map(|i| ((i * 97 + 13) % 256) as u8).collect();
        for f in BAYERS {
            let rgb = debayer_bilinear(&raw, 8, 6, f).expect("valid");
            for y in 0..6 {
                for x in 0..8 {
                    let c = f.cfa_channel(x, y).expect("bayer");
                    assert_eq!(rgb[(y * 8 + x) * 3 + c], raw[y * 8 + x], "{f} ({x}, {y})");
                }
            }
        }
    }

    #[test]
    fn bad_mosaics_are_rejected_with_their_sizes() {
        let e = debayer_bilinear(&[0; 5], 2, 3, SensorFormat::BayerRg8).expect_err("short");
        assert_eq!(e.kind(), ErrorKind::Incomplete);
        assert!(e.message().contains("should be 6 bytes, found 5"), "{e}");
        let e = debayer_bilinear(&[0; 3], 3, 1, SensorFormat::BayerRg8).expect_err("too small");
        assert_eq!(e.kind(), ErrorKind::InvalidConfig);
        let e = debayer_bilinear(&[0; 4], 2, 2, SensorFormat::Mono8).expect_err("not bayer");
        assert_eq!(e.kind(), ErrorKind::NotSupported);
    }

    #[test]
    fn convert_raw_handles_every_sensor_format() {
        // Mono8 -> RGB repeats; Mono16 keeps the high byte; RGB8 -> Mono8 is Rec. 601.
        let m = convert_raw(&[7, 9], 2, 1, SensorFormat::Mono8, PixelFormat::Rgb8).expect("mono8");
        assert_eq!(m.data, [7, 7, 7, 9, 9, 9]);
        let m16 = convert_raw(&[0x34, 0x12, 0xff, 0xab], 2, 1, SensorFormat::Mono16, PixelFormat::Mono8)
            .expect("mono16");
        assert_eq!(m16.data, [0x12, 0xab]);
        let rgb = convert_raw(&[255, 0, 0], 1, 1, SensorFormat::Rgb8, PixelFormat::Mono8).expect("rgb8");
        assert_eq!(rgb.data, [76]);
        let raw = mosaic(SensorFormat::BayerBg8, 4, 4, |_, _| [10, 20, 30]);
        let b = convert_raw(&raw, 4, 4, SensorFormat::BayerBg8, PixelFormat::Rgb8).expect("bayer");
        assert_eq!((b.width, b.height, b.format), (4, 4, PixelFormat::Rgb8));
        assert!(b.data.chunks_exact(3).all(|p| p == [10, 20, 30]));
        let e = convert_raw(&[0; 7], 2, 2, SensorFormat::Mono16, PixelFormat::Mono8).expect_err("short");
        assert_eq!(e.kind(), ErrorKind::Incomplete);
        assert!(e.message().contains("should be 8 bytes, found 7"), "{e}");
    }
}
