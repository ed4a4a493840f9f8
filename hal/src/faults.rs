//! Fault-injection and behaviour settings of the mock devices: [`MockCameraFaults`] and
//! [`MockRigConfig`]. Both deserialize from the application's TOML (every field has a
//! default, unknown keys are rejected) and have a `validate()` that lists every problem with
//! its key path, for `wheatd check-config`.
//!
//! All randomness is drawn from a ChaCha8 generator seeded with `seed` mixed with the device
//! id, so the same config gives the same faults on every run, while cameras that share one
//! config still fail independently of each other.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::ConfigIssue;

/// How a corrupt frame is damaged.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CorruptKind {
    /// Part of the payload never arrives: `grab` returns an `Incomplete` error (as a GigE
    /// camera reports missing packets).
    #[default]
    Truncated,
    /// The frame is delivered with one or two bits flipped; [`Frame::verify`](crate::Frame::verify)
    /// detects it through the payload checksum.
    BitFlip,
}

/// Faults a mock camera injects. `[cameras.mock.faults]`-style TOML tables deserialize into it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MockCameraFaults {
    /// Probability in [0, 1] that a triggered frame is lost: `grab` waits its full timeout
    /// and returns `Timeout`. Default 0.
    pub timeout_rate: f64,
    /// Probability in [0, 1] that a frame that was not lost is corrupt (see `corrupt_kind`).
    /// Default 0.
    pub corrupt_rate: f64,
    /// How corrupt frames are damaged. Default `truncated`.
    pub corrupt_kind: CorruptKind,
    /// The camera drops off the bus right after delivering this many frames (counted from
    /// the last connection); 0 means it is missing from the start. Default: never.
    pub disconnect_after_frames: Option<u64>,
    /// Milliseconds (of the camera's clock) after a disconnect at which the camera is
    /// reachable again; the next call reconnects it with its settings and trigger mode
    /// restored. Default: never (stays lost).
    pub reconnect_after_ms: Option<u64>,
    /// After a reconnect, drop off again after another `disconnect_after_frames` frames.
    /// Default false (one disconnect only).
    pub disconnect_repeat: bool,
    /// Probability in [0, 1] that a delivered frame is out of focus (Gaussian blur of
    /// `blur_sigma_px`). Default 0.
    pub blur_rate: f64,
    /// Standard deviation of the blur, pixels (0 < sigma <= 50). Default 2.
    pub blur_sigma_px: f64,
    /// Probability in [0, 1] that a delivered frame is overexposed (values times
    /// `overexpose_gain`, clipped at 255). Default 0.
    pub overexpose_rate: f64,
    /// Gain of an overexposed frame (> 1, <= 100). Default 4.
    pub overexpose_gain: f64,
    /// Probability in [0, 1] that a delivered frame is underexposed (values times
    /// `underexpose_gain`). Default 0.
    pub underexpose_rate: f64,
    /// Gain of an underexposed frame (in (0, 1)). Default 0.1.
    pub underexpose_gain: f64,
    /// Probability in [0, 1] that the canopy moved in the wind before a delivered frame: the
    /// picture is displaced by `wind_shift_px` in a random direction against what a still scene
    /// gives, so two frames of a burst disagree. Default 0.
    pub wind_rate: f64,
    /// Displacement of a windy frame, pixels (0 < shift <= 100). Default 2.
    pub wind_shift_px: f64,
    /// The picture faults above strike only the camera's first this many frames (by sequence
    /// number); default: every frame.
    pub image_fault_frames: Option<u64>,
    /// Seed of the fault generator (mixed with the camera id). Default 0.
    pub seed: u64,
}

impl Default for MockCameraFaults {
    fn default() -> Self {
        MockCameraFaults {
            timeout_rate: 0.0,
            corrupt_rate: 0.0,
            corrupt_kind: CorruptKind::Truncated,
            disconnect_after_frames: None,
            reconnect_after_ms: None,
            disconnect_repeat: false,
            blur_rate: 0.0,
            blur_sigma_px: 2.0,
            overexpose_rate: 0.0,
            overexpose_gain: 4.0,
            underexpose_rate: 0.0,
            underexpose_gain: 0.1,
            wind_rate: 0.0,
            wind_shift_px: 2.0,
            image_fault_frames: None,
            seed: 0,
        }
    }
}

impl MockCameraFaults {
    /// Every problem, keys relative to this struct (prefix them with [`ConfigIssue::under`]).
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut issues = Vec::new();
        check_rate(&mut issues, "timeout_rate", self.timeout_rate);
        check_rate(&mut issues, "corrupt_rate", self.corrupt_rate);
        check_rate(&mut issues, "blur_rate", self.blur_rate);
        check_rate(&mut issues, "overexpose_rate", self.overexpose_rate);
        check_rate(&mut issues, "underexpose_rate", self.underexpose_rate);
        check_rate(&mut issues, "wind_rate", self.wind_rate);
        if !(self.blur_sigma_px > 0.0 && self.blur_sigma_px <= 50.0) {
            issues.push(ConfigIssue::new(
                "blur_sigma_px",
                format!("must be in (0, 50] pixels, found {}", self.blur_sigma_px),
            ));
        }
        if !(self.overexpose_gain > 1.0 && self.overexpose_gain <= 100.0) {
            issues.push(ConfigIssue::new(
                "overexpose_gain",
                format!("must be in (1, 100], found {}", self.overexpose_gain),
            ));
        }
        if !(self.underexpose_gain > 0.0 && self.underexpose_gain < 1.0) {
            issues.push(ConfigIssue::new(
                "underexpose_gain",
                format!("must be in (0, 1), found {}", self.underexpose_gain),
            ));
        }
        if !(self.wind_shift_px > 0.0 && self.wind_shift_px <= 100.0) {
            issues.push(ConfigIssue::new(
                "wind_shift_px",
                format!("must be in (0, 100] pixels, found {}", self.wind_shift_px),
            ));
        }
        if self.disconnect_after_frames.is_none() {
            if let Some(ms) = self.reconnect_after_ms {
                issues.push(ConfigIssue::new(
                    "reconnect_after_ms",
                    format!("is {ms} but has no effect without disconnect_after_frames"),
                ));
            }
            if self.disconnect_repeat {
                issues.push(ConfigIssue::new(
                    "disconnect_repeat",
                    "is true but has no effect without disconnect_after_frames",
                ));
            }
        }
        issues
    }
}

/// Motion behaviour and faults of the mock rig.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MockRigConfig {
    /// Travel speed in m/s (> 0); a move takes `distance / speed`. Default 0.1.
    pub speed_m_per_s: f64,
    /// Milliseconds one settling attempt takes after the travel. Default 200.
    pub settle_ms: u64,
    /// Standard deviation in metres (>= 0) of the placement error on each axis; every
    /// settling attempt draws a new error. Default 0.0005.
    pub position_noise_m: f64,
    /// Settling attempts before a move that stays outside its tolerance fails (>= 1).
    /// Default 5.
    pub max_settle_attempts: u32,
    /// Probability in [0, 1] that a move or home stops with a drive fault at a uniformly
    /// drawn point of its path. Default 0.
    pub fail_move_rate: f64,
    /// Probability in [0, 1] that a move or home travels `slow_factor` times slower. Default 0.
    pub slow_move_rate: f64,
    /// Slow-down of a slow move (>= 1). Default 3.
    pub slow_factor: f64,
    /// Seed of the motion generator (mixed with the rig id). Default 0.
    pub seed: u64,
}

impl Default for MockRigConfig {
    fn default() -> Self {
        MockRigConfig {
            speed_m_per_s: 0.1,
            settle_ms: 200,
            position_noise_m: 0.0005,
            max_settle_attempts: 5,
            fail_move_rate: 0.0,
            slow_move_rate: 0.0,
            slow_factor: 3.0,
            seed: 0,
        }
    }
}

impl MockRigConfig {
    /// Every problem, keys relative to this struct (prefix them with [`ConfigIssue::under`]).
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut issues = Vec::new();
        if !(self.speed_m_per_s.is_finite() && self.speed_m_per_s > 0.0) {
            issues.push(ConfigIssue::new(
                "speed_m_per_s",
                format!("must be a positive number of m/s, found {}", self.speed_m_per_s),
            ));
        }
        if !(self.position_noise_m.is_finite() && self.position_noise_m >= 0.0) {
            issues.push(ConfigIssue::new(
                "position_noise_m",
                format!("must be >= 0 metres, found {}", self.position_noise_m),
            ));
        }
        if self.max_settle_attempts == 0 {
            issues.push(ConfigIssue::new("max_settle_attempts", "must be >= 1, found 0"));
        }
        check_rate(&mut issues, "fail_move_rate", self.fail_move_rate);
        check_rate(&mut issues, "slow_move_rate", self.slow_move_rate);
        if !(self.slow_factor.is_finite() && self.slow_factor >= 1.0) {
            issues.push(ConfigIssue::new(
                "slow_factor",
                format!("must be a number >= 1, found {}", self.slow_factor),
            ));
        }
        issues
    }
}

fn check_rate(issues: &mut Vec<ConfigIssue>, key: &str, value: f64) {
    if !(0.0..=1.0).contains(&value) {
        issues.push(ConfigIssue::new(key, format!("must be a probability in [0, 1], found {value}")));
    }
}

/// The fault generator of device `device_id`: ChaCha8 seeded with `seed` mixed with the
/// FNV-1a hash of the id (stable across Rust releases, unlike `std`'s hasher).
pub(crate) fn device_rng(seed: u64, device_id: &str) -> ChaCha8Rng {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in device_id.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    ChaCha8Rng::seed_from_u64(seed ^ h)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn camera_faults_deserialize_with_defaults() {
        let f: MockCameraFaults = toml::from_str(
            "timeout_rate = 0.1\ndisconnect_after_frames = 5\nreconnect_after_ms = 1500\ncorrupt_kind = \"bit_flip\"",
        )
        .expect("valid faults");
        assert_eq!(f.timeout_rate, 0.1);
        assert_eq!(f.disconnect_after_frames, Some(5));
        assert_eq!(f.reconnect_after_ms, Some(1500));
        assert_eq!(f.corrupt_kind, CorruptKind::BitFlip);
        assert_eq!(f.corrupt_rate, 0.0);
        assert_eq!(f.seed, 0);
        assert!(f.validate().is_empty());
        let empty: MockCameraFaults = toml::from_str("").expect("all defaults");
        assert_eq!(empty, MockCameraFaults::default());
    }

    #[test]
    fn unknown_keys_are_rejected() {
        let e = toml::from_str::<MockCameraFaults>("timout_rate = 0.1").err();
        let msg = e.map(|e| e.to_string()).unwrap_or_default();
        assert!(msg.contains("unknown field `timout_rate`"), "{msg}");
        let e = toml::from_str::<MockRigConfig>("speed = 1.0").err();
        let msg = e.map(|e| e.to_string()).unwrap_or_default();
        assert!(msg.contains("unknown field `speed`"), "{msg}");
    }

    #[test]
    fn camera_validate_names_every_bad_key() {
        let f = MockCameraFaults {
            timeout_rate: 1.5,
            corrupt_rate: f64::NAN,
            reconnect_after_ms: Some(10),
            disconnect_repeat: true,
            ..Default::default()
        };
        let issues = f.validate();
        let keys: Vec<&str> = issues.iter().map(|i| i.path.as_str()).collect();
        assert_eq!(keys, ["timeout_rate", "corrupt_rate", "reconnect_after_ms", "disconnect_repeat"]);
        assert_eq!(issues[0].message, "must be a probability in [0, 1], found 1.5");
        let picture = MockCameraFaults {
            blur_rate: 2.0,
            blur_sigma_px: 0.0,
            overexpose_rate: -1.0,
            overexpose_gain: 0.5,
            underexpose_rate: f64::NAN,
            underexpose_gain: 1.0,
            wind_rate: 1.1,
            wind_shift_px: f64::INFINITY,
            ..Default::default()
        };
        let keys: Vec<String> = picture.validate().into_iter().map(|i| i.path).collect();
        assert_eq!(
            keys,
            [
                "blur_rate",
                "overexpose_rate",
                "underexpose_rate",
                "wind_rate",
                "blur_sigma_px",
                "overexpose_gain",
                "underexpose_gain",
                "wind_shift_px"
            ]
        );
        let f: MockCameraFaults =
            toml::from_str("blur_rate = 1.0\nblur_sigma_px = 3.5\nwind_rate = 0.25\nimage_fault_frames = 2")
                .expect("picture faults");
        assert_eq!(
            (f.blur_rate, f.blur_sigma_px, f.wind_rate, f.image_fault_frames),
            (1.0, 3.5, 0.25, Some(2))
        );
        assert!(f.validate().is_empty());
        for edge in [0.0, 1.0] {
            let ok = MockCameraFaults { timeout_rate: edge, corrupt_rate: edge, ..Default::default() };
            assert!(ok.validate().is_empty(), "rate {edge} is valid");
        }
    }

    #[test]
    fn rig_config_deserializes_and_validates() {
        let c: MockRigConfig =
            toml::from_str("speed_m_per_s = 0.5\nfail_move_rate = 0.2\nseed = 9").expect("valid");
        assert_eq!(c.speed_m_per_s, 0.5);
        assert_eq!(c.fail_move_rate, 0.2);
        assert_eq!(c.seed, 9);
        assert_eq!(c.settle_ms, 200);
        assert!(c.validate().is_empty());
        let bad = MockRigConfig {
            speed_m_per_s: 0.0,
            position_noise_m: -1.0,
            max_settle_attempts: 0,
            fail_move_rate: -0.1,
            slow_move_rate: 2.0,
            slow_factor: 0.5,
            ..Default::default()
        };
        let keys: Vec<String> = bad.validate().into_iter().map(|i| i.path).collect();
        assert_eq!(
            keys,
            [
                "speed_m_per_s",
                "position_noise_m",
                "max_settle_attempts",
                "fail_move_rate",
                "slow_move_rate",
                "slow_factor"
            ]
        );
    }

    #[test]
    fn device_rng_depends_on_seed_and_id_only() {
        let draw = |seed, id| -> Vec<u32> {
            let mut r = device_rng(seed, id);
            (0..4).map(|_| r.gen()).collect()
        };
        assert_eq!(draw(1, "c01"), draw(1, "c01"));
        assert_ne!(draw(1, "c01"), draw(1, "c02"));
        assert_ne!(draw(1, "c01"), draw(2, "c01"));
    }
}
