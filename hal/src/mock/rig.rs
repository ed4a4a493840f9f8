//! The mock rig: implements [`Rig`] with straight-line travel at a set speed, settling with
//! Gaussian placement noise until within tolerance, and the drive faults and slow moves of
//! [`MockRigConfig`]; time passes on the [`Clock`]. Every command is recorded as a
//! [`RigCall`] so tests can assert the motion sequence.
//!
//! Motion is synchronous: when a call returns the rig is at rest, so [`Rig::stop`] has
//! nothing to halt and only records the call. The measured position is the true one: the
//! placement error is where the head really stops, and [`Arrival::position_m`] reports it.

use std::fmt;
use std::sync::Arc;
use std::time::Duration;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::clock::Clock;
use crate::error::HalError;
use crate::faults::{device_rng, MockRigConfig};
use crate::rig::{distance, fmt_pos, Arrival, MoveRequest, Rig, RigInfo};

/// One command given to a [`MockRig`], in order, whatever its result.
#[derive(Clone, Debug, PartialEq)]
pub enum RigCall {
    /// `move_to(request)`.
    MoveTo(MoveRequest),
    /// `home(timeout)`.
    Home {
        /// The timeout passed.
        timeout: Duration,
    },
    /// `stop()`.
    Stop,
}

/// A simulated motion system; see the module docs.
pub struct MockRig {
    info: RigInfo,
    config: MockRigConfig,
    clock: Arc<dyn Clock>,
    rng: ChaCha8Rng,
    noise: Normal<f64>,
    position: [f64; 3],
    calls: Vec<RigCall>,
}

impl fmt::Debug for MockRig {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("MockRig")
            .field("id", &self.info.id)
            .field("position", &self.position)
            .field("calls", &self.calls.len())
            .finish_non_exhaustive()
    }
}

impl MockRig {
    /// A rig described by `info`, behaving as `config` says, on `clock`; it starts at
    /// `info.home_m`. `InvalidConfig` for an invalid `config` or a home outside the travel box.
    pub fn new(info: RigInfo, config: MockRigConfig, clock: Arc<dyn Clock>) -> Result<Self, HalError> {
        let issues = config.validate();
        if !issues.is_empty() {
            return Err(HalError::from_issues(&format!("mock rig {} config", info.id), &issues));
        }
        info.check_target(info.home_m)
            .map_err(|e| HalError::invalid_config(format!("home position: {}", e.message())))?;
        let noise = Normal::new(0.0, config.position_noise_m).map_err(|e| {
            HalError::invalid_config(format!(
                "mock rig {}: position_noise_m {}: {e}",
                info.id, config.position_noise_m
            ))
        })?;
        Ok(MockRig {
            rng: device_rng(config.seed, &info.id),
            position: info.home_m,
            info,
            config,
            clock,
            noise,
            calls: Vec::new(),
        })
    }

    /// The commands given so far, oldest first.
    pub fn calls(&self) -> &[RigCall] {
        &self.calls
    }

    /// The commands given so far, clearing the record.
    pub fn take_calls(&mut self) -> Vec<RigCall> {
        std::mem::take(&mut self.calls)
    }

    /// The behaviour settings.
    pub fn config(&self) -> &MockRigConfig {
        &self.config
    }

    /// Straight-line travel to `target` with the fault draws; leaves the rig at `target`, or
    /// where it stopped on a fault or at the timeout.
    fn travel(&mut self, what: &str, target: [f64; 3], timeout: Duration) -> Result<(), HalError> {
        let id = &self.info.id;
        let start = self.position;
        let nominal_s = distance(start, target) / self.config.speed_m_per_s;
        // Three draws per travel, whatever happens, so outcomes follow seed and call order.
        let fails = self.rng.gen::<f64>() < self.config.fail_move_rate;
        let slow = self.rng.gen::<f64>() < self.config.slow_move_rate;
        let fault_at: f64 = self.rng.gen();
        let travel_s = if slow { nominal_s * self.config.slow_factor } else { nominal_s };
        let timeout_s = timeout.as_secs_f64();
        let lerp = |f: f64| -> [f64; 3] { [0, 1, 2].map(|i| start[i] + (target[i] - start[i]) * f) };
        if fails && fault_at * travel_s <= timeout_s {
            let fault_s = fault_at * travel_s;
            self.clock.sleep(secs(fault_s));
            self.position = lerp(fault_at);
            return Err(HalError::other(format!(
                "rig {id}: drive fault during {what} after {fault_s:.3} s; stopped at {}",
                fmt_pos(self.position)
            )));
        }
        if travel_s > timeout_s {
            self.clock.sleep(timeout);
            self.position = lerp(timeout_s / travel_s);
            return Err(HalError::timeout(format!(
                "rig {id}: {what} not finished within {timeout_s:.3} s (needs {travel_s:.3} s at {} m/s{}); stopped at {}",
                self.config.speed_m_per_s,
                if slow { format!(", slowed {}x", self.config.slow_factor) } else { String::new() },
                fmt_pos(self.position)
            )));
        }
        self.clock.sleep(secs(travel_s));
        self.position = target;
        Ok(())
    }
}

/// `s` seconds as a [`Duration`], saturating (callers pass finite, non-negative values).
fn secs(s: f64) -> Duration {
    Duration::try_from_secs_f64(s).unwrap_or(Duration::MAX)
}

impl Rig for MockRig {
    fn info(&self) -> &RigInfo {
        &self.info
    }

    fn position(&mut self) -> Result<[f64; 3], HalError> {
        Ok(self.position)
    }

    fn move_to(&mut self, request: &MoveRequest) -> Result<Arrival, HalError> {
        self.calls.push(RigCall::MoveTo(request.clone()));
        request.validate()?;
        self.info.check_target(request.target_m)?;
        let t0 = self.clock.now();
        let target = request.target_m;
        let what = format!("move to {}", fmt_pos(target));
        self.travel(&what, target, request.timeout)?;
        let settle = Duration::from_millis(self.config.settle_ms);
        let mut error_m = 0.0;
        for attempt in 1..=self.config.max_settle_attempts {
            let elapsed = self.clock.now().saturating_sub(t0);
            let left = request.timeout.saturating_sub(elapsed);
            if settle > left {
                self.clock.sleep(left);
                return Err(HalError::timeout(format!(
                    "rig {}: {what} did not settle within {:.1} mm before the {:.3} s timeout (last error {:.1} mm)",
                    self.info.id,
                    request.tolerance_m * 1e3,
                    request.timeout.as_secs_f64(),
                    error_m * 1e3
                )));
            }
            self.clock.sleep(settle);
            let measured = target.map(|v| v + self.noise.sample(&mut self.rng));
            self.position = measured;
            error_m = distance(measured, target);
            if error_m <= request.tolerance_m {
                return Ok(Arrival {
                    position_m: measured,
                    error_m,
                    elapsed: self.clock.now().saturating_sub(t0),
                    settle_attempts: attempt,
                });
            }
        }
        Err(HalError::other(format!(
            "rig {}: {what} stayed {:.1} mm from the target after {} settling attempts (tolerance {:.1} mm); at {}",
            self.info.id,
            error_m * 1e3,
            self.config.max_settle_attempts,
            request.tolerance_m * 1e3,
            fmt_pos(self.position)
        )))
    }

    fn home(&mut self, timeout: Duration) -> Result<Arrival, HalError> {
        self.calls.push(RigCall::Home { timeout });
        let t0 = self.clock.now();
        let home = self.info.home_m;
        self.travel("home", home, timeout)?;
        // The reference switch defines home: no placement error, one settling period.
        let settle = Duration::from_millis(self.config.settle_ms);
        let left = timeout.saturating_sub(self.clock.now().saturating_sub(t0));
        if settle > left {
            self.clock.sleep(left);
            return Err(HalError::timeout(format!(
                "rig {}: home did not settle before the {:.3} s timeout",
                self.info.id,
                timeout.as_secs_f64()
            )));
        }
        self.clock.sleep(settle);
        Ok(Arrival {
            position_m: home,
            error_m: 0.0,
            elapsed: self.clock.now().saturating_sub(t0),
            settle_attempts: 1,
        })
    }

    fn stop(&mut self) -> Result<(), HalError> {
        self.calls.push(RigCall::Stop);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::ManualClock;
    use crate::error::ErrorKind;

    const T0: Duration = Duration::from_secs(50);

    fn info() -> RigInfo {
        RigInfo {
            id: "rig1".into(),
            model: "mock".into(),
            travel_min_m: [0.0, 0.0, 0.0],
            travel_max_m: [10.0, 10.0, 3.0],
            home_m: [0.0, 0.0, 2.0],
        }
    }

    fn rig(config: MockRigConfig) -> (MockRig, Arc<ManualClock>) {
        let clock = Arc::new(ManualClock::new(T0));
        (MockRig::new(info(), config, clock.clone()).expect("valid rig"), clock)
    }

    fn quiet() -> MockRigConfig {
        MockRigConfig { position_noise_m: 0.0, ..MockRigConfig::default() }
    }

    fn req(x: f64, timeout_s: u64) -> MoveRequest {
        MoveRequest::new([x, 0.0, 2.0], 0.002, Duration::from_secs(timeout_s))
    }

    fn near(a: Duration, b: Duration) -> bool {
        // Durations built from f64 seconds round to the nanosecond.
        a.abs_diff(b) <= Duration::from_nanos(10)
    }

    #[test]
    fn move_takes_distance_over_speed_plus_settling_and_arrives_within_tolerance() {
        let config = MockRigConfig { position_noise_m: 0.0005, seed: 4, ..MockRigConfig::default() };
        let (mut rig, clock) = rig(config);
        let mut x = 0.0;
        let mut total = Duration::ZERO;
        for _ in 0..20 {
            x += 0.25;
            let from = rig.position().expect("position");
            let a = rig.move_to(&req(x, 60)).expect("arrives");
            assert!(a.error_m <= 0.002, "error {} m", a.error_m);
            assert!((distance(a.position_m, [x, 0.0, 2.0]) - a.error_m).abs() < 1e-15);
            assert_eq!(rig.position().ok(), Some(a.position_m));
            // Travel from where the last move really ended (about 0.25 m at 0.1 m/s = 2.5 s),
            // plus 200 ms per settling attempt.
            let travel = Duration::from_secs_f64(distance(from, [x, 0.0, 2.0]) / 0.1);
            let want = travel + Duration::from_millis(200 * u64::from(a.settle_attempts));
            assert!(near(a.elapsed, want), "{:?} vs {want:?}", a.elapsed);
            total += a.elapsed;
        }
        assert_eq!(clock.now() - T0, total, "all time passed on the rig's clock");
    }

    #[test]
    fn noise_far_above_tolerance_fails_after_the_settling_attempts() {
        let config = MockRigConfig { position_noise_m: 0.05, ..MockRigConfig::default() };
        let (mut rig, clock) = rig(config);
        let e = rig.move_to(&req(1.0, 60)).expect_err("cannot settle");
        assert_eq!(e.kind(), ErrorKind::Other);
        assert!(e.message().contains("after 5 settling attempts (tolerance 2.0 mm)"), "{e}");
        assert!(near(clock.now() - T0, Duration::from_millis(10_000 + 5 * 200)));
    }

    #[test]
    fn settling_past_the_timeout_is_a_timeout() {
        let (mut rig, _) = rig(quiet());
        // Travel takes exactly 10 s, leaving no time for the 200 ms settle.
        let e = rig.move_to(&req(1.0, 10)).expect_err("no time to settle");
        assert_eq!(e.kind(), ErrorKind::Timeout);
        assert!(e.message().contains("did not settle"), "{e}");
    }

    #[test]
    fn failed_moves_stop_on_the_path_with_a_drive_fault() {
        let config = MockRigConfig { fail_move_rate: 1.0, ..quiet() };
        let (mut rig, clock) = rig(config);
        let e = rig.move_to(&req(2.0, 60)).expect_err("drive fault");
        assert_eq!(e.kind(), ErrorKind::Other);
        assert!(e.message().contains("drive fault during move to [2.000, 0.000, 2.000] m"), "{e}");
        let p = rig.position().expect("position");
        assert!(p[0] >= 0.0 && p[0] <= 2.0 && p[1] == 0.0 && p[2] == 2.0, "{p:?}");
        // The fault came after travelling p[0] metres at 0.1 m/s.
        assert!(near(clock.now() - T0, Duration::from_secs_f64(p[0] / 0.1)));
        assert_eq!(rig.home(Duration::from_secs(60)).err().map(|e| e.kind()), Some(ErrorKind::Other));
    }

    #[test]
    fn fail_rate_is_reproducible_and_near_the_rate() {
        let config = MockRigConfig { fail_move_rate: 0.2, seed: 11, ..quiet() };
        let outcomes = |mut rig: MockRig| -> Vec<bool> {
            (0..2_000).map(|i| rig.move_to(&req(f64::from(i % 2), 60)).is_ok()).collect()
        };
        let a = outcomes(rig(config.clone()).0);
        assert_eq!(a, outcomes(rig(config.clone()).0));
        assert_ne!(a, outcomes(rig(MockRigConfig { seed: 12, ..config }).0));
        let failed = a.iter().filter(|ok| !**ok).count();
        // Binomial(2000, 0.2): sd = 17.9; accept 5 sd.
        assert!(failed.abs_diff(400) <= 90, "{failed} failures");
    }

    #[test]
    fn slow_moves_take_slow_factor_longer_and_can_time_out() {
        let config = MockRigConfig { slow_move_rate: 1.0, slow_factor: 3.0, ..quiet() };
        let (mut rig, _) = rig(config.clone());
        // 0.25 m at 0.1 m/s slowed 3x = 7.5 s of travel.
        let a = rig.move_to(&req(0.25, 10)).expect("slow but in time");
        assert!(near(a.elapsed, Duration::from_millis(7_700)), "{:?}", a.elapsed);
        let (mut rig, clock) = self::rig(config);
        let e = rig.move_to(&req(0.25, 5)).expect_err("too slow");
        assert_eq!(e.kind(), ErrorKind::Timeout);
        assert!(e.message().contains("needs 7.500 s at 0.1 m/s, slowed 3x"), "{e}");
        let p = rig.position().expect("position");
        assert!((p[0] - 0.25 * 5.0 / 7.5).abs() < 1e-12, "stopped where the timeout hit: {p:?}");
        assert_eq!(clock.now(), T0 + Duration::from_secs(5));
    }

    #[test]
    fn home_is_exact_and_bad_targets_are_rejected() {
        let (mut rig, _) = rig(MockRigConfig::default());
        let at = rig.move_to(&req(3.0, 60)).expect("move").position_m;
        let a = rig.home(Duration::from_secs(60)).expect("home");
        assert_eq!(a.position_m, [0.0, 0.0, 2.0]);
        assert_eq!(a.error_m, 0.0);
        let want = Duration::from_secs_f64(distance(at, [0.0, 0.0, 2.0]) / 0.1) + Duration::from_millis(200);
        assert!(near(a.elapsed, want), "{:?} vs {want:?}", a.elapsed);
        for bad in [
            MoveRequest::new([11.0, 0.0, 2.0], 0.002, Duration::from_secs(60)),
            MoveRequest::new([1.0, 0.0, 2.0], -1.0, Duration::from_secs(60)),
        ] {
            let e = rig.move_to(&bad).expect_err("rejected");
            assert_eq!(e.kind(), ErrorKind::InvalidConfig, "{e}");
        }
        assert_eq!(rig.position().ok(), Some([0.0, 0.0, 2.0]), "rejected moves do not move");
    }

    #[test]
    fn calls_are_recorded_in_order() {
        let (mut rig, _) = rig(quiet());
        let m = req(0.5, 60);
        rig.home(Duration::from_secs(30)).expect("home");
        rig.move_to(&m).expect("move");
        let out = MoveRequest::new([-1.0, 0.0, 2.0], 0.002, Duration::from_secs(1));
        let _ = rig.move_to(&out);
        rig.stop().expect("stop");
        assert_eq!(
            rig.take_calls(),
            vec![
                RigCall::Home { timeout: Duration::from_secs(30) },
                RigCall::MoveTo(m),
                RigCall::MoveTo(out),
                RigCall::Stop,
            ]
        );
        assert!(rig.calls().is_empty());
    }

    #[test]
    fn invalid_config_or_home_is_rejected_at_construction() {
        let clock: Arc<dyn Clock> = Arc::new(ManualClock::default());
        let bad = MockRigConfig { speed_m_per_s: -1.0, ..MockRigConfig::default() };
        let e = MockRig::new(info(), bad, clock.clone()).expect_err("bad config");
        assert_eq!(e.kind(), ErrorKind::InvalidConfig);
        assert!(e.message().contains("speed_m_per_s: must be a positive number"), "{e}");
        let mut i = info();
        i.home_m = [0.0, 0.0, 5.0];
        let e = MockRig::new(i, MockRigConfig::default(), clock).expect_err("bad home");
        assert!(e.message().starts_with("home position: rig rig1: target"), "{e}");
    }
}
