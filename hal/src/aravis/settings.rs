//! [`AravisSettings`]: the per-camera settings of the Aravis backend as they appear in the
//! daemon's config (which device, sensor format, GigE packet size and delay, buffer pool,
//! trigger source), and their validation with key paths. Always compiled, so configs can be
//! checked by builds without the `aravis` feature.

use serde::{Deserialize, Serialize};

use super::convert::SensorFormat;
use crate::camera::TriggerMode;
use crate::error::ConfigIssue;

/// Settings of one Aravis camera (`#[serde(default)]`, unknown keys rejected).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AravisSettings {
    /// Aravis device id (`arv-tool-0.8` lists them, e.g. `Aravis-Fake-GV01`) or IP address;
    /// when absent the camera is found by its serial number.
    pub device_id: Option<String>,
    /// Sensor pixel format to select (GenICam name: `BayerRG8`, `Mono8`, `RGB8`, ...); absent
    /// keeps the camera's current one. Frames are converted to `capture.pixel_format`.
    pub sensor_format: Option<String>,
    /// GigE Vision stream packet size in bytes (`GevSCPSPacketSize`); absent negotiates the
    /// largest the link carries.
    pub packet_size: Option<u32>,
    /// GigE Vision inter-packet delay in nanoseconds (`GevSCPD`), so many cameras share a link.
    pub packet_delay_ns: Option<u64>,
    /// Frame buffers queued to the stream (the pool), 2..=64.
    pub buffers: u32,
    /// Trigger source `wheatd cameras` and scans arm the camera with.
    pub trigger: TriggerMode,
}

impl Default for AravisSettings {
    fn default() -> Self {
        AravisSettings {
            device_id: None,
            sensor_format: None,
            packet_size: None,
            packet_delay_ns: None,
            buffers: 8,
            trigger: TriggerMode::Software,
        }
    }
}

impl AravisSettings {
    /// Checks what can be checked without the camera; keys are relative to this struct.
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut v = Vec::new();
        if let Some(id) = &self.device_id {
            if id.trim().is_empty() {
                v.push(ConfigIssue::new("device_id", "must not be empty (leave it out to match by serial)"));
            }
        }
        if let Some(f) = &self.sensor_format {
            if let Err(e) = f.parse::<SensorFormat>() {
                v.push(ConfigIssue::new("sensor_format", e.to_string()));
            }
        }
        if let Some(p) = self.packet_size {
            if !(576..=16_000).contains(&p) {
                v.push(ConfigIssue::new(
                    "packet_size",
                    format!(
                        "must be 576..=16000 bytes (1500 for standard, 9000 for jumbo frames), found {p}"
                    ),
                ));
            }
        }
        if let Some(d) = self.packet_delay_ns {
            if d > 1_000_000_000 {
                v.push(ConfigIssue::new(
                    "packet_delay_ns",
                    format!("must be at most 1 s (1e9 ns), found {d}"),
                ));
            }
        }
        if !(2..=64).contains(&self.buffers) {
            v.push(ConfigIssue::new("buffers", format!("must be 2..=64, found {}", self.buffers)));
        }
        v
    }

    /// The parsed sensor format, if one is set and valid.
    pub fn sensor_format(&self) -> Option<SensorFormat> {
        self.sensor_format.as_deref().and_then(|s| s.parse().ok())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_parse_from_toml() {
        assert!(AravisSettings::default().validate().is_empty());
        let s: AravisSettings = toml::from_str(
            "device_id = \"127.0.0.1\"\nsensor_format = \"BayerRG8\"\npacket_size = 1500\n\
             packet_delay_ns = 2000\ntrigger = { hardware = { line = 0 } }",
        )
        .expect("valid");
        assert_eq!(s.sensor_format(), Some(SensorFormat::BayerRg8));
        assert_eq!(s.trigger, TriggerMode::Hardware { line: 0 });
        assert_eq!(s.buffers, 8);
        assert!(s.validate().is_empty());
        let e = toml::from_str::<AravisSettings>("packetsize = 1").expect_err("unknown key");
        assert!(e.to_string().contains("unknown field"), "{e}");
    }

    #[test]
    fn each_bad_value_is_reported_under_its_key() {
        let bad = AravisSettings {
            device_id: Some(" ".into()),
            sensor_format: Some("YUV".into()),
            packet_size: Some(100),
            packet_delay_ns: Some(5_000_000_000),
            buffers: 1,
            trigger: TriggerMode::Software,
        };
        let issues = bad.validate();
        let keys: Vec<&str> = issues.iter().map(|i| i.path.as_str()).collect();
        assert_eq!(keys, ["device_id", "sensor_format", "packet_size", "packet_delay_ns", "buffers"]);
        assert!(issues[1].message.contains("\"YUV\""), "{}", issues[1]);
        assert!(issues[2].message.contains("found 100"), "{}", issues[2]);
    }
}
