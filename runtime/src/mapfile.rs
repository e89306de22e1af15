//! The junction map file `rsu serve --map FILE` reads: a [`RouteMap`] with its map id, as JSON.
//!
//! The runtime does not know any map source; whoever surveys the junction (in SIL, hil_sim:
//! `hil-sim export-map --map M --out FILE`) writes this file. Format `rsu-map/1`:
//!
//! ```json
//! { "format": "rsu-map/1", "map_id": 1234, "name": "cross4", "approaches": 4,
//!   "area": [[x, y], ...],
//!   "routes": [ { "entry": 0, "exit": 2, "s_entry": 40.1, "s_exit": 65.3,
//!                 "points": [[x, y], ...] }, ... ] }
//! ```
//!
//! Map frame in metres (x east, y north); `area` is the junction polygon; each route is the
//! centre line from the start of the control zone to the end of the exit lane, with the arc
//! lengths where it enters and leaves the junction. Frames whose `map_id` differs from the
//! file's are refused by the service (they are of another junction). Unknown fields are errors.

use serde::{Deserialize, Serialize};

use crate::geometry::{GeometryError, RouteMap, RoutePath};

/// The format tag this version reads and writes.
pub const FORMAT: &str = "rsu-map/1";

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
                    "map file: format is {v:?}, this runtime reads {FORMAT:?}"
                )
            }
            MapFileError::Area(e) => write!(f, "map file: junction area: {e}"),
            MapFileError::Route {
                index,
                entry,
                exit,
                error,
            } => write!(f, "map file: route {index} ({entry} -> {exit}): {error}"),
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
        }
    }

    /// Reads and checks a file's text.
    pub fn parse(text: &str) -> Result<MapFile, MapFileError> {
        let file: MapFile = serde_json::from_str(text).map_err(MapFileError::Json)?;
        if file.format != FORMAT {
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
        let e = MapFile::parse(&text.replace("rsu-map/1", "rsu-map/9")).unwrap_err();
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
        let mut f = good;
        f.routes.clear();
        assert!(matches!(
            MapFile::parse(&f.to_json()).unwrap_err(),
            MapFileError::NoRoutes
        ));
    }
}
