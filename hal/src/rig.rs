//! The motion system: the [`Rig`] trait that moves the camera head over a plot, and its
//! types — [`RigInfo`] (travel limits, home), [`MoveRequest`] (target, tolerance, timeout)
//! and [`Arrival`] (the measured position once settled).
//!
//! Positions are `[x, y, z]` in metres in the plot frame (X across rows, Y along rows, Z up).
//! Calls block until the motion has finished or failed.

use std::time::Duration;

use serde::Serialize;

use crate::error::HalError;

/// What a rig is and where it may go.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RigInfo {
    /// Identifier used in logs and events.
    pub id: String,
    /// Model / controller description.
    pub model: String,
    /// Lower corner of the reachable box, metres.
    pub travel_min_m: [f64; 3],
    /// Upper corner of the reachable box, metres.
    pub travel_max_m: [f64; 3],
    /// Position that [`Rig::home`] goes to, metres.
    pub home_m: [f64; 3],
}

impl RigInfo {
    /// `InvalidConfig` unless `target` is finite and inside the travel box.
    pub fn check_target(&self, target: [f64; 3]) -> Result<(), HalError> {
        let inside = (0..3).all(|i| {
            target[i].is_finite() && target[i] >= self.travel_min_m[i] && target[i] <= self.travel_max_m[i]
        });
        if inside {
            Ok(())
        } else {
            Err(HalError::invalid_config(format!(
                "rig {}: target {} outside the travel range {} .. {}",
                self.id,
                fmt_pos(target),
                fmt_pos(self.travel_min_m),
                fmt_pos(self.travel_max_m)
            )))
        }
    }
}

/// One move: where to, how close counts as arrived, and how long it may take in all
/// (travel plus settling).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MoveRequest {
    /// Target position, metres.
    pub target_m: [f64; 3],
    /// Largest accepted distance between measured position and target, metres (> 0).
    pub tolerance_m: f64,
    /// Time limit for travel and settling.
    pub timeout: Duration,
}

impl MoveRequest {
    /// A request to `target_m` within `tolerance_m`, taking at most `timeout`.
    pub fn new(target_m: [f64; 3], tolerance_m: f64, timeout: Duration) -> Self {
        MoveRequest { target_m, tolerance_m, timeout }
    }

    /// `InvalidConfig` unless the target is finite and the tolerance positive and finite.
    pub fn validate(&self) -> Result<(), HalError> {
        if !self.target_m.iter().all(|v| v.is_finite()) {
            return Err(HalError::invalid_config(format!(
                "move target {} is not finite",
                fmt_pos(self.target_m)
            )));
        }
        if !(self.tolerance_m.is_finite() && self.tolerance_m > 0.0) {
            return Err(HalError::invalid_config(format!(
                "move tolerance must be a positive number of metres, found {}",
                self.tolerance_m
            )));
        }
        Ok(())
    }
}

/// The outcome of a successful move or home.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Arrival {
    /// Measured position after settling, metres.
    pub position_m: [f64; 3],
    /// Distance from the measured position to the target, metres.
    pub error_m: f64,
    /// Time the motion took (travel plus settling), on the rig's clock.
    pub elapsed: Duration,
    /// Settling attempts needed (1 if the first was within tolerance).
    pub settle_attempts: u32,
}

/// A motion system. Synchronous and blocking; `Send` so it can move to a worker thread.
pub trait Rig: Send {
    /// Identity and travel limits.
    fn info(&self) -> &RigInfo;

    /// The measured position now, metres.
    fn position(&mut self) -> Result<[f64; 3], HalError>;

    /// Moves to `request.target_m` and waits until the measured position is within
    /// `request.tolerance_m` of it. `InvalidConfig` for a bad request or a target outside the
    /// travel range, `Timeout` when travel and settling do not finish within
    /// `request.timeout` (the rig is stopped where it is), `Other` for drive faults and for a
    /// position that stays out of tolerance.
    fn move_to(&mut self, request: &MoveRequest) -> Result<Arrival, HalError>;

    /// Drives to the reference (home) position within `timeout`; errors as for `move_to`.
    fn home(&mut self, timeout: Duration) -> Result<Arrival, HalError>;

    /// Halts all motion at once.
    fn stop(&mut self) -> Result<(), HalError>;
}

/// `[x, y, z]` with millimetre precision, for messages.
pub(crate) fn fmt_pos(p: [f64; 3]) -> String {
    format!("[{:.3}, {:.3}, {:.3}] m", p[0], p[1], p[2])
}

/// Euclidean distance of two positions.
pub(crate) fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::ErrorKind;

    fn info() -> RigInfo {
        RigInfo {
            id: "rig".into(),
            model: "m".into(),
            travel_min_m: [0.0, 0.0, 1.0],
            travel_max_m: [2.0, 5.0, 3.0],
            home_m: [0.0, 0.0, 2.0],
        }
    }

    #[test]
    fn targets_outside_the_travel_box_are_rejected() {
        let i = info();
        assert!(i.check_target([1.0, 2.0, 2.0]).is_ok());
        assert!(i.check_target([2.0, 5.0, 1.0]).is_ok(), "limits are inclusive");
        for bad in [[-0.01, 2.0, 2.0], [1.0, 5.5, 2.0], [1.0, 2.0, 0.5], [f64::NAN, 2.0, 2.0]] {
            let e = i.check_target(bad).expect_err("rejected");
            assert_eq!(e.kind(), ErrorKind::InvalidConfig);
            assert!(e.message().contains("outside the travel range"), "{e}");
        }
    }

    #[test]
    fn move_request_validation() {
        let t = Duration::from_secs(1);
        assert!(MoveRequest::new([0.0; 3], 0.001, t).validate().is_ok());
        for (req, text) in [
            (MoveRequest::new([f64::INFINITY, 0.0, 0.0], 0.001, t), "not finite"),
            (MoveRequest::new([0.0; 3], 0.0, t), "tolerance must be a positive"),
            (MoveRequest::new([0.0; 3], f64::NAN, t), "tolerance must be a positive"),
        ] {
            let e = req.validate().expect_err("rejected");
            assert_eq!(e.kind(), ErrorKind::InvalidConfig);
            assert!(e.message().contains(text), "{e}");
        }
    }

    #[test]
    fn distance_and_formatting() {
        assert!((distance([0.0, 0.0, 0.0], [3.0, 4.0, 12.0]) - 13.0).abs() < 1e-12);
        assert_eq!(fmt_pos([0.25, -1.0, 2.0004]), "[0.250, -1.000, 2.000] m");
    }
}
