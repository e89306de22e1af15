//! `hil-sim`: run, draw and record episodes of the intersection plant.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::{Args, Parser, Subcommand};
use hil_sim::config::SimConfig;
use hil_sim::episode::{self, Setup};
use hil_sim::progress::{Mode, Progress};
use hil_sim::{controllers, map};

#[derive(Parser)]
#[command(
    name = "hil-sim",
    about = "The intersection plant: episodes, rendering, inD-format recordings"
)]
struct Cli {
    /// Without a command: the SIL demo (`hil-sim demo`).
    #[command(subcommand)]
    cmd: Option<Cmd>,
}

#[derive(Subcommand)]
enum Cmd {
    /// Runs seeded episodes of a controller and prints a summary (one JSON object with --json).
    Episodes(EpisodesArgs),
    /// Draws one episode as SVG: lanes, buildings, crosswalks, every trajectory, the collision.
    Render(RenderArgs),
    /// Writes human-driven traffic (no CAVs) as an inD-format recording (25 Hz CSV).
    Dataset(DatasetArgs),
    /// Software in the loop: episodes whose CAVs are driven by an `rsu serve` process over
    /// iceoryx2 (started here, or a running one with --connect).
    Sil(SilArgs),
    /// Writes the junction map file `rsu serve --map` reads.
    ExportMap(ExportMapArgs),
    /// A short SIL demo on the shipped weights (what `cargo run --release` runs).
    Demo(DemoArgs),
    /// Steps the RL interface (`hil_sim::env`) with recorded actions and prints every step as a
    /// JSON line, observations and rewards as little-endian f32 hex: the reference the Python
    /// binding's parity test compares against.
    EnvTrace(EnvTraceArgs),
}

#[derive(Args)]
struct EnvTraceArgs {
    #[command(flatten)]
    common: Common,
    /// CAVs per episode (1–8).
    #[arg(long, default_value_t = 1)]
    cavs: usize,
    /// Episode seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// JSON file: one entry per step, each a list of `[acceleration, steering rate]` per CAV
    /// slot. Steps are taken as the Python binding takes them (`Env::step_until_observed`:
    /// actions clipped to the deployed limits).
    #[arg(long)]
    actions: PathBuf,
    /// Charge no penalty for running out of time, as the Python binding, where the time limit
    /// is a truncation (`Env::set_time_limit_penalty`).
    #[arg(long)]
    no_time_limit_penalty: bool,
}

#[derive(Args)]
struct SilArgs {
    #[command(flatten)]
    common: Common,
    /// Weight directory for the rsu serve started here (not needed with --connect).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// CAVs per episode (1–8).
    #[arg(long, default_value_t = 1)]
    cavs: usize,
    /// Episodes to run.
    #[arg(long, default_value_t = 20)]
    episodes: u64,
    /// Seed of the first episode; episode i uses seed + i.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[command(flatten)]
    link: LinkArgs,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Clone)]
struct LinkArgs {
    /// Wait for each answer (the default): runs go as fast as the runtime answers.
    #[arg(long, conflicts_with = "realtime")]
    lockstep: bool,
    /// Run on the wall clock at one frame per period.
    #[arg(long)]
    realtime: bool,
    /// Use a running `rsu serve` instead of starting one.
    #[arg(long)]
    connect: bool,
    /// Service-name prefix (default: `rsu` with --connect, a private one otherwise).
    #[arg(long)]
    service: Option<String>,
    /// Passed on to rsu serve: sleep this long in every 10th tick, ms.
    #[arg(long, default_value_t = 0)]
    inject_delay_ms: u32,
    /// Frame period, ms (passed on to rsu serve). With --realtime below 100, the run is paced
    /// faster than real time.
    #[arg(long, default_value_t = 100.0)]
    period_ms: f64,
    /// Passed on to rsu serve: deadline after a frame's arrival, ms (at most the period).
    #[arg(long, default_value_t = 50.0)]
    budget_ms: f64,
    /// Passed on to rsu serve: switch its safety filter off.
    #[arg(long)]
    no_safety: bool,
    /// The rsu binary (default: $RSU_BIN, else next to hil-sim).
    #[arg(long)]
    rsu: Option<PathBuf>,
}

#[derive(Args)]
struct ExportMapArgs {
    /// cross4 | skew | TOWN:JUNCTION_ID (a built-in CARLA town: town01 … town07, town10hd; e.g.
    /// town03:730) | PATH.net.xml:JUNCTION_ID
    #[arg(long, default_value = "cross4")]
    map: String,
    /// Output JSON file.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct DemoArgs {
    /// Episodes per CAV count (1, 2 and 3 CAVs).
    #[arg(long, default_value_t = 4)]
    episodes: u64,
    /// Run on the wall clock at 10 Hz instead of lockstep.
    #[arg(long)]
    realtime: bool,
}

#[derive(Args)]
struct RenderArgs {
    #[command(flatten)]
    common: Common,
    /// CAVs in the episode (1–8).
    #[arg(long, default_value_t = 1)]
    cavs: usize,
    /// rule | rule-bev | aim
    #[arg(long, default_value = "rule")]
    controller: String,
    /// Episode seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output SVG file.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct DatasetArgs {
    #[command(flatten)]
    common: Common,
    /// Minutes of traffic to record.
    #[arg(long, default_value_t = 10.0)]
    minutes: f64,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Recording id (the XX of XX_tracks.csv).
    #[arg(long, default_value_t = 1)]
    recording_id: u32,
    /// Output directory (created if missing).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct Common {
    /// cross4 | skew | TOWN:JUNCTION_ID (a built-in CARLA town: town01 … town07, town10hd; e.g.
    /// town03:730) | PATH.net.xml:JUNCTION_ID
    #[arg(long, default_value = "cross4")]
    map: String,
    /// JSON file overriding configuration fields (see hil_sim::config).
    #[arg(long)]
    config: Option<PathBuf>,
}

#[derive(Args)]
struct EpisodesArgs {
    #[command(flatten)]
    common: Common,
    /// CAVs per episode (1–8).
    #[arg(long, default_value_t = 1)]
    cavs: usize,
    /// Episodes to run.
    #[arg(long, default_value_t = 100)]
    episodes: u64,
    /// rule | rule-bev | aim | policy (the runtime in-process; needs --weights)
    #[arg(long, default_value = "rule")]
    controller: String,
    /// Weight directory for --controller policy.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Switch the policy's safety filter off.
    #[arg(long)]
    no_safety: bool,
    /// Seed of the first episode; episode i uses seed + i.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Threads to run the episodes on, each with its own controller (the summary is the same
    /// for any number, timing aside).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

fn setup(c: &Common) -> anyhow::Result<Setup> {
    let cfg = match &c.config {
        Some(p) => SimConfig::from_file(p)?,
        None => SimConfig::default(),
    };
    let m = map::load(&c.map)?;
    Ok(Setup::new(m, cfg))
}

fn episodes(a: &EpisodesArgs) -> anyhow::Result<()> {
    if !(1..=8).contains(&a.cavs) {
        anyhow::bail!("--cavs {} out of range: 1 to 8 CAVs", a.cavs);
    }
    if a.episodes == 0 {
        anyhow::bail!("--episodes must be at least 1");
    }
    if a.threads == 0 {
        anyhow::bail!("--threads must be at least 1");
    }
    let setup = setup(&a.common)?;
    let make = || -> anyhow::Result<Box<dyn controllers::Controller + Send>> {
        if a.controller == "policy" {
            let dir = a.weights.as_ref().ok_or_else(|| {
                anyhow::anyhow!(
                    "--controller policy needs --weights DIR (left/straight/right.rsuw)"
                )
            })?;
            Ok(Box::new(hil_sim::sil::InProcess::load(
                &setup.map,
                dir,
                !a.no_safety,
            )?))
        } else {
            controller(&a.controller)
        }
    };
    let start = Instant::now();
    let progress = Progress::new(Mode::auto(!a.json), "episodes", a.episodes, "episodes");
    progress.set_message(format!(
        "{} · {} · {} CAV",
        setup.map.name, a.controller, a.cavs
    ));
    let results = episode::run_many(
        &setup, make, a.cavs, a.episodes, a.seed, a.threads, &progress,
    )?;
    progress.finish();
    let summary = episode::summary(
        &setup,
        &a.controller,
        a.cavs,
        a.seed,
        &results,
        start.elapsed().as_secs_f64(),
    );
    let mut out = std::io::stdout().lock();
    if a.json {
        writeln!(out, "{summary}")?;
    } else {
        writeln!(out, "{}", serde_json::to_string_pretty(&summary)?)?;
    }
    Ok(())
}

fn controller(name: &str) -> anyhow::Result<Box<dyn controllers::Controller + Send>> {
    controllers::by_name(name).ok_or_else(|| {
        anyhow::anyhow!(
            "unknown controller '{name}': expected one of {}, policy",
            controllers::NAMES.join(", ")
        )
    })
}

fn render(a: &RenderArgs) -> anyhow::Result<()> {
    if !(1..=8).contains(&a.cavs) {
        anyhow::bail!("--cavs {} out of range: 1 to 8 CAVs", a.cavs);
    }
    let setup = setup(&a.common)?;
    let mut ctl = controller(&a.controller)?;
    let (r, rec) = episode::run(&setup, ctl.as_mut(), a.cavs, a.seed, true);
    let rec = rec.ok_or_else(|| anyhow::anyhow!("the episode kept no recording"))?;
    let opts = hil_sim::render::RenderOptions {
        title: Some(format!(
            "{} · {} · {} CAV(s) · seed {} · {:?}",
            setup.map.name, a.controller, a.cavs, a.seed, r.outcome
        )),
        ..Default::default()
    };
    let svg = hil_sim::render::render_svg(&setup.map, &rec, &opts);
    std::fs::write(&a.out, svg)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", a.out.display()))?;
    eprintln!(
        "{}: {:?} after {:.1} s",
        a.out.display(),
        r.outcome,
        r.sim_time
    );
    Ok(())
}

fn dataset(a: &DatasetArgs) -> anyhow::Result<()> {
    if !(a.minutes.is_finite() && a.minutes > 0.0 && a.minutes <= 600.0) {
        anyhow::bail!(
            "--minutes {} out of range: more than 0, at most 600",
            a.minutes
        );
    }
    let setup = setup(&a.common)?;
    let duration = a.minutes * 60.0;
    let (rec, collision) = hil_sim::dataset::record_traffic(&setup, duration, a.seed);
    if let Some(c) = collision {
        eprintln!(
            "note: road users {} and {} collided at t = {:.1} s; the recording keeps them as driven",
            c.a, c.b, c.t
        );
    }
    let paths =
        hil_sim::dataset::write_recording(&a.out, a.recording_id, &rec, &Default::default())?;
    eprintln!(
        "{} tracks, {:.0} s -> {}",
        rec.tracks.len(),
        duration,
        paths.tracks.display()
    );
    Ok(())
}

fn map_file(m: &hil_sim::map::Map) -> anyhow::Result<runtime::mapfile::MapFile> {
    Ok(runtime::mapfile::MapFile::of(
        &m.route_map()?,
        m.id,
        &m.name,
        m.approaches.len() as u32,
    ))
}

fn export_map(a: &ExportMapArgs) -> anyhow::Result<()> {
    let m = map::load(&a.map)?;
    std::fs::write(&a.out, map_file(&m)?.to_json())
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", a.out.display()))?;
    eprintln!("{}: map {} (id {})", a.out.display(), m.name, m.id);
    Ok(())
}

/// A SIL session: the link, and the rsu serve it started (if it did).
struct Session {
    link: hil_sim::sil::SilLink,
    child: Option<hil_sim::sil::SpawnedRsu>,
    _dir: Option<TempDir>,
}

/// A directory removed on drop.
struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn open_session(
    setup: &Setup,
    weights: Option<&std::path::Path>,
    l: &LinkArgs,
) -> anyhow::Result<Session> {
    use hil_sim::sil::{SilLink, SilOptions, SpawnedRsu};
    use runtime::telemetry::Mode;
    if !(l.period_ms.is_finite() && l.period_ms >= 1.0 && l.period_ms <= 10_000.0) {
        anyhow::bail!("--period-ms {} out of range: 1 to 10000", l.period_ms);
    }
    if !(l.budget_ms.is_finite() && l.budget_ms > 0.0 && l.budget_ms <= l.period_ms) {
        anyhow::bail!(
            "--budget-ms {} out of range: more than 0, at most the period ({} ms)",
            l.budget_ms,
            l.period_ms
        );
    }
    let mode = if l.realtime {
        Mode::Realtime
    } else {
        Mode::Lockstep
    };
    let period = std::time::Duration::from_secs_f64(l.period_ms / 1e3);
    let (prefix, child, dir) = if l.connect {
        (
            l.service
                .clone()
                .unwrap_or_else(|| runtime::service::DEFAULT_PREFIX.into()),
            None,
            None,
        )
    } else {
        let weights = weights.ok_or_else(|| {
            anyhow::anyhow!("--weights DIR is needed to start rsu serve (or use --connect)")
        })?;
        let prefix = l
            .service
            .clone()
            .unwrap_or_else(|| format!("rsu-sil-{}", std::process::id()));
        let dir =
            TempDir(std::env::temp_dir().join(format!("hil-sim-{}", prefix.replace('/', "_"))));
        std::fs::create_dir_all(&dir.0)?;
        let map_path = dir.0.join("map.json");
        std::fs::write(&map_path, map_file(&setup.map)?.to_json())?;
        let rsu = hil_sim::sil::find_rsu(l.rsu.as_deref())?;
        let mut args: Vec<String> = vec![
            "--weights".into(),
            weights.display().to_string(),
            "--map".into(),
            map_path.display().to_string(),
            "--service".into(),
            prefix.clone(),
            if l.realtime {
                "--realtime"
            } else {
                "--lockstep"
            }
            .into(),
            "--period-ms".into(),
            l.period_ms.to_string(),
            "--budget-ms".into(),
            l.budget_ms.to_string(),
            "--inject-delay-ms".into(),
            l.inject_delay_ms.to_string(),
        ];
        if l.no_safety {
            args.push("--no-safety".into());
        }
        (prefix, Some(SpawnedRsu::start(&rsu, &args)?), Some(dir))
    };
    let answer_timeout = match mode {
        Mode::Lockstep => period * 3 / 2,
        Mode::Realtime => {
            std::time::Duration::from_secs_f64((l.budget_ms + 10.0).min(0.95 * l.period_ms) / 1e3)
        }
    };
    let link = SilLink::connect(
        SilOptions {
            prefix,
            mode,
            period,
            answer_timeout,
        },
        std::time::Duration::from_secs(30),
    )?;
    Ok(Session {
        link,
        child,
        _dir: dir,
    })
}

/// The SIL keys: the client's view, and the runtime's telemetry over this run.
fn sil_report(session: Session) -> anyhow::Result<serde_json::Value> {
    let Session {
        mut link,
        child,
        _dir,
    } = session;
    let tel = link.telemetry(std::time::Duration::from_secs(3));
    let final_line = match child {
        Some(c) => Some(c.stop()?),
        None => None,
    };
    let rt = |f: fn(&runtime::telemetry::Telemetry) -> serde_json::Value| {
        tel.as_ref().map_or(serde_json::Value::Null, f)
    };
    Ok(serde_json::json!({
        "ticks": rt(|t| t.counters.ticks.into()),
        "deadline_misses": rt(|t| t.counters.deadline_misses.into()),
        "fallbacks": rt(|t| t.counters.fallbacks.into()),
        "stale_frames": rt(|t| t.counters.stale_frames.into()),
        "rt_allocations": rt(|t| t.counters.rt_allocations.into()),
        "safety_overrides": rt(|t| t.counters.safety_overrides.into()),
        "safety_lane_corrections": rt(|t| t.counters.safety_lane_corrections.into()),
        "safety_clearings": rt(|t| t.counters.safety_clearings.into()),
        "tick_us": rt(|t| serde_json::json!(t.tick.summary())),
        "round_trip_us": serde_json::json!(link.stats.round_trip.summary()),
        "sil": serde_json::json!(link.stats),
        "rsu": rt(|t| serde_json::json!(t.to_json())),
        "rsu_final": final_line.unwrap_or(serde_json::Value::Null),
    }))
}

fn sil(a: &SilArgs) -> anyhow::Result<()> {
    if !(1..=8).contains(&a.cavs) {
        anyhow::bail!("--cavs {} out of range: 1 to 8 CAVs", a.cavs);
    }
    if a.episodes == 0 {
        anyhow::bail!("--episodes must be at least 1");
    }
    let setup = setup(&a.common)?;
    let mut session = open_session(&setup, a.weights.as_deref(), &a.link)?;
    let start = Instant::now();
    let progress = Progress::new(Mode::auto(!a.json), "sil", a.episodes, "episodes");
    progress.set_message(format!("{} · {} CAV", setup.map.name, a.cavs));
    let results = episode::run_seeds(
        &setup,
        &mut session.link,
        a.cavs,
        a.episodes,
        a.seed,
        &progress,
    );
    progress.finish();
    let mut s = episode::summary(
        &setup,
        "sil",
        a.cavs,
        a.seed,
        &results,
        start.elapsed().as_secs_f64(),
    );
    let extra = sil_report(session)?;
    if let (Some(o), serde_json::Value::Object(e)) = (s.as_object_mut(), extra) {
        o.extend(e);
    }
    let mut out = std::io::stdout().lock();
    if a.json {
        writeln!(out, "{s}")?;
    } else {
        writeln!(out, "{}", serde_json::to_string_pretty(&s)?)?;
    }
    Ok(())
}

/// The shipped weights, or seeded random ones (said so) until trained ones exist.
fn demo_weights() -> anyhow::Result<(PathBuf, bool)> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let shipped = root.join("weights").join("default");
    if ["left", "straight", "right"]
        .iter()
        .all(|r| shipped.join(format!("{r}.rsuw")).is_file())
    {
        return Ok((shipped, true));
    }
    let dir = root.join("target").join("demo-weights");
    let arch = runtime::policy::Architecture::default();
    let files = weights::Role::ALL.map(|role| runtime::policy::random_weights(role, 1, &arch));
    runtime::policy::write_dir(&dir, &files)?;
    Ok((dir, false))
}

/// Two lines from a shipped policy's provenance: how it was made, and how it measured on the
/// deployed code path (with the safety filter and without it) at the commit that measured it
/// (`rsu-train provenance` re-measures it when the code changes what the weights score).
fn provenance_lines(path: &std::path::Path) -> Option<[String; 2]> {
    let p: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()?;
    let rates = |key: &str| -> Option<String> {
        let by = p[key]["by_cavs"].as_array()?;
        let pct: Vec<String> = by
            .iter()
            .map(|e| {
                format!(
                    "{:.1}",
                    100.0 * e["failure_rate"].as_f64().unwrap_or(f64::NAN)
                )
            })
            .collect();
        Some(format!(
            "{} % at {} CAVs ({} episodes each)",
            pct.join(" / "),
            by.iter()
                .map(|e| e["cavs"].to_string())
                .collect::<Vec<_>>()
                .join(" / "),
            by.first()?["episodes"]
        ))
    };
    let measured_at = p["evaluated"]["commit"]
        .as_str()
        .or(p["commit"].as_str())?
        .get(..10)?;
    Some([
        format!(
            "made by `{}` at commit {}",
            p["command"].as_str()?,
            p["commit"].as_str()?.get(..10)?
        ),
        format!(
            "measured at commit {measured_at} on {}, seeds from 1: failure rate with the safety filter {}; the policy alone {}",
            p["eval"]["map"].as_str()?,
            rates("eval")?,
            rates("eval_policy_alone").unwrap_or_else(|| "not measured".into())
        ),
    ])
}

/// The rsu binary for the demo; under `cargo run`, builds it first (same profile).
fn demo_rsu() -> anyhow::Result<PathBuf> {
    if let Some(cargo) = std::env::var_os("CARGO") {
        let release = !cfg!(debug_assertions);
        let mut c = std::process::Command::new(cargo);
        c.args(["build", "-p", "runtime", "--bin", "rsu"]);
        if release {
            c.arg("--release");
        }
        eprintln!(
            "demo: building the rsu binary (cargo build{} -p runtime --bin rsu)",
            if release { " --release" } else { "" }
        );
        let st = c.status()?;
        if !st.success() {
            anyhow::bail!("cargo build -p runtime --bin rsu failed ({st})");
        }
    }
    hil_sim::sil::find_rsu(None)
}

fn demo_run(a: &DemoArgs) -> anyhow::Result<()> {
    let (weights, trained) = demo_weights()?;
    if trained {
        eprintln!("demo: shipped policy {}", weights.display());
        for line in provenance_lines(&weights.join("provenance.json"))
            .into_iter()
            .flatten()
        {
            eprintln!("demo: {line}");
        }
    } else {
        eprintln!(
            "demo: note: weights/default/ has no trained policy yet (issue 6); using seeded random \
             weights ({}), so expect the CAVs to drive badly — this shows the plumbing, not the policy",
            weights.display()
        );
    }
    let rsu = demo_rsu()?;
    let setup = Setup::new(map::load("cross4")?, SimConfig::default());
    let link = LinkArgs {
        lockstep: !a.realtime,
        realtime: a.realtime,
        connect: false,
        service: None,
        inject_delay_ms: 0,
        period_ms: 100.0,
        budget_ms: 50.0,
        no_safety: false,
        rsu: Some(rsu),
    };
    eprintln!(
        "demo: SIL on cross4 — hil-sim publishes a BEV frame per 100 ms of simulated time, rsu serve answers over iceoryx2 ({})",
        if a.realtime { "realtime, 10 Hz wall clock" } else { "lockstep" }
    );
    let mut session = open_session(&setup, Some(&weights), &link)?;
    let start = Instant::now();
    let mut rows = Vec::new();
    // The episode drawn: the 3-CAV row's first (seed 1), run with its recording kept.
    let mut drawn_episode = None;
    for cavs in 1..=3usize {
        eprintln!("demo: {} episodes with {cavs} CAV(s) …", a.episodes);
        let progress = Progress::new(Mode::auto(true), "demo", a.episodes, "episodes");
        progress.set_message(format!("cross4 · {cavs} CAV"));
        let mut results = Vec::new();
        let mut first = 1;
        if cavs == 3 && a.episodes > 0 {
            let (ep, rec) = episode::run(&setup, &mut session.link, cavs, 1, true);
            results.push(ep.clone());
            drawn_episode = Some((ep, rec));
            first = 2;
            progress.inc(1);
        }
        results.extend(episode::run_seeds(
            &setup,
            &mut session.link,
            cavs,
            a.episodes + 1 - first,
            first,
            &progress,
        ));
        progress.finish();
        rows.push((
            cavs,
            episode::summary(&setup, "sil", cavs, 1, &results, 0.0),
        ));
    }
    let wall = start.elapsed().as_secs_f64();
    let svg_path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("target")
        .join("demo")
        .join("cross4_3cavs_seed1.svg");
    let drawn = match drawn_episode {
        Some((ep, Some(rec))) => {
            let opts = hil_sim::render::RenderOptions {
                title: Some(format!(
                    "cross4 · SIL, {} policy · 3 CAVs · seed 1 · {:?}",
                    if trained { "shipped" } else { "random" },
                    ep.outcome
                )),
                ..Default::default()
            };
            let svg = hil_sim::render::render_svg(&setup.map, &rec, &opts);
            std::fs::create_dir_all(svg_path.parent().unwrap_or(&svg_path))
                .and_then(|()| std::fs::write(&svg_path, svg))
                .map(|()| ep)
                .map_err(|e| format!("cannot write {}: {e}", svg_path.display()))
        }
        Some((_, None)) => Err("the episode kept no recording".to_string()),
        None => Err("no 3-CAV episode ran".to_string()),
    };
    let r = sil_report(session)?;
    let mut out = std::io::stdout().lock();
    writeln!(
        out,
        "\nSIL demo on cross4, {} policy, {wall:.1} s",
        if trained {
            "shipped"
        } else {
            "RANDOM (untrained)"
        }
    )?;
    writeln!(
        out,
        "{:>5} {:>9} {:>8} {:>11} {:>9} {:>9} {:>16}",
        "CAVs", "episodes", "success", "collisions", "timeouts", "off-road", "mean travel (s)"
    )?;
    for (cavs, s) in &rows {
        let n = s["episodes"].as_u64().unwrap_or(0);
        let f = s["failures"].as_u64().unwrap_or(0);
        let tt = s["mean_travel_time_s"]
            .as_f64()
            .map_or("-".to_string(), |v| format!("{v:.2}"));
        let c = |k: &str| s[k].as_u64().unwrap_or(0);
        writeln!(
            out,
            "{cavs:>5} {n:>9} {:>8} {:>11} {:>9} {:>9} {tt:>16}",
            n - f,
            c("collisions"),
            c("timeouts"),
            c("off_road")
        )?;
    }
    let us = |v: &serde_json::Value| v.as_f64().map_or("-".to_string(), |x| format!("{x:.1} µs"));
    writeln!(out, "runtime: {} ticks ({} with CAVs: tick p50 {} / p99 {}), round trip p50 {} / p99 {}, {} deadline misses, {} safety overrides (braking), {} lane-guard corrections, {} junction clearings, {} RT allocations",
        r["ticks"], r["tick_us"]["count"], us(&r["tick_us"]["p50_us"]), us(&r["tick_us"]["p99_us"]),
        us(&r["round_trip_us"]["p50_us"]), us(&r["round_trip_us"]["p99_us"]),
        r["deadline_misses"], r["safety_overrides"], r["safety_lane_corrections"], r["safety_clearings"], r["rt_allocations"])?;
    match drawn {
        Ok(ep) => writeln!(
            out,
            "one episode drawn (3 CAVs, seed 1, {:?} after {:.1} s): {}",
            ep.outcome,
            ep.sim_time,
            std::fs::canonicalize(&svg_path)
                .unwrap_or(svg_path.clone())
                .display()
        )?,
        Err(e) => writeln!(out, "no episode drawn: {e}")?,
    }
    Ok(())
}

fn env_trace(a: &EnvTraceArgs) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&a.actions)
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.actions.display()))?;
    let actions: Vec<Vec<[f64; 2]>> = serde_json::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "{}: not a list of steps of [acceleration, steering rate] pairs: {e}",
            a.actions.display()
        )
    })?;
    let setup = setup(&a.common)?;
    let mut env = hil_sim::env::Env::new(&setup, a.cavs)?;
    env.set_time_limit_penalty(!a.no_time_limit_penalty);
    let mut out = std::io::stdout().lock();
    writeln!(out, "{}", hil_sim::env::trace_line(env.reset(a.seed)))?;
    for step in &actions {
        if env.last().done {
            break;
        }
        let step: Vec<[f32; 2]> = step.iter().map(|p| [p[0] as f32, p[1] as f32]).collect();
        writeln!(
            out,
            "{}",
            hil_sim::env::trace_line(env.step_until_observed(&step))
        )?;
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let demo = Cmd::Demo(DemoArgs {
        episodes: 4,
        realtime: false,
    });
    let r = match cli.cmd.as_ref().unwrap_or(&demo) {
        Cmd::Episodes(a) => episodes(a),
        Cmd::Render(a) => render(a),
        Cmd::Dataset(a) => dataset(a),
        Cmd::Sil(a) => sil(a),
        Cmd::ExportMap(a) => export_map(a),
        Cmd::Demo(a) => demo_run(a),
        Cmd::EnvTrace(a) => env_trace(a),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
