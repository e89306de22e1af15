//! From an inD recording to the RSU's inputs: tracks resampled to the RSU's 10 Hz, each vehicle's
//! role (left / straight / right) from its path, and a [`BevFrame`] per step — the same frames
//! the runtime's observation builder reads in service.
//!
//! - **Resampling** ([`resample`]): a track's states at times `k · dt` inside its span, by linear
//!   interpolation between the two neighbouring inD frames (the heading along the shorter arc).
//! - **Roles** ([`role_of`]): from the net heading change between a vehicle's first and last
//!   state, unwrapped along the track: more than +[`TURN_MIN_DEG`]° is a left turn, less than
//!   −[`TURN_MIN_DEG`]° a right turn, within ±[`STRAIGHT_MAX_DEG`]° straight; anything between,
//!   a track shorter than [`MIN_PATH_M`] or a pedestrian or cyclist has no role. This needs no map,
//!   so it works on real inD, whose maps we do not have.
//! - **Frames** ([`bev_frames`]): every road user present at the step, at most
//!   [`MAX_OBJECTS`] (the nearest to `centre` kept), class from inD's, box from the track's size
//!   (inD gives 0 × 0 for pedestrians and cyclists: [`VRU_EXTENT_M`] then), position noise 0 and
//!   quality 1 (recorded data is taken as ground truth).
//! - **The RSU's sensor** ([`sense`], issue 23): a recorded frame as the deployed BEV would give
//!   it, through hil_sim's sensor model itself ([`hil_sim::sensors::detect`], the function the
//!   plant's frames come from): road users beyond its range left out, misses, and Gaussian
//!   noise on position, heading and velocity, all seeded. Not modelled: false detections
//!   (placing one needs hil_sim's lane map, which the offline stage does not have).

use hil_sim::config::BevConfig;
use hil_sim::sensors::{self, Perceived};
use runtime::rng::Rng;
use runtime::wire::{BevFrame, BevObject, ObjectClass, MAX_OBJECTS};
use weights::Role;

use crate::ind::{IndClass, IndRecording, IndTrack, TrackState};

/// A turn of at least this net heading change, degrees, is a left or right turn.
pub const TURN_MIN_DEG: f64 = 45.0;
/// A net heading change within this, degrees, is straight on.
pub const STRAIGHT_MAX_DEG: f64 = 25.0;
/// Tracks that move less than this, m, get no role.
pub const MIN_PATH_M: f64 = 10.0;
/// Box of a pedestrian or cyclist whose size inD does not give: (length, width), m.
pub const VRU_EXTENT_M: [(f64, f64); 2] = [(0.5, 0.5), (1.8, 0.6)];

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let x = a.rem_euclid(t);
    if x > std::f64::consts::PI {
        x - t
    } else {
        x
    }
}

/// The track's states at times `k · dt` (s) inside its span, as `(k, state)`; `frame_rate` is
/// the recording's (inD: 25 Hz).
pub fn resample(track: &IndTrack, frame_rate: f64, dt: f64) -> Vec<(u64, TrackState)> {
    let s = &track.states;
    let mut out = Vec::new();
    let (Some(first), Some(last)) = (s.first(), s.last()) else {
        return out;
    };
    let t0 = f64::from(first.frame) / frame_rate;
    let t1 = f64::from(last.frame) / frame_rate;
    let mut k = (t0 / dt - 1e-9).ceil().max(0.0) as u64;
    let mut j = 0;
    loop {
        let t = k as f64 * dt;
        if t > t1 + 1e-9 {
            break;
        }
        let f = t * frame_rate;
        while j + 1 < s.len() && f64::from(s[j + 1].frame) <= f {
            j += 1;
        }
        let a = &s[j];
        let st = if j + 1 < s.len() {
            let b = &s[j + 1];
            let u = ((f - f64::from(a.frame)) / f64::from(b.frame - a.frame)).clamp(0.0, 1.0);
            let lerp = |x: f64, y: f64| x + (y - x) * u;
            TrackState {
                frame: a.frame,
                x: lerp(a.x, b.x),
                y: lerp(a.y, b.y),
                heading: wrap(a.heading + wrap(b.heading - a.heading) * u),
                vx: lerp(a.vx, b.vx),
                vy: lerp(a.vy, b.vy),
                ax: lerp(a.ax, b.ax),
                ay: lerp(a.ay, b.ay),
            }
        } else {
            *a
        };
        out.push((k, st));
        k += 1;
    }
    out
}

/// The vehicle's role from its path (module docs), `None` for pedestrians, cyclists, short
/// tracks and paths that are neither clearly straight nor clearly a turn.
pub fn role_of(track: &IndTrack) -> Option<Role> {
    if !track.meta.class.is_vehicle() {
        return None;
    }
    let s = &track.states;
    let mut turned = 0.0;
    let mut path = 0.0;
    for w in s.windows(2) {
        turned += wrap(w[1].heading - w[0].heading);
        path += (w[1].x - w[0].x).hypot(w[1].y - w[0].y);
    }
    if path < MIN_PATH_M {
        return None;
    }
    let deg = turned.to_degrees();
    if deg > TURN_MIN_DEG {
        Some(Role::Left)
    } else if deg < -TURN_MIN_DEG {
        Some(Role::Right)
    } else if deg.abs() <= STRAIGHT_MAX_DEG {
        Some(Role::Straight)
    } else {
        None
    }
}

fn class_of(c: IndClass) -> ObjectClass {
    match c {
        IndClass::Car => ObjectClass::Car,
        IndClass::TruckBus => ObjectClass::TruckBus,
        IndClass::Pedestrian => ObjectClass::Pedestrian,
        IndClass::Bicycle => ObjectClass::Bicycle,
    }
}

/// The BEV frames of a recording at steps of `dt` (s), from the first step with a road user to
/// the last; frame `i` has `seq = i + 1` and `stamp_ns` its time. Objects beyond
/// [`MAX_OBJECTS`] at a step are dropped farthest from `centre` first. CAV reports are left
/// empty: the caller adds the report of the vehicle that plays the CAV.
pub fn bev_frames(rec: &IndRecording, dt: f64, map_id: u32, centre: [f64; 2]) -> Vec<BevFrame> {
    let rate = rec.meta.frame_rate;
    let series: Vec<Vec<(u64, TrackState)>> =
        rec.tracks.iter().map(|t| resample(t, rate, dt)).collect();
    let (Some(k0), Some(k1)) = (
        series.iter().filter_map(|s| s.first()).map(|p| p.0).min(),
        series.iter().filter_map(|s| s.last()).map(|p| p.0).max(),
    ) else {
        return Vec::new();
    };
    let mut frames = Vec::with_capacity((k1 - k0 + 1) as usize);
    let mut at: Vec<(f64, BevObject)> = Vec::new();
    for k in k0..=k1 {
        at.clear();
        for (track, s) in rec.tracks.iter().zip(&series) {
            let Some(first) = s.first() else { continue };
            if k < first.0 || k > first.0 + s.len() as u64 - 1 {
                continue;
            }
            let st = &s[(k - first.0) as usize].1;
            let m = &track.meta;
            let (length, width) = if m.length > 0.0 && m.width > 0.0 {
                (m.length, m.width)
            } else if m.class == IndClass::Bicycle {
                VRU_EXTENT_M[1]
            } else {
                VRU_EXTENT_M[0]
            };
            let o = BevObject {
                id: m.track_id,
                class: class_of(m.class) as u8,
                x: st.x as f32,
                y: st.y as f32,
                heading: st.heading as f32,
                vx: st.vx as f32,
                vy: st.vy as f32,
                length: length as f32,
                width: width as f32,
                pos_std: 0.0,
                quality: 1.0,
                ..BevObject::EMPTY
            };
            at.push(((st.x - centre[0]).hypot(st.y - centre[1]), o));
        }
        at.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.id.cmp(&b.1.id)));
        let mut f = BevFrame::EMPTY;
        f.seq = k - k0 + 1;
        f.stamp_ns = (k as f64 * dt * 1e9).round() as u64;
        f.map_id = map_id;
        for (_, o) in at.iter().take(MAX_OBJECTS) {
            let _ = f.push_object(*o);
        }
        frames.push(f);
    }
    frames
}

/// `frame` (recorded road users as they were) as the RSU's BEV sensor with parameters `cfg`
/// gives it, the junction centre at `centre`: every object, in frame order, through
/// [`hil_sim::sensors::detect`] with draws from a generator seeded with `seed`; object `cav`
/// (the ego, a CAV: its self-report is fused with the detection) is never missed. The header
/// and the CAV reports are kept; false detections are not added (module docs).
pub fn sense(frame: &BevFrame, cfg: &BevConfig, centre: [f64; 2], cav: u32, seed: u64) -> BevFrame {
    let mut rng = Rng::new(seed);
    let mut out = *frame;
    out.object_count = 0;
    for o in frame.objects() {
        let truth = Perceived::from_bev(o);
        if let Some(seen) = sensors::detect(cfg, centre, &truth, o.id == cav, &mut rng) {
            // At most as many objects as the frame had.
            let _ = out.push_object(seen);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ind::TrackMeta;

    fn track(states: &[(u32, f64, f64, f64)], class: IndClass) -> IndTrack {
        IndTrack {
            meta: TrackMeta {
                track_id: 1,
                initial_frame: states[0].0,
                final_frame: states[states.len() - 1].0,
                num_frames: states.len() as u32,
                width: 1.8,
                length: 4.5,
                class,
            },
            states: states
                .iter()
                .map(|&(frame, x, y, h)| TrackState {
                    frame,
                    x,
                    y,
                    heading: h,
                    vx: 1.0,
                    vy: 0.0,
                    ax: 0.0,
                    ay: 0.0,
                })
                .collect(),
        }
    }

    #[test]
    fn resampling_interpolates_inside_the_span_only() {
        // Frames 3..=8 at 25 Hz: 0.12 s to 0.32 s; 10 Hz steps 2 (0.2 s) and 3 (0.3 s).
        let t = track(
            &[
                (3, 0.0, 0.0, 3.1),
                (4, 1.0, 0.0, -3.1),
                (5, 2.0, 0.0, -3.1),
                (6, 3.0, 0.0, -3.1),
                (7, 4.0, 0.0, -3.1),
                (8, 5.0, 0.0, -3.1),
            ],
            IndClass::Car,
        );
        let r = resample(&t, 25.0, 0.1);
        assert_eq!(r.iter().map(|p| p.0).collect::<Vec<_>>(), vec![2, 3]);
        assert!((r[0].1.x - 2.0).abs() < 1e-9, "frame 5 exactly: {:?}", r[0]);
        assert!((r[1].1.x - 4.5).abs() < 1e-9, "between frames 7 and 8");
        // Headings across ±π interpolate along the short arc.
        let h = track(&[(0, 0.0, 0.0, 3.1), (5, 1.0, 0.0, -3.1)], IndClass::Car);
        let r = resample(&h, 25.0, 0.1);
        assert!(r[0].1.heading.abs() > 3.0 && r[0].1.heading.abs() <= std::f64::consts::PI);
        assert!(resample(&track(&[(0, 0.0, 0.0, 0.0)], IndClass::Car), 25.0, 0.1).len() == 1);
    }

    #[test]
    fn roles_come_from_the_net_heading_change() {
        let arc = |deg: f64| -> Vec<(u32, f64, f64, f64)> {
            (0..=40)
                .map(|i| {
                    let u = f64::from(i) / 40.0;
                    let h = (deg * u).to_radians() + 3.0;
                    (i, 0.5 * f64::from(i), 0.0, h)
                })
                .collect()
        };
        assert_eq!(role_of(&track(&arc(90.0), IndClass::Car)), Some(Role::Left));
        assert_eq!(
            role_of(&track(&arc(-85.0), IndClass::TruckBus)),
            Some(Role::Right)
        );
        assert_eq!(
            role_of(&track(&arc(5.0), IndClass::Car)),
            Some(Role::Straight)
        );
        assert_eq!(
            role_of(&track(&arc(35.0), IndClass::Car)),
            None,
            "ambiguous"
        );
        assert_eq!(role_of(&track(&arc(90.0), IndClass::Pedestrian)), None);
        let short: Vec<_> = arc(90.0)
            .into_iter()
            .map(|(f, x, y, h)| (f, x / 10.0, y, h))
            .collect();
        assert_eq!(role_of(&track(&short, IndClass::Car)), None, "2 m of path");
    }
}
