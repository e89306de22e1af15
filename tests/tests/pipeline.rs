//! Issue 6's `rsu-train all` as a user runs it, in a tiny configuration: synthetic recordings →
//! offline → online → export with one seed; the exported policy then drives hil_sim episodes
//! through a real `rsu serve` process (`hil-sim sil`), and its provenance says how it was made.

use std::process::Command;

use rsu_tests::{bin, hil_sim, last_json, prefix, run_ok, scratch};

const TINY: &str = r#"{
  "recordings": 2,
  "minutes": 3,
  "offline": {"cql": {"steps": 20, "batch": 64, "hidden": [32, 32], "log_every": 10, "bc_warmup": 5}},
  "dagger": {"iterations": 1, "episodes": 2, "epochs": 0.2, "minibatch": 64, "eval_episodes": 1},
  "online": {"mappo": {"episodes": 8, "envs": 4, "critic_hidden": [32, 32], "d_model": 8,
                       "heads": 2, "minibatch": 128, "maps": ["cross4"], "eval_every": 0,
                       "checkpoint_every": 0, "critic_warmup_updates": 1}},
  "eval_episodes": 3
}"#;

#[test]
fn the_whole_pipeline_makes_a_policy_that_rsu_serve_runs() {
    let dir = scratch("pipeline");
    let cfg = dir.join("tiny.json");
    std::fs::write(&cfg, TINY).unwrap();
    let out = dir.join("run");
    let stdout = run_ok(
        Command::new(bin("rsu-train"))
            .arg("all")
            .arg("--out")
            .arg(&out)
            .arg("--config")
            .arg(&cfg)
            .arg("--seed")
            .arg("4")
            .arg("--preset")
            .arg("quick"),
    );
    let printed: serde_json::Value = serde_json::from_str(&stdout).expect("one JSON object");
    let policy = out.join("policy");
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(policy.join("provenance.json")).unwrap())
            .unwrap();
    assert_eq!(printed, saved);
    assert_eq!(saved["seed"], 4);
    assert!(saved["command"].as_str().unwrap().contains("--seed 4"));
    assert!(saved["commit"].is_string());
    assert_eq!(saved["preset"], "quick");
    assert!(saved["command"]
        .as_str()
        .unwrap()
        .contains("--preset quick"));
    assert_eq!(saved["online"]["episodes"], 8);
    let budget = &saved["online"]["budget"];
    assert!(budget["agent_steps"].as_u64().unwrap() > 0, "{budget}");
    assert!(
        budget["critic_gradient_steps"].as_u64().unwrap() > 0,
        "{budget}"
    );
    // Two updates of 4 episodes, the first the critic's warm-up: the actors step in the second,
    // at the rate decayed by half (4 of 8 episodes done before it).
    let steps = budget["actor_gradient_steps"].as_u64().unwrap();
    assert!(steps > 0 && steps < budget["critic_gradient_steps"].as_u64().unwrap());
    let lr = budget["summed_actor_lr"].as_f64().unwrap();
    let rate = saved["config"]["online"]["mappo"]["actor_lr"]
        .as_f64()
        .unwrap();
    assert_eq!(rate, 1e-4, "the pipeline's online stage runs at 1e-4");
    assert!((lr - rate * 0.5 * steps as f64).abs() < 1e-15, "{budget}");
    // With the safety filter and without it.
    for key in ["eval", "eval_policy_alone"] {
        assert_eq!(saved[key]["safety_filter"], key == "eval");
        let evals = saved[key]["by_cavs"].as_array().unwrap();
        assert_eq!(evals.len(), 3);
        for (k, e) in evals.iter().enumerate() {
            assert_eq!(e["cavs"], k as u64 + 1);
            assert_eq!(e["episodes"], 3);
            assert!(e["failure_rate_ci95"].is_array());
        }
    }
    // The file's fields go over the pipeline's defaults: its 20 steps, the pipeline's snapshot
    // interval (not the offline stage's, which is 0).
    let used: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("offline.config.json")).unwrap())
            .unwrap();
    assert_eq!(used["cql"]["steps"], 20, "{}", used["cql"]);
    assert_eq!(used["cql"]["snapshot_every"], 1000, "{}", used["cql"]);
    for stage in ["data", "offline", "dagger", "online"] {
        assert!(out.join(stage).is_dir(), "{stage}/ written");
    }
    // The runtime service runs the exported policy: episodes through `rsu serve`.
    let p = prefix("pipeline");
    let w = policy.to_str().unwrap();
    let j = last_json(&run_ok(&mut hil_sim(&[
        "sil",
        "--weights",
        w,
        "--map",
        "cross4",
        "--cavs",
        "2",
        "--episodes",
        "2",
        "--seed",
        "3",
        "--lockstep",
        "--json",
        "--service",
        &p,
    ])));
    assert_eq!(j["episodes"], 2);
    let sent = j["sil"]["frames_sent"].as_u64().unwrap();
    assert!(sent > 0 && j["sil"]["answered"] == sent, "{}", j["sil"]);
    let inspect = run_ok(
        Command::new(bin("rsu"))
            .arg("inspect")
            .arg(policy.join("left.rsuw")),
    );
    assert!(inspect.contains("attention"), "{inspect}");
}

#[test]
fn a_bad_pipeline_configuration_is_refused_by_name() {
    let dir = scratch("pipeline-bad");
    for (text, needle) in [
        (r#"{"recordings": 0}"#, "recordings"),
        (r#"{"minutes": -1}"#, "minutes"),
        (r#"{"eval_episodes": 0}"#, "eval_episodes"),
        (r#"{"recordngs": 2}"#, "recordngs"),
        (r#"{"online": {"mappo": {"clip": 3}}}"#, "clip"),
        (r#"{"offline": {"cql": {"stpes": 5}}}"#, "stpes"),
        (r#"[2]"#, "must be a JSON object"),
    ] {
        let cfg = dir.join("bad.json");
        std::fs::write(&cfg, text).unwrap();
        let o = Command::new(bin("rsu-train"))
            .arg("all")
            .arg("--out")
            .arg(dir.join("out"))
            .arg("--config")
            .arg(&cfg)
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(2), "{text}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(needle), "{text}: {err}");
    }
}
