//! The online stage end to end: the curriculum over maps and CAV counts, rollouts and updates
//! ([`crate::mappo`]), and one log row per update. The binary `rsu-train online` adds the files
//! (weights, CSV, plot, checkpoints) around [`run`].

use std::collections::BTreeMap;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use hil_sim::config::SimConfig;
use hil_sim::env::Env;
use hil_sim::episode::{Outcome, Setup};
use weights::WeightFile;

use crate::mappo::{EpisodeRollout, Learner, MappoConfig, UpdateStats};

/// Everything configurable in the online stage (the `--config` file: both parts optional).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnlineConfig {
    /// The learner.
    pub mappo: MappoConfig,
    /// The plant (traffic, pedestrians, sensors, reward weights …), hil_sim's configuration.
    pub sim: SimConfig,
}

/// Why the online stage cannot run.
#[derive(Debug, thiserror::Error)]
pub enum OnlineError {
    /// A configuration field is out of range.
    #[error(transparent)]
    Config(#[from] crate::cql::ConfigError),
    /// The plant's configuration is out of range.
    #[error("sim config: {0}")]
    Sim(String),
    /// No configured map could be loaded.
    #[error("no map to train on: {0}")]
    NoMap(String),
    /// An environment could not be made.
    #[error(transparent)]
    Env(#[from] hil_sim::env::EnvError),
}

/// One row of the online log: one update.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct OnlineRow {
    /// Update number, from 1.
    pub update: usize,
    /// Training episodes done after this update.
    pub episodes: usize,
    /// The map of this update's episodes.
    pub map: String,
    /// CAVs per episode.
    pub cavs: usize,
    /// Episodes in this update.
    pub batch_episodes: usize,
    /// Mean over its episodes of the reward summed over the CAVs, per CAV.
    pub reward: f64,
    /// Share of its episodes that ended in success.
    pub success_rate: f64,
    /// Its episodes that ended in a collision.
    pub collisions: usize,
    /// … with a CAV off the road.
    pub off_road: usize,
    /// … by timeout.
    pub timeouts: usize,
    /// The update's losses and statistics.
    pub stats: UpdateStats,
    /// Success rate of the deterministic policy on the evaluation seeds, when evaluated.
    pub eval_success_rate: Option<f64>,
    /// Its mean episode reward per CAV.
    pub eval_reward: Option<f64>,
    /// The model-selection score after this update, when scored ([`MappoConfig::select_every`]).
    pub select_score: Option<f64>,
    /// Seconds of rollouts.
    pub rollout_s: f64,
    /// Seconds of the update.
    pub update_s: f64,
}

/// What an online run spent: its training budget, for comparison with common practice (e.g.
/// CleanRL's continuous PPO sums a learning rate of ≈ 23 over its 1 M steps).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Budget {
    /// Agent-steps (one CAV's transition each) collected.
    pub agent_steps: usize,
    /// The actors' gradient steps, counted as minibatches (in each, every actor whose role has
    /// rows in it steps once; a rare role's actor steps in fewer).
    pub actor_gradient_steps: usize,
    /// The critic's gradient steps.
    pub critic_gradient_steps: usize,
    /// Σ over the actors' gradient steps of the learning rate of that step.
    pub summed_actor_lr: f64,
    /// Seconds of rollouts, and agent-steps per second in them.
    pub rollout_s: f64,
    /// Agent-steps collected per second of rollouts.
    pub rollout_agent_steps_per_s: f64,
    /// Seconds of updates.
    pub update_s: f64,
    /// Agent-steps learned from per second of updates (each is used `epochs` times).
    pub update_agent_steps_per_s: f64,
}

/// The budget of the run whose log rows are `rows`.
pub fn budget(rows: &[OnlineRow]) -> Budget {
    let mut b = Budget::default();
    for r in rows {
        b.agent_steps += r.stats.transitions;
        b.actor_gradient_steps += r.stats.actor_steps;
        b.critic_gradient_steps += r.stats.critic_steps;
        b.summed_actor_lr += r.stats.actor_lr * r.stats.actor_steps as f64;
        b.rollout_s += r.rollout_s;
        b.update_s += r.update_s;
    }
    let per = |n: usize, s: f64| if s > 0.0 { n as f64 / s } else { 0.0 };
    b.rollout_agent_steps_per_s = per(b.agent_steps, b.rollout_s);
    b.update_agent_steps_per_s = per(b.agent_steps, b.update_s);
    b
}

/// The CSV header of [`OnlineRow::csv`].
pub const ONLINE_COLUMNS: &str = "update,episodes,map,cavs,batch_episodes,reward,success_rate,\
collisions,off_road,timeouts,transitions,actor_loss,critic_loss,explained_variance,entropy,approx_kl,clip_frac,imitation_loss,std,\
actors_trained,actor_steps,actor_lr,eval_success_rate,eval_reward,select_score,rollout_s,update_s";

impl OnlineRow {
    /// The row as CSV (the map name quoted).
    pub fn csv(&self) -> String {
        let s = &self.stats;
        format!(
            "{},{},\"{}\",{},{},{:.6},{:.4},{},{},{},{},{:.6},{:.6},{:.4},{:.6},{:.6},{:.4},{:.6},{:.5},{},{},{:.3e},{},{},{},{:.3},{:.3}",
            self.update,
            self.episodes,
            self.map.replace('"', "'"),
            self.cavs,
            self.batch_episodes,
            self.reward,
            self.success_rate,
            self.collisions,
            self.off_road,
            self.timeouts,
            s.transitions,
            s.actor_loss,
            s.critic_loss,
            s.explained_variance,
            s.entropy,
            s.approx_kl,
            s.clip_frac,
            s.imitation_loss,
            s.std,
            s.actors_trained,
            s.actor_steps,
            s.actor_lr,
            self.eval_success_rate.map_or(String::new(), |x| format!("{x:.4}")),
            self.eval_reward.map_or(String::new(), |x| format!("{x:.6}")),
            self.select_score.map_or(String::new(), |x| format!("{x:.4}")),
            self.rollout_s,
            self.update_s
        )
    }
}

/// The maps of the configuration that load, with a warning for each that does not (a CARLA
/// map whose file is absent, say). Fails only if none loads.
pub fn load_maps(cfg: &OnlineConfig) -> Result<(Vec<Setup>, Vec<String>), OnlineError> {
    let mut setups = Vec::new();
    let mut warnings = Vec::new();
    for spec in &cfg.mappo.maps {
        match hil_sim::map::load(spec) {
            Ok(m) => setups.push(Setup::new(m, cfg.sim.clone())),
            Err(e) => warnings.push(format!("map {spec} left out: {e}")),
        }
    }
    if setups.is_empty() {
        return Err(OnlineError::NoMap(warnings.join("; ")));
    }
    Ok((setups, warnings))
}

/// Summary of a batch of rollouts.
fn outcomes(rollouts: &[EpisodeRollout]) -> (f64, f64, [usize; 3]) {
    let n = rollouts.len().max(1) as f64;
    let reward = rollouts.iter().map(|r| r.reward_per_cav).sum::<f64>() / n;
    let count = |o: Outcome| rollouts.iter().filter(|r| r.outcome == o).count();
    let success = count(Outcome::Success) as f64 / n;
    (
        reward,
        success,
        [
            count(Outcome::Collision),
            count(Outcome::OffRoad),
            count(Outcome::Timeout),
        ],
    )
}

/// Which actors a run ended with under model selection ([`MappoConfig::select_every`]): the
/// first whose score beat the kept ones' ([`beats`]), in turn.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Selected {
    /// Training episodes done when the selected actors were scored (0: the initial actors).
    pub episodes: usize,
    /// Their score: the deployed policy's success rate on the validation episodes.
    pub score: f64,
    /// The initial actors' score.
    pub initial_score: f64,
    /// The last actors' score.
    pub last_score: f64,
}

/// Whether a success rate `new` beats `best`, both over `episodes` validation episodes, by
/// more than `z` standard errors of their difference (`√(2 p (1 − p) / episodes)` with `p` their
/// mean; [`MappoConfig::select_z`]).
pub fn beats(new: f64, best: f64, episodes: usize, z: f64) -> bool {
    let p = (new + best) / 2.0;
    let se = (2.0 * p * (1.0 - p) / episodes.max(1) as f64).sqrt();
    new - best > z * se
}

/// The model-selection score of `learner` ([`MappoConfig::select_every`]): the success rate
/// of its exported policies on the deployed code path — the runtime in-process, as `rsu-train
/// eval` runs them, with its safety filter if [`MappoConfig::select_filter`] — over `select_episodes` seeds from
/// [`crate::mappo::SELECT_SEED0`] per CAV count in `counts`, averaged over the counts, on the
/// configured threads (the score does not depend on how the seeds are split).
fn select_score(learner: &Learner, setup: &Setup, counts: &[usize]) -> anyhow::Result<f64> {
    let files = learner.export();
    let make = || -> anyhow::Result<Box<dyn hil_sim::controllers::Controller + Send>> {
        Ok(Box::new(hil_sim::sil::InProcess::from_files(
            &setup.map,
            &files,
            learner.cfg.select_filter,
        )?))
    };
    let n = learner.cfg.select_episodes as u64;
    let mut total = 0.0;
    for &cavs in counts {
        let results = hil_sim::episode::run_many(
            setup,
            make,
            cavs,
            n,
            crate::mappo::SELECT_SEED0,
            learner.cfg.threads,
            &hil_sim::progress::Progress::quiet(),
        )?;
        let ok = results
            .iter()
            .filter(|r| r.outcome == Outcome::Success)
            .count();
        total += ok as f64 / n as f64;
    }
    Ok(total / counts.len() as f64)
}

/// Runs the online stage: `cfg.mappo.episodes` training episodes, or `cfg.mappo.agent_steps`
/// agent-steps when that is set, from the actors `init` (`None`: fresh ones), seeded by `seed`. `on_update` sees the learner and the log row after
/// every update (the CLI writes its files there) and may stop the run with an error.
pub fn run(
    cfg: &OnlineConfig,
    init: Option<&[WeightFile; 3]>,
    seed: u64,
    on_update: impl FnMut(&Learner, &OnlineRow) -> anyhow::Result<()>,
) -> anyhow::Result<Learner> {
    let (setups, _) = load_maps(cfg)?;
    run_on(cfg, &setups, init, seed, on_update)
}

/// [`run`] on maps already loaded by [`load_maps`] from the same configuration (for a caller
/// that reports their warnings first).
pub fn run_on(
    cfg: &OnlineConfig,
    setups: &[Setup],
    init: Option<&[WeightFile; 3]>,
    seed: u64,
    mut on_update: impl FnMut(&Learner, &OnlineRow) -> anyhow::Result<()>,
) -> anyhow::Result<Learner> {
    cfg.mappo.validate().map_err(OnlineError::from)?;
    cfg.sim
        .validate()
        .map_err(|e| OnlineError::Sim(e.to_string()))?;
    if setups.is_empty() {
        return Err(OnlineError::NoMap("no maps given".into()).into());
    }
    let m = &cfg.mappo;
    let mut learner = Learner::new(m.clone(), init, seed);
    let mut pools: BTreeMap<(usize, usize), Vec<Env>> = BTreeMap::new();
    let mut evals: BTreeMap<usize, Env> = BTreeMap::new();
    let mut done = 0usize;
    let mut update = 0usize;
    let mut counts: Vec<usize> = m.curriculum.iter().map(|s| s.cavs).collect();
    counts.sort_unstable();
    counts.dedup();
    let mut best: Option<(f64, usize, Vec<crate::mappo::PolicyNet>)> = None;
    let mut initial_score = f64::NAN;
    let mut last_score = f64::NAN;
    if m.select_every > 0 {
        initial_score = select_score(&learner, &setups[0], &counts)?;
        last_score = initial_score;
        best = Some((initial_score, 0, learner.actors.clone()));
    }
    // The budget: episodes, or agent-steps when `agent_steps` is set. `progress` is the share
    // of it spent before an update; the schedules follow it.
    let mut steps = 0usize;
    let progress = |done: usize, steps: usize| match m.agent_steps {
        Some(b) => (steps as f64 / b as f64).min(1.0),
        None => done as f64 / m.episodes as f64,
    };
    let spent = |done: usize, steps: usize| match m.agent_steps {
        Some(b) => steps >= b,
        None => done >= m.episodes,
    };
    while !spent(done, steps) {
        let map = update % setups.len();
        let stage = m.stage_at_progress(progress(done, steps));
        let cavs = m.curriculum[stage].cavs;
        let count = match m.agent_steps {
            Some(_) => m.envs,
            None => m.envs.min(m.episodes - done),
        };
        let pool = match pools.entry((map, stage)) {
            std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::btree_map::Entry::Vacant(e) => {
                let setup = Setup {
                    cfg: m.curriculum[stage].sim(&setups[map].cfg),
                    ..setups[map].clone()
                };
                let env = Env::new(&setup, cavs).map_err(OnlineError::from)?;
                e.insert(vec![env; m.envs])
            }
        };
        let t0 = Instant::now();
        let rollouts = learner.collect(&mut pool[..count], done);
        let rollout_s = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let stats = learner.update(&rollouts, progress(done, steps));
        if m.agent_steps.is_some() && stats.transitions == 0 {
            // Every episode of the update ended before a CAV was in the frame: a step budget
            // would never be spent.
            anyhow::bail!(
                "update {}: its {count} episodes gave no agent-steps (each ended before a CAV \
                 reached the RSU's frame), so the agent_steps budget cannot be spent",
                update + 1
            );
        }
        let (done_after, steps_after) = (done + count, steps + stats.transitions);
        learner.schedule_sigma(progress(done_after, steps_after));
        let update_s = t1.elapsed().as_secs_f64();
        done = done_after;
        steps = steps_after;
        update += 1;
        let last = spent(done, steps);
        let (reward, success_rate, [collisions, off_road, timeouts]) = outcomes(&rollouts);
        let (eval_success_rate, eval_reward) =
            if m.eval_every > 0 && (update.is_multiple_of(m.eval_every) || last) {
                let env = match evals.entry(cavs) {
                    std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
                    std::collections::btree_map::Entry::Vacant(e) => {
                        e.insert(Env::new(&setups[0], cavs).map_err(OnlineError::from)?)
                    }
                };
                let seeds: Vec<u64> = (1..=m.eval_episodes as u64).collect();
                let r = learner.evaluate(env, &seeds);
                let n = r.len().max(1) as f64;
                let ok = r.iter().filter(|x| x.1 == Outcome::Success).count() as f64;
                (Some(ok / n), Some(r.iter().map(|x| x.0).sum::<f64>() / n))
            } else {
                (None, None)
            };
        let select_score = if m.select_every > 0 && (update.is_multiple_of(m.select_every) || last)
        {
            let score = select_score(&learner, &setups[0], &counts)?;
            last_score = score;
            let episodes = m.select_episodes * counts.len();
            if best
                .as_ref()
                .is_some_and(|b| beats(score, b.0, episodes, m.select_z))
            {
                best = Some((score, done, learner.actors.clone()));
            }
            Some(score)
        } else {
            None
        };
        let row = OnlineRow {
            update,
            episodes: done,
            map: setups[map].map.name.clone(),
            cavs,
            batch_episodes: count,
            reward,
            success_rate,
            collisions,
            off_road,
            timeouts,
            stats,
            eval_success_rate,
            eval_reward,
            select_score,
            rollout_s,
            update_s,
        };
        on_update(&learner, &row)?;
    }
    if let Some((score, episodes, actors)) = best {
        learner.actors = actors;
        learner.selected = Some(Selected {
            episodes,
            score,
            initial_score,
            last_score,
        });
    }
    Ok(learner)
}
