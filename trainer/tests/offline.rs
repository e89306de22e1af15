//! The offline stage on a synthetic recording: the exported actor runs in the runtime with the
//! trainer's outputs (train/serve parity), a seed fixes the trained bytes, and one or two threads
//! give the same bytes.

use std::sync::OnceLock;

use hil_sim::dataset::{write_recording, DatasetMeta};
use hil_sim::reward::RewardWeights;
use runtime::obs::Observation;
use runtime::policy::{Action, Policy};
use trainer::cql::CqlConfig;
use trainer::offline::{self, OfflineData};
use weights::Role;

mod common;

fn data() -> &'static (OfflineData, runtime::geometry::RouteMap) {
    static DATA: OnceLock<(OfflineData, runtime::geometry::RouteMap)> = OnceLock::new();
    DATA.get_or_init(|| {
        let map = hil_sim::map::load("cross4").unwrap();
        let routes = map.route_map().unwrap();
        let dir = common::scratch("offline-data");
        for (id, seed) in [(1, 21), (2, 22)] {
            let (rec, _) = common::simulate(360.0, seed);
            write_recording(&dir, id, &rec, &DatasetMeta::default()).unwrap();
        }
        let d = offline::load(
            &dir,
            &routes,
            map.id,
            map.centre,
            &RewardWeights::default(),
            &offline::DataConfig {
                val_fraction: 0.5,
                ..Default::default()
            },
            1,
        )
        .unwrap();
        (d, routes)
    })
}

fn small(steps: usize, threads: usize) -> CqlConfig {
    CqlConfig {
        batch: 64,
        hidden: vec![64, 64],
        steps,
        log_every: 10,
        bc_warmup: steps / 2,
        bc_pretrain: 5,
        // The critics too (the default, 0, skips them), so that their code stays tested.
        q_weight: 1.0,
        threads,
        ..CqlConfig::default()
    }
}

#[test]
fn recordings_split_whole_and_every_role_has_transitions() {
    let (d, _) = data();
    assert_eq!(d.split, "recordings");
    assert_eq!(d.recordings.len(), 2);
    for role in Role::ALL {
        let (t, v) = (&d.train[role as usize], &d.val[role as usize]);
        assert!(
            t.len() > 200 && v.len() > 200,
            "{role}: {} / {}",
            t.len(),
            v.len()
        );
        assert_eq!(t.obs.len(), t.len() * runtime::obs::OBS_DIM);
        assert!(t.act.iter().all(|a| (-1.0..=1.0).contains(a)));
        // Each scene ends with exactly one done flag.
        assert!(t.done.iter().filter(|&&x| x == 1.0).count() > 5);
    }
    // Held-out scenes all come from the second recording.
    assert!(d.val_scenes.iter().all(|(r, _)| *r == 1));
    assert!(!d.val_scenes.is_empty());
}

/// The paper's parity requirement: the runtime's forward pass of the exported file equals the
/// trainer's on 10,000 observations from the dataset.
#[test]
fn exported_actor_runs_in_the_runtime_with_the_trainers_outputs() {
    let (d, _) = data();
    let cfg = CqlConfig {
        steps: 30,
        bc_warmup: 10,
        ..CqlConfig::default()
    };
    let (learner, log) = offline::train_role(Role::Straight, d, &cfg, 5, |_, _, _| {});
    assert_eq!(log.last().unwrap().step, 30);
    let file = offline::export(&learner.actor, Role::Straight, &cfg.hidden);
    let bytes = file.to_bytes().unwrap();
    let parsed = runtime::policy::parse_weights(&bytes).unwrap();
    let mut policy = Policy::new(&parsed).unwrap();
    let mut obs: Vec<Observation> = Vec::new();
    'fill: for set in [&d.train, &d.val] {
        for role in set.iter() {
            for i in 0..role.len() {
                obs.push(role.observation(i));
                if obs.len() == 10_000 {
                    break 'fill;
                }
            }
        }
    }
    assert_eq!(obs.len(), 10_000, "the dataset has 10,000 observations");
    let want = offline::actor_actions(&learner.actor, &obs);
    let mut worst = 0.0f32;
    for chunk in obs.chunks(8).zip(want.chunks(8)) {
        let mut got = [Action::default(); 8];
        policy.forward(chunk.0, &mut got[..chunk.0.len()]).unwrap();
        for (g, w) in got.iter().zip(chunk.1) {
            worst = worst
                .max((g.accel - w[0]).abs())
                .max((g.steer_rate - w[1]).abs());
        }
    }
    eprintln!("max |runtime − trainer| over 10,000 observations: {worst:e}");
    assert!(worst <= 1e-5, "max difference {worst}");
}

#[test]
fn a_seed_fixes_the_trained_bytes_and_threads_do_not_change_them() {
    let (d, _) = data();
    let run = |seed: u64, threads: usize| {
        let (l, log) = offline::train_role(Role::Left, d, &small(20, threads), seed, |_, _, _| {});
        let bytes = offline::export(&l.actor, Role::Left, &[64, 64])
            .to_bytes()
            .unwrap();
        let csv: Vec<String> = log.iter().map(|r| r.csv()).collect();
        (bytes, csv)
    };
    let a = run(9, 1);
    assert_eq!(a, run(9, 1), "same seed, same bytes");
    assert_eq!(a, run(9, 2), "two threads, same bytes");
    assert_ne!(a.0, run(10, 1).0, "another seed, other weights");
}

#[test]
fn the_averaged_actor_trails_the_actor_and_is_the_one_exported() {
    let (d, _) = data();
    let run = |actor_average: f64| {
        let cfg = CqlConfig {
            actor_average,
            ..small(20, 1)
        };
        offline::train_role(Role::Left, d, &cfg, 9, |_, _, _| {}).0
    };
    let (off, one, some) = (run(0.0), run(1.0), run(0.05));
    assert!(off.averaged.is_none());
    assert!(std::ptr::eq(off.exported(), &off.actor));
    // Averaging does not feed back: the actor trains the same with and without it.
    assert_eq!(off.actor.params.data, some.actor.params.data);
    // Rate 1: the average is the actor after every step.
    assert_eq!(one.exported().params.data, one.actor.params.data);
    // A small rate: between the first weights and the trained ones.
    let first = trainer::cql::Cql::new(
        small(20, 1),
        runtime::obs::OBS_DIM,
        offline::role_seed(9, Role::Left),
    );
    let dist = |a: &[f32], b: &[f32]| -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| f64::from(x - y).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let avg = &some.exported().params.data;
    let (to_first, to_last) = (
        dist(avg, &first.actor.params.data),
        dist(avg, &some.actor.params.data),
    );
    let span = dist(&first.actor.params.data, &some.actor.params.data);
    assert!(to_first > 0.0 && to_last > 0.0, "{to_first} {to_last}");
    assert!(
        to_first < span && to_last < span,
        "{to_first} {to_last} {span}"
    );
}

#[test]
fn cloning_before_cql_brings_the_actor_closer_to_the_data() {
    let (d, _) = data();
    let val_mse = |bc_pretrain: usize| {
        // The actor itself: an average over 300 steps at the default rate would still be
        // mostly the first weights (averaging has its own test above).
        let cfg = CqlConfig {
            steps: 1,
            bc_pretrain,
            actor_average: 0.0,
            ..small(1, 1)
        };
        let (_, log) = offline::train_role(Role::Straight, d, &cfg, 3, |_, _, _| {});
        log.last().unwrap().val_action_mse
    };
    let (none, some) = (val_mse(0), val_mse(300));
    assert!(
        some < 0.5 * none,
        "validation action MSE {none} without cloning steps, {some} after 300"
    );
}

#[test]
fn a_zero_q_weight_clones_alone_and_leaves_the_critics_untrained() {
    let (d, _) = data();
    let run = |q_weight: f64, steps: usize, bc_pretrain: usize| {
        let cfg = CqlConfig {
            q_weight,
            steps,
            bc_pretrain,
            lambda_bc: 1.0,
            actor_average: 0.0,
            ..small(steps, 1)
        };
        offline::train_role(Role::Right, d, &cfg, 4, |_, _, _| {}).0
    };
    let first = trainer::cql::Cql::new(
        small(1, 1),
        runtime::obs::OBS_DIM,
        offline::role_seed(4, Role::Right),
    );
    // 20 steps at q_weight 0 are 20 cloning steps: as 19 of them before one step.
    let zero = run(0.0, 20, 0);
    assert_eq!(zero.actor.params.data, run(0.0, 1, 19).actor.params.data);
    assert_ne!(zero.actor.params.data, first.actor.params.data);
    for (c, f) in zero.critics.iter().zip(&first.critics) {
        assert_eq!(c.params.data, f.params.data, "critics untouched");
    }
    // Nothing would learn without the cloning term.
    let none = CqlConfig {
        q_weight: 0.0,
        lambda_bc: 0.0,
        ..small(1, 1)
    };
    assert!(none
        .validate()
        .unwrap_err()
        .to_string()
        .contains("lambda_bc"));
    // The Q term moves the actor, differently for another weight.
    let (one, two) = (run(1.0, 20, 0), run(2.0, 20, 0));
    assert_ne!(one.actor.params.data, zero.actor.params.data);
    assert_ne!(one.actor.params.data, two.actor.params.data);
}
