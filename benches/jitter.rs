//! The latency/jitter harness (issue 4): in-process ticks and two-process round trips, once idle
//! and once with the other core loaded by a stress thread.
//!
//! `bash benches/jitter.sh` (builds `rsu` in release, then runs this). Options after `--`:
//! `--quick` (a tenth of the samples), `--json FILE` (every figure as JSON lines).
//!
//! - **tick**: [`RtWorker::tick`] — map check, observation, role policies, safety filter,
//!   deadline check — for 3 CAVs on busy synthetic frames (40 road users, 64 frames in turn), on
//!   a thread pinned to the last CPU with SCHED_FIFO priority 80 where permitted (as the service's
//!   RT thread); 10⁶ ticks.
//! - **lockstep round trip**: this process publishes a frame over iceoryx2 to an `rsu serve`
//!   child and waits (event-driven) for its answer; 10⁵ round trips.
//! - **realtime**: 600 frames at 10 Hz; round trips and the service's deadline misses.
//!
//! "Loaded": a thread pinned to CPU 0 spins for the whole measurement (the RT thread is on the
//! last CPU). Like `rsu serve`, the harness holds `/dev/cpu_dma_latency` at 0 µs (idle CPUs poll
//! instead of halting) for the whole run. The `platform` rows measure what any program gets here:
//! two threads waking each other, and the CPU time a pinned real-time busy loop loses.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use runtime::controller::Controller;
use runtime::deadline::MonotonicClock;
use runtime::mapfile::MapFile;
use runtime::policy::{random_weights, Architecture, Policy};
use runtime::service::{RsuClient, RtAnswer, RtJob, RtWorker};
use runtime::synthetic;
use runtime::telemetry::Histogram;
use runtime::wire::BevFrame;
use weights::Role;

struct Row {
    what: &'static str,
    load: &'static str,
    h: Histogram,
    misses: Option<u64>,
}

fn frames() -> Vec<BevFrame> {
    let map = synthetic::cross_map();
    (0..64)
        .map(|i| synthetic::busy_frame(1 + i, 3, 40, &map))
        .collect()
}

fn stress(stop: Arc<AtomicBool>) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let _ = runtime::os::pin_current_thread(0);
        let mut x = 0u64;
        while !stop.load(Ordering::Relaxed) {
            for _ in 0..10_000 {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
        }
    })
}

/// Runs `f` on a thread set up as the service's RT thread: pinned to the last CPU, SCHED_FIFO 80
/// where permitted.
fn on_rt_cpu<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    std::thread::spawn(move || {
        let cpus = runtime::os::cpu_count();
        if cpus > 1 {
            let _ = runtime::os::pin_current_thread(cpus - 1);
        }
        if let Err(e) = runtime::os::set_realtime_priority(80) {
            eprintln!("jitter: note: no real-time priority ({e})");
        }
        f()
    })
    .join()
    .unwrap()
}

/// An RT worker for the synthetic map with seeded random policies (safety filter on).
fn worker() -> RtWorker<runtime::geometry::RouteMap, MonotonicClock> {
    let arch = Architecture::default();
    let policies = Role::ALL.map(|r| Policy::new(&random_weights(r, 1, &arch)).unwrap());
    let controller = Controller::new(synthetic::cross_map(), policies).unwrap();
    RtWorker::new(controller, MonotonicClock::new(), 1, 0)
}

/// `n` ticks paced at `period` (the frames of a 10 Hz RSU), each after a warm-up tick `warm`
/// before it if given.
fn paced_ticks(n: usize, period: Duration, warm: Option<Duration>) -> Histogram {
    let frames = frames();
    let mut w = worker();
    on_rt_cpu(move || {
        let mut a = RtAnswer::EMPTY;
        let mut h = Histogram::EMPTY;
        let t0 = Instant::now();
        for i in 0..n {
            let due = t0 + period * (i as u32 + 1);
            let job = RtJob {
                frame: frames[i % frames.len()],
                deadline_ns: u64::MAX,
                job: 0,
            };
            if let Some(lead) = warm {
                if let Some(d) = (due - lead).checked_duration_since(Instant::now()) {
                    std::thread::sleep(d);
                }
                let prev = RtJob {
                    frame: frames[(i + frames.len() - 1) % frames.len()],
                    deadline_ns: u64::MAX,
                    job: 0,
                };
                w.tick(&prev, &mut a);
            }
            if let Some(d) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
            h.record(w.tick(&job, &mut a).tick_ns);
        }
        h
    })
}

fn ticks(n: usize) -> Histogram {
    let frames = frames();
    let mut w = worker();
    on_rt_cpu(move || {
        let mut a = RtAnswer::EMPTY;
        let mut h = Histogram::EMPTY;
        for i in 0..n + 2_000 {
            let job = RtJob {
                frame: frames[i % frames.len()],
                deadline_ns: u64::MAX,
                job: 0,
            };
            let r = w.tick(&job, &mut a);
            if i >= 2_000 {
                h.record(r.tick_ns);
            }
        }
        h
    })
}

struct Child {
    child: std::process::Child,
    prefix: String,
}

impl Drop for Child {
    fn drop(&mut self) {
        let _ = runtime::os::terminate(self.child.id());
        let _ = self.child.wait();
    }
}

fn rsu_serve(dir: &std::path::Path, tag: &str, realtime: bool) -> Child {
    let exe = std::env::current_exe().unwrap();
    let rsu = exe.parent().unwrap().parent().unwrap().join("rsu");
    assert!(
        rsu.is_file(),
        "{} missing: run `bash benches/jitter.sh` (it builds it)",
        rsu.display()
    );
    let prefix = format!("rsu-jitter/{tag}-{}", std::process::id());
    let child = std::process::Command::new(rsu)
        .arg("serve")
        .arg("--weights")
        .arg(dir)
        .arg("--map")
        .arg(dir.join("map.json"))
        .args(["--service", &prefix])
        .arg(if realtime { "--realtime" } else { "--lockstep" })
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    Child { child, prefix }
}

/// Round trips to a fresh `rsu serve`: `n` frames, paced at `period` if given.
fn round_trips(
    dir: &std::path::Path,
    tag: &str,
    n: usize,
    period: Option<Duration>,
) -> (Histogram, u64) {
    let child = rsu_serve(dir, tag, period.is_some());
    let mut client = RsuClient::connect(&child.prefix).unwrap();
    let start = client
        .wait_telemetry(Duration::from_secs(30), |_| true)
        .expect("rsu serve came up");
    let frames = frames();
    let mut h = Histogram::EMPTY;
    let mut seq = start.counters.last_seq;
    let t0 = Instant::now();
    for i in 0..n {
        if let Some(p) = period {
            let due = t0 + p * i as u32;
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        seq += 1;
        let mut f = frames[i % frames.len()];
        f.seq = seq;
        let sent = Instant::now();
        client.send(&f).unwrap();
        let r = client.wait_reply(seq, Duration::from_millis(150));
        assert!(r.cmd.is_some(), "frame {seq} unanswered");
        h.record(sent.elapsed().as_nanos() as u64);
    }
    let end = client
        .wait_telemetry(Duration::from_secs(3), |t| t.counters.last_seq >= seq)
        .expect("final telemetry");
    let d = end.since(&start);
    assert_eq!(d.counters.rt_allocations, 0);
    let q = |h: &Histogram| us(h.quantile_ns(0.5));
    eprintln!(
        "jitter:   inside rsu serve: tick p50 {} µs, frame taken → command published p50 {} µs; client round trip p50 {} µs",
        q(&d.tick),
        q(&d.frame_to_command),
        q(&h)
    );
    (h, d.counters.deadline_misses)
}

/// The platform's floor: two threads waking each other with park/unpark (the service's
/// internal wake-up), `n` round trips, paced at `period` if given.
fn ping_pong(n: usize, period: Option<Duration>) -> Histogram {
    let stop = Arc::new(AtomicBool::new(false));
    let main = std::thread::current();
    let flag = Arc::new(AtomicBool::new(false));
    let (s2, f2) = (Arc::clone(&stop), Arc::clone(&flag));
    let echo = std::thread::spawn(move || {
        let cpus = runtime::os::cpu_count();
        if cpus > 1 {
            let _ = runtime::os::pin_current_thread(cpus - 1);
        }
        let _ = runtime::os::set_realtime_priority(80);
        while !s2.load(Ordering::Acquire) {
            if f2.swap(false, Ordering::AcqRel) {
                main.unpark();
            } else {
                std::thread::park_timeout(Duration::from_millis(200));
            }
        }
    });
    let mut h = Histogram::EMPTY;
    let t0 = Instant::now();
    for i in 0..n {
        if let Some(p) = period {
            if let Some(w) = (t0 + p * i as u32).checked_duration_since(Instant::now()) {
                std::thread::sleep(w);
            }
        }
        let sent = Instant::now();
        flag.store(true, Ordering::Release);
        echo.thread().unpark();
        while flag.load(Ordering::Acquire) {
            std::thread::park_timeout(Duration::from_millis(10));
        }
        h.record(sent.elapsed().as_nanos() as u64);
    }
    stop.store(true, Ordering::Release);
    echo.thread().unpark();
    echo.join().unwrap();
    h
}

/// Gaps a busy loop on a pinned real-time thread sees over `secs` (time the platform took
/// away): counts per second above 20 µs, 100 µs and 1 ms, and the largest.
fn gaps(secs: f64) -> [f64; 4] {
    on_rt_cpu(move || {
        let clock = MonotonicClock::new();
        let end = (secs * 1e9) as u64;
        let (mut c20, mut c100, mut c1000, mut max) = (0u64, 0u64, 0u64, 0u64);
        let mut last = runtime::deadline::Clock::now_ns(&clock);
        while last < end {
            let now = runtime::deadline::Clock::now_ns(&clock);
            let g = now - last;
            c20 += u64::from(g > 20_000);
            c100 += u64::from(g > 100_000);
            c1000 += u64::from(g > 1_000_000);
            max = max.max(g);
            last = now;
        }
        [
            c20 as f64 / secs,
            c100 as f64 / secs,
            c1000 as f64 / secs,
            max as f64 / 1e3,
        ]
    })
}

fn us(v: Option<u64>) -> String {
    v.map_or("-".into(), |x| format!("{:.1}", x as f64 / 1e3))
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick");
    let json_out = args
        .iter()
        .position(|a| a == "--json")
        .and_then(|i| args.get(i + 1))
        .map(PathBuf::from);
    let scale = if quick { 10 } else { 1 };
    // As `rsu serve` does by default, for every row (it is system-wide while held).
    let _idle = runtime::os::hold_low_latency_idle()
        .map_err(|e| eprintln!("jitter: note: CPUs may idle deeply ({e})"))
        .ok();
    let dir = std::env::temp_dir().join(format!("rsu-jitter-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let arch = Architecture::default();
    for role in Role::ALL {
        let f = random_weights(role, 1, &arch);
        std::fs::write(
            dir.join(format!("{}.rsuw", role.name())),
            f.to_bytes().unwrap(),
        )
        .unwrap();
    }
    let mf = MapFile::of(&synthetic::cross_map(), 1, "synthetic cross", 4);
    std::fs::write(dir.join("map.json"), mf.to_json()).unwrap();

    let mut rows = Vec::new();
    let mut platform = Vec::new();
    for load in ["idle", "loaded"] {
        let stop = Arc::new(AtomicBool::new(false));
        let s = (load == "loaded").then(|| stress(Arc::clone(&stop)));
        let g = gaps(if quick { 2.0 } else { 10.0 });
        eprintln!(
            "jitter: {load}: platform gaps on a pinned SCHED_FIFO busy loop: {:.0}/s > 20 µs, {:.1}/s > 100 µs, {:.2}/s > 1 ms, largest {:.0} µs",
            g[0], g[1], g[2], g[3]
        );
        platform.push((load, g));
        eprintln!("jitter: {load}: {} in-process ticks …", 1_000_000 / scale);
        rows.push(Row {
            what: "tick, 3 CAVs (in-process)",
            load,
            h: ticks(1_000_000 / scale),
            misses: None,
        });
        let n10 = if quick { 50 } else { 300 };
        eprintln!("jitter: {load}: {n10} ticks at 10 Hz, cold and warmed …");
        let p = Duration::from_millis(100);
        rows.push(Row {
            what: "tick, 3 CAVs, at 10 Hz (in-process)",
            load,
            h: paced_ticks(n10, p, None),
            misses: None,
        });
        rows.push(Row {
            what: "tick, 3 CAVs, at 10 Hz, warmed 2 ms before (in-process)",
            load,
            h: paced_ticks(n10, p, Some(runtime::service::WARM_LEAD)),
            misses: None,
        });
        eprintln!("jitter: {load}: {} lockstep round trips …", 100_000 / scale);
        let (h, m) = round_trips(&dir, load, 100_000 / scale, None);
        rows.push(Row {
            what: "round trip, lockstep (two processes)",
            load,
            h,
            misses: Some(m),
        });
        let n = if quick { 100 } else { 600 };
        eprintln!("jitter: {load}: {n} realtime frames at 10 Hz …");
        let (h, m) = round_trips(&dir, load, n, Some(Duration::from_millis(100)));
        rows.push(Row {
            what: "round trip, realtime 10 Hz (two processes)",
            load,
            h,
            misses: Some(m),
        });
        rows.push(Row {
            what: "platform: park/unpark ping-pong, back to back",
            load,
            h: ping_pong(100_000 / scale, None),
            misses: None,
        });
        rows.push(Row {
            what: "platform: park/unpark ping-pong at 10 Hz",
            load,
            h: ping_pong(
                if quick { 50 } else { 300 },
                Some(Duration::from_millis(100)),
            ),
            misses: None,
        });
        stop.store(true, Ordering::Relaxed);
        if let Some(s) = s {
            s.join().unwrap();
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    println!("| measurement | load | samples | p50 µs | p99 µs | p99.9 µs | p99.99 µs | max µs | deadline misses |");
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|");
    let mut json = String::new();
    for r in &rows {
        let q = |p| r.h.quantile_ns(p);
        println!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.what,
            r.load,
            r.h.count,
            us(q(0.5)),
            us(q(0.99)),
            us(q(0.999)),
            us(q(0.9999)),
            us(Some(r.h.max_ns)),
            r.misses.map_or("-".into(), |m| m.to_string())
        );
        json.push_str(
            &serde_json::json!({
                "measurement": r.what, "load": r.load, "latency_us": r.h.summary(),
                "deadline_misses": r.misses,
            })
            .to_string(),
        );
        json.push('\n');
    }
    for (load, g) in &platform {
        println!(
            "\n{load}: a busy loop pinned to the RT CPU at SCHED_FIFO 80 lost the CPU {:.0} times/s for > 20 µs, {:.1}/s for > 100 µs, {:.2}/s for > 1 ms; longest {:.0} µs",
            g[0], g[1], g[2], g[3]
        );
        json.push_str(&serde_json::json!({"platform_gaps": load, "per_s_over_20us": g[0], "per_s_over_100us": g[1], "per_s_over_1ms": g[2], "max_us": g[3]}).to_string());
        json.push('\n');
    }
    if let Some(p) = json_out {
        std::fs::write(&p, json).unwrap();
    }
}
