//! The DAgger stage (`trainer::dagger`): runs repeat byte for byte whatever the thread count;
//! its fit learns the expert's commands on held-out episodes; and `rsu-train dagger` writes its
//! outputs and refuses bad input by name.

mod common;

use hil_sim::episode::Setup;
use runtime::rng::Rng;
use trainer::dagger::{self, DaggerConfig, DaggerRow};
use trainer::mappo::{MappoConfig, PolicyNet, Stage};
use weights::{Role, WeightFile};

/// The trivial scene without the BEV's false detections either.
fn trivial_sim() -> hil_sim::config::SimConfig {
    let mut sim = common::trivial_sim();
    sim.bev.false_positives_per_frame = 0.0;
    sim
}

fn mappo(threads: usize) -> MappoConfig {
    MappoConfig {
        threads,
        d_model: 8,
        heads: 2,
        curriculum: vec![Stage::new(1, 1.0)],
        maps: vec!["cross4".into()],
        ..MappoConfig::default()
    }
}

/// Small fresh actors. Their head is not centred, so a squashed 0 maps to −1.5 m/s²: the CAV
/// brakes to a stop and times out.
fn fresh() -> [WeightFile; 3] {
    let mut rng = Rng::new(5);
    let net = PolicyNet::new(&[32, 32], 8, 2, -1.6, &mut rng);
    [Role::Left, Role::Straight, Role::Right].map(|r| net.export(r))
}

fn run(cfg: &DaggerConfig, threads: usize) -> (Vec<DaggerRow>, Vec<Vec<u8>>, f64) {
    let setup = Setup::new(hil_sim::map::load("cross4").unwrap(), trivial_sim());
    let r = dagger::run(cfg, &mappo(threads), &[setup], Some(&fresh()), 3, |_| {}).unwrap();
    let rows = r
        .rows
        .iter()
        .map(|row| DaggerRow {
            seconds: [0.0; 3],
            ..row.clone()
        })
        .collect();
    let files = r.files.iter().map(|f| f.to_bytes().unwrap()).collect();
    (rows, files, r.initial_eval_success_rate)
}

#[test]
fn runs_repeat_byte_for_byte_and_do_not_depend_on_the_thread_count() {
    let cfg = DaggerConfig {
        iterations: 2,
        episodes: 5,
        epochs: 0.5,
        minibatch: 64,
        eval_episodes: 2,
        ..DaggerConfig::default()
    };
    let a = run(&cfg, 2);
    assert_eq!(a.0.len(), 2);
    assert!(
        a.0[0].new_rows > 0 && a.0[1].rows > a.0[0].rows,
        "{:?}",
        a.0
    );
    assert_eq!(a.0[0].beta, 1.0);
    assert_eq!(a.0[1].beta, 0.0);
    let b = run(&cfg, 2);
    let c = run(&cfg, 1);
    // Compared as text: the first row's held-out error is NaN.
    let text = |r: &[DaggerRow]| format!("{r:?}");
    assert_eq!(text(&a.0), text(&b.0), "same seed, same rows");
    assert_eq!(a.1, b.1, "same seed, same weight bytes");
    assert_eq!(text(&a.0), text(&c.0), "one thread or two");
    assert_eq!(a.1, c.1);
}

#[test]
fn the_fit_learns_the_experts_commands_on_rows_it_never_saw() {
    // Supervised learning only: one pure-demonstration iteration on the trivial scene. The
    // held-out rows are whole episodes the fit never trained on.
    let cfg = DaggerConfig {
        iterations: 1,
        beta: 1.0,
        episodes: 20,
        epochs: 20.0,
        minibatch: 128,
        lr: 1e-3,
        eval_episodes: 4,
        ..DaggerConfig::default()
    };
    let (rows, _, initial) = run(&cfg, 2);
    assert_eq!(initial, 0.0, "the fresh actor never gets through in 20 s");
    let r = &rows[0];
    assert_eq!(
        r.rollout_success_rate, 1.0,
        "the expert drives every demonstration through"
    );
    assert!(
        r.val_loss < 0.25 * r.val_loss_before,
        "held-out error {} before the fit, {} after",
        r.val_loss_before,
        r.val_loss
    );
}

#[test]
fn the_dagger_command_writes_its_outputs_and_refuses_bad_input() {
    let dir = common::scratch("dagger-cli");
    let init = dir.join("init");
    runtime::policy::write_dir(&init, &fresh()).unwrap();
    let exe = env!("CARGO_BIN_EXE_rsu-train");
    let run = |args: &[&str]| {
        std::process::Command::new(exe)
            .args(args)
            .output()
            .expect("rsu-train runs")
    };
    let cfg = |json: serde_json::Value| {
        let p = dir.join("cfg.json");
        std::fs::write(&p, json.to_string()).unwrap();
        p
    };
    let good = serde_json::json!({
        "dagger": {"iterations": 1, "episodes": 2, "epochs": 0.2, "eval_episodes": 1},
        "online": {"mappo": serde_json::to_value(mappo(2)).unwrap(),
                   "sim": serde_json::to_value(trivial_sim()).unwrap()},
    });
    let out = dir.join("out");
    let dagger = |json: serde_json::Value| {
        let p = cfg(json);
        run(&[
            "dagger",
            "--init",
            init.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--config",
            p.to_str().unwrap(),
        ])
    };
    let o = dagger(good.clone());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Progress outside a terminal: plain lines, at most one per iteration (1 here) and the last.
    common::assert_logged_progress(&o.stderr, "dagger", 2);
    for f in [
        "left.rsuw",
        "straight.rsuw",
        "right.rsuw",
        "dagger.csv",
        "config.json",
        "summary.json",
    ] {
        assert!(out.join(f).is_file(), "{f} written");
    }
    let bytes = std::fs::read(out.join("straight.rsuw")).unwrap();
    runtime::policy::parse_weights(&bytes).expect("a valid weight file");
    let csv = std::fs::read_to_string(out.join("dagger.csv")).unwrap();
    assert_eq!(csv.lines().count(), 2, "a header and one iteration: {csv}");
    // Bad input: one line naming what is wrong, exit 2.
    let mut bad_beta = good.clone();
    bad_beta["dagger"]["beta"] = serde_json::json!(2.0);
    let mut off = good.clone();
    off["dagger"]["iterations"] = serde_json::json!(0);
    let mut unknown = good.clone();
    unknown["dagger"]["betta"] = serde_json::json!(0.5);
    for (json, needle) in [
        (bad_beta, "dagger.beta"),
        (off, "dagger.iterations"),
        (unknown, "betta"),
    ] {
        let o = dagger(json);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(needle), "{needle} named: {err}");
        assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    }
    let o = run(&[
        "dagger",
        "--init",
        dir.join("missing").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--init"));
}
