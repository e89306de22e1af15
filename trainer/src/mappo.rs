//! The online stage (paper section III-E, eqs. 8–14): multi-agent PPO with role-specific actors,
//! one shared centralised critic, self-attention in both, and prioritized replay over each
//! rollout's transitions.
//!
//! **Actors** ([`PolicyNet`]): the deployed network of `weights/FORMAT.md` — MLP trunk, residual
//! multi-head attention branch over the observation's tokens (ego, vehicles, pedestrians), tanh
//! head — with its parameters in the weight file's tensor order, so export is a copy. One actor
//! per role (`left`, `straight`, `right`), or one for all with `shared_actor`. Initialised from
//! the offline actors (which have no attention branch): the trunk and head are copied and the
//! branch gets a fresh embedding and projections with a **zero output projection**, so the
//! fine-tuned policy starts exactly at the offline one.
//!
//! **Action distribution, and why its log-probability is exact.** The actor's head gives a
//! pre-squash mean `μ(o)`; with a learned state-independent `log σ` (one per action), the
//! sample is `u ~ N(μ, σ²)` and the action `a = tanh(u)`, mapped affinely to the vehicle's
//! limits (`low + (a + 1)/2 · (high − low)`), so every action is within the limits by
//! construction. The density of `a` is `N(u; μ, σ) · Π 1/(1 − tanh²(u))`; the Jacobian factor
//! does not depend on the parameters, so it cancels from PPO's ratio `π_new(a)/π_old(a)`, which is
//! computed exactly from the stored `u`. The entropy bonus is the Gaussian's (on `u`), the usual
//! stand-in: the squashed entropy has no closed form. The deployed policy is the mode of the
//! pre-squash Gaussian, `tanh(μ(o))` — what the runtime computes.
//!
//! **Critic** ([`CentralCritic`]): MAPPO's agent-specific global state: the agent's own
//! observation through an MLP trunk, plus an attention branch whose tokens are the agent's
//! observation and those of the other CAVs active in the same environment at the same step
//! (padded to the largest group of the batch), read at the agent's token. One critic for every
//! role. It predicts the normalised return ([`ValueNorm`]: running mean and variance of all
//! returns seen, MAPPO's value normalisation with its EMA decay taken to 1).
//!
//! **Rollouts**: every update runs `envs` whole episodes (one per in-process hil_sim
//! environment, through its RL interface, so observations come from `runtime::obs`), split over
//! `threads` threads; each environment's sampling noise comes from its own seeded stream, so the
//! result does not depend on the thread count. A CAV's trajectory runs from the step the RSU
//! first sees it to the step it leaves the junction (absorbing, with the task reward), or to
//! its own crash or leaving the road (absorbing, with the penalty). An episode end it did not
//! cause — another road user's crash, another CAV's failure — cuts its trajectory off, and GAE
//! bootstraps from the critic's value of where it was ([`Transition::bootstrap`]). Running out of
//! time (its own limit or the scenario's horizon) is absorbing with the penalty, or, with
//! [`MappoConfig::time_limit`] `bootstrap`, a cut like the others, without the penalty. Exploration noise is fresh every step, or held for
//! `noise_hold_steps`.
//!
//! **Update**: GAE(λ) advantages and returns per trajectory ([`gae`]), advantages normalised over
//! the rollout; then `epochs` passes, each of `⌈B / minibatch⌉` minibatches, shuffled uniformly
//! (the default) or drawn by prioritized replay with `per: true` ([`Prioritized`]: `P(i) ∝
//! (|δ_i| + ε)^α` with `δ_i` the return's error under the current critic, importance weights
//! `(1/(B·P(i)))^β`, `β` annealed from `per_beta0` to 1 over the run, rescaled to mean 1 in each
//! minibatch; priorities refreshed from each minibatch). Losses: the clipped surrogate with
//! entropy bonus for the actors ([`ppo_surrogate`]), half the squared error (or Huber's loss) of
//! the normalised value for the critic, optionally clipped around the rollout's values
//! ([`value_loss`]), both weighted by the importance weights; each network's gradient clipped
//! to `max_grad_norm`; Adam, optionally with linear learning-rate decay. The first
//! `critic_warmup_updates` updates train only the critic (fewer, with
//! `critic_warmup_explained_variance`, once the critic explains the returns that well), so a
//! fresh critic does not drag a pre-trained actor around. Each update reports how far it moved
//! every actor tensor ([`TensorChange`]) and its gradient steps and learning rate (the run's
//! budget: `crate::online::budget`).
//!
//! **Curriculum**: the run's episodes are split into stages by share (default: 1 CAV on a
//! truly empty junction — no traffic, pedestrians, parked cars or false detections — then 1, 2
//! and 3 CAVs), with background traffic and pedestrians as hil_sim's defaults; update `k` runs on map
//! `maps[k mod len]` (default `cross4` and CARLA Town03 junction 730; a map whose file is absent
//! is left out with a warning).

use std::ops::Range;

use ndarray::{s, Array2, Array3, ArrayView2, Axis};
use serde::{Deserialize, Serialize};

use hil_sim::env::{Env, ExpertSensing};
use hil_sim::episode::{sub_seed, Outcome};
use runtime::obs::{Observation, EGO_DIM, K_VEH, N_TOKENS, OBS_DIM, PED_DIM, P_PED, VEH_DIM};
use runtime::policy::Architecture;
use runtime::rng::Rng;
use runtime::wire::MAX_CAVS;
use weights::{Role, WeightFile};

use crate::cql::{ConfigError, Mlp, MlpCache};
use crate::nn::{
    flush_denormals, relu, relu_backward, Adam, Attention, AttentionCache, Linear, Params,
};
use crate::transitions::ActionLimits;

/// One curriculum stage: `cavs` CAVs per episode, with the scene's moving road users scaled by
/// `traffic`, for `share` of the run's episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage {
    /// CAVs per episode, 1 to 8.
    pub cavs: usize,
    /// Share of the episodes (the shares are normalised to sum to 1).
    pub share: f64,
    /// Factor, 0 to 1, on the background traffic's arrival rates, the pedestrians' and the share
    /// of episodes with a timed conflict (0: an empty junction, to learn the path first; 1, the
    /// default: the configured scene). Evaluation always uses the configured scene.
    #[serde(default = "one")]
    pub traffic: f64,
    /// Factor, 0 to 1, on the scene's static clutter: the share of episodes with parked cars
    /// and the BEV's false detections per frame (1, the default: as configured). The default
    /// curriculum's empty stage has 0 (issue 23: before, its "empty junction" kept both).
    #[serde(default = "one")]
    pub clutter: f64,
}

fn one() -> f64 {
    1.0
}

impl Stage {
    /// `cavs` CAVs in the configured scene for `share` of the episodes.
    pub fn new(cavs: usize, share: f64) -> Stage {
        Stage {
            cavs,
            share,
            traffic: 1.0,
            clutter: 1.0,
        }
    }

    /// The simulator configuration of this stage, from the configured one.
    pub fn sim(&self, base: &hil_sim::config::SimConfig) -> hil_sim::config::SimConfig {
        base.with_traffic_scaled(self.traffic)
            .with_clutter_scaled(self.clutter)
    }
}

/// The online stage's hyper-parameters. Defaults: the MAPPO paper's (Yu et al. 2022) for λ,
/// clip, epochs, gradient clip; γ 0.995 rather than its 0.99, because at 10 Hz a 0.99 horizon
/// (~10 s) hides the timeout 90 s ahead, so the deterministic policy learned to stop on the
/// approach and stay stopped (deployed failures at 1 CAV: 56 % [53, 59] with 0.995 against 75 %
/// [72, 77] with 0.99, 800 and 1,600 episodes from the same offline actors, 1,000 seeds); the
/// rest from runs measured here on cross4 with 1 CAV from the
/// offline actors (issue 6's note has them): 32 episodes per update, actor learning rate 1e-4
/// decaying linearly (3e-4 did not learn), initial σ 0.2 before the squash, and uniform
/// minibatches. Prioritized replay (`per: true`) is built and tested, but in those runs it made
/// the deployed policy worse while its weights were normalised by their maximum (success on 64
/// fixed seeds 0.30 against 0.48 uniform after 480 episodes); with the weights rescaled per
/// minibatch the one comparison so far was level after 350 episodes. Until it measures better
/// it is an option, not the default.
///
/// Session 7: σ follows a schedule from 0.2 to 0.03 (`final_log_std` −3.5) instead of being
/// learned, and model selection (`select_every` 8) ends the run with the kept actors. From the
/// same offline actors, 960 episodes on cross4 with 1 CAV (actions not yet over the V2I
/// channel), deployed with the safety filter on 1,000 seeds: learned σ (it stayed at 0.20) 49.8 % [46.7, 52.9] failures, 185
/// timeouts; scheduled σ 44.6 % [41.5, 47.7], 48 timeouts; the offline actors themselves
/// 43.8 % [40.8, 46.9], 39 timeouts. With a learned σ the training episodes never show the
/// deployed policy's stop (the noise, rectified at 0 m/s, makes a standing car creep off), so
/// fine-tuning taught the stop back.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappoConfig {
    /// Training episodes in all (the CLI's `--episodes` overrides it).
    pub episodes: usize,
    /// If set, the run's budget in agent-steps (transitions) instead of `episodes`: updates go
    /// on until their transitions sum to at least this, and the schedules (learning-rate decay,
    /// σ, the curriculum's shares, PER's β) follow the share of it spent. For comparing with
    /// trainers whose budget is counted in steps (Stable-Baselines3's `total_timesteps`).
    pub agent_steps: Option<usize>,
    /// Environments, i.e. whole episodes per update.
    pub envs: usize,
    /// Threads for rollouts and updates (1 or 2; the result is the same).
    pub threads: usize,
    /// Discount γ.
    pub gamma: f64,
    /// GAE λ.
    pub gae_lambda: f64,
    /// PPO clip ε.
    pub clip: f64,
    /// Passes over each rollout.
    pub epochs: usize,
    /// Transitions per minibatch.
    pub minibatch: usize,
    /// Actors' Adam learning rate. Small, because the actors start from the offline ones and the
    /// task is to keep what they know: session 12, from `rsu-train all --seed 1`'s offline
    /// actors with its configuration otherwise, the deployed policy at 1 / 2 / 3 CAVs (cross4,
    /// seeds 20,001–21,000, filter on) failed 4.4 / 17.6 / 38.5 % with 1e-4 and 3e-5 (model
    /// selection kept the offline actors both times) and 4.4 / 15.3 / 31.3 % with 1e-5 (it
    /// took the actors of episode 2,304).
    pub actor_lr: f64,
    /// Critic's Adam learning rate.
    pub critic_lr: f64,
    /// Decay both learning rates linearly to zero over the run (MAPPO's `use_linear_lr_decay`).
    pub lr_decay: bool,
    /// Entropy bonus coefficient.
    pub entropy_coef: f64,
    /// Global gradient-norm clip, per network.
    pub max_grad_norm: f64,
    /// Initial log σ of the action distribution (pre-squash units).
    pub init_log_std: f64,
    /// Lower bound of log σ.
    pub min_log_std: f64,
    /// If set, log σ is not learned but follows a schedule: from `init_log_std` linearly to this
    /// over the run, set after each update for the next rollouts ([`Learner::schedule_sigma`];
    /// why: the struct's docs).
    pub final_log_std: Option<f64>,
    /// Steps each agent's exploration noise is held for (1: fresh every step). Held noise
    /// explores what matters here — seconds of acceleration or steering — instead of 0.1 s
    /// jitters that average out; each step's action is still distributed `N(μ, σ²)` before the
    /// squash, and PPO's ratio uses that per-step density (as generalised state-dependent
    /// exploration does).
    pub noise_hold_steps: usize,
    /// Normalise value targets by the running return statistics.
    pub value_norm: bool,
    /// Prioritized replay over the rollout (false: uniform shuffling).
    pub per: bool,
    /// Priority exponent α.
    pub per_alpha: f64,
    /// Initial importance-weight exponent β (annealed to 1).
    pub per_beta0: f64,
    /// Priority floor ε.
    pub per_eps: f64,
    /// Updates at the start that train only the critic (at most; see
    /// `critic_warmup_explained_variance`).
    pub critic_warmup_updates: usize,
    /// The critic's warm-up ends early, after at least one update, once the explained variance
    /// of the returns by the rollout's values reaches this (MAPPO and SB3 watch the same
    /// number); `None`: warm up for exactly `critic_warmup_updates`.
    pub critic_warmup_explained_variance: Option<f64>,
    /// The critic's loss on the normalised value error `e`: `"mse"` (`e²/2`) or `"huber"`
    /// (`e²/2` for `|e| ≤ huber_delta`, linear beyond, as MAPPO's `use_huber_loss`).
    pub value_loss: ValueLoss,
    /// The Huber loss's threshold, in normalised return units (MAPPO's 10).
    pub huber_delta: f64,
    /// PPO's value clipping (MAPPO's `use_clipped_value_loss`): the new value is kept within
    /// this of the rollout's value, in normalised units, and the larger of the clipped and the
    /// unclipped loss is taken; `None`: off.
    pub value_clip: Option<f64>,
    /// How running out of time ends a CAV's trajectory (its own `scenario.timeout_s`, or the
    /// scenario's horizon, which times out every unfinished CAV). `"terminal"`: absorbing, with
    /// the timeout penalty — which the observation cannot predict, since the CAV's observation at the limit
    /// is the one it had for the ~800 steps before. `"bootstrap"`: a truncation, as SB3's
    /// `TimeLimit.truncated` and MAPPO's `use_proper_time_limits` treat it: GAE bootstraps from
    /// the critic's value where the CAV is, and the timeout penalty is not charged (waiting is
    /// still charged every step, by the reward's time penalty). Evaluation and outcomes are
    /// unchanged: a timeout is a failure either way.
    pub time_limit: TimeLimit,
    /// Weight of an imitation term in the actors' loss (ours, not the paper's; in the manner of
    /// DAPG's demonstration-augmented policy gradient): the squared error of each actor's
    /// squashed mean against the plant's privileged expert on every state the rollouts visit
    /// (`rule-bev`'s driver on the true state, DAgger's labeller), summed over the two actions
    /// and averaged over the minibatch, beside the PPO surrogate. It holds fine-tuning near the
    /// expert where the reward's gradient is noise and lets it move where the reward says the
    /// expert is wrong. 0 (the default) switches it off, and no expert is asked.
    pub expert_coef: f64,
    /// Weight of the PPO surrogate in the actors' loss (1, the default: PPO as published). 0
    /// leaves the imitation term alone ([`MappoConfig::expert_coef`]): on-policy imitation of
    /// the privileged expert on the states the rollouts visit, without the reward's gradient —
    /// the ablation that tells what the reward adds to the imitation term (with `per` off; with
    /// it on, the critic's TD errors still choose and weight the rows). 0 needs `expert_coef` > 0.
    pub surrogate_coef: f64,
    /// A fresh actor's (`--no-pretrain`) head starts with its weights ×0.01 and the bias that
    /// maps its output to 0 m/s² and 0 rad/s (CleanRL's small-std output layer). The affine
    /// squash maps 0 to the middle of the limits, −1.5 m/s² for −6…3, so a fresh head with bias
    /// 0 brakes every CAV to a stop. Pre-trained actors keep their own head.
    pub centred_head: bool,
    /// Trunk widths of a freshly initialised actor (a pre-trained one keeps its own).
    pub hidden: Vec<usize>,
    /// The critic's trunk widths.
    pub critic_hidden: Vec<usize>,
    /// Attention width of actors and critic (the `--no-attention` ablation sets `attention`
    /// false).
    pub d_model: usize,
    /// Attention heads.
    pub heads: usize,
    /// Self-attention branches in actor and critic.
    pub attention: bool,
    /// One actor for every role instead of one per role.
    pub shared_actor: bool,
    /// The curriculum.
    pub curriculum: Vec<Stage>,
    /// Maps, used in turn by update.
    pub maps: Vec<String>,
    /// Write a checkpoint every this many episodes (0: none).
    pub checkpoint_every: usize,
    /// Evaluate the deterministic policy (`tanh(μ)`, what is deployed) every this many updates
    /// (0: never), on the first map with the update's CAV count.
    pub eval_every: usize,
    /// Episodes of each such evaluation (seeds `1 … eval_episodes`; training episodes' seeds are
    /// hashed and do not repeat them).
    pub eval_episodes: usize,
    /// Model selection: before the first update, every this many updates and after the last,
    /// the exported policies are scored on the deployed code path (the runtime in-process, as
    /// `rsu-train eval`, with or without its safety filter: `select_filter`) over validation
    /// episodes (seeds from
    /// [`SELECT_SEED0`], disjoint from evaluation's and training's). The initial actors are kept
    /// first; later ones replace the kept ones when their score beats it by the `select_z`
    /// margin, and the run ends with the kept actors — so fine-tuning that does not help leaves
    /// the pre-trained policy. 0: off, the run ends with the last actors.
    pub select_every: usize,
    /// Score the policies for model selection with the runtime's safety filter on (`true`) or
    /// alone (`false`, the default: issue 23 asks the policy to drive by itself, and a score
    /// with the filter prefers actors the filter rescues).
    pub select_filter: bool,
    /// Validation episodes per CAV count of the curriculum in each score; the score is the
    /// success rate on the first map with its full traffic, averaged over those counts.
    pub select_episodes: usize,
    /// Later actors replace the kept ones only if their score is higher by more than this many
    /// standard errors of the difference of two success rates over the validation episodes
    /// (one-sided; 1.645 ≈ 95 %). On 100 seeds per count a score moves by ±10 points by chance
    /// alone, and with 0 (any higher score wins) a run kept actors scoring 0.62 against the
    /// start's 0.61 that deployed at 41.3 % failures against 34.9 % (1,000 seeds).
    pub select_z: f64,
}

/// The critic's loss ([`MappoConfig::value_loss`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ValueLoss {
    /// Half the squared error.
    Mse,
    /// Huber's loss with threshold [`MappoConfig::huber_delta`].
    Huber,
}

/// How running out of time ends a CAV's trajectory ([`MappoConfig::time_limit`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TimeLimit {
    /// Absorbing, with the timeout penalty.
    Terminal,
    /// A truncation: bootstrapped from the critic, no timeout penalty.
    Bootstrap,
}

/// First seed of the model-selection episodes ([`MappoConfig::select_every`]).
pub const SELECT_SEED0: u64 = 1_000_000_001;

/// CARLA Town03's main junction (built into hil_sim: `hil_sim::map::CARLA_TOWNS`).
pub const TOWN03_730: &str = "town03:730";

impl Default for MappoConfig {
    fn default() -> Self {
        MappoConfig {
            episodes: 2400,
            agent_steps: None,
            envs: 32,
            threads: 2,
            gamma: 0.995,
            gae_lambda: 0.95,
            clip: 0.2,
            epochs: 5,
            minibatch: 512,
            actor_lr: 1e-5,
            critic_lr: 5e-4,
            lr_decay: true,
            entropy_coef: 0.001,
            max_grad_norm: 10.0,
            init_log_std: -1.6,
            min_log_std: -4.0,
            final_log_std: Some(-3.5),
            noise_hold_steps: 1,
            value_norm: true,
            per: false,
            per_alpha: 0.6,
            per_beta0: 0.4,
            per_eps: 1e-3,
            critic_warmup_updates: 3,
            critic_warmup_explained_variance: None,
            value_loss: ValueLoss::Mse,
            huber_delta: 10.0,
            value_clip: None,
            time_limit: TimeLimit::Terminal,
            expert_coef: 0.0,
            surrogate_coef: 1.0,
            centred_head: true,
            hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            d_model: 64,
            heads: 4,
            attention: true,
            shared_actor: false,
            curriculum: vec![
                Stage {
                    traffic: 0.0,
                    clutter: 0.0,
                    ..Stage::new(1, 0.15)
                },
                Stage::new(1, 0.2),
                Stage::new(2, 0.3),
                Stage::new(3, 0.35),
            ],
            maps: vec!["cross4".into(), TOWN03_730.into()],
            checkpoint_every: 200,
            eval_every: 2,
            eval_episodes: 64,
            select_every: 8,
            select_filter: false,
            select_episodes: 100,
            select_z: 1.645,
        }
    }
}

impl MappoConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field: &'static str, rule: &'static str| Err(ConfigError { field, rule });
        let unit = |x: f64| x.is_finite() && (0.0..=1.0).contains(&x);
        let pos = |x: f64| x.is_finite() && x > 0.0;
        if self.episodes == 0 {
            return bad("episodes", "must be at least 1");
        }
        if self
            .agent_steps
            .is_some_and(|n| !(1..=1_000_000_000).contains(&n))
        {
            return bad("agent_steps", "must be 1 to 1e9 when set");
        }
        if self.envs == 0 || self.envs > 256 {
            return bad("envs", "must be 1 to 256");
        }
        if !(1..=2).contains(&self.threads) {
            return bad("threads", "must be 1 or 2");
        }
        if !unit(self.gamma) {
            return bad("gamma", "must be in [0, 1]");
        }
        if !unit(self.gae_lambda) {
            return bad("gae_lambda", "must be in [0, 1]");
        }
        if !(pos(self.clip) && self.clip < 1.0) {
            return bad("clip", "must be in (0, 1)");
        }
        if self.epochs == 0 {
            return bad("epochs", "must be at least 1");
        }
        if self.minibatch == 0 {
            return bad("minibatch", "must be at least 1");
        }
        if !pos(self.actor_lr) {
            return bad("actor_lr", "must be positive");
        }
        if !pos(self.critic_lr) {
            return bad("critic_lr", "must be positive");
        }
        if !(self.entropy_coef.is_finite() && self.entropy_coef >= 0.0) {
            return bad("entropy_coef", "must be ≥ 0");
        }
        if !pos(self.max_grad_norm) {
            return bad("max_grad_norm", "must be positive");
        }
        if !(self.init_log_std.is_finite() && self.init_log_std.abs() <= 5.0) {
            return bad("init_log_std", "must be in [-5, 5]");
        }
        if !(self.min_log_std.is_finite() && self.min_log_std <= self.init_log_std) {
            return bad("min_log_std", "must be finite and ≤ init_log_std");
        }
        if self
            .final_log_std
            .is_some_and(|f| !(f.is_finite() && f >= self.min_log_std && f <= self.init_log_std))
        {
            return bad(
                "final_log_std",
                "must be finite and in [min_log_std, init_log_std]",
            );
        }
        if !(1..=100).contains(&self.noise_hold_steps) {
            return bad("noise_hold_steps", "must be 1 to 100");
        }
        if !unit(self.per_alpha) {
            return bad("per_alpha", "must be in [0, 1]");
        }
        if !unit(self.per_beta0) {
            return bad("per_beta0", "must be in [0, 1]");
        }
        if !pos(self.per_eps) {
            return bad("per_eps", "must be positive");
        }
        if self
            .critic_warmup_explained_variance
            .is_some_and(|x| !(x.is_finite() && x <= 1.0))
        {
            return bad("critic_warmup_explained_variance", "must be finite and ≤ 1");
        }
        if !pos(self.huber_delta) {
            return bad("huber_delta", "must be positive");
        }
        if !(self.expert_coef.is_finite() && (0.0..=1000.0).contains(&self.expert_coef)) {
            return bad("expert_coef", "must be in [0, 1000]");
        }
        if !(self.surrogate_coef.is_finite() && (0.0..=1000.0).contains(&self.surrogate_coef)) {
            return bad("surrogate_coef", "must be in [0, 1000]");
        }
        if self.surrogate_coef == 0.0 && self.expert_coef == 0.0 {
            return bad(
                "surrogate_coef",
                "0 with expert_coef 0 leaves the actors without a gradient",
            );
        }
        if self.value_clip.is_some_and(|c| !pos(c)) {
            return bad("value_clip", "must be positive");
        }
        let widths_ok =
            |w: &[usize]| (1..=4).contains(&w.len()) && w.iter().all(|&x| (1..=1024).contains(&x));
        if !widths_ok(&self.hidden) {
            return bad("hidden", "1 to 4 widths, each 1 to 1024");
        }
        if !widths_ok(&self.critic_hidden) {
            return bad("critic_hidden", "1 to 4 widths, each 1 to 1024");
        }
        if self.attention {
            if !(1..=256).contains(&self.d_model) {
                return bad("d_model", "must be 1 to 256");
            }
            if !(1..=8).contains(&self.heads) || !self.d_model.is_multiple_of(self.heads) {
                return bad("heads", "must be 1 to 8 and divide d_model");
            }
        }
        if self.curriculum.is_empty() {
            return bad("curriculum", "needs at least one stage");
        }
        for st in &self.curriculum {
            if !(1..=MAX_CAVS).contains(&st.cavs) {
                return bad("curriculum", "every stage needs 1 to 8 CAVs");
            }
            if !pos(st.share) {
                return bad("curriculum", "every stage needs a positive share");
            }
            if !(0.0..=1.0).contains(&st.traffic) {
                return bad("curriculum", "every stage's traffic must be 0 to 1");
            }
            if !(0.0..=1.0).contains(&st.clutter) {
                return bad("curriculum", "every stage's clutter must be 0 to 1");
            }
        }
        if self.maps.is_empty() {
            return bad("maps", "needs at least one map");
        }
        if self.eval_every > 0 && !(1..=100_000).contains(&self.eval_episodes) {
            return bad("eval_episodes", "must be 1 to 100000 when eval_every > 0");
        }
        if !(self.select_z.is_finite() && self.select_z >= 0.0) {
            return bad("select_z", "must be finite and ≥ 0");
        }
        if self.select_every > 0 && !(1..=100_000).contains(&self.select_episodes) {
            return bad(
                "select_episodes",
                "must be 1 to 100000 when select_every > 0",
            );
        }
        Ok(())
    }

    /// The index of the curriculum stage of the update that starts at episode `done` (0 for an
    /// empty curriculum, which [`MappoConfig::validate`] refuses).
    pub fn stage_at(&self, done: usize) -> usize {
        self.stage_at_progress(done as f64 / self.episodes.max(1) as f64)
    }

    /// The index of the curriculum stage at `x`, the share of the run's budget spent.
    pub fn stage_at_progress(&self, x: f64) -> usize {
        let total: f64 = self.curriculum.iter().map(|s| s.share).sum();
        let mut edge = 0.0;
        for (i, st) in self.curriculum.iter().enumerate() {
            edge += st.share / total;
            if x < edge - 1e-12 {
                return i;
            }
        }
        self.curriculum.len().saturating_sub(1)
    }
}

// ----------------------------------------------------------------------------------------------
// Networks
// ----------------------------------------------------------------------------------------------

/// A batch of observations in the forms the networks read.
#[derive(Clone, Debug)]
pub struct ObsBatch {
    /// Flat observations `[n, OBS_DIM]`.
    pub flat: Array2<f32>,
    /// Ego tokens `[n, EGO_DIM]`.
    pub ego: Array2<f32>,
    /// Vehicle tokens `[n · K, VEH_DIM]`.
    pub veh: Array2<f32>,
    /// Pedestrian tokens `[n · P, PED_DIM]`.
    pub ped: Array2<f32>,
    /// Padding mask `[n, N_TOKENS]`.
    pub mask: Array2<bool>,
}

impl ObsBatch {
    /// The batch of `obs`.
    pub fn new<'a>(obs: impl ExactSizeIterator<Item = &'a Observation>) -> ObsBatch {
        let n = obs.len();
        let mut b = ObsBatch {
            flat: Array2::zeros((n, OBS_DIM)),
            ego: Array2::zeros((n, EGO_DIM)),
            veh: Array2::zeros((n * K_VEH, VEH_DIM)),
            ped: Array2::zeros((n * P_PED, PED_DIM)),
            mask: Array2::from_elem((n, N_TOKENS), false),
        };
        fn put(mut row: ndarray::ArrayViewMut1<'_, f32>, src: &[f32]) {
            row.iter_mut().zip(src).for_each(|(d, &s)| *d = s);
        }
        for (i, o) in obs.enumerate() {
            let t = o.tokens();
            put(b.flat.row_mut(i), &o.values);
            put(b.ego.row_mut(i), &t.ego);
            for (k, v) in t.veh.iter().enumerate() {
                put(b.veh.row_mut(i * K_VEH + k), v);
            }
            for (k, p) in t.ped.iter().enumerate() {
                put(b.ped.row_mut(i * P_PED + k), p);
            }
            b.mask
                .row_mut(i)
                .iter_mut()
                .zip(t.mask)
                .for_each(|(d, s)| *d = s);
        }
        b
    }

    /// Rows in the batch.
    pub fn len(&self) -> usize {
        self.flat.nrows()
    }

    /// Whether it has no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The actor's attention branch (FORMAT.md: `embed.*`, `attn.q/k/v`, `attn.out`).
#[derive(Clone, Debug, PartialEq)]
struct Branch {
    ego: Linear,
    veh: Linear,
    ped: Linear,
    attn: Attention,
    out: Linear,
}

/// What [`PolicyNet::forward`] keeps for the backward pass.
#[derive(Clone, Debug)]
pub struct PolicyPass {
    trunk: MlpCache<f32>,
    trunk_pre: Array2<f32>,
    branch: Option<(AttentionCache<f32>, Array2<f32>)>,
    z: Array2<f32>,
    /// The head's output: the pre-squash mean `μ`, `[n, 2]`.
    pub mean: Array2<f32>,
}

/// A role actor: the deployed network plus the learned log σ (module docs).
#[derive(Clone, Debug)]
pub struct PolicyNet {
    /// Parameters in the weight file's tensor order, then log σ (2 values).
    pub params: Params<f32>,
    trunk: Mlp,
    head: Linear,
    branch: Option<Branch>,
    hidden: Vec<usize>,
    /// Offset of log σ (= the number of exported parameters).
    log_std_at: usize,
}

fn linear(params: &mut Params<f32>, inputs: usize, outputs: usize, rng: &mut Rng) -> Linear {
    Linear::new(params, inputs, outputs, || rng.uniform())
}

fn zero(params: &mut Params<f32>, l: &Linear) {
    params.data[l.offset..l.offset + l.len()]
        .iter_mut()
        .for_each(|v| *v = 0.0);
}

/// Rows `[n, d]` placed into tokens `[n, t, d]` at token `j0 + k` for each row `i · per + k`.
fn place(x: &mut Array3<f32>, rows: &Array2<f32>, per: usize, j0: usize) {
    for (r, row) in rows.rows().into_iter().enumerate() {
        x.slice_mut(s![r / per, j0 + r % per, ..]).assign(&row);
    }
}

/// The inverse of [`place`]: the gradient rows of tokens `j0 .. j0 + per`.
fn gather(dx: &Array3<f32>, n: usize, per: usize, j0: usize) -> Array2<f32> {
    let d = dx.dim().2;
    Array2::from_shape_fn((n * per, d), |(r, c)| dx[[r / per, j0 + r % per, c]])
}

impl PolicyNet {
    /// A fresh actor with `hidden` widths and, with `d_model > 0`, an attention branch whose
    /// output projection is zero.
    pub fn new(
        hidden: &[usize],
        d_model: usize,
        heads: usize,
        init_log_std: f64,
        rng: &mut Rng,
    ) -> PolicyNet {
        let mut params = Params::new();
        let dims: Vec<usize> = std::iter::once(OBS_DIM)
            .chain(hidden.iter().copied())
            .collect();
        let trunk = Mlp::new(&mut params, &dims, rng);
        let h = *hidden.last().expect("at least one hidden layer");
        let head = linear(&mut params, h, 2, rng);
        let branch = (d_model > 0).then(|| {
            let ego = linear(&mut params, EGO_DIM, d_model, rng);
            let veh = linear(&mut params, VEH_DIM, d_model, rng);
            let ped = linear(&mut params, PED_DIM, d_model, rng);
            let attn = Attention::new(&mut params, d_model, heads, || rng.uniform());
            let out = linear(&mut params, d_model, h, rng);
            zero(&mut params, &out);
            Branch {
                ego,
                veh,
                ped,
                attn,
                out,
            }
        });
        let log_std_at = params.alloc(2, |_| init_log_std as f32);
        PolicyNet {
            params,
            trunk,
            head,
            branch,
            hidden: hidden.to_vec(),
            log_std_at,
        }
    }

    /// An actor that starts as the policy of `file` (an offline actor, or a checkpoint): its
    /// tensors are copied; a branch the file lacks is added fresh with a zero output projection
    /// (so the actions are unchanged), one it has is kept.
    pub fn from_file(
        file: &WeightFile,
        d_model: usize,
        heads: usize,
        init_log_std: f64,
        rng: &mut Rng,
    ) -> PolicyNet {
        let hidden: Vec<usize> = file.header.hidden().iter().map(|&w| w as usize).collect();
        let (d, h) = if file.header.d_model > 0 {
            (file.header.d_model as usize, file.header.heads as usize)
        } else {
            (d_model, heads)
        };
        let mut net = PolicyNet::new(&hidden, d, h, init_log_std, rng);
        let mut at = 0;
        for t in &file.tensors {
            net.params.data[at..at + t.data.len()].copy_from_slice(&t.data);
            at += t.data.len();
        }
        net
    }

    /// Scales the head's weights by 0.01 and sets its bias so that the output maps to 0 m/s²
    /// and 0 rad/s under [`to_limits`] ([`MappoConfig::centred_head`]).
    pub fn centre_head(&mut self) {
        let (o, n_w) = (self.head.offset, self.head.inputs * self.head.outputs);
        self.params.data[o..o + n_w]
            .iter_mut()
            .for_each(|w| *w *= 0.01);
        self.params.data[o + n_w..o + n_w + 2].copy_from_slice(&centred_bias());
    }

    /// The trunk widths.
    pub fn hidden(&self) -> &[usize] {
        &self.hidden
    }

    /// The learned log σ.
    pub fn log_std(&self) -> [f32; 2] {
        [
            self.params.data[self.log_std_at],
            self.params.data[self.log_std_at + 1],
        ]
    }

    /// The architecture of the exported file.
    pub fn architecture(&self) -> Architecture {
        let l = ActionLimits::default();
        let (d_model, heads) = self
            .branch
            .as_ref()
            .map_or((0, 0), |b| (b.attn.d_model as u32, b.attn.heads as u32));
        Architecture {
            hidden: self.hidden.iter().map(|&w| w as u32).collect(),
            d_model,
            heads,
            action_low: [l.low[0] as f32, l.low[1] as f32],
            action_high: [l.high[0] as f32, l.high[1] as f32],
        }
    }

    /// The actor as a weight file for `role` (a copy: the buffer is in the file's order).
    pub fn export(&self, role: Role) -> WeightFile {
        weight_file(
            &self.params.data[..self.log_std_at],
            role,
            &self.architecture(),
        )
    }

    /// The pre-squash mean for a batch, and the cache for [`PolicyNet::backward`].
    pub fn forward(&self, b: &ObsBatch) -> PolicyPass {
        let p = &self.params;
        let (trunk_pre, trunk) = self.trunk.forward(p, b.flat.clone());
        let mut z = relu(&trunk_pre);
        let branch = self.branch.as_ref().map(|br| {
            let n = b.len();
            let d = br.attn.d_model;
            let mut x = Array3::zeros((n, N_TOKENS, d));
            place(&mut x, &br.ego.forward(p, b.ego.view()), 1, 0);
            place(&mut x, &br.veh.forward(p, b.veh.view()), K_VEH, 1);
            place(&mut x, &br.ped.forward(p, b.ped.view()), P_PED, 1 + K_VEH);
            let (u3, cache) = br.attn.forward(p, x.view(), b.mask.view(), 1);
            let u = u3.index_axis(Axis(1), 0).to_owned();
            z += &br.out.forward(p, u.view());
            (cache, u)
        });
        let mean = self.head.forward(p, z.view());
        PolicyPass {
            trunk,
            trunk_pre,
            branch,
            z,
            mean,
        }
    }

    /// Adds the gradients of a loss whose gradient with respect to the mean is `d_mean` (and to
    /// log σ is `d_log_std`).
    pub fn backward(
        &mut self,
        b: &ObsBatch,
        pass: &PolicyPass,
        d_mean: ArrayView2<'_, f32>,
        d_log_std: [f32; 2],
    ) {
        let p = &mut self.params;
        let dz = self.head.backward(p, pass.z.view(), d_mean);
        if let (Some(br), Some((cache, u))) = (self.branch.as_ref(), pass.branch.as_ref()) {
            let n = b.len();
            let du = br.out.backward(p, u.view(), dz.view());
            let du3 = du.insert_axis(Axis(1));
            let dx = br.attn.backward(p, cache, du3.view());
            br.ego
                .backward(p, b.ego.view(), gather(&dx, n, 1, 0).view());
            br.veh
                .backward(p, b.veh.view(), gather(&dx, n, K_VEH, 1).view());
            br.ped
                .backward(p, b.ped.view(), gather(&dx, n, P_PED, 1 + K_VEH).view());
        }
        let dt = relu_backward(&pass.trunk_pre, dz.view());
        self.trunk.backward(p, &pass.trunk, dt.view());
        p.grad[self.log_std_at] += d_log_std[0];
        p.grad[self.log_std_at + 1] += d_log_std[1];
    }

    /// The deployed action (`tanh(μ)` mapped to the limits) for each observation.
    pub fn deterministic(&self, obs: &[Observation]) -> Vec<[f32; 2]> {
        let pass = self.forward(&ObsBatch::new(obs.iter()));
        (0..obs.len())
            .map(|i| to_limits([pass.mean[[i, 0]].tanh(), pass.mean[[i, 1]].tanh()]))
            .collect()
    }
}

/// A weight file for `role` of architecture `arch` from parameters in the file's tensor order.
pub fn weight_file(data: &[f32], role: Role, arch: &Architecture) -> WeightFile {
    let mut file = WeightFile::zeros(arch.header(role));
    let mut at = 0;
    for t in &mut file.tensors {
        let n = t.data.len();
        t.data.copy_from_slice(&data[at..at + n]);
        at += n;
    }
    debug_assert_eq!(at, data.len(), "parameter count of the architecture");
    file
}

/// The pre-squash output that [`to_limits`] maps to 0 m/s² and 0 rad/s: `atanh(−mid / half)`
/// per action, with `mid` and `half` the middle and half-width of its limits (for −6…3 m/s²,
/// `atanh(1/3)` ≈ 0.347).
pub fn centred_bias() -> [f32; 2] {
    let l = ActionLimits::default();
    std::array::from_fn(|j| {
        let (mid, half) = ((l.low[j] + l.high[j]) / 2.0, (l.high[j] - l.low[j]) / 2.0);
        (-mid / half).clamp(-0.999, 0.999).atanh() as f32
    })
}

/// A command in m/s², rad/s mapped to the squashed space `(−1, 1)` (the inverse of
/// [`to_limits`], held just inside the open interval): the target of the imitation term and of
/// DAgger's fit.
pub fn squash_target(a: [f32; 2]) -> [f32; 2] {
    let l = ActionLimits::default();
    std::array::from_fn(|j| {
        let (lo, hi) = (l.low[j] as f32, l.high[j] as f32);
        (2.0 * (a[j] - lo) / (hi - lo) - 1.0).clamp(-0.999, 0.999)
    })
}

/// A squashed action in `(-1, 1)²` mapped to the vehicle's limits (m/s², rad/s).
pub fn to_limits(a: [f32; 2]) -> [f32; 2] {
    let l = ActionLimits::default();
    let mut out = [0.0f32; 2];
    for j in 0..2 {
        let (lo, hi) = (l.low[j] as f32, l.high[j] as f32);
        out[j] = lo + (a[j] + 1.0) / 2.0 * (hi - lo);
    }
    out
}

/// A batch of critic inputs: each agent's observation and its peers' (the other CAVs active in
/// its environment at that step).
#[derive(Clone, Debug)]
pub struct CriticBatch {
    /// Own observations `[n, OBS_DIM]`.
    pub own: Array2<f32>,
    /// Tokens `[n · t, OBS_DIM]`: the own observation, then the peers', zero-padded.
    pub tokens: Array2<f32>,
    /// Tokens per row.
    pub t: usize,
    /// Mask `[n, t]`.
    pub mask: Array2<bool>,
}

impl CriticBatch {
    /// The batch of `(own, peers)` rows.
    pub fn new(rows: &[(&Observation, &[Observation])]) -> CriticBatch {
        let n = rows.len();
        let t = 1 + rows
            .iter()
            .map(|r| r.1.len())
            .max()
            .unwrap_or(0)
            .min(MAX_CAVS - 1);
        let mut b = CriticBatch {
            own: Array2::zeros((n, OBS_DIM)),
            tokens: Array2::zeros((n * t, OBS_DIM)),
            t,
            mask: Array2::from_elem((n, t), false),
        };
        for (i, (own, peers)) in rows.iter().enumerate() {
            let put = |dst: &mut Array2<f32>, r: usize, o: &Observation| {
                dst.row_mut(r)
                    .iter_mut()
                    .zip(o.values.iter())
                    .for_each(|(d, &s)| *d = s);
            };
            put(&mut b.own, i, own);
            put(&mut b.tokens, i * t, own);
            b.mask[[i, 0]] = true;
            for (k, o) in peers.iter().take(t - 1).enumerate() {
                put(&mut b.tokens, i * t + 1 + k, o);
                b.mask[[i, 1 + k]] = true;
            }
        }
        b
    }
}

/// What [`CentralCritic::forward`] keeps.
#[derive(Clone, Debug)]
pub struct CriticPass {
    trunk: MlpCache<f32>,
    trunk_pre: Array2<f32>,
    branch: Option<(AttentionCache<f32>, Array2<f32>)>,
    z: Array2<f32>,
    /// Normalised values `[n]`.
    pub value: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq)]
struct CriticBranch {
    embed: Linear,
    attn: Attention,
    out: Linear,
}

/// The shared centralised critic (module docs).
#[derive(Clone, Debug)]
pub struct CentralCritic {
    /// Parameters.
    pub params: Params<f32>,
    trunk: Mlp,
    head: Linear,
    branch: Option<CriticBranch>,
}

impl CentralCritic {
    /// A fresh critic.
    pub fn new(hidden: &[usize], d_model: usize, heads: usize, rng: &mut Rng) -> CentralCritic {
        let mut params = Params::new();
        let dims: Vec<usize> = std::iter::once(OBS_DIM)
            .chain(hidden.iter().copied())
            .collect();
        let trunk = Mlp::new(&mut params, &dims, rng);
        let h = *hidden.last().expect("at least one hidden layer");
        let head = linear(&mut params, h, 1, rng);
        let branch = (d_model > 0).then(|| CriticBranch {
            embed: linear(&mut params, OBS_DIM, d_model, rng),
            attn: Attention::new(&mut params, d_model, heads, || rng.uniform()),
            out: linear(&mut params, d_model, h, rng),
        });
        CentralCritic {
            params,
            trunk,
            head,
            branch,
        }
    }

    /// Normalised values for a batch.
    pub fn forward(&self, b: &CriticBatch) -> CriticPass {
        let p = &self.params;
        let (trunk_pre, trunk) = self.trunk.forward(p, b.own.clone());
        let mut z = relu(&trunk_pre);
        let branch = self.branch.as_ref().map(|br| {
            let n = b.own.nrows();
            let e = br.embed.forward(p, b.tokens.view());
            let x = e
                .into_shape_with_order((n, b.t, br.attn.d_model))
                .expect("tokens are n · t rows");
            let (u3, cache) = br.attn.forward(p, x.view(), b.mask.view(), 1);
            let u = u3.index_axis(Axis(1), 0).to_owned();
            z += &br.out.forward(p, u.view());
            (cache, u)
        });
        let v = self.head.forward(p, z.view());
        CriticPass {
            trunk,
            trunk_pre,
            branch,
            z,
            value: v.column(0).to_vec(),
        }
    }

    /// Adds the gradients of a loss with gradient `dv` with respect to the values.
    pub fn backward(&mut self, b: &CriticBatch, pass: &CriticPass, dv: &[f32]) {
        let p = &mut self.params;
        let dv = Array2::from_shape_fn((dv.len(), 1), |(i, _)| dv[i]);
        let dz = self.head.backward(p, pass.z.view(), dv.view());
        if let (Some(br), Some((cache, u))) = (self.branch.as_ref(), pass.branch.as_ref()) {
            let n = b.own.nrows();
            let du = br.out.backward(p, u.view(), dz.view());
            let dx = br.attn.backward(p, cache, du.insert_axis(Axis(1)).view());
            let de = dx
                .into_shape_with_order((n * b.t, br.attn.d_model))
                .expect("same element count");
            br.embed.backward(p, b.tokens.view(), de.view());
        }
        let dt = relu_backward(&pass.trunk_pre, dz.view());
        self.trunk.backward(p, &pass.trunk, dt.view());
    }
}

/// Running mean and variance of the returns (module docs).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ValueNorm {
    count: f64,
    mean: f64,
    m2: f64,
    enabled: bool,
}

impl ValueNorm {
    /// Statistics of nothing yet (the identity until the first update).
    pub fn new(enabled: bool) -> ValueNorm {
        ValueNorm {
            count: 0.0,
            mean: 0.0,
            m2: 0.0,
            enabled,
        }
    }

    /// Adds a batch of returns (Chan et al.'s parallel merge).
    pub fn update(&mut self, xs: &[f64]) {
        if !self.enabled || xs.is_empty() {
            return;
        }
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let m2: f64 = xs.iter().map(|x| (x - mean).powi(2)).sum();
        let total = self.count + n;
        let delta = mean - self.mean;
        self.mean += delta * n / total;
        self.m2 += m2 + delta * delta * self.count * n / total;
        self.count = total;
    }

    fn std(&self) -> f64 {
        if self.count < 2.0 {
            1.0
        } else {
            (self.m2 / self.count).sqrt().max(1e-2)
        }
    }

    /// A return in the critic's units.
    pub fn normalise(&self, x: f64) -> f64 {
        if self.enabled && self.count > 0.0 {
            (x - self.mean) / self.std()
        } else {
            x
        }
    }

    /// A critic output in return units.
    pub fn denormalise(&self, v: f64) -> f64 {
        if self.enabled && self.count > 0.0 {
            v * self.std() + self.mean
        } else {
            v
        }
    }
}

// ----------------------------------------------------------------------------------------------
// The algorithm's pieces
// ----------------------------------------------------------------------------------------------

/// GAE(λ) over one trajectory (Schulman et al. 2016): with `δ_t = r_t + γ (1 − d_t) V_{t+1} −
/// V_t` and `A_t = δ_t + γ λ (1 − d_t) A_{t+1}`, returns `(A, A + V)`. `values[t]` is `V(s_t)`;
/// `last_value` is `V(s_T)` after the final step (used only if it is not terminal).
pub fn gae(
    rewards: &[f64],
    values: &[f64],
    terminal: &[bool],
    last_value: f64,
    gamma: f64,
    lambda: f64,
) -> (Vec<f64>, Vec<f64>) {
    let n = rewards.len();
    let mut adv = vec![0.0; n];
    let mut next_value = last_value;
    let mut next_adv = 0.0;
    for t in (0..n).rev() {
        let keep = if terminal[t] { 0.0 } else { 1.0 };
        let delta = rewards[t] + gamma * keep * next_value - values[t];
        next_adv = delta + gamma * lambda * keep * next_adv;
        adv[t] = next_adv;
        next_value = values[t];
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

/// PPO's clipped surrogate for one sample (Schulman et al. 2017, eq. 7):
/// `min(ρ A, clip(ρ, 1 − ε, 1 + ε) A)` with `ρ = exp(log π_new − log π_old)`; returns the value
/// and its derivative with respect to `log π_new` (0 where the clipped term is the smaller and
/// the ratio is outside the clip range).
pub fn ppo_surrogate(logp_new: f64, logp_old: f64, adv: f64, clip: f64) -> (f64, f64) {
    let ratio = (logp_new - logp_old).exp();
    let clipped = ratio.clamp(1.0 - clip, 1.0 + clip);
    let (a, b) = (ratio * adv, clipped * adv);
    if a <= b {
        (a, ratio * adv)
    } else {
        (b, if clipped == ratio { ratio * adv } else { 0.0 })
    }
}

/// Prioritized sampling over a rollout's transitions (Schaul et al. 2016, proportional variant).
#[derive(Clone, Debug)]
pub struct Prioritized {
    priority: Vec<f64>,
    alpha: f64,
    eps: f64,
}

impl Prioritized {
    /// Priorities `(|δ_i| + ε)^α` from the TD errors.
    pub fn new(td: &[f64], alpha: f64, eps: f64) -> Prioritized {
        Prioritized {
            priority: td.iter().map(|d| (d.abs() + eps).powf(alpha)).collect(),
            alpha,
            eps,
        }
    }

    /// `P(i)` for every transition.
    pub fn probabilities(&self) -> Vec<f64> {
        let total: f64 = self.priority.iter().sum();
        self.priority.iter().map(|p| p / total).collect()
    }

    /// Draws `k` indices with replacement, with their importance weights
    /// `(1/(B·P(i)))^β / max_j (1/(B·P(j)))^β` (the maximum over the whole rollout, so weights
    /// are ≤ 1 and comparable between minibatches).
    pub fn sample(&self, k: usize, beta: f64, rng: &mut Rng) -> (Vec<usize>, Vec<f64>) {
        let p = self.probabilities();
        let b = p.len() as f64;
        let min_p = p.iter().copied().fold(f64::INFINITY, f64::min);
        let w_max = (1.0 / (b * min_p)).powf(beta);
        let mut cum = Vec::with_capacity(p.len());
        let mut acc = 0.0;
        for &x in &p {
            acc += x;
            cum.push(acc);
        }
        let mut idx = Vec::with_capacity(k);
        let mut w = Vec::with_capacity(k);
        for _ in 0..k {
            let r = rng.uniform() * acc;
            let i = cum.partition_point(|&c| c <= r).min(p.len() - 1);
            idx.push(i);
            w.push((1.0 / (b * p[i])).powf(beta) / w_max);
        }
        (idx, w)
    }

    /// New TD errors for transitions `idx`.
    pub fn refresh(&mut self, idx: &[usize], td: &[f64]) {
        for (&i, d) in idx.iter().zip(td) {
            self.priority[i] = (d.abs() + self.eps).powf(self.alpha);
        }
    }
}

// ----------------------------------------------------------------------------------------------
// Rollouts
// ----------------------------------------------------------------------------------------------

/// One agent-step of a rollout.
#[derive(Clone, Debug)]
pub struct Transition {
    /// The observation.
    pub obs: Observation,
    /// The other active CAVs' observations at this step (the critic's tokens).
    pub peers: Vec<Observation>,
    /// Which actor acts (`Role as usize`).
    pub role: usize,
    /// The pre-squash sample `u`.
    pub u: [f32; 2],
    /// `log N(u; μ_old, σ_old)`.
    pub logp: f32,
    /// `V(s)` in return units when it was collected.
    pub value: f32,
    /// The expert's command for this state in the squashed space (with
    /// [`MappoConfig::expert_coef`] > 0; else `None`).
    pub expert: Option<[f32; 2]>,
    /// The reward of the step.
    pub reward: f32,
    /// The state after this step is absorbing (the agent got through, crashed, left the road,
    /// or, with [`MappoConfig::time_limit`] `terminal`, ran out of time: its own limit or the
    /// scenario's horizon): no value follows.
    pub terminal: bool,
    /// When the trajectory is cut off here by an end the agent did not cause (another road
    /// user's crash, another CAV's failure) or, with `time_limit` `bootstrap`, by running out of
    /// time: `V(s')` in return units, the GAE bootstrap; else 0.
    pub bootstrap: f32,
}

/// One whole episode of one environment.
#[derive(Clone, Debug)]
pub struct EpisodeRollout {
    /// Transitions, grouped by agent in time order: agent trajectories are contiguous ranges.
    pub transitions: Vec<Transition>,
    /// The agent trajectories' ranges in `transitions`.
    pub trajectories: Vec<Range<usize>>,
    /// How the episode ended.
    pub outcome: Outcome,
    /// Sum of every CAV's rewards, divided by the CAV count.
    pub reward_per_cav: f64,
    /// Steps the episode took.
    pub steps: usize,
}

/// The role an observation's one-hot names (straight if none).
pub fn role_of(o: &Observation) -> usize {
    let r = o.role();
    (0..3).max_by(|&a, &b| r[a].total_cmp(&r[b])).unwrap_or(1)
}

/// Gaussian log-density of `u` around `mean` with `log_std`.
fn log_prob(u: [f32; 2], mean: [f32; 2], log_std: [f32; 2]) -> f32 {
    let c = 0.5 * (2.0 * std::f64::consts::PI).ln();
    (0..2)
        .map(|j| {
            let s = f64::from(log_std[j]).exp();
            let z = (f64::from(u[j]) - f64::from(mean[j])) / s;
            -0.5 * z * z - f64::from(log_std[j]) - c
        })
        .sum::<f64>() as f32
}

/// The critic's values (in return units) of the agents `agents` of one step, each with the
/// other listed agents as its peers; and those peer lists.
fn values_of(
    critic: &CentralCritic,
    norm: &ValueNorm,
    obs: &[Observation],
    agents: &[usize],
) -> (Vec<Vec<Observation>>, Vec<f32>) {
    if agents.is_empty() {
        return (Vec::new(), Vec::new());
    }
    let peers: Vec<Vec<Observation>> = agents
        .iter()
        .map(|&n| {
            agents
                .iter()
                .filter(|&&m| m != n)
                .map(|&m| obs[m])
                .collect()
        })
        .collect();
    let rows: Vec<(&Observation, &[Observation])> = agents
        .iter()
        .zip(&peers)
        .map(|(&n, p)| (&obs[n], p.as_slice()))
        .collect();
    let values = critic
        .forward(&CriticBatch::new(&rows))
        .value
        .iter()
        .map(|&v| norm.denormalise(f64::from(v)) as f32)
        .collect();
    (peers, values)
}

/// Runs one whole episode of `env` with seed `seed`, sampling from the learner's actors with
/// noise from `rng`, each agent's noise held for `noise_hold_steps`.
pub fn run_episode(env: &mut Env, seed: u64, learner: &Learner, rng: &mut Rng) -> EpisodeRollout {
    let (actors, actor_of, critic, norm) = (
        &learner.actors,
        learner.actor_of,
        &learner.critic,
        &learner.norm,
    );
    let cavs = env.cavs();
    let hold = learner.cfg.noise_hold_steps.max(1);
    let truncate = learner.cfg.time_limit == TimeLimit::Bootstrap;
    let timeout_penalty = env.config().reward.penalty as f32;
    if learner.cfg.expert_coef > 0.0 {
        env.set_expert(Some(ExpertSensing::GroundTruth));
    }
    let mut open: Vec<Vec<Transition>> = vec![Vec::new(); cavs];
    let mut done_trajs: Vec<Vec<Transition>> = Vec::new();
    let mut noise = vec![[0.0f64; 2]; cavs];
    let mut since = vec![0usize; cavs];
    let mut step = env.reset(seed).clone();
    let mut total = 0.0f64;
    let mut steps = 0usize;
    let outcome = loop {
        let active: Vec<usize> = (0..cavs).filter(|&n| step.active[n]).collect();
        let mut actions = vec![[0.0f32; 2]; cavs];
        let mut fresh: Vec<(usize, Transition)> = Vec::with_capacity(active.len());
        if !active.is_empty() {
            let (peers, values) = values_of(critic, norm, &step.obs, &active);
            for (k, &n) in active.iter().enumerate() {
                let o = step.obs[n];
                let role = role_of(&o);
                let actor = &actors[actor_of[role]];
                let pass = actor.forward(&ObsBatch::new(std::iter::once(&o)));
                let mean = [pass.mean[[0, 0]], pass.mean[[0, 1]]];
                let ls = actor.log_std();
                if since[n].is_multiple_of(hold) {
                    noise[n] = [rng.normal(), rng.normal()];
                }
                since[n] += 1;
                let u = [
                    mean[0] + (f64::from(ls[0]).exp() * noise[n][0]) as f32,
                    mean[1] + (f64::from(ls[1]).exp() * noise[n][1]) as f32,
                ];
                actions[n] = to_limits([u[0].tanh(), u[1].tanh()]);
                fresh.push((
                    n,
                    Transition {
                        obs: o,
                        peers: peers[k].clone(),
                        role,
                        u,
                        logp: log_prob(u, mean, ls),
                        value: values[k],
                        expert: step.expert.get(n).copied().flatten().map(squash_target),
                        reward: 0.0,
                        terminal: false,
                        bootstrap: 0.0,
                    },
                ));
            }
        }
        step = env.step(&actions).clone();
        steps += 1;
        // Agents whose trajectory the episode's end cuts off (an end they did not cause, or,
        // with `time_limit: bootstrap`, their own time limit) get the value of where they are.
        let cut: Vec<usize> = if step.done {
            fresh
                .iter()
                .map(|(n, _)| *n)
                .filter(|&n| {
                    let i = step.info.cav.get(n).copied().unwrap_or_default();
                    step.active[n] && !(i.collided || i.off_road || (i.timed_out && !truncate))
                })
                .collect()
        } else {
            Vec::new()
        };
        let (_, cut_values) = values_of(critic, norm, &step.obs, &cut);
        for (n, mut t) in fresh {
            t.reward = step.rewards[n];
            total += f64::from(t.reward);
            let end = step.done || !step.active[n];
            match cut.iter().position(|&m| m == n) {
                Some(k) => {
                    t.bootstrap = cut_values[k];
                    if step.info.cav.get(n).is_some_and(|i| i.timed_out) {
                        // A truncation: the time limit's penalty is not the state's doing.
                        t.reward += timeout_penalty;
                    }
                }
                None => t.terminal = end,
            }
            open[n].push(t);
            if end {
                done_trajs.push(std::mem::take(&mut open[n]));
            }
        }
        if step.done {
            break step.info.outcome.unwrap_or(Outcome::Timeout);
        }
    };
    // Anything still open ended with the episode (cannot happen: the last step is terminal).
    done_trajs.extend(open.into_iter().filter(|t| !t.is_empty()));
    let mut transitions = Vec::new();
    let mut trajectories = Vec::new();
    for t in done_trajs {
        let at = transitions.len();
        transitions.extend(t);
        trajectories.push(at..transitions.len());
    }
    EpisodeRollout {
        transitions,
        trajectories,
        outcome,
        reward_per_cav: total / cavs as f64,
        steps,
    }
}

// ----------------------------------------------------------------------------------------------
// The learner
// ----------------------------------------------------------------------------------------------

/// What one update did (means over its minibatches).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct UpdateStats {
    /// Transitions in the rollout.
    pub transitions: usize,
    /// The actors' surrogate loss (negated clipped surrogate, weighted).
    pub actor_loss: f64,
    /// The critic's loss: half the squared error of the normalised value, unweighted, over the
    /// minibatches as the critic meets them.
    pub critic_loss: f64,
    /// Explained variance of the returns by the values the rollout was collected with,
    /// `1 − Var(G − V) / Var(G)` (1: perfect, 0: no better than the mean).
    pub explained_variance: f64,
    /// Entropy of the action distribution (mean over actors).
    pub entropy: f64,
    /// Approximate KL divergence from the rollout's policy (`(ρ − 1) − log ρ`).
    pub approx_kl: f64,
    /// Share of samples whose ratio was clipped.
    pub clip_frac: f64,
    /// The imitation term ([`MappoConfig::expert_coef`] × squared error to the expert, summed
    /// over the two actions; 0 when off).
    pub imitation_loss: f64,
    /// Mean σ of the actions (normalised units, pre-squash).
    pub std: f64,
    /// The actors were updated (false during the critic's warm-up).
    pub actors_trained: bool,
    /// The actors' gradient steps in this update, counted as minibatches: in each, every actor
    /// whose role has rows in it takes one step (0 during the warm-up).
    pub actor_steps: usize,
    /// The actors' learning rate in this update (after the decay).
    pub actor_lr: f64,
    /// Gradient steps of the critic.
    pub critic_steps: usize,
    /// Per actor tensor, how much the update moved it (the attention branch's included), so
    /// that a tensor that does not train shows.
    pub tensors: Vec<TensorChange>,
    /// RMS change of the critic's parameters in this update.
    pub critic_rms_change: f64,
}

/// How one update moved one actor tensor.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct TensorChange {
    /// The actor: its role's name, or `shared`.
    pub actor: String,
    /// The tensor's name in the weight file (`log_std` for σ).
    pub tensor: String,
    /// RMS of the change, `√(mean (w_after − w_before)²)`.
    pub rms_change: f64,
    /// RMS of the values after the update.
    pub rms: f64,
}

fn rms(x: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for v in x {
        s += v * v;
        n += 1;
    }
    if n == 0 {
        0.0
    } else {
        (s / n as f64).sqrt()
    }
}

/// Per tensor of `after` (in the weight file's order, then log σ), the change from `before`.
fn tensor_changes(actor: &str, net: &PolicyNet, before: &[f32]) -> Vec<TensorChange> {
    let after = &net.params.data;
    let header = net.architecture().header(Role::Straight);
    let mut at = 0;
    let mut out = Vec::new();
    let mut push = |tensor: &str, r: Range<usize>| {
        out.push(TensorChange {
            actor: actor.to_string(),
            tensor: tensor.to_string(),
            rms_change: rms(r
                .clone()
                .map(|i| f64::from(after[i]) - f64::from(before[i]))),
            rms: rms(r.map(|i| f64::from(after[i]))),
        });
    };
    for t in header.expected_tensors() {
        push(t.name.as_str(), at..at + t.shape.len());
        at += t.shape.len();
    }
    push("log_std", at..at + 2);
    out
}

/// The state of an online run: actors, critic, their optimisers and the value statistics.
#[derive(Clone, Debug)]
pub struct Learner {
    /// Configuration.
    pub cfg: MappoConfig,
    /// The actors (three, or one when shared).
    pub actors: Vec<PolicyNet>,
    /// Which actor each role uses.
    pub actor_of: [usize; 3],
    actor_opt: Vec<Adam<f32>>,
    /// The shared critic.
    pub critic: CentralCritic,
    critic_opt: Adam<f32>,
    /// Value normalisation.
    pub norm: ValueNorm,
    /// Updates done.
    pub updates: usize,
    /// Under model selection, which training point the actors are from (set at the run's end).
    pub selected: Option<crate::online::Selected>,
    /// The critic's warm-up is over and the actors train.
    pub actors_started: bool,
    seed: u64,
}

/// Seed of training episode `e` (far from the small seeds evaluation uses).
pub fn episode_seed(seed: u64, e: usize) -> u64 {
    sub_seed(seed, 0x6f6e_6c69_0000_0000 + e as u64)
}

impl Learner {
    /// A learner; `init` holds the three offline actors (left, straight, right), or `None` for
    /// fresh ones (`--no-pretrain`). With `shared_actor`, the shared actor starts from the
    /// straight actor.
    pub fn new(cfg: MappoConfig, init: Option<&[WeightFile; 3]>, seed: u64) -> Learner {
        let mut rng = Rng::new(sub_seed(seed, 11));
        let d = if cfg.attention { cfg.d_model } else { 0 };
        let make = |role: usize, rng: &mut Rng| match init {
            Some(files) => PolicyNet::from_file(&files[role], d, cfg.heads, cfg.init_log_std, rng),
            None => PolicyNet::new(&cfg.hidden, d, cfg.heads, cfg.init_log_std, rng),
        };
        let (mut actors, actor_of) = if cfg.shared_actor {
            (vec![make(Role::Straight as usize, &mut rng)], [0, 0, 0])
        } else {
            (
                (0..3).map(|r| make(r, &mut rng)).collect::<Vec<_>>(),
                [0, 1, 2],
            )
        };
        if init.is_none() && cfg.centred_head {
            actors.iter_mut().for_each(PolicyNet::centre_head);
        }
        let critic = CentralCritic::new(&cfg.critic_hidden, d, cfg.heads.max(1), &mut rng);
        Learner {
            actor_opt: actors
                .iter()
                .map(|_| Adam::new(cfg.actor_lr as f32))
                .collect(),
            critic_opt: Adam::new(cfg.critic_lr as f32),
            norm: ValueNorm::new(cfg.value_norm),
            actors,
            actor_of,
            critic,
            updates: 0,
            selected: None,
            actors_started: false,
            seed,
            cfg,
        }
    }

    /// The three role policies as weight files.
    pub fn export(&self) -> [WeightFile; 3] {
        [Role::Left, Role::Straight, Role::Right]
            .map(|r| self.actors[self.actor_of[r as usize]].export(r))
    }

    /// Runs one whole episode in each environment: environment `k` runs training episode
    /// `first + k` (its seed and its sampling noise are the episode's own), on the configured
    /// threads.
    pub fn collect(&self, envs: &mut [Env], first: usize) -> Vec<EpisodeRollout> {
        let run = |k: usize, env: &mut Env| {
            flush_denormals();
            let e = first + k;
            let mut rng = Rng::new(sub_seed(self.seed, 0x6e6f_6973_0000_0000 + e as u64));
            run_episode(env, episode_seed(self.seed, e), self, &mut rng)
        };
        if self.cfg.threads < 2 || envs.len() < 2 {
            return envs
                .iter_mut()
                .enumerate()
                .map(|(k, env)| run(k, env))
                .collect();
        }
        let half = envs.len().div_ceil(2);
        let (a, b) = envs.split_at_mut(half);
        std::thread::scope(|s| {
            let other = s.spawn(|| {
                b.iter_mut()
                    .enumerate()
                    .map(|(k, env)| run(half + k, env))
                    .collect::<Vec<_>>()
            });
            let mut mine: Vec<EpisodeRollout> = a
                .iter_mut()
                .enumerate()
                .map(|(k, env)| run(k, env))
                .collect();
            mine.extend(other.join().expect("rollout thread"));
            mine
        })
    }

    /// Runs the deployed policies (the actors' `tanh(μ)`, no sampling) in `env` for each seed;
    /// per episode its reward per CAV and outcome.
    pub fn evaluate(&self, env: &mut Env, seeds: &[u64]) -> Vec<(f64, Outcome)> {
        seeds
            .iter()
            .map(|&seed| {
                let cavs = env.cavs();
                let mut step = env.reset(seed).clone();
                let mut total = 0.0f64;
                while !step.done {
                    let mut actions = vec![[0.0f32; 2]; cavs];
                    for n in (0..cavs).filter(|&n| step.active[n]) {
                        let o = step.obs[n];
                        actions[n] = self.actors[self.actor_of[role_of(&o)]].deterministic(&[o])[0];
                    }
                    step = env.step(&actions).clone();
                    total += step.rewards.iter().map(|&r| f64::from(r)).sum::<f64>();
                }
                (
                    total / cavs as f64,
                    step.info.outcome.unwrap_or(Outcome::Timeout),
                )
            })
            .collect()
    }

    /// With [`MappoConfig::final_log_std`] set, puts every actor's log σ where the schedule has
    /// it at `progress` (the share of the run's episodes done before the next rollouts);
    /// otherwise does nothing.
    pub fn schedule_sigma(&mut self, progress: f64) {
        if let Some(f) = self.cfg.final_log_std {
            let p = progress.clamp(0.0, 1.0);
            let ls = (self.cfg.init_log_std + (f - self.cfg.init_log_std) * p) as f32;
            for a in &mut self.actors {
                let at = a.log_std_at;
                a.params.data[at..at + 2].fill(ls);
            }
        }
    }

    /// One MAPPO update on the rollouts of `episodes`; `progress` in `[0, 1]` anneals PER's β.
    pub fn update(&mut self, episodes: &[EpisodeRollout], progress: f64) -> UpdateStats {
        flush_denormals();
        let cfg = self.cfg.clone();
        let buf: Vec<&Transition> = episodes.iter().flat_map(|e| e.transitions.iter()).collect();
        let n = buf.len();
        if n == 0 {
            return UpdateStats::default();
        }
        // Advantages and returns, per trajectory.
        let mut adv = vec![0.0f64; n];
        let mut ret = vec![0.0f64; n];
        let mut at = 0;
        for e in episodes {
            for r in &e.trajectories {
                let tr = &e.transitions[r.clone()];
                let rw: Vec<f64> = tr.iter().map(|t| f64::from(t.reward)).collect();
                let v: Vec<f64> = tr.iter().map(|t| f64::from(t.value)).collect();
                let d: Vec<bool> = tr.iter().map(|t| t.terminal).collect();
                let last = tr.last().map_or(0.0, |t| f64::from(t.bootstrap));
                let (a, g) = gae(&rw, &v, &d, last, cfg.gamma, cfg.gae_lambda);
                adv[at..at + a.len()].copy_from_slice(&a);
                ret[at..at + g.len()].copy_from_slice(&g);
                at += a.len();
            }
        }
        debug_assert_eq!(at, n, "trajectories cover the transitions in order");
        let var = |x: &mut dyn Iterator<Item = f64>| {
            let v: Vec<f64> = x.collect();
            let m = v.iter().sum::<f64>() / v.len() as f64;
            v.iter().map(|a| (a - m).powi(2)).sum::<f64>() / v.len() as f64
        };
        let var_g = var(&mut ret.iter().copied());
        let var_e = var(&mut ret.iter().zip(&buf).map(|(g, t)| g - f64::from(t.value)));
        let explained_variance = if var_g > 0.0 {
            1.0 - var_e / var_g
        } else {
            0.0
        };
        // The rollout's values as the critic gave them (in the statistics they were collected
        // under, which the critic's outputs still follow at the start of this update): value
        // clipping's anchor.
        let old: Vec<f32> = buf
            .iter()
            .map(|t| self.norm.normalise(f64::from(t.value)) as f32)
            .collect();
        self.norm.update(&ret);
        let target: Vec<f32> = ret.iter().map(|&g| self.norm.normalise(g) as f32).collect();
        let mean = adv.iter().sum::<f64>() / n as f64;
        let sd = (adv.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n as f64)
            .sqrt()
            .max(1e-8);
        let adv: Vec<f64> = adv.iter().map(|a| (a - mean) / sd).collect();
        let td: Vec<f64> = buf
            .iter()
            .zip(&target)
            .map(|(t, &g)| f64::from(g) - self.norm.normalise(f64::from(t.value)))
            .collect();
        let mut per = Prioritized::new(&td, cfg.per_alpha, cfg.per_eps);
        let beta = cfg.per_beta0 + (1.0 - cfg.per_beta0) * progress.clamp(0.0, 1.0);
        let mut rng = Rng::new(sub_seed(
            self.seed,
            0x7570_6474_0000_0000 + self.updates as u64,
        ));
        let keep = if cfg.lr_decay {
            1.0 - progress.clamp(0.0, 1.0)
        } else {
            1.0
        };
        self.critic_opt.lr = (cfg.critic_lr * keep) as f32;
        for o in &mut self.actor_opt {
            o.lr = (cfg.actor_lr * keep) as f32;
        }
        if !self.actors_started {
            let done = self.updates >= cfg.critic_warmup_updates;
            let good = cfg
                .critic_warmup_explained_variance
                .is_some_and(|x| self.updates >= 1 && explained_variance >= x);
            self.actors_started = done || good;
        }
        let train_actors = self.actors_started;
        let per_epoch = n.div_ceil(cfg.minibatch);
        let mut acc = UpdateStats {
            transitions: n,
            explained_variance,
            actors_trained: train_actors,
            ..UpdateStats::default()
        };
        let actors_before: Vec<Vec<f32>> =
            self.actors.iter().map(|a| a.params.data.clone()).collect();
        let critic_before = self.critic.params.data.clone();
        let mut batches = 0usize;
        let mut order: Vec<usize> = (0..n).collect();
        for _ in 0..cfg.epochs {
            if !cfg.per {
                for i in (1..n).rev() {
                    order.swap(i, rng.below(i as u64 + 1) as usize);
                }
            }
            for m in 0..per_epoch {
                let (idx, w) = if cfg.per {
                    // Rescaled to mean 1, so the loss — and the entropy bonus's share of it —
                    // has the scale it has with uniform minibatches.
                    let (idx, w) = per.sample(cfg.minibatch.min(n), beta, &mut rng);
                    let mean = w.iter().sum::<f64>() / w.len() as f64;
                    (idx, w.iter().map(|x| x / mean).collect())
                } else {
                    let chunk = order[m * cfg.minibatch..((m + 1) * cfg.minibatch).min(n)].to_vec();
                    let k = chunk.len();
                    (chunk, vec![1.0; k])
                };
                let (critic_out, actor_out) =
                    self.minibatch(&buf, &idx, &w, &target, &old, &adv, train_actors);
                per.refresh(&idx, &critic_out.1);
                acc.critic_loss += critic_out.0;
                if let Some(a) = actor_out {
                    acc.actor_loss += a.loss;
                    acc.approx_kl += a.kl;
                    acc.clip_frac += a.clip_frac;
                    acc.imitation_loss += a.imitation;
                }
                batches += 1;
            }
        }
        acc.critic_steps = batches;
        acc.actor_steps = if train_actors { batches } else { 0 };
        acc.actor_lr = cfg.actor_lr * keep;
        let b = batches.max(1) as f64;
        acc.critic_loss /= b;
        acc.actor_loss /= b;
        acc.approx_kl /= b;
        acc.clip_frac /= b;
        acc.imitation_loss /= b;
        let c = 0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln();
        let k = self.actors.len() as f64;
        acc.entropy = self
            .actors
            .iter()
            .map(|a| a.log_std().iter().map(|&l| f64::from(l) + c).sum::<f64>())
            .sum::<f64>()
            / k;
        acc.std = self
            .actors
            .iter()
            .map(|a| a.log_std().iter().map(|&l| f64::from(l).exp()).sum::<f64>() / 2.0)
            .sum::<f64>()
            / k;
        let names: Vec<&str> = if self.actors.len() == 1 {
            vec!["shared"]
        } else {
            Role::ALL.iter().map(|r| r.name()).collect()
        };
        acc.tensors = self
            .actors
            .iter()
            .zip(&actors_before)
            .zip(names)
            .flat_map(|((a, before), name)| tensor_changes(name, a, before))
            .collect();
        acc.critic_rms_change = rms(self
            .critic
            .params
            .data
            .iter()
            .zip(&critic_before)
            .map(|(a, b)| f64::from(*a) - f64::from(*b)));
        self.updates += 1;
        acc
    }

    /// One minibatch: the critic's step (on one thread) and the actors' (on the other). Returns
    /// `((critic loss, new TD errors), actor stats)`.
    #[allow(clippy::too_many_arguments)]
    fn minibatch(
        &mut self,
        buf: &[&Transition],
        idx: &[usize],
        w: &[f64],
        target: &[f32],
        old: &[f32],
        adv: &[f64],
        train_actors: bool,
    ) -> ((f64, Vec<f64>), Option<ActorStats>) {
        let cfg = &self.cfg;
        let (critic, critic_opt) = (&mut self.critic, &mut self.critic_opt);
        let mut critic_step = move || {
            flush_denormals();
            let rows: Vec<(&Observation, &[Observation])> = idx
                .iter()
                .map(|&i| (&buf[i].obs, buf[i].peers.as_slice()))
                .collect();
            let b = CriticBatch::new(&rows);
            critic.params.zero_grad();
            let pass = critic.forward(&b);
            let k = idx.len() as f64;
            let mut loss = 0.0;
            let mut td = Vec::with_capacity(idx.len());
            let dv: Vec<f32> = idx
                .iter()
                .zip(w)
                .zip(&pass.value)
                .map(|((&i, &wi), &v)| {
                    let (v, g) = (f64::from(v), f64::from(target[i]));
                    td.push(v - g);
                    let (l, d) = value_loss(v, g, f64::from(old[i]), cfg);
                    loss += l / k; // logged unweighted
                    (wi * d / k) as f32
                })
                .collect();
            critic.backward(&b, &pass, &dv);
            critic.params.clip_grad_norm(cfg.max_grad_norm as f32);
            critic_opt.step(&mut critic.params);
            (loss, td)
        };
        if !train_actors {
            return (critic_step(), None);
        }
        let (actors, opts, actor_of) = (&mut self.actors, &mut self.actor_opt, self.actor_of);
        let mut actors_step = move || {
            flush_denormals();
            let mut total = ActorStats::default();
            for (a, (actor, opt)) in actors.iter_mut().zip(opts.iter_mut()).enumerate() {
                let rows: Vec<(usize, f64)> = idx
                    .iter()
                    .zip(w)
                    .filter(|(&i, _)| actor_of[buf[i].role] == a)
                    .map(|(&i, &wi)| (i, wi))
                    .collect();
                if rows.is_empty() {
                    continue;
                }
                let s = actor_step(actor, opt, buf, &rows, adv, cfg);
                total.loss += s.loss * rows.len() as f64 / idx.len() as f64;
                total.kl += s.kl * rows.len() as f64 / idx.len() as f64;
                total.clip_frac += s.clip_frac * rows.len() as f64 / idx.len() as f64;
                total.imitation += s.imitation * rows.len() as f64 / idx.len() as f64;
            }
            total
        };
        if cfg.threads > 1 {
            std::thread::scope(|s| {
                let c = s.spawn(critic_step);
                let a = actors_step();
                (c.join().expect("critic thread"), Some(a))
            })
        } else {
            let c = critic_step();
            (c, Some(actors_step()))
        }
    }
}

/// The critic's loss on one normalised value `v` against its target `g`, with the rollout's
/// value `old` as the clipping anchor ([`MappoConfig::value_loss`], [`MappoConfig::value_clip`]);
/// returns `(loss, d loss / d v)`.
pub fn value_loss(v: f64, g: f64, old: f64, cfg: &MappoConfig) -> (f64, f64) {
    let one = |e: f64| match cfg.value_loss {
        ValueLoss::Mse => (0.5 * e * e, e),
        ValueLoss::Huber if e.abs() <= cfg.huber_delta => (0.5 * e * e, e),
        ValueLoss::Huber => (
            cfg.huber_delta * (e.abs() - 0.5 * cfg.huber_delta),
            cfg.huber_delta * e.signum(),
        ),
    };
    let plain = one(v - g);
    match cfg.value_clip {
        None => plain,
        Some(c) => {
            let vc = old + (v - old).clamp(-c, c);
            let (lc, dc) = one(vc - g);
            if lc > plain.0 {
                // The clipped value is constant in `v` outside the clip range.
                (lc, if (v - old).abs() < c { dc } else { 0.0 })
            } else {
                plain
            }
        }
    }
}

#[derive(Clone, Copy, Debug, Default)]
struct ActorStats {
    loss: f64,
    kl: f64,
    clip_frac: f64,
    imitation: f64,
}

/// One actor's PPO step on its rows `(index, importance weight)`.
fn actor_step(
    actor: &mut PolicyNet,
    opt: &mut Adam<f32>,
    buf: &[&Transition],
    rows: &[(usize, f64)],
    adv: &[f64],
    cfg: &MappoConfig,
) -> ActorStats {
    let b = ObsBatch::new(rows.iter().map(|&(i, _)| &buf[i].obs));
    actor.params.zero_grad();
    let pass = actor.forward(&b);
    let ls = actor.log_std();
    let sigma = [f64::from(ls[0]).exp(), f64::from(ls[1]).exp()];
    let k = rows.len() as f64;
    let mut d_mean = Array2::<f32>::zeros((rows.len(), 2));
    let mut d_ls = [0.0f64; 2];
    let mut st = ActorStats::default();
    let c = 0.5 * (2.0 * std::f64::consts::PI).ln();
    for (r, &(i, wi)) in rows.iter().enumerate() {
        let t = buf[i];
        let mut lp = 0.0;
        let mut z = [0.0f64; 2];
        for j in 0..2 {
            z[j] = (f64::from(t.u[j]) - f64::from(pass.mean[[r, j]])) / sigma[j];
            lp += -0.5 * z[j] * z[j] - f64::from(ls[j]) - c;
        }
        let (surr, dsurr) = ppo_surrogate(lp, f64::from(t.logp), adv[i], cfg.clip);
        // The logged loss is the surrogate's own, whatever its weight in the step.
        st.loss -= wi * surr / k;
        let dsurr = cfg.surrogate_coef * dsurr;
        let ratio = (lp - f64::from(t.logp)).exp();
        st.kl += ((ratio - 1.0) - (lp - f64::from(t.logp))) / k;
        if (ratio - 1.0).abs() > cfg.clip {
            st.clip_frac += 1.0 / k;
        }
        // d(−w·surr/k)/d logp, then through log N(u; μ, σ).
        let g = -wi * dsurr / k;
        for j in 0..2 {
            d_mean[[r, j]] = (g * z[j] / sigma[j]) as f32;
            d_ls[j] += g * (z[j] * z[j] - 1.0);
        }
        // The imitation term: coef · Σ_j (tanh μ_j − y_j)² / k, importance-weighted as the
        // surrogate is (prioritized replay).
        if let (Some(y), true) = (t.expert, cfg.expert_coef > 0.0) {
            for j in 0..2 {
                let m = f64::from(pass.mean[[r, j]]).tanh();
                let e = m - f64::from(y[j]);
                st.imitation += wi * cfg.expert_coef * e * e / k;
                d_mean[[r, j]] += (wi * cfg.expert_coef * 2.0 * e * (1.0 - m * m) / k) as f32;
            }
        }
    }
    // The entropy bonus: −c_ent · Σ_j (log σ_j + const). A scheduled σ is not learned.
    if cfg.final_log_std.is_some() {
        d_ls = [0.0; 2];
    } else {
        for d in &mut d_ls {
            *d -= cfg.entropy_coef;
        }
    }
    actor.backward(&b, &pass, d_mean.view(), [d_ls[0] as f32, d_ls[1] as f32]);
    actor.params.clip_grad_norm(cfg.max_grad_norm as f32);
    opt.step(&mut actor.params);
    let at = actor.log_std_at;
    for v in &mut actor.params.data[at..at + 2] {
        *v = v.max(cfg.min_log_std as f32);
    }
    st
}

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::policy::{random_weights, Action, Policy};

    fn random_obs(rng: &mut Rng, veh: usize, ped: usize, role: usize) -> Observation {
        let mut o = runtime::synthetic::random_observation(rng, veh, ped);
        let r = runtime::obs::ROLE_AT;
        o.values[r..r + 3].fill(0.0);
        o.values[r + role] = 1.0;
        o
    }

    fn sample(n: usize, seed: u64) -> Vec<Observation> {
        let mut rng = Rng::new(seed);
        (0..n)
            .map(|i| random_obs(&mut rng, i % (K_VEH + 1), i % (P_PED + 1), i % 3))
            .collect()
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn gae_matches_a_hand_computed_example() {
        // γ = 0.9, λ = 0.8; by hand:
        // δ2 = 2 − 0.2 = 1.8                       A2 = 1.8
        // δ1 = 0 + 0.9·0.2 − 1.0 = −0.82           A1 = −0.82 + 0.72·1.8 = 0.476
        // δ0 = 1 + 0.9·1.0 − 0.5 = 1.4             A0 = 1.4 + 0.72·0.476 = 1.74272
        let (a, g) = gae(
            &[1.0, 0.0, 2.0],
            &[0.5, 1.0, 0.2],
            &[false, false, true],
            99.0,
            0.9,
            0.8,
        );
        for (x, y) in a.iter().zip([1.74272, 0.476, 1.8]) {
            assert!(close(*x, y, 1e-12), "advantages {a:?}");
        }
        for (x, y) in g.iter().zip([2.24272, 1.476, 2.0]) {
            assert!(close(*x, y, 1e-12), "returns {g:?}");
        }
        // A cut trajectory bootstraps from the last value: δ = 1 + 0.9·1.0 − 0.5.
        let (a, _) = gae(&[1.0], &[0.5], &[false], 1.0, 0.9, 0.8);
        assert!(close(a[0], 1.4, 1e-12));
        // A terminal step in the middle stops the sum: the second trajectory's advantage does
        // not leak into the first.
        let (a, _) = gae(&[1.0, 5.0], &[0.0, 0.0], &[true, true], 0.0, 0.9, 0.8);
        assert_eq!(a, vec![1.0, 5.0]);
    }

    #[test]
    fn ppo_clip_matches_hand_computed_values() {
        let l = |r: f64| r.ln();
        // (ratio, advantage) → (surrogate, d/d log π)
        let cases = [
            (1.5, 2.0, 2.4, 0.0),    // clipped above: min(3, 2.4), no gradient
            (1.5, -2.0, -3.0, -3.0), // negative advantage: the unclipped term is smaller
            (0.5, 2.0, 1.0, 1.0),    // ratio below the range, positive advantage: unclipped
            (0.5, -2.0, -1.6, 0.0),  // clipped below: min(−1, −1.6), no gradient
            (1.1, 1.0, 1.1, 1.1),    // inside the range
        ];
        for (ratio, adv, want, dwant) in cases {
            let (s, d) = ppo_surrogate(l(ratio) + 0.3, 0.3, adv, 0.2);
            assert!(close(s, want, 1e-12), "ratio {ratio} adv {adv}: {s}");
            assert!(close(d, dwant, 1e-12), "ratio {ratio} adv {adv}: d {d}");
        }
    }

    #[test]
    fn per_probabilities_and_weights_match_hand_computed_values() {
        // α = 1, ε = 0.5: priorities 1, 2, 3.5 → P = 1/6.5, 2/6.5, 3.5/6.5; with β = 0.5 the
        // weights (1/(3P))^½ normalised by the largest are 1, √(1/2), √(1/3.5).
        let per = Prioritized::new(&[0.5, -1.5, 3.0], 1.0, 0.5);
        let p = per.probabilities();
        for (x, y) in p.iter().zip([1.0 / 6.5, 2.0 / 6.5, 3.5 / 6.5]) {
            assert!(close(*x, y, 1e-12), "{p:?}");
        }
        let want_w = [1.0, 0.5f64.sqrt(), (1.0 / 3.5f64).sqrt()];
        let mut rng = Rng::new(3);
        let (idx, w) = per.sample(30_000, 0.5, &mut rng);
        let mut freq = [0.0; 3];
        for (&i, &wi) in idx.iter().zip(&w) {
            assert!(close(wi, want_w[i], 1e-12), "weight of {i}: {wi}");
            freq[i] += 1.0 / idx.len() as f64;
        }
        for (f, q) in freq.iter().zip(&p) {
            assert!(close(*f, *q, 0.01), "frequencies {freq:?} against {p:?}");
        }
        // β = 0: no correction; a refreshed priority changes the distribution.
        let (_, w0) = per.sample(10, 0.0, &mut rng);
        assert!(w0.iter().all(|&x| x == 1.0));
        let mut per = per;
        per.refresh(&[0], &[9.5]);
        assert!(close(per.probabilities()[0], 10.0 / 15.5, 1e-12));
    }

    #[test]
    fn a_zero_initialised_branch_leaves_the_offline_policy_unchanged() {
        let arch = Architecture {
            d_model: 0,
            heads: 0,
            ..Architecture::default()
        };
        let offline = random_weights(Role::Right, 5, &arch);
        let mut rng = Rng::new(1);
        let net = PolicyNet::from_file(&offline, 16, 4, -1.0, &mut rng);
        assert!(net.branch.is_some(), "the branch is added");
        let obs = sample(24, 9);
        let mine = net.deterministic(&obs);
        let mut deployed_offline = Policy::new(&offline).unwrap();
        let mut deployed_online = Policy::new(&net.export(Role::Right)).unwrap();
        for (o, a) in obs.iter().zip(&mine) {
            let mut x = [Action::default()];
            let mut y = [Action::default()];
            deployed_offline
                .forward(std::slice::from_ref(o), &mut x)
                .unwrap();
            deployed_online
                .forward(std::slice::from_ref(o), &mut y)
                .unwrap();
            for (got, want) in [
                (a[0], x[0].accel),
                (a[1], x[0].steer_rate),
                (y[0].accel, x[0].accel),
                (y[0].steer_rate, x[0].steer_rate),
            ] {
                assert!((got - want).abs() <= 1e-5, "{got} vs {want}");
            }
        }
    }

    #[test]
    fn an_exported_actor_with_a_trained_branch_matches_the_runtime() {
        let mut rng = Rng::new(2);
        let mut net = PolicyNet::new(&[64, 32], 16, 4, -1.0, &mut rng);
        // Make the output projection non-zero, as training does.
        let out = net.branch.as_ref().unwrap().out;
        for v in &mut net.params.data[out.offset..out.offset + out.len()] {
            *v = rng.range(-0.3, 0.3) as f32;
        }
        let obs = sample(30, 4);
        let mine = net.deterministic(&obs);
        let mut deployed = Policy::new(&net.export(Role::Left)).unwrap();
        let mut worst = 0.0f32;
        for (o, a) in obs.iter().zip(&mine) {
            let mut x = [Action::default()];
            deployed.forward(std::slice::from_ref(o), &mut x).unwrap();
            worst = worst
                .max((a[0] - x[0].accel).abs())
                .max((a[1] - x[0].steer_rate).abs());
        }
        assert!(worst <= 1e-5, "trainer vs runtime: {worst}");
    }

    /// Central differences of `loss` over every parameter against the analytic gradient.
    #[allow(clippy::needless_range_loop)] // `i` indexes the parameters and the gradient alike
    fn fd_check(
        params: &mut Params<f32>,
        analytic: &[f32],
        mut loss: impl FnMut(&Params<f32>) -> f64,
        what: &str,
    ) {
        let eps = 2e-3f32;
        let (mut worst, mut at) = (0.0f64, 0);
        for i in 0..params.data.len() {
            let x = params.data[i];
            params.data[i] = x + eps;
            let up = loss(params);
            params.data[i] = x - eps;
            let down = loss(params);
            params.data[i] = x;
            let numeric = (up - down) / (2.0 * f64::from(eps));
            let err = (numeric - f64::from(analytic[i])).abs() / (1.0 + numeric.abs());
            if err > worst {
                (worst, at) = (err, i);
            }
        }
        assert!(
            worst < 2e-3,
            "{what}: worst relative gradient error {worst} at parameter {at}"
        );
    }

    #[test]
    fn actor_gradients_match_finite_differences() {
        let mut rng = Rng::new(7);
        let mut net = PolicyNet::new(&[6, 5], 4, 2, -0.5, &mut rng);
        let out = net.branch.as_ref().unwrap().out;
        for v in &mut net.params.data[out.offset..out.offset + out.len()] {
            *v = rng.range(-0.5, 0.5) as f32;
        }
        let obs = sample(5, 8);
        let b = ObsBatch::new(obs.iter());
        let c: Vec<f64> = (0..10).map(|_| rng.range(-1.0, 1.0)).collect();
        let cls = [0.7f64, -0.4];
        // L = Σ c ⊙ μ + Σ cls ⊙ log σ
        let loss = |net: &PolicyNet| {
            let pass = net.forward(&b);
            let ls = net.log_std();
            pass.mean
                .iter()
                .zip(&c)
                .map(|(&m, &k)| f64::from(m) * k)
                .sum::<f64>()
                + f64::from(ls[0]) * cls[0]
                + f64::from(ls[1]) * cls[1]
        };
        net.params.zero_grad();
        let pass = net.forward(&b);
        let d = Array2::from_shape_fn((5, 2), |(i, j)| c[i * 2 + j] as f32);
        net.backward(&b, &pass, d.view(), [cls[0] as f32, cls[1] as f32]);
        let analytic = net.params.grad.clone();
        let mut probe = net.clone();
        let mut params = net.params.clone();
        fd_check(
            &mut params,
            &analytic,
            |p| {
                probe.params.data.copy_from_slice(&p.data);
                loss(&probe)
            },
            "actor",
        );
    }

    #[test]
    fn critic_gradients_match_finite_differences() {
        let mut rng = Rng::new(8);
        let mut critic = CentralCritic::new(&[6, 5], 4, 2, &mut rng);
        let obs = sample(6, 3);
        let rows: Vec<(&Observation, &[Observation])> = vec![
            (&obs[0], &obs[1..3]),
            (&obs[1], &obs[3..4]),
            (&obs[2], &obs[0..0]),
        ];
        let b = CriticBatch::new(&rows);
        assert_eq!(b.t, 3);
        let c = [0.9f64, -1.3, 0.4];
        let loss = |cr: &CentralCritic| {
            cr.forward(&b)
                .value
                .iter()
                .zip(&c)
                .map(|(&v, &k)| f64::from(v) * k)
                .sum::<f64>()
        };
        critic.params.zero_grad();
        let pass = critic.forward(&b);
        critic.backward(&b, &pass, &[0.9, -1.3, 0.4]);
        let analytic = critic.params.grad.clone();
        let mut probe = critic.clone();
        let mut params = critic.params.clone();
        fd_check(
            &mut params,
            &analytic,
            |p| {
                probe.params.data.copy_from_slice(&p.data);
                loss(&probe)
            },
            "critic",
        );
    }

    #[test]
    fn a_fresh_centred_head_asks_for_no_acceleration_and_no_steering() {
        assert!(close(
            f64::from(centred_bias()[0]),
            (1.0f64 / 3.0).atanh(),
            1e-6
        ));
        assert!(to_limits([centred_bias()[0].tanh(), 0.0])[0].abs() < 1e-6);
        let obs = sample(64, 5);
        let cfg = MappoConfig {
            hidden: vec![32, 32],
            d_model: 8,
            heads: 2,
            ..MappoConfig::default()
        };
        let centred = Learner::new(cfg.clone(), None, 3);
        for a in &centred.actors {
            for act in a.deterministic(&obs) {
                assert!(act[0].abs() < 0.05 && act[1].abs() < 0.01, "{act:?}");
            }
        }
        // Without it, the affine squash's middle: about −1.5 m/s² on average.
        let plain = Learner::new(
            MappoConfig {
                centred_head: false,
                ..cfg
            },
            None,
            3,
        );
        let mean: f32 = plain.actors[1]
            .deterministic(&obs)
            .iter()
            .map(|a| a[0])
            .sum::<f32>()
            / obs.len() as f32;
        assert!(mean < -0.5, "{mean}");
    }

    #[test]
    fn value_losses_match_hand_computed_values() {
        let mut cfg = MappoConfig::default();
        assert_eq!(value_loss(3.0, 1.0, 0.0, &cfg), (2.0, 2.0));
        cfg.value_loss = ValueLoss::Huber;
        cfg.huber_delta = 1.0;
        assert_eq!(value_loss(1.5, 1.0, 0.0, &cfg), (0.125, 0.5));
        // |e| = 3 > 1: δ (|e| − δ/2) = 2.5, slope −δ.
        assert_eq!(value_loss(-2.0, 1.0, 0.0, &cfg), (2.5, -1.0));
        cfg.value_loss = ValueLoss::Mse;
        cfg.value_clip = Some(0.5);
        // v = 2 moved 2 from the old value 0, away from g = −1: the clipped value 0.5 is nearer
        // the target (loss 1.125) than v (4.5), so the plain loss counts.
        assert_eq!(value_loss(2.0, -1.0, 0.0, &cfg), (4.5, 3.0));
        // Moved past the target: the clipped value 0.5 is farther from g = 2 (1.125) than
        // v = 3 (0.5), so the clipped loss counts and, outside the clip range, has no slope.
        assert_eq!(value_loss(3.0, 2.0, 0.0, &cfg), (1.125, 0.0));
        // Inside the clip range both are the same.
        assert_eq!(value_loss(0.25, 1.0, 0.0, &cfg), (0.28125, -0.75));
    }

    /// A small learner's configuration, for tests that run real episodes.
    fn small() -> MappoConfig {
        MappoConfig {
            hidden: vec![16],
            critic_hidden: vec![16],
            d_model: 8,
            heads: 2,
            ..MappoConfig::default()
        }
    }

    /// `n` one-CAV environments on cross4 with `sim`.
    fn cross4_envs(sim: hil_sim::config::SimConfig, n: usize) -> Vec<Env> {
        let setup = hil_sim::episode::Setup::new(hil_sim::map::load("cross4").unwrap(), sim);
        (0..n).map(|_| Env::new(&setup, 1).unwrap()).collect()
    }

    #[test]
    fn value_clipping_is_anchored_where_the_critic_starts() {
        // Before the critic's first step every value is where the rollout's was, so one
        // minibatch of one epoch is the plain loss's step even with a tiny clip range — also in
        // the first update, where the return statistics move from nothing to the returns'.
        let cfg = MappoConfig {
            epochs: 1,
            minibatch: 1 << 20,
            critic_warmup_updates: 10,
            ..small()
        };
        let mut envs = cross4_envs(hil_sim::config::SimConfig::default(), 2);
        let mut plain = Learner::new(cfg.clone(), None, 4);
        let mut clipped = Learner::new(
            MappoConfig {
                value_clip: Some(0.01),
                ..cfg
            },
            None,
            4,
        );
        let ro = plain.collect(&mut envs, 0);
        let (a, b) = (plain.update(&ro, 0.0), clipped.update(&ro, 0.0));
        assert!(a.critic_rms_change > 0.0);
        assert_eq!(plain.critic.params.data, clipped.critic.params.data);
        assert_eq!(a.critic_loss, b.critic_loss);
    }

    /// A learner whose actors brake as hard as they can (head weights 0, bias −6), so its CAV
    /// never moves and runs out of time.
    fn standing_learner(time_limit: TimeLimit) -> Learner {
        let cfg = MappoConfig {
            time_limit,
            ..small()
        };
        let mut l = Learner::new(cfg, None, 9);
        for a in &mut l.actors {
            let (o, n_w) = (a.head.offset, a.head.inputs * a.head.outputs);
            a.params.data[o..o + n_w].fill(0.0);
            a.params.data[o + n_w..o + n_w + 2].copy_from_slice(&[-6.0, 0.0]);
        }
        l
    }

    #[test]
    fn a_timeout_is_absorbing_or_a_bootstrapped_truncation() {
        // A truly empty junction, and a 5 s limit.
        let mut sim = hil_sim::config::SimConfig::default()
            .with_traffic_scaled(0.0)
            .with_clutter_scaled(0.0);
        sim.scenario.timeout_s = 5.0;
        let penalty = sim.reward.penalty as f32;
        let mut env = cross4_envs(sim, 1).remove(0);
        let mut last = Vec::new();
        for tl in [TimeLimit::Terminal, TimeLimit::Bootstrap] {
            let l = standing_learner(tl);
            let ep = run_episode(&mut env, 4, &l, &mut Rng::new(1));
            assert_eq!(ep.outcome, Outcome::Timeout);
            assert_eq!(ep.trajectories.len(), 1);
            let t = ep.transitions.last().unwrap().clone();
            // Every step before the last is an ordinary one.
            assert!(ep.transitions[..ep.transitions.len() - 1]
                .iter()
                .all(|t| !t.terminal && t.bootstrap == 0.0));
            last.push(t);
        }
        let (term, trunc) = (&last[0], &last[1]);
        assert!(term.terminal && term.bootstrap == 0.0);
        assert!(!trunc.terminal && trunc.bootstrap != 0.0 && trunc.bootstrap.is_finite());
        // Same episode, same actions: the truncation's reward lacks only the penalty.
        assert_eq!(term.u, trunc.u);
        assert!(close(
            f64::from(trunc.reward),
            f64::from(term.reward + penalty),
            1e-5
        ));
        assert!(term.reward < -penalty + 1.0);
        // GAE of the truncated step bootstraps from its value: A = r + γ V(s') − V(s).
        let g = 0.995;
        let (a, _) = gae(
            &[f64::from(trunc.reward)],
            &[f64::from(trunc.value)],
            &[false],
            f64::from(trunc.bootstrap),
            g,
            0.95,
        );
        let want =
            f64::from(trunc.reward) + g * f64::from(trunc.bootstrap) - f64::from(trunc.value);
        assert!(close(a[0], want, 1e-9));
    }

    #[test]
    fn the_critic_warm_up_ends_on_explained_variance() {
        let cfg = MappoConfig {
            critic_warmup_updates: 50,
            ..small()
        };
        let mut envs = cross4_envs(hil_sim::config::SimConfig::default(), 2);
        // A threshold that any critic meets: the actors start at the second update.
        let mut l = Learner::new(
            MappoConfig {
                critic_warmup_explained_variance: Some(-1e9),
                ..cfg.clone()
            },
            None,
            2,
        );
        let ro = l.collect(&mut envs, 0);
        assert!(!l.update(&ro, 0.0).actors_trained);
        assert!(l.update(&ro, 0.0).actors_trained);
        // One no critic meets: warm-up for all of critic_warmup_updates.
        let mut l = Learner::new(
            MappoConfig {
                critic_warmup_explained_variance: Some(1.0),
                critic_warmup_updates: 2,
                ..cfg
            },
            None,
            2,
        );
        assert!(!l.update(&ro, 0.0).actors_trained);
        assert!(!l.update(&ro, 0.0).actors_trained);
        assert!(l.update(&ro, 0.0).actors_trained);
    }

    #[test]
    fn an_update_reports_how_far_it_moved_each_tensor() {
        let cfg = MappoConfig {
            critic_warmup_updates: 0,
            final_log_std: None,
            ..small()
        };
        let mut envs = cross4_envs(hil_sim::config::SimConfig::default(), 1);
        let mut l = Learner::new(cfg, None, 2);
        let ro = l.collect(&mut envs, 0);
        // The actor of the episode's CAV.
        let role = ro[0].transitions[0].role;
        let before = l.actors[role].params.data.clone();
        let st = l.update(&ro, 0.0);
        let mine: Vec<&TensorChange> = st
            .tensors
            .iter()
            .filter(|t| t.actor == Role::ALL[role].name())
            .collect();
        // Every tensor of the weight file, then log σ.
        let file = l.actors[role].export(Role::Straight);
        assert_eq!(mine.len(), file.tensors.len() + 1);
        for (t, f) in mine.iter().zip(&file.tensors) {
            assert_eq!(t.tensor, f.name.as_str());
        }
        assert_eq!(mine.last().unwrap().tensor, "log_std");
        // Each tensor's change, recomputed from the parameters.
        let after = &l.actors[role].params.data;
        let mut at = 0;
        for (t, f) in mine.iter().zip(&file.tensors) {
            let n = f.data.len();
            let want = rms((at..at + n).map(|i| f64::from(after[i]) - f64::from(before[i])));
            assert!(close(t.rms_change, want, 1e-12), "{}", t.tensor);
            at += n;
        }
        // The update trained: the head moved, and the zero-initialised output projection left 0.
        let of = |name: &str| mine.iter().find(|t| t.tensor == name).unwrap();
        assert!(of("head.weight").rms_change > 0.0);
        assert!(of("attn.out.weight").rms_change > 0.0);
        assert!(st.critic_rms_change > 0.0);
    }

    #[test]
    fn value_norm_tracks_the_returns_seen() {
        let mut n = ValueNorm::new(true);
        n.update(&[1.0, 2.0, 3.0]);
        n.update(&[4.0, 5.0]);
        // mean 3, population variance 2 over all five
        assert!(close(n.normalise(3.0), 0.0, 1e-12));
        assert!(close(n.normalise(3.0 + 2f64.sqrt()), 1.0, 1e-12));
        assert!(close(n.denormalise(n.normalise(7.5)), 7.5, 1e-12));
        let off = ValueNorm::new(false);
        assert_eq!(off.normalise(7.5), 7.5);
    }

    #[test]
    fn the_curriculum_follows_the_shares() {
        let cfg = MappoConfig {
            episodes: 100,
            ..MappoConfig::default()
        };
        // Shares .15 (empty junction, 1 CAV) / .2 (1 CAV) / .3 (2) / .35 (3).
        let cavs: Vec<usize> = cfg.curriculum.iter().map(|s| s.cavs).collect();
        assert_eq!(cavs, [1, 1, 2, 3]);
        assert_eq!(cfg.stage_at(0), 0);
        assert_eq!(cfg.stage_at(14), 0);
        assert_eq!(cfg.stage_at(15), 1);
        assert_eq!(cfg.stage_at(34), 1);
        assert_eq!(cfg.stage_at(35), 2);
        assert_eq!(cfg.stage_at(64), 2);
        assert_eq!(cfg.stage_at(65), 3);
        assert_eq!(cfg.stage_at(99), 3);
        let base = hil_sim::config::SimConfig::default();
        let empty = cfg.curriculum[0].sim(&base);
        assert_eq!(empty.traffic.major_rate_vph, 0.0);
        assert_eq!(empty.pedestrians.rate_per_crosswalk_ph, 0.0);
        assert_eq!(empty.scenario.conflict_share, 0.0);
        // Truly empty: no parked cars, no false detections either.
        assert!(base.scenario.parked_share > 0.0 && base.bev.false_positives_per_frame > 0.0);
        assert_eq!(empty.scenario.parked_share, 0.0);
        assert_eq!(empty.bev.false_positives_per_frame, 0.0);
        assert_eq!(cfg.curriculum[1].sim(&base), base);
    }

    #[test]
    fn bad_configurations_are_named() {
        type Spoil = fn(&mut MappoConfig);
        let cases: [(&str, Spoil); 19] = [
            ("critic_warmup_explained_variance", |c| {
                c.critic_warmup_explained_variance = Some(f64::NAN)
            }),
            ("huber_delta", |c| c.huber_delta = 0.0),
            ("value_clip", |c| c.value_clip = Some(-0.2)),
            ("value_clip", |c| c.value_clip = Some(f64::INFINITY)),
            ("episodes", |c| c.episodes = 0),
            ("gamma", |c| c.gamma = 1.5),
            ("clip", |c| c.clip = 0.0),
            ("threads", |c| c.threads = 3),
            ("heads", |c| c.heads = 3),
            ("curriculum", |c| c.curriculum[0].cavs = 9),
            ("curriculum", |c| c.curriculum[0].traffic = 1.5),
            ("curriculum", |c| c.curriculum[0].clutter = -0.5),
            ("maps", |c| c.maps.clear()),
            ("actor_lr", |c| c.actor_lr = f64::NAN),
            ("expert_coef", |c| c.expert_coef = -1.0),
            ("expert_coef", |c| c.expert_coef = f64::INFINITY),
            ("surrogate_coef", |c| c.surrogate_coef = -0.5),
            ("surrogate_coef", |c| c.surrogate_coef = f64::NAN),
            ("surrogate_coef", |c| c.surrogate_coef = 0.0),
        ];
        for (field, spoil) in cases {
            let mut c = MappoConfig::default();
            spoil(&mut c);
            assert_eq!(c.validate().unwrap_err().field, field);
        }
        MappoConfig::default().validate().unwrap();
    }
}

#[cfg(test)]
mod bandit {
    use super::*;

    /// 60 updates of 256 one-step episodes with reward `reward(a)` (squashed units) and the
    /// expert's command `expert` on every step; the deterministic action before and after.
    fn bandit(
        expert_coef: f64,
        reward: fn([f32; 2]) -> f32,
        expert: Option<[f32; 2]>,
    ) -> ([f32; 2], [f32; 2]) {
        bandit_with(1.0, expert_coef, reward, expert)
    }

    /// [`bandit`] with the surrogate's weight `surrogate_coef`.
    fn bandit_with(
        surrogate_coef: f64,
        expert_coef: f64,
        reward: fn([f32; 2]) -> f32,
        expert: Option<[f32; 2]>,
    ) -> ([f32; 2], [f32; 2]) {
        let cfg = MappoConfig {
            expert_coef,
            surrogate_coef,
            hidden: vec![16],
            critic_hidden: vec![16],
            d_model: 0,
            attention: false,
            actor_lr: 1e-2,
            critic_lr: 1e-2,
            critic_warmup_updates: 0,
            minibatch: 64,
            ..MappoConfig::default()
        };
        let mut learner = Learner::new(cfg, None, 1);
        let mut o = Observation::ZERO;
        o.values[runtime::obs::ROLE_AT + 1] = 1.0;
        let mut rng = Rng::new(5);
        let act = |l: &Learner| {
            let p = l.actors[l.actor_of[1]].forward(&ObsBatch::new(std::iter::once(&o)));
            [p.mean[[0, 0]].tanh(), p.mean[[0, 1]].tanh()]
        };
        let start = act(&learner);
        for _ in 0..60 {
            let actor = &learner.actors[learner.actor_of[1]];
            let mean = actor.forward(&ObsBatch::new(std::iter::once(&o))).mean;
            let ls = actor.log_std();
            let value = learner
                .critic
                .forward(&CriticBatch::new(&[(&o, &[])]))
                .value[0];
            let transitions: Vec<Transition> = (0..256)
                .map(|_| {
                    let m = [mean[[0, 0]], mean[[0, 1]]];
                    let u = [
                        m[0] + (f64::from(ls[0]).exp() * rng.normal()) as f32,
                        m[1] + (f64::from(ls[1]).exp() * rng.normal()) as f32,
                    ];
                    let a = [u[0].tanh(), u[1].tanh()];
                    Transition {
                        obs: o,
                        peers: Vec::new(),
                        role: 1,
                        u,
                        logp: log_prob(u, m, ls),
                        value: learner.norm.denormalise(f64::from(value)) as f32,
                        expert,
                        reward: reward(a),
                        terminal: true,
                        bootstrap: 0.0,
                    }
                })
                .collect();
            let ep = EpisodeRollout {
                trajectories: (0..transitions.len()).map(|i| i..i + 1).collect(),
                transitions,
                outcome: Outcome::Success,
                reward_per_cav: 0.0,
                steps: 1,
            };
            learner.update(std::slice::from_ref(&ep), 0.5);
        }
        (start, act(&learner))
    }

    /// Reward `−(a₀ − 0.5)² − (a₁ + 0.3)²`: PPO must move the deterministic action to
    /// (0.5, −0.3).
    #[test]
    fn ppo_solves_a_continuous_bandit() {
        let (start, end) = bandit(0.0, |a| -(a[0] - 0.5).powi(2) - (a[1] + 0.3).powi(2), None);
        assert!(
            (end[0] - 0.5).abs() < 0.1 && (end[1] + 0.3).abs() < 0.1,
            "{start:?} → {end:?}"
        );
    }

    /// A flat reward carries no signal; the imitation term alone brings the action to the
    /// expert's command, and with `expert_coef` 0 the labels are ignored.
    #[test]
    fn the_imitation_term_pulls_the_actor_to_the_experts_command() {
        let y = squash_target([1.5, -0.24]); // (0.667, −0.4) squashed
        let expert = Some(y);
        let (start, end) = bandit(1.0, |_| 0.0, expert);
        assert!(
            (end[0] - y[0]).abs() < 0.05 && (end[1] - y[1]).abs() < 0.05,
            "{start:?} → {end:?}, expert {y:?}"
        );
        assert_eq!(
            bandit(0.0, |_| 0.0, expert),
            bandit(0.0, |_| 0.0, None),
            "with expert_coef 0 the labels change nothing"
        );
    }

    /// Where the reward and the expert disagree, the reward moves the action away from the
    /// expert's command (a small coefficient: the term anchors, it does not decide).
    #[test]
    fn the_reward_can_overrule_a_weakly_weighted_expert() {
        let expert = Some([0.0f32, 0.0]);
        let (start, end) = bandit(
            0.01,
            |a| -(a[0] - 0.5).powi(2) - (a[1] + 0.3).powi(2),
            expert,
        );
        assert!(end[0] > 0.42 && end[1] < -0.15, "{start:?} → {end:?}");
    }

    /// With the surrogate's weight at 0 the reward has no say: the same weak imitation term
    /// that the reward overrules above now takes the action to the expert's command.
    #[test]
    fn without_the_surrogate_only_the_expert_moves_the_actor() {
        let y = squash_target([1.5, -0.24]);
        let (start, end) = bandit_with(
            0.0,
            0.2,
            |a| -(a[0] + 0.5).powi(2) - (a[1] - 0.3).powi(2),
            Some(y),
        );
        assert!(
            (end[0] - y[0]).abs() < 0.05 && (end[1] - y[1]).abs() < 0.05,
            "{start:?} → {end:?}, expert {y:?}"
        );
        assert_eq!(
            bandit_with(0.0, 0.2, |a| a[0], Some(y)),
            bandit_with(0.0, 0.2, |a| -a[0], Some(y)),
            "without the surrogate the reward changes nothing"
        );
    }
}
