//! Reader of inD-format recordings (Bock et al., IEEE IV 2020): the real drone dataset for anyone
//! who has it, and hil_sim's synthetic recordings (`hil-sim dataset`), with the same code.
//!
//! A recording `NN` is `NN_recordingMeta.csv`, `NN_tracksMeta.csv` and `NN_tracks.csv`: comma
//! separated, a header row, no quoting. Columns are found by their inD names (so extra columns and
//! other orders are fine); the ones read are listed in [`RECORDING_META_READ`],
//! [`TRACKS_META_READ`] and [`TRACKS_READ`]. Conventions, as inD's: frames at `frameRate` (25 Hz),
//! positions in metres in the recording's local frame (x east, y north), `heading` in degrees
//! counter-clockwise from +x (converted to radians here), velocities in m/s, accelerations in
//! m/s², `width`/`length` in metres (0 for pedestrians and cyclists, whose boxes inD does not
//! measure), classes `car`, `truck_bus`, `pedestrian`, `bicycle`.
//!
//! Bad data is refused with an [`IndError`] that names the file, the line (1-based, the header is
//! line 1) and, where there is one, the column: a missing column, a row with the wrong number of
//! fields, an unparsable or non-finite number, an unknown class, frames out of order within a
//! track, a track whose rows are not together, a row outside its track's frame range, a track id
//! without metadata (or metadata without rows), a frame rate that is not positive.

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};

/// Columns read from `NN_recordingMeta.csv`.
pub const RECORDING_META_READ: [&str; 4] = ["recordingId", "frameRate", "speedLimit", "duration"];
/// Columns read from `NN_tracksMeta.csv`.
pub const TRACKS_META_READ: [&str; 7] = [
    "trackId",
    "initialFrame",
    "finalFrame",
    "numFrames",
    "width",
    "length",
    "class",
];
/// Columns read from `NN_tracks.csv`.
pub const TRACKS_READ: [&str; 9] = [
    "trackId",
    "frame",
    "xCenter",
    "yCenter",
    "heading",
    "xVelocity",
    "yVelocity",
    "xAcceleration",
    "yAcceleration",
];

/// A road user's class, as inD names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum IndClass {
    /// `car`
    Car,
    /// `truck_bus`
    TruckBus,
    /// `pedestrian`
    Pedestrian,
    /// `bicycle`
    Bicycle,
}

impl IndClass {
    /// The class of an inD class name.
    pub fn parse(name: &str) -> Option<IndClass> {
        match name {
            "car" => Some(IndClass::Car),
            "truck_bus" => Some(IndClass::TruckBus),
            "pedestrian" => Some(IndClass::Pedestrian),
            "bicycle" => Some(IndClass::Bicycle),
            _ => None,
        }
    }

    /// Whether this is a vehicle (not a vulnerable road user).
    pub fn is_vehicle(self) -> bool {
        matches!(self, IndClass::Car | IndClass::TruckBus)
    }
}

/// What is wrong, without where.
#[derive(Clone, Debug, PartialEq)]
pub enum IndErrorKind {
    /// The file could not be read.
    Io(String),
    /// The file has no header row (or is empty where rows are needed).
    Empty,
    /// A column the reader needs is not in the header.
    MissingColumn,
    /// A row has another number of fields than the header.
    FieldCount {
        /// Fields in the header.
        expected: usize,
        /// Fields in this row.
        found: usize,
    },
    /// A field is not a number of the expected kind.
    Unparsable(String),
    /// A number is NaN or infinite.
    NonFinite,
    /// A class name inD does not have.
    UnknownClass(String),
    /// A frame is not after the previous frame of the same track.
    FrameOutOfOrder {
        /// The track.
        track: u32,
        /// The previous frame.
        previous: u32,
        /// This frame.
        frame: u32,
    },
    /// A track's rows are not together: it appears again after other tracks.
    TrackSplit(u32),
    /// A row's frame lies outside its track's `initialFrame ..= finalFrame`.
    FrameOutsideTrack {
        /// The track.
        track: u32,
        /// The frame.
        frame: u32,
    },
    /// A track id in `tracks.csv` that `tracksMeta.csv` does not have.
    TrackWithoutMeta(u32),
    /// A track in `tracksMeta.csv` with no rows, or a row count other than `numFrames`.
    RowCount {
        /// The track.
        track: u32,
        /// `numFrames`.
        expected: u64,
        /// Rows found.
        found: u64,
    },
    /// The same track id twice in `tracksMeta.csv`.
    DuplicateTrack(u32),
    /// `frameRate` is not positive.
    BadFrameRate,
}

/// A refused recording: what is wrong, in which file, on which line, in which column.
#[derive(Clone, Debug, PartialEq)]
pub struct IndError {
    /// The file.
    pub file: PathBuf,
    /// 1-based line (the header is line 1); 0 when the whole file is meant.
    pub line: usize,
    /// The column, when one is at fault.
    pub column: Option<&'static str>,
    /// What is wrong.
    pub kind: IndErrorKind,
}

impl fmt::Display for IndError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if self.line > 0 {
            write!(f, ":{}", self.line)?;
        }
        if let Some(c) = self.column {
            write!(f, ": column {c}")?;
        }
        f.write_str(": ")?;
        match &self.kind {
            IndErrorKind::Io(e) => write!(f, "cannot read: {e}"),
            IndErrorKind::Empty => f.write_str("no header row"),
            IndErrorKind::MissingColumn => f.write_str("missing from the header"),
            IndErrorKind::FieldCount { expected, found } => {
                write!(f, "{found} fields, the header has {expected}")
            }
            IndErrorKind::Unparsable(v) => write!(f, "{v:?} is not a number"),
            IndErrorKind::NonFinite => f.write_str("NaN or infinite"),
            IndErrorKind::UnknownClass(v) => write!(
                f,
                "class {v:?} is not one of car, truck_bus, pedestrian, bicycle"
            ),
            IndErrorKind::FrameOutOfOrder {
                track,
                previous,
                frame,
            } => write!(
                f,
                "track {track}: frame {frame} does not follow frame {previous}"
            ),
            IndErrorKind::TrackSplit(t) => {
                write!(f, "track {t} appears again after other tracks' rows")
            }
            IndErrorKind::FrameOutsideTrack { track, frame } => write!(
                f,
                "track {track}: frame {frame} is outside its initialFrame..finalFrame"
            ),
            IndErrorKind::TrackWithoutMeta(t) => {
                write!(f, "track {t} has no row in the tracksMeta file")
            }
            IndErrorKind::RowCount {
                track,
                expected,
                found,
            } => write!(
                f,
                "track {track}: numFrames is {expected} but the tracks file has {found} rows"
            ),
            IndErrorKind::DuplicateTrack(t) => write!(f, "track {t} is listed twice"),
            IndErrorKind::BadFrameRate => f.write_str("the frame rate must be positive"),
        }
    }
}

impl std::error::Error for IndError {}

/// `NN_recordingMeta.csv`, the fields used.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordingMeta {
    /// `recordingId`.
    pub recording_id: u32,
    /// `frameRate`, Hz.
    pub frame_rate: f64,
    /// `speedLimit`, m/s.
    pub speed_limit: f64,
    /// `duration`, s.
    pub duration: f64,
}

/// One row of `NN_tracksMeta.csv`.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackMeta {
    /// `trackId`.
    pub track_id: u32,
    /// `initialFrame`.
    pub initial_frame: u32,
    /// `finalFrame` (inclusive).
    pub final_frame: u32,
    /// `numFrames`.
    pub num_frames: u32,
    /// `width`, m (0 for VRUs in real inD).
    pub width: f64,
    /// `length`, m (0 for VRUs in real inD).
    pub length: f64,
    /// `class`.
    pub class: IndClass,
}

/// One row of `NN_tracks.csv`: a road user in one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackState {
    /// `frame`.
    pub frame: u32,
    /// `xCenter`, m.
    pub x: f64,
    /// `yCenter`, m.
    pub y: f64,
    /// `heading`, converted to radians, counter-clockwise from +x.
    pub heading: f64,
    /// `xVelocity`, m/s.
    pub vx: f64,
    /// `yVelocity`, m/s.
    pub vy: f64,
    /// `xAcceleration`, m/s².
    pub ax: f64,
    /// `yAcceleration`, m/s².
    pub ay: f64,
}

/// A track: its metadata and its states, frames ascending.
#[derive(Clone, Debug, PartialEq)]
pub struct IndTrack {
    /// The metadata row.
    pub meta: TrackMeta,
    /// The states.
    pub states: Vec<TrackState>,
}

/// One recording.
#[derive(Clone, Debug, PartialEq)]
pub struct IndRecording {
    /// The recording's metadata.
    pub meta: RecordingMeta,
    /// Its tracks, in `tracksMeta` order.
    pub tracks: Vec<IndTrack>,
}

/// The three files of recording `id` in `dir`.
pub fn paths(dir: &Path, id: u32) -> [PathBuf; 3] {
    ["recordingMeta", "tracksMeta", "tracks"].map(|n| dir.join(format!("{id:02}_{n}.csv")))
}

/// The recording ids in `dir` (those with a `NN_recordingMeta.csv`), ascending.
pub fn recording_ids(dir: &Path) -> std::io::Result<Vec<u32>> {
    let mut ids: Vec<u32> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            name.strip_suffix("_recordingMeta.csv")?.parse().ok()
        })
        .collect();
    ids.sort_unstable();
    Ok(ids)
}

/// A CSV file split into rows, with its column positions.
struct Table {
    file: PathBuf,
    text: String,
    columns: HashMap<String, usize>,
    width: usize,
}

struct Row<'a> {
    table: &'a Table,
    line: usize,
    fields: Vec<&'a str>,
}

impl Table {
    fn read(path: &Path) -> Result<Table, IndError> {
        let text = std::fs::read_to_string(path).map_err(|e| IndError {
            file: path.to_path_buf(),
            line: 0,
            column: None,
            kind: IndErrorKind::Io(e.to_string()),
        })?;
        let header = text.lines().next().filter(|h| !h.trim().is_empty());
        let Some(header) = header else {
            return Err(IndError {
                file: path.to_path_buf(),
                line: 0,
                column: None,
                kind: IndErrorKind::Empty,
            });
        };
        let names: Vec<&str> = header.trim_end_matches('\r').split(',').collect();
        let width = names.len();
        let columns = names
            .iter()
            .enumerate()
            .map(|(i, n)| (n.trim().trim_start_matches('\u{feff}').to_string(), i))
            .collect();
        Ok(Table {
            file: path.to_path_buf(),
            width,
            text,
            columns,
        })
    }

    fn error(&self, line: usize, column: Option<&'static str>, kind: IndErrorKind) -> IndError {
        IndError {
            file: self.file.clone(),
            line,
            column,
            kind,
        }
    }

    fn require(&self, names: &[&'static str]) -> Result<(), IndError> {
        for &n in names {
            if !self.columns.contains_key(n) {
                return Err(self.error(1, Some(n), IndErrorKind::MissingColumn));
            }
        }
        Ok(())
    }

    fn rows(&self) -> impl Iterator<Item = Result<Row<'_>, IndError>> {
        self.text
            .lines()
            .enumerate()
            .skip(1)
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| {
                let fields: Vec<&str> = l.trim_end_matches('\r').split(',').collect();
                if fields.len() != self.width {
                    return Err(self.error(
                        i + 1,
                        None,
                        IndErrorKind::FieldCount {
                            expected: self.width,
                            found: fields.len(),
                        },
                    ));
                }
                Ok(Row {
                    table: self,
                    line: i + 1,
                    fields,
                })
            })
    }
}

impl Row<'_> {
    fn raw(&self, column: &'static str) -> &str {
        // `require` has checked the column exists.
        self.fields[self.table.columns[column]].trim()
    }

    fn err(&self, column: &'static str, kind: IndErrorKind) -> IndError {
        self.table.error(self.line, Some(column), kind)
    }

    fn f64(&self, column: &'static str) -> Result<f64, IndError> {
        let v = self.raw(column);
        let x: f64 = v
            .parse()
            .map_err(|_| self.err(column, IndErrorKind::Unparsable(v.to_string())))?;
        if x.is_finite() {
            Ok(x)
        } else {
            Err(self.err(column, IndErrorKind::NonFinite))
        }
    }

    fn u32(&self, column: &'static str) -> Result<u32, IndError> {
        let v = self.raw(column);
        // inD writes ids and frames as integers; accept "12.0" as well, as pandas exports do.
        let x: f64 = v
            .parse()
            .map_err(|_| self.err(column, IndErrorKind::Unparsable(v.to_string())))?;
        if !x.is_finite() {
            return Err(self.err(column, IndErrorKind::NonFinite));
        }
        if x < 0.0 || x.fract() != 0.0 || x > f64::from(u32::MAX) {
            return Err(self.err(column, IndErrorKind::Unparsable(v.to_string())));
        }
        Ok(x as u32)
    }
}

/// Reads and checks recording `id` in `dir`.
pub fn read_recording(dir: &Path, id: u32) -> Result<IndRecording, IndError> {
    let [rm, tm, tr] = paths(dir, id);
    let meta = read_recording_meta(&rm)?;
    let metas = read_tracks_meta(&tm)?;
    let tracks = read_tracks(&tr, &tm, metas)?;
    Ok(IndRecording { meta, tracks })
}

fn read_recording_meta(path: &Path) -> Result<RecordingMeta, IndError> {
    let t = Table::read(path)?;
    t.require(&RECORDING_META_READ)?;
    let row = t
        .rows()
        .next()
        .ok_or_else(|| t.error(2, None, IndErrorKind::Empty))??;
    let meta = RecordingMeta {
        recording_id: row.u32("recordingId")?,
        frame_rate: row.f64("frameRate")?,
        speed_limit: row.f64("speedLimit")?,
        duration: row.f64("duration")?,
    };
    if meta.frame_rate <= 0.0 {
        return Err(row.err("frameRate", IndErrorKind::BadFrameRate));
    }
    Ok(meta)
}

fn read_tracks_meta(path: &Path) -> Result<Vec<(TrackMeta, usize)>, IndError> {
    let t = Table::read(path)?;
    t.require(&TRACKS_META_READ)?;
    let mut out: Vec<(TrackMeta, usize)> = Vec::new();
    let mut seen = HashMap::new();
    for row in t.rows() {
        let row = row?;
        let class_name = row.raw("class");
        let class = IndClass::parse(class_name)
            .ok_or_else(|| row.err("class", IndErrorKind::UnknownClass(class_name.into())))?;
        let m = TrackMeta {
            track_id: row.u32("trackId")?,
            initial_frame: row.u32("initialFrame")?,
            final_frame: row.u32("finalFrame")?,
            num_frames: row.u32("numFrames")?,
            width: row.f64("width")?,
            length: row.f64("length")?,
            class,
        };
        if seen.insert(m.track_id, ()).is_some() {
            return Err(row.err("trackId", IndErrorKind::DuplicateTrack(m.track_id)));
        }
        out.push((m, row.line));
    }
    Ok(out)
}

fn read_tracks(
    path: &Path,
    meta_path: &Path,
    metas: Vec<(TrackMeta, usize)>,
) -> Result<Vec<IndTrack>, IndError> {
    let t = Table::read(path)?;
    t.require(&TRACKS_READ)?;
    let index: HashMap<u32, usize> = metas
        .iter()
        .enumerate()
        .map(|(i, (m, _))| (m.track_id, i))
        .collect();
    let mut tracks: Vec<IndTrack> = metas
        .iter()
        .map(|(m, _)| IndTrack {
            meta: m.clone(),
            states: Vec::new(),
        })
        .collect();
    let mut current: Option<u32> = None;
    let mut finished = vec![false; tracks.len()];
    for row in t.rows() {
        let row = row?;
        let id = row.u32("trackId")?;
        let &k = index
            .get(&id)
            .ok_or_else(|| row.err("trackId", IndErrorKind::TrackWithoutMeta(id)))?;
        if current != Some(id) {
            if let Some(prev) = current {
                finished[index[&prev]] = true;
            }
            if finished[k] {
                return Err(row.err("trackId", IndErrorKind::TrackSplit(id)));
            }
            current = Some(id);
        }
        let frame = row.u32("frame")?;
        let track = &mut tracks[k];
        if let Some(last) = track.states.last() {
            if frame <= last.frame {
                return Err(row.err(
                    "frame",
                    IndErrorKind::FrameOutOfOrder {
                        track: id,
                        previous: last.frame,
                        frame,
                    },
                ));
            }
        }
        if frame < track.meta.initial_frame || frame > track.meta.final_frame {
            return Err(row.err(
                "frame",
                IndErrorKind::FrameOutsideTrack { track: id, frame },
            ));
        }
        track.states.push(TrackState {
            frame,
            x: row.f64("xCenter")?,
            y: row.f64("yCenter")?,
            heading: row.f64("heading")?.to_radians(),
            vx: row.f64("xVelocity")?,
            vy: row.f64("yVelocity")?,
            ax: row.f64("xAcceleration")?,
            ay: row.f64("yAcceleration")?,
        });
    }
    for (track, (m, line)) in tracks.iter().zip(&metas) {
        if track.states.len() as u64 != u64::from(m.num_frames) {
            return Err(IndError {
                file: meta_path.to_path_buf(),
                line: *line,
                column: Some("numFrames"),
                kind: IndErrorKind::RowCount {
                    track: m.track_id,
                    expected: u64::from(m.num_frames),
                    found: track.states.len() as u64,
                },
            });
        }
    }
    Ok(tracks)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_are_inds() {
        for (n, c) in [
            ("car", IndClass::Car),
            ("truck_bus", IndClass::TruckBus),
            ("pedestrian", IndClass::Pedestrian),
            ("bicycle", IndClass::Bicycle),
        ] {
            assert_eq!(IndClass::parse(n), Some(c));
        }
        assert_eq!(IndClass::parse("truck"), None);
        assert!(IndClass::TruckBus.is_vehicle() && !IndClass::Bicycle.is_vehicle());
    }

    #[test]
    fn errors_read_as_file_line_column_what() {
        let e = IndError {
            file: "07_tracks.csv".into(),
            line: 12,
            column: Some("xCenter"),
            kind: IndErrorKind::Unparsable("abc".into()),
        };
        assert_eq!(
            e.to_string(),
            "07_tracks.csv:12: column xCenter: \"abc\" is not a number"
        );
    }
}
