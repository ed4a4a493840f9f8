//! The camera abstraction: the [`Camera`] trait every backend implements, and the types it
//! speaks — [`CameraInfo`], [`CameraConfig`] (exposure, gain, pixel format, ROI),
//! [`TriggerMode`], [`Frame`] / [`FrameData`] and [`StreamStats`].
//!
//! The protocol is the one industrial cameras use: `configure`, `arm` a trigger source, then
//! for each exposure `trigger` (software) or wait for the line (hardware) and `grab` the frame
//! with a timeout. The application synchronises many cameras by arming all, triggering all,
//! then grabbing all. Calls are blocking; the daemon runs them on blocking threads.

use std::fmt;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::error::{ConfigIssue, HalError};

/// Pixel layout of a frame's payload (names follow GenICam PFNC).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PixelFormat {
    /// 8-bit grey, one byte per pixel.
    Mono8,
    /// 8-bit RGB, three bytes per pixel, R first.
    Rgb8,
}

impl PixelFormat {
    /// Bytes per pixel.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Mono8 => 1,
            PixelFormat::Rgb8 => 3,
        }
    }

    /// The config spelling (`mono8`, `rgb8`).
    pub fn as_str(self) -> &'static str {
        match self {
            PixelFormat::Mono8 => "mono8",
            PixelFormat::Rgb8 => "rgb8",
        }
    }
}

impl fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Region of interest on the sensor, in pixels; frames are `width` x `height`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Roi {
    /// Left edge (column of the first pixel).
    pub x: u32,
    /// Top edge (row of the first pixel).
    pub y: u32,
    /// Width in pixels (> 0).
    pub width: u32,
    /// Height in pixels (> 0).
    pub height: u32,
}

impl Roi {
    /// The whole sensor of `width` x `height`.
    pub fn full(width: u32, height: u32) -> Self {
        Roi { x: 0, y: 0, width, height }
    }
}

impl fmt::Display for Roi {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}+{}+{}", self.width, self.height, self.x, self.y)
    }
}

/// How exposures are started once a camera is armed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TriggerMode {
    /// Each [`Camera::trigger`] call starts one exposure.
    Software,
    /// A rising edge on the camera's input `line` starts one exposure.
    Hardware {
        /// Input line number, as listed in [`CameraInfo::trigger_lines`].
        line: u32,
    },
}

impl fmt::Display for TriggerMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TriggerMode::Software => f.write_str("software trigger"),
            TriggerMode::Hardware { line } => write!(f, "hardware trigger on line {line}"),
        }
    }
}

/// What a camera is and what it can do; fixed while it is open.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CameraInfo {
    /// Identifier the application uses (config key, log name), e.g. `c03`.
    pub id: String,
    /// Device serial number.
    pub serial: String,
    /// Vendor name.
    pub vendor: String,
    /// Model name.
    pub model: String,
    /// Sensor width in pixels.
    pub width: u32,
    /// Sensor height in pixels.
    pub height: u32,
    /// Pixel formats [`Camera::configure`] accepts, preferred first.
    pub pixel_formats: Vec<PixelFormat>,
    /// Allowed exposure, microseconds, inclusive `(min, max)`.
    pub exposure_range_us: (f64, f64),
    /// Allowed analogue gain, dB, inclusive `(min, max)`.
    pub gain_range_db: (f64, f64),
    /// Input lines usable for [`TriggerMode::Hardware`]; empty when there are none.
    pub trigger_lines: Vec<u32>,
}

impl CameraInfo {
    /// Checks `config` against this camera's capabilities; returns the effective ROI (the
    /// whole sensor when `config.roi` is `None`). Unknown pixel formats are `NotSupported`,
    /// out-of-range values `InvalidConfig`; messages name the camera, the value and the range.
    pub fn check_config(&self, config: &CameraConfig) -> Result<Roi, HalError> {
        let id = &self.id;
        if !self.pixel_formats.contains(&config.pixel_format) {
            let list: Vec<&str> = self.pixel_formats.iter().map(|p| p.as_str()).collect();
            return Err(HalError::not_supported(format!(
                "camera {id}: pixel format {} not supported; supported: {}",
                config.pixel_format,
                list.join(", ")
            )));
        }
        let (emin, emax) = self.exposure_range_us;
        if !(config.exposure_us.is_finite() && config.exposure_us >= emin && config.exposure_us <= emax) {
            return Err(HalError::invalid_config(format!(
                "camera {id}: exposure {} us outside [{emin}, {emax}] us",
                config.exposure_us
            )));
        }
        let (gmin, gmax) = self.gain_range_db;
        if !(config.gain_db.is_finite() && config.gain_db >= gmin && config.gain_db <= gmax) {
            return Err(HalError::invalid_config(format!(
                "camera {id}: gain {} dB outside [{gmin}, {gmax}] dB",
                config.gain_db
            )));
        }
        let roi = config.roi.unwrap_or(Roi::full(self.width, self.height));
        let fits_x = u64::from(roi.x) + u64::from(roi.width) <= u64::from(self.width);
        let fits_y = u64::from(roi.y) + u64::from(roi.height) <= u64::from(self.height);
        if roi.width == 0 || roi.height == 0 || !fits_x || !fits_y {
            return Err(HalError::invalid_config(format!(
                "camera {id}: ROI {roi} does not fit the {}x{} sensor (needs width, height > 0)",
                self.width, self.height
            )));
        }
        Ok(roi)
    }
}

/// Acquisition settings. Deserializable from the application's config
/// (`#[serde(default)]`, unknown keys rejected).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Exposure time in microseconds (default 10 000).
    pub exposure_us: f64,
    /// Analogue gain in dB (default 0).
    pub gain_db: f64,
    /// Payload layout (default `rgb8`).
    pub pixel_format: PixelFormat,
    /// Sensor region to read out; `None` (default) reads the whole sensor.
    pub roi: Option<Roi>,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig { exposure_us: 10_000.0, gain_db: 0.0, pixel_format: PixelFormat::Rgb8, roi: None }
    }
}

impl CameraConfig {
    /// Checks what can be checked without a camera (finite, positive exposure; finite gain;
    /// non-empty ROI); keys are relative to this struct.
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut issues = Vec::new();
        if !(self.exposure_us.is_finite() && self.exposure_us > 0.0) {
            issues.push(ConfigIssue::new(
                "exposure_us",
                format!("must be a positive number of microseconds, found {}", self.exposure_us),
            ));
        }
        if !self.gain_db.is_finite() {
            issues.push(ConfigIssue::new(
                "gain_db",
                format!("must be a finite number of dB, found {}", self.gain_db),
            ));
        }
        if let Some(roi) = &self.roi {
            if roi.width == 0 {
                issues.push(ConfigIssue::new("roi.width", "must be > 0, found 0"));
            }
            if roi.height == 0 {
                issues.push(ConfigIssue::new("roi.height", "must be > 0, found 0"));
            }
        }
        issues
    }
}

/// A picture: size, layout and payload, without acquisition metadata.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FrameData {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Payload layout.
    pub format: PixelFormat,
    /// Row-major payload, no padding: `width * height * bytes_per_pixel` bytes.
    pub data: Vec<u8>,
}

impl FrameData {
    /// A frame of the given size and format; `Incomplete` if `data` has the wrong length.
    pub fn new(width: u32, height: u32, format: PixelFormat, data: Vec<u8>) -> Result<Self, HalError> {
        let f = FrameData { width, height, format, data };
        f.check_len()?;
        Ok(f)
    }

    /// An RGB8 frame holding `image`.
    pub fn from_rgb_image(image: image::RgbImage) -> Self {
        let (width, height) = image.dimensions();
        FrameData { width, height, format: PixelFormat::Rgb8, data: image.into_raw() }
    }

    /// A Mono8 frame holding `image`.
    pub fn from_gray_image(image: image::GrayImage) -> Self {
        let (width, height) = image.dimensions();
        FrameData { width, height, format: PixelFormat::Mono8, data: image.into_raw() }
    }

    /// Payload length implied by size and format (`None` if it overflows `usize`).
    pub fn expected_len(&self) -> Option<usize> {
        (self.width as usize).checked_mul(self.height as usize)?.checked_mul(self.format.bytes_per_pixel())
    }

    /// `Incomplete` unless the payload length matches size and format.
    pub fn check_len(&self) -> Result<(), HalError> {
        match self.expected_len() {
            Some(n) if n == self.data.len() => Ok(()),
            expected => Err(HalError::incomplete(format!(
                "payload of a {}x{} {} frame should be {} bytes, found {}",
                self.width,
                self.height,
                self.format,
                expected.map_or_else(|| "more than usize::MAX".to_string(), |n| n.to_string()),
                self.data.len()
            ))),
        }
    }

    /// The same picture in `format`: RGB to grey uses Rec. 601 luma
    /// (`(299 R + 587 G + 114 B) / 1000`, rounded), grey to RGB repeats the value.
    pub fn to_format(&self, format: PixelFormat) -> Result<FrameData, HalError> {
        self.check_len()?;
        let data = match (self.format, format) {
            (PixelFormat::Rgb8, PixelFormat::Rgb8) | (PixelFormat::Mono8, PixelFormat::Mono8) => {
                self.data.clone()
            }
            (PixelFormat::Rgb8, PixelFormat::Mono8) => self
                .data
                .chunks_exact(3)
                .map(|p| {
                    let y = 299 * u32::from(p[0]) + 587 * u32::from(p[1]) + 114 * u32::from(p[2]);
                    // At most 255, so the narrowing cannot truncate.
                    ((y + 500) / 1000) as u8
                })
                .collect(),
            (PixelFormat::Mono8, PixelFormat::Rgb8) => self.data.iter().flat_map(|&v| [v, v, v]).collect(),
        };
        Ok(FrameData { width: self.width, height: self.height, format, data })
    }

    /// The picture as an 8-bit RGB image (grey is repeated into R, G, B).
    pub fn to_rgb_image(&self) -> Result<image::RgbImage, HalError> {
        let rgb = self.to_format(PixelFormat::Rgb8)?;
        image::RgbImage::from_raw(rgb.width, rgb.height, rgb.data).ok_or_else(|| {
            HalError::incomplete(format!("payload does not fill a {}x{} RGB image", self.width, self.height))
        })
    }

    /// The part of the picture inside `roi`; `InvalidConfig` if `roi` is empty or leaves it.
    pub fn crop(&self, roi: Roi) -> Result<FrameData, HalError> {
        self.check_len()?;
        let fits_x = u64::from(roi.x) + u64::from(roi.width) <= u64::from(self.width);
        let fits_y = u64::from(roi.y) + u64::from(roi.height) <= u64::from(self.height);
        if roi.width == 0 || roi.height == 0 || !fits_x || !fits_y {
            return Err(HalError::invalid_config(format!(
                "ROI {roi} does not fit a {}x{} frame",
                self.width, self.height
            )));
        }
        let bpp = self.format.bytes_per_pixel();
        let row_len = self.width as usize * bpp;
        let (x0, w) = (roi.x as usize * bpp, roi.width as usize * bpp);
        let mut data = Vec::with_capacity(w * roi.height as usize);
        for row in self.data.chunks_exact(row_len).skip(roi.y as usize).take(roi.height as usize) {
            data.extend_from_slice(&row[x0..x0 + w]);
        }
        Ok(FrameData { width: roi.width, height: roi.height, format: self.format, data })
    }
}

/// CRC-32 (IEEE) of a payload, as carried in [`Frame::checksum`].
pub fn payload_checksum(data: &[u8]) -> u32 {
    crc32fast::hash(data)
}

/// One acquired frame with its acquisition metadata.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Frame {
    /// Per-camera frame number, counted per trigger from 0; a gap means a frame was lost.
    pub sequence: u64,
    /// Device timestamp of the exposure start, nanoseconds of the device's clock, if the
    /// device reports one.
    pub device_timestamp_ns: Option<u64>,
    /// Host time (the camera's [`Clock`](crate::Clock), since the Unix epoch) at delivery.
    pub host_timestamp: Duration,
    /// CRC-32 of the payload as the device sent it, if the backend has one; see
    /// [`Frame::verify`].
    pub checksum: Option<u32>,
    /// The picture.
    pub image: FrameData,
}

impl Frame {
    /// Checks the payload: its length must match size and format, and it must match
    /// [`checksum`](Frame::checksum) when there is one. Failures are `Incomplete`.
    pub fn verify(&self) -> Result<(), HalError> {
        self.image
            .check_len()
            .map_err(|e| HalError::incomplete(format!("frame {}: {}", self.sequence, e.message())))?;
        if let Some(expected) = self.checksum {
            let found = payload_checksum(&self.image.data);
            if found != expected {
                return Err(HalError::incomplete(format!(
                    "frame {}: payload checksum {found:08x} does not match the device's {expected:08x}",
                    self.sequence
                )));
            }
        }
        Ok(())
    }
}

/// Counters of one camera's stream since it was opened.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct StreamStats {
    /// Exposures started (software triggers accepted).
    pub triggers: u64,
    /// Frames returned by `grab`.
    pub frames_delivered: u64,
    /// `grab` calls that ended in `Timeout`.
    pub timeouts: u64,
    /// Frames the camera received incomplete or corrupt (`grab` returned `Incomplete`).
    pub incomplete: u64,
    /// Times the device was lost.
    pub disconnects: u64,
    /// Times the device came back after being lost.
    pub reconnects: u64,
}

/// A camera. Synchronous and blocking; `Send` so it can move to a worker thread.
pub trait Camera: Send {
    /// Identity and capabilities.
    fn info(&self) -> &CameraInfo;

    /// The settings in force (the defaults until [`configure`](Camera::configure) succeeds).
    fn config(&self) -> &CameraConfig;

    /// Applies `config` (all or nothing). `NotSupported` for a pixel format the camera lacks,
    /// `InvalidConfig` for out-of-range values or a format/ROI change while armed.
    fn configure(&mut self, config: &CameraConfig) -> Result<(), HalError>;

    /// Starts acquisition with trigger source `mode`; re-arming replaces the mode and drops
    /// exposures not yet grabbed.
    fn arm(&mut self, mode: TriggerMode) -> Result<(), HalError>;

    /// Stops acquisition; exposures not yet grabbed are dropped.
    fn disarm(&mut self) -> Result<(), HalError>;

    /// Starts one exposure now. `InvalidConfig` unless armed with [`TriggerMode::Software`].
    fn trigger(&mut self) -> Result<(), HalError>;

    /// Waits up to `timeout` for the next frame, oldest first. `Timeout` when none arrives,
    /// `Incomplete` for a damaged frame, `Disconnected` while the device is lost.
    fn grab(&mut self, timeout: Duration) -> Result<Frame, HalError>;

    /// Whether the device is reachable now.
    fn is_connected(&self) -> bool;

    /// Stream counters.
    fn stats(&self) -> StreamStats;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::ErrorKind;

    fn info() -> CameraInfo {
        CameraInfo {
            id: "c01".into(),
            serial: "S1".into(),
            vendor: "v".into(),
            model: "m".into(),
            width: 64,
            height: 48,
            pixel_formats: vec![PixelFormat::Rgb8],
            exposure_range_us: (10.0, 1e6),
            gain_range_db: (0.0, 24.0),
            trigger_lines: vec![],
        }
    }

    #[test]
    fn check_config_accepts_defaults_and_reports_each_bad_value() {
        let i = info();
        assert_eq!(i.check_config(&CameraConfig::default()).ok(), Some(Roi::full(64, 48)));
        let roi = Roi { x: 8, y: 8, width: 56, height: 40 };
        let ok = CameraConfig { roi: Some(roi), ..CameraConfig::default() };
        assert_eq!(i.check_config(&ok).ok(), Some(roi));

        let bad = |c: CameraConfig| i.check_config(&c).err().map(|e| (e.kind(), e.to_string()));
        let cases: Vec<(CameraConfig, ErrorKind, &str)> = vec![
            (
                CameraConfig { pixel_format: PixelFormat::Mono8, ..Default::default() },
                ErrorKind::NotSupported,
                "pixel format mono8 not supported; supported: rgb8",
            ),
            (
                CameraConfig { exposure_us: 5.0, ..Default::default() },
                ErrorKind::InvalidConfig,
                "exposure 5 us outside [10, 1000000] us",
            ),
            (
                CameraConfig { exposure_us: f64::NAN, ..Default::default() },
                ErrorKind::InvalidConfig,
                "exposure NaN us",
            ),
            (
                CameraConfig { gain_db: 30.0, ..Default::default() },
                ErrorKind::InvalidConfig,
                "gain 30 dB outside [0, 24] dB",
            ),
            (
                CameraConfig { roi: Some(Roi { x: 9, y: 8, width: 56, height: 40 }), ..Default::default() },
                ErrorKind::InvalidConfig,
                "ROI 56x40+9+8 does not fit the 64x48 sensor",
            ),
            (
                CameraConfig { roi: Some(Roi { x: 0, y: 0, width: 0, height: 4 }), ..Default::default() },
                ErrorKind::InvalidConfig,
                "ROI 0x4+0+0",
            ),
        ];
        for (cfg, kind, text) in cases {
            let (k, msg) = bad(cfg).expect("config should be rejected");
            assert_eq!(k, kind, "{msg}");
            assert!(msg.contains(text), "{msg:?} lacks {text:?}");
            assert!(msg.contains("camera c01"), "{msg}");
        }
    }

    #[test]
    fn camera_config_deserializes_with_defaults_and_rejects_unknown_keys() {
        let c: CameraConfig =
            toml::from_str("exposure_us = 2000.0\npixel_format = \"mono8\"").expect("valid config");
        assert_eq!(c.exposure_us, 2000.0);
        assert_eq!(c.pixel_format, PixelFormat::Mono8);
        assert_eq!(c.gain_db, 0.0);
        assert_eq!(c.roi, None);
        let e = toml::from_str::<CameraConfig>("exposure = 2000.0").err();
        assert!(e.map(|e| e.to_string()).unwrap_or_default().contains("unknown field"));
        let bad = CameraConfig {
            exposure_us: -1.0,
            gain_db: f64::INFINITY,
            roi: Some(Roi { x: 0, y: 0, width: 0, height: 0 }),
            ..Default::default()
        };
        let keys: Vec<String> = bad.validate().into_iter().map(|i| i.path).collect();
        assert_eq!(keys, ["exposure_us", "gain_db", "roi.width", "roi.height"]);
        assert!(CameraConfig::default().validate().is_empty());
    }

    #[test]
    fn trigger_mode_deserializes_from_toml() {
        #[derive(Deserialize)]
        struct W {
            t: TriggerMode,
        }
        let s: W = toml::from_str("t = \"software\"").expect("software");
        assert_eq!(s.t, TriggerMode::Software);
        let h: W = toml::from_str("t = { hardware = { line = 2 } }").expect("hardware");
        assert_eq!(h.t, TriggerMode::Hardware { line: 2 });
    }

    #[test]
    fn format_conversion_uses_rec601_and_round_trips_grey() {
        let rgb = FrameData::new(2, 1, PixelFormat::Rgb8, vec![255, 0, 0, 10, 20, 30]).expect("valid frame");
        let grey = rgb.to_format(PixelFormat::Mono8).expect("to mono");
        // 299*255/1000 = 76.245 -> 76; (2990 + 11740 + 3420)/1000 = 18.15 -> 18
        assert_eq!(grey.data, vec![76, 18]);
        let back = grey.to_format(PixelFormat::Rgb8).expect("to rgb");
        assert_eq!(back.data, vec![76, 76, 76, 18, 18, 18]);
        assert_eq!(back.to_format(PixelFormat::Rgb8).expect("same"), back);
        let img = grey.to_rgb_image().expect("image");
        assert_eq!(img.get_pixel(1, 0).0, [18, 18, 18]);
    }

    #[test]
    fn wrong_payload_length_is_incomplete() {
        let e = FrameData::new(4, 4, PixelFormat::Rgb8, vec![0; 47]).err();
        let e = e.expect("short payload rejected");
        assert_eq!(e.kind(), ErrorKind::Incomplete);
        assert!(e.message().contains("should be 48 bytes, found 47"), "{e}");
        let f = FrameData { width: 4, height: 4, format: PixelFormat::Mono8, data: vec![0; 3] };
        assert_eq!(f.to_format(PixelFormat::Rgb8).err().map(|e| e.kind()), Some(ErrorKind::Incomplete));
    }

    #[test]
    fn crop_takes_the_roi_rows_and_columns() {
        let data: Vec<u8> = (0..12).collect(); // 4x3 mono
        let f = FrameData::new(4, 3, PixelFormat::Mono8, data).expect("valid");
        let c = f.crop(Roi { x: 1, y: 1, width: 2, height: 2 }).expect("fits");
        assert_eq!((c.width, c.height), (2, 2));
        assert_eq!(c.data, vec![5, 6, 9, 10]);
        let rgb = f.to_format(PixelFormat::Rgb8).expect("rgb");
        let c = rgb.crop(Roi { x: 3, y: 2, width: 1, height: 1 }).expect("fits");
        assert_eq!(c.data, vec![11, 11, 11]);
        let e = f.crop(Roi { x: 3, y: 0, width: 2, height: 1 }).err().map(|e| e.kind());
        assert_eq!(e, Some(ErrorKind::InvalidConfig));
    }

    #[test]
    fn verify_detects_flipped_bits_and_short_payloads() {
        let image = FrameData::new(2, 2, PixelFormat::Mono8, vec![1, 2, 3, 4]).expect("valid");
        let mut frame = Frame {
            sequence: 7,
            device_timestamp_ns: None,
            host_timestamp: Duration::ZERO,
            checksum: Some(payload_checksum(&image.data)),
            image,
        };
        assert!(frame.verify().is_ok());
        frame.image.data[2] ^= 0x10;
        let e = frame.verify().expect_err("bit flip detected");
        assert_eq!(e.kind(), ErrorKind::Incomplete);
        assert!(e.message().starts_with("frame 7: payload checksum"), "{e}");
        frame.checksum = None;
        assert!(frame.verify().is_ok(), "without a checksum only the length is checked");
        frame.image.data.pop();
        assert_eq!(frame.verify().err().map(|e| e.kind()), Some(ErrorKind::Incomplete));
    }
}
