//! `rsu`: the roadside unit's command line.
//!
//! - `rsu random-weights --seed S --out DIR`: seeded random `left/straight/right.rsuw`.
//! - `rsu inspect FILE`: header and tensor table of a weight file; `error: …` and exit 2 if bad.
//! - `rsu bench --cavs N --ticks T --json`: times observation + policy ticks on a synthetic busy
//!   frame and counts allocations.
//! - `rsu forward --weights FILE --obs IN --out OUT`: runs one policy on raw observations (for the
//!   cross-check against other runtimes in `benches/peers/`).
//! - `rsu serve --weights DIR --map FILE [--lockstep | --realtime]`: the RSU service over
//!   iceoryx2 (see `runtime::service`); final telemetry as JSON on stdout at SIGINT/SIGTERM.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};
use runtime::alloc_count::{self, CountingAllocator};
use runtime::controller::Controller;
use runtime::obs::{Observation, OBS_DIM};
use runtime::policy::{self, Action, Architecture, Kernel, Policy};
use runtime::synthetic;
use runtime::wire::{BevFrame, CommandFrame, MAX_CAVS, MAX_OBJECTS};
use serde::Serialize;
use weights::{Role, WeightFile};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[derive(Parser)]
#[command(
    name = "rsu",
    version,
    about = "The roadside unit of the intersection digital twin"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write seeded random left.rsuw, straight.rsuw and right.rsuw (for tests and benchmarks).
    RandomWeights {
        /// Seed of the random weights.
        #[arg(long)]
        seed: u64,
        /// Directory to write into (created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Hidden widths of the trunk, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "256,256")]
        hidden: Vec<u32>,
        /// Width of the attention branch (0: none).
        #[arg(long, default_value_t = 64)]
        d_model: u32,
        /// Attention heads.
        #[arg(long, default_value_t = 4)]
        heads: u32,
    },
    /// Print a weight file's header and tensor table; exit 2 with `error: …` if it is bad.
    Inspect {
        /// The .rsuw file.
        file: PathBuf,
    },
    /// Time observation + policy ticks for N CAVs on a synthetic busy frame.
    Bench(BenchArgs),
    /// Run one policy on raw observations: IN holds rows of 182 little-endian f32 (the
    /// observation layout, v2), OUT gets rows of 2 (acceleration, steering rate).
    Forward {
        /// The .rsuw file.
        #[arg(long)]
        weights: PathBuf,
        /// Input observations.
        #[arg(long)]
        obs: PathBuf,
        /// Output actions.
        #[arg(long)]
        out: PathBuf,
        /// Then time this many forward calls and print JSON percentiles.
        #[arg(long, default_value_t = 0)]
        time_iters: usize,
        /// Observations per timed call.
        #[arg(long, default_value_t = 1)]
        batch: usize,
    },
    /// The RSU service: BEV frames in over iceoryx2, commands out, deadline-monitored. Runs until
    /// SIGINT or SIGTERM, then prints the telemetry as JSON on stdout (SIGUSR1: a JSON line now).
    Serve(ServeArgs),
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Directory with left.rsuw, straight.rsuw and right.rsuw.
    #[arg(long)]
    weights: PathBuf,
    /// The junction map file (`hil-sim export-map` writes one; format in runtime::mapfile).
    #[arg(long)]
    map: PathBuf,
    /// The client waits for each answer (the default).
    #[arg(long, conflicts_with = "realtime")]
    lockstep: bool,
    /// The client sends a frame every period on the wall clock.
    #[arg(long)]
    realtime: bool,
    /// Frame period, ms.
    #[arg(long, default_value_t = 100.0)]
    period_ms: f64,
    /// Deadline after a frame's arrival, ms (at most the period).
    #[arg(long, default_value_t = 50.0)]
    budget_ms: f64,
    /// Sleep this long in every 10th tick (fault tests), ms.
    #[arg(long, default_value_t = 0)]
    inject_delay_ms: u32,
    /// Service-name prefix (services P/bev, P/cmd, P/telemetry, …).
    #[arg(long, default_value = runtime::service::DEFAULT_PREFIX)]
    service: String,
    /// Rewrite this file with the telemetry JSON every second.
    #[arg(long)]
    stats_file: Option<PathBuf>,
    /// Switch the safety filter off (to evaluate the bare policy).
    #[arg(long)]
    no_safety: bool,
    /// SCHED_FIFO priority of the RT thread (0: do not ask).
    #[arg(long, default_value_t = 80)]
    rt_priority: i32,
    /// CPU for the RT thread (default: the last one).
    #[arg(long)]
    rt_cpu: Option<usize>,
    /// Do not lock memory.
    #[arg(long)]
    no_mlock: bool,
    /// Let idle CPUs sleep deeply (by default the service holds /dev/cpu_dma_latency at 0 µs,
    /// which makes wake-ups fast and costs power).
    #[arg(long)]
    allow_deep_idle: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::RandomWeights {
            seed,
            out,
            hidden,
            d_model,
            heads,
        } => random_weights(seed, &out, hidden, d_model, heads),
        Command::Inspect { file } => inspect(&file),
        Command::Bench(args) => bench(&args),
        Command::Forward {
            weights,
            obs,
            out,
            time_iters,
            batch,
        } => forward(&weights, &obs, &out, time_iters, batch),
        Command::Serve(args) => serve(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(msg) => {
            eprintln!("error: {msg}");
            ExitCode::from(2)
        }
    }
}

fn random_weights(
    seed: u64,
    out: &Path,
    hidden: Vec<u32>,
    d_model: u32,
    heads: u32,
) -> Result<(), String> {
    let arch = Architecture {
        hidden,
        d_model,
        heads,
        ..Architecture::default()
    };
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    for role in Role::ALL {
        let file = policy::random_weights(role, seed, &arch);
        // Check against the runtime before writing, so a bad --hidden is refused here.
        Policy::new(&file).map_err(|e| format!("{role}: {e}"))?;
        let bytes = file.to_bytes().map_err(|e| format!("{role}: {e}"))?;
        let path = out.join(format!("{}.rsuw", role.name()));
        std::fs::write(&path, bytes).map_err(|e| format!("{}: {e}", path.display()))?;
        println!(
            "wrote {} ({} parameters)",
            path.display(),
            file.header.parameter_count()
        );
    }
    Ok(())
}

fn inspect(path: &Path) -> Result<(), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let expect = policy::expectations();
    let table = WeightFile::table(&bytes, &expect).map_err(|e| match e {
        // Named by the runtime, which knows the older layouts.
        weights::WeightsError::LayoutHashMismatch { .. } => {
            format!("{}: {}", path.display(), policy::PolicyError::from(e))
        }
        e => format!("{}: {e}", path.display()),
    })?;
    let h = WeightFile::parse_header(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
    println!(
        "file           {} ({} bytes, format v{})",
        path.display(),
        bytes.len(),
        weights::FORMAT_VERSION
    );
    println!("role           {}", h.role);
    println!(
        "layout hash    {:016x} (observation layout v{}: the runtime's)",
        h.layout_hash,
        runtime::obs::LAYOUT_VERSION
    );
    println!(
        "observation    {} flat; tokens: ego {}, {} vehicles × {}, {} pedestrians × {}",
        h.obs_dim, h.ego_dim, h.veh_tokens, h.veh_dim, h.ped_tokens, h.ped_dim
    );
    println!("trunk          {:?}", h.hidden());
    if h.has_attention() {
        println!("attention      d_model {}, {} heads", h.d_model, h.heads);
    } else {
        println!("attention      none");
    }
    println!(
        "actions        accel [{}, {}] m/s², steer rate [{}, {}] rad/s",
        h.action_low[0], h.action_high[0], h.action_low[1], h.action_high[1]
    );
    println!("parameters     {}", h.parameter_count());
    println!("tensors        {}", table.len());
    println!(
        "  {:<20} {:>12} {:>10} {:>10}",
        "name", "shape", "offset", "bytes"
    );
    for e in &table {
        println!(
            "  {:<20} {:>12} {:>10} {:>10}",
            e.name.as_str(),
            e.shape.to_string(),
            e.offset,
            e.byte_len
        );
    }
    Ok(())
}

#[derive(clap::Args)]
struct BenchArgs {
    /// CAVs served per tick (1 to 8).
    #[arg(long, default_value_t = 3)]
    cavs: usize,
    /// Timed ticks.
    #[arg(long, default_value_t = 100_000)]
    ticks: usize,
    /// Road users in the frame, CAVs included.
    #[arg(long, default_value_t = 40)]
    objects: usize,
    /// Untimed ticks first.
    #[arg(long, default_value_t = 2_000)]
    warmup: usize,
    /// Directory with left/straight/right.rsuw (default: random weights, seed 1).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Seed of the synthetic frames.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Kernel to use: auto, portable, avx2, avx512.
    #[arg(long, default_value = "auto")]
    kernel: String,
    /// Print one JSON object (otherwise a short table).
    #[arg(long)]
    json: bool,
    /// Tick without the safety filter (to see its cost).
    #[arg(long)]
    no_safety: bool,
}

#[derive(Serialize)]
struct BenchReport {
    cavs: usize,
    objects: usize,
    ticks: usize,
    weights: String,
    kernel: &'static str,
    safety_filter: bool,
    p50_us: f64,
    p99_us: f64,
    p999_us: f64,
    max_us: f64,
    mean_us: f64,
    allocations: u64,
    frees: u64,
    allocator_counting: bool,
    /// Interruptions the platform itself causes: gaps seen by a bare busy loop, per second.
    platform_gaps_over_20us_per_s: f64,
    /// The same, over 100 µs.
    platform_gaps_over_100us_per_s: f64,
}

/// Spins for `secs` reading the clock and counts the gaps longer than 20 µs and 100 µs, per
/// second: what the OS and hypervisor take from a thread that never blocks. It bounds from below
/// what any tick's tail percentiles can be on this machine.
fn platform_gaps(secs: f64) -> (f64, f64) {
    let start = Instant::now();
    let mut last = start;
    let (mut over20, mut over100) = (0u64, 0u64);
    while start.elapsed().as_secs_f64() < secs {
        let now = Instant::now();
        let gap = (now - last).as_nanos();
        over20 += u64::from(gap > 20_000);
        over100 += u64::from(gap > 100_000);
        last = now;
    }
    let t = start.elapsed().as_secs_f64();
    (over20 as f64 / t, over100 as f64 / t)
}

fn parse_kernel(name: &str) -> Result<Kernel, String> {
    let k = match name {
        "auto" => return Ok(Kernel::detect()),
        "portable" => Kernel::Portable,
        "avx2" => Kernel::Avx2Fma,
        "avx512" => Kernel::Avx512,
        other => {
            return Err(format!(
                "unknown kernel {other:?} (auto, portable, avx2, avx512)"
            ))
        }
    };
    if k.is_supported() {
        Ok(k)
    } else {
        Err(format!("this CPU does not support the {} kernel", k.name()))
    }
}

/// Nearest-rank percentile of sorted samples (ns) in µs.
fn percentile_us(sorted: &[u64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = ((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1] as f64 / 1000.0
}

fn bench(a: &BenchArgs) -> Result<(), String> {
    if !(1..=MAX_CAVS).contains(&a.cavs) {
        return Err(format!("--cavs must be 1 to {MAX_CAVS}, got {}", a.cavs));
    }
    if a.objects < a.cavs || a.objects > MAX_OBJECTS {
        return Err(format!(
            "--objects must be {} to {MAX_OBJECTS}, got {}",
            a.cavs, a.objects
        ));
    }
    if a.ticks == 0 {
        return Err("--ticks must be at least 1".into());
    }
    let kernel = parse_kernel(&a.kernel)?;
    let (files, source) = match &a.weights {
        Some(dir) => {
            let mut files = Vec::new();
            for role in Role::ALL {
                let path = dir.join(format!("{}.rsuw", role.name()));
                let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
                files.push(
                    policy::parse_weights(&bytes)
                        .map_err(|e| format!("{}: {e}", path.display()))?,
                );
            }
            (files, dir.display().to_string())
        }
        None => {
            let arch = Architecture::default();
            let files = Role::ALL
                .iter()
                .map(|&r| policy::random_weights(r, 1, &arch))
                .collect();
            (files, "random (seed 1, default architecture)".to_string())
        }
    };
    let mut policies = Vec::new();
    for f in &files {
        policies.push(Policy::with_kernel(f, kernel).map_err(|e| e.to_string())?);
    }
    let policies: [Policy; 3] = policies.try_into().map_err(|_| "three roles".to_string())?;
    let map = synthetic::cross_map();
    // A ring of different busy frames, so branch predictors and caches see variety.
    let frames: Vec<BevFrame> = (0..64)
        .map(|i| synthetic::busy_frame(a.seed + i, a.cavs, a.objects, &map))
        .collect();
    let mut rsu = Controller::new(map, policies)
        .map_err(|e| e.to_string())?
        .with_safety(runtime::safety::SafetyConfig {
            enabled: !a.no_safety,
            ..runtime::safety::SafetyConfig::default()
        })
        .map_err(|e| e.to_string())?;
    let mut out = CommandFrame::EMPTY;
    for i in 0..a.warmup {
        rsu.process(&frames[i % frames.len()], &mut out);
    }
    let mut samples = vec![0u64; a.ticks];
    let mut served = 0u64;
    let before = alloc_count::thread_counts();
    for (i, sample) in samples.iter_mut().enumerate() {
        let frame = &frames[i % frames.len()];
        let t0 = Instant::now();
        let s = rsu.process(frame, &mut out);
        *sample = t0.elapsed().as_nanos() as u64;
        served += u64::from(s.served);
    }
    let counts = alloc_count::thread_counts().since(before);
    if served != (a.ticks * a.cavs) as u64 {
        return Err(format!(
            "only {served} of {} CAV commands came from the policy",
            a.ticks * a.cavs
        ));
    }
    let mean_us = samples.iter().sum::<u64>() as f64 / samples.len() as f64 / 1000.0;
    samples.sort_unstable();
    let (gaps20, gaps100) = platform_gaps(1.0);
    let report = BenchReport {
        cavs: a.cavs,
        objects: a.objects,
        ticks: a.ticks,
        weights: source,
        kernel: kernel.name(),
        safety_filter: !a.no_safety,
        p50_us: percentile_us(&samples, 0.50),
        p99_us: percentile_us(&samples, 0.99),
        p999_us: percentile_us(&samples, 0.999),
        max_us: percentile_us(&samples, 1.0),
        mean_us,
        allocations: counts.allocs,
        frees: counts.frees,
        allocator_counting: alloc_count::is_installed(),
        platform_gaps_over_20us_per_s: gaps20,
        platform_gaps_over_100us_per_s: gaps100,
    };
    if a.json {
        println!(
            "{}",
            serde_json::to_string(&report).map_err(|e| e.to_string())?
        );
    } else {
        println!(
            "{} CAVs, {} objects, {} ticks, kernel {}: p50 {:.2} µs, p99 {:.2} µs, p99.9 {:.2} µs, max {:.2} µs; {} allocations; platform gaps >20 µs: {:.0}/s, >100 µs: {:.0}/s",
            report.cavs, report.objects, report.ticks, report.kernel, report.p50_us, report.p99_us, report.p999_us,
            report.max_us, report.allocations, report.platform_gaps_over_20us_per_s, report.platform_gaps_over_100us_per_s
        );
    }
    Ok(())
}

#[derive(Serialize)]
struct ForwardReport {
    samples: usize,
    batch: usize,
    iters: usize,
    kernel: &'static str,
    p50_us: f64,
    p99_us: f64,
    mean_us: f64,
}

fn forward(
    weights: &Path,
    obs_path: &Path,
    out_path: &Path,
    iters: usize,
    batch: usize,
) -> Result<(), String> {
    if !(1..=MAX_CAVS).contains(&batch) {
        return Err(format!("--batch must be 1 to {MAX_CAVS}"));
    }
    let bytes = std::fs::read(weights).map_err(|e| format!("{}: {e}", weights.display()))?;
    let file = policy::parse_weights(&bytes).map_err(|e| format!("{}: {e}", weights.display()))?;
    let mut policy = Policy::new(&file).map_err(|e| e.to_string())?;
    let raw = std::fs::read(obs_path).map_err(|e| format!("{}: {e}", obs_path.display()))?;
    let row = 4 * OBS_DIM;
    if raw.is_empty() || raw.len() % row != 0 {
        return Err(format!(
            "{}: {} bytes is not a whole number of observations ({row} bytes each)",
            obs_path.display(),
            raw.len()
        ));
    }
    let obs: Vec<Observation> = raw
        .chunks_exact(row)
        .map(|r| {
            let mut o = Observation::ZERO;
            for (v, b) in o.values.iter_mut().zip(r.chunks_exact(4)) {
                *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
            o
        })
        .collect();
    if let Some(i) = obs
        .iter()
        .position(|o| o.values.iter().any(|v| !v.is_finite()))
    {
        return Err(format!(
            "{}: observation {i} has a NaN or infinite value",
            obs_path.display()
        ));
    }
    let mut out = Vec::with_capacity(obs.len() * 8);
    let mut actions = [Action::default(); MAX_CAVS];
    for chunk in obs.chunks(MAX_CAVS) {
        policy
            .forward(chunk, &mut actions)
            .map_err(|e| e.to_string())?;
        for a in &actions[..chunk.len()] {
            out.extend_from_slice(&a.accel.to_le_bytes());
            out.extend_from_slice(&a.steer_rate.to_le_bytes());
        }
    }
    std::fs::write(out_path, out).map_err(|e| format!("{}: {e}", out_path.display()))?;
    if iters > 0 {
        let groups: Vec<&[Observation]> = obs.chunks_exact(batch).collect();
        if groups.is_empty() {
            return Err(format!(
                "--batch {batch} is more than the {} observations given",
                obs.len()
            ));
        }
        for i in 0..iters.min(1000) {
            policy
                .forward(groups[i % groups.len()], &mut actions)
                .map_err(|e| e.to_string())?;
        }
        let mut samples = vec![0u64; iters];
        for (i, s) in samples.iter_mut().enumerate() {
            let t0 = Instant::now();
            let r = policy.forward(groups[i % groups.len()], &mut actions);
            *s = t0.elapsed().as_nanos() as u64;
            r.map_err(|e| e.to_string())?;
        }
        let mean_us = samples.iter().sum::<u64>() as f64 / samples.len() as f64 / 1000.0;
        samples.sort_unstable();
        let report = ForwardReport {
            samples: obs.len(),
            batch,
            iters,
            kernel: policy.kernel().name(),
            p50_us: percentile_us(&samples, 0.5),
            p99_us: percentile_us(&samples, 0.99),
            mean_us,
        };
        println!(
            "{}",
            serde_json::to_string(&report).map_err(|e| e.to_string())?
        );
    }
    Ok(())
}

fn serve(a: &ServeArgs) -> Result<(), String> {
    use runtime::mapfile::MapFile;
    use runtime::safety::SafetyConfig;
    use runtime::service::{self, ServeConfig};
    use runtime::telemetry::Mode;

    let text = std::fs::read_to_string(&a.map).map_err(|e| format!("{}: {e}", a.map.display()))?;
    let file = MapFile::parse(&text).map_err(|e| format!("{}: {e}", a.map.display()))?;
    let map = file.route_map().map_err(|e| e.to_string())?;
    let policies =
        policy::load_dir(&a.weights).map_err(|e| format!("{}: {e}", a.weights.display()))?;
    let ms = |v: f64, name: &str| -> Result<u64, String> {
        if v.is_finite() && v > 0.0 && v <= 10_000.0 {
            Ok((v * 1e6).round() as u64)
        } else {
            Err(format!("--{name} must be in (0, 10000] ms, got {v}"))
        }
    };
    let controller = Controller::new(map, policies)
        .map_err(|e| e.to_string())?
        .with_safety(SafetyConfig {
            enabled: !a.no_safety,
            ..SafetyConfig::default()
        })
        .map_err(|e| e.to_string())?;
    let cfg = ServeConfig {
        prefix: a.service.clone(),
        mode: if a.realtime {
            Mode::Realtime
        } else {
            Mode::Lockstep
        },
        period_ns: ms(a.period_ms, "period-ms")?,
        budget_ns: ms(a.budget_ms, "budget-ms")?,
        inject_delay_ms: a.inject_delay_ms,
        stats_file: a.stats_file.clone(),
        map_id: file.map_id,
        rt_priority: a.rt_priority,
        rt_cpu: a.rt_cpu,
        lock_memory: !a.no_mlock,
        low_latency_idle: !a.allow_deep_idle,
    };
    eprintln!(
        "rsu: serving {} (map id {}) on {p}/bev -> {p}/cmd, {:?}, period {} ms, budget {} ms, safety filter {}{}",
        file.name,
        file.map_id,
        cfg.mode,
        a.period_ms,
        a.budget_ms,
        if a.no_safety { "off" } else { "on" },
        if a.inject_delay_ms > 0 {
            format!(", injected delay {} ms every {} ticks", a.inject_delay_ms, service::INJECT_EVERY)
        } else {
            String::new()
        },
        p = cfg.prefix,
    );
    let t = service::serve(&cfg, controller).map_err(|e| e.to_string())?;
    println!("{}", service::json_line(&t));
    Ok(())
}
