//! `rsu-train eval`: the summary is the same on any number of threads (timing aside), equals
//! what `hil-sim episodes --controller policy` computes on the same seeds, and bad input gets
//! its own one-line error and exit code 2.

use std::path::{Path, PathBuf};
use std::process::Command;

use hil_sim::config::SimConfig;
use hil_sim::controllers::Controller;
use hil_sim::episode::{self, Setup};
use hil_sim::progress::Progress;
use runtime::policy::{Architecture, LoadError, PolicyError};
use trainer::eval::{evaluate, EvalError, EvalOptions};
use weights::Role;

mod common;

/// Seeded random left/straight/right.rsuw in a fresh directory (`rsu random-weights`).
fn random_weights(name: &str) -> PathBuf {
    let dir = common::scratch(name);
    let arch = Architecture::default();
    let files = Role::ALL.map(|role| runtime::policy::random_weights(role, 1, &arch));
    runtime::policy::write_dir(&dir, &files).unwrap();
    dir
}

/// Policies that always command `accel` with the steering held (`runtime::policy::
/// constant_weights`): CAVs on straight routes get through, so travel times and TTCs are finite.
fn constant_weights(name: &str, accel: f32) -> PathBuf {
    let dir = common::scratch(name);
    let arch = Architecture::default();
    let files =
        Role::ALL.map(|role| runtime::policy::constant_weights(role, &arch, accel, 0.0).unwrap());
    runtime::policy::write_dir(&dir, &files).unwrap();
    dir
}

fn opts(weights: &Path) -> EvalOptions {
    EvalOptions {
        map: "skew".into(),
        cavs: 2,
        episodes: 7,
        seed: 11,
        ..EvalOptions::new(weights.to_path_buf())
    }
}

/// The summary as text without its two timing keys.
fn untimed(mut v: serde_json::Value) -> String {
    let o = v.as_object_mut().unwrap();
    assert!(o.remove("wall_s").is_some());
    assert!(o.remove("vehicle_steps_per_s").is_some());
    v.to_string()
}

#[test]
fn one_two_and_three_threads_give_the_same_summary_timing_aside() {
    // On these seeds, with a 9 s time limit, every outcome occurs: with the safety filter off,
    // collisions (seed 3) and departures from the road; with it on (its lane guard keeps these
    // CAVs on the road, its braking keeps them apart), timeouts; successes in both. Travel times
    // and TTCs are finite.
    let w = constant_weights("eval-threads", 1.0);
    let cfg = w.join("short.json");
    std::fs::write(&cfg, r#"{"scenario": {"timeout_s": 9.0}}"#).unwrap();
    let run = |threads, safety| {
        evaluate(&EvalOptions {
            threads,
            seed: 3,
            episodes: 13,
            config: Some(cfg.clone()),
            safety,
            ..opts(&w)
        })
        .unwrap()
    };
    for (safety, kinds) in [
        (false, &["collision", "off_road"][..]),
        (true, &["timeout"]),
    ] {
        let one = run(1, safety);
        for key in [
            "failure_rate",
            "failure_rate_ci95",
            "collisions",
            "timeouts",
            "mean_travel_time_s",
            "mean_travel_time_ci95_half_s",
            "min_ttc_p5",
            "failure_kinds",
            "median_min_ttc_s",
            "vehicle_steps",
        ] {
            assert!(one.get(key).is_some(), "missing {key}: {one}");
        }
        assert_eq!(one["episodes"], 13);
        assert_eq!(one["command"], "eval");
        assert!(one["failures"].as_u64() < Some(13), "some succeed: {one}");
        for key in ["mean_travel_time_s", "min_ttc_p5", "median_min_ttc_s"] {
            assert!(one[key].is_f64(), "{key}: {one}");
        }
        for key in kinds {
            assert!(one["failure_kinds"][key].as_u64() > Some(0), "{key}: {one}");
        }
        let one = untimed(one);
        // 13 episodes over 2 and 3 threads: shares of unequal length.
        assert_eq!(
            one,
            untimed(run(2, safety)),
            "1 vs 2 threads, filter {safety}"
        );
        assert_eq!(
            one,
            untimed(run(3, safety)),
            "1 vs 3 threads, filter {safety}"
        );
    }
}

#[test]
fn run_many_gives_every_episode_in_seed_order_on_any_number_of_threads() {
    let w = constant_weights("eval-order", 1.0);
    let o = opts(&w);
    let setup = Setup::new(hil_sim::map::load(&o.map).unwrap(), SimConfig::default());
    let make = || -> anyhow::Result<Box<dyn Controller + Send>> {
        Ok(Box::new(hil_sim::sil::InProcess::load(
            &setup.map, &w, true,
        )?))
    };
    let run = |threads| {
        episode::run_many(
            &setup,
            make,
            o.cavs,
            o.episodes,
            o.seed,
            threads,
            &Progress::quiet(),
        )
        .unwrap()
    };
    let one = run(1);
    let seeds: Vec<u64> = one.iter().map(|r| r.seed).collect();
    assert_eq!(seeds, (o.seed..o.seed + o.episodes).collect::<Vec<_>>());
    assert_eq!(one, run(2), "1 vs 2 threads");
    assert_eq!(one, run(3), "1 vs 3 threads");
    // More threads than episodes.
    assert_eq!(one, run(16), "1 vs 16 threads");
}

#[test]
fn eval_equals_hil_sim_episodes_with_the_policy_controller() {
    let random = random_weights("eval-parity-random");
    let constant = constant_weights("eval-parity-constant", 1.0);
    for (w, safety) in [
        (&random, true),
        (&random, false),
        (&constant, true),
        (&constant, false),
    ] {
        let o = EvalOptions { safety, ..opts(w) };
        let ours = evaluate(&o).unwrap();
        // What `hil-sim episodes --controller policy --weights W` does: one in-process runtime,
        // episode i on seed + i, one after another.
        let setup = Setup::new(hil_sim::map::load(&o.map).unwrap(), SimConfig::default());
        let mut ctl = hil_sim::sil::InProcess::load(&setup.map, w, safety).unwrap();
        let results: Vec<_> = (0..o.episodes)
            .map(|i| episode::run(&setup, &mut ctl, o.cavs, o.seed + i, false).0)
            .collect();
        let theirs = episode::summary(&setup, "policy", o.cavs, o.seed, &results, 1.0);
        let theirs = theirs.as_object().unwrap();
        for (key, value) in theirs {
            if key != "wall_s" && key != "vehicle_steps_per_s" {
                assert_eq!(
                    &ours[key],
                    value,
                    "{key} ({}, safety {safety})",
                    w.display()
                );
            }
        }
        assert_eq!(ours["safety"], safety);
        assert_eq!(
            ours.as_object().unwrap().len(),
            theirs.len() + 4,
            "eval adds command, weights, safety and safety_filter: {ours}"
        );
        // What the filter did: every step's command counted, nothing changed with it off.
        let f = &ours["safety_filter"];
        assert!(f["commands"].as_u64() > Some(0), "{f}");
        let changed = [
            "brake_overrides",
            "lane_corrections",
            "clearings",
            "unavoidable",
        ]
        .map(|k| f[k].as_u64().unwrap())
        .iter()
        .sum::<u64>();
        assert_eq!(changed == 0, !safety, "{f}");
    }
}

#[test]
fn bad_input_is_refused_by_name_before_any_episode() {
    let w = random_weights("eval-bad");
    let with = |f: &dyn Fn(&mut EvalOptions)| {
        let mut o = opts(&w);
        f(&mut o);
        evaluate(&o).unwrap_err()
    };
    assert!(matches!(with(&|o| o.cavs = 0), EvalError::Cavs(0)));
    assert!(matches!(with(&|o| o.cavs = 9), EvalError::Cavs(9)));
    assert!(matches!(with(&|o| o.episodes = 0), EvalError::NoEpisodes));
    assert!(matches!(with(&|o| o.threads = 0), EvalError::NoThreads));
    assert!(matches!(
        with(&|o| o.weights = w.join("missing")),
        EvalError::NoWeightsDir(_)
    ));
    assert!(matches!(
        with(&|o| o.map = "cross5".into()),
        EvalError::Map { .. }
    ));
    assert!(matches!(
        with(&|o| o.config = Some(w.join("no-config.json"))),
        EvalError::Config(_)
    ));
    // A directory without the files, a file that is not a weight file, and a file of the wrong
    // role.
    let empty = common::scratch("eval-bad-empty");
    assert!(matches!(
        with(&|o| o.weights = empty.clone()),
        EvalError::Weights {
            error: LoadError::Io {
                role: Role::Left,
                ..
            },
            ..
        }
    ));
    let bad = bad_weights("eval-bad-file");
    assert!(matches!(
        with(&|o| o.weights = bad.clone()),
        EvalError::Weights {
            error: LoadError::Policy {
                role: Role::Straight,
                error: PolicyError::Weights(_)
            },
            ..
        }
    ));
    let swapped = random_weights("eval-bad-role");
    std::fs::copy(swapped.join("left.rsuw"), swapped.join("right.rsuw")).unwrap();
    assert!(matches!(
        with(&|o| o.weights = swapped.clone()),
        EvalError::Weights {
            error: LoadError::Policy {
                role: Role::Right,
                error: PolicyError::RoleMismatch { .. }
            },
            ..
        }
    ));
}

/// Random weights in a fresh directory `name` whose straight.rsuw is not a weight file.
fn bad_weights(name: &str) -> PathBuf {
    let dir = random_weights(name);
    std::fs::write(dir.join("straight.rsuw"), b"not a weight file").unwrap();
    dir
}

#[test]
fn the_cli_prints_one_error_line_and_exits_2() {
    let w = random_weights("eval-cli");
    let w = w.to_str().unwrap();
    let bad = bad_weights("eval-cli-bad-file");
    let missing = format!("{w}/missing");
    let cases: [(&[&str], &str); 7] = [
        (&["--weights", &missing], "no such directory"),
        (
            &["--weights", bad.to_str().unwrap()],
            "straight.rsuw: weight file: not a weight file",
        ),
        (&["--weights", w, "--cavs", "0"], "--cavs 0 out of range"),
        (&["--weights", w, "--cavs", "9"], "--cavs 9 out of range"),
        (
            &["--weights", w, "--episodes", "0"],
            "--episodes must be at least 1",
        ),
        (
            &["--weights", w, "--threads", "0"],
            "--threads must be at least 1",
        ),
        (&["--weights", w, "--map", "cross5"], "unknown map 'cross5'"),
    ];
    for (args, want) in cases {
        let out = Command::new(env!("CARGO_BIN_EXE_rsu-train"))
            .arg("eval")
            .args(args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(out.stdout.is_empty(), "{args:?}");
        assert_eq!(err.lines().count(), 1, "{args:?}: {err}");
        assert!(
            err.starts_with("error: ") && err.contains(want),
            "{args:?}: want {want:?}, got {err}"
        );
    }
}
