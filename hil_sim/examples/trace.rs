//! Traces one episode of the runtime in-process, tick by tick for one CAV (CAV 0 unless `cav=K`): its pose, speed and
//! progress, the policy's command without the safety filter (`raw`), the policy's acceleration
//! on the same frame with every road user but the CAVs removed (`alone`), the command sent
//! (filter on), whether the filter replaced it (`OVERRIDE`) and whether it left a conflict alone
//! that braking could neither avoid nor put off (`UNAVOIDABLE`, counted over all CAVs since the
//! last printed tick); for either, the road users within 30 m as the RSU perceived them.
//!
//! `cargo run --release -p hil_sim --example trace -- WEIGHTS_DIR SEED [MAP] [CAVS] [EVERY] [empty] [cav=K]`
//!
//! EVERY prints one tick in that many (default 10, one per second); `empty`: no background
//! traffic or pedestrians (parked cars stay), as the online curriculum's first stage.

use hil_sim::config::SimConfig;
use hil_sim::controllers::{CavInput, Controller, Placement, Sensing};
use hil_sim::episode::{self, Setup};
use hil_sim::map::{self, Map};
use hil_sim::sil::{FilterStats, InProcess};
use hil_sim::world::MovementInfo;
use runtime::wire::{flags, BevFrame, CavCommand, CommandFrame};
use std::sync::atomic::Ordering;
use std::sync::Arc;

/// The runtime three times over on each frame: filter on (drives the CAVs), filter off, and
/// filter off on the CAVs alone.
struct Traced {
    on: InProcess,
    off: InProcess,
    alone: InProcess,
    frame: BevFrame,
    fresh: bool,
    tick: u64,
    every: u64,
    named: bool,
    /// The traced CAV's index.
    cav: usize,
    /// What the filter-on core did, and its unavoidable count at the last printed tick.
    stats: Arc<FilterStats>,
    unavoidable: u64,
}

impl Controller for Traced {
    fn name(&self) -> &'static str {
        "policy"
    }
    fn placement(&self) -> Placement {
        Placement::Rsu
    }
    fn sensing(&self) -> Sensing {
        Sensing::Bev
    }
    fn reset(&mut self, _map: &Map) {
        self.fresh = false;
    }
    fn reads_objects(&self) -> bool {
        false
    }
    fn bev_frame(&mut self, frame: &BevFrame) {
        self.on.bev_frame(frame);
        self.off.bev_frame(frame);
        self.frame = *frame;
        let mut alone = *frame;
        alone.object_count = 0;
        for o in frame.objects() {
            if frame.cavs().iter().any(|r| r.object_id == o.id) {
                // Fewer objects than the frame had: always room.
                let _ = alone.push_object(*o);
            }
        }
        self.alone.bev_frame(&alone);
        self.fresh = true;
    }
    fn act(
        &mut self,
        t: f64,
        _map: &Map,
        _info: &[MovementInfo],
        cavs: &[CavInput<'_>],
        out: &mut [[f64; 2]],
    ) {
        for (c, o) in cavs.iter().zip(out.iter_mut()) {
            let find = |f: &CommandFrame| -> Option<CavCommand> {
                f.commands()
                    .iter()
                    .find(|m| m.cav_id == c.index as u32)
                    .copied()
            };
            let (Some(sent), true) = (find(self.on.answer()), self.fresh) else {
                *o = [f64::NAN; 2];
                continue;
            };
            *o = [f64::from(sent.accel), f64::from(sent.steer_rate)];
            if c.index != self.cav {
                continue;
            }
            if !self.named {
                self.named = true;
                println!("CAV {}: movement {}", c.index, c.movement);
            }
            if !self.tick.is_multiple_of(self.every) {
                continue;
            }
            let raw = find(self.off.answer()).map_or([f32::NAN; 2], |m| [m.accel, m.steer_rate]);
            let alone = find(self.alone.answer()).map_or(f32::NAN, |m| m.accel);
            let replaced = sent.flags & flags::SAFETY_OVERRIDE != 0;
            // Summed over the CAVs: exact for one CAV, a hint for more.
            let unavoidable = self.stats.unavoidable.load(Ordering::Relaxed);
            let left_alone = unavoidable > self.unavoidable;
            self.unavoidable = unavoidable;
            println!(
                "t={t:6.1} pos=({:6.1},{:6.1}) v={:4.1} s={:6.1} raw=({:5.2},{:5.2}) alone={alone:5.2} \
                 sent=({:5.2},{:5.2}){}{}",
                c.k.pos[0],
                c.k.pos[1],
                c.k.speed,
                c.s,
                raw[0],
                raw[1],
                sent.accel,
                sent.steer_rate,
                if replaced { " OVERRIDE" } else { "" },
                if left_alone { " UNAVOIDABLE" } else { "" }
            );
            if replaced || left_alone {
                for b in self.frame.objects() {
                    let d = (f64::from(b.x) - c.k.pos[0]).hypot(f64::from(b.y) - c.k.pos[1]);
                    if d < 30.0 && b.id != c.id {
                        println!(
                            "    object {} class {} at ({:.1}, {:.1}) heading {:.2} velocity ({:.1}, {:.1})",
                            b.id, b.class, b.x, b.y, b.heading, b.vx, b.vy
                        );
                    }
                }
            }
        }
        self.tick += 1;
        self.fresh = false;
    }
}

fn main() -> anyhow::Result<()> {
    let all: Vec<String> = std::env::args().collect();
    let usage = "usage: trace WEIGHTS_DIR SEED [MAP] [CAVS] [EVERY] [empty] [cav=K]";
    let empty = all.iter().any(|s| s == "empty");
    let cav = match all.iter().find_map(|s| s.strip_prefix("cav=")) {
        Some(k) => k
            .parse()
            .map_err(|_| anyhow::anyhow!("cav={k}: not an index; {usage}"))?,
        None => 0,
    };
    let a: Vec<&String> = all
        .iter()
        .filter(|s| *s != "empty" && !s.starts_with("cav="))
        .collect();
    let dir = std::path::Path::new(a.get(1).ok_or_else(|| anyhow::anyhow!(usage))?);
    let seed: u64 = a
        .get(2)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| anyhow::anyhow!(usage))?;
    let m = map::load(a.get(3).map_or("cross4", |s| s.as_str()))?;
    let cavs: usize = a.get(4).and_then(|s| s.parse().ok()).unwrap_or(1);
    let every: u64 = a.get(5).and_then(|s| s.parse().ok()).unwrap_or(10).max(1);
    let stats = Arc::new(FilterStats::default());
    let mut ctl = Traced {
        on: InProcess::load(&m, dir, true)?.with_stats(stats.clone()),
        off: InProcess::load(&m, dir, false)?,
        alone: InProcess::load(&m, dir, false)?,
        frame: BevFrame::EMPTY,
        fresh: false,
        tick: 0,
        every,
        named: false,
        cav,
        stats,
        unavoidable: 0,
    };
    let cfg = SimConfig::default().with_traffic_scaled(if empty { 0.0 } else { 1.0 });
    let setup = Setup::new(m.clone(), cfg);
    let (r, _) = episode::run_inspect(&setup, &mut ctl, cavs, seed, false, |_| {});
    println!("outcome: {:?}", r.outcome);
    Ok(())
}
