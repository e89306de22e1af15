//! DAgger (Ross, Gordon & Bagnell 2011): the role actors learn by imitation on the states their
//! **own** driving visits, labelled by the plant's privileged expert. This is ours, not the
//! paper's: `rsu-train dagger` runs it alone, and in `rsu-train all` it runs between the offline
//! and the online stage (in both presets; `iterations` 0 switches it off: the ablation).
//!
//! Why: behaviour cloning on recorded passes (the offline stage) sees only the recorded drivers'
//! states. Once the actor drifts from them — closer to the car ahead, later at the stop line —
//! it is in states it has never been shown, and its errors compound (measured: 18 % failures
//! alone at 1 CAV on cross4 after the offline stage; the online stage's PPO traded collisions
//! for timeouts without lowering the rate, issue 23). DAgger removes that drift by construction:
//! each iteration drives episodes with the current actors (a share β of the agents, falling
//! linearly from [`DaggerConfig::beta`] to 0, is driven by the expert instead), asks the expert
//! what it would have commanded in every visited state ([`hil_sim::env::Env::set_expert`]:
//! `rule-bev`'s driver, on the true state or on the BEV frame the observation is built from,
//! [`DaggerConfig::expert`]), adds those
//! (observation, command) pairs to one growing data set, and fits the actors to all of it.
//!
//! The fit is the deployed action's squared error in the squashed space:
//! `Σ_j w_j (tanh μ_j − a*_j)²`, with `a*` the expert's command mapped to `(−1, 1)` by the
//! actor's limits. The actors are [`PolicyNet`]s (the attention branch included), so the stage
//! starts from the offline actors' files and hands the online stage files of the same
//! architecture.

use std::time::Instant;

use ndarray::Array2;
use serde::{Deserialize, Serialize};

use hil_sim::env::{Env, ExpertSensing};
use hil_sim::episode::{sub_seed, Outcome, Setup};
use runtime::obs::Observation;
use runtime::rng::Rng;
use weights::{Role, WeightFile};

use crate::cql::ConfigError;
use crate::mappo::{role_of, MappoConfig, ObsBatch, PolicyNet};
use crate::nn::{flush_denormals, Adam};

/// The DAgger stage's settings (`rsu-train dagger --config`, and `dagger` in `rsu-train all`).
/// The maps, the curriculum of CAV counts and scenes and the actors' architecture are the online
/// stage's ([`MappoConfig::maps`], [`MappoConfig::curriculum`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DaggerConfig {
    /// Iterations (rollouts, then a fit on everything gathered so far); at least 1 to run the
    /// stage (`rsu-train all` takes 0 as "off").
    pub iterations: usize,
    /// Episodes per iteration.
    pub episodes: usize,
    /// Share of the agents driven by the expert in the first iteration; it falls linearly to 0
    /// in the last (with one iteration it stays). 1 makes the first iteration pure
    /// demonstrations.
    pub beta: f64,
    /// Passes over each actor's training rows per iteration (Adam, uniform minibatches from the
    /// whole data set; at least one gradient step).
    pub epochs: f64,
    /// Rows per minibatch.
    pub minibatch: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// Weight of the steering rate's error against the acceleration's (1: equal, in the
    /// squashed space).
    pub steer_weight: f64,
    /// The data set keeps at most this many rows per actor (the oldest go first; one actor for
    /// all roles with `shared_actor`).
    pub max_rows: usize,
    /// What the expert perceives the other road users with: `ground_truth` (the default:
    /// every road user as it is, so its go / stop decisions do not flicker with the BEV's noise)
    /// or `bev` (the frame the observations are built from: `rule-bev` exactly).
    pub expert: ExpertSensing,
    /// Episodes of each CAV count of the curriculum run by the actors alone (no expert) after
    /// each iteration, on seeds of their own, for the log and to keep the best iteration.
    pub eval_episodes: usize,
}

impl Default for DaggerConfig {
    fn default() -> Self {
        DaggerConfig {
            iterations: 8,
            episodes: 96,
            beta: 1.0,
            epochs: 2.0,
            minibatch: 256,
            lr: 3e-4,
            steer_weight: 1.0,
            max_rows: 1_000_000,
            expert: ExpertSensing::GroundTruth,
            eval_episodes: 100,
        }
    }
}

impl DaggerConfig {
    /// Checks every field's range; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field: &'static str, rule: &'static str| Err(ConfigError { field, rule });
        if self.iterations > 1000 {
            return bad("dagger.iterations", "at most 1000");
        }
        if !(1..=100_000).contains(&self.episodes) {
            return bad("dagger.episodes", "1 to 100000");
        }
        if !(self.beta.is_finite() && (0.0..=1.0).contains(&self.beta)) {
            return bad("dagger.beta", "0 to 1");
        }
        if !(self.epochs.is_finite() && self.epochs > 0.0 && self.epochs <= 1000.0) {
            return bad("dagger.epochs", "more than 0, at most 1000");
        }
        if !(1..=65_536).contains(&self.minibatch) {
            return bad("dagger.minibatch", "1 to 65536");
        }
        if !(self.lr.is_finite() && self.lr > 0.0 && self.lr <= 1.0) {
            return bad("dagger.lr", "more than 0, at most 1");
        }
        if !(self.steer_weight.is_finite() && self.steer_weight >= 0.0 && self.steer_weight <= 1e3)
        {
            return bad("dagger.steer_weight", "0 to 1000");
        }
        if !(1_000..=100_000_000).contains(&self.max_rows) {
            return bad("dagger.max_rows", "1000 to 100000000");
        }
        if self.eval_episodes > 100_000 {
            return bad("dagger.eval_episodes", "at most 100000");
        }
        Ok(())
    }

    /// The expert's share of the agents in iteration `i` (from 0): [`DaggerConfig::beta`]
    /// falling linearly to 0 at the last iteration; with one iteration, `beta`.
    pub fn beta_at(&self, i: usize) -> f64 {
        if self.iterations <= 1 {
            return self.beta;
        }
        self.beta * (1.0 - i as f64 / (self.iterations - 1) as f64)
    }
}

/// One iteration's log row.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DaggerRow {
    /// Iteration, from 1.
    pub iteration: usize,
    /// The expert's share of the agents in its rollouts.
    pub beta: f64,
    /// CAVs per episode in its rollouts (the curriculum's stage).
    pub cavs: usize,
    /// Labelled rows gathered in this iteration.
    pub new_rows: usize,
    /// Rows in the data set after it (all roles).
    pub rows: usize,
    /// Success share of its rollouts (mixed driving).
    pub rollout_success_rate: f64,
    /// Mean weighted squared error over the fit's last 10 % of steps.
    pub loss: f64,
    /// The held-out error (below) of the actors before this iteration's fit.
    pub val_loss_before: f64,
    /// The same error after the fit on the held-out rows (every tenth episode's, never trained
    /// on), pooled over the actors.
    pub val_loss: f64,
    /// Success share of the actors alone on the evaluation episodes, after the fit: every CAV
    /// count of the curriculum, pooled, on the first map in its configured scene, the same seeds
    /// every iteration (so the kept iteration's figure is the best of several and reads high;
    /// judge the result with `rsu-train eval` on seeds of its own).
    pub eval_success_rate: f64,
    /// Of those: collisions, off-road, timeouts.
    pub eval_failures: [usize; 3],
    /// Seconds in rollouts, in the fit, in the evaluation.
    pub seconds: [f64; 3],
}

/// What the stage hands on.
pub struct DaggerResult {
    /// The kept actors as weight files (left, straight, right): the best iteration's by
    /// [`DaggerRow::eval_success_rate`] (the first best on ties), or the last without an
    /// evaluation.
    pub files: [WeightFile; 3],
    /// The kept iteration (0: the initial actors were never beaten).
    pub kept: usize,
    /// The initial actors' evaluation success.
    pub initial_eval_success_rate: f64,
    /// One row per iteration.
    pub rows: Vec<DaggerRow>,
}

/// The data set: per actor, observations and squashed targets.
#[derive(Clone)]
struct Data {
    obs: Vec<Vec<Observation>>,
    target: Vec<Vec<[f32; 2]>>,
}

impl Data {
    fn new(actors: usize) -> Data {
        Data {
            obs: vec![Vec::new(); actors],
            target: vec![Vec::new(); actors],
        }
    }

    /// Keeps at most `max` rows per actor, dropping the oldest.
    fn cap(&mut self, max: usize) {
        for (o, t) in self.obs.iter_mut().zip(&mut self.target) {
            let over = o.len().saturating_sub(max);
            o.drain(..over);
            t.drain(..over);
        }
    }
}

/// The weighted squared error of the actors on every row of `data`.
fn data_loss(actors: &[PolicyNet], data: &Data, steer_weight: f32) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (a, net) in actors.iter().enumerate() {
        for (obs, target) in data.obs[a].chunks(1024).zip(data.target[a].chunks(1024)) {
            let pass = net.forward(&ObsBatch::new(obs.iter()));
            for (r, y) in target.iter().enumerate() {
                for j in 0..2 {
                    let e = pass.mean[[r, j]].tanh() - y[j];
                    sum += f64::from([1.0, steer_weight][j] * e * e);
                }
            }
            n += obs.len();
        }
    }
    if n == 0 {
        return f64::NAN;
    }
    sum / n as f64
}

pub use crate::mappo::squash_target;

/// One episode: the agents are driven by the actors or (each with probability `beta`, drawn
/// once per agent) by the expert; with the env's expert on, every active agent-step is
/// labelled. Returns the labelled rows `(actor, observation, squashed target)` and the outcome.
fn rollout(
    env: &mut Env,
    seed: u64,
    actors: &[PolicyNet],
    actor_of: [usize; 3],
    beta: f64,
    rng: &mut Rng,
) -> (Vec<(usize, Observation, [f32; 2])>, Outcome) {
    let cavs = env.cavs();
    let expert_drives: Vec<bool> = (0..cavs).map(|_| rng.uniform() < beta).collect();
    let mut rows = Vec::new();
    let mut step = env.reset(seed).clone();
    while !step.done {
        let mut actions = vec![[0.0f32; 2]; cavs];
        for n in (0..cavs).filter(|&n| step.active[n]) {
            let o = step.obs[n];
            let a = actor_of[role_of(&o)];
            let label = step.expert.get(n).copied().flatten();
            if let Some(l) = label {
                rows.push((a, o, squash_target(l)));
            }
            actions[n] = match label {
                Some(l) if expert_drives[n] => l,
                _ => actors[a].deterministic(&[o])[0],
            };
        }
        step = env.step(&actions).clone();
    }
    (rows, step.info.outcome.unwrap_or(Outcome::Timeout))
}

/// Runs `jobs` (episode seeds with their rng seeds) on `envs` over two threads when `threads`
/// ≥ 2, in order.
fn parallel<T: Send>(
    envs: &mut [Env],
    jobs: &[u64],
    threads: usize,
    run: impl Fn(&mut Env, u64) -> T + Sync,
) -> Vec<T> {
    let work = |envs: &mut [Env], jobs: &[u64]| -> Vec<T> {
        flush_denormals();
        let env = &mut envs[0];
        jobs.iter().map(|&j| run(env, j)).collect()
    };
    if threads < 2 || envs.len() < 2 || jobs.len() < 2 {
        return work(envs, jobs);
    }
    let half = jobs.len().div_ceil(2);
    let (ea, eb) = envs.split_at_mut(1);
    let (ja, jb) = jobs.split_at(half);
    std::thread::scope(|s| {
        let other = s.spawn(|| work(eb, jb));
        let mut mine = work(ea, ja);
        mine.extend(other.join().expect("DAgger worker"));
        mine
    })
}

/// The actors alone on `episodes` seeds of evaluation at each CAV count: (success share, and
/// collisions, off-road, timeouts).
fn evaluate(
    setup: &Setup,
    counts: &[usize],
    episodes: usize,
    actors: &[PolicyNet],
    actor_of: [usize; 3],
    threads: usize,
    seed: u64,
) -> anyhow::Result<(f64, [usize; 3])> {
    let mut fails = [0usize; 3];
    let mut ok = 0usize;
    for &cavs in counts {
        let mut envs = vec![Env::new(setup, cavs)?; 2];
        let seeds: Vec<u64> = (0..episodes as u64)
            .map(|k| sub_seed(seed, 0x6576_616c_0000_0000 + k))
            .collect();
        let outcomes = parallel(&mut envs, &seeds, threads, |env, s| {
            let mut rng = Rng::new(s);
            rollout(env, s, actors, actor_of, 0.0, &mut rng).1
        });
        for o in outcomes {
            match o {
                Outcome::Success => ok += 1,
                Outcome::Collision => fails[0] += 1,
                Outcome::OffRoad => fails[1] += 1,
                Outcome::Timeout => fails[2] += 1,
            }
        }
    }
    let n = (counts.len() * episodes).max(1) as f64;
    Ok((ok as f64 / n, fails))
}

/// One gradient step of actor `net` on the rows `idx` of its data (the gradient's norm clipped
/// at 1, as the online stage's default `max_grad_norm`); returns the mean weighted squared
/// error.
fn fit_step(
    net: &mut PolicyNet,
    opt: &mut Adam<f32>,
    obs: &[Observation],
    target: &[[f32; 2]],
    idx: &[usize],
    steer_weight: f32,
) -> f64 {
    let b = ObsBatch::new(idx.iter().map(|&i| &obs[i]));
    net.params.zero_grad();
    let pass = net.forward(&b);
    let k = idx.len() as f32;
    let w = [1.0f32, steer_weight];
    let mut d_mean = Array2::<f32>::zeros((idx.len(), 2));
    let mut loss = 0.0f64;
    for (r, &i) in idx.iter().enumerate() {
        for j in 0..2 {
            let y = pass.mean[[r, j]].tanh();
            let e = y - target[i][j];
            loss += f64::from(w[j] * e * e / k);
            d_mean[[r, j]] = 2.0 * w[j] * e * (1.0 - y * y) / k;
        }
    }
    net.backward(&b, &pass, d_mean.view(), [0.0, 0.0]);
    net.params.clip_grad_norm(1.0);
    opt.step(&mut net.params);
    loss
}

/// Runs the stage from the actors of `init` (left, straight, right), or from fresh ones of the
/// online stage's architecture (`m.hidden`, its head centred as [`MappoConfig::centred_head`]
/// says) when `None`, on `setups` (the online stage's maps, loaded) with the online stage's
/// curriculum and settings `m`. `on_row` sees each iteration's row as it is made.
pub fn run(
    cfg: &DaggerConfig,
    m: &MappoConfig,
    setups: &[Setup],
    init: Option<&[WeightFile; 3]>,
    seed: u64,
    mut on_row: impl FnMut(&DaggerRow),
) -> anyhow::Result<DaggerResult> {
    cfg.validate()?;
    m.validate()?;
    anyhow::ensure!(!setups.is_empty(), "DAgger: no maps given");
    anyhow::ensure!(
        cfg.iterations > 0,
        "DAgger: dagger.iterations is 0 (the stage is off)"
    );
    let mut init_rng = Rng::new(sub_seed(seed, 0x6461_6767));
    let d = if m.attention { m.d_model } else { 0 };
    let mut make = |role: usize| match init {
        Some(files) => {
            PolicyNet::from_file(&files[role], d, m.heads, m.init_log_std, &mut init_rng)
        }
        None => {
            let mut net = PolicyNet::new(&m.hidden, d, m.heads, m.init_log_std, &mut init_rng);
            if m.centred_head {
                net.centre_head();
            }
            net
        }
    };
    let (mut actors, actor_of): (Vec<PolicyNet>, [usize; 3]) = if m.shared_actor {
        (vec![make(Role::Straight as usize)], [0, 0, 0])
    } else {
        ((0..3).map(&mut make).collect(), [0, 1, 2])
    };
    let mut opts: Vec<Adam<f32>> = actors.iter().map(|_| Adam::new(cfg.lr as f32)).collect();
    let mut fit_rngs: Vec<Rng> = (0..actors.len())
        .map(|a| Rng::new(sub_seed(seed, 0x6669_7400 + a as u64)))
        .collect();
    let mut counts: Vec<usize> = m.curriculum.iter().map(|s| s.cavs).collect();
    counts.sort_unstable();
    counts.dedup();
    let eval_seed = sub_seed(seed, 0x6576);
    let threads = m.threads;
    // The actors alone on the evaluation seeds (NaN and no failures without an evaluation).
    let score = |actors: &[PolicyNet]| -> anyhow::Result<(f64, [usize; 3])> {
        if cfg.eval_episodes == 0 {
            return Ok((f64::NAN, [0; 3]));
        }
        evaluate(
            &setups[0],
            &counts,
            cfg.eval_episodes,
            actors,
            actor_of,
            threads,
            eval_seed,
        )
    };
    let initial = score(&actors)?.0;
    let mut best = (initial, 0usize, actors.clone());
    let mut data = Data::new(actors.len());
    let mut val = Data::new(actors.len());
    let mut rows = Vec::new();
    let mut episode = 0usize;
    for it in 0..cfg.iterations {
        let beta = cfg.beta_at(it);
        let progress = it as f64 / cfg.iterations as f64;
        let stage = m.stage_at_progress(progress);
        let cavs = m.curriculum[stage].cavs;
        // Rollouts, alternating over the maps.
        let t0 = Instant::now();
        let mut gathered = 0usize;
        let mut successes = 0usize;
        for (k, setup) in setups.iter().enumerate() {
            let share = cfg.episodes / setups.len() + usize::from(k < cfg.episodes % setups.len());
            if share == 0 {
                continue;
            }
            let setup = Setup {
                cfg: m.curriculum[stage].sim(&setup.cfg),
                ..setup.clone()
            };
            let mut envs = vec![Env::new(&setup, cavs)?; 2];
            envs.iter_mut().for_each(|e| e.set_expert(Some(cfg.expert)));
            let jobs: Vec<u64> = (episode..episode + share)
                .map(|e| sub_seed(seed, 0x6461_0000_0000 + e as u64))
                .collect();
            episode += share;
            let results = parallel(&mut envs, &jobs, threads, |env, s| {
                let mut rng = Rng::new(sub_seed(s, 7));
                rollout(env, s, &actors, actor_of, beta, &mut rng)
            });
            for (j, (labelled, outcome)) in results.into_iter().enumerate() {
                successes += usize::from(outcome == Outcome::Success);
                gathered += labelled.len();
                // Every tenth episode of the run is held out.
                let into = if (episode - share + j) % 10 == 9 {
                    &mut val
                } else {
                    &mut data
                };
                for (a, o, y) in labelled {
                    into.obs[a].push(o);
                    into.target[a].push(y);
                }
            }
        }
        data.cap(cfg.max_rows);
        val.cap(cfg.max_rows / 9);
        let rollout_s = t0.elapsed().as_secs_f64();
        // The fit: every actor that has data, on uniform minibatches of all of it; the actors
        // are independent, so each fits on a thread of its own (with its own minibatch draws,
        // so the result does not depend on the threads).
        let val_loss_before = data_loss(&actors, &val, cfg.steer_weight as f32);
        let t1 = Instant::now();
        let fit = |net: &mut PolicyNet,
                   opt: &mut Adam<f32>,
                   rng: &mut Rng,
                   obs: &[Observation],
                   target: &[[f32; 2]]|
         -> (f64, usize) {
            flush_denormals();
            let n = obs.len();
            let mut tail = (0.0f64, 0usize);
            if n == 0 {
                return tail;
            }
            let steps = ((cfg.epochs * n as f64 / cfg.minibatch as f64).ceil() as usize).max(1);
            let tail_from = steps - steps.div_ceil(10);
            for step in 0..steps {
                let idx: Vec<usize> = (0..cfg.minibatch.min(n))
                    .map(|_| rng.below(n as u64) as usize)
                    .collect();
                let l = fit_step(net, opt, obs, target, &idx, cfg.steer_weight as f32);
                if step >= tail_from {
                    tail.0 += l;
                    tail.1 += 1;
                }
            }
            tail
        };
        let mut jobs: Vec<(&mut PolicyNet, &mut Adam<f32>, &mut Rng, usize)> = actors
            .iter_mut()
            .zip(opts.iter_mut())
            .zip(fit_rngs.iter_mut())
            .enumerate()
            .map(|(a, ((net, opt), rng))| (net, opt, rng, a))
            .collect();
        let run_jobs = |jobs: &mut [(&mut PolicyNet, &mut Adam<f32>, &mut Rng, usize)]| {
            jobs.iter_mut()
                .map(|(net, opt, rng, a)| fit(net, opt, rng, &data.obs[*a], &data.target[*a]))
                .collect::<Vec<_>>()
        };
        // At most two threads (the machine's cores): the first actor (or two) here, the rest
        // beside it.
        let tails: Vec<(f64, usize)> = if threads < 2 || jobs.len() < 2 {
            run_jobs(&mut jobs)
        } else {
            let half = jobs.len().div_ceil(2);
            let (mine, theirs) = jobs.split_at_mut(half);
            std::thread::scope(|s| {
                let other = s.spawn(|| run_jobs(theirs));
                let mut t = run_jobs(mine);
                t.extend(other.join().expect("DAgger fit thread"));
                t
            })
        };
        let tail = tails
            .iter()
            .fold((0.0, 0usize), |acc, t| (acc.0 + t.0, acc.1 + t.1));
        let fit_s = t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        let (eval_success_rate, eval_failures) = score(&actors)?;
        let row = DaggerRow {
            iteration: it + 1,
            beta,
            cavs,
            new_rows: gathered,
            rows: data.obs.iter().map(Vec::len).sum(),
            rollout_success_rate: successes as f64 / cfg.episodes as f64,
            loss: tail.0 / tail.1.max(1) as f64,
            val_loss_before,
            val_loss: data_loss(&actors, &val, cfg.steer_weight as f32),
            eval_success_rate,
            eval_failures,
            seconds: [rollout_s, fit_s, t2.elapsed().as_secs_f64()],
        };
        on_row(&row);
        if cfg.eval_episodes == 0 || eval_success_rate > best.0 || best.0.is_nan() {
            best = (eval_success_rate, it + 1, actors.clone());
        }
        rows.push(row);
    }
    let (_, kept, actors) = best;
    let files =
        [Role::Left, Role::Straight, Role::Right].map(|r| actors[actor_of[r as usize]].export(r));
    Ok(DaggerResult {
        files,
        kept,
        initial_eval_success_rate: initial,
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mappo::to_limits;

    #[test]
    fn targets_invert_the_deployed_mapping() {
        for a in [[-6.0f32, -0.6], [3.0, 0.6], [0.0, 0.0], [-1.5, 0.3]] {
            let y = squash_target(a);
            let back = to_limits(y);
            for j in 0..2 {
                // Inside the open interval: the limits themselves come back 0.1 % short.
                assert!((back[j] - a[j]).abs() < 0.01, "{a:?} → {y:?} → {back:?}");
                assert!(y[j].abs() < 1.0);
            }
        }
        assert_eq!(squash_target([0.0, 0.0])[1], 0.0);
    }

    #[test]
    fn beta_falls_linearly_to_zero_at_the_last_iteration() {
        let cfg = DaggerConfig {
            iterations: 5,
            beta: 0.8,
            ..DaggerConfig::default()
        };
        let b: Vec<f64> = (0..5).map(|i| cfg.beta_at(i)).collect();
        assert!((b[0] - 0.8).abs() < 1e-12 && (b[2] - 0.4).abs() < 1e-12 && b[4] == 0.0);
    }

    #[test]
    fn bad_fields_are_named() {
        for (cfg, field) in [
            (
                DaggerConfig {
                    beta: 1.5,
                    ..DaggerConfig::default()
                },
                "dagger.beta",
            ),
            (
                DaggerConfig {
                    epochs: 0.0,
                    ..DaggerConfig::default()
                },
                "dagger.epochs",
            ),
            (
                DaggerConfig {
                    lr: f64::NAN,
                    ..DaggerConfig::default()
                },
                "dagger.lr",
            ),
            (
                DaggerConfig {
                    minibatch: 0,
                    ..DaggerConfig::default()
                },
                "dagger.minibatch",
            ),
            (
                DaggerConfig {
                    max_rows: 10,
                    ..DaggerConfig::default()
                },
                "dagger.max_rows",
            ),
        ] {
            assert_eq!(cfg.validate().unwrap_err().field, field);
        }
        assert!(DaggerConfig::default().validate().is_ok());
    }
}
