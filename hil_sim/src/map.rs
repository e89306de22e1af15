//! The map model: lanes as centre polylines with widths, the junction area, movements (entry lane
//! → exit lane through the junction, each classified left / straight / right), conflict zones
//! between movements, right-of-way, stop lines, crosswalks and occluding corner buildings.
//!
//! Maps come from [`builtin`] (`cross4`, `skew`: no files needed) or from a SUMO network
//! ([`crate::sumo`]): one of CARLA's towns compiled into the crate ([`CARLA_TOWNS`]) or a file.
//! [`load`] takes the `--map` argument: `cross4 | skew | TOWN:ID | PATH.net.xml:ID`, where `TOWN`
//! is a short name, `town01` … `town07` or `town10hd` (any case; e.g. `town03:730`).
//! Every map is finished by [`Map::finish`], which computes the conflict zones and checks the
//! map, and can be handed to the runtime's observation builder through [`Map::route_map`].
//!
//! Conventions: x east, y north, m; headings counter-clockwise from +x; traffic keeps right.

use runtime::geometry::{RouteConflict, RouteMap, RoutePath, MAX_PATH_POINTS, MAX_ROUTES};
use weights::Role;

use crate::geom::{self, Polyline, P2};

/// Left, straight or right: how a movement turns.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Turn {
    /// Turns left (crosses the oncoming traffic, keep-right).
    Left,
    /// Goes straight on.
    Straight,
    /// Turns right.
    Right,
}

impl Turn {
    /// The policy role of this turn.
    pub fn role(self) -> Role {
        match self {
            Turn::Left => Role::Left,
            Turn::Straight => Role::Straight,
            Turn::Right => Role::Right,
        }
    }

    /// Classifies a movement by its heading change (exit − entry, rad): more than 30° is a turn,
    /// more than 150° a U-turn (`None`, not a movement the maps keep).
    pub fn classify(change: f64) -> Option<Turn> {
        let d = geom::wrap(change).to_degrees();
        if d.abs() > 150.0 {
            None
        } else if d > 30.0 {
            Some(Turn::Left)
        } else if d < -30.0 {
            Some(Turn::Right)
        } else {
            Some(Turn::Straight)
        }
    }
}

/// One lane outside the junction.
#[derive(Clone, Debug, PartialEq)]
pub struct Lane {
    /// Name (the SUMO lane id for networks).
    pub id: String,
    /// Centre line in the direction of travel.
    pub centre: Polyline,
    /// Width, m.
    pub width: f64,
}

/// A road meeting the junction.
#[derive(Clone, Debug, PartialEq)]
pub struct Approach {
    /// Index, also the `route_entry` / `route_exit` code on the wire.
    pub id: u8,
    /// Name (compass direction for built-in maps, edge ids for networks).
    pub name: String,
    /// Direction of travel of incoming traffic where it reaches the junction, rad.
    pub heading_in: f64,
    /// Incoming lanes (indices into [`Map::lanes`]), rightmost first.
    pub in_lanes: Vec<usize>,
    /// Outgoing lanes, rightmost first.
    pub out_lanes: Vec<usize>,
    /// Whether this road has priority (a major road).
    pub major: bool,
}

/// A way through the junction: entry lane, internal path, exit lane.
#[derive(Clone, Debug, PartialEq)]
pub struct Movement {
    /// Entry approach.
    pub entry: u8,
    /// Exit approach.
    pub exit: u8,
    /// Left, straight or right.
    pub turn: Turn,
    /// Incoming lane (index into [`Map::lanes`]).
    pub in_lane: usize,
    /// Outgoing lane.
    pub out_lane: usize,
    /// Centre line from the start of the incoming lane to the end of the outgoing one.
    pub path: Polyline,
    /// Arc length of the stop line, m.
    pub s_stop: f64,
    /// Arc length where the path enters the junction area, m.
    pub s_entry: f64,
    /// Arc length where it leaves the junction area, m.
    pub s_exit: f64,
    /// Movements this one must yield to (indices into [`Map::movements`]).
    pub yields_to: Vec<usize>,
}

/// Where two movements' swept paths overlap.
#[derive(Clone, Debug, PartialEq)]
pub struct Conflict {
    /// First movement.
    pub a: usize,
    /// Second movement (`a < b`).
    pub b: usize,
    /// Arc-length interval on `a`'s path in which a car on `a` can touch a car on `b`'s path, m.
    pub a_span: [f64; 2],
    /// The same on `b`'s path.
    pub b_span: [f64; 2],
    /// Both movements leave by the same exit lane (a merge rather than a crossing).
    pub merge: bool,
}

/// A pedestrian crossing over one approach.
#[derive(Clone, Debug, PartialEq)]
pub struct Crosswalk {
    /// The approach it crosses.
    pub approach: u8,
    /// One kerb end of its centre line.
    pub a: P2,
    /// The other kerb end.
    pub b: P2,
    /// Width, m.
    pub width: f64,
}

/// An occluding building footprint.
#[derive(Clone, Debug, PartialEq)]
pub struct Building {
    /// Footprint polygon, counter-clockwise.
    pub polygon: Vec<P2>,
    /// The polygon's bounding box `[min x, min y, max x, max y]` (for sight-line tests).
    pub bbox: [f64; 4],
}

impl Building {
    /// A building with this footprint (counter-clockwise).
    pub fn new(polygon: Vec<P2>) -> Building {
        let bbox = geom::bounding_box(&polygon);
        Building { polygon, bbox }
    }
}

/// A junction with everything the plant needs.
#[derive(Clone, Debug, PartialEq)]
pub struct Map {
    /// Name, as given to `--map`.
    pub name: String,
    /// Map id on the wire (`BevFrame::map_id`).
    pub id: u32,
    /// Junction area polygon.
    pub junction: Vec<P2>,
    /// Junction centre (mean of the polygon's corners).
    pub centre: P2,
    /// Roads meeting the junction, by id.
    pub approaches: Vec<Approach>,
    /// Lanes outside the junction.
    pub lanes: Vec<Lane>,
    /// Movements through the junction.
    pub movements: Vec<Movement>,
    /// Conflict zones (filled by [`Map::finish`]).
    pub conflicts: Vec<Conflict>,
    /// Crosswalks.
    pub crosswalks: Vec<Crosswalk>,
    /// Occluding buildings.
    pub buildings: Vec<Building>,
    /// Speed limit, m/s.
    pub speed_limit: f64,
}

/// Why a map cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// `--map` named no built-in map, no CARLA town junction and no `PATH.net.xml:JUNCTION_ID`.
    #[error(
        "unknown map '{0}': expected cross4, skew, a CARLA town's junction as TOWN:JUNCTION_ID \
         (town01 town02 town03 town04 town05 town06 town07 town10hd, e.g. town03:730) or \
         PATH.net.xml:JUNCTION_ID"
    )]
    UnknownMap(String),
    /// The network file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// What failed.
        source: std::io::Error,
    },
    /// The network file is not a usable SUMO network.
    #[error("{path}: {reason}")]
    BadNetwork {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The map's geometry is unusable.
    #[error("map '{map}': {reason}")]
    BadGeometry {
        /// The map.
        map: String,
        /// What is wrong.
        reason: String,
    },
}

/// Half the width of a car used to find conflict zones, plus a margin, m.
const CONFLICT_HALF_GAP_M: f64 = 1.4;
/// Extra centre-line gap for pairs where one movement turns, m.
const TURN_EXTRA_GAP_M: f64 = 0.6;
/// Half a car's length: conflict spans are widened by this, m.
const CONFLICT_PAD_M: f64 = 2.4;

impl Map {
    /// Computes the conflict zones, checks the map, and returns it ready for use.
    ///
    /// Checks: at least two approaches and one movement; approach ids are `0..n` in order; each
    /// movement's lanes and yield targets exist and its spans satisfy
    /// `0 ≤ s_stop ≤ s_entry ≤ s_exit ≤ length`; at most the runtime's route capacity of
    /// distinct entry → exit pairs.
    pub fn finish(mut self) -> Result<Map, MapError> {
        let bad = |reason: String| MapError::BadGeometry {
            map: self.name.clone(),
            reason,
        };
        if self.approaches.len() < 2 || self.movements.is_empty() {
            return Err(bad("needs at least two approaches and one movement".into()));
        }
        if self.junction.len() < 3 {
            return Err(bad("the junction polygon needs at least 3 corners".into()));
        }
        for (i, a) in self.approaches.iter().enumerate() {
            if usize::from(a.id) != i {
                return Err(bad(format!("approach #{i} has id {}", a.id)));
            }
        }
        for (i, m) in self.movements.iter().enumerate() {
            let len = m.path.length();
            if !(0.0 <= m.s_stop
                && m.s_stop <= m.s_entry + 1e-6
                && m.s_entry <= m.s_exit
                && m.s_exit <= len + 1e-6)
            {
                return Err(bad(format!(
                    "movement #{i} ({} -> {}): stop {:.1}, entry {:.1}, exit {:.1}, length {len:.1} out of order",
                    m.entry, m.exit, m.s_stop, m.s_entry, m.s_exit
                )));
            }
            if m.in_lane >= self.lanes.len()
                || m.out_lane >= self.lanes.len()
                || usize::from(m.entry) >= self.approaches.len()
                || usize::from(m.exit) >= self.approaches.len()
                || m.yields_to.iter().any(|&j| j >= self.movements.len())
            {
                return Err(bad(format!(
                    "movement #{i} refers to a missing lane, approach or movement"
                )));
            }
        }
        let n = self.centre_polygon();
        self.centre = n;
        let pairs = self.route_pairs().len();
        if pairs > MAX_ROUTES {
            return Err(bad(format!(
                "{pairs} entry -> exit pairs, the runtime holds at most {MAX_ROUTES}"
            )));
        }
        self.conflicts = compute_conflicts(&self.movements);
        Ok(self)
    }

    fn centre_polygon(&self) -> P2 {
        let n = self.junction.len() as f64;
        [
            self.junction.iter().map(|p| p[0]).sum::<f64>() / n,
            self.junction.iter().map(|p| p[1]).sum::<f64>() / n,
        ]
    }

    /// Whether a point lies in the junction area.
    pub fn in_junction(&self, p: P2) -> bool {
        geom::polygon_contains(&self.junction, p)
    }

    /// For each distinct `(entry, exit)`, the movement that stands for it on the wire: the one
    /// from the rightmost incoming lane. CAVs drive these movements.
    pub fn route_pairs(&self) -> Vec<(u8, u8, usize)> {
        let mut out: Vec<(u8, u8, usize)> = Vec::new();
        for (i, m) in self.movements.iter().enumerate() {
            if !out.iter().any(|&(e, x, _)| e == m.entry && x == m.exit) {
                out.push((m.entry, m.exit, i));
            }
        }
        out
    }

    /// The movement that stands for `entry → exit` (see [`Map::route_pairs`]).
    pub fn movement_for(&self, entry: u8, exit: u8) -> Option<usize> {
        self.movements
            .iter()
            .position(|m| m.entry == entry && m.exit == exit)
    }

    /// Conflicts involving movement `m`, as `(other, span on m, span on other, merge)`.
    pub fn conflicts_of(
        &self,
        m: usize,
    ) -> impl Iterator<Item = (usize, [f64; 2], [f64; 2], bool)> + '_ {
        self.conflicts.iter().filter_map(move |c| {
            if c.a == m {
                Some((c.b, c.a_span, c.b_span, c.merge))
            } else if c.b == m {
                Some((c.a, c.b_span, c.a_span, c.merge))
            } else {
                None
            }
        })
    }

    /// The runtime's view of this map: junction polygon, approach count and one route per
    /// `(entry, exit)` pair, resampled to the runtime's fixed capacity.
    pub fn route_map(&self) -> Result<RouteMap, MapError> {
        let bad = |reason: String| MapError::BadGeometry {
            map: self.name.clone(),
            reason,
        };
        // The runtime stores f32: work relative to nothing (absolute map coordinates stay well
        // within f32's exact range for junction-sized maps; CARLA towns are within ±500 m).
        let poly: Vec<[f32; 2]> =
            simplify_polygon(&self.junction, runtime::geometry::MAX_POLYGON_POINTS)
                .iter()
                .map(|p| [p[0] as f32, p[1] as f32])
                .collect();
        let mut rm = RouteMap::new(&poly, self.approaches.len() as u32)
            .map_err(|e| bad(format!("junction polygon: {e}")))?;
        let pairs = self.route_pairs();
        // Each route's arc-length scale: resampling shortens a curved path a little.
        let mut scale = Vec::with_capacity(pairs.len());
        for &(entry, exit, i) in &pairs {
            let m = &self.movements[i];
            let len = m.path.length();
            let r = m.path.resampled(2.0, MAX_PATH_POINTS);
            let k = r.length() / len;
            let pts: Vec<[f32; 2]> = r
                .points()
                .iter()
                .map(|p| [p[0] as f32, p[1] as f32])
                .collect();
            let rl = r.length() as f32;
            let path = RoutePath::new(
                &pts,
                ((m.s_entry * k) as f32).min(rl),
                ((m.s_exit * k) as f32).min(rl),
            )
            .map_err(|e| bad(format!("route {entry} -> {exit}: {e}")))?;
            rm.add_route(entry, exit, path)
                .map_err(|e| bad(format!("route {entry} -> {exit}: {e}")))?;
            scale.push((k, rl));
        }
        // The conflicts between the routes' movements, with the plant's right of way.
        for (ia, &(ea, xa, ma)) in pairs.iter().enumerate() {
            for (other, span_a, span_b, merge) in self.conflicts_of(ma) {
                let Some(ib) = pairs.iter().position(|p| p.2 == other) else {
                    continue;
                };
                if ib < ia {
                    continue;
                }
                let (eb, xb, mb) = pairs[ib];
                let on = |span: [f64; 2], (k, l): (f64, f32)| {
                    let a = ((span[0] * k) as f32).clamp(0.0, l);
                    [a, ((span[1] * k) as f32).clamp(a, l)]
                };
                let c = RouteConflict {
                    a_span: on(span_a, scale[ia]),
                    b_span: on(span_b, scale[ib]),
                    a_yields: self.movements[ma].yields_to.contains(&mb),
                    b_yields: self.movements[mb].yields_to.contains(&ma),
                    merge,
                };
                rm.add_conflict((ea, xa), (eb, xb), c)
                    .map_err(|e| bad(format!("conflict {ea} -> {xa} with {eb} -> {xb}: {e}")))?;
            }
        }
        Ok(rm)
    }
}

/// Keeps at most `max` corners of a polygon by dropping, one at a time, the corner whose removal
/// changes the area least.
fn simplify_polygon(poly: &[P2], max: usize) -> Vec<P2> {
    let mut p = poly.to_vec();
    while p.len() > max {
        let n = p.len();
        let mut best = (f64::INFINITY, 0);
        for i in 0..n {
            let (a, b, c) = (p[(i + n - 1) % n], p[i], p[(i + 1) % n]);
            let area = geom::cross(geom::sub(b, a), geom::sub(c, a)).abs();
            if area < best.0 {
                best = (area, i);
            }
        }
        p.remove(best.1);
    }
    p
}

fn compute_conflicts(movements: &[Movement]) -> Vec<Conflict> {
    let mut out = Vec::new();
    for a in 0..movements.len() {
        for b in a + 1..movements.len() {
            let (ma, mb) = (&movements[a], &movements[b]);
            if ma.entry == mb.entry && ma.in_lane == mb.in_lane {
                continue; // same lane in: ordinary car following
            }
            let merge = ma.out_lane == mb.out_lane;
            if let (Some(sa), Some(sb)) = (span_near(ma, mb), span_near(mb, ma)) {
                out.push(Conflict {
                    a,
                    b,
                    a_span: sa,
                    b_span: sb,
                    merge,
                });
            }
        }
    }
    out
}

/// The arc-length interval of `m`'s path, around the junction, within which it passes closer
/// than two half car widths (plus margin) to `o`'s path; padded by half a car length.
fn span_near(m: &Movement, o: &Movement) -> Option<[f64; 2]> {
    let lo = (m.s_entry - 4.0).max(0.0);
    let hi = (m.s_exit + 4.0).min(m.path.length());
    let (olo, ohi) = (
        (o.s_entry - 8.0).max(0.0),
        (o.s_exit + 8.0).min(o.path.length()),
    );
    // Turning vehicles sweep wider than their centre line (a truck's ends off-track by about a
    // metre in a junction curve), so pairs with a turn get a wider margin.
    let threshold = if m.turn == Turn::Straight && o.turn == Turn::Straight {
        2.0 * CONFLICT_HALF_GAP_M
    } else {
        2.0 * CONFLICT_HALF_GAP_M + TURN_EXTRA_GAP_M
    };
    let mut first = None;
    let mut last = None;
    let mut s = lo;
    while s <= hi {
        let p = m.path.point_at(s);
        let (so, lat) = o.path.project_near(p, olo, ohi);
        // The wider margin applies inside the junction only: outside it, lanes are parallel and
        // may be closer than that (3 m lanes).
        let inside = s >= m.s_entry && s <= m.s_exit && so >= o.s_entry && so <= o.s_exit;
        let limit = if inside {
            threshold
        } else {
            2.0 * CONFLICT_HALF_GAP_M
        };
        if lat.abs() < limit {
            first.get_or_insert(s);
            last = Some(s);
        }
        s += 0.25;
    }
    let (f, l) = (first?, last?);
    Some([
        (f - CONFLICT_PAD_M).max(0.0),
        (l + CONFLICT_PAD_M).min(m.path.length()),
    ])
}

/// Loads a map from a `--map` argument: `cross4`, `skew`, a CARLA town's junction (`town03:730`,
/// [`CARLA_TOWNS`]) or `PATH.net.xml:JUNCTION_ID`.
pub fn load(spec: &str) -> Result<Map, MapError> {
    match spec {
        "cross4" => builtin::cross4(),
        "skew" => builtin::skew(),
        _ => match spec.rsplit_once(':') {
            Some((path, id)) if path.ends_with(".xml") && !id.is_empty() => {
                crate::sumo::load_junction(std::path::Path::new(path), id)
            }
            Some((town, id)) if !id.is_empty() => match carla_town(town) {
                Some((name, file, text)) => crate::sumo::load_junction_text(text, name, file, id),
                None => Err(MapError::UnknownMap(spec.to_string())),
            },
            _ => Err(MapError::UnknownMap(spec.to_string())),
        },
    }
}

/// CARLA's towns as SUMO networks (MIT licence, `hil_sim/maps/carla/LICENSE-CARLA.txt`), built
/// into the crate so that `town03:730` works from any directory: `(short name, file, text)`.
pub const CARLA_TOWNS: [(&str, &str, &str); 8] = [
    (
        "town01",
        "Town01.net.xml",
        include_str!("../maps/carla/Town01.net.xml"),
    ),
    (
        "town02",
        "Town02.net.xml",
        include_str!("../maps/carla/Town02.net.xml"),
    ),
    (
        "town03",
        "Town03.net.xml",
        include_str!("../maps/carla/Town03.net.xml"),
    ),
    (
        "town04",
        "Town04.net.xml",
        include_str!("../maps/carla/Town04.net.xml"),
    ),
    (
        "town05",
        "Town05.net.xml",
        include_str!("../maps/carla/Town05.net.xml"),
    ),
    (
        "town06",
        "Town06.net.xml",
        include_str!("../maps/carla/Town06.net.xml"),
    ),
    (
        "town07",
        "Town07.net.xml",
        include_str!("../maps/carla/Town07.net.xml"),
    ),
    (
        "town10hd",
        "Town10HD.net.xml",
        include_str!("../maps/carla/Town10HD.net.xml"),
    ),
];

/// The built-in CARLA town called `name` (case-insensitive: `town03`, `Town03`).
fn carla_town(name: &str) -> Option<(&'static str, &'static str, &'static str)> {
    CARLA_TOWNS
        .iter()
        .find(|(short, _, _)| short.eq_ignore_ascii_case(name))
        .copied()
}

pub mod builtin {
    //! The built-in maps: a plain 4-way junction like CARLA Town03's junction 730 (`cross4`)
    //! and a skewed junction with other lane widths (`skew`). Both come from one parametric
    //! builder ([`Arm`], [`build`]), so any star-shaped junction can be described the same way.

    use super::*;

    /// One road of a parametric junction.
    #[derive(Clone, Debug)]
    pub struct Arm {
        /// Compass name.
        pub name: &'static str,
        /// Direction from the centre out along the road, rad.
        pub angle: f64,
        /// Lane width, m (one lane each way).
        pub lane_width: f64,
        /// Shoulder / parking strip outside the lane, m.
        pub shoulder: f64,
        /// Distance from the centre to where the road meets the junction area, m.
        pub edge: f64,
        /// Whether the road has priority.
        pub major: bool,
    }

    /// Length of each arm beyond the junction edge (the control zone), m.
    pub const ARM_LENGTH_M: f64 = 90.0;
    /// Sidewalk width between the road and the buildings, m.
    pub const SIDEWALK_M: f64 = 4.0;
    /// Crosswalk width, m.
    pub const CROSSWALK_WIDTH_M: f64 = 3.0;
    /// Gap between the junction edge and the near side of the crosswalk, m.
    pub const CROSSWALK_GAP_M: f64 = 0.5;
    /// Gap between the far side of the crosswalk and the stop line, m.
    pub const STOP_GAP_M: f64 = 1.0;
    /// How far buildings reach out along the roads, m.
    pub const BUILDING_DEPTH_M: f64 = 70.0;

    /// `cross4`: four roads at right angles, one 3.5 m lane each way with a 2.5 m shoulder, a
    /// 25 m square junction (CARLA Town03's junction 730 is about 27 × 26 m), crosswalks on every
    /// arm, buildings on all four corners 4 m behind the kerb. East–west is the major road.
    pub fn cross4() -> Result<Map, MapError> {
        let arm = |name, deg: f64, major| Arm {
            name,
            angle: deg.to_radians(),
            lane_width: 3.5,
            shoulder: 2.5,
            edge: 12.5,
            major,
        };
        build(
            "cross4",
            1,
            &[
                arm("east", 0.0, true),
                arm("north", 90.0, false),
                arm("west", 180.0, true),
                arm("south", 270.0, false),
            ],
            13.9,
        )
    }

    /// `skew`: a major road with 3.75 m lanes crossed at 65° by a minor road with 3.0 m lanes and
    /// narrow shoulders; the minor arms meet the junction at different distances (an offset
    /// junction), so turn paths and sight lines differ from `cross4`.
    pub fn skew() -> Result<Map, MapError> {
        build(
            "skew",
            2,
            &[
                Arm {
                    name: "east",
                    angle: 0.0,
                    lane_width: 3.75,
                    shoulder: 1.5,
                    edge: 13.0,
                    major: true,
                },
                Arm {
                    name: "northeast",
                    angle: 65f64.to_radians(),
                    lane_width: 3.0,
                    shoulder: 1.0,
                    edge: 18.0,
                    major: false,
                },
                Arm {
                    name: "west",
                    angle: 180f64.to_radians(),
                    lane_width: 3.75,
                    shoulder: 1.5,
                    edge: 13.0,
                    major: true,
                },
                Arm {
                    name: "southwest",
                    angle: 245f64.to_radians(),
                    lane_width: 3.0,
                    shoulder: 1.0,
                    edge: 16.0,
                    major: false,
                },
            ],
            13.9,
        )
    }

    /// Builds a junction from arms given counter-clockwise.
    pub fn build(name: &str, id: u32, arms: &[Arm], speed_limit: f64) -> Result<Map, MapError> {
        let bad = |reason: String| MapError::BadGeometry {
            map: name.to_string(),
            reason,
        };
        let n = arms.len();
        if n < 2 {
            return Err(bad("needs at least two arms".into()));
        }
        let left = |a: f64| geom::unit(a + std::f64::consts::FRAC_PI_2);
        let mut lanes = Vec::new();
        let mut approaches = Vec::new();
        let mut crosswalks = Vec::new();
        let mut junction = Vec::new();
        for (i, arm) in arms.iter().enumerate() {
            let u = geom::unit(arm.angle);
            // Inbound traffic drives towards the centre (heading angle + π) on the lane to the
            // right of that direction, i.e. to the left of `u` looking outwards.
            let off_in = geom::scale(left(arm.angle), arm.lane_width / 2.0);
            let off_out = geom::scale(left(arm.angle), -arm.lane_width / 2.0);
            let far = arm.edge + ARM_LENGTH_M;
            let pt = |t: f64, off: P2| geom::add(geom::scale(u, t), off);
            let lane_in = Polyline::new(&[pt(far, off_in), pt(arm.edge, off_in)])
                .map_err(|e| bad(e.to_string()))?;
            let lane_out = Polyline::new(&[pt(arm.edge, off_out), pt(far, off_out)])
                .map_err(|e| bad(e.to_string()))?;
            lanes.push(Lane {
                id: format!("{}_in", arm.name),
                centre: lane_in,
                width: arm.lane_width,
            });
            lanes.push(Lane {
                id: format!("{}_out", arm.name),
                centre: lane_out,
                width: arm.lane_width,
            });
            approaches.push(Approach {
                id: i as u8,
                name: arm.name.to_string(),
                heading_in: geom::wrap(arm.angle + std::f64::consts::PI),
                in_lanes: vec![2 * i],
                out_lanes: vec![2 * i + 1],
                major: arm.major,
            });
            let half_road = arm.lane_width + arm.shoulder;
            let cw_t = arm.edge + CROSSWALK_GAP_M + CROSSWALK_WIDTH_M / 2.0;
            crosswalks.push(Crosswalk {
                approach: i as u8,
                a: pt(cw_t, geom::scale(left(arm.angle), -(half_road + 1.0))),
                b: pt(cw_t, geom::scale(left(arm.angle), half_road + 1.0)),
                width: CROSSWALK_WIDTH_M,
            });
            // Junction polygon: the two kerb corners of this arm at the junction edge, right
            // (clockwise) corner first so the polygon runs counter-clockwise.
            junction.push(pt(arm.edge, geom::scale(left(arm.angle), -half_road)));
            junction.push(pt(arm.edge, geom::scale(left(arm.angle), half_road)));
        }
        let mut movements = Vec::new();
        for (i, ai) in arms.iter().enumerate() {
            for (j, aj) in arms.iter().enumerate() {
                if i == j {
                    continue;
                }
                let heading_in = ai.angle + std::f64::consts::PI;
                let Some(turn) = Turn::classify(aj.angle - heading_in) else {
                    continue;
                };
                let lin = &lanes[2 * i].centre;
                let lout = &lanes[2 * j + 1].centre;
                let p0 = *lin.points().last().unwrap_or(&[0.0, 0.0]);
                let p3 = lout.points()[0];
                let k = geom::dist(p0, p3) * 0.42;
                let p1 = geom::add(p0, geom::scale(geom::unit(heading_in), k));
                let p2 = geom::sub(p3, geom::scale(geom::unit(aj.angle), k));
                let curve: Vec<P2> = (0..=16)
                    .map(|q| {
                        let t = q as f64 / 16.0;
                        let w = [
                            (1.0 - t).powi(3),
                            3.0 * (1.0 - t).powi(2) * t,
                            3.0 * (1.0 - t) * t * t,
                            t.powi(3),
                        ];
                        [
                            w[0] * p0[0] + w[1] * p1[0] + w[2] * p2[0] + w[3] * p3[0],
                            w[0] * p0[1] + w[1] * p1[1] + w[2] * p2[1] + w[3] * p3[1],
                        ]
                    })
                    .collect();
                let inner = Polyline::new(&curve).map_err(|e| bad(e.to_string()))?;
                let path = lin.join(&inner).join(lout);
                let s_entry = lin.length();
                let s_exit = s_entry + inner.length();
                let s_stop = s_entry - CROSSWALK_GAP_M - CROSSWALK_WIDTH_M - STOP_GAP_M;
                movements.push(Movement {
                    entry: i as u8,
                    exit: j as u8,
                    turn,
                    in_lane: 2 * i,
                    out_lane: 2 * j + 1,
                    path,
                    s_stop,
                    s_entry,
                    s_exit,
                    yields_to: Vec::new(),
                });
            }
        }
        let mut buildings = Vec::new();
        for i in 0..n {
            let (a, b) = (&arms[i], &arms[(i + 1) % n]);
            // The building between arm a and the next arm counter-clockwise, b: bounded by the
            // line parallel to a on its left (seen outwards) and the line parallel to b on its
            // right, each a sidewalk behind the kerb.
            let (ua, ub) = (geom::unit(a.angle), geom::unit(b.angle));
            let da = a.lane_width + a.shoulder + SIDEWALK_M;
            let db = b.lane_width + b.shoulder + SIDEWALK_M;
            let oa = geom::scale(left(a.angle), da);
            let ob = geom::scale(left(b.angle), -db);
            // Solve oa + ua·t = ob + ub·r.
            let det = geom::cross(ua, geom::scale(ub, -1.0));
            if det.abs() < 1e-6 {
                continue; // parallel arms (a straight road): no corner between them
            }
            let rhs = geom::sub(ob, oa);
            let t = geom::cross(rhs, geom::scale(ub, -1.0)) / det;
            let corner = geom::add(oa, geom::scale(ua, t));
            let span = geom::wrap(b.angle - a.angle).rem_euclid(std::f64::consts::TAU);
            if span >= std::f64::consts::PI - 1e-6 {
                continue; // reflex sector: open ground
            }
            let l = BUILDING_DEPTH_M;
            buildings.push(Building::new(vec![
                corner,
                geom::add(corner, geom::scale(ua, l)),
                geom::add(corner, geom::add(geom::scale(ua, l), geom::scale(ub, l))),
                geom::add(corner, geom::scale(ub, l)),
            ]));
        }
        let mut map = Map {
            name: name.to_string(),
            id,
            junction,
            centre: [0.0, 0.0],
            approaches,
            lanes,
            movements,
            conflicts: Vec::new(),
            crosswalks,
            buildings,
            speed_limit,
        };
        map = map.finish()?;
        assign_priority_yields(&mut map);
        Ok(map)
    }

    /// Right-of-way on a priority junction: a movement yields to a conflicting one if its road is
    /// minor and the other's major; on roads of equal rank, a left turn yields to the other's
    /// straight or right movement (keep-right rules).
    pub fn assign_priority_yields(map: &mut Map) {
        let n = map.movements.len();
        let mut yields: Vec<Vec<usize>> = vec![Vec::new(); n];
        for c in &map.conflicts {
            for (me, other) in [(c.a, c.b), (c.b, c.a)] {
                let (m, o) = (&map.movements[me], &map.movements[other]);
                let (rm, ro) = (
                    map.approaches[usize::from(m.entry)].major,
                    map.approaches[usize::from(o.entry)].major,
                );
                let y = (!rm && ro) || (rm == ro && m.turn == Turn::Left && o.turn != Turn::Left);
                if y {
                    yields[me].push(other);
                }
            }
        }
        for (m, y) in map.movements.iter_mut().zip(yields) {
            m.yields_to = y;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::geometry::JunctionGeometry;

    #[test]
    fn cross4_has_twelve_classified_movements_and_crossing_conflicts() {
        let m = builtin::cross4().unwrap();
        assert_eq!(m.approaches.len(), 4);
        assert_eq!(m.movements.len(), 12);
        for t in [Turn::Left, Turn::Straight, Turn::Right] {
            assert_eq!(m.movements.iter().filter(|x| x.turn == t).count(), 4);
        }
        // South → north straight (3 → 1) crosses west → east straight (2 → 0).
        let sn = m.movement_for(3, 1).unwrap();
        let we = m.movement_for(2, 0).unwrap();
        let c: Vec<_> = m.conflicts_of(sn).filter(|c| c.0 == we).collect();
        assert_eq!(c.len(), 1);
        let span = c[0].1;
        let mv = &m.movements[sn];
        assert!(
            span[0] > mv.s_entry - 3.0 && span[1] < mv.s_exit + 3.0,
            "{span:?}"
        );
        // A right turn from the south (3 → 0) does not cross the north → south straight.
        let r = m.movement_for(3, 0).unwrap();
        let ns = m.movement_for(1, 3).unwrap();
        assert!(m.conflicts_of(r).all(|c| c.0 != ns));
        // Minor straight yields to major straight; major straight yields to nobody minor.
        assert!(m.movements[sn].yields_to.contains(&we));
        assert!(!m.movements[we].yields_to.contains(&sn));
        assert_eq!(m.buildings.len(), 4);
        assert_eq!(m.crosswalks.len(), 4);
    }

    #[test]
    fn route_map_agrees_with_the_movements() {
        for m in [builtin::cross4().unwrap(), builtin::skew().unwrap()] {
            let rm = m.route_map().unwrap();
            assert_eq!(rm.approach_count(), 4);
            for (e, x, i) in m.route_pairs() {
                let r = rm.route(e, x).unwrap();
                let mv = &m.movements[i];
                assert!((f64::from(r.length()) - mv.path.length()).abs() < 1.0);
                assert!((f64::from(r.s_entry()) - mv.s_entry).abs() < 1.0);
            }
            assert!(rm.contains([m.centre[0] as f32, m.centre[1] as f32]));
            // Buildings stay off the road: no movement's centre line enters one.
            for b in &m.buildings {
                for mv in &m.movements {
                    for w in mv.path.points().windows(2) {
                        assert!(
                            !geom::segment_hits_polygon(&b.polygon, w[0], w[1]),
                            "{}",
                            m.name
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn bad_map_arguments_are_named() {
        let e = load("cross5").unwrap_err().to_string();
        assert!(e.contains("unknown map 'cross5'"), "{e}");
        assert!(load("nonexistent.net.xml").is_err());
        let e = load("/no/such/file.net.xml:730").unwrap_err().to_string();
        assert!(e.contains("/no/such/file.net.xml"), "{e}");
    }
}
