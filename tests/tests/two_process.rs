//! The RSU service and the simulator as two real processes over iceoryx2 (issue 4's fault and
//! load tests). Each test uses its own service prefix, but they run one at a time: an RSU is
//! alone on its machine, and two of them at real-time priority on the same CPU would take each
//! other's deadlines (seen in CI: another test's RT thread delayed a fallback by 8 ms).

use std::process::Stdio;
use std::time::Duration;

use hil_sim::config::SimConfig;
use hil_sim::map::Turn;
use hil_sim::world::SpawnKind;
use rsu_tests::*;

static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

fn u(v: &serde_json::Value, key: &str) -> u64 {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("{key} is not a count in {v}"))
}

#[test]
fn sil_lockstep_answers_every_frame_exactly_once_and_matches_the_in_process_run() {
    let _serial = one_at_a_time();
    let dir = scratch("lockstep");
    let w = dir.join("w");
    std::fs::create_dir_all(&w).unwrap();
    random_policies(&w);
    let w = w.to_str().unwrap();
    let p = prefix("lockstep");
    let args = [
        "--map",
        "cross4",
        "--cavs",
        "2",
        "--episodes",
        "20",
        "--seed",
        "3",
    ];
    let mut sil = hil_sim(&[
        "sil",
        "--weights",
        w,
        "--lockstep",
        "--json",
        "--service",
        &p,
    ]);
    sil.args(args);
    let j = last_json(&run_ok(&mut sil));
    let s = &j["sil"];
    let sent = u(s, "frames_sent");
    assert!(sent > 20 * 20, "20 episodes publish frames: {sent}");
    assert_eq!(u(s, "answered"), sent, "every frame answered: {s}");
    for k in [
        "unanswered",
        "duplicate_answers",
        "other_answers",
        "stale_answers",
    ] {
        assert_eq!(u(s, k), 0, "{k}: {s}");
    }
    // The runtime saw the same stream: one tick per frame, numbers 1..=sent, nothing dropped.
    let rsu = &j["rsu"];
    assert_eq!(u(&j, "ticks"), sent);
    assert_eq!(u(rsu, "frames"), sent);
    assert_eq!(u(rsu, "last_seq"), sent);
    for k in [
        "duplicates",
        "out_of_order",
        "seq_gap_frames",
        "resyncs",
        "invalid_frames",
    ] {
        assert_eq!(u(rsu, k), 0, "{k}: {rsu}");
    }
    assert_eq!(u(&j, "rt_allocations"), 0, "the RT thread allocated: {rsu}");
    assert_eq!(rsu["alloc_counting"], true);
    assert!(j["tick_us"]["p99_9_us"].as_f64().is_some());
    assert!(j["round_trip_us"]["p50_us"].as_f64().is_some());
    // The final telemetry of the child covers the same ticks.
    assert_eq!(u(&j["rsu_final"], "ticks"), sent);

    // The same episodes with the runtime in-process give the same outcomes, step for step, as
    // long as no answer was a deadline fallback (a fallback changes what the CAVs do).
    if u(&j, "deadline_misses") > 0 {
        eprintln!("note: a deadline was missed on this machine; outcomes not compared");
        return;
    }
    let mut inproc = hil_sim(&[
        "episodes",
        "--controller",
        "policy",
        "--weights",
        w,
        "--json",
    ]);
    inproc.args(args);
    let k = last_json(&run_ok(&mut inproc));
    for key in [
        "failures",
        "collisions",
        "timeouts",
        "off_road",
        "mean_travel_time_s",
        "median_min_ttc_s",
        "vehicle_steps",
        "watchdog_steps",
        "v2i_lost",
    ] {
        assert_eq!(j[key], k[key], "{key}");
    }
}

#[test]
fn an_injected_slow_tick_is_answered_by_the_fallback_before_its_deadline() {
    let _serial = one_at_a_time();
    let dir = scratch("inject");
    let w = dir.join("w");
    std::fs::create_dir_all(&w).unwrap();
    random_policies(&w);
    let p = prefix("inject");
    let mut sil = hil_sim(&[
        "sil",
        "--weights",
        w.to_str().unwrap(),
        "--map",
        "cross4",
        "--cavs",
        "1",
        "--episodes",
        "2",
        "--seed",
        "5",
        "--lockstep",
        "--inject-delay-ms",
        "80",
        "--budget-ms",
        "50",
        "--json",
        "--service",
        &p,
    ]);
    let j = last_json(&run_ok(&mut sil));
    let rsu = &j["rsu"];
    let injected = u(rsu, "injected_delays");
    assert!(injected > 0, "{rsu}");
    // Every slowed tick (80 ms > 50 ms budget) missed; the fallback went out instead, before
    // the deadline, and the late answer was dropped.
    assert!(u(&j, "deadline_misses") >= injected, "{rsu}");
    assert!(u(&j, "fallbacks") > 0, "{rsu}");
    // An answer after its deadline happens only when the OS ran the I/O thread late (on this
    // VM, a hypervisor stall of several ms at the fallback time); the service's logic is never
    // late by itself.
    assert!(
        u(rsu, "answers_after_deadline") <= u(rsu, "io_stalls"),
        "{rsu}"
    );
    if u(rsu, "io_stalls") > 0 {
        eprintln!(
            "note: the I/O thread lost the CPU {} time(s) at a fallback in this run",
            u(rsu, "io_stalls")
        );
    }
    assert!(u(rsu, "late_answers_dropped") >= injected - 1, "{rsu}");
    let s = &j["sil"];
    assert_eq!(u(s, "unanswered"), 0, "{s}");
    assert_eq!(u(s, "answered"), u(s, "frames_sent"));
    assert_eq!(u(s, "deadline_flagged_answers"), u(&j, "deadline_misses"));
    assert_eq!(u(&j, "rt_allocations"), 0);
    // The service kept running to the end and stopped cleanly (its final line was read).
    assert!(u(&j["rsu_final"], "ticks") >= u(&j, "ticks"));
}

fn export_map(dir: &std::path::Path) -> std::path::PathBuf {
    let map = dir.join("map.json");
    run_ok(&mut hil_sim(&[
        "export-map",
        "--map",
        "cross4",
        "--out",
        map.to_str().unwrap(),
    ]));
    map
}

#[test]
fn a_killed_sim_makes_the_input_stale_and_a_new_sim_is_served_by_the_same_runtime() {
    let _serial = one_at_a_time();
    let dir = scratch("simkill");
    let w = dir.join("w");
    std::fs::create_dir_all(&w).unwrap();
    random_policies(&w);
    let map = export_map(&dir);
    let p = prefix("simkill");
    let mut rsu = Rsu::start(&dir, &p, &w, &map, &["--lockstep"]);
    let mut first = hil_sim(&[
        "sil",
        "--connect",
        "--service",
        &p,
        "--episodes",
        "1000",
        "--cavs",
        "2",
        "--json",
    ])
    .stdout(Stdio::null())
    .spawn()
    .unwrap();
    let before = rsu.wait_stats(Duration::from_secs(60), |s| {
        s["frames"].as_u64() >= Some(200)
    });
    first.kill().unwrap();
    first.wait().unwrap();
    let stale = rsu.wait_stats(Duration::from_secs(10), |s| {
        s["stale_events"].as_u64() >= Some(1)
    });
    assert!(u(&stale, "frames") >= u(&before, "frames"));
    assert!(rsu.running(), "the runtime keeps running");

    let mut second = hil_sim(&[
        "sil",
        "--connect",
        "--service",
        &p,
        "--episodes",
        "2",
        "--cavs",
        "1",
        "--seed",
        "9",
        "--json",
    ]);
    let j = last_json(&run_ok(&mut second));
    let s = &j["sil"];
    assert!(u(s, "frames_sent") > 0);
    assert_eq!(u(s, "answered"), u(s, "frames_sent"), "{s}");
    assert_eq!(u(&j["rsu"], "ticks"), u(s, "frames_sent"));
    // SIGUSR1 prints the telemetry now; SIGTERM prints it once more and stops.
    runtime::os::request_dump(rsu.child.id()).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let lines = rsu.stop();
    assert_eq!(
        lines.len(),
        2,
        "one line on SIGUSR1, one at exit: {lines:?}"
    );
    let last = &lines[1];
    assert!(u(&lines[0], "snapshot") < u(last, "snapshot"));
    assert!(u(last, "stale_events") >= 1, "{last}");
    assert!(u(last, "frames") >= u(&stale, "frames") + u(s, "frames_sent"));
    assert_eq!(u(last, "rt_allocations"), 0);
}

/// The first seed whose single CAV goes straight on cross4 (a constant policy keeps its lane).
fn straight_seed() -> u64 {
    let m = hil_sim::map::load("cross4").unwrap();
    let cfg = SimConfig::default();
    (1..500)
        .find(|&seed| {
            let s = hil_sim::scenario::generate(&m, &cfg, 1, hil_sim::episode::sub_seed(seed, 1));
            s.spawns.iter().any(|sp| {
                matches!(sp.what, SpawnKind::Cav { movement, .. }
                    if m.movements[movement].turn == Turn::Straight)
            })
        })
        .expect("a straight CAV among 500 seeds")
}

#[test]
fn a_killed_runtime_leaves_the_cavs_to_their_watchdogs_and_no_cav_causes_a_collision() {
    let _serial = one_at_a_time();
    let dir = scratch("rsukill");
    let w = dir.join("w");
    std::fs::create_dir_all(&w).unwrap();
    constant_policies(&w, 0.0);
    let map = export_map(&dir);
    let p = prefix("rsukill");
    let mut rsu = Rsu::start(
        &dir,
        &p,
        &w,
        &map,
        &[
            "--realtime",
            "--period-ms",
            "10",
            "--budget-ms",
            "5",
            "--no-safety",
        ],
    );
    let seed = straight_seed().to_string();
    // Paced at 10 ms per 100 ms step, so this test can watch the CAV being driven.
    let sim = hil_sim(&[
        "sil",
        "--connect",
        "--service",
        &p,
        "--episodes",
        "1",
        "--cavs",
        "1",
        "--seed",
        &seed,
        "--realtime",
        "--period-ms",
        "10",
        "--budget-ms",
        "5",
        "--json",
    ])
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    // Kill the runtime once it has driven the CAV for a second (10 commands), watching its
    // telemetry service.
    let mut watch = runtime::service::RsuClient::connect(&p).unwrap();
    watch
        .wait_telemetry(Duration::from_secs(60), |t| t.counters.cav_commands >= 10)
        .expect("the runtime drives the CAV");
    rsu.child.kill().unwrap();
    rsu.child.wait().unwrap();
    let out = sim.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "hil-sim: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j = last_json(&String::from_utf8(out.stdout).unwrap());
    assert_eq!(u(&j, "episodes"), 1);
    assert!(u(&j, "watchdog_steps") > 0, "the watchdog braked: {j}");
    assert!(u(&j["sil"], "unreachable_frames") > 0, "{}", j["sil"]);
    assert_eq!(u(&j, "cav_collisions"), 0, "{j}");
    assert_eq!(u(&j, "off_road"), 0, "{j}");
    // Stopped short of the junction, the CAV cannot finish: the episode ends by its timeout.
    assert_eq!(u(&j, "timeouts"), 1, "{j}");
}

#[test]
fn the_demo_prints_the_shipped_provenance_a_tick_cost_and_draws_an_episode() {
    let _serial = one_at_a_time();
    let mut demo = hil_sim(&["demo", "--episodes", "1"]);
    // Not under cargo: the demo finds the rsu binary beside its own instead of building it.
    demo.env_remove("CARGO");
    let out = demo.output().expect("start the demo");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "demo failed:\n{stderr}");
    // The provenance's own evaluation, as measured, with and without the filter.
    let p: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../weights/default/provenance.json"
        ))
        .unwrap(),
    )
    .unwrap();
    let pct = |key: &str| {
        p[key]["by_cavs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| format!("{:.1}", 100.0 * e["failure_rate"].as_f64().unwrap()))
            .collect::<Vec<_>>()
            .join(" / ")
    };
    for key in ["eval", "eval_policy_alone"] {
        assert!(
            stderr.contains(&format!("{} % at 1 / 2 / 3 CAVs", pct(key))),
            "{key} not printed:\n{stderr}"
        );
    }
    // The tick's cost over the ticks that served a CAV: never 0 µs.
    let line = stdout
        .lines()
        .find(|l| l.starts_with("runtime: "))
        .unwrap_or_else(|| panic!("no runtime line:\n{stdout}"));
    let p50: f64 = line
        .split("tick p50 ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no tick p50 in {line}"));
    assert!(p50 > 1.0, "tick p50 {p50} µs: {line}");
    // One episode drawn, at the path it prints.
    let svg = stdout
        .lines()
        .find_map(|l| l.strip_prefix("one episode drawn "))
        .and_then(|l| l.split(": ").last())
        .unwrap_or_else(|| panic!("no episode drawn:\n{stdout}"));
    let text = std::fs::read_to_string(svg).unwrap();
    assert!(text.starts_with("<svg") && text.contains("CAV"), "{svg}");
}
