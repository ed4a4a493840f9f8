//! The Aravis backend: GigE Vision and USB3 Vision cameras through the system's libaravis
//! 0.8. The device code ([`AravisCamera`], [`discover`]) needs the `aravis` cargo feature;
//! what does not touch the library is always compiled and tested: sensor formats and
//! demosaicing ([`convert`]), frame-counter bookkeeping ([`sequence`]), the config section
//! ([`AravisSettings`]) and the discovery / transport types below.

pub mod convert;
pub mod sequence;
pub mod settings;

#[cfg(feature = "aravis")]
mod device;

#[cfg(feature = "aravis")]
pub use device::{describe, discover, resolve_device_id, AravisCamera};

pub use convert::{convert_raw, debayer_bilinear, SensorFormat};
pub use sequence::{Observed, SequenceTracker};
pub use settings::AravisSettings;

use serde::Serialize;

/// One device found by discovery.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct DeviceSummary {
    /// Aravis device id, what `device_id` in the config names (e.g. `Aravis-Fake-GV01`).
    pub id: String,
    /// Physical id (the MAC address for GigE Vision).
    pub physical_id: String,
    /// Serial number.
    pub serial: String,
    /// Vendor name.
    pub vendor: String,
    /// Model name.
    pub model: String,
    /// Interface protocol: `GigEVision`, `USB3Vision` or `Fake`.
    pub protocol: String,
    /// Network address (GigE Vision) or bus address.
    pub address: String,
    /// Sensor pixel formats offered (GenICam names); empty until the device was opened.
    pub pixel_formats: Vec<String>,
}

/// Transport-level counters of a camera's stream (libaravis stream statistics), summed over
/// every acquisition since the camera was opened.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct TransportStats {
    /// Buffers completed successfully.
    pub completed_buffers: u64,
    /// Buffers that failed (missing packets, size mismatch, ...).
    pub failures: u64,
    /// Frames that arrived while no buffer was queued (the pool ran dry).
    pub underruns: u64,
    /// Buffers that timed out before all their packets arrived.
    pub timeouts: u64,
    /// Frames the device sent whose leader never arrived.
    pub missing_frames: u64,
    /// Stream packets received.
    pub received_packets: u64,
    /// Stream packets never received, even after resend requests.
    pub missing_packets: u64,
    /// Stream packets with an error status.
    pub error_packets: u64,
    /// Resend requests sent to the device.
    pub resend_requests: u64,
    /// Packets received again after a resend request.
    pub resent_packets: u64,
    /// Payload bytes received.
    pub transferred_bytes: u64,
    /// Gaps in the device's frame counter seen by `grab` (frames the host never got).
    pub frames_lost: u64,
}

impl TransportStats {
    /// Field-wise sum (saturating).
    pub fn plus(&self, o: &TransportStats) -> TransportStats {
        TransportStats {
            completed_buffers: self.completed_buffers.saturating_add(o.completed_buffers),
            failures: self.failures.saturating_add(o.failures),
            underruns: self.underruns.saturating_add(o.underruns),
            timeouts: self.timeouts.saturating_add(o.timeouts),
            missing_frames: self.missing_frames.saturating_add(o.missing_frames),
            received_packets: self.received_packets.saturating_add(o.received_packets),
            missing_packets: self.missing_packets.saturating_add(o.missing_packets),
            error_packets: self.error_packets.saturating_add(o.error_packets),
            resend_requests: self.resend_requests.saturating_add(o.resend_requests),
            resent_packets: self.resent_packets.saturating_add(o.resent_packets),
            transferred_bytes: self.transferred_bytes.saturating_add(o.transferred_bytes),
            frames_lost: self.frames_lost.saturating_add(o.frames_lost),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transport_stats_add_field_by_field() {
        let a =
            TransportStats { received_packets: 10, resent_packets: 2, frames_lost: 1, ..Default::default() };
        let b = TransportStats {
            received_packets: 5,
            underruns: 3,
            transferred_bytes: u64::MAX,
            ..Default::default()
        };
        let s = a.plus(&b);
        assert_eq!((s.received_packets, s.resent_packets, s.underruns, s.frames_lost), (15, 2, 3, 1));
        assert_eq!(s.transferred_bytes, u64::MAX, "saturates");
        assert_eq!(TransportStats::default().plus(&a), a);
    }
}
