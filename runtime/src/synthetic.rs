//! Synthetic scenes for the runtime's own tests, benchmarks and `rsu bench`: a plain 4-way
//! junction and seeded busy frames on it. The simulator (hil_sim) has the real maps and traffic;
//! this exists so the runtime can be exercised and measured with no other crate.

use core::f32::consts::{FRAC_PI_2, PI};

use crate::geometry::{wrap_angle, JunctionGeometry, RouteMap, RoutePath};
use crate::obs::{Observation, CLIP, K_VEH, OBS_DIM, PED_AT, PED_DIM, P_PED, VEH_AT, VEH_DIM};
use crate::rng::Rng;
use crate::wire::{BevFrame, BevObject, CavReport, ObjectClass, MAX_CAVS, MAX_OBJECTS};
use weights::Role;

/// Half-width of the synthetic junction's square area, m.
pub const HALF_WIDTH_M: f32 = 12.0;
/// Lane width, m.
pub const LANE_WIDTH_M: f32 = 3.5;
/// Length of each approach and exit lane outside the junction, m.
pub const ARM_M: f32 = 60.0;

/// The role of the movement from approach `entry` to approach `exit` of the synthetic junction
/// (approach `i` lies at `i · 90°` from east; traffic keeps right).
pub fn cross_role(entry: u8, exit: u8) -> Option<Role> {
    match (exit + 4 - entry % 4) % 4 {
        1 => Some(Role::Right),
        2 => Some(Role::Straight),
        3 => Some(Role::Left),
        _ => None,
    }
}

/// A 4-way junction, one lane each way, `2 × HALF_WIDTH_M` across, with the 12 movements
/// (left, straight, right from each approach; no U-turns) and their conflicts
/// ([`cross_yields`]).
pub fn cross_map() -> RouteMap {
    let r = HALF_WIDTH_M;
    let area = [[r, r], [-r, r], [-r, -r], [r, -r]];
    let mut map = match RouteMap::new(&area, 4) {
        Ok(m) => m,
        Err(e) => unreachable!("the synthetic junction is valid: {e}"),
    };
    for entry in 0..4u8 {
        for exit in 0..4u8 {
            if entry == exit {
                continue;
            }
            if let Err(e) = map.add_route(entry, exit, cross_path(entry, exit)) {
                unreachable!("synthetic routes are valid: {e}");
            }
        }
    }
    if let Err(e) = map.derive_conflicts(CONFLICT_GAP_M, cross_yields) {
        unreachable!("the synthetic conflicts are valid: {e}");
    }
    map
}

/// Centre lines closer than this conflict on the synthetic junction, m (two 2 m wide cars and
/// half a metre between them).
pub const CONFLICT_GAP_M: f32 = 2.5;

/// Right of way on the synthetic junction: approaches 0 and 2 (east and west) are the major
/// road; a minor-road car gives way to a major-road one, and between equal roads a left turn
/// gives way to the others.
pub fn cross_yields(a: (u8, u8), b: (u8, u8)) -> bool {
    let major = |entry: u8| entry.is_multiple_of(2);
    if major(a.0) != major(b.0) {
        return !major(a.0);
    }
    cross_role(a.0, a.1) == Some(Role::Left) && cross_role(b.0, b.1) != Some(Role::Left)
}

fn cross_path(entry: u8, exit: u8) -> RoutePath {
    let (r, w, arm) = (HALF_WIDTH_M, LANE_WIDTH_M / 2.0, ARM_M);
    let phi_in = f32::from(entry) * FRAC_PI_2;
    let phi_out = f32::from(exit) * FRAC_PI_2;
    let (ui, uo) = ([phi_in.cos(), phi_in.sin()], [phi_out.cos(), phi_out.sin()]);
    // Keep right: the entry lane lies to the right of inbound travel, the exit lane to the right
    // of outbound travel.
    let ni = [-phi_in.sin() * w, phi_in.cos() * w];
    let no = [phi_out.sin() * w, -phi_out.cos() * w];
    let at = |u: [f32; 2], n: [f32; 2], t: f32| [u[0] * t + n[0], u[1] * t + n[1]];
    let p_far = at(ui, ni, r + arm);
    let p_edge = at(ui, ni, r);
    let e_edge = at(uo, no, r);
    let e_far = at(uo, no, r + arm);
    let mut pts = heapless::Vec::<[f32; 2], 16>::new();
    let push = |pts: &mut heapless::Vec<[f32; 2], 16>, p| {
        if pts.push(p).is_err() {
            unreachable!("16 points suffice for a synthetic route");
        }
    };
    push(&mut pts, p_far);
    push(&mut pts, p_edge);
    let heading_in = phi_in + PI;
    if wrap_angle(phi_out - heading_in).abs() > 0.1 {
        // A turn: quadratic Bézier whose control point is where the two lane lines meet.
        let (di, dout) = ([heading_in.cos(), heading_in.sin()], uo);
        let det = di[0] * (-dout[1]) - di[1] * (-dout[0]);
        let (bx, by) = (e_edge[0] - p_edge[0], e_edge[1] - p_edge[1]);
        let t = (bx * (-dout[1]) - by * (-dout[0])) / det;
        let c = [p_edge[0] + t * di[0], p_edge[1] + t * di[1]];
        for k in 1..8 {
            let s = k as f32 / 8.0;
            let (a, b, d) = ((1.0 - s) * (1.0 - s), 2.0 * (1.0 - s) * s, s * s);
            push(
                &mut pts,
                [
                    a * p_edge[0] + b * c[0] + d * e_edge[0],
                    a * p_edge[1] + b * c[1] + d * e_edge[1],
                ],
            );
        }
    }
    push(&mut pts, e_edge);
    push(&mut pts, e_far);
    let mut s_exit = 0.0;
    for i in 1..pts.len() - 1 {
        s_exit +=
            ((pts[i][0] - pts[i - 1][0]).powi(2) + (pts[i][1] - pts[i - 1][1]).powi(2)).sqrt();
    }
    match RoutePath::new(&pts, arm, s_exit) {
        Ok(p) => p,
        Err(e) => unreachable!("synthetic route is valid: {e}"),
    }
}

/// A seeded busy frame: `objects` road users (at most 64), about three quarters vehicles on random
/// routes and one quarter pedestrians near the corners; the first `cavs` vehicles (at most 8) are
/// CAVs approaching the junction, with V2I reports, whose roles go left, straight, right in turn.
///
/// Only for maps whose routes follow [`cross_role`] (the synthetic [`cross_map`]).
pub fn busy_frame(seed: u64, cavs: usize, objects: usize, map: &RouteMap) -> BevFrame {
    let mut rng = Rng::new(seed);
    let objects = objects.clamp(cavs, MAX_OBJECTS);
    let cavs = cavs.min(MAX_CAVS);
    let peds = (objects - cavs) / 4;
    let vehicles = objects - peds;
    let routes: heapless::Vec<(u8, u8, &RoutePath), 48> = map.routes().collect();
    let mut f = BevFrame {
        seq: seed,
        stamp_ns: seed * 100_000_000,
        map_id: 1,
        ..BevFrame::EMPTY
    };
    for i in 0..vehicles {
        let (entry, exit, path) = if i < cavs {
            // CAVs take the roles in turn (left, straight, right, left, …), so every CAV count
            // from 3 up runs all three role policies: the benchmark's worst case, every time.
            let want = Role::ALL[i % 3];
            let of_role: heapless::Vec<&(u8, u8, &RoutePath), 48> = routes
                .iter()
                .filter(|r| cross_role(r.0, r.1) == Some(want))
                .collect();
            *of_role[rng.below(of_role.len() as u64) as usize]
        } else {
            routes[rng.below(routes.len() as u64) as usize]
        };
        let s = if i < cavs {
            rng.range(10.0, f64::from(path.s_entry()) + 4.0) as f32
        } else {
            rng.range(0.0, f64::from(path.length())) as f32
        };
        let (p, h) = path.point_at(s);
        let speed = rng.range(0.0, 12.0) as f32;
        let heading = h + rng.range(-0.05, 0.05) as f32;
        let truck = rng.uniform() < 0.1;
        let o = BevObject {
            id: i as u32 + 1,
            class: if truck {
                ObjectClass::TruckBus
            } else {
                ObjectClass::Car
            } as u8,
            x: p[0] + rng.range(-0.3, 0.3) as f32,
            y: p[1] + rng.range(-0.3, 0.3) as f32,
            heading,
            vx: speed * heading.cos(),
            vy: speed * heading.sin(),
            length: if truck { 9.0 } else { 4.6 },
            width: if truck { 2.5 } else { 1.9 },
            pos_std: 0.2,
            quality: 0.9,
            ..BevObject::EMPTY
        };
        let _ = f.push_object(o);
        if i < cavs {
            let role = cross_role(entry, exit).map_or(1, |r| r as u8);
            let report = CavReport {
                cav_id: 100 + i as u32,
                object_id: o.id,
                route_entry: entry,
                route_exit: exit,
                role,
                steering: rng.range(-0.1, 0.1) as f32,
                ..CavReport::EMPTY
            };
            let _ = f.push_cav(report);
        }
    }
    let c = map.centre();
    for j in 0..peds {
        let corner = rng.below(4) as f32 * FRAC_PI_2 + PI / 4.0;
        let d = map.radius() + rng.range(-3.0, 3.0) as f32;
        let heading = rng.range(-f64::from(PI), f64::from(PI)) as f32;
        let speed = rng.range(0.0, 1.8) as f32;
        let o = BevObject {
            id: (vehicles + j) as u32 + 1,
            class: ObjectClass::Pedestrian as u8,
            x: c[0] + d * corner.cos() + rng.range(-2.0, 2.0) as f32,
            y: c[1] + d * corner.sin() + rng.range(-2.0, 2.0) as f32,
            heading,
            vx: speed * heading.cos(),
            vy: speed * heading.sin(),
            length: 0.5,
            width: 0.6,
            pos_std: 0.2,
            quality: 0.8,
            ..BevObject::EMPTY
        };
        let _ = f.push_object(o);
    }
    f
}

/// A random observation that looks like the builder's output (for tests of networks that read
/// observations): values within ±1.5, the first `veh_present` vehicle slots and `ped_present`
/// pedestrian slots present, padded slots all zero, and now and then one slot at the clip
/// limit.
pub fn random_observation(rng: &mut Rng, veh_present: usize, ped_present: usize) -> Observation {
    let mut o = Observation::ZERO;
    for v in o.values.iter_mut() {
        *v = rng.range(-1.5, 1.5) as f32;
    }
    for k in 0..K_VEH {
        let at = VEH_AT + k * VEH_DIM;
        if k < veh_present {
            o.values[at] = 1.0;
        } else {
            o.values[at..at + VEH_DIM].fill(0.0);
        }
    }
    for p in 0..P_PED {
        let at = PED_AT + p * PED_DIM;
        if p < ped_present {
            o.values[at] = 1.0;
        } else {
            o.values[at..at + PED_DIM].fill(0.0);
        }
    }
    if rng.uniform() < 0.2 {
        let i = rng.below(OBS_DIM as u64) as usize;
        o.values[i] = if rng.uniform() < 0.5 { CLIP } else { -CLIP };
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cross_map_has_twelve_routes_with_the_right_roles_and_geometry() {
        let m = cross_map();
        assert_eq!(m.routes().count(), 12);
        assert_eq!(cross_role(0, 2), Some(Role::Straight));
        assert_eq!(cross_role(0, 3), Some(Role::Left));
        assert_eq!(cross_role(0, 1), Some(Role::Right));
        assert_eq!(cross_role(1, 1), None);
        for (entry, exit, p) in m.routes() {
            // Each route starts outside the junction, enters it at s_entry and leaves at s_exit.
            let (a, _) = p.point_at(p.s_entry() - 1.0);
            let (b, _) = p.point_at(0.5 * (p.s_entry() + p.s_exit()));
            let (c, _) = p.point_at(p.s_exit() + 1.0);
            assert!(
                !m.contains(a) && m.contains(b) && !m.contains(c),
                "{entry}->{exit}"
            );
            // Through the junction: a right turn is close to a quarter circle of radius
            // HALF_WIDTH - LANE/2, a left turn of HALF_WIDTH + LANE/2 (keep right); the
            // quadratic Bézier is about 3 % longer than the circle.
            let len = p.s_exit() - p.s_entry();
            let quarter = |r: f32| core::f32::consts::FRAC_PI_2 * r;
            let w = LANE_WIDTH_M / 2.0;
            let want = match cross_role(entry, exit) {
                Some(Role::Right) => quarter(HALF_WIDTH_M - w),
                Some(Role::Straight) => 2.0 * HALF_WIDTH_M,
                Some(Role::Left) => quarter(HALF_WIDTH_M + w),
                None => unreachable!(),
            };
            assert!(
                (len - want).abs() < 0.05 * want,
                "{entry}->{exit}: {len} vs {want}"
            );
            let turn = wrap_angle(p.heading_at(p.length()) - p.entry_heading());
            let want = match cross_role(entry, exit) {
                Some(Role::Left) => FRAC_PI_2,
                Some(Role::Right) => -FRAC_PI_2,
                _ => 0.0,
            };
            assert!((turn - want).abs() < 1e-4, "{entry}->{exit}: turn {turn}");
        }
    }

    #[test]
    fn busy_frames_are_seeded_and_sized() {
        let m = cross_map();
        let a = busy_frame(5, 3, 40, &m);
        assert_eq!(a, busy_frame(5, 3, 40, &m));
        assert_ne!(a, busy_frame(6, 3, 40, &m));
        assert_eq!((a.object_count, a.cav_count), (40, 3));
        assert!(crate::obs::validate_frame(&a).is_ok());
        let full = busy_frame(1, 20, 500, &m);
        assert_eq!((full.object_count, full.cav_count), (64, 8));
    }
}
