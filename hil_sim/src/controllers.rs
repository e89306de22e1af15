//! The CAV controllers under test, behind one trait, all run by the same episode runner.
//!
//! - [`Rule`] (`rule`): an Autoware-like rule-based driver that each CAV runs **on its own**,
//!   from its **onboard** sensing only. It follows its path (pure pursuit) and the road user ahead
//!   (IDM) and stops before crosswalks with pedestrians. At the junction it applies its
//!   right-of-way with a collision check on predicted occupation times, as Autoware's
//!   intersection module does: on a movement that must yield it waits at the
//!   stop line while a road user it sees on a movement it yields to would be in a shared conflict
//!   zone within [`MARGIN_AFTER_S`] / [`MARGIN_BEFORE_S`] of its own passage; a waiting CAV sets
//!   off only once the way has been clear for [`CLEAR_HOLD_S`]. A road user on a movement that
//!   must yield which is braking hard enough to stop before the zone (its deceleration estimated
//!   from consecutive frames) counts as waiting. After [`IMPATIENCE_AFTER_S`] of waiting the
//!   margins shrink to zero over [`IMPATIENCE_RAMP_S`] (accepted gaps shrink with waiting time,
//!   as drivers' do), so a stream of far-away traffic cannot hold it for ever; the emergency
//!   check below is never relaxed. If its view up those lanes is
//!   **occluded** (not visible for `speed limit × RULE_SIGHT_S` upstream of the zone), it
//!   **creeps** at [`CREEP_SPEED_MPS`] up to the edge of the first conflict zone; if the view is
//!   still blocked after [`CREEP_WAIT_S`] there, it decides on what it sees. It checks again every
//!   step up to that point of no return. On every movement it also brakes for a road user that is
//!   in, or due within 1.5 s at, a conflict zone ahead and could not stop before it (a driver who
//!   does not yield).
//! - [`Rule`] with BEV sensing (`rule-bev`): the same logic fed the RSU's bird's-eye view, which
//!   has no blind spots (so it never creeps), its commands sent over the V2I downlink: the
//!   blind-spot ablation.
//! - [`Aim`] (`aim`): first-come-first-served reservation of conflict zones by the RSU (after
//!   Dresner & Stone's AIM), with BEV perception. CAVs request the junction in the order they come
//!   within [`AIM_REQUEST_M`] of it; a CAV is granted when no earlier request on a conflicting
//!   movement is still waiting and no granted CAV still has to pass a zone it shares. Road users
//!   that hold no reservation (humans, pedestrians) are checked as rule-bev does, but on every
//!   conflicting movement whatever its right of way.

use std::collections::HashMap;

use runtime::wire::{BevFrame, ObjectClass};

use crate::geom;
use crate::map::{Map, Movement, Turn};
use crate::sensors::Perceived;
use crate::vehicle::{self, IdmParams, Kinematics, VehicleParams};
use crate::world::MovementInfo;

/// Where a controller runs, which decides how its commands reach the CAV.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Placement {
    /// In the CAV: commands apply directly.
    Onboard,
    /// At the RSU: commands go over the V2I downlink.
    Rsu,
}

/// What a controller perceives with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sensing {
    /// Each CAV's own sensors (occluded).
    Onboard,
    /// The RSU's bird's-eye view.
    Bev,
}

/// One CAV as a controller sees it in one step.
#[derive(Clone, Debug)]
pub struct CavInput<'a> {
    /// CAV number.
    pub index: usize,
    /// Its vehicle id (its own BEV object).
    pub id: u32,
    /// Its own state (a CAV knows itself).
    pub k: Kinematics,
    /// Its size and limits.
    pub params: VehicleParams,
    /// Its movement.
    pub movement: usize,
    /// Its progress along the movement's path, m.
    pub s: f64,
    /// Road users it perceives (its own sensors or the BEV, per [`Controller::sensing`]),
    /// excluding itself; empty for a BEV controller whose [`Controller::reads_objects`] is
    /// false.
    pub objects: &'a [Perceived],
    /// Ids of the perceived objects that are CAVs.
    pub cav_ids: &'a [u32],
    /// Whether its view up the conflicting lanes is clear (computed by the runner for onboard
    /// sensing; always true with the BEV).
    pub sight_clear: bool,
}

impl<'a> CavInput<'a> {
    /// CAV `index` as the runner hands it to a controller: its vehicle's true state, the road
    /// users it perceives (`objects`, without itself) and the ids of the CAVs on the map.
    pub fn of_vehicle(
        index: usize,
        v: &crate::world::Vehicle,
        objects: &'a [Perceived],
        cav_ids: &'a [u32],
        sight_clear: bool,
    ) -> CavInput<'a> {
        CavInput {
            index,
            id: v.id,
            k: v.k,
            params: v.params,
            movement: v.movement,
            s: v.s,
            objects,
            cav_ids,
            sight_clear,
        }
    }
}

/// A CAV controller.
pub trait Controller {
    /// Name, as given to `--controller`.
    fn name(&self) -> &'static str;
    /// Where it runs.
    fn placement(&self) -> Placement;
    /// What it perceives with.
    fn sensing(&self) -> Sensing;
    /// Forgets all state (a new episode on `map`).
    fn reset(&mut self, map: &Map);
    /// Whether [`Controller::act`] reads [`CavInput::objects`]. A BEV controller that decides
    /// on the frame itself says no, and the runner does not build the lists.
    fn reads_objects(&self) -> bool {
        true
    }
    /// The RSU's BEV frame of this step (called before [`Controller::act`] when
    /// [`Controller::sensing`] is [`Sensing::Bev`]). Controllers that decide on the frame
    /// itself — the runtime in-process, or over iceoryx2 in SIL — answer it here.
    fn bev_frame(&mut self, _frame: &BevFrame) {}
    /// The episode is over (the SIL link tells the RSU its CAVs are gone).
    fn end_episode(&mut self) {}
    /// Commands `[acceleration, steering rate]` for the given CAVs, into `out` (same order).
    /// A non-finite command means "no command this step" for an RSU controller: nothing is
    /// sent, and the CAV keeps its newest command until its watchdog brakes.
    fn act(
        &mut self,
        t: f64,
        map: &Map,
        info: &[MovementInfo],
        cavs: &[CavInput<'_>],
        out: &mut [[f64; 2]],
    );
}

/// Makes a controller from its `--controller` name.
pub fn by_name(name: &str) -> Option<Box<dyn Controller + Send>> {
    match name {
        "rule" => Some(Box::new(Rule::new(Sensing::Onboard))),
        "rule-bev" => Some(Box::new(Rule::new(Sensing::Bev))),
        "aim" => Some(Box::new(Aim::new())),
        _ => None,
    }
}

/// The controller names [`by_name`] knows.
pub const NAMES: [&str; 3] = ["rule", "rule-bev", "aim"];

/// The rule-based CAV's critical gaps, s, as the traffic's defaults (Highway Capacity Manual base
/// values: minor left, minor straight, minor right, major left).
pub const RULE_CRITICAL_GAPS_S: [f64; 4] = [7.1, 6.5, 6.2, 4.1];
/// The rule's view counts as clear when it sees this many seconds of travel at the speed limit
/// up every lane it must yield to (about the time it needs to cross), s.
pub const RULE_SIGHT_S: f64 = 5.0;
/// A road user with right of way must arrive at least this long after the CAV would leave a
/// shared conflict zone, s.
pub const MARGIN_AFTER_S: f64 = 1.0;
/// … and must have left it at least this long before the CAV would arrive, s.
pub const MARGIN_BEFORE_S: f64 = 0.5;
/// Deceleration a turning driver is assumed to use at most before the junction, m/s².
pub const INTENT_DECEL: f64 = 3.0;
/// A waiting CAV sets off only after the way has been clear this long, s.
pub const CLEAR_HOLD_S: f64 = 0.5;
/// Impatience: after waiting this long at the stop line or creep limit, a CAV starts accepting
/// tighter gaps (drivers' accepted gaps shrink with their waiting time), s.
pub const IMPATIENCE_AFTER_S: f64 = 20.0;
/// … its margins ([`MARGIN_AFTER_S`], [`MARGIN_BEFORE_S`]) then shrink linearly to zero over
/// this long, s.
pub const IMPATIENCE_RAMP_S: f64 = 20.0;
/// Perceived road users slower than this, before a conflict zone, count as waiting, m/s.
pub const STOPPED_MPS: f64 = 0.5;
/// A road user that must yield to the CAV but would need to brake harder than this to stop before
/// the conflict zone is taken not to yield, m/s².
pub const YIELD_DECEL_MPS2: f64 = 2.0;
/// Creeping speed, m/s.
pub const CREEP_SPEED_MPS: f64 = 2.0;
/// How long the rule waits at the creep limit with the view still blocked, s.
pub const CREEP_WAIT_S: f64 = 1.0;

const CAV_IDM: IdmParams = IdmParams {
    desired_speed: 13.9,
    headway: 1.5,
    min_gap: 2.0,
    accel: 2.0,
    decel: 3.0,
};

/// Where a perceived road user is on the map: `(movement, s)` candidates (all movements from
/// the lane it is in, since its intent is not known; or the internal path it is on).
///
/// The intent is narrowed by physics only: a vehicle approaching faster than it could still
/// brake (at 3 m/s²) to a turn's curve speed by the junction entry is not taking that turn.
pub fn locate(map: &Map, info: &[MovementInfo], o: &Perceived, out: &mut Vec<(usize, f64)>) {
    out.clear();
    if o.class == ObjectClass::Pedestrian {
        return;
    }
    for a in &map.approaches {
        for &li in &a.in_lanes {
            let lane = &map.lanes[li];
            let (s, lat) = lane.centre.project(o.pos);
            if lat.abs() > lane.width / 2.0 + 0.8
                || s <= 0.0 && lat.abs() > 0.0 && geom::dist(o.pos, lane.centre.points()[0]) > 3.0
            {
                continue;
            }
            let dh = geom::wrap(o.heading - lane.centre.heading_at(s)).abs();
            if dh > 1.0 || s >= lane.centre.length() - 0.01 {
                continue;
            }
            let v = o.speed();
            for (mi, m) in map.movements.iter().enumerate() {
                if m.in_lane == li {
                    let (sm, _) = m.path.project_near(o.pos, (s - 5.0).max(0.0), s + 5.0);
                    let d = (m.s_entry - sm - o.length / 2.0).max(0.0);
                    let vc = info[mi].curve_speed;
                    if m.turn != Turn::Straight && v * v > vc * vc + 2.0 * INTENT_DECEL * d + 1.0 {
                        continue; // too fast to be turning here
                    }
                    out.push((mi, sm));
                }
            }
            return;
        }
    }
    if !map.in_junction(o.pos) {
        return;
    }
    let mut best: Option<(usize, f64, f64)> = None;
    for (mi, m) in map.movements.iter().enumerate() {
        let (s, lat) = m.path.project_near(o.pos, m.s_entry - 3.0, m.s_exit + 3.0);
        let dh = geom::wrap(o.heading - m.path.heading_at(s)).abs();
        if lat.abs() < 1.6 && dh < 0.6 {
            let score = lat.abs() + dh * 2.0;
            if best.is_none_or(|b| score < b.2) {
                best = Some((mi, s, score));
            }
            out.push((mi, s));
        }
    }
    // Keep every plausible internal path (paths overlap near their start); at least the best.
    if out.is_empty() {
        if let Some((mi, s, _)) = best {
            out.push((mi, s));
        }
    }
}

/// Path tracking shared by the controllers: steering rate towards pure pursuit.
fn steer_for(m: &Movement, c: &CavInput<'_>) -> f64 {
    let target = vehicle::pure_pursuit(
        &m.path,
        c.s,
        c.k.pos,
        c.k.heading,
        vehicle::lookahead(c.k.speed),
        c.params.wheelbase,
    );
    vehicle::steer_rate_towards(c.k.steer, target, 0.25)
}

/// Free driving, curve speed and the road user ahead: the acceleration before any junction
/// logic.
fn cruise_accel(map: &Map, info: &[MovementInfo], c: &CavInput<'_>) -> f64 {
    let m = &map.movements[c.movement];
    let idm = IdmParams {
        desired_speed: map.speed_limit,
        ..CAV_IDM
    };
    let v = c.k.speed;
    let front = c.s + c.params.length / 2.0;
    let mut a = vehicle::idm(&idm, v, f64::INFINITY, 0.0);
    let vc = info[c.movement].curve_speed;
    if v > vc && front < m.s_exit {
        a = a.min((vc * vc - v * v) / (2.0 * (m.s_entry - front).max(1.0)));
    }
    // Leader: nearest perceived road user on the path ahead.
    for o in c.objects {
        if geom::dist(o.pos, c.k.pos) > 60.0 {
            continue;
        }
        let (so, lat) = m.path.project_near(o.pos, c.s, c.s + 60.0);
        let across = geom::half_extent_across(
            m.path.heading_at(so),
            o.heading,
            o.length / 2.0,
            o.width / 2.0,
        );
        if so <= c.s + 0.1 || lat.abs() > c.params.width / 2.0 + across + 0.3 {
            continue;
        }
        let gap = so - c.s - (c.params.length + o.length) / 2.0;
        let along = geom::dot(o.vel, geom::unit(m.path.heading_at(so)));
        a = a.min(vehicle::idm(&idm, v, gap, v - along));
    }
    // Pedestrians on (or stepping onto) crosswalks ahead, near the path.
    for &(_, lo, hi) in &info[c.movement].crosswalks {
        if lo <= front - 0.5 || lo - front > 40.0 {
            continue;
        }
        let mid = m.path.point_at(0.5 * (lo + hi));
        let blocked = c.objects.iter().any(|o| {
            o.class == ObjectClass::Pedestrian
                && geom::dist(o.pos, mid) < c.params.width / 2.0 + 3.0
        });
        if blocked {
            a = a.min(vehicle::stop_at(&idm, v, lo - front - 1.0));
        }
    }
    a
}

/// Each perceived road user's longitudinal acceleration, estimated from its speed in
/// consecutive frames (exponentially smoothed), so that one braking to a stop before a conflict
/// zone is not predicted to arrive there at its current speed.
#[derive(Clone, Debug, Default)]
struct Tracks {
    /// id → (time, speed, smoothed acceleration).
    by_id: HashMap<u32, (f64, f64, f64)>,
}

impl Tracks {
    fn update(&mut self, t: f64, objects: &[Perceived]) {
        for o in objects {
            let v = o.speed();
            let e = self.by_id.entry(o.id).or_insert((t, v, 0.0));
            let dt = t - e.0;
            if dt > 1e-6 && dt < 0.5 {
                let a = (v - e.1) / dt;
                e.2 += 0.3 * (a - e.2);
            } else if dt >= 0.5 {
                e.2 = 0.0;
            }
            if !(0.0..=1e-6).contains(&dt) {
                e.0 = t;
                e.1 = v;
            }
        }
    }

    fn accel(&self, id: u32) -> f64 {
        self.by_id.get(&id).map_or(0.0, |e| e.2)
    }
}

/// What differs between the controllers' junction checks.
#[derive(Clone, Copy, Debug)]
struct CheckOptions<'a> {
    /// Check every conflicting movement, not only those the CAV yields to (`aim`).
    all_conflicts: bool,
    /// Road users to leave out (`aim`: the CAVs, which hold reservations).
    skip: &'a [u32],
    /// The factor on the margins ([`RuleState::margin_scale`]).
    margin_scale: f64,
}

/// The junction check shared by `rule`, `rule-bev` and `aim` for one CAV: `(clear, creep_limit)`.
///
/// A collision check on predicted occupation times, as Autoware's intersection module does: for
/// each conflict zone ahead, the CAV's own window `[t_in, t_out]` (from its state, accelerating
/// at 2 m/s² up to the curve or speed limit) is compared with the window of every perceived road
/// user on a movement the CAV yields to (or on any conflicting movement when
/// `opts.all_conflicts`), predicted at constant speed (one setting off, slower than 3 m/s,
/// accelerating; one standing before the zone is taken to be waiting, like Autoware's
/// stopped-object threshold, and so is one on a movement that must yield that is braking to a
/// stop before the zone). Not clear if the other arrives less than `opts.margin_scale ×`
/// [`MARGIN_AFTER_S`] after the CAV would leave and leaves less than `opts.margin_scale ×`
/// [`MARGIN_BEFORE_S`] before it would arrive. A road user on a movement that must yield to the
/// CAV is checked the same way once it is in the zone or would need more than
/// [`YIELD_DECEL_MPS2`] to stop before it (it has taken the gap too). Also not clear if any road
/// user, whatever its right of way, is due at a zone ahead within 1.5 s and would need more than
/// 3.5 m/s² to stop before it (one that is not going to yield). `creep_limit` is the arc length
/// where the first conflict zone starts (the front bumper stays before it while waiting).
fn junction_check(
    map: &Map,
    info: &[MovementInfo],
    c: &CavInput<'_>,
    opts: CheckOptions<'_>,
    tracks: &Tracks,
    scratch: &mut Vec<(usize, f64)>,
) -> (bool, f64) {
    let m = &map.movements[c.movement];
    let front = c.s + c.params.length / 2.0;
    let cap = info[c.movement].curve_speed.min(map.speed_limit);
    let mut clear = true;
    let mut first_zone = f64::INFINITY;
    for (_, span_me, _, _) in map.conflicts_of(c.movement) {
        if span_me[1] > front {
            first_zone = first_zone.min(span_me[0]);
        }
    }
    for obj in c.objects {
        if opts.skip.contains(&obj.id) || geom::dist(obj.pos, c.k.pos) > 120.0 {
            continue;
        }
        locate(map, info, obj, scratch);
        let v = obj.speed();
        for &(om, so) in scratch.iter() {
            let Some((_, span_me, span_o, _)) = map.conflicts_of(c.movement).find(|x| x.0 == om)
            else {
                continue;
            };
            if span_me[1] < c.s {
                continue; // I am through this zone
            }
            // Spans are of centre positions (padded by half a car length): compare centres.
            if so > span_o[1] {
                continue; // it is through
            }
            let inside = so >= span_o[0];
            let fr = so + obj.length / 2.0;
            let acc = tracks.accel(obj.id);
            let stopping_before = !inside
                && !map.movements[om].yields_to.is_empty()
                && acc < -0.5
                && fr + v * v / (2.0 * -acc) < span_o[0] - 0.5;
            // One that must yield to the CAV but can no longer stop comfortably before the zone
            // (or is in it) is not going to: check it like one with right of way.
            let d_o = (span_o[0] - fr).max(0.01);
            let not_yielding = inside
                || v >= STOPPED_MPS && !stopping_before && v * v / (2.0 * d_o) > YIELD_DECEL_MPS2;
            if opts.all_conflicts || m.yields_to.contains(&om) || not_yielding {
                let f_in = if inside {
                    0.0
                } else if v < STOPPED_MPS || stopping_before {
                    f64::INFINITY
                } else {
                    crate::world::gap_arrival(span_o[0] - so, v, map.speed_limit)
                };
                let f_out = if v < STOPPED_MPS || stopping_before {
                    if inside {
                        f64::INFINITY
                    } else {
                        f_in
                    }
                } else {
                    f_in + (span_o[1] - so.max(span_o[0])) / v.max(1.0)
                };
                let t_in = crate::world::travel_time(
                    (span_me[0] - c.s).max(0.0),
                    c.k.speed,
                    CAV_IDM.accel,
                    cap,
                );
                let t_out =
                    crate::world::travel_time(span_me[1] - c.s, c.k.speed, CAV_IDM.accel, cap);
                if f_in < t_out + opts.margin_scale * MARGIN_AFTER_S
                    && f_out + opts.margin_scale * MARGIN_BEFORE_S > t_in
                {
                    clear = false;
                }
            }
            let eta = if inside {
                0.0
            } else {
                (span_o[0] - fr) / v.max(0.1)
            };
            if eta < 1.5 && (inside || v * v / (2.0 * d_o) > 3.5) && span_me[0] > front - 1.0 {
                clear = false;
            }
        }
    }
    (clear, first_zone)
}

/// Whether a perceived road user is inside a conflict zone ahead of the CAV that the CAV has not
/// entered and can still stop before (at its maximum braking).
fn emergency_ahead(map: &Map, info: &[MovementInfo], c: &CavInput<'_>) -> bool {
    let front = c.s + c.params.length / 2.0;
    let stop = c.k.speed * c.k.speed / (2.0 * c.params.max_brake) + 0.5;
    let mut found = Vec::new();
    for obj in c.objects {
        if geom::dist(obj.pos, c.k.pos) > 40.0 || obj.class == ObjectClass::Pedestrian {
            continue;
        }
        locate(map, info, obj, &mut found);
        for &(om, so) in &found {
            for (x, span_me, span_o, _) in map.conflicts_of(c.movement) {
                if x == om
                    && span_me[0] - front >= stop
                    && span_me[0] - front < 30.0
                    && so + obj.length / 2.0 >= span_o[0]
                    && so - obj.length / 2.0 <= span_o[1]
                {
                    return true;
                }
            }
        }
    }
    false
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct RuleState {
    committed: bool,
    at_limit_since: Option<f64>,
    clear_since: Option<f64>,
    stopped_at_line: bool,
    /// When the CAV first stood at the stop line waiting to enter; it counts until the CAV
    /// commits ([`RuleState::margin_scale`]).
    waiting_since: Option<f64>,
}

impl RuleState {
    /// The factor on the gap margins at time `t`: 1 until [`IMPATIENCE_AFTER_S`] of waiting,
    /// then down to 0 over [`IMPATIENCE_RAMP_S`].
    fn margin_scale(&self, t: f64) -> f64 {
        match self.waiting_since {
            Some(since) if !self.committed => {
                (1.0 - (t - since - IMPATIENCE_AFTER_S) / IMPATIENCE_RAMP_S).clamp(0.0, 1.0)
            }
            _ => 1.0,
        }
    }
}

/// The rule-based driver (module docs).
#[derive(Clone, Debug)]
pub struct Rule {
    sensing: Sensing,
    state: HashMap<usize, RuleState>,
    tracks: Tracks,
    scratch: Vec<(usize, f64)>,
}

impl Rule {
    /// The rule driver with the given sensing (onboard: `rule`, BEV: `rule-bev`).
    pub fn new(sensing: Sensing) -> Rule {
        Rule {
            sensing,
            state: HashMap::new(),
            tracks: Tracks::default(),
            scratch: Vec::new(),
        }
    }
}

/// The longitudinal part of the rule driver for one CAV, given whether it may go.
fn rule_accel(
    t: f64,
    map: &Map,
    info: &[MovementInfo],
    c: &CavInput<'_>,
    st: &mut RuleState,
    clear: bool,
    creep_limit: f64,
) -> f64 {
    let m = &map.movements[c.movement];
    let v = c.k.speed;
    let front = c.s + c.params.length / 2.0;
    let mut a = cruise_accel(map, info, c);
    let idm = IdmParams {
        desired_speed: map.speed_limit,
        ..CAV_IDM
    };
    if emergency_ahead(map, info, c) {
        // A road user sits in a conflict zone ahead that this CAV can still stop before.
        let d = (creep_limit - front - 0.5).max(0.0);
        a = a.min(vehicle::stop_at(&idm, v, d));
    }
    if st.committed {
        return a;
    }
    let limit = (creep_limit - 0.5).max(m.s_stop);
    let braking = v * v / (2.0 * c.params.max_brake);
    // Debounce: a CAV that is waiting goes only once the way has been clear for
    // `CLEAR_HOLD_S` (one missed detection must not send it off).
    let since = if clear {
        *st.clear_since.get_or_insert(t)
    } else {
        t
    };
    if !clear {
        st.clear_since = None;
    }
    let clear = clear && (v > 2.0 || t - since >= CLEAR_HOLD_S);
    if !clear {
        // Wait: stop at the stop line, then pull up at creeping speed to the edge of the first
        // conflict zone (a shorter way across makes gaps usable sooner, as drivers do); one that
        // can no longer stop before the point of no return goes on (stopping inside a conflict
        // zone is worse).
        let at_line = front >= m.s_stop - 0.5;
        if at_line && v < 0.3 {
            st.stopped_at_line = true;
            st.waiting_since.get_or_insert(t);
        }
        let target = if !st.stopped_at_line && m.s_stop - front >= braking {
            Some((m.s_stop, idm))
        } else if limit - front >= braking || v < 0.5 {
            Some((
                limit,
                IdmParams {
                    desired_speed: CREEP_SPEED_MPS,
                    ..idm
                },
            ))
        } else {
            None
        };
        match target {
            Some((x, p)) => a = a.min(vehicle::stop_at(&p, v, x - front)),
            None => st.committed = true,
        }
        st.at_limit_since = None;
    } else if !c.sight_clear && front < limit - 0.3 {
        // Occluded: creep towards the first conflict zone.
        if front >= m.s_stop - 0.5 {
            let creep = IdmParams {
                desired_speed: CREEP_SPEED_MPS,
                ..idm
            };
            a = a.min(vehicle::stop_at(&creep, v, limit - front));
        } else if v > CREEP_SPEED_MPS {
            // Slow to creeping speed by the stop line.
            let d = (m.s_stop - front).max(1.0);
            a = a.min((CREEP_SPEED_MPS * CREEP_SPEED_MPS - v * v) / (2.0 * d));
        }
    } else if !c.sight_clear {
        // At the creep limit, view still blocked: wait a moment, then go on what is seen.
        let since = *st.at_limit_since.get_or_insert(t);
        if t - since < CREEP_WAIT_S {
            a = a.min(vehicle::stop_at(&idm, v, limit - front));
        } else {
            st.committed = true;
        }
    }
    // Clear (and in sight): drive on, checking again every step until the point of no return.
    if front > limit {
        st.committed = true;
    }
    a
}

impl Controller for Rule {
    fn name(&self) -> &'static str {
        match self.sensing {
            Sensing::Onboard => "rule",
            Sensing::Bev => "rule-bev",
        }
    }

    fn placement(&self) -> Placement {
        match self.sensing {
            Sensing::Onboard => Placement::Onboard,
            Sensing::Bev => Placement::Rsu,
        }
    }

    fn sensing(&self) -> Sensing {
        self.sensing
    }

    fn reset(&mut self, _map: &Map) {
        self.state.clear();
        self.tracks.by_id.clear();
    }

    fn act(
        &mut self,
        t: f64,
        map: &Map,
        info: &[MovementInfo],
        cavs: &[CavInput<'_>],
        out: &mut [[f64; 2]],
    ) {
        for (c, o) in cavs.iter().zip(out.iter_mut()) {
            let st = self.state.entry(c.index).or_default();
            self.tracks.update(t, c.objects);
            let opts = CheckOptions {
                all_conflicts: false,
                skip: &[],
                margin_scale: st.margin_scale(t),
            };
            let (clear, limit) =
                junction_check(map, info, c, opts, &self.tracks, &mut self.scratch);
            let a = rule_accel(t, map, info, c, st, clear, limit);
            *o = [a, steer_for(&map.movements[c.movement], c)];
        }
    }
}

/// First-come-first-served conflict-zone reservation at the RSU (module docs).
#[derive(Clone, Debug, Default)]
pub struct Aim {
    queue: Vec<usize>,
    granted: Vec<usize>,
    state: HashMap<usize, RuleState>,
    tracks: Tracks,
    scratch: Vec<(usize, f64)>,
}

impl Aim {
    /// A fresh intersection manager.
    pub fn new() -> Aim {
        Aim::default()
    }
}

/// AIM requests are made this far before the junction entry, m.
pub const AIM_REQUEST_M: f64 = 60.0;

impl Controller for Aim {
    fn name(&self) -> &'static str {
        "aim"
    }

    fn placement(&self) -> Placement {
        Placement::Rsu
    }

    fn sensing(&self) -> Sensing {
        Sensing::Bev
    }

    fn reset(&mut self, _map: &Map) {
        self.queue.clear();
        self.granted.clear();
        self.state.clear();
        self.tracks.by_id.clear();
    }

    fn act(
        &mut self,
        t: f64,
        map: &Map,
        info: &[MovementInfo],
        cavs: &[CavInput<'_>],
        out: &mut [[f64; 2]],
    ) {
        // Requests, in order of arrival.
        for c in cavs {
            let m = &map.movements[c.movement];
            if !self.queue.contains(&c.index)
                && m.s_entry - (c.s + c.params.length / 2.0) <= AIM_REQUEST_M
            {
                self.queue.push(c.index);
            }
        }
        // A granted CAV holds its zones until it is past them all.
        let progress: HashMap<usize, (usize, f64)> =
            cavs.iter().map(|c| (c.index, (c.movement, c.s))).collect();
        self.granted.retain(|g| {
            progress.get(g).is_some_and(|&(mv, s)| {
                let last = map.conflicts_of(mv).map(|c| c.1[1]).fold(0.0f64, f64::max);
                s - VehicleParams::CAR.length / 2.0 <= last
            })
        });
        for (c, o) in cavs.iter().zip(out.iter_mut()) {
            let st = self.state.entry(c.index).or_default();
            let granted_now = self.granted.contains(&c.index);
            let mut clear = granted_now;
            self.tracks.update(t, c.objects);
            let opts = CheckOptions {
                all_conflicts: true,
                skip: c.cav_ids,
                margin_scale: st.margin_scale(t),
            };
            let (human_clear, limit) =
                junction_check(map, info, c, opts, &self.tracks, &mut self.scratch);
            if !granted_now && self.queue.contains(&c.index) {
                // FCFS: every earlier request must be granted or gone, and no granted CAV may
                // share a conflict zone with this one.
                let pos = self.queue.iter().position(|&q| q == c.index).unwrap_or(0);
                let earlier_waiting = self.queue[..pos].iter().any(|q| {
                    !self.granted.contains(q)
                        && progress.contains_key(q)
                        && conflicting(map, &progress, *q, c.movement)
                });
                let zone_taken = self
                    .granted
                    .iter()
                    .any(|g| conflicting(map, &progress, *g, c.movement));
                if human_clear && !earlier_waiting && !zone_taken {
                    self.granted.push(c.index);
                    clear = true;
                }
            }
            let mut input = c.clone();
            input.sight_clear = true;
            // A grant is the CAV-to-CAV part; the road users who hold no reservation are
            // checked every step up to the point of no return, as rule-bev does.
            let a = rule_accel(t, map, info, &input, st, clear && human_clear, limit);
            *o = [a, steer_for(&map.movements[c.movement], c)];
        }
        // Forget CAVs that are gone.
        self.queue
            .retain(|q| progress.contains_key(q) || self.granted.contains(q));
    }
}

fn conflicting(
    map: &Map,
    progress: &HashMap<usize, (usize, f64)>,
    other: usize,
    mine: usize,
) -> bool {
    let Some(&(mv, s)) = progress.get(&other) else {
        return false;
    };
    map.conflicts_of(mine)
        .any(|c| c.0 == mv && s - VehicleParams::CAR.length / 2.0 <= c.2[1])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn car(id: u32, speed: f64) -> Perceived {
        Perceived {
            id,
            class: ObjectClass::Car,
            pos: [0.0, 0.0],
            heading: 0.0,
            vel: [speed, 0.0],
            length: 4.5,
            width: 1.8,
        }
    }

    #[test]
    fn the_gap_margins_shrink_only_after_waiting_long() {
        let mut st = RuleState::default();
        assert_eq!(st.margin_scale(100.0), 1.0, "not waiting");
        st.waiting_since = Some(10.0);
        assert_eq!(st.margin_scale(10.0 + IMPATIENCE_AFTER_S), 1.0);
        let half = 10.0 + IMPATIENCE_AFTER_S + IMPATIENCE_RAMP_S / 2.0;
        assert!((st.margin_scale(half) - 0.5).abs() < 1e-12);
        assert_eq!(st.margin_scale(1e6), 0.0);
        st.committed = true;
        assert_eq!(st.margin_scale(1e6), 1.0, "a committed CAV no longer waits");
    }

    #[test]
    fn a_road_user_that_can_no_longer_yield_blocks_the_cav() {
        let map = crate::map::load("cross4").unwrap();
        let info = crate::world::movement_info(&map);
        // A CAV with right of way, at rest before its first conflict zone, and a driver going
        // straight on a movement that must yield to it.
        let (mc, mo, span_c, span_o) = map
            .conflicts
            .iter()
            .flat_map(|z| {
                [
                    (z.a, z.b, z.a_span, z.b_span),
                    (z.b, z.a, z.b_span, z.a_span),
                ]
            })
            .find(|&(a, b, _, _)| {
                let (ma, mb) = (&map.movements[a], &map.movements[b]);
                mb.yields_to.contains(&a) && !ma.yields_to.contains(&b) && mb.turn == Turn::Straight
            })
            .expect("cross4 has a priority conflict");
        let m = &map.movements[mc];
        let first = map
            .conflicts_of(mc)
            .map(|z| z.1[0])
            .fold(span_c[0], f64::min);
        let s = first - VehicleParams::CAR.length / 2.0 - 1.0;
        let k = Kinematics {
            pos: m.path.point_at(s),
            heading: m.path.heading_at(s),
            speed: 0.0,
            steer: 0.0,
            accel: 0.0,
            yaw_rate: 0.0,
        };
        let check = |before_zone: f64, speed: f64| {
            let path = &map.movements[mo].path;
            let so = span_o[0] - before_zone;
            let h = path.heading_at(so);
            let other = Perceived {
                pos: path.point_at(so),
                heading: h,
                vel: [speed * h.cos(), speed * h.sin()],
                ..car(5, 0.0)
            };
            let objects = [other];
            let c = CavInput {
                index: 0,
                id: 1,
                k,
                params: VehicleParams::CAR,
                movement: mc,
                s,
                objects: &objects,
                cav_ids: &[],
                sight_clear: true,
            };
            let opts = CheckOptions {
                all_conflicts: false,
                skip: &[],
                margin_scale: 1.0,
            };
            junction_check(&map, &info, &c, opts, &Tracks::default(), &mut Vec::new()).0
        };
        // 40 m out at 10 m/s it can still stop at 1.25 m/s²: it is expected to yield.
        assert!(
            check(40.0, 10.0),
            "a driver who can still yield does not hold the CAV"
        );
        // 18 m out at 10 m/s it would need 2.8 m/s²: it has taken the gap (and is 1.8 s away,
        // too far for the 1.5 s emergency check).
        assert!(
            !check(18.0, 10.0),
            "a driver who can no longer yield holds the CAV"
        );
        // Standing 18 m out it waits.
        assert!(check(18.0, 0.0));
    }

    #[test]
    fn tracks_estimate_a_braking_road_users_deceleration() {
        let mut tr = Tracks::default();
        // Braking at 2 m/s² from 10 m/s, frames every 0.1 s; the same frame twice counts once.
        for k in 0..30 {
            let t = 0.1 * k as f64;
            tr.update(t, &[car(7, 10.0 - 2.0 * t), car(8, 6.0)]);
            tr.update(t, &[car(7, 10.0 - 2.0 * t)]);
        }
        assert!((tr.accel(7) + 2.0).abs() < 0.05, "{}", tr.accel(7));
        assert!(tr.accel(8).abs() < 1e-9);
        assert_eq!(tr.accel(99), 0.0, "unknown track");
        // A track seen again after a gap starts from zero, not from a stale difference.
        tr.update(10.0, &[car(7, 9.0)]);
        assert_eq!(tr.accel(7), 0.0);
    }
}
