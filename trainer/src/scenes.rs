//! Scenes: one recorded vehicle's pass through the junction, as the ego, with everything the
//! offline stage needs from it — its states at 10 Hz, its estimated actions, its observations
//! (the runtime's builder), and the reward of every step (hil_sim's reward function) — and a
//! log-replay in which a policy drives that vehicle instead (the "policy reward vs dataset
//! behaviour" measurement, issue 5).
//!
//! # A scene
//!
//! A vehicle track is a scene when its role follows from its path ([`crate::frames::role_of`]),
//! it matches one route of the junction ([`crate::transitions::match_route`]) and it gets
//! through: its rear passes the route's junction exit (`s − length/2 ≥ s_exit`, the plant's
//! rule for a CAV being through) before the recording ends. Step 0 is the first 10 Hz step at
//! which the runtime's builder accepts its observation; the last step is the first one past the
//! exit. Tracks cut off by the recording's end are not scenes (no honest end to their return).
//!
//! # The reward of a step
//!
//! [`step_info`] fills hil_sim's [`CavStepInfo`] from two consecutive frames and the ego's new
//! state, and [`hil_sim::reward::reward`] turns it into the reward, exactly as the plant's RL
//! interface does, term by term:
//!
//! - speed and jerk from the ego's state (jerk from consecutive accelerations);
//! - TTC to every other road user in the frame (discs of half-width + 0.2 m, vehicles within
//!   60 m, pedestrians and cyclists within 40 m, constant velocity — hil_sim's rule);
//! - hard brakes caused: other vehicles within 20 m whose speed fell by more than 3 m/s² × dt
//!   since the previous frame;
//! - collision: the ego's box overlaps another road user's (oriented boxes);
//! - off the road: more than `off_road_m` (3 m, hil_sim's default) from the route's centre line;
//! - finished: the step the ego gets through;
//! - **failed to yield is always false**: a recording carries no right-of-way, so this term is
//!   zero for the recorded driver and for the policy alike.
//!
//! # Log-replay ([`replay`])
//!
//! The policy drives the ego from its recorded initial state (position, heading, speed,
//! steering) on hil_sim's kinematic bicycle ([`hil_sim::vehicle::Kinematics::step`], a car's
//! limits); every other road user moves as recorded and does not react (the non-reactive
//! closed-loop replay of nuPlan and similar benchmarks). Each step the recorded frame gets the
//! ego's simulated box in place of its recorded one, the observation is built by the runtime's
//! builder, and the step's reward by [`step_info`]. It ends when the ego is through, collides,
//! leaves the road, or times out: [`REPLAY_EXTRA_S`] after the recorded driver got through, or
//! when the recording runs out of frames. Because replayed drivers cannot react, a collision in
//! which a replayed vehicle runs into the ego from behind is not the ego's doing: it is counted
//! ([`ReplayResult::rear_ended`]), that road user is ignored from then on, and the episode goes
//! on — nuPlan's "at-fault" rule. Every other collision ends the episode with the penalty.
//!
//! The recorded driver's return is the same loop with the ego's recorded states in place of the
//! simulated ones ([`human_drive`]), so both returns come from one piece of code.
//!
//! # Observations as deployed ([`ObsModel`], issue 23)
//!
//! Every observation of a scene — for training, and in the log-replay — is what the deployed RSU
//! would build for the ego as a CAV, given the scene's [`ObsModel`]:
//!
//! - **Steering**: with [`SteeringPhase::Report`], the angle of the CAV's V2I self-report the RSU
//!   holds, `report_delay` steps old ([`EgoState::steer_report`]; in the log-replay, the
//!   replayed ego's own angle that many steps back). Step 0 is then no earlier than
//!   `report_delay` steps into the track, when the first report has arrived. With
//!   [`SteeringPhase::Next`], the angle estimated from the heading change to the next step (the
//!   offline stage before issue 23).
//! - **BEV**: with `bev` set, the frame — the recorded road users, the ego's box replaced —
//!   goes through the plant's BEV sensor model ([`frames::sense`]: range, misses, noise; the
//!   ego, a CAV, never missed), seeded per recording, track and frame, so the same step always
//!   gives the same observation. The rewards ([`step_info`]) are scored on the recorded frames.
//! - **Action labels**: with [`ActionPhase::Applied`], the driver's action in the step that the
//!   deployed command from this observation acts in, one downlink step later
//!   ([`transitions::applied_labels`]); with [`ActionPhase::Same`], the labels of before.

use runtime::geometry::{JunctionGeometry, RouteMap, RoutePath};
use runtime::obs::Observation;
use runtime::wire::{BevFrame, BevObject, ObjectClass};
use weights::Role;

use hil_sim::config::BevConfig;
use hil_sim::geom::Obb;
use hil_sim::reward::{self, CavStepInfo, RewardWeights};
use hil_sim::vehicle::{Kinematics, VehicleParams};

use crate::frames;
use crate::ind::{IndRecording, TrackState};
use crate::transitions::{self, observe, ActionLimits, ActionPhase, SteeringPhase};

/// Time a replayed policy may take beyond the recorded driver's, s.
pub const REPLAY_EXTRA_S: f64 = 20.0;
/// Distance from the route's centre line that counts as off the road, m (hil_sim's default).
pub const OFF_ROAD_M: f64 = 3.0;
/// Wheelbase used to estimate steering angles and to drive a replayed ego, m.
pub const WHEELBASE_M: f64 = 2.8;

/// The ego's state at one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EgoState {
    /// Centre of the box, m.
    pub pos: [f64; 2],
    /// Heading, rad.
    pub heading: f64,
    /// Speed, m/s.
    pub speed: f64,
    /// Acceleration in the step that led here, m/s².
    pub accel: f64,
    /// Front-wheel steering angle, rad: estimated from the recorded headings, the state's own
    /// with [`SteeringPhase::Report`], the next state's with [`SteeringPhase::Next`].
    pub steer: f64,
    /// The steering angle the observation of this step carries, rad: the self-report the RSU
    /// holds ([`ObsModel`]).
    pub steer_report: f64,
}

/// How a scene's observations are made (module docs; `offline::DataConfig` chooses).
#[derive(Clone, Debug, PartialEq)]
pub struct ObsModel {
    /// Which steering angle an observation carries.
    pub steering: SteeringPhase,
    /// Which recorded step an observation's action label comes from.
    pub action_phase: ActionPhase,
    /// With [`SteeringPhase::Report`]: steps from a state to the observation that holds its
    /// report (the uplink latency in whole steps, `hil_sim::v2i::latency_steps`).
    pub report_delay: usize,
    /// The BEV sensor model every observation's frame goes through, or `None`: the recorded
    /// frame as it is (every road user, exact).
    pub bev: Option<BevConfig>,
    /// Junction centre, m (the BEV's range is measured from it).
    pub centre: [f64; 2],
    /// Seed of the BEV's draws.
    pub seed: u64,
}

impl ObsModel {
    /// The offline stage before issue 23: the next state's steering angle, recorded frames as
    /// they are.
    pub fn next_exact() -> ObsModel {
        ObsModel {
            steering: SteeringPhase::Next,
            action_phase: ActionPhase::Same,
            report_delay: 0,
            bev: None,
            centre: [0.0, 0.0],
            seed: 0,
        }
    }

    /// Steps from a state to the observation that carries its steering angle.
    fn delay(&self) -> usize {
        match self.steering {
            SteeringPhase::Report => self.report_delay,
            SteeringPhase::Next => 0,
        }
    }

    /// `frame` as the RSU's sensor gives it with object `ego` a CAV, for recording `recording`
    /// (unchanged without a BEV model).
    fn sensed(&self, frame: &BevFrame, recording: u32, ego: u32) -> BevFrame {
        match &self.bev {
            None => *frame,
            Some(cfg) => {
                let seed = [u64::from(recording), u64::from(ego), frame.seq]
                    .iter()
                    .fold(self.seed, |s, &x| hil_sim::episode::sub_seed(s, x));
                frames::sense(frame, cfg, self.centre, ego, seed)
            }
        }
    }
}

/// One recorded vehicle's pass through the junction (module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// The recording it comes from.
    pub recording: u32,
    /// Its track id (its object id in the frames).
    pub track_id: u32,
    /// Its role.
    pub role: Role,
    /// Its route `(entry, exit)`.
    pub route: (u8, u8),
    /// Index of step 0 in the recording's frames.
    pub first: usize,
    /// Its states, step 0 to the step it got through.
    pub states: Vec<EgoState>,
    /// Its estimated actions `[m/s², rad/s]`, one per step but the last.
    pub actions: Vec<[f64; 2]>,
    /// Box length, m.
    pub length: f64,
    /// Box width, m.
    pub width: f64,
    /// How its observations are made.
    pub obs: ObsModel,
}

impl Scene {
    /// Number of steps (transitions).
    pub fn steps(&self) -> usize {
        self.actions.len()
    }

    /// The ego's observation at `state` in `frame` (its recorded box replaced by `state`'s,
    /// the objects in `ignore` left out), as the RSU builds it with the scene's [`ObsModel`];
    /// `None` if the builder refuses.
    pub fn observe(
        &self,
        frame: &BevFrame,
        state: &EgoState,
        ignore: &[u32],
        map: &impl JunctionGeometry,
    ) -> Option<Observation> {
        let f = with_ego(
            frame,
            self.track_id,
            state,
            (self.length, self.width),
            ignore,
        );
        let f = self.obs.sensed(&f, self.recording, self.track_id);
        let (route, role) = (self.route, self.role);
        observe(&f, self.track_id, route, role, state.steer_report, map)
    }
}

/// Why vehicle tracks of a recording did not become scenes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Skipped {
    /// No role from the path (short, or neither straight nor a clear turn).
    pub no_role: usize,
    /// No single route fits.
    pub no_route: usize,
    /// Not through the junction before the recording ends.
    pub not_through: usize,
    /// No step whose observation the builder accepts.
    pub no_observation: usize,
}

impl Skipped {
    /// Adds another count.
    pub fn add(&mut self, o: &Skipped) {
        self.no_role += o.no_role;
        self.no_route += o.no_route;
        self.not_through += o.not_through;
        self.no_observation += o.no_observation;
    }
}

fn route_path(map: &RouteMap, route: (u8, u8)) -> Option<&RoutePath> {
    map.route(route.0, route.1)
}

fn through(path: &RoutePath, pos: [f64; 2], length: f64) -> bool {
    let p = path.project([pos[0] as f32, pos[1] as f32]);
    f64::from(p.s) - length / 2.0 >= f64::from(path.s_exit())
}

/// The scenes of one recording whose frames (from [`frames::bev_frames`] at `dt`) are
/// `frames`, on the junction `map`, observed with `model`.
pub fn scenes_of(
    rec: &IndRecording,
    frames: &[BevFrame],
    map: &RouteMap,
    dt: f64,
    model: &ObsModel,
) -> (Vec<Scene>, Skipped) {
    let mut out = Vec::new();
    let mut skipped = Skipped::default();
    let Some(k0) = frames
        .first()
        .map(|f| (f.stamp_ns as f64 / (dt * 1e9)).round() as u64)
    else {
        return (out, skipped);
    };
    let limits = ActionLimits::default();
    for track in rec.tracks.iter().filter(|t| t.meta.class.is_vehicle()) {
        let Some(role) = frames::role_of(track) else {
            skipped.no_role += 1;
            continue;
        };
        let series = frames::resample(track, rec.meta.frame_rate, dt);
        let states: Vec<_> = series.iter().map(|p| p.1).collect();
        let Some((entry, exit, _)) = transitions::match_route(map, &states) else {
            skipped.no_route += 1;
            continue;
        };
        let route = (entry, exit);
        let Some(path) = route_path(map, route) else {
            skipped.no_route += 1;
            continue;
        };
        let (length, width) = (track.meta.length.max(1.0), track.meta.width.max(0.5));
        let Some(end) = states
            .iter()
            .position(|s| through(path, [s.x, s.y], length))
        else {
            skipped.not_through += 1;
            continue;
        };
        let (next, actions) = transitions::estimate_actions(&states, dt, WHEELBASE_M, &limits);
        let (steer, report) = steering(model, &states, next, dt);
        let frame_of = |i: usize| (series[i].0 - k0) as usize;
        let ego: Vec<EgoState> = (0..=end)
            .map(|i| {
                let s = &states[i];
                EgoState {
                    pos: [s.x, s.y],
                    heading: s.heading,
                    speed: s.vx.hypot(s.vy),
                    accel: if i > 0 { actions[i - 1][0] } else { 0.0 },
                    steer: steer[i],
                    steer_report: report[i],
                }
            })
            .collect();
        // Step 0: the first whose observation builds, once the first report has arrived.
        let id = track.meta.track_id;
        let start = (model.delay().min(end)..end).find(|&i| {
            frames.get(frame_of(i)).is_some_and(|f| {
                let f = model.sensed(f, rec.meta.recording_id, id);
                observe(&f, id, route, role, report[i], map).is_some()
            })
        });
        let Some(start) = start else {
            skipped.no_observation += 1;
            continue;
        };
        out.push(Scene {
            recording: rec.meta.recording_id,
            track_id: track.meta.track_id,
            role,
            route,
            first: frame_of(start),
            states: ego[start..].to_vec(),
            actions: match model.action_phase {
                ActionPhase::Applied => transitions::applied_labels(&actions)[start..end].to_vec(),
                ActionPhase::Same => actions[start..end].to_vec(),
            },
            length,
            width,
            obs: model.clone(),
        });
    }
    (out, skipped)
}

/// Every state's steering angle and the angle its observation carries, under `model`, for a
/// track whose [`transitions::estimate_actions`] angles are `next`.
fn steering(
    model: &ObsModel,
    states: &[TrackState],
    next: Vec<f64>,
    dt: f64,
) -> (Vec<f64>, Vec<f64>) {
    match model.steering {
        SteeringPhase::Next => (next.clone(), next),
        SteeringPhase::Report => {
            let own = transitions::steering_angles(states, dt, WHEELBASE_M);
            let report = transitions::reports(&own, model.report_delay);
            (own, report)
        }
    }
}

/// `frame` with object `ego_id` replaced by a box at `ego` (or added, if the frame lacks it),
/// leaving out the objects in `ignore`.
pub fn with_ego(
    frame: &BevFrame,
    ego_id: u32,
    ego: &EgoState,
    size: (f64, f64),
    ignore: &[u32],
) -> BevFrame {
    let mut f = *frame;
    f.object_count = 0;
    let me = BevObject {
        id: ego_id,
        class: ObjectClass::Car as u8,
        x: ego.pos[0] as f32,
        y: ego.pos[1] as f32,
        heading: ego.heading as f32,
        vx: (ego.speed * ego.heading.cos()) as f32,
        vy: (ego.speed * ego.heading.sin()) as f32,
        length: size.0 as f32,
        width: size.1 as f32,
        pos_std: 0.0,
        quality: 1.0,
        ..BevObject::EMPTY
    };
    let _ = f.push_object(me);
    for o in frame.objects() {
        if o.id != ego_id && !ignore.contains(&o.id) {
            let _ = f.push_object(*o);
        }
    }
    f
}

fn is_vru(o: &BevObject) -> bool {
    matches!(
        o.class(),
        Some(ObjectClass::Pedestrian) | Some(ObjectClass::Bicycle)
    )
}

fn obb(o: &BevObject) -> Obb {
    Obb {
        c: [f64::from(o.x), f64::from(o.y)],
        heading: f64::from(o.heading),
        hl: f64::from(o.length) / 2.0,
        hw: f64::from(o.width) / 2.0,
    }
}

/// What a collision with a replayed road user was.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Contact {
    /// None.
    None,
    /// A replayed vehicle ran into the ego from behind (not the ego's doing; module docs).
    RearEnded(u32),
    /// Any other contact.
    Collision(u32),
}

/// The step information of the ego at `ego` (size `length × width`) in `frame`, the step after
/// `prev` (module docs: how each term is measured), and the contact, if any. `finished` and
/// `timed_out` are the caller's to set.
#[allow(clippy::too_many_arguments)]
pub fn step_info(
    prev: &BevFrame,
    frame: &BevFrame,
    ego_id: u32,
    ego: &EgoState,
    prev_accel: f64,
    size: (f64, f64),
    path: &RoutePath,
    speed_limit: f64,
    dt: f64,
    ignore: &[u32],
) -> (CavStepInfo, Contact) {
    let (length, width) = size;
    let pa = ego.pos;
    let va = [ego.speed * ego.heading.cos(), ego.speed * ego.heading.sin()];
    let me = Obb {
        c: pa,
        heading: ego.heading,
        hl: length / 2.0,
        hw: width / 2.0,
    };
    let ra = width / 2.0 + 0.2;
    let mut ttc = f64::INFINITY;
    let mut hard = 0;
    let mut contact = Contact::None;
    for o in frame.objects() {
        if o.id == ego_id || ignore.contains(&o.id) {
            continue;
        }
        let po = [f64::from(o.x), f64::from(o.y)];
        let vo = [f64::from(o.vx), f64::from(o.vy)];
        let d = (po[0] - pa[0]).hypot(po[1] - pa[1]);
        let reach = if is_vru(o) { 40.0 } else { 60.0 };
        if d < reach {
            let r = ra + f64::from(o.width) / 2.0 + 0.2;
            ttc = ttc.min(reward::ttc(pa, va, po, vo, r));
        }
        if !is_vru(o) && d < 20.0 {
            if let Some(before) = prev.objects().iter().find(|p| p.id == o.id) {
                if f64::from(o.speed()) - f64::from(before.speed()) < -3.0 * dt {
                    hard += 1;
                }
            }
        }
        if contact == Contact::None && me.overlaps(&obb(o)) {
            // From behind: the other is in the ego's rear half-plane and closing on it.
            let rel = [po[0] - pa[0], po[1] - pa[1]];
            let behind = rel[0] * ego.heading.cos() + rel[1] * ego.heading.sin() < 0.0;
            let closing = (vo[0] - va[0]) * rel[0] + (vo[1] - va[1]) * rel[1] < 0.0;
            contact = if behind && closing && !is_vru(o) {
                Contact::RearEnded(o.id)
            } else {
                Contact::Collision(o.id)
            };
        }
    }
    let lateral = path.project([pa[0] as f32, pa[1] as f32]).lateral;
    let info = CavStepInfo {
        speed: ego.speed,
        speed_limit,
        jerk: (ego.accel - prev_accel) / dt,
        ttc,
        failed_to_yield: false,
        hard_brakes_caused: hard,
        finished: false,
        collided: matches!(contact, Contact::Collision(_)),
        off_road: f64::from(lateral).abs() > OFF_ROAD_M,
        timed_out: false,
    };
    (info, contact)
}

/// How a replayed drive ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum ReplayOutcome {
    /// Through the junction.
    Through,
    /// Collided (at fault).
    Collision,
    /// Left the road.
    OffRoad,
    /// Not through in time, or the recording ran out.
    Timeout,
}

/// The result of one replayed drive.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ReplayResult {
    /// Sum of the step rewards (undiscounted).
    pub ret: f64,
    /// Steps driven.
    pub steps: usize,
    /// How it ended.
    pub outcome: ReplayOutcome,
    /// Replayed vehicles that ran into the ego from behind.
    pub rear_ended: u32,
}

/// What drives the ego in [`rollout`]: the next state from the current one and the step's
/// observation.
trait Driver {
    fn next(&mut self, k: usize, state: &EgoState, obs: &Observation) -> EgoState;
}

struct Recorded<'a>(&'a Scene);

impl Driver for Recorded<'_> {
    fn next(&mut self, k: usize, _: &EgoState, _: &Observation) -> EgoState {
        self.0.states[k + 1]
    }
}

struct Closed<P> {
    policy: P,
    params: VehicleParams,
    dt: f64,
}

impl<P: FnMut(&Observation) -> [f64; 2]> Driver for Closed<P> {
    fn next(&mut self, _: usize, s: &EgoState, obs: &Observation) -> EgoState {
        let a = (self.policy)(obs);
        let mut k = Kinematics {
            pos: s.pos,
            heading: s.heading,
            speed: s.speed,
            steer: s.steer,
            accel: s.accel,
            yaw_rate: 0.0,
        };
        k.step(&self.params, a[0], a[1], self.dt);
        EgoState {
            pos: k.pos,
            heading: k.heading,
            speed: k.speed,
            accel: k.accel,
            steer: k.steer,
            // The rollout sets what the report holds.
            steer_report: k.steer,
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn rollout(
    scene: &Scene,
    frames: &[BevFrame],
    map: &RouteMap,
    w: &RewardWeights,
    speed_limit: f64,
    dt: f64,
    limit: usize,
    driver: &mut dyn Driver,
    mut rewards: Option<&mut Vec<f64>>,
) -> ReplayResult {
    let size = (scene.length, scene.width);
    let mut result = ReplayResult {
        ret: 0.0,
        steps: 0,
        outcome: ReplayOutcome::Timeout,
        rear_ended: 0,
    };
    let Some(path) = route_path(map, scene.route) else {
        return result;
    };
    let mut ignore: Vec<u32> = Vec::new();
    let mut state = scene.states[0];
    // The steering angle of every state driven so far: the self-reports on their way.
    let delay = scene.obs.delay();
    let mut driven = vec![state.steer];
    for k in 0..limit {
        let (Some(now), Some(next)) =
            (frames.get(scene.first + k), frames.get(scene.first + k + 1))
        else {
            break; // the recording ran out: a timeout
        };
        let o = scene
            .observe(now, &state, &ignore, map)
            .unwrap_or(Observation::ZERO);
        let mut new = driver.next(k, &state, &o);
        driven.push(new.steer);
        // The report the RSU holds at step k + 1: from the drive `delay` steps back, or, before
        // the drive had started, the recording's.
        new.steer_report = match (k + 1).checked_sub(delay) {
            Some(j) => driven[j],
            None => scene
                .states
                .get(k + 1)
                .map_or(new.steer, |s| s.steer_report),
        };
        let (mut info, contact) = step_info(
            now,
            next,
            scene.track_id,
            &new,
            state.accel,
            size,
            path,
            speed_limit,
            dt,
            &ignore,
        );
        if let Contact::RearEnded(id) = contact {
            result.rear_ended += 1;
            ignore.push(id);
        }
        info.finished = !info.collided && !info.off_road && through(path, new.pos, scene.length);
        let last = k + 1 == limit || frames.get(scene.first + k + 2).is_none();
        let ends = info.finished || info.collided || info.off_road;
        info.timed_out = last && !ends;
        let r = reward::reward(w, &info);
        result.ret += r;
        result.steps = k + 1;
        if let Some(out) = rewards.as_deref_mut() {
            out.push(r);
        }
        state = new;
        if ends {
            result.outcome = if info.collided {
                ReplayOutcome::Collision
            } else if info.off_road {
                ReplayOutcome::OffRoad
            } else {
                ReplayOutcome::Through
            };
            return result;
        }
    }
    result
}

/// The recorded driver's drive scored by the same rules as a replayed policy's (module docs),
/// with the reward of every step: `rewards[k]` is that of the step from state `k` to `k + 1`.
/// It has fewer than [`Scene::steps`] entries only if the recorded drive ends early (a
/// recorded collision, or leaving the road).
pub fn human_drive(
    scene: &Scene,
    frames: &[BevFrame],
    map: &RouteMap,
    w: &RewardWeights,
    speed_limit: f64,
    dt: f64,
) -> (ReplayResult, Vec<f64>) {
    let mut rewards = Vec::with_capacity(scene.steps());
    let r = rollout(
        scene,
        frames,
        map,
        w,
        speed_limit,
        dt,
        scene.steps(),
        &mut Recorded(scene),
        Some(&mut rewards),
    );
    (r, rewards)
}

/// The policy `policy` (observation → `[m/s², rad/s]`) driving the scene's vehicle in a
/// log-replay (module docs).
pub fn replay(
    scene: &Scene,
    frames: &[BevFrame],
    map: &RouteMap,
    w: &RewardWeights,
    speed_limit: f64,
    dt: f64,
    policy: impl FnMut(&Observation) -> [f64; 2],
) -> ReplayResult {
    let params = VehicleParams {
        length: scene.length,
        width: scene.width,
        wheelbase: WHEELBASE_M,
        ..VehicleParams::CAR
    };
    let limit = scene.steps() + (REPLAY_EXTRA_S / dt).round() as usize;
    let mut driver = Closed { policy, params, dt };
    rollout(
        scene,
        frames,
        map,
        w,
        speed_limit,
        dt,
        limit,
        &mut driver,
        None,
    )
}

/// How a perturbed copy of a scene differs from the recording where it starts ([`perturbed`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Perturbation {
    /// Sideways displacement, m, left positive.
    pub lateral_m: f64,
    /// Heading error, rad.
    pub heading_rad: f64,
    /// Displacement along the path, m: ahead of the recorded position (positive) or behind.
    pub along_m: f64,
    /// Distance driven over which the sideways part blends back, m.
    pub blend_m: f64,
    /// Time over which the along-path part blends back, s.
    pub blend_s: f64,
    /// Speed offset at the start, m/s: faster than the recorded driver (positive) or slower.
    pub speed_mps: f64,
    /// Time over which the speed offset blends back, s.
    pub speed_blend_s: f64,
}

fn quintic(u: f64) -> (f64, f64) {
    // 1 → 0 on [0, 1] with zero first and second derivatives at both ends, and its derivative.
    let (u2, u3, u4, u5) = (u * u, u * u * u, u * u * u * u, u * u * u * u * u);
    (
        1.0 - 10.0 * u3 + 15.0 * u4 - 6.0 * u5,
        -30.0 * u2 + 60.0 * u3 - 30.0 * u4,
    )
}

fn hermite_slope(u: f64) -> (f64, f64) {
    // 0 with slope 1 at u = 0 → 0 with zero slope and curvature at u = 1 (and no curvature at
    // 0), and its derivative.
    let (u2, u3, u4, u5) = (u * u, u * u * u, u * u * u * u, u * u * u * u * u);
    (
        u - 6.0 * u3 + 8.0 * u4 - 3.0 * u5,
        1.0 - 18.0 * u2 + 32.0 * u3 - 15.0 * u4,
    )
}

/// A copy of `scene` from step `k0` on that starts standing still where the recorded driver
/// was moving and sets off: the recorded drive from `k0` on, played back at a rate that rises
/// linearly from 0 to 1 over `ramp = max(2 s, v / RESTART_ACCEL_MPS2)` for the recorded speed
/// `v` at `k0`. So the copy sets off at once, accelerating by [`RESTART_ACCEL_MPS2`] on top of
/// the driver's own acceleration (scaled by the rate) until it has the recorded speed, and then
/// drives the recorded path with the recorded speed profile `ramp / 2` s later than the driver,
/// never faster than the driver there, to where the driver's scene ends (so the copy has
/// `ramp / 2` s more steps). Drivers in recordings stand only where something holds
/// them (a queue, a gap in the traffic), so these copies are the only place a cloned policy
/// sees a car set off from a stop with nothing in its way. `None` if fewer than `ramp` s of the
/// scene are left after `k0`, or the driver is (nearly) standing at `k0`.
pub fn restart(scene: &Scene, k0: usize, dt: f64) -> Option<Scene> {
    let all = &scene.states;
    let v = all.get(k0)?.speed;
    if v < 0.5 {
        return None;
    }
    let ramp = (v / RESTART_ACCEL_MPS2).max(2.0);
    let n = all.len() - k0;
    if ((n - 1) as f64) * dt < ramp {
        return None;
    }
    let (dist, total) = arc_lengths(all);
    // Recording time, in steps after k0, reached by the copy at its step k: the integral of the
    // rate min(1, k / ramp_steps).
    let ramp_steps = ramp / dt;
    let recording_time = |k: f64| {
        if k >= ramp_steps {
            k - ramp_steps / 2.0
        } else {
            k * k / (2.0 * ramp_steps)
        }
    };
    // Longer than the rest of the recorded drive by the lag, so that it ends where the driver
    // did.
    let steps = n + (ramp_steps / 2.0).ceil() as usize;
    let arc: Vec<f64> = (0..steps)
        .map(|k| {
            let t = recording_time(k as f64).min((n - 1) as f64);
            let i = t.floor() as usize;
            let j = (i + 1).min(n - 1);
            let u = t - i as f64;
            (dist[k0 + i] + (dist[k0 + j] - dist[k0 + i]) * u).min(total)
        })
        .collect();
    // The last step's speed: the recording's at the time the copy has reached.
    let t = recording_time((steps - 1) as f64).min((n - 1) as f64);
    let (i, u) = (t.floor() as usize, t.fract());
    let j = (i + 1).min(n - 1);
    let last_speed = all[k0 + i].speed + (all[k0 + j].speed - all[k0 + i].speed) * u;
    Some(copy_along(
        scene,
        k0,
        &dist,
        &arc,
        |_| (0.0, 0.0),
        last_speed,
        dt,
    ))
}

/// Acceleration a restart copy adds to the driver's while it sets off ([`restart`]), m/s².
pub const RESTART_ACCEL_MPS2: f64 = 1.5;

fn arc_lengths(all: &[EgoState]) -> (Vec<f64>, f64) {
    let mut dist = Vec::with_capacity(all.len());
    let mut s = 0.0;
    for (i, st) in all.iter().enumerate() {
        if i > 0 {
            s += (st.pos[0] - all[i - 1].pos[0]).hypot(st.pos[1] - all[i - 1].pos[1]);
        }
        dist.push(s);
    }
    (dist, s)
}

/// A copy of `scene` from step `k0` on that starts off the recording — displaced sideways,
/// turned, and ahead of or behind the recorded position along the path — and blends back onto
/// it: the "synthesized perturbations" of ChauffeurNet (Bansal et al. 2018), which show a
/// cloned policy how to recover from the drift (sideways) and the early or late arrival (along
/// the path: nearer to or farther from the car ahead and the conflict zone than the driver was)
/// that recordings of good drivers never contain.
///
/// - Along the path: the copy's arc length is the recorded one plus `along_m · h(t / blend_s)`
///   plus `speed_mps · T · g(t / T)` with `T = speed_blend_s`, where `h` is the quintic from 1 to
///   0 with zero slope and curvature at both ends and `g` the quintic from 0 with slope 1 to 0
///   with zero slope and curvature; kept non-decreasing (a car does not back up) and on the
///   recorded stretch of path. Its position and heading are the recording's at that arc length,
///   its speed the arc length's rate. So a copy starts `speed_mps` faster (or slower) than the
///   driver was, and its actions show how to get back to the recorded speed profile: the
///   lesson a cloned policy needs when it enters at a speed the drivers at that spot did not
///   have (their speed there is confounded with why they were braking).
/// - Sideways: the offset `d(s)` over the distance the copy drives is the quintic Hermite curve
///   from `lateral_m` with slope `tan heading_rad` and no curvature to 0 with no slope and no
///   curvature at `blend_m`, along the left normal; the heading turns by `atan d'(s)`. Zero
///   curvature at both ends keeps the steering angle continuous where the copy leaves and
///   rejoins the recording, so the correction shows in the steering *rate*, the action the
///   policy controls.
///
/// Steering angles and actions are then estimated from the copy's states exactly as for a
/// recorded track. `None` if less than `blend_m` m of the scene is left after `k0`.
pub fn perturbed(scene: &Scene, k0: usize, p: &Perturbation, dt: f64) -> Option<Scene> {
    let all = &scene.states;
    if k0 + 3 > all.len() {
        return None;
    }
    let (dist, total) = arc_lengths(all);
    if total - dist[k0] < p.blend_m {
        return None;
    }
    let n = all.len() - k0;
    let h_steps = (p.blend_s / dt).max(1.0);
    let v_steps = (p.speed_blend_s / dt).max(1.0);
    let mut arc = Vec::with_capacity(n);
    for k in 0..n {
        let mut shift = if (k as f64) < h_steps {
            p.along_m * quintic(k as f64 / h_steps).0
        } else {
            0.0
        };
        if (k as f64) < v_steps {
            shift += p.speed_mps * p.speed_blend_s * hermite_slope(k as f64 / v_steps).0;
        }
        let mut x = (dist[k0 + k] + shift).clamp(0.0, total);
        if let Some(&prev) = arc.last() {
            x = f64::max(x, prev);
        }
        arc.push(x);
    }
    let m0 = p.heading_rad.tan() * p.blend_m;
    let offset = |s: f64| {
        if s >= p.blend_m {
            return (0.0, 0.0);
        }
        let u = s / p.blend_m;
        let (h0, dh0) = quintic(u);
        let (g, dg) = hermite_slope(u);
        let d = p.lateral_m * h0 + m0 * g;
        let slope = (p.lateral_m * dh0 + m0 * dg) / p.blend_m;
        (d, slope)
    };
    let last_speed = all[all.len() - 1].speed;
    Some(copy_along(scene, k0, &dist, &arc, offset, last_speed, dt))
}

/// The copy of `scene` from step `k0` on whose step `k` is at arc length `arc[k]` of the
/// recorded path (`dist`: the recording's arc length at each step), displaced by `offset(s)` =
/// (sideways offset, its slope) at the distance `s` it has driven, with `last_speed` at its last
/// step (the others' speeds come from the arc lengths); its steering angles and actions
/// estimated from its states as for a recorded track.
fn copy_along(
    scene: &Scene,
    k0: usize,
    dist: &[f64],
    arc: &[f64],
    offset: impl Fn(f64) -> (f64, f64),
    last_speed: f64,
    dt: f64,
) -> Scene {
    let all = &scene.states;
    let n = arc.len();
    // The recording at arc length `s`: position and heading.
    let at = |s: f64, hint: &mut usize| {
        while *hint + 1 < dist.len() && dist[*hint + 1] < s {
            *hint += 1;
        }
        let i = *hint;
        let j = (i + 1).min(dist.len() - 1);
        let span = dist[j] - dist[i];
        let u = if span > 1e-9 {
            ((s - dist[i]) / span).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let (a, b) = (&all[i], &all[j]);
        let pos = [
            a.pos[0] + (b.pos[0] - a.pos[0]) * u,
            a.pos[1] + (b.pos[1] - a.pos[1]) * u,
        ];
        (
            pos,
            a.heading + hil_sim::geom::wrap(b.heading - a.heading) * u,
        )
    };
    let mut hint = 0;
    let track: Vec<TrackState> = (0..n)
        .map(|k| {
            let (pos, h) = at(arc[k], &mut hint);
            let (d, slope) = offset(arc[k] - arc[0]);
            let (sin, cos) = h.sin_cos();
            let heading = h + slope.atan();
            let speed = if k + 1 < n {
                (arc[k + 1] - arc[k]) / dt
            } else {
                last_speed
            };
            TrackState {
                frame: 0,
                x: pos[0] - sin * d,
                y: pos[1] + cos * d,
                heading,
                vx: speed * heading.cos(),
                vy: speed * heading.sin(),
                ax: 0.0,
                ay: 0.0,
            }
        })
        .collect();
    let (next, actions) =
        transitions::estimate_actions(&track, dt, WHEELBASE_M, &ActionLimits::default());
    // A copy has no past of its own: the reports before its first state hold its first angle.
    let (steer, report) = steering(&scene.obs, &track, next, dt);
    let states = track
        .iter()
        .enumerate()
        .map(|(i, t)| EgoState {
            pos: [t.x, t.y],
            heading: t.heading,
            speed: t.vx.hypot(t.vy),
            accel: if i > 0 {
                actions[i - 1][0]
            } else {
                all[k0].accel
            },
            steer: steer[i],
            steer_report: report[i],
        })
        .collect();
    Scene {
        first: scene.first + k0,
        states,
        actions,
        ..scene.clone()
    }
}
