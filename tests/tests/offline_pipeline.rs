//! Issue 5's pipeline as a user runs it: `hil-sim dataset` writes inD-format recordings,
//! `rsu-train offline` trains the three roles on them (a few steps here), and the weight files
//! it writes are accepted by `rsu inspect`; bad input is refused with a message naming it.

use std::path::Path;
use std::process::Command;

use rsu_tests::{bin, hil_sim, run_ok, scratch};

fn record(dir: &Path, id: &str, seed: &str, minutes: &str) {
    let out = dir.to_str().unwrap();
    run_ok(&mut hil_sim(&[
        "dataset",
        "--minutes",
        minutes,
        "--seed",
        seed,
        "--recording-id",
        id,
        "--out",
        out,
    ]));
}

fn train(args: &[&str]) -> std::process::Output {
    Command::new(bin("rsu-train"))
        .arg("offline")
        .args(args)
        .output()
        .expect("start rsu-train")
}

#[test]
fn recordings_to_weight_files_the_runtime_accepts() {
    let dir = scratch("offline-pipeline");
    let data = dir.join("data");
    record(&data, "1", "3", "4");
    record(&data, "2", "4", "2");
    let cfg = dir.join("config.json");
    std::fs::write(
        &cfg,
        r#"{"cql": {"batch": 64, "hidden": [64, 64], "log_every": 5, "bc_warmup": 10,
            "actor_average": 0.1, "snapshot_every": 10}}"#,
    )
    .unwrap();
    let out = dir.join("out");
    let o = train(&[
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--steps",
        "20",
        "--config",
        cfg.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "rsu-train failed:\n{stderr}");
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).expect("a JSON summary");
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary, saved);
    assert_eq!(summary["split"], "recordings");
    // Progress outside a terminal (issue 25): no bar, and per role plain lines at least 2 s
    // apart after its first 2 s, the last one all steps done.
    for c in ['\r', '\x1b', '█', '░'] {
        assert!(!stderr.contains(c), "{c:?} in stderr: {stderr:?}");
    }
    for role in ["left", "straight", "right"] {
        let r = &summary["roles"][role];
        assert!(r["train_transitions"].as_u64().unwrap() > 0, "{role}: {r}");
        let label = format!("offline {role}: ");
        let lines: Vec<&str> = stderr.lines().filter(|l| l.starts_with(&label)).collect();
        let at_most = 1 + (r["seconds"].as_f64().unwrap() / 2.0).floor() as usize;
        assert!((1..=at_most).contains(&lines.len()), "{role}: {stderr}");
        assert!(
            lines[lines.len() - 1].starts_with(&format!("{label}20/20 steps in ")),
            "{role}: {stderr}"
        );
        assert_eq!(r["steps"], 20);
        assert!(r.get("reward_vs_dataset_pct").is_some(), "{role}: {r}");
        assert!(
            r["replay"]["scenes"].as_u64().unwrap() > 0,
            "{role} replayed"
        );
        let file = out.join(format!("{role}.rsuw"));
        let inspect = run_ok(Command::new(bin("rsu")).arg("inspect").arg(&file));
        assert!(
            inspect.contains(&format!("role           {role}")),
            "{inspect}"
        );
        assert!(inspect.contains("trunk          [64, 64]"), "{inspect}");
        // Snapshots every 10 steps; the last is the final file.
        let snap = |step: &str| {
            std::fs::read(
                out.join("snapshots")
                    .join(step)
                    .join(format!("{role}.rsuw")),
            )
        };
        let (s10, s20) = (snap("10").unwrap(), snap("20").unwrap());
        assert_ne!(s10, s20, "{role}: the snapshots differ");
        assert_eq!(
            s20,
            std::fs::read(&file).unwrap(),
            "{role}: the last snapshot is the file"
        );
        let csv = std::fs::read_to_string(out.join(format!("{role}.csv"))).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert!(lines[0].starts_with("step,q1_loss,q2_loss,cql,bc,actor_loss"));
        assert_eq!(lines.len(), 1 + 4, "a row every 5 of 20 steps");
        assert!(lines[4].starts_with("20,"));
    }
    let svg = std::fs::read_to_string(out.join("offline.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("<polyline"));
    let used: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(
        used["cql"]["steps"], 20,
        "the configuration used is written"
    );
}

#[test]
fn bad_input_is_refused_with_what_is_wrong() {
    let dir = scratch("offline-bad");
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let out = dir.join("out");
    let (e, o) = (empty.to_str().unwrap(), out.to_str().unwrap());
    let missing = dir.join("missing");
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            vec![
                "--data".into(),
                missing.display().to_string(),
                "--out".into(),
                o.into(),
            ],
            "cannot list",
        ),
        (
            vec!["--data".into(), e.into(), "--out".into(), o.into()],
            "no inD recordings",
        ),
        (
            vec![
                "--data".into(),
                e.into(),
                "--out".into(),
                o.into(),
                "--steps".into(),
                "0".into(),
            ],
            "--steps must be at least 1",
        ),
        (
            vec![
                "--data".into(),
                e.into(),
                "--out".into(),
                o.into(),
                "--map".into(),
                "nowhere".into(),
            ],
            "--map nowhere",
        ),
    ];
    let bad_cfg = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p.display().to_string()
    };
    let mut cases = cases;
    for (file, text, want) in [
        (
            "unknown.json",
            r#"{"cql": {"gama": 0.9}}"#,
            "unknown field `gama`",
        ),
        (
            "range.json",
            r#"{"cql": {"gamma": 1.5}}"#,
            "`gamma`: must be in [0, 1)",
        ),
        (
            "average.json",
            r#"{"cql": {"actor_average": 2}}"#,
            "`actor_average`: must be in [0, 1]",
        ),
        (
            "reward.json",
            r#"{"reward": {"jerk_scale": 0}}"#,
            "reward.jerk_scale",
        ),
        (
            "data.json",
            r#"{"data": {"lateral_m": 5}}"#,
            "`data.lateral_m`",
        ),
        ("broken.json", r#"{"cql": "#, "config"),
    ] {
        let p = bad_cfg(file, text);
        cases.push((
            vec![
                "--data".into(),
                e.into(),
                "--out".into(),
                o.into(),
                "--config".into(),
                p,
            ],
            want,
        ));
    }
    for (args, want) in cases {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let r = train(&args);
        let stderr = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(
            stderr.contains(want),
            "{args:?}: want {want:?} in:\n{stderr}"
        );
        assert!(r.stdout.is_empty(), "no summary on failure");
    }
}
