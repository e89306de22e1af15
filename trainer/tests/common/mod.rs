//! Helpers shared by the trainer's integration tests: synthetic recordings from hil_sim (the
//! `hil-sim dataset` path) and scratch directories.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use hil_sim::config::SimConfig;
use hil_sim::episode::{self, Setup};
use hil_sim::record::Recording;
use weights::Role;

/// The trivial scene: cross4's configuration with no other road user (no traffic, pedestrians
/// or parked cars; the BEV's false detections stay) and a 20 s timeout.
pub fn trivial_sim() -> SimConfig {
    let mut sim = SimConfig::default();
    sim.traffic.major_rate_vph = 0.0;
    sim.traffic.minor_rate_vph = 0.0;
    sim.pedestrians.rate_per_crosswalk_ph = 0.0;
    sim.scenario.parked_share = 0.0;
    sim.scenario.conflict_share = 0.0;
    sim.scenario.timeout_s = 20.0;
    sim
}

/// A fresh directory for one test.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("trainer-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `secs` of cross4 traffic from `seed`, recorded (the `hil-sim dataset` path), with the role
/// and route of every vehicle's movement.
pub fn simulate(secs: f64, seed: u64) -> (Recording, HashMap<u32, (Role, u8, u8)>) {
    let setup = Setup::new(hil_sim::map::load("cross4").unwrap(), SimConfig::default());
    let sched =
        hil_sim::scenario::background(&setup.map, &setup.cfg, secs, episode::sub_seed(seed, 1));
    let mut world = hil_sim::world::World::new(
        Arc::clone(&setup.map),
        Arc::clone(&setup.info),
        setup.cfg.clone(),
        episode::sub_seed(seed, 4),
    );
    world.load_schedule(sched);
    world.record();
    let mut truth = HashMap::new();
    while world.t < secs {
        world.step(&[]);
        for v in &world.vehicles {
            let m = &setup.map.movements[v.movement];
            truth.insert(v.id, (m.turn.role(), m.entry, m.exit));
        }
    }
    let rec = Recording {
        map: setup.map.name.clone(),
        dt: setup.cfg.dt,
        speed_limit: setup.map.speed_limit,
        tracks: world.take_tracks(),
        collision: None,
    };
    (rec, truth)
}

/// Asserts that a command's captured stderr (not a terminal) shows progress as
/// `hil_sim::progress` does outside one: no carriage return, escape sequence or bar character,
/// and lines starting `LABEL: ` that end in the final one (`LABEL: N/N UNIT in …`), at most
/// `at_most` of them. Other lines (warnings, results) are left alone.
pub fn assert_logged_progress(stderr: &[u8], label: &str, at_most: usize) {
    let stderr = String::from_utf8_lossy(stderr);
    for c in ['\r', '\x1b', '█', '░'] {
        assert!(!stderr.contains(c), "{c:?} in stderr: {stderr:?}");
    }
    let prefix = format!("{label}: ");
    let lines: Vec<&str> = stderr.lines().filter(|l| l.starts_with(&prefix)).collect();
    assert!(
        (1..=at_most).contains(&lines.len()),
        "1 to {at_most} `{prefix}` lines: {stderr}"
    );
    let last = lines[lines.len() - 1];
    let done = last[prefix.len()..].split(' ').next().unwrap_or("");
    assert!(
        last.contains(" in ") && done.split_once('/').is_some_and(|(a, b)| a == b),
        "the final line, all done: {last}"
    );
}
