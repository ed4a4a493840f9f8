//! Software-trigger semantics and frame bookkeeping of the V4L2 backend, pure and always
//! compiled. A UVC camera runs free once streaming, so [`Acquisition`] turns its continuous
//! stream into the HAL's trigger/grab protocol: `trigger` records the time (CLOCK_MONOTONIC,
//! the clock UVC drivers stamp buffers with), and each trigger is answered by the first frame
//! stamped at or after it ([`frame_follows_trigger`]); frames nobody triggered for are stale
//! and dropped. Every frame the driver hands over also passes through a
//! [`SequenceTracker`] so gaps in the driver's sequence numbers (frames lost for lack of
//! USB bandwidth or of a free buffer) are counted ([`V4l2Stats::frames_dropped`]).

use std::collections::VecDeque;

use serde::Serialize;

use super::frames::frame_follows_trigger;
use crate::aravis::SequenceTracker;
use crate::error::HalError;

/// `V4L2_BUF_FLAG_TIMESTAMP_MASK`.
pub const BUF_FLAG_TIMESTAMP_MASK: u32 = 0x0000_e000;
/// `V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`: buffer timestamps are CLOCK_MONOTONIC.
pub const BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x0000_2000;
/// `V4L2_BUF_FLAG_ERROR`: the driver flagged the frame as damaged.
pub const BUF_FLAG_ERROR: u32 = 0x0000_0040;

/// Triggers that may wait for their frame at once; more means the caller is not grabbing.
pub const MAX_PENDING_TRIGGERS: usize = 64;

/// Counters of a V4L2 camera's stream since it was opened.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct V4l2Stats {
    /// Buffers dequeued from the driver (every frame the camera delivered, triggered or not).
    pub frames_seen: u64,
    /// Frames lost before reaching the host: gaps in the driver's sequence numbers.
    pub frames_dropped: u64,
    /// Frames the driver flagged as damaged (`V4L2_BUF_FLAG_ERROR`); never answer a trigger.
    pub error_frames: u64,
    /// Frames discarded because no trigger was waiting for them.
    pub stale_frames: u64,
    /// Triggers whose frame did not come before `grab` timed out (their sequence numbers are
    /// skipped).
    pub triggers_expired: u64,
}

/// One dequeued buffer as the bookkeeping sees it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BufferMeta {
    /// `v4l2_buffer.sequence`.
    pub sequence: u32,
    /// `v4l2_buffer.flags`.
    pub flags: u32,
    /// `v4l2_buffer.timestamp` in nanoseconds (`None` when zero or invalid).
    pub driver_ns: Option<u64>,
    /// CLOCK_MONOTONIC when the buffer was dequeued.
    pub dequeued_ns: u64,
}

impl BufferMeta {
    /// The time a trigger is compared with: the driver's timestamp when the driver says it is
    /// CLOCK_MONOTONIC (as UVC's is), else the dequeue time (a driver with another clock, or
    /// none, cannot be compared with the trigger's).
    pub fn stamp_ns(&self) -> u64 {
        match self.driver_ns {
            Some(t) if self.flags & BUF_FLAG_TIMESTAMP_MASK == BUF_FLAG_TIMESTAMP_MONOTONIC => t,
            _ => self.dequeued_ns,
        }
    }
}

/// What to do with one dequeued frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Offer {
    /// It answers the trigger with this sequence number: deliver it.
    Answers {
        /// The HAL [`Frame::sequence`](crate::Frame::sequence): the trigger's number.
        sequence: u64,
        /// Frame stamp minus trigger time, nanoseconds.
        after_trigger_ns: u64,
    },
    /// No trigger waits for it (or it is older than the oldest waiting one): drop it.
    Stale,
    /// The driver flagged it damaged: drop it; a waiting trigger takes the next frame.
    Damaged,
}

/// The trigger queue and the frame bookkeeping of one stream.
#[derive(Clone, Debug)]
pub struct Acquisition {
    /// Waiting triggers, oldest first: (sequence number, CLOCK_MONOTONIC ns).
    pending: VecDeque<(u64, u64)>,
    next_sequence: u64,
    tracker: SequenceTracker,
    stats: V4l2Stats,
}

impl Default for Acquisition {
    fn default() -> Self {
        Acquisition {
            pending: VecDeque::new(),
            next_sequence: 0,
            tracker: SequenceTracker::v4l2(),
            stats: V4l2Stats::default(),
        }
    }
}

impl Acquisition {
    /// Records a trigger at `now_ns` (CLOCK_MONOTONIC) and returns its sequence number.
    /// `InvalidConfig` when [`MAX_PENDING_TRIGGERS`] are already waiting.
    pub fn trigger(&mut self, now_ns: u64) -> Result<u64, HalError> {
        if self.pending.len() >= MAX_PENDING_TRIGGERS {
            return Err(HalError::invalid_config(format!(
                "{} triggers are waiting for their frames; grab() them before triggering again",
                self.pending.len()
            )));
        }
        let seq = self.next_sequence;
        self.next_sequence += 1;
        self.pending.push_back((seq, now_ns));
        Ok(seq)
    }

    /// Triggers still waiting for a frame.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Books one dequeued frame and decides whether it answers the oldest waiting trigger.
    pub fn offer(&mut self, meta: &BufferMeta) -> Offer {
        self.stats.frames_seen += 1;
        let observed = self.tracker.observe(u64::from(meta.sequence));
        self.stats.frames_dropped = self.stats.frames_dropped.saturating_add(observed.dropped_before);
        if meta.flags & BUF_FLAG_ERROR != 0 {
            self.stats.error_frames += 1;
            return Offer::Damaged;
        }
        let stamp = meta.stamp_ns();
        match self.pending.front() {
            Some(&(sequence, t)) if frame_follows_trigger(stamp, t) => {
                self.pending.pop_front();
                Offer::Answers { sequence, after_trigger_ns: stamp - t }
            }
            _ => {
                self.stats.stale_frames += 1;
                Offer::Stale
            }
        }
    }

    /// Gives up on the oldest waiting trigger (its `grab` timed out); its sequence number is
    /// never delivered, which marks the frame as lost. Returns its number.
    pub fn expire_oldest(&mut self) -> Option<u64> {
        let (seq, _) = self.pending.pop_front()?;
        self.stats.triggers_expired += 1;
        Some(seq)
    }

    /// Forgets waiting triggers (counted as expired) and the driver's last sequence number:
    /// after a re-arm, disarm or reconnect the driver counts from 0 again. HAL sequence
    /// numbers keep counting up.
    pub fn restart(&mut self) {
        self.stats.triggers_expired += self.pending.len() as u64;
        self.pending.clear();
        self.tracker.reset_counter();
    }

    /// Counters so far.
    pub fn stats(&self) -> V4l2Stats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn buf(sequence: u32, driver_ns: u64) -> BufferMeta {
        BufferMeta {
            sequence,
            flags: BUF_FLAG_TIMESTAMP_MONOTONIC,
            driver_ns: Some(driver_ns),
            dequeued_ns: driver_ns + 5_000_000,
        }
    }

    #[test]
    fn a_trigger_takes_the_first_frame_stamped_after_it_and_drops_stale_ones() {
        let mut a = Acquisition::default();
        // Free-running at 30 fps (33.3 ms): frames before any trigger are stale.
        assert_eq!(a.offer(&buf(0, 1_000_000_000)), Offer::Stale);
        assert_eq!(a.trigger(1_050_000_000).expect("room"), 0);
        // Still queued from before the trigger: stale.
        assert_eq!(a.offer(&buf(1, 1_033_333_333)), Offer::Stale);
        assert_eq!(
            a.offer(&buf(2, 1_066_666_666)),
            Offer::Answers { sequence: 0, after_trigger_ns: 16_666_666 }
        );
        assert_eq!(a.offer(&buf(3, 1_100_000_000)), Offer::Stale, "answered: nobody waits");
        let s = a.stats();
        assert_eq!((s.frames_seen, s.stale_frames, s.frames_dropped), (4, 3, 0));
    }

    #[test]
    fn back_to_back_triggers_get_one_frame_each_in_order() {
        let mut a = Acquisition::default();
        a.trigger(100).expect("room");
        a.trigger(110).expect("room");
        assert_eq!(a.offer(&buf(0, 120)), Offer::Answers { sequence: 0, after_trigger_ns: 20 });
        assert_eq!(a.offer(&buf(1, 150)), Offer::Answers { sequence: 1, after_trigger_ns: 40 });
        assert_eq!(a.pending(), 0);
        // A frame stamped exactly at the trigger answers it.
        a.trigger(200).expect("room");
        assert_eq!(a.offer(&buf(2, 200)), Offer::Answers { sequence: 2, after_trigger_ns: 0 });
    }

    #[test]
    fn driver_sequence_gaps_count_as_dropped_frames() {
        let mut a = Acquisition::default();
        for (seq, t) in [(10, 1), (11, 2), (15, 3), (16, 4), (20, 5)] {
            a.offer(&buf(seq, t));
        }
        assert_eq!(a.stats().frames_dropped, 3 + 3);
        assert_eq!(a.stats().frames_seen, 5);
        // After a restart the driver counts from 0: not a gap.
        a.restart();
        a.offer(&buf(0, 6));
        assert_eq!(a.stats().frames_dropped, 6);
    }

    #[test]
    fn damaged_frames_never_answer_and_the_next_good_one_does() {
        let mut a = Acquisition::default();
        a.trigger(100).expect("room");
        let mut bad = buf(0, 150);
        bad.flags |= BUF_FLAG_ERROR;
        assert_eq!(a.offer(&bad), Offer::Damaged);
        assert_eq!(a.offer(&buf(1, 180)), Offer::Answers { sequence: 0, after_trigger_ns: 80 });
        assert_eq!(a.stats().error_frames, 1);
    }

    #[test]
    fn expired_triggers_leave_a_gap_in_the_sequence() {
        let mut a = Acquisition::default();
        a.trigger(100).expect("room");
        assert_eq!(a.expire_oldest(), Some(0));
        assert_eq!(a.expire_oldest(), None);
        a.trigger(300).expect("room");
        assert_eq!(a.offer(&buf(0, 310)), Offer::Answers { sequence: 1, after_trigger_ns: 10 });
        a.trigger(400).expect("room");
        a.restart();
        assert_eq!(a.stats().triggers_expired, 2);
        assert_eq!(a.offer(&buf(0, 500)), Offer::Stale, "restart dropped the waiting trigger");
    }

    #[test]
    fn non_monotonic_drivers_are_compared_by_dequeue_time() {
        let m = BufferMeta { sequence: 0, flags: 0x4000, driver_ns: Some(5), dequeued_ns: 900 };
        assert_eq!(m.stamp_ns(), 900, "TIMESTAMP_COPY is not our clock");
        let m =
            BufferMeta { sequence: 0, flags: BUF_FLAG_TIMESTAMP_MONOTONIC, driver_ns: None, dequeued_ns: 7 };
        assert_eq!(m.stamp_ns(), 7, "no timestamp");
        assert_eq!(buf(0, 42).stamp_ns(), 42);
    }

    #[test]
    fn too_many_waiting_triggers_are_refused() {
        let mut a = Acquisition::default();
        for i in 0..MAX_PENDING_TRIGGERS as u64 {
            assert_eq!(a.trigger(i).expect("room"), i);
        }
        let e = a.trigger(1000).expect_err("full");
        assert_eq!(e.kind(), crate::ErrorKind::InvalidConfig);
        assert!(e.message().contains("64 triggers are waiting"), "{e}");
    }
}
