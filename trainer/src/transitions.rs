//! Observation–action pairs from recorded driving (paper section III-D: "actions estimated from
//! consecutive state transitions"), built with the runtime's own observation builder.
//!
//! - **Actions** ([`estimate_actions`]): at 10 Hz, acceleration `(v[k+1] − v[k]) / dt` from the
//!   speed; the front-wheel angle from the kinematic bicycle, `δ = atan(ω · L / v)` with the yaw
//!   rate `ω` from consecutive headings (held from the previous step below
//!   [`MIN_STEER_SPEED`], where the yaw rate says nothing about the wheels); the steering rate
//!   `(δ[k+1] − δ[k]) / dt`. Both are clipped to the policy's action limits.
//! - **Steering angles and the self-report** ([`steering_angles`], [`reports`]; issue 23). The
//!   plant (`hil_sim::vehicle::Kinematics::step`) sets the new steering angle first and turns
//!   with it, and a recording holds the state after each step, so the heading change from step
//!   `k` to `k + 1` shows the angle of state `k + 1`: [`estimate_actions`]'s `steer[k]` is the
//!   next state's angle. The deployed RSU holds the CAV's V2I self-report, sent with the state's
//!   own angle and one uplink latency `L` old when it arrives (`L = 1` step at hil_sim's 50 ms):
//!   the angle of state `k − L`. [`steering_angles`] gives each state its own angle, the
//!   plant's bicycle solved exactly for it from the heading change that led there; [`reports`]
//!   delays them by `L`. Which one an offline observation carries is [`SteeringPhase`].
//! - **Routes** ([`match_route`]): the route of a [`RouteMap`] whose centre line the track follows
//!   most closely (mean distance over its samples, at most [`MAX_ROUTE_ERROR_M`], and clearly
//!   better than the next, by [`ROUTE_AMBIGUITY_M`]). This needs the
//!   junction's routes: hil_sim's maps give them; for real inD they would come from the
//!   recording's own trajectories (not built yet).
//! - **Observations** ([`observations`]): for one vehicle as the ego, its report added to each
//!   step's [`BevFrame`] (route, role, steering angle) and the observation built by
//!   [`runtime::obs::build`] — the code the RSU runs.

use runtime::geometry::{JunctionGeometry, RouteMap};
use runtime::obs::{self, Observation};
use runtime::wire::{BevFrame, CavReport};
use weights::Role;

use crate::ind::TrackState;

/// Below this speed, m/s, the steering angle is held rather than estimated.
pub const MIN_STEER_SPEED: f64 = 1.0;
/// A track farther than this from every route's centre line on average, m, has no route.
pub const MAX_ROUTE_ERROR_M: f64 = 1.5;
/// Two routes whose fits differ by less than this, m, leave the route undecided.
pub const ROUTE_AMBIGUITY_M: f64 = 0.3;

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let x = a.rem_euclid(t);
    if x > std::f64::consts::PI {
        x - t
    } else {
        x
    }
}

/// The action limits an estimate is clipped to: `[low, high]` for acceleration and steering
/// rate, as in a weight file's header.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActionLimits {
    /// Lower limits: m/s², rad/s.
    pub low: [f64; 2],
    /// Upper limits.
    pub high: [f64; 2],
}

impl Default for ActionLimits {
    /// The deployed policy's: acceleration −6…3 m/s², steering rate ±0.6 rad/s.
    fn default() -> Self {
        let (lo, hi) = (runtime::policy::ACTION_LOW, runtime::policy::ACTION_HIGH);
        ActionLimits {
            low: [f64::from(lo[0]), f64::from(lo[1])],
            high: [f64::from(hi[0]), f64::from(hi[1])],
        }
    }
}

/// Steering angles and actions of a track sampled every `dt` s: `(steering[k], action[k])` for
/// every step but the last (an action needs the next state). `wheelbase` in m.
pub fn estimate_actions(
    states: &[TrackState],
    dt: f64,
    wheelbase: f64,
    limits: &ActionLimits,
) -> (Vec<f64>, Vec<[f64; 2]>) {
    let n = states.len();
    let speed = |s: &TrackState| s.vx.hypot(s.vy);
    let mut steer = vec![0.0; n];
    for k in 0..n {
        let (a, b) = if k + 1 < n {
            (&states[k], &states[k + 1])
        } else if k > 0 {
            (&states[k - 1], &states[k])
        } else {
            break;
        };
        let v = 0.5 * (speed(a) + speed(b));
        steer[k] = if v >= MIN_STEER_SPEED {
            let omega = wrap(b.heading - a.heading) / dt;
            (omega * wheelbase / v).atan()
        } else if k > 0 {
            steer[k - 1]
        } else {
            0.0
        };
    }
    let clip = |x: f64, i: usize| x.clamp(limits.low[i], limits.high[i]);
    let actions = (0..n.saturating_sub(1))
        .map(|k| {
            let accel = (speed(&states[k + 1]) - speed(&states[k])) / dt;
            let rate = (steer[k + 1] - steer[k]) / dt;
            [clip(accel, 0), clip(rate, 1)]
        })
        .collect();
    (steer, actions)
}

/// Which recorded step an offline observation's action label is taken from
/// (`offline::DataConfig::action_phase`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ActionPhase {
    /// The step that the deployed command made from observation `k` acts in: the RSU's command
    /// reaches the CAV one downlink step later (50 ms at 10 Hz), so the driver's action of step
    /// `k + 1 → k + 2`. The steering-rate label of [`estimate_actions`] is already that step's
    /// (its `steer[k]` is state `k + 1`'s angle); the acceleration label is moved one step on
    /// ([`applied_labels`]).
    #[default]
    Applied,
    /// [`estimate_actions`] as it is (the offline stage before issue 23): the acceleration of
    /// step `k → k + 1`, one step before the steering rate's.
    Same,
}

/// `actions` ([`estimate_actions`]'s) with each acceleration label taken from the next step
/// ([`ActionPhase::Applied`]); the last action, with no next step, keeps its own.
pub fn applied_labels(actions: &[[f64; 2]]) -> Vec<[f64; 2]> {
    (0..actions.len())
        .map(|k| [actions[(k + 1).min(actions.len() - 1)][0], actions[k][1]])
        .collect()
}

/// Which steering angle an offline observation carries (`offline::DataConfig::steering`;
/// module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SteeringPhase {
    /// What the deployed RSU holds at step `k`: the CAV's self-report, one uplink latency `L`
    /// old — the angle of state `k − L` ([`steering_angles`] delayed by [`reports`]).
    #[default]
    Report,
    /// The angle [`estimate_actions`] gives step `k`, from the heading change `k → k + 1`: that
    /// of state `k + 1` (the offline stage before issue 23; `L + 1` steps fresher than the
    /// deployed report).
    Next,
}

/// The front-wheel angle at which hil_sim's kinematic bicycle (slip angle at the centre of
/// gravity midway along the wheelbase `wheelbase`) turns at yaw rate `yaw_rate` at speed `v`:
/// the plant's `ψ̇ = v sin β / l_r`, `β = atan(½ tan δ)`, solved for `δ`.
fn bicycle_angle(yaw_rate: f64, v: f64, wheelbase: f64) -> f64 {
    let sin_beta = (yaw_rate * (wheelbase / 2.0) / v).clamp(-1.0, 1.0);
    (2.0 * sin_beta.asin().tan()).atan()
}

/// Every state's own front-wheel angle, rad: that of the step that led to it (the plant sets
/// the angle, then turns with it), from the heading change and the mean speed over that step,
/// with the plant's bicycle solved for the angle (exact for its vehicles). The first state has
/// no step before it and takes the first step's angle; below [`MIN_STEER_SPEED`] the angle is
/// held from the previous state (0 before the first estimate), as in [`estimate_actions`].
pub fn steering_angles(states: &[TrackState], dt: f64, wheelbase: f64) -> Vec<f64> {
    let n = states.len();
    let speed = |s: &TrackState| s.vx.hypot(s.vy);
    let mut out = vec![0.0; n];
    for k in 0..n {
        let (a, b) = if k > 0 {
            (&states[k - 1], &states[k])
        } else if n > 1 {
            (&states[0], &states[1])
        } else {
            break;
        };
        let v = 0.5 * (speed(a) + speed(b));
        out[k] = if v >= MIN_STEER_SPEED {
            bicycle_angle(wrap(b.heading - a.heading) / dt, v, wheelbase)
        } else if k > 0 {
            out[k - 1]
        } else {
            0.0
        };
    }
    out
}

/// The self-report the RSU holds at each step when the report of step `k` arrives `delay`
/// steps later (`hil_sim::v2i::latency_steps` of the uplink latency): `angles[k − delay]`. The
/// first `delay` steps have no report yet (a deployed CAV is not in the RSU's frame then) and
/// get `angles[0]`; a scene starts after them.
pub fn reports(angles: &[f64], delay: usize) -> Vec<f64> {
    (0..angles.len())
        .map(|k| angles[k.saturating_sub(delay)])
        .collect()
}

/// The route `(entry, exit)` of `map` the track's positions follow most closely, with its mean
/// distance, m; `None` if none is within [`MAX_ROUTE_ERROR_M`], or if another route fits within
/// [`ROUTE_AMBIGUITY_M`] as well (a track that has not yet turned fits every route of its lane).
pub fn match_route(map: &RouteMap, states: &[TrackState]) -> Option<(u8, u8, f64)> {
    if states.is_empty() {
        return None;
    }
    let mut fits: Vec<(u8, u8, f64)> = map
        .routes()
        .map(|(entry, exit, path)| {
            let err = states
                .iter()
                .map(|s| f64::from(path.project([s.x as f32, s.y as f32]).lateral.abs()))
                .sum::<f64>()
                / states.len() as f64;
            (entry, exit, err)
        })
        .collect();
    fits.sort_by(|a, b| a.2.total_cmp(&b.2));
    let best = *fits.first()?;
    if best.2 > MAX_ROUTE_ERROR_M {
        return None;
    }
    match fits.get(1) {
        Some(second) if second.2 - best.2 < ROUTE_AMBIGUITY_M => None,
        _ => Some(best),
    }
}

/// The observation of object `ego_id` in `frame` as the RSU builds it with that object as a CAV
/// on `route` with `role` and steering angle `steer`; `None` if the builder refuses.
pub fn observe(
    frame: &BevFrame,
    ego_id: u32,
    route: (u8, u8),
    role: Role,
    steer: f64,
    map: &impl JunctionGeometry,
) -> Option<Observation> {
    let mut f = *frame;
    f.cav_count = 0;
    f.push_cav(CavReport {
        cav_id: 0,
        object_id: ego_id,
        route_entry: route.0,
        route_exit: route.1,
        role: role as u8,
        reserved: 0,
        steering: steer as f32,
    })
    .ok()?;
    let valid = obs::validate_frame(&f).ok()?;
    let mut o = Observation::ZERO;
    obs::build(&valid, 0, map, &mut o).ok()?;
    Some(o)
}

/// The observation of vehicle `object_id` at each of `frames` (indices `first ..`), as the RSU
/// would build it with that vehicle as a CAV on route `(entry, exit)` with `role`, its steering
/// angle from `steer`. A step whose frame lacks the vehicle or is refused by the builder gives
/// `None` (never a panic).
#[allow(clippy::too_many_arguments)]
pub fn observations(
    frames: &[BevFrame],
    first: usize,
    steer: &[f64],
    object_id: u32,
    route: (u8, u8),
    role: Role,
    map: &impl JunctionGeometry,
) -> Vec<Option<Observation>> {
    steer
        .iter()
        .enumerate()
        .map(|(k, &delta)| observe(frames.get(first + k)?, object_id, route, role, delta, map))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn circle(v: f64, radius: f64, n: usize, dt: f64) -> Vec<TrackState> {
        (0..n)
            .map(|k| {
                let t = k as f64 * dt;
                let a = v * t / radius;
                TrackState {
                    frame: k as u32,
                    x: radius * a.sin(),
                    y: radius * (1.0 - a.cos()),
                    heading: wrap(a),
                    vx: v * a.cos(),
                    vy: v * a.sin(),
                    ax: 0.0,
                    ay: 0.0,
                }
            })
            .collect()
    }

    #[test]
    fn a_steady_circle_gives_the_bicycle_steering_angle_and_no_actions() {
        let (l, r) = (2.8, 20.0);
        let (steer, act) =
            estimate_actions(&circle(8.0, r, 50, 0.1), 0.1, l, &ActionLimits::default());
        let want = (l / r).atan();
        assert!(steer.iter().all(|d| (d - want).abs() < 1e-3), "{steer:?}");
        assert!(act.iter().all(|a| a[0].abs() < 1e-9 && a[1].abs() < 1e-6));
        assert_eq!(act.len(), 49);
    }

    /// A car driven by hil_sim's plant through a steering-rate profile (turn in, hold, turn
    /// out), sampled as a recording samples it (the state after each step), with the true
    /// angle of every state.
    fn plant_track(dt: f64) -> (Vec<TrackState>, Vec<f64>) {
        let p = hil_sim::vehicle::VehicleParams::CAR;
        let mut k = hil_sim::vehicle::Kinematics {
            pos: [0.0, 0.0],
            heading: 3.0,
            speed: 8.0,
            steer: 0.0,
            accel: 0.0,
            yaw_rate: 0.0,
        };
        let mut states = Vec::new();
        let mut truth = Vec::new();
        for step in 0..80 {
            let rate = match step {
                0..=9 => 0.4,
                10..=29 => 0.0,
                30..=49 => -0.3,
                _ => 0.05,
            };
            let accel = if step < 40 { -1.0 } else { 1.5 };
            k.step(&p, accel, rate, dt);
            states.push(TrackState {
                frame: step,
                x: k.pos[0],
                y: k.pos[1],
                heading: k.heading,
                vx: k.speed * k.heading.cos(),
                vy: k.speed * k.heading.sin(),
                ax: 0.0,
                ay: 0.0,
            });
            truth.push(k.steer);
        }
        (states, truth)
    }

    #[test]
    fn each_state_gets_its_own_angle_exactly_and_the_report_is_one_latency_old() {
        let dt = 0.1;
        let (states, truth) = plant_track(dt);
        let own = steering_angles(&states, dt, 2.8);
        let worst = (1..states.len())
            .map(|k| (own[k] - truth[k]).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-9, "own angle off by {worst}");
        // The first state has no step before it: the first step's angle.
        assert_eq!(own[0], own[1]);
        // The report held at step k is state k − L's angle; before L steps, the first angle.
        let held = reports(&own, 1);
        assert_eq!(held[0], own[0]);
        assert!((1..own.len()).all(|k| held[k] == own[k - 1]));
        assert_eq!(reports(&own, 0), own);
        assert!((2..own.len()).all(|k| reports(&own, 2)[k] == own[k - 2]));
    }

    #[test]
    fn applied_labels_take_the_acceleration_of_the_next_step() {
        // Speeds 0, 1, 3, 6 m/s at 1 s steps, on a circle that tightens: accelerations 1, 2, 3.
        let acts = [[1.0, 0.1], [2.0, 0.2], [3.0, 0.3]];
        assert_eq!(
            applied_labels(&acts),
            vec![[2.0, 0.1], [3.0, 0.2], [3.0, 0.3]]
        );
        assert!(applied_labels(&[]).is_empty());
        // On a real track: label k's acceleration is the speed change of step k + 1 → k + 2.
        let s: Vec<TrackState> = (0..6)
            .map(|k| {
                let v = 2.0 + 0.5 * f64::from(k * k);
                TrackState {
                    frame: k,
                    x: f64::from(k),
                    y: 0.0,
                    heading: 0.0,
                    vx: v,
                    vy: 0.0,
                    ax: 0.0,
                    ay: 0.0,
                }
            })
            .collect();
        let (_, act) = estimate_actions(&s, 0.1, 2.8, &ActionLimits::default());
        let labels = applied_labels(&act);
        for k in 0..4 {
            let want = ((s[k + 2].vx - s[k + 1].vx) / 0.1).clamp(-6.0, 3.0);
            assert!((labels[k][0] - want).abs() < 1e-9, "{k}: {labels:?}");
            assert_eq!(labels[k][1], act[k][1]);
        }
    }

    #[test]
    fn the_next_phase_holds_the_next_states_angle() {
        // What the offline stage carried before issue 23: estimate_actions' steer[k] follows
        // the angle of state k + 1 (up to its rear-axle formula), not state k's.
        let dt = 0.1;
        let (states, truth) = plant_track(dt);
        let (next, _) = estimate_actions(&states, dt, 2.8, &ActionLimits::default());
        let err = |shift: usize| {
            (1..states.len() - 2)
                .map(|k| (next[k] - truth[k + shift]).abs())
                .fold(0.0, f64::max)
        };
        let (same, ahead) = (err(0), err(1));
        assert!(ahead < 0.01, "vs state k + 1: {ahead}");
        assert!(same > 3.0 * ahead, "vs state k: {same}, vs k + 1: {ahead}");
    }

    #[test]
    fn standing_holds_the_own_angle_and_a_single_state_gets_zero() {
        let mut s = circle(10.0, 20.0, 8, 0.1);
        for st in s.iter_mut().skip(4) {
            (st.vx, st.vy) = (0.0, 0.0);
        }
        let own = steering_angles(&s, 0.1, 2.8);
        // Step 3 → 4 averages 10 and 0 m/s: still estimated; from step 5 on, held.
        assert!(own[5..].iter().all(|&d| d == own[4]), "{own:?}");
        assert!(own[1] > 0.1);
        assert_eq!(steering_angles(&s[..1], 0.1, 2.8), vec![0.0]);
        assert!(steering_angles(&[], 0.1, 2.8).is_empty());
    }

    #[test]
    fn braking_is_estimated_and_clipped_and_standing_holds_the_wheel() {
        let mut s = circle(10.0, 1e9, 6, 0.1);
        for (k, st) in s.iter_mut().enumerate() {
            let v = (10.0 - 8.0 * k as f64).max(0.0); // -8 m/s², beyond the -6 limit
            st.vx = v;
            st.vy = 0.0;
        }
        let (steer, act) = estimate_actions(&s, 0.1, 2.8, &ActionLimits::default());
        assert_eq!(act[0][0], -6.0, "clipped at the limit");
        assert!(act[0][1].abs() < 1e-5);
        // Standing (from step 2 on): the angle is held, not estimated from a meaningless yaw.
        assert!(steer[2..].iter().all(|&d| d == steer[1]), "{steer:?}");
    }
}
