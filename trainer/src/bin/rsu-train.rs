//! `rsu-train`: training of the RSU's role policies.
//!
//! - `rsu-train offline --data DIR --out DIR [--config FILE] [--steps N] [--seed S] [--map M]`:
//!   the offline stage (CQL + BC per role) on the inD-format recordings in `DIR` (the real
//!   dataset, or `hil-sim dataset`'s synthetic ones). Writes `left.rsuw`, `straight.rsuw`,
//!   `right.rsuw`, a CSV log per role, `offline.svg` (the curves), `config.json` (the
//!   configuration used) and `summary.json`, and prints the summary on stdout. Progress goes to
//!   stderr. Exit 2 on bad input, with a message naming it.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, Subcommand};
use serde::{Deserialize, Serialize};
use weights::Role;

use hil_sim::reward::RewardWeights;
use trainer::cql::CqlConfig;
use trainer::offline::{self, LogRow, LOG_COLUMNS};
use trainer::plot;

#[derive(Parser)]
#[command(name = "rsu-train", about = "Training of the RSU's role policies")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Offline stage: CQL + BC per role from inD-format recordings.
    Offline(OfflineArgs),
}

#[derive(clap::Args)]
struct OfflineArgs {
    /// Directory of inD-format recordings (NN_recordingMeta.csv, NN_tracksMeta.csv,
    /// NN_tracks.csv).
    #[arg(long)]
    data: PathBuf,
    /// Output directory (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// JSON file overriding configuration fields: {"data": {...}, "cql": {...}, "reward": {...}}.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Gradient steps per role (overrides the configuration's `cql.steps`).
    #[arg(long)]
    steps: Option<usize>,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The junction the recordings were made at: cross4 | skew | PATH.net.xml:JUNCTION_ID.
    #[arg(long, default_value = "cross4")]
    map: String,
}

/// Everything configurable in the offline stage.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct OfflineConfig {
    /// How the data is assembled.
    data: offline::DataConfig,
    /// The learner's hyper-parameters.
    cql: CqlConfig,
    /// The reward's weights (hil_sim's, so training and evaluation score alike).
    reward: RewardWeights,
}

#[derive(Serialize)]
struct RoleSummary {
    train_transitions: usize,
    val_transitions: usize,
    steps: usize,
    seconds: f64,
    steps_per_s: f64,
    last: LogRow,
    reward_vs_dataset_pct: Option<f64>,
    reward_vs_dataset_ci95: Option<[f64; 2]>,
    replay: offline::RewardVsDataset,
}

#[derive(Serialize)]
struct Summary {
    command: &'static str,
    seed: u64,
    map: String,
    data: String,
    recordings: usize,
    recorded_minutes: f64,
    split: &'static str,
    train_scenes: usize,
    perturbed_scenes: usize,
    val_scenes: usize,
    skipped: trainer::scenes::Skipped,
    threads: usize,
    roles: std::collections::BTreeMap<&'static str, RoleSummary>,
    seconds_total: f64,
}

fn read_config(path: Option<&Path>) -> anyhow::Result<OfflineConfig> {
    let cfg: OfflineConfig = match path {
        None => OfflineConfig::default(),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read config {}", p.display()))?;
            serde_json::from_str(&text).with_context(|| format!("config {}", p.display()))?
        }
    };
    cfg.cql.validate()?;
    cfg.data.validate()?;
    cfg.reward
        .validate()
        .map_err(|e| anyhow::anyhow!("config: {e}"))?;
    Ok(cfg)
}

/// Progress on stderr: a redrawn bar on a terminal, a line every 10 % otherwise.
struct Progress {
    tty: bool,
    total: usize,
    label: String,
    started: Instant,
}

impl Progress {
    fn tick(&self, step: usize, q: f64, bc: f64) {
        let every = (self.total / 10).max(1);
        let redraw = (self.total / 200).max(1);
        if !(step == self.total
            || (self.tty && step.is_multiple_of(redraw))
            || step.is_multiple_of(every))
        {
            return;
        }
        let frac = step as f64 / self.total as f64;
        let width = 30;
        let done = (frac * width as f64) as usize;
        let rate = step as f64 / self.started.elapsed().as_secs_f64().max(1e-9);
        let line = format!(
            "{:<9} [{}{}] {step}/{} {:.0} steps/s  q {q:.3}  bc {bc:.4}",
            self.label,
            "#".repeat(done),
            " ".repeat(width - done),
            self.total,
            rate
        );
        let mut err = std::io::stderr().lock();
        if self.tty {
            let _ = write!(err, "\r{line}");
            if step == self.total {
                let _ = writeln!(err);
            }
        } else {
            let _ = writeln!(err, "{line}");
        }
    }
}

fn write_outputs(out: &Path, logs: &[(Role, Vec<LogRow>)]) -> anyhow::Result<()> {
    for (role, log) in logs {
        let mut csv = String::from(LOG_COLUMNS);
        csv.push('\n');
        for row in log {
            csv.push_str(&row.csv());
            csv.push('\n');
        }
        let p = out.join(format!("{}.csv", role.name()));
        std::fs::write(&p, csv).with_context(|| format!("cannot write {}", p.display()))?;
    }
    type Metric = (&'static str, fn(&LogRow) -> f64);
    let metrics: [Metric; 6] = [
        ("Q1 TD loss", |r| r.losses.q1_loss),
        ("Q2 TD loss", |r| r.losses.q2_loss),
        ("CQL term", |r| r.losses.cql),
        ("BC term ‖π(o) − a‖²", |r| r.losses.bc),
        ("actor loss", |r| r.losses.actor_loss),
        ("validation action MSE", |r| r.val_action_mse),
    ];
    let points: Vec<Vec<Vec<(f64, f64)>>> = metrics
        .iter()
        .map(|(_, f)| {
            logs.iter()
                .map(|(_, log)| log.iter().map(|r| (r.step as f64, f(r))).collect())
                .collect()
        })
        .collect();
    let panels: Vec<plot::Panel<'_>> = metrics
        .iter()
        .zip(&points)
        .map(|((title, _), per_role)| plot::Panel {
            title,
            x_label: "gradient step",
            series: logs
                .iter()
                .zip(per_role)
                .map(|((role, _), pts)| plot::Series {
                    name: role.name(),
                    points: pts,
                })
                .collect(),
        })
        .collect();
    let p = out.join("offline.svg");
    std::fs::write(
        &p,
        plot::svg("Offline stage: CQL + BC per role", &panels, 3),
    )
    .with_context(|| format!("cannot write {}", p.display()))?;
    Ok(())
}

fn run_offline(a: &OfflineArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let mut cfg = read_config(a.config.as_deref())?;
    if let Some(s) = a.steps {
        if s == 0 {
            anyhow::bail!("--steps must be at least 1");
        }
        cfg.cql.steps = s;
    }
    let map = hil_sim::map::load(&a.map).with_context(|| format!("--map {}", a.map))?;
    let routes = map
        .route_map()
        .with_context(|| format!("--map {}", a.map))?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let data = offline::load(
        &a.data,
        &routes,
        map.id,
        map.centre,
        &cfg.reward,
        &cfg.data,
        a.seed,
    )?;
    eprintln!(
        "{} recording(s), {:.1} min; {} training scenes (+{} perturbed copies), {} held out ({}); \
         transitions left/straight/right: {}/{}/{} train, {}/{}/{} validation",
        data.recordings.len(),
        data.recorded_s / 60.0,
        data.train_scenes,
        data.perturbed_scenes,
        data.val_scenes.len(),
        data.split,
        data.train[0].len(),
        data.train[1].len(),
        data.train[2].len(),
        data.val[0].len(),
        data.val[1].len(),
        data.val[2].len()
    );
    std::fs::write(
        a.out.join("config.json"),
        serde_json::to_string_pretty(&cfg)? + "\n",
    )?;
    let tty = std::io::stderr().is_terminal();
    let mut logs = Vec::new();
    let mut times = Vec::new();
    for role in Role::ALL {
        let t = Instant::now();
        let progress = Progress {
            tty,
            total: cfg.cql.steps,
            label: role.name().to_string(),
            started: t,
        };
        let (learner, log) = offline::train_role(role, &data, &cfg.cql, a.seed, |step, l| {
            progress.tick(step, l.q1_loss, l.bc)
        });
        times.push(offline::seconds_since(t));
        let file = offline::export(&learner.actor, role, &cfg.cql.hidden);
        let bytes = file
            .to_bytes()
            .map_err(|error| offline::OfflineError::Export { role, error })?;
        let p = a.out.join(format!("{}.rsuw", role.name()));
        std::fs::write(&p, bytes).with_context(|| format!("cannot write {}", p.display()))?;
        logs.push((role, log));
    }
    write_outputs(&a.out, &logs)?;
    // The files as the RSU loads them, and the replay through the runtime's forward pass.
    let mut policies = runtime::policy::load_dir(&a.out)
        .map_err(|e| anyhow::anyhow!("reading back {}: {e}", a.out.display()))?;
    let mut roles = std::collections::BTreeMap::new();
    for (i, (role, log)) in logs.into_iter().enumerate() {
        let replay = offline::reward_vs_dataset(
            &data,
            &routes,
            &cfg.reward,
            role,
            &mut policies[i],
            offline::role_seed(a.seed, role),
        );
        eprintln!(
            "{:<9} reward vs dataset {} over {} held-out scenes ({} through, {} collisions, {} \
             off road, {} timeouts)",
            role.name(),
            match (replay.pct, replay.ci95) {
                (Some(p), Some([lo, hi])) => format!("{p:.1} % [{lo:.1}, {hi:.1}]"),
                (Some(p), None) => format!("{p:.1} %"),
                _ => "n/a".into(),
            },
            replay.scenes,
            replay.through,
            replay.collisions,
            replay.off_road,
            replay.timeouts
        );
        roles.insert(
            role.name(),
            RoleSummary {
                train_transitions: data.train[i].len(),
                val_transitions: data.val[i].len(),
                steps: cfg.cql.steps,
                seconds: times[i],
                steps_per_s: cfg.cql.steps as f64 / times[i].max(1e-9),
                last: log.last().copied().unwrap_or_default(),
                reward_vs_dataset_pct: replay.pct,
                reward_vs_dataset_ci95: replay.ci95,
                replay,
            },
        );
    }
    let summary = Summary {
        command: "offline",
        seed: a.seed,
        map: a.map.clone(),
        data: a.data.display().to_string(),
        recordings: data.recordings.len(),
        recorded_minutes: data.recorded_s / 60.0,
        split: data.split,
        train_scenes: data.train_scenes,
        perturbed_scenes: data.perturbed_scenes,
        val_scenes: data.val_scenes.len(),
        skipped: data.skipped,
        threads: cfg.cql.threads,
        roles,
        seconds_total: offline::seconds_since(started),
    };
    let json = serde_json::to_string_pretty(&summary)?;
    std::fs::write(a.out.join("summary.json"), json.clone() + "\n")?;
    println!("{json}");
    Ok(())
}

fn main() {
    let cli = Cli::parse();
    let result = match &cli.cmd {
        Cmd::Offline(a) => run_offline(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}
