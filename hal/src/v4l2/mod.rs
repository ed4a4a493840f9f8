//! The V4L2 backend: UVC webcams and other Video4Linux2 capture devices. What does not touch
//! a device is always compiled and tested: decoding ([`frames`]), format negotiation, device
//! resolution and errno mapping ([`negotiate`]), software-trigger semantics and frame
//! bookkeeping ([`acquisition`]), the config section ([`V4l2Settings`]) and the discovery
//! type [`V4l2DeviceSummary`]. The device code ([`V4l2Camera`], [`discover`]) needs the `v4l2`
//! cargo feature.

pub mod acquisition;
pub mod frames;
pub mod negotiate;
pub mod settings;

#[cfg(feature = "v4l2")]
mod device;

#[cfg(feature = "v4l2")]
pub use device::{discover, V4l2Camera};

pub use acquisition::{Acquisition, BufferMeta, Offer, V4l2Stats};
pub use frames::{
    decode_frame, decode_mjpeg, fourcc_str, timeval_to_ns, with_huffman_tables, yuyv_to_rgb, V4l2Format,
};
pub use negotiate::{
    check_capabilities, choose_format, errno_kind, resolve_device, Negotiated, NodeIdentity, OfferedFormat,
    SizeRange,
};
pub use settings::V4l2Settings;

use serde::Serialize;

use crate::aravis::DeviceSummary;

/// One `/dev/video*` node found by discovery.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct V4l2DeviceSummary {
    /// Device node, e.g. `/dev/video0`.
    pub path: String,
    /// Card name (`HD Pro Webcam C920`).
    pub card: String,
    /// Driver (`uvcvideo`).
    pub driver: String,
    /// Bus info (`usb-0000:00:14.0-2`).
    pub bus_info: String,
    /// Whether the node can be opened as a camera (VIDEO_CAPTURE with STREAMING).
    pub capture: bool,
    /// Formats offered, with their sizes (empty for nodes that are not capture nodes).
    pub formats: Vec<OfferedFormat>,
    /// Why the node could not be queried, if it could not.
    pub error: Option<String>,
}

impl V4l2DeviceSummary {
    /// The same node as a generic [`DeviceSummary`] for `wheatd cameras`: id is the path,
    /// model the card, vendor the driver, address and physical id the bus info, protocol
    /// `V4L2`, and pixel formats `FOURCC WxH,WxH`.
    pub fn to_device_summary(&self) -> DeviceSummary {
        DeviceSummary {
            id: self.path.clone(),
            physical_id: self.bus_info.clone(),
            serial: String::new(),
            vendor: self.driver.clone(),
            model: match &self.error {
                Some(e) => format!("{} ({e})", self.card),
                None if !self.capture => format!("{} (not a capture node)", self.card),
                None => self.card.clone(),
            },
            protocol: "V4L2".to_string(),
            address: self.bus_info.clone(),
            pixel_formats: self.formats.iter().map(ToString::to_string).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summaries_convert_for_the_cameras_listing() {
        let s = V4l2DeviceSummary {
            path: "/dev/video0".into(),
            card: "C920".into(),
            driver: "uvcvideo".into(),
            bus_info: "usb-0000:00:14.0-2".into(),
            capture: true,
            formats: vec![OfferedFormat {
                fourcc: *b"MJPG",
                description: "Motion-JPEG".into(),
                sizes: vec![SizeRange::Discrete { width: 640, height: 480 }],
            }],
            error: None,
        };
        let d = s.to_device_summary();
        assert_eq!((d.id.as_str(), d.model.as_str(), d.protocol.as_str()), ("/dev/video0", "C920", "V4L2"));
        assert_eq!(d.pixel_formats, ["MJPG (640x480)"]);
        let meta = V4l2DeviceSummary { capture: false, formats: vec![], ..s.clone() };
        assert_eq!(meta.to_device_summary().model, "C920 (not a capture node)");
        let bad = V4l2DeviceSummary { error: Some("permission denied".into()), ..s };
        assert_eq!(bad.to_device_summary().model, "C920 (permission denied)");
    }
}
