//! What the recorded drivers do on a free road, next to what a policy does on the same
//! observations: for each role's training transitions, grouped by ego speed, those far from the
//! junction (`dist_to_junction` > 20 m) with no vehicle ahead in the ego lane within 40 m.
//!
//! `cargo run --release -p trainer --example data_stats -- DATA_DIR WEIGHTS_DIR`

use hil_sim::reward::RewardWeights;
use runtime::obs::Observation;
use runtime::policy::Action;
use trainer::offline::{self, DataConfig};
use weights::Role;

fn free_road(o: &Observation) -> bool {
    let v = &o.values;
    if v[8] * 50.0 < 20.0 {
        return false;
    }
    (0..8).all(|k| {
        let s = &v[12 + 10 * k..22 + 10 * k];
        !(s[0] > 0.5 && s[1] * 50.0 > 0.0 && s[1] * 50.0 < 40.0 && (s[2] * 50.0).abs() < 2.5)
    })
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let map = hil_sim::map::load("cross4").expect("cross4");
    let routes = map.route_map().expect("routes");
    let data = offline::load(
        args[1].as_ref(),
        &routes,
        map.id,
        map.centre,
        &RewardWeights::default(),
        &DataConfig::default(),
        1,
    )
    .expect("data");
    let mut policies = runtime::policy::load_dir(args[2].as_ref()).expect("weights");
    for role in Role::ALL {
        let d = &data.train[role as usize];
        // speed bins of 2 m/s: (count, sum data accel, data accel < 0, sum policy accel)
        let mut bins = [(0usize, 0.0f64, 0usize, 0.0f64); 8];
        for i in 0..d.len() {
            let o = d.observation(i);
            if !free_road(&o) {
                continue;
            }
            let speed = f64::from(o.values[0]) * 15.0;
            let b = ((speed / 2.0) as usize).min(7);
            let a = (f64::from(d.act[2 * i]) + 1.0) / 2.0 * 9.0 - 6.0;
            let mut out = [Action::default()];
            policies[role as usize]
                .forward(std::slice::from_ref(&o), &mut out)
                .expect("forward");
            bins[b].0 += 1;
            bins[b].1 += a;
            bins[b].2 += usize::from(a < 0.0);
            bins[b].3 += f64::from(out[0].accel);
        }
        println!("{role:?}: free road, > 20 m out; speed bin: n, data mean accel, data share < 0, policy mean accel");
        for (k, (n, sa, neg, sp)) in bins.iter().enumerate() {
            if *n > 0 {
                let n_ = *n as f64;
                println!(
                    "  {:>2}-{:<2} m/s  {:>6}  {:+.2}  {:.2}  {:+.2}",
                    2 * k,
                    2 * k + 2,
                    n,
                    sa / n_,
                    *neg as f64 / n_,
                    sp / n_
                );
            }
        }
    }
}
