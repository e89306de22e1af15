//! The deadline monitor: when a frame must be answered, whether it belongs in the stream, and
//! when the input has gone stale. All of it takes time as a number from a [`Clock`], so tests
//! drive it with a [`FakeClock`].
//!
//! Rules (each reaction is documented where the service applies it, [`crate::service`]):
//!
//! - **Deadline.** A frame that arrives at `t` must be answered by `t + budget`
//!   ([`FrameVerdict::deadline_ns`]); the budget is at most one period. The service sends the
//!   fallback for that frame at `deadline − guard` if the RT answer is not there yet
//!   ([`FrameVerdict::fallback_at_ns`]), so even the fallback is on time.
//! - **Sequence.** Sequence numbers rise by one per frame. A bigger step is a gap (the frame is
//!   served; the missing ones are counted). The same number again is a duplicate, a smaller one is
//!   out of order; both are dropped, because the frame they would answer has been answered.
//! - **Stale input.** No frame for 1.5 periods makes the input stale (reported once per
//!   silence). If the last frame had CAVs, the fallback goes to every one of them at once and
//!   again every period, for at most [`STALE_REPEATS`] periods; after that the CAVs are forgotten
//!   (their own watchdogs hold them). A frame after a stale silence whose number is below the
//!   last one starts a new stream (a restarted client): [`Admission::Resync`]. The same number
//!   is still a duplicate, silence or not.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// A source of monotonic time in nanoseconds.
pub trait Clock {
    /// Nanoseconds since an arbitrary fixed origin; never decreases.
    fn now_ns(&self) -> u64;
}

impl<C: Clock + ?Sized> Clock for &C {
    fn now_ns(&self) -> u64 {
        (**self).now_ns()
    }
}

impl<C: Clock + ?Sized> Clock for std::sync::Arc<C> {
    fn now_ns(&self) -> u64 {
        (**self).now_ns()
    }
}

/// The operating system's monotonic clock, from the moment of construction.
#[derive(Clone, Copy, Debug)]
pub struct MonotonicClock {
    origin: Instant,
}

impl MonotonicClock {
    /// A clock whose zero is now.
    pub fn new() -> MonotonicClock {
        MonotonicClock {
            origin: Instant::now(),
        }
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        MonotonicClock::new()
    }
}

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        self.origin.elapsed().as_nanos() as u64
    }
}

/// A clock that moves only when told to (shareable between threads).
#[derive(Debug, Default)]
pub struct FakeClock {
    ns: AtomicU64,
}

impl FakeClock {
    /// A clock at `ns`.
    pub fn at(ns: u64) -> FakeClock {
        FakeClock {
            ns: AtomicU64::new(ns),
        }
    }

    /// Moves the clock forward by `ns`.
    pub fn advance(&self, ns: u64) {
        self.ns.fetch_add(ns, Ordering::SeqCst);
    }

    /// Sets the clock (never backwards in correct use).
    pub fn set(&self, ns: u64) {
        self.ns.store(ns, Ordering::SeqCst);
    }
}

impl Clock for FakeClock {
    fn now_ns(&self) -> u64 {
        self.ns.load(Ordering::SeqCst)
    }
}

/// Periods a stale input keeps getting the fallback before its CAVs are forgotten.
pub const STALE_REPEATS: u32 = 10;

/// Why the monitor's settings were refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeadlineError {
    /// The period is zero.
    ZeroPeriod,
    /// The budget is zero or longer than the period.
    BudgetOutOfRange,
}

impl core::fmt::Display for DeadlineError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            DeadlineError::ZeroPeriod => "the frame period must be positive",
            DeadlineError::BudgetOutOfRange => {
                "the deadline budget must be positive and at most one period"
            }
        })
    }
}

impl std::error::Error for DeadlineError {}

/// Where a frame stands in the stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Admission {
    /// The next frame, or a later one after `missed` lost frames: serve it.
    Fresh {
        /// Frames skipped since the previous one.
        missed: u64,
    },
    /// The same sequence number as the previous frame: drop it.
    Duplicate,
    /// An older sequence number than the previous frame: drop it.
    OutOfOrder,
    /// After a stale silence, a number below the last one: a new stream; serve it.
    Resync,
}

/// The monitor's decision about an arriving frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameVerdict {
    /// Where the frame stands.
    pub admission: Admission,
    /// When it arrived, ns.
    pub arrival_ns: u64,
    /// When its answer is due, ns.
    pub deadline_ns: u64,
    /// When the service stops waiting for the RT answer and sends the fallback, ns.
    pub fallback_at_ns: u64,
    /// Time since the previous accepted frame, ns (`None` for the first).
    pub interval_ns: Option<u64>,
}

impl FrameVerdict {
    /// Whether the frame is to be served.
    pub fn accepted(&self) -> bool {
        matches!(self.admission, Admission::Fresh { .. } | Admission::Resync)
    }
}

/// What a stale check asks the service to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StaleAction {
    /// This is the first report of this silence (count a stale event).
    pub first: bool,
    /// Send the stale fallback to the known CAVs (there are some).
    pub send: bool,
    /// This is the last one: forget the known CAVs afterwards.
    pub forget: bool,
}

/// The deadline, sequence and staleness logic for one frame stream.
#[derive(Clone, Debug)]
pub struct DeadlineMonitor {
    period_ns: u64,
    budget_ns: u64,
    guard_ns: u64,
    last_seq: Option<u64>,
    last_arrival: Option<u64>,
    cavs_known: bool,
    stale_sent: u32,
    silence_reported: bool,
}

impl DeadlineMonitor {
    /// A monitor for frames every `period_ns`, each due `budget_ns` after its arrival. The
    /// fallback is sent a guard of a tenth of the budget (at most 5 ms) before the deadline.
    pub fn new(period_ns: u64, budget_ns: u64) -> Result<DeadlineMonitor, DeadlineError> {
        if period_ns == 0 {
            return Err(DeadlineError::ZeroPeriod);
        }
        if budget_ns == 0 || budget_ns > period_ns {
            return Err(DeadlineError::BudgetOutOfRange);
        }
        Ok(DeadlineMonitor {
            period_ns,
            budget_ns,
            guard_ns: (budget_ns / 10).min(5_000_000),
            last_seq: None,
            last_arrival: None,
            cavs_known: false,
            stale_sent: 0,
            silence_reported: false,
        })
    }

    /// How long before the deadline the fallback is sent, ns.
    pub fn guard_ns(&self) -> u64 {
        self.guard_ns
    }

    /// Whether the input is stale at `now_ns`: a frame came once, and none for 1.5 periods.
    pub fn is_stale(&self, now_ns: u64) -> bool {
        self.last_arrival
            .is_some_and(|t| now_ns.saturating_sub(t) > self.stale_after_ns())
    }

    fn stale_after_ns(&self) -> u64 {
        self.period_ns + self.period_ns / 2
    }

    /// Takes in a frame with sequence number `seq` that arrived at `now_ns` carrying `cavs` CAV
    /// reports. Dropped frames change nothing but the verdict.
    pub fn on_frame(&mut self, seq: u64, cavs: usize, now_ns: u64) -> FrameVerdict {
        // A silence of 1.5 periods lets a restarted stream in.
        let stale = self.is_stale(now_ns) || self.silence_reported;
        let admission = match self.last_seq {
            None => Admission::Fresh { missed: 0 },
            Some(last) if seq == last.wrapping_add(1) => Admission::Fresh { missed: 0 },
            Some(last) if seq > last => Admission::Fresh {
                missed: seq - last - 1,
            },
            Some(last) if seq == last => Admission::Duplicate,
            Some(_) if stale => Admission::Resync,
            Some(_) => Admission::OutOfOrder,
        };
        let deadline_ns = now_ns + self.budget_ns;
        let mut verdict = FrameVerdict {
            admission,
            arrival_ns: now_ns,
            deadline_ns,
            fallback_at_ns: deadline_ns - self.guard_ns,
            interval_ns: None,
        };
        if verdict.accepted() {
            verdict.interval_ns = self.last_arrival.map(|t| now_ns.saturating_sub(t));
            self.last_seq = Some(seq);
            self.last_arrival = Some(now_ns);
            self.cavs_known = cavs > 0;
            self.stale_sent = 0;
            self.silence_reported = false;
        }
        verdict
    }

    /// Checks for stale input at `now_ns`; `Some` when the silence is to be reported now (once
    /// per silence) or a stale fallback is due (with CAVs known: once per period, at most
    /// [`STALE_REPEATS`] times).
    pub fn poll_stale(&mut self, now_ns: u64) -> Option<StaleAction> {
        let due = self.next_stale_check_ns()?;
        if now_ns < due {
            return None;
        }
        let first = !self.silence_reported;
        self.silence_reported = true;
        if !self.cavs_known {
            return Some(StaleAction {
                first,
                send: false,
                forget: false,
            });
        }
        self.stale_sent += 1;
        let forget = self.stale_sent >= STALE_REPEATS;
        if forget {
            self.cavs_known = false;
        }
        Some(StaleAction {
            first,
            send: true,
            forget,
        })
    }

    /// When [`Self::poll_stale`] next needs calling, ns (`None`: not until a frame comes).
    pub fn next_stale_check_ns(&self) -> Option<u64> {
        let t = self.last_arrival?;
        if self.silence_reported && !self.cavs_known {
            return None;
        }
        Some(t + self.stale_after_ns() + u64::from(self.stale_sent) * self.period_ns + 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn monitor() -> DeadlineMonitor {
        DeadlineMonitor::new(100 * MS, 50 * MS).unwrap()
    }

    #[test]
    fn settings_are_checked() {
        assert_eq!(
            DeadlineMonitor::new(0, 1).unwrap_err(),
            DeadlineError::ZeroPeriod
        );
        assert_eq!(
            DeadlineMonitor::new(100, 0).unwrap_err(),
            DeadlineError::BudgetOutOfRange
        );
        assert_eq!(
            DeadlineMonitor::new(100, 101).unwrap_err(),
            DeadlineError::BudgetOutOfRange
        );
    }

    #[test]
    fn deadlines_follow_the_arrival_with_a_guard_for_the_fallback() {
        let clock = FakeClock::at(5 * MS);
        let mut m = monitor();
        let v = m.on_frame(1, 2, clock.now_ns());
        assert_eq!(v.admission, Admission::Fresh { missed: 0 });
        assert_eq!(v.deadline_ns, 55 * MS);
        assert_eq!(v.fallback_at_ns, 50 * MS);
        assert_eq!(v.interval_ns, None);
        clock.advance(100 * MS);
        let v = m.on_frame(2, 2, clock.now_ns());
        assert_eq!(v.interval_ns, Some(100 * MS));
        assert_eq!(v.deadline_ns, 155 * MS);
    }

    #[test]
    fn gaps_duplicates_and_out_of_order_frames_are_told_apart() {
        let mut m = monitor();
        let mut t = 0;
        let mut at = |m: &mut DeadlineMonitor, seq| {
            t += 50 * MS;
            m.on_frame(seq, 1, t).admission
        };
        assert_eq!(at(&mut m, 10), Admission::Fresh { missed: 0 });
        assert_eq!(at(&mut m, 11), Admission::Fresh { missed: 0 });
        assert_eq!(at(&mut m, 14), Admission::Fresh { missed: 2 });
        assert_eq!(at(&mut m, 14), Admission::Duplicate);
        assert_eq!(at(&mut m, 12), Admission::OutOfOrder);
        // Dropped frames do not move the stream: 15 still follows 14.
        assert_eq!(at(&mut m, 15), Admission::Fresh { missed: 0 });
    }

    #[test]
    fn silence_with_known_cavs_goes_stale_repeats_then_forgets() {
        let mut m = monitor();
        assert_eq!(
            m.poll_stale(10_000 * MS),
            None,
            "nothing before the first frame"
        );
        assert!(!m.is_stale(10_000 * MS));
        m.on_frame(1, 3, 0);
        assert_eq!(m.next_stale_check_ns(), Some(150 * MS + 1));
        assert_eq!(
            m.poll_stale(150 * MS),
            None,
            "1.5 periods exactly is not yet stale"
        );
        assert!(!m.is_stale(150 * MS));
        assert!(m.is_stale(150 * MS + 1));
        let first = m.poll_stale(150 * MS + 1).unwrap();
        assert!(first.first && first.send && !first.forget);
        assert_eq!(m.poll_stale(200 * MS), None, "one fallback per period");
        let mut sent = 1;
        assert_eq!(m.poll_stale(250 * MS), None);
        let mut t = 250 * MS + 1;
        while let Some(a) = m.poll_stale(t) {
            assert!(!a.first && a.send);
            sent += 1;
            t += 100 * MS;
            if a.forget {
                break;
            }
        }
        assert_eq!(sent, STALE_REPEATS);
        assert_eq!(m.poll_stale(t + 10_000 * MS), None, "forgotten");
        assert_eq!(m.next_stale_check_ns(), None);
    }

    #[test]
    fn a_silence_after_a_frame_without_cavs_is_reported_once_and_sends_nothing() {
        let mut m = monitor();
        m.on_frame(1, 0, 0);
        assert_eq!(m.poll_stale(150 * MS), None);
        let a = m.poll_stale(151 * MS).unwrap();
        assert!(a.first && !a.send);
        assert_eq!(m.poll_stale(10_000 * MS), None, "once per silence");
        assert_eq!(m.next_stale_check_ns(), None);
        m.on_frame(2, 0, 20_000 * MS);
        assert!(m.poll_stale(20_151 * MS).unwrap().first, "a new silence");
    }

    #[test]
    fn a_restarted_client_is_taken_as_a_new_stream_after_a_stale_silence() {
        let mut m = monitor();
        m.on_frame(500, 2, 0);
        m.on_frame(501, 2, 100 * MS);
        // Without a silence, a restart looks out of order and is dropped …
        assert_eq!(m.on_frame(1, 2, 150 * MS).admission, Admission::OutOfOrder);
        // … after one, it starts a new stream.
        assert!(m.poll_stale(300 * MS).is_some());
        assert_eq!(m.on_frame(1, 2, 300 * MS).admission, Admission::Resync);
        assert_eq!(
            m.on_frame(2, 2, 400 * MS).admission,
            Admission::Fresh { missed: 0 }
        );
        // After a silence the same number is still a duplicate.
        assert!(m.poll_stale(600 * MS).is_some());
        assert_eq!(m.on_frame(2, 2, 600 * MS).admission, Admission::Duplicate);
        // A gap that is merely late (stale, but the next number) is simply fresh.
        let v = m.on_frame(3, 2, 700 * MS);
        assert_eq!(v.admission, Admission::Fresh { missed: 0 });
    }
}
