//! Scenes from a synthetic recording: every vehicle that drove through becomes one, the recorded
//! driver's drive is scored as getting through, and replaying its own estimated actions on the
//! bicycle model reproduces that drive (so estimation, replay and scoring agree).

use hil_sim::dataset::{write_recording, DatasetMeta};
use hil_sim::reward::RewardWeights;
use trainer::scenes::{self, ReplayOutcome};
use trainer::{frames, ind};

mod common;

#[test]
fn recorded_drives_are_scenes_and_replaying_their_actions_reproduces_them() {
    let (rec, truth) = common::simulate(240.0, 12);
    let map = hil_sim::map::load("cross4").unwrap();
    let routes = map.route_map().unwrap();
    let dir = common::scratch("scenes");
    write_recording(&dir, 3, &rec, &DatasetMeta::default()).unwrap();
    let r = ind::read_recording(&dir, 3).unwrap();
    let fs = frames::bev_frames(&r, 0.1, map.id, [0.0, 0.0]);
    let (list, skipped) = scenes::scenes_of(&r, &fs, &routes, 0.1);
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
        let (human, rewards) = scenes::human_drive(s, &fs, &routes, &w, r.meta.speed_limit, 0.1);
        assert_eq!(rewards.len(), human.steps);
        assert!((rewards.iter().sum::<f64>() - human.ret).abs() < 1e-9);
        through += usize::from(human.outcome == ReplayOutcome::Through);
        // Open loop: the estimated actions, in order, through the bicycle model.
        let mut k = 0;
        let replayed = scenes::replay(s, &fs, &routes, &w, r.meta.speed_limit, 0.1, |_| {
            let a = s.actions.get(k).copied().unwrap_or([0.0, 0.0]);
            k += 1;
            a
        });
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
    let (rec, _) = common::simulate(180.0, 13);
    let map = hil_sim::map::load("cross4").unwrap();
    let routes = map.route_map().unwrap();
    let dir = common::scratch("perturbed");
    write_recording(&dir, 5, &rec, &DatasetMeta::default()).unwrap();
    let r = ind::read_recording(&dir, 5).unwrap();
    let fs = frames::bev_frames(&r, 0.1, map.id, [0.0, 0.0]);
    let (list, _) = scenes::scenes_of(&r, &fs, &routes, 0.1);
    let w = RewardWeights::default();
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
        let mut k = 0;
        let replayed = scenes::replay(&p, &fs, &routes, &w, r.meta.speed_limit, 0.1, |_| {
            let a = p.actions.get(k).copied().unwrap_or([0.0, 0.0]);
            k += 1;
            a
        });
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
