//! Evaluation of a policy on the deployed code path (issue 6): `rsu-train eval`.
//!
//! The weight files are run by the runtime's own decision core in-process
//! ([`hil_sim::sil::InProcess`]: the observation builder, the role policies and the safety
//! filter, exactly what `rsu serve` runs) as the controller of seeded hil_sim episodes
//! ([`hil_sim::episode::run`]). Episode `i` uses seed `seed + i`, as in `hil-sim episodes`, so
//! the numbers equal `hil-sim episodes --controller policy --weights DIR` on the same seeds.
//! The episodes are spread over threads, each with its own controller
//! ([`hil_sim::episode::run_many`]); the summary is the same for any number of threads, timing
//! (`wall_s`, `vehicle_steps_per_s`) aside.
//!
//! The summary is [`hil_sim::episode::summary`] (every key `hil-sim episodes --json` prints,
//! among them `failure_rate` with its Wilson interval, `mean_travel_time_s` with its interval,
//! `min_ttc_p5` and `failure_kinds`) plus `command`, `weights`, `safety` and `safety_filter`
//! (what the filter did over all threads: [`hil_sim::sil::FilterStats::to_json`]).
//!
//! ```no_run
//! use trainer::eval::{evaluate, EvalOptions};
//!
//! let opts = EvalOptions {
//!     episodes: 100,
//!     ..EvalOptions::new("weights/default".into())
//! };
//! let summary = evaluate(&opts).unwrap();
//! println!("failure rate {}", summary["failure_rate"]);
//! ```

use std::path::PathBuf;
use std::time::Instant;

use hil_sim::config::{ConfigError, SimConfig};
use hil_sim::controllers::Controller;
use hil_sim::episode::{self, Setup};
use hil_sim::map::MapError;
use hil_sim::progress::{Mode, Progress};
use hil_sim::sil::{FilterStats, InProcess};
use runtime::policy::LoadError;
use std::sync::Arc;

/// What to evaluate, and how.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// Directory with `left.rsuw`, `straight.rsuw` and `right.rsuw`.
    pub weights: PathBuf,
    /// A `--map` spec ([`hil_sim::map::load`]): `cross4`, `skew`, a built-in CARLA town's
    /// junction (`town03:730`) or `PATH.net.xml:JUNCTION_ID`.
    pub map: String,
    /// CAVs per episode (1–8).
    pub cavs: usize,
    /// Episodes (at least 1).
    pub episodes: u64,
    /// Seed of the first episode; episode `i` uses `seed + i`.
    pub seed: u64,
    /// Whether the runtime's safety filter is on.
    pub safety: bool,
    /// Threads (at least 1), each with its own controller.
    pub threads: usize,
    /// JSON file overriding fields of [`hil_sim::config::SimConfig`].
    pub config: Option<PathBuf>,
    /// Progress on stderr ([`hil_sim::progress`]: a bar on a terminal, a line now and then
    /// otherwise); `false` for none (`--json`).
    pub progress: bool,
}

impl EvalOptions {
    /// The defaults for `weights`: cross4, 1 CAV, 100 episodes from seed 1, safety filter on,
    /// 2 threads, default configuration, no progress.
    pub fn new(weights: PathBuf) -> EvalOptions {
        EvalOptions {
            weights,
            map: "cross4".into(),
            cavs: 1,
            episodes: 100,
            seed: 1,
            safety: true,
            threads: 2,
            config: None,
            progress: false,
        }
    }
}

/// Why an evaluation cannot run. Every variant is found before the first episode.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// `cavs` is not 1 to 8.
    #[error("--cavs {0} out of range: 1 to 8 CAVs")]
    Cavs(usize),
    /// `episodes` is 0.
    #[error("--episodes must be at least 1")]
    NoEpisodes,
    /// `threads` is 0.
    #[error("--threads must be at least 1")]
    NoThreads,
    /// The weight directory does not exist (or is not a directory).
    #[error("--weights {0}: no such directory")]
    NoWeightsDir(PathBuf),
    /// A weight file is missing, unreadable or refused.
    #[error("--weights {dir}: {error}")]
    Weights {
        /// The directory.
        dir: PathBuf,
        /// Which file, and why.
        error: LoadError,
    },
    /// The map cannot be used.
    #[error("--map {spec}: {error}")]
    Map {
        /// `--map` as given.
        spec: String,
        /// Why.
        error: MapError,
    },
    /// The configuration file cannot be used.
    #[error("--config: {0}")]
    Config(ConfigError),
    /// The in-process runtime could not be made for this map (e.g. its routes do not fit the
    /// runtime's geometry).
    #[error("the runtime cannot run on map {map}: {error:#}")]
    Runtime {
        /// The map's name.
        map: String,
        /// Why.
        error: anyhow::Error,
    },
}

/// Checks everything but the files (cheap, before any I/O).
fn check_numbers(opts: &EvalOptions) -> Result<(), EvalError> {
    if !(1..=8).contains(&opts.cavs) {
        return Err(EvalError::Cavs(opts.cavs));
    }
    if opts.episodes == 0 {
        return Err(EvalError::NoEpisodes);
    }
    if opts.threads == 0 {
        return Err(EvalError::NoThreads);
    }
    Ok(())
}

/// Runs the evaluation and returns its summary (module docs). Fails before the first episode
/// if anything given is unusable.
pub fn evaluate(opts: &EvalOptions) -> Result<serde_json::Value, EvalError> {
    check_numbers(opts)?;
    if !opts.weights.is_dir() {
        return Err(EvalError::NoWeightsDir(opts.weights.clone()));
    }
    // The files once, for a typed error; each thread's controller loads them again.
    runtime::policy::load_dir(&opts.weights).map_err(|error| EvalError::Weights {
        dir: opts.weights.clone(),
        error,
    })?;
    let map = hil_sim::map::load(&opts.map).map_err(|error| EvalError::Map {
        spec: opts.map.clone(),
        error,
    })?;
    let cfg = match &opts.config {
        Some(p) => SimConfig::from_file(p).map_err(EvalError::Config)?,
        None => SimConfig::default(),
    };
    let setup = Setup::new(map, cfg);
    let stats = Arc::new(FilterStats::default());
    let make = || -> anyhow::Result<Box<dyn Controller + Send>> {
        Ok(Box::new(
            InProcess::load(&setup.map, &opts.weights, opts.safety)?.with_stats(stats.clone()),
        ))
    };
    let runtime_error = |error| EvalError::Runtime {
        map: setup.map.name.clone(),
        error,
    };
    let start = Instant::now();
    let progress = Progress::new(Mode::auto(opts.progress), "eval", opts.episodes, "episodes");
    progress.set_message(format!(
        "{} · {} CAV · filter {}",
        setup.map.name,
        opts.cavs,
        if opts.safety { "on" } else { "off" }
    ));
    let results = episode::run_many(
        &setup,
        make,
        opts.cavs,
        opts.episodes,
        opts.seed,
        opts.threads,
        &progress,
    )
    .map_err(runtime_error)?;
    progress.finish();
    let mut summary = episode::summary(
        &setup,
        "policy",
        opts.cavs,
        opts.seed,
        &results,
        start.elapsed().as_secs_f64(),
    );
    if let Some(o) = summary.as_object_mut() {
        o.insert("command".into(), "eval".into());
        o.insert("weights".into(), opts.weights.display().to_string().into());
        o.insert("safety".into(), opts.safety.into());
        o.insert("safety_filter".into(), stats.to_json());
    }
    Ok(summary)
}
