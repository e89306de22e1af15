//! The RSU runtime as a controller: in-process ([`InProcess`], `--controller policy`) or as a
//! separate `rsu serve` process over iceoryx2 ([`SilLink`], `hil-sim sil`).
//!
//! Both answer the BEV frame of each step ([`Controller::bev_frame`]) with the runtime's own
//! decision core (observation builder, role policies, safety filter); the episode runner sends
//! the commands through the V2I downlink. A CAV without a command this step (no answer came in
//! time) gets nothing: it keeps its newest command and its watchdog brakes after
//! `v2i.watchdog_ms`.
//!
//! SIL protocol, per step: the frame gets the next sequence number of this client's stream
//! (continuing from the service's `last_seq`, so a new client never looks like a replay) and is
//! published; in lockstep the client waits for the answer with that number up to
//! [`SilOptions::answer_timeout`]; in realtime it first waits for the next period boundary of the
//! wall clock. After [`UNREACHABLE_AFTER`] unanswered frames in a row it stops waiting (the
//! runtime is down) and only picks up answers that have arrived — every [`PROBE_EVERY`]th frame
//! still waits the full time — until one comes again. At the end
//! of each episode it sends a frame without CAVs, so the service forgets them.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use runtime::controller::Controller as Core;
use runtime::geometry::RouteMap;
use runtime::safety::SafetyConfig;
use runtime::service::RsuClient;
use runtime::telemetry::{Histogram, Mode, Telemetry};
use runtime::wire::{flags, BevFrame, CommandFrame};

use crate::controllers::{CavInput, Controller, Placement, Sensing};
use crate::map::Map;
use crate::world::MovementInfo;

/// Unanswered frames in a row after which the SIL client stops waiting for answers.
pub const UNREACHABLE_AFTER: u32 = 3;
/// While unreachable, one frame in this many waits the full answer timeout again.
pub const PROBE_EVERY: u32 = 10;

/// Writes the commands of `answer` for `cavs` into `out` (NaN: no command for that CAV).
fn commands_into(answer: Option<&CommandFrame>, cavs: &[CavInput<'_>], out: &mut [[f64; 2]]) {
    for (c, o) in cavs.iter().zip(out.iter_mut()) {
        *o = answer
            .and_then(|a| a.commands().iter().find(|m| m.cav_id == c.index as u32))
            .map_or([f64::NAN; 2], |m| {
                [f64::from(m.accel), f64::from(m.steer_rate)]
            });
    }
}

/// The runtime's decision core in this process (`--controller policy`).
pub struct InProcess {
    core: Core<RouteMap>,
    answer: CommandFrame,
    fresh: bool,
    stats: Option<Arc<FilterStats>>,
}

/// What the safety filter did over a run, summed over every [`InProcess`] sharing it (threads
/// included): CAV commands the core answered, replaced by braking, whose steering the lane guard
/// replaced, raised to clear the junction, and left alone with a conflict braking could
/// neither avoid nor put off.
#[derive(Debug, Default)]
pub struct FilterStats {
    /// CAV commands answered.
    pub commands: AtomicU64,
    /// Commands replaced by braking.
    pub brake_overrides: AtomicU64,
    /// Commands whose steering rate the lane guard replaced.
    pub lane_corrections: AtomicU64,
    /// Commands raised to clear the junction.
    pub clearings: AtomicU64,
    /// Commands left alone with a conflict that braking could neither avoid nor put off.
    pub unavoidable: AtomicU64,
}

impl FilterStats {
    /// The counts as JSON, with the shares of commands.
    pub fn to_json(&self) -> serde_json::Value {
        let n = self.commands.load(Ordering::Relaxed);
        let share = |c: &AtomicU64| c.load(Ordering::Relaxed) as f64 / n.max(1) as f64;
        serde_json::json!({
            "commands": n,
            "brake_overrides": self.brake_overrides.load(Ordering::Relaxed),
            "lane_corrections": self.lane_corrections.load(Ordering::Relaxed),
            "clearings": self.clearings.load(Ordering::Relaxed),
            "unavoidable": self.unavoidable.load(Ordering::Relaxed),
            "brake_override_share": share(&self.brake_overrides),
            "lane_correction_share": share(&self.lane_corrections),
        })
    }
}

impl InProcess {
    /// The core for `map` with role policies from `dir` (`left/straight/right.rsuw`).
    pub fn load(map: &Map, dir: &Path, safety: bool) -> anyhow::Result<InProcess> {
        let policies = runtime::policy::load_dir(dir)
            .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
        InProcess::with_policies(map, policies, safety)
    }

    /// The core for `map` with role policies from weight files in memory (left, straight,
    /// right), as a trainer has them.
    pub fn from_files(
        map: &Map,
        files: &[weights::WeightFile; 3],
        safety: bool,
    ) -> anyhow::Result<InProcess> {
        let policies = runtime::policy::from_files(files).map_err(|e| anyhow::anyhow!("{e}"))?;
        InProcess::with_policies(map, policies, safety)
    }

    /// The same core, adding what its safety filter does to `stats`.
    pub fn with_stats(mut self, stats: Arc<FilterStats>) -> InProcess {
        self.stats = Some(stats);
        self
    }

    /// The commands answering the newest frame given to [`Controller::bev_frame`] (flags
    /// included, so a caller can see what the safety filter replaced).
    pub fn answer(&self) -> &CommandFrame {
        &self.answer
    }

    fn with_policies(
        map: &Map,
        policies: [runtime::policy::Policy; 3],
        safety: bool,
    ) -> anyhow::Result<InProcess> {
        let core = Core::new(map.route_map()?, policies)
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .with_safety(SafetyConfig {
                enabled: safety,
                ..SafetyConfig::default()
            })
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(InProcess {
            core,
            answer: CommandFrame::EMPTY,
            fresh: false,
            stats: None,
        })
    }
}

impl Controller for InProcess {
    fn name(&self) -> &'static str {
        "policy"
    }
    fn placement(&self) -> Placement {
        Placement::Rsu
    }
    fn sensing(&self) -> Sensing {
        Sensing::Bev
    }
    fn reset(&mut self, _map: &Map) {
        self.fresh = false;
    }
    fn reads_objects(&self) -> bool {
        false
    }
    fn bev_frame(&mut self, frame: &BevFrame) {
        let summary = self.core.process(frame, &mut self.answer);
        if let Some(s) = &self.stats {
            let add = |c: &AtomicU64, n: u8| {
                c.fetch_add(u64::from(n), Ordering::Relaxed);
            };
            s.commands
                .fetch_add(u64::from(self.answer.cav_count), Ordering::Relaxed);
            add(&s.brake_overrides, summary.safety.overrides);
            add(&s.lane_corrections, summary.safety.lane_corrections);
            add(&s.clearings, summary.safety.clearings);
            add(&s.unavoidable, summary.safety.unavoidable);
        }
        self.fresh = true;
    }
    fn act(
        &mut self,
        _t: f64,
        _map: &Map,
        _info: &[MovementInfo],
        cavs: &[CavInput<'_>],
        out: &mut [[f64; 2]],
    ) {
        commands_into(self.fresh.then_some(&self.answer), cavs, out);
        self.fresh = false;
    }
}

/// How the SIL client talks to the service.
#[derive(Clone, Debug)]
pub struct SilOptions {
    /// Service-name prefix.
    pub prefix: String,
    /// Lockstep or realtime.
    pub mode: Mode,
    /// Frame period (realtime pacing).
    pub period: Duration,
    /// How long to wait for each answer.
    pub answer_timeout: Duration,
}

/// What the SIL client saw of the answers.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct SilStats {
    /// Frames published.
    pub frames_sent: u64,
    /// Frames answered with their own sequence number within the timeout.
    pub answered: u64,
    /// Frames not answered within the timeout.
    pub unanswered: u64,
    /// Extra answers with a sequence number already answered (should be 0).
    pub duplicate_answers: u64,
    /// Answers with another frame's number (late answers to earlier frames).
    pub other_answers: u64,
    /// Stale-input fallback frames received.
    pub stale_answers: u64,
    /// Answers flagged as deadline misses.
    pub deadline_flagged_answers: u64,
    /// CAV commands received that were fallbacks.
    pub fallback_commands: u64,
    /// CAV commands received with a safety override.
    pub safety_override_commands: u64,
    /// Frames sent while the runtime counted as unreachable.
    pub unreachable_frames: u64,
    /// Frames that could not be published.
    pub send_errors: u64,
    /// Frame published → answer received, measured here, ns.
    #[serde(skip)]
    pub round_trip: Histogram,
}

/// The runtime in another process, over iceoryx2 (`hil-sim sil`).
pub struct SilLink {
    client: RsuClient,
    opts: SilOptions,
    seq: u64,
    start: Telemetry,
    answer: Option<CommandFrame>,
    misses_in_row: u32,
    next_tick: Option<Instant>,
    map_id: u32,
    stamp_ns: u64,
    /// What the client saw.
    pub stats: SilStats,
}

impl SilLink {
    /// Connects to a running service and waits up to `wait` for its first telemetry snapshot
    /// (the sign that it is up).
    pub fn connect(opts: SilOptions, wait: Duration) -> anyhow::Result<SilLink> {
        let mut client = RsuClient::connect(&opts.prefix)?;
        let start = client.wait_telemetry(wait, |_| true).ok_or_else(|| {
            anyhow::anyhow!(
                "no RSU answered on {}/telemetry within {:.0} s (is `rsu serve --service {}` running?)",
                opts.prefix,
                wait.as_secs_f64(),
                opts.prefix
            )
        })?;
        Ok(SilLink {
            client,
            seq: start.counters.last_seq,
            start,
            opts,
            answer: None,
            misses_in_row: 0,
            next_tick: None,
            map_id: 0,
            stamp_ns: 0,
            stats: SilStats::default(),
        })
    }

    fn exchange(&mut self, frame: &BevFrame) -> Option<CommandFrame> {
        if self.opts.mode == Mode::Realtime {
            let now = Instant::now();
            let tick = match self.next_tick {
                Some(t) if t > now => {
                    std::thread::sleep(t - now);
                    t
                }
                Some(t) if now - t < self.opts.period => t,
                _ => now,
            };
            self.next_tick = Some(tick + self.opts.period);
        }
        self.seq += 1;
        let mut f = *frame;
        f.seq = self.seq;
        let t0 = Instant::now();
        self.stats.frames_sent += 1;
        if self.client.send(&f).is_err() {
            self.stats.send_errors += 1;
        }
        let unreachable = self.misses_in_row >= UNREACHABLE_AFTER;
        self.stats.unreachable_frames += u64::from(unreachable);
        // While unreachable, every PROBE_EVERY-th frame still waits the full time, so a runtime
        // that comes back is noticed even if its answers are slower than the next frame.
        let probe = self.misses_in_row.is_multiple_of(PROBE_EVERY);
        let timeout = if unreachable && !probe {
            Duration::ZERO
        } else {
            self.opts.answer_timeout
        };
        let r = self.client.wait_reply(self.seq, timeout);
        let s = &mut self.stats;
        s.stale_answers += u64::from(r.stale);
        s.other_answers += u64::from(r.other);
        s.duplicate_answers += u64::from(r.duplicates);
        match r.cmd {
            Some(c) => {
                s.answered += 1;
                s.round_trip.record(t0.elapsed().as_nanos() as u64);
                s.deadline_flagged_answers += u64::from(c.flags & flags::DEADLINE_MISS != 0);
                for m in c.commands() {
                    s.fallback_commands += u64::from(m.flags & flags::FALLBACK != 0);
                    s.safety_override_commands += u64::from(m.flags & flags::SAFETY_OVERRIDE != 0);
                }
                self.misses_in_row = 0;
            }
            None => {
                s.unanswered += 1;
                // A late answer to an earlier frame also shows the runtime is there.
                self.misses_in_row = if r.other > 0 {
                    0
                } else {
                    self.misses_in_row + 1
                };
            }
        }
        r.cmd
    }

    /// Waits up to `wait` for the service's telemetry to cover every frame sent, and returns
    /// what it measured since this client connected (`None` if it did not come).
    pub fn telemetry(&mut self, wait: Duration) -> Option<Telemetry> {
        let seq = self.seq;
        let t = self
            .client
            .wait_telemetry(wait, |t| t.counters.last_seq >= seq)
            .or_else(|| self.client.telemetry())?;
        Some(t.since(&self.start))
    }
}

impl Controller for SilLink {
    fn name(&self) -> &'static str {
        "sil"
    }
    fn placement(&self) -> Placement {
        Placement::Rsu
    }
    fn sensing(&self) -> Sensing {
        Sensing::Bev
    }
    fn reset(&mut self, _map: &Map) {
        self.answer = None;
    }
    fn reads_objects(&self) -> bool {
        false
    }
    fn bev_frame(&mut self, frame: &BevFrame) {
        self.map_id = frame.map_id;
        self.stamp_ns = frame.stamp_ns;
        self.answer = self.exchange(frame);
    }
    fn end_episode(&mut self) {
        // A frame of the same map without CAVs: the service forgets them.
        let mut empty = BevFrame::EMPTY;
        empty.map_id = self.map_id;
        empty.stamp_ns = self.stamp_ns;
        self.exchange(&empty);
        self.answer = None;
    }
    fn act(
        &mut self,
        _t: f64,
        _map: &Map,
        _info: &[MovementInfo],
        cavs: &[CavInput<'_>],
        out: &mut [[f64; 2]],
    ) {
        commands_into(self.answer.as_ref(), cavs, out);
        self.answer = None;
    }
}

/// An `rsu serve` child process.
pub struct SpawnedRsu {
    child: Child,
}

/// Where the `rsu` binary is: `explicit`, else `$RSU_BIN`, else next to this executable.
pub fn find_rsu(explicit: Option<&Path>) -> anyhow::Result<PathBuf> {
    if let Some(p) = explicit {
        return Ok(p.to_path_buf());
    }
    if let Some(p) = std::env::var_os("RSU_BIN") {
        return Ok(PathBuf::from(p));
    }
    let exe = std::env::current_exe()?;
    let dir = exe
        .parent()
        .ok_or_else(|| anyhow::anyhow!("no directory for {}", exe.display()))?;
    // Test binaries live one level down, in deps/.
    for d in [dir, dir.parent().unwrap_or(dir)] {
        let p = d.join(format!("rsu{}", std::env::consts::EXE_SUFFIX));
        if p.is_file() {
            return Ok(p);
        }
    }
    anyhow::bail!(
        "the rsu binary is not next to {} — build it (`cargo build --release -p runtime`), or pass --rsu PATH",
        exe.display()
    )
}

impl SpawnedRsu {
    /// Starts `rsu serve` with these arguments (stdout is kept for its final telemetry).
    pub fn start(rsu: &Path, args: &[String]) -> anyhow::Result<SpawnedRsu> {
        let child = Command::new(rsu)
            .arg("serve")
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| anyhow::anyhow!("cannot start {}: {e}", rsu.display()))?;
        Ok(SpawnedRsu { child })
    }

    /// Whether it has exited.
    pub fn exited(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(Some(_)))
    }

    /// Stops it with SIGTERM (SIGKILL after 5 s) and returns its final telemetry line.
    pub fn stop(mut self) -> anyhow::Result<serde_json::Value> {
        use std::io::Read;
        if !self.exited() {
            runtime::os::terminate(self.child.id()).map_err(|e| anyhow::anyhow!(e))?;
        }
        let end = Instant::now() + Duration::from_secs(5);
        let status = loop {
            if let Some(s) = self.child.try_wait()? {
                break s;
            }
            if Instant::now() > end {
                let _ = self.child.kill();
                anyhow::bail!("rsu serve did not stop within 5 s of SIGTERM; killed");
            }
            std::thread::sleep(Duration::from_millis(10));
        };
        let mut out = String::new();
        if let Some(mut o) = self.child.stdout.take() {
            o.read_to_string(&mut out)?;
        }
        if !status.success() {
            anyhow::bail!("rsu serve exited with {status}");
        }
        let line = out.lines().last().unwrap_or("");
        serde_json::from_str(line)
            .map_err(|e| anyhow::anyhow!("rsu serve's final telemetry is not JSON ({e}): {line:?}"))
    }
}

impl Drop for SpawnedRsu {
    fn drop(&mut self) {
        if !self.exited() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
