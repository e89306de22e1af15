//! The `hil-sim` command line: JSON keys, determinism of the printed summary, clear errors.

use std::process::Command;

fn hil_sim(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_hil-sim"))
        .args(args)
        .output()
        .expect("hil-sim runs")
}

fn json(out: &std::process::Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("one JSON object")
}

#[test]
fn episodes_prints_the_promised_keys_and_is_deterministic() {
    let args = [
        "episodes",
        "--map",
        "skew",
        "--cavs",
        "2",
        "--episodes",
        "4",
        "--controller",
        "rule",
        "--seed",
        "9",
        "--json",
    ];
    let a = json(&hil_sim(&args));
    for key in [
        "episodes",
        "failures",
        "collisions",
        "timeouts",
        "failure_rate",
        "failure_rate_ci95",
        "mean_travel_time_s",
        "min_ttc_p5",
        "failure_kinds",
        "vehicle_steps_per_s",
    ] {
        assert!(a.get(key).is_some(), "missing {key}: {a}");
    }
    assert_eq!(a["episodes"], 4);
    let ci = a["failure_rate_ci95"].as_array().unwrap();
    assert_eq!(ci.len(), 2);
    let b = json(&hil_sim(&args));
    let strip = |mut v: serde_json::Value| {
        let o = v.as_object_mut().unwrap();
        o.remove("wall_s");
        o.remove("vehicle_steps_per_s");
        v
    };
    let c = json(&hil_sim(&[&args[..], &["--threads", "3"]].concat()));
    let a = strip(a);
    assert_eq!(a, strip(b), "same seed, same summary (timing aside)");
    assert_eq!(a, strip(c), "1 or 3 threads, same summary (timing aside)");
}

#[test]
fn bad_arguments_give_one_clear_error() {
    let cases: [(&[&str], &str); 6] = [
        (&["episodes", "--map", "cross5"], "unknown map 'cross5'"),
        (
            &["episodes", "--controller", "fast"],
            "unknown controller 'fast'",
        ),
        (&["episodes", "--cavs", "9"], "--cavs 9 out of range"),
        (
            &["episodes", "--threads", "0"],
            "--threads must be at least 1",
        ),
        (
            &["episodes", "--map", "/no/such.net.xml:1"],
            "/no/such.net.xml",
        ),
        (
            &["episodes", "--config", "/no/such/config.json"],
            "cannot read config",
        ),
    ];
    for (args, want) in cases {
        let out = hil_sim(args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.starts_with("error: ") && err.contains(want),
            "{args:?}: {err}"
        );
    }
}

#[test]
fn bad_config_file_names_the_field() {
    let dir = std::env::temp_dir().join(format!("hil-sim-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.json");
    std::fs::write(&path, r#"{"traffic": {"non_yield_fraction": 2.0}}"#).unwrap();
    let out = hil_sim(&[
        "episodes",
        "--episodes",
        "1",
        "--config",
        path.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("traffic.non_yield_fraction"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn render_and_dataset_write_their_files() {
    let dir = std::env::temp_dir().join(format!("hil-sim-out-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let svg = dir.join("ep.svg");
    let out = hil_sim(&[
        "render",
        "--map",
        "cross4",
        "--seed",
        "3",
        "--out",
        svg.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.starts_with("<svg") && text.trim_end().ends_with("</svg>"));
    let ind = dir.join("ind");
    let out = hil_sim(&[
        "dataset",
        "--map",
        "skew",
        "--minutes",
        "0.5",
        "--seed",
        "2",
        "--out",
        ind.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in ["01_recordingMeta.csv", "01_tracksMeta.csv", "01_tracks.csv"] {
        assert!(ind.join(f).is_file(), "{f}");
    }
    std::fs::remove_dir_all(&dir).ok();
}
