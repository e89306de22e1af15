//! What the RSU service measures: fixed-bucket latency histograms and one counter per event.
//!
//! [`Histogram`] has a fixed set of buckets, so recording never allocates and two snapshots
//! subtract bucket by bucket ([`Histogram::since`]): a SIL client reads the service's
//! [`Telemetry`] before and after its run and reports only its own ticks. Buckets: 64 ns wide below
//! 1.024 µs, then 16 per power of two (each at most 6.25 % of its lower edge) up to 2³⁴ ns ≈ 17 s,
//! and one overflow bucket. A percentile is the upper edge of the bucket the rank falls in, capped
//! at the largest value recorded, so it never understates.
//!
//! [`Telemetry`] is `#[repr(C)]` and iceoryx2 `ZeroCopySend`: the service publishes it on
//! `<prefix>/telemetry` (see [`crate::service`]) and prints it as JSON ([`Telemetry::to_json`]).

use iceoryx2::prelude::ZeroCopySend;
use serde::Serialize;

const LINEAR: usize = 16;
const LINEAR_WIDTH_NS: u64 = 64;
const FIRST_OCTAVE: u32 = 10;
const OCTAVES: usize = 24;
const SUB: usize = 16;
/// Number of buckets of a [`Histogram`], overflow included.
pub const BUCKETS: usize = LINEAR + OCTAVES * SUB + 1;

/// A latency histogram in nanoseconds with fixed buckets.
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Histogram {
    /// Values recorded.
    pub count: u64,
    /// Their sum, ns (saturating).
    pub sum_ns: u64,
    /// The largest value recorded, ns.
    pub max_ns: u64,
    /// Per-bucket counts.
    pub buckets: [u64; BUCKETS],
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram::EMPTY
    }
}

fn bucket_of(ns: u64) -> usize {
    if ns < (1 << FIRST_OCTAVE) {
        return (ns / LINEAR_WIDTH_NS) as usize;
    }
    let e = 63 - ns.leading_zeros();
    let octave = (e - FIRST_OCTAVE) as usize;
    if octave >= OCTAVES {
        return BUCKETS - 1;
    }
    let sub = ((ns >> (e - 4)) & (SUB as u64 - 1)) as usize;
    LINEAR + octave * SUB + sub
}

/// The exclusive upper edge of bucket `i`, ns (`u64::MAX` for the overflow bucket).
fn upper_edge(i: usize) -> u64 {
    if i < LINEAR {
        return (i as u64 + 1) * LINEAR_WIDTH_NS;
    }
    if i >= BUCKETS - 1 {
        return u64::MAX;
    }
    let octave = ((i - LINEAR) / SUB) as u32;
    let sub = ((i - LINEAR) % SUB) as u64;
    let e = FIRST_OCTAVE + octave;
    (17 + sub) << (e - 4)
}

impl Histogram {
    /// No values.
    pub const EMPTY: Histogram = Histogram {
        count: 0,
        sum_ns: 0,
        max_ns: 0,
        buckets: [0; BUCKETS],
    };

    /// Records one value.
    pub fn record(&mut self, ns: u64) {
        self.count += 1;
        self.sum_ns = self.sum_ns.saturating_add(ns);
        self.max_ns = self.max_ns.max(ns);
        self.buckets[bucket_of(ns)] += 1;
    }

    /// The value at quantile `q` in `[0, 1]`: the upper edge of the bucket holding that rank,
    /// capped at the maximum. `None` when empty.
    pub fn quantile_ns(&self, q: f64) -> Option<u64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, &n) in self.buckets.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return Some(upper_edge(i).min(self.max_ns));
            }
        }
        Some(self.max_ns)
    }

    /// Mean, ns. `None` when empty.
    pub fn mean_ns(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum_ns as f64 / self.count as f64)
    }

    /// The values recorded since `earlier` (a snapshot of this same histogram). The maximum of
    /// the difference is the upper edge of its highest non-empty bucket, capped at this maximum.
    pub fn since(&self, earlier: &Histogram) -> Histogram {
        let mut d = Histogram::EMPTY;
        for (i, (a, b)) in self.buckets.iter().zip(&earlier.buckets).enumerate() {
            d.buckets[i] = a.saturating_sub(*b);
            if d.buckets[i] > 0 {
                d.max_ns = upper_edge(i).min(self.max_ns);
            }
        }
        d.count = self.count.saturating_sub(earlier.count);
        d.sum_ns = self.sum_ns.saturating_sub(earlier.sum_ns);
        d
    }

    /// The summary printed in JSON, µs.
    pub fn summary(&self) -> LatencySummary {
        let us = |q: f64| self.quantile_ns(q).map(|v| v as f64 / 1e3);
        LatencySummary {
            count: self.count,
            mean_us: self.mean_ns().map(|v| v / 1e3),
            p50_us: us(0.5),
            p99_us: us(0.99),
            p99_9_us: us(0.999),
            p99_99_us: us(0.9999),
            max_us: (self.count > 0).then(|| self.max_ns as f64 / 1e3),
        }
    }
}

/// Percentiles of a [`Histogram`], µs (`null` when it is empty).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct LatencySummary {
    /// Values.
    pub count: u64,
    /// Mean.
    pub mean_us: Option<f64>,
    /// Median.
    pub p50_us: Option<f64>,
    /// 99th percentile.
    pub p99_us: Option<f64>,
    /// 99.9th percentile.
    pub p99_9_us: Option<f64>,
    /// 99.99th percentile.
    pub p99_99_us: Option<f64>,
    /// Largest.
    pub max_us: Option<f64>,
}

macro_rules! counters {
    ($( $(#[$doc:meta])* $name:ident ),* $(,)?) => {
        /// One counter per event the service detects; every field counts since start-up.
        #[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, ZeroCopySend)]
        #[repr(C)]
        pub struct Counters {
            $( $(#[$doc])* pub $name: u64, )*
        }

        impl Counters {
            /// The counts since `earlier`.
            pub fn since(&self, earlier: &Counters) -> Counters {
                Counters { $( $name: self.$name.saturating_sub(earlier.$name), )* }
            }
        }
    };
}

counters! {
    /// Frames accepted from the BEV service (duplicates and out-of-order frames excluded).
    frames,
    /// Ticks the RT thread ran (one per accepted frame).
    ticks,
    /// Command frames published (answers, deadline fallbacks and stale fallbacks).
    command_frames,
    /// Frames whose RT answer was not ready before the deadline; they were answered with the
    /// fallback instead.
    deadline_misses,
    /// Answers (the policy's or the fallback) published after their frame's deadline (the
    /// target is 0: the fallback goes out a guard before it).
    answers_after_deadline,
    /// Frames during whose answer the I/O thread lost the CPU for more than half a guard: it ran
    /// that much later than the fallback time, or publishing took that long. Every answer after a
    /// deadline is one of these (the service's own timing is never late by itself); on a VM they
    /// are the hypervisor's stalls.
    io_stalls,
    /// CAV commands that were the fallback, for any reason.
    fallbacks,
    /// Stale-input fallback frames sent (no frame within 1.5 periods while CAVs were known).
    stale_frames,
    /// Silences of more than 1.5 periods after a frame (each counted once, however long).
    stale_events,
    /// CAV commands published (policy, fallback and stale alike).
    cav_commands,
    /// Frames missing from the sequence (the sum of the gaps).
    seq_gap_frames,
    /// Frames with the sequence number of the previous one; dropped.
    duplicates,
    /// Frames older than the previous one; dropped.
    out_of_order,
    /// Frames after a stale silence whose sequence number restarted; accepted as a new stream.
    resyncs,
    /// Frames that failed validation (every CAV got the fallback).
    invalid_frames,
    /// CAV reports that failed validation (that CAV got the fallback).
    invalid_reports,
    /// Ticks in which a role policy failed (its CAVs got the fallback).
    policy_errors,
    /// CAV commands the safety filter replaced by braking.
    safety_overrides,
    /// CAV commands with a predicted conflict that braking could no longer avoid (left alone).
    safety_unavoidable,
    /// CAV commands whose steering rate the safety filter's lane guard replaced.
    safety_lane_corrections,
    /// CAV commands the safety filter raised to clear the junction (a CAV standing in it).
    safety_clearings,
    /// RT answers that came after their frame had been answered with the fallback; dropped.
    late_answers_dropped,
    /// Ticks slowed on purpose by `--inject-delay-ms`.
    injected_delays,
    /// Heap allocations the RT thread made after start-up (the target is 0).
    rt_allocations,
    /// Heap frees the RT thread made after start-up.
    rt_frees,
    /// Heap allocations the I/O thread made after start-up.
    io_allocations,
    /// Heap frees the I/O thread made after start-up.
    io_frees,
    /// Events the telemetry thread could not take in time (its ring was full).
    telemetry_dropped,
    /// Sequence number of the last frame answered.
    last_seq,
}

/// How the service is paced.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// The client waits for each answer before it sends the next frame.
    Lockstep,
    /// The client sends a frame every period on the wall clock.
    Realtime,
}

/// A snapshot of everything the service measured; published, printed and written to the stats
/// file.
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("rsu::Telemetry/v1")]
#[repr(C)]
pub struct Telemetry {
    /// Snapshot number, +1 per published snapshot.
    pub snapshot: u64,
    /// Time since the service started, ns.
    pub uptime_ns: u64,
    /// Frame period, ns.
    pub period_ns: u64,
    /// Deadline budget after a frame's arrival, ns.
    pub budget_ns: u64,
    /// 0 lockstep, 1 realtime.
    pub mode: u32,
    /// 1 if the safety filter is on.
    pub safety: u32,
    /// 1 if allocations are counted (the counting allocator is installed).
    pub alloc_counted: u32,
    /// Zero.
    pub reserved: u32,
    /// Event counters.
    pub counters: Counters,
    /// RT tick duration: observation, policies, safety filter, ns; over the ticks that answered
    /// at least one CAV (`counters.ticks` counts every tick).
    pub tick: Histogram,
    /// Frame to command in the service: frame taken from iceoryx2 → command published, ns.
    pub frame_to_command: Histogram,
    /// Time between consecutive frame arrivals, ns.
    pub interval: Histogram,
}

/// [`Telemetry`] as JSON.
#[derive(Clone, Debug, Serialize)]
pub struct TelemetryJson {
    /// Snapshot number.
    pub snapshot: u64,
    /// Time since start-up, s.
    pub uptime_s: f64,
    /// `lockstep` or `realtime`.
    pub mode: Mode,
    /// Frame period, ms.
    pub period_ms: f64,
    /// Deadline budget, ms.
    pub budget_ms: f64,
    /// Whether the safety filter is on.
    pub safety_filter: bool,
    /// Whether the allocation counters count (else they read 0).
    pub alloc_counting: bool,
    /// `io_allocations / frames`.
    pub io_allocations_per_frame: Option<f64>,
    /// Every counter.
    #[serde(flatten)]
    pub counters: Counters,
    /// RT tick duration, over the ticks that answered at least one CAV.
    pub tick: LatencySummary,
    /// Frame taken → command published.
    pub frame_to_command: LatencySummary,
    /// Time between frame arrivals.
    pub interval: LatencySummary,
}

impl Telemetry {
    /// Nothing measured yet.
    pub const EMPTY: Telemetry = Telemetry {
        snapshot: 0,
        uptime_ns: 0,
        period_ns: 0,
        budget_ns: 0,
        mode: 0,
        safety: 0,
        alloc_counted: 0,
        reserved: 0,
        counters: Counters {
            frames: 0,
            ticks: 0,
            command_frames: 0,
            deadline_misses: 0,
            answers_after_deadline: 0,
            io_stalls: 0,
            fallbacks: 0,
            stale_frames: 0,
            stale_events: 0,
            cav_commands: 0,
            seq_gap_frames: 0,
            duplicates: 0,
            out_of_order: 0,
            resyncs: 0,
            invalid_frames: 0,
            invalid_reports: 0,
            policy_errors: 0,
            safety_overrides: 0,
            safety_unavoidable: 0,
            safety_lane_corrections: 0,
            safety_clearings: 0,
            late_answers_dropped: 0,
            injected_delays: 0,
            rt_allocations: 0,
            rt_frees: 0,
            io_allocations: 0,
            io_frees: 0,
            telemetry_dropped: 0,
            last_seq: 0,
        },
        tick: Histogram::EMPTY,
        frame_to_command: Histogram::EMPTY,
        interval: Histogram::EMPTY,
    };

    /// The pacing mode.
    pub fn mode(&self) -> Mode {
        if self.mode == 1 {
            Mode::Realtime
        } else {
            Mode::Lockstep
        }
    }

    /// What was measured since `earlier` (counters and histograms; `last_seq` stays this one's).
    pub fn since(&self, earlier: &Telemetry) -> Telemetry {
        let mut counters = self.counters.since(&earlier.counters);
        counters.last_seq = self.counters.last_seq;
        Telemetry {
            counters,
            uptime_ns: self.uptime_ns.saturating_sub(earlier.uptime_ns),
            tick: self.tick.since(&earlier.tick),
            frame_to_command: self.frame_to_command.since(&earlier.frame_to_command),
            interval: self.interval.since(&earlier.interval),
            ..*self
        }
    }

    /// The JSON view.
    pub fn to_json(&self) -> TelemetryJson {
        TelemetryJson {
            snapshot: self.snapshot,
            uptime_s: self.uptime_ns as f64 / 1e9,
            mode: self.mode(),
            period_ms: self.period_ns as f64 / 1e6,
            budget_ms: self.budget_ns as f64 / 1e6,
            safety_filter: self.safety == 1,
            alloc_counting: self.alloc_counted == 1,
            io_allocations_per_frame: (self.counters.frames > 0)
                .then(|| self.counters.io_allocations as f64 / self.counters.frames as f64),
            counters: self.counters,
            tick: self.tick.summary(),
            frame_to_command: self.frame_to_command.summary(),
            interval: self.interval.summary(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_cover_every_value_in_order_and_tightly() {
        let mut last = 0;
        for ns in (0..10_000u64)
            .chain((14..40).map(|e| 1u64 << e))
            .chain([u64::MAX])
        {
            let b = bucket_of(ns);
            assert!(b >= last, "bucket order at {ns}");
            assert!(b < BUCKETS);
            assert!(
                ns < upper_edge(b) || b == BUCKETS - 1,
                "{ns} below its edge"
            );
            if (1024..(1 << 34)).contains(&ns) {
                let lower = if b == LINEAR { 1024 } else { upper_edge(b - 1) };
                assert!(ns >= lower, "{ns} above the lower edge {lower}");
                assert!((upper_edge(b) - lower) as f64 <= lower as f64 / 16.0 + 1e-9);
            }
            last = b;
        }
    }

    #[test]
    fn quantiles_never_understate_and_stay_within_a_bucket() {
        let mut h = Histogram::EMPTY;
        assert_eq!(h.quantile_ns(0.5), None);
        for v in 1..=10_000u64 {
            h.record(v * 1_000); // 1 µs .. 10 ms
        }
        for q in [0.5, 0.9, 0.99, 0.999, 0.9999] {
            let exact = (q * 10_000.0f64).ceil() * 1_000.0;
            let got = h.quantile_ns(q).unwrap() as f64;
            assert!(
                got >= exact && got <= exact * 1.0625 + 64.0,
                "q {q}: {got} vs {exact}"
            );
        }
        assert_eq!(h.quantile_ns(1.0), Some(10_000_000));
        assert_eq!(h.max_ns, 10_000_000);
        assert_eq!(h.mean_ns(), Some(5_000_500.0));
    }

    #[test]
    fn a_difference_of_snapshots_holds_only_the_new_values() {
        let mut h = Histogram::EMPTY;
        for _ in 0..100 {
            h.record(5_000);
        }
        let before = h;
        for _ in 0..10 {
            h.record(200_000);
        }
        let d = h.since(&before);
        assert_eq!(d.count, 10);
        assert_eq!(d.quantile_ns(0.5), Some(200_000));
        assert_eq!(d.sum_ns, 2_000_000);
        let mut t = Telemetry::EMPTY;
        t.counters.ticks = 7;
        t.counters.last_seq = 9;
        let mut u = t;
        u.counters.ticks = 10;
        u.counters.last_seq = 12;
        let j = u.since(&t).to_json();
        assert_eq!((j.counters.ticks, j.counters.last_seq), (3, 12));
        let s = serde_json::to_value(&j).unwrap();
        assert_eq!(s["ticks"], 3);
        assert!(s["tick"]["p99_9_us"].is_null());
    }
}
