//! `rsu-train`: training of the RSU's role policies.
//!
//! - `rsu-train offline --data DIR --out DIR [--config FILE] [--steps N] [--seed S] [--map M]`:
//!   the offline stage (CQL + BC per role) on the inD-format recordings in `DIR` (the real
//!   dataset, or `hil-sim dataset`'s synthetic ones). Writes `left.rsuw`, `straight.rsuw`,
//!   `right.rsuw`, a CSV log per role, `offline.svg` (the curves), `config.json` (the
//!   configuration used) and `summary.json`, and prints the summary on stdout. Progress goes to
//!   stderr. Exit 2 on bad input, with a message naming it.
//! - `rsu-train online --init DIR --out DIR [--config FILE] [--episodes N] [--seed S]
//!   [--no-pretrain] [--no-attention] [--shared-actor]`: the online stage (MAPPO, see
//!   `trainer::mappo`) from the offline actors in `--init`. Writes `left/straight/right.rsuw`,
//!   `online.csv` (one row per update), `online.svg` (reward and success rate over episodes,
//!   losses, explained variance), `tensors.csv` and `tensors.svg` (how far each update moved
//!   each actor tensor), `config.json`, `summary.json` (with the run's budget: agent-steps,
//!   gradient steps, summed learning rate, throughput) and `checkpoints/ep_NNNNN/` (valid
//!   weight files).
//! - `rsu-train dagger (--init DIR | --no-pretrain) --out DIR [--config FILE] [--seed S]`: DAgger
//!   (ours, see `trainer::dagger`) from the actors in `--init` (or, with `--no-pretrain`, from
//!   fresh actors of the online stage's architecture): the actors drive, the plant's privileged
//!   expert labels every state they visit, and they are fitted to all labels so far. Writes
//!   `left/straight/right.rsuw`, `dagger.csv` (one row per iteration), `config.json` and
//!   `summary.json`.
//! - `rsu-train all --out DIR [--preset full|quick] [--config FILE] [--seed S]`: the whole
//!   pipeline from nothing with one seed — synthetic recordings (`DIR/data`), offline
//!   (`DIR/offline`), DAgger from the offline actors when `dagger.iterations` > 0, as in both
//!   presets (`DIR/dagger`), online from the DAgger actors, or the offline ones when DAgger is off
//!   (`DIR/online`), and `DIR/policy/` with the three weight files and `provenance.json`
//!   (command, seed, preset, commit, configuration, times, the stage summaries, and an evaluation
//!   on the deployed code path at 1, 2 and 3 CAVs on the configuration's `map`, seed 1: `eval`
//!   with the safety filter and `eval_policy_alone` without it). `--preset` picks the budget
//!   (`full`, the default, or `quick`) and `--config` is laid over it field by field; every
//!   stage's configuration is checked before the first stage runs.
//! - `rsu-train provenance --weights DIR [--episodes E]`: re-measures `DIR/provenance.json`
//!   with the code as it is, for when the runtime, the filter or the plant change what the
//!   shipped weights score: `eval` and `eval_policy_alone` as `all` measures them, `files` (each
//!   weight file's size, CRC-32 and layout hash) and `evaluated` (the commit and command of this
//!   measurement). The training record (command, commit, configuration, stage summaries) stays.
//! - `rsu-train eval --weights DIR --map M --cavs N --episodes E --seed S [--no-safety]
//!   [--threads T] [--config FILE] [--json]`: the policy on the deployed code path (the
//!   runtime in-process drives seeded hil_sim episodes; see `trainer::eval`), one summary object
//!   on stdout. Exit 2 on bad input.
//!
//! Every stage's progress goes to stderr through [`hil_sim::progress`]: a bar on a terminal, a
//! plain line now and then otherwise, nothing from `eval --json`. Results (warnings, the
//! offline stage's replay lines, `error: …`) stay plain lines; stdout carries only the summary.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, Subcommand};
use serde::{Deserialize, Serialize};
use weights::Role;

use hil_sim::progress::{Mode, Progress};
use hil_sim::reward::RewardWeights;
use trainer::cql::CqlConfig;
use trainer::offline::{self, LogRow, LOG_COLUMNS};
use trainer::online::{OnlineConfig, OnlineRow, ONLINE_COLUMNS};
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
    /// Evaluation on the deployed code path: the runtime in-process drives seeded episodes.
    Eval(EvalArgs),
    /// Online stage: MAPPO in hil_sim from the offline actors.
    Online(OnlineArgs),
    /// DAgger (ours): imitation of the plant's expert on the actors' own states.
    Dagger(DaggerArgs),
    /// The whole pipeline from nothing: synthetic recordings, offline, DAgger, online, export,
    /// evaluation.
    All(AllArgs),
    /// Re-measures a policy directory's provenance with the code as it is: its evaluation and
    /// its weight files' sizes, CRC-32s and layout hashes (the training record stays).
    Provenance(ProvenanceArgs),
}

#[derive(clap::Args)]
struct ProvenanceArgs {
    /// Policy directory: left/straight/right.rsuw and the provenance.json that `rsu-train all`
    /// wrote beside them (rewritten in place, e.g. weights/default).
    #[arg(long)]
    weights: PathBuf,
    /// Episodes per CAV count and filter setting [default: the provenance's
    /// `config.eval_episodes`].
    #[arg(long)]
    episodes: Option<u64>,
}

#[derive(clap::Args)]
struct DaggerArgs {
    /// The actors to start from (an offline stage's output, or any policy directory).
    #[arg(long, required_unless_present = "no_pretrain")]
    init: Option<PathBuf>,
    /// Ablation: start from fresh actors of the online stage's architecture instead.
    #[arg(long, conflicts_with = "init")]
    no_pretrain: bool,
    /// Output directory: left/straight/right.rsuw (the kept iteration's actors), dagger.csv
    /// (one row per iteration), config.json and summary.json.
    #[arg(long)]
    out: PathBuf,
    /// JSON file overriding fields of {"dagger": {...}, "online": {...}}: the stage's settings,
    /// and the online stage's maps, curriculum, actor architecture and plant.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

/// `rsu-train dagger`'s configuration.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct DaggerStageConfig {
    dagger: trainer::dagger::DaggerConfig,
    online: OnlineConfig,
}

const DAGGER_COLUMNS: &str =
    "iteration,beta,cavs,new_rows,rows,rollout_success_rate,loss,val_loss_before,val_loss,\
eval_success_rate,eval_collisions,eval_off_road,eval_timeouts,rollout_s,fit_s,eval_s";

fn run_dagger_stage(
    cfg: &trainer::dagger::DaggerConfig,
    online: &OnlineConfig,
    init: Option<&Path>,
    out: &Path,
    seed: u64,
) -> anyhow::Result<(serde_json::Value, [weights::WeightFile; 3])> {
    let started = Instant::now();
    let files = match init {
        Some(dir) => Some(
            runtime::policy::read_dir(dir)
                .map_err(|e| anyhow::anyhow!("--init {}: {e}", dir.display()))?,
        ),
        None => None,
    };
    let (setups, warnings) = trainer::online::load_maps(online)?;
    for w in &warnings {
        eprintln!("warning: {w}");
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let stage = serde_json::json!({"dagger": cfg, "online": online});
    std::fs::write(
        out.join("config.json"),
        serde_json::to_string_pretty(&stage)? + "\n",
    )?;
    let mut csv = String::from(DAGGER_COLUMNS);
    csv.push('\n');
    let progress = Progress::new(
        Mode::auto(true),
        "dagger",
        cfg.iterations as u64,
        "iterations",
    );
    let result = trainer::dagger::run(cfg, &online.mappo, &setups, files.as_ref(), seed, |r| {
        progress.set_message(format!(
            "β {:.2} · {} CAV · {} rows · loss {:.4} (held out {:.4}) · rollouts {:.0} % · \
             alone {:.1} % ({} coll, {} off, {} timeout)",
            r.beta,
            r.cavs,
            r.rows,
            r.loss,
            r.val_loss,
            100.0 * r.rollout_success_rate,
            100.0 * r.eval_success_rate,
            r.eval_failures[0],
            r.eval_failures[1],
            r.eval_failures[2],
        ));
        progress.inc(1);
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{:.3},{:.3},{:.3}\n",
            r.iteration,
            r.beta,
            r.cavs,
            r.new_rows,
            r.rows,
            r.rollout_success_rate,
            r.loss,
            r.val_loss_before,
            r.val_loss,
            r.eval_success_rate,
            r.eval_failures[0],
            r.eval_failures[1],
            r.eval_failures[2],
            r.seconds[0],
            r.seconds[1],
            r.seconds[2]
        ));
    })?;
    progress.finish();
    let csv_path = out.join("dagger.csv");
    std::fs::write(&csv_path, csv)
        .with_context(|| format!("cannot write {}", csv_path.display()))?;
    write_policy(out, &result.files)?;
    let summary = serde_json::json!({
        "command": "dagger",
        "seed": seed,
        "init": init.map(|p| p.display().to_string()),
        "iterations": result.rows.len(),
        "kept_iteration": result.kept,
        "initial_eval_success_rate": result.initial_eval_success_rate,
        "rows": result.rows,
        "maps_left_out": warnings,
        "seconds_total": offline::seconds_since(started),
    });
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)? + "\n",
    )?;
    Ok((summary, result.files))
}

fn run_dagger(a: &DaggerArgs) -> anyhow::Result<serde_json::Value> {
    let cfg = match &a.config {
        None => DaggerStageConfig::default(),
        Some(p) => read_over(p, DaggerStageConfig::default())?,
    };
    cfg.dagger.validate()?;
    if cfg.dagger.iterations == 0 {
        anyhow::bail!(
            "config field `dagger.iterations`: 0 switches the stage off; give at least 1"
        );
    }
    validate_online(&cfg.online)?;
    Ok(run_dagger_stage(&cfg.dagger, &cfg.online, a.init.as_deref(), &a.out, a.seed)?.0)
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
    /// The junction the recordings were made at: cross4 | skew | TOWN:JUNCTION_ID (a built-in
    /// CARLA town: town01 … town07, town10hd; e.g. town03:730) | PATH.net.xml:JUNCTION_ID.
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
    restart_scenes: usize,
    val_scenes: usize,
    skipped: trainer::scenes::Skipped,
    threads: usize,
    roles: std::collections::BTreeMap<&'static str, RoleSummary>,
    seconds_total: f64,
}

/// The offline stage's configuration: the file's fields laid over the defaults, objects field by
/// field, so `{"data": {"bev": {"pos_noise_m": 0.2}}}` keeps the offline BEV's other defaults
/// (its 0 false detections among them).
fn read_config(path: Option<&Path>) -> anyhow::Result<OfflineConfig> {
    let cfg = match path {
        None => OfflineConfig::default(),
        Some(p) => read_over(p, OfflineConfig::default())?,
    };
    validate_offline(&cfg)?;
    Ok(cfg)
}

/// The JSON object in file `p` laid over `base` ([`overlay`]), then read back, so every field
/// the file does not name keeps `base`'s value; anything but an object is refused.
fn read_over<T: Serialize + serde::de::DeserializeOwned>(p: &Path, base: T) -> anyhow::Result<T> {
    let text = std::fs::read_to_string(p)
        .with_context(|| format!("cannot read config {}", p.display()))?;
    let over: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("config {}", p.display()))?;
    if !over.is_object() {
        anyhow::bail!("config {}: must be a JSON object {{…}}", p.display());
    }
    let mut v = serde_json::to_value(base)?;
    overlay(&mut v, over);
    serde_json::from_value(v).with_context(|| format!("config {}", p.display()))
}

fn validate_offline(cfg: &OfflineConfig) -> anyhow::Result<()> {
    cfg.cql.validate()?;
    cfg.data.validate()?;
    cfg.reward
        .validate()
        .map_err(|e| anyhow::anyhow!("config: {e}"))?;
    Ok(())
}

fn validate_online(cfg: &OnlineConfig) -> anyhow::Result<()> {
    cfg.mappo.validate()?;
    cfg.sim
        .validate()
        .map_err(|e| anyhow::anyhow!("config: sim: {e}"))?;
    Ok(())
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

fn run_offline(a: &OfflineArgs) -> anyhow::Result<serde_json::Value> {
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
        "{} recording(s), {:.1} min; {} training scenes (+{} perturbed, +{} restart copies), {} held \
         out ({}); \
         transitions left/straight/right: {}/{}/{} train, {}/{}/{} validation",
        data.recordings.len(),
        data.recorded_s / 60.0,
        data.train_scenes,
        data.perturbed_scenes,
        data.restart_scenes,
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
    let mut logs = Vec::new();
    let mut times = Vec::new();
    let total = cfg.cql.steps;
    // The losses in the message are formatted 200 times a run, not every step.
    let redraw = (total / 200).max(1);
    for role in Role::ALL {
        let t = Instant::now();
        let progress = Progress::new(
            Mode::auto(true),
            &format!("offline {}", role.name()),
            total as u64,
            "steps",
        );
        let mut snapshot_error = None;
        let (learner, log) = offline::train_role(role, &data, &cfg.cql, a.seed, |step, l, c| {
            if step.is_multiple_of(redraw) || step == total {
                progress.set_message(format!("q {:.3} · bc {:.4}", l.q1_loss, l.bc));
            }
            progress.set_position(step as u64);
            let every = cfg.cql.snapshot_every;
            if every > 0 && step % every == 0 && snapshot_error.is_none() {
                let dir = a.out.join("snapshots").join(step.to_string());
                if let Err(e) = write_actor(&dir, c.exported(), role, &cfg.cql.hidden) {
                    snapshot_error = Some(e);
                }
            }
        });
        progress.finish();
        if let Some(e) = snapshot_error {
            return Err(e);
        }
        times.push(offline::seconds_since(t));
        write_actor(&a.out, learner.exported(), role, &cfg.cql.hidden)?;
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
        restart_scenes: data.restart_scenes,
        val_scenes: data.val_scenes.len(),
        skipped: data.skipped,
        threads: cfg.cql.threads,
        roles,
        seconds_total: offline::seconds_since(started),
    };
    let json = serde_json::to_string_pretty(&summary)?;
    std::fs::write(a.out.join("summary.json"), json + "\n")?;
    Ok(serde_json::to_value(&summary)?)
}

/// Writes `actor` as `DIR/ROLE.rsuw`, creating `dir` if needed.
fn write_actor(
    dir: &Path,
    actor: &trainer::cql::Actor<f32>,
    role: Role,
    hidden: &[usize],
) -> anyhow::Result<()> {
    let bytes = offline::export(actor, role, hidden)
        .to_bytes()
        .map_err(|error| offline::OfflineError::Export { role, error })?;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let p = dir.join(format!("{}.rsuw", role.name()));
    std::fs::write(&p, bytes).with_context(|| format!("cannot write {}", p.display()))
}

#[derive(clap::Args)]
struct EvalArgs {
    /// Directory with left.rsuw, straight.rsuw and right.rsuw.
    #[arg(long)]
    weights: PathBuf,
    /// cross4 | skew | TOWN:JUNCTION_ID (a built-in CARLA town: town01 … town07, town10hd; e.g.
    /// town03:730) | PATH.net.xml:JUNCTION_ID
    #[arg(long, default_value = "cross4")]
    map: String,
    /// CAVs per episode (1–8).
    #[arg(long, default_value_t = 1)]
    cavs: usize,
    /// Episodes to run.
    #[arg(long, default_value_t = 100)]
    episodes: u64,
    /// Seed of the first episode; episode i uses seed + i (as in `hil-sim episodes`).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Switch the runtime's safety filter off.
    #[arg(long)]
    no_safety: bool,
    /// Threads, each with its own controller (the summary is the same for any number, timing
    /// aside).
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// JSON file overriding fields of hil_sim's configuration.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print one JSON object on one line instead of pretty-printed.
    #[arg(long)]
    json: bool,
}

fn run_eval(a: &EvalArgs) -> anyhow::Result<()> {
    let opts = trainer::eval::EvalOptions {
        weights: a.weights.clone(),
        map: a.map.clone(),
        cavs: a.cavs,
        episodes: a.episodes,
        seed: a.seed,
        safety: !a.no_safety,
        threads: a.threads,
        config: a.config.clone(),
        progress: !a.json,
    };
    let summary = trainer::eval::evaluate(&opts)?;
    let mut out = std::io::stdout().lock();
    if a.json {
        writeln!(out, "{summary}")?;
    } else {
        writeln!(out, "{}", serde_json::to_string_pretty(&summary)?)?;
    }
    Ok(())
}

#[derive(clap::Args)]
struct OnlineArgs {
    /// Directory with the offline actors left.rsuw, straight.rsuw and right.rsuw (not needed
    /// with --no-pretrain).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Output directory (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// JSON file overriding configuration fields: {"mappo": {...}, "sim": {...}}.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Training episodes (overrides `mappo.episodes`).
    #[arg(long)]
    episodes: Option<usize>,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Ablation: fresh actors, online training only.
    #[arg(long)]
    no_pretrain: bool,
    /// Ablation: no self-attention branch in actors and critic.
    #[arg(long)]
    no_attention: bool,
    /// Ablation: one actor for every role.
    #[arg(long)]
    shared_actor: bool,
}

fn read_online_config(a: &OnlineArgs) -> anyhow::Result<OnlineConfig> {
    let mut cfg: OnlineConfig = match &a.config {
        None => OnlineConfig::default(),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read config {}", p.display()))?;
            serde_json::from_str(&text).with_context(|| format!("config {}", p.display()))?
        }
    };
    if let Some(n) = a.episodes {
        if n == 0 {
            anyhow::bail!("--episodes must be at least 1");
        }
        if let Some(b) = cfg.mappo.agent_steps {
            anyhow::bail!(
                "--episodes {n} and the config's mappo.agent_steps {b} are two budgets: give one"
            );
        }
        cfg.mappo.episodes = n;
    }
    cfg.mappo.attention &= !a.no_attention;
    cfg.mappo.shared_actor |= a.shared_actor;
    validate_online(&cfg)?;
    Ok(cfg)
}

fn write_policy(dir: &Path, files: &[weights::WeightFile; 3]) -> anyhow::Result<()> {
    runtime::policy::write_dir(dir, files)
        .with_context(|| format!("cannot write the policy to {}", dir.display()))
}

fn write_online_log(out: &Path, rows: &[OnlineRow]) -> anyhow::Result<()> {
    let mut csv = String::from(ONLINE_COLUMNS);
    csv.push('\n');
    for r in rows {
        csv.push_str(&r.csv());
        csv.push('\n');
    }
    let p = out.join("online.csv");
    std::fs::write(&p, csv).with_context(|| format!("cannot write {}", p.display()))?;
    type Metric = (&'static str, fn(&OnlineRow) -> f64);
    let metrics: [Metric; 8] = [
        ("episode reward per CAV", |r| r.reward),
        ("success rate", |r| r.success_rate),
        ("critic loss", |r| r.stats.critic_loss),
        ("actor loss", |r| r.stats.actor_loss),
        ("entropy", |r| r.stats.entropy),
        ("approx. KL", |r| r.stats.approx_kl),
        ("explained variance of the returns", |r| {
            r.stats.explained_variance.max(-1.0)
        }),
        ("clip fraction", |r| r.stats.clip_frac),
    ];
    let points: Vec<Vec<(f64, f64)>> = metrics
        .iter()
        .map(|(_, f)| rows.iter().map(|r| (r.episodes as f64, f(r))).collect())
        .collect();
    // Moving averages over the last 5 updates, for the two curves of the paper's Fig. 5.
    let smooth: Vec<Vec<(f64, f64)>> = points[..2]
        .iter()
        .map(|pts| {
            (0..pts.len())
                .map(|i| {
                    let w = &pts[i.saturating_sub(4)..=i];
                    (
                        pts[i].0,
                        w.iter().map(|p| p.1).sum::<f64>() / w.len() as f64,
                    )
                })
                .collect()
        })
        .collect();
    // The deployed (deterministic) policy on fixed seeds, where evaluated.
    let evals: [Vec<(f64, f64)>; 2] = [
        rows.iter()
            .filter_map(|r| Some((r.episodes as f64, r.eval_reward?)))
            .collect(),
        rows.iter()
            .filter_map(|r| Some((r.episodes as f64, r.eval_success_rate?)))
            .collect(),
    ];
    let panels: Vec<plot::Panel<'_>> = metrics
        .iter()
        .zip(&points)
        .enumerate()
        .map(|(i, ((title, _), pts))| {
            let mut series = vec![plot::Series {
                name: "per update",
                points: pts,
            }];
            if let Some(sm) = smooth.get(i) {
                series.push(plot::Series {
                    name: "mean of 5 updates",
                    points: sm,
                });
            }
            if let Some(ev) = evals.get(i) {
                series.push(plot::Series {
                    name: "deterministic policy, evaluation seeds",
                    points: ev,
                });
            }
            plot::Panel {
                title,
                x_label: "training episodes",
                series,
            }
        })
        .collect();
    let p = out.join("online.svg");
    std::fs::write(&p, plot::svg("Online stage: MAPPO", &panels, 2))
        .with_context(|| format!("cannot write {}", p.display()))?;
    write_tensor_log(out, rows)
}

/// The smallest RMS change `tensors.svg` draws (−9 on its log10 axis): a tensor that did not
/// move at all is drawn there.
const TENSOR_FLOOR: f64 = 1e-9;

/// The actors' tensors plotted in `tensors.svg`: the trunk, the head and the attention branch.
const PLOTTED_TENSORS: [&str; 6] = [
    "trunk.0.weight",
    "trunk.1.weight",
    "head.weight",
    "embed.veh.weight",
    "attn.v.weight",
    "attn.out.weight",
];

/// `tensors.csv` (per update, actor and tensor: the RMS change and the RMS after it) and
/// `tensors.svg` (log10 of the RMS change per update of the main tensors, a panel per actor, and
/// the critic's; a change of 0 at [`TENSOR_FLOOR`]), so a tensor that does not train shows.
fn write_tensor_log(out: &Path, rows: &[OnlineRow]) -> anyhow::Result<()> {
    let mut csv = String::from("update,episodes,actor,tensor,rms_change,rms\n");
    for r in rows {
        for t in &r.stats.tensors {
            csv.push_str(&format!(
                "{},{},{},{},{:.6e},{:.6e}\n",
                r.update, r.episodes, t.actor, t.tensor, t.rms_change, t.rms
            ));
        }
    }
    let p = out.join("tensors.csv");
    std::fs::write(&p, csv).with_context(|| format!("cannot write {}", p.display()))?;
    // A change of exactly 0 (no gradient reached the tensor) is drawn at the floor, not left
    // out: it is what the plot is for.
    let log = |x: f64| x.max(TENSOR_FLOOR).log10();
    let mut actors: Vec<&str> = Vec::new();
    for t in rows.iter().flat_map(|r| &r.stats.tensors) {
        if !actors.contains(&t.actor.as_str()) {
            actors.push(&t.actor);
        }
    }
    let curves: Vec<Vec<Vec<(f64, f64)>>> = actors
        .iter()
        .map(|&a| {
            PLOTTED_TENSORS
                .iter()
                .map(|&name| {
                    rows.iter()
                        .filter(|r| r.stats.actors_trained)
                        .filter_map(|r| {
                            let t = r
                                .stats
                                .tensors
                                .iter()
                                .find(|t| t.actor == a && t.tensor == name)?;
                            Some((r.episodes as f64, log(t.rms_change)))
                        })
                        .collect()
                })
                .collect()
        })
        .collect();
    let critic: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| (r.episodes as f64, log(r.stats.critic_rms_change)))
        .collect();
    let titles: Vec<String> = actors
        .iter()
        .map(|a| format!("{a} actor: log10 RMS change per update (−9: none)"))
        .collect();
    let mut panels: Vec<plot::Panel<'_>> = curves
        .iter()
        .zip(&titles)
        .map(|(per, title)| plot::Panel {
            title,
            x_label: "training episodes",
            series: PLOTTED_TENSORS
                .iter()
                .zip(per)
                .map(|(&name, pts)| plot::Series { name, points: pts })
                .collect(),
        })
        .collect();
    panels.push(plot::Panel {
        title: "critic: log10 RMS change per update",
        x_label: "training episodes",
        series: vec![plot::Series {
            name: "all parameters",
            points: &critic,
        }],
    });
    let p = out.join("tensors.svg");
    std::fs::write(
        &p,
        plot::svg(
            "Online stage: how far each update moved each tensor",
            &panels,
            2,
        ),
    )
    .with_context(|| format!("cannot write {}", p.display()))?;
    Ok(())
}

fn run_online(a: &OnlineArgs) -> anyhow::Result<serde_json::Value> {
    let started = Instant::now();
    let cfg = read_online_config(a)?;
    let init = match (&a.init, a.no_pretrain) {
        (_, true) => None,
        (Some(dir), false) => Some(
            runtime::policy::read_dir(dir)
                .map_err(|e| anyhow::anyhow!("--init {}: {e}", dir.display()))?,
        ),
        (None, false) => {
            anyhow::bail!("--init DIR (the offline actors) is needed, or --no-pretrain")
        }
    };
    let (setups, warnings) = trainer::online::load_maps(&cfg)?;
    for w in &warnings {
        eprintln!("warning: {w}");
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    std::fs::write(
        a.out.join("config.json"),
        serde_json::to_string_pretty(&cfg)? + "\n",
    )?;
    let (total, unit) = match cfg.mappo.agent_steps {
        Some(b) => (b, "agent-steps"),
        None => (cfg.mappo.episodes, "episodes"),
    };
    let progress = Progress::new(Mode::auto(true), "online", total as u64, unit);
    let every = cfg.mappo.checkpoint_every;
    let mut rows: Vec<OnlineRow> = Vec::new();
    let mut steps_done = 0usize;
    let learner =
        trainer::online::run_on(&cfg, &setups, init.as_ref(), a.seed, |learner, row| {
            rows.push(row.clone());
            let prev = row.episodes - row.batch_episodes;
            if every > 0 && row.episodes / every > prev / every {
                let dir = a
                    .out
                    .join("checkpoints")
                    .join(format!("ep_{:05}", row.episodes));
                write_policy(&dir, &learner.export())?;
            }
            write_online_log(&a.out, &rows)?;
            steps_done += row.stats.transitions;
            progress.set_message(format!(
            "update {}{} · {} · {} CAV · reward {:.2} · success {:.0} %{}{} · kl {:.4} · σ {:.3}",
            row.update,
            cfg.mappo
                .agent_steps
                .map_or(String::new(), |_| format!(" · {} episodes", row.episodes)),
            row.map,
            row.cavs,
            row.reward,
            100.0 * row.success_rate,
            row.eval_success_rate
                .map_or(String::new(), |x| format!(" (deterministic {:.0} %)", 100.0 * x)),
            row.select_score
                .map_or(String::new(), |x| format!(" · selection score {:.0} %", 100.0 * x)),
            row.stats.approx_kl,
            row.stats.std,
        ));
            // The last update may pass an agent-step budget: the bar stops at its total.
            progress.set_position(match cfg.mappo.agent_steps {
                Some(_) => steps_done.min(total),
                None => row.episodes,
            } as u64);
            Ok(())
        })?;
    progress.finish();
    write_policy(&a.out, &learner.export())?;
    let tail = &rows[rows.len() - rows.len().div_ceil(10)..];
    let tail_eps: usize = tail.iter().map(|r| r.batch_episodes).sum();
    let tail_success: f64 = tail
        .iter()
        .map(|r| r.success_rate * r.batch_episodes as f64)
        .sum::<f64>()
        / tail_eps.max(1) as f64;
    let summary = serde_json::json!({
        "command": "online",
        "seed": a.seed,
        "init": a.init.as_ref().map(|p| p.display().to_string()),
        "pretrained": init.is_some(),
        "attention": cfg.mappo.attention,
        "shared_actor": cfg.mappo.shared_actor,
        "episodes": rows.last().map_or(0, |r| r.episodes),
        "updates": rows.len(),
        "maps_left_out": warnings,
        "last_tenth_episodes": tail_eps,
        "last_tenth_success_rate": tail_success,
        "selected": learner.selected,
        "budget": trainer::online::budget(&rows),
        "seconds_total": offline::seconds_since(started),
    });
    let json = serde_json::to_string_pretty(&summary)?;
    std::fs::write(a.out.join("summary.json"), json + "\n")?;
    Ok(summary)
}

#[derive(clap::Args)]
struct AllArgs {
    /// Output directory: data/, offline/, dagger/ (when switched on), online/ and policy/ (the
    /// three weight files and provenance.json) are made in it.
    #[arg(long)]
    out: PathBuf,
    /// JSON file overriding fields of the pipeline's configuration: {"recordings", "minutes",
    /// "map", "offline": {...}, "dagger": {...}, "online": {...}, "eval_episodes"}.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The one seed of the whole pipeline.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The training budget: `full` (the default; the budget the shipped weights come from) or
    /// `quick` (a quarter of the recordings, 3,000 offline steps per role, 4 DAgger iterations
    /// of 96 episodes, 960 online episodes, 500 evaluation episodes per CAV count: for checks).
    /// `--config` is laid over it.
    #[arg(long, value_enum, default_value_t = Preset::Full)]
    preset: Preset,
}

/// A training budget of `rsu-train all` ([`AllConfig::preset`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
enum Preset {
    /// The pipeline's defaults.
    Full,
    /// A smaller budget for checks (at most 15 minutes on this project's 2-core machine).
    Quick,
}

/// The whole pipeline's configuration (`rsu-train all`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct AllConfig {
    /// Synthetic recordings to make. The default, 48 of 10 minutes (8 hours), is what the offline
    /// actors need: on the same 3,000 gradient steps per role, 0.5 / 2 / 8 hours of recordings
    /// gave 34.9 / 19.6 / 12.3 % failures at 1 CAV (cross4, 1,000 seeds, safety filter on; a
    /// second 8-hour run on other recordings 27.2 %; docs/EXPERIMENTS.md, 2026-12-16 to 2026-12-17).
    recordings: u32,
    /// Minutes of traffic in each.
    minutes: f64,
    /// The junction of the recordings and of the evaluation.
    map: String,
    /// The offline stage: the stage's defaults, but 5,000 gradient steps per role instead of
    /// 3,000, and the averaged actor written every 1,000 (`offline/snapshots/`). On 8 hours of
    /// recordings the averaged actor was still improving at 3,000 steps: 71 / 55 / 43 / 29 /
    /// 21 % failures at 1 CAV after 1,000 … 3,000 (cross4, 1,000 seeds, filter on).
    offline: OfflineConfig,
    /// The DAgger stage between the offline and the online one (ours, not the paper's; see
    /// `trainer::dagger`): 8 iterations of 1,536 episodes, 2 epochs each over at most 4 M rows
    /// per actor (`iterations` 0 switches it off: the ablation). With observation layout v2, 8 ×
    /// 192 episodes took the pipeline's policy alone from 23.0 / 46.5 / 69.1 % failures without
    /// it (v1) to 3.5 / 8.6 / 10.4 % at 1 / 2 / 3 CAVs (Table I's seeds 1–1,000); 8× the
    /// episodes raised the stage's own evaluation after each iteration (docs/EXPERIMENTS.md,
    /// 2026-12-20).
    dagger: trainer::dagger::DaggerConfig,
    /// The online stage: the stage's defaults (PPO as published), but with the imitation term
    /// (`mappo.expert_coef` 1, ours) and the actor's learning rate 1e-4 instead of 1e-5. From
    /// the shipped run's DAgger actors, the stage with its defaults never beat its start in
    /// model selection; with both changes it did (0.92 → 0.96), while the learning rate alone
    /// made the policy worse (docs/EXPERIMENTS.md, 2026-12-20 and 2026-12-25).
    online: OnlineConfig,
    /// Evaluation episodes per CAV count (1, 2, 3) on the deployed code path.
    eval_episodes: u64,
}

impl Default for AllConfig {
    fn default() -> Self {
        AllConfig {
            recordings: 48,
            minutes: 10.0,
            map: "cross4".into(),
            offline: OfflineConfig {
                cql: CqlConfig {
                    steps: 5000,
                    snapshot_every: 1000,
                    ..CqlConfig::default()
                },
                ..OfflineConfig::default()
            },
            dagger: trainer::dagger::DaggerConfig {
                iterations: 8,
                episodes: 1536,
                epochs: 2.0,
                max_rows: 4_000_000,
                ..trainer::dagger::DaggerConfig::default()
            },
            online: OnlineConfig {
                mappo: trainer::mappo::MappoConfig {
                    actor_lr: 1e-4,
                    expert_coef: 1.0,
                    ..trainer::mappo::MappoConfig::default()
                },
                ..OnlineConfig::default()
            },
            eval_episodes: 1000,
        }
    }
}

impl AllConfig {
    /// The configuration of a preset, before `--config` is laid over it.
    fn preset(p: Preset) -> AllConfig {
        let full = AllConfig::default();
        match p {
            Preset::Full => full,
            Preset::Quick => AllConfig {
                recordings: 12,
                offline: OfflineConfig {
                    cql: CqlConfig {
                        steps: 3000,
                        ..full.offline.cql.clone()
                    },
                    ..full.offline.clone()
                },
                dagger: trainer::dagger::DaggerConfig {
                    iterations: 4,
                    episodes: 96,
                    ..full.dagger.clone()
                },
                online: OnlineConfig {
                    mappo: trainer::mappo::MappoConfig {
                        episodes: 960,
                        ..full.online.mappo.clone()
                    },
                    ..full.online.clone()
                },
                eval_episodes: 500,
                ..full
            },
        }
    }
}

/// The commit of the working directory, if git can tell, and whether tracked files differ
/// from it (`None`: unknown).
fn commit() -> (String, Option<bool>) {
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .and_then(|o| String::from_utf8(o.stdout).ok())
    };
    let head = git(&["rev-parse", "HEAD"]).map_or_else(|| "unknown".into(), |s| s.trim().into());
    let dirty =
        git(&["status", "--porcelain", "--untracked-files=no"]).map(|s| !s.trim().is_empty());
    (head, dirty)
}

/// Writes `over` onto `base`: objects field by field, recursively; anything else replaces.
fn overlay(base: &mut serde_json::Value, over: serde_json::Value) {
    match (base, over) {
        (serde_json::Value::Object(b), serde_json::Value::Object(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) => overlay(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

fn run_all(a: &AllArgs) -> anyhow::Result<serde_json::Value> {
    let started = Instant::now();
    // Taken before anything runs, so an edit during the run cannot mislabel it.
    let commit = commit();
    // Over the preset (whose defaults differ from the stages' in places), so
    // `{"offline": {"cql": {"lambda_bc": 1}}}` keeps its 5,000 steps.
    let cfg = match &a.config {
        None => AllConfig::preset(a.preset),
        Some(p) => read_over(p, AllConfig::preset(a.preset))?,
    };
    if !(1..=99).contains(&cfg.recordings) {
        anyhow::bail!("config field `recordings`: must be 1 to 99");
    }
    if !(cfg.minutes.is_finite() && cfg.minutes > 0.0 && cfg.minutes <= 600.0) {
        anyhow::bail!("config field `minutes`: more than 0, at most 600");
    }
    if cfg.eval_episodes == 0 {
        anyhow::bail!("config field `eval_episodes`: must be at least 1");
    }
    // Every stage's configuration is checked before the first stage runs.
    validate_offline(&cfg.offline)?;
    cfg.dagger.validate()?;
    validate_online(&cfg.online)?;
    trainer::online::load_maps(&cfg.online)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let stage_config = |name: &str, v: serde_json::Value| -> anyhow::Result<PathBuf> {
        let p = a.out.join(format!("{name}.config.json"));
        std::fs::write(&p, serde_json::to_string_pretty(&v)? + "\n")?;
        Ok(p)
    };
    // 1. Synthetic recordings (what `hil-sim dataset` writes).
    let data = a.out.join("data");
    let map = hil_sim::map::load(&cfg.map).with_context(|| format!("map {}", cfg.map))?;
    let setup = hil_sim::episode::Setup::new(map, hil_sim::config::SimConfig::default());
    let progress = Progress::new(
        Mode::auto(true),
        "all: data",
        u64::from(cfg.recordings),
        "recordings",
    );
    progress.set_message(format!("{} min each", cfg.minutes));
    for i in 1..=cfg.recordings {
        let seed = hil_sim::episode::sub_seed(a.seed, 0x5245_4300 + u64::from(i));
        let (rec, _) = hil_sim::dataset::record_traffic(&setup, cfg.minutes * 60.0, seed);
        hil_sim::dataset::write_recording(&data, i, &rec, &Default::default())?;
        progress.inc(1);
    }
    progress.finish();
    let t_data = offline::seconds_since(started);
    // 2. Offline.
    let offline_dir = a.out.join("offline");
    let offline = run_offline(&OfflineArgs {
        data: data.clone(),
        out: offline_dir.clone(),
        config: Some(stage_config(
            "offline",
            serde_json::to_value(&cfg.offline)?,
        )?),
        steps: None,
        seed: a.seed,
        map: cfg.map.clone(),
    })?;
    // 3. DAgger, when switched on, from the offline actors.
    let (dagger, online_init) = if cfg.dagger.iterations > 0 {
        let dir = a.out.join("dagger");
        let (summary, _) =
            run_dagger_stage(&cfg.dagger, &cfg.online, Some(&offline_dir), &dir, a.seed)?;
        (Some(summary), dir)
    } else {
        (None, offline_dir)
    };
    // 4. Online, from the offline (or DAgger) actors.
    let online_dir = a.out.join("online");
    let online = run_online(&OnlineArgs {
        init: Some(online_init),
        out: online_dir.clone(),
        config: Some(stage_config("online", serde_json::to_value(&cfg.online)?)?),
        episodes: None,
        seed: a.seed,
        no_pretrain: false,
        no_attention: false,
        shared_actor: false,
    })?;
    // 5. Export: the policy and its provenance, evaluated on the deployed code path.
    let policy = a.out.join("policy");
    std::fs::create_dir_all(&policy)?;
    for r in [Role::Left, Role::Straight, Role::Right] {
        let f = format!("{}.rsuw", r.name());
        std::fs::copy(online_dir.join(&f), policy.join(&f))
            .with_context(|| format!("cannot copy {f}"))?;
    }
    let train_s = offline::seconds_since(started);
    let (evals, alone) = provenance_eval(&policy, &cfg.map, cfg.eval_episodes)?;
    let files = weight_files(&policy)?;
    let provenance = serde_json::json!({
        "command": format!("rsu-train all --out {} --seed {} --preset {}{}", a.out.display(), a.seed,
            serde_json::to_value(a.preset)?.as_str().unwrap_or("?"),
            a.config.as_ref().map_or(String::new(), |p| format!(" --config {}", p.display()))),
        "seed": a.seed,
        "preset": a.preset,
        "commit": commit.0,
        "tracked_files_changed": commit.1,
        "config": cfg,
        "recordings": cfg.recordings,
        "recorded_minutes": f64::from(cfg.recordings) * cfg.minutes,
        "seconds_data": t_data,
        "seconds_training_total": train_s,
        "offline": offline,
        "dagger": dagger,
        "online": online,
        "eval": evals,
        "eval_policy_alone": alone,
        "files": files,
        "evaluated": {"commit": commit.0, "tracked_files_changed": commit.1, "command": "rsu-train all"},
        "seconds_total": offline::seconds_since(started),
    });
    std::fs::write(
        policy.join("provenance.json"),
        serde_json::to_string_pretty(&provenance)? + "\n",
    )?;
    Ok(provenance)
}

/// The evaluation a provenance holds: the policy in `dir` on the deployed code path at 1, 2 and
/// 3 CAVs on `map`, seeds from 1, with the safety filter (as deployed; `eval`) and without it
/// (the policy alone, issue 23; `eval_policy_alone`).
fn provenance_eval(
    dir: &Path,
    map: &str,
    episodes: u64,
) -> anyhow::Result<(serde_json::Value, serde_json::Value)> {
    let mut evals = Vec::new();
    let mut alone = Vec::new();
    for (safety, cavs) in [true, false]
        .into_iter()
        .flat_map(|f| (1..=3).map(move |c| (f, c)))
    {
        let opts = trainer::eval::EvalOptions {
            map: map.to_string(),
            cavs,
            episodes,
            seed: 1,
            safety,
            progress: true,
            ..trainer::eval::EvalOptions::new(dir.to_path_buf())
        };
        let s = trainer::eval::evaluate(&opts)?;
        let list = if safety { &mut evals } else { &mut alone };
        list.push(serde_json::json!({
            "cavs": cavs,
            "episodes": s["episodes"],
            "failure_rate": s["failure_rate"],
            "failure_rate_ci95": s["failure_rate_ci95"],
            "collisions": s["collisions"],
            "off_road": s["off_road"],
            "timeouts": s["timeouts"],
            "mean_travel_time_s": s["mean_travel_time_s"],
        }));
    }
    let block = |safety: bool, by: Vec<serde_json::Value>| serde_json::json!({"map": map, "seed": 1, "safety_filter": safety, "by_cavs": by});
    Ok((block(true, evals), block(false, alone)))
}

/// What identifies the weight files in `dir`: per role, the file's size, its CRC-32 (of the
/// bytes before the 4-byte trailer, i.e. the checksum the file carries; the CRC of a whole file
/// with its trailer is the same constant for every file) and the observation layout hash in its
/// header (hex strings).
fn weight_files(dir: &Path) -> anyhow::Result<serde_json::Value> {
    let mut files = serde_json::Map::new();
    for r in Role::ALL {
        let f = format!("{}.rsuw", r.name());
        let path = dir.join(&f);
        let bytes = std::fs::read(&path).with_context(|| format!("{}", path.display()))?;
        let header = weights::WeightFile::parse_header(&bytes)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        files.insert(
            f,
            serde_json::json!({
                "bytes": bytes.len(),
                "crc32": format!(
                    "{:08x}",
                    weights::crc32(&bytes[..bytes.len().saturating_sub(weights::CHECKSUM_SIZE)])
                ),
                "layout_hash": format!("{:016x}", header.layout_hash),
            }),
        );
    }
    Ok(serde_json::Value::Object(files))
}

fn run_provenance(a: &ProvenanceArgs) -> anyhow::Result<serde_json::Value> {
    let path = a.weights.join("provenance.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("{}", path.display()))?;
    let mut p: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: not JSON: {e}", path.display()))?;
    let Some(obj) = p.as_object_mut() else {
        anyhow::bail!("{}: a JSON object is needed", path.display());
    };
    let field = |key: &str| -> anyhow::Result<&serde_json::Value> {
        obj.get("config")
            .and_then(|c| c.get(key))
            .ok_or_else(|| anyhow::anyhow!("{}: config.{key} is missing", path.display()))
    };
    let map = field("map")?
        .as_str()
        .ok_or_else(|| anyhow::anyhow!("{}: config.map is not a string", path.display()))?
        .to_string();
    let episodes = match a.episodes {
        Some(e) => e,
        None => field("eval_episodes")?.as_u64().ok_or_else(|| {
            anyhow::anyhow!(
                "{}: config.eval_episodes is not a whole number",
                path.display()
            )
        })?,
    };
    if !(1..=1_000_000).contains(&episodes) {
        anyhow::bail!("--episodes: 1 to 1000000 (got {episodes})");
    }
    let files = weight_files(&a.weights)?;
    let (evals, alone) = provenance_eval(&a.weights, &map, episodes)?;
    let commit = commit();
    obj.insert("eval".into(), evals);
    obj.insert("eval_policy_alone".into(), alone);
    obj.insert("files".into(), files);
    obj.insert(
        "evaluated".into(),
        serde_json::json!({
            "commit": commit.0,
            "tracked_files_changed": commit.1,
            "command": format!("rsu-train provenance --weights {}{}", a.weights.display(),
                a.episodes.map_or(String::new(), |e| format!(" --episodes {e}"))),
        }),
    );
    std::fs::write(&path, serde_json::to_string_pretty(&p)? + "\n")
        .with_context(|| format!("{}", path.display()))?;
    Ok(p)
}

fn main() {
    let cli = Cli::parse();
    let result = match &cli.cmd {
        Cmd::Offline(a) => run_offline(a).map(Some),
        Cmd::Eval(a) => run_eval(a).map(|()| None),
        Cmd::Online(a) => run_online(a).map(Some),
        Cmd::Dagger(a) => run_dagger(a).map(Some),
        Cmd::All(a) => run_all(a).map(Some),
        Cmd::Provenance(a) => run_provenance(a).map(Some),
    };
    match result {
        Ok(Some(summary)) => match serde_json::to_string_pretty(&summary) {
            Ok(json) => println!("{json}"),
            Err(e) => {
                eprintln!("error: {e}");
                std::process::exit(2);
            }
        },
        Ok(None) => {}
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(2);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_offline_config_is_laid_over_the_defaults() {
        let dir = std::env::temp_dir().join(format!("rsu-train-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let write = |name: &str, text: &str| {
            let p = dir.join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        let p = write("bev.json", r#"{"data": {"bev": {"pos_noise_m": 0.2}}}"#);
        let cfg = read_config(Some(&p)).unwrap();
        let bev = cfg.data.bev.unwrap();
        assert_eq!(bev.pos_noise_m, 0.2);
        assert_eq!(
            bev.false_positives_per_frame, 0.0,
            "the offline default kept"
        );
        assert_eq!(cfg.cql, CqlConfig::default());
        let p = write("null.json", r#"{"data": {"bev": null}}"#);
        assert!(read_config(Some(&p)).unwrap().data.bev.is_none());
        for (name, text, says) in [
            ("array.json", "[0.5]", "must be a JSON object"),
            ("unknown.json", r#"{"data": {"nope": 1}}"#, "nope"),
            (
                "fp.json",
                r#"{"data": {"bev": {"false_positives_per_frame": 0.1}}}"#,
                "false_positives_per_frame",
            ),
        ] {
            let err = format!("{:#}", read_config(Some(&write(name, text))).unwrap_err());
            assert!(err.contains(says), "{name}: {err}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_quick_preset_changes_only_the_budget() {
        let (full, quick) = (
            AllConfig::preset(Preset::Full),
            AllConfig::preset(Preset::Quick),
        );
        assert_eq!(full, AllConfig::default());
        assert_eq!((quick.recordings, full.recordings), (12, 48));
        assert_eq!(quick.offline.cql.steps, 3000);
        assert_eq!(quick.online.mappo.episodes, 960);
        assert_eq!(quick.eval_episodes, 500);
        let mut back = quick.clone();
        back.recordings = full.recordings;
        back.offline.cql.steps = full.offline.cql.steps;
        back.online.mappo.episodes = full.online.mappo.episodes;
        back.eval_episodes = full.eval_episodes;
        assert_eq!((quick.dagger.iterations, quick.dagger.episodes), (4, 96));
        back.dagger.iterations = full.dagger.iterations;
        back.dagger.episodes = full.dagger.episodes;
        assert_eq!(back, full, "nothing else differs");
    }

    #[test]
    fn the_shipped_weight_files_are_the_ones_their_provenance_measured() {
        // A re-trained or edited weight file, or a new observation layout, without
        // `rsu-train provenance --weights weights/default` afterwards fails here.
        let dir = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../weights/default"));
        let p: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("provenance.json")).unwrap())
                .unwrap();
        assert_eq!(p["files"], weight_files(dir).unwrap(), "sizes and CRC-32s");
        let layout = format!("{:016x}", runtime::obs::LAYOUT_HASH);
        for r in Role::ALL {
            let f = format!("{}.rsuw", r.name());
            assert_eq!(p["files"][&f]["layout_hash"], layout.as_str(), "{f}");
        }
        for key in ["eval", "eval_policy_alone"] {
            let by = p[key]["by_cavs"].as_array().unwrap();
            assert_eq!(by.len(), 3, "{key}: 1, 2 and 3 CAVs");
        }
    }

    #[test]
    fn provenance_re_measures_and_keeps_the_training_record() {
        let shipped = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../weights/default"));
        let dir = std::env::temp_dir().join(format!("rsu-train-prov-ok-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for f in [
            "left.rsuw",
            "straight.rsuw",
            "right.rsuw",
            "provenance.json",
        ] {
            std::fs::copy(shipped.join(f), dir.join(f)).unwrap();
        }
        let before: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("provenance.json")).unwrap())
                .unwrap();
        let p = run_provenance(&ProvenanceArgs {
            weights: dir.clone(),
            episodes: Some(2),
        })
        .unwrap();
        let written: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("provenance.json")).unwrap())
                .unwrap();
        assert_eq!(written["files"], p["files"]);
        assert_eq!(written["evaluated"], p["evaluated"]);
        assert_eq!(written["eval"]["by_cavs"][2]["episodes"], 2);
        for key in [
            "command",
            "commit",
            "config",
            "seed",
            "dagger",
            "online",
            "seconds_total",
        ] {
            assert_eq!(p[key], before[key], "{key} is the training record");
        }
        for (key, filter) in [("eval", true), ("eval_policy_alone", false)] {
            assert_eq!(p[key]["safety_filter"], filter);
            let by = p[key]["by_cavs"].as_array().unwrap();
            let cavs: Vec<u64> = by.iter().map(|b| b["cavs"].as_u64().unwrap()).collect();
            assert_eq!(cavs, [1, 2, 3]);
            assert!(by.iter().all(|b| b["episodes"] == 2), "{key}");
        }
        assert_eq!(p["files"], weight_files(shipped).unwrap());
        assert!(p["evaluated"]["command"]
            .as_str()
            .unwrap()
            .ends_with("--episodes 2"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn provenance_refuses_a_directory_without_a_usable_provenance() {
        let dir = std::env::temp_dir().join(format!("rsu-train-prov-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let run = |episodes| {
            run_provenance(&ProvenanceArgs {
                weights: dir.clone(),
                episodes,
            })
            .unwrap_err()
            .to_string()
        };
        assert!(run(None).contains("provenance.json"), "missing file");
        std::fs::write(dir.join("provenance.json"), "[1]").unwrap();
        assert!(run(None).contains("a JSON object is needed"));
        std::fs::write(dir.join("provenance.json"), "{").unwrap();
        assert!(run(None).contains("not JSON"));
        std::fs::write(
            dir.join("provenance.json"),
            r#"{"config": {"eval_episodes": 5}}"#,
        )
        .unwrap();
        assert!(run(None).contains("config.map is missing"));
        std::fs::write(
            dir.join("provenance.json"),
            r#"{"config": {"map": "cross4", "eval_episodes": 5}}"#,
        )
        .unwrap();
        assert!(run(Some(0)).contains("--episodes"));
        assert!(run(None).contains("left.rsuw"), "no weight files");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_shipped_weights_come_from_the_full_presets_defaults() {
        // `rsu-train all --seed 1` with today's defaults is the run that made weights/default.
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../weights/default/provenance.json"
        );
        let p: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        assert_eq!(p["seed"], 1);
        assert_eq!(p["preset"], "full");
        // Read back as the code reads a configuration: a field added since takes its default
        // (the run could not have set it), a removed or renamed one is refused.
        assert_eq!(
            serde_json::from_value::<AllConfig>(p["config"].clone()).unwrap(),
            AllConfig::default(),
            "the shipped provenance's configuration is the full preset's"
        );
    }
}
