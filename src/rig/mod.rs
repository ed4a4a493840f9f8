//! Rig motion bridges: drive the cable robot's own controller through the HAL [`Rig`] trait
//! without code changes. [`MqttRig`] publishes a goal position to a configured topic and waits
//! for the controller's arrival message; [`CommandRig`] runs a configured executable with the
//! position as arguments and reads the reached position from its output.
//!
//! They live in the root crate, not in `hal`, because they are protocol adapters to another
//! program rather than device drivers, and the MQTT client (`rumqttc`) and JSON (`serde_json`)
//! they need are the root crate's dependencies already. Both check the target against the
//! configured travel box and the reached position against the request's tolerance.
//!
//! [`Rig`]: wheat3dgs_hal::Rig

pub mod command;
pub mod mqtt;

pub use command::{CommandRig, CommandRigSettings};
pub use mqtt::{MqttRig, MqttRigSettings};

use serde::Deserialize;
use wheat3dgs_hal::{ConfigIssue, HalError, RigInfo};

/// Travel box and home of a bridged rig, shared by both bridges' settings.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TravelLimits {
    /// Lower corner of the reachable box, metres.
    pub travel_min_m: [f64; 3],
    /// Upper corner of the reachable box, metres.
    pub travel_max_m: [f64; 3],
    /// Home (reference) position, metres.
    pub home_m: [f64; 3],
}

impl TravelLimits {
    /// Problems with the box, keys relative to the struct holding these fields.
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut v = Vec::new();
        for (key, p) in [
            ("travel_min_m", self.travel_min_m),
            ("travel_max_m", self.travel_max_m),
            ("home_m", self.home_m),
        ] {
            if p.iter().any(|x| !x.is_finite()) {
                v.push(ConfigIssue::new(key, format!("must be finite, found {p:?}")));
            }
        }
        if (0..3).any(|i| !(self.travel_min_m[i] < self.travel_max_m[i])) {
            v.push(ConfigIssue::new(
                "travel_max_m",
                format!(
                    "must exceed travel_min_m on every axis, found {:?} .. {:?}",
                    self.travel_min_m, self.travel_max_m
                ),
            ));
        }
        if (0..3).any(|i| !(self.home_m[i] >= self.travel_min_m[i] && self.home_m[i] <= self.travel_max_m[i]))
        {
            v.push(ConfigIssue::new(
                "home_m",
                format!("must lie inside the travel box, found {:?}", self.home_m),
            ));
        }
        v
    }

    /// The HAL description of the rig called `id`.
    pub fn rig_info(&self, id: &str, model: &str) -> RigInfo {
        RigInfo {
            id: id.to_string(),
            model: model.to_string(),
            travel_min_m: self.travel_min_m,
            travel_max_m: self.travel_max_m,
            home_m: self.home_m,
        }
    }
}

/// Opens the bridge `motion` configures (its `mqtt` or `command` table) for the rig `id`.
/// `InvalidConfig` when neither is present, otherwise the bridge's own errors
/// (`Disconnected` when the MQTT broker cannot be reached).
pub fn open_bridge(
    id: &str,
    motion: &crate::config::MotionConfig,
    clock: std::sync::Arc<dyn wheat3dgs_hal::Clock>,
) -> Result<Box<dyn wheat3dgs_hal::Rig>, HalError> {
    if let Some(s) = &motion.mqtt {
        return Ok(Box::new(MqttRig::connect(id, s.clone(), clock)?));
    }
    if let Some(s) = &motion.command {
        return Ok(Box::new(CommandRig::new(id, s.clone(), clock)?));
    }
    Err(HalError::invalid_config(format!("rig {id}: rig.motion has neither an mqtt nor a command table")))
}

/// Euclidean distance of two positions, metres.
pub(crate) fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// `Other` unless `reached` is within `tolerance_m` of `target`; the distance otherwise.
pub(crate) fn check_reached(
    rig: &str,
    target: [f64; 3],
    reached: [f64; 3],
    tolerance_m: f64,
) -> Result<f64, HalError> {
    if reached.iter().any(|x| !x.is_finite()) {
        return Err(HalError::other(format!(
            "rig {rig}: controller reported a non-finite position {reached:?}"
        )));
    }
    let d = distance(target, reached);
    if d <= tolerance_m {
        Ok(d)
    } else {
        Err(HalError::other(format!(
            "rig {rig}: controller reports arrival at [{:.4}, {:.4}, {:.4}] m, {:.1} mm from the target \
             [{:.4}, {:.4}, {:.4}] m (tolerance {:.1} mm)",
            reached[0],
            reached[1],
            reached[2],
            d * 1000.0,
            target[0],
            target[1],
            target[2],
            tolerance_m * 1000.0
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> TravelLimits {
        TravelLimits {
            travel_min_m: [0.0, 0.0, 0.5],
            travel_max_m: [3.0, 10.0, 3.0],
            home_m: [0.0, 0.0, 2.0],
        }
    }

    #[test]
    fn limits_validate_each_key() {
        assert!(limits().validate().is_empty());
        let bad = TravelLimits { travel_min_m: [0.0, 0.0, 4.0], home_m: [9.0, 0.0, f64::NAN], ..limits() };
        let keys: Vec<String> = bad.validate().into_iter().map(|i| i.path).collect();
        assert_eq!(keys, ["home_m", "travel_max_m", "home_m"]);
    }

    #[test]
    fn reached_position_is_checked_against_the_tolerance() {
        assert!(
            (check_reached("r", [1.0, 1.0, 1.0], [1.003, 1.0, 1.004], 0.01).expect("inside") - 0.005).abs()
                < 1e-12
        );
        let e = check_reached("r", [1.0, 1.0, 1.0], [1.0, 1.02, 1.0], 0.01).expect_err("outside");
        assert!(e.message().contains("20.0 mm from the target"), "{e}");
        assert!(check_reached("r", [0.0; 3], [f64::NAN, 0.0, 0.0], 0.01).is_err());
    }
}
