//! Conservative Q-learning with behaviour cloning for one role (paper section III-D, eqs. 5–6):
//! a deterministic actor, twin Q-networks with Polyak-averaged targets, and one gradient step of
//! each per [`Cql::update`].
//!
//! Actions are *normalised* inside the trainer: `â = 2 (a − low) / (high − low) − 1 ∈ [−1, 1]²`,
//! so the actor's output is `tanh` of its head, exactly the runtime's squash (FORMAT.md: `low +
//! (tanh(y) + 1) / 2 · (high − low)`).
//!
//! # Losses
//!
//! For each critic `Q_j`, on a batch of transitions `(o, a, r, o', d)` (eq. 5):
//!
//! - TD: `mean (Q_j(o, a) − y)²` with `y = r + γ (1 − d) min_k Q'_k(o', π(o'))`, `Q'` the target
//!   critics and `π` the current actor;
//! - conservative term `cql_j = mean_o [ log (1/M Σ_m exp(Q_j(o, a_m)) / q(a_m)) − Q_j(o, a) ]`
//!   over `M` sampled actions per observation: `n_uniform` uniform in the action box
//!   (`q = 1/4`) and `n_policy` from the actor's squashed Gaussian `tanh(y(o) + σ ε)` with its
//!   exact density (`q = N(u; y, σ²) / Π (1 − â²)`). This is CQL(H)'s importance-sampled
//!   log-sum-exp (Kumar et al. 2020, appendix F) as d3rlpy computes it; unlike d3rlpy we draw
//!   the policy's samples at `o` only, not at `o'` too, which halves the critic's work;
//! - `L_j = TD_j + α_CQL · cql_j`.
//!
//! For the actor (eq. 6): `L_π = −λ_Q · mean min_j Q_j(o, π(o)) + λ_BC · mean ‖π(o) − â‖²`,
//! where `λ_Q = 1` or, with `normalize_q` (the default, from TD3+BC, Fujimoto & Gu 2021),
//! `λ_Q = 1 / mean |min_j Q_j(o, π(o))|` taken as a constant, which makes `λ_BC` independent of
//! the reward's scale. Gradients are clipped to a global norm, then Adam steps; the targets
//! follow `Q' ← (1 − τ) Q' + τ Q`.
//!
//! # Cost
//!
//! The critics' first layer is split into its observation and action columns, so the
//! observation's projection is computed once per row and shared by the data action and all
//! `M` sampled ones.

use ndarray::{s, Array1, Array2, ArrayView2, Axis};
use runtime::rng::Rng;
use serde::{Deserialize, Serialize};

use crate::nn::{
    flush_denormals, relu, relu_backward, tanh, tanh_backward, Adam, Linear, Params, Real,
};

/// Hyper-parameters of the offline stage (defaults: d3rlpy's CQL where it has one).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CqlConfig {
    /// Actor learning rate (d3rlpy: 1e-4; 1e-3 here, because the time budget allows some
    /// thousands of steps, not d3rlpy's hundreds of thousands, and cloning at 1e-4 had not
    /// converged in them).
    pub actor_lr: f64,
    /// Critic learning rate (d3rlpy: 3e-4).
    pub critic_lr: f64,
    /// Transitions per gradient step (d3rlpy: 256).
    pub batch: usize,
    /// Discount γ (d3rlpy: 0.99).
    pub gamma: f64,
    /// Polyak rate of the target critics τ (d3rlpy: 0.005).
    pub tau: f64,
    /// Hidden widths of the actor (the deployed trunk) and of each critic (d3rlpy: [256, 256]).
    pub hidden: Vec<usize>,
    /// Weight of the conservative term α_CQL (d3rlpy's `conservative_weight`: 5.0).
    pub alpha_cql: f64,
    /// Uniform actions per observation in the conservative term.
    pub n_uniform: usize,
    /// Policy actions per observation in the conservative term (d3rlpy draws 10 of each kind;
    /// 2 + 2 here keep a step at ~65 ms, see docs/EXPERIMENTS.md).
    pub n_policy: usize,
    /// Standard deviation of the policy's samples, before the squash.
    pub policy_noise: f64,
    /// Weight of behaviour cloning λ_BC. With `balance_bc` the cloning term is about 1 for a
    /// policy that always gives the mean action, the Q term about 1 with `normalize_q`; 2.5
    /// (TD3+BC's α, here on the other term) keeps cloning the stronger pull, which measured
    /// better than 0.4 in the log-replay (the recordings hold no failure for the critic to
    /// learn from).
    pub lambda_bc: f64,
    /// Weight of the actor's Q term (1: eq. 6 as above). At 0, the default, the actor learns by
    /// cloning alone and the critics are not trained at all (their losses are logged as 0), so a
    /// step costs what a [`CqlConfig::bc_pretrain`] step does (130–250 against 25–47 steps per
    /// second per role, issue 23's runs). Issue 23 measured 0 better than 1 on three sets of the
    /// quick preset's recordings at 3,000 steps, and better than TD3+BC's weighting on one
    /// (docs/EXPERIMENTS.md, sessions 18–19): the critics of so short a run steer the actor away
    /// from the data.
    pub q_weight: f64,
    /// Divide the actor's Q term by its batch mean magnitude (TD3+BC).
    pub normalize_q: bool,
    /// Weigh the cloning term's two dimensions by the inverse variance of the data's actions
    /// ([`Cql::balance`]). Recorded accelerations vary far more than steering rates (which are
    /// near zero on most of a path), so an unweighted squared error is almost all acceleration
    /// and the steering — what keeps the car in its lane — is learned last.
    pub balance_bc: bool,
    /// Steps at the start in which the actor learns by behaviour cloning alone while the
    /// critics learn (the original CQL code's `policy_eval_start`): a random critic's gradient
    /// would otherwise steer the actor away from the data before the critic means anything.
    pub bc_warmup: usize,
    /// Behaviour-cloning steps of the actor alone before the first CQL step (no critic is
    /// touched; about 12 ms a step with the default sizes, a quarter of a CQL step). Off by
    /// default: measured in session 8 (docs/EXPERIMENTS.md, sessions 7–8), 20,000 of them before the CQL
    /// steps, or 50,000 alone, fit the training data far better (cloning loss down to 0.04 from
    /// 0.14) but not the held-out recordings, and did not change the deployed failure rate
    /// beyond run-to-run noise.
    pub bc_pretrain: usize,
    /// Global gradient-norm clip for each network.
    pub grad_clip: f64,
    /// Gradient steps per role.
    pub steps: usize,
    /// Log (and validate) every this many steps.
    pub log_every: usize,
    /// Polyak rate of an averaged copy of the actor, `θ̄ ← θ̄ + rate (θ − θ̄)` after every actor
    /// step, which is then the one exported (0: export the actor as it is). The averaged
    /// weights do not feed back into training. Default 0.002 (about the last 500 steps): on
    /// 8 hours of recordings the actor itself, exported every 500 steps, failed 65 / 66 / 58 /
    /// 68 / 18 / 27 % of 1,000 episodes at 1 CAV (cross4, filter on) — one gradient step's
    /// noise decides the deployed result — while the average fell steadily, to 21 % at 3,000.
    pub actor_average: f64,
    /// Also write the exported actor every this many steps, to `snapshots/STEP/ROLE.rsuw`
    /// beside the final files (0: never).
    pub snapshot_every: usize,
    /// Threads for the twin critics' updates: 1 or 2 (the results are the same).
    pub threads: usize,
}

impl Default for CqlConfig {
    fn default() -> Self {
        CqlConfig {
            actor_lr: 1e-3,
            critic_lr: 3e-4,
            batch: 256,
            gamma: 0.99,
            tau: 0.005,
            hidden: vec![256, 256],
            alpha_cql: 5.0,
            n_uniform: 2,
            n_policy: 2,
            policy_noise: 0.3,
            lambda_bc: 2.5,
            q_weight: 0.0,
            normalize_q: true,
            balance_bc: true,
            bc_warmup: 500,
            bc_pretrain: 0,
            grad_clip: 10.0,
            steps: 3000,
            log_every: 100,
            actor_average: 0.002,
            snapshot_every: 0,
            threads: 2,
        }
    }
}

/// Why a configuration was refused.
#[derive(Clone, Debug, PartialEq)]
pub struct ConfigError {
    /// The field.
    pub field: &'static str,
    /// What is wrong.
    pub rule: &'static str,
}

impl std::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "config field `{}`: {}", self.field, self.rule)
    }
}

impl std::error::Error for ConfigError {}

impl CqlConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field, rule| Err(ConfigError { field, rule });
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.actor_lr) {
            return bad("actor_lr", "must be finite and > 0");
        }
        if !pos(self.critic_lr) {
            return bad("critic_lr", "must be finite and > 0");
        }
        if self.batch == 0 || self.batch > 65_536 {
            return bad("batch", "must be 1 to 65536");
        }
        if !(self.gamma.is_finite() && (0.0..1.0).contains(&self.gamma)) {
            return bad("gamma", "must be in [0, 1)");
        }
        if !(self.tau.is_finite() && self.tau > 0.0 && self.tau <= 1.0) {
            return bad("tau", "must be in (0, 1]");
        }
        if self.hidden.is_empty()
            || self.hidden.len() > weights::MAX_HIDDEN_LAYERS
            || self
                .hidden
                .iter()
                .any(|&w| w == 0 || w > runtime::policy::MAX_HIDDEN_WIDTH as usize)
        {
            return bad("hidden", "must be 1 to 4 widths, each 1 to 1024");
        }
        if !(self.alpha_cql.is_finite() && self.alpha_cql >= 0.0) {
            return bad("alpha_cql", "must be finite and ≥ 0");
        }
        if self.n_uniform + self.n_policy == 0 || self.n_uniform + self.n_policy > 64 {
            return bad("n_uniform", "n_uniform + n_policy must be 1 to 64");
        }
        if !pos(self.policy_noise) {
            return bad("policy_noise", "must be finite and > 0");
        }
        if !(self.lambda_bc.is_finite() && self.lambda_bc >= 0.0) {
            return bad("lambda_bc", "must be finite and ≥ 0");
        }
        if !(self.q_weight.is_finite() && self.q_weight >= 0.0) {
            return bad("q_weight", "must be finite and ≥ 0");
        }
        if self.q_weight == 0.0 && self.lambda_bc == 0.0 {
            return bad(
                "lambda_bc",
                "must be > 0 when q_weight is 0 (the actor would not learn at all)",
            );
        }
        if !pos(self.grad_clip) {
            return bad("grad_clip", "must be finite and > 0");
        }
        if !(1..=2).contains(&self.threads) {
            return bad("threads", "must be 1 or 2");
        }
        if self.log_every == 0 {
            return bad("log_every", "must be ≥ 1");
        }
        if !(self.actor_average.is_finite() && (0.0..=1.0).contains(&self.actor_average)) {
            return bad("actor_average", "must be in [0, 1]");
        }
        Ok(())
    }
}

/// A stack of [`Linear`] layers with ReLU between them (none after the last).
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    /// The layers, input first.
    pub layers: Vec<Linear>,
}

/// What [`Mlp::forward`] keeps: each layer's input, and each hidden layer's pre-activation.
#[derive(Clone, Debug)]
pub struct MlpCache<F> {
    inputs: Vec<Array2<F>>,
    pre: Vec<Array2<F>>,
}

impl Mlp {
    /// Layers of widths `dims[0] → dims[1] → …` in `params`.
    pub fn new<F: Real>(params: &mut Params<F>, dims: &[usize], rng: &mut Rng) -> Mlp {
        let layers = dims
            .windows(2)
            .map(|w| Linear::new(params, w[0], w[1], || rng.uniform()))
            .collect();
        Mlp { layers }
    }

    /// The output for a batch, and the cache for [`Mlp::backward`].
    pub fn forward<F: Real>(&self, p: &Params<F>, x: Array2<F>) -> (Array2<F>, MlpCache<F>) {
        forward_layers(&self.layers, p, x)
    }

    /// Adds the parameter gradients and returns the input gradient.
    pub fn backward<F: Real>(
        &self,
        p: &mut Params<F>,
        cache: &MlpCache<F>,
        dy: ArrayView2<'_, F>,
    ) -> Array2<F> {
        backward_layers(&self.layers, p, cache, dy)
    }
}

/// [`Mlp::forward`] over a run of layers (a critic runs its layers after the split first one).
fn forward_layers<F: Real>(
    layers: &[Linear],
    p: &Params<F>,
    x: Array2<F>,
) -> (Array2<F>, MlpCache<F>) {
    let mut cache = MlpCache {
        inputs: Vec::with_capacity(layers.len()),
        pre: Vec::with_capacity(layers.len()),
    };
    let mut h = x;
    for (i, l) in layers.iter().enumerate() {
        let z = l.forward(p, h.view());
        cache.inputs.push(h);
        if i + 1 == layers.len() {
            return (z, cache);
        }
        h = relu(&z);
        cache.pre.push(z);
    }
    (h, cache)
}

/// [`Mlp::backward`] over a run of layers.
fn backward_layers<F: Real>(
    layers: &[Linear],
    p: &mut Params<F>,
    cache: &MlpCache<F>,
    dy: ArrayView2<'_, F>,
) -> Array2<F> {
    let mut d = dy.to_owned();
    for i in (0..layers.len()).rev() {
        if i + 1 < layers.len() {
            d = relu_backward(&cache.pre[i], d.view());
        }
        d = layers[i].backward(p, cache.inputs[i].view(), d.view());
    }
    d
}

/// The deterministic actor: an MLP trunk and head with the deployed policy's layout (no
/// attention), `π(o) = tanh(head(trunk(o)))` in normalised action units.
#[derive(Clone, Debug)]
pub struct Actor<F> {
    /// Its parameters (trunk layers then head, each `W` row-major `[out, in]` then `b`: the
    /// weight file's order).
    pub params: Params<F>,
    /// The network.
    pub net: Mlp,
}

impl<F: Real> Actor<F> {
    /// A fresh actor for `obs_dim` inputs with `hidden` widths.
    pub fn new(obs_dim: usize, hidden: &[usize], rng: &mut Rng) -> Actor<F> {
        let mut params = Params::new();
        let dims: Vec<usize> = std::iter::once(obs_dim)
            .chain(hidden.iter().copied())
            .chain([2])
            .collect();
        let net = Mlp::new(&mut params, &dims, rng);
        Actor { params, net }
    }

    /// `(pre-tanh output, π(o))` for a batch, with the cache.
    pub fn forward(&self, o: Array2<F>) -> (Array2<F>, Array2<F>, MlpCache<F>) {
        let (y, cache) = self.net.forward(&self.params, o);
        let a = tanh(&y);
        (y, a, cache)
    }

    /// `π(o)` only.
    pub fn act(&self, o: Array2<F>) -> Array2<F> {
        self.forward(o).1
    }
}

/// One Q-network `Q(o, â)`: an MLP on `[o, â]` whose first layer is split (module docs).
#[derive(Clone, Debug)]
pub struct Critic<F> {
    /// Its parameters.
    pub params: Params<F>,
    /// The network; its first layer's inputs are the observation then the two actions.
    pub net: Mlp,
    obs_dim: usize,
}

/// A critic's forward pass over `samples` action sets per observation, rows sample-major
/// (`row = sample · batch + i`).
pub struct CriticPass<F> {
    samples: usize,
    actions: Array2<F>,
    pre1: Array2<F>,
    rest: Option<MlpCache<F>>,
    /// `Q`, one column.
    pub q: Array2<F>,
}

impl<F: Real> Critic<F> {
    /// A fresh critic.
    pub fn new(obs_dim: usize, hidden: &[usize], rng: &mut Rng) -> Critic<F> {
        let mut params = Params::new();
        let dims: Vec<usize> = std::iter::once(obs_dim + 2)
            .chain(hidden.iter().copied())
            .chain([1])
            .collect();
        let net = Mlp::new(&mut params, &dims, rng);
        Critic {
            params,
            net,
            obs_dim,
        }
    }

    fn first(&self) -> (ArrayView2<'_, F>, ndarray::ArrayView1<'_, F>) {
        let l = &self.net.layers[0];
        let n = l.outputs * l.inputs;
        let w = ArrayView2::from_shape((l.outputs, l.inputs), &self.params.data[l.offset..][..n])
            .expect("layer fits");
        let b = ndarray::ArrayView1::from(&self.params.data[l.offset + n..][..l.outputs]);
        (w, b)
    }

    /// `Q(o_i, a_{s,i})` for `actions` stacked sample-major (`samples` blocks of `o.nrows()`).
    pub fn forward(
        &self,
        o: ArrayView2<'_, F>,
        actions: Array2<F>,
        samples: usize,
    ) -> CriticPass<F> {
        let n = o.nrows();
        debug_assert_eq!(actions.nrows(), n * samples);
        let (w, b) = self.first();
        let wo = w.slice(s![.., ..self.obs_dim]);
        let wa = w.slice(s![.., self.obs_dim..]);
        let mut ho = o.dot(&wo.t());
        ho += &b;
        let mut pre1 = actions.dot(&wa.t());
        for k in 0..samples {
            let mut block = pre1.slice_mut(s![k * n..(k + 1) * n, ..]);
            block += &ho;
        }
        let h1 = relu(&pre1);
        let rest = &self.net.layers[1..];
        let (q, cache) = if rest.is_empty() {
            (h1, None)
        } else {
            let (q, c) = forward_layers(rest, &self.params, h1);
            (q, Some(c))
        };
        CriticPass {
            samples,
            actions,
            pre1,
            rest: cache,
            q,
        }
    }

    /// Adds the parameter gradients from `dq` (one column, the pass's rows) and returns the
    /// gradient with respect to the actions.
    pub fn backward(
        &mut self,
        o: ArrayView2<'_, F>,
        pass: &CriticPass<F>,
        dq: ArrayView2<'_, F>,
    ) -> Array2<F> {
        let n = o.nrows();
        let dh1 = match &pass.rest {
            Some(c) => backward_layers(&self.net.layers[1..], &mut self.params, c, dq),
            None => dq.to_owned(),
        };
        let dz1 = relu_backward(&pass.pre1, dh1.view());
        let mut dz_sum = dz1.slice(s![0..n, ..]).to_owned();
        for k in 1..pass.samples {
            dz_sum += &dz1.slice(s![k * n..(k + 1) * n, ..]);
        }
        let l = self.net.layers[0];
        let dwo = dz_sum.t().dot(&o);
        let dwa = dz1.t().dot(&pass.actions);
        let db = dz1.sum_axis(Axis(0));
        let g = &mut self.params.grad[l.offset..];
        for r in 0..l.outputs {
            for c in 0..self.obs_dim {
                g[r * l.inputs + c] += dwo[[r, c]];
            }
            for c in 0..2 {
                g[r * l.inputs + self.obs_dim + c] += dwa[[r, c]];
            }
        }
        for (gb, d) in g[l.outputs * l.inputs..][..l.outputs]
            .iter_mut()
            .zip(db.iter())
        {
            *gb += *d;
        }
        let (w, _) = self.first();
        dz1.dot(&w.slice(s![.., self.obs_dim..]))
    }
}

/// A batch of transitions, actions normalised.
#[derive(Clone, Debug)]
pub struct Batch {
    /// Observations `[n, obs_dim]`.
    pub obs: Array2<f32>,
    /// Normalised actions `[n, 2]`.
    pub act: Array2<f32>,
    /// Rewards.
    pub rew: Array1<f32>,
    /// Next observations.
    pub next: Array2<f32>,
    /// 1 where the episode ended with the transition.
    pub done: Array1<f32>,
}

/// The losses of one update.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Losses {
    /// TD loss of critic 1.
    pub q1_loss: f64,
    /// TD loss of critic 2.
    pub q2_loss: f64,
    /// Conservative term, mean of the two critics.
    pub cql: f64,
    /// Behaviour-cloning term `mean ‖π(o) − â‖²`.
    pub bc: f64,
    /// The actor's loss.
    pub actor_loss: f64,
    /// Mean `min_j Q_j(o, π(o))`.
    pub q_mean: f64,
}

/// The learner: actor, twin critics, their targets and optimisers.
#[derive(Clone, Debug)]
pub struct Cql {
    /// Configuration.
    pub cfg: CqlConfig,
    /// The actor.
    pub actor: Actor<f32>,
    /// The critics.
    pub critics: [Critic<f32>; 2],
    /// The averaged actor ([`CqlConfig::actor_average`] > 0).
    pub averaged: Option<Actor<f32>>,
    targets: [Critic<f32>; 2],
    actor_opt: Adam<f32>,
    critic_opt: [Adam<f32>; 2],
    rng: Rng,
    steps: usize,
    /// Weights of the two action dimensions in the cloning term (see
    /// [`CqlConfig::balance_bc`]); `[1, 1]` until [`Cql::balance`] sets them.
    pub bc_weights: [f32; 2],
}

const LOG_UNIFORM: f32 = -1.386_294_4; // log(1/4): the uniform density on [−1, 1]²

impl Cql {
    /// A fresh learner for `obs_dim` observations, seeded.
    pub fn new(cfg: CqlConfig, obs_dim: usize, seed: u64) -> Cql {
        let mut rng = Rng::new(seed);
        let actor = Actor::new(obs_dim, &cfg.hidden, &mut rng);
        let critics = [
            Critic::new(obs_dim, &cfg.hidden, &mut rng),
            Critic::new(obs_dim, &cfg.hidden, &mut rng),
        ];
        let targets = critics.clone();
        let averaged = (cfg.actor_average > 0.0).then(|| actor.clone());
        Cql {
            actor_opt: Adam::new(cfg.actor_lr as f32),
            critic_opt: [
                Adam::new(cfg.critic_lr as f32),
                Adam::new(cfg.critic_lr as f32),
            ],
            cfg,
            actor,
            critics,
            averaged,
            targets,
            rng,
            steps: 0,
            bc_weights: [1.0, 1.0],
        }
    }

    /// With [`CqlConfig::balance_bc`], weighs each action dimension of the cloning term by
    /// `1 / (2 var)` of the data's (normalised) actions `var`, so each dimension counts alike
    /// and the mean predictor scores 1; without it, leaves `[1, 1]`.
    pub fn balance(&mut self, var: [f64; 2]) {
        if self.cfg.balance_bc {
            for (w, v) in self.bc_weights.iter_mut().zip(var) {
                *w = (1.0 / (2.0 * v.max(1e-6))) as f32;
            }
        }
    }

    /// The learner's random stream (batches are drawn from it too, so a seed fixes a run).
    pub fn rng(&mut self) -> &mut Rng {
        &mut self.rng
    }

    fn target_q(&self, b: &Batch) -> Array1<f32> {
        let a_next = self.actor.act(b.next.clone());
        let [t0, t1] = &self.targets;
        let (q0, q1) = pair(
            self.cfg.threads,
            || t0.forward(b.next.view(), a_next.clone(), 1).q,
            || t1.forward(b.next.view(), a_next.clone(), 1).q,
        );
        let q = ndarray::Zip::from(q0.column(0))
            .and(q1.column(0))
            .map_collect(|&x, &y| x.min(y));
        let g = self.cfg.gamma as f32;
        ndarray::Zip::from(&b.rew)
            .and(&b.done)
            .and(&q)
            .map_collect(|&r, &d, &q| r + g * (1.0 - d) * q)
    }

    /// The action sets of the conservative term for a batch: the data's, then `n_uniform`
    /// uniform ones, then `n_policy` from the actor's squashed Gaussian; and `log q` of each
    /// sampled one (`[n, M]`).
    fn sampled_actions(&mut self, b: &Batch) -> (Array2<f32>, Array2<f32>) {
        let n = b.obs.nrows();
        let (nu, np) = (self.cfg.n_uniform, self.cfg.n_policy);
        let m = nu + np;
        let mut acts = Array2::zeros((n * (1 + m), 2));
        acts.slice_mut(s![0..n, ..]).assign(&b.act);
        let mut log_q = Array2::zeros((n, m));
        for k in 0..nu {
            for i in 0..n {
                for j in 0..2 {
                    acts[[(1 + k) * n + i, j]] = self.rng.range(-1.0, 1.0) as f32;
                }
                log_q[[i, k]] = LOG_UNIFORM;
            }
        }
        if np > 0 {
            let (y, _, _) = self.actor.forward(b.obs.clone());
            let sigma = self.cfg.policy_noise;
            let norm = -(sigma.ln()) - 0.5 * (2.0 * std::f64::consts::PI).ln();
            for k in 0..np {
                for i in 0..n {
                    let mut lq = 0.0f64;
                    for j in 0..2 {
                        let e = self.rng.normal();
                        let a = (f64::from(y[[i, j]]) + sigma * e).tanh();
                        acts[[(1 + nu + k) * n + i, j]] = a as f32;
                        lq += norm - 0.5 * e * e - (1.0 - a * a + 1e-6).ln();
                    }
                    log_q[[i, nu + k]] = lq as f32;
                }
            }
        }
        (acts, log_q)
    }

    /// One gradient step of both critics and the actor on `b`; the targets then follow. With
    /// [`CqlConfig::q_weight`] 0, a cloning step of the actor alone.
    pub fn update(&mut self, b: &Batch) -> Losses {
        flush_denormals();
        if self.cfg.q_weight == 0.0 {
            // Cloning alone: the critics would not be read.
            self.steps += 1;
            let bc = self.clone_weighted(b, self.cfg.lambda_bc as f32);
            return Losses {
                bc,
                actor_loss: self.cfg.lambda_bc * bc,
                ..Losses::default()
            };
        }
        let m = self.cfg.n_uniform + self.cfg.n_policy;
        let y = self.target_q(b);
        let (acts, log_q) = self.sampled_actions(b);
        let alpha = self.cfg.alpha_cql as f32;
        let clip = self.cfg.grad_clip as f32;
        let step = |critic: &mut Critic<f32>, opt: &mut Adam<f32>| {
            flush_denormals();
            critic.params.zero_grad();
            let pass = critic.forward(b.obs.view(), acts.clone(), 1 + m);
            let (td, cql, dq) = critic_loss(pass.q.view(), y.view(), log_q.view(), alpha);
            critic.backward(b.obs.view(), &pass, dq.view());
            critic.params.clip_grad_norm(clip);
            opt.step(&mut critic.params);
            (td, cql)
        };
        let [c0, c1] = &mut self.critics;
        let [o0, o1] = &mut self.critic_opt;
        let ((td0, cql0), (td1, cql1)) = pair(self.cfg.threads, || step(c0, o0), || step(c1, o1));
        let mut losses = Losses {
            q1_loss: td0,
            q2_loss: td1,
            cql: (cql0 + cql1) / 2.0,
            ..Losses::default()
        };
        self.update_actor(b, &mut losses);
        let tau = self.cfg.tau as f32;
        for (t, c) in self.targets.iter_mut().zip(&self.critics) {
            for (x, &y) in t.params.data.iter_mut().zip(&c.params.data) {
                *x = (1.0 - tau) * *x + tau * y;
            }
        }
        losses
    }

    /// One optimiser step of the actor from `da`, the loss gradient with respect to its squashed
    /// actions `a` (forward pass `cache`), clipped.
    fn step_actor(&mut self, a: &Array2<f32>, cache: &MlpCache<f32>, da: &Array2<f32>) {
        let dy = tanh_backward(a, da.view());
        self.actor.params.zero_grad();
        self.actor
            .net
            .backward(&mut self.actor.params, cache, dy.view());
        self.actor.params.clip_grad_norm(self.cfg.grad_clip as f32);
        self.actor_opt.step(&mut self.actor.params);
        if let Some(avg) = &mut self.averaged {
            let rate = self.cfg.actor_average as f32;
            for (x, &y) in avg.params.data.iter_mut().zip(&self.actor.params.data) {
                *x += rate * (y - *x);
            }
        }
    }

    /// The actor to export: the averaged one when there is one ([`CqlConfig::actor_average`]).
    pub fn exported(&self) -> &Actor<f32> {
        self.averaged.as_ref().unwrap_or(&self.actor)
    }

    /// One behaviour-cloning step of the actor alone on `b` ([`CqlConfig::bc_pretrain`]);
    /// returns the cloning loss before the step.
    pub fn clone_step(&mut self, b: &Batch) -> f64 {
        self.clone_weighted(b, 1.0)
    }

    /// A cloning step on `weight ·` the cloning loss (the weight matters through the gradient
    /// clip only).
    fn clone_weighted(&mut self, b: &Batch, weight: f32) -> f64 {
        flush_denormals();
        let (_, a, cache) = self.actor.forward(b.obs.clone());
        let (bc, da) = cloning_loss(a.view(), b.act.view(), weight, self.bc_weights);
        self.step_actor(&a, &cache, &da);
        bc
    }

    fn update_actor(&mut self, b: &Batch, losses: &mut Losses) {
        let (_, a, cache) = self.actor.forward(b.obs.clone());
        let threads = self.cfg.threads;
        let [c0, c1] = &mut self.critics;
        let (p0, p1) = pair(
            threads,
            || c0.forward(b.obs.view(), a.clone(), 1),
            || c1.forward(b.obs.view(), a.clone(), 1),
        );
        let lambda_bc = self.cfg.lambda_bc as f32;
        let mut parts = actor_loss(
            p0.q.view(),
            p1.q.view(),
            a.view(),
            b.act.view(),
            self.cfg.normalize_q,
            lambda_bc,
            self.bc_weights,
        );
        self.steps += 1;
        if self.steps <= self.cfg.bc_warmup {
            // Cloning only: no gradient through the critics.
            parts.dq.iter_mut().for_each(|d| d.fill(0.0));
            parts.loss = f64::from(lambda_bc) * parts.bc;
        } else if self.cfg.q_weight != 1.0 {
            let w = self.cfg.q_weight as f32;
            parts.dq.iter_mut().for_each(|d| d.mapv_inplace(|g| g * w));
            parts.loss +=
                (self.cfg.q_weight - 1.0) * (parts.loss - f64::from(lambda_bc) * parts.bc);
        }
        // Critic gradients from this pass are scratch: they are zeroed before the critics'
        // next step.
        let (da0, da1) = pair(
            threads,
            || c0.backward(b.obs.view(), &p0, parts.dq[0].view()),
            || c1.backward(b.obs.view(), &p1, parts.dq[1].view()),
        );
        let da = da0 + da1 + &parts.da;
        self.step_actor(&a, &cache, &da);
        losses.bc = parts.bc;
        losses.q_mean = parts.q_mean;
        losses.actor_loss = parts.loss;
    }
}

/// Runs `a` and `b`, on two threads when `threads > 1`. The twin critics (and their targets) are
/// independent, so each thread runs the same code on its own network and the results are the
/// same bytes as on one thread.
fn pair<A: Send, B: Send>(
    threads: usize,
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B) {
    if threads > 1 {
        std::thread::scope(|sc| {
            let h = sc.spawn(|| {
                flush_denormals();
                b()
            });
            let first = a();
            (first, h.join().expect("critic thread"))
        })
    } else {
        (a(), b())
    }
}

/// One critic's loss from its pass over the data actions and `M` sampled ones (rows
/// sample-major, `n · (1 + M)` of them; module docs, eq. 5): the TD loss against the targets
/// `y`, the conservative term with the samples' log-densities `log_q` (`[n, M]`), and the
/// gradient of `TD + α · cql` with respect to every row's Q.
pub fn critic_loss<F: Real>(
    q: ArrayView2<'_, F>,
    y: ndarray::ArrayView1<'_, F>,
    log_q: ArrayView2<'_, F>,
    alpha: F,
) -> (f64, f64, Array2<F>) {
    let (n, m) = log_q.dim();
    let nf = F::from(n).unwrap_or_else(F::one);
    let two = F::one() + F::one();
    let mut dq = Array2::zeros((n * (1 + m), 1));
    let (mut td, mut cql) = (0.0f64, 0.0f64);
    let mut shifted = vec![F::zero(); m];
    for i in 0..n {
        let q_data = q[[i, 0]];
        let err = q_data - y[i];
        td += (err * err).to_f64().unwrap_or(f64::NAN);
        let mut mx = F::neg_infinity();
        for k in 0..m {
            shifted[k] = q[[(1 + k) * n + i, 0]] - log_q[[i, k]];
            mx = mx.max(shifted[k]);
        }
        let total = shifted.iter().fold(F::zero(), |t, &v| t + (v - mx).exp());
        let lse = mx + total.ln() - F::from(m).unwrap_or_else(F::one).ln();
        cql += (lse - q_data).to_f64().unwrap_or(f64::NAN);
        for k in 0..m {
            dq[[(1 + k) * n + i, 0]] = alpha * (shifted[k] - mx).exp() / total / nf;
        }
        dq[[i, 0]] = two * err / nf - alpha / nf;
    }
    (td / n as f64, cql / n as f64, dq)
}

/// The actor's loss (eq. 6) and its gradients.
#[derive(Clone, Debug)]
pub struct ActorLoss<F> {
    /// The loss.
    pub loss: f64,
    /// Its behaviour-cloning part `mean ‖π(o) − â‖²`.
    pub bc: f64,
    /// `mean min_j Q_j(o, π(o))`.
    pub q_mean: f64,
    /// `dL/dQ_j` per row for each critic (non-zero only for the one giving the minimum).
    pub dq: [Array2<F>; 2],
    /// `dL/dπ(o)` from the cloning term (the Q term's comes through the critics).
    pub da: Array2<F>,
}

/// The actor's loss from both critics' `Q(o, π(o))` (`[n, 1]` each), its actions `a` and the
/// data's `data` (module docs: `λ_Q` is `1 / mean |min Q|` held constant with `normalize_q`);
/// the cloning term weighs each action dimension by `bc_weights`.
pub fn actor_loss<F: Real>(
    q0: ArrayView2<'_, F>,
    q1: ArrayView2<'_, F>,
    a: ArrayView2<'_, F>,
    data: ArrayView2<'_, F>,
    normalize_q: bool,
    lambda_bc: F,
    bc_weights: [F; 2],
) -> ActorLoss<F> {
    let n = a.nrows();
    let nf = F::from(n).unwrap_or_else(F::one);
    let f = |v: F| v.to_f64().unwrap_or(f64::NAN);
    let q_min: Vec<F> = (0..n).map(|i| q0[[i, 0]].min(q1[[i, 0]])).collect();
    let q_mean = q_min.iter().map(|&q| f(q)).sum::<f64>() / n as f64;
    let lambda_q = if normalize_q {
        let mag = q_min.iter().map(|&q| f(q.abs())).sum::<f64>() / n as f64;
        F::from(1.0 / mag.max(1e-3)).unwrap_or_else(F::one)
    } else {
        F::one()
    };
    let mut dq = [Array2::zeros((n, 1)), Array2::zeros((n, 1))];
    for i in 0..n {
        let j = usize::from(q1[[i, 0]] < q0[[i, 0]]);
        dq[j][[i, 0]] = -lambda_q / nf;
    }
    let (bc, da) = cloning_loss(a, data, lambda_bc, bc_weights);
    ActorLoss {
        loss: -f(lambda_q) * q_mean + f(lambda_bc) * bc,
        bc,
        q_mean,
        dq,
        da,
    }
}

/// The weighted cloning term `mean_i Σ_j w_j (a_ij − data_ij)²` and the gradient of
/// `λ_BC ·` it with respect to `a`.
fn cloning_loss<F: Real>(
    a: ArrayView2<'_, F>,
    data: ArrayView2<'_, F>,
    lambda_bc: F,
    bc_weights: [F; 2],
) -> (f64, Array2<F>) {
    let n = a.nrows();
    let nf = F::from(n).unwrap_or_else(F::one);
    let two = F::one() + F::one();
    let mut bc = 0.0;
    let mut da = Array2::zeros(a.raw_dim());
    for ((idx, d), (&x, &t)) in da.indexed_iter_mut().zip(a.iter().zip(data.iter())) {
        let w = bc_weights[idx.1 % 2];
        bc += (w * (x - t) * (x - t)).to_f64().unwrap_or(f64::NAN);
        *d = two * lambda_bc * w * (x - t) / nf;
    }
    (bc / n as f64, da)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array1;

    fn fd_check(analytic: &[f64], mut loss: impl FnMut(usize, f64) -> f64, what: &str) {
        let h = 1e-6;
        for (i, &g) in analytic.iter().enumerate() {
            let fd = (loss(i, h) - loss(i, -h)) / (2.0 * h);
            assert!(
                (fd - g).abs() < 1e-6 + 1e-4 * fd.abs(),
                "{what} {i}: {fd} vs {g}"
            );
        }
    }

    fn setup(seed: u64) -> (Rng, Array2<f64>, Array2<f64>) {
        let mut rng = Rng::new(seed);
        let o = Array2::from_shape_fn((5, 6), |_| rng.range(-1.0, 1.0));
        let a = Array2::from_shape_fn((5, 2), |_| rng.range(-0.9, 0.9));
        (rng, o, a)
    }

    /// The critic's TD + conservative loss, through the split first layer, against central
    /// differences in every parameter and every action.
    #[test]
    fn critic_loss_gradients_match_differences() {
        let (mut rng, o, a) = setup(3);
        let m = 3;
        let critic: Critic<f64> = Critic::new(6, &[7, 5], &mut rng);
        let mut acts = Array2::zeros((5 * (1 + m), 2));
        acts.slice_mut(s![0..5, ..]).assign(&a);
        for r in 5..acts.nrows() {
            for c in 0..2 {
                acts[[r, c]] = rng.range(-1.0, 1.0);
            }
        }
        let log_q = Array2::from_shape_fn((5, m), |_| rng.range(-2.0, 0.5));
        let y = Array1::from_shape_fn(5, |_| rng.range(-1.0, 1.0));
        let alpha = 2.5;
        let loss = |c: &Critic<f64>, acts: &Array2<f64>| {
            let p = c.forward(o.view(), acts.clone(), 1 + m);
            let (td, cql, _) = critic_loss(p.q.view(), y.view(), log_q.view(), alpha);
            td + alpha * cql
        };
        let mut c = critic.clone();
        c.params.zero_grad();
        let pass = c.forward(o.view(), acts.clone(), 1 + m);
        let (_, _, dq) = critic_loss(pass.q.view(), y.view(), log_q.view(), alpha);
        let da = c.backward(o.view(), &pass, dq.view());
        let grad = c.params.grad.clone();
        fd_check(
            &grad,
            |i, h| {
                let mut d = critic.clone();
                d.params.data[i] += h;
                loss(&d, &acts)
            },
            "critic parameter",
        );
        let da: Vec<f64> = da.iter().copied().collect();
        fd_check(
            &da,
            |i, h| {
                let mut x = acts.clone();
                x[[i / 2, i % 2]] += h;
                loss(&critic, &x)
            },
            "action",
        );
    }

    /// The actor's loss (Q term through both critics' minimum, and the cloning term) against
    /// central differences in every actor parameter.
    #[test]
    fn actor_loss_gradients_match_differences() {
        let (mut rng, o, data) = setup(4);
        let actor: Actor<f64> = Actor::new(6, &[8, 4], &mut rng);
        let critics: [Critic<f64>; 2] = [
            Critic::new(6, &[7], &mut rng),
            Critic::new(6, &[7], &mut rng),
        ];
        // λ_Q fixed (as a constant it is, by definition), so both variants are checked.
        for normalize in [false, true] {
            let total = |act: &Actor<f64>| {
                let a = act.act(o.clone());
                let q0 = critics[0].forward(o.view(), a.clone(), 1).q;
                let q1 = critics[1].forward(o.view(), a.clone(), 1).q;
                actor_loss(
                    q0.view(),
                    q1.view(),
                    a.view(),
                    data.view(),
                    normalize,
                    0.7,
                    [0.6, 2.5],
                )
            };
            let base = total(&actor);
            let lambda_q = (base.loss - 0.7 * base.bc) / -base.q_mean;
            let fixed = |act: &Actor<f64>| {
                let l = total(act);
                -lambda_q * l.q_mean + 0.7 * l.bc
            };
            let mut act = actor.clone();
            let mut cs = critics.clone();
            let (_, a, cache) = act.forward(o.clone());
            let q0 = cs[0].forward(o.view(), a.clone(), 1);
            let q1 = cs[1].forward(o.view(), a.clone(), 1);
            let parts = actor_loss(
                q0.q.view(),
                q1.q.view(),
                a.view(),
                data.view(),
                normalize,
                0.7,
                [0.6, 2.5],
            );
            let da = cs[0].backward(o.view(), &q0, parts.dq[0].view())
                + cs[1].backward(o.view(), &q1, parts.dq[1].view())
                + &parts.da;
            let dy = tanh_backward(&a, da.view());
            act.params.zero_grad();
            act.net.backward(&mut act.params, &cache, dy.view());
            let grad = act.params.grad.clone();
            fd_check(
                &grad,
                |i, h| {
                    let mut x = actor.clone();
                    x.params.data[i] += h;
                    fixed(&x)
                },
                "actor parameter",
            );
        }
    }
}
