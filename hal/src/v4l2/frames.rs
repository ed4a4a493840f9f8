//! Frame decoding and bookkeeping of the V4L2 backend, pure and always compiled: UVC payload
//! formats ([`V4l2Format`]: YUYV 4:2:2, Motion-JPEG, GREY) decoded to the HAL's RGB8 / Mono8,
//! Motion-JPEG frames without Huffman tables (most UVC webcams omit them) completed with the
//! standard tables, and driver timestamps (`struct timeval`, CLOCK_MONOTONIC) mapped to
//! nanoseconds. Dropped frames are found from the driver's sequence numbers by
//! [`SequenceTracker::v4l2`](crate::aravis::SequenceTracker::v4l2).

use std::borrow::Cow;
use std::fmt;

use serde::{Deserialize, Serialize};

use crate::camera::{FrameData, PixelFormat};
use crate::error::HalError;

/// Payload formats the backend decodes, by V4L2 FourCC; in configs `yuyv`, `mjpeg`, `grey`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum V4l2Format {
    /// `YUYV`: packed Y0 U Y1 V, 2 bytes per pixel, BT.601 limited range.
    Yuyv,
    /// `MJPG`: one JPEG image per frame.
    Mjpeg,
    /// `GREY`: 8-bit luma.
    Grey,
}

impl V4l2Format {
    /// The FourCC code.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            V4l2Format::Yuyv => *b"YUYV",
            V4l2Format::Mjpeg => *b"MJPG",
            V4l2Format::Grey => *b"GREY",
        }
    }

    /// The format of FourCC `code`, if decoded by this backend.
    pub fn from_fourcc(code: [u8; 4]) -> Option<V4l2Format> {
        [V4l2Format::Yuyv, V4l2Format::Mjpeg, V4l2Format::Grey].into_iter().find(|f| f.fourcc() == code)
    }

    /// The config spelling (`yuyv`, `mjpeg`, `grey`).
    pub fn as_str(self) -> &'static str {
        match self {
            V4l2Format::Yuyv => "yuyv",
            V4l2Format::Mjpeg => "mjpeg",
            V4l2Format::Grey => "grey",
        }
    }

    /// Whether frames of this format carry colour.
    pub fn is_colour(self) -> bool {
        self != V4l2Format::Grey
    }
}

impl fmt::Display for V4l2Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A FourCC code as text (`MJPG`); non-printable bytes as `?`.
pub fn fourcc_str(code: [u8; 4]) -> String {
    code.iter().map(|&b| if b.is_ascii_graphic() || b == b' ' { char::from(b) } else { '?' }).collect()
}

/// BT.601 limited-range YCbCr to RGB, rounded and clamped (integer arithmetic, 16.16 fixed).
fn ycbcr_to_rgb(y: u8, cb: u8, cr: u8) -> [u8; 3] {
    let c = i32::from(y) - 16;
    let d = i32::from(cb) - 128;
    let e = i32::from(cr) - 128;
    // 1.164383, 1.596027, 0.391762, 0.812968, 2.017232 scaled by 65536.
    let r = (76309 * c + 104597 * e + 32768) >> 16;
    let g = (76309 * c - 25675 * d - 53279 * e + 32768) >> 16;
    let b = (76309 * c + 132201 * d + 32768) >> 16;
    [r.clamp(0, 255) as u8, g.clamp(0, 255) as u8, b.clamp(0, 255) as u8]
}

/// Decodes packed YUYV (Y0 U Y1 V for each pixel pair) of `width` x `height` to RGB8. `width`
/// must be even. `Incomplete` when the payload is shorter than `width * height * 2` (drivers
/// may pad it; extra bytes are ignored).
pub fn yuyv_to_rgb(raw: &[u8], width: u32, height: u32) -> Result<FrameData, HalError> {
    if !width.is_multiple_of(2) {
        return Err(HalError::invalid_config(format!("YUYV needs an even width, found {width}")));
    }
    let need = width as usize * height as usize * 2;
    if raw.len() < need {
        return Err(HalError::incomplete(format!(
            "a {width}x{height} YUYV frame needs {need} bytes, found {}",
            raw.len()
        )));
    }
    let mut out = Vec::with_capacity(width as usize * height as usize * 3);
    for q in raw[..need].chunks_exact(4) {
        out.extend_from_slice(&ycbcr_to_rgb(q[0], q[1], q[3]));
        out.extend_from_slice(&ycbcr_to_rgb(q[2], q[1], q[3]));
    }
    FrameData::new(width, height, PixelFormat::Rgb8, out)
}

/// The DHT segment with the four standard Huffman tables of JPEG Annex K.3 (luminance and
/// chrominance, DC and AC), as Motion-JPEG assumes when a frame carries none.
pub const STANDARD_DHT: [u8; 420] = [
    0xFF, 0xC4, 0x01, 0xA2, 0x00, 0x00, 0x01, 0x05, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x00, 0x00, 0x00,
    0x00, 0x00, 0x00, 0x00, 0x00, 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x08, 0x09, 0x0A, 0x0B, 0x01,
    0x00, 0x03, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
    0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x08, 0x09, 0x0A, 0x0B, 0x10, 0x00, 0x02, 0x01, 0x03, 0x03,
    0x02, 0x04, 0x03, 0x05, 0x05, 0x04, 0x04, 0x00, 0x00, 0x01, 0x7D, 0x01, 0x02, 0x03, 0x00, 0x04, 0x11,
    0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07, 0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xA1,
    0x08, 0x23, 0x42, 0xB1, 0xC1, 0x15, 0x52, 0xD1, 0xF0, 0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0A, 0x16,
    0x17, 0x18, 0x19, 0x1A, 0x25, 0x26, 0x27, 0x28, 0x29, 0x2A, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A,
    0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49, 0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63,
    0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6A, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x83, 0x84,
    0x85, 0x86, 0x87, 0x88, 0x89, 0x8A, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3,
    0xA4, 0xA5, 0xA6, 0xA7, 0xA8, 0xA9, 0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2,
    0xC3, 0xC4, 0xC5, 0xC6, 0xC7, 0xC8, 0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA,
    0xE1, 0xE2, 0xE3, 0xE4, 0xE5, 0xE6, 0xE7, 0xE8, 0xE9, 0xEA, 0xF1, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7,
    0xF8, 0xF9, 0xFA, 0x11, 0x00, 0x02, 0x01, 0x02, 0x04, 0x04, 0x03, 0x04, 0x07, 0x05, 0x04, 0x04, 0x00,
    0x01, 0x02, 0x77, 0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07,
    0x61, 0x71, 0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xA1, 0xB1, 0xC1, 0x09, 0x23, 0x33, 0x52,
    0xF0, 0x15, 0x62, 0x72, 0xD1, 0x0A, 0x16, 0x24, 0x34, 0xE1, 0x25, 0xF1, 0x17, 0x18, 0x19, 0x1A, 0x26,
    0x27, 0x28, 0x29, 0x2A, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3A, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4A, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5A, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6A,
    0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7A, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8A,
    0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9A, 0xA2, 0xA3, 0xA4, 0xA5, 0xA6, 0xA7, 0xA8, 0xA9,
    0xAA, 0xB2, 0xB3, 0xB4, 0xB5, 0xB6, 0xB7, 0xB8, 0xB9, 0xBA, 0xC2, 0xC3, 0xC4, 0xC5, 0xC6, 0xC7, 0xC8,
    0xC9, 0xCA, 0xD2, 0xD3, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8, 0xD9, 0xDA, 0xE2, 0xE3, 0xE4, 0xE5, 0xE6, 0xE7,
    0xE8, 0xE9, 0xEA, 0xF2, 0xF3, 0xF4, 0xF5, 0xF6, 0xF7, 0xF8, 0xF9, 0xFA,
];

/// `jpeg` with [`STANDARD_DHT`] inserted before its first SOF marker when it has no DHT
/// segment of its own (borrowed unchanged otherwise, or when it is not a JPEG at all).
pub fn with_huffman_tables(jpeg: &[u8]) -> Cow<'_, [u8]> {
    if jpeg.len() < 4 || jpeg[0] != 0xFF || jpeg[1] != 0xD8 {
        return Cow::Borrowed(jpeg);
    }
    let mut i = 2;
    let mut insert_at = None;
    while i + 4 <= jpeg.len() {
        if jpeg[i] != 0xFF {
            break;
        }
        let marker = jpeg[i + 1];
        match marker {
            0xC4 => return Cow::Borrowed(jpeg),
            // Start of scan: the tables had to come before it.
            0xDA => break,
            // SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC).
            0xC0..=0xCF if marker != 0xC8 && marker != 0xCC => {
                insert_at.get_or_insert(i);
            }
            _ => {}
        }
        let len = usize::from(jpeg[i + 2]) << 8 | usize::from(jpeg[i + 3]);
        i += 2 + len;
    }
    let at = insert_at.unwrap_or(2);
    let mut v = Vec::with_capacity(jpeg.len() + STANDARD_DHT.len());
    v.extend_from_slice(&jpeg[..at]);
    v.extend_from_slice(&STANDARD_DHT);
    v.extend_from_slice(&jpeg[at..]);
    Cow::Owned(v)
}

/// Decodes one Motion-JPEG frame to RGB8, adding the standard Huffman tables when the frame
/// has none. `Incomplete` for a truncated or corrupt frame (UVC delivers those when USB
/// bandwidth runs short), naming the decoder's reason.
pub fn decode_mjpeg(jpeg: &[u8]) -> Result<FrameData, HalError> {
    let data = with_huffman_tables(jpeg);
    let img = image::load_from_memory_with_format(&data, image::ImageFormat::Jpeg).map_err(|e| {
        HalError::incomplete(format!("MJPEG frame of {} bytes does not decode: {e}", jpeg.len()))
    })?;
    Ok(FrameData::from_rgb_image(img.to_rgb8()))
}

/// Decodes one frame of `format` and converts it to `output`.
pub fn decode_frame(
    raw: &[u8],
    width: u32,
    height: u32,
    format: V4l2Format,
    output: PixelFormat,
) -> Result<FrameData, HalError> {
    let native = match format {
        V4l2Format::Yuyv => yuyv_to_rgb(raw, width, height)?,
        V4l2Format::Mjpeg => {
            let f = decode_mjpeg(raw)?;
            if (f.width, f.height) != (width, height) {
                return Err(HalError::incomplete(format!(
                    "MJPEG frame is {}x{}, the negotiated size is {width}x{height}",
                    f.width, f.height
                )));
            }
            f
        }
        V4l2Format::Grey => {
            let n = width as usize * height as usize;
            if raw.len() < n {
                return Err(HalError::incomplete(format!(
                    "a {width}x{height} GREY frame needs {n} bytes, found {}",
                    raw.len()
                )));
            }
            FrameData::new(width, height, PixelFormat::Mono8, raw[..n].to_vec())?
        }
    };
    native.to_format(output)
}

/// A driver timestamp (`struct timeval`) as nanoseconds; `None` for negative or absurd values.
pub fn timeval_to_ns(sec: i64, usec: i64) -> Option<u64> {
    if sec < 0 || !(0..1_000_000).contains(&usec) {
        return None;
    }
    u64::try_from(sec).ok()?.checked_mul(1_000_000_000)?.checked_add(u64::try_from(usec).ok()? * 1000)
}

/// Whether a frame stamped `frame_ns` answers a software trigger taken at `trigger_ns` (same
/// clock, CLOCK_MONOTONIC). UVC cameras stream continuously, so a "trigger" takes the first
/// frame stamped at or after it; older frames still queued in the driver are stale. UVC
/// drivers stamp the first byte of a frame, so the exposure may have begun up to one
/// exposure time before the trigger.
pub fn frame_follows_trigger(frame_ns: u64, trigger_ns: u64) -> bool {
    frame_ns >= trigger_ns
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::ErrorKind;

    #[test]
    fn fourcc_round_trip() {
        for f in [V4l2Format::Yuyv, V4l2Format::Mjpeg, V4l2Format::Grey] {
            assert_eq!(V4l2Format::from_fourcc(f.fourcc()), Some(f));
        }
        assert_eq!(V4l2Format::from_fourcc(*b"NV12"), None);
        assert_eq!(fourcc_str(*b"MJPG"), "MJPG");
        assert_eq!(fourcc_str([b'Y', 0, 0xff, b'V']), "Y??V");
    }

    #[test]
    fn yuyv_reference_colours_decode_within_one_level() {
        // BT.601 limited range: reference YCbCr values of black, white and the primaries.
        let cases: [([u8; 3], [u8; 3]); 5] = [
            ([16, 128, 128], [0, 0, 0]),
            ([235, 128, 128], [255, 255, 255]),
            ([81, 90, 240], [255, 0, 0]),
            ([145, 54, 34], [0, 255, 0]),
            ([41, 240, 110], [0, 0, 255]),
        ];
        for ([y, u, v], want) in cases {
            let f = yuyv_to_rgb(&[y, u, y, v], 2, 1).expect("valid");
            for px in f.data.chunks_exact(3) {
                for c in 0..3 {
                    assert!(
                        (i32::from(px[c]) - i32::from(want[c])).abs() <= 1,
                        "YUV {y},{u},{v} -> {px:?}, want {want:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn yuyv_pairs_share_chroma_but_not_luma() {
        let f = yuyv_to_rgb(&[16, 128, 235, 128], 2, 1).expect("valid");
        assert_eq!(f.data, [0, 0, 0, 255, 255, 255]);
        let e = yuyv_to_rgb(&[0; 7], 2, 2).expect_err("short");
        assert_eq!(e.kind(), ErrorKind::Incomplete);
        assert!(e.message().contains("needs 8 bytes, found 7"), "{e}");
        assert_eq!(yuyv_to_rgb(&[0; 12], 3, 2).err().map(|e| e.kind()), Some(ErrorKind::InvalidConfig));
        // Padding after the picture is ignored.
        assert_eq!(yuyv_to_rgb(&[16, 128, 16, 128, 9, 9], 2, 1).expect("padded").data.len(), 6);
    }

    /// A JPEG made by the `image` encoder (which writes the Annex K tables) of a test picture.
    fn test_jpeg() -> (Vec<u8>, image::RgbImage) {
        let img = image::RgbImage::from_fn(32, 16, |x, y| image::Rgb([(x * 8) as u8, (y * 16) as u8, 128]));
        let mut buf = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, 90).encode_image(&img).expect("encodes");
        (buf, img)
    }

    /// `jpeg` without its DHT segments, as UVC webcams send Motion-JPEG.
    fn strip_dht(jpeg: &[u8]) -> Vec<u8> {
        let mut out = jpeg[..2].to_vec();
        let mut i = 2;
        while i + 4 <= jpeg.len() && jpeg[i] == 0xFF && jpeg[i + 1] != 0xDA {
            let len = usize::from(jpeg[i + 2]) << 8 | usize::from(jpeg[i + 3]);
            if jpeg[i + 1] != 0xC4 {
                out.extend_from_slice(&jpeg[i..i + 2 + len]);
            }
            i += 2 + len;
        }
        out.extend_from_slice(&jpeg[i..]);
        out
    }

    #[test]
    fn mjpeg_without_huffman_tables_decodes_like_the_full_jpeg() {
        let (full, original) = test_jpeg();
        let stripped = strip_dht(&full);
        assert!(stripped.len() < full.len(), "the encoder wrote DHT segments");
        let a = decode_mjpeg(&full).expect("full jpeg");
        let b = decode_mjpeg(&stripped).expect("table-less mjpeg");
        assert_eq!(a, b, "the standard tables are the ones the encoder used");
        // Lossy, but close to the picture: mean absolute error below 4 levels.
        let mae: f64 = a
            .data
            .iter()
            .zip(original.as_raw())
            .map(|(&p, &q)| (f64::from(p) - f64::from(q)).abs())
            .sum::<f64>()
            / a.data.len() as f64;
        assert!(mae < 4.0, "mean abs error {mae}");
        assert!(matches!(with_huffman_tables(&full), Cow::Borrowed(_)), "tables present: unchanged");
    }

    #[test]
    fn corrupt_mjpeg_and_wrong_sizes_are_incomplete() {
        let (full, _) = test_jpeg();
        let e = decode_mjpeg(&full[..full.len() / 3]).expect_err("truncated");
        assert_eq!(e.kind(), ErrorKind::Incomplete);
        let e = decode_frame(&full, 64, 16, V4l2Format::Mjpeg, PixelFormat::Rgb8).expect_err("size");
        assert!(e.message().contains("is 32x16, the negotiated size is 64x16"), "{e}");
        let grey = decode_frame(&[1, 2, 3, 4], 2, 2, V4l2Format::Grey, PixelFormat::Rgb8).expect("grey");
        assert_eq!(grey.data, [1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4]);
        let m = decode_frame(&full, 32, 16, V4l2Format::Mjpeg, PixelFormat::Mono8).expect("mono");
        assert_eq!((m.format, m.data.len()), (PixelFormat::Mono8, 512));
    }

    #[test]
    fn driver_timestamps_convert_to_nanoseconds() {
        assert_eq!(timeval_to_ns(12, 345_678), Some(12_345_678_000));
        assert_eq!(timeval_to_ns(-1, 0), None);
        assert_eq!(timeval_to_ns(1, 1_000_000), None);
        assert_eq!(timeval_to_ns(i64::MAX, 0), None);
        assert!(frame_follows_trigger(10, 10));
        assert!(!frame_follows_trigger(9, 10));
    }
}
