//! The online stage on hil_sim: runs are byte-for-byte repeatable and independent of the
//! thread count; the exported weights load in the runtime; bad configurations are refused by
//! name; and a short seeded run on the trivial scene improves the deployed policy's return (the
//! learning test of the update alone is `mappo::bandit`).

use trainer::mappo::{MappoConfig, Stage};
use trainer::online::{self, OnlineConfig, OnlineRow};
use weights::Role;

/// A small learner for the trivial scene.
fn tiny(episodes: usize, threads: usize) -> OnlineConfig {
    OnlineConfig {
        mappo: MappoConfig {
            episodes,
            envs: 4,
            threads,
            hidden: vec![32, 32],
            critic_hidden: vec![32, 32],
            d_model: 8,
            heads: 2,
            minibatch: 256,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            critic_warmup_updates: 1,
            init_log_std: -2.0,
            curriculum: vec![Stage::new(1, 1.0)],
            maps: vec!["cross4".into()],
            checkpoint_every: 0,
            ..MappoConfig::default()
        },
        sim: common::trivial_sim(),
    }
}

fn run_rows(cfg: &OnlineConfig, seed: u64) -> (Vec<String>, Vec<Vec<u8>>) {
    let mut rows: Vec<OnlineRow> = Vec::new();
    let learner = online::run(cfg, None, seed, |_, r| {
        rows.push(r.clone());
        Ok(())
    })
    .unwrap();
    // Timing columns aside, every logged value.
    let logged = rows
        .iter()
        .map(|r| {
            let mut r = r.clone();
            r.rollout_s = 0.0;
            r.update_s = 0.0;
            r.csv()
        })
        .collect();
    let files = learner
        .export()
        .iter()
        .map(|f| f.to_bytes().unwrap())
        .collect();
    (logged, files)
}

#[test]
fn runs_repeat_byte_for_byte_and_do_not_depend_on_the_thread_count() {
    let (log_a, w_a) = run_rows(&tiny(16, 2), 5);
    let (log_b, w_b) = run_rows(&tiny(16, 2), 5);
    let (log_c, w_c) = run_rows(&tiny(16, 1), 5);
    assert_eq!(log_a, log_b);
    assert_eq!(w_a, w_b);
    assert_eq!(log_a, log_c, "1 and 2 threads");
    assert_eq!(w_a, w_c, "1 and 2 threads");
    let (log_d, _) = run_rows(&tiny(16, 2), 6);
    assert_ne!(log_a, log_d, "another seed is another run");
}

#[test]
fn the_budget_counts_steps_and_sums_the_learning_rate() {
    let cfg = tiny(16, 2);
    let mut rows: Vec<OnlineRow> = Vec::new();
    online::run(&cfg, None, 3, |_, r| {
        rows.push(r.clone());
        Ok(())
    })
    .unwrap();
    let b = online::budget(&rows);
    let m = &cfg.mappo;
    assert_eq!(rows.len(), 4, "16 episodes, 4 per update");
    let n: Vec<usize> = rows.iter().map(|r| r.stats.transitions).collect();
    assert_eq!(b.agent_steps, n.iter().sum::<usize>());
    // Every update steps the critic once per minibatch and epoch; the actors too, after the
    // one update of warm-up; the rate decays linearly with the episodes done before it.
    let per = |n: usize| m.epochs * n.div_ceil(m.minibatch);
    assert_eq!(
        b.critic_gradient_steps,
        n.iter().map(|&k| per(k)).sum::<usize>()
    );
    assert_eq!(
        b.actor_gradient_steps,
        n[1..].iter().map(|&k| per(k)).sum::<usize>()
    );
    let lr: f64 = (1..4)
        .map(|u| m.actor_lr * (1.0 - (4 * u) as f64 / 16.0) * per(n[u]) as f64)
        .sum();
    assert!(
        (b.summed_actor_lr - lr).abs() < 1e-12 * lr.max(1.0),
        "{b:?}"
    );
    assert!(b.rollout_agent_steps_per_s > 0.0 && b.update_agent_steps_per_s > 0.0);
}

#[test]
fn an_agent_step_budget_stops_at_the_first_update_that_reaches_it_and_sets_the_schedules() {
    let mut cfg = tiny(1, 2);
    cfg.mappo.agent_steps = Some(1500);
    cfg.mappo.episodes = 1; // ignored when agent_steps is set
    let mut rows: Vec<OnlineRow> = Vec::new();
    online::run(&cfg, None, 3, |_, r| {
        rows.push(r.clone());
        Ok(())
    })
    .unwrap();
    let n: Vec<usize> = rows.iter().map(|r| r.stats.transitions).collect();
    let total: usize = n.iter().sum();
    assert!(total >= 1500, "{n:?}");
    assert!(total - n[n.len() - 1] < 1500, "one update too many: {n:?}");
    assert!(rows.len() > 1, "{n:?}");
    assert!(rows.iter().all(|r| r.batch_episodes == cfg.mappo.envs));
    // The learning rate decays with the share of the step budget spent before each update.
    let m = &cfg.mappo;
    assert!(rows.iter().any(|r| r.stats.actors_trained), "{n:?}");
    let mut before = 0usize;
    for (r, &k) in rows.iter().zip(&n) {
        let want = m.actor_lr * (1.0 - before as f64 / 1500.0);
        if r.stats.actors_trained {
            assert!(
                (r.stats.actor_lr - want).abs() < 1e-12,
                "{} vs {want}",
                r.stats.actor_lr
            );
        }
        before += k;
    }
    // The last update evaluates when eval_every is set, as the last of an episode budget does.
    cfg.mappo.eval_every = 1000;
    cfg.mappo.eval_episodes = 2;
    let mut last = None;
    online::run(&cfg, None, 3, |_, r| {
        last = Some(r.clone());
        Ok(())
    })
    .unwrap();
    assert!(last.unwrap().eval_success_rate.is_some());
    cfg.mappo.agent_steps = Some(0);
    let e = online::run(&cfg, None, 3, |_, _| Ok(()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("agent_steps"), "{e}");
}

#[test]
fn exported_policies_load_in_the_runtime_and_keep_their_roles() {
    let learner = online::run(&tiny(8, 2), None, 1, |_, _| Ok(())).unwrap();
    for (file, role) in learner
        .export()
        .iter()
        .zip([Role::Left, Role::Straight, Role::Right])
    {
        let bytes = file.to_bytes().unwrap();
        let back = runtime::policy::parse_weights(&bytes).unwrap();
        assert_eq!(back.header.role, role);
        assert_eq!(back.header.d_model, 8, "the attention branch is exported");
        runtime::policy::Policy::new(&back).unwrap();
    }
}

#[test]
fn a_config_without_a_loadable_map_is_refused_by_name() {
    let mut cfg = tiny(8, 1);
    cfg.mappo.maps = vec!["no-such-map".into()];
    let e = online::run(&cfg, None, 1, |_, _| Ok(())).unwrap_err();
    assert!(e.to_string().contains("no map to train on"), "{e}");
    let mut cfg = tiny(8, 1);
    cfg.mappo.clip = 2.0;
    let e = online::run(&cfg, None, 1, |_, _| Ok(())).unwrap_err();
    assert!(e.to_string().contains("clip"), "{e}");
}

/// With `final_log_std`, σ follows its schedule instead of being learned: the rollouts that start
/// after a share `p` of the run's episodes use log σ = init + (final − init) · p, and the update
/// leaves it; an out-of-range final value is refused by name.
#[test]
fn a_scheduled_sigma_follows_its_schedule() {
    let mut cfg = tiny(16, 1);
    cfg.mappo.final_log_std = Some(-4.0);
    let mut sigmas = Vec::new();
    online::run(&cfg, None, 3, |_, r| {
        // The σ of this batch's rollouts, which the update does not change.
        sigmas.push((r.episodes - r.batch_episodes, r.stats.std));
        Ok(())
    })
    .unwrap();
    assert_eq!(sigmas.len(), 4, "16 episodes, 4 environments per update");
    for (done, std) in sigmas {
        let want = (-2.0 + (-4.0 + 2.0) * done as f64 / 16.0).exp();
        assert!(
            (std - want).abs() < 1e-6,
            "after {done} episodes: σ {std}, want {want}"
        );
    }
    cfg.mappo.final_log_std = Some(-1.0);
    let e = online::run(&cfg, None, 1, |_, _| Ok(())).unwrap_err();
    assert!(e.to_string().contains("final_log_std"), "{e}");
}

/// The selection margin against hand-computed values: at 0.30 and 0.40 over 100 episodes the
/// difference's standard error is √(2 · 0.35 · 0.65 / 100) ≈ 0.0675, so 0.40 beats 0.30 at
/// z = 1.4 (margin 0.0944) but not at z = 1.645 (0.111); z = 0 is "any higher score".
#[test]
fn the_selection_margin_matches_hand_computed_values() {
    assert!(online::beats(0.40, 0.30, 100, 1.4));
    assert!(!online::beats(0.40, 0.30, 100, 1.645));
    assert!(online::beats(0.31, 0.30, 100, 0.0));
    assert!(!online::beats(0.30, 0.30, 100, 0.0));
    // 400 episodes halve the standard error: 0.40 over 0.30 now clears 1.645.
    assert!(online::beats(0.40, 0.30, 400, 1.645));
}

/// Model selection: the run ends with the actors kept by the selection rule (the initial ones
/// included; a later score must beat the kept one by the margin), and re-scoring what it
/// returns with `rsu-train eval`'s code gives that score.
#[test]
fn model_selection_returns_the_best_scored_actors() {
    // The learning test's run (below), shorter, from a slow start: the deployed score moves
    // over it.
    let mut cfg = tiny(256, 2);
    cfg.mappo.envs = 16;
    cfg.mappo.eval_every = 0;
    cfg.mappo.actor_lr = 1e-4;
    cfg.mappo.init_log_std = -1.6;
    cfg.mappo.select_every = 4;
    cfg.mappo.select_episodes = 32;
    // Any higher score wins here (the margin has its own test above).
    cfg.mappo.select_z = 0.0;
    // Scored without the filter (the policy alone), as re-scored below (the score with it is
    // the same code with `safety` true).
    cfg.mappo.select_filter = false;
    // The learning test's start (its steering drifts; the policy alone leaves the road in about
    // half of the scored episodes), which the update corrects. (Session 21 used a start that
    // accelerates too little, scored with the filter; the weights of session 22 stay at 28 %
    // from every bias offset −0.4 … −0.8 over 4 scorings, and the filter's lane guard hides a
    // steering offset.)
    let init = drifting_start();
    let mut scores = Vec::new();
    let learner = online::run(&cfg, Some(&init), 4, |_, r| {
        scores.extend(r.select_score);
        Ok(())
    })
    .unwrap();
    let sel = learner.selected.clone().expect("selection on");
    eprintln!(
        "selection: initial {} then {scores:?}, selected {sel:?}",
        sel.initial_score
    );
    assert!(
        scores.iter().any(|&x| x != sel.initial_score),
        "the scores differ, so the choice is a real one"
    );
    assert_eq!(sel.last_score, *scores.last().unwrap());
    // The kept score: each later one replaces it only if it beats it by the margin.
    let kept = scores.iter().fold(sel.initial_score, |k, &x| {
        if online::beats(x, k, 32, cfg.mappo.select_z) {
            x
        } else {
            k
        }
    });
    assert_eq!(sel.score, kept);
    assert!(
        sel.score > sel.initial_score,
        "something beat the start here"
    );
    // Re-scored by `rsu-train eval`'s code (the deployed path, safety filter off).
    let dir = common::scratch("selection");
    runtime::policy::write_dir(&dir.join("w"), &learner.export()).unwrap();
    std::fs::write(
        dir.join("sim.json"),
        serde_json::to_string(&cfg.sim).unwrap(),
    )
    .unwrap();
    let summary = trainer::eval::evaluate(&trainer::eval::EvalOptions {
        episodes: 32,
        seed: trainer::mappo::SELECT_SEED0,
        config: Some(dir.join("sim.json")),
        safety: false,
        ..trainer::eval::EvalOptions::new(dir.join("w"))
    })
    .unwrap();
    let ok = 32.0 * (1.0 - summary["failure_rate"].as_f64().unwrap());
    assert_eq!(
        ok.round() / 32.0,
        sel.score,
        "the returned actors are the selected ones"
    );
}

mod common;

/// `rsu-train online` end to end on the trivial scene, and each kind of bad input it refuses.
#[test]
fn the_online_command_writes_its_outputs_and_refuses_bad_input() {
    let dir = common::scratch("online-cli");
    let cfg = tiny(8, 2);
    let cfg_path = dir.join("cfg.json");
    let mut json = serde_json::to_value(&cfg).unwrap();
    json["mappo"]["checkpoint_every"] = serde_json::json!(4);
    std::fs::write(&cfg_path, json.to_string()).unwrap();
    let exe = env!("CARGO_BIN_EXE_rsu-train");
    let run = |args: &[&str]| {
        std::process::Command::new(exe)
            .args(args)
            .output()
            .expect("rsu-train runs")
    };
    let out = dir.join("out");
    let o = run(&[
        "online",
        "--no-pretrain",
        "--out",
        out.to_str().unwrap(),
        "--config",
        cfg_path.to_str().unwrap(),
        "--seed",
        "2",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Progress outside a terminal: plain lines, at most one per update (2 here) and the last.
    common::assert_logged_progress(&o.stderr, "online", 3);
    for f in [
        "left.rsuw",
        "straight.rsuw",
        "right.rsuw",
        "online.csv",
        "online.svg",
        "config.json",
        "summary.json",
    ] {
        assert!(out.join(f).is_file(), "{f} written");
    }
    for ep in ["ep_00004", "ep_00008"] {
        let p = out.join("checkpoints").join(ep).join("straight.rsuw");
        let bytes = std::fs::read(&p).unwrap();
        runtime::policy::parse_weights(&bytes).expect("a checkpoint is a valid weight file");
    }
    let csv = std::fs::read_to_string(out.join("online.csv")).unwrap();
    assert_eq!(
        csv.lines().count(),
        1 + 2,
        "a header and one row per update"
    );
    // Fine-tuning from the run's own output works (a checkpoint with a branch as --init).
    let again = dir.join("again");
    let o = run(&[
        "online",
        "--init",
        out.to_str().unwrap(),
        "--out",
        again.to_str().unwrap(),
        "--config",
        cfg_path.to_str().unwrap(),
        "--episodes",
        "4",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let expect_error = |args: &[&str], needle: &str| {
        let o = run(args);
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(needle), "{args:?}: {err}");
    };
    let o_s = dir.join("bad").to_str().unwrap().to_string();
    let c_s = cfg_path.to_str().unwrap().to_string();
    expect_error(&["online", "--out", &o_s, "--config", &c_s], "--init DIR");
    expect_error(
        &[
            "online",
            "--init",
            "/nonexistent",
            "--out",
            &o_s,
            "--config",
            &c_s,
        ],
        "cannot read",
    );
    // A directory whose files hold the wrong roles.
    let swapped = dir.join("swapped");
    std::fs::create_dir_all(&swapped).unwrap();
    for (from, to) in [
        ("left", "right"),
        ("straight", "straight"),
        ("right", "left"),
    ] {
        std::fs::copy(
            out.join(format!("{from}.rsuw")),
            swapped.join(format!("{to}.rsuw")),
        )
        .unwrap();
    }
    expect_error(
        &[
            "online",
            "--init",
            swapped.to_str().unwrap(),
            "--out",
            &o_s,
            "--config",
            &c_s,
        ],
        "left.rsuw: expected a left policy, the file is for right",
    );
    // A corrupted file.
    let broken = dir.join("broken");
    std::fs::create_dir_all(&broken).unwrap();
    for r in ["left", "straight", "right"] {
        let mut b = std::fs::read(out.join(format!("{r}.rsuw"))).unwrap();
        let n = b.len();
        b[n / 2] ^= 0x55;
        std::fs::write(broken.join(format!("{r}.rsuw")), b).unwrap();
    }
    expect_error(
        &[
            "online",
            "--init",
            broken.to_str().unwrap(),
            "--out",
            &o_s,
            "--config",
            &c_s,
        ],
        "left.rsuw",
    );
    expect_error(
        &[
            "online",
            "--no-pretrain",
            "--out",
            &o_s,
            "--config",
            &c_s,
            "--episodes",
            "0",
        ],
        "--episodes",
    );
    let bad_cfg = dir.join("bad.json");
    std::fs::write(&bad_cfg, r#"{"mappo": {"gama": 0.9}}"#).unwrap();
    expect_error(
        &[
            "online",
            "--no-pretrain",
            "--out",
            &o_s,
            "--config",
            bad_cfg.to_str().unwrap(),
        ],
        "gama",
    );
    std::fs::write(&bad_cfg, r#"{"mappo": {"gamma": 1.5}}"#).unwrap();
    expect_error(
        &[
            "online",
            "--no-pretrain",
            "--out",
            &o_s,
            "--config",
            bad_cfg.to_str().unwrap(),
        ],
        "gamma",
    );
}

/// The deterministic policy's mean return and success rate on fixed seeds of the scene.
fn eval_on(learner: &trainer::mappo::Learner, cfg: &OnlineConfig, seeds: &[u64]) -> (f64, f64) {
    let (setups, _) = online::load_maps(cfg).unwrap();
    let mut env = hil_sim::env::Env::new(&setups[0], 1).unwrap();
    let r = learner.evaluate(&mut env, seeds);
    let n = r.len() as f64;
    let ok = r
        .iter()
        .filter(|x| x.1 == hil_sim::episode::Outcome::Success)
        .count() as f64;
    (r.iter().map(|x| x.0).sum::<f64>() / n, ok / n)
}

/// A real learning test: 960 episodes of MAPPO on the trivial scene (cross4, no other road
/// user, 1 CAV), from the shipped policy with its steering output offset by [`STEER_OFFSET`]
/// (which then drives the empty junction about half the time), must raise the deterministic
/// policy's mean return on 32 held-out seeds by at least 5 (a success is worth +10, leaving the
/// road −20) and its success rate by at least 20 points. Measured with session 23's weights
/// (the online stage with the imitation term) at offset 1.25: return 2.74 → 11.91, success
/// 0.69 → 0.97 (at 1.3: success 0.62 → 0.78; at 1.5: −1.58 → −0.53, 0.56 → 0.59; at 1.2 it
/// starts at 0.78). With session 22's weights
/// (DAgger on 8× the data) at offset 1.3: return −2.45 → 11.60, success 0.53 → 0.97 (at 1.1,
/// where session 21's started, they drive better from the start: 2.92 → 6.91). Measured with
/// session 21's weights at 1.1: return −2.99 → 12.76, success 0.50 → 1.00. Those weights correct a
/// small offset by themselves (0.1 and 0.3 left them at 100 %); from 1.2 or 1.5 (44 and 25 %)
/// 480 episodes did not recover and 1.0 with 480 episodes moved success only 0.69 → 0.78.
/// (Session 7's weights: 480 episodes at offset 0.1, −8.17 → 13.03, 0.28 → 0.97.)
#[test]
fn a_short_run_on_the_trivial_scene_improves_the_return() {
    let init = drifting_start();
    let mut cfg = tiny(LEARN_EPISODES, 2);
    cfg.mappo.envs = 16;
    cfg.mappo.eval_every = 0;
    // The update's learning, on the training environment's path; model selection (scored on
    // the deployed path, its own test above) would hand back the start whenever that path has
    // not improved yet.
    cfg.mappo.select_every = 0;
    cfg.mappo.actor_lr = 1e-4;
    cfg.mappo.init_log_std = -1.6;
    let seeds: Vec<u64> = (10_001..10_033).collect();
    let before = trainer::mappo::Learner::new(cfg.mappo.clone(), Some(&init), 3);
    let (r0, s0) = eval_on(&before, &cfg, &seeds);
    let t = std::time::Instant::now();
    let after = online::run(&cfg, Some(&init), 3, |_, _| Ok(())).unwrap();
    let (r1, s1) = eval_on(&after, &cfg, &seeds);
    eprintln!(
        "trivial scene, 32 seeds: return {r0:.2} -> {r1:.2}, success {s0:.2} -> {s1:.2} ({:.0?})",
        t.elapsed()
    );
    assert!(r1 > r0 + 5.0, "return {r0:.2} -> {r1:.2}");
    assert!(s1 > s0 + 0.2, "success {s0:.2} -> {s1:.2}");
}

/// The shipped policy made worse in a way the trivial scene can teach, whatever its quality:
/// every actor's steering-rate output is pushed by a fixed offset before the squash, so it
/// drifts to one side and leaves the road about half the time.
fn drifting_start() -> [weights::WeightFile; 3] {
    offset_start(1, STEER_OFFSET)
}

/// The shipped actors with `offset` added to output `k`'s pre-squash bias (0: acceleration,
/// 1: steering rate).
fn offset_start(k: usize, offset: f32) -> [weights::WeightFile; 3] {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights/default");
    let mut init = runtime::policy::read_dir(&dir).unwrap();
    for f in &mut init {
        let head = f
            .tensors
            .iter_mut()
            .find(|t| t.name.as_str() == "head.bias")
            .expect("a head bias");
        head.data[k] += offset;
    }
    init
}

const LEARN_EPISODES: usize = 960;
/// The offset on the steering rate's pre-squash output of the learning test's start.
const STEER_OFFSET: f32 = 1.25;
