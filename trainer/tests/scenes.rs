//! Scenes from a synthetic recording: every vehicle that drove through becomes one, the recorded
//! driver's drive is scored as getting through, and replaying its own estimated actions on the
//! bicycle model reproduces that drive (so estimation, replay and scoring agree).

use hil_sim::dataset::{write_recording, DatasetMeta};
use hil_sim::reward::RewardWeights;
use trainer::scenes::{self, ReplayOutcome};
use trainer::{frames, ind};

mod common;

/// A simulated recording of `secs` s (seed `seed`) written and read back as inD recording `id`
/// in scratch directory `name`, and its scenes.
struct Recorded {
    /// Role and route of every simulated vehicle, by track id.
    truth: std::collections::HashMap<u32, (weights::Role, u8, u8)>,
    routes: runtime::geometry::RouteMap,
    frames: Vec<runtime::wire::BevFrame>,
    speed_limit: f64,
    scenes: Vec<scenes::Scene>,
    skipped: scenes::Skipped,
}

fn recorded(secs: f64, seed: u64, name: &str, id: u32) -> Recorded {
    let (rec, truth) = common::simulate(secs, seed);
    let map = hil_sim::map::load("cross4").unwrap();
    let routes = map.route_map().unwrap();
    let dir = common::scratch(name);
    write_recording(&dir, id, &rec, &DatasetMeta::default()).unwrap();
    let r = ind::read_recording(&dir, id).unwrap();
    let frames = frames::bev_frames(&r, 0.1, map.id, [0.0, 0.0]);
    // The offline stage's own observation model (the deployed self-report and BEV).
    let model = trainer::offline::DataConfig::default().obs_model([0.0, 0.0], seed);
    let (scenes, skipped) = scenes::scenes_of(&r, &frames, &routes, 0.1, &model);
    Recorded {
        truth,
        routes,
        frames,
        speed_limit: r.meta.speed_limit,
        scenes,
        skipped,
    }
}

/// Scene `s` driven open loop by its own estimated actions, in order (then coasting), on the
/// bicycle model, scored with the default reward weights.
fn replay_own_actions(
    s: &scenes::Scene,
    frames: &[runtime::wire::BevFrame],
    routes: &runtime::geometry::RouteMap,
    speed_limit: f64,
) -> scenes::ReplayResult {
    let mut k = 0;
    scenes::replay(
        s,
        frames,
        routes,
        &RewardWeights::default(),
        speed_limit,
        0.1,
        |_| {
            let a = s.actions.get(k).copied().unwrap_or([0.0, 0.0]);
            k += 1;
            a
        },
    )
}

#[test]
fn recorded_drives_are_scenes_and_replaying_their_actions_reproduces_them() {
    let Recorded {
        truth,
        routes,
        frames: fs,
        speed_limit,
        scenes: list,
        skipped,
    } = recorded(240.0, 12, "scenes", 3);
    eprintln!("{} scenes, skipped {skipped:?}", list.len());
    assert!(list.len() >= 25, "{} scenes", list.len());
    assert!(
        skipped.no_route + skipped.no_observation <= 2,
        "{skipped:?}"
    );
    let w = RewardWeights::default();
    let (mut through, mut close, mut reproduced) = (0, 0, 0);
    for s in &list {
        let &(role, entry, exit) = truth.get(&s.track_id).expect("a simulated vehicle");
        assert_eq!(
            (s.role, s.route),
            (role, (entry, exit)),
            "track {}",
            s.track_id
        );
        assert_eq!(s.states.len(), s.actions.len() + 1);
        let (human, rewards) = scenes::human_drive(s, &fs, &routes, &w, speed_limit, 0.1);
        assert_eq!(rewards.len(), human.steps);
        assert!((rewards.iter().sum::<f64>() - human.ret).abs() < 1e-9);
        through += usize::from(human.outcome == ReplayOutcome::Through);
        // Open loop: the estimated actions, in order, through the bicycle model.
        let replayed = replay_own_actions(s, &fs, &routes, speed_limit);
        if replayed.outcome == ReplayOutcome::Through {
            reproduced += 1;
            let rel = (replayed.ret - human.ret).abs() / human.ret.abs().max(1.0);
            close += usize::from(rel < 0.1 && replayed.steps.abs_diff(human.steps) <= 3);
        }
    }
    eprintln!(
        "{through} of {} recorded drives through; {reproduced} reproduced open loop, {close} \
         within 10 % of the recorded return",
        list.len()
    );
    assert_eq!(
        through,
        list.len(),
        "every recorded drive scores as through"
    );
    assert!(reproduced * 10 >= list.len() * 9, "{reproduced} reproduced");
    assert!(close * 10 >= list.len() * 8, "{close} close");
}

/// A perturbed copy starts displaced and turned (or slower) as asked, is back on the recorded
/// path (and speed) after the blend distance (time), and its own estimated actions, replayed
/// open loop, drive it back too.
#[test]
fn perturbed_copies_start_off_the_path_and_rejoin_it() {
    let Recorded {
        routes,
        frames: fs,
        speed_limit,
        scenes: list,
        ..
    } = recorded(180.0, 13, "perturbed", 5);
    let mut checked = 0;
    let mut slowed = 0;
    for s in &list {
        let path =
            runtime::geometry::JunctionGeometry::route(&routes, s.route.0, s.route.1).unwrap();
        let lateral = |p: [f64; 2]| f64::from(path.project([p[0] as f32, p[1] as f32]).lateral);
        let how = scenes::Perturbation {
            lateral_m: 0.8,
            heading_rad: -0.1,
            along_m: 0.0,
            blend_m: 20.0,
            blend_s: 3.0,
            speed_mps: 0.0,
            speed_blend_s: 6.0,
        };
        let Some(p) = scenes::perturbed(s, 5, &how, 0.1) else {
            continue;
        };
        checked += 1;
        assert_eq!(p.first, s.first + 5);
        assert_eq!(p.states.len(), s.states.len() - 5);
        let d = lateral(p.states[0].pos) - lateral(s.states[5].pos);
        assert!((d - 0.8).abs() < 0.05, "starts 0.8 m to the left: {d}");
        let dh = hil_sim::geom::wrap(p.states[0].heading - s.states[5].heading);
        assert!((dh + 0.1).abs() < 1e-9, "turned by -0.1 rad: {dh}");
        let back = p.states.last().unwrap();
        let orig = s.states.last().unwrap();
        assert!(
            (back.pos[0] - orig.pos[0]).hypot(back.pos[1] - orig.pos[1]) < 1e-9,
            "on the recorded path at the end"
        );
        // Slower by 3 m/s at the start, back on the recorded speed profile and position after
        // 6 s, and its accelerations make up the difference.
        let slow = scenes::Perturbation {
            lateral_m: 0.0,
            heading_rad: 0.0,
            speed_mps: -3.0,
            ..how
        };
        if s.states[5].speed > 4.0 && s.states.len() > 80 {
            let q = scenes::perturbed(s, 5, &slow, 0.1).unwrap();
            let v0 = q.states[0].speed - s.states[5].speed;
            assert!((v0 + 3.0).abs() < 0.2, "starts 3 m/s slower: {v0:+.2}");
            let (a, b) = (&q.states[60], &s.states[65]);
            assert!((a.pos[0] - b.pos[0]).hypot(a.pos[1] - b.pos[1]) < 1e-9);
            assert!(
                (a.speed - b.speed).abs() < 0.2,
                "{} vs {}",
                a.speed,
                b.speed
            );
            let gained: f64 = (0..60)
                .map(|k| (q.actions[k][0] - s.actions[5 + k][0]) * 0.1)
                .sum();
            assert!(
                (gained - 3.0).abs() < 0.3,
                "accelerates 3 m/s more: {gained:.2}"
            );
            slowed += 1;
        }
        let replayed = replay_own_actions(&p, &fs, &routes, speed_limit);
        assert_ne!(
            replayed.outcome,
            scenes::ReplayOutcome::OffRoad,
            "track {}",
            s.track_id
        );
    }
    assert!(checked >= 15, "{checked} copies checked");
    assert!(slowed >= 10, "{slowed} slowed copies checked");
}

/// A restart copy stands still at its first step where the recorded driver was moving, sets off
/// at once without exceeding the action limits (so its estimated accelerations are what it
/// does), follows the recorded drive `ramp / 2` s late and never faster than the driver there,
/// and its own actions, replayed open loop, keep it on the road.
#[test]
fn restart_copies_set_off_from_a_stop_and_follow_the_recording() {
    let Recorded {
        routes,
        frames: fs,
        speed_limit,
        scenes: list,
        ..
    } = recorded(240.0, 12, "restart", 6);
    let mut checked = 0;
    for s in list.iter().filter(|s| s.states.len() > 150) {
        let Some(k0) = (0..s.states.len() - 120)
            .find(|&k| s.states[k].speed >= 5.0 && s.states[k].steer.abs() < 0.05)
        else {
            continue;
        };
        let v = s.states[k0].speed;
        let q = scenes::restart(s, k0, 0.1).unwrap();
        assert_eq!(q.first, s.first + k0);
        let lag_steps = ((v / scenes::RESTART_ACCEL_MPS2).max(2.0) / 0.2).ceil() as usize;
        assert_eq!(q.states.len(), s.states.len() - k0 + lag_steps);
        let (end, rec_end) = (q.states.last().unwrap(), s.states.last().unwrap());
        assert!((end.pos[0] - rec_end.pos[0]).hypot(end.pos[1] - rec_end.pos[1]) < 1e-9);
        assert!(
            // The speed of a step is its mean over the step: half of one step's acceleration.
            q.states[0].speed < scenes::RESTART_ACCEL_MPS2 * 0.1,
            "starts standing: {}",
            q.states[0].speed
        );
        assert!(
            q.states[10].speed > 1.0,
            "sets off within 1 s: {}",
            q.states[10].speed
        );
        // While it sets off, the estimated accelerations reproduce its speeds: none was clipped.
        let ramp = (v / scenes::RESTART_ACCEL_MPS2).max(2.0);
        let after = (ramp / 0.1).ceil() as usize + 1;
        for k in 0..after {
            let dv = q.states[k + 1].speed - q.states[k].speed;
            assert!(
                (q.actions[k][0] * 0.1 - dv).abs() < 1e-9,
                "step {k}: {dv} in 0.1 s, estimated {}",
                q.actions[k][0]
            );
        }
        // After the ramp, the recorded drive ramp / 2 s later, at the same place and speed.
        let lag = ramp / 2.0 / 0.1;
        for k in after..after + 20 {
            let t = k as f64 - lag;
            let (i, u) = (t.floor() as usize, t.fract());
            let (a, b) = (&s.states[k0 + i], &s.states[k0 + i + 1]);
            let want = [
                a.pos[0] + (b.pos[0] - a.pos[0]) * u,
                a.pos[1] + (b.pos[1] - a.pos[1]) * u,
            ];
            let got = q.states[k].pos;
            assert!(
                (got[0] - want[0]).hypot(got[1] - want[1]) < 0.05,
                "step {k}"
            );
        }
        let replayed = replay_own_actions(&q, &fs, &routes, speed_limit);
        assert_ne!(
            replayed.outcome,
            scenes::ReplayOutcome::OffRoad,
            "track {}",
            s.track_id
        );
        checked += 1;
    }
    assert!(checked >= 10, "{checked} restart copies checked");
    // Too little of the scene left, or a driver standing there: no copy.
    let s = &list[0];
    assert!(scenes::restart(s, s.states.len() - 5, 0.1).is_none());
}
