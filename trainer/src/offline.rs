//! The offline stage end to end (issue 5): recordings → scenes → per-role transitions → CQL + BC
//! ([`crate::cql`]) → weight files, with the training log and the "policy reward vs dataset
//! behaviour" measurement.
//!
//! # Data
//!
//! Every recording in the data directory is read ([`crate::ind`]), resampled to 10 Hz and turned
//! into BEV frames; every vehicle that drives through the junction is a [`Scene`]. A scene of
//! `n` steps gives `n` transitions `(o_k, â_k, r_k, o_{k+1}, d_k)`: observations from the
//! runtime's builder, the estimated action normalised to `[−1, 1]²`, the reward of the step
//! ([`scenes::human_drive`], hil_sim's reward function), and `d = 1` on the last one.
//!
//! Training scenes also give copies that are not in the recordings, each scored among the
//! recorded traffic ([`scenes::human_drive`]) and kept only if it gets through:
//! `data.perturbations` perturbed copies ([`scenes::perturbed`]: displaced sideways, turned,
//! ahead or behind, and blended back) and `data.restarts` restart copies ([`scenes::restart`]:
//! standing still where the driver was moving, then setting off).
//!
//! **Observations as deployed** (issue 23). Every observation is what the deployed RSU would
//! build for the scene's vehicle as a CAV ([`scenes::ObsModel`]): by default its steering angle
//! is the V2I self-report, one uplink latency old (`data.steering`, `data.report_latency_ms`),
//! and its frame has been through hil_sim's BEV sensor model (`data.bev`). The test
//! `trainer/tests/obs_parity.rs` holds this to the plant's deployed observations, element by
//! element within 1e-6, with the sensor's noise and misses and V2I loss off on both sides and
//! the recording in memory (inD's files resample 10 → 25 → 10 Hz, which alone moves elements by
//! up to 7e-3), and checks separately that the offline frames carry the plant's sensor noise.
//!
//! **Validation split.** With two or more recordings, the last `⌈val_fraction · n⌉` of them (by
//! id) are held out whole; with one recording, the scenes that start last (the final
//! `val_fraction` of them) are. Validation transitions give the logged validation metrics;
//! validation scenes give `reward_vs_dataset_pct`.
//!
//! # `reward_vs_dataset_pct`
//!
//! Per role, over the held-out scenes whose recorded drive gets through: the policy — the
//! exported weight file run by the runtime's own forward pass ([`runtime::policy::Policy`]) —
//! drives the scene's vehicle in a log-replay ([`scenes::replay`]), and its return (the
//! undiscounted sum of rewards) is compared with the recorded driver's return in the same scene
//! scored by the same code: `100 · Σ policy return / Σ recorded return`. The 95 % interval is a
//! paired percentile bootstrap over scenes (2,000 resamples, seeded). Both returns count every
//! term of the reward except "failed to yield" (a recording has no right-of-way; see
//! [`crate::scenes`]).

use std::path::Path;
use std::time::Instant;

use ndarray::{Array1, Array2};
use runtime::geometry::RouteMap;
use runtime::obs::{Observation, OBS_DIM};
use runtime::policy::{Action, Architecture, Policy};
use runtime::rng::Rng;
use runtime::wire::BevFrame;
use serde::Serialize;
use weights::{Role, WeightFile};

use hil_sim::config::BevConfig;
use hil_sim::reward::RewardWeights;

use crate::cql::{Actor, Batch, Cql, CqlConfig, Losses};
use crate::frames;
use crate::ind;
use crate::scenes::{self, ObsModel, ReplayOutcome, Scene, Skipped};
use crate::transitions::{ActionLimits, ActionPhase, SteeringPhase};

/// The step of the offline data, s (the RSU's 10 Hz).
pub const DT: f64 = 0.1;
/// Bootstrap resamples for the interval of `reward_vs_dataset_pct`.
pub const BOOTSTRAP: usize = 2000;
/// Validation transitions used for each logged validation metric (the first ones).
pub const VAL_SAMPLE: usize = 4096;

/// Why the offline stage could not run.
#[derive(Debug, thiserror::Error)]
pub enum OfflineError {
    /// The data directory could not be listed.
    #[error("cannot list {dir}: {source}")]
    List {
        /// The directory.
        dir: String,
        /// What the OS said.
        source: std::io::Error,
    },
    /// No recording in the directory.
    #[error("no inD recordings (NN_tracks.csv with its two meta files) in {0}")]
    NoRecordings(String),
    /// A recording could not be read.
    #[error(transparent)]
    Read(#[from] ind::IndError),
    /// A role has no training transitions.
    #[error(
        "no {role} transitions to train on ({train} train, {val} validation): record more \
         minutes of traffic"
    )]
    NoTransitions {
        /// The role.
        role: Role,
        /// Training transitions.
        train: usize,
        /// Validation transitions.
        val: usize,
    },
    /// The configuration was refused.
    #[error(transparent)]
    Config(#[from] crate::cql::ConfigError),
    /// A weight file could not be written.
    #[error("weight file for {role}: {error}")]
    Export {
        /// The role.
        role: Role,
        /// Why.
        error: weights::WeightsError,
    },
}

/// How the offline data is assembled.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Share held out for validation (whole recordings when there are several, module docs).
    pub val_fraction: f64,
    /// Perturbed copies of every training scene ([`scenes::perturbed`]); 0 turns them off.
    pub perturbations: usize,
    /// Largest sideways displacement of a copy, m (uniform in ±).
    pub lateral_m: f64,
    /// Largest heading error of a copy, rad (uniform in ±).
    pub heading_rad: f64,
    /// Distance over which a copy blends back onto the recorded path, m.
    pub blend_m: f64,
    /// Largest displacement of a copy along the path, m (uniform in ±).
    pub along_m: f64,
    /// Time over which that displacement blends back, s.
    pub blend_s: f64,
    /// Largest speed offset of a copy at its start, m/s (uniform in ±). The CAVs enter at
    /// 7–11 m/s where the recorded drivers cruise at 12–16 m/s unless they are braking for
    /// something, so a clone without these copies brakes a CAV on an empty approach. Session 12
    /// (8 hours of recordings, seed 1, 1 / 2 / 3 CAVs on cross4, seeds 20,001–21,000, filter
    /// on): 13.0 / 32.6 / 52.9 % failures with 0, 8.1 / 22.6 / 41.6 % with ±3, 4.4 / 17.6 /
    /// 38.5 % with ±5 (the default) and 6.3 / 19.3 / 36.0 % with ±6. Session 7 had found ±3
    /// worse, on 30 minutes of recordings and before the averaged actor and balanced cloning.
    pub speed_mps: f64,
    /// Time over which the speed offset blends back, s. Longer is worse: 10 s with ±5 m/s
    /// failed 14.7 / 35.5 / 57.2 % on the seeds above.
    pub speed_blend_s: f64,
    /// Restart copies of every training scene: each starts standing still at a random step
    /// where the recorded driver was moving (at least [`RESTART_MIN_SPEED_MPS`]) with its wheels
    /// nearly straight (below [`RESTART_MAX_STEER_RAD`]: at a standstill the wheels' angle is
    /// not estimable, and is taken as 0) and sets off, following the recording a little later
    /// ([`scenes::restart`]). Recordings show drivers standing only where something holds them
    /// (a queue, a gap); a clone that has braked to a stop elsewhere has never seen anyone set
    /// off from there, and stays. 0 turns them off, the default: with 2, on the same 8 hours of
    /// recordings and seeds 1 and 2, the turning actors left the road far more (1 CAV, cross4,
    /// 1,000 seeds: 27.6 and 33.5 % failures with 109 and 185 off the road, against 27.2 and
    /// 16.7 % with 74 and 28 without them; docs/EXPERIMENTS.md, sessions 9–12).
    pub restarts: usize,
    /// Which steering angle an observation carries (issue 23): `"report"`, the default, what
    /// the deployed RSU holds — the CAV's V2I self-report, `report_latency_ms` old, the angle
    /// of the state that many steps back, solved exactly from the plant's bicycle; or `"next"`,
    /// the offline stage before issue 23 — the angle estimated from the heading change to the
    /// next step, which is the next state's (two steps fresher than the deployed report at 50
    /// ms). The actions are estimated the same way with either. The effect on a trained policy
    /// has not been measured yet.
    pub steering: SteeringPhase,
    /// Which recorded step a transition's action label comes from (issue 23): `"applied"`, the
    /// default, the driver's action in the step that the deployed command from that
    /// observation acts in (one 50 ms downlink step later: the acceleration label moves one
    /// step on; the steering-rate label already was that step's); or `"same"`, the offline
    /// stage before issue 23, whose acceleration label was one step earlier than its
    /// steering-rate label.
    pub action_phase: ActionPhase,
    /// Uplink latency of the self-report, ms, rounded up to whole steps as hil_sim's V2I
    /// channel does (its `v2i.uplink_latency_ms`; default 50, one step). Message loss (hil_sim's
    /// `v2i.loss`) is not modelled offline.
    pub report_latency_ms: f64,
    /// The RSU's BEV sensor model every observation's frame goes through (issue 23;
    /// [`frames::sense`], which calls hil_sim's own): parameters as hil_sim's `bev` config —
    /// range, detection probability, noise — with draws seeded by the run's seed. Default:
    /// hil_sim's defaults except `false_positives_per_frame`, which must be 0 (false
    /// detections are not modelled offline). `null`: the recorded frames as they are, every
    /// road user exact (the offline stage before issue 23). The effect on a trained policy has
    /// not been measured yet.
    pub bev: Option<BevConfig>,
}

/// Least recorded speed at the step a restart copy starts from, m/s.
pub const RESTART_MIN_SPEED_MPS: f64 = 3.0;
/// Largest estimated steering angle at the step a restart copy starts from, rad.
pub const RESTART_MAX_STEER_RAD: f64 = 0.05;

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            val_fraction: 0.2,
            perturbations: 4,
            lateral_m: 1.0,
            heading_rad: 0.15,
            blend_m: 20.0,
            along_m: 3.0,
            blend_s: 3.0,
            speed_mps: 5.0,
            speed_blend_s: 6.0,
            restarts: 0,
            steering: SteeringPhase::Report,
            action_phase: ActionPhase::Applied,
            report_latency_ms: 50.0,
            bev: Some(BevConfig {
                false_positives_per_frame: 0.0,
                ..BevConfig::default()
            }),
        }
    }
}

impl DataConfig {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), crate::cql::ConfigError> {
        let bad = |field, rule| Err(crate::cql::ConfigError { field, rule });
        if !(self.val_fraction.is_finite() && self.val_fraction > 0.0 && self.val_fraction < 1.0) {
            return bad("data.val_fraction", "must be in (0, 1)");
        }
        if self.perturbations > 16 {
            return bad("data.perturbations", "must be 0 to 16");
        }
        if self.restarts > 16 {
            return bad("data.restarts", "must be 0 to 16");
        }
        if !(self.lateral_m.is_finite() && (0.0..=3.0).contains(&self.lateral_m)) {
            return bad(
                "data.lateral_m",
                "must be in [0, 3] (beyond is off the road)",
            );
        }
        if !(self.heading_rad.is_finite() && (0.0..=0.5).contains(&self.heading_rad)) {
            return bad("data.heading_rad", "must be in [0, 0.5]");
        }
        if !(self.blend_m.is_finite() && self.blend_m >= 2.0 && self.blend_m <= 100.0) {
            return bad("data.blend_m", "must be in [2, 100]");
        }
        if !(self.along_m.is_finite() && (0.0..=10.0).contains(&self.along_m)) {
            return bad("data.along_m", "must be in [0, 10]");
        }
        if !(self.blend_s.is_finite() && self.blend_s >= 0.5 && self.blend_s <= 20.0) {
            return bad("data.blend_s", "must be in [0.5, 20]");
        }
        if !(self.speed_mps.is_finite() && (0.0..=6.0).contains(&self.speed_mps)) {
            return bad("data.speed_mps", "must be in [0, 6]");
        }
        if !(self.speed_blend_s.is_finite() && (1.0..=20.0).contains(&self.speed_blend_s)) {
            return bad("data.speed_blend_s", "must be in [1, 20]");
        }
        if !(self.report_latency_ms.is_finite() && (0.0..=1000.0).contains(&self.report_latency_ms))
        {
            return bad("data.report_latency_ms", "must be in [0, 1000]");
        }
        if let Some(b) = &self.bev {
            let non_negative = |x: f64| x.is_finite() && x >= 0.0;
            if !(b.range_m.is_finite() && b.range_m > 0.0) {
                return bad("data.bev.range_m", "must be positive");
            }
            if !(0.0..=1.0).contains(&b.detection_prob) {
                return bad("data.bev.detection_prob", "must be in [0, 1]");
            }
            if !non_negative(b.pos_noise_m) {
                return bad("data.bev.pos_noise_m", "must be finite and at least 0");
            }
            if !non_negative(b.heading_noise_rad) {
                return bad(
                    "data.bev.heading_noise_rad",
                    "must be finite and at least 0",
                );
            }
            if !non_negative(b.vel_noise_mps) {
                return bad("data.bev.vel_noise_mps", "must be finite and at least 0");
            }
            if b.false_positives_per_frame != 0.0 {
                return bad(
                    "data.bev.false_positives_per_frame",
                    "must be 0 (false detections are not modelled offline)",
                );
            }
        }
        Ok(())
    }

    /// How the scenes' observations are made ([`scenes::ObsModel`]) on a junction centred at
    /// `centre`, the BEV's draws seeded from `seed`.
    pub fn obs_model(&self, centre: [f64; 2], seed: u64) -> ObsModel {
        ObsModel {
            steering: self.steering,
            action_phase: self.action_phase,
            report_delay: hil_sim::v2i::latency_steps(self.report_latency_ms / 1e3, DT) as usize,
            bev: self.bev.clone(),
            centre,
            seed: hil_sim::episode::sub_seed(seed, 0xbe5e),
        }
    }
}

/// Transitions of one role, flat.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RoleData {
    /// Observations, `OBS_DIM` per transition.
    pub obs: Vec<f32>,
    /// Normalised actions, 2 per transition.
    pub act: Vec<f32>,
    /// Rewards.
    pub rew: Vec<f32>,
    /// Next observations.
    pub next: Vec<f32>,
    /// 1 on a scene's last transition.
    pub done: Vec<f32>,
}

impl RoleData {
    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.rew.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.rew.is_empty()
    }

    fn push(&mut self, o: &Observation, a: [f32; 2], r: f32, next: &Observation, done: bool) {
        self.obs.extend_from_slice(&o.values);
        self.act.extend_from_slice(&a);
        self.rew.push(r);
        self.next.extend_from_slice(&next.values);
        self.done.push(if done { 1.0 } else { 0.0 });
    }

    /// The transitions at `rows`.
    pub fn batch(&self, rows: &[usize]) -> Batch {
        let n = rows.len();
        let obs = Array2::from_shape_fn((n, OBS_DIM), |(i, j)| self.obs[rows[i] * OBS_DIM + j]);
        let next = Array2::from_shape_fn((n, OBS_DIM), |(i, j)| self.next[rows[i] * OBS_DIM + j]);
        let act = Array2::from_shape_fn((n, 2), |(i, j)| self.act[rows[i] * 2 + j]);
        Batch {
            obs,
            act,
            rew: Array1::from_shape_fn(n, |i| self.rew[rows[i]]),
            next,
            done: Array1::from_shape_fn(n, |i| self.done[rows[i]]),
        }
    }

    /// The observation of transition `i`.
    pub fn observation(&self, i: usize) -> Observation {
        let mut o = Observation::ZERO;
        o.values
            .copy_from_slice(&self.obs[i * OBS_DIM..(i + 1) * OBS_DIM]);
        o
    }
}

/// One recording's frames, kept for replaying its scenes.
#[derive(Clone, Debug)]
pub struct RecordingFrames {
    /// Its id.
    pub id: u32,
    /// Its frames at [`DT`].
    pub frames: Vec<BevFrame>,
    /// Its speed limit, m/s.
    pub speed_limit: f64,
}

/// Everything the offline stage trains and validates on.
#[derive(Clone, Debug)]
pub struct OfflineData {
    /// The recordings' frames.
    pub recordings: Vec<RecordingFrames>,
    /// Training transitions per role (`Role as usize`).
    pub train: [RoleData; 3],
    /// Validation transitions per role.
    pub val: [RoleData; 3],
    /// Held-out scenes: (index into `recordings`, scene).
    pub val_scenes: Vec<(usize, Scene)>,
    /// Scenes used for training.
    pub train_scenes: usize,
    /// Perturbed copies of them added to the training data.
    pub perturbed_scenes: usize,
    /// Restart copies of them (`DataConfig::restarts`) added to the training data.
    pub restart_scenes: usize,
    /// Tracks that gave no scene, and why.
    pub skipped: Skipped,
    /// How the split was made: `"recordings"` or `"scenes"`.
    pub split: &'static str,
    /// Seconds of recording read.
    pub recorded_s: f64,
}

fn normalise(a: [f64; 2], l: &ActionLimits) -> [f32; 2] {
    let mut out = [0.0f32; 2];
    for i in 0..2 {
        out[i] = (2.0 * (a[i] - l.low[i]) / (l.high[i] - l.low[i]) - 1.0).clamp(-1.0, 1.0) as f32;
    }
    out
}

fn push_scene(
    out: &mut RoleData,
    scene: &Scene,
    frames: &[BevFrame],
    map: &RouteMap,
    rewards: &[f64],
) {
    let limits = ActionLimits::default();
    let at = |k: usize| scene.observe(frames.get(scene.first + k)?, scene.states.get(k)?, &[], map);
    for (k, &r) in rewards.iter().enumerate() {
        let Some(o) = at(k) else { continue };
        let last = k + 1 == rewards.len();
        let next = at(k + 1).unwrap_or(Observation::ZERO);
        out.push(
            &o,
            normalise(scene.actions[k], &limits),
            r as f32,
            &next,
            last,
        );
    }
}

/// Reads every recording in `dir` and builds the per-role transitions and the held-out scenes
/// (module docs), on junction `map` (id `map_id`, centre `centre`); `seed` draws the
/// perturbed and the restart copies.
pub fn load(
    dir: &Path,
    map: &RouteMap,
    map_id: u32,
    centre: [f64; 2],
    weights: &RewardWeights,
    cfg: &DataConfig,
    seed: u64,
) -> Result<OfflineData, OfflineError> {
    cfg.validate()?;
    let val_fraction = cfg.val_fraction;
    let mut rng = Rng::new(seed ^ 0xda7a);
    let model = cfg.obs_model(centre, seed);
    let ids = ind::recording_ids(dir).map_err(|source| OfflineError::List {
        dir: dir.display().to_string(),
        source,
    })?;
    if ids.is_empty() {
        return Err(OfflineError::NoRecordings(dir.display().to_string()));
    }
    let n_val_recs = if ids.len() >= 2 {
        ((ids.len() as f64 * val_fraction).ceil() as usize).clamp(1, ids.len() - 1)
    } else {
        0
    };
    let mut data = OfflineData {
        recordings: Vec::new(),
        train: Default::default(),
        val: Default::default(),
        val_scenes: Vec::new(),
        train_scenes: 0,
        perturbed_scenes: 0,
        restart_scenes: 0,
        skipped: Skipped::default(),
        split: if n_val_recs > 0 {
            "recordings"
        } else {
            "scenes"
        },
        recorded_s: 0.0,
    };
    for (r, &id) in ids.iter().enumerate() {
        let rec = ind::read_recording(dir, id)?;
        data.recorded_s += rec.meta.duration;
        let frames = frames::bev_frames(&rec, DT, map_id, centre);
        let (mut list, skipped) = scenes::scenes_of(&rec, &frames, map, DT, &model);
        data.skipped.add(&skipped);
        list.sort_by_key(|s| (s.first, s.track_id));
        let held_out_from = if n_val_recs > 0 {
            if r >= ids.len() - n_val_recs {
                0
            } else {
                list.len()
            }
        } else {
            list.len() - (list.len() as f64 * val_fraction).ceil() as usize
        };
        for (i, scene) in list.into_iter().enumerate() {
            let (drive, rewards) =
                scenes::human_drive(&scene, &frames, map, weights, rec.meta.speed_limit, DT);
            let role = scene.role as usize;
            if i >= held_out_from {
                push_scene(&mut data.val[role], &scene, &frames, map, &rewards);
                if drive.outcome == ReplayOutcome::Through {
                    data.val_scenes.push((data.recordings.len(), scene));
                }
            } else {
                push_scene(&mut data.train[role], &scene, &frames, map, &rewards);
                data.train_scenes += 1;
                // A copy goes into the training data if it gets through: one pushed into
                // another road user, or off the road, is no lesson.
                let train = &mut data.train[role];
                let mut keep = |p: &Scene| {
                    let (drive, r) =
                        scenes::human_drive(p, &frames, map, weights, rec.meta.speed_limit, DT);
                    let through = drive.outcome == ReplayOutcome::Through;
                    if through {
                        push_scene(train, p, &frames, map, &r);
                    }
                    through
                };
                for _ in 0..cfg.perturbations {
                    let k0 = rng.below(scene.states.len() as u64) as usize;
                    let how = scenes::Perturbation {
                        lateral_m: rng.range(-cfg.lateral_m, cfg.lateral_m),
                        heading_rad: rng.range(-cfg.heading_rad, cfg.heading_rad),
                        along_m: rng.range(-cfg.along_m, cfg.along_m),
                        blend_m: cfg.blend_m,
                        blend_s: cfg.blend_s,
                        speed_mps: rng.range(-cfg.speed_mps, cfg.speed_mps),
                        speed_blend_s: cfg.speed_blend_s,
                    };
                    if let Some(p) = scenes::perturbed(&scene, k0, &how, DT) {
                        data.perturbed_scenes += usize::from(keep(&p));
                    }
                }
                let moving: Vec<usize> = (0..scene.states.len())
                    .filter(|&k| {
                        let st = &scene.states[k];
                        st.speed >= RESTART_MIN_SPEED_MPS && st.steer.abs() < RESTART_MAX_STEER_RAD
                    })
                    .collect();
                for _ in 0..cfg.restarts {
                    if moving.is_empty() {
                        break;
                    }
                    let k0 = moving[rng.below(moving.len() as u64) as usize];
                    if let Some(p) = scenes::restart(&scene, k0, DT) {
                        data.restart_scenes += usize::from(keep(&p));
                    }
                }
            }
        }
        data.recordings.push(RecordingFrames {
            id,
            frames,
            speed_limit: rec.meta.speed_limit,
        });
    }
    for role in Role::ALL {
        let (t, v) = (&data.train[role as usize], &data.val[role as usize]);
        if t.is_empty() {
            return Err(OfflineError::NoTransitions {
                role,
                train: t.len(),
                val: v.len(),
            });
        }
    }
    Ok(data)
}

/// One row of a role's training log.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct LogRow {
    /// Gradient steps done.
    pub step: usize,
    /// The losses of the last step.
    #[serde(flatten)]
    pub losses: Losses,
    /// Validation: `mean ‖π(o) − â‖²` on held-out transitions (normalised units).
    pub val_action_mse: f64,
    /// Validation: mean absolute acceleration error, m/s².
    pub val_accel_mae: f64,
}

/// The CSV header of a training log.
pub const LOG_COLUMNS: &str =
    "step,q1_loss,q2_loss,cql,bc,actor_loss,q_mean,val_action_mse,val_accel_mae";

impl LogRow {
    /// The row as CSV (the columns of [`LOG_COLUMNS`]).
    pub fn csv(&self) -> String {
        let l = &self.losses;
        format!(
            "{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}",
            self.step,
            l.q1_loss,
            l.q2_loss,
            l.cql,
            l.bc,
            l.actor_loss,
            l.q_mean,
            self.val_action_mse,
            self.val_accel_mae
        )
    }
}

fn validate(actor: &Actor<f32>, val: &RoleData, train: &RoleData) -> (f64, f64) {
    let data = if val.is_empty() { train } else { val };
    let rows: Vec<usize> = (0..data.len().min(VAL_SAMPLE)).collect();
    let b = data.batch(&rows);
    let a = actor.act(b.obs.clone());
    let l = ActionLimits::default();
    let span = (l.high[0] - l.low[0]) / 2.0;
    let n = rows.len().max(1) as f64;
    let mut mse = 0.0;
    let mut mae = 0.0;
    for i in 0..rows.len() {
        for j in 0..2 {
            let d = f64::from(a[[i, j]] - b.act[[i, j]]);
            mse += d * d;
        }
        mae += f64::from(a[[i, 0]] - b.act[[i, 0]]).abs() * span;
    }
    (mse / n, mae / n)
}

/// Variance of each normalised action dimension over `data`.
pub fn action_variance(data: &RoleData) -> [f64; 2] {
    let n = data.len().max(1) as f64;
    let mut out = [0.0; 2];
    for (j, v) in out.iter_mut().enumerate() {
        let xs = data.act.iter().skip(j).step_by(2).map(|&x| f64::from(x));
        let mean = xs.clone().sum::<f64>() / n;
        *v = xs.map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
    }
    out
}

/// A seed for one role from the run's seed.
pub fn role_seed(seed: u64, role: Role) -> u64 {
    runtime::rng::Rng::new(seed ^ (0x0ff1_1e00 + role as u64)).next_u64()
}

/// Trains one role for `cfg.steps` steps; `progress(step, losses, learner)` is called after
/// every step. Returns the learner and its log (a row every `log_every` steps and after the
/// last; the validation scores the actor [`Cql::exported`] would export).
pub fn train_role(
    role: Role,
    data: &OfflineData,
    cfg: &CqlConfig,
    seed: u64,
    mut progress: impl FnMut(usize, &Losses, &Cql),
) -> (Cql, Vec<LogRow>) {
    let train = &data.train[role as usize];
    let val = &data.val[role as usize];
    let mut learner = Cql::new(cfg.clone(), OBS_DIM, role_seed(seed, role));
    learner.balance(action_variance(train));
    let mut log = Vec::new();
    let mut rows = vec![0usize; cfg.batch];
    for _ in 0..cfg.bc_pretrain {
        let n = train.len() as u64;
        for r in rows.iter_mut() {
            *r = learner.rng().below(n) as usize;
        }
        learner.clone_step(&train.batch(&rows));
    }
    for step in 1..=cfg.steps {
        let n = train.len() as u64;
        for r in rows.iter_mut() {
            *r = learner.rng().below(n) as usize;
        }
        let b = train.batch(&rows);
        let losses = learner.update(&b);
        progress(step, &losses, &learner);
        if step % cfg.log_every == 0 || step == cfg.steps {
            let (val_action_mse, val_accel_mae) = validate(learner.exported(), val, train);
            log.push(LogRow {
                step,
                losses,
                val_action_mse,
                val_accel_mae,
            });
        }
    }
    (learner, log)
}

/// The actor as a weight file for `role`: the deployed layout without the attention branch.
/// The parameter buffer is already in the file's order (trunk layers, then head; `W`
/// row-major, then `b`), so this is a copy.
pub fn export(actor: &Actor<f32>, role: Role, hidden: &[usize]) -> WeightFile {
    let l = ActionLimits::default();
    let arch = Architecture {
        hidden: hidden.iter().map(|&w| w as u32).collect(),
        d_model: 0,
        heads: 0,
        action_low: [l.low[0] as f32, l.low[1] as f32],
        action_high: [l.high[0] as f32, l.high[1] as f32],
    };
    crate::mappo::weight_file(&actor.params.data, role, &arch)
}

/// The trainer's own forward pass in physical units (`[m/s², rad/s]`), for the parity test.
pub fn actor_actions(actor: &Actor<f32>, obs: &[Observation]) -> Vec<[f32; 2]> {
    let o = Array2::from_shape_fn((obs.len(), OBS_DIM), |(i, j)| obs[i].values[j]);
    let a = actor.act(o);
    (0..obs.len())
        .map(|i| crate::mappo::to_limits([a[[i, 0]], a[[i, 1]]]))
        .collect()
}

/// `reward_vs_dataset_pct` of one role and what it comes from (module docs).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct RewardVsDataset {
    /// Held-out scenes replayed.
    pub scenes: usize,
    /// `100 · Σ policy / Σ recorded`, `None` without scenes or with a recorded sum ≤ 0.
    pub pct: Option<f64>,
    /// Its 95 % paired-bootstrap interval.
    pub ci95: Option<[f64; 2]>,
    /// Mean return of the recorded drivers.
    pub recorded_mean_return: f64,
    /// Mean return of the policy.
    pub policy_mean_return: f64,
    /// Policy drives that got through.
    pub through: usize,
    /// … that collided (at fault).
    pub collisions: usize,
    /// … that left the road.
    pub off_road: usize,
    /// … that timed out.
    pub timeouts: usize,
    /// Replayed vehicles that ran into the policy's car from behind.
    pub rear_ended: u32,
    /// Mean steps the recorded drivers took, and the policy's drives that got through.
    pub recorded_mean_steps: f64,
    /// Mean steps of the policy's drives that got through.
    pub policy_mean_steps: f64,
    /// Steps where the runtime refused to run the policy (the CAV then brakes at 2.5 m/s²).
    pub policy_errors: usize,
}

fn ratio_ci(pairs: &[(f64, f64)], seed: u64) -> (Option<f64>, Option<[f64; 2]>) {
    let ratio = |idx: &mut dyn Iterator<Item = usize>| {
        let (mut p, mut h) = (0.0, 0.0);
        for i in idx {
            p += pairs[i].0;
            h += pairs[i].1;
        }
        (h > 0.0).then(|| 100.0 * p / h)
    };
    let Some(point) = ratio(&mut (0..pairs.len())) else {
        return (None, None);
    };
    let mut rng = Rng::new(seed);
    let n = pairs.len() as u64;
    let mut boots: Vec<f64> = (0..BOOTSTRAP)
        .filter_map(|_| ratio(&mut (0..pairs.len()).map(|_| rng.below(n) as usize)))
        .collect();
    boots.sort_by(f64::total_cmp);
    if boots.is_empty() {
        return (Some(point), None);
    }
    let q = |p: f64| boots[((boots.len() - 1) as f64 * p).round() as usize];
    (Some(point), Some([q(0.025), q(0.975)]))
}

/// Replays every held-out scene of `role` with `policy` (the runtime's forward pass on an
/// exported file) against its recorded driver (module docs).
pub fn reward_vs_dataset(
    data: &OfflineData,
    map: &RouteMap,
    weights: &RewardWeights,
    role: Role,
    policy: &mut Policy,
    seed: u64,
) -> RewardVsDataset {
    let mut out = RewardVsDataset::default();
    let mut pairs = Vec::new();
    let mut through_steps = 0usize;
    let mut recorded_steps = 0usize;
    for (r, scene) in data.val_scenes.iter().filter(|(_, s)| s.role == role) {
        let rec = &data.recordings[*r];
        let (human, _) = scenes::human_drive(scene, &rec.frames, map, weights, rec.speed_limit, DT);
        let mut errors = 0;
        let drive = scenes::replay(scene, &rec.frames, map, weights, rec.speed_limit, DT, |o| {
            let mut a = [Action::default()];
            match policy.forward(std::slice::from_ref(o), &mut a) {
                Ok(()) => [f64::from(a[0].accel), f64::from(a[0].steer_rate)],
                Err(_) => {
                    errors += 1;
                    [-2.5, 0.0]
                }
            }
        });
        out.policy_errors += errors;
        out.scenes += 1;
        out.rear_ended += drive.rear_ended;
        recorded_steps += human.steps;
        match drive.outcome {
            ReplayOutcome::Through => {
                out.through += 1;
                through_steps += drive.steps;
            }
            ReplayOutcome::Collision => out.collisions += 1,
            ReplayOutcome::OffRoad => out.off_road += 1,
            ReplayOutcome::Timeout => out.timeouts += 1,
        }
        pairs.push((drive.ret, human.ret));
    }
    if out.scenes > 0 {
        let n = out.scenes as f64;
        out.recorded_mean_return = pairs.iter().map(|p| p.1).sum::<f64>() / n;
        out.policy_mean_return = pairs.iter().map(|p| p.0).sum::<f64>() / n;
        out.recorded_mean_steps = recorded_steps as f64 / n;
        out.policy_mean_steps = through_steps as f64 / out.through.max(1) as f64;
    }
    (out.pct, out.ci95) = ratio_ci(&pairs, seed);
    out
}

/// Wall-clock seconds since `t`.
pub fn seconds_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64()
}
