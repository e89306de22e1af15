//! The plant's contracts: determinism, collisions of every pair type, occlusion, V2I loss and
//! the watchdog.

use std::sync::Arc;

use hil_sim::config::SimConfig;
use hil_sim::controllers;
use hil_sim::episode::{self, Outcome, Setup};
use hil_sim::map::{self, Map};
use hil_sim::record::AgentKind;
use hil_sim::sensors;
use hil_sim::vehicle::VehicleParams;
use hil_sim::world::{movement_info, Driver, World};

fn world(map: Map) -> World {
    let info = Arc::new(movement_info(&map));
    World::new(Arc::new(map), info, SimConfig::default(), 7)
}

fn human(w: &mut World) -> Driver {
    Driver::Human(w.draw_human())
}

fn params(k: AgentKind) -> VehicleParams {
    if k == AgentKind::Truck {
        VehicleParams::TRUCK
    } else {
        VehicleParams::CAR
    }
}

#[test]
fn same_seed_same_bytes() {
    let setup = Setup::new(map::load("cross4").unwrap(), SimConfig::default());
    for name in controllers::NAMES {
        for cavs in [1, 3] {
            let mut a = controllers::by_name(name).unwrap();
            let mut b = controllers::by_name(name).unwrap();
            let (ra, reca) = episode::run(&setup, a.as_mut(), cavs, 42, true);
            let (rb, recb) = episode::run(&setup, b.as_mut(), cavs, 42, true);
            let ja = serde_json::to_string(&(&ra, reca.as_ref().unwrap())).unwrap();
            let jb = serde_json::to_string(&(&rb, recb.as_ref().unwrap())).unwrap();
            assert_eq!(ja, jb, "{name}, {cavs} CAVs");
            assert!(
                reca.unwrap().tracks.len() > cavs,
                "background traffic is present"
            );
            // A different seed gives a different episode.
            let (rc, _) = episode::run(&setup, a.as_mut(), cavs, 43, false);
            assert_ne!(
                serde_json::to_string(&rc).unwrap(),
                serde_json::to_string(&ra).unwrap()
            );
        }
    }
}

#[test]
fn every_pair_type_collides() {
    let map = map::load("cross4").unwrap();
    // South → north straight and west → east straight cross near the junction centre.
    let sn = map.movement_for(3, 1).unwrap();
    let we = map.movement_for(2, 0).unwrap();
    let at_centre = |mv: usize| map.movements[mv].path.project(map.centre).0;
    let cases = [
        (AgentKind::Cav, AgentKind::Car),
        (AgentKind::Car, AgentKind::Car),
        (AgentKind::Car, AgentKind::Truck),
        (AgentKind::Cav, AgentKind::Cav),
        (AgentKind::Truck, AgentKind::Truck),
        (AgentKind::Cav, AgentKind::Truck),
    ];
    for (ka, kb) in cases {
        let mut w = world(map.clone());
        let da = if ka == AgentKind::Cav {
            Driver::Cav(0)
        } else {
            human(&mut w)
        };
        let db = if kb == AgentKind::Cav {
            Driver::Cav(1)
        } else {
            human(&mut w)
        };
        let a = w.place_vehicle(ka, params(ka), sn, at_centre(sn), 5.0, da);
        let b = w.place_vehicle(kb, params(kb), we, at_centre(we), 5.0, db);
        w.check_collisions();
        let c = w.collision.expect("crossing boxes at the centre overlap");
        assert_eq!((c.a, c.b), (a, b), "{ka:?}-{kb:?}");
    }
    // Vehicle and pedestrian: a walker on the south crosswalk, right in the northbound lane.
    let cw = map.crosswalks.iter().position(|c| c.approach == 3).unwrap();
    let mv = &map.movements[sn];
    let c = &map.crosswalks[cw];
    let mid = [(c.a[0] + c.b[0]) / 2.0, (c.a[1] + c.b[1]) / 2.0];
    let cw_s = mv.path.project(mid).0;
    let lane_x = mv.path.point_at(cw_s)[0];
    let u = (lane_x - c.a[0]) / (c.b[0] - c.a[0]);
    for kind in [AgentKind::Cav, AgentKind::Car, AgentKind::Truck] {
        let mut w = world(map.clone());
        let d = if kind == AgentKind::Cav {
            Driver::Cav(0)
        } else {
            human(&mut w)
        };
        let v = w.place_vehicle(kind, params(kind), sn, cw_s, 3.0, d);
        let p = w.place_pedestrian(cw, true, u, 1.2);
        w.check_collisions();
        let col = w.collision.expect("walker under the vehicle");
        assert_eq!((col.a, col.b), (v, p), "{kind:?}");
    }
    // A walker stepping around a standing car touches it without being hit.
    let mut w = world(map.clone());
    let h = human(&mut w);
    w.place_vehicle(AgentKind::Car, VehicleParams::CAR, sn, cw_s, 0.0, h);
    w.place_pedestrian(cw, true, u, 1.2);
    w.check_collisions();
    assert!(w.collision.is_none(), "standing car");
    // Two pedestrians in one place are not a collision; vehicles apart are not either.
    let mut w = world(map.clone());
    w.place_pedestrian(cw, true, 0.5, 1.2);
    w.place_pedestrian(cw, true, 0.5, 1.2);
    let h = human(&mut w);
    w.place_vehicle(AgentKind::Car, VehicleParams::CAR, sn, 10.0, 5.0, h);
    let h = human(&mut w);
    w.place_vehicle(AgentKind::Car, VehicleParams::CAR, we, 10.0, 5.0, h);
    w.check_collisions();
    assert!(w.collision.is_none());
}

#[test]
fn a_building_hides_a_car_until_the_geometry_changes() {
    let map = map::load("cross4").unwrap();
    let sn = map.movement_for(3, 1).unwrap(); // from the south, northbound
    let we = map.movement_for(2, 0).unwrap(); // from the west, eastbound
    let s_entry = map.movements[sn].s_entry;
    let we_entry = map.movements[we].s_entry;
    let mut w = world(map);
    // Observer 25 m before the junction, target 35 m before it on the road from the west: the
    // south-west corner building lies between them.
    let me = w.place_vehicle(
        AgentKind::Cav,
        VehicleParams::CAR,
        sn,
        s_entry - 25.0,
        0.0,
        Driver::Cav(0),
    );
    let h = human(&mut w);
    let target = w.place_vehicle(
        AgentKind::Car,
        VehicleParams::CAR,
        we,
        we_entry - 35.0,
        0.0,
        h,
    );
    let mut view = Vec::new();
    sensors::onboard_view(&w, me, &mut view);
    assert!(
        !view.iter().any(|o| o.id == target),
        "hidden by the building"
    );
    // The RSU's bird's-eye view sees it.
    let mut frame = runtime::wire::BevFrame::EMPTY;
    let mut cfg = w.cfg.clone();
    cfg.bev.detection_prob = 1.0;
    w.cfg = cfg;
    sensors::Bev::new(1).frame(&w, &[], &mut frame);
    assert!(frame.objects().iter().any(|o| o.id == target));
    // Move the observer just into the junction: now it sees past the corner.
    let path = w.map.movements[sn].path.clone();
    let v = w.vehicles.iter_mut().find(|v| v.id == me).unwrap();
    v.s = s_entry + 2.0;
    v.k.pos = path.point_at(v.s);
    sensors::onboard_view(&w, me, &mut view);
    assert!(
        view.iter().any(|o| o.id == target),
        "visible from inside the junction"
    );
    // A truck standing in the sight line, just in front of the target, hides it again.
    let p = w.vehicles.iter().find(|v| v.id == target).unwrap().k.pos;
    let obs = w.vehicles.iter().find(|v| v.id == me).unwrap().k.pos;
    let near = [
        obs[0] + 0.85 * (p[0] - obs[0]),
        obs[1] + 0.85 * (p[1] - obs[1]),
    ];
    let h = human(&mut w);
    let truck = w.place_vehicle(AgentKind::Truck, VehicleParams::TRUCK, we, 1.0, 0.0, h);
    let t = w.vehicles.iter_mut().find(|v| v.id == truck).unwrap();
    t.k.pos = near;
    sensors::onboard_view(&w, me, &mut view);
    assert!(!view.iter().any(|o| o.id == target), "hidden by the truck");
}

#[test]
fn v2i_loss_trips_the_watchdog_and_a_clean_link_does_not() {
    let mut cfg = SimConfig::default();
    cfg.v2i.loss = 1.0;
    let setup = Setup::new(map::load("cross4").unwrap(), cfg.clone());
    let mut aim = controllers::by_name("aim").unwrap();
    let (r, rec) = episode::run(&setup, aim.as_mut(), 1, 5, true);
    assert!(r.watchdog_steps > 0, "no command ever arrives");
    assert_ne!(r.outcome, Outcome::Success);
    // The CAV came to a stop and stayed stopped (unless something hit it first).
    if r.outcome == Outcome::Timeout {
        let cav = rec
            .unwrap()
            .tracks
            .into_iter()
            .find(|t| t.kind == AgentKind::Cav)
            .unwrap();
        let last = cav.points.last().unwrap();
        assert!(
            last.speed < 0.01,
            "watchdog stopped the CAV: {}",
            last.speed
        );
    }
    cfg.v2i.loss = 0.0;
    let setup = Setup::new(map::load("cross4").unwrap(), cfg);
    let (r, _) = episode::run(&setup, aim.as_mut(), 1, 5, false);
    assert_eq!(r.watchdog_steps, 0);
    assert_eq!(r.v2i_lost, 0);
}

#[test]
fn episodes_run_on_both_builtin_maps() {
    for name in ["cross4", "skew"] {
        let setup = Setup::new(map::load(name).unwrap(), SimConfig::default());
        let mut ctl = controllers::by_name("rule-bev").unwrap();
        let mut ok = 0;
        for seed in 0..10 {
            let (r, _) = episode::run(&setup, ctl.as_mut(), 2, seed, false);
            assert!(r.vehicle_steps > 0);
            ok += u32::from(r.outcome == Outcome::Success);
        }
        assert!(ok >= 5, "{name}: only {ok} of 10 episodes succeeded");
    }
}

#[test]
fn parked_cars_hide_crossing_traffic_and_can_be_hit() {
    let map = map::load("cross4").unwrap();
    let sn = map.movement_for(3, 1).unwrap();
    let we = map.movement_for(2, 0).unwrap();
    let (s_entry, we_entry) = (map.movements[sn].s_entry, map.movements[we].s_entry);
    let west = usize::from(map.movements[we].entry);
    let mut w = world(map);
    let me = w.place_vehicle(
        AgentKind::Cav,
        VehicleParams::CAR,
        sn,
        s_entry + 2.0,
        0.0,
        Driver::Cav(0),
    );
    let h = human(&mut w);
    let target = w.place_vehicle(
        AgentKind::Car,
        VehicleParams::CAR,
        we,
        we_entry - 40.0,
        0.0,
        h,
    );
    let mut view = Vec::new();
    sensors::onboard_view(&w, me, &mut view);
    assert!(
        view.iter().any(|o| o.id == target),
        "in sight past the corner"
    );
    // A row of cars parked on the west road's shoulder, between the two.
    for d in [14.0, 20.0, 26.0, 32.0] {
        assert!(w.park(west, d).is_some(), "the shoulder {d} m out is free");
    }
    assert!(w.park(west, 20.0).is_none(), "a spot is taken only once");
    sensors::onboard_view(&w, me, &mut view);
    assert!(
        !view.iter().any(|o| o.id == target),
        "hidden by the parked cars"
    );
    // Parked cars are in the BEV, and they are obstacles.
    let mut frame = runtime::wire::BevFrame::EMPTY;
    w.cfg.bev.detection_prob = 1.0;
    sensors::Bev::new(2).frame(&w, &[], &mut frame);
    assert_eq!(frame.objects().len(), 2 + 4);
    let (pid, pbox) = w.parked[0];
    let h = human(&mut w);
    let (s, _) = w.map.movements[we].path.project(pbox.c);
    let v = w.place_vehicle(AgentKind::Car, VehicleParams::CAR, we, s, 5.0, h);
    w.vehicles.iter_mut().find(|x| x.id == v).unwrap().k.pos = pbox.c;
    w.check_collisions();
    assert_eq!(w.collision.map(|c| (c.a, c.b)), Some((v, pid)));
}

#[test]
fn a_view_skipping_known_road_users_is_the_full_view_without_them() {
    // Busy scenes (traffic, walkers, parked cars) on a map with buildings: for every vehicle
    // as observer, skipping a set of ids gives exactly the full view minus those ids, in the
    // same order. The episode loop relies on it for BEV controllers (`episode::run`).
    let map = map::load("cross4").unwrap();
    let cfg = SimConfig::default();
    let mut compared = 0;
    for seed in [3u64, 11] {
        let mut w = world(map.clone());
        w.load_schedule(hil_sim::scenario::generate(&map, &cfg, 3, seed));
        let (mut full, mut part) = (Vec::new(), Vec::new());
        for step in 0..400 {
            w.step(&[[0.5, 0.0]; 3]);
            if step % 20 != 0 {
                continue;
            }
            for v in &w.vehicles {
                sensors::onboard_view(&w, v.id, &mut full);
                let skip = |id: u32| id % 3 == (step / 20) as u32 % 3;
                sensors::onboard_view_skipping(&w, v.id, skip, &mut part);
                let expect: Vec<_> = full.iter().filter(|o| !skip(o.id)).copied().collect();
                assert_eq!(part, expect, "seed {seed} step {step} observer {}", v.id);
                compared += full.len();
            }
        }
    }
    assert!(
        compared > 200,
        "only {compared} perceived road users compared"
    );
}
