//! Time as the hardware layer sees it: the [`Clock`] trait that cameras and rigs read and
//! sleep on, the real [`SystemClock`], and [`ManualClock`], a simulated clock whose sleeps
//! advance time instantly so tests and demos never really wait.
//!
//! All readings are a [`Duration`] since the Unix epoch. Share one clock (as
//! `Arc<dyn Clock>`) between all devices of a rig so their timestamps are comparable; code
//! that waits for a device (retry back-off) should sleep on the same clock.

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// A source of monotonic time that devices read and sleep on.
pub trait Clock: Send + Sync + fmt::Debug {
    /// Current time since the Unix epoch; never decreases.
    fn now(&self) -> Duration;
    /// Waits `duration` of this clock's time.
    fn sleep(&self, duration: Duration);
}

/// The real clock: anchored to the system time at creation and advanced by the monotonic
/// [`Instant`], so readings are close to Unix time yet never jump backwards.
#[derive(Debug)]
pub struct SystemClock {
    origin: Instant,
    origin_unix: Duration,
}

impl SystemClock {
    /// A clock anchored at the current system time (the epoch if the system time is before it).
    pub fn new() -> Self {
        SystemClock {
            origin: Instant::now(),
            origin_unix: SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or(Duration::ZERO),
        }
    }
}

impl Default for SystemClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for SystemClock {
    fn now(&self) -> Duration {
        self.origin_unix + self.origin.elapsed()
    }

    fn sleep(&self, duration: Duration) {
        std::thread::sleep(duration);
    }
}

/// A simulated clock: time stands still until [`advance`](ManualClock::advance)d, and
/// [`sleep`](Clock::sleep) returns at once with the clock moved to (at least) the wake-up
/// time. Thread-safe.
///
/// A sleep moves the clock to `max(now, start + duration)`, `start` being the reading when the
/// sleep began: sequential sleeps add up, and sleeps of several threads never add up to more
/// than their sum. Readings of concurrent threads depend on how they interleave, so drive the
/// devices of a deterministic test from one thread.
///
/// Resolution is one nanosecond; readings saturate at about 584 years after the epoch.
#[derive(Default)]
pub struct ManualClock {
    nanos: AtomicU64,
}

impl ManualClock {
    /// A clock reading `start`.
    pub fn new(start: Duration) -> Self {
        ManualClock { nanos: AtomicU64::new(to_nanos(start)) }
    }

    /// Moves time forward by `by`.
    pub fn advance(&self, by: Duration) {
        let by = to_nanos(by);
        // fetch_update with a saturating add: never wraps, never moves backwards.
        let _ = self.nanos.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| Some(n.saturating_add(by)));
    }
}

impl fmt::Debug for ManualClock {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ManualClock").field("now", &self.now()).finish()
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Duration {
        Duration::from_nanos(self.nanos.load(Ordering::SeqCst))
    }

    fn sleep(&self, duration: Duration) {
        let wake = self.nanos.load(Ordering::SeqCst).saturating_add(to_nanos(duration));
        self.nanos.fetch_max(wake, Ordering::SeqCst);
    }
}

fn to_nanos(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn manual_clock_moves_only_when_told() {
        let c = ManualClock::new(Duration::from_secs(10));
        assert_eq!(c.now(), Duration::from_secs(10));
        assert_eq!(c.now(), Duration::from_secs(10));
        c.advance(Duration::from_millis(250));
        assert_eq!(c.now(), Duration::from_millis(10_250));
        c.sleep(Duration::from_micros(5));
        assert_eq!(c.now(), Duration::from_nanos(10_250_005_000));
    }

    #[test]
    fn manual_clock_saturates_instead_of_wrapping() {
        let c = ManualClock::new(Duration::from_nanos(u64::MAX - 1));
        c.advance(Duration::from_secs(1));
        assert_eq!(c.now(), Duration::from_nanos(u64::MAX));
    }

    #[test]
    fn manual_clock_advances_are_shared_across_threads() {
        let c = Arc::new(ManualClock::default());
        let handles: Vec<_> = (0..4)
            .map(|_| {
                let c = Arc::clone(&c);
                std::thread::spawn(move || {
                    for _ in 0..100 {
                        c.advance(Duration::from_millis(1));
                    }
                })
            })
            .collect();
        for h in handles {
            h.join().expect("worker thread panicked");
        }
        assert_eq!(c.now(), Duration::from_millis(400));
    }

    #[test]
    fn system_clock_is_monotonic_and_sleeps_at_least_the_duration() {
        let c = SystemClock::new();
        let a = c.now();
        c.sleep(Duration::from_millis(2));
        let b = c.now();
        // thread::sleep guarantees a lower bound only; no upper bound is asserted.
        assert!(b - a >= Duration::from_millis(2), "{a:?} -> {b:?}");
    }
}
