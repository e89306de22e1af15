//! Issue 25: `rsu-train eval` shows its progress through `hil_sim::progress` — nothing with
//! `--json`, and outside a terminal (stderr is captured here) a few plain lines, never a bar.

use std::process::{Command, Output};

use runtime::policy::Architecture;
use weights::Role;

mod common;

fn eval(weights: &std::path::Path, extra: &[&str]) -> Output {
    let o = Command::new(env!("CARGO_BIN_EXE_rsu-train"))
        .args(["eval", "--weights"])
        .arg(weights)
        .args(["--map", "skew", "--episodes", "4", "--threads", "2"])
        .args(extra)
        .output()
        .expect("rsu-train runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

fn random_weights() -> std::path::PathBuf {
    let dir = common::scratch("progress-weights");
    let arch = Architecture::default();
    let files = Role::ALL.map(|role| runtime::policy::random_weights(role, 1, &arch));
    runtime::policy::write_dir(&dir, &files).unwrap();
    dir
}

#[test]
fn eval_shows_no_progress_with_json_and_plain_lines_without() {
    let w = random_weights();
    let o = eval(&w, &["--json"]);
    assert_eq!(
        String::from_utf8_lossy(&o.stderr),
        "",
        "--json: stderr stays empty"
    );
    let text = String::from_utf8(o.stdout).unwrap();
    assert_eq!(text.lines().count(), 1, "one JSON line: {text}");
    let summary: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(summary["episodes"], 4);

    let o = eval(&w, &[]);
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).expect("only the summary");
    // Lines during the batch come at least 2 s apart and not in its first 2 s: at most
    // wall_s / 2 of them, then the final one.
    let wall = summary["wall_s"].as_f64().unwrap();
    common::assert_logged_progress(&o.stderr, "eval", 1 + (wall / 2.0).floor() as usize);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        stderr
            .lines()
            .last()
            .is_some_and(|l| l.starts_with("eval: 4/4 episodes in ")
                && l.ends_with("skew · 1 CAV · filter on")),
        "{stderr}"
    );
    std::fs::remove_dir_all(&w).unwrap();
}
