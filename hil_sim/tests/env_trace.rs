//! `hil-sim env-trace`, the reference the Python binding's parity test compares against: it
//! prints what `Env` computes in-process, bit for bit, the same bytes every run, and
//! `Env::step_until_observed` leaves no step without an active CAV before the episode ends.

use std::process::Command;

use hil_sim::config::SimConfig;
use hil_sim::env::{trace_line, Env};
use hil_sim::episode::Setup;
use hil_sim::{map, vehicle};

/// Pure pursuit at 8 m/s, blind to everyone else: long episodes, some through the junction.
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
                [if v.k.speed < 8.0 { 1.5 } else { 0.0 }, rate as f32]
            }
            None => [0.0, 0.0],
        })
        .collect()
}

/// Plays `seed` in-process: the actions taken and every step's trace line.
fn play(cavs: usize, seed: u64) -> (Vec<Vec<[f32; 2]>>, Vec<serde_json::Value>) {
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
        let (actions, lines) = play(cavs, seed);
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
