//! Prints every failed episode of a controller with what happened: the collision's parties, their
//! movements, speeds, whether the other party drove without yielding and how long the CAV's own
//! sensors had seen it, and the parties' last 3 s; or where a timed-out CAV stood, and what held
//! it (a human driver ahead yielding at the stop line, the junction, other), with a count of
//! the timeouts by that at the end.
//!
//! `cargo run --release -p hil_sim --example failures -- CONTROLLER EPISODES [MAP] [CAVS] [empty] [from=S]`
//! (`empty`: no background traffic or pedestrians, as the online curriculum's first stage;
//! seeds `S..S+EPISODES`, from 1 unless `from=S`: analyse on seeds other than Table I's).
//!
//! CONTROLLER is `rule`, `rule-bev`, `aim`, or `policy:DIR` (the runtime in-process on the weight
//! files in DIR, safety filter on) or `policy-raw:DIR` (filter off).

use hil_sim::config::SimConfig;
use hil_sim::episode::{self, Outcome, Setup};
use hil_sim::record::AgentKind;
use hil_sim::{controllers, map};

fn main() {
    let all: Vec<String> = std::env::args().collect();
    let from: u64 = all
        .iter()
        .find_map(|s| s.strip_prefix("from="))
        .map_or(1, |s| {
            s.parse().unwrap_or_else(|_| panic!("from={s}: not a seed"))
        });
    let args: Vec<String> = all
        .into_iter()
        .filter(|s| !s.starts_with("from="))
        .collect();
    let name = args.get(1).map(String::as_str).unwrap_or("rule");
    let n: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(100);
    let map_name = args.get(3).map(String::as_str).unwrap_or("cross4");
    let cavs: usize = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(1);
    let m = map::load(map_name).unwrap_or_else(|e| panic!("{e}"));
    let empty = args.get(5).map(String::as_str) == Some("empty");
    let cfg = SimConfig::default().with_traffic_scaled(if empty { 0.0 } else { 1.0 });
    let setup = Setup::new(m.clone(), cfg);
    let mut ctl: Box<dyn controllers::Controller + Send> = match name.split_once(':') {
        Some((kind @ ("policy" | "policy-raw"), dir)) => Box::new(
            hil_sim::sil::InProcess::load(&m, dir.as_ref(), kind == "policy")
                .unwrap_or_else(|e| panic!("{e}")),
        ),
        _ => controllers::by_name(name).unwrap_or_else(|| panic!("no controller {name}")),
    };
    // Timeouts by what holds the CAVs at the end (see `hold`).
    let mut kinds = std::collections::BTreeMap::<&str, u32>::new();
    for seed in from..from + n {
        let mut state = String::new();
        let mut held = "other";
        let (r, rec) = episode::run_inspect(&setup, ctl.as_mut(), cavs, seed, true, |w| {
            held = hold(w);
            // Who is near the junction at the end, and why the human drivers there wait.
            for (i, v) in w.vehicles.iter().enumerate() {
                let m = &w.map.movements[v.movement];
                if v.s - m.s_entry > -15.0 && v.s < m.s_exit {
                    state +=
                        &format!(
                        "\n    #{} {:?} {}->{} s-entry={:.1} v={:.1} waits(yield, exit, zone)={:?}",
                        v.id, v.kind, m.entry, m.exit, v.s - m.s_entry, v.k.speed, w.wait_reasons(i)
                    );
                }
            }
            // What stands within 12 m of each CAV (a CAV held back far from the junction).
            for cav in w.vehicles.iter().filter(|v| v.kind == AgentKind::Cav) {
                let near = |c: [f64; 2]| hil_sim::geom::dist(c, cav.k.pos) < 12.0;
                for v in w
                    .vehicles
                    .iter()
                    .filter(|v| v.id != cav.id && near(v.k.pos))
                {
                    state += &format!(
                        "\n    near CAV #{}: #{} {:?} at ({:.1}, {:.1}) v={:.1}",
                        cav.id, v.id, v.kind, v.k.pos[0], v.k.pos[1], v.k.speed
                    );
                }
                for (id, b) in w.parked.iter().filter(|(_, b)| near(b.c)) {
                    state += &format!(
                        "\n    near CAV #{}: parked #{id} at ({:.1}, {:.1})",
                        cav.id, b.c[0], b.c[1]
                    );
                }
                for p in w.peds.iter().filter(|p| near(p.pos)) {
                    state += &format!(
                        "\n    near CAV #{}: walker #{} at ({:.1}, {:.1})",
                        cav.id, p.id, p.pos[0], p.pos[1]
                    );
                }
            }
            for p in &w.peds {
                state += &format!(
                    "\n    walker #{} crosswalk {} u={:.2} walking={} at ({:.1}, {:.1})",
                    p.id, p.crosswalk, p.u, p.walking, p.pos[0], p.pos[1]
                );
                let ahead = hil_sim::geom::add(
                    p.pos,
                    hil_sim::geom::scale(hil_sim::geom::unit(p.heading), 1.2),
                );
                let probe = hil_sim::geom::Obb {
                    c: ahead,
                    heading: p.heading,
                    hl: 0.9,
                    hw: 0.15,
                };
                for v in w.vehicles.iter().filter(|v| v.obb().overlaps(&probe)) {
                    state += &format!(" held up by #{}", v.id);
                }
                for (id, b) in w.parked.iter().filter(|(_, b)| b.overlaps(&probe)) {
                    state += &format!(" held up by parked #{id} at ({:.1}, {:.1})", b.c[0], b.c[1]);
                }
            }
        });
        if r.outcome == Outcome::Success {
            continue;
        }
        print!("seed {seed}: {:?} at t={:.1}", r.outcome, r.sim_time);
        if let Some(c) = r.collision {
            print!(
                " {} movements {:?} speeds [{:.1}, {:.1}] non-yielding {:?} seen for {:?} s",
                c.pair(),
                c.movements,
                c.speeds[0],
                c.speeds[1],
                c.non_yielding,
                c.seen_for_s.map(|s| (s * 10.0).round() / 10.0)
            );
            // The last 3 s of both parties: who braked, who drifted.
            if let Some((col, rec)) = rec.as_ref().and_then(|r| Some((r.collision?, r))) {
                for id in [col.a, col.b] {
                    let Some(tr) = rec.tracks.iter().find(|t| t.id == id) else {
                        continue;
                    };
                    print!("\n    #{id} {:?}:", tr.kind);
                    let last = tr.points.len().saturating_sub(1);
                    let step = (0.5 / rec.dt).round().max(1.0) as usize;
                    for q in tr
                        .points
                        .iter()
                        .enumerate()
                        .filter(|(k, q)| (last - k) % step == 0 && q.t > col.t - 3.05)
                        .map(|(_, q)| q)
                    {
                        print!(
                            " [{:.1}: ({:.1}, {:.1}) h={:.0}° v={:.1} a={:.1}]",
                            q.t - col.t,
                            q.x,
                            q.y,
                            q.heading.to_degrees(),
                            q.speed,
                            q.accel
                        );
                    }
                }
            }
        } else if let Some(rec) = rec {
            for tr in rec.tracks.iter().filter(|t| t.kind == AgentKind::Cav) {
                if let (Some(p0), Some(p)) = (tr.points.first(), tr.points.last()) {
                    print!(
                        " | CAV from ({:.0}, {:.0}) now at ({:.1}, {:.1}) v={:.1} a={:.2}",
                        p0.x, p0.y, p.x, p.y, p.speed, p.accel
                    );
                    // When it last moved, and how far from the junction's centre it stopped.
                    let moving = tr.points.iter().rposition(|q| q.speed > 0.1);
                    if let Some(k) = moving {
                        print!(
                            " stopped since t={:.1} at r={:.1} m",
                            tr.points[k].t,
                            p.x.hypot(p.y)
                        );
                    }
                }
            }
        }
        if r.outcome == Outcome::Timeout {
            *kinds.entry(held).or_default() += 1;
            print!(" [{held}]{state}");
        }
        println!();
    }
    println!("timeouts by what holds the CAVs at the end: {kinds:?}");
}

/// What holds a timed-out episode's CAVs at its end: `queue behind a yielding driver` if one of
/// them stands behind a human driver in its lane who waits at the stop line to yield (the
/// main road's stream leaves no gap), else `standing in the junction` if one stands past its
/// entry, else `other` (CAVs still moving, or held by something else).
fn hold(w: &hil_sim::world::World) -> &'static str {
    let standing_cavs = w
        .vehicles
        .iter()
        .filter(|v| v.kind == AgentKind::Cav && v.k.speed < 0.5);
    let mut in_junction = false;
    for cav in standing_cavs {
        let mc = &w.map.movements[cav.movement];
        let to_entry = mc.s_entry - cav.s;
        if to_entry < 0.0 && cav.s < mc.s_exit {
            in_junction = true;
            continue;
        }
        let yielding_ahead = w.vehicles.iter().enumerate().any(|(i, v)| {
            let m = &w.map.movements[v.movement];
            v.kind != AgentKind::Cav
                && m.in_lane == mc.in_lane
                && m.s_entry - v.s < to_entry
                && v.k.speed < 0.5
                && w.wait_reasons(i).is_some_and(|(yields, _, _)| yields)
        });
        if yielding_ahead {
            return "queue behind a yielding driver";
        }
    }
    if in_junction {
        "standing in the junction"
    } else {
        "other"
    }
}
