//! Issue 25: progress goes to stderr through `hil_sim::progress` — nothing with `--json`, and
//! outside a terminal (these tests capture stderr) a few plain lines, never a drawn bar.

use std::process::{Command, Output};

fn hil_sim(args: &[&str]) -> Output {
    let o = Command::new(env!("CARGO_BIN_EXE_hil-sim"))
        .args(args)
        .output()
        .expect("hil-sim runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

/// What a drawn bar would leave in captured stderr: a carriage return, an escape sequence or
/// indicatif's bar characters.
fn assert_no_bar(stderr: &str) {
    for (c, what) in [
        ('\r', "carriage return"),
        ('\x1b', "escape sequence"),
        ('█', "bar character"),
        ('░', "bar character"),
    ] {
        assert!(!stderr.contains(c), "a {what} in stderr: {stderr:?}");
    }
}

const EPISODES: [&str; 9] = [
    "episodes",
    "--map",
    "skew",
    "--episodes",
    "6",
    "--threads",
    "2",
    "--seed",
    "3",
];

#[test]
fn episodes_json_prints_no_progress_at_all() {
    let o = hil_sim(&[&EPISODES[..], &["--json"]].concat());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(stderr, "", "--json: stderr stays empty");
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).expect("one JSON object");
    assert_eq!(summary["episodes"], 6);
}

#[test]
fn episodes_outside_a_terminal_log_a_few_plain_lines() {
    let o = hil_sim(&EPISODES);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_no_bar(&stderr);
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).expect("one JSON object");
    assert_eq!(
        summary["episodes"], 6,
        "stdout holds the summary and nothing else"
    );
    let lines: Vec<&str> = stderr.lines().collect();
    // Lines during the batch come at least 2 s apart and not in its first 2 s, so a batch of
    // `wall_s` seconds logs at most wall_s / 2 of them, then the final one.
    let wall = summary["wall_s"].as_f64().unwrap();
    let at_most = 1 + (wall / 2.0).floor() as usize;
    assert!(
        (1..=at_most).contains(&lines.len()),
        "1 to {at_most} lines after {wall:.1} s, got {}: {stderr}",
        lines.len()
    );
    let (last, during) = lines.split_last().unwrap();
    for l in during {
        assert!(
            l.starts_with("episodes: ") && l.contains("/6 episodes · ") && l.contains(" ETA "),
            "a line during the batch: {l}"
        );
    }
    assert!(
        last.starts_with("episodes: 6/6 episodes in ") && last.ends_with("skew · rule · 1 CAV"),
        "the final line: {last}"
    );
}
