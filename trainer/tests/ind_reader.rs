//! The inD reader on hil_sim's synthetic recordings (written by `hil_sim::dataset`, as
//! `hil-sim dataset` does), and on each kind of bad data, which must be refused with the file,
//! line and column named.

use std::path::{Path, PathBuf};

use hil_sim::dataset::{write_recording, DatasetMeta};
use hil_sim::record::Recording;
use trainer::ind::{self, IndClass, IndErrorKind};

mod common;
use common::{scratch, simulate};

fn recording() -> Recording {
    simulate(120.0, 3).0
}

fn written(name: &str) -> (PathBuf, Recording) {
    let dir = scratch(name);
    let rec = recording();
    write_recording(&dir, 7, &rec, &DatasetMeta::default()).unwrap();
    (dir, rec)
}

#[test]
fn a_synthetic_recording_reads_back_with_inds_conventions() {
    let (dir, rec) = written("good");
    assert_eq!(ind::recording_ids(&dir).unwrap(), vec![7]);
    let r = ind::read_recording(&dir, 7).unwrap();
    assert_eq!(r.meta.recording_id, 7);
    assert_eq!(r.meta.frame_rate, 25.0);
    assert!((r.meta.speed_limit - rec.speed_limit).abs() < 1e-9);
    assert_eq!(r.tracks.len(), rec.tracks.len());
    let peds = r
        .tracks
        .iter()
        .filter(|t| t.meta.class == IndClass::Pedestrian)
        .count();
    assert!(peds > 0 && peds < r.tracks.len(), "a mix of classes");
    for (t, src) in r.tracks.iter().zip(&rec.tracks) {
        assert_eq!(t.meta.track_id, src.id);
        assert_eq!(t.states.len() as u32, t.meta.num_frames);
        assert!(t.states.windows(2).all(|w| w[1].frame == w[0].frame + 1));
        // At a simulation sample's time the 25 Hz track passes through that sample: position
        // and heading (degrees in the file, radians here).
        for p in src.points.iter().step_by(7) {
            let f = (p.t * 25.0).round();
            if (f / 25.0 - p.t).abs() > 1e-9 {
                continue; // not on a 25 Hz frame
            }
            let s = t.states.iter().find(|s| f64::from(s.frame) == f).unwrap();
            assert!(
                (s.x - p.x).abs() < 1e-3 && (s.y - p.y).abs() < 1e-3,
                "{s:?} vs {p:?}"
            );
            let dh = (s.heading - p.heading).rem_euclid(std::f64::consts::TAU);
            assert!(
                !(1e-4..=std::f64::consts::TAU - 1e-4).contains(&dh),
                "heading {s:?} vs {p:?}"
            );
            let v = (s.vx * s.vx + s.vy * s.vy).sqrt();
            assert!((v - p.speed).abs() < 1e-3, "speed {v} vs {}", p.speed);
        }
    }
}

/// Rewrites one file of a good recording with `edit` and returns the reader's error.
fn refused(name: &str, file: usize, edit: impl FnOnce(&mut Vec<String>)) -> ind::IndError {
    let (dir, _) = written(name);
    let path = ind::paths(&dir, 7)[file].clone();
    let mut lines: Vec<String> = std::fs::read_to_string(&path)
        .unwrap()
        .lines()
        .map(String::from)
        .collect();
    edit(&mut lines);
    std::fs::write(&path, lines.join("\n") + "\n").unwrap();
    ind::read_recording(&dir, 7).unwrap_err()
}

fn col(lines: &[String], name: &str) -> usize {
    lines[0].split(',').position(|c| c == name).unwrap()
}

fn set(lines: &mut [String], line: usize, column: usize, value: &str) {
    let mut f: Vec<String> = lines[line - 1].split(',').map(String::from).collect();
    f[column] = value.into();
    lines[line - 1] = f.join(",");
}

fn ends(e: &ind::IndError, file: &Path) {
    assert!(e.file.ends_with(file.file_name().unwrap()), "{e}");
}

const TRACKS: usize = 2;
const TRACKS_META: usize = 1;
const RECORDING_META: usize = 0;

#[test]
fn each_kind_of_bad_data_names_file_line_and_column() {
    // A missing column.
    let e = refused("missing", TRACKS, |l| {
        l[0] = l[0].replace("xCenter", "xCentre")
    });
    assert_eq!((e.line, e.column), (1, Some("xCenter")));
    assert_eq!(e.kind, IndErrorKind::MissingColumn);
    ends(&e, Path::new("07_tracks.csv"));
    assert!(e
        .to_string()
        .starts_with(&format!("{}:1: column xCenter", e.file.display())));

    // An unparsable number, and NaN.
    let e = refused("unparsable", TRACKS, |l| {
        let c = col(l, "yCenter");
        set(l, 5, c, "5x");
    });
    assert_eq!((e.line, e.column), (5, Some("yCenter")));
    assert_eq!(e.kind, IndErrorKind::Unparsable("5x".into()));
    let e = refused("nan", TRACKS, |l| {
        let c = col(l, "xVelocity");
        set(l, 9, c, "NaN");
    });
    assert_eq!(
        (e.line, e.column, e.kind),
        (9, Some("xVelocity"), IndErrorKind::NonFinite)
    );

    // Frames out of order within a track: swap two consecutive rows.
    let e = refused("order", TRACKS, |l| l.swap(3, 4));
    assert_eq!((e.line, e.column), (5, Some("frame")), "{e}");
    assert!(
        matches!(e.kind, IndErrorKind::FrameOutOfOrder { .. }),
        "{e}"
    );

    // A track id without metadata: drop the first track's meta row.
    let e = refused("nometa", TRACKS_META, |l| {
        l.remove(1);
    });
    assert_eq!((e.line, e.column), (2, Some("trackId")), "{e}");
    assert!(matches!(e.kind, IndErrorKind::TrackWithoutMeta(_)), "{e}");
    ends(&e, Path::new("07_tracks.csv"));

    // An unknown class, a duplicate track, a short row.
    let e = refused("class", TRACKS_META, |l| {
        let c = col(l, "class");
        set(l, 3, c, "tram");
    });
    assert_eq!((e.line, e.column), (3, Some("class")));
    assert_eq!(e.kind, IndErrorKind::UnknownClass("tram".into()));
    let e = refused("dup", TRACKS_META, |l| {
        let r = l[1].clone();
        l.insert(2, r);
    });
    assert_eq!((e.line, e.column), (3, Some("trackId")));
    assert!(matches!(e.kind, IndErrorKind::DuplicateTrack(_)));
    let e = refused("short", TRACKS, |l| {
        let n = l[6].rfind(',').unwrap();
        l[6].truncate(n);
    });
    assert_eq!(e.line, 7);
    assert!(matches!(e.kind, IndErrorKind::FieldCount { .. }), "{e}");

    // A track's rows split, and a row count that disagrees with numFrames.
    let e = refused("split", TRACKS, |l| {
        let first = l.remove(1);
        l.push(first);
    });
    assert!(matches!(e.kind, IndErrorKind::TrackSplit(_)), "{e}");
    assert_eq!(e.column, Some("trackId"));
    let e = refused("count", TRACKS_META, |l| {
        let c = col(l, "numFrames");
        let n: u32 = l[1].split(',').nth(c).unwrap().parse().unwrap();
        set(l, 2, c, &(n + 1).to_string());
    });
    assert_eq!((e.line, e.column), (2, Some("numFrames")), "{e}");
    assert!(matches!(e.kind, IndErrorKind::RowCount { .. }));
    ends(&e, Path::new("07_tracksMeta.csv"));

    // A bad frame rate, and a missing file.
    let e = refused("rate", RECORDING_META, |l| {
        let c = col(l, "frameRate");
        set(l, 2, c, "0");
    });
    assert_eq!(
        (e.line, e.column, e.kind),
        (2, Some("frameRate"), IndErrorKind::BadFrameRate)
    );
    let dir = scratch("absent");
    let e = ind::read_recording(&dir, 3).unwrap_err();
    assert!(matches!(e.kind, IndErrorKind::Io(_)));
    assert!(e.to_string().contains("03_recordingMeta.csv"), "{e}");
}

/// The roles [`trainer::frames::role_of`] gives the vehicles of a synthetic recording agree with
/// the movements hil_sim drove them on; the BEV frames hold every road user present.
#[test]
fn roles_from_paths_match_the_simulated_movements_and_frames_hold_everyone() {
    use trainer::frames;
    let (rec, truth) = simulate(300.0, 5);
    let map_id = hil_sim::map::load("cross4").unwrap().id;
    let dir = scratch("roles");
    write_recording(&dir, 9, &rec, &DatasetMeta::default()).unwrap();
    let r = ind::read_recording(&dir, 9).unwrap();
    // Vehicles that drove their whole path (entered at an arm's start and left at one's end).
    let (mut right, mut none, mut wrong) = (0, 0, Vec::new());
    for t in r.tracks.iter().filter(|t| t.meta.class.is_vehicle()) {
        let Some(&(want, _, _)) = truth.get(&t.meta.track_id) else {
            continue;
        };
        let done = t.states.last().unwrap().frame + 1 < (300.0 * 25.0) as u32;
        if !done {
            continue;
        }
        match frames::role_of(t) {
            Some(got) if got == want => right += 1,
            Some(got) => wrong.push((t.meta.track_id, want, got)),
            None => none += 1,
        }
    }
    assert!(right >= 30, "{right} vehicles labelled");
    assert!(wrong.is_empty(), "mislabelled: {wrong:?}");
    assert!(none * 20 <= right, "{none} without a role against {right}");

    let fs = frames::bev_frames(&r, 0.1, map_id, [0.0, 0.0]);
    assert!(fs.len() > 2_900, "{} frames for 300 s", fs.len());
    for (i, f) in fs.iter().enumerate().step_by(97) {
        assert_eq!(f.seq, i as u64 + 1);
        let t = f.stamp_ns as f64 / 1e9;
        let alive = r
            .tracks
            .iter()
            .filter(|tr| {
                let a = f64::from(tr.states[0].frame) / 25.0;
                let b = f64::from(tr.states.last().unwrap().frame) / 25.0;
                a <= t + 1e-9 && t <= b + 1e-9
            })
            .count();
        assert_eq!(
            f.objects().len(),
            alive.min(runtime::wire::MAX_OBJECTS),
            "frame {i}"
        );
        assert!(f
            .objects()
            .iter()
            .all(|o| o.length > 0.0 && o.quality == 1.0));
    }
}

/// Actions estimated from a synthetic recording's 10 Hz states agree with what the simulated
/// drivers did; each vehicle is matched to the route it drove; its observations, built by the
/// runtime's builder, are finite.
#[test]
fn actions_routes_and_observations_from_a_synthetic_recording() {
    use trainer::{frames, transitions};
    let (rec, truth) = simulate(180.0, 8);
    let map = hil_sim::map::load("cross4").unwrap();
    let routes = map.route_map().unwrap();
    let dir = scratch("transitions");
    write_recording(&dir, 4, &rec, &DatasetMeta::default()).unwrap();
    let r = ind::read_recording(&dir, 4).unwrap();
    let fs = frames::bev_frames(&r, 0.1, map.id, [0.0, 0.0]);
    let k0 = fs[0].stamp_ns as f64 / 1e8;
    let (mut matched, mut tracks, mut errs, mut obs_ok, mut obs_n) = (0, 0, Vec::new(), 0, 0);
    for (t, src) in r.tracks.iter().zip(&rec.tracks) {
        let Some(&(role, entry, exit)) = truth.get(&t.meta.track_id) else {
            continue;
        };
        let states: Vec<_> = frames::resample(t, 25.0, 0.1).into_iter().collect();
        if states.len() < 30 {
            continue;
        }
        let only: Vec<_> = states.iter().map(|p| p.1).collect();
        let got = transitions::match_route(&routes, &only).map(|g| (g.0, g.1));
        // A track that drove its whole path is matched to its route; one cut off by the end of
        // the recording may be undecided, but is never matched to another route.
        let complete = t.states.last().unwrap().frame + 1 < (180.0 * 25.0) as u32;
        if complete {
            tracks += 1;
            matched += usize::from(got == Some((entry, exit)));
        } else {
            assert!(got.is_none() || got == Some((entry, exit)), "{got:?}");
        }
        let (steer, act) =
            transitions::estimate_actions(&only, 0.1, 2.8, &transitions::ActionLimits::default());
        // The simulation's own acceleration at the same times (one sample per 0.1 s step).
        for (k, a) in act.iter().enumerate() {
            let t1 = (states[k].0 + 1) as f64 * 0.1;
            if let Some(p) = src.points.iter().find(|p| (p.t - t1).abs() < 1e-6) {
                if p.accel > -5.9 && p.accel < 2.9 {
                    errs.push((a[0] - p.accel).abs());
                }
            }
        }
        let first = (states[0].0 as f64 - k0).round() as usize;
        for o in transitions::observations(
            &fs,
            first,
            &steer,
            t.meta.track_id,
            (entry, exit),
            role,
            &routes,
        ) {
            obs_n += 1;
            if let Some(o) = o {
                assert!(o.values.iter().all(|v| v.is_finite()));
                obs_ok += 1;
            }
        }
    }
    assert!(tracks > 20, "{tracks} vehicle tracks");
    assert_eq!(
        matched, tracks,
        "every vehicle matched to the route it drove"
    );
    errs.sort_by(f64::total_cmp);
    let median = errs[errs.len() / 2];
    let p95 = errs[errs.len() * 95 / 100];
    eprintln!(
        "{matched} of {tracks} complete tracks matched; acceleration error median {median:.4}, \
         p95 {p95:.4} m/s² over {} steps; {obs_ok} of {obs_n} observations built",
        errs.len()
    );
    assert!(
        median < 0.05 && p95 < 0.5,
        "acceleration error median {median}, p95 {p95} m/s²"
    );
    assert!(
        obs_ok * 10 >= obs_n * 9,
        "{obs_ok} of {obs_n} observations built"
    );
}
