//! Writes a [`Recording`] as one recording of the inD drone dataset (Bock et al., "The inD Dataset:
//! A Drone Dataset of Naturalistic Road User Trajectories at German Intersections", IEEE IV 2020;
//! ika RWTH Aachen / levelXdata), so that the trainer reads synthetic and real recordings with the
//! same loader.
//!
//! # Files
//!
//! One recording `NN` is three CSV files with a header row, comma-separated, no quoting:
//!
//! * `NN_recordingMeta.csv`: one row, the columns of [`RECORDING_META_COLUMNS`];
//! * `NN_tracksMeta.csv`: one row per track, [`TRACKS_META_COLUMNS`];
//! * `NN_tracks.csv`: one row per track and frame, [`TRACKS_COLUMNS`], grouped by track
//!   (ascending `trackId`), frames ascending within a track.
//!
//! `NN` is the recording id with at least two digits (`07`, `32`, `123`).
//!
//! # Conventions (what a reader of real inD expects)
//!
//! * Frames at 25 Hz; frame `k` is time `k / 25` s ([`FRAME_RATE_HZ`]). `initialFrame` and
//!   `finalFrame` are inclusive, `numFrames = finalFrame − initialFrame + 1`, and
//!   `trackLifetime = frame − initialFrame` (0 on a track's first row).
//! * `xCenter`, `yCenter`: box centre in metres in the recording's local frame (x east, y north);
//!   the frame's origin is at UTM (`xUtmOrigin`, `yUtmOrigin`). The map frame of `hil_sim` is used
//!   as is.
//! * `heading`: degrees in `[0, 360)`, counter-clockwise from +x (east), i.e. the radian heading
//!   of [`TrackPoint::heading`] converted to degrees and wrapped.
//! * `xVelocity`, `yVelocity`, `xAcceleration`, `yAcceleration`: m/s and m/s² in the local frame;
//!   `lonVelocity`, `latVelocity`, `lonAcceleration`, `latAcceleration`: the same vectors in the
//!   road user's frame (longitudinal along the heading, lateral to its left).
//! * `width`, `length`: m. inD gives `0.0` for vulnerable road users (pedestrians, cyclists), whose
//!   boxes it does not measure; [`VruExtent`] chooses between that and keeping the simulated size.
//! * `class`: `car`, `truck_bus`, `pedestrian` or `bicycle` ([`ind_class`]). A CAV is a `car`.
//! * `speedLimit`: m/s. `duration`: s. `numVRUs` counts pedestrians and cyclists, `numVehicles`
//!   the others.
//!
//! # Sources
//!
//! The column lists and their order agree in two independent readers/writers of the real files:
//! `toolkit/loaders/loader_ind.py` of crowdbotp/OpenTraj (names passed to `pandas.read_csv` for
//! all three files) and `scripts/opendd_conversion.py` of uoe-agents/OGRIT (writes openDD data "with
//! the same columns as those provided in the InD dataset": heading as `rad2deg` of the UTM angle,
//! `trackLifetime = frame − initialFrame`, `numFrames = finalFrame − initialFrame + 1`). The
//! reference reader, `src/tracks_import.py` of ika-rwth-aachen/drone-dataset-tools, groups
//! `tracks.csv` by `trackId`, converts `heading` with `np.deg2rad`, builds boxes only for tracks
//! with non-zero `width` and `length` ("for vulnerable road users, no bounding box is given") and
//! negates `yCenter` and `heading` for image coordinates (so y points north and the heading is
//! counter-clockwise). The parser `tactics2d/dataset_parser/parse_levelx.py` of WoodOxen/tactics2d
//! takes frames at 25 Hz (40 ms each), heading × 2π / 360, and the classes `car`, `truck_bus`,
//! `bicycle`, `pedestrian`; a loader's docstring that copies inD's `tracksMeta` field table gives
//! the same class set, the units and "0.0 for VRUs" for `width` and `length`. `startTime` is
//! written as the hour of the day the recording started: the sources above name the field but
//! none states its unit.
//!
//! # Resampling
//!
//! A recording is sampled at the simulation step ([`Recording::dt`], typically 0.1 s), inD at
//! 25 Hz. Each track is resampled onto the frames from `round(25 · t_first)` to
//! `round(25 · t_last)`: inside the track's time span by linear interpolation between the two
//! neighbouring samples (position, speed, acceleration, yaw rate; the heading along the shorter
//! arc of the circle), and at the ends, which can lie up to half a frame (20 ms) outside the span,
//! by dead reckoning from the end sample with its speed, heading, acceleration and yaw rate. No
//! sample is dropped and no frame is invented farther than 20 ms from a sample. Linear
//! interpolation cuts corners: on a curve of radius R driven at v with a 0.1 s step the position
//! error is at most about (0.1 v)² / (8 R), 1 cm at 10 m/s on a 12 m radius.
//!
//! From the interpolated state (speed v along heading ψ, acceleration a, yaw rate ω) the
//! derived columns are `xVelocity = v cos ψ`, `yVelocity = v sin ψ`,
//! `xAcceleration = a cos ψ − v ω sin ψ`, `yAcceleration = a sin ψ + v ω cos ψ`, and their
//! projections onto the road user's axes (`lonVelocity = v`, `latVelocity = 0`,
//! `lonAcceleration = a`, `latAcceleration = v ω`, up to rounding): the plant's road users do not
//! slip sideways. Pedestrians and cyclists have their heading along their velocity (a negative
//! speed turns the heading round by π), as inD derives a VRU's heading from its motion; vehicles
//! keep their body heading and a negative `lonVelocity` when reversing.
//!
//! # Output
//!
//! Deterministic: the same recording gives the same bytes. Real numbers are written with a fixed
//! number of decimals (5 for positions, headings, velocities, accelerations and sizes: 10 µm,
//! far below inD's stated ~10 cm accuracy), never in exponent form, and `-0` as `0`.
//!
//! Bad input is an error, never a panic or a silently shortened file: a non-finite or negative
//! value, an empty recording or track, time going backwards, a gap in a track or a duplicate track
//! id each give an [`InvalidRecording`] that names the track and sample, wrapped in a
//! [`DatasetError`] with the path of the file it was meant for. Everything is checked and
//! formatted before any file is created, and the three files are written under temporary names
//! (`NN_tracks.csv.tmp`, …) and renamed into place only when all three are on disk, so invalid
//! input or a failed write leaves the directory as it was. Only a failing rename, the last step,
//! can leave a mix of new and earlier files; the temporary files are removed on every error.
//!
//! # Example
//!
//! ```
//! use hil_sim::dataset::{format_recording, DatasetMeta};
//! use hil_sim::record::{AgentKind, Recording, Track, TrackPoint};
//!
//! let points = (0..=10)
//!     .map(|k| {
//!         let t = 0.1 * k as f64;
//!         TrackPoint { t, x: 10.0 * t, y: 0.0, heading: 0.0, speed: 10.0, accel: 0.0, yaw_rate: 0.0 }
//!     })
//!     .collect();
//! let rec = Recording {
//!     map: "cross4".into(),
//!     dt: 0.1,
//!     speed_limit: 13.9,
//!     tracks: vec![Track { id: 0, kind: AgentKind::Car, length: 4.6, width: 1.9, points }],
//!     collision: None,
//! };
//! let csv = format_recording(7, &rec, &DatasetMeta::default()).unwrap();
//! assert!(csv.tracks.starts_with("recordingId,trackId,frame,trackLifetime,xCenter,"));
//! // 0 s ..= 1 s at 25 Hz: 26 frames, plus the header.
//! assert_eq!(csv.tracks.lines().count(), 27);
//! ```

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::geom;
use crate::record::{AgentKind, Recording, Track, TrackPoint};

/// inD's frame rate, Hz.
pub const FRAME_RATE_HZ: f64 = 25.0;

/// The columns of `NN_recordingMeta.csv`, in order.
pub const RECORDING_META_COLUMNS: [&str; 15] = [
    "recordingId",
    "locationId",
    "frameRate",
    "speedLimit",
    "weekday",
    "startTime",
    "duration",
    "numTracks",
    "numVehicles",
    "numVRUs",
    "latLocation",
    "lonLocation",
    "xUtmOrigin",
    "yUtmOrigin",
    "orthoPxToMeter",
];

/// The columns of `NN_tracksMeta.csv`, in order.
pub const TRACKS_META_COLUMNS: [&str; 8] = [
    "recordingId",
    "trackId",
    "initialFrame",
    "finalFrame",
    "numFrames",
    "width",
    "length",
    "class",
];

/// The columns of `NN_tracks.csv`, in order.
pub const TRACKS_COLUMNS: [&str; 17] = [
    "recordingId",
    "trackId",
    "frame",
    "trackLifetime",
    "xCenter",
    "yCenter",
    "heading",
    "width",
    "length",
    "xVelocity",
    "yVelocity",
    "xAcceleration",
    "yAcceleration",
    "lonVelocity",
    "latVelocity",
    "lonAcceleration",
    "latAcceleration",
];

/// Decimals of positions, headings, velocities, accelerations and sizes.
const DECIMALS: usize = 5;

/// The largest time a frame number can stand for, s (frame numbers stay below 2³¹).
const MAX_TIME_S: f64 = (i32::MAX as f64 - 1.0) / FRAME_RATE_HZ;

/// A gap between two samples of one track longer than this many simulation steps is an error:
/// interpolating across it would invent motion.
const MAX_GAP_STEPS: f64 = 1.5;

/// inD's `class` of a road user.
pub fn ind_class(kind: AgentKind) -> &'static str {
    match kind {
        AgentKind::Cav | AgentKind::Car => "car",
        AgentKind::Truck => "truck_bus",
        AgentKind::Bicycle => "bicycle",
        AgentKind::Pedestrian => "pedestrian",
    }
}

/// Day of the week, written as inD's `weekday` (`Monday` … `Sunday`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Weekday {
    /// Monday.
    #[default]
    Monday,
    /// Tuesday.
    Tuesday,
    /// Wednesday.
    Wednesday,
    /// Thursday.
    Thursday,
    /// Friday.
    Friday,
    /// Saturday.
    Saturday,
    /// Sunday.
    Sunday,
}

impl Weekday {
    /// The English name, as in inD.
    pub fn name(self) -> &'static str {
        match self {
            Weekday::Monday => "Monday",
            Weekday::Tuesday => "Tuesday",
            Weekday::Wednesday => "Wednesday",
            Weekday::Thursday => "Thursday",
            Weekday::Friday => "Friday",
            Weekday::Saturday => "Saturday",
            Weekday::Sunday => "Sunday",
        }
    }
}

/// What `width` and `length` say for pedestrians and cyclists.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum VruExtent {
    /// `0.0`, as real inD does (its readers draw no box for them).
    #[default]
    Zero,
    /// The simulated box size.
    Keep,
}

/// The recording-level facts a [`Recording`] does not carry.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DatasetMeta {
    /// inD `locationId`: which site (map) the recording shows.
    pub location_id: u32,
    /// inD `weekday`.
    pub weekday: Weekday,
    /// inD `startTime`: hour of the day the recording started, 0–23.
    pub start_hour: u8,
    /// inD `latLocation`: latitude of the site, degrees.
    pub lat_location: f64,
    /// inD `lonLocation`: longitude of the site, degrees.
    pub lon_location: f64,
    /// inD `xUtmOrigin`: UTM easting of the local frame's origin, m.
    pub x_utm_origin: f64,
    /// inD `yUtmOrigin`: UTM northing of the local frame's origin, m.
    pub y_utm_origin: f64,
    /// inD `orthoPxToMeter`: metres per pixel of the site's background image (> 0).
    pub ortho_px_to_meter: f64,
    /// Sizes written for pedestrians and cyclists.
    pub vru_extent: VruExtent,
}

impl Default for DatasetMeta {
    /// Location 0 at latitude/longitude 0 with the UTM origin at 0, Monday, 08:00, 0.1 m per
    /// pixel (there is no background image), inD's zero VRU sizes.
    fn default() -> Self {
        DatasetMeta {
            location_id: 0,
            weekday: Weekday::Monday,
            start_hour: 8,
            lat_location: 0.0,
            lon_location: 0.0,
            x_utm_origin: 0.0,
            y_utm_origin: 0.0,
            ortho_px_to_meter: 0.1,
            vru_extent: VruExtent::Zero,
        }
    }
}

/// The three files of one recording, as text.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct IndCsv {
    /// `NN_recordingMeta.csv`.
    pub recording_meta: String,
    /// `NN_tracksMeta.csv`.
    pub tracks_meta: String,
    /// `NN_tracks.csv`.
    pub tracks: String,
}

/// Where the three files of recording `NN` live in a directory.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RecordingPaths {
    /// `dir/NN_recordingMeta.csv`.
    pub recording_meta: PathBuf,
    /// `dir/NN_tracksMeta.csv`.
    pub tracks_meta: PathBuf,
    /// `dir/NN_tracks.csv`.
    pub tracks: PathBuf,
}

impl RecordingPaths {
    /// The paths of recording `recording_id` in `dir`.
    pub fn new(dir: &Path, recording_id: u32) -> RecordingPaths {
        RecordingPaths {
            recording_meta: dir.join(format!("{recording_id:02}_recordingMeta.csv")),
            tracks_meta: dir.join(format!("{recording_id:02}_tracksMeta.csv")),
            tracks: dir.join(format!("{recording_id:02}_tracks.csv")),
        }
    }
}

/// What is wrong with a recording or its metadata.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum InvalidRecording {
    /// The recording has no tracks.
    #[error("the recording has no tracks")]
    NoTracks,
    /// A track has no samples.
    #[error("track {track} has no samples")]
    EmptyTrack {
        /// Track id.
        track: u32,
    },
    /// Two tracks share an id.
    #[error("track id {track} appears more than once")]
    DuplicateTrack {
        /// Track id.
        track: u32,
    },
    /// A sample value is NaN or infinite.
    #[error("track {track}: {field} of sample {index} is {value}")]
    NonFinite {
        /// Track id.
        track: u32,
        /// Sample index.
        index: usize,
        /// Field of [`TrackPoint`].
        field: &'static str,
        /// The value.
        value: f64,
    },
    /// A box size is negative, NaN or infinite.
    #[error("track {track}: {field} is {value} m")]
    BadSize {
        /// Track id.
        track: u32,
        /// `length` or `width`.
        field: &'static str,
        /// The value.
        value: f64,
    },
    /// A sample is not later than the one before it.
    #[error("track {track}: sample {index} at t = {t} s is not after the previous sample at {previous} s")]
    TimeNotIncreasing {
        /// Track id.
        track: u32,
        /// Sample index.
        index: usize,
        /// Its time, s.
        t: f64,
        /// The previous sample's time, s.
        previous: f64,
    },
    /// Two consecutive samples are more than 1.5 simulation steps apart.
    #[error("track {track}: sample {index} comes {gap} s after the previous one (step {dt} s): the track has a gap")]
    TimeGap {
        /// Track id.
        track: u32,
        /// Sample index.
        index: usize,
        /// Time between the samples, s.
        gap: f64,
        /// The recording's step, s.
        dt: f64,
    },
    /// A sample time is negative or too large for a frame number.
    #[error(
        "track {track}: sample {index} at t = {t} s is negative or beyond the largest frame number"
    )]
    TimeOutOfRange {
        /// Track id.
        track: u32,
        /// Sample index.
        index: usize,
        /// Its time, s.
        t: f64,
    },
    /// A recording-level value (`dt`, `speed_limit`) is unusable.
    #[error("recording {field} is {value}")]
    BadRecording {
        /// Field of [`Recording`].
        field: &'static str,
        /// The value.
        value: f64,
    },
    /// A [`DatasetMeta`] value is unusable.
    #[error("dataset meta {field} is {value}")]
    BadMeta {
        /// Field of [`DatasetMeta`].
        field: &'static str,
        /// The value.
        value: f64,
    },
}

/// Why a recording could not be written.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// The recording or its metadata is unusable; nothing was written.
    #[error("{}: {reason}", .path.display())]
    Invalid {
        /// The file it was meant for.
        path: PathBuf,
        /// What is wrong.
        reason: InvalidRecording,
    },
    /// A file or the directory could not be written.
    #[error("cannot write {}: {source}", .path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What failed.
        source: std::io::Error,
    },
}

/// Formats recording `recording_id` as inD's three CSV files, after checking everything (see the
/// module documentation for the conventions and the resampling to 25 Hz).
pub fn format_recording(
    recording_id: u32,
    rec: &Recording,
    meta: &DatasetMeta,
) -> Result<IndCsv, InvalidRecording> {
    check_meta(meta)?;
    for (field, value) in [("dt", rec.dt), ("speed_limit", rec.speed_limit)] {
        if !value.is_finite() || value <= 0.0 {
            return Err(InvalidRecording::BadRecording { field, value });
        }
    }
    if rec.tracks.is_empty() {
        return Err(InvalidRecording::NoTracks);
    }
    let mut order: Vec<&Track> = rec.tracks.iter().collect();
    order.sort_by_key(|t| t.id);
    for w in order.windows(2) {
        if w[0].id == w[1].id {
            return Err(InvalidRecording::DuplicateTrack { track: w[0].id });
        }
    }
    for track in &order {
        check_track(track, rec.dt)?;
    }

    let mut tracks_meta = TRACKS_META_COLUMNS.join(",");
    tracks_meta.push('\n');
    let mut tracks = TRACKS_COLUMNS.join(",");
    tracks.push('\n');
    let (mut last_frame, mut vehicles, mut vrus) = (0i64, 0u32, 0u32);
    for track in &order {
        let (first, last) = frame_span(track);
        last_frame = last_frame.max(last);
        if track.kind.is_vru() {
            vrus += 1;
        } else {
            vehicles += 1;
        }
        let (width, length) = match (track.kind.is_vru(), meta.vru_extent) {
            (true, VruExtent::Zero) => (0.0, 0.0),
            _ => (track.width, track.length),
        };
        let _ = writeln!(
            tracks_meta,
            "{recording_id},{},{first},{last},{},{},{},{}",
            track.id,
            last - first + 1,
            fixed(width, DECIMALS),
            fixed(length, DECIMALS),
            ind_class(track.kind),
        );
        let mut seg = 0usize;
        for frame in first..=last {
            let t = frame as f64 / FRAME_RATE_HZ;
            let s = state_at(&track.points, t, &mut seg, track.kind.is_vru());
            let (sin, cos) = s.heading.sin_cos();
            let (vx, vy) = (s.speed * cos, s.speed * sin);
            let centripetal = s.speed * s.yaw_rate;
            let (ax, ay) = (
                s.accel * cos - centripetal * sin,
                s.accel * sin + centripetal * cos,
            );
            let (lon_v, lat_v) = (vx * cos + vy * sin, -vx * sin + vy * cos);
            let (lon_a, lat_a) = (ax * cos + ay * sin, -ax * sin + ay * cos);
            let _ = write!(
                tracks,
                "{recording_id},{},{frame},{},",
                track.id,
                frame - first
            );
            for v in [s.x, s.y] {
                let _ = write!(tracks, "{},", fixed(v, DECIMALS));
            }
            let _ = write!(tracks, "{},", heading_degrees(s.heading));
            let mut row = [width, length, vx, vy, ax, ay, lon_v, lat_v, lon_a, lat_a]
                .into_iter()
                .map(|v| fixed(v, DECIMALS))
                .peekable();
            while let Some(v) = row.next() {
                tracks.push_str(&v);
                tracks.push(if row.peek().is_some() { ',' } else { '\n' });
            }
        }
    }

    let mut recording_meta = RECORDING_META_COLUMNS.join(",");
    recording_meta.push('\n');
    let _ = writeln!(
        recording_meta,
        "{recording_id},{},{},{},{},{},{},{},{vehicles},{vrus},{},{},{},{},{}",
        meta.location_id,
        FRAME_RATE_HZ as u32,
        fixed(rec.speed_limit, DECIMALS),
        meta.weekday.name(),
        meta.start_hour,
        fixed((last_frame + 1) as f64 / FRAME_RATE_HZ, 2),
        order.len(),
        fixed(meta.lat_location, 7),
        fixed(meta.lon_location, 7),
        fixed(meta.x_utm_origin, 4),
        fixed(meta.y_utm_origin, 4),
        fixed(meta.ortho_px_to_meter, 10),
    );
    Ok(IndCsv {
        recording_meta,
        tracks_meta,
        tracks,
    })
}

/// Writes recording `recording_id` into `dir` (created if missing) as
/// `NN_recordingMeta.csv`, `NN_tracksMeta.csv` and `NN_tracks.csv`, replacing earlier files of
/// the same id. Nothing is written unless the whole recording is valid (see
/// [`format_recording`]); the files are written under temporary names and then renamed.
pub fn write_recording(
    dir: &Path,
    recording_id: u32,
    rec: &Recording,
    meta: &DatasetMeta,
) -> Result<RecordingPaths, DatasetError> {
    let paths = RecordingPaths::new(dir, recording_id);
    let csv =
        format_recording(recording_id, rec, meta).map_err(|reason| DatasetError::Invalid {
            path: paths.tracks.clone(),
            reason,
        })?;
    std::fs::create_dir_all(dir).map_err(|source| DatasetError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let files = [
        (&paths.recording_meta, &csv.recording_meta),
        (&paths.tracks_meta, &csv.tracks_meta),
        (&paths.tracks, &csv.tracks),
    ];
    let temp = |p: &Path| {
        let mut name = p.as_os_str().to_owned();
        name.push(".tmp");
        PathBuf::from(name)
    };
    let remove_temps = || {
        for (p, _) in &files {
            let _ = std::fs::remove_file(temp(p));
        }
    };
    for (path, text) in &files {
        let tmp = temp(path);
        if let Err(source) = std::fs::write(&tmp, text.as_bytes()) {
            remove_temps();
            return Err(DatasetError::Io { path: tmp, source });
        }
    }
    for (path, _) in &files {
        if let Err(source) = std::fs::rename(temp(path), path) {
            remove_temps();
            return Err(DatasetError::Io {
                path: path.to_path_buf(),
                source,
            });
        }
    }
    Ok(paths)
}

fn check_meta(meta: &DatasetMeta) -> Result<(), InvalidRecording> {
    let bad = |field, value| Err(InvalidRecording::BadMeta { field, value });
    if meta.start_hour > 23 {
        return bad("start_hour", f64::from(meta.start_hour));
    }
    if !(-90.0..=90.0).contains(&meta.lat_location) {
        return bad("lat_location", meta.lat_location);
    }
    if !(-180.0..=180.0).contains(&meta.lon_location) {
        return bad("lon_location", meta.lon_location);
    }
    for (field, value) in [
        ("x_utm_origin", meta.x_utm_origin),
        ("y_utm_origin", meta.y_utm_origin),
    ] {
        if !value.is_finite() {
            return bad(field, value);
        }
    }
    if !meta.ortho_px_to_meter.is_finite() || meta.ortho_px_to_meter <= 0.0 {
        return bad("ortho_px_to_meter", meta.ortho_px_to_meter);
    }
    Ok(())
}

fn check_track(track: &Track, dt: f64) -> Result<(), InvalidRecording> {
    let id = track.id;
    for (field, value) in [("length", track.length), ("width", track.width)] {
        if !value.is_finite() || value < 0.0 {
            return Err(InvalidRecording::BadSize {
                track: id,
                field,
                value,
            });
        }
    }
    if track.points.is_empty() {
        return Err(InvalidRecording::EmptyTrack { track: id });
    }
    for (index, p) in track.points.iter().enumerate() {
        for (field, value) in [
            ("t", p.t),
            ("x", p.x),
            ("y", p.y),
            ("heading", p.heading),
            ("speed", p.speed),
            ("accel", p.accel),
            ("yaw_rate", p.yaw_rate),
        ] {
            if !value.is_finite() {
                return Err(InvalidRecording::NonFinite {
                    track: id,
                    index,
                    field,
                    value,
                });
            }
        }
        if !(0.0..=MAX_TIME_S).contains(&p.t) {
            return Err(InvalidRecording::TimeOutOfRange {
                track: id,
                index,
                t: p.t,
            });
        }
        if index > 0 {
            let previous = track.points[index - 1].t;
            if p.t <= previous {
                return Err(InvalidRecording::TimeNotIncreasing {
                    track: id,
                    index,
                    t: p.t,
                    previous,
                });
            }
            let gap = p.t - previous;
            if gap > MAX_GAP_STEPS * dt {
                return Err(InvalidRecording::TimeGap {
                    track: id,
                    index,
                    gap,
                    dt,
                });
            }
        }
    }
    Ok(())
}

/// The first and last frame of a checked (non-empty, time-ordered, in range) track.
fn frame_span(track: &Track) -> (i64, i64) {
    let first = track.points.first().map_or(0.0, |p| p.t);
    let last = track.points.last().map_or(0.0, |p| p.t);
    (
        (first * FRAME_RATE_HZ).round() as i64,
        (last * FRAME_RATE_HZ).round() as i64,
    )
}

/// The state at time `t`: interpolated between the samples around it, dead-reckoned from the
/// nearest end sample outside the track's span. `seg` is a cursor for increasing `t` (the index of
/// the segment's first sample). For VRUs the heading is turned along the velocity.
fn state_at(points: &[TrackPoint], t: f64, seg: &mut usize, vru: bool) -> TrackPoint {
    let mut s = match points {
        [] => TrackPoint {
            t,
            x: 0.0,
            y: 0.0,
            heading: 0.0,
            speed: 0.0,
            accel: 0.0,
            yaw_rate: 0.0,
        },
        [only] => dead_reckon(only, t),
        [first, ..] if t <= first.t => dead_reckon(first, t),
        [.., last] if t >= last.t => dead_reckon(last, t),
        _ => {
            while *seg + 2 < points.len() && points[*seg + 1].t < t {
                *seg += 1;
            }
            let (a, b) = (&points[*seg], &points[*seg + 1]);
            let u = ((t - a.t) / (b.t - a.t)).clamp(0.0, 1.0);
            let lerp = |p: f64, q: f64| p + (q - p) * u;
            TrackPoint {
                t,
                x: lerp(a.x, b.x),
                y: lerp(a.y, b.y),
                heading: a.heading + geom::wrap(b.heading - a.heading) * u,
                speed: lerp(a.speed, b.speed),
                accel: lerp(a.accel, b.accel),
                yaw_rate: lerp(a.yaw_rate, b.yaw_rate),
            }
        }
    };
    if vru && s.speed < 0.0 {
        s.speed = -s.speed;
        s.accel = -s.accel;
        s.heading += std::f64::consts::PI;
    }
    s
}

/// `p` carried to time `t` with its speed, heading, acceleration and yaw rate.
fn dead_reckon(p: &TrackPoint, t: f64) -> TrackPoint {
    let d = t - p.t;
    let heading = p.heading + 0.5 * p.yaw_rate * d;
    let speed = p.speed + 0.5 * p.accel * d;
    let (sin, cos) = heading.sin_cos();
    TrackPoint {
        t,
        x: p.x + speed * cos * d,
        y: p.y + speed * sin * d,
        heading: p.heading + p.yaw_rate * d,
        speed: p.speed + p.accel * d,
        accel: p.accel,
        yaw_rate: p.yaw_rate,
    }
}

/// `v` with `decimals` decimals, never `-0`.
fn fixed(v: f64, decimals: usize) -> String {
    let s = format!("{v:.decimals$}");
    if s.starts_with('-') && s[1..].bytes().all(|b| b == b'0' || b == b'.') {
        s[1..].to_string()
    } else {
        s
    }
}

/// A heading in radians as inD's degrees in `[0, 360)`, wrapped after rounding so that
/// 359.999999° is written as `0.00000`, not `360.00000`.
fn heading_degrees(rad: f64) -> String {
    let scale = 10f64.powi(DECIMALS as i32);
    let mut d = (rad.to_degrees().rem_euclid(360.0) * scale).round() / scale;
    if d >= 360.0 {
        d -= 360.0;
    }
    fixed(d, DECIMALS)
}

/// `duration_s` of the setup's human traffic (background vehicles and pedestrians, no CAV) from
/// `seed`, recorded: what `hil-sim dataset` writes. Also returns the collision that happened, if
/// any (the recording keeps those road users as driven).
pub fn record_traffic(
    setup: &crate::episode::Setup,
    duration_s: f64,
    seed: u64,
) -> (Recording, Option<crate::record::CollisionRecord>) {
    let sched = crate::scenario::background(
        &setup.map,
        &setup.cfg,
        duration_s,
        crate::episode::sub_seed(seed, 1),
    );
    let mut world = crate::world::World::new(
        std::sync::Arc::clone(&setup.map),
        std::sync::Arc::clone(&setup.info),
        setup.cfg.clone(),
        crate::episode::sub_seed(seed, 4),
    );
    world.load_schedule(sched);
    world.record();
    while world.t < duration_s {
        world.step(&[]);
    }
    let collision = world.collision;
    let rec = Recording {
        map: setup.map.name.clone(),
        dt: setup.cfg.dt,
        speed_limit: setup.map.speed_limit,
        tracks: world.take_tracks(),
        collision: None,
    };
    (rec, collision)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_formatting_has_no_negative_zero_or_exponent() {
        assert_eq!(fixed(-0.000001, 5), "0.00000");
        assert_eq!(fixed(-0.0, 2), "0.00");
        assert_eq!(fixed(-1.5, 2), "-1.50");
        assert_eq!(fixed(1e-12, 5), "0.00000");
        assert_eq!(fixed(123456.0, 1), "123456.0");
    }

    #[test]
    fn headings_wrap_into_0_360() {
        assert_eq!(heading_degrees(0.0), "0.00000");
        assert_eq!(heading_degrees(-std::f64::consts::FRAC_PI_2), "270.00000");
        assert_eq!(heading_degrees(std::f64::consts::PI), "180.00000");
        assert_eq!(heading_degrees(-1e-9), "0.00000");
        assert_eq!(heading_degrees(5.0 * std::f64::consts::PI), "180.00000");
    }

    #[test]
    fn interpolation_takes_the_short_way_round() {
        let p = |t: f64, heading: f64| TrackPoint {
            t,
            x: 0.0,
            y: 0.0,
            heading,
            speed: 1.0,
            accel: 0.0,
            yaw_rate: 0.0,
        };
        let pts = [p(0.0, 3.0), p(0.1, -3.0)];
        let mut seg = 0;
        let s = state_at(&pts, 0.05, &mut seg, false);
        assert!((geom::wrap(s.heading) - std::f64::consts::PI).abs() < 1e-9);
        // A VRU walking backwards faces its motion.
        let back = [TrackPoint {
            speed: -1.0,
            ..p(0.0, 0.0)
        }];
        let s = state_at(&back, 0.0, &mut 0, true);
        assert_eq!(s.speed, 1.0);
        assert!((s.heading - std::f64::consts::PI).abs() < 1e-12);
    }
}
