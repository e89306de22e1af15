//! The V2I channel: messages delayed by a whole number of steps and lost with a probability, and
//! the CAV side of the downlink (newest command wins, watchdog stop); [`Link`] puts both
//! directions and every CAV's receiver together for one episode.

use std::collections::VecDeque;

use runtime::rng::Rng;
use runtime::wire::CavReport;

use crate::config::SimConfig;
use crate::episode::sub_seed;
use crate::world::World;

/// Whole steps of `dt` s that a message with latency `latency_s` s takes: the latency rounded
/// up (a message sent at step `k` arrives at step `k + latency_steps`). The channel's rule, also
/// used by the trainer to delay the offline self-report as the uplink does.
pub fn latency_steps(latency_s: f64, dt: f64) -> u64 {
    (latency_s / dt - 1e-9).ceil().max(0.0) as u64
}

/// One direction of the channel.
#[derive(Clone, Debug)]
pub struct Channel<T> {
    latency_steps: u64,
    loss: f64,
    queue: VecDeque<(u64, T)>,
    rng: Rng,
    /// Messages sent.
    pub sent: u64,
    /// Messages lost.
    pub lost: u64,
}

impl<T: Clone> Channel<T> {
    /// A channel with `latency_s` rounded up to whole steps of `dt`, loss probability `loss`,
    /// and its own random stream.
    pub fn new(latency_s: f64, dt: f64, loss: f64, seed: u64) -> Channel<T> {
        Channel {
            latency_steps: latency_steps(latency_s, dt),
            loss,
            queue: VecDeque::new(),
            rng: Rng::new(seed),
            sent: 0,
            lost: 0,
        }
    }

    /// Sends `msg` at step `now`; it arrives at step `now + latency` unless lost.
    pub fn send(&mut self, now: u64, msg: T) {
        self.sent += 1;
        if self.rng.uniform() < self.loss {
            self.lost += 1;
            return;
        }
        self.queue.push_back((now + self.latency_steps, msg));
    }

    /// Every message due by step `now`, oldest first, removed from the channel.
    pub fn receive(&mut self, now: u64, mut each: impl FnMut(T)) {
        while let Some((due, _)) = self.queue.front() {
            if *due > now {
                break;
            }
            if let Some((_, m)) = self.queue.pop_front() {
                each(m);
            }
        }
    }
}

/// What one CAV does with the commands it receives.
#[derive(Clone, Debug, PartialEq)]
pub struct CavReceiver {
    newest: Option<(u64, [f64; 2])>,
    last_rx_t: f64,
    watchdog_s: f64,
    brake: f64,
    /// Steps on which the watchdog was braking.
    pub watchdog_steps: u64,
}

impl CavReceiver {
    /// A receiver whose watchdog fires after `watchdog_s` without a command and then brakes at
    /// `brake` m/s²; `now` is the time it starts listening.
    pub fn new(watchdog_s: f64, brake: f64, now: f64) -> CavReceiver {
        CavReceiver {
            newest: None,
            last_rx_t: now,
            watchdog_s,
            brake,
            watchdog_steps: 0,
        }
    }

    /// Takes command `cmd` with sequence number `seq`, received at time `t`; an older sequence
    /// number than the newest held is ignored (reordering never rolls a command back).
    pub fn deliver(&mut self, seq: u64, cmd: [f64; 2], t: f64) {
        if self.newest.is_none_or(|(s, _)| seq > s) {
            self.newest = Some((seq, cmd));
            self.last_rx_t = t;
        }
    }

    /// The control to apply at time `t`: the newest command, or the watchdog's stop (braking,
    /// steering held) when nothing has arrived for longer than the watchdog time.
    pub fn control(&mut self, t: f64) -> [f64; 2] {
        if t - self.last_rx_t > self.watchdog_s + 1e-9 {
            self.watchdog_steps += 1;
            return [-self.brake, 0.0];
        }
        match self.newest {
            Some((_, c)) => c,
            None => [0.0, 0.0],
        }
    }

    /// Whether the watchdog is braking at time `t`.
    pub fn watchdog_active(&self, t: f64) -> bool {
        t - self.last_rx_t > self.watchdog_s + 1e-9
    }
}

/// One episode's V2I link: the uplink of the CAVs' self-reports, the downlink of the RSU's
/// commands, and each CAV's receiver. The episode runner and the RL interface each keep one, so
/// a policy meets the same channel in training as when deployed.
#[derive(Clone, Debug)]
pub struct Link {
    uplink: Channel<CavReport>,
    downlink: Channel<(usize, u64, [f64; 2])>,
    receivers: Vec<Option<CavReceiver>>,
    reports: Vec<Option<CavReport>>,
    seq: u64,
}

impl Link {
    /// The link of episode `seed` with `cavs` CAV slots, configured by `cfg.v2i`.
    pub fn new(cfg: &SimConfig, cavs: usize, seed: u64) -> Link {
        let v = &cfg.v2i;
        Link {
            uplink: Channel::new(v.uplink_latency_ms / 1e3, cfg.dt, v.loss, sub_seed(seed, 3)),
            downlink: Channel::new(
                v.downlink_latency_ms / 1e3,
                cfg.dt,
                v.loss,
                sub_seed(seed, 5),
            ),
            receivers: vec![None; cavs],
            reports: vec![None; cavs],
            seq: 0,
        }
    }

    /// The uplink at the world's current step: every CAV on the map sends its self-report
    /// (and starts listening for commands, watchdog and braking from `cfg.v2i`); the RSU keeps
    /// the newest report that has arrived from each. Returns the kept reports of the CAVs that
    /// are on the map and not yet through, in slot order — what the RSU's frame carries.
    pub fn uplink(&mut self, world: &World, cfg: &SimConfig) -> Vec<CavReport> {
        let (step, t) = (world.steps, world.t);
        for (n, rx) in self.receivers.iter_mut().enumerate() {
            let Some(v) = world.cav_vehicle(n) else {
                continue;
            };
            let m = &world.map.movements[v.movement];
            self.uplink.send(
                step,
                CavReport {
                    cav_id: n as u32,
                    object_id: v.id,
                    route_entry: m.entry,
                    route_exit: m.exit,
                    role: m.turn.role() as u8,
                    reserved: 0,
                    steering: v.k.steer as f32,
                },
            );
            if rx.is_none() {
                *rx = Some(CavReceiver::new(
                    cfg.v2i.watchdog_ms / 1e3,
                    cfg.v2i.watchdog_brake_mps2,
                    t,
                ));
            }
        }
        let held = &mut self.reports;
        self.uplink.receive(step, |r| {
            if let Some(slot) = held.get_mut(r.cav_id as usize) {
                *slot = Some(r);
            }
        });
        (0..self.receivers.len())
            .filter_map(|n| {
                self.reports[n]
                    .filter(|_| world.cav_vehicle(n).is_some() && world.cavs[n].exited_at.is_none())
            })
            .collect()
    }

    /// The downlink at step `step` (time `t`): sends each `(slot, command)` whose values are
    /// finite (the RSU sends no command it does not have), then delivers every command due.
    pub fn downlink(
        &mut self,
        step: u64,
        t: f64,
        commands: impl IntoIterator<Item = (usize, [f64; 2])>,
    ) {
        for (n, c) in commands {
            if c.iter().all(|v| v.is_finite()) {
                self.seq += 1;
                self.downlink.send(step, (n, self.seq, c));
            }
        }
        let receivers = &mut self.receivers;
        self.downlink.receive(step, |(n, seq, c)| {
            if let Some(Some(r)) = receivers.get_mut(n) {
                r.deliver(seq, c, t);
            }
        });
    }

    /// The control CAV slot `n` applies at time `t` ([`CavReceiver::control`]); `None` before
    /// it has a receiver (it has not been on the map yet).
    pub fn control(&mut self, n: usize, t: f64) -> Option<[f64; 2]> {
        Some(self.receivers.get_mut(n)?.as_mut()?.control(t))
    }

    /// Steps on which any CAV's watchdog was braking.
    pub fn watchdog_steps(&self) -> u64 {
        self.receivers
            .iter()
            .flatten()
            .map(|r| r.watchdog_steps)
            .sum()
    }

    /// Messages lost in both directions.
    pub fn lost(&self) -> u64 {
        self.uplink.lost + self.downlink.lost
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latency_rounds_up_to_steps_and_loss_drops() {
        let mut c: Channel<u32> = Channel::new(0.05, 0.1, 0.0, 1);
        c.send(0, 7);
        let mut got = Vec::new();
        c.receive(0, |m| got.push(m));
        assert!(got.is_empty());
        c.receive(1, |m| got.push(m));
        assert_eq!(got, vec![7]);
        let mut lossy: Channel<u32> = Channel::new(0.0, 0.1, 0.5, 2);
        for i in 0..1000 {
            lossy.send(i, 1);
        }
        let mut n = 0;
        lossy.receive(1000, |_| n += 1);
        assert_eq!(n + lossy.lost, 1000);
        assert!((400..600).contains(&lossy.lost), "{}", lossy.lost);
    }

    #[test]
    fn watchdog_brakes_after_silence_and_newest_wins() {
        let mut r = CavReceiver::new(0.5, 4.0, 0.0);
        r.deliver(2, [1.0, 0.1], 0.1);
        r.deliver(1, [-9.0, 0.0], 0.2);
        assert_eq!(r.control(0.3), [1.0, 0.1], "older command ignored");
        assert_eq!(r.control(0.6), [1.0, 0.1]);
        assert_eq!(
            r.control(0.7),
            [-4.0, 0.0],
            "silence > 0.5 s: watchdog stop"
        );
        assert!(r.watchdog_active(0.7));
        r.deliver(3, [0.5, 0.0], 0.8);
        assert_eq!(r.control(0.8), [0.5, 0.0]);
    }
}
