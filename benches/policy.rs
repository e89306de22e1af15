//! Criterion benches of the RSU's decision core on this machine:
//!
//! - `forward/N`: the policy forward pass alone for a batch of N observations of one role
//!   (N = 1, 2, 3, 8), default architecture (trunk [256, 256], attention 64 wide, 4 heads).
//! - `tick/N`: one whole tick, `Controller::process` (validation, observations, the role policies,
//!   commands) for N CAVs on a synthetic busy frame of 40 road users, CAV roles in turn.
//!
//! Run: `cargo bench -p rsu-benches --bench policy`.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use runtime::controller::Controller;
use runtime::obs::{build, validate_frame, Observation};
use runtime::policy::{random_weights, Action, Architecture, Policy};
use runtime::synthetic;
use runtime::wire::{CommandFrame, MAX_CAVS};
use weights::Role;

fn forward(c: &mut Criterion) {
    let map = synthetic::cross_map();
    let file = random_weights(Role::Left, 1, &Architecture::default());
    let mut policy = Policy::new(&file).unwrap();
    // Real observations from busy frames.
    let mut obs = Vec::new();
    for seed in 0..16 {
        let f = synthetic::busy_frame(seed, 8, 40, &map);
        let valid = validate_frame(&f).unwrap();
        for cav in 0..8 {
            let mut o = Observation::ZERO;
            build(&valid, cav, &map, &mut o).unwrap();
            obs.push(o);
        }
    }
    let mut group = c.benchmark_group("forward");
    for n in [1usize, 2, 3, 8] {
        let mut actions = [Action::default(); MAX_CAVS];
        let mut i = 0;
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, &n| {
            b.iter(|| {
                i = (i + n) % (obs.len() - n);
                policy.forward(&obs[i..i + n], &mut actions).unwrap();
                actions[0]
            })
        });
    }
    group.finish();
}

fn tick(c: &mut Criterion) {
    let arch = Architecture::default();
    let mut group = c.benchmark_group("tick");
    for n in [1usize, 2, 3, 8] {
        let policies = Role::ALL.map(|r| Policy::new(&random_weights(r, 1, &arch)).unwrap());
        let map = synthetic::cross_map();
        let frames: Vec<_> = (0..64)
            .map(|s| synthetic::busy_frame(s, n, 40, &map))
            .collect();
        let mut rsu = Controller::new(map, policies).unwrap();
        let mut out = CommandFrame::EMPTY;
        let mut i = 0;
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| {
                i = (i + 1) % frames.len();
                rsu.process(&frames[i], &mut out)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, forward, tick);
criterion_main!(benches);
