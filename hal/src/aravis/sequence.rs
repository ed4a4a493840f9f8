//! Frame bookkeeping shared by the real camera backends: [`SequenceTracker`] turns the
//! device's own frame counter (GigE Vision block ids, 16 bit with 0 reserved; V4L2 buffer
//! sequence numbers, 32 bit) into the HAL's gap-free-unless-lost [`Frame::sequence`]
//! (crate::Frame) and counts the frames the device produced but the host never saw.
//! Pure, always compiled.

/// Maps a wrapping device frame counter to a 64-bit sequence that counts from 0 at the
/// first frame observed and jumps over lost frames.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SequenceTracker {
    /// Counter values are taken modulo this (e.g. 2^16 or 2^32).
    modulus: u64,
    /// Whether the counter skips 0 on wrap-around (GigE Vision block ids).
    skips_zero: bool,
    last_raw: Option<u64>,
    next_sequence: u64,
    dropped: u64,
}

/// What one observed frame counter value means.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Observed {
    /// The frame's sequence number.
    pub sequence: u64,
    /// Frames lost just before this one (0 when it follows the previous frame directly).
    pub dropped_before: u64,
}

impl SequenceTracker {
    /// A tracker for a counter of `bits` bits (1..=64).
    pub fn new(bits: u32, skips_zero: bool) -> Self {
        let modulus = if bits >= 64 { 0 } else { 1u64 << bits.max(1) };
        SequenceTracker { modulus, skips_zero, last_raw: None, next_sequence: 0, dropped: 0 }
    }

    /// GigE Vision (GEV 1.x) block ids: 16 bit, 0 is never used.
    pub fn gige_block_id() -> Self {
        Self::new(16, true)
    }

    /// V4L2 `v4l2_buffer.sequence`: 32 bit, counts from 0.
    pub fn v4l2() -> Self {
        Self::new(32, false)
    }

    /// Forward distance from `a` to `b` on the counter's circle.
    fn distance(&self, a: u64, b: u64) -> u64 {
        let d = if self.modulus == 0 { b.wrapping_sub(a) } else { b.wrapping_sub(a) % self.modulus };
        // A wrap that passes over 0 counts one value fewer when 0 is never used.
        if self.skips_zero && b < a {
            d.saturating_sub(1)
        } else {
            d
        }
    }

    /// Records the next frame's device counter `raw`. A repeated or backwards value (a device
    /// restart) restarts the mapping without counting drops.
    pub fn observe(&mut self, raw: u64) -> Observed {
        let raw = if self.modulus == 0 { raw } else { raw % self.modulus };
        let dropped_before = match self.last_raw {
            None => 0,
            Some(last) => {
                let d = self.distance(last, raw);
                // More than half the circle ahead means it went backwards: a restart.
                let half = if self.modulus == 0 { u64::MAX / 2 } else { self.modulus / 2 };
                if d == 0 || d > half {
                    0
                } else {
                    d - 1
                }
            }
        };
        self.last_raw = Some(raw);
        self.dropped += dropped_before;
        let sequence = self.next_sequence + dropped_before;
        self.next_sequence = sequence + 1;
        Observed { sequence, dropped_before }
    }

    /// Frames lost so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Forgets the last counter value (after a re-arm or reconnect the device counter may
    /// restart); sequence numbers keep counting up.
    pub fn reset_counter(&mut self) {
        self.last_raw = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn consecutive_frames_count_from_zero() {
        let mut t = SequenceTracker::v4l2();
        let seqs: Vec<u64> = [100, 101, 102].iter().map(|&r| t.observe(r).sequence).collect();
        assert_eq!(seqs, [0, 1, 2]);
        assert_eq!(t.dropped(), 0);
    }

    #[test]
    fn gaps_are_counted_as_dropped_frames() {
        let mut t = SequenceTracker::v4l2();
        t.observe(5);
        let o = t.observe(9);
        assert_eq!(o, Observed { sequence: 4, dropped_before: 3 });
        assert_eq!(t.observe(10).sequence, 5);
        assert_eq!(t.dropped(), 3);
    }

    #[test]
    fn wrap_around_is_not_a_gap() {
        let mut t = SequenceTracker::v4l2();
        t.observe(u64::from(u32::MAX));
        assert_eq!(t.observe(0), Observed { sequence: 1, dropped_before: 0 });
        // GigE block ids go 65535 -> 1.
        let mut g = SequenceTracker::gige_block_id();
        g.observe(65534);
        g.observe(65535);
        assert_eq!(g.observe(1), Observed { sequence: 2, dropped_before: 0 });
        assert_eq!(g.observe(3), Observed { sequence: 4, dropped_before: 1 });
        // A drop across the wrap: 65534 -> 2 lost 65535 and 1.
        let mut g = SequenceTracker::gige_block_id();
        g.observe(65534);
        assert_eq!(g.observe(2).dropped_before, 2);
    }

    #[test]
    fn restarts_and_repeats_do_not_count_drops() {
        let mut t = SequenceTracker::v4l2();
        t.observe(1000);
        assert_eq!(t.observe(3), Observed { sequence: 1, dropped_before: 0 }, "backwards = restart");
        assert_eq!(t.observe(3).dropped_before, 0, "repeat");
        t.reset_counter();
        assert_eq!(t.observe(77), Observed { sequence: 3, dropped_before: 0 });
        assert_eq!(t.dropped(), 0);
    }
}
