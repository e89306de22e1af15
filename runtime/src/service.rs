//! The RSU service (`rsu serve`): BEV frames in over iceoryx2, commands out, at 10 Hz, with a
//! deadline on every frame.
//!
//! # Services
//!
//! With the prefix `P` (default [`DEFAULT_PREFIX`], `--service P`):
//!
//! | name | pattern | payload | who writes |
//! |---|---|---|---|
//! | `P/bev` | publish-subscribe | [`BevFrame`] | perception (hil_sim in SIL) |
//! | `P/bev/wake` | event | — | perception, after each frame |
//! | `P/cmd` | publish-subscribe | [`CommandFrame`] | the RSU |
//! | `P/cmd/wake` | event | — | the RSU, after each command frame |
//! | `P/telemetry` | publish-subscribe, history 1 | [`Telemetry`] | the RSU, every 50 ms |
//!
//! Both ends open the services through the functions here ([`Ports`] for the frame and command
//! services, one shared function for `P/telemetry`), so their settings agree.
//! [`RsuClient`] is the other end, used by hil_sim's SIL and the benchmarks.
//!
//! # Threads
//!
//! - **I/O** (the caller's thread): owns the iceoryx2 ports. It sleeps on the `P/bev/wake`
//!   listener (event-driven, no spinning), takes each frame, asks the [`DeadlineMonitor`] about
//!   it, hands it to the RT thread through an `rtrb` ring and unparks it, then parks until the
//!   RT answer comes back through the other ring or the frame's fallback time
//!   ([`FrameVerdict::fallback_at_ns`](crate::deadline::FrameVerdict::fallback_at_ns))
//!   passes — whichever is first is published, so every accepted frame is answered exactly
//!   once and on time. It also sends the stale-input fallbacks.
//! - **RT** (`rsu-rt`): [`RtWorker::tick`] — map check, observation, role policies, safety
//!   filter ([`Controller::process`]), its own deadline check — for each job. Memory locked, the
//!   thread pinned to the last CPU and given SCHED_FIFO priority where permitted. It never
//!   allocates, locks, logs or does I/O after start-up; it parks when idle. Its tick records go to
//!   the telemetry thread through a third ring.
//! - **Telemetry** (`rsu-telemetry`): folds the tick and I/O records into [`Telemetry`],
//!   publishes it every 50 ms on its own iceoryx2 node, rewrites the stats file
//!   (`--stats-file`, JSON, every second), prints a JSON line on SIGUSR1, and returns the final
//!   snapshot on stop (SIGINT or SIGTERM), which `rsu serve` prints.
//!
//! # Reactions
//!
//! | event | reaction | counter |
//! |---|---|---|
//! | RT answer not ready at the fallback time (a guard of budget/10, at most 5 ms, before the deadline) | fallback for every CAV of the frame, flagged `DEADLINE_MISS` | `deadline_misses`; `answers_after_deadline` if even that was late, which happens only when the OS stalls the I/O thread (`io_stalls`) |
//! | RT answer after that | dropped | `late_answers_dropped` |
//! | no frame for 1.5 periods | reported once per silence; with CAVs known, fallback for every one, flagged `STALE_INPUT`, every period, at most 10 | `stale_events`, `stale_frames` |
//! | sequence gap | frame served | `seq_gap_frames` |
//! | duplicate / older frame | dropped (its frame was answered) | `duplicates`, `out_of_order` |
//! | restarted stream after a stale silence | served as a new stream | `resyncs` |
//! | frame of another map, or failing validation | fallback for every CAV, flagged `INVALID_INPUT` | `invalid_frames` |
//! | one bad CAV report | fallback for that CAV | `invalid_reports` |
//!
//! The fallback is [`crate::controller::fallback`]: −2.5 m/s², steering held.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::{self, Thread};
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::alloc_count::{self, AllocCounts};
use crate::controller::{fallback, Controller};
use crate::deadline::{Admission, Clock, DeadlineMonitor, MonotonicClock};
use crate::geometry::JunctionGeometry;
use crate::os;
use crate::telemetry::{Mode, Telemetry};
use crate::wire::{flags, BevFrame, CommandFrame, MAX_CAVS};

/// The default service-name prefix.
pub const DEFAULT_PREFIX: &str = "rsu";
/// Ticks between two injected delays (`--inject-delay-ms`).
pub const INJECT_EVERY: u64 = 10;
/// How often the telemetry snapshot is published.
pub const TELEMETRY_PERIOD: Duration = Duration::from_millis(50);
/// How long the I/O thread spins for the RT answer before it parks, ns (a tick is tens of µs;
/// a wake-up from park costs about as much again on this kind of machine).
pub const ANSWER_SPIN_NS: u64 = 200_000;
const RING: usize = 8;
/// How long before a realtime frame is due the RT thread warms its caches.
pub const WARM_LEAD: Duration = Duration::from_millis(2);
const MAX_PARK: Duration = Duration::from_millis(100);
const EVENT_RING: usize = 4096;

type Ipc = ipc::Service;

/// Why the service or a client could not start (set-up only; the running loop does not fail).
#[derive(Debug)]
pub enum ServeError {
    /// An iceoryx2 call failed during set-up.
    Ipc {
        /// What was being done.
        stage: &'static str,
        /// iceoryx2's error.
        detail: String,
    },
    /// A setting is out of range.
    Setting(String),
    /// A thread could not be started.
    Thread(String),
}

impl core::fmt::Display for ServeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            ServeError::Ipc { stage, detail } => write!(f, "iceoryx2: {stage}: {detail}"),
            ServeError::Setting(s) => f.write_str(s),
            ServeError::Thread(s) => write!(f, "thread: {s}"),
        }
    }
}

impl std::error::Error for ServeError {}

fn ipc<E: core::fmt::Debug>(stage: &'static str) -> impl FnOnce(E) -> ServeError {
    move |e| ServeError::Ipc {
        stage,
        detail: format!("{e:?}"),
    }
}

/// The service names for a prefix.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Names {
    prefix: String,
}

impl Names {
    /// Names under `prefix` (letters, digits, `-`, `_`, `/`, `.`; not empty).
    pub fn new(prefix: &str) -> Result<Names, ServeError> {
        let ok = !prefix.is_empty()
            && prefix.len() <= 64
            && prefix
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_/.".contains(c));
        if !ok {
            return Err(ServeError::Setting(format!(
                "service prefix {prefix:?}: use 1 to 64 of letters, digits, '-', '_', '/', '.'"
            )));
        }
        Ok(Names {
            prefix: prefix.to_string(),
        })
    }

    fn name(&self, what: &str) -> Result<ServiceName, ServeError> {
        ServiceName::new(&format!("{}/{what}", self.prefix)).map_err(ipc("service name"))
    }
}

/// A node with iceoryx2's own signal handling off (the service installs its own). iceoryx2's
/// log is set to errors only (it otherwise warns on every start that no config file exists).
pub fn node() -> Result<Node<Ipc>, ServeError> {
    set_log_level(LogLevel::Error);
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(ipc("create node"))?;
    // Resources of killed processes would otherwise hold publisher and subscriber slots.
    let _ = node.try_cleanup_dead_nodes();
    Ok(node)
}

/// The four frame and command services (`P/bev`, `P/bev/wake`, `P/cmd`, `P/cmd/wake`), opened
/// (or created) with the settings both ends share. The fifth, `P/telemetry`, is opened on its own,
/// by one function that the RSU's telemetry thread and [`RsuClient`] both call.
pub struct Ports {
    bev: PubSub<BevFrame>,
    bev_wake: Event,
    cmd: PubSub<CommandFrame>,
    cmd_wake: Event,
}

impl Ports {
    /// Opens or creates the frame and command services of `names` on `node`.
    pub fn open(node: &Node<Ipc>, names: &Names) -> Result<Ports, ServeError> {
        let bev = node
            .service_builder(&names.name("bev")?)
            .publish_subscribe::<BevFrame>()
            .max_publishers(4)
            .max_subscribers(4)
            .max_nodes(8)
            .subscriber_max_buffer_size(RING)
            .history_size(0)
            .open_or_create()
            .map_err(ipc("open P/bev"))?;
        let cmd = node
            .service_builder(&names.name("cmd")?)
            .publish_subscribe::<CommandFrame>()
            .max_publishers(4)
            .max_subscribers(4)
            .max_nodes(8)
            .subscriber_max_buffer_size(RING)
            .history_size(0)
            .open_or_create()
            .map_err(ipc("open P/cmd"))?;
        let event = |name: ServiceName, stage| {
            node.service_builder(&name)
                .event()
                .max_notifiers(4)
                .max_listeners(4)
                .max_nodes(8)
                .open_or_create()
                .map_err(ipc(stage))
        };
        Ok(Ports {
            bev,
            bev_wake: event(names.name("bev/wake")?, "open P/bev/wake")?,
            cmd,
            cmd_wake: event(names.name("cmd/wake")?, "open P/cmd/wake")?,
        })
    }
}

type PubSub<T> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>;
type Event = iceoryx2::service::port_factory::event::PortFactory<Ipc>;

fn publisher<T: core::fmt::Debug + ZeroCopySend>(
    f: &PubSub<T>,
    stage: &'static str,
) -> Result<Publisher<Ipc, T, ()>, ServeError> {
    f.publisher_builder().create().map_err(ipc(stage))
}

fn subscriber<T: core::fmt::Debug + ZeroCopySend>(
    f: &PubSub<T>,
    stage: &'static str,
) -> Result<Subscriber<Ipc, T, ()>, ServeError> {
    f.subscriber_builder().create().map_err(ipc(stage))
}

fn notifier(f: &Event, stage: &'static str) -> Result<Notifier<Ipc>, ServeError> {
    f.notifier_builder().create().map_err(ipc(stage))
}

fn listener(f: &Event, stage: &'static str) -> Result<Listener<Ipc>, ServeError> {
    f.listener_builder().create().map_err(ipc(stage))
}

fn telemetry_service(
    node: &Node<Ipc>,
    names: &Names,
) -> Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, Telemetry, ()>,
    ServeError,
> {
    node.service_builder(&names.name("telemetry")?)
        .publish_subscribe::<Telemetry>()
        .max_publishers(2)
        .max_subscribers(8)
        .max_nodes(10)
        .subscriber_max_buffer_size(2)
        .history_size(1)
        .open_or_create()
        .map_err(ipc("open P/telemetry"))
}

/// How `rsu serve` runs.
#[derive(Clone, Debug)]
pub struct ServeConfig {
    /// Service-name prefix.
    pub prefix: String,
    /// Pacing, as reported.
    pub mode: Mode,
    /// Frame period, ns.
    pub period_ns: u64,
    /// Deadline budget after arrival, ns (≤ period).
    pub budget_ns: u64,
    /// Sleep this long in every [`INJECT_EVERY`]th tick (fault tests), ms.
    pub inject_delay_ms: u32,
    /// Rewrite this JSON file with the telemetry every second.
    pub stats_file: Option<PathBuf>,
    /// The map id frames must carry.
    pub map_id: u32,
    /// SCHED_FIFO priority of the RT thread (0: do not ask).
    pub rt_priority: i32,
    /// CPU to pin the RT thread to (`None`: the last one; pinning is skipped on one CPU).
    pub rt_cpu: Option<usize>,
    /// Lock memory.
    pub lock_memory: bool,
    /// Keep the CPUs out of deep idle states ([`os::hold_low_latency_idle`]).
    pub low_latency_idle: bool,
}

impl ServeConfig {
    /// Defaults: prefix `rsu`, lockstep, 100 ms period, 50 ms budget, priority 80.
    pub fn new(map_id: u32) -> ServeConfig {
        ServeConfig {
            prefix: DEFAULT_PREFIX.into(),
            mode: Mode::Lockstep,
            period_ns: 100_000_000,
            budget_ns: 50_000_000,
            inject_delay_ms: 0,
            stats_file: None,
            map_id,
            rt_priority: 80,
            rt_cpu: None,
            lock_memory: true,
            low_latency_idle: true,
        }
    }
}

/// A frame handed to the RT thread.
#[derive(Clone, Copy, Debug)]
pub struct RtJob {
    /// The frame.
    pub frame: BevFrame,
    /// Its deadline on the service clock, ns.
    pub deadline_ns: u64,
    /// The I/O thread's number for this job (+1 per job), echoed in the answer.
    pub job: u64,
}

/// The RT thread's answer to a job.
#[derive(Clone, Copy, Debug)]
pub struct RtAnswer {
    /// The command frame.
    pub cmd: CommandFrame,
    /// The tick finished after the deadline (the commands are then the fallback).
    pub late: bool,
    /// The job this answers.
    pub job: u64,
}

impl RtAnswer {
    /// An answer to nothing yet (a buffer to tick into).
    pub const EMPTY: RtAnswer = RtAnswer {
        cmd: CommandFrame::EMPTY,
        late: false,
        job: 0,
    };
}

/// What one RT tick did, for telemetry.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TickRecord {
    /// The frame's sequence number.
    pub seq: u64,
    /// Tick duration, ns.
    pub tick_ns: u64,
    /// CAVs the tick answered (commands or fallbacks).
    pub cavs: u8,
    /// The frame was refused (validation or map id).
    pub invalid_frame: bool,
    /// CAV reports refused.
    pub invalid_reports: u8,
    /// A policy failed.
    pub policy_error: bool,
    /// Safety overrides.
    pub overrides: u8,
    /// Unavoidable conflicts.
    pub unavoidable: u8,
    /// Lane-guard corrections.
    pub lane_corrections: u8,
    /// Junction clearings.
    pub clearings: u8,
    /// Finished after its deadline.
    pub late: bool,
    /// Slowed on purpose.
    pub injected: bool,
    /// RT-thread allocations and frees since the worker started.
    pub allocs: AllocCounts,
}

/// The RT thread's work: one tick per job.
pub struct RtWorker<G: JunctionGeometry, C: Clock> {
    controller: Controller<G>,
    clock: C,
    map_id: u32,
    inject: Duration,
    ticks: u64,
    alloc_base: AllocCounts,
}

impl<G: JunctionGeometry, C: Clock> RtWorker<G, C> {
    /// A worker for frames of map `map_id`, sleeping `inject_delay_ms` in every
    /// [`INJECT_EVERY`]th tick.
    pub fn new(controller: Controller<G>, clock: C, map_id: u32, inject_delay_ms: u32) -> Self {
        RtWorker {
            controller,
            clock,
            map_id,
            inject: Duration::from_millis(u64::from(inject_delay_ms)),
            ticks: 0,
            alloc_base: alloc_count::thread_counts(),
        }
    }

    /// Starts counting this thread's allocations from now.
    pub fn reset_alloc_base(&mut self) {
        self.alloc_base = alloc_count::thread_counts();
    }

    /// Runs `job` through the decision core into `scratch` without counting it (cache warm-up).
    fn warm(&mut self, job: &RtJob, scratch: &mut RtAnswer) {
        if job.frame.map_id == self.map_id {
            self.controller.process(&job.frame, &mut scratch.cmd);
        }
    }

    /// Answers one job into `answer`.
    pub fn tick(&mut self, job: &RtJob, answer: &mut RtAnswer) -> TickRecord {
        let t0 = self.clock.now_ns();
        self.ticks += 1;
        let injected = !self.inject.is_zero() && self.ticks.is_multiple_of(INJECT_EVERY);
        if injected {
            thread::sleep(self.inject);
        }
        let frame = &job.frame;
        let out = &mut answer.cmd;
        let mut rec = TickRecord {
            seq: frame.seq,
            injected,
            ..TickRecord::default()
        };
        if frame.map_id != self.map_id {
            out.seq = frame.seq;
            out.stamp_ns = frame.stamp_ns;
            out.cav_count = frame.cavs().len() as u32;
            out.flags = flags::INVALID_INPUT | flags::FALLBACK;
            for (c, r) in out.commands.iter_mut().zip(frame.cavs()) {
                *c = fallback(r.cav_id, flags::INVALID_INPUT);
            }
            rec.invalid_frame = true;
        } else {
            let s = self.controller.process(frame, out);
            rec.invalid_frame = s.frame_error.is_some();
            rec.invalid_reports = if s.frame_error.is_none() {
                out.commands()
                    .iter()
                    .filter(|c| c.flags & flags::INVALID_INPUT != 0)
                    .count() as u8
            } else {
                0
            };
            rec.policy_error = s.policy_error.is_some();
            rec.overrides = s.safety.overrides;
            rec.unavoidable = s.safety.unavoidable;
            rec.lane_corrections = s.safety.lane_corrections;
            rec.clearings = s.safety.clearings;
        }
        let t1 = self.clock.now_ns();
        rec.late = t1 > job.deadline_ns;
        if rec.late {
            for c in out.commands.iter_mut().take(out.cav_count as usize) {
                *c = fallback(c.cav_id, flags::DEADLINE_MISS);
            }
            out.flags |= flags::FALLBACK | flags::DEADLINE_MISS;
        }
        answer.late = rec.late;
        answer.job = job.job;
        rec.tick_ns = t1.saturating_sub(t0);
        rec.cavs = out.cav_count.min(u32::from(u8::MAX)) as u8;
        rec.allocs = alloc_count::thread_counts().since(self.alloc_base);
        rec
    }

    /// The RT loop: jobs in, answers and records out, until `stop`; unparks `wake` after each
    /// answer. Records that find their ring full are counted in `dropped`.
    ///
    /// With `warm_period` (realtime), the loop expects the next frame one period after the last
    /// and, [`WARM_LEAD`] before it is due, runs the last frame once more into a scratch answer:
    /// after 100 ms asleep the weights and buffers are out of the caches, and this puts them back
    /// before the frame that counts arrives (measured: the 10 Hz tick goes from ~130 µs to the
    /// lockstep ~30 µs). The warm-up tick is not an answer and not counted as a tick.
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        mut self,
        mut jobs: rtrb::Consumer<RtJob>,
        mut answers: rtrb::Producer<RtAnswer>,
        mut records: rtrb::Producer<TickRecord>,
        wake: Thread,
        stop: &std::sync::atomic::AtomicBool,
        dropped: &AtomicU64,
        warm_period: Option<Duration>,
    ) {
        let mut answer = RtAnswer::EMPTY;
        let mut scratch = answer;
        let mut last: Option<RtJob> = None;
        let mut warm_at: Option<u64> = None;
        self.reset_alloc_base();
        loop {
            match jobs.pop() {
                Ok(job) => {
                    let rec = self.tick(&job, &mut answer);
                    // The record first: once the answer is out, telemetry may count the frame,
                    // and its tick must already be in the ring.
                    if records.push(rec).is_err() {
                        dropped.fetch_add(1, Ordering::Relaxed);
                    }
                    if let Some(p) = warm_period {
                        let due = self.clock.now_ns() + p.as_nanos() as u64;
                        warm_at = Some(due.saturating_sub(WARM_LEAD.as_nanos() as u64));
                        last = Some(RtJob {
                            deadline_ns: u64::MAX,
                            ..job
                        });
                    }
                    // The I/O thread drains answers before it sends the next job, so this ring
                    // is never full; if it were, the I/O thread sends the fallback on time.
                    let _ = answers.push(answer);
                    wake.unpark();
                }
                Err(_) => {
                    if stop.load(Ordering::Acquire) {
                        return;
                    }
                    let now = self.clock.now_ns();
                    match (warm_at, &last) {
                        (Some(t), Some(job)) if now >= t => {
                            warm_at = None;
                            self.warm(job, &mut scratch);
                        }
                        (Some(t), _) => {
                            thread::park_timeout(Duration::from_nanos(t - now).min(MAX_PARK));
                        }
                        _ => thread::park_timeout(MAX_PARK),
                    }
                }
            }
        }
    }
}

/// What the I/O thread reports to the telemetry thread.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IoRecord {
    /// A frame was answered.
    Answered {
        /// Its sequence number.
        seq: u64,
        /// Frame taken → command published, ns.
        frame_to_command_ns: u64,
        /// Since the previous accepted frame, ns.
        interval_ns: Option<u64>,
        /// Answered by the deadline fallback.
        deadline_miss: bool,
        /// Published after the deadline.
        after_deadline: bool,
        /// The I/O thread lost the CPU for more than half a guard: it ran later than the
        /// fallback time by that much, or publishing took that long.
        io_stall: bool,
        /// CAV commands in the published frame.
        commands: u8,
        /// Fallback commands among them.
        fallbacks: u8,
        /// I/O-thread allocations since start-up.
        allocs: AllocCounts,
    },
    /// A frame was dropped.
    Dropped(Admission),
    /// Frames were missing before this one.
    Gap(u64),
    /// A new stream started.
    Resync,
    /// The input went stale, or a stale fallback frame was sent.
    Stale {
        /// The first report of its silence.
        first: bool,
        /// A fallback frame was sent.
        sent: bool,
        /// CAVs it went to.
        cavs: u8,
    },
    /// A late RT answer was dropped.
    LateDropped,
}

/// Folds records into a snapshot.
fn fold_tick(t: &mut Telemetry, r: &TickRecord) {
    let c = &mut t.counters;
    c.ticks += 1;
    c.invalid_frames += u64::from(r.invalid_frame);
    c.invalid_reports += u64::from(r.invalid_reports);
    c.policy_errors += u64::from(r.policy_error);
    c.safety_overrides += u64::from(r.overrides);
    c.safety_unavoidable += u64::from(r.unavoidable);
    c.safety_lane_corrections += u64::from(r.lane_corrections);
    c.safety_clearings += u64::from(r.clearings);
    c.injected_delays += u64::from(r.injected);
    c.rt_allocations = r.allocs.allocs;
    c.rt_frees = r.allocs.frees;
    // The tick's cost is what a CAV waits for: a frame without CAVs takes well under a
    // microsecond and would only pull the percentiles down (the demo printed "tick p50 0 µs").
    if r.cavs > 0 {
        t.tick.record(r.tick_ns);
    }
}

fn fold_io(t: &mut Telemetry, r: &IoRecord) {
    let c = &mut t.counters;
    match *r {
        IoRecord::Answered {
            seq,
            frame_to_command_ns,
            interval_ns,
            deadline_miss,
            after_deadline,
            io_stall,
            commands,
            fallbacks,
            allocs,
        } => {
            c.cav_commands += u64::from(commands);
            c.frames += 1;
            c.answers_after_deadline += u64::from(after_deadline);
            c.io_stalls += u64::from(io_stall);
            c.command_frames += 1;
            c.deadline_misses += u64::from(deadline_miss);
            c.fallbacks += u64::from(fallbacks);
            c.last_seq = seq;
            c.io_allocations = allocs.allocs;
            c.io_frees = allocs.frees;
            t.frame_to_command.record(frame_to_command_ns);
            if let Some(i) = interval_ns {
                t.interval.record(i);
            }
        }
        IoRecord::Dropped(Admission::Duplicate) => c.duplicates += 1,
        IoRecord::Dropped(_) => c.out_of_order += 1,
        IoRecord::Gap(n) => c.seq_gap_frames += n,
        IoRecord::Resync => c.resyncs += 1,
        IoRecord::Stale { first, sent, cavs } => {
            c.stale_events += u64::from(first);
            if sent {
                c.stale_frames += 1;
                c.command_frames += 1;
                c.fallbacks += u64::from(cavs);
                c.cav_commands += u64::from(cavs);
            }
        }
        IoRecord::LateDropped => c.late_answers_dropped += 1,
    }
}

/// The fallback answer to `frame`, flagged `why`.
pub fn fallback_frame(frame: &BevFrame, why: u32) -> CommandFrame {
    let mut out = CommandFrame::EMPTY;
    out.seq = frame.seq;
    out.stamp_ns = frame.stamp_ns;
    out.cav_count = frame.cavs().len() as u32;
    out.flags = flags::FALLBACK | why;
    for (c, r) in out.commands.iter_mut().zip(frame.cavs()) {
        *c = fallback(r.cav_id, why);
    }
    out
}

struct Io {
    subscriber: Subscriber<Ipc, BevFrame, ()>,
    listener: Listener<Ipc>,
    publisher: Publisher<Ipc, CommandFrame, ()>,
    notifier: Notifier<Ipc>,
}

impl Io {
    fn publish(&self, cmd: &CommandFrame) {
        let sent = self
            .publisher
            .loan_uninit()
            .map(|s| s.write_payload(*cmd))
            .map(|s| s.send());
        if !matches!(sent, Ok(Ok(_))) {
            eprintln!(
                "rsu: warning: could not publish the command frame {}",
                cmd.seq
            );
        }
        let _ = self.notifier.notify();
    }
}

fn warn(what: &str, e: String) {
    eprintln!("rsu: warning: {what} not permitted ({e}); running without it");
}

/// Runs the service until SIGINT or SIGTERM ([`os::stop_requested`]); returns the final
/// telemetry. `controller` is the decision core (map and role policies).
pub fn serve<G>(cfg: &ServeConfig, controller: Controller<G>) -> Result<Telemetry, ServeError>
where
    G: JunctionGeometry + Send + 'static,
{
    let names = Names::new(&cfg.prefix)?;
    let mut monitor = DeadlineMonitor::new(cfg.period_ns, cfg.budget_ns).map_err(|e| {
        ServeError::Setting(format!(
            "{e} (period {} ns, budget {} ns)",
            cfg.period_ns, cfg.budget_ns
        ))
    })?;
    if let Err(e) = os::install_signal_handlers() {
        warn("signal handling", e);
    }
    let clock = Arc::new(MonotonicClock::new());
    let node = node()?;
    let ports = Ports::open(&node, &names)?;
    let io = Io {
        subscriber: subscriber(&ports.bev, "BEV subscriber")?,
        listener: listener(&ports.bev_wake, "BEV listener")?,
        publisher: publisher(&ports.cmd, "command publisher")?,
        notifier: notifier(&ports.cmd_wake, "command notifier")?,
    };
    let (mut jobs_tx, jobs_rx) = rtrb::RingBuffer::<RtJob>::new(RING);
    let (answers_tx, mut answers_rx) = rtrb::RingBuffer::<RtAnswer>::new(RING);
    let (ticks_tx, ticks_rx) = rtrb::RingBuffer::<TickRecord>::new(EVENT_RING);
    let (mut io_tx, io_rx) = rtrb::RingBuffer::<IoRecord>::new(EVENT_RING);
    let stop_rt = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stop_tel = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let dropped = Arc::new(AtomicU64::new(0));
    // Before any thread starts, so every mapping they make is locked too.
    if cfg.lock_memory {
        if let Err(e) = os::lock_memory() {
            warn("memory locking", e);
        }
    }

    let mut base = Telemetry::EMPTY;
    base.period_ns = cfg.period_ns;
    base.budget_ns = cfg.budget_ns;
    base.mode = u32::from(cfg.mode == Mode::Realtime);
    base.safety = u32::from(controller.safety().enabled);
    base.alloc_counted = u32::from(alloc_count::is_installed());

    // Telemetry thread, with its own node; it signals readiness once it publishes.
    let tel = {
        let (stop, dropped, names) = (Arc::clone(&stop_tel), Arc::clone(&dropped), names.clone());
        let stats = cfg.stats_file.clone();
        let clock = Arc::clone(&clock);
        thread::Builder::new()
            .name("rsu-telemetry".into())
            .spawn(move || {
                telemetry_loop(
                    &names, base, ticks_rx, io_rx, &stop, &dropped, stats, &clock,
                )
            })
            .map_err(|e| ServeError::Thread(e.to_string()))?
    };

    let _idle = if cfg.low_latency_idle {
        os::hold_low_latency_idle()
            .map_err(|e| warn("holding the CPUs out of deep idle", e))
            .ok()
    } else {
        None
    };
    let warm = (cfg.mode == Mode::Realtime).then(|| Duration::from_nanos(cfg.period_ns));
    let io_thread = thread::current();
    let rt = {
        let (stop, dropped) = (Arc::clone(&stop_rt), Arc::clone(&dropped));
        let worker = RtWorker::new(
            controller,
            Arc::clone(&clock),
            cfg.map_id,
            cfg.inject_delay_ms,
        );
        let (prio, cpu) = (cfg.rt_priority, cfg.rt_cpu);
        thread::Builder::new()
            .name("rsu-rt".into())
            .spawn(move || {
                if let Some(cpu) = cpu.or_else(os::rt_cpu) {
                    if let Err(e) = os::pin_current_thread(cpu) {
                        warn("pinning the RT thread", e);
                    }
                }
                if prio > 0 {
                    if let Err(e) = os::set_realtime_priority(prio) {
                        warn("real-time priority", e);
                    }
                }
                worker.run(
                    jobs_rx, answers_tx, ticks_tx, io_thread, &stop, &dropped, warm,
                );
            })
            .map_err(|e| ServeError::Thread(e.to_string()))?
    };
    let rt_thread = rt.thread().clone();
    // The I/O thread sends the deadline fallbacks, so it runs at real-time priority too (just
    // below the RT thread); set after the other threads are spawned, which must not inherit it.
    if cfg.rt_priority > 1 {
        if let Err(e) = os::set_realtime_priority(cfg.rt_priority - 1) {
            warn("real-time priority for the I/O thread", e);
        }
    }

    let mut push_io = |r: IoRecord| {
        if io_tx.push(r).is_err() {
            dropped.fetch_add(1, Ordering::Relaxed);
        }
    };
    let mut known: heapless::Vec<u32, MAX_CAVS> = heapless::Vec::new();
    let mut last = BevFrame::EMPTY;
    let mut job = 0u64;
    let io_base = alloc_count::thread_counts();
    while !os::stop_requested() {
        let now = clock.now_ns();
        let wake_at = monitor
            .next_stale_check_ns()
            .unwrap_or(u64::MAX)
            .min(now + TELEMETRY_PERIOD.as_nanos() as u64);
        let _ = io
            .listener
            .timed_wait(|_| {}, Duration::from_nanos(wake_at.saturating_sub(now)));
        while let Ok(Some(sample)) = io.subscriber.receive() {
            let frame: BevFrame = *sample;
            drop(sample);
            // A frame's deadline counts from when it is taken. A client that waits for each
            // answer (lockstep) or sends one frame per period with budget ≤ period (realtime)
            // never has a frame queued behind another; one that sends faster has its frames
            // wait in iceoryx2's queue (8 deep), uncounted. (Timing from the wake-up instead
            // made frames that arrived during the previous answer's wait look late.)
            let v = monitor.on_frame(frame.seq, frame.cavs().len(), clock.now_ns());
            match v.admission {
                Admission::Duplicate | Admission::OutOfOrder => {
                    push_io(IoRecord::Dropped(v.admission));
                    continue;
                }
                Admission::Resync => push_io(IoRecord::Resync),
                Admission::Fresh { missed } if missed > 0 => push_io(IoRecord::Gap(missed)),
                Admission::Fresh { .. } => {}
            }
            known.clear();
            for r in frame.cavs() {
                let _ = known.push(r.cav_id);
            }
            last = frame;
            job += 1;
            let queued = jobs_tx
                .push(RtJob {
                    frame,
                    deadline_ns: v.deadline_ns,
                    job,
                })
                .is_ok();
            rt_thread.unpark();
            let mut miss = !queued;
            let cmd = loop {
                if !queued {
                    break fallback_frame(&frame, flags::DEADLINE_MISS);
                }
                match answers_rx.pop() {
                    Ok(a) if a.job == job => {
                        miss = a.late;
                        break a.cmd;
                    }
                    Ok(_) => push_io(IoRecord::LateDropped),
                    Err(_) => {
                        let now = clock.now_ns();
                        if now >= v.fallback_at_ns {
                            miss = true;
                            break fallback_frame(&frame, flags::DEADLINE_MISS);
                        }
                        if now < v.arrival_ns + ANSWER_SPIN_NS {
                            // A tick takes tens of µs: spinning briefly saves a wake-up.
                            core::hint::spin_loop();
                            continue;
                        }
                        thread::park_timeout(Duration::from_nanos(v.fallback_at_ns - now));
                    }
                }
            };
            let decided = clock.now_ns();
            io.publish(&cmd);
            let published = clock.now_ns();
            let fallbacks = cmd
                .commands()
                .iter()
                .filter(|c| c.flags & flags::FALLBACK != 0)
                .count() as u8;
            push_io(IoRecord::Answered {
                seq: frame.seq,
                frame_to_command_ns: published.saturating_sub(v.arrival_ns),
                interval_ns: v.interval_ns,
                deadline_miss: miss,
                after_deadline: published > v.deadline_ns,
                io_stall: decided > v.fallback_at_ns + monitor.guard_ns() / 2
                    || published - decided > monitor.guard_ns() / 2,
                commands: cmd.commands().len() as u8,
                fallbacks,
                allocs: alloc_count::thread_counts().since(io_base),
            });
        }
        // Late answers of frames already answered by the fallback.
        while answers_rx.pop().is_ok() {
            push_io(IoRecord::LateDropped);
        }
        while let Some(a) = monitor.poll_stale(clock.now_ns()) {
            if !a.send {
                push_io(IoRecord::Stale {
                    first: a.first,
                    sent: false,
                    cavs: 0,
                });
                continue;
            }
            let mut cmd = CommandFrame::EMPTY;
            cmd.seq = last.seq;
            cmd.stamp_ns = last.stamp_ns;
            cmd.flags = flags::STALE_INPUT | flags::FALLBACK;
            cmd.cav_count = known.len() as u32;
            for (c, &id) in cmd.commands.iter_mut().zip(&known) {
                *c = fallback(id, flags::STALE_INPUT);
            }
            io.publish(&cmd);
            push_io(IoRecord::Stale {
                first: a.first,
                sent: true,
                cavs: known.len() as u8,
            });
            if a.forget {
                known.clear();
            }
        }
    }
    // RT first, so its last records are in the rings; then whatever it answered late; then
    // telemetry, which folds everything before it returns the final snapshot.
    stop_rt.store(true, Ordering::Release);
    rt_thread.unpark();
    let _ = rt.join();
    while answers_rx.pop().is_ok() {
        push_io(IoRecord::LateDropped);
    }
    stop_tel.store(true, Ordering::Release);
    let tel = tel
        .join()
        .map_err(|_| ServeError::Thread("telemetry thread panicked".into()))?;
    Ok(tel)
}

#[allow(clippy::too_many_arguments)]
fn telemetry_loop(
    names: &Names,
    mut t: Telemetry,
    mut ticks: rtrb::Consumer<TickRecord>,
    mut io: rtrb::Consumer<IoRecord>,
    stop: &std::sync::atomic::AtomicBool,
    dropped: &AtomicU64,
    stats_file: Option<PathBuf>,
    clock: &MonotonicClock,
) -> Telemetry {
    let publisher = node()
        .and_then(|n| {
            let p = publisher(&telemetry_service(&n, names)?, "telemetry publisher")?;
            Ok((n, p))
        })
        .map_err(|e| eprintln!("rsu: warning: telemetry is not published ({e})"))
        .ok();
    let mut last_file = Instant::now();
    loop {
        let stopping = stop.load(Ordering::Acquire);
        // I/O records first: an answered frame's tick record was pushed before its answer, so
        // every tick of the frames counted here is in the ring by now.
        while let Ok(r) = io.pop() {
            fold_io(&mut t, &r);
        }
        while let Ok(r) = ticks.pop() {
            fold_tick(&mut t, &r);
        }
        t.counters.telemetry_dropped = dropped.load(Ordering::Relaxed);
        t.uptime_ns = clock.now_ns();
        t.snapshot += 1;
        if let Some((_, p)) = &publisher {
            if let Ok(s) = p.loan_uninit() {
                let _ = s.write_payload(t).send();
            }
        }
        if os::take_dump_request() {
            println!("{}", json_line(&t));
        }
        if let Some(path) = &stats_file {
            if stopping || last_file.elapsed() >= Duration::from_secs(1) {
                write_stats(path, &t);
                last_file = Instant::now();
            }
        }
        if stopping {
            return t;
        }
        thread::sleep(TELEMETRY_PERIOD);
    }
}

/// The telemetry as one JSON line.
pub fn json_line(t: &Telemetry) -> String {
    serde_json::to_string(&t.to_json()).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"))
}

fn write_stats(path: &std::path::Path, t: &Telemetry) {
    let tmp = path.with_extension("tmp");
    let text = serde_json::to_string_pretty(&t.to_json()).unwrap_or_default();
    if std::fs::write(&tmp, text)
        .and_then(|_| std::fs::rename(&tmp, path))
        .is_err()
    {
        eprintln!(
            "rsu: warning: could not write the stats file {}",
            path.display()
        );
    }
}

/// The other end of the service: publishes frames, receives commands and telemetry.
pub struct RsuClient {
    _node: Node<Ipc>,
    publisher: Publisher<Ipc, BevFrame, ()>,
    notifier: Notifier<Ipc>,
    subscriber: Subscriber<Ipc, CommandFrame, ()>,
    listener: Listener<Ipc>,
    telemetry: Subscriber<Ipc, Telemetry, ()>,
    latest: Option<Telemetry>,
    /// Bit k: frame `answered_top - k` has had its answer (for telling duplicates apart).
    answered: u64,
    answered_top: u64,
}

/// What came back for one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reply {
    /// The answer with the frame's sequence number, if it came in time.
    pub cmd: Option<CommandFrame>,
    /// Stale-input fallback frames that arrived meanwhile.
    pub stale: u32,
    /// Other command frames that arrived meanwhile (answers to other frames).
    pub other: u32,
    /// Answers to frames that had already been answered (should be 0).
    pub duplicates: u32,
}

impl RsuClient {
    /// Connects to the services under `prefix` (they are created if the RSU is not up yet).
    pub fn connect(prefix: &str) -> Result<RsuClient, ServeError> {
        let names = Names::new(prefix)?;
        let node = node()?;
        let ports = Ports::open(&node, &names)?;
        let telemetry = subscriber(&telemetry_service(&node, &names)?, "telemetry subscriber")?;
        Ok(RsuClient {
            publisher: publisher(&ports.bev, "BEV publisher")?,
            notifier: notifier(&ports.bev_wake, "BEV notifier")?,
            subscriber: subscriber(&ports.cmd, "command subscriber")?,
            listener: listener(&ports.cmd_wake, "command listener")?,
            telemetry,
            _node: node,
            latest: None,
            answered: 0,
            answered_top: 0,
        })
    }

    /// Publishes a frame and wakes the RSU.
    pub fn send(&self, frame: &BevFrame) -> Result<(), ServeError> {
        self.publisher
            .loan_uninit()
            .map_err(ipc("loan a BEV sample"))?
            .write_payload(*frame)
            .send()
            .map_err(ipc("send a BEV frame"))?;
        self.notifier.notify().map_err(ipc("notify"))?;
        Ok(())
    }

    /// Collects command frames until the answer to `seq` is there or `timeout` has passed
    /// (event-driven). Zero timeout: only what has already arrived.
    pub fn wait_reply(&mut self, seq: u64, timeout: Duration) -> Reply {
        let end = Instant::now() + timeout;
        let mut reply = Reply {
            cmd: None,
            stale: 0,
            other: 0,
            duplicates: 0,
        };
        if seq > self.answered_top {
            let shift = seq - self.answered_top;
            self.answered = if shift >= 64 {
                0
            } else {
                self.answered << shift
            };
            self.answered_top = seq;
        }
        loop {
            while let Ok(Some(s)) = self.subscriber.receive() {
                let c: CommandFrame = *s;
                if c.flags & flags::STALE_INPUT != 0 {
                    reply.stale += 1;
                    continue;
                }
                let k = self.answered_top.wrapping_sub(c.seq);
                let bit = if k < 64 { 1u64 << k } else { 0 };
                if bit != 0 && self.answered & bit != 0 {
                    reply.duplicates += 1;
                    continue;
                }
                self.answered |= bit;
                if c.seq == seq {
                    reply.cmd = Some(c);
                } else {
                    reply.other += 1;
                }
            }
            let now = Instant::now();
            if reply.cmd.is_some() || now >= end {
                return reply;
            }
            let _ = self.listener.timed_wait(|_| {}, end - now);
        }
    }

    /// The newest telemetry snapshot received so far.
    pub fn telemetry(&mut self) -> Option<Telemetry> {
        while let Ok(Some(s)) = self.telemetry.receive() {
            self.latest = Some(*s);
        }
        self.latest
    }

    /// Waits up to `timeout` for a snapshot that satisfies `ok`.
    pub fn wait_telemetry(
        &mut self,
        timeout: Duration,
        ok: impl Fn(&Telemetry) -> bool,
    ) -> Option<Telemetry> {
        let end = Instant::now() + timeout;
        loop {
            if let Some(t) = self.telemetry().filter(|t| ok(t)) {
                return Some(t);
            }
            if Instant::now() >= end {
                return None;
            }
            thread::sleep(Duration::from_millis(5));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::deadline::FakeClock;
    use crate::policy::{random_weights, Architecture, Policy};
    use crate::synthetic;
    use weights::Role;

    fn worker(clock: &FakeClock, inject: u32) -> RtWorker<crate::geometry::RouteMap, &FakeClock> {
        let arch = Architecture::default();
        let p = Role::ALL.map(|r| Policy::new(&random_weights(r, 1, &arch)).unwrap());
        let c = Controller::new(synthetic::cross_map(), p).unwrap();
        RtWorker::new(c, clock, 1, inject)
    }

    #[test]
    fn a_tick_past_its_deadline_answers_with_the_flagged_fallback() {
        let clock = FakeClock::at(1_000);
        let mut w = worker(&clock, 0);
        let frame = synthetic::busy_frame(3, 3, 30, w.controller.map());
        let mut a = RtAnswer::EMPTY;
        let r = w.tick(
            &RtJob {
                frame,
                deadline_ns: 2_000,
                job: 1,
            },
            &mut a,
        );
        assert!(!r.late && !a.late);
        assert_eq!(a.cmd.seq, frame.seq);
        // The fake clock is past the deadline when the tick ends.
        clock.set(5_000);
        let r = w.tick(
            &RtJob {
                frame,
                deadline_ns: 2_000,
                job: 1,
            },
            &mut a,
        );
        assert!(r.late && a.late);
        assert!(a
            .cmd
            .commands()
            .iter()
            .all(|c| c.flags == flags::FALLBACK | flags::DEADLINE_MISS && c.accel < 0.0));
        assert_eq!(a.cmd.cav_count, 3);
    }

    #[test]
    fn a_frame_of_another_map_is_refused_for_every_cav() {
        let clock = FakeClock::at(0);
        let mut w = worker(&clock, 0);
        let mut frame = synthetic::busy_frame(3, 2, 30, w.controller.map());
        frame.map_id = 999;
        let mut a = RtAnswer::EMPTY;
        let r = w.tick(
            &RtJob {
                frame,
                deadline_ns: u64::MAX,
                job: 1,
            },
            &mut a,
        );
        assert!(r.invalid_frame);
        assert_eq!(a.cmd.cav_count, 2);
        assert!(a
            .cmd
            .commands()
            .iter()
            .all(|c| c.flags == flags::FALLBACK | flags::INVALID_INPUT));
    }

    #[test]
    fn records_fold_into_the_counters() {
        let mut t = Telemetry::EMPTY;
        fold_tick(
            &mut t,
            &TickRecord {
                seq: 3,
                tick_ns: 400,
                ..TickRecord::default()
            },
        );
        fold_tick(
            &mut t,
            &TickRecord {
                seq: 4,
                tick_ns: 30_000,
                cavs: 3,
                overrides: 1,
                invalid_reports: 2,
                injected: true,
                ..TickRecord::default()
            },
        );
        for r in [
            IoRecord::Answered {
                seq: 4,
                frame_to_command_ns: 40_000,
                interval_ns: Some(100_000_000),
                deadline_miss: true,
                after_deadline: false,
                io_stall: false,
                commands: 3,
                fallbacks: 3,
                allocs: AllocCounts {
                    allocs: 5,
                    frees: 5,
                },
            },
            IoRecord::Dropped(Admission::Duplicate),
            IoRecord::Dropped(Admission::OutOfOrder),
            IoRecord::Gap(3),
            IoRecord::Resync,
            IoRecord::Stale {
                first: true,
                sent: true,
                cavs: 2,
            },
            IoRecord::Stale {
                first: false,
                sent: true,
                cavs: 2,
            },
            IoRecord::Stale {
                first: true,
                sent: false,
                cavs: 0,
            },
            IoRecord::LateDropped,
        ] {
            fold_io(&mut t, &r);
        }
        let c = t.counters;
        assert_eq!(
            (c.ticks, c.frames, c.command_frames, c.last_seq),
            (2, 1, 3, 4)
        );
        assert_eq!(
            (c.deadline_misses, c.fallbacks, c.safety_overrides),
            (1, 7, 1)
        );
        assert_eq!(
            (c.duplicates, c.out_of_order, c.seq_gap_frames, c.resyncs),
            (1, 1, 3, 1)
        );
        assert_eq!(
            (c.stale_frames, c.stale_events, c.late_answers_dropped),
            (2, 2, 1)
        );
        assert_eq!(
            (c.invalid_reports, c.injected_delays, c.io_allocations),
            (2, 1, 5)
        );
        // Only the tick that served CAVs is in the histogram; both are counted.
        assert_eq!(t.tick.count, 1);
        assert_eq!(t.tick.quantile_ns(0.5).map(|v| v >= 29_000), Some(true));
        assert_eq!(t.interval.count, 1);
    }

    #[test]
    fn bad_prefixes_are_refused() {
        assert!(Names::new("rsu").is_ok());
        assert!(Names::new("test/sil-3_a.b").is_ok());
        for bad in ["", "has space", "ü", &"x".repeat(65)] {
            assert!(
                matches!(Names::new(bad), Err(ServeError::Setting(_))),
                "{bad}"
            );
        }
    }
}
