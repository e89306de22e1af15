//! The safety filter after the policy. Four checks, in this order, on every CAV's command:
//!
//! 1. **Lane guard**: if the command would take the CAV more than
//!    [`SafetyConfig::lane_limit_m`] from its route's centre line within
//!    [`SafetyConfig::lane_horizon_s`], and tracking the line would stray less, the steering rate
//!    becomes the tracking one (pure pursuit, [`lookahead_m`] ahead, wheels at the pursuit angle
//!    within [`LANE_STEER_TIME_S`], within ±[`SafetyConfig::max_steer_rate`]); the acceleration
//!    is kept. Why: the learned policies steer by time more than by place. After a stop near
//!    the junction they set off at 1–3 m/s turning as they would at speed, cut the corner and
//!    leave the road (the plant's 3 m). That was 80 of 235 failures at 3 CAVs (shipped weights,
//!    seeds 20001–21000), and most failures on unseen maps.
//! 2. **Headway**: a CAV too close behind a vehicle in its lane, and not pulling away, brakes at
//!    least gently ([`SafetyConfig::follow_time_gap_s`]). Why: the policies follow 1–2 m behind
//!    at 6–8 m/s, and when the one ahead brakes hard no brake is late enough to miss. At 3 CAVs
//!    it cut failures from 7.3 to 6.0 % and from 9.7 to 7.7 % (seeds 20001–21000 and
//!    30001–31000), and left 1–2 CAVs within noise.
//! 3. **Clearing**: a CAV inside the junction that has been slower than [`CLEAR_BELOW_MPS`] for
//!    [`SafetyConfig::clear_after_s`] and that the policy gives less than
//!    [`SafetyConfig::clear_accel_mps2`] gets that acceleration, tracking its route's centre
//!    line, when that command keeps [`CLEAR_MARGIN_M`] from every predicted road user. Why: the
//!    policies sometimes leave a CAV standing in the junction with the way clear, commanding
//!    ±0.3 m/s², and the human drivers waiting for it to clear their way then hold the other
//!    CAVs up too: most of the timeouts at 3 CAVs. Clearing cut failures at 1 / 2 / 3 CAVs from
//!    1.0 / 2.7 / 5.9, 1.4 / 2.7 / 6.2 and 1.2 / 2.3 / 5.0 % to 0.9 / 2.3 / 5.2, 1.0 / 2.3 / 5.6
//!    and 0.9 / 2.1 / 4.2 % (seeds 20001–, 30001–, 40001–41000): 38 fewer timeouts and 1 more
//!    collision over the 9,000 episodes. With the conflict check's 0.3 m instead of 1 m it
//!    cleared more often, for 8 more collisions and as many fewer timeouts; without the 3 s wait
//!    it failed 1.2 / 2.3 / 5.8 % on seeds 20001–, with more collisions. The same applies to a
//!    CAV standing [`STALL_BEFORE_ENTRY_M`] or more before its route's junction entry with no
//!    vehicle ahead in its lane within [`STALL_FREE_AHEAD_M`]. Why: traces of timeouts showed the
//!    policy leaving CAVs standing for a minute on the open approach, 30 m out, beside cars
//!    parked on the shoulder. It cut failures at 1 / 2 / 3 CAVs from 203 to 131 of 9,000 and
//!    from 149 to 110 of 6,000 (seeds 20001–, 30001–, 40001– and 50001–, 60001–61000; timeouts
//!    146 → 73 and 104 → 70, collisions level); from 12 m before the entry: 157 and 123, from
//!    4 m: 133.
//! 4. **Conflict check**: the command (with the earlier checks' changes) is replaced by
//!    braking when it leads into a predicted conflict that braking can still avoid or put off.
//!
//! **The CAVs are coordinated**: the RSU commands them all, so it checks them one after another,
//! the CAV furthest along its route past the junction entry first (then by command index). A CAV
//! is predicted by its plan: the final command of one checked before it, braking for one checked
//! after it (which therefore yields), and a CAV whose command conflicts with the plan of one
//! checked before it brakes even where braking cannot avoid every conflict. Why: predicted at
//! constant speed as human drivers were, two CAVs meeting in the junction each saw the other
//! drive into it whatever it did, so both were left alone as unavoidable and crept into each
//! other; that was 13 of 60 failures at 3 CAVs (seeds 20001–21000). Coordinated, CAV–CAV
//! collisions fell from 13 / 13 / 13 to 6 / 1 / 1 on seeds 20001–, 30001– and 40001–41000, and
//! failures at 2 / 3 CAVs from 2.4 / 6.0, 3.2 / 7.7 and 2.9 / 5.4 % to 2.7 / 5.9, 2.7 / 6.2 and
//! 2.3 / 5.0 %.
//!
//! Prediction, over [`SafetyConfig::horizon_s`] in steps of [`SafetyConfig::step_s`]:
//! - a vehicle on one or more of the map's routes (within [`ROUTE_MATCH_M`] of the centre line,
//!   heading within [`ROUTE_MATCH_RAD`], at least [`ROUTE_MIN_SPEED_MPS`]) is predicted along
//!   each of them at its speed, keeping its offset from the line: one hypothesis per route, a
//!   conflict with any counts. Why: a car approaching the junction was predicted straight on
//!   until it began to turn, and by then a CAV that had crept past its stop line stood in the
//!   turn's sweep (about half the collisions with cars at 3 CAVs). Along the routes, failures at
//!   1 CAV fell from 28 to 23 of 3,000 and at 2–3 CAVs stayed level, 217 to 214 of 6,000 (seeds
//!   20001–, 30001–, 40001–41000); also predicting those vehicles at constant yaw rate was worse
//!   (31 and 219). A turning route is left out for a vehicle too fast to take it: faster than
//!   it could brake at [`TURN_DECEL_MPS2`] by the junction entry to the turn's speed
//!   `√(`[`TURN_LAT_ACCEL_MPS2`]` / κ_max)` (`rule-bev` reads intent the same way). Why: a car
//!   at 9–12 m/s on the main road, predicted also turning left at that speed, swept the place
//!   a braking CAV would stop in, so braking "could not avoid" the conflict and the CAV was left
//!   to drive into the car going straight on (2 of 3 collisions at 1 CAV, seeds 1–1000).
//!   Failures at 1 / 2 / 3 CAVs went from 0.6 / 1.8 / 4.1, 0.9 / 2.5 / 5.8, 0.8 / 2.0 / 3.7 %
//!   to 0.6 / 1.3 / 3.7, 0.9 / 2.2 / 5.3, 0.6 / 1.7 / 3.5 % (seeds 20001–, 30001–,
//!   40001–41000: 222 → 198 of 9,000);
//! - a road user slower than [`STILL_BELOW_MPS`] stands. Why: the BEV's velocity noise (the
//!   plant's is 0.2 m/s an axis) makes a standing car look as if it crept at up to 0.6 m/s, and
//!   predicted creeping into a CAV's path it made the filter hold the CAV (seed 20414: a CAV
//!   held for a minute in the junction beside a car that was waiting for it) or left a CAV
//!   alone as unavoidable. Over seeds 20001–25000 and 30001–35000 at 1 / 2 / 3 CAVs (30,000
//!   episodes), collisions went from 254 to 210 and timeouts from 271 to 304 (failures 525 →
//!   514); with the contact rule below, from 233 / 278 to 203 / 302 (511 → 505); at 0.7 m/s,
//!   206 / 309;
//! - every other BEV road user keeps its perceived speed and its yaw rate: the change of its
//!   heading over the last [`YAW_BASELINE_S`] of frames the filter has seen (none for
//!   pedestrians and below [`YAW_MIN_SPEED_MPS`]; at most [`MAX_YAW_RATE`], and the turn ends
//!   after [`MAX_TURN_RAD`]). At constant velocity (the first version) a car turning at the
//!   junction was predicted straight on: the filter let CAVs creep into its arc and braked them
//!   for cars turning away. The yaw rates cut failures at 1 / 2 / 3 CAVs from 2.1 / 3.8 / 8.7 %
//!   to 0.9 / 2.4 / 7.3 % (shipped weights, seeds 20001–21000);
//! - the CAV follows a kinematic bicycle from its BEV pose and speed and its reported steering
//!   angle, under the command held (speed never below zero, steering angle within
//!   ±[`SafetyConfig::max_steer`]); under the lane guard, its steering rate is re-taken at every
//!   step, as the guard re-takes it every tick;
//! - a vehicle is its oriented box (the plant's collision shape), a pedestrian a disc of
//!   [`PEDESTRIAN_RADIUS_M`]; a conflict is the CAV's box coming closer than
//!   [`SafetyConfig::margin_m`] to another body (separating axes for two boxes, distance to the
//!   box for a disc). Discs covering a car's halves (the first version) reach 0.5 m beyond its
//!   sides, so a car parked on the shoulder, 2.9 m from the lane's centre, blocked the lane: the
//!   filter braked the CAV to a stop beside it and held it there until the episode timed out.
//!
//! The CAV's box coming closer than the margin counts as a conflict, except with a body already
//! that close now: then coming closer than [`INNER_MARGIN_M`] does, or for one closer still
//! touching it (else every plan beside a standing car conflicts and a CAV creeping into it is
//! left alone as unavoidable).
//!
//! If the command's prediction has a conflict and the braking plan (deceleration
//! [`SafetyConfig::brake_mps2`], steering held) has none, or meets its first conflict at a later
//! prediction step, the command becomes that braking plan. If braking meets a conflict as soon,
//! the command is left alone and counted as unavoidable (braking would not help, and the policy
//! may be steering or accelerating out of it). Why "later" too: when braking could not avoid
//! every conflict the command was left alone (the first version), and CAVs crept on at
//! 0.5–1.5 m/s into cars turning across them; braking to put the contact off cut collisions at
//! 1 / 2 / 3 CAVs from 92 to 57 of 9,000 episodes and from 68 to 45 of 6,000 (seeds 20001–,
//! 30001–, 40001– and 50001–, 60001–61000), for more timeouts (106 → 146, 80 → 104): the
//! failure rate stayed level (198 → 203, 148 → 149), the share of collisions in it fell from 46
//! to 29 %. If braking meets a conflict as soon within the margins, the two are compared once
//! more at contact (margin 0): braking still wins if it touches later than the command, or not
//! at all. Why: traces showed CAVs creeping at 0.5–1 m/s past a standing CAV, already within
//! 0.1 m of it, left alone as unavoidable because they came too close in the first step
//! whatever they did (in those two seeds, 20811 and 20962, the standing rule above is what
//! made the difference). Over seeds 20001–25000 and 30001–35000 at 1 / 2 / 3 CAVs (30,000
//! episodes), collisions went from 254 to 233 and timeouts from 271 to 278; on top of the
//! standing rule, from 210 / 304 to 203 / 302. Fallback
//! commands are checked too: the fallback's gentle braking may not be enough, and then the harder
//! brake replaces it. Road users that cannot reach the CAV within the horizon at their speeds are
//! skipped before any prediction, and so are vehicles following the CAV in its lane (behind its
//! rear bumper, within 45° of its heading, across by at most the two half widths plus
//! [`FOLLOWER_LATERAL_M`]): the rear is theirs to watch. Every command any of these checks
//! changed is flagged [`flags::SAFETY_OVERRIDE`]. The filter allocates nothing.

use crate::geometry::{wrap_angle, JunctionGeometry, RoutePath};
use crate::wire::{flags, BevFrame, BevObject, CavCommand, CommandFrame, ObjectClass, MAX_CAVS};

/// Radius of a pedestrian's disc, m.
pub const PEDESTRIAN_RADIUS_M: f32 = 0.5;

/// The filter's settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SafetyConfig {
    /// Whether the filter is on (off for evaluating the bare policy).
    pub enabled: bool,
    /// Prediction horizon, s.
    pub horizon_s: f32,
    /// Prediction step, s.
    pub step_s: f32,
    /// Deceleration of the braking plan, m/s² (positive).
    pub brake_mps2: f32,
    /// Extra clearance between two bodies (vehicles' boxes, pedestrians' discs), m.
    pub margin_m: f32,
    /// The CAVs' wheelbase, m.
    pub wheelbase_m: f32,
    /// The CAVs' largest steering angle, rad.
    pub max_steer: f32,
    /// The CAVs' largest steering rate, rad/s (the lane guard's correction stays within it).
    pub max_steer_rate: f32,
    /// Lane guard: the largest offset from the route's centre line, m, that a command may lead
    /// to within [`SafetyConfig::lane_horizon_s`]; beyond it the steering rate is replaced by one
    /// that tracks the centre line (pure pursuit). Infinite switches the guard off.
    pub lane_limit_m: f32,
    /// The lane guard's prediction horizon, s.
    pub lane_horizon_s: f32,
    /// Headway: a CAV faster than 1 m/s not pulling away from a vehicle ahead in its lane, with
    /// less than [`SafetyConfig::follow_min_gap_m`] + this many seconds of its speed between
    /// them (bumper to bumper), brakes at [`SafetyConfig::follow_brake_mps2`] or harder. 0
    /// switches it off.
    pub follow_time_gap_s: f32,
    /// Headway: the gap that is kept at any speed, m.
    pub follow_min_gap_m: f32,
    /// Headway: the deceleration it holds a CAV to, m/s² (positive).
    pub follow_brake_mps2: f32,
    /// Clearing: a CAV inside the junction (past its route's entry, before its exit), or well
    /// before it with its lane free ([`STALL_BEFORE_ENTRY_M`]), slower than [`CLEAR_BELOW_MPS`]
    /// that the policy gives less than this acceleration, m/s², gets it, tracking its route,
    /// when that has no predicted conflict. 0 switches it off.
    pub clear_accel_mps2: f32,
    /// Clearing: how long the CAV must have been slower than [`CLEAR_BELOW_MPS`] first, s.
    pub clear_after_s: f32,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        SafetyConfig {
            enabled: true,
            horizon_s: 2.0,
            step_s: 0.1,
            brake_mps2: 6.0,
            margin_m: 0.3,
            wheelbase_m: 2.8,
            max_steer: 0.6,
            max_steer_rate: 0.6,
            lane_limit_m: 0.5,
            lane_horizon_s: 2.0,
            follow_time_gap_s: 0.8,
            follow_min_gap_m: 2.0,
            follow_brake_mps2: 2.0,
            clear_accel_mps2: 1.0,
            clear_after_s: 3.0,
        }
    }
}

/// What the filter did in one tick.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SafetyOutcome {
    /// Commands replaced by braking (the conflict check's, or the headway's).
    pub overrides: u8,
    /// Commands left alone with a conflict that braking could neither avoid nor put off.
    pub unavoidable: u8,
    /// Commands whose steering rate the lane guard replaced.
    pub lane_corrections: u8,
    /// Commands of CAVs standing in the junction raised to [`SafetyConfig::clear_accel_mps2`].
    pub clearings: u8,
}

/// Why a filter setting was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SafetyError {
    /// A setting is NaN, infinite, zero or negative where it must be positive.
    BadSetting(&'static str),
}

impl core::fmt::Display for SafetyError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            SafetyError::BadSetting(name) => {
                write!(
                    f,
                    "safety filter setting {name} must be finite and positive"
                )
            }
        }
    }
}

impl std::error::Error for SafetyError {}

/// Most prediction steps (horizon / step).
pub const MAX_STEPS: usize = 64;

/// A road user's shape at one instant: an oriented box (vehicles, as the plant's collision check
/// uses) or a disc (pedestrians).
#[derive(Clone, Copy, Debug)]
struct Body {
    /// Centre, m.
    c: [f32; 2],
    /// Unit vector along the heading.
    u: [f32; 2],
    /// Half length and half width, m; for a disc, both are its radius.
    half: [f32; 2],
    disc: bool,
}

impl Body {
    const EMPTY: Body = Body {
        c: [0.0; 2],
        u: [1.0, 0.0],
        half: [0.0; 2],
        disc: true,
    };

    /// The same body moved by `d`.
    fn shifted(mut self, d: [f32; 2]) -> Body {
        self.c = [self.c[0] + d[0], self.c[1] + d[1]];
        self
    }

    /// Half the extent of this body along the unit axis `a`.
    fn radius_along(&self, a: [f32; 2]) -> f32 {
        if self.disc {
            return self.half[0];
        }
        let along = (self.u[0] * a[0] + self.u[1] * a[1]).abs();
        let across = (self.u[1] * a[0] - self.u[0] * a[1]).abs();
        self.half[0] * along + self.half[1] * across
    }

    /// Distance from `p` to the box (0 inside); only for boxes.
    fn box_distance(&self, p: [f32; 2]) -> f32 {
        let (dx, dy) = (p[0] - self.c[0], p[1] - self.c[1]);
        let along = (dx * self.u[0] + dy * self.u[1]).abs() - self.half[0];
        let across = (dy * self.u[0] - dx * self.u[1]).abs() - self.half[1];
        along.max(0.0).hypot(across.max(0.0))
    }
}

fn body(x: f32, y: f32, heading: f32, length: f32, width: f32, pedestrian: bool) -> Body {
    if pedestrian {
        return Body {
            c: [x, y],
            u: [1.0, 0.0],
            half: [PEDESTRIAN_RADIUS_M; 2],
            disc: true,
        };
    }
    Body {
        c: [x, y],
        u: [heading.cos(), heading.sin()],
        half: [length.max(0.5) / 2.0, width.max(0.5) / 2.0],
        disc: false,
    }
}

/// Whether `a` (a box, the CAV) and `b` come closer than `margin`: the separating-axis test on
/// `a` grown by `margin` for two boxes, the distance from the disc's centre for a disc.
fn overlap(a: &Body, b: &Body, margin: f32) -> bool {
    if b.disc {
        return a.box_distance(b.c) < b.half[0] + margin;
    }
    let grown = Body {
        half: [a.half[0] + margin, a.half[1] + margin],
        ..*a
    };
    let d = [b.c[0] - a.c[0], b.c[1] - a.c[1]];
    [a.u, [-a.u[1], a.u[0]], b.u, [-b.u[1], b.u[0]]]
        .iter()
        .all(|&ax| {
            (d[0] * ax[0] + d[1] * ax[1]).abs() < grown.radius_along(ax) + b.radius_along(ax)
        })
}

/// Whether vehicle `o` follows `ego` in its lane: its centre behind `ego`'s rear bumper, within
/// the two half widths plus [`FOLLOWER_LATERAL_M`] of `ego`'s axis, heading within 45° of `ego`'s.
/// The filter leaves such a vehicle to keep its own distance (the rear is the follower's to
/// watch, as in RSS): counting it, a follower closing in made the braking plan conflict too, so
/// the filter let a CAV drive on into a car standing ahead of it.
fn follows(ego: &BevObject, o: &BevObject) -> bool {
    in_lane(ego, o).is_some_and(|along| along < -ego.length / 2.0)
}

/// Where vehicle `o` is along `ego`'s axis, m (its centre; positive ahead), if it is in `ego`'s
/// lane: within the two half widths plus [`FOLLOWER_LATERAL_M`] of the axis, heading within 45°
/// of `ego`'s. `None` for pedestrians.
fn in_lane(ego: &BevObject, o: &BevObject) -> Option<f32> {
    if o.class == ObjectClass::Pedestrian as u8 {
        return None;
    }
    let (c, s) = (ego.heading.cos(), ego.heading.sin());
    let (dx, dy) = (o.x - ego.x, o.y - ego.y);
    let along = dx * c + dy * s;
    let across = dy * c - dx * s;
    let aligned = (o.heading - ego.heading).cos() > core::f32::consts::FRAC_1_SQRT_2;
    (aligned && across.abs() < (ego.width + o.width) / 2.0 + FOLLOWER_LATERAL_M).then_some(along)
}

/// Clearing acts on CAVs slower than this, m/s. 2 against 1 (a CAV crawling through the
/// junction is cleared too): 0.6 / 2.0 / 4.4, 0.9 / 2.8 / 6.1, 0.8 / 2.0 / 3.8 % →
/// 0.6 / 1.8 / 4.1, 0.9 / 2.5 / 5.8, 0.8 / 2.0 / 3.7 % at 1 / 2 / 3 CAVs (seeds 20001–, 30001–,
/// 40001–41000), with fewer collisions and timeouts alike; 3 m/s was level with 2.
pub const CLEAR_BELOW_MPS: f32 = 2.0;
/// Clearing also moves a CAV standing this far or farther before its route's junction entry,
/// m, ...
pub const STALL_BEFORE_ENTRY_M: f32 = 8.0;
/// ... with no vehicle ahead in its lane within this gap, m.
pub const STALL_FREE_AHEAD_M: f32 = 10.0;
/// Clearing's command must keep this far from every other road user over the horizon, m.
pub const CLEAR_MARGIN_M: f32 = 1.0;

/// Lateral slack of `follows`'s same-lane test, m.
pub const FOLLOWER_LATERAL_M: f32 = 0.5;

/// The safety filter.
#[derive(Clone, Debug)]
pub struct SafetyFilter {
    cfg: SafetyConfig,
    steps: usize,
    lane_steps: usize,
    near: [Moving; MAX_NEAR],
    /// This tick's route hypotheses: each one's bodies at the prediction steps (`steps` per
    /// hypothesis), for [`Moving::hyp`].
    hyps: Box<[Body]>,
    /// How many of `hyps` this tick has.
    hyp_count: usize,
    /// By object index in the frame: its first hypothesis and how many it has
    /// ([`HYPS_UNKNOWN`]: not made yet this tick).
    obj_hyps: [(u16, u8); crate::wire::MAX_OBJECTS],
    /// The headings of the last [`HISTORY`] frames' objects, for their yaw rates.
    history: [Headings; HISTORY],
    /// The slot of `history` the next frame goes into.
    next: usize,
    /// This tick's CAV plans, by command index: each CAV's bodies over the horizon, under
    /// braking until its command is final, then under that command.
    plans: [[Body; MAX_STEPS]; MAX_CAVS],
    /// How far each plan's centre goes from where the CAV is, m.
    plan_reach: [f32; MAX_CAVS],
    /// Each planned CAV's body now.
    starts: [Body; MAX_CAVS],
    /// By command index: the CAV id and since when (frame stamp, ns) it has been slower than
    /// [`CLEAR_BELOW_MPS`] (id `u32::MAX`: not).
    standing: [(u32, u64); MAX_CAVS],
}

impl SafetyFilter {
    /// A filter with these settings.
    pub fn new(cfg: SafetyConfig) -> Result<SafetyFilter, SafetyError> {
        let check = |v: f32, name| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(SafetyError::BadSetting(name))
            }
        };
        check(cfg.horizon_s, "horizon_s")?;
        check(cfg.step_s, "step_s")?;
        check(cfg.brake_mps2, "brake_mps2")?;
        check(cfg.wheelbase_m, "wheelbase_m")?;
        check(cfg.max_steer, "max_steer")?;
        check(cfg.max_steer_rate, "max_steer_rate")?;
        check(cfg.lane_horizon_s, "lane_horizon_s")?;
        check(cfg.follow_brake_mps2, "follow_brake_mps2")?;
        if !(cfg.follow_time_gap_s.is_finite() && cfg.follow_time_gap_s >= 0.0) {
            return Err(SafetyError::BadSetting("follow_time_gap_s"));
        }
        if !(cfg.follow_min_gap_m.is_finite() && cfg.follow_min_gap_m >= 0.0) {
            return Err(SafetyError::BadSetting("follow_min_gap_m"));
        }
        if !(cfg.clear_after_s.is_finite() && cfg.clear_after_s >= 0.0) {
            return Err(SafetyError::BadSetting("clear_after_s"));
        }
        if !(cfg.clear_accel_mps2.is_finite() && cfg.clear_accel_mps2 >= 0.0) {
            return Err(SafetyError::BadSetting("clear_accel_mps2"));
        }
        if !(cfg.margin_m.is_finite() && cfg.margin_m >= 0.0) {
            return Err(SafetyError::BadSetting("margin_m"));
        }
        // Infinite is allowed: the lane guard is off.
        if cfg.lane_limit_m.is_nan() || cfg.lane_limit_m <= 0.0 {
            return Err(SafetyError::BadSetting("lane_limit_m"));
        }
        let steps = (cfg.horizon_s / cfg.step_s).ceil() as usize;
        if steps > MAX_STEPS {
            return Err(SafetyError::BadSetting(
                "horizon_s / step_s (at most 64 steps)",
            ));
        }
        let lane_steps = (cfg.lane_horizon_s / cfg.step_s).ceil() as usize;
        if lane_steps > MAX_STEPS {
            return Err(SafetyError::BadSetting(
                "lane_horizon_s / step_s (at most 64 steps)",
            ));
        }
        Ok(SafetyFilter {
            cfg,
            steps,
            lane_steps,
            near: [Moving::EMPTY; MAX_NEAR],
            hyps: vec![Body::EMPTY; MAX_HYPS * steps].into_boxed_slice(),
            hyp_count: 0,
            obj_hyps: [(0, 0); crate::wire::MAX_OBJECTS],
            history: [Headings::EMPTY; HISTORY],
            next: 0,
            plans: [[Body::EMPTY; MAX_STEPS]; MAX_CAVS],
            plan_reach: [0.0; MAX_CAVS],
            starts: [Body::EMPTY; MAX_CAVS],
            standing: [(u32::MAX, 0); MAX_CAVS],
        })
    }

    /// The settings.
    pub fn config(&self) -> &SafetyConfig {
        &self.cfg
    }

    /// Checks every command of `out` (answering `frame`, which has passed validation, on the
    /// junction `map`) and replaces the unsafe ones: the lane guard, the headway, clearing, then
    /// the conflict check on what those left, the CAVs one after another (module docs). Does
    /// nothing when the filter is off.
    pub fn apply(
        &mut self,
        frame: &BevFrame,
        map: &impl JunctionGeometry,
        out: &mut CommandFrame,
    ) -> SafetyOutcome {
        let mut outcome = SafetyOutcome::default();
        if !self.cfg.enabled {
            return outcome;
        }
        let objects = frame.objects();
        let reports = frame.cavs();
        let n = (out.cav_count as usize).min(reports.len()).min(MAX_CAVS);
        // Each commanded CAV's BEV object, and the order they are checked in: first the one
        // furthest along its route past the junction entry (ties: the lower index).
        let mut ego_of: [Option<&BevObject>; MAX_CAVS] = [None; MAX_CAVS];
        let mut route_of: [Option<&RoutePath>; MAX_CAVS] = [None; MAX_CAVS];
        let mut progress = [f32::NEG_INFINITY; MAX_CAVS];
        // The segment of its route each CAV's pose projects to: a hint for the projections of
        // its predicted poses ([`RoutePath::project_near`]).
        let mut segment = [0usize; MAX_CAVS];
        let mut order = [0usize; MAX_CAVS];
        for i in 0..n {
            let r = &reports[i];
            ego_of[i] = objects.iter().find(|o| o.id == r.object_id);
            route_of[i] = map.route(r.route_entry, r.route_exit);
            if let (Some(e), Some(route)) = (ego_of[i], route_of[i]) {
                let p = route.project([e.x, e.y]);
                progress[i] = p.s - route.s_entry();
                segment[i] = p.segment;
            }
            order[i] = i;
            // Insertion sort, stable: fewer than MAX_CAVS entries.
            let mut k = i;
            while k > 0 && progress[order[k - 1]] < progress[order[k]] {
                order.swap(k - 1, k);
                k -= 1;
            }
        }
        // Until its command is final, a CAV is predicted braking: it yields to those checked
        // before it.
        let brake = -self.cfg.brake_mps2;
        for i in 0..n {
            if let Some(e) = ego_of[i] {
                self.plan(i, e, reports[i].steering, brake, Steering::Held(0.0));
            }
        }
        self.hyp_count = 0;
        let m = objects.len();
        self.obj_hyps[..m].fill(HYPS_UNKNOWN);
        let mut done = 0u8;
        for &i in &order[..n] {
            let Some(ego) = ego_of[i] else {
                continue;
            };
            let (cmd, report) = (&mut out.commands[i], &reports[i]);
            let wheel = report.steering;
            let route = route_of[i];
            let mut steering = Steering::Held(cmd.steer_rate);
            if let Some(route) = route {
                if self.keep_lane(ego, wheel, (route, segment[i]), cmd) {
                    steering = Steering::Track(route, segment[i]);
                    cmd.steer_rate = self.pursue(ego, wheel, route, segment[i]);
                    cmd.flags |= flags::SAFETY_OVERRIDE;
                    outcome.lane_corrections += 1;
                }
            }
            let held = self.hold_headway(ego, objects, cmd);
            // Clearing: a CAV standing in the junction that the policy leaves there.
            let clear = self.cfg.clear_accel_mps2;
            let standing = ego.speed() < CLEAR_BELOW_MPS;
            let since = match self.standing[i] {
                (id, t) if standing && id == report.cav_id && t <= frame.stamp_ns => t,
                _ => frame.stamp_ns,
            };
            self.standing[i] = if standing {
                (report.cav_id, since)
            } else {
                (u32::MAX, 0)
            };
            let stood_s = (frame.stamp_ns - since) as f32 * 1e-9;
            let stalled = route.filter(|r| {
                let inside = progress[i] > 0.0 && progress[i] < r.s_exit() - r.s_entry();
                // Well before the junction with its lane free ahead: nothing to wait for (the
                // scan of the lane only for a CAV that has stood long enough).
                let free = || {
                    progress[i] < -STALL_BEFORE_ENTRY_M
                        && !objects.iter().any(|o| {
                            o.id != ego.id
                                && in_lane(ego, o).is_some_and(|along| {
                                    along > 0.0
                                        && along - (ego.length + o.length) / 2.0
                                            < STALL_FREE_AHEAD_M
                                })
                        })
                };
                clear > 0.0
                    && stood_s >= self.cfg.clear_after_s
                    && standing
                    && cmd.accel < clear
                    && (inside || free())
            });
            // Stalled, the command is below `clear`: the reach of both is clear's.
            let reach_accel = if stalled.is_some() { clear } else { cmd.accel };
            let at = (frame.stamp_ns, map);
            let near = self.near_objects(ego, reach_accel, objects, at, &ego_of[..n]);
            let cavs = self.cavs_near(i, ego, reach_accel, &ego_of[..n]);
            if let Some(route) = stalled {
                let wide = |_: &Body| CLEAR_MARGIN_M;
                if self
                    .meets(
                        ego,
                        wheel,
                        clear,
                        Steering::Track(route, segment[i]),
                        (near, cavs),
                        wide,
                    )
                    .is_none()
                {
                    cmd.accel = clear;
                    cmd.steer_rate = self.pursue(ego, wheel, route, segment[i]);
                    cmd.flags |= flags::SAFETY_OVERRIDE;
                    steering = Steering::Track(route, segment[i]);
                    outcome.clearings += 1;
                }
            }
            let mut braked = false;
            if let Some(at) = self.conflict(ego, wheel, cmd.accel, steering, near, cavs) {
                // Braking wins if it puts the first conflict off (or avoids it). A CAV checked
                // before this one planned on it braking: it brakes even where braking meets a
                // conflict as soon.
                let first = cavs & done;
                let braking = self.conflict(ego, wheel, brake, Steering::Held(0.0), near, cavs);
                let mut unavoidable = braking.is_some_and(|b| b <= at)
                    && (first == 0
                        || self
                            .conflict(ego, wheel, cmd.accel, steering, 0, first)
                            .is_none());
                if unavoidable {
                    // As close as soon within the margins: braking still wins if it puts off (or
                    // avoids) contact itself.
                    let touch = |_: &Body| 0.0;
                    let held = Steering::Held(0.0);
                    if let Some(c) =
                        self.meets(ego, wheel, cmd.accel, steering, (near, cavs), touch)
                    {
                        unavoidable = self
                            .meets(ego, wheel, brake, held, (near, cavs), touch)
                            .is_some_and(|b| b <= c);
                    }
                }
                if unavoidable {
                    outcome.unavoidable += 1;
                } else {
                    cmd.accel = brake;
                    cmd.steer_rate = 0.0;
                    cmd.flags |= flags::SAFETY_OVERRIDE;
                    steering = Steering::Held(0.0);
                    braked = true;
                }
            }
            outcome.overrides += u8::from(held || braked);
            self.plan(i, ego, wheel, cmd.accel, steering);
            done |= 1 << i;
        }
        self.remember(frame);
        outcome
    }

    /// Keeps in `self.plans[i]` CAV `ego`'s bodies over the horizon under `accel` and
    /// `steering`, and in `self.plan_reach[i]` how far from its centre now they go.
    fn plan(&mut self, i: usize, ego: &BevObject, wheel: f32, accel: f32, steering: Steering<'_>) {
        let mut bodies = [Body::EMPTY; MAX_STEPS];
        let mut reach = 0.0f32;
        for (k, (_, b)) in self
            .rollout(ego, wheel, accel, steering, self.steps)
            .enumerate()
        {
            reach = reach.max((b.c[0] - ego.x).hypot(b.c[1] - ego.y));
            bodies[k] = b;
        }
        self.plans[i] = bodies;
        self.plan_reach[i] = reach;
        self.starts[i] = body(ego.x, ego.y, ego.heading, ego.length, ego.width, false);
    }

    /// The CAVs (a bit per index of `cavs`) whose plans could meet CAV `i` (`ego`) within the
    /// horizon when it accelerates at most at `accel`: not `ego`, not following it in its lane.
    fn cavs_near(&self, i: usize, ego: &BevObject, accel: f32, cavs: &[Option<&BevObject>]) -> u8 {
        let h = self.cfg.horizon_s;
        let reach = (ego.speed() + accel.max(0.0) * h) * h + ego.length.hypot(ego.width) / 2.0;
        let mut mask = 0u8;
        for (j, o) in cavs.iter().enumerate() {
            let Some(o) = o else {
                continue;
            };
            let r = reach + self.plan_reach[j] + o.length.hypot(o.width) / 2.0 + self.cfg.margin_m;
            let (dx, dy) = (o.x - ego.x, o.y - ego.y);
            if j != i && dx * dx + dy * dy <= r * r && !follows(ego, o) {
                mask |= 1 << j;
            }
        }
        mask
    }

    /// Headway (see [`SafetyConfig::follow_time_gap_s`]): lowers `cmd`'s acceleration to
    /// −[`SafetyConfig::follow_brake_mps2`] when `ego` is too close behind a vehicle in its lane
    /// and not pulling away from it; returns whether it did.
    fn hold_headway(&self, ego: &BevObject, objects: &[BevObject], cmd: &mut CavCommand) -> bool {
        let v = ego.speed();
        let hold = -self.cfg.follow_brake_mps2;
        if self.cfg.follow_time_gap_s == 0.0 || v <= 1.0 || cmd.accel <= hold {
            return false;
        }
        let (c, s) = (ego.heading.cos(), ego.heading.sin());
        let keep = self.cfg.follow_min_gap_m + self.cfg.follow_time_gap_s * v;
        let too_close = objects.iter().any(|o| {
            o.id != ego.id
                && in_lane(ego, o).is_some_and(|along| {
                    let gap = along - (ego.length + o.length) / 2.0;
                    along > ego.length / 2.0 && gap < keep && v - (o.vx * c + o.vy * s) > -0.5
                })
        });
        if too_close {
            cmd.accel = hold;
            cmd.flags |= flags::SAFETY_OVERRIDE;
        }
        too_close
    }

    /// Keeps `frame`'s object headings as the newest of [`HISTORY`]; a frame older than the
    /// newest kept (a new stream, or a new episode) clears what was kept.
    fn remember(&mut self, frame: &BevFrame) {
        let newest = &self.history[(self.next + HISTORY - 1) % HISTORY];
        if newest.count > 0 && frame.stamp_ns <= newest.stamp_ns {
            if frame.stamp_ns == newest.stamp_ns {
                return;
            }
            for h in &mut self.history {
                h.count = 0;
            }
        }
        let h = &mut self.history[self.next];
        h.stamp_ns = frame.stamp_ns;
        h.count = 0;
        for o in frame.objects() {
            h.of[h.count] = (o.id, o.heading);
            h.count += 1;
        }
        self.next = (self.next + 1) % HISTORY;
    }

    /// `o`'s yaw rate, rad/s, from its heading now and in the oldest kept frame at most
    /// [`YAW_BASELINE_S`] old and at least half that (0 when there is none, or `o` moves slower
    /// than [`YAW_MIN_SPEED_MPS`]); within ±[`MAX_YAW_RATE`].
    fn yaw_rate(&self, o: &BevObject, now_ns: u64) -> f32 {
        if o.speed() < YAW_MIN_SPEED_MPS {
            return 0.0;
        }
        let span_ns = (YAW_BASELINE_S * 1e9) as u64;
        for k in 0..HISTORY {
            let h = &self.history[(self.next + k) % HISTORY];
            if h.count == 0 || h.stamp_ns >= now_ns || now_ns - h.stamp_ns > span_ns {
                continue;
            }
            let dt_ns = now_ns - h.stamp_ns;
            if dt_ns < span_ns / 2 {
                return 0.0;
            }
            if let Some(&(_, before)) = h.of[..h.count].iter().find(|(id, _)| *id == o.id) {
                let dt = dt_ns as f32 * 1e-9;
                return (wrap_angle(o.heading - before) / dt).clamp(-MAX_YAW_RATE, MAX_YAW_RATE);
            }
        }
        0.0
    }

    /// This tick's route hypotheses of vehicle `o` (not a commanded CAV), made on first use: the
    /// map's routes it is on (within [`ROUTE_MATCH_M`] of the centre line, heading within
    /// [`ROUTE_MATCH_RAD`] of it; at most [`MAX_ROUTE_HYPS`]) if it moves at least
    /// [`ROUTE_MIN_SPEED_MPS`], each predicted at its speed keeping its offset from the line.
    /// Returns the first hypothesis and how many.
    fn route_hypotheses(
        &mut self,
        oi: usize,
        o: &BevObject,
        map: &impl JunctionGeometry,
    ) -> (u16, u8) {
        if self.obj_hyps[oi] != HYPS_UNKNOWN {
            return self.obj_hyps[oi];
        }
        self.obj_hyps[oi] = (0, 0);
        let v = o.speed();
        if o.class == ObjectClass::Pedestrian as u8 || v < ROUTE_MIN_SPEED_MPS {
            return (0, 0);
        }
        let (steps, dt) = (self.steps, self.cfg.step_s);
        let mut line = [([0.0f32; 2], 0.0f32); MAX_STEPS];
        let first = self.hyp_count;
        for k in 0..map.route_count() {
            if self.hyp_count - first >= MAX_ROUTE_HYPS || self.hyp_count >= MAX_HYPS {
                break;
            }
            let Some(route) = map.route_by_index(k) else {
                continue;
            };
            if !route.may_be_within([o.x, o.y], ROUTE_MATCH_M) {
                continue;
            }
            let p = route.project([o.x, o.y]);
            if p.lateral.abs() > ROUTE_MATCH_M
                || wrap_angle(o.heading - p.heading).abs() > ROUTE_MATCH_RAD
                || p.s >= route.length()
            {
                continue;
            }
            // Approaching too fast to brake to the turn's speed by the entry: not turning.
            let to_entry = route.s_entry() - p.s - o.length / 2.0;
            let k = route.max_curvature();
            if k > 0.0
                && v * v
                    > TURN_LAT_ACCEL_MPS2 / k
                        + 2.0 * TURN_DECEL_MPS2 * to_entry.max(0.0)
                        + TURN_SPEED_SLACK
            {
                continue;
            }
            route.walk(p.s, v * dt, &mut line[..steps]);
            let out = &mut self.hyps[self.hyp_count * steps..][..steps];
            for (b, &(c, h)) in out.iter_mut().zip(&line[..steps]) {
                let (sin, cos) = h.sin_cos();
                let (x, y) = (c[0] - p.lateral * sin, c[1] + p.lateral * cos);
                *b = body(x, y, h, o.length, o.width, false);
            }
            self.hyp_count += 1;
        }
        self.obj_hyps[oi] = (first as u16, (self.hyp_count - first) as u8);
        self.obj_hyps[oi]
    }

    /// Keeps in `self.near` the bodies (at time 0) and predictions of the objects that could meet
    /// `ego` within the horizon when it accelerates at most at `accel`, leaving out the commanded
    /// CAVs `cavs` (predicted by their plans); a vehicle on routes of the map once per route
    /// (this tick's route hypotheses), others at constant speed and yaw rate. Returns how many.
    fn near_objects(
        &mut self,
        ego: &BevObject,
        accel: f32,
        objects: &[BevObject],
        (stamp_ns, map): (u64, &impl JunctionGeometry),
        cavs: &[Option<&BevObject>],
    ) -> usize {
        let h = self.cfg.horizon_s;
        let ego_speed = ego.speed() + accel.max(0.0) * h;
        let ego_half = ego.length.hypot(ego.width) / 2.0;
        let mut n = 0;
        for (oi, o) in objects.iter().enumerate() {
            if o.id == ego.id || cavs.iter().flatten().any(|c| c.id == o.id) {
                continue;
            }
            let reach = (ego_speed + o.speed()) * h
                + ego_half
                + o.length.hypot(o.width) / 2.0
                + self.cfg.margin_m
                + 2.0 * PEDESTRIAN_RADIUS_M;
            let (dx, dy) = (o.x - ego.x, o.y - ego.y);
            if dx * dx + dy * dy > reach * reach || follows(ego, o) {
                continue;
            }
            let ped = o.class == ObjectClass::Pedestrian as u8;
            let b = body(o.x, o.y, o.heading, o.length, o.width, ped);
            let (first, count) = self.route_hypotheses(oi, o, map);
            if count > 0 {
                for k in 0..count as u16 {
                    self.near[n] = Moving {
                        body: b,
                        vel: [o.vx, o.vy],
                        yaw: 0.0,
                        hyp: first + k,
                    };
                    n += 1;
                }
                continue;
            }
            let yaw = if ped { 0.0 } else { self.yaw_rate(o, stamp_ns) };
            // Slower than the BEV's noise lets tell from standing: standing.
            let still = o.speed() < STILL_BELOW_MPS;
            self.near[n] = Moving {
                body: b,
                vel: if still { [0.0; 2] } else { [o.vx, o.vy] },
                yaw,
                hyp: NO_HYP,
            };
            n += 1;
        }
        n
    }

    /// `m`'s body at prediction step `k` (time `t`).
    fn body_at(&self, m: &Moving, k: usize, t: f32) -> Body {
        if m.hyp == NO_HYP {
            m.at(t)
        } else {
            self.hyps[m.hyp as usize * self.steps + k]
        }
    }

    /// Whether `ego` under `accel` and `steering` meets any of the `near` kept objects or the
    /// plans of the CAVs in the bit mask `cavs`: comes closer than the margin to one; to one
    /// already that close, closer than [`INNER_MARGIN_M`]; to one closer still, touches it (else
    /// every plan near a standing car would conflict, and a CAV creeping into it would be left
    /// alone as unavoidable).
    fn conflict(
        &self,
        ego: &BevObject,
        wheel: f32,
        accel: f32,
        steering: Steering<'_>,
        near: usize,
        cavs: u8,
    ) -> Option<usize> {
        let now = body(ego.x, ego.y, ego.heading, ego.length, ego.width, false);
        let margin = |b: &Body| {
            if !overlap(&now, b, self.cfg.margin_m) {
                self.cfg.margin_m
            } else if !overlap(&now, b, INNER_MARGIN_M) {
                INNER_MARGIN_M
            } else {
                0.0
            }
        };
        self.meets(ego, wheel, accel, steering, (near, cavs), margin)
    }

    /// The first prediction step at which `ego` under `accel` and `steering` comes closer to
    /// one of the `near` kept objects or the plans of the CAVs in the bit mask `cavs` than
    /// `margin` of its body now, if any.
    fn meets(
        &self,
        ego: &BevObject,
        wheel: f32,
        accel: f32,
        steering: Steering<'_>,
        (near, cavs): (usize, u8),
        margin: impl Fn(&Body) -> f32,
    ) -> Option<usize> {
        if near == 0 && cavs == 0 {
            return None;
        }
        let mut near_margin = [0.0f32; MAX_NEAR];
        for (m, n) in self.near[..near].iter().zip(near_margin.iter_mut()) {
            *n = margin(&m.body);
        }
        let mut cav_margin = [0.0f32; MAX_CAVS];
        for (j, c) in cav_margin.iter_mut().enumerate() {
            if cavs & (1 << j) != 0 {
                *c = margin(&self.starts[j]);
            }
        }
        self.rollout(ego, wheel, accel, steering, self.steps)
            .enumerate()
            .position(|(k, (t, me))| {
                self.near[..near]
                    .iter()
                    .zip(&near_margin)
                    .any(|(m, &d)| overlap(&me, &self.body_at(m, k, t), d))
                    || (0..MAX_CAVS).any(|j| {
                        cavs & (1 << j) != 0 && overlap(&me, &self.plans[j][k], cav_margin[j])
                    })
            })
    }

    /// The lane guard: whether `ego` under `cmd` would stray more than
    /// [`SafetyConfig::lane_limit_m`] from `route`'s centre line within
    /// [`SafetyConfig::lane_horizon_s`], and tracking the line strays less. `segment`: the one
    /// `ego`'s pose projects to (a hint).
    fn keep_lane(
        &self,
        ego: &BevObject,
        wheel: f32,
        (route, segment): (&RoutePath, usize),
        cmd: &CavCommand,
    ) -> bool {
        if !self.cfg.lane_limit_m.is_finite() {
            return false;
        }
        let stray = |steering| {
            // Each step's projection starts from the last one's segment (the same result).
            let mut near = segment;
            self.rollout(ego, wheel, cmd.accel, steering, self.lane_steps)
                .map(|(_, me)| {
                    let p = route.project_near(me.c, near);
                    near = p.segment;
                    p.lateral.abs()
                })
                .fold(0.0f32, f32::max)
        };
        let planned = stray(Steering::Held(cmd.steer_rate));
        planned > self.cfg.lane_limit_m && stray(Steering::Track(route, segment)) < planned
    }

    /// [`SafetyFilter::tracking_rate`] from `ego`'s BEV pose and speed.
    fn pursue(&self, ego: &BevObject, wheel: f32, route: &RoutePath, segment: usize) -> f32 {
        self.tracking_rate(
            (ego.x, ego.y, ego.heading, ego.speed()),
            wheel,
            route,
            segment,
        )
        .0
    }

    /// The steering rate that turns the wheels from `wheel`, within [`LANE_STEER_TIME_S`], to the
    /// pure-pursuit angle towards `route`'s centre line [`lookahead_m`] ahead of a CAV at pose
    /// `(x, y, heading, speed)`; within the steering limits. With the segment the pose projects
    /// to, for the next call: `near` is a segment at or next to it (a hint,
    /// [`RoutePath::project_near`]; any is correct).
    fn tracking_rate(
        &self,
        (x, y, heading, v): (f32, f32, f32, f32),
        wheel: f32,
        route: &RoutePath,
        near: usize,
    ) -> (f32, usize) {
        let ld = lookahead_m(v);
        let p = route.project_near([x, y], near);
        let s = p.s;
        let (target, _) = route.point_at(s + ld);
        let (dx, dy) = (target[0] - x, target[1] - y);
        let alpha = wrap_angle(dy.atan2(dx) - heading);
        let d = dx.hypot(dy).max(1.0);
        let max = self.cfg.max_steer;
        let want = (2.0 * self.cfg.wheelbase_m * alpha.sin() / d)
            .atan()
            .clamp(-max, max);
        let rate = self.cfg.max_steer_rate;
        (
            ((want - wheel) / LANE_STEER_TIME_S).clamp(-rate, rate),
            p.segment,
        )
    }

    /// The CAV's bodies at `step_s`, `2 step_s`, … `steps step_s` under `accel` and `steering`:
    /// a kinematic bicycle on the rear axle from its BEV pose and speed and its reported steering
    /// angle `wheel`; speed never below zero, steering angle within ±[`SafetyConfig::max_steer`].
    fn rollout<'a>(
        &'a self,
        ego: &'a BevObject,
        wheel: f32,
        accel: f32,
        mut steering: Steering<'a>,
        steps: usize,
    ) -> impl Iterator<Item = (f32, Body)> + 'a {
        let (dt, max, wheelbase) = (self.cfg.step_s, self.cfg.max_steer, self.cfg.wheelbase_m);
        let mut state = (
            ego.x,
            ego.y,
            ego.heading,
            ego.speed(),
            wheel.clamp(-max, max),
        );
        (1..=steps).map(move |k| {
            let (x, y, heading, v, steer) = &mut state;
            let rate = match &mut steering {
                Steering::Held(rate) => *rate,
                // Each step's projection starts from the last one's segment.
                Steering::Track(route, near) => {
                    let (rate, seg) =
                        self.tracking_rate((*x, *y, *heading, *v), *steer, route, *near);
                    *near = seg;
                    rate
                }
            };
            *steer = (*steer + rate * dt).clamp(-max, max);
            let v_next = (*v + accel * dt).max(0.0);
            let v_mean = 0.5 * (*v + v_next);
            *heading += v_mean * steer.tan() / wheelbase * dt;
            *x += v_mean * heading.cos() * dt;
            *y += v_mean * heading.sin() * dt;
            *v = v_next;
            let me = body(*x, *y, *heading, ego.length, ego.width, false);
            (k as f32 * dt, me)
        })
    }
}

/// The clearance kept from a body already within the margin, m (closer than this, only
/// touching counts). 0.1 against 0: 3 fewer failures of 9,000 (seeds 20001–, 30001–,
/// 40001–41000 at 1–3 CAVs), CAV–CAV collisions 10 → 7; within noise, and it leaves room for the
/// prediction's error.
pub const INNER_MARGIN_M: f32 = 0.1;

/// Road users slower than this, m/s, are predicted standing.
pub const STILL_BELOW_MPS: f32 = 0.5;

/// Route hypotheses are made for vehicles at least this fast, m/s.
pub const ROUTE_MIN_SPEED_MPS: f32 = 1.0;
/// A vehicle is on a route when within this of its centre line, m ...
pub const ROUTE_MATCH_M: f32 = 1.2;
/// ... and heading within this of it, rad.
pub const ROUTE_MATCH_RAD: f32 = 0.6;
/// Most route hypotheses per vehicle.
pub const MAX_ROUTE_HYPS: usize = 3;
/// Lateral acceleration a driver takes a turn at, at most, m/s²: a turning route's speed is
/// `√(this / κ_max)` ([`RoutePath::max_curvature`]). The plant's drivers take 3; 4 leaves every
/// turn of every map at least 0.4 m/s above theirs (hil_sim's `sumo_maps` test checks it), and
/// failed as often as 3 (198 against 200 of 9,000, seeds 20001–, 30001–, 40001–41000).
pub const TURN_LAT_ACCEL_MPS2: f32 = 4.0;
/// Deceleration a driver still brakes at to a turn's speed before the junction entry, m/s².
pub const TURN_DECEL_MPS2: f32 = 3.0;
/// Slack of the turn-speed test on the squared speed, m²/s².
pub const TURN_SPEED_SLACK: f32 = 1.0;
/// Most route hypotheses per tick (vehicles beyond them are predicted at constant speed and
/// yaw rate).
pub const MAX_HYPS: usize = 96;
/// Capacity of the filter's near road users: every object, each with its hypotheses.
const MAX_NEAR: usize = crate::wire::MAX_OBJECTS * MAX_ROUTE_HYPS;

/// Frames of object headings the filter keeps for yaw rates.
pub const HISTORY: usize = 8;
/// How far back the yaw rate looks, s (the BEV's heading noise, 0.02 rad in the plant, gives
/// 0.04 rad/s of noise over it).
pub const YAW_BASELINE_S: f32 = 0.5;
/// Below this speed an object is predicted without turning, m/s (a standing car's heading is
/// noise).
pub const YAW_MIN_SPEED_MPS: f32 = 1.0;
/// The largest yaw rate the filter predicts with, rad/s.
pub const MAX_YAW_RATE: f32 = 1.0;
/// The most an object is predicted to turn, rad (a turn at a junction ends there).
pub const MAX_TURN_RAD: f32 = core::f32::consts::FRAC_PI_2;

/// One frame's object ids and headings.
#[derive(Clone, Copy, Debug)]
struct Headings {
    stamp_ns: u64,
    of: [(u32, f32); crate::wire::MAX_OBJECTS],
    count: usize,
}

impl Headings {
    const EMPTY: Headings = Headings {
        stamp_ns: 0,
        of: [(0, 0.0); crate::wire::MAX_OBJECTS],
        count: 0,
    };
}

/// A road user as the filter predicts it: its body now, its velocity, and its yaw rate (constant
/// speed and turn rate, the turn ending after [`MAX_TURN_RAD`]).
#[derive(Clone, Copy, Debug)]
struct Moving {
    body: Body,
    vel: [f32; 2],
    yaw: f32,
    /// Its route hypothesis (an index into the tick's hypotheses), or [`NO_HYP`]: predicted
    /// from `vel` and `yaw`.
    hyp: u16,
}

/// An object's route hypotheses not made yet this tick.
const HYPS_UNKNOWN: (u16, u8) = (u16::MAX, u8::MAX);

/// [`Moving::hyp`] of a road user predicted at constant speed and yaw rate.
const NO_HYP: u16 = u16::MAX;

impl Moving {
    const EMPTY: Moving = Moving {
        body: Body::EMPTY,
        vel: [0.0; 2],
        yaw: 0.0,
        hyp: NO_HYP,
    };

    /// Its body after `t` s.
    fn at(&self, t: f32) -> Body {
        let turn = self.yaw * t;
        if turn.abs() < 1e-3 {
            return self.body.shifted([self.vel[0] * t, self.vel[1] * t]);
        }
        // Along an arc until the turn reaches MAX_TURN_RAD, straight on after it.
        let capped = turn.clamp(-MAX_TURN_RAD, MAX_TURN_RAD);
        let t_arc = capped / self.yaw;
        let v = self.vel[0].hypot(self.vel[1]);
        let phi0 = self.vel[1].atan2(self.vel[0]);
        let phi = phi0 + capped;
        let r = v / self.yaw;
        let (s0, c0) = phi0.sin_cos();
        let (s1, c1) = phi.sin_cos();
        let straight = v * (t - t_arc);
        let d = [r * (s1 - s0) + straight * c1, r * (c0 - c1) + straight * s1];
        let mut b = self.body.shifted(d);
        let (s, c) = capped.sin_cos();
        b.u = [b.u[0] * c - b.u[1] * s, b.u[0] * s + b.u[1] * c];
        b
    }
}

/// How a predicted CAV steers.
#[derive(Clone, Copy)]
enum Steering<'r> {
    /// At a steering rate held over the horizon (a command as sent).
    Held(f32),
    /// Tracking the route's centre line, the rate re-taken every step (the lane guard, which
    /// re-takes it every tick).
    /// With a segment at or next to the one the CAV's pose projects to (a hint; any is
    /// correct).
    Track(&'r RoutePath, usize),
}

/// How soon the lane guard wants the wheels at the tracking angle, s.
pub const LANE_STEER_TIME_S: f32 = 0.3;

/// The lane guard's pure-pursuit look-ahead at speed `v`, m: 4 m plus 0.6 s of travel, at most
/// 12 m.
pub fn lookahead_m(v: f32) -> f32 {
    (4.0 + 0.6 * v).min(12.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::RouteMap;
    use crate::wire::{CavCommand, CavReport};

    fn car(id: u32, x: f32, y: f32, heading: f32, speed: f32) -> BevObject {
        BevObject {
            id,
            class: ObjectClass::Car as u8,
            x,
            y,
            heading,
            vx: speed * heading.cos(),
            vy: speed * heading.sin(),
            length: 4.6,
            width: 1.9,
            quality: 1.0,
            ..BevObject::EMPTY
        }
    }

    /// A CAV (object 1) at the origin heading east at 10 m/s, commanded `accel`, and the others.
    fn scene(accel: f32, others: &[BevObject]) -> (BevFrame, CommandFrame) {
        scene_with(car(1, 0.0, 0.0, 0.0, 10.0), accel, others)
    }

    /// The CAV `ego` (object 1), commanded `accel`, and the others.
    fn scene_with(ego: BevObject, accel: f32, others: &[BevObject]) -> (BevFrame, CommandFrame) {
        let mut f = BevFrame::EMPTY;
        f.push_object(ego).unwrap();
        for o in others {
            f.push_object(*o).unwrap();
        }
        f.push_cav(CavReport {
            cav_id: 7,
            object_id: 1,
            ..CavReport::EMPTY
        })
        .unwrap();
        let mut out = CommandFrame::EMPTY;
        out.cav_count = 1;
        out.commands[0] = CavCommand {
            cav_id: 7,
            flags: 0,
            accel,
            steer_rate: 0.0,
        };
        (f, out)
    }

    fn filter() -> SafetyFilter {
        SafetyFilter::new(SafetyConfig::default()).unwrap()
    }

    /// A junction with one route, entry 0 to exit 1: straight along the x axis.
    fn map() -> RouteMap {
        let mut m =
            RouteMap::new(&[[-5.0, -5.0], [5.0, -5.0], [5.0, 5.0], [-5.0, 5.0]], 2).unwrap();
        let path = RoutePath::new(&[[-100.0, 0.0], [0.0, 0.0], [100.0, 0.0]], 95.0, 105.0).unwrap();
        m.add_route(0, 1, path).unwrap();
        m
    }

    /// [`scene_with`], the CAV on route 0 → 1 and steering `steering`, commanded `steer_rate`.
    fn on_route(ego: BevObject, steering: f32, steer_rate: f32) -> (BevFrame, CommandFrame) {
        let (mut f, mut out) = scene_with(ego, 0.0, &[]);
        f.cavs[0].route_exit = 1;
        f.cavs[0].steering = steering;
        out.commands[0].steer_rate = steer_rate;
        (f, out)
    }

    #[test]
    fn the_lane_guard_steers_a_cav_drifting_off_its_route_back() {
        // 0.5 m left of the line, 0.3 rad off its heading at 10 m/s: in 1 s it would be ~3.4 m
        // out (the plant calls 3 m off the road); the guard's limit is 0.5 m within 2 s.
        let (f, mut out) = on_route(car(1, 0.0, 0.5, 0.3, 10.0), 0.0, 0.0);
        let o = filter().apply(&f, &map(), &mut out);
        assert_eq!((o.lane_corrections, o.overrides), (1, 0));
        let c = out.commands[0];
        assert!(c.steer_rate < 0.0, "steers right, back to the line: {c:?}");
        assert!(c.steer_rate >= -SafetyConfig::default().max_steer_rate);
        assert_eq!(c.accel, 0.0, "the guard leaves the acceleration alone");
        assert_ne!(c.flags & flags::SAFETY_OVERRIDE, 0);
        // Tracking the line from there strays less than holding the wheel straight.
        let filter = filter();
        let route = map().route(0, 1).unwrap().clone();
        let stray = |steering| {
            filter
                .rollout(&f.objects()[0], 0.0, 0.0, steering, filter.lane_steps)
                .map(|(_, b)| route.project(b.c).lateral.abs())
                .fold(0.0f32, f32::max)
        };
        assert!(stray(Steering::Track(&route, 0)) < stray(Steering::Held(0.0)));
    }

    #[test]
    fn the_lane_guard_leaves_a_cav_on_its_line_and_an_unknown_route_alone() {
        // Near the line, heading along it: nothing to do.
        let (f, mut out) = on_route(car(1, 0.0, 0.3, 0.0, 10.0), 0.0, 0.0);
        let before = out;
        assert_eq!(
            filter().apply(&f, &map(), &mut out),
            SafetyOutcome::default()
        );
        assert_eq!(out, before);
        // Drifting, but the guard is off, or the map has no such route.
        let (f, mut out) = on_route(car(1, 0.0, 0.5, 0.3, 10.0), 0.0, 0.0);
        let before = out;
        let mut off = SafetyFilter::new(SafetyConfig {
            lane_limit_m: f32::INFINITY,
            ..SafetyConfig::default()
        })
        .unwrap();
        assert_eq!(off.apply(&f, &map(), &mut out), SafetyOutcome::default());
        assert_eq!(out, before);
        let (mut f, mut out) = on_route(car(1, 0.0, 0.5, 0.3, 10.0), 0.0, 0.0);
        f.cavs[0].route_exit = 3;
        assert_eq!(
            filter().apply(&f, &map(), &mut out),
            SafetyOutcome::default()
        );
        assert_eq!(out, before);
    }

    /// Two CAVs on crossing paths, both at 10 m/s and due at the crossing together: CAV 7
    /// (object 1) on route 0 → 1 from the origin heading east, 5 m past its junction entry; CAV 8
    /// (object 2) 22 m east and 15 m south, heading north on route 2 → 3 (the line x = 22), 10 m
    /// before its entry. CAV 7 commanded 1 m/s², CAV 8 to hold its speed.
    fn crossing_cavs() -> (BevFrame, CommandFrame) {
        let (mut f, mut out) = scene(
            1.0,
            &[car(2, 22.0, -15.0, core::f32::consts::FRAC_PI_2, 10.0)],
        );
        f.cavs[0].route_exit = 1;
        f.push_cav(CavReport {
            cav_id: 8,
            object_id: 2,
            route_entry: 2,
            route_exit: 3,
            ..CavReport::EMPTY
        })
        .unwrap();
        out.cav_count = 2;
        out.commands[1] = CavCommand {
            cav_id: 8,
            flags: 0,
            accel: 0.0,
            steer_rate: 0.0,
        };
        (f, out)
    }

    /// [`map`] with a second route, 2 → 3, north along x = 22.
    fn two_routes() -> RouteMap {
        let mut m = map();
        let path = RoutePath::new(&[[22.0, -100.0], [22.0, 0.0], [22.0, 100.0]], 95.0, 105.0);
        m.add_route(2, 3, path.unwrap()).unwrap();
        m
    }

    #[test]
    fn of_two_cavs_meeting_the_one_further_along_goes_and_the_other_yields() {
        let (f, mut out) = crossing_cavs();
        let o = filter().apply(&f, &two_routes(), &mut out);
        assert_eq!((o.overrides, o.unavoidable, o.lane_corrections), (1, 0, 0));
        let (a, b) = (out.commands[0], out.commands[1]);
        assert_eq!(
            (a.accel, a.flags),
            (1.0, 0),
            "CAV 7 is further along: it goes"
        );
        assert_eq!(
            (b.accel, b.steer_rate),
            (-6.0, 0.0),
            "CAV 8 yields to CAV 7"
        );
        assert_ne!(b.flags & flags::SAFETY_OVERRIDE, 0);
        // Were CAV 8 a human driver (predicted at constant speed), CAV 7 would brake: the
        // coordination is what lets it through.
        let (f, mut out) = scene(
            1.0,
            &[car(2, 22.0, -15.0, core::f32::consts::FRAC_PI_2, 10.0)],
        );
        assert_eq!(filter().apply(&f, &two_routes(), &mut out).overrides, 1);
        // With CAV 7 on a route the map does not have (no progress), CAV 8 goes first.
        let (mut f, mut out) = crossing_cavs();
        f.cavs[0].route_exit = 3;
        let o = filter().apply(&f, &two_routes(), &mut out);
        assert_eq!(o.overrides, 1);
        assert_eq!(out.commands[1].accel, 0.0, "now CAV 8 goes");
        assert_eq!(out.commands[0].accel, -6.0, "and CAV 7 yields");
    }

    /// Runs `filter` on the CAV standing at `x` on route 0 → 1 (the junction is x in −5…5),
    /// commanded nothing, with `others`, once a second for `seconds` s; returns the last outcome
    /// and command.
    fn stand(
        filter: &mut SafetyFilter,
        x: f32,
        others: &[BevObject],
        seconds: u64,
    ) -> (SafetyOutcome, CavCommand) {
        let mut last = (SafetyOutcome::default(), CavCommand::EMPTY);
        for t in 0..=seconds {
            let (mut f, mut out) = on_route(car(1, x, 0.0, 0.0, 0.0), 0.0, 0.0);
            for o in others {
                f.push_object(*o).unwrap();
            }
            f.stamp_ns = t * 1_000_000_000;
            last = (filter.apply(&f, &map(), &mut out), out.commands[0]);
        }
        last
    }

    #[test]
    fn a_cav_left_standing_in_the_junction_is_moved_on_when_the_way_is_clear() {
        let (o, c) = stand(&mut filter(), 0.0, &[], 3);
        assert_eq!(o.clearings, 1);
        assert_eq!(c.accel, SafetyConfig::default().clear_accel_mps2);
        assert_ne!(c.flags & flags::SAFETY_OVERRIDE, 0);
        // Not before it has stood for clear_after_s, not just before the junction (5 m before
        // its entry: it may be waiting to go), not with a car standing across its way 1 m ahead
        // (1 m/s² covers 2 m in the horizon), not when switched off.
        assert_eq!(
            stand(&mut filter(), 0.0, &[], 2).0,
            SafetyOutcome::default()
        );
        assert_eq!(
            stand(&mut filter(), -10.0, &[], 3).0,
            SafetyOutcome::default()
        );
        let across = car(
            2,
            4.6 / 2.0 + 1.0 + 1.9 / 2.0,
            0.0,
            core::f32::consts::FRAC_PI_2,
            0.0,
        );
        let (o, c) = stand(&mut filter(), 0.0, &[across], 3);
        assert_eq!((o.clearings, c.accel), (0, 0.0));
        let mut off = SafetyFilter::new(SafetyConfig {
            clear_accel_mps2: 0.0,
            ..SafetyConfig::default()
        })
        .unwrap();
        assert_eq!(stand(&mut off, 0.0, &[], 3).0, SafetyOutcome::default());
    }

    #[test]
    fn a_cav_standing_well_before_the_junction_with_its_lane_free_is_moved_on() {
        // 15 m before the junction entry (x = −5), nothing ahead: the policy has no reason to
        // stand there.
        let (o, c) = stand(&mut filter(), -20.0, &[], 3);
        assert_eq!(o.clearings, 1);
        assert_eq!(c.accel, SafetyConfig::default().clear_accel_mps2);
        // Queued 5 m behind a car standing in its lane (bumper to bumper): left alone.
        let ahead = car(2, -20.0 + 4.6 + 5.0, 0.0, 0.0, 0.0);
        assert_eq!(
            stand(&mut filter(), -20.0, &[ahead], 3).0,
            SafetyOutcome::default()
        );
        // A car parked on the shoulder beside the lane does not make a queue.
        let parked = car(2, -20.0 + 4.6 + 5.0, -3.0, 0.0, 0.0);
        assert_eq!(stand(&mut filter(), -20.0, &[parked], 3).0.clearings, 1);
    }

    #[test]
    fn a_cav_already_within_the_margin_of_a_standing_car_brakes_rather_than_creep_into_it() {
        // 0.2 m behind a car standing across the lane, creeping at 0.5 m/s: every plan comes
        // closer than the 0.3 m margin, but braking (0.02 m to a stop) does not touch it.
        let standing = car(
            2,
            4.6 / 2.0 + 1.9 / 2.0 + 0.2,
            0.0,
            core::f32::consts::FRAC_PI_2,
            0.0,
        );
        let (f, mut out) = scene_with(car(1, 0.0, 0.0, 0.0, 0.5), 0.3, &[standing]);
        let o = filter().apply(&f, &map(), &mut out);
        assert_eq!((o.overrides, o.unavoidable), (1, 0));
        assert_eq!(out.commands[0].accel, -6.0);
        // Standing still, it is left alone: nothing touches.
        let (f, mut out) = scene_with(car(1, 0.0, 0.0, 0.0, 0.0), 0.0, &[standing]);
        assert_eq!(
            filter().apply(&f, &map(), &mut out),
            SafetyOutcome::default()
        );
    }

    #[test]
    fn a_crossing_car_that_braking_avoids_gets_an_override() {
        // A car coming from the south, 25 m ahead of the CAV's nose on its path, arriving in
        // ~1.5 s: at 10 m/s the CAV would be there too; braking at 6 m/s² stops it in 8.3 m.
        let crossing = car(2, 22.0, -15.0, core::f32::consts::FRAC_PI_2, 10.0);
        let (f, mut out) = scene(1.0, &[crossing]);
        let o = filter().apply(&f, &map(), &mut out);
        assert_eq!(
            o,
            SafetyOutcome {
                overrides: 1,
                unavoidable: 0,
                lane_corrections: 0,
                clearings: 0
            }
        );
        let c = out.commands[0];
        assert_eq!((c.accel, c.steer_rate), (-6.0, 0.0));
        assert_ne!(c.flags & flags::SAFETY_OVERRIDE, 0);
    }

    #[test]
    fn clear_roads_and_parallel_traffic_pass_untouched() {
        let ahead_faster = car(2, 30.0, 0.0, 0.0, 14.0);
        let oncoming_other_lane = car(3, 40.0, 3.5, core::f32::consts::PI, 10.0);
        let far = car(4, 200.0, -200.0, 1.0, 10.0);
        let (f, mut out) = scene(2.0, &[ahead_faster, oncoming_other_lane, far]);
        let before = out;
        assert_eq!(
            filter().apply(&f, &map(), &mut out),
            SafetyOutcome::default()
        );
        assert_eq!(out, before);
    }

    #[test]
    fn a_car_parked_on_the_shoulder_does_not_stop_the_cav() {
        // hil_sim parks cars with their centre lane_width / 2 + width / 2 + 0.25 = 2.9 m to the
        // right of a 3.5 m lane's centre. Driving past it (and starting from rest beside it) is
        // safe; the first version's discs saw a conflict and held the CAV there.
        let parked = car(2, 12.0, -2.9, 0.0, 0.0);
        let (f, mut out) = scene(1.0, &[parked]);
        let before = out;
        assert_eq!(
            filter().apply(&f, &map(), &mut out),
            SafetyOutcome::default()
        );
        assert_eq!(out, before);
        let (f, mut out) = scene_with(car(1, 12.0, 0.0, 0.0, 0.0), 1.0, &[parked]);
        assert_eq!(
            filter().apply(&f, &map(), &mut out),
            SafetyOutcome::default()
        );
        // The same car standing in the lane 15 m ahead is a conflict braking avoids.
        let in_lane = car(2, 25.0, 0.0, 0.0, 0.0);
        let (f, mut out) = scene(1.0, &[in_lane]);
        assert_eq!(filter().apply(&f, &map(), &mut out).overrides, 1);
    }

    #[test]
    fn a_follower_closing_in_does_not_stop_the_cav_braking_for_a_car_ahead() {
        // Regression (3 CAVs in one lane): a car stands 16 m ahead of the CAV and another CAV
        // follows it 6 m behind at 12 m/s. Braking conflicts with the follower held at constant
        // speed, so the filter called the conflict unavoidable and let the CAV drive on.
        let standing = car(2, 16.0, 0.0, 0.0, 0.0);
        let follower = car(3, -6.0, 0.2, 0.0, 12.0);
        let (f, mut out) = scene(0.0, &[standing, follower]);
        let o = filter().apply(&f, &map(), &mut out);
        assert_eq!((o.overrides, o.unavoidable), (1, 0));
        assert_eq!(out.commands[0].accel, -6.0);
        // A follower alone changes nothing: keeping its distance is its own task.
        let (f, mut out) = scene(0.0, &[follower]);
        let before = out;
        assert_eq!(
            filter().apply(&f, &map(), &mut out),
            SafetyOutcome::default()
        );
        assert_eq!(out, before);
        // A car coming from behind in the next lane over, or across, still counts.
        let beside = car(3, -6.0, 3.0, -0.5, 12.0);
        assert!(!follows(&f.objects()[0], &beside));
        let mut ped = car(4, -3.0, 0.0, 0.0, 1.5);
        ped.class = ObjectClass::Pedestrian as u8;
        assert!(!follows(&f.objects()[0], &ped));
        assert!(follows(&f.objects()[0], &follower));
    }

    #[test]
    fn a_turning_body_follows_its_arc_for_a_quarter_turn_then_goes_straight() {
        // 5 m/s east, turning left at 0.5 rad/s: a 10 m radius about (0, 10).
        let m = Moving {
            body: body(0.0, 0.0, 0.0, 4.0, 2.0, false),
            vel: [5.0, 0.0],
            yaw: 0.5,
            hyp: NO_HYP,
        };
        let near = |b: Body, c: [f32; 2], u: [f32; 2]| {
            (b.c[0] - c[0]).hypot(b.c[1] - c[1]) < 1e-3
                && (b.u[0] - u[0]).hypot(b.u[1] - u[1]) < 1e-4
        };
        let half = core::f32::consts::FRAC_PI_4;
        let t = half / 0.5;
        assert!(near(
            m.at(t),
            [10.0 * half.sin(), 10.0 - 10.0 * half.cos()],
            [half.cos(), half.sin()]
        ));
        // The quarter turn ends at (10, 10) heading north; 1 s later it is 5 m further north.
        let quarter = core::f32::consts::FRAC_PI_2 / 0.5;
        assert!(near(m.at(quarter), [10.0, 10.0], [0.0, 1.0]));
        assert!(near(m.at(quarter + 1.0), [10.0, 15.0], [0.0, 1.0]));
        // No yaw rate: constant velocity, as before.
        let straight = Moving { yaw: 0.0, ..m };
        assert!(near(straight.at(2.0), [10.0, 0.0], [1.0, 0.0]));
    }

    /// Feeds `filter` frames 0.1 s apart holding `o` with the headings `headings`; returns the
    /// stamp of the frame after them.
    fn feed(filter: &mut SafetyFilter, o: BevObject, headings: &[f32]) -> u64 {
        let mut stamp = 1_000_000_000;
        for &h in headings {
            let mut f = BevFrame::EMPTY;
            f.stamp_ns = stamp;
            f.push_object(BevObject { heading: h, ..o }).unwrap();
            let mut out = CommandFrame::EMPTY;
            filter.apply(&f, &map(), &mut out);
            stamp += 100_000_000;
        }
        stamp
    }

    #[test]
    fn yaw_rates_come_from_the_headings_half_a_second_back() {
        let mut f = filter();
        let turning = car(2, 0.0, 0.0, 0.0, 6.0);
        // Turning right at 0.6 rad/s: 0.06 rad per frame, 0.0 the frame before now.
        let hs: Vec<f32> = (0..6).map(|k| 0.06 * (5 - k) as f32).collect();
        let now = feed(&mut f, turning, &hs);
        let yaw = f.yaw_rate(
            &BevObject {
                heading: -0.06,
                ..turning
            },
            now,
        );
        assert!((yaw + 0.6).abs() < 1e-3, "{yaw}");
        // Too slow to have a heading worth differencing; an object never seen; a frame older
        // than the newest (a new episode) forgets the history.
        assert_eq!(f.yaw_rate(&car(2, 0.0, 0.0, 0.0, 0.5), now), 0.0);
        assert_eq!(f.yaw_rate(&car(9, 0.0, 0.0, 0.0, 6.0), now), 0.0);
        feed(&mut f, turning, &[0.0]);
        assert_eq!(f.yaw_rate(&turning, now), 0.0);
        // Capped at MAX_YAW_RATE.
        let mut f = filter();
        let hs: Vec<f32> = (0..6).map(|k| 0.3 * k as f32).collect();
        let now = feed(&mut f, turning, &hs);
        let yaw = f.yaw_rate(
            &BevObject {
                heading: 1.5,
                ..turning
            },
            now,
        );
        assert_eq!(yaw, MAX_YAW_RATE);
    }

    #[test]
    fn a_car_turning_away_is_predicted_on_its_arc() {
        // A car 12 m to the right of the CAV's path, 20 m ahead, heading north at 6 m/s: at
        // constant velocity it crosses the path 2 s from now, where the CAV (10 m/s) will be, so
        // a filter that has just started brakes. It has been turning right at 0.6 rad/s: on its
        // arc it stays 1 m or more clear of the CAV's side.
        let north = core::f32::consts::FRAC_PI_2;
        let turning = car(2, 20.0, -12.0, north, 6.0);
        let (f, mut out) = scene(0.0, &[turning]);
        assert_eq!(filter().apply(&f, &map(), &mut out).overrides, 1);
        let mut seen = filter();
        let hs: Vec<f32> = (0..5).map(|k| north + 0.06 * (5 - k) as f32).collect();
        let now = feed(&mut seen, turning, &hs);
        let (mut f, mut out) = scene(0.0, &[turning]);
        f.stamp_ns = now;
        let before = out;
        assert_eq!(seen.apply(&f, &map(), &mut out), SafetyOutcome::default());
        assert_eq!(out, before);
    }

    #[test]
    fn a_car_on_a_route_of_the_map_is_predicted_along_each_route_it_may_take() {
        // The car of the test above, not yet turning: north at 6 m/s, 12 m right of the CAV's
        // path and 20 m ahead. At constant velocity it crosses the path as the CAV gets there.
        let car_north = car(2, 20.0, -12.0, core::f32::consts::FRAC_PI_2, 6.0);
        let (f, mut out) = scene(0.0, &[car_north]);
        assert_eq!(filter().apply(&f, &map(), &mut out).overrides, 1);
        // On the map its lane turns right, east along y = −10, 1 m on: predicted along it, the
        // car stays 10 m clear of the CAV.
        let turn = RoutePath::new(
            &[[20.0, -100.0], [20.0, -11.0], [21.0, -10.0], [100.0, -10.0]],
            80.0,
            95.0,
        );
        let mut m = map();
        m.add_route(2, 0, turn.unwrap()).unwrap();
        let (f, mut out) = scene(0.0, &[car_north]);
        let before = out;
        assert_eq!(filter().apply(&f, &m, &mut out), SafetyOutcome::default());
        assert_eq!(out, before);
        // If the lane also goes straight on, across the CAV's path, either may be taken: brake.
        let straight = RoutePath::new(&[[20.0, -100.0], [20.0, 100.0]], 95.0, 105.0);
        m.add_route(2, 3, straight.unwrap()).unwrap();
        let (f, mut out) = scene(0.0, &[car_north]);
        assert_eq!(filter().apply(&f, &m, &mut out).overrides, 1);
        // A car off every route (here 2 m beside the lanes) keeps its constant velocity.
        let (f, mut out) = scene(
            0.0,
            &[car(2, 22.0, -12.0, core::f32::consts::FRAC_PI_2, 6.0)],
        );
        let mut turn_only = map();
        let turn = RoutePath::new(
            &[[20.0, -100.0], [20.0, -11.0], [21.0, -10.0], [100.0, -10.0]],
            80.0,
            95.0,
        );
        turn_only.add_route(2, 0, turn.unwrap()).unwrap();
        assert_eq!(filter().apply(&f, &turn_only, &mut out).overrides, 1);
    }

    #[test]
    fn a_car_too_fast_to_take_a_turn_is_not_predicted_on_it() {
        // A lane north along x = 20 that only turns right, radius 5 m, onto y = −10: its turn
        // speed is √(4 m/s² × 5 m) ≈ 4.5 m/s.
        let mut pts = vec![[20.0f32, -100.0]];
        for k in 0..=6 {
            let a = (15.0 * k as f32).to_radians();
            pts.push([25.0 - 5.0 * a.cos(), -15.0 + 5.0 * a.sin()]);
        }
        pts.push([100.0, -10.0]);
        let turn = RoutePath::new(&pts, 85.0, 85.0 + core::f32::consts::FRAC_PI_2 * 5.0).unwrap();
        assert!((turn.max_curvature() - 0.2).abs() < 0.01);
        let mut m = map();
        m.add_route(2, 0, turn).unwrap();
        // At 12 m/s, 10 m before the turn, the car cannot brake to it at 3 m/s²: it goes on
        // across the CAV's path (which, on the turn, it would leave 10 m clear), so the CAV
        // brakes.
        let fast = car(2, 20.0, -25.0, core::f32::consts::FRAC_PI_2, 12.0);
        let (f, mut out) = scene(0.0, &[fast]);
        assert_eq!(filter().apply(&f, &m, &mut out).overrides, 1);
        // Its hypotheses: none at 12 m/s; at 4.5 m/s, by the turn, the turn; at 6 m/s there,
        // none.
        let hypotheses = |o: BevObject| {
            let mut f = filter();
            f.obj_hyps.fill(HYPS_UNKNOWN);
            f.route_hypotheses(0, &o, &m).1
        };
        assert_eq!(hypotheses(fast), 0);
        let north = core::f32::consts::FRAC_PI_2;
        assert_eq!(hypotheses(car(2, 20.0, -17.0, north, 4.5)), 1);
        assert_eq!(hypotheses(car(2, 20.0, -17.0, north, 6.0)), 0);
    }

    #[test]
    fn walking_a_route_gives_its_points_and_goes_straight_on_past_its_end() {
        let r = RoutePath::new(&[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]], 0.0, 20.0).unwrap();
        let mut out = [([0.0f32; 2], 0.0f32); 4];
        r.walk(4.0, 5.0, &mut out);
        let want = [
            ([9.0, 0.0], 0.0),
            ([10.0, 4.0], 1.0),
            ([10.0, 9.0], 1.0),
            ([10.0, 14.0], 1.0),
        ];
        for ((p, h), (q, k)) in out.iter().zip(want) {
            assert!(
                (p[0] - q[0]).abs() < 1e-4 && (p[1] - q[1]).abs() < 1e-4,
                "{p:?} vs {q:?}"
            );
            assert!((h - k * core::f32::consts::FRAC_PI_2).abs() < 1e-4);
        }
    }

    #[test]
    fn a_cav_too_close_behind_a_vehicle_in_its_lane_is_held_to_gentle_braking() {
        // 10 m/s, 8 m behind a car at 9 m/s: a 3.4 m gap against the 2 m + 0.8 s × 10 m/s
        // kept. No conflict within the 2 s horizon, so only the headway acts.
        let ahead = car(2, 8.0, 0.1, 0.0, 9.0);
        let (f, mut out) = scene(0.0, &[ahead]);
        let o = filter().apply(&f, &map(), &mut out);
        assert_eq!((o.overrides, o.unavoidable, o.lane_corrections), (1, 0, 0));
        assert_eq!(
            out.commands[0].accel,
            -SafetyConfig::default().follow_brake_mps2
        );
        assert_ne!(out.commands[0].flags & flags::SAFETY_OVERRIDE, 0);
        // Pulling away, in the next lane, or behind: untouched; braking harder already: kept.
        for other in [
            car(2, 8.0, 0.1, 0.0, 12.0),
            car(2, 8.0, 3.5, 0.0, 9.0),
            car(2, -8.0, 0.0, 0.0, 9.0),
        ] {
            let (f, mut out) = scene(0.0, &[other]);
            let before = out;
            assert_eq!(
                filter().apply(&f, &map(), &mut out),
                SafetyOutcome::default()
            );
            assert_eq!(out, before, "{other:?}");
        }
        let (f, mut out) = scene(-3.0, &[ahead]);
        filter().apply(&f, &map(), &mut out);
        assert_eq!(out.commands[0].accel, -3.0);
        // Switched off.
        let mut off = SafetyFilter::new(SafetyConfig {
            follow_time_gap_s: 0.0,
            ..SafetyConfig::default()
        })
        .unwrap();
        let (f, mut out) = scene(0.0, &[ahead]);
        assert_eq!(off.apply(&f, &map(), &mut out), SafetyOutcome::default());
        assert_eq!(out.commands[0].accel, 0.0);
        // A car standing 3 m ahead in the lane: too late for any braking to avoid it, but the
        // headway still brakes (the conflict check leaves the command as it found it).
        let (f, mut out) = scene(0.0, &[car(2, 7.0, 0.0, 0.0, 0.0)]);
        let o = filter().apply(&f, &map(), &mut out);
        assert_eq!((o.overrides, o.unavoidable), (1, 1));
        assert_eq!(
            out.commands[0].accel,
            -SafetyConfig::default().follow_brake_mps2
        );
    }

    #[test]
    fn box_overlap_follows_the_boxes_and_the_margin() {
        let a = body(0.0, 0.0, 0.0, 4.0, 2.0, false);
        // Side by side, 2.2 m apart centre to centre: 0.2 m of clearance.
        let side = body(0.0, 2.2, 0.0, 4.0, 2.0, false);
        assert!(!overlap(&a, &side, 0.1));
        assert!(overlap(&a, &side, 0.3));
        // Rotated 45° above it: its lowest corner is (2 + 1)/√2 below its centre, the gap to a's
        // top side (y = 1) is 3.2 - 3/√2 - 1 ≈ 0.079 m.
        let rot = body(0.0, 3.2, core::f32::consts::FRAC_PI_4, 4.0, 2.0, false);
        let gap = 3.2 - 3.0 / 2.0f32.sqrt() - 1.0;
        assert!(gap > 0.0);
        assert!(!overlap(&a, &rot, gap - 0.01));
        assert!(overlap(&a, &rot, gap + 0.01));
        // A pedestrian 0.5 m beyond the front corner's diagonal.
        let ped = body(2.0 + 0.6, 1.0 + 0.6, 0.0, 0.5, 0.5, true);
        let d = 0.6f32.hypot(0.6) - PEDESTRIAN_RADIUS_M;
        assert!(!overlap(&a, &ped, d - 0.01));
        assert!(overlap(&a, &ped, d + 0.01));
    }

    #[test]
    fn a_conflict_braking_cannot_avoid_is_counted_and_left_alone() {
        // A car 0.5 m ahead, standing across the lane: from 10 m/s the CAV touches it within the
        // first prediction step whether it brakes or not. (Across, so the headway, which would
        // brake for a car standing in the lane, is not involved.)
        let standing = car(2, 2.3 + 0.5 + 0.95, 0.0, core::f32::consts::FRAC_PI_2, 0.0);
        let (f, mut out) = scene(0.0, &[standing]);
        let before = out;
        let o = filter().apply(&f, &map(), &mut out);
        assert_eq!(
            o,
            SafetyOutcome {
                overrides: 0,
                unavoidable: 1,
                lane_corrections: 0,
                clearings: 0
            }
        );
        assert_eq!(out, before);
        // 3.75 m ahead, braking cannot avoid it either, and within the margins it comes as
        // close as soon; but it puts the contact itself off by a step (0.5 s against 0.4 s), so
        // the CAV brakes (and meets it slower).
        let standing = car(2, 7.0, 0.0, core::f32::consts::FRAC_PI_2, 0.0);
        let (f, mut out) = scene(0.0, &[standing]);
        let o = filter().apply(&f, &map(), &mut out);
        assert_eq!((o.overrides, o.unavoidable), (1, 0));
        assert_eq!(out.commands[0].accel, -SafetyConfig::default().brake_mps2);
    }

    #[test]
    fn braking_that_puts_a_conflict_off_is_taken_though_it_does_not_avoid_it() {
        // A car coming head-on in the CAV's lane, 30 m ahead, both at 10 m/s: at constant speed
        // they meet within 1.3 s, braking within 1.7 s. Braking buys the time.
        let oncoming = car(2, 30.0, 0.0, core::f32::consts::PI, 10.0);
        let (f, mut out) = scene(0.0, &[oncoming]);
        let o = filter().apply(&f, &map(), &mut out);
        assert_eq!((o.overrides, o.unavoidable), (1, 0));
        assert_eq!(out.commands[0].accel, -SafetyConfig::default().brake_mps2);
        assert_ne!(out.commands[0].flags & flags::SAFETY_OVERRIDE, 0);
    }

    #[test]
    fn braking_wins_when_it_keeps_off_the_contact_the_command_makes() {
        // A CAV at 1.5 m/s, 0.21 m behind a standing car, told to speed up (the headway brakes it
        // at 2 m/s²): within the margins the command and braking both come too close at the
        // first step, but at 2 m/s² it touches the car at the second and braking stops it
        // 0.015 m short.
        let ahead = car(2, 4.6 + 0.21, 0.0, 0.0, 0.0);
        let (f, mut out) = scene_with(car(1, 0.0, 0.0, 0.0, 1.5), 0.2, &[ahead]);
        let o = filter().apply(&f, &map(), &mut out);
        assert_eq!((o.overrides, o.unavoidable), (1, 0));
        assert_eq!(out.commands[0].accel, -SafetyConfig::default().brake_mps2);
        // 0.1 m behind it at 2 m/s, braking touches it as soon as the command: left alone.
        let ahead = car(2, 4.6 + 0.1, 0.0, 0.0, 0.0);
        let (f, mut out) = scene_with(car(1, 0.0, 0.0, 0.0, 2.0), 0.2, &[ahead]);
        let o = filter().apply(&f, &map(), &mut out);
        assert_eq!(o.unavoidable, 1);
        assert!(out.commands[0].accel > -SafetyConfig::default().brake_mps2);
    }

    #[test]
    fn a_road_user_slower_than_the_bev_noise_is_predicted_standing() {
        // A car standing 0.45 m beside the CAV's path, 8 m ahead, nose towards it. Perceived
        // creeping at 0.4 m/s (the BEV's velocity noise is 0.2 m/s an axis) it would come within
        // 0.1 m of the CAV as it passes; it is predicted standing, and the CAV goes on. At
        // 0.6 m/s it is taken as moving, and the CAV brakes.
        let north = core::f32::consts::FRAC_PI_2;
        for (speed, overrides) in [(0.4, 0), (0.6, 1)] {
            let side = car(2, 8.0, -0.95 - 0.45 - 2.3, north, speed);
            let (f, mut out) = scene_with(car(1, 0.0, 0.0, 0.0, 5.0), 0.0, &[side]);
            let o = filter().apply(&f, &map(), &mut out);
            assert_eq!(o.overrides, overrides, "at {speed} m/s");
        }
    }

    #[test]
    fn a_pedestrian_stepping_out_ahead_makes_the_cav_brake() {
        let mut ped = car(5, 18.0, -3.0, core::f32::consts::FRAC_PI_2, 1.5);
        ped.class = ObjectClass::Pedestrian as u8;
        (ped.length, ped.width) = (0.5, 0.5);
        let (f, mut out) = scene(0.0, &[ped]);
        assert_eq!(filter().apply(&f, &map(), &mut out).overrides, 1);
    }

    #[test]
    fn switched_off_it_changes_nothing() {
        let crossing = car(2, 22.0, -15.0, core::f32::consts::FRAC_PI_2, 10.0);
        let (f, mut out) = scene(1.0, &[crossing]);
        let before = out;
        let mut s = SafetyFilter::new(SafetyConfig {
            enabled: false,
            ..SafetyConfig::default()
        })
        .unwrap();
        assert_eq!(s.apply(&f, &map(), &mut out), SafetyOutcome::default());
        assert_eq!(out, before);
    }

    #[test]
    fn bad_settings_are_refused_by_name() {
        for (cfg, name) in [
            (
                SafetyConfig {
                    horizon_s: f32::NAN,
                    ..SafetyConfig::default()
                },
                "horizon_s",
            ),
            (
                SafetyConfig {
                    brake_mps2: -1.0,
                    ..SafetyConfig::default()
                },
                "brake_mps2",
            ),
            (
                SafetyConfig {
                    follow_time_gap_s: f32::NAN,
                    ..SafetyConfig::default()
                },
                "follow_time_gap_s",
            ),
            (
                SafetyConfig {
                    follow_min_gap_m: -1.0,
                    ..SafetyConfig::default()
                },
                "follow_min_gap_m",
            ),
            (
                SafetyConfig {
                    follow_brake_mps2: 0.0,
                    ..SafetyConfig::default()
                },
                "follow_brake_mps2",
            ),
            (
                SafetyConfig {
                    lane_limit_m: f32::NAN,
                    ..SafetyConfig::default()
                },
                "lane_limit_m",
            ),
            (
                SafetyConfig {
                    lane_limit_m: 0.0,
                    ..SafetyConfig::default()
                },
                "lane_limit_m",
            ),
            (
                SafetyConfig {
                    lane_horizon_s: 10.0,
                    ..SafetyConfig::default()
                },
                "lane_horizon_s / step_s (at most 64 steps)",
            ),
            (
                SafetyConfig {
                    margin_m: -0.1,
                    ..SafetyConfig::default()
                },
                "margin_m",
            ),
            (
                SafetyConfig {
                    clear_accel_mps2: f32::NAN,
                    ..SafetyConfig::default()
                },
                "clear_accel_mps2",
            ),
            (
                SafetyConfig {
                    clear_after_s: -1.0,
                    ..SafetyConfig::default()
                },
                "clear_after_s",
            ),
            (
                SafetyConfig {
                    step_s: 0.001,
                    ..SafetyConfig::default()
                },
                "horizon_s / step_s (at most 64 steps)",
            ),
        ] {
            assert_eq!(
                SafetyFilter::new(cfg).unwrap_err(),
                SafetyError::BadSetting(name)
            );
        }
    }
}
