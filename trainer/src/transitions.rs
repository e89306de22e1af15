//! Observation–action pairs from recorded driving (paper section III-D: "actions estimated from
//! consecutive state transitions"), built with the runtime's own observation builder.
//!
//! - **Actions** ([`estimate_actions`]): at 10 Hz, acceleration `(v[k+1] − v[k]) / dt` from the
//!   speed; the front-wheel angle from the kinematic bicycle, `δ = atan(ω · L / v)` with the yaw
//!   rate `ω` from consecutive headings (held from the previous step below
//!   [`MIN_STEER_SPEED`], where the yaw rate says nothing about the wheels); the steering rate
//!   `(δ[k+1] − δ[k]) / dt`. Both are clipped to the policy's action limits.
//! - **Routes** ([`match_route`]): the route of a [`RouteMap`] whose centre line the track follows
//!   most closely (mean distance over its samples, at most [`MAX_ROUTE_ERROR_M`], and clearly
//!   better than the next, by [`ROUTE_AMBIGUITY_M`]). This needs the
//!   junction's routes: hil_sim's maps give them; for real inD they would come from the
//!   recording's own trajectories (not built yet).
//! - **Observations** ([`observations`]): for one vehicle as the ego, its report added to each
//!   step's [`BevFrame`] (route, role, estimated steering angle) and the observation built by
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
        ActionLimits {
            low: [-6.0, -0.6],
            high: [3.0, 0.6],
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
