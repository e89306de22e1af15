//! The RL interface: `reset(seed)` / `step(actions)` over N environments, returning each CAV's
//! observation (built by `runtime::obs` from the same `BevFrame` the RSU would receive — there is
//! no second observation code), its reward ([`crate::reward`]), done flags and infos.
//!
//! One [`Env`] is one episode of the plant exactly as [`crate::episode::run`] schedules it
//! (background traffic, pedestrians, warm-up, timed conflict), except that the CAVs are driven by
//! the actions given to [`Env::step`]: `[acceleration m/s², steering rate rad/s]` per CAV slot,
//! sent over the same V2I link as the deployed RSU's commands ([`crate::v2i::Link`], configured by
//! `v2i`: latency rounded up to whole steps, loss, the CAV's watchdog). So an action takes effect
//! one step later at the default 50 ms, each CAV applies the newest command it has, and the
//! steering angle in the observation comes from the CAV's self-report, which is one uplink
//! latency old — what `rsu-train eval` and `rsu serve` see. (Until session 7 actions were applied
//! at once and reports were fresh, and what training improved did not carry over to the
//! deployed path.) A CAV slot is *active* while its CAV is on the map, not yet through the
//! junction, and in the RSU's frame (an observation could be built for it); inactive slots get
//! a zero observation and reward 0, and their actions are not sent: a CAV not yet in the frame
//! holds its receiver's control (none yet: coasting; after the watchdog time: braking). After
//! it is through, a human driver takes over. The episode is done on the same outcomes
//! as the runner's (collision, a CAV off the road, all CAVs through, timeout); after that, `step`
//! does nothing until the next `reset`.
//!
//! [`VecEnv`] holds N environments and steps them in turn (the trainer vectorises over them; the
//! machine has two cores, so no threads here). Everything is seeded: the same seeds and actions
//! give the same observations and rewards, bit for bit.
//!
//! ```
//! use hil_sim::{config::SimConfig, env::VecEnv, episode::Setup, map};
//!
//! let setup = Setup::new(map::load("cross4").unwrap(), SimConfig::default());
//! let mut envs = VecEnv::new(&setup, 2, 1).unwrap();
//! envs.reset(&[7, 8]);
//! let actions = vec![[0.5f32, 0.0]; envs.len() * envs.cavs()];
//! let out = envs.step(&actions);
//! assert_eq!(out.rewards.len(), 2);
//! assert!(out.obs[0].values.iter().all(|v| v.is_finite()));
//! ```

use std::sync::Arc;

use runtime::geometry::RouteMap;
use runtime::obs::{self, Observation};
use runtime::wire::BevFrame;

use crate::controllers::{CavInput, Controller, Rule, Sensing};
use crate::episode::{out_of_time, sub_seed, Outcome, Setup};
use crate::map::MapError;
use crate::record::AgentKind;
use crate::reward::{self, CavStepInfo};
use crate::scenario;
use crate::sensors::{Bev, Perceived};
use crate::v2i::Link;
use crate::world::{Driver, World};

/// What happened in one environment's step.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StepInfo {
    /// The outcome, on the step the episode ended.
    pub outcome: Option<Outcome>,
    /// Per CAV slot: the reward terms of this step.
    pub cav: Vec<CavStepInfo>,
    /// Simulated time, s.
    pub t: f64,
}

/// The result of one environment's step (or reset).
#[derive(Clone, Debug, PartialEq)]
pub struct EnvStep {
    /// Per CAV slot: its observation (zero when inactive).
    pub obs: Vec<Observation>,
    /// Per CAV slot: whether it is active.
    pub active: Vec<bool>,
    /// Per CAV slot: the reward of this step.
    pub rewards: Vec<f32>,
    /// The episode is over.
    pub done: bool,
    /// Details.
    pub info: StepInfo,
    /// Per CAV slot, with [`Env::set_expert`] on: the command the plant's privileged expert
    /// would send now (`[acceleration m/s², steering rate rad/s]`, within the deployed limits),
    /// or `None` for an inactive slot (or, which the rule never does, a non-finite command).
    /// Empty with the expert off.
    pub expert: Vec<Option<[f32; 2]>>,
}

/// Where one CAV slot stands ([`Env::cav_state`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CavState {
    /// Its role (from its route).
    pub role: weights::Role,
    /// It has spawned and is on the map.
    pub on_map: bool,
    /// It has left the junction area (done, successfully).
    pub through: bool,
    /// The other party of the episode's collision, when this CAV is in it.
    pub collided_with: Option<Party>,
    /// It left the road.
    pub off_road: bool,
    /// It set off more than `scenario.timeout_s` ago and is not through.
    pub out_of_time: bool,
}

/// The other party of a collision.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Party {
    /// Its kind (a CAV, a human-driven car, truck or bicycle, a pedestrian).
    pub kind: AgentKind,
    /// Its CAV slot, when it is a CAV.
    pub cav: Option<usize>,
}

/// One environment (module docs).
#[derive(Clone, Debug)]
pub struct Env {
    setup: Setup,
    route_map: Arc<RouteMap>,
    cavs: usize,
    world: World,
    bev: Bev,
    frame: BevFrame,
    horizon: f64,
    done: bool,
    last: EnvStep,
    link: Link,
    time_limit_penalty: bool,
    expert: Option<(Rule, ExpertSensing)>,
    expert_scratch: ExpertScratch,
}

/// The expert's per-step buffers, kept across steps so that asking it allocates (almost)
/// nothing, as the episode runner's.
#[derive(Clone, Debug, Default)]
struct ExpertScratch {
    /// Every perceived road user.
    objects: Vec<Perceived>,
    /// Per asked CAV: the road users but itself.
    own: Vec<Vec<Perceived>>,
    /// The asked CAVs' slots.
    slots: Vec<usize>,
    /// Their vehicle ids.
    ids: Vec<u32>,
    /// Their commands.
    cmds: Vec<[f64; 2]>,
}

/// What the privileged expert ([`Env::set_expert`]) perceives the other road users with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExpertSensing {
    /// The RSU's BEV frame, the one the observations are built from (noise, misses and false
    /// detections included): `rule-bev`'s own input.
    Bev,
    /// Every road user as it truly is (vehicles, pedestrians, parked cars): no noise, so its
    /// decisions do not flicker with the detections.
    GroundTruth,
}

/// Why an environment cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// The CAV count is outside 1..=8.
    #[error("{0} CAVs per environment: must be 1 to 8")]
    Cavs(usize),
    /// The environment count is 0.
    #[error("at least one environment is needed")]
    NoEnvs,
    /// The map cannot be handed to the observation builder.
    #[error(transparent)]
    Map(#[from] MapError),
}

impl Env {
    /// An environment on `setup` with `cavs` CAVs per episode; call [`Env::reset`] before
    /// stepping.
    pub fn new(setup: &Setup, cavs: usize) -> Result<Env, EnvError> {
        if !(1..=runtime::wire::MAX_CAVS).contains(&cavs) {
            return Err(EnvError::Cavs(cavs));
        }
        let route_map = Arc::new(setup.map.route_map()?);
        let world = World::new(
            Arc::clone(&setup.map),
            Arc::clone(&setup.info),
            setup.cfg.clone(),
            0,
        );
        Ok(Env {
            setup: setup.clone(),
            route_map,
            cavs,
            world,
            bev: Bev::new(0),
            frame: BevFrame::EMPTY,
            horizon: 0.0,
            done: true,
            last: EnvStep {
                obs: vec![Observation::ZERO; cavs],
                active: vec![false; cavs],
                rewards: vec![0.0; cavs],
                done: true,
                info: StepInfo::default(),
                expert: Vec::new(),
            },
            link: Link::new(&setup.cfg, cavs, 0),
            time_limit_penalty: true,
            expert: None,
            expert_scratch: ExpertScratch::default(),
        })
    }

    /// Whether a CAV that runs out of time is charged the reward's penalty for it (the default,
    /// true: a timeout is a failure like a collision). Interfaces that report the time limit as
    /// a *truncation* switch it off: the penalty is then not the state's doing, and a learner
    /// that bootstraps at the truncation would learn a value the observation cannot predict.
    /// `info.cav[n].timed_out` is set either way.
    pub fn set_time_limit_penalty(&mut self, on: bool) {
        self.time_limit_penalty = on;
    }

    /// Whether each step also asks the plant's privileged expert what it would command
    /// ([`EnvStep::expert`]; `None`, the default, asks nothing). The expert is `rule-bev`'s
    /// driver ([`crate::controllers::Rule`] with BEV sensing), perceiving the other road users
    /// as `sensing` says; it knows each CAV's own state exactly (as a CAV knows itself), and
    /// keeps its memory (waiting and clear-way timers, tracks) across the episode's steps,
    /// whatever actions are actually taken — so it labels the states the learner's own policy
    /// visits (DAgger). Switch it before [`Env::reset`]: switched on mid-episode it starts with
    /// no memory. `None` also clears the last step's labels.
    pub fn set_expert(&mut self, sensing: Option<ExpertSensing>) {
        self.expert = sensing.map(|s| (Rule::new(Sensing::Bev), s));
        if self.expert.is_none() {
            self.last.expert.clear();
        }
    }

    /// CAV slots.
    pub fn cavs(&self) -> usize {
        self.cavs
    }

    /// The plant's configuration (reward weights included).
    pub fn config(&self) -> &crate::config::SimConfig {
        &self.setup.cfg
    }

    /// The world (for inspection and rendering).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The runtime's view of the map that observations are built against.
    pub fn route_map(&self) -> &RouteMap {
        &self.route_map
    }

    /// Starts episode `seed` and runs it (background traffic only) until the first CAV is in
    /// the RSU's frame, or the episode is over (background drivers collided first, or no CAV
    /// could set off before the timeout); returns the first observations.
    pub fn reset(&mut self, seed: u64) -> &EnvStep {
        let map = &self.setup.map;
        let cfg = &self.setup.cfg;
        let sched = scenario::generate(map, cfg, self.cavs, sub_seed(seed, 1));
        self.horizon = sched.horizon_s;
        self.world = World::new(
            Arc::clone(map),
            Arc::clone(&self.setup.info),
            cfg.clone(),
            sub_seed(seed, 4),
        );
        self.world.load_schedule(sched);
        self.bev = Bev::new(sub_seed(seed, 2));
        self.link = Link::new(cfg, self.cavs, seed);
        if let Some((e, _)) = &mut self.expert {
            e.reset(map);
        }
        self.done = false;
        let idle = vec![[0.0f64, 0.0]; self.cavs];
        while (0..self.cavs).all(|n| self.world.cav_vehicle(n).is_none())
            && self.world.t < self.horizon
        {
            self.world.step(&idle);
        }
        self.observe(None);
        // The first report is one uplink latency on its way: the CAV coasts (no command yet)
        // until the RSU's frame has it, as on the deployed path. If no CAV has spawned by the
        // horizon (a junction jammed by its traffic), the steps go on until the episode's
        // timeout ends it, so that on return the episode is over or some CAV is active.
        while !self.done && !self.last.active.iter().any(|&a| a) {
            self.step(&[]);
        }
        &self.last
    }

    /// Applies `actions` (one `[acceleration, steering rate]` per CAV slot; missing or
    /// non-finite ones brake, as the plant's fallback) for one step.
    pub fn step(&mut self, actions: &[[f32; 2]]) -> &EnvStep {
        if self.done {
            return &self.last;
        }
        // Downlink: the active slots' actions (a missing or non-finite one is not sent, as the
        // RSU sends no command it does not have); each CAV on the map applies the newest
        // command it has received, or its watchdog's stop.
        let (step, t) = (self.world.steps, self.world.t);
        let active = &self.last.active;
        self.link.downlink(
            step,
            t,
            (0..self.cavs).filter(|&n| active[n]).filter_map(|n| {
                actions
                    .get(n)
                    .map(|a| (n, [f64::from(a[0]), f64::from(a[1])]))
            }),
        );
        let controls: Vec<[f64; 2]> = (0..self.cavs)
            .map(|n| match self.world.cav_vehicle(n) {
                Some(_) => self.link.control(n, t).unwrap_or([0.0, 0.0]),
                None => [0.0, 0.0],
            })
            .collect();
        let was_through: Vec<bool> = self
            .world
            .cavs
            .iter()
            .map(|c| c.exited_at.is_some())
            .collect();
        self.world.step(&controls);
        let w = &self.world;
        let outcome = if w.collision.is_some() {
            Some(Outcome::Collision)
        } else if w.cavs.iter().any(|c| c.off_road) {
            Some(Outcome::OffRoad)
        } else if w.all_cavs_through() {
            Some(Outcome::Success)
        } else if w.t > self.horizon + 5.0
            || w.cavs
                .iter()
                .any(|c| out_of_time(c, w.t, self.setup.cfg.scenario.timeout_s))
        {
            Some(Outcome::Timeout)
        } else {
            None
        };
        self.done = outcome.is_some();
        self.observe_step(outcome, &was_through);
        &self.last
    }

    /// [`Env::step`] with each action clipped to the deployed limits
    /// (`runtime::policy::ACTION_LOW … ACTION_HIGH`; a non-finite one still brakes, as in
    /// `step`), then, while no CAV slot is active and the episode goes on (one CAV through
    /// before the next is in the RSU's frame), further steps without actions, as
    /// [`Env::reset`] does before the first. The rewards returned are summed over those steps.
    /// Per-agent interfaces (the Python module, `hil-sim env-trace`) use it so that some agent
    /// is always present until the episode ends.
    pub fn step_until_observed(&mut self, actions: &[[f32; 2]]) -> &EnvStep {
        let (lo, hi) = (runtime::policy::ACTION_LOW, runtime::policy::ACTION_HIGH);
        let clipped: Vec<[f32; 2]> = actions
            .iter()
            .map(|a| [a[0].clamp(lo[0], hi[0]), a[1].clamp(lo[1], hi[1])])
            .collect();
        self.step(&clipped);
        if self.done || self.last.active.iter().any(|&a| a) {
            return &self.last;
        }
        let mut sum = self.last.rewards.clone();
        while !self.done && !self.last.active.iter().any(|&a| a) {
            self.step(&[]);
            sum.iter_mut()
                .zip(&self.last.rewards)
                .for_each(|(s, r)| *s += r);
        }
        self.last.rewards = sum;
        &self.last
    }

    /// The last step's result (what [`Env::reset`] or [`Env::step`] returned).
    pub fn last(&self) -> &EnvStep {
        &self.last
    }

    /// Where CAV slot `n` stands now (`None` for a slot the environment does not have).
    pub fn cav_state(&self, n: usize) -> Option<CavState> {
        let w = &self.world;
        let status = w.cavs.get(n)?;
        let role = w.map.movements[status.movement].turn.role();
        let collided_with = status.id.and_then(|id| {
            let c = w.collision?;
            let other = if c.a == id {
                c.b
            } else if c.b == id {
                c.a
            } else {
                return None;
            };
            Some(Party {
                kind: w.kind_of(other).unwrap_or(AgentKind::Car),
                cav: w.cavs.iter().position(|s| s.id == Some(other)),
            })
        });
        Some(CavState {
            role,
            on_map: w.cav_vehicle(n).is_some(),
            through: status.exited_at.is_some(),
            collided_with,
            off_road: status.off_road,
            out_of_time: out_of_time(status, w.t, self.setup.cfg.scenario.timeout_s),
        })
    }

    /// Builds every active CAV's observation from a fresh BEV frame.
    fn observe(&mut self, outcome: Option<Outcome>) {
        let reports = self.link.uplink(&self.world, &self.setup.cfg);
        self.bev.frame(&self.world, &reports, &mut self.frame);
        let out = &mut self.last;
        out.obs.iter_mut().for_each(|o| *o = Observation::ZERO);
        out.active.iter_mut().for_each(|a| *a = false);
        out.rewards.iter_mut().for_each(|r| *r = 0.0);
        out.done = self.done;
        out.info = StepInfo {
            outcome,
            cav: vec![CavStepInfo::default(); self.cavs],
            t: self.world.t,
        };
        // The plant's frames are valid by construction; a failure here would be a bug, and the
        // CAV then simply gets a zero observation.
        if let Ok(valid) = obs::validate_frame(&self.frame) {
            for (k, r) in self.frame.cavs().iter().enumerate() {
                let n = r.cav_id as usize;
                if n < self.cavs
                    && obs::build(&valid, k, self.route_map.as_ref(), &mut out.obs[n]).is_ok()
                {
                    out.active[n] = true;
                }
            }
        }
        self.ask_expert();
    }

    /// Fills [`EnvStep::expert`] for the active slots (nothing with the expert off). The
    /// expert's inputs are built as the episode runner builds `rule-bev`'s: every perceived
    /// object but the CAV's own, the CAVs' ids, and the CAV's true state.
    fn ask_expert(&mut self) {
        let Some((expert, sensing)) = &mut self.expert else {
            self.last.expert.clear();
            return;
        };
        let w = &self.world;
        let out = &mut self.last;
        out.expert.clear();
        out.expert.resize(self.cavs, None);
        let sc = &mut self.expert_scratch;
        match sensing {
            ExpertSensing::Bev => {
                sc.objects.clear();
                sc.objects
                    .extend(self.frame.objects().iter().map(Perceived::from_bev));
            }
            ExpertSensing::GroundTruth => {
                crate::sensors::ground_truth(w, u32::MAX, &mut sc.objects)
            }
        }
        // The CAVs on the map and not yet through, as the runner asks it.
        sc.slots.clear();
        sc.ids.clear();
        for n in 0..self.cavs {
            if let Some(v) = w.cav_vehicle(n).filter(|_| w.cavs[n].exited_at.is_none()) {
                sc.slots.push(n);
                sc.ids.push(v.id);
            }
        }
        let asked = sc.slots.len();
        if sc.own.len() < asked {
            sc.own.resize_with(asked, Vec::new);
        }
        for (own, &id) in sc.own.iter_mut().zip(&sc.ids) {
            own.clear();
            own.extend(sc.objects.iter().filter(|o| o.id != id).copied());
        }
        let inputs: Vec<CavInput<'_>> = sc
            .slots
            .iter()
            .zip(&sc.own)
            .filter_map(|(&n, objs)| {
                let v = w.cav_vehicle(n)?;
                Some(CavInput::of_vehicle(n, v, objs, &sc.ids, true))
            })
            .collect();
        sc.cmds.clear();
        sc.cmds.resize(inputs.len(), [0.0; 2]);
        let cmds = &mut sc.cmds;
        expert.act(w.t, &w.map, &self.setup.info, &inputs, cmds);
        let (lo, hi) = (runtime::policy::ACTION_LOW, runtime::policy::ACTION_HIGH);
        for (c, cmd) in inputs.iter().zip(cmds.iter()) {
            if out.active[c.index] && cmd.iter().all(|v| v.is_finite()) {
                out.expert[c.index] = Some([
                    (cmd[0] as f32).clamp(lo[0], hi[0]),
                    (cmd[1] as f32).clamp(lo[1], hi[1]),
                ]);
            }
        }
    }

    fn observe_step(&mut self, outcome: Option<Outcome>, was_through: &[bool]) {
        self.observe(outcome);
        let w = &self.world;
        let cfg = &self.setup.cfg;
        let limit = self.setup.map.speed_limit;
        for n in 0..self.cavs {
            let Some(status) = w.cavs.get(n) else {
                continue;
            };
            let finished =
                status.exited_at.is_some() && !was_through.get(n).copied().unwrap_or(false);
            let Some(v) = w.cav_vehicle(n) else { continue };
            if !(self.last.active[n] || finished) {
                continue;
            }
            let collided = w.collision.is_some_and(|c| c.a == v.id || c.b == v.id);
            let ttc = min_ttc(w, v.id);
            let hard = w
                .vehicles
                .iter()
                .filter(|o| {
                    o.id != v.id && o.k.accel < -3.0 && crate::geom::dist(o.k.pos, v.k.pos) < 20.0
                })
                .count() as u32;
            let step = CavStepInfo {
                speed: v.k.speed,
                speed_limit: limit,
                jerk: (v.k.accel - v.prev_accel) / cfg.dt,
                ttc,
                failed_to_yield: failed_to_yield(w, v.id, cfg.reward.yield_window_s),
                hard_brakes_caused: hard,
                finished,
                collided,
                off_road: status.off_road,
                // Charged to the CAVs that ran out of their own time (or all unfinished ones
                // when the episode's horizon ends it), not to one that just arrived.
                timed_out: outcome == Some(Outcome::Timeout)
                    && status.exited_at.is_none()
                    && (w.t > self.horizon + 5.0
                        || out_of_time(status, w.t, cfg.scenario.timeout_s)),
            };
            let charged = CavStepInfo {
                timed_out: step.timed_out && self.time_limit_penalty,
                ..step
            };
            self.last.rewards[n] = reward::reward(&cfg.reward, &charged) as f32;
            self.last.info.cav[n] = step;
        }
    }
}

/// Smallest time-to-collision of vehicle `id` with any road user (discs, constant velocity).
fn min_ttc(w: &World, id: u32) -> f64 {
    let Some(v) = w.vehicles.iter().find(|v| v.id == id) else {
        return f64::INFINITY;
    };
    let (pa, va, ra) = (v.k.pos, v.velocity(), v.params.width / 2.0 + 0.2);
    let mut t = f64::INFINITY;
    for o in w.vehicles.iter().filter(|o| o.id != id) {
        if crate::geom::dist(o.k.pos, pa) < 60.0 {
            t = t.min(reward::ttc(
                pa,
                va,
                o.k.pos,
                o.velocity(),
                ra + o.params.width / 2.0 + 0.2,
            ));
        }
    }
    for p in &w.peds {
        if crate::geom::dist(p.pos, pa) < 40.0 {
            let r = ra + crate::world::PED_HALF_M + 0.2;
            t = t.min(reward::ttc(pa, va, p.pos, p.velocity(), r));
        }
    }
    t
}

/// Whether vehicle `id` is just entering a conflict zone (its centre crossed the zone's start in
/// the last step) while a road user on a movement it yields to is due there within `window` s.
fn failed_to_yield(w: &World, id: u32, window: f64) -> bool {
    let Some(v) = w.vehicles.iter().find(|v| v.id == id) else {
        return false;
    };
    let map = &w.map;
    let m = &map.movements[v.movement];
    let moved = v.k.speed * w.cfg.dt;
    map.conflicts_of(v.movement).any(|(o, span_me, span_o, _)| {
        m.yields_to.contains(&o)
            && v.s >= span_me[0]
            && v.s - moved < span_me[0]
            && w.vehicles.iter().any(|f| {
                f.movement == o
                    && f.id != id
                    && f.s <= span_o[1]
                    && (f.s >= span_o[0] || (span_o[0] - f.s) / f.k.speed.max(0.1) < window)
                    && !matches!(f.driver, Driver::Cav(_))
            })
    })
}

/// One step as a JSON object, bit-exact: `t`, `active`, `done`, `outcome` (its name, or null),
/// and `obs` (every slot's observation, slot-major) and `rewards` as little-endian f32 hex.
/// `hil-sim env-trace` prints these; the Python binding's parity test reads them.
pub fn trace_line(step: &EnvStep) -> serde_json::Value {
    fn hex(values: impl Iterator<Item = f32>) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        for v in values {
            for b in v.to_le_bytes() {
                let _ = write!(s, "{b:02x}");
            }
        }
        s
    }
    serde_json::json!({
        "t": step.info.t,
        "active": step.active,
        "done": step.done,
        "outcome": step.info.outcome.map(Outcome::name),
        "obs": hex(step.obs.iter().flat_map(|o| o.values.iter().copied())),
        "rewards": hex(step.rewards.iter().copied()),
    })
}

/// Several environments stepped together, with their outputs side by side.
#[derive(Clone, Debug)]
pub struct VecEnv {
    envs: Vec<Env>,
}

/// The outputs of all environments of a [`VecEnv`], environment-major (env `e`'s CAV slot `n`
/// at index `e · cavs + n`).
#[derive(Clone, Debug, PartialEq)]
pub struct VecStep {
    /// Observations.
    pub obs: Vec<Observation>,
    /// Active masks.
    pub active: Vec<bool>,
    /// Rewards.
    pub rewards: Vec<f32>,
    /// Per environment: done.
    pub dones: Vec<bool>,
    /// Per environment: details.
    pub infos: Vec<StepInfo>,
}

impl VecEnv {
    /// `n` environments on `setup`, each with `cavs` CAV slots.
    pub fn new(setup: &Setup, n: usize, cavs: usize) -> Result<VecEnv, EnvError> {
        if n == 0 {
            return Err(EnvError::NoEnvs);
        }
        let first = Env::new(setup, cavs)?;
        Ok(VecEnv {
            envs: vec![first; n],
        })
    }

    /// Environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether there are none (never, by construction).
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// CAV slots per environment.
    pub fn cavs(&self) -> usize {
        self.envs.first().map_or(0, Env::cavs)
    }

    /// The environments.
    pub fn envs(&self) -> &[Env] {
        &self.envs
    }

    /// Resets environment `e` with `seeds[e]` (environments without a seed keep their state).
    pub fn reset(&mut self, seeds: &[u64]) -> VecStep {
        for (env, &seed) in self.envs.iter_mut().zip(seeds) {
            env.reset(seed);
        }
        self.gather()
    }

    /// Resets only environment `e` (for auto-reset after `done`).
    pub fn reset_one(&mut self, e: usize, seed: u64) {
        if let Some(env) = self.envs.get_mut(e) {
            env.reset(seed);
        }
    }

    /// Steps every environment with its slice of `actions` (environment-major).
    pub fn step(&mut self, actions: &[[f32; 2]]) -> VecStep {
        let k = self.cavs();
        for (e, env) in self.envs.iter_mut().enumerate() {
            let lo = (e * k).min(actions.len());
            let hi = ((e + 1) * k).min(actions.len());
            env.step(&actions[lo..hi]);
        }
        self.gather()
    }

    fn gather(&self) -> VecStep {
        let mut out = VecStep {
            obs: Vec::with_capacity(self.envs.len() * self.cavs()),
            active: Vec::new(),
            rewards: Vec::new(),
            dones: Vec::new(),
            infos: Vec::new(),
        };
        for env in &self.envs {
            out.obs.extend_from_slice(&env.last.obs);
            out.active.extend_from_slice(&env.last.active);
            out.rewards.extend_from_slice(&env.last.rewards);
            out.dones.push(env.last.done);
            out.infos.push(env.last.info.clone());
        }
        out
    }
}
