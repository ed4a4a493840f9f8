//! [`V4l2Settings`]: the per-camera settings of the V4L2 backend as they appear in the daemon's
//! config (which device, payload format and size, frame rate, buffer pool, exposure mode, raw
//! gain), and their validation with key paths. Always compiled, so configs can be checked by
//! builds without the `v4l2` feature.

use serde::{Deserialize, Serialize};

use super::frames::V4l2Format;
use crate::error::ConfigIssue;

/// Settings of one V4L2 camera (`#[serde(default)]`, unknown keys rejected).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct V4l2Settings {
    /// Which device: a path (`/dev/video0`, `/dev/v4l/by-id/...`), or the card name
    /// (`HD Pro Webcam C920`) or bus info (`usb-0000:00:14.0-2`) that `wheatd cameras` lists.
    /// Names and bus info are looked up again on every reconnect, so they survive the device
    /// coming back under another `/dev/videoN`. Required.
    pub device: String,
    /// Payload format to negotiate (`mjpeg`, `yuyv`, `grey`); absent picks the first the device
    /// offers at the requested size, in that order (Motion-JPEG needs the least USB bandwidth).
    pub format: Option<V4l2Format>,
    /// Frame width to negotiate; absent takes the largest the device offers. Set with `height`.
    pub width: Option<u32>,
    /// Frame height to negotiate; set with `width`.
    pub height: Option<u32>,
    /// Frame rate to request (frames per second, 1..=240); absent keeps the device's.
    pub fps: Option<u32>,
    /// mmap buffers in the driver's queue (the pool), 2..=32.
    pub buffers: u32,
    /// Leave exposure to the camera (`capture.exposure_us` is then not applied). When false the
    /// device must have a manual exposure control.
    pub auto_exposure: bool,
    /// Analogue gain in the device's own units (V4L2 gain controls have no unit, so
    /// `capture.gain_db` must stay 0); absent leaves the device's gain as it is.
    pub gain: Option<i64>,
}

impl Default for V4l2Settings {
    fn default() -> Self {
        V4l2Settings {
            device: String::new(),
            format: None,
            width: None,
            height: None,
            fps: None,
            buffers: 4,
            auto_exposure: false,
            gain: None,
        }
    }
}

impl V4l2Settings {
    /// Checks what can be checked without the device; keys are relative to this struct.
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut v = Vec::new();
        if self.device.trim().is_empty() {
            v.push(ConfigIssue::new(
                "device",
                "required: a device path (/dev/video0), card name or bus info as `wheatd cameras` lists them",
            ));
        } else if self.device.contains('\0') {
            v.push(ConfigIssue::new(
                "device",
                format!("must not contain a NUL character, found {:?}", self.device),
            ));
        }
        match (self.width, self.height) {
            (Some(0), _) => v.push(ConfigIssue::new("width", "must be > 0, found 0")),
            (Some(_), None) => v.push(ConfigIssue::new("height", "required when width is set")),
            (None, Some(_)) => v.push(ConfigIssue::new("width", "required when height is set")),
            _ => {}
        }
        if self.height == Some(0) {
            v.push(ConfigIssue::new("height", "must be > 0, found 0"));
        }
        if let (Some(V4l2Format::Yuyv), Some(w)) = (self.format, self.width) {
            if !w.is_multiple_of(2) {
                v.push(ConfigIssue::new("width", format!("YUYV needs an even width, found {w}")));
            }
        }
        if let Some(f) = self.fps {
            if !(1..=240).contains(&f) {
                v.push(ConfigIssue::new("fps", format!("must be 1..=240 frames per second, found {f}")));
            }
        }
        if !(2..=32).contains(&self.buffers) {
            v.push(ConfigIssue::new("buffers", format!("must be 2..=32, found {}", self.buffers)));
        }
        v
    }

    /// The requested size, when both `width` and `height` are set.
    pub fn size(&self) -> Option<(u32, u32)> {
        self.width.zip(self.height)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_parse_from_toml_with_defaults() {
        let s: V4l2Settings = toml::from_str(
            "device = \"/dev/video0\"\nformat = \"mjpeg\"\nwidth = 1280\nheight = 720\nfps = 30\ngain = 64",
        )
        .expect("valid");
        assert_eq!(s.format, Some(V4l2Format::Mjpeg));
        assert_eq!(s.size(), Some((1280, 720)));
        assert_eq!((s.buffers, s.auto_exposure, s.gain), (4, false, Some(64)));
        assert!(s.validate().is_empty(), "{:?}", s.validate());
        let e = toml::from_str::<V4l2Settings>("device = \"x\"\nformat = \"h264\"").expect_err("format");
        assert!(e.to_string().contains("unknown variant `h264`"), "{e}");
        let e = toml::from_str::<V4l2Settings>("dev = \"x\"").expect_err("unknown key");
        assert!(e.to_string().contains("unknown field"), "{e}");
    }

    #[test]
    fn each_bad_value_is_reported_under_its_key() {
        let cases: Vec<(V4l2Settings, &str, &str)> = vec![
            (V4l2Settings::default(), "device", "required"),
            (
                V4l2Settings { device: "/dev/video0".into(), width: Some(640), ..Default::default() },
                "height",
                "required when width is set",
            ),
            (
                V4l2Settings { device: "/dev/video0".into(), height: Some(480), ..Default::default() },
                "width",
                "required when height is set",
            ),
            (
                V4l2Settings {
                    device: "/dev/video0".into(),
                    width: Some(641),
                    height: Some(480),
                    format: Some(V4l2Format::Yuyv),
                    ..Default::default()
                },
                "width",
                "even width, found 641",
            ),
            (
                V4l2Settings { device: "/dev/video0".into(), fps: Some(0), ..Default::default() },
                "fps",
                "found 0",
            ),
            (
                V4l2Settings { device: "/dev/video0".into(), buffers: 1, ..Default::default() },
                "buffers",
                "must be 2..=32, found 1",
            ),
        ];
        for (s, key, text) in cases {
            let issues = s.validate();
            assert_eq!(issues.len(), 1, "{issues:?}");
            assert_eq!(issues[0].path, key);
            assert!(issues[0].message.contains(text), "{:?} lacks {text:?}", issues[0].message);
        }
    }
}
