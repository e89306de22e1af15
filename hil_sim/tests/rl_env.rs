//! The RL interface: observations from runtime::obs, rewards, dones, determinism; and
//! `hil-sim env-trace`, the reference the Python binding's parity test compares against: it
//! prints what `Env` computes in-process, bit for bit, the same bytes every run.

use std::process::Command;

use hil_sim::config::SimConfig;
use hil_sim::env::{trace_line, Env, ExpertSensing, VecEnv};
use hil_sim::episode::{Outcome, Setup};
use hil_sim::{map, vehicle};

/// A path-tracking test policy: pure pursuit, accelerate to 8 m/s; blind to everyone else.
fn tracker(env: &Env) -> Vec<[f32; 2]> {
    let w = env.world();
    (0..env.cavs())
        .map(|n| match w.cav_vehicle(n) {
            Some(v) => {
                let path = &w.map.movements[v.movement].path;
                let target = vehicle::pure_pursuit(
                    path,
                    v.s,
                    v.k.pos,
                    v.k.heading,
                    vehicle::lookahead(v.k.speed),
                    v.params.wheelbase,
                );
                let rate = vehicle::steer_rate_towards(v.k.steer, target, 0.25);
                let accel = if v.k.speed < 8.0 { 1.5 } else { 0.0 };
                [accel as f32, rate as f32]
            }
            None => [0.0, 0.0],
        })
        .collect()
}

fn run(seed: u64) -> (Vec<u8>, Option<Outcome>, f32) {
    let setup = Setup::new(map::load("cross4").unwrap(), SimConfig::default());
    let mut envs = VecEnv::new(&setup, 2, 2).unwrap();
    let mut bytes = Vec::new();
    let first = envs.reset(&[seed, seed + 1]);
    assert!(
        first.active.iter().any(|&a| a),
        "a CAV is on the map after reset"
    );
    let mut outcome = None;
    let mut total = 0.0;
    for _ in 0..2000 {
        let actions: Vec<[f32; 2]> = envs.envs().iter().flat_map(tracker).collect();
        let out = envs.step(&actions);
        for (o, &a) in out.obs.iter().zip(&out.active) {
            assert!(o.values.iter().all(|v| v.is_finite()));
            if !a {
                assert!(
                    o.values.iter().all(|&v| v == 0.0),
                    "inactive slots are zero"
                );
            }
            bytes.extend(o.values.iter().flat_map(|v| v.to_le_bytes()));
        }
        bytes.extend(out.rewards.iter().flat_map(|r| r.to_le_bytes()));
        total += out.rewards[0] + out.rewards[1];
        if out.dones[0] && outcome.is_none() {
            outcome = out.infos[0].outcome;
        }
        if out.dones.iter().all(|&d| d) {
            break;
        }
    }
    (bytes, outcome, total)
}

#[test]
fn same_seeds_same_observations_and_rewards() {
    let (a, oa, ra) = run(3);
    let (b, ob, rb) = run(3);
    assert_eq!(a, b);
    assert_eq!((oa, ra), (ob, rb));
    assert!(oa.is_some(), "the episode ended");
    let (c, _, _) = run(4);
    assert_ne!(a, c);
}

#[test]
fn observation_matches_the_cav_and_finishing_pays() {
    let setup = Setup::new(map::load("skew").unwrap(), SimConfig::default());
    let mut env = Env::new(&setup, 1).unwrap();
    let mut finished_reward = None;
    for seed in 0..20 {
        env.reset(seed);
        for _ in 0..2000 {
            let a = tracker(&env);
            let speed = env.world().cav_vehicle(0).map(|v| v.k.speed);
            let out = env.step(&a).clone();
            if out.active[0] {
                // o_core[0] is the speed / 15 (BEV velocity noise 0.2 m/s).
                let v = env.world().cav_vehicle(0).unwrap().k.speed;
                assert!(
                    (f64::from(out.obs[0].values[0]) * 15.0 - v).abs() < 1.5,
                    "{v}"
                );
                let _ = speed;
            }
            if out.info.cav[0].finished {
                finished_reward = Some(out.rewards[0]);
            }
            if out.done {
                break;
            }
        }
        if finished_reward.is_some() {
            break;
        }
    }
    let r = finished_reward.expect("some episode got its CAV through");
    assert!(
        r > SimConfig::default().reward.task as f32 * 0.5,
        "task bonus paid: {r}"
    );
}

#[test]
fn bad_sizes_are_refused() {
    let setup = Setup::new(map::load("cross4").unwrap(), SimConfig::default());
    assert!(Env::new(&setup, 0).is_err());
    assert!(Env::new(&setup, 9).is_err());
    assert!(VecEnv::new(&setup, 0, 1).is_err());
    // Missing and non-finite actions brake instead of panicking.
    let mut env = Env::new(&setup, 2).unwrap();
    env.reset(1);
    env.step(&[[f32::NAN, 0.0]]);
}

#[test]
fn a_timeout_is_charged_only_to_the_cavs_that_ran_out_of_time() {
    let mut cfg = SimConfig::default();
    cfg.scenario.timeout_s = 15.0;
    let setup = Setup::new(map::load("cross4").unwrap(), cfg.clone());
    let mut env = Env::new(&setup, 3).unwrap();
    let mut mixed = 0;
    for seed in 1..=20 {
        env.reset(seed);
        let mut last = None;
        // Every CAV stands still: the first to have spent 15 s on the map times out.
        for _ in 0..2000 {
            let out = env.step(&[[-6.0, 0.0]; 3]).clone();
            if out.done {
                last = Some(out);
                break;
            }
        }
        let out = last.expect("the episode ends");
        if out.info.outcome != Some(Outcome::Timeout) {
            continue;
        }
        let w = env.world();
        let charged: Vec<bool> = (0..3).map(|n| out.info.cav[n].timed_out).collect();
        for (n, &c) in charged.iter().enumerate() {
            let own = w.cavs[n]
                .spawned_at
                .is_some_and(|s| w.t - s > cfg.scenario.timeout_s);
            assert_eq!(
                c,
                own && w.cavs[n].exited_at.is_none(),
                "seed {seed} CAV {n}"
            );
            let penalised = f64::from(out.rewards[n]) <= -cfg.reward.penalty;
            assert_eq!(
                penalised, c,
                "seed {seed} CAV {n}: reward {}",
                out.rewards[n]
            );
        }
        if charged.iter().any(|&c| c) && !charged.iter().all(|&c| c) {
            mixed += 1;
        }
    }
    assert!(
        mixed > 0,
        "some timeout found one CAV out of time and another not"
    );
}

/// Actions travel the deployed V2I channel: at the default 50 ms downlink an action takes effect
/// one step later, with no latency at once, and a CAV that hears nothing for longer than the
/// watchdog time brakes.
#[test]
fn actions_reach_the_cav_over_the_v2i_channel() {
    let accel_after = |cfg: SimConfig, actions: &[[f32; 2]]| -> Vec<f64> {
        let setup = Setup::new(map::load("cross4").unwrap(), cfg);
        let mut env = Env::new(&setup, 1).unwrap();
        assert!(
            env.reset(3).active[0],
            "the CAV is in the frame after reset"
        );
        actions
            .iter()
            .map(|a| {
                env.step(std::slice::from_ref(a));
                env.world().cav_vehicle(0).unwrap().k.accel
            })
            .collect()
    };
    let a = [[2.0f32, 0.0], [1.0, 0.0], [0.5, 0.0]];
    let mut lossless = SimConfig::default();
    lossless.v2i.loss = 0.0;
    let delayed = accel_after(lossless.clone(), &a);
    let close = |a: &[f64], b: &[f64]| {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9)
    };
    assert!(
        close(&delayed, &[0.0, 2.0, 1.0]),
        "one step late, nothing before the first: {delayed:?}"
    );
    let mut now = SimConfig::default();
    now.v2i.uplink_latency_ms = 0.0;
    now.v2i.downlink_latency_ms = 0.0;
    now.v2i.loss = 0.0;
    let at_once = accel_after(now, &a);
    assert!(
        close(&at_once, &[2.0, 1.0, 0.5]),
        "no latency, at once: {at_once:?}"
    );
    // One command, then silence: held for the watchdog's 0.5 s, then its 4 m/s² stop.
    let mut quiet = vec![[1.0f32, 0.0]];
    quiet.extend([[f32::NAN, 0.0]; 7]);
    let held = accel_after(lossless, &quiet);
    assert!(close(&held[1..6], &[1.0; 5]), "{held:?}");
    assert!(close(&held[7..], &[-4.0]), "{held:?}");
}

#[test]
fn reset_returns_an_active_cav_or_an_episode_that_is_over() {
    // A jammed junction: dense traffic of drivers who do not yield, and a long warm-up, so that
    // background collisions and blocked spawns happen before the CAVs reach the RSU's frame.
    let cfg = SimConfig::from_json(
        r#"{"traffic": {"warmup_s": 200.0, "major_rate_vph": 900, "minor_rate_vph": 600,
                        "non_yield_fraction": 1.0}}"#,
    )
    .unwrap();
    let setup = Setup::new(map::load("cross4").unwrap(), cfg);
    let mut env = Env::new(&setup, 1).unwrap();
    let mut over = 0;
    for seed in 1..=12 {
        let first = env.reset(seed).clone();
        assert!(
            first.done || first.active.iter().any(|&a| a),
            "seed {seed}: neither over nor a CAV in the frame"
        );
        if first.done {
            over += 1;
            assert!(first.info.outcome.is_some(), "seed {seed}");
            // Stepping an episode that is over changes nothing.
            assert_eq!(env.step(&[[1.0, 0.0]]), &first);
        }
    }
    assert!(
        over > 0,
        "the jammed scene ends some episode before it starts"
    );
    // With the default scene, a background collision in the warm-up ends an episode as its
    // first CAV appears (cross4, 3 CAVs, seed 2913): over, with a CAV in the frame.
    let setup = Setup::new(map::load("cross4").unwrap(), SimConfig::default());
    let mut env = Env::new(&setup, 3).unwrap();
    let first = env.reset(2913);
    assert!(first.done && first.active.iter().any(|&a| a));
    assert_eq!(first.info.outcome, Some(Outcome::Collision));
}

#[test]
fn an_env_episode_plays_the_runners_scenario_of_the_same_seed() {
    // Episode `seed` of the RL interface and of `hil-sim episodes --seed seed` share their
    // schedule (traffic, pedestrians, parked cars, each CAV's route and spawn time): the CAVs'
    // routes agree, and so does the first one's spawn time, before any CAV can have changed the
    // traffic. (The BEV's noise draws differ: the runner draws a frame every step, the
    // environment from the first CAV's appearance on.)
    let setup = Setup::new(map::load("cross4").unwrap(), SimConfig::default());
    let mut env = Env::new(&setup, 3).unwrap();
    for seed in 1..=10 {
        env.reset(seed);
        let mut rule = hil_sim::controllers::by_name("rule").unwrap();
        let mut runner = None;
        hil_sim::episode::run_inspect(&setup, rule.as_mut(), 3, seed, false, |w| {
            runner = Some(w.cavs.clone());
        });
        let runner = runner.unwrap();
        let mine = &env.world().cavs;
        assert_eq!(
            mine.iter().map(|c| c.movement).collect::<Vec<_>>(),
            runner.iter().map(|c| c.movement).collect::<Vec<_>>(),
            "seed {seed}"
        );
        let first = |cs: &[hil_sim::world::CavStatus]| {
            cs.iter()
                .filter_map(|c| c.spawned_at)
                .fold(f64::INFINITY, f64::min)
        };
        assert_eq!(first(mine), first(&runner), "seed {seed}");
    }
}

#[test]
fn without_the_time_limit_penalty_a_timeout_pays_exactly_the_penalty_less() {
    let cfg = SimConfig::from_json(r#"{"scenario": {"timeout_s": 15.0}}"#).unwrap();
    let penalty = cfg.reward.penalty;
    let setup = Setup::new(map::load("cross4").unwrap(), cfg);
    let last = |charged: bool| {
        let mut env = Env::new(&setup, 1).unwrap();
        env.set_time_limit_penalty(charged);
        env.reset(4);
        loop {
            let s = env.step_until_observed(&[[-6.0, 0.0]]).clone();
            if s.done {
                return s;
            }
        }
    };
    let (with, without) = (last(true), last(false));
    assert_eq!(with.info.outcome, Some(Outcome::Timeout));
    assert!(with.info.cav[0].timed_out && without.info.cav[0].timed_out);
    assert_eq!(with.obs, without.obs, "only the reward differs");
    let diff = f64::from(without.rewards[0] - with.rewards[0]);
    assert!(
        penalty > 0.0 && (diff - penalty).abs() < 1e-4 * penalty.max(1.0),
        "{diff} vs {penalty}"
    );
}

#[test]
fn step_until_observed_clips_actions_to_the_deployed_limits() {
    let setup = Setup::new(map::load("cross4").unwrap(), SimConfig::default());
    let run = |a: [f32; 2]| {
        let mut env = Env::new(&setup, 1).unwrap();
        env.reset(3);
        (0..6)
            .map(|_| env.step_until_observed(&[a]).obs[0])
            .collect::<Vec<_>>()
    };
    // −7.5 m/s² is within the plant's braking (−8) but outside the box (−6): clipped, it acts
    // as −6; −5.9 acts otherwise, so the comparison can tell.
    assert_eq!(run([-7.5, -0.9]), run([-6.0, -0.6]));
    assert_ne!(run([-5.9, -0.6]), run([-6.0, -0.6]));
}

/// Plays `seed` in-process: the actions taken and every step's trace line.
fn play_traced(cavs: usize, seed: u64) -> (Vec<Vec<[f32; 2]>>, Vec<serde_json::Value>) {
    let setup = Setup::new(map::load("cross4").unwrap(), SimConfig::default());
    let mut env = Env::new(&setup, cavs).unwrap();
    let mut lines = vec![trace_line(env.reset(seed))];
    let mut actions = Vec::new();
    while !env.last().done {
        let a = tracker(&env);
        let step = env.step_until_observed(&a);
        assert!(
            step.done || step.active.iter().any(|&x| x),
            "a step without an active CAV before the end"
        );
        lines.push(trace_line(step));
        actions.push(a);
    }
    (actions, lines)
}

fn cli_trace(cavs: usize, seed: u64, actions: &str, dir: &std::path::Path) -> std::process::Output {
    let file = dir.join(format!("actions-{cavs}-{seed}.json"));
    std::fs::write(&file, actions).unwrap();
    Command::new(env!("CARGO_BIN_EXE_hil-sim"))
        .args([
            "env-trace",
            "--cavs",
            &cavs.to_string(),
            "--seed",
            &seed.to_string(),
        ])
        .arg("--actions")
        .arg(&file)
        .output()
        .expect("hil-sim runs")
}

#[test]
fn env_trace_prints_what_env_computes_bit_for_bit_and_the_same_bytes_every_run() {
    let dir = std::env::temp_dir().join(format!("hil-sim-env-trace-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut outcomes = Vec::new();
    for (cavs, seed) in [(1, 5), (3, 12)] {
        let (actions, lines) = play_traced(cavs, seed);
        // f32 → f64 is exact, and serde_json prints an f64 that reads back as the same f64.
        let text = serde_json::to_string(
            &actions
                .iter()
                .map(|s| {
                    s.iter()
                        .map(|p| [f64::from(p[0]), f64::from(p[1])])
                        .collect()
                })
                .collect::<Vec<Vec<[f64; 2]>>>(),
        )
        .unwrap();
        let out = cli_trace(cavs, seed, &text, &dir);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        // Compared as text: parsing would round `t` (serde_json's default float reader).
        let printed = String::from_utf8(out.stdout.clone()).unwrap();
        let printed: Vec<&str> = printed.lines().collect();
        assert_eq!(printed.len(), lines.len());
        for (k, (p, l)) in printed.iter().zip(&lines).enumerate() {
            assert_eq!(*p, l.to_string(), "step {k} of seed {seed}");
        }
        let again = cli_trace(cavs, seed, &text, &dir);
        assert_eq!(again.stdout, out.stdout, "the same bytes every run");
        outcomes.push(lines.last().unwrap()["outcome"].clone());
        // Each line holds every slot's observation and reward.
        let obs = lines[1]["obs"].as_str().unwrap();
        assert_eq!(obs.len(), cavs * runtime::obs::OBS_DIM * 8);
        assert_eq!(lines[1]["rewards"].as_str().unwrap().len(), cavs * 8);
    }
    assert!(outcomes.iter().all(|o| o.is_string()), "{outcomes:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn env_trace_refuses_a_bad_actions_file_with_one_line() {
    let dir = std::env::temp_dir().join(format!("hil-sim-env-trace-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for bad in ["{}", "[[1, 2]]", "[[[1, \"x\"]]]", "not json"] {
        let out = cli_trace(1, 1, bad, &dir);
        assert_eq!(out.status.code(), Some(2), "{bad}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.starts_with("error: ") && err.contains("not a list of steps"),
            "{bad}: {err}"
        );
        assert_eq!(err.lines().count(), 1, "{err}");
    }
    let out = Command::new(env!("CARGO_BIN_EXE_hil-sim"))
        .args(["env-trace", "--actions", "/no/such/actions.json"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/no/such/actions.json"));
    std::fs::remove_dir_all(&dir).ok();
}

/// Plays `seed` in `env` (expert on), taking the expert's own commands; returns the outcome.
fn expert_drives(env: &mut Env, seed: u64) -> Outcome {
    let mut step = env.reset(seed).clone();
    while !step.done {
        assert_eq!(step.expert.len(), env.cavs(), "a label per slot");
        for (n, e) in step.expert.iter().enumerate() {
            let (lo, hi) = (runtime::policy::ACTION_LOW, runtime::policy::ACTION_HIGH);
            match e {
                Some(e) => {
                    assert!(step.active[n], "only an active slot has a label");
                    assert!(e[0] >= lo[0] && e[0] <= hi[0] && e[1] >= lo[1] && e[1] <= hi[1]);
                }
                None => assert!(!step.active[n], "every active slot has a label"),
            }
        }
        let actions: Vec<[f32; 2]> = step.expert.iter().map(|e| e.unwrap_or([0.0; 2])).collect();
        step = env.step(&actions).clone();
    }
    step.info.outcome.expect("an ended episode has an outcome")
}

#[test]
fn the_expert_labels_drive_as_rule_bev_does() {
    // The labels are rule-bev's commands (on the env's own frames, or on the true state):
    // taking them, the env's episodes end as the runner's rule-bev episodes do (the runner
    // draws other BEV noise and brakes up to 8 m/s² where the labels stop at the deployed 6, so
    // a few outcomes may differ, not the rate).
    let setup = Setup::new(map::load("cross4").unwrap(), SimConfig::default());
    let mut env = Env::new(&setup, 2).unwrap();
    assert!(
        env.reset(5).expert.is_empty(),
        "the expert is off by default"
    );
    let seeds = 1..=40u64;
    let mut rule = hil_sim::controllers::by_name("rule-bev").unwrap();
    let runner = seeds
        .clone()
        .filter(|&s| {
            hil_sim::episode::run(&setup, rule.as_mut(), 2, s, false)
                .0
                .outcome
                != Outcome::Success
        })
        .count();
    let mut labels = Vec::new();
    for sensing in [ExpertSensing::Bev, ExpertSensing::GroundTruth] {
        env.set_expert(Some(sensing));
        let ours = seeds
            .clone()
            .filter(|&s| expert_drives(&mut env, s) != Outcome::Success)
            .count();
        eprintln!("failures of 40: env with {sensing:?} labels {ours}, runner rule-bev {runner}");
        assert!(
            ours <= runner + 2,
            "{sensing:?}: env+expert {ours} vs rule-bev {runner}"
        );
        labels.push(env.reset(3).expert.clone());
        for _ in 0..100 {
            let a: Vec<[f32; 2]> = env
                .last()
                .expert
                .iter()
                .map(|e| e.unwrap_or([0.0; 2]))
                .collect();
            labels
                .last_mut()
                .unwrap()
                .extend(env.step(&a).expert.clone());
        }
    }
    assert_ne!(
        labels[0], labels[1],
        "the BEV's noise reaches the BEV expert's labels only"
    );
    // Switched off, the labels go away.
    env.set_expert(None);
    assert!(env.reset(5).expert.is_empty());
}
