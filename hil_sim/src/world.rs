//! The plant's state and its step: vehicles (CAVs and human drivers), pedestrians, spawning,
//! collisions, and the human driver model.
//!
//! # Human drivers
//!
//! Every background vehicle follows its movement's centre line with pure pursuit and sets its
//! acceleration as the most restrictive of:
//! - IDM car following behind the nearest road user on its path (vehicles and pedestrians);
//! - the curve speed of its movement (`√(3 m/s² / κ_max)`), approached at constant deceleration;
//! - **gap acceptance**: a driver whose movement must yield (the map's right-of-way) stops at the
//!   stop line unless every road user on a movement it yields to is either past the conflict zone
//!   or arrives there ([`gap_arrival`]: at its speed, or accelerating at 1.5 m/s² if it is just
//!   setting off) no sooner than the driver's own critical gap (drawn per driver, normal with the
//!   configured mean and spread, clipped to 2–8 s). The decision is re-taken once per reaction
//!   time; once the driver's front is past the stop line and it has decided to go, it is
//!   committed. A configured share of drivers do not yield at all;
//! - pedestrians on a crosswalk its path crosses, near its lane: stop before the crosswalk;
//! - **coordination among drivers**: it also waits while going would put it in a conflict zone
//!   within 1 s of a human driver who has already set off through it (predicted occupation
//!   times, as in SUMO's junction model). CAVs are not part of this: a human sees a CAV but does
//!   not know its plan;
//! - **don't block the box**: it also waits at the stop line while it could not clear the
//!   junction (a pedestrian walking on the exit crosswalk, the vehicle ahead standing just past
//!   the exit);
//! - **occupied conflict zones**: a road user inside a conflict zone ahead (within 50 m) that will
//!   still be there when the driver arrives, or one due there within 1 s, makes the driver brake
//!   for the zone's entry — but only after its reaction time has passed since the hazard
//!   appeared, only where it can still stop, and never harder than its vehicle can brake. Inside
//!   the junction the first vehicle in goes first: a driver there waits only for vehicles that
//!   entered before it, so waits never form a cycle.
//!
//! Human drivers perceive ground truth (they are the plant, not the system under test); their
//! imperfection is the reaction time, the spread of critical gaps and the non-yielding share.
//!
//! Pedestrians walk across crosswalks at a constant speed; they wait for a moving vehicle in
//! their way and step around a standing one (touching a standing vehicle is not a collision). A careful one waits at the kerb until
//! no vehicle is due at the crosswalk within 4 s; a careless one (configured share) steps out
//! without looking.

use std::f64::consts::FRAC_1_SQRT_2;
use std::sync::Arc;

use runtime::rng::Rng;

use crate::config::SimConfig;
use crate::geom::{self, Obb, P2};
use crate::map::{Map, Turn};
use crate::record::{AgentKind, CollisionRecord, Track, TrackPoint};
use crate::vehicle::{self, IdmParams, Kinematics, VehicleParams};

/// The driver of a vehicle.
#[derive(Clone, Debug, PartialEq)]
pub enum Driver {
    /// A human driver (background traffic), or a CAV that finished and drives on by itself.
    Human(Human),
    /// CAV number `n` of the episode, driven by the controller under test.
    Cav(usize),
}

/// One human driver's character and state.
#[derive(Clone, Debug, PartialEq)]
pub struct Human {
    /// Car-following parameters.
    pub idm: IdmParams,
    /// The driver's factor on the base critical gaps.
    pub gap_factor: f64,
    /// Reaction time, s.
    pub reaction: f64,
    /// Whether the driver yields where the map says so.
    pub yields: bool,
    committed: bool,
    stopping: bool,
    next_decision: f64,
    hazard_since: Option<f64>,
}

impl Human {
    /// Whether the driver has decided to wait (at the stop line or before the first conflict
    /// zone).
    pub fn waiting(&self) -> bool {
        self.stopping
    }

    /// Whether the driver is past its point of no return.
    pub fn committed(&self) -> bool {
        self.committed
    }
}

/// A vehicle on the map.
#[derive(Clone, Debug, PartialEq)]
pub struct Vehicle {
    /// Id (unique in the episode; also the BEV track id).
    pub id: u32,
    /// Kind.
    pub kind: AgentKind,
    /// Size and limits.
    pub params: VehicleParams,
    /// State.
    pub k: Kinematics,
    /// The movement it drives (index into the map's movements).
    pub movement: usize,
    /// Progress along the movement's path, m (centre of the box).
    pub s: f64,
    /// Lateral offset from the path, m.
    pub lateral: f64,
    /// Who drives it.
    pub driver: Driver,
    /// Acceleration of the step before, for jerk.
    pub prev_accel: f64,
    /// When its front bumper entered the junction area, s.
    pub entered_junction_at: Option<f64>,
}

impl Vehicle {
    /// Its box.
    pub fn obb(&self) -> Obb {
        Obb {
            c: self.k.pos,
            heading: self.k.heading,
            hl: self.params.length / 2.0,
            hw: self.params.width / 2.0,
        }
    }

    /// Velocity vector, m/s.
    pub fn velocity(&self) -> P2 {
        geom::scale(geom::unit(self.k.heading), self.k.speed)
    }
}

/// A pedestrian.
#[derive(Clone, Debug, PartialEq)]
pub struct Pedestrian {
    /// Id.
    pub id: u32,
    /// The crosswalk (index into the map's crosswalks).
    pub crosswalk: usize,
    /// Walks from end `a` to end `b` (else `b` to `a`).
    pub from_a: bool,
    /// Fraction of the crossing done, `[0, 1]`.
    pub u: f64,
    /// Walking speed, m/s.
    pub speed: f64,
    /// Steps out without looking.
    pub careless: bool,
    /// Walking (else waiting at the kerb).
    pub walking: bool,
    /// Position, m.
    pub pos: P2,
    /// Heading, rad.
    pub heading: f64,
}

/// A vehicle slower than this is standing: walkers step around it, and touching it is not a
/// collision, m/s.
pub const STANDING_MPS: f64 = 0.3;

/// Half the side of a pedestrian's box, m.
pub const PED_HALF_M: f64 = 0.3;

impl Pedestrian {
    /// Its box.
    pub fn obb(&self) -> Obb {
        Obb {
            c: self.pos,
            heading: self.heading,
            hl: PED_HALF_M,
            hw: PED_HALF_M,
        }
    }

    /// Velocity vector, m/s.
    pub fn velocity(&self) -> P2 {
        if self.walking {
            geom::scale(geom::unit(self.heading), self.speed)
        } else {
            [0.0, 0.0]
        }
    }
}

/// Something to put on the map at a given time.
#[derive(Clone, Debug, PartialEq)]
pub enum SpawnKind {
    /// A background vehicle at the start of `movement`.
    Human {
        /// Movement.
        movement: usize,
        /// Truck instead of car.
        truck: bool,
    },
    /// CAV number `index`, `distance` m before its junction entry, at `speed`.
    Cav {
        /// CAV number.
        index: usize,
        /// Movement.
        movement: usize,
        /// Distance before the junction entry, m.
        distance: f64,
        /// Initial speed, m/s.
        speed: f64,
    },
    /// A pedestrian at one end of a crosswalk.
    Pedestrian {
        /// Crosswalk.
        crosswalk: usize,
        /// Starts at end `a`.
        from_a: bool,
        /// Walking speed, m/s.
        speed: f64,
        /// Steps out without looking.
        careless: bool,
    },
}

/// A scheduled spawn.
#[derive(Clone, Debug, PartialEq)]
pub struct Spawn {
    /// Time, s.
    pub t: f64,
    /// What.
    pub what: SpawnKind,
}

/// Per-movement facts computed once.
#[derive(Clone, Debug, PartialEq)]
pub struct MovementInfo {
    /// Curve speed, m/s.
    pub curve_speed: f64,
    /// `(crosswalk, s_lo, s_hi)`: where the path crosses each crosswalk.
    pub crosswalks: Vec<(usize, f64, f64)>,
    /// Arc length where the first conflict zone begins, m; the junction entry if the movement
    /// has no conflicts.
    pub first_zone: f64,
    /// The point of no return for the front bumper, m: 1 m before the first conflict zone, or
    /// the stop line (+0.5 m) if a car waiting there would stand on a crosswalk.
    pub commit_at: f64,
}

/// What became of CAV `n` so far.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CavStatus {
    /// Its vehicle id once spawned.
    pub id: Option<u32>,
    /// Movement.
    pub movement: usize,
    /// When it appeared, s.
    pub spawned_at: Option<f64>,
    /// When it entered the control zone, s.
    pub entered_zone_at: Option<f64>,
    /// When it left the junction area, s.
    pub exited_at: Option<f64>,
    /// It left the road.
    pub off_road: bool,
    /// Largest |jerk| so far, m/s³.
    pub max_jerk: f64,
    /// Sum of squared jerk over its steps in the control zone.
    pub jerk_sq_sum: f64,
    /// Steps counted in `jerk_sq_sum`.
    pub jerk_steps: u32,
    /// Smallest TTC to any road user while in the control zone, s.
    pub min_ttc: f64,
}

/// The plant.
#[derive(Clone, Debug)]
pub struct World {
    /// The map.
    pub map: Arc<Map>,
    /// Per-movement facts.
    pub info: Arc<Vec<MovementInfo>>,
    /// Configuration.
    pub cfg: SimConfig,
    /// Time, s.
    pub t: f64,
    /// Steps taken.
    pub steps: u64,
    /// Vehicles on the map.
    pub vehicles: Vec<Vehicle>,
    /// Pedestrians on the map.
    pub peds: Vec<Pedestrian>,
    /// Parked cars on the shoulders: `(id, box)`; they never move, occlude sight and can be hit.
    pub parked: Vec<(u32, Obb)>,
    /// CAVs of the episode.
    pub cavs: Vec<CavStatus>,
    /// The first collision.
    pub collision: Option<CollisionRecord>,
    /// Vehicle-steps simulated (a vehicle present for one step counts one).
    pub vehicle_steps: u64,
    spawns: Vec<Spawn>,
    next_id: u32,
    rng: Rng,
    recording: Option<Vec<Track>>,
    by_movement: Vec<Vec<usize>>,
}

/// Speed drivers slow to when a pedestrian waits at a crosswalk ahead, m/s.
const KERB_CAUTION_MPS: f64 = 10.0;
/// … within this distance of the crosswalk, m.
const KERB_CAUTION_M: f64 = 25.0;
/// Lateral acceleration drivers accept in curves, m/s².
const CURVE_LAT_ACCEL: f64 = 3.0;

/// The base critical gap of `movement` from `gaps` (`[minor left, minor straight, minor right,
/// major left]`, as [`crate::config::TrafficConfig::critical_gaps_s`]).
pub fn critical_gap(gaps: &[f64; 4], map: &Map, movement: usize) -> f64 {
    let m = &map.movements[movement];
    let major = map.approaches[usize::from(m.entry)].major;
    match (major, m.turn) {
        (true, _) => gaps[3],
        (false, Turn::Left) => gaps[0],
        (false, Turn::Straight) => gaps[1],
        (false, Turn::Right) => gaps[2],
    }
}

/// Facts about each movement of `map`.
pub fn movement_info(map: &Map) -> Vec<MovementInfo> {
    let mut info = movement_facts(map);
    for (i, f) in info.iter_mut().enumerate() {
        let m = &map.movements[i];
        f.first_zone = map
            .conflicts_of(i)
            .map(|c| c.1[0])
            .filter(|&s| s > m.s_stop)
            .fold(m.s_entry.max(m.s_stop), f64::min);
        let wait_front = (f.first_zone - 1.0).max(m.s_stop + 0.5);
        // A car (4.6 m) waiting with its front there must not stand on a crosswalk.
        let rear = wait_front - VehicleParams::CAR.length;
        let on_crosswalk = f
            .crosswalks
            .iter()
            .any(|&(_, lo, hi)| lo < wait_front && hi > rear);
        f.commit_at = if on_crosswalk {
            m.s_stop + 0.5
        } else {
            wait_front
        };
    }
    info
}

fn movement_facts(map: &Map) -> Vec<MovementInfo> {
    map.movements
        .iter()
        .map(|m| {
            let mut kmax: f64 = 0.0;
            let mut s = m.s_entry;
            while s + 2.0 <= m.s_exit {
                let dh = geom::wrap(m.path.heading_at(s + 2.0) - m.path.heading_at(s)).abs();
                kmax = kmax.max(dh / 2.0);
                s += 1.0;
            }
            let curve_speed = if kmax > 1e-3 {
                (CURVE_LAT_ACCEL / kmax).sqrt().min(map.speed_limit)
            } else {
                map.speed_limit
            };
            let mut crosswalks = Vec::new();
            for (ci, cw) in map.crosswalks.iter().enumerate() {
                let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
                let mut s = 0.0;
                while s <= m.path.length() {
                    let p = m.path.point_at(s);
                    if point_segment_distance(p, cw.a, cw.b) < cw.width / 2.0 {
                        lo = lo.min(s);
                        hi = hi.max(s);
                    }
                    s += 0.25;
                }
                if lo <= hi {
                    crosswalks.push((ci, lo, hi));
                }
            }
            MovementInfo {
                curve_speed,
                crosswalks,
                first_zone: 0.0,
                commit_at: 0.0,
            }
        })
        .collect()
}

/// Time to cover `d` m from speed `v`, accelerating at `a` up to `cap` (and cruising at `cap`,
/// or at `v` if it is faster already).
pub fn travel_time(d: f64, v: f64, a: f64, cap: f64) -> f64 {
    if d <= 0.0 {
        return 0.0;
    }
    let v = v.max(0.0);
    let cap = cap.max(0.5);
    if v >= cap {
        return d / v;
    }
    let d_acc = (cap * cap - v * v) / (2.0 * a);
    if d <= d_acc {
        (-v + (v * v + 2.0 * a * d).sqrt()) / a
    } else {
        (cap - v) / a + (d - d_acc) / cap
    }
}

/// Speed below which a road user counts as setting off (it may still accelerate), m/s.
pub const SETTING_OFF_MPS: f64 = 3.0;

/// Arrival time for gap acceptance: at its current speed for a road user that is moving, as in
/// the critical-gap definition; one that is just setting off (slower than [`SETTING_OFF_MPS`])
/// by [`arrival_time`], since it will speed up.
pub fn gap_arrival(d: f64, v: f64, speed_limit: f64) -> f64 {
    if v < SETTING_OFF_MPS {
        arrival_time(d, v, speed_limit)
    } else {
        d / v
    }
}

/// Acceleration assumed for a road user that may set off or speed up, m/s².
pub const SETTING_OFF_ACCEL: f64 = 1.5;

/// The earliest a road user `d` m away at speed `v` can plausibly arrive: accelerating at
/// [`SETTING_OFF_ACCEL`] up to the speed limit (a driver waiting at the opposite stop line may
/// set off now, so a gap is judged by when it could come, not by its current speed alone).
pub fn arrival_time(d: f64, v: f64, speed_limit: f64) -> f64 {
    travel_time(d, v, SETTING_OFF_ACCEL, speed_limit)
}

/// Distance from `p` to the segment `a–b`.
pub fn point_segment_distance(p: P2, a: P2, b: P2) -> f64 {
    let d = geom::sub(b, a);
    let t = (geom::dot(geom::sub(p, a), d) / geom::dot(d, d).max(1e-12)).clamp(0.0, 1.0);
    geom::dist(p, geom::add(a, geom::scale(d, t)))
}

impl World {
    /// An empty world on `map` with the given configuration and random seed; nothing is on the
    /// map until spawns are scheduled ([`World::schedule`]) and time passes.
    pub fn new(map: Arc<Map>, info: Arc<Vec<MovementInfo>>, cfg: SimConfig, seed: u64) -> World {
        let n = map.movements.len();
        World {
            map,
            info,
            cfg,
            t: 0.0,
            steps: 0,
            vehicles: Vec::with_capacity(32),
            peds: Vec::with_capacity(16),
            parked: Vec::new(),
            cavs: Vec::new(),
            collision: None,
            vehicle_steps: 0,
            spawns: Vec::new(),
            next_id: 1,
            rng: Rng::new(seed),
            recording: None,
            by_movement: vec![Vec::new(); n],
        }
    }

    /// Keeps every road user's trajectory from now on ([`World::take_tracks`]).
    pub fn record(&mut self) {
        self.recording = Some(Vec::new());
    }

    /// The trajectories recorded so far.
    pub fn take_tracks(&mut self) -> Vec<Track> {
        self.recording.take().unwrap_or_default()
    }

    /// Takes a generated schedule: parks its parked cars (skipping spots that are not clear) and
    /// schedules its spawns.
    pub fn load_schedule(&mut self, schedule: crate::scenario::Schedule) {
        for &(approach, distance) in &schedule.parked {
            let _ = self.park(approach, distance);
        }
        self.schedule(schedule.spawns);
    }

    /// Adds spawns to the schedule.
    pub fn schedule(&mut self, spawns: impl IntoIterator<Item = Spawn>) {
        for s in spawns {
            if let SpawnKind::Cav {
                index, movement, ..
            } = s.what
            {
                if self.cavs.len() <= index {
                    self.cavs.resize(index + 1, CavStatus::default());
                }
                self.cavs[index].movement = movement;
                self.cavs[index].min_ttc = f64::INFINITY;
            }
            self.spawns.push(s);
        }
        // Latest first, so the next one is popped from the end; ties keep insertion order.
        self.spawns.sort_by(|a, b| b.t.total_cmp(&a.t));
    }

    /// The vehicle of CAV `n`, if it is on the map.
    pub fn cav_vehicle(&self, n: usize) -> Option<&Vehicle> {
        let id = self.cavs.get(n)?.id?;
        self.vehicles.iter().find(|v| v.id == id)
    }

    /// Whether every CAV of the episode has spawned and left the control zone (background
    /// traffic still to come does not matter).
    pub fn all_cavs_through(&self) -> bool {
        !self.cavs.is_empty() && self.cavs.iter().all(|c| c.exited_at.is_some())
    }

    /// Whether every scheduled spawn has happened.
    pub fn all_spawned(&self) -> bool {
        self.spawns.is_empty()
    }

    /// A new human driver drawn from the configured population.
    pub fn draw_human(&mut self) -> Human {
        let t = &self.cfg.traffic;
        let r = &mut self.rng;
        let gap_factor = (1.0 + t.critical_gap_sd * r.normal()).clamp(0.6, 1.5);
        Human {
            idm: IdmParams {
                desired_speed: self.map.speed_limit * r.range(t.speed_factor[0], t.speed_factor[1]),
                headway: r.range(1.0, 1.8),
                min_gap: 2.0,
                accel: r.range(1.5, 2.5),
                decel: r.range(2.0, 3.0),
            },
            gap_factor,
            reaction: r.range(t.reaction_time_s[0], t.reaction_time_s[1]),
            yields: r.uniform() >= t.non_yield_fraction,
            committed: false,
            stopping: false,
            next_decision: 0.0,
            hazard_since: None,
        }
    }

    fn spawn_due(&mut self) {
        let mut postponed = Vec::new();
        while let Some(s) = self.spawns.last() {
            if s.t > self.t + 1e-9 {
                break;
            }
            let Some(s) = self.spawns.pop() else { break };
            if !self.try_spawn(&s) {
                postponed.push(Spawn {
                    t: self.t + 0.5,
                    what: s.what,
                });
            }
        }
        if !postponed.is_empty() {
            self.schedule(postponed);
        }
    }

    /// Whether a vehicle of length `len` fits centred at arc length `s` of `movement` with
    /// `clear` m to spare before and behind.
    fn entry_clear(&self, movement: usize, s: f64, len: f64, clear: f64) -> bool {
        let path = &self.map.movements[movement].path;
        let p = path.point_at(s);
        self.vehicles
            .iter()
            .all(|v| geom::dist(v.k.pos, p) > clear + (len + v.params.length) / 2.0)
            && self
                .peds
                .iter()
                .all(|q| geom::dist(q.pos, p) > len / 2.0 + 1.0)
    }

    /// The highest speed up to `speed` at which a vehicle of length `len` placed at arc length
    /// `s` of `movement` can still follow the road user ahead (stopping within the gap at
    /// 3 m/s² more than the leader).
    fn safe_entry_speed(&self, movement: usize, s: f64, len: f64, speed: f64) -> f64 {
        let path = &self.map.movements[movement].path;
        let mut v = speed;
        for o in &self.vehicles {
            let (so, lat) = path.project_near(o.k.pos, s, s + 80.0);
            if so <= s || lat.abs() > 2.5 {
                continue;
            }
            let gap = so - s - (len + o.params.length) / 2.0 - 4.0;
            v = v.min(o.k.speed + (2.0 * 3.0 * gap.max(0.0)).sqrt());
        }
        v
    }

    fn try_spawn(&mut self, s: &Spawn) -> bool {
        match s.what {
            SpawnKind::Human { movement, truck } => {
                let params = if truck {
                    VehicleParams::TRUCK
                } else {
                    VehicleParams::CAR
                };
                if !self.entry_clear(movement, params.length / 2.0, params.length, 4.0) {
                    return false;
                }
                let human = self.draw_human();
                let speed = human
                    .idm
                    .desired_speed
                    .min(self.info[movement].curve_speed.max(8.0));
                let speed =
                    self.safe_entry_speed(movement, params.length / 2.0, params.length, speed);
                self.place_vehicle(
                    if truck {
                        AgentKind::Truck
                    } else {
                        AgentKind::Car
                    },
                    params,
                    movement,
                    params.length / 2.0,
                    speed,
                    Driver::Human(human),
                );
                true
            }
            SpawnKind::Cav {
                index,
                movement,
                distance,
                speed,
            } => {
                let m = &self.map.movements[movement];
                let s0 = (m.s_entry - distance).max(VehicleParams::CAR.length / 2.0);
                if !self.entry_clear(movement, s0, VehicleParams::CAR.length, 4.0) {
                    return false;
                }
                let id = self.place_vehicle(
                    AgentKind::Cav,
                    VehicleParams::CAR,
                    movement,
                    s0,
                    speed,
                    Driver::Cav(index),
                );
                let c = &mut self.cavs[index];
                c.id = Some(id);
                c.spawned_at = Some(self.t);
                true
            }
            SpawnKind::Pedestrian {
                crosswalk,
                from_a,
                speed,
                careless,
            } => {
                self.add_pedestrian(crosswalk, from_a, 0.0, speed, careless, false);
                true
            }
        }
    }

    /// Puts a pedestrian on crosswalk `crosswalk`, fraction `u` of the way across, walking at
    /// `speed`; returns its id.
    pub fn place_pedestrian(&mut self, crosswalk: usize, from_a: bool, u: f64, speed: f64) -> u32 {
        self.add_pedestrian(crosswalk, from_a, u, speed, true, true)
    }

    fn add_pedestrian(
        &mut self,
        crosswalk: usize,
        from_a: bool,
        u: f64,
        speed: f64,
        careless: bool,
        walking: bool,
    ) -> u32 {
        let cw = &self.map.crosswalks[crosswalk];
        let (a, b) = if from_a { (cw.a, cw.b) } else { (cw.b, cw.a) };
        let id = self.next_id;
        self.next_id += 1;
        self.peds.push(Pedestrian {
            id,
            crosswalk,
            from_a,
            u,
            speed,
            careless,
            walking,
            pos: geom::add(a, geom::scale(geom::sub(b, a), u)),
            heading: geom::heading(a, b),
        });
        id
    }

    /// Puts a vehicle on `movement` at arc length `s` (its centre) with `speed`, heading along
    /// the path; returns its id. For tests and RL resets; episodes spawn through the schedule.
    pub fn place_vehicle(
        &mut self,
        kind: AgentKind,
        params: VehicleParams,
        movement: usize,
        s: f64,
        speed: f64,
        driver: Driver,
    ) -> u32 {
        let path = &self.map.movements[movement].path;
        let id = self.next_id;
        self.next_id += 1;
        self.vehicles.push(Vehicle {
            id,
            kind,
            params,
            k: Kinematics {
                pos: path.point_at(s),
                heading: path.heading_at(s),
                speed,
                steer: 0.0,
                accel: 0.0,
                yaw_rate: 0.0,
            },
            movement,
            s,
            lateral: 0.0,
            driver,
            prev_accel: 0.0,
            entered_junction_at: None,
        });
        if let Some(list) = self.by_movement.get_mut(movement) {
            list.push(self.vehicles.len() - 1);
        }
        id
    }

    /// Advances the world by one step. `cav_controls[n]` is `[acceleration, steering rate]` for
    /// CAV `n` (missing entries: brake gently, steering held).
    pub fn step(&mut self, cav_controls: &[[f64; 2]]) {
        self.spawn_due();
        self.index_movements();
        let dt = self.cfg.dt;
        let n = self.vehicles.len();
        let mut controls = Vec::with_capacity(n);
        for i in 0..n {
            let c = match &self.vehicles[i].driver {
                Driver::Cav(idx) => cav_controls.get(*idx).copied().unwrap_or([-2.5, 0.0]),
                Driver::Human(_) => self.human_control(i),
            };
            controls.push(c);
        }
        for (i, c) in controls.into_iter().enumerate() {
            let v = &mut self.vehicles[i];
            v.prev_accel = v.k.accel;
            v.k.step(&v.params, c[0], c[1], dt);
            let path = &self.map.movements[v.movement].path;
            let (s, lat) = path.project_near(v.k.pos, v.s - 3.0, v.s + 6.0);
            v.s = s;
            v.lateral = lat;
            let m = &self.map.movements[v.movement];
            if v.entered_junction_at.is_none() && s + v.params.length / 2.0 > m.s_entry {
                v.entered_junction_at = Some(self.t);
            }
        }
        self.step_pedestrians();
        self.vehicle_steps += n as u64;
        self.t += dt;
        self.steps += 1;
        self.update_cavs();
        self.check_collisions();
        self.record_step();
        self.remove_finished();
        self.index_movements();
    }

    fn index_movements(&mut self) {
        for v in &mut self.by_movement {
            v.clear();
        }
        for (i, v) in self.vehicles.iter().enumerate() {
            self.by_movement[v.movement].push(i);
        }
    }

    /// The human driver model (module docs) for vehicle `i`: `[acceleration, steering rate]`.
    fn human_control(&mut self, i: usize) -> [f64; 2] {
        let map = Arc::clone(&self.map);
        let info = Arc::clone(&self.info);
        let now = self.t;
        let v = &self.vehicles[i];
        let m = &map.movements[v.movement];
        let Driver::Human(h) = &v.driver else {
            return [0.0, 0.0];
        };
        let speed = v.k.speed;
        let half = v.params.length / 2.0;
        let front = v.s + half;
        let target = vehicle::pure_pursuit(
            &m.path,
            v.s,
            v.k.pos,
            v.k.heading,
            vehicle::lookahead(speed),
            v.params.wheelbase,
        );
        let steer_rate = vehicle::steer_rate_towards(v.k.steer, target, 0.25);
        let mut a = vehicle::idm(&h.idm, speed, f64::INFINITY, 0.0);
        // Curve speed.
        let vc = info[v.movement].curve_speed;
        if speed > vc && front < m.s_exit {
            let d = (m.s_entry - front).max(1.0);
            a = a.min((vc * vc - speed * speed) / (2.0 * d));
        }
        // Leader on the path.
        let (gap, lead_speed) = self.leader_gap(i);
        if gap.is_finite() {
            a = a.min(vehicle::idm(&h.idm, speed, gap, speed - lead_speed));
        }
        // Pedestrians on crosswalks ahead.
        for &(cw, lo, _hi) in &info[v.movement].crosswalks {
            if lo <= front - 0.5 || lo - front > 40.0 {
                continue;
            }
            let blocking = self.peds.iter().any(|p| {
                p.crosswalk == cw
                    && p.walking
                    && point_segment_distance(p.pos, m.path.point_at(lo), m.path.point_at(lo + 1.0))
                        < v.params.width / 2.0 + 2.5
            });
            if blocking {
                a = a.min(vehicle::stop_at(&h.idm, speed, lo - front - 1.0));
            } else if speed > KERB_CAUTION_MPS
                && lo - front < KERB_CAUTION_M
                && self.peds.iter().any(|p| p.crosswalk == cw)
            {
                // Someone at the kerb: slow down in case they step out.
                let d = (lo - front).max(1.0);
                a = a.min((KERB_CAUTION_MPS.powi(2) - speed * speed) / (2.0 * d));
            }
        }
        // Gap acceptance, and never entering a junction that cannot be cleared. The decision is
        // taken again every reaction time until the point of no return (see
        // `MovementInfo::commit_at`).
        let commit_at = info[v.movement].commit_at;
        let mut h = h.clone();
        if !h.committed {
            if now >= h.next_decision {
                let (yield_now, exit_blocked, zone_taken) = self.decide(i, &h, (gap, lead_speed));
                h.stopping = yield_now || exit_blocked || zone_taken;
                h.next_decision = now + h.reaction;
            }
            if h.stopping {
                // Wait at the stop line, or, past it (or too close to stop there), before the
                // point of no return; a driver who can no longer stop before that goes on.
                let braking = speed * speed / (2.0 * v.params.max_brake);
                let target = if front <= m.s_stop + 0.3 && m.s_stop - front >= braking {
                    Some(m.s_stop)
                } else if commit_at - front >= braking {
                    Some(commit_at)
                } else {
                    None
                };
                match target {
                    Some(t) => a = a.min(vehicle::stop_at(&h.idm, speed, t - front)),
                    // Standing already: stay.
                    None if speed < 0.5 => a = a.min(-h.idm.decel),
                    None => h.stopping = false,
                }
            }
        }
        if !h.stopping && front > commit_at {
            h.committed = true;
        }
        // Occupied conflict zones ahead.
        if let Some(d) = self.hazard_distance(i) {
            let since = *h.hazard_since.get_or_insert(now);
            if now - since >= h.reaction {
                a = a.min(vehicle::stop_at(&h.idm, speed, d - 0.5));
            }
        } else {
            h.hazard_since = None;
        }
        let brake = v.params.max_brake;
        if let Driver::Human(slot) = &mut self.vehicles[i].driver {
            *slot = h;
        }
        [a.max(-brake), steer_rate]
    }

    /// Bumper gap to the nearest road user on vehicle `i`'s path ahead (within 60 m), and its
    /// speed along the path.
    pub fn leader_gap(&self, i: usize) -> (f64, f64) {
        let v = &self.vehicles[i];
        let path = &self.map.movements[v.movement].path;
        let mut best = (f64::INFINITY, 0.0);
        let ahead = path.window(v.s, v.s + 60.0);
        for (j, o) in self.vehicles.iter().enumerate() {
            if j == i || geom::dist(o.k.pos, v.k.pos) > 60.0 {
                continue;
            }
            // Only road users within `reach` of the path can pass the lateral test below
            // (`across` ≤ hl + hw), so the others are not projected.
            let reach = v.params.width / 2.0 + (o.params.length + o.params.width) / 2.0 + 0.3;
            let Some((so, lat)) = path.project_window_within(o.k.pos, ahead, reach) else {
                continue;
            };
            let path_heading = path.heading_at(so);
            let across = geom::half_extent_across(
                path_heading,
                o.k.heading,
                o.params.length / 2.0,
                o.params.width / 2.0,
            );
            if so <= v.s + 0.1 || lat.abs() > v.params.width / 2.0 + across + 0.3 {
                continue;
            }
            let rel = geom::wrap(o.k.heading - path_heading);
            let along_gap = so - v.s - v.params.length / 2.0;
            if rel.cos() < FRAC_1_SQRT_2 && (o.k.speed > 0.5 || along_gap > 8.0) {
                // Crossing traffic is not followed (stopping behind a crossing car's position
                // would leave this one standing in its way): conflict zones handle it. Only a
                // crossing vehicle standing close ahead is an obstacle.
                continue;
            }
            let along = geom::half_extent_across(
                path_heading + std::f64::consts::FRAC_PI_2,
                o.k.heading,
                o.params.length / 2.0,
                o.params.width / 2.0,
            );
            let gap = so - v.s - v.params.length / 2.0 - along;
            if gap < best.0 {
                let along = o.k.speed * geom::wrap(o.k.heading - path_heading).cos();
                best = (gap, along);
            }
        }
        let ahead = path.window(v.s, v.s + 40.0);
        for p in &self.peds {
            if geom::dist(p.pos, v.k.pos) > 40.0 {
                continue;
            }
            let reach = v.params.width / 2.0 + PED_HALF_M + 0.2;
            let Some((sp, lat)) = path.project_window_within(p.pos, ahead, reach) else {
                continue;
            };
            // Only a walker in front of the bumper is a leader; one beside the vehicle or its
            // corner waits for it (otherwise each would wait for the other).
            let gap = sp - v.s - v.params.length / 2.0 - PED_HALF_M;
            if gap < -0.1 || lat.abs() > v.params.width / 2.0 + PED_HALF_M + 0.2 {
                continue;
            }
            if gap < best.0 {
                best = (gap, 0.0);
            }
        }
        best
    }

    /// The vehicles on movement `o`, from the per-movement index (entries that no longer match,
    /// after vehicles were added or removed outside a step, are skipped).
    fn on_movement(&self, o: usize) -> impl Iterator<Item = &Vehicle> + '_ {
        self.by_movement
            .get(o)
            .into_iter()
            .flatten()
            .filter_map(move |&j| self.vehicles.get(j).filter(|f| f.movement == o))
    }

    /// Whether `o` entered the junction after `v` (both inside; ties broken by id).
    fn entered_after(&self, o: &Vehicle, v: &Vehicle) -> bool {
        match (v.entered_junction_at, o.entered_junction_at) {
            (Some(me), Some(other)) => other > me || (other == me && o.id > v.id),
            _ => false,
        }
    }

    /// Why human-driven vehicle `i` would wait now: `(must yield, exit blocked, zone taken by a
    /// driver who set off)`. A diagnostic of the driver model; `None` for a CAV.
    pub fn wait_reasons(&self, i: usize) -> Option<(bool, bool, bool)> {
        let Driver::Human(h) = &self.vehicles.get(i)?.driver else {
            return None;
        };
        Some(self.decide(i, h, self.leader_gap(i)))
    }

    /// The three reasons of [`World::wait_reasons`] for vehicle `i` driven by `h`, whose leader
    /// is `lead` (bumper gap, speed).
    fn decide(&self, i: usize, h: &Human, lead: (f64, f64)) -> (bool, bool, bool) {
        let v = &self.vehicles[i];
        let m = &self.map.movements[v.movement];
        let crit =
            h.gap_factor * critical_gap(&self.cfg.traffic.critical_gaps_s, &self.map, v.movement);
        (
            h.yields && !m.yields_to.is_empty() && self.must_yield(i, crit),
            self.exit_blocked(i, lead),
            self.zone_taken(i, h),
        )
    }

    /// Whether vehicle `i` could not clear the junction now: a pedestrian is walking on a
    /// crosswalk its path crosses after the junction, or the road user ahead (`lead`: bumper gap
    /// and speed) stands or crawls within a car length beyond the junction exit.
    fn exit_blocked(&self, i: usize, lead: (f64, f64)) -> bool {
        let v = &self.vehicles[i];
        let m = &self.map.movements[v.movement];
        let front = v.s + v.params.length / 2.0;
        let (gap, lead_speed) = lead;
        if gap.is_finite() && front + gap < m.s_exit + v.params.length + 2.0 && lead_speed < 2.0 {
            return true;
        }
        self.info[v.movement].crosswalks.iter().any(|&(cw, lo, _)| {
            lo > m.s_entry
                && self.peds.iter().any(|p| {
                    p.crosswalk == cw
                        && p.walking
                        && geom::dist(p.pos, m.path.point_at(lo)) < v.params.width / 2.0 + 2.5
                })
        })
    }

    /// Whether going now would put vehicle `i` (driver `h`) in a conflict zone within 1 s of a
    /// human driver who has already decided to go through it: the drivers' mutual coordination
    /// (as in SUMO's junction model: each compares its own predicted occupation times with those
    /// of the foes that announced theirs). CAVs take no part: a human sees a CAV but does not know
    /// its plan, and reacts to it only by right-of-way and by braking.
    fn zone_taken(&self, i: usize, h: &Human) -> bool {
        let v = &self.vehicles[i];
        let cap = |veh: &Vehicle, hh: &Human| {
            hh.idm
                .desired_speed
                .min(self.info[veh.movement].curve_speed)
        };
        let (front, rear) = (v.s + v.params.length / 2.0, v.s - v.params.length / 2.0);
        for (o, span_me, span_o, _) in self.map.conflicts_of(v.movement) {
            if rear > span_me[1] {
                continue;
            }
            let t_in = travel_time(
                (span_me[0] - front).max(0.0),
                v.k.speed,
                h.idm.accel,
                cap(v, h),
            );
            let t_out = travel_time(span_me[1] - rear, v.k.speed, h.idm.accel, cap(v, h));
            for f in self.on_movement(o) {
                let Driver::Human(fh) = &f.driver else {
                    continue;
                };
                let fm = &self.map.movements[f.movement];
                let (ff, fr) = (f.s + f.params.length / 2.0, f.s - f.params.length / 2.0);
                let announced = fh.committed || (!fh.stopping && ff > fm.s_stop - 5.0);
                if !announced || fr > span_o[1] {
                    continue;
                }
                let f_in = travel_time(
                    (span_o[0] - ff).max(0.0),
                    f.k.speed,
                    fh.idm.accel,
                    cap(f, fh),
                );
                let f_out = if f.k.speed < 0.5 && ff >= span_o[0] {
                    f64::INFINITY // standing in the zone
                } else {
                    travel_time(span_o[1] - fr, f.k.speed, fh.idm.accel, cap(f, fh))
                };
                if t_in < f_out + 1.0 && f_in < t_out + 1.0 {
                    return true;
                }
            }
        }
        false
    }

    /// Gap acceptance: whether a road user with right of way over vehicle `i` is due at a shared
    /// conflict zone within `critical_gap` s (or is in it).
    fn must_yield(&self, i: usize, critical_gap: f64) -> bool {
        let v = &self.vehicles[i];
        let m = &self.map.movements[v.movement];
        for (o, _span_me, span_o, _merge) in self.map.conflicts_of(v.movement) {
            if !m.yields_to.contains(&o) {
                continue;
            }
            for f in self.on_movement(o) {
                let (fr, rear) = (f.s + f.params.length / 2.0, f.s - f.params.length / 2.0);
                if rear > span_o[1] {
                    continue; // through the zone
                }
                let waiting = matches!(&f.driver, Driver::Human(h) if h.stopping);
                if fr < span_o[0] && f.k.speed < 0.5 && waiting {
                    continue; // a driver waiting for someone else; once it sets off it counts
                }
                let eta = if fr >= span_o[0] {
                    0.0
                } else {
                    gap_arrival(span_o[0] - fr, f.k.speed, self.map.speed_limit)
                };
                if eta < critical_gap {
                    return true;
                }
            }
        }
        false
    }

    /// Distance from vehicle `i`'s front to the nearest hazardous conflict zone ahead, if any: a
    /// zone within 50 m occupied by a road user that will still be there when `i` arrives, or
    /// one that a road user is due at within 1 s and that `i` can still stop before.
    fn hazard_distance(&self, i: usize) -> Option<f64> {
        let v = &self.vehicles[i];
        let front = v.s + v.params.length / 2.0;
        let mut best: Option<f64> = None;
        // A zone that is occupied (by someone who was in the junction first, and who will still
        // be there on arrival) is braked for as hard as needed; one that someone is about to
        // enter only where this vehicle can still stop before it, and only from outside the
        // junction.
        let can_stop = |d: f64| d >= v.k.speed * v.k.speed / (2.0 * v.params.max_brake) + 0.5;
        let in_junction = front > self.map.movements[v.movement].s_entry;
        for (o, span_me, span_o, _) in self.map.conflicts_of(v.movement) {
            let d = span_me[0] - front;
            if !(0.0..=50.0).contains(&d) {
                continue;
            }
            // When this vehicle would reach the zone at its current speed.
            let t_me = d / v.k.speed.max(0.5);
            for f in self.on_movement(o) {
                if f.id == v.id {
                    continue;
                }
                let (fr, rear) = (f.s + f.params.length / 2.0, f.s - f.params.length / 2.0);
                // Inside the junction, first in goes first: a vehicle there waits only for
                // occupants that entered the junction before it (so waits never form a cycle).
                let earlier = !self.entered_after(f, v);
                // In the zone now and, at its speed, still there when this vehicle arrives.
                let clears_in = (span_o[1] - rear) / f.k.speed.max(0.3);
                let inside = f.entered_junction_at.is_some()
                    && fr >= span_o[0]
                    && rear <= span_o[1]
                    && earlier
                    && clears_in > t_me - 1.0;
                // About to enter it: worth braking for only where this vehicle can still stop.
                let soon = !in_junction
                    && can_stop(d)
                    && fr < span_o[0]
                    && (span_o[0] - fr) / f.k.speed.max(0.1) < 1.0;
                if inside || soon {
                    best = Some(best.map_or(d, |b: f64| b.min(d)));
                }
            }
        }
        best
    }

    fn step_pedestrians(&mut self) {
        let dt = self.cfg.dt;
        for k in 0..self.peds.len() {
            let p = &self.peds[k];
            let cw = &self.map.crosswalks[p.crosswalk];
            let len = geom::dist(cw.a, cw.b);
            if !p.walking {
                let go = p.careless || !self.vehicle_due_at_crosswalk(p.crosswalk, 4.0);
                self.peds[k].walking = go;
            }
            let p = &self.peds[k];
            if p.walking {
                // Nobody walks into a vehicle driving across their way.
                let ahead = geom::add(p.pos, geom::scale(geom::unit(p.heading), 1.2));
                // The probe is the body's width (narrower than the safety box), so a car that
                // stopped right beside the walking line does not hold the walker up.
                let probe = Obb {
                    c: ahead,
                    heading: p.heading,
                    hl: 0.9,
                    hw: 0.15,
                };
                if self
                    .vehicles
                    .iter()
                    .any(|v| v.k.speed >= STANDING_MPS && v.obb().overlaps(&probe))
                {
                    continue;
                }
            }
            let p = &mut self.peds[k];
            if p.walking {
                p.u += p.speed * dt / len;
                let (a, b) = if p.from_a { (cw.a, cw.b) } else { (cw.b, cw.a) };
                p.pos = geom::add(a, geom::scale(geom::sub(b, a), p.u.min(1.0)));
            }
        }
    }

    /// Whether a vehicle is due at crosswalk `cw` within `horizon` s (or is on it).
    fn vehicle_due_at_crosswalk(&self, cw: usize, horizon: f64) -> bool {
        self.vehicles.iter().any(|v| {
            self.info[v.movement].crosswalks.iter().any(|&(c, lo, hi)| {
                if c != cw {
                    return false;
                }
                let front = v.s + v.params.length / 2.0;
                let rear = v.s - v.params.length / 2.0;
                if rear > hi {
                    return false;
                }
                front >= lo || (lo - front) / v.k.speed.max(0.1) < horizon
            })
        })
    }

    fn update_cavs(&mut self) {
        let cz = self.cfg.scenario.control_zone_m;
        let off = self.cfg.scenario.off_road_m;
        let dt = self.cfg.dt;
        let t = self.t;
        for n in 0..self.cavs.len() {
            let Some(id) = self.cavs[n].id else { continue };
            let Some(vi) = self.vehicles.iter().position(|v| v.id == id) else {
                continue;
            };
            let v = &self.vehicles[vi];
            let m = &self.map.movements[v.movement];
            let jerk = (v.k.accel - v.prev_accel) / dt;
            let in_zone = v.s + v.params.length / 2.0 >= m.s_entry - cz;
            let done = self.cavs[n].exited_at.is_some();
            let mut ttc = f64::INFINITY;
            if in_zone && !done {
                let (pa, va, ra) = (v.k.pos, v.velocity(), v.params.width / 2.0 + 0.2);
                for (j, o) in self.vehicles.iter().enumerate() {
                    if j != vi && geom::dist(o.k.pos, pa) < 60.0 {
                        let r = ra + o.params.width / 2.0 + 0.2;
                        ttc = ttc.min(crate::reward::ttc(pa, va, o.k.pos, o.velocity(), r));
                    }
                }
                for p in &self.peds {
                    if geom::dist(p.pos, pa) < 40.0 {
                        ttc = ttc.min(crate::reward::ttc(
                            pa,
                            va,
                            p.pos,
                            p.velocity(),
                            ra + PED_HALF_M + 0.2,
                        ));
                    }
                }
            }
            let lateral = v.lateral;
            let past_exit = v.s - v.params.length / 2.0 >= m.s_exit;
            let in_building = self
                .map
                .buildings
                .iter()
                .any(|b| geom::polygon_contains(&b.polygon, v.k.pos));
            let c = &mut self.cavs[n];
            if in_zone && !done {
                if c.entered_zone_at.is_none() {
                    c.entered_zone_at = Some(t - dt);
                }
                c.max_jerk = c.max_jerk.max(jerk.abs());
                c.jerk_sq_sum += jerk * jerk;
                c.jerk_steps += 1;
                c.min_ttc = c.min_ttc.min(ttc);
            }
            if !done && (lateral.abs() > off || in_building) {
                c.off_road = true;
            }
            if !done && past_exit && !c.off_road {
                c.exited_at = Some(t);
                // Done: from now on it drives on by itself, like any car, yielding to nobody.
                let mut h = self.draw_human();
                h.yields = false;
                h.committed = true;
                self.vehicles[vi].driver = Driver::Human(h);
            }
        }
    }

    /// Runs collision detection on the current state (also done by every [`World::step`]):
    /// records the first overlap found, if none is recorded yet.
    pub fn check_collisions(&mut self) {
        if self.collision.is_some() {
            return;
        }
        let n = self.vehicles.len();
        for i in 0..n {
            let a = self.vehicles[i].obb();
            for j in i + 1..n {
                if a.overlaps(&self.vehicles[j].obb()) {
                    self.set_collision(
                        self.vehicles[i].id,
                        self.vehicles[j].id,
                        a.c,
                        self.vehicles[j].k.pos,
                    );
                    return;
                }
            }
            // A walker touching a standing vehicle is not hit: walkers step around standing cars.
            let moving = self.vehicles[i].k.speed >= STANDING_MPS;
            for p in &self.peds {
                if moving && a.overlaps(&p.obb()) {
                    self.set_collision(self.vehicles[i].id, p.id, a.c, p.pos);
                    return;
                }
            }
            for &(id, b) in &self.parked {
                if a.overlaps(&b) {
                    self.set_collision(self.vehicles[i].id, id, a.c, b.c);
                    return;
                }
            }
        }
    }

    /// Parks a car on the shoulder to the right of approach `approach`'s rightmost incoming lane,
    /// `distance` m before the lane's end, if it stays clear of every movement's path, the
    /// crosswalks, the buildings and the other parked cars; returns its id.
    pub fn park(&mut self, approach: usize, distance: f64) -> Option<u32> {
        let map = Arc::clone(&self.map);
        let a = map.approaches.get(approach)?;
        let lane = &map.lanes[*a.in_lanes.first()?];
        let len = lane.centre.length();
        if distance >= len - 3.0 {
            return None;
        }
        let s = len - distance;
        let h = lane.centre.heading_at(s);
        let right = geom::unit(h - std::f64::consts::FRAC_PI_2);
        let p = VehicleParams::CAR;
        let c = geom::add(
            lane.centre.point_at(s),
            geom::scale(right, lane.width / 2.0 + p.width / 2.0 + 0.25),
        );
        let b = Obb {
            c,
            heading: h,
            hl: p.length / 2.0,
            hw: p.width / 2.0,
        };
        let grown = Obb {
            hl: b.hl + 0.5,
            hw: b.hw + 0.3,
            ..b
        };
        let on_path = map.movements.iter().any(|m| {
            m.path
                .points()
                .windows(2)
                .any(|w| grown.hits_segment(w[0], w[1]))
        });
        let on_crosswalk = map
            .crosswalks
            .iter()
            .any(|cw| point_segment_distance(c, cw.a, cw.b) < cw.width / 2.0 + b.hl + 1.0);
        let in_building = map.buildings.iter().any(|bd| {
            b.corners()
                .iter()
                .any(|&q| geom::polygon_contains(&bd.polygon, q))
        });
        let crowded = self.parked.iter().any(|(_, o)| o.overlaps(&grown));
        if on_path || on_crosswalk || in_building || crowded || map.in_junction(c) {
            return None;
        }
        let id = self.next_id;
        self.next_id += 1;
        self.parked.push((id, b));
        Some(id)
    }

    fn set_collision(&mut self, a: u32, b: u32, pa: P2, pb: P2) {
        self.collision = Some(CollisionRecord {
            t: self.t,
            a,
            b,
            at: geom::scale(geom::add(pa, pb), 0.5),
        });
    }

    /// The kind of road user `id`, if it is on the map.
    pub fn kind_of(&self, id: u32) -> Option<AgentKind> {
        if let Some(v) = self.vehicles.iter().find(|v| v.id == id) {
            return Some(v.kind);
        }
        self.peds
            .iter()
            .find(|p| p.id == id)
            .map(|_| AgentKind::Pedestrian)
    }

    fn record_step(&mut self) {
        let Some(tracks) = self.recording.as_mut() else {
            return;
        };
        let t = self.t;
        let mut push = |id: u32, kind: AgentKind, l: f64, w: f64, pt: TrackPoint| match tracks
            .iter_mut()
            .rev()
            .find(|tr| tr.id == id)
        {
            Some(tr) => tr.points.push(pt),
            None => tracks.push(Track {
                id,
                kind,
                length: l,
                width: w,
                points: vec![pt],
            }),
        };
        for v in &self.vehicles {
            push(
                v.id,
                v.kind,
                v.params.length,
                v.params.width,
                TrackPoint {
                    t,
                    x: v.k.pos[0],
                    y: v.k.pos[1],
                    heading: v.k.heading,
                    speed: v.k.speed,
                    accel: v.k.accel,
                    yaw_rate: v.k.yaw_rate,
                },
            );
        }
        for &(id, b) in &self.parked {
            push(
                id,
                AgentKind::Car,
                2.0 * b.hl,
                2.0 * b.hw,
                TrackPoint {
                    t,
                    x: b.c[0],
                    y: b.c[1],
                    heading: b.heading,
                    speed: 0.0,
                    accel: 0.0,
                    yaw_rate: 0.0,
                },
            );
        }
        for p in &self.peds {
            push(
                p.id,
                AgentKind::Pedestrian,
                2.0 * PED_HALF_M,
                2.0 * PED_HALF_M,
                TrackPoint {
                    t,
                    x: p.pos[0],
                    y: p.pos[1],
                    heading: p.heading,
                    speed: if p.walking { p.speed } else { 0.0 },
                    accel: 0.0,
                    yaw_rate: 0.0,
                },
            );
        }
    }

    fn remove_finished(&mut self) {
        let map = &self.map;
        self.vehicles.retain(|v| {
            let done = v.s + 1.0 >= map.movements[v.movement].path.length();
            !(done && matches!(v.driver, Driver::Human(_)))
        });
        self.peds.retain(|p| p.u < 1.0);
    }

    /// Draws a value in `[lo, hi)` from the world's own random stream (for scenario set-up).
    pub fn rng(&mut self) -> &mut Rng {
        &mut self.rng
    }
}
