//! Issue 23: the offline stage's observation of a recorded step is the one the deployed RSU
//! builds for the same world state.
//!
//! The deployed side is hil_sim's episode runner with an RSU controller (`rule-bev`): each
//! step the CAV's self-report goes up the V2I uplink (50 ms: one step), the plant's BEV sensor
//! makes the frame, and `runtime::obs` builds the CAV's observation from it — what `rsu serve`
//! and `rsu-train eval` see. The same episode is recorded, and the recording goes through the
//! offline stage (`frames::bev_frames`, `scenes::scenes_of`, `Scene::observe`) with the CAV's
//! track as the scene. The recording is handed over in memory, as the inD files would carry it
//! but without their rounding: written to files, the 10 Hz plant is resampled to inD's 25 Hz
//! and back and rounded to 5 decimals, which alone moves elements by up to 3e-6 on the steps
//! that fall on a 25 Hz frame and 7e-3 on the others.
//!
//! Two things the comparison leaves out, each counted:
//!
//! - The plant records a road user's state in the step that then removes it (a pedestrian at
//!   the end of its crosswalk, a vehicle at the end of its path: `World::step` calls
//!   `record_step` before `remove_finished`), so the RSU never sees that last row. The test
//!   drops it.
//! - A standing vehicle's wheel angle leaves no trace in its headings; the offline angle is held
//!   then ([`trainer::transitions::MIN_STEER_SPEED`]). The steering element is compared at the
//!   steps whose report comes from a state reached by moving.

use std::collections::HashMap;

use hil_sim::config::{BevConfig, SimConfig};
use hil_sim::controllers::{CavInput, Controller, Placement, Sensing};
use hil_sim::episode::{self, Setup};
use hil_sim::map::Map;
use hil_sim::record::{AgentKind, Recording};
use hil_sim::world::MovementInfo;
use runtime::geometry::RouteMap;
use runtime::obs::{self, Observation, OBS_DIM};
use runtime::wire::BevFrame;
use trainer::ind::{IndClass, IndRecording, IndTrack, RecordingMeta, TrackMeta, TrackState};
use trainer::offline::DataConfig;
use trainer::scenes::ObsModel;
use trainer::transitions::{SteeringPhase, MIN_STEER_SPEED};
use trainer::{frames, scenes};

/// Index of the steering element.
const STEERING: usize = 7;
/// The episodes compared.
const SEEDS: std::ops::RangeInclusive<u64> = 1..=12;

/// An RSU controller that also keeps every BEV frame it is given and CAV 0's observation
/// built from it by the runtime, as the RSU builds it.
struct Capture {
    inner: Box<dyn Controller + Send>,
    routes: RouteMap,
    frames: Vec<BevFrame>,
    deployed: HashMap<u64, Observation>,
}

impl Controller for Capture {
    fn name(&self) -> &'static str {
        "capture"
    }
    fn placement(&self) -> Placement {
        self.inner.placement()
    }
    fn sensing(&self) -> Sensing {
        self.inner.sensing()
    }
    fn reset(&mut self, map: &Map) {
        self.inner.reset(map)
    }
    fn reads_objects(&self) -> bool {
        self.inner.reads_objects()
    }
    fn bev_frame(&mut self, frame: &BevFrame) {
        self.inner.bev_frame(frame);
        self.frames.push(*frame);
        let Ok(valid) = obs::validate_frame(frame) else {
            return;
        };
        let Some(k) = frame.cavs().iter().position(|r| r.cav_id == 0) else {
            return;
        };
        let mut o = Observation::ZERO;
        if obs::build(&valid, k, &self.routes, &mut o).is_ok() {
            self.deployed.insert(frame.stamp_ns, o);
        }
    }
    fn act(
        &mut self,
        t: f64,
        map: &Map,
        info: &[MovementInfo],
        cavs: &[CavInput<'_>],
        out: &mut [[f64; 2]],
    ) {
        self.inner.act(t, map, info, cavs, out)
    }
}

/// `rec` as the inD reader would give it, at the plant's own rate and without rounding.
fn in_memory(rec: &Recording, id: u32) -> IndRecording {
    let rate = 1.0 / rec.dt;
    let frame = |t: f64| (t * rate).round() as u32;
    let tracks: Vec<IndTrack> = rec
        .tracks
        .iter()
        .map(|t| IndTrack {
            meta: TrackMeta {
                track_id: t.id,
                initial_frame: frame(t.points[0].t),
                final_frame: frame(t.points[t.points.len() - 1].t),
                num_frames: t.points.len() as u32,
                width: t.width,
                length: t.length,
                class: IndClass::parse(hil_sim::dataset::ind_class(t.kind)).unwrap(),
            },
            states: t
                .points
                .iter()
                .map(|p| TrackState {
                    frame: frame(p.t),
                    x: p.x,
                    y: p.y,
                    heading: p.heading,
                    vx: p.speed * p.heading.cos(),
                    vy: p.speed * p.heading.sin(),
                    ax: 0.0,
                    ay: 0.0,
                })
                .collect(),
        })
        .collect();
    let duration = rec
        .tracks
        .iter()
        .filter_map(|t| t.points.last())
        .fold(0.0, |d: f64, p| d.max(p.t));
    IndRecording {
        meta: RecordingMeta {
            recording_id: id,
            frame_rate: rate,
            speed_limit: rec.speed_limit,
            duration,
        },
        tracks,
    }
}

/// The plant's BEV without noise, misses or false detections, and a lossless V2I link.
fn quiet() -> SimConfig {
    let mut cfg = SimConfig::default();
    cfg.bev.pos_noise_m = 0.0;
    cfg.bev.heading_noise_rad = 0.0;
    cfg.bev.vel_noise_mps = 0.0;
    cfg.bev.detection_prob = 1.0;
    cfg.bev.false_positives_per_frame = 0.0;
    cfg.v2i.loss = 0.0;
    cfg
}

/// One deployed episode with one CAV, recorded.
struct Episode {
    map: Map,
    routes: RouteMap,
    /// The recording, without the rows the RSU never sees (module docs).
    rec: Recording,
    cav: u32,
    frames: Vec<BevFrame>,
    deployed: HashMap<u64, Observation>,
}

fn run(seed: u64, cfg: SimConfig) -> Episode {
    let map = hil_sim::map::load("cross4").unwrap();
    let routes = map.route_map().unwrap();
    let setup = Setup::new(map.clone(), cfg);
    let mut c = Capture {
        inner: hil_sim::controllers::by_name("rule-bev").unwrap(),
        routes: routes.clone(),
        frames: Vec::new(),
        deployed: HashMap::new(),
    };
    let (_, rec) = episode::run(&setup, &mut c, 1, seed, true);
    let mut rec = rec.unwrap();
    let end = rec
        .tracks
        .iter()
        .filter_map(|t| t.points.last())
        .fold(0.0, |d: f64, p| d.max(p.t));
    for t in &mut rec.tracks {
        if t.points.last().is_some_and(|p| p.t < end - 1e-9) {
            t.points.pop();
        }
    }
    rec.tracks.retain(|t| !t.points.is_empty());
    let cav = rec
        .tracks
        .iter()
        .find(|t| t.kind == AgentKind::Cav)
        .unwrap()
        .id;
    Episode {
        map,
        routes,
        rec,
        cav,
        frames: c.frames,
        deployed: c.deployed,
    }
}

/// One compared step: the offline and the deployed observation, and whether the steering
/// angle the report carries was observable offline (module docs).
struct Pair {
    offline: Observation,
    deployed: Observation,
    steer_observable: bool,
}

/// The CAV's scene through the offline stage with `model`, step by step beside the deployed
/// observations (`shift` steps later).
fn pairs(ep: &Episode, model: &ObsModel, shift: u64) -> Vec<Pair> {
    let ind = in_memory(&ep.rec, 1);
    let fs = frames::bev_frames(&ind, 0.1, ep.map.id, ep.map.centre);
    let (list, _) = scenes::scenes_of(&ind, &fs, &ep.routes, 0.1, model);
    let s = list
        .iter()
        .find(|s| s.track_id == ep.cav)
        .expect("the CAV's drive is a scene");
    // The CAV's speed at each step (time in steps), for the steering's observability.
    let speed: HashMap<u64, f64> = ep
        .rec
        .tracks
        .iter()
        .find(|t| t.id == ep.cav)
        .unwrap()
        .points
        .iter()
        .map(|p| ((p.t / 0.1).round() as u64, p.speed))
        .collect();
    let delay = model.report_delay as u64;
    let mut out = Vec::new();
    for k in 0..s.steps() {
        let f = &fs[s.first + k];
        let step = f.stamp_ns / 100_000_000;
        let Some(&deployed) = ep.deployed.get(&(f.stamp_ns + shift * 100_000_000)) else {
            continue;
        };
        let offline = s
            .observe(f, &s.states[k], &[], &ep.routes)
            .expect("the offline observation builds where the deployed one does");
        // The report holds the angle of the state `delay` steps back, which the step into it
        // shows if the CAV moved in that step.
        let j = step - delay;
        let moved = |a: u64, b: u64| {
            let (Some(va), Some(vb)) = (speed.get(&a), speed.get(&b)) else {
                return false;
            };
            0.5 * (va + vb) >= MIN_STEER_SPEED
        };
        out.push(Pair {
            offline,
            deployed,
            steer_observable: j.checked_sub(1).is_some_and(|i| moved(i, j)),
        });
    }
    out
}

/// The BEV model of `cfg`, as the offline data takes it.
fn offline_bev(cfg: &SimConfig) -> BevConfig {
    BevConfig {
        false_positives_per_frame: 0.0,
        ..cfg.bev.clone()
    }
}

#[test]
fn offline_observations_equal_the_deployed_ones_to_1e_6() {
    let (mut compared, mut steering_held, mut held_differs, mut turning) = (0, 0, 0, 0);
    for seed in SEEDS {
        let cfg = quiet();
        let data = DataConfig {
            steering: SteeringPhase::Report,
            report_latency_ms: cfg.v2i.uplink_latency_ms,
            bev: Some(offline_bev(&cfg)),
            ..DataConfig::default()
        };
        let ep = run(seed, cfg);
        let model = data.obs_model(ep.map.centre, 1);
        assert_eq!(model.report_delay, 1, "50 ms is one step");
        let list = pairs(&ep, &model, 0);
        assert!(list.len() > 40, "seed {seed}: {} steps", list.len());
        for (k, p) in list.iter().enumerate() {
            for i in 0..OBS_DIM {
                let d = (p.offline.values[i] - p.deployed.values[i]).abs();
                if i == STEERING && !p.steer_observable {
                    held_differs += usize::from(d > 1e-6);
                    continue;
                }
                assert!(
                    d <= 1e-6,
                    "seed {seed}, step {k}, element {i}: offline {} deployed {}",
                    p.offline.values[i],
                    p.deployed.values[i]
                );
            }
            steering_held += usize::from(!p.steer_observable);
            turning += usize::from(p.deployed.values[STEERING].abs() > 0.05);
        }
        compared += list.len();
    }
    eprintln!(
        "{compared} steps equal to 1e-6 ({turning} with the wheels turned); the steering of \
         {steering_held} from a standing CAV not compared ({held_differs} of them differ)"
    );
    assert!(turning > 200, "{turning} steps with the wheels turned");
    assert!(
        compared - steering_held > 1000,
        "{steering_held} of {compared} held"
    );
}

/// What the reviewer read from the code, measured: before issue 23 the offline observation
/// carried the angle of the next state (estimated from the heading change to it), the deployed
/// one the self-report of the state before, so offline led by two steps; and the recorded
/// frames held road users beyond the BEV's range. The old pipeline is kept as an option for the
/// ablation (`"steering": "next"`, `"bev": null`).
#[test]
fn before_issue_23_the_offline_steering_led_the_deployed_one_by_two_steps() {
    let mut worst = [0.0f32; OBS_DIM];
    let (mut same, mut ahead) = (0.0f32, 0.0f32);
    for seed in SEEDS {
        let ep = run(seed, quiet());
        for p in pairs(&ep, &ObsModel::next_exact(), 0) {
            for (w, (a, b)) in worst
                .iter_mut()
                .zip(p.offline.values.iter().zip(&p.deployed.values))
            {
                *w = w.max((a - b).abs());
            }
            same = same.max((p.offline.values[STEERING] - p.deployed.values[STEERING]).abs());
        }
        for p in pairs(&ep, &ObsModel::next_exact(), 2) {
            let d = p.offline.values[STEERING] - p.deployed.values[STEERING];
            if p.steer_observable {
                ahead = ahead.max(d.abs());
            }
        }
    }
    let differ: Vec<String> = worst
        .iter()
        .enumerate()
        .filter(|(_, w)| **w > 1e-6)
        .map(|(i, w)| format!("{i}: {w:.3}"))
        .collect();
    eprintln!(
        "old pipeline, elements that differ (max |offline − deployed|): {}",
        differ.join(", ")
    );
    eprintln!("steering: against the same step {same:.4}, against two steps later {ahead:.4}");
    assert!(same > 0.03, "the steering differs: {same}");
    assert!(
        ahead * 5.0 < same,
        "two steps later fits: {ahead} vs {same}"
    );
    assert!(
        worst[runtime::obs::CTX_AT + 1] > 0.0,
        "road users beyond range"
    );
}

/// Observations with the BEV model on: the offline frames go through the plant's own sensor
/// function, so their noise, misses and range are the deployed frames'. Measured on the same
/// episode: residuals of both against the recorded truth, and the offline observations noisy,
/// seeded and repeatable.
#[test]
fn the_offline_bev_applies_the_plants_sensor_model() {
    let cfg = SimConfig::default();
    let bev = offline_bev(&cfg);
    // Residuals (x, y, heading, vx, vy) and misses of the non-CAV road users in range.
    #[derive(Default)]
    struct Stats {
        sq: [f64; 5],
        n: usize,
        missed: usize,
        in_range: usize,
        beyond: usize,
    }
    let measure =
        |ep: &Episode, stats: &mut Stats, seen: &BevFrame, truth: &BevFrame, reported: bool| {
            for o in truth.objects() {
                let far = f64::from(o.x - ep.map.centre[0] as f32)
                    .hypot(f64::from(o.y - ep.map.centre[1] as f32))
                    > bev.range_m;
                let got = seen.objects().iter().find(|p| p.id == o.id);
                if far {
                    stats.beyond += usize::from(got.is_some());
                    continue;
                }
                if o.id == ep.cav {
                    assert!(
                        got.is_some() || !reported,
                        "a reporting CAV is never missed"
                    );
                    continue;
                }
                stats.in_range += 1;
                let Some(p) = got else {
                    stats.missed += 1;
                    continue;
                };
                let dh = hil_sim::geom::wrap(f64::from(p.heading) - f64::from(o.heading));
                let r = [
                    f64::from(p.x - o.x),
                    f64::from(p.y - o.y),
                    dh,
                    f64::from(p.vx - o.vx),
                    f64::from(p.vy - o.vy),
                ];
                for (s, x) in stats.sq.iter_mut().zip(r) {
                    *s += x * x;
                }
                stats.n += 1;
            }
        };
    let (mut plant, mut offline) = (Stats::default(), Stats::default());
    for seed in 1..=8 {
        let ep = run(seed, cfg.clone());
        let truth = frames::bev_frames(&in_memory(&ep.rec, 1), 0.1, ep.map.id, ep.map.centre);
        let by_stamp: HashMap<u64, &BevFrame> = truth.iter().map(|f| (f.stamp_ns, f)).collect();
        for (i, f) in ep.frames.iter().enumerate() {
            let Some(t) = by_stamp.get(&f.stamp_ns) else {
                continue;
            };
            let reported = f.cavs().iter().any(|r| r.object_id == ep.cav);
            measure(&ep, &mut plant, f, t, reported);
            let sensed = frames::sense(t, &bev, ep.map.centre, ep.cav, seed << 32 | i as u64);
            measure(&ep, &mut offline, &sensed, t, true);
        }
    }
    let want = [
        bev.pos_noise_m,
        bev.pos_noise_m,
        bev.heading_noise_rad,
        bev.vel_noise_mps,
        bev.vel_noise_mps,
    ];
    for (name, s) in [("plant", &plant), ("offline", &offline)] {
        assert!(s.n > 5000, "{name}: {} detections", s.n);
        assert_eq!(s.beyond, 0, "{name}: nothing beyond the range");
        let miss = s.missed as f64 / s.in_range as f64;
        eprintln!("{name}: {} detections, miss rate {miss:.4}", s.n);
        assert!(
            (miss - (1.0 - bev.detection_prob)).abs() < 0.01,
            "{name}: {miss}"
        );
        for (q, w) in s.sq.iter().zip(want) {
            let sd = (q / s.n as f64).sqrt();
            eprintln!("{name}: residual sd {sd:.4} (configured {w})");
            assert!((sd / w - 1.0).abs() < 0.1, "{name}: sd {sd} vs {w}");
        }
    }
    // Seeded: the same seed gives the same frame, another seed another.
    let ep = run(3, cfg);
    let ind = in_memory(&ep.rec, 1);
    let fs = frames::bev_frames(&ind, 0.1, ep.map.id, ep.map.centre);
    let t = &fs[fs.len() / 2];
    let a = frames::sense(t, &bev, ep.map.centre, ep.cav, 7);
    assert_eq!(
        format!("{a:?}"),
        format!("{:?}", frames::sense(t, &bev, ep.map.centre, ep.cav, 7))
    );
    assert_ne!(
        format!("{a:?}"),
        format!("{:?}", frames::sense(t, &bev, ep.map.centre, ep.cav, 8))
    );
    // The offline observations carry it, repeatably: noisy against the noise-free model's,
    // the same on every call.
    let noisy = DataConfig::default().obs_model(ep.map.centre, 1);
    assert_eq!(
        noisy.bev.as_ref(),
        Some(&bev),
        "the default is the plant's sensor"
    );
    let exact = ObsModel {
        bev: Some(offline_bev(&quiet())),
        ..noisy.clone()
    };
    let scene = |m: &ObsModel| {
        let (list, _) = scenes::scenes_of(&ind, &fs, &ep.routes, 0.1, m);
        list.into_iter().find(|s| s.track_id == ep.cav).unwrap()
    };
    let (sn, se) = (scene(&noisy), scene(&exact));
    assert_eq!((sn.first, sn.steps()), (se.first, se.steps()));
    let mut speed_sq = 0.0;
    for k in 0..sn.steps() {
        let f = &fs[sn.first + k];
        let o = sn.observe(f, &sn.states[k], &[], &ep.routes).unwrap();
        assert_eq!(o, sn.observe(f, &sn.states[k], &[], &ep.routes).unwrap());
        let e = se.observe(f, &se.states[k], &[], &ep.routes).unwrap();
        speed_sq += f64::from((o.values[0] - e.values[0]) * 15.0).powi(2);
    }
    // The ego's own speed carries the velocity noise (about its per-axis sd).
    let sd = (speed_sq / sn.steps() as f64).sqrt();
    eprintln!(
        "ego speed residual sd {sd:.3} m/s over {} steps",
        sn.steps()
    );
    assert!(
        sd > 0.5 * bev.vel_noise_mps && sd < 2.0 * bev.vel_noise_mps,
        "{sd}"
    );
}
