//! Speed of the offline stage: one CQL + BC gradient step (both critics, the actor, the
//! targets) on a batch of 256 transitions with the default configuration ([256, 256] networks,
//! 2 uniform + 2 policy actions in the conservative term … as `CqlConfig::default()` says), on
//! one thread and with the two critics on two threads. The step's cost does not depend on the
//! values, so the batch is random observations in the runtime's layout.
//!
//! Gradient steps per second = 1 / the median time per iteration.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use ndarray::{Array1, Array2};
use runtime::obs::OBS_DIM;
use runtime::rng::Rng;
use trainer::cql::{Batch, Cql, CqlConfig};

fn batch(n: usize, rng: &mut Rng) -> Batch {
    let mut r = |lo: f64, hi: f64| rng.range(lo, hi) as f32;
    Batch {
        obs: Array2::from_shape_fn((n, OBS_DIM), |_| r(-1.0, 1.0)),
        act: Array2::from_shape_fn((n, 2), |_| r(-0.5, 0.5)),
        rew: Array1::from_shape_fn(n, |_| r(-0.1, 0.2)),
        next: Array2::from_shape_fn((n, OBS_DIM), |_| r(-1.0, 1.0)),
        done: Array1::from_shape_fn(n, |i| if i % 100 == 0 { 1.0 } else { 0.0 }),
    }
}

fn step(c: &mut Criterion) {
    let mut g = c.benchmark_group("cql_step");
    g.sample_size(20);
    for threads in [1, 2] {
        let cfg = CqlConfig {
            threads,
            bc_warmup: 0,
            // The Q term on: the offline stage's default (cloning alone) skips the critics.
            q_weight: 1.0,
            ..CqlConfig::default()
        };
        let mut rng = Rng::new(3);
        let b = batch(cfg.batch, &mut rng);
        let mut learner = Cql::new(cfg, OBS_DIM, 1);
        g.bench_function(format!("batch256/threads{threads}"), |bench| {
            bench.iter(|| black_box(learner.update(black_box(&b))))
        });
    }
    g.finish();
}

criterion_group!(benches, step);
criterion_main!(benches);
