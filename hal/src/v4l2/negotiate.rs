//! What the V4L2 backend decides from what a device reports, as pure functions so they are
//! tested without a device: the capability check ([`check_capabilities`]), payload format and
//! size negotiation against the enumerated formats ([`choose_format`]), finding a device by
//! path, card name or bus info ([`resolve_device`]), exposure units
//! ([`exposure_to_v4l2`]) and the mapping of `errno` values to [`ErrorKind`]s ([`errno_kind`],
//! [`io_error`]).

use std::fmt::{self, Write as _};
use std::path::PathBuf;

use serde::Serialize;

use super::frames::{fourcc_str, V4l2Format};
use crate::error::{ErrorKind, HalError};

/// `V4L2_CAP_VIDEO_CAPTURE`: single-planar video capture.
pub const CAP_VIDEO_CAPTURE: u32 = 0x0000_0001;
/// `V4L2_CAP_VIDEO_CAPTURE_MPLANE`: multi-planar video capture (not handled by this backend).
pub const CAP_VIDEO_CAPTURE_MPLANE: u32 = 0x0000_1000;
/// `V4L2_CAP_META_CAPTURE`: metadata capture (the second node of a UVC camera).
pub const CAP_META_CAPTURE: u32 = 0x0080_0000;
/// `V4L2_CAP_STREAMING`: the streaming (mmap) I/O method.
pub const CAP_STREAMING: u32 = 0x0400_0000;

/// Names of the capability bits a capture node is judged by, for messages.
fn capability_names(caps: u32) -> String {
    let names = [
        (CAP_VIDEO_CAPTURE, "VIDEO_CAPTURE"),
        (0x0000_0002, "VIDEO_OUTPUT"),
        (CAP_VIDEO_CAPTURE_MPLANE, "VIDEO_CAPTURE_MPLANE"),
        (0x0000_2000, "VIDEO_OUTPUT_MPLANE"),
        (0x0000_8000, "VIDEO_M2M"),
        (0x0000_4000, "VIDEO_M2M_MPLANE"),
        (CAP_META_CAPTURE, "META_CAPTURE"),
        (0x0100_0000, "READWRITE"),
        (CAP_STREAMING, "STREAMING"),
    ];
    let found: Vec<&str> = names.iter().filter(|(bit, _)| caps & bit != 0).map(|(_, n)| *n).collect();
    if found.is_empty() {
        format!("none (0x{caps:08x})")
    } else {
        found.join(" | ")
    }
}

/// Checks a node's device capabilities (`v4l2_capability.device_caps`): it must be a
/// single-planar VIDEO_CAPTURE node with STREAMING I/O. `NotSupported` otherwise, naming
/// what was expected and what the node offers (a UVC camera's metadata node, an output or
/// multi-planar device).
pub fn check_capabilities(what: &str, caps: u32) -> Result<(), HalError> {
    let need = CAP_VIDEO_CAPTURE | CAP_STREAMING;
    if caps & need == need {
        return Ok(());
    }
    let hint = if caps & CAP_META_CAPTURE != 0 && caps & CAP_VIDEO_CAPTURE == 0 {
        " (this is a metadata node; UVC cameras capture on the other /dev/video node of the pair)"
    } else if caps & CAP_VIDEO_CAPTURE_MPLANE != 0 {
        " (multi-planar capture is not supported)"
    } else {
        ""
    };
    Err(HalError::not_supported(format!(
        "{what}: expected a VIDEO_CAPTURE | STREAMING device, found {}{hint}",
        capability_names(caps)
    )))
}

/// Frame sizes a device offers for one format (`VIDIOC_ENUM_FRAMESIZES`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum SizeRange {
    /// One size.
    Discrete {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
    },
    /// Every size from min to max in steps (continuous when the steps are 1).
    Stepwise {
        /// Smallest width.
        min_width: u32,
        /// Largest width.
        max_width: u32,
        /// Width step (0 is read as 1).
        step_width: u32,
        /// Smallest height.
        min_height: u32,
        /// Largest height.
        max_height: u32,
        /// Height step (0 is read as 1).
        step_height: u32,
    },
}

impl SizeRange {
    /// Whether `width` x `height` is one of the sizes.
    pub fn contains(&self, width: u32, height: u32) -> bool {
        match *self {
            SizeRange::Discrete { width: w, height: h } => (w, h) == (width, height),
            SizeRange::Stepwise { min_width, max_width, step_width, min_height, max_height, step_height } => {
                let on = |v: u32, min: u32, max: u32, step: u32| {
                    (min..=max).contains(&v) && (v - min).is_multiple_of(step.max(1))
                };
                on(width, min_width, max_width, step_width) && on(height, min_height, max_height, step_height)
            }
        }
    }

    /// The largest size (by area).
    pub fn largest(&self) -> (u32, u32) {
        match *self {
            SizeRange::Discrete { width, height } => (width, height),
            SizeRange::Stepwise { min_width, max_width, step_width, min_height, max_height, step_height } => {
                let top = |min: u32, max: u32, step: u32| {
                    if max < min {
                        min
                    } else {
                        max - (max - min) % step.max(1)
                    }
                };
                (top(min_width, max_width, step_width), top(min_height, max_height, step_height))
            }
        }
    }
}

impl fmt::Display for SizeRange {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            SizeRange::Discrete { width, height } => write!(f, "{width}x{height}"),
            SizeRange::Stepwise { min_width, max_width, step_width, min_height, max_height, step_height } => {
                write!(f, "{min_width}..{max_width}")?;
                if step_width > 1 {
                    write!(f, "/{step_width}")?;
                }
                write!(f, "x{min_height}..{max_height}")?;
                if step_height > 1 {
                    write!(f, "/{step_height}")?;
                }
                Ok(())
            }
        }
    }
}

/// One payload format a device offers (`VIDIOC_ENUM_FMT`) with its frame sizes.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct OfferedFormat {
    /// FourCC code (`MJPG`, `YUYV`, `H264`, ...).
    pub fourcc: [u8; 4],
    /// The driver's description (`Motion-JPEG`).
    pub description: String,
    /// Frame sizes offered in this format.
    pub sizes: Vec<SizeRange>,
}

impl fmt::Display for OfferedFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let sizes: Vec<String> = self.sizes.iter().map(ToString::to_string).collect();
        write!(
            f,
            "{} ({})",
            fourcc_str(self.fourcc),
            if sizes.is_empty() { "no sizes".to_string() } else { sizes.join(", ") }
        )
    }
}

/// The whole offer, one format after another, for messages.
pub fn describe_offer(offered: &[OfferedFormat]) -> String {
    if offered.is_empty() {
        return "no formats".to_string();
    }
    let mut s = String::new();
    for (i, o) in offered.iter().enumerate() {
        let _ = write!(s, "{}{o}", if i == 0 { "" } else { "; " });
    }
    s
}

/// The negotiated payload: format and frame size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Negotiated {
    /// Payload format.
    pub format: V4l2Format,
    /// Frame width.
    pub width: u32,
    /// Frame height.
    pub height: u32,
}

/// Formats tried when the config names none, in order: Motion-JPEG needs the least USB
/// bandwidth, YUYV is uncompressed, GREY is for monochrome sensors.
pub const FORMAT_PREFERENCE: [V4l2Format; 3] = [V4l2Format::Mjpeg, V4l2Format::Yuyv, V4l2Format::Grey];

/// Picks the payload from what the device offers. `want` fixes the format (else the first of
/// [`FORMAT_PREFERENCE`] that fits), `size` the frame size (else the largest offered in the
/// chosen format; with no format given, the largest over all decodable formats, ties going to
/// the preferred one). `NotSupported` when nothing fits, listing everything the device offers.
pub fn choose_format(
    what: &str,
    offered: &[OfferedFormat],
    want: Option<V4l2Format>,
    size: Option<(u32, u32)>,
) -> Result<Negotiated, HalError> {
    let formats: Vec<V4l2Format> = match want {
        Some(f) => vec![f],
        None => FORMAT_PREFERENCE.to_vec(),
    };
    let sizes_of = |f: V4l2Format| -> Vec<SizeRange> {
        offered.iter().filter(|o| o.fourcc == f.fourcc()).flat_map(|o| o.sizes.iter().copied()).collect()
    };
    let usable =
        |f: V4l2Format, (w, h): (u32, u32)| w > 0 && h > 0 && (f != V4l2Format::Yuyv || w.is_multiple_of(2));
    let offer = describe_offer(offered);
    if let Some(f) = want {
        if !offered.iter().any(|o| o.fourcc == f.fourcc()) {
            return Err(HalError::not_supported(format!(
                "{what}: format {} ({}) not offered; the device offers {offer}",
                f,
                fourcc_str(f.fourcc())
            )));
        }
    }
    match size {
        Some((w, h)) => {
            for &f in &formats {
                if usable(f, (w, h)) && sizes_of(f).iter().any(|r| r.contains(w, h)) {
                    return Ok(Negotiated { format: f, width: w, height: h });
                }
            }
            let names: Vec<&str> = formats.iter().map(|f| f.as_str()).collect();
            Err(HalError::not_supported(format!(
                "{what}: size {w}x{h} not offered in {}; the device offers {offer}",
                names.join(" or ")
            )))
        }
        None => {
            let mut best: Option<(u64, Negotiated)> = None;
            for &f in &formats {
                for r in sizes_of(f) {
                    let (w, h) = r.largest();
                    let area = u64::from(w) * u64::from(h);
                    if usable(f, (w, h)) && best.as_ref().is_none_or(|(a, _)| area > *a) {
                        best = Some((area, Negotiated { format: f, width: w, height: h }));
                    }
                }
            }
            best.map(|(_, n)| n).ok_or_else(|| {
                HalError::not_supported(format!(
                    "{what}: no format this backend decodes (MJPG, YUYV, GREY); the device offers {offer}"
                ))
            })
        }
    }
}

/// A capture-capable node found by discovery, as [`resolve_device`] matches it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NodeIdentity {
    /// Device node (`/dev/video0`).
    pub path: PathBuf,
    /// Card name (`HD Pro Webcam C920`).
    pub card: String,
    /// Bus info (`usb-0000:00:14.0-2`).
    pub bus_info: String,
}

/// The node `spec` names: a path (anything starting with `/`) as is, else the one capture
/// node whose card name or bus info equals `spec`. `Disconnected` when none matches (listing
/// what was found: the camera may be unplugged), `InvalidConfig` when a card name matches
/// several nodes (two identical webcams: name one by bus info).
pub fn resolve_device(what: &str, spec: &str, nodes: &[NodeIdentity]) -> Result<PathBuf, HalError> {
    if spec.starts_with('/') {
        return Ok(PathBuf::from(spec));
    }
    if let Some(n) = nodes.iter().find(|n| n.bus_info == spec) {
        return Ok(n.path.clone());
    }
    let by_card: Vec<&NodeIdentity> = nodes.iter().filter(|n| n.card == spec).collect();
    let list = |ns: &[&NodeIdentity]| -> String {
        let v: Vec<String> =
            ns.iter().map(|n| format!("{} ({:?}, bus {})", n.path.display(), n.card, n.bus_info)).collect();
        if v.is_empty() {
            "none".to_string()
        } else {
            v.join(", ")
        }
    };
    match by_card.as_slice() {
        [one] => Ok(one.path.clone()),
        [] => Err(HalError::disconnected(format!(
            "{what}: no capture device with card name or bus info {spec:?}; found: {}",
            list(&nodes.iter().collect::<Vec<_>>())
        ))),
        many => Err(HalError::invalid_config(format!(
            "{what}: {} capture devices are named {spec:?}: {}; set the device by bus info",
            many.len(),
            list(many)
        ))),
    }
}

/// `V4L2_CID_EXPOSURE_ABSOLUTE` counts in units of 100 µs: `us` as that control's value,
/// rounded to the nearest unit and clamped to the control's `[min, max]`.
pub fn exposure_to_v4l2(us: f64, min: i64, max: i64) -> i64 {
    let v = (us / 100.0).round();
    // `as` saturates for out-of-range floats and maps NaN to 0; the clamp bounds it.
    (v as i64).clamp(min, max.max(min))
}

/// The exposure range in microseconds of an exposure control whose values are `[min, max]`
/// units of 100 µs.
pub fn exposure_range_us(min: i64, max: i64) -> (f64, f64) {
    (min as f64 * 100.0, max as f64 * 100.0)
}

/// The [`ErrorKind`] of an `errno` from a V4L2 call. The device going away mid-stream shows as
/// ENODEV (unplugged), EIO or ENXIO (USB errors, a hung device) or ESHUTDOWN — all
/// `Disconnected`, so the daemon reopens it; ENOENT (no such node) is `Disconnected` too (not
/// plugged in); EAGAIN / ETIMEDOUT `Timeout`; EINVAL / ERANGE `InvalidConfig`; ENOTTY (not a
/// V4L2 device), EOPNOTSUPP and ENOSYS `NotSupported`; the rest (EBUSY: in use by another
/// program, EACCES: no permission, ENOSPC: not enough USB bandwidth) `Other`.
pub fn errno_kind(errno: i32) -> ErrorKind {
    match errno {
        2 | 5 | 6 | 19 | 108 => ErrorKind::Disconnected,
        11 | 110 => ErrorKind::Timeout,
        22 | 34 => ErrorKind::InvalidConfig,
        25 | 38 | 95 => ErrorKind::NotSupported,
        _ => ErrorKind::Other,
    }
}

/// A hint for errors whose cause is usually outside the program.
fn errno_hint(errno: i32) -> &'static str {
    match errno {
        13 | 1 => " (is the user in the `video` group?)",
        16 => " (another program is using the camera)",
        28 => " (not enough USB bandwidth: use MJPEG, a smaller size or another USB controller)",
        _ => "",
    }
}

/// An I/O error from `doing` (e.g. `VIDIOC_STREAMON on /dev/video0`) as a one-line
/// [`HalError`] of the kind [`errno_kind`] gives (`Other` without an errno, `Timeout` for
/// `TimedOut`), with the error as its source.
pub fn io_error(what: &str, doing: &str, e: std::io::Error) -> HalError {
    let kind = match e.raw_os_error() {
        Some(n) => errno_kind(n),
        None if e.kind() == std::io::ErrorKind::TimedOut => ErrorKind::Timeout,
        None => ErrorKind::Other,
    };
    let hint = e.raw_os_error().map_or("", errno_hint);
    HalError::new(kind, format!("{what}: {doing}: {e}{hint}")).with_source(e)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn discrete(w: u32, h: u32) -> SizeRange {
        SizeRange::Discrete { width: w, height: h }
    }

    /// What a typical UVC webcam (a C920) enumerates.
    fn webcam() -> Vec<OfferedFormat> {
        vec![
            OfferedFormat {
                fourcc: *b"YUYV",
                description: "YUYV 4:2:2".into(),
                sizes: vec![discrete(640, 480), discrete(1280, 720), discrete(1920, 1080)],
            },
            OfferedFormat {
                fourcc: *b"H264",
                description: "H.264".into(),
                sizes: vec![discrete(1920, 1080)],
            },
            OfferedFormat {
                fourcc: *b"MJPG",
                description: "Motion-JPEG".into(),
                sizes: vec![discrete(640, 480), discrete(1280, 720)],
            },
        ]
    }

    #[test]
    fn format_negotiation_follows_config_then_preference() {
        let o = webcam();
        let n = |f, s| choose_format("cam", &o, f, s);
        let want = |format, width, height| Negotiated { format, width, height };
        // Data-driven: (format asked, size asked, result).
        let cases = [
            (None, Some((1280, 720)), want(V4l2Format::Mjpeg, 1280, 720)),
            (None, Some((1920, 1080)), want(V4l2Format::Yuyv, 1920, 1080)),
            (Some(V4l2Format::Yuyv), Some((640, 480)), want(V4l2Format::Yuyv, 640, 480)),
            // Largest over all formats; MJPEG's largest is smaller than YUYV's.
            (None, None, want(V4l2Format::Yuyv, 1920, 1080)),
            (Some(V4l2Format::Mjpeg), None, want(V4l2Format::Mjpeg, 1280, 720)),
        ];
        for (f, s, expect) in cases {
            assert_eq!(n(f, s).expect("fits"), expect, "{f:?} {s:?}");
        }
    }

    #[test]
    fn negotiation_errors_name_the_request_and_list_the_offer() {
        let o = webcam();
        let e = choose_format("v4l2 camera c01", &o, Some(V4l2Format::Mjpeg), Some((1920, 1080)))
            .expect_err("no 1080p MJPEG");
        assert_eq!(e.kind(), ErrorKind::NotSupported);
        let m = e.to_string();
        assert!(m.starts_with("not supported: v4l2 camera c01: size 1920x1080 not offered in mjpeg"), "{m}");
        assert!(
            m.contains("YUYV (640x480, 1280x720, 1920x1080); H264 (1920x1080); MJPG (640x480, 1280x720)"),
            "{m}"
        );
        assert!(!m.contains('\n'), "one line: {m}");
        let e = choose_format("c", &o, Some(V4l2Format::Grey), None).expect_err("no GREY");
        assert!(e.message().contains("format grey (GREY) not offered; the device offers YUYV"), "{e}");
        let h264 = [o[1].clone()];
        let e = choose_format("c", &h264, None, None).expect_err("nothing decodable");
        assert!(
            e.message().contains("no format this backend decodes (MJPG, YUYV, GREY); the device offers H264"),
            "{e}"
        );
        let e = choose_format("c", &[], None, Some((64, 48))).expect_err("empty");
        assert!(e.message().contains("the device offers no formats"), "{e}");
    }

    #[test]
    fn stepwise_sizes_are_matched_without_enumerating_them() {
        let r = SizeRange::Stepwise {
            min_width: 16,
            max_width: 4097,
            step_width: 8,
            min_height: 16,
            max_height: 3000,
            step_height: 2,
        };
        assert!(r.contains(1280, 720));
        assert!(!r.contains(1281, 720), "off the width step");
        assert!(!r.contains(8, 720), "below the minimum");
        assert_eq!(r.largest(), (4096, 3000), "largest on the step grid");
        assert_eq!(r.to_string(), "16..4097/8x16..3000/2");
        // YUYV needs an even width: an odd stepwise size is not negotiated.
        let odd = [OfferedFormat {
            fourcc: *b"YUYV",
            description: String::new(),
            sizes: vec![SizeRange::Stepwise {
                min_width: 1,
                max_width: 9,
                step_width: 1,
                min_height: 1,
                max_height: 9,
                step_height: 1,
            }],
        }];
        assert!(choose_format("c", &odd, None, Some((7, 4))).is_err());
        assert_eq!(choose_format("c", &odd, None, Some((8, 4))).map(|n| n.width).ok(), Some(8));
    }

    #[test]
    fn capabilities_need_video_capture_and_streaming() {
        assert!(check_capabilities("d", CAP_VIDEO_CAPTURE | CAP_STREAMING | 0x0100_0000).is_ok());
        let e = check_capabilities("/dev/video1", CAP_META_CAPTURE | CAP_STREAMING).expect_err("meta node");
        assert_eq!(e.kind(), ErrorKind::NotSupported);
        assert!(
            e.message()
                .contains("expected a VIDEO_CAPTURE | STREAMING device, found META_CAPTURE | STREAMING"),
            "{e}"
        );
        assert!(e.message().contains("metadata node"), "{e}");
        let e = check_capabilities("d", CAP_VIDEO_CAPTURE | 0x0100_0000).expect_err("read() only");
        assert!(e.message().contains("found VIDEO_CAPTURE | READWRITE"), "{e}");
        let e = check_capabilities("d", CAP_VIDEO_CAPTURE_MPLANE | CAP_STREAMING).expect_err("mplane");
        assert!(e.message().contains("multi-planar"), "{e}");
        assert!(check_capabilities("d", 0).expect_err("none").message().contains("found none (0x00000000)"));
    }

    fn node(n: u32, card: &str, bus: &str) -> NodeIdentity {
        NodeIdentity {
            path: PathBuf::from(format!("/dev/video{n}")),
            card: card.into(),
            bus_info: bus.into(),
        }
    }

    #[test]
    fn devices_resolve_by_path_bus_info_or_unique_card_name() {
        let nodes = [node(0, "C920", "usb-1"), node(2, "C920", "usb-2"), node(4, "Brio", "usb-3")];
        let r = |s: &str| resolve_device("cam", s, &nodes);
        assert_eq!(r("/dev/video9").ok(), Some(PathBuf::from("/dev/video9")), "paths are taken as is");
        assert_eq!(r("usb-2").ok(), Some(PathBuf::from("/dev/video2")));
        assert_eq!(r("Brio").ok(), Some(PathBuf::from("/dev/video4")));
        let e = r("C920").expect_err("ambiguous");
        assert_eq!(e.kind(), ErrorKind::InvalidConfig);
        assert!(e.message().contains("2 capture devices are named \"C920\""), "{e}");
        assert!(e.message().contains("bus usb-1") && e.message().contains("by bus info"), "{e}");
        let e = r("Logitech").expect_err("absent");
        assert_eq!(e.kind(), ErrorKind::Disconnected);
        assert!(e.message().contains("found: /dev/video0 (\"C920\", bus usb-1)"), "{e}");
        let e = resolve_device("cam", "Brio", &[]).expect_err("nothing plugged in");
        assert!(e.message().ends_with("found: none"), "{e}");
    }

    #[test]
    fn exposure_converts_to_100_microsecond_units() {
        assert_eq!(exposure_to_v4l2(10_000.0, 3, 2047), 100);
        assert_eq!(exposure_to_v4l2(149.0, 1, 5000), 1, "rounds to nearest");
        assert_eq!(exposure_to_v4l2(150.0, 1, 5000), 2);
        assert_eq!(exposure_to_v4l2(1e12, 1, 5000), 5000, "clamped");
        assert_eq!(exposure_to_v4l2(f64::NAN, 3, 2047), 3);
        assert_eq!(exposure_range_us(3, 2047), (300.0, 204_700.0));
    }

    #[test]
    fn errno_values_map_to_error_kinds() {
        let cases = [
            (19, ErrorKind::Disconnected),  // ENODEV: unplugged
            (5, ErrorKind::Disconnected),   // EIO
            (6, ErrorKind::Disconnected),   // ENXIO
            (108, ErrorKind::Disconnected), // ESHUTDOWN
            (2, ErrorKind::Disconnected),   // ENOENT: no such node
            (11, ErrorKind::Timeout),       // EAGAIN
            (110, ErrorKind::Timeout),      // ETIMEDOUT
            (22, ErrorKind::InvalidConfig), // EINVAL
            (25, ErrorKind::NotSupported),  // ENOTTY: not a V4L2 device
            (95, ErrorKind::NotSupported),  // EOPNOTSUPP
            (16, ErrorKind::Other),         // EBUSY
            (13, ErrorKind::Other),         // EACCES
        ];
        for (errno, kind) in cases {
            assert_eq!(errno_kind(errno), kind, "errno {errno}");
        }
        let e = io_error("v4l2 camera c01", "VIDIOC_DQBUF", std::io::Error::from_raw_os_error(19));
        assert_eq!(e.kind(), ErrorKind::Disconnected);
        assert!(e.message().starts_with("v4l2 camera c01: VIDIOC_DQBUF: No such device"), "{e}");
        let e = io_error("c", "open", std::io::Error::from_raw_os_error(16));
        assert!(e.message().contains("another program is using the camera"), "{e}");
        let t = io_error("c", "poll", std::io::Error::new(std::io::ErrorKind::TimedOut, "poll"));
        assert_eq!(t.kind(), ErrorKind::Timeout);
    }
}
