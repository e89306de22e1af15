//! The junction map file `rsu serve --map FILE` reads: a [`RouteMap`] with its map id, as JSON.
//!
//! The runtime does not know any map source; whoever surveys the junction (in SIL, hil_sim:
//! `hil-sim export-map --map M --out FILE`) writes this file. Format `rsu-map/2`:
//!
//! ```json
//! { "format": "rsu-map/2", "map_id": 1234, "name": "cross4", "approaches": 4,
//!   "area": [[x, y], ...],
//!   "routes": [ { "entry": 0, "exit": 2, "s_entry": 40.1, "s_exit": 65.3,
//!                 "points": [[x, y], ...] }, ... ],
//!   "conflicts": [ { "a": [0, 2], "b": [1, 3], "a_span": [41.0, 47.2], "b_span": [40.5, 46.9],
//!                    "a_yields": false, "b_yields": true, "merge": false }, ... ] }
//! ```
//!
//! Map frame in metres (x east, y north); `area` is the junction polygon; each route is the
//! centre line from the start of the control zone to the end of the exit lane, with the arc
//! lengths where it enters and leaves the junction. Each conflict names two routes by
//! `[entry, exit]`, the arc-length interval on each in which cars on them can touch, and who gives
//! way there ([`RouteConflict`]; observation layout v1 does not read it, the right-of-way
//! features of issue 23's layout v2 do). Frames whose `map_id` differs from the file's are
//! refused by the service (they are of another junction). Unknown fields are errors. A file of
//! the format before it, `rsu-map/1`, is read with an empty conflict table.

use serde::{Deserialize, Serialize};

use crate::geometry::{GeometryError, RouteConflict, RouteMap, RoutePath};

/// The format tag this version writes (and reads).
pub const FORMAT: &str = "rsu-map/2";
/// The format before the conflict table, still read.
pub const FORMAT_V1: &str = "rsu-map/1";

/// One route of a map file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouteEntry {
    /// Approach the route enters from.
    pub entry: u8,
    /// Approach it leaves by.
    pub exit: u8,
    /// Arc length where it enters the junction, m.
    pub s_entry: f32,
    /// Arc length where it leaves the junction, m.
    pub s_exit: f32,
    /// Centre line, m.
    pub points: Vec<[f32; 2]>,
}

/// One conflict of a map file (see [`RouteConflict`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConflictEntry {
    /// The first route, `[entry, exit]`.
    pub a: [u8; 2],
    /// The second route.
    pub b: [u8; 2],
    /// Arc-length interval on `a`, m.
    pub a_span: [f32; 2],
    /// Arc-length interval on `b`, m.
    pub b_span: [f32; 2],
    /// A car on `a` gives way to one on `b`.
    pub a_yields: bool,
    /// A car on `b` gives way to one on `a`.
    pub b_yields: bool,
    /// Both leave by the same exit lane.
    pub merge: bool,
}

/// A map file's contents.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapFile {
    /// Always [`FORMAT`].
    pub format: String,
    /// The id frames of this junction carry.
    pub map_id: u32,
    /// A name for people.
    pub name: String,
    /// Roads meeting at the junction.
    pub approaches: u32,
    /// Junction polygon.
    pub area: Vec<[f32; 2]>,
    /// Routes.
    pub routes: Vec<RouteEntry>,
    /// Where routes meet, and who gives way (absent in `rsu-map/1`).
    #[serde(default)]
    pub conflicts: Vec<ConflictEntry>,
}

/// Why a map file was refused.
#[derive(Debug)]
pub enum MapFileError {
    /// Not JSON of the expected shape (with serde's line and column).
    Json(serde_json::Error),
    /// The `format` field is not [`FORMAT`].
    Format(String),
    /// The junction polygon is bad.
    Area(GeometryError),
    /// Route `index` (entry → exit) is bad.
    Route {
        /// Position in `routes`.
        index: usize,
        /// Its entry approach.
        entry: u8,
        /// Its exit approach.
        exit: u8,
        /// What is wrong.
        error: GeometryError,
    },
    /// Conflict `index` is bad.
    Conflict {
        /// Position in `conflicts`.
        index: usize,
        /// What is wrong.
        error: GeometryError,
    },
    /// The file has no routes.
    NoRoutes,
}

impl core::fmt::Display for MapFileError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            MapFileError::Json(e) => write!(f, "map file: {e}"),
            MapFileError::Format(v) => {
                write!(
                    f,
                    "map file: format is {v:?}, this runtime reads {FORMAT:?} and {FORMAT_V1:?}"
                )
            }
            MapFileError::Area(e) => write!(f, "map file: junction area: {e}"),
            MapFileError::Route {
                index,
                entry,
                exit,
                error,
            } => write!(f, "map file: route {index} ({entry} -> {exit}): {error}"),
            MapFileError::Conflict { index, error } => {
                write!(f, "map file: conflict {index}: {error}")
            }
            MapFileError::NoRoutes => f.write_str("map file: no routes"),
        }
    }
}

impl std::error::Error for MapFileError {}

impl MapFile {
    /// The file for `map` with id `map_id`.
    pub fn of(map: &RouteMap, map_id: u32, name: &str, approaches: u32) -> MapFile {
        MapFile {
            format: FORMAT.to_string(),
            map_id,
            name: name.to_string(),
            approaches,
            area: map.polygon().to_vec(),
            routes: map
                .routes()
                .map(|(entry, exit, p)| RouteEntry {
                    entry,
                    exit,
                    s_entry: p.s_entry(),
                    s_exit: p.s_exit(),
                    points: p.points().to_vec(),
                })
                .collect(),
            conflicts: map
                .conflicts()
                .map(|(a, b, c)| ConflictEntry {
                    a: [a.0, a.1],
                    b: [b.0, b.1],
                    a_span: c.a_span,
                    b_span: c.b_span,
                    a_yields: c.a_yields,
                    b_yields: c.b_yields,
                    merge: c.merge,
                })
                .collect(),
        }
    }

    /// Reads and checks a file's text.
    pub fn parse(text: &str) -> Result<MapFile, MapFileError> {
        let file: MapFile = serde_json::from_str(text).map_err(MapFileError::Json)?;
        if file.format != FORMAT && file.format != FORMAT_V1 {
            return Err(MapFileError::Format(file.format));
        }
        file.route_map()?;
        Ok(file)
    }

    /// The runtime geometry.
    pub fn route_map(&self) -> Result<RouteMap, MapFileError> {
        let mut map = RouteMap::new(&self.area, self.approaches).map_err(MapFileError::Area)?;
        if self.routes.is_empty() {
            return Err(MapFileError::NoRoutes);
        }
        for (index, r) in self.routes.iter().enumerate() {
            let bad = |error| MapFileError::Route {
                index,
                entry: r.entry,
                exit: r.exit,
                error,
            };
            let path = RoutePath::new(&r.points, r.s_entry, r.s_exit).map_err(bad)?;
            map.add_route(r.entry, r.exit, path).map_err(bad)?;
        }
        for (index, c) in self.conflicts.iter().enumerate() {
            let conflict = RouteConflict {
                a_span: c.a_span,
                b_span: c.b_span,
                a_yields: c.a_yields,
                b_yields: c.b_yields,
                merge: c.merge,
            };
            map.add_conflict((c.a[0], c.a[1]), (c.b[0], c.b[1]), conflict)
                .map_err(|error| MapFileError::Conflict { index, error })?;
        }
        Ok(map)
    }

    /// The file's text (pretty JSON).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a map file always serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic;

    #[test]
    fn a_map_survives_the_round_trip() {
        let map = synthetic::cross_map();
        let file = MapFile::of(&map, 77, "synthetic cross", 4);
        let back = MapFile::parse(&file.to_json()).unwrap();
        assert_eq!(back, file);
        assert_eq!(back.route_map().unwrap(), map);
    }

    #[test]
    fn bad_files_get_specific_errors() {
        let good = MapFile::of(&synthetic::cross_map(), 1, "x", 4);
        let text = good.to_json();
        assert!(!good.conflicts.is_empty());
        let e = MapFile::parse(&text.replace("rsu-map/2", "rsu-map/9")).unwrap_err();
        assert!(
            matches!(e, MapFileError::Format(ref v) if v == "rsu-map/9"),
            "{e}"
        );
        let e = MapFile::parse(&text.replace("\"name\"", "\"nmae\"")).unwrap_err();
        assert!(matches!(e, MapFileError::Json(_)), "{e}");
        assert!(e.to_string().contains("line"), "{e}");
        let e = MapFile::parse("{").unwrap_err();
        assert!(matches!(e, MapFileError::Json(_)));
        let mut f = good.clone();
        f.area.truncate(2);
        assert!(matches!(
            MapFile::parse(&f.to_json()).unwrap_err(),
            MapFileError::Area(GeometryError::TooFewPoints)
        ));
        let mut f = good.clone();
        f.routes[1].points.truncate(1);
        let e = MapFile::parse(&f.to_json()).unwrap_err();
        assert!(
            matches!(
                e,
                MapFileError::Route {
                    index: 1,
                    error: GeometryError::TooFewPoints,
                    ..
                }
            ),
            "{e}"
        );
        let mut f = good.clone();
        f.routes[2] = f.routes[0].clone();
        assert!(matches!(
            MapFile::parse(&f.to_json()).unwrap_err(),
            MapFileError::Route {
                error: GeometryError::DuplicateRoute,
                ..
            }
        ));
        let mut f = good.clone();
        f.routes[0].s_exit = 1e6;
        assert!(matches!(
            MapFile::parse(&f.to_json()).unwrap_err(),
            MapFileError::Route {
                error: GeometryError::BadJunctionSpan,
                ..
            }
        ));
        // A version-1 file (no conflicts) is read with an empty table.
        let mut v1: serde_json::Value = serde_json::from_str(&text).unwrap();
        v1["format"] = "rsu-map/1".into();
        v1.as_object_mut().unwrap().remove("conflicts");
        let old = MapFile::parse(&v1.to_string()).unwrap();
        assert!(old.conflicts.is_empty());
        let map = old.route_map().unwrap();
        assert_eq!(map.conflicts().count(), 0);
        assert_eq!(map.routes().count(), good.routes.len());
        // Conflicts: an unknown route, a route with itself, a pair twice, a span off the path.
        let conflict_error = |edit: &dyn Fn(&mut MapFile)| {
            let mut f = good.clone();
            edit(&mut f);
            match MapFile::parse(&f.to_json()).unwrap_err() {
                MapFileError::Conflict { error, .. } => error,
                e => panic!("not a conflict error: {e}"),
            }
        };
        assert_eq!(
            conflict_error(&|f| f.conflicts[0].a = [0, 0]),
            GeometryError::UnknownRoute
        );
        assert_eq!(
            conflict_error(&|f| f.conflicts[0].b = f.conflicts[0].a),
            GeometryError::BadConflictPair
        );
        assert_eq!(
            conflict_error(&|f| {
                let mut c = f.conflicts[0].clone();
                std::mem::swap(&mut c.a, &mut c.b);
                f.conflicts.push(c);
            }),
            GeometryError::BadConflictPair
        );
        for span in [[5.0, 4.0], [-1.0, 2.0], [0.0, 1e6]] {
            assert_eq!(
                conflict_error(&|f| f.conflicts[0].b_span = span),
                GeometryError::BadConflictSpan,
                "{span:?}"
            );
        }
        let mut f = good;
        f.routes.clear();
        assert!(matches!(
            MapFile::parse(&f.to_json()).unwrap_err(),
            MapFileError::NoRoutes
        ));
    }
}
