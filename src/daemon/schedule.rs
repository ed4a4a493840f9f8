//! The night schedule: a cron expression read in an IANA time zone (`croner` on `jiff`), the
//! night window that closes at a local `HH:MM`, and the decision the daemon takes at any instant
//! (run now, catch up a run missed while powered off, or wait for the next start).
//!
//! Times are `jiff::Timestamp` (UTC instants); the zone only matters for reading the cron
//! expression and the window end, so daylight-saving changes are handled by `jiff` (a start in
//! the skipped hour runs at the first instant after the gap, per `croner`).
//!
//! Wall time comes from a [`WallClock`], so the scheduler loop can run on a simulated clock in
//! tests ([`SimulatedClock`]: sleeps move time forward instantly).

use std::fmt;
use std::future::Future;
use std::pin::Pin;
use std::str::FromStr;
use std::sync::Mutex;
use std::time::Duration;

use croner::Cron;
use jiff::tz::TimeZone;
use jiff::{SignedDuration, Timestamp};

use crate::config::ScheduleConfig;

/// A start is "on time" (not a catch-up) when the daemon notices it within this much.
pub const ON_TIME_GRACE: Duration = Duration::from_secs(120);

/// A schedule problem, tied to the config key it concerns.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ScheduleError {
    /// `schedule.cron`, `schedule.timezone` or `schedule.window_end`.
    pub key: &'static str,
    pub message: String,
}

impl fmt::Display for ScheduleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.key, self.message)
    }
}

impl std::error::Error for ScheduleError {}

/// The parsed `[schedule]` section.
#[derive(Clone, Debug)]
pub struct Schedule {
    cron: Cron,
    tz: TimeZone,
    /// Minutes after local midnight at which the window closes.
    window_end_min: u32,
    catch_up: bool,
}

/// Every problem of `[schedule]`, each with its key (cron, time zone and window end are
/// checked independently, so a file with three mistakes gets three lines).
pub fn validate(cfg: &ScheduleConfig) -> Vec<ScheduleError> {
    parse(cfg).1
}

/// `HH:MM` → minutes after midnight.
pub fn parse_hh_mm(s: &str) -> Option<u32> {
    let (h, m) = s.split_once(':')?;
    if h.len() != 2 || m.len() != 2 {
        return None;
    }
    let (h, m): (u32, u32) = (h.parse().ok()?, m.parse().ok()?);
    (h < 24 && m < 60).then_some(h * 60 + m)
}

fn parse(cfg: &ScheduleConfig) -> (Option<Schedule>, Vec<ScheduleError>) {
    let mut issues = Vec::new();
    let fields = cfg.cron.split_whitespace().count();
    let cron = if fields != 5 {
        issues.push(ScheduleError {
            key: "schedule.cron",
            message: format!(
                "expected 5 fields (minute hour day month weekday), found {fields} in {:?}",
                cfg.cron
            ),
        });
        None
    } else {
        Cron::from_str(&cfg.cron)
            .map_err(|e| {
                issues.push(ScheduleError {
                    key: "schedule.cron",
                    message: format!("{:?} is not a cron pattern: {e}", cfg.cron),
                })
            })
            .ok()
    };
    let tz = TimeZone::get(&cfg.timezone)
        .map_err(|e| {
            issues.push(ScheduleError {
                key: "schedule.timezone",
                message: format!(
                    "unknown time zone {:?} (expected an IANA zone like \"Europe/Zurich\" or \"UTC\"): {e}",
                    cfg.timezone
                ),
            })
        })
        .ok();
    let window_end_min = parse_hh_mm(&cfg.window_end);
    if window_end_min.is_none() {
        issues.push(ScheduleError {
            key: "schedule.window_end",
            message: format!("expected HH:MM, found {:?}", cfg.window_end),
        });
    }
    let (Some(cron), Some(tz), Some(window_end_min)) = (cron, tz, window_end_min) else {
        return (None, issues);
    };
    let s = Schedule { cron, tz, window_end_min, catch_up: cfg.catch_up };
    // A pattern such as `0 0 31 2 *` parses but never occurs.
    let probe = Timestamp::from_second(1_767_225_600).unwrap_or(Timestamp::UNIX_EPOCH); // 2026-01-01
    if s.next_after(probe).is_none() {
        issues.push(ScheduleError { key: "schedule.cron", message: format!("{:?} never occurs", cfg.cron) });
    }
    (Some(s), issues)
}

/// What to do at a given instant.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Decision {
    /// Start the run of `occurrence` now; `catch_up` when it was missed (daemon was off).
    Run { occurrence: Timestamp, catch_up: bool, window_end: Timestamp },
    /// Nothing to do before `until` (the next start).
    Wait { until: Timestamp },
}

impl Schedule {
    /// Parses and checks the section: the cron pattern (five fields), the zone name (from the
    /// system's or jiff's bundled tz database), the window end. The first problem of
    /// [`validate`] is the error.
    pub fn from_config(cfg: &ScheduleConfig) -> Result<Schedule, ScheduleError> {
        let (schedule, mut issues) = parse(cfg);
        match schedule {
            Some(s) if issues.is_empty() => Ok(s),
            _ => Err(issues.remove(0)),
        }
    }

    /// The first start strictly after `t`.
    pub fn next_after(&self, t: Timestamp) -> Option<Timestamp> {
        let z = t.to_zoned_datetime(self.tz.clone());
        self.cron.find_next_occurrence(&z, false).ok().map(|z| z.timestamp())
    }

    /// The last start at or before `t`.
    pub fn previous_at_or_before(&self, t: Timestamp) -> Option<Timestamp> {
        let z = t.to_zoned_datetime(self.tz.clone());
        self.cron.find_previous_occurrence(&z, true).ok().map(|z| z.timestamp())
    }

    /// When the night window of a run started at `start` closes: the first local `window_end`
    /// strictly after `start` (the same day or the next).
    pub fn window_end(&self, start: Timestamp) -> Timestamp {
        let z = start.to_zoned_datetime(self.tz.clone());
        let (h, m) = ((self.window_end_min / 60) as i8, (self.window_end_min % 60) as i8);
        let mut date = z.date();
        for _ in 0..3 {
            if let Ok(end) = date.at(h, m, 0, 0).to_zoned_datetime(self.tz.clone()) {
                if end.timestamp() > start {
                    return end.timestamp();
                }
            }
            match date.tomorrow() {
                Ok(d) => date = d,
                Err(_) => break,
            }
        }
        // Only reachable at the end of jiff's range (year 9999).
        start.checked_add(SignedDuration::from_hours(24)).unwrap_or(start)
    }

    /// The decision at `now`, given the occurrence of the last run the daemon started (from
    /// its state database): run the latest start if it has not been run and its window is
    /// still open (a catch-up when it is more than [`ON_TIME_GRACE`] late, only with
    /// `catch_up = true`); otherwise wait for the next start.
    pub fn decide(&self, now: Timestamp, last_run: Option<Timestamp>) -> Decision {
        if let Some(prev) = self.previous_at_or_before(now) {
            let end = self.window_end(prev);
            let not_run = last_run.is_none_or(|l| l < prev);
            if not_run && now < end {
                let late =
                    now.duration_since(prev) > SignedDuration::try_from(ON_TIME_GRACE).unwrap_or_default();
                if !late || self.catch_up {
                    return Decision::Run { occurrence: prev, catch_up: late, window_end: end };
                }
            }
        }
        match self.next_after(now) {
            Some(until) => Decision::Wait { until },
            // A schedule that never occurs again: check back in a day.
            None => Decision::Wait { until: now.checked_add(SignedDuration::from_hours(24)).unwrap_or(now) },
        }
    }
}

/// The scan id of a scheduled run: its start in UTC, `YYYYMMDDTHHMMZ`.
pub fn scan_id_for(occurrence: Timestamp) -> String {
    occurrence.strftime("%Y%m%dT%H%MZ").to_string()
}

/// Wall time as the scheduler sees it.
pub trait WallClock: Send + Sync + fmt::Debug {
    /// Now.
    fn now(&self) -> Timestamp;
    /// Sleeps toward `until`, at most `max` (the caller re-reads the clock after it returns,
    /// so wall-clock jumps are noticed within `max`).
    fn sleep_toward(&self, until: Timestamp, max: Duration) -> Pin<Box<dyn Future<Output = ()> + Send + '_>>;
}

/// The system clock with Tokio sleeps.
#[derive(Debug, Default)]
pub struct SystemWallClock;

impl WallClock for SystemWallClock {
    fn now(&self) -> Timestamp {
        Timestamp::now()
    }

    fn sleep_toward(&self, until: Timestamp, max: Duration) -> Pin<Box<dyn Future<Output = ()> + Send + '_>> {
        let left = Duration::try_from(until.duration_since(Timestamp::now())).unwrap_or(Duration::ZERO);
        Box::pin(tokio::time::sleep(left.min(max)))
    }
}

/// A simulated wall clock: time stands still except that a sleep moves it forward at once.
#[derive(Debug)]
pub struct SimulatedClock {
    now: Mutex<Timestamp>,
}

impl SimulatedClock {
    pub fn new(start: Timestamp) -> Self {
        SimulatedClock { now: Mutex::new(start) }
    }

    /// Moves time forward by `d`.
    pub fn advance(&self, d: Duration) {
        let mut n = self.now.lock().unwrap_or_else(|e| e.into_inner());
        *n = n.checked_add(SignedDuration::try_from(d).unwrap_or_default()).unwrap_or(*n);
    }
}

impl WallClock for SimulatedClock {
    fn now(&self) -> Timestamp {
        *self.now.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn sleep_toward(&self, until: Timestamp, max: Duration) -> Pin<Box<dyn Future<Output = ()> + Send + '_>> {
        let now = self.now();
        let left = Duration::try_from(until.duration_since(now)).unwrap_or(Duration::ZERO);
        self.advance(left.min(max));
        Box::pin(tokio::task::yield_now())
    }
}

/// Waits on `clock` until the decision is to run, re-reading the clock at least every `poll`,
/// and returns that decision. `last_run` is asked on every wake-up (the state database).
pub async fn wait_for_run(
    schedule: &Schedule,
    clock: &dyn WallClock,
    poll: Duration,
    mut last_run: impl FnMut() -> Option<Timestamp>,
) -> Decision {
    loop {
        match schedule.decide(clock.now(), last_run()) {
            d @ Decision::Run { .. } => return d,
            Decision::Wait { until } => clock.sleep_toward(until, poll).await,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schedule(cron: &str, tz: &str, end: &str, catch_up: bool) -> Schedule {
        Schedule::from_config(&ScheduleConfig {
            cron: cron.into(),
            timezone: tz.into(),
            window_end: end.into(),
            catch_up,
        })
        .unwrap()
    }

    fn ts(s: &str) -> Timestamp {
        s.parse().unwrap()
    }

    #[test]
    fn next_run_is_read_in_the_time_zone_across_dst() {
        let s = schedule("0 22 * * *", "Europe/Zurich", "05:00", true);
        // Summer: 22:00 CEST = 20:00 UTC.
        assert_eq!(s.next_after(ts("2026-06-12T12:00:00Z")), Some(ts("2026-06-12T20:00:00Z")));
        // Winter: 22:00 CET = 21:00 UTC.
        assert_eq!(s.next_after(ts("2026-12-12T12:00:00Z")), Some(ts("2026-12-12T21:00:00Z")));
        // Strictly after: at the start itself the next is tomorrow's.
        assert_eq!(s.next_after(ts("2026-06-12T20:00:00Z")), Some(ts("2026-06-13T20:00:00Z")));
        // The night the clocks go back (2026-10-25): the run of the 24th is in CEST, the 25th in CET.
        assert_eq!(s.next_after(ts("2026-10-24T12:00:00Z")), Some(ts("2026-10-24T20:00:00Z")));
        assert_eq!(s.next_after(ts("2026-10-25T12:00:00Z")), Some(ts("2026-10-25T21:00:00Z")));
    }

    #[test]
    fn window_end_is_the_first_local_end_after_the_start() {
        let s = schedule("0 22 * * *", "Europe/Zurich", "05:00", true);
        // 22:00 local -> 05:00 local next morning (03:00 UTC in summer).
        assert_eq!(s.window_end(ts("2026-06-12T20:00:00Z")), ts("2026-06-13T03:00:00Z"));
        // A start after midnight closes the same morning.
        assert_eq!(s.window_end(ts("2026-06-12T23:30:00Z")), ts("2026-06-13T03:00:00Z"));
        let u = schedule("30 1 * * *", "UTC", "04:00", true);
        assert_eq!(u.window_end(ts("2026-06-12T01:30:00Z")), ts("2026-06-12T04:00:00Z"));
    }

    #[test]
    fn decisions_on_time_catch_up_missed_and_window_closed() {
        let s = schedule("0 22 * * *", "Europe/Zurich", "05:00", true);
        let start = ts("2026-06-12T20:00:00Z");
        let end = ts("2026-06-13T03:00:00Z");
        // Before the start: wait for it.
        assert_eq!(s.decide(ts("2026-06-12T19:00:00Z"), None), Decision::Wait { until: start });
        // At the start: run, on time.
        assert_eq!(
            s.decide(start, Some(ts("2026-06-11T20:00:00Z"))),
            Decision::Run { occurrence: start, catch_up: false, window_end: end }
        );
        // Powered on at 01:00 local (missed the 22:00 start): catch up.
        assert_eq!(
            s.decide(ts("2026-06-12T23:00:00Z"), Some(ts("2026-06-11T20:00:00Z"))),
            Decision::Run { occurrence: start, catch_up: true, window_end: end }
        );
        // Already run tonight: wait for tomorrow.
        assert_eq!(
            s.decide(ts("2026-06-12T23:00:00Z"), Some(start)),
            Decision::Wait { until: ts("2026-06-13T20:00:00Z") }
        );
        // Powered on after the window closed: no catch-up, wait for tonight.
        assert_eq!(
            s.decide(ts("2026-06-13T04:00:00Z"), None),
            Decision::Wait { until: ts("2026-06-13T20:00:00Z") }
        );
        // Catch-up disabled: a late start is skipped, one on time is not.
        let n = schedule("0 22 * * *", "Europe/Zurich", "05:00", false);
        assert_eq!(
            n.decide(ts("2026-06-12T23:00:00Z"), None),
            Decision::Wait { until: ts("2026-06-13T20:00:00Z") }
        );
        assert!(matches!(n.decide(ts("2026-06-12T20:01:00Z"), None), Decision::Run { catch_up: false, .. }));
    }

    #[test]
    fn bad_schedules_name_their_key() {
        let bad = |cron: &str, tz: &str, end: &str| {
            Schedule::from_config(&ScheduleConfig {
                cron: cron.into(),
                timezone: tz.into(),
                window_end: end.into(),
                catch_up: true,
            })
            .unwrap_err()
        };
        assert_eq!(bad("0 22 * *", "UTC", "05:00").key, "schedule.cron");
        assert_eq!(bad("0 22 * * * *", "UTC", "05:00").key, "schedule.cron");
        assert_eq!(bad("0 0 31 2 *", "UTC", "05:00").key, "schedule.cron");
        let e = bad("0 22 * * *", "Mars/Olympus", "05:00");
        assert_eq!(e.key, "schedule.timezone");
        assert!(e.message.contains("Mars/Olympus"), "{e}");
        assert_eq!(bad("0 22 * * *", "UTC", "5:00").key, "schedule.window_end");
    }

    #[test]
    fn scan_ids_are_utc_minutes() {
        assert_eq!(scan_id_for(ts("2026-06-12T20:00:00Z")), "20260612T2000Z");
    }

    /// The scheduler loop on a simulated clock: three nights, the daemon records each run;
    /// exactly one run per night, each at its start, and no wait is longer than the poll.
    #[tokio::test]
    async fn loop_on_a_simulated_clock_runs_once_per_night() {
        let s = schedule("0 22 * * *", "Europe/Zurich", "05:00", true);
        let clock = SimulatedClock::new(ts("2026-06-12T12:00:00Z"));
        let mut last: Option<Timestamp> = None;
        let mut runs = Vec::new();
        for _ in 0..3 {
            let before = clock.now();
            let d = wait_for_run(&s, &clock, Duration::from_secs(600), || last).await;
            let Decision::Run { occurrence, catch_up, .. } = d else { panic!("{d:?}") };
            assert!(!catch_up);
            assert!(occurrence >= before);
            last = Some(occurrence);
            runs.push(occurrence);
            clock.advance(Duration::from_secs(3600)); // the night's work
        }
        assert_eq!(
            runs,
            [ts("2026-06-12T20:00:00Z"), ts("2026-06-13T20:00:00Z"), ts("2026-06-14T20:00:00Z")]
        );
    }

    /// Powered off over the start: the loop catches up at once on power-on.
    #[tokio::test]
    async fn loop_catches_up_a_missed_run_at_start() {
        let s = schedule("0 22 * * *", "Europe/Zurich", "05:00", true);
        let clock = SimulatedClock::new(ts("2026-06-13T00:30:00Z"));
        let d = wait_for_run(&s, &clock, Duration::from_secs(60), || Some(ts("2026-06-11T20:00:00Z"))).await;
        assert_eq!(
            d,
            Decision::Run {
                occurrence: ts("2026-06-12T20:00:00Z"),
                catch_up: true,
                window_end: ts("2026-06-13T03:00:00Z")
            }
        );
        assert_eq!(clock.now(), ts("2026-06-13T00:30:00Z"), "no waiting before a catch-up");
    }

    #[test]
    fn bad_cron_patterns_are_refused_by_the_scheduler() {
        let cfg = |cron: &str| ScheduleConfig {
            cron: cron.into(),
            timezone: "UTC".into(),
            window_end: "05:00".into(),
            catch_up: true,
        };
        for ok in ["0 22 * * *", "*/15 20-23,0-4 * * 1-5", "30 1 1 1 0"] {
            assert_eq!(validate(&cfg(ok)), vec![], "{ok}");
        }
        for bad in
            ["0 22 * *", "60 22 * * *", "0 25 * * *", "0 22 * * 8", "*/0 * * * *", "a * * * *", "5-2 * * * *"]
        {
            let issues = validate(&cfg(bad));
            assert_eq!(issues.len(), 1, "{bad}: {issues:?}");
            assert_eq!(issues[0].key, "schedule.cron", "{bad}");
        }
    }

    #[test]
    fn hh_mm() {
        assert_eq!(parse_hh_mm("05:30"), Some(330));
        assert_eq!(parse_hh_mm("24:00"), None);
        assert_eq!(parse_hh_mm("5:30"), None);
    }

    #[test]
    fn every_schedule_key_is_reported_at_once() {
        let cfg = ScheduleConfig {
            cron: "0 22 * *".into(),
            timezone: "Mars/Olympus".into(),
            window_end: "5 am".into(),
            catch_up: true,
        };
        let keys: Vec<&str> = validate(&cfg).iter().map(|i| i.key).collect();
        assert_eq!(keys, ["schedule.cron", "schedule.timezone", "schedule.window_end"]);
    }
}
