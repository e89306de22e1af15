//! Sensors: the RSU's bird's-eye view (no blind spots, some noise) and each vehicle's onboard
//! view (range, field of view, and line-of-sight occlusion by buildings and other vehicles).
//!
//! **BEV** ([`Bev::frame`]; one road user: [`detect`]): every road user within `bev.range_m` of the junction centre is
//! detected with probability `bev.detection_prob` per frame (CAVs always: their V2I self-report is
//! fused with the detection), with Gaussian noise on position, heading and velocity; a Poisson
//! number of false detections (class unknown, standing still) appears on the roads near the
//! junction. Objects beyond the frame's 64 slots are dropped farthest first.
//!
//! **Onboard** ([`onboard_view`]): a road user is seen if it is within `onboard.range_m` of the
//! observer's centre, inside its field of view, and at least one sight line from the observer's
//! centre (a roof sensor) to the target's centre or one of its corners is blocked by no building
//! and no other vehicle's box (moving or parked). Pedestrians do not occlude. Seen objects are
//! ground truth.

use runtime::rng::Rng;
use runtime::wire::{BevFrame, BevObject, CavReport, ObjectClass};

use crate::config::BevConfig;
use crate::geom::{self, Obb, P2};
use crate::record::AgentKind;
use crate::world::{World, PED_HALF_M};

/// Track ids of false detections start here.
pub const FALSE_POSITIVE_ID_BASE: u32 = 1_000_000;

/// A perceived road user.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Perceived {
    /// Track id.
    pub id: u32,
    /// Class.
    pub class: ObjectClass,
    /// Centre, m.
    pub pos: P2,
    /// Heading, rad.
    pub heading: f64,
    /// Velocity, m/s.
    pub vel: P2,
    /// Box length, m.
    pub length: f64,
    /// Box width, m.
    pub width: f64,
}

impl Perceived {
    /// From a BEV object.
    pub fn from_bev(o: &BevObject) -> Perceived {
        Perceived {
            id: o.id,
            class: o.class().unwrap_or(ObjectClass::Unknown),
            pos: [f64::from(o.x), f64::from(o.y)],
            heading: f64::from(o.heading),
            vel: [f64::from(o.vx), f64::from(o.vy)],
            length: f64::from(o.length),
            width: f64::from(o.width),
        }
    }

    /// Speed, m/s.
    pub fn speed(&self) -> f64 {
        geom::norm(self.vel)
    }

    /// A vehicle as it truly is.
    pub fn of_vehicle(v: &crate::world::Vehicle) -> Perceived {
        Perceived {
            id: v.id,
            class: class_of(v.kind),
            pos: v.k.pos,
            heading: v.k.heading,
            vel: v.velocity(),
            length: v.params.length,
            width: v.params.width,
        }
    }

    /// A pedestrian as they truly are.
    pub fn of_pedestrian(p: &crate::world::Pedestrian) -> Perceived {
        Perceived {
            id: p.id,
            class: ObjectClass::Pedestrian,
            pos: p.pos,
            heading: p.heading,
            vel: p.velocity(),
            length: 2.0 * PED_HALF_M,
            width: 2.0 * PED_HALF_M,
        }
    }

    /// A parked car.
    pub fn of_parked(id: u32, car: &Obb) -> Perceived {
        Perceived {
            id,
            class: ObjectClass::Car,
            pos: car.c,
            heading: car.heading,
            vel: [0.0, 0.0],
            length: 2.0 * car.hl,
            width: 2.0 * car.hw,
        }
    }
}

/// The class a kind of road user is perceived as.
pub fn class_of(kind: AgentKind) -> ObjectClass {
    match kind {
        AgentKind::Cav | AgentKind::Car => ObjectClass::Car,
        AgentKind::Truck => ObjectClass::TruckBus,
        AgentKind::Bicycle => ObjectClass::Bicycle,
        AgentKind::Pedestrian => ObjectClass::Pedestrian,
    }
}

/// The RSU's BEV sensor with its own random stream (so sensor noise never changes the traffic).
#[derive(Clone, Debug)]
pub struct Bev {
    rng: Rng,
    seq: u64,
}

impl Bev {
    /// A sensor with noise seed `seed`.
    pub fn new(seed: u64) -> Bev {
        Bev {
            rng: Rng::new(seed),
            seq: 0,
        }
    }

    /// Senses `world` into `out`, with the CAV reports `reports` (as the uplink delivered them).
    pub fn frame(&mut self, world: &World, reports: &[CavReport], out: &mut BevFrame) {
        let cfg = &world.cfg.bev;
        *out = BevFrame::EMPTY;
        self.seq += 1;
        out.seq = self.seq;
        out.stamp_ns = (world.t * 1e9).round() as u64;
        out.map_id = world.map.id;
        let c = world.map.centre;
        let cav_ids: Vec<u32> = reports.iter().map(|r| r.object_id).collect();
        let mut objs: Vec<(f64, BevObject)> =
            Vec::with_capacity(world.vehicles.len() + world.peds.len() + 2);
        let r = &mut self.rng;
        let mut sense = |truth: Perceived, always: bool| {
            if let Some(o) = detect(cfg, c, &truth, always, r) {
                objs.push((geom::dist(truth.pos, c), o));
            }
        };
        for v in &world.vehicles {
            sense(Perceived::of_vehicle(v), cav_ids.contains(&v.id));
        }
        for &(id, car) in &world.parked {
            sense(Perceived::of_parked(id, &car), false);
        }
        for p in &world.peds {
            sense(Perceived::of_pedestrian(p), false);
        }
        // False detections: Poisson count by inversion, placed on a random lane near the junction.
        let lambda = cfg.false_positives_per_frame;
        let mut k = 0u32;
        if lambda > 0.0 {
            let mut p = (-lambda).exp();
            let mut cum = p;
            let u = r.uniform();
            while u > cum && k < 8 {
                k += 1;
                p *= lambda / f64::from(k);
                cum += p;
            }
        }
        for f in 0..k {
            let lanes = &world.map.lanes;
            if lanes.is_empty() {
                break;
            }
            let lane = &lanes[r.below(lanes.len() as u64) as usize];
            let s = r.range(0.0, lane.centre.length().min(40.0));
            let pos = lane.centre.point_at(lane.centre.length() - s);
            objs.push((
                geom::dist(pos, c),
                BevObject {
                    id: FALSE_POSITIVE_ID_BASE + f,
                    class: ObjectClass::Unknown as u8,
                    reserved: [0; 3],
                    x: pos[0] as f32,
                    y: pos[1] as f32,
                    heading: 0.0,
                    vx: 0.0,
                    vy: 0.0,
                    length: 1.0,
                    width: 1.0,
                    pos_std: 1.0,
                    quality: 0.3,
                },
            ));
        }
        if objs.len() > runtime::wire::MAX_OBJECTS {
            // Keep the CAVs and the nearest others.
            objs.sort_by(|a, b| {
                let ca = cav_ids.contains(&a.1.id);
                let cb = cav_ids.contains(&b.1.id);
                cb.cmp(&ca).then(a.0.total_cmp(&b.0))
            });
            objs.truncate(runtime::wire::MAX_OBJECTS);
        }
        for (_, o) in objs {
            // Capacity was enforced above.
            let _ = out.push_object(o);
        }
        for rep in reports {
            let _ = out.push_cav(*rep);
        }
    }
}

/// What the BEV sensor makes of one road user, `truth` (as it truly is), with draws from `rng`:
/// `None` if it is farther than `cfg.range_m` from the junction centre `centre` or missed
/// (probability `1 − cfg.detection_prob`, never when `always`: a CAV, whose V2I self-report is
/// fused with the detection); otherwise its box with Gaussian noise on position, heading and
/// velocity. A road user within range takes one uniform draw, and five normal draws when it is
/// in the frame. [`Bev::frame`] senses every road user of the world with this function, and the
/// trainer senses recorded road users with it (`trainer::frames::sense`): one BEV model.
pub fn detect(
    cfg: &BevConfig,
    centre: P2,
    truth: &Perceived,
    always: bool,
    rng: &mut Rng,
) -> Option<BevObject> {
    if geom::dist(truth.pos, centre) > cfg.range_m {
        return None;
    }
    let detected = rng.uniform() < cfg.detection_prob;
    if !(always || detected) {
        return None;
    }
    let (pos, vel) = (truth.pos, truth.vel);
    Some(BevObject {
        id: truth.id,
        class: truth.class as u8,
        reserved: [0; 3],
        x: (pos[0] + cfg.pos_noise_m * rng.normal()) as f32,
        y: (pos[1] + cfg.pos_noise_m * rng.normal()) as f32,
        heading: geom::wrap(truth.heading + cfg.heading_noise_rad * rng.normal()) as f32,
        vx: (vel[0] + cfg.vel_noise_mps * rng.normal()) as f32,
        vy: (vel[1] + cfg.vel_noise_mps * rng.normal()) as f32,
        length: truth.length as f32,
        width: truth.width as f32,
        pos_std: cfg.pos_noise_m as f32,
        quality: 0.9,
    })
}

/// Whether the sight line `a–b` is blocked by a building or by a vehicle other than those with
/// ids in `except`.
pub fn sight_blocked(world: &World, a: P2, b: P2, except: [u32; 2]) -> bool {
    let seg = [
        a[0].min(b[0]),
        a[1].min(b[1]),
        a[0].max(b[0]),
        a[1].max(b[1]),
    ];
    for bld in &world.map.buildings {
        let bb = bld.bbox;
        if bb[0] > seg[2] || bb[2] < seg[0] || bb[1] > seg[3] || bb[3] < seg[1] {
            continue;
        }
        if geom::segment_hits_polygon(&bld.polygon, a, b) {
            return true;
        }
    }
    for &(id, car) in &world.parked {
        if except.contains(&id) {
            continue;
        }
        if crate::world::point_segment_distance(car.c, a, b) > crate::geom::norm([car.hl, car.hw]) {
            continue;
        }
        if car.hits_segment(a, b) {
            return true;
        }
    }
    for v in &world.vehicles {
        if except.contains(&v.id) {
            continue;
        }
        let r = crate::geom::norm([v.params.length, v.params.width]) / 2.0;
        if crate::world::point_segment_distance(v.k.pos, a, b) > r {
            continue;
        }
        if v.obb().hits_segment(a, b) {
            return true;
        }
    }
    false
}

/// Whether the observer (vehicle id `observer` at `from`, heading `heading`) sees a target box.
fn sees(
    world: &World,
    observer: u32,
    from: P2,
    heading: f64,
    target: &Obb,
    target_id: u32,
) -> bool {
    let cfg = &world.cfg.onboard;
    let d = geom::dist(from, target.c);
    if d > cfg.range_m {
        return false;
    }
    if cfg.fov_deg < 360.0 {
        let bearing = geom::wrap(geom::heading(from, target.c) - heading)
            .abs()
            .to_degrees();
        if bearing > cfg.fov_deg / 2.0 {
            return false;
        }
    }
    let except = [observer, target_id];
    if !sight_blocked(world, from, target.c, except) {
        return true;
    }
    target
        .corners()
        .iter()
        .any(|&c| !sight_blocked(world, from, c, except))
}

/// What vehicle `observer` sees with its own sensors (module docs), into `out` (cleared first).
pub fn onboard_view(world: &World, observer: u32, out: &mut Vec<Perceived>) {
    onboard_view_skipping(world, observer, |_| false, out)
}

/// [`onboard_view`] without the road users whose id `skip` accepts (they are not checked, and
/// not in `out`).
pub fn onboard_view_skipping(
    world: &World,
    observer: u32,
    skip: impl Fn(u32) -> bool,
    out: &mut Vec<Perceived>,
) {
    out.clear();
    let Some(me) = world.vehicles.iter().find(|v| v.id == observer) else {
        return;
    };
    let (from, heading) = (me.k.pos, me.k.heading);
    for v in &world.vehicles {
        if v.id == observer || skip(v.id) {
            continue;
        }
        if sees(world, observer, from, heading, &v.obb(), v.id) {
            out.push(Perceived::of_vehicle(v));
        }
    }
    for &(id, car) in &world.parked {
        if !skip(id) && sees(world, observer, from, heading, &car, id) {
            out.push(Perceived::of_parked(id, &car));
        }
    }
    for p in &world.peds {
        if !skip(p.id) && sees(world, observer, from, heading, &p.obb(), p.id) {
            out.push(Perceived::of_pedestrian(p));
        }
    }
}

/// Ground truth as perceived objects (what the BEV would give with no noise, no misses).
pub fn ground_truth(world: &World, except: u32, out: &mut Vec<Perceived>) {
    out.clear();
    for v in world.vehicles.iter().filter(|v| v.id != except) {
        out.push(Perceived::of_vehicle(v));
    }
    for p in &world.peds {
        out.push(Perceived::of_pedestrian(p));
    }
    for (id, car) in &world.parked {
        out.push(Perceived::of_parked(*id, car));
    }
}
