//! The episode runner: one seeded episode of a controller on a map, from schedule to outcome.
//!
//! Each step (0.1 s): the CAVs' self-reports go up the V2I uplink; the RSU's BEV frame is made
//! from the world and the reports that have arrived; every CAV's onboard view is computed; the
//! controller commands the CAVs (an onboard controller directly, an RSU controller through the
//! downlink, where each CAV applies the newest command it has and its watchdog brakes to a stop
//! after a silence); then the world steps.
//!
//! **Outcomes.** An episode ends on the first of: a **collision** (two oriented boxes overlap:
//! any pair of road users except two pedestrians, or a pedestrian and a standing vehicle), a CAV **off the road** (farther than
//! `scenario.off_road_m` from its route's centre line, or inside a building), **success** (every
//! CAV has left the junction area), or a **timeout** (a CAV still not through
//! `scenario.timeout_s` after it appeared, or the schedule's horizon reached). A failure is a
//! collision, an off-road exit or a timeout.
//!
//! **Travel time** of a CAV: from the step its front bumper enters the control zone
//! (`scenario.control_zone_m` of path before the junction entry) to the step its rear bumper
//! leaves the junction area (arc length past the movement's junction exit).
//!
//! **Occluded collision**: a collision between a CAV and a road user that the CAV's own sensors
//! had not yet seen when the CAV's front entered the junction area (its last chance to stay
//! out), or never saw.
//!
//! **Batches.** [`run_seeds`] runs episode `i` of a batch on seed `seed + i` with one
//! controller; [`run_many`] spreads a batch over threads, each with its own controller, and gives
//! the same results in the same order; [`summary`] is the JSON object the CLIs print.

use std::collections::HashMap;
use std::sync::Arc;

use runtime::wire::BevFrame;

use crate::config::SimConfig;
use crate::controllers::{CavInput, Controller, Placement, Sensing};
use crate::map::Map;
use crate::progress::Progress;
use crate::record::{AgentKind, Recording};
use crate::scenario;
use crate::sensors::{self, Bev, Perceived};
use crate::stats;
use crate::v2i::Link;
use crate::world::{MovementInfo, World};

/// How an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Every CAV through.
    Success,
    /// Two road users collided.
    Collision,
    /// A CAV left the road.
    OffRoad,
    /// Not done in time.
    Timeout,
}

impl Outcome {
    /// Its name in summaries: `success`, `collision`, `off_road`, `timeout`.
    pub fn name(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Collision => "collision",
            Outcome::OffRoad => "off_road",
            Outcome::Timeout => "timeout",
        }
    }
}

/// The collision that ended an episode.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct CollisionInfo {
    /// Time, s.
    pub t: f64,
    /// Kind of one party.
    pub a: AgentKind,
    /// Kind of the other.
    pub b: AgentKind,
    /// Whether a CAV is a party.
    pub cav_involved: bool,
    /// Whether the other party was occluded from the CAV (module docs).
    pub occluded: bool,
    /// How long before the collision the CAV's own sensors first saw the other party, s (`None`
    /// if never, or no CAV is involved).
    pub seen_for_s: Option<f64>,
    /// The parties' movements as `[entry, exit]` (`None` for a pedestrian).
    pub movements: [Option<[u8; 2]>; 2],
    /// Whether each party is a human driver who does not yield (`None` for CAVs and
    /// pedestrians).
    pub non_yielding: [Option<bool>; 2],
    /// The parties' speeds at the collision, m/s.
    pub speeds: [f64; 2],
}

impl CollisionInfo {
    /// The pair type, kinds sorted: `"cav-car"`, `"car-pedestrian"`, …
    pub fn pair(&self) -> String {
        let name = |k: AgentKind| match k {
            AgentKind::Cav => "cav",
            AgentKind::Car => "car",
            AgentKind::Truck => "truck",
            AgentKind::Bicycle => "bicycle",
            AgentKind::Pedestrian => "pedestrian",
        };
        let (mut x, mut y) = (self.a, self.b);
        if (y as u8) < (x as u8) {
            std::mem::swap(&mut x, &mut y);
        }
        format!("{}-{}", name(x), name(y))
    }
}

/// Where on its route a CAV was.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Place {
    /// Before the junction area.
    Approach,
    /// Inside it.
    Junction,
    /// After it.
    Exit,
}

/// The CAV whose failure ended an episode: the CAV party of a collision, the first CAV off the
/// road, or the first one out of time.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct FailedCav {
    /// Its role.
    pub role: &'static str,
    /// Where it was (`None` if it was no longer, or not yet, on the map).
    pub place: Option<Place>,
    /// Its speed then, m/s.
    pub speed_mps: f64,
    /// In a collision: whether the other party's centre lay ahead of the CAV (within ±45° of its
    /// heading), so that the CAV ran into it rather than being hit.
    pub other_ahead: Option<bool>,
    /// In a collision with a vehicle: whether it came from the CAV's own approach (following or
    /// followed on the same road; on a multi-lane road, any of its lanes) rather than crossing
    /// or merging traffic. In a collision of two CAVs, the one listed first is the failed one.
    pub same_approach: Option<bool>,
}

/// The result of one episode.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EpisodeResult {
    /// Seed.
    pub seed: u64,
    /// Outcome.
    pub outcome: Outcome,
    /// The collision, if any.
    pub collision: Option<CollisionInfo>,
    /// The CAV that failed, if a CAV did.
    pub failed_cav: Option<FailedCav>,
    /// Travel time of every CAV that got through, s.
    pub travel_times: Vec<f64>,
    /// Smallest TTC of any CAV in its control zone, s.
    pub min_ttc: f64,
    /// Largest |jerk| of any CAV in its control zone, m/s³.
    pub max_jerk: f64,
    /// RMS jerk over all CAV steps in the control zone, m/s³.
    pub rms_jerk: f64,
    /// Simulated time, s.
    pub sim_time: f64,
    /// Vehicle-steps simulated.
    pub vehicle_steps: u64,
    /// The scheduler timed a conflict for this episode.
    pub timed_conflict: bool,
    /// When the first CAV reached its decision point (10 m before the stop line), a road user
    /// on a movement it conflicts with was within 80 m of the junction and hidden from its own
    /// sensors.
    pub hidden_conflict_at_decision: bool,
    /// Steps on which a CAV watchdog was braking.
    pub watchdog_steps: u64,
    /// V2I messages lost (both directions).
    pub v2i_lost: u64,
}

/// Everything needed to run episodes on one map.
#[derive(Clone, Debug)]
pub struct Setup {
    /// The map.
    pub map: Arc<Map>,
    /// Its per-movement facts.
    pub info: Arc<Vec<MovementInfo>>,
    /// Configuration.
    pub cfg: SimConfig,
}

impl Setup {
    /// A setup for `map` with `cfg`.
    pub fn new(map: Map, cfg: SimConfig) -> Setup {
        let info = Arc::new(crate::world::movement_info(&map));
        Setup {
            map: Arc::new(map),
            info,
            cfg,
        }
    }

    /// The same setup with its own copy of the map and movement facts (nothing shared with
    /// `self`), for a thread of its own: see [`run_many`].
    pub fn private_copy(&self) -> Setup {
        Setup {
            map: Arc::new(Map::clone(&self.map)),
            info: Arc::new(Vec::clone(&self.info)),
            cfg: self.cfg.clone(),
        }
    }
}

/// A seed for a sub-stream (`splitmix64` of seed and stream number).
pub fn sub_seed(seed: u64, stream: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Runs one episode with `cavs` CAVs; with `record`, also returns every trajectory.
pub fn run(
    setup: &Setup,
    controller: &mut dyn Controller,
    cavs: usize,
    seed: u64,
    record: bool,
) -> (EpisodeResult, Option<Recording>) {
    run_inspect(setup, controller, cavs, seed, record, |_| {})
}

/// [`run`], handing the final world to `inspect` before it is dropped (for diagnostics).
pub fn run_inspect(
    setup: &Setup,
    controller: &mut dyn Controller,
    cavs: usize,
    seed: u64,
    record: bool,
    inspect: impl FnOnce(&World),
) -> (EpisodeResult, Option<Recording>) {
    let map = &setup.map;
    let cfg = &setup.cfg;
    let dt = cfg.dt;
    let sched = scenario::generate(map, cfg, cavs, sub_seed(seed, 1));
    let mut world = World::new(
        Arc::clone(map),
        Arc::clone(&setup.info),
        cfg.clone(),
        sub_seed(seed, 4),
    );
    let (horizon_s, timed) = (sched.horizon_s, sched.timed_conflict.is_some());
    world.load_schedule(sched);
    if record {
        world.record();
    }
    let mut bev = Bev::new(sub_seed(seed, 2));
    let mut link = Link::new(cfg, cavs, seed);
    let mut seen: Vec<HashMap<u32, f64>> = vec![HashMap::new(); cavs];
    controller.reset(map);
    let mut frame = BevFrame::EMPTY;
    let mut views: Vec<Vec<Perceived>> = vec![Vec::new(); cavs];
    // Per-step buffers, kept across steps so that a step allocates (almost) nothing.
    let mut ids: Vec<u32> = Vec::with_capacity(cavs);
    let mut bev_objs: Vec<Perceived> = Vec::new();
    let mut own: Vec<Vec<Perceived>> = vec![Vec::new(); cavs];
    let mut active: Vec<usize> = Vec::with_capacity(cavs);
    let mut out = vec![[0.0f64; 2]; cavs];
    let mut cmds = vec![[0.0f64; 2]; cavs];
    let mut controls = vec![[-2.5f64, 0.0]; cavs];
    let mut hidden_at_decision = false;
    let mut decided = false;
    let rsu = controller.placement() == Placement::Rsu;
    let use_bev = controller.sensing() == Sensing::Bev;
    let bev_lists = use_bev && controller.reads_objects();
    let outcome = loop {
        let step = world.steps;
        let t = world.t;
        // Uplink: reports of the CAVs on the map; the frame carries those that have arrived.
        let live = link.uplink(&world, cfg);
        if use_bev {
            bev.frame(&world, &live, &mut frame);
            controller.bev_frame(&frame);
        }
        // Whether CAV 0 reaches its decision point (10 m before its stop line) now.
        let deciding = !decided
            && world.cav_vehicle(0).is_some_and(|v| {
                v.s + v.params.length / 2.0 >= map.movements[v.movement].s_stop - 10.0
            });
        // Onboard views of every active CAV (the rule's input, and the occlusion statistics).
        // A BEV controller never reads them, and the statistics only need the first time each
        // road user is seen, so for it the road users already seen are not checked again
        // (the same statistics, without most of the sight lines) — except for CAV 0's full
        // view at its decision point.
        ids.clear();
        for n in 0..cavs {
            views[n].clear();
            let Some(v) = world.cav_vehicle(n) else {
                continue;
            };
            if world.cavs[n].exited_at.is_some() {
                continue;
            }
            ids.push(v.id);
            if use_bev && !(n == 0 && deciding) {
                let known = &seen[n];
                sensors::onboard_view_skipping(
                    &world,
                    v.id,
                    |id| known.contains_key(&id),
                    &mut views[n],
                );
            } else {
                sensors::onboard_view(&world, v.id, &mut views[n]);
            }
            for o in &views[n] {
                seen[n].entry(o.id).or_insert(t);
            }
        }
        if deciding {
            decided = true;
            hidden_at_decision = hidden_conflict(&world, 0, &views[0]);
        }
        // Controller inputs.
        bev_objs.clear();
        if bev_lists {
            bev_objs.extend(frame.objects().iter().map(Perceived::from_bev));
        }
        active.clear();
        for (n, view) in views.iter_mut().enumerate() {
            let Some(v) = world.cav_vehicle(n) else {
                continue;
            };
            if world.cavs[n].exited_at.is_some() {
                continue;
            }
            let objs = &mut own[active.len()];
            objs.clear();
            if bev_lists {
                objs.extend(bev_objs.iter().filter(|o| o.id != v.id).copied());
            } else if !use_bev {
                // The view moves to the controller's input (an empty buffer takes its place).
                std::mem::swap(objs, view);
            }
            active.push(n);
        }
        let inputs: Vec<CavInput<'_>> = active
            .iter()
            .zip(own.iter())
            .filter_map(|(&n, objs)| {
                let v = world.cav_vehicle(n)?;
                let clear = use_bev || sight_clear(&world, n);
                Some(CavInput::of_vehicle(n, v, objs, &ids, clear))
            })
            .collect();
        let out = &mut out[..inputs.len()];
        out.fill([0.0; 2]);
        controller.act(t, map, &setup.info, &inputs, out);
        for (c, o) in inputs.iter().zip(out.iter()) {
            cmds[c.index] = *o;
        }
        drop(inputs);
        if !rsu {
            for &n in &active {
                controls[n] = cmds[n];
            }
        } else {
            link.downlink(step, t, active.iter().map(|&n| (n, cmds[n])));
            for &n in &active {
                if let Some(c) = link.control(n, t) {
                    controls[n] = c;
                }
            }
        }
        world.step(&controls);
        if world.collision.is_some() {
            break Outcome::Collision;
        }
        if world.cavs.iter().any(|c| c.off_road) {
            break Outcome::OffRoad;
        }
        let all_through = world.all_cavs_through();
        if all_through {
            break Outcome::Success;
        }
        let late = world
            .cavs
            .iter()
            .any(|c| out_of_time(c, world.t, cfg.scenario.timeout_s));
        if late || world.t > horizon_s + 5.0 {
            break Outcome::Timeout;
        }
    };
    controller.end_episode();
    // The CAV party of the collision, if any.
    let cav_n = world.collision.and_then(|c| {
        world
            .cavs
            .iter()
            .position(|s| s.id == Some(c.a) || s.id == Some(c.b))
    });
    let collision = world.collision.map(|c| {
        let ka = world.kind_of(c.a).unwrap_or(AgentKind::Car);
        let kb = world.kind_of(c.b).unwrap_or(AgentKind::Car);
        let seen_for = cav_n.and_then(|n| {
            let other = if world.cavs[n].id == Some(c.a) {
                c.b
            } else {
                c.a
            };
            seen[n].get(&other).map(|&t0| c.t - t0)
        });
        // Occluded: not yet seen by the CAV's own sensors when the CAV entered the junction
        // area (its last chance to stay out), or never.
        let occluded = cav_n.is_some_and(|n| {
            let other = if world.cavs[n].id == Some(c.a) {
                c.b
            } else {
                c.a
            };
            let entered = world.cavs[n]
                .id
                .and_then(|id| world.vehicles.iter().find(|v| v.id == id))
                .and_then(|v| v.entered_junction_at)
                .unwrap_or(c.t);
            seen[n].get(&other).is_none_or(|&t0| t0 > entered)
        });
        let party = |id: u32| match world.vehicles.iter().find(|v| v.id == id) {
            Some(v) => {
                let m = &map.movements[v.movement];
                let ny = match &v.driver {
                    crate::world::Driver::Human(h) if v.kind != AgentKind::Cav => Some(!h.yields),
                    _ => None,
                };
                (Some([m.entry, m.exit]), ny, v.k.speed)
            }
            None => (
                None,
                None,
                world
                    .peds
                    .iter()
                    .find(|p| p.id == id)
                    .map_or(0.0, |p| crate::geom::norm(p.velocity())),
            ),
        };
        let (pa, pb) = (party(c.a), party(c.b));
        CollisionInfo {
            t: c.t,
            a: ka,
            b: kb,
            cav_involved: cav_n.is_some(),
            occluded,
            seen_for_s: seen_for,
            movements: [pa.0, pb.0],
            non_yielding: [pa.1, pb.1],
            speeds: [pa.2, pb.2],
        }
    });
    let failed_n = match outcome {
        Outcome::Success => None,
        Outcome::Collision => cav_n,
        Outcome::OffRoad => world.cavs.iter().position(|c| c.off_road),
        // The CAV out of its own time; at the scenario's horizon, the first that set off and
        // did not get through.
        Outcome::Timeout => world
            .cavs
            .iter()
            .position(|c| out_of_time(c, world.t, cfg.scenario.timeout_s))
            .or_else(|| {
                world
                    .cavs
                    .iter()
                    .position(|c| c.exited_at.is_none() && c.spawned_at.is_some())
            }),
    };
    let failed_cav = failed_n.map(|n| {
        let c = &world.cavs[n];
        let role = map.movements[c.movement].turn.role().name();
        match c
            .id
            .and_then(|id| world.vehicles.iter().find(|v| v.id == id))
        {
            Some(v) => {
                let m = &map.movements[v.movement];
                // By the front bumper: a CAV whose nose is in the junction is in it.
                let nose = v.s + v.params.length / 2.0;
                let place = if nose < m.s_entry {
                    Place::Approach
                } else if v.s <= m.s_exit {
                    Place::Junction
                } else {
                    Place::Exit
                };
                let other_id = world
                    .collision
                    .map(|col| if Some(col.a) == c.id { col.b } else { col.a });
                let same_approach = other_id.and_then(|other| {
                    let o = world.vehicles.iter().find(|o| o.id == other)?;
                    Some(map.movements[o.movement].entry == m.entry)
                });
                let other_ahead = other_id.and_then(|other| {
                    let at = world
                        .vehicles
                        .iter()
                        .find(|o| o.id == other)
                        .map(|o| o.k.pos)
                        .or_else(|| world.peds.iter().find(|p| p.id == other).map(|p| p.pos))
                        .or_else(|| world.parked.iter().find(|p| p.0 == other).map(|p| p.1.c));
                    at.map(|p| {
                        let d = crate::geom::sub(p, v.k.pos);
                        let ahead = crate::geom::dot(d, crate::geom::unit(v.k.heading));
                        ahead > crate::geom::norm(d) * std::f64::consts::FRAC_1_SQRT_2
                    })
                });
                FailedCav {
                    role,
                    place: Some(place),
                    speed_mps: v.k.speed,
                    other_ahead,
                    same_approach,
                }
            }
            None => FailedCav {
                role,
                place: None,
                speed_mps: 0.0,
                other_ahead: None,
                same_approach: None,
            },
        }
    });
    let mut travel = Vec::new();
    let (mut min_ttc, mut max_jerk, mut jsq, mut jn) = (f64::INFINITY, 0.0f64, 0.0, 0u32);
    for c in &world.cavs {
        if let (Some(a), Some(b)) = (c.entered_zone_at, c.exited_at) {
            travel.push(b - a);
        }
        min_ttc = min_ttc.min(c.min_ttc);
        max_jerk = max_jerk.max(c.max_jerk);
        jsq += c.jerk_sq_sum;
        jn += c.jerk_steps;
    }
    let result = EpisodeResult {
        seed,
        outcome,
        collision,
        failed_cav,
        travel_times: travel,
        min_ttc,
        max_jerk,
        rms_jerk: if jn > 0 {
            (jsq / f64::from(jn)).sqrt()
        } else {
            0.0
        },
        sim_time: world.t,
        vehicle_steps: world.vehicle_steps,
        timed_conflict: timed,
        hidden_conflict_at_decision: hidden_at_decision,
        watchdog_steps: link.watchdog_steps(),
        v2i_lost: link.lost(),
    };
    inspect(&world);
    let rec = record.then(|| Recording {
        map: map.name.clone(),
        dt,
        speed_limit: map.speed_limit,
        tracks: world.take_tracks(),
        collision: world.collision,
    });
    (result, rec)
}

/// A CAV that set off more than `timeout_s` ago and is not through: the episode's timeout rule.
pub(crate) fn out_of_time(c: &crate::world::CavStatus, t: f64, timeout_s: f64) -> bool {
    c.exited_at.is_none() && c.spawned_at.is_some_and(|s| t - s > timeout_s)
}

/// Whether CAV `n`'s view up the lanes it must yield to is clear: every point of those lanes
/// from the conflict zone back to `speed limit × RULE_SIGHT_S` upstream (every 5 m) is in sight.
pub fn sight_clear(world: &World, n: usize) -> bool {
    let Some(v) = world.cav_vehicle(n) else {
        return true;
    };
    let map = &world.map;
    let m = &map.movements[v.movement];
    let need = map.speed_limit * crate::controllers::RULE_SIGHT_S;
    let mut lanes_done: Vec<usize> = Vec::new();
    for (o, span_me, span_o, _) in map.conflicts_of(v.movement) {
        if !m.yields_to.contains(&o) || span_me[1] < v.s {
            continue;
        }
        let om = &map.movements[o];
        if lanes_done.contains(&om.in_lane) {
            continue;
        }
        lanes_done.push(om.in_lane);
        let mut d = 5.0;
        while d <= need && span_o[0] - d >= 0.0 {
            let p = om.path.point_at(span_o[0] - d);
            if crate::geom::dist(p, v.k.pos) > world.cfg.onboard.range_m
                || sensors::sight_blocked(world, v.k.pos, p, [v.id, 0])
            {
                return false;
            }
            d += 5.0;
        }
    }
    true
}

/// Whether a road user on a movement conflicting with CAV `n`'s, within 80 m of the junction,
/// is missing from `view`.
fn hidden_conflict(world: &World, n: usize, view: &[Perceived]) -> bool {
    let Some(me) = world.cav_vehicle(n) else {
        return false;
    };
    let map = &world.map;
    world.vehicles.iter().any(|v| {
        v.id != me.id
            && map.conflicts_of(me.movement).any(|c| c.0 == v.movement)
            && map.movements[v.movement].s_entry - v.s < 80.0
            && v.s < map.movements[v.movement].s_exit
            && !view.iter().any(|o| o.id == v.id)
    })
}

/// Runs episodes `seed .. seed + episodes` (episode `i` on seed `seed + i`) one after another
/// with one controller, in episode order, counting each on `progress` (which the caller made
/// and finishes: [`Progress::quiet`] for none).
pub fn run_seeds(
    setup: &Setup,
    controller: &mut dyn Controller,
    cavs: usize,
    episodes: u64,
    seed: u64,
    progress: &Progress,
) -> Vec<EpisodeResult> {
    run_share(setup, controller, cavs, seed, 0..episodes, progress)
}

/// Episodes `indices` of the batch from `seed` (episode `i` on seed `seed + i`), in that order.
fn run_share(
    setup: &Setup,
    controller: &mut dyn Controller,
    cavs: usize,
    seed: u64,
    indices: impl Iterator<Item = u64>,
    progress: &Progress,
) -> Vec<EpisodeResult> {
    let mut results = Vec::with_capacity(indices.size_hint().0);
    for i in indices {
        let (r, _) = run(setup, controller, cavs, seed.wrapping_add(i), false);
        results.push(r);
        progress.inc(1);
    }
    results
}

/// [`run_seeds`] on `threads` threads, each with its own controller from `make_controller`
/// (called `threads` times on this thread first, so a controller that cannot be made fails the
/// batch before any episode runs). Thread `k` runs episodes `k, k + threads, …`; the results
/// come back in episode order, so they are the same for any `threads` as long as a
/// controller's [`Controller::reset`] forgets everything (every controller here does). Every
/// thread counts its episodes on `progress`.
pub fn run_many(
    setup: &Setup,
    make_controller: impl Fn() -> anyhow::Result<Box<dyn Controller + Send>>,
    cavs: usize,
    episodes: u64,
    seed: u64,
    threads: usize,
    progress: &Progress,
) -> anyhow::Result<Vec<EpisodeResult>> {
    if threads == 0 {
        anyhow::bail!("threads must be at least 1");
    }
    // More threads than episodes would idle.
    let threads = (threads as u64).min(episodes.max(1));
    let mut controllers = (0..threads)
        .map(|_| make_controller())
        .collect::<anyhow::Result<Vec<_>>>()?;
    let shares: Vec<Vec<EpisodeResult>> = if threads == 1 {
        vec![run_share(
            setup,
            controllers[0].as_mut(),
            cavs,
            seed,
            0..episodes,
            progress,
        )]
    } else {
        std::thread::scope(|s| {
            let handles: Vec<_> = controllers
                .iter_mut()
                .zip(0..)
                .map(|(ctl, k)| {
                    s.spawn(move || {
                        // A copy of the map per thread: the worlds clone and drop their `Arc`s
                        // all the time, and a shared reference count (on the cache line next to
                        // the map's first fields) would be written from both cores.
                        let own = setup.private_copy();
                        let indices = (k..episodes).step_by(threads as usize);
                        run_share(&own, ctl.as_mut(), cavs, seed, indices, progress)
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .collect()
        })
    };
    // Episode i is the (i / threads)-th result of thread i % threads.
    let mut iters: Vec<_> = shares.into_iter().map(Vec::into_iter).collect();
    let mut results = Vec::with_capacity(episodes as usize);
    for i in 0..episodes {
        let k = (i % threads) as usize;
        results.extend(iters[k].next());
    }
    debug_assert_eq!(results.len() as u64, episodes);
    Ok(results)
}

/// The summary of a batch of episodes every command prints (`hil-sim episodes`, `sil`,
/// `rsu-train eval`; keys documented in the README). `wall` is the batch's wall-clock time, s;
/// `wall_s` and `vehicle_steps_per_s` are the only keys that depend on it.
///
/// `min_ttc_p5` is the 5th percentile (nearest rank) over episodes of each episode's smallest
/// TTC, finite values only (`null` if none); `failure_kinds` counts the failed episodes by
/// outcome, and their collisions by pair type ([`CollisionInfo::pair`]). It also counts the
/// failed CAVs ([`FailedCav`]) by `outcome/role` (`cav_by_role`) and by
/// `outcome/place/motion[/ran_into|/was_hit][/same_approach|/other_approach]` (`cav_by_place`:
/// place `approach`, `junction` (from its front bumper's entry to its centre's exit), `exit` or
/// `gone`;
/// motion `standing` below 0.5 m/s, else `moving`; in a collision, whether the other party lay
/// ahead of the CAV, and whether a vehicle it hit came from the CAV's own approach).
///
/// `background_collisions` counts the episodes ended by a collision without a CAV in it (two
/// background drivers, a driver and a pedestrian, …). They are failures in `failure_rate`,
/// but say nothing of the CAVs, whose episode stopped before they were through; so
/// `cav_failures` leaves them out, and `cav_failure_rate` (with its Wilson
/// `cav_failure_rate_ci95`) is `cav_failures` over the episodes that remain (`null` if none):
/// the CAVs' failure rate where their outcome was seen.
pub fn summary(
    setup: &Setup,
    controller: &str,
    cavs: usize,
    seed: u64,
    results: &[EpisodeResult],
    wall: f64,
) -> serde_json::Value {
    let n = results.len() as u64;
    let count = |o: Outcome| results.iter().filter(|r| r.outcome == o).count() as u64;
    let (collisions, timeouts, off_road) = (
        count(Outcome::Collision),
        count(Outcome::Timeout),
        count(Outcome::OffRoad),
    );
    let failures = collisions + timeouts + off_road;
    let travel: Vec<f64> = results
        .iter()
        .flat_map(|r| r.travel_times.iter().copied())
        .collect();
    let (tt_mean, tt_half) = stats::mean_ci95(&travel);
    let vsteps: u64 = results.iter().map(|r| r.vehicle_steps).sum();
    let mut pairs = std::collections::BTreeMap::<String, u64>::new();
    for c in results.iter().filter_map(|r| r.collision) {
        *pairs.entry(c.pair()).or_default() += 1;
    }
    let occluded = results
        .iter()
        .filter(|r| r.collision.is_some_and(|c| c.cav_involved && c.occluded))
        .count();
    let cav_collisions = results
        .iter()
        .filter(|r| r.collision.is_some_and(|c| c.cav_involved))
        .count();
    // Episodes that a collision between road users other than the CAVs ended (two background
    // drivers, a driver and a pedestrian …): the CAVs' own outcome is unknown there, since the
    // episode stopped before they were through.
    let background = results
        .iter()
        .filter(|r| r.collision.is_some_and(|c| !c.cav_involved))
        .count() as u64;
    let cav_failures = failures - background;
    let observed = n - background;
    let timed = results.iter().filter(|r| r.timed_conflict).count();
    let hidden = results
        .iter()
        .filter(|r| r.hidden_conflict_at_decision)
        .count();
    let ttc: Vec<f64> = results
        .iter()
        .map(|r| r.min_ttc)
        .filter(|t| t.is_finite())
        .collect();
    let rms: Vec<f64> = results.iter().map(|r| r.rms_jerk).collect();
    let ci = stats::wilson95(failures, n);
    let fin = |x: f64| {
        if x.is_finite() {
            serde_json::json!(x)
        } else {
            serde_json::Value::Null
        }
    };
    // The failed CAVs by outcome × role, and by outcome × place (standing: below 0.5 m/s).
    let mut by_role = std::collections::BTreeMap::<String, u64>::new();
    let mut by_place = std::collections::BTreeMap::<String, u64>::new();
    for r in results {
        let Some(f) = r.failed_cav else { continue };
        let what = r.outcome.name();
        *by_role.entry(format!("{what}/{}", f.role)).or_default() += 1;
        let place = match f.place {
            Some(Place::Approach) => "approach",
            Some(Place::Junction) => "junction",
            Some(Place::Exit) => "exit",
            None => "gone",
        };
        let motion = if f.speed_mps < 0.5 {
            "standing"
        } else {
            "moving"
        };
        let hit = match f.other_ahead {
            Some(true) => "/ran_into",
            Some(false) => "/was_hit",
            None => "",
        };
        let whom = match f.same_approach {
            Some(true) => "/same_approach",
            Some(false) => "/other_approach",
            None => "",
        };
        *by_place
            .entry(format!("{what}/{place}/{motion}{hit}{whom}"))
            .or_default() += 1;
    }
    let failure_kinds = serde_json::json!({
        "collision": collisions,
        "collision_by_pair": pairs,
        "off_road": off_road,
        "timeout": timeouts,
        "cav_by_role": by_role,
        "cav_by_place": by_place,
    });
    serde_json::json!({
        "map": setup.map.name,
        "controller": controller,
        "cavs": cavs,
        "seed": seed,
        "episodes": n,
        "failures": failures,
        "collisions": collisions,
        "timeouts": timeouts,
        "off_road": off_road,
        "failure_rate": failures as f64 / n as f64,
        "failure_rate_ci95": ci,
        "failure_kinds": failure_kinds,
        "background_collisions": background,
        "cav_failures": cav_failures,
        "cav_failure_rate": (observed > 0).then(|| cav_failures as f64 / observed as f64),
        "cav_failure_rate_ci95": (observed > 0).then(|| stats::wilson95(cav_failures, observed)),
        "cav_collisions": cav_collisions,
        "cav_collisions_with_occluded": occluded,
        "collisions_by_pair": pairs,
        "mean_travel_time_s": fin(tt_mean),
        "mean_travel_time_ci95_half_s": fin(tt_half),
        "median_min_ttc_s": fin(stats::median(&ttc)),
        "min_ttc_p5": fin(stats::percentile(&ttc, 5.0)),
        "mean_rms_jerk_mps3": fin(stats::mean_ci95(&rms).0),
        "timed_conflict_episodes": timed,
        "hidden_conflict_at_decision_episodes": hidden,
        "watchdog_steps": results.iter().map(|r| r.watchdog_steps).sum::<u64>(),
        "v2i_lost": results.iter().map(|r| r.v2i_lost).sum::<u64>(),
        "vehicle_steps": vsteps,
        "wall_s": wall,
        "vehicle_steps_per_s": vsteps as f64 / wall.max(1e-9),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(
        seed: u64,
        outcome: Outcome,
        collision: Option<(AgentKind, AgentKind)>,
    ) -> EpisodeResult {
        EpisodeResult {
            seed,
            outcome,
            collision: collision.map(|(a, b)| CollisionInfo {
                t: 1.0,
                a,
                b,
                cav_involved: a == AgentKind::Cav || b == AgentKind::Cav,
                occluded: false,
                seen_for_s: None,
                movements: [None, None],
                non_yielding: [None, None],
                speeds: [5.0, 5.0],
            }),
            failed_cav: None,
            travel_times: Vec::new(),
            min_ttc: f64::INFINITY,
            max_jerk: 0.0,
            rms_jerk: 0.0,
            sim_time: 10.0,
            vehicle_steps: 100,
            timed_conflict: false,
            hidden_conflict_at_decision: false,
            watchdog_steps: 0,
            v2i_lost: 0,
        }
    }

    #[test]
    fn background_collisions_are_counted_apart_from_the_cavs_failures() {
        let setup = Setup::new(crate::map::load("cross4").unwrap(), SimConfig::default());
        let (cav, car, ped) = (AgentKind::Cav, AgentKind::Car, AgentKind::Pedestrian);
        let results = [
            result(1, Outcome::Success, None),
            result(2, Outcome::Success, None),
            result(3, Outcome::Collision, Some((car, car))),
            result(4, Outcome::Collision, Some((car, ped))),
            result(5, Outcome::Collision, Some((cav, car))),
            result(6, Outcome::Timeout, None),
            result(7, Outcome::OffRoad, None),
            result(8, Outcome::Success, None),
        ];
        let s = summary(&setup, "test", 1, 1, &results, 1.0);
        assert_eq!(s["failures"], 5);
        assert_eq!(s["failure_rate"], 5.0 / 8.0);
        assert_eq!(s["background_collisions"], 2);
        assert_eq!(s["cav_failures"], 3);
        // Over the 6 episodes whose CAV outcome was seen.
        assert_eq!(s["cav_failure_rate"], 0.5);
        let ci: Vec<f64> = serde_json::from_value(s["cav_failure_rate_ci95"].clone()).unwrap();
        assert_eq!(ci, crate::stats::wilson95(3, 6).to_vec());
        // The failed CAVs by outcome × role and outcome × place × motion.
        let failed = |seed, outcome, place, speed_mps, other_ahead, same_approach| {
            let mut r = result(seed, outcome, None);
            r.failed_cav = Some(FailedCav {
                role: "left",
                place,
                speed_mps,
                other_ahead,
                same_approach,
            });
            r
        };
        let (ahead, behind, same, other) = (Some(true), Some(false), Some(true), Some(false));
        let results = [
            failed(
                1,
                Outcome::Collision,
                Some(Place::Approach),
                8.0,
                ahead,
                same,
            ),
            failed(
                2,
                Outcome::Collision,
                Some(Place::Approach),
                7.0,
                ahead,
                same,
            ),
            failed(
                3,
                Outcome::Collision,
                Some(Place::Junction),
                0.2,
                behind,
                other,
            ),
            failed(4, Outcome::OffRoad, Some(Place::Exit), 5.0, None, None),
            failed(5, Outcome::Timeout, None, 0.0, None, None),
            result(6, Outcome::Success, None),
        ];
        let s = summary(&setup, "test", 1, 1, &results, 1.0);
        let kinds = &s["failure_kinds"];
        assert_eq!(kinds["cav_by_role"]["collision/left"], 3);
        assert_eq!(kinds["cav_by_role"]["off_road/left"], 1);
        assert_eq!(
            kinds["cav_by_place"]["collision/approach/moving/ran_into/same_approach"],
            2
        );
        assert_eq!(
            kinds["cav_by_place"]["collision/junction/standing/was_hit/other_approach"],
            1
        );
        assert_eq!(kinds["cav_by_place"]["off_road/exit/moving"], 1);
        assert_eq!(kinds["cav_by_place"]["timeout/gone/standing"], 1);
        assert_eq!(kinds["cav_by_place"].as_object().unwrap().len(), 4);
        // Every episode ended by background drivers: no CAV rate at all.
        let all = [result(1, Outcome::Collision, Some((car, car)))];
        let s = summary(&setup, "test", 1, 1, &all, 1.0);
        assert!(s["cav_failure_rate"].is_null() && s["cav_failure_rate_ci95"].is_null());
    }
}
