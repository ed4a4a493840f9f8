//! Scheduler decisions through the public API: next run in a DST zone, a run missed while
//! powered off caught up inside its window and not after it, and the window end.

use jiff::Timestamp;
use wheat3dgs::config::ScheduleConfig;
use wheat3dgs::daemon::schedule::{scan_id_for, Decision, Schedule};

fn ts(s: &str) -> Timestamp {
    s.parse().unwrap()
}

fn schedule(catch_up: bool) -> Schedule {
    Schedule::from_config(&ScheduleConfig {
        cron: "30 21 * * 1-5".into(),
        timezone: "America/New_York".into(),
        window_end: "04:30".into(),
        catch_up,
    })
    .unwrap()
}

#[test]
fn weekday_nights_in_new_york() {
    let s = schedule(true);
    // Friday 2026-06-12 21:30 EDT = Saturday 01:30 UTC; the next is Monday's.
    let fri = ts("2026-06-13T01:30:00Z");
    assert_eq!(s.next_after(ts("2026-06-12T12:00:00Z")), Some(fri));
    assert_eq!(s.next_after(fri), Some(ts("2026-06-16T01:30:00Z")));
    assert_eq!(s.window_end(fri), ts("2026-06-13T08:30:00Z"));
    assert_eq!(scan_id_for(fri), "20260613T0130Z");
}

#[test]
fn power_off_over_the_start() {
    let s = schedule(true);
    let fri = ts("2026-06-13T01:30:00Z");
    let before = Some(ts("2026-06-12T01:30:00Z"));
    // Back at 02:00 local: caught up.
    match s.decide(ts("2026-06-13T06:00:00Z"), before) {
        Decision::Run { occurrence, catch_up, window_end } => {
            assert_eq!((occurrence, catch_up, window_end), (fri, true, ts("2026-06-13T08:30:00Z")))
        }
        d => panic!("{d:?}"),
    }
    // Back after the window: wait for Monday.
    assert_eq!(
        s.decide(ts("2026-06-13T09:00:00Z"), before),
        Decision::Wait { until: ts("2026-06-16T01:30:00Z") }
    );
    // Without catch-up the missed night is skipped.
    assert_eq!(
        schedule(false).decide(ts("2026-06-13T06:00:00Z"), before),
        Decision::Wait { until: ts("2026-06-16T01:30:00Z") }
    );
}
