//! The `rsu` command line, run as a user would: `random-weights`, `inspect` on a valid file and on
//! each kind of bad file, `bench --json`, `forward`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn rsu(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rsu"))
        .args(args)
        .output()
        .expect("run rsu")
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rsu-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn weights_dir(name: &str) -> PathBuf {
    let dir = tmp(name);
    let out = rsu(&[
        "random-weights",
        "--seed",
        "7",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// `rsu inspect` on a file: exit code and stderr.
fn inspect(path: &Path) -> (Option<i32>, String, String) {
    let o = rsu(&["inspect", path.to_str().unwrap()]);
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        stderr(&o),
    )
}

#[test]
fn random_weights_writes_three_valid_seeded_files() {
    let a = weights_dir("rw-a");
    let b = weights_dir("rw-b");
    for role in ["left", "straight", "right"] {
        let fa = std::fs::read(a.join(format!("{role}.rsuw"))).unwrap();
        let fb = std::fs::read(b.join(format!("{role}.rsuw"))).unwrap();
        assert_eq!(fa, fb, "same seed, same bytes");
        let (code, out, err) = inspect(&a.join(format!("{role}.rsuw")));
        assert_eq!(code, Some(0), "{err}");
        assert!(out.contains(&format!("role           {role}")), "{out}");
        assert!(
            out.contains("trunk.0.weight")
                && out.contains(&format!("[256, {}]", runtime::obs::OBS_DIM))
                && out.contains("attn.out.bias")
        );
        assert!(err.is_empty());
    }
    let left = std::fs::read(a.join("left.rsuw")).unwrap();
    assert_ne!(left, std::fs::read(a.join("right.rsuw")).unwrap());
    let other = tmp("rw-c");
    rsu(&[
        "random-weights",
        "--seed",
        "8",
        "--out",
        other.to_str().unwrap(),
    ]);
    assert_ne!(left, std::fs::read(other.join("left.rsuw")).unwrap());
}

#[test]
fn random_weights_refuses_an_architecture_the_runtime_cannot_run() {
    let dir = tmp("rw-bad");
    let o = rsu(&[
        "random-weights",
        "--seed",
        "1",
        "--out",
        dir.to_str().unwrap(),
        "--hidden",
        "4096",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).starts_with("error: ") && stderr(&o).contains("capacity"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn inspect_names_the_problem_of_each_kind_of_bad_file() {
    let dir = weights_dir("inspect");
    let good = std::fs::read(dir.join("left.rsuw")).unwrap();
    let entry = |i: usize| weights::HEADER_SIZE + i * weights::TABLE_ENTRY_SIZE;
    let reseal = |mut b: Vec<u8>| {
        weights::seal(&mut b);
        b
    };
    let data_at =
        u64::from_le_bytes(good[entry(2) + 48..entry(2) + 56].try_into().unwrap()) as usize;
    let mut cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("empty", vec![], "truncated file"),
        (
            "magic",
            {
                let mut b = good.clone();
                b[0] = b'X';
                b
            },
            "wrong magic",
        ),
        (
            "version",
            {
                let mut b = good.clone();
                b[8] = 9;
                b
            },
            "unsupported format version 9",
        ),
        (
            "truncated",
            good[..good.len() / 2].to_vec(),
            "truncated file",
        ),
        (
            "trailing",
            {
                let mut b = good.clone();
                b.extend([0; 8]);
                b
            },
            "trailing bytes",
        ),
        (
            "checksum",
            {
                let mut b = good.clone();
                b[data_at + 1] ^= 4;
                b
            },
            "checksum mismatch",
        ),
        (
            "role",
            reseal({
                let mut b = good.clone();
                b[32] = 5;
                b
            }),
            "bad header: role = 5",
        ),
        (
            "hash",
            reseal({
                let mut b = good.clone();
                b[24] ^= 1;
                b
            }),
            "observation layout hash",
        ),
        (
            "layout v1",
            reseal({
                let mut b = good.clone();
                b[24..32].copy_from_slice(&runtime::obs::LAYOUT_HASH_V1.to_le_bytes());
                b
            }),
            "trained on observation layout v1 (hash 6cfd3165c26893ff)",
        ),
        (
            "dims",
            reseal({
                let mut b = good.clone();
                b[36] = 100;
                b
            }),
            "observation layout mismatch: obs_dim = 100",
        ),
        (
            "capacity",
            reseal({
                let mut b = good.clone();
                b[68..72].copy_from_slice(&5000u32.to_le_bytes());
                b
            }),
            "over the runtime's capacity",
        ),
        (
            "shape",
            reseal({
                let mut b = good.clone();
                b[entry(0) + 36] = 1;
                b
            }),
            "tensor trunk.0.weight has shape",
        ),
        (
            "outside",
            reseal({
                let mut b = good.clone();
                b[entry(2) + 48 + 6] = 1;
                b
            }),
            "points outside the data region",
        ),
        (
            "overlap",
            reseal({
                let mut b = good.clone();
                let o = b[entry(0) + 48..entry(0) + 56].to_vec();
                b[entry(1) + 48..entry(1) + 56].copy_from_slice(&o);
                b
            }),
            "overlap",
        ),
        (
            "nan",
            reseal({
                let mut b = good.clone();
                b[data_at..data_at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
                b
            }),
            "NaN or infinite value",
        ),
        (
            "unknown",
            reseal({
                let mut b = good.clone();
                b[entry(3)..entry(3) + 4].copy_from_slice(b"zzzz");
                b
            }),
            "unknown tensor",
        ),
    ];
    cases.push(("missing-file", Vec::new(), "No such file"));
    for (label, bytes, want) in cases {
        let path = dir.join(format!("bad-{label}.rsuw"));
        if label != "missing-file" {
            std::fs::write(&path, &bytes).unwrap();
        }
        let (code, out, err) = inspect(&path);
        assert_eq!(code, Some(2), "{label}: exit code; stderr {err}");
        assert!(out.is_empty(), "{label}: nothing on stdout");
        let lines: Vec<&str> = err.lines().collect();
        assert_eq!(lines.len(), 1, "{label}: one line: {err}");
        assert!(lines[0].starts_with("error: "), "{label}: {err}");
        assert!(lines[0].contains(want), "{label}: want {want:?} in {err}");
    }
}

#[test]
fn bench_reports_the_keys_and_zero_allocations() {
    let dir = weights_dir("bench");
    let o = rsu(&[
        "bench",
        "--cavs",
        "3",
        "--ticks",
        "3000",
        "--json",
        "--weights",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for key in [
        "cavs",
        "ticks",
        "p50_us",
        "p99_us",
        "p999_us",
        "max_us",
        "allocations",
    ] {
        assert!(v.get(key).is_some(), "missing {key}: {v}");
    }
    assert_eq!(v["cavs"], 3);
    assert_eq!(v["ticks"], 3000);
    assert_eq!(v["objects"], 40);
    assert_eq!(v["allocations"], 0);
    assert_eq!(v["frees"], 0);
    assert_eq!(v["allocator_counting"], true);
    let (p50, p999, max) = (
        v["p50_us"].as_f64().unwrap(),
        v["p999_us"].as_f64().unwrap(),
        v["max_us"].as_f64().unwrap(),
    );
    assert!(p50 > 0.0 && p50 <= p999 && p999 <= max);
    let bad = rsu(&["bench", "--cavs", "9", "--ticks", "10"]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(stderr(&bad).contains("--cavs must be 1 to 8"));
}

#[test]
fn forward_runs_raw_observations_and_refuses_bad_input() {
    let dir = weights_dir("forward");
    let obs = dir.join("obs.f32");
    let out = dir.join("act.f32");
    let rows: Vec<u8> = (0..5 * runtime::obs::OBS_DIM)
        .flat_map(|i| ((i % 7) as f32 * 0.1).to_le_bytes())
        .collect();
    std::fs::write(&obs, &rows).unwrap();
    let w = dir.join("straight.rsuw");
    let args = [
        "forward",
        "--weights",
        w.to_str().unwrap(),
        "--obs",
        obs.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    let o = rsu(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let acts = std::fs::read(&out).unwrap();
    assert_eq!(acts.len(), 5 * 2 * 4);
    std::fs::write(&obs, &rows[..rows.len() - 3]).unwrap();
    let o = rsu(&args);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("not a whole number of observations"));
    let mut nan = rows.clone();
    nan[8..12].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(&obs, &nan).unwrap();
    let o = rsu(&args);
    assert!(
        stderr(&o).contains("observation 0 has a NaN"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn serve_refuses_bad_set_up_with_one_error_line_each() {
    let w = weights_dir("serve-bad");
    let d = tmp("serve-bad-map");
    let map = d.join("map.json");
    let file = runtime::mapfile::MapFile::of(&runtime::synthetic::cross_map(), 1, "x", 4);
    std::fs::write(&map, file.to_json()).unwrap();
    let bad_map = d.join("bad.json");
    std::fs::write(&bad_map, "{\"format\": \"rsu-map/1\"").unwrap();
    let (w, map, bad_map) = (
        w.to_str().unwrap(),
        map.to_str().unwrap(),
        bad_map.to_str().unwrap(),
    );
    for (args, expect) in [
        (
            vec!["--weights", w, "--map", "/nonexistent/map.json"],
            "/nonexistent/map.json",
        ),
        (vec!["--weights", w, "--map", bad_map], "map file:"),
        (
            vec!["--weights", "/nonexistent", "--map", map],
            "/nonexistent",
        ),
        (
            vec!["--weights", w, "--map", map, "--budget-ms", "150"],
            "budget",
        ),
        (
            vec!["--weights", w, "--map", map, "--period-ms", "nan"],
            "--period-ms",
        ),
        (
            vec!["--weights", w, "--map", map, "--service", "has space"],
            "service prefix",
        ),
    ] {
        let mut a = vec!["serve"];
        a.extend(&args);
        let o = rsu(&a);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        let e = stderr(&o);
        assert!(e.contains("error: ") && e.contains(expect), "{args:?}: {e}");
    }
}
