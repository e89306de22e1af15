//! Reader for SUMO `.net.xml` networks: extracts one junction with its approaches as a [`Map`].
//!
//! [`load_junction`] reads a network written by SUMO's `netconvert` (for example CARLA's towns,
//! converted from OpenDRIVE) and builds the plant's map of one junction; [`junctions`] lists the
//! junctions a network holds. `--map PATH.net.xml:ID` reaches the reader through
//! [`crate::map::load`], and so does a built-in CARLA town's `--map TOWN:ID` (`town03:730`),
//! through [`load_junction_text`].
//!
//! ```
//! let map = hil_sim::sumo::load_junction("maps/carla/Town03.net.xml".as_ref(), "730")?;
//! assert_eq!(map.approaches.len(), 4);
//! # Ok::<(), hil_sim::map::MapError>(())
//! ```
//!
//! # What it reads
//!
//! - `<junction>`: `type`, `shape` (the junction area; z is ignored), `incLanes`, and its
//!   `<request index response foes>` rows (the right-of-way matrix).
//! - `<edge>` / `<lane>`: `from`, `to`, `function`; each lane's `index`, `shape`, `width`
//!   (SUMO's default 3.2 m when absent), `speed`, `allow` / `disallow` and the `type` that
//!   OpenDRIVE imports write (`driving`, `parking`, ...).
//! - `<connection from to fromLane toLane via state>`, including the connections from internal
//!   lanes that chain one `via` lane to the next.
//!
//! Only the parts of the network this junction uses are checked for number syntax; element
//! structure (ids, lane indices, connection ends) is checked for the whole file.
//!
//! # Rules
//!
//! - **Map identity.** The map's `name` is `"{path}:{id}"` as given. Its wire `id` is the 64-bit
//!   FNV-1a hash ([`runtime::obs::fnv1a`]) of `"{file name}:{id}"`, truncated to `u32`: the file
//!   name without its directory, so the same junction has the same id wherever the file lives.
//!   Ids below 16 are left to the built-in maps: a hash landing there is moved up by 16.
//! - **Junction types.** Unsignalized types are read: `priority`, `priority_stop`,
//!   `right_before_left`, `left_before_right`, `allway_stop`, `zipper`, `unregulated`.
//!   `internal`, `dead_end`, signalized (`traffic_light*`), rail and district junctions are
//!   refused with the reason.
//! - **Usable lanes.** A lane carries the plant's cars if its edge is a normal edge (no
//!   `function`, or `function="normal"`), passenger cars may use it (`allow` lists `passenger` or
//!   `all`; otherwise `disallow` lists neither), and its `type`, when present, is not one of
//!   [`NOT_FOR_CARS`] (CARLA's parking strips and shared `bidirectional` centre lanes have speed
//!   limits of 1.39 m/s and are not through lanes). Only usable lanes joined by a movement enter
//!   the map.
//! - **Movements.** Every connection from one of the junction's incoming lanes (`incLanes`,
//!   internal lanes skipped) to an outgoing lane, both usable. Its path is the incoming centre
//!   line, then the internal lane(s) (`via`, following the connections from internal lanes to
//!   further internal lanes), then the outgoing centre line; `s_entry` is where the internal part
//!   starts and `s_exit` where the outgoing part starts. Without internal lanes (networks built
//!   with `--no-internal-links`) a cubic Bézier tangent to both lanes bridges the junction. The
//!   turn is [`Turn::classify`] of the exit heading (over the outgoing centre line's first 5 m)
//!   minus the entry heading (over the incoming centre line's last 5 m); U-turns are dropped.
//! - **Control zone.** Every incoming centre line is the last [`APPROACH_LENGTH_M`] before the
//!   junction and every outgoing one the first [`EXIT_LENGTH_M`] after it: longer lanes are cut,
//!   shorter ones extended through the neighbouring junction by the straightest connection
//!   (smallest heading change; its internal lanes included), repeatedly, and if the network ends,
//!   straight on along the last 5 m. A lane that leads back into this junction within that
//!   length is a stub, not a road: its movements are dropped. Where pieces join, points of the
//!   next piece that lie just behind the end of the last (CARLA's conversion leaves internal
//!   lanes starting up to half a metre back) are dropped, and so are points where the line would
//!   turn back by more than 90° (overlapping junctions whose internal lanes reverse).
//! - **Approaches.** The incoming and outgoing edges with map lanes are grouped into roads: an
//!   incoming edge and an outgoing edge belong to one road if their ids are `X` and `-X`, else if
//!   the outgoing edge leads to the junction the incoming one comes from (and their ends at this
//!   junction lie within 60° of each other as seen from the centre), else if those ends lie
//!   within 25°. Edges left over are one-way roads of their own. Approach ids `0..n` run
//!   counter-clockwise from east by the bearing from the junction centre (mean of the polygon's
//!   corners) to the mean of the road's lane ends at the junction. `heading_in` is the mean
//!   direction of travel of the incoming lanes over their last 5 m (the reverse of the outgoing
//!   direction for a road without incoming lanes). An approach is named after its edges,
//!   `"in -2, out 2"`; its lanes are listed rightmost (SUMO lane index 0) first.
//! - **Right of way.** Request row `index` = *i* is the *junction index* of a connection:
//!   SUMO numbers the connections in the order of the junction's `incLanes` and, per lane, in
//!   the order of the `<connection>` elements (SUMO's documentation, "SUMO Road Networks",
//!   section "Indices of a connection"). The `linkIndex` attribute is not used: it is the index
//!   of the traffic-light signal and present only on signal-controlled connections. In
//!   `response` and `foes` the rightmost character is link 0 ("the bitstrings ... must be read
//!   from right to left (response to link 0 is the rightmost entry)", same page, "Requests"), so
//!   bit *j* counted from the right set in row *i* means link *i* yields to link *j*. A movement
//!   yields to the movements of those links (links this map does not keep, and indices past the
//!   vehicle links, which are pedestrian crossings, are ignored). An approach is **major** if
//!   none of its straight and right-turn movements (its left turns if it has no other) yields to
//!   a vehicle link from another road. Without request rows, an approach is major if one of those movements'
//!   connections has `state="M"`, and the yields come from
//!   [`builtin::assign_priority_yields`].
//! - **Stop line.** Where the road has a crosswalk, [`STOP_GAP_M`] before it; the stop line is
//!   never beyond the lane end (SUMO's stop position).
//! - **Crosswalks** (SUMO networks from CARLA have none, so they are placed): one per approach,
//!   its centre line [`CROSSWALK_OFFSET_M`] outside the most upstream of the road's lane ends and
//!   of the junction polygon's corners across the road, spanning all the road's lanes (any type)
//!   plus [`KERB_MARGIN_M`] each side, [`CROSSWALK_WIDTH_M`] wide.
//! - **Buildings** (placed too): one in each corner between consecutive approaches that spans
//!   less than 180°, a parallelogram whose corner is [`BUILDING_SETBACK_M`] behind the outermost
//!   lane edge of both roads and whose sides run out along both roads' directions. The sides
//!   are the largest pair (by area) from [`BUILDING_DEPTHS_M`] that keeps the footprint
//!   [`BUILDING_CLEARANCE_M`] clear of every lane edge in the network, every movement path and
//!   the junction area; if none does, or the corner does not lie within the sector (or lies more
//!   than 60 m from the centre), there is no building there.

use std::collections::HashMap;
use std::path::Path;

use crate::geom::{self, Polyline, P2};
use crate::map::{builtin, Approach, Building, Crosswalk, Lane, Map, MapError, Movement, Turn};

/// Length of each incoming centre line up to the junction (the control zone), m.
pub const APPROACH_LENGTH_M: f64 = 80.0;
/// Length of each outgoing centre line after the junction, m.
pub const EXIT_LENGTH_M: f64 = 60.0;
/// Width of a lane without a `width` attribute (SUMO's default), m.
pub const DEFAULT_LANE_WIDTH_M: f64 = 3.2;
/// Lane `type`s (as OpenDRIVE imports write them) that are not through lanes for cars.
pub const NOT_FOR_CARS: [&str; 13] = [
    "parking",
    "sidewalk",
    "shoulder",
    "biking",
    "bidirectional",
    "border",
    "median",
    "curb",
    "restricted",
    "rail",
    "tram",
    "stop",
    "none",
];
/// Crosswalk width, m.
pub const CROSSWALK_WIDTH_M: f64 = 3.0;
/// Distance from where a road meets the junction to its crosswalk's centre line, m.
pub const CROSSWALK_OFFSET_M: f64 = 2.0;
/// How far a crosswalk reaches beyond the road's outer lane edges, m.
pub const KERB_MARGIN_M: f64 = 1.0;
/// Gap between the stop line and the crosswalk's near side, m.
pub const STOP_GAP_M: f64 = 1.0;
/// Distance from the outermost lane edge to a building, m.
pub const BUILDING_SETBACK_M: f64 = 4.0;
/// Side lengths tried for a building, largest first, m.
pub const BUILDING_DEPTHS_M: [f64; 5] = [60.0, 45.0, 30.0, 20.0, 12.0];
/// Least distance between a building and a lane edge, movement path edge or the junction, m.
pub const BUILDING_CLEARANCE_M: f64 = 1.0;

/// Length over which entry and exit headings are measured, m.
const HEADING_CHORD_M: f64 = 5.0;
/// Junction types this reader accepts.
const UNSIGNALIZED: [&str; 7] = [
    "priority",
    "priority_stop",
    "right_before_left",
    "left_before_right",
    "allway_stop",
    "zipper",
    "unregulated",
];
/// Pieces of a path (lanes, internal lanes) closer than this at a joint are snapped together, m.
const JOIN_SNAP_M: f64 = 0.1;
/// A piece of path that starts up to this far behind the end of the one before is trimmed, m.
const JOIN_OVERLAP_M: f64 = 2.0;
/// Request indices at or above this are refused (SUMO allows 256 links per junction).
const MAX_LINKS: usize = 1024;
/// Most lanes chained to extend one centre line, and most internal lanes in one `via` chain.
const MAX_CHAIN: usize = 16;

/// One junction of a network, as listed by [`junctions`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct JunctionInfo {
    /// The junction id (what follows the `:` in `--map PATH.net.xml:ID`).
    pub id: String,
    /// Its SUMO `type` (`priority`, `traffic_light`, `internal`, ...).
    pub kind: String,
    /// Number of edges among its incoming lanes, internal lanes left out (read from the lane
    /// ids, which SUMO writes as `EDGE_INDEX`).
    pub incoming_edges: usize,
}

/// Lists the junctions of the SUMO network at `path` in file order, internal ones included.
pub fn junctions(path: &Path) -> Result<Vec<JunctionInfo>, MapError> {
    let shown = path.display().to_string();
    let text = read(path, &shown)?;
    let bad = |reason: String| MapError::BadNetwork {
        path: shown.clone(),
        reason,
    };
    let doc = parse_xml(&text).map_err(bad)?;
    let out = doc
        .root_element()
        .children()
        .filter(|n| n.has_tag_name("junction"))
        .map(|n| {
            let mut edges: Vec<&str> = n
                .attribute("incLanes")
                .unwrap_or("")
                .split_whitespace()
                .filter(|l| !l.starts_with(':'))
                .map(|l| l.rsplit_once('_').map_or(l, |(e, _)| e))
                .collect();
            edges.dedup();
            JunctionInfo {
                id: n.attribute("id").unwrap_or("").to_string(),
                kind: n.attribute("type").unwrap_or("").to_string(),
                incoming_edges: edges.len(),
            }
        })
        .collect();
    Ok(out)
}

/// Loads junction `id` of the SUMO network at `path` as a finished [`Map`] (conflicts computed,
/// right of way set), following the rules in the [module documentation](self).
///
/// Errors: [`MapError::Io`] if the file cannot be read; [`MapError::BadNetwork`] naming what is
/// wrong if it is not a SUMO network, has no junction `id` (the message lists some that exist),
/// the junction is of a type this reader refuses, has fewer than two usable approaches or no
/// usable movement, or a value it needs is malformed; [`MapError::BadGeometry`] if the result
/// fails [`Map::finish`] (for example more entry → exit pairs than the runtime holds).
pub fn load_junction(path: &Path, id: &str) -> Result<Map, MapError> {
    let shown = path.display().to_string();
    let text = read(path, &shown)?;
    let file = path
        .file_name()
        .map_or_else(|| shown.clone(), |f| f.to_string_lossy().into_owned());
    load_junction_text(&text, &shown, &file, id)
}

/// [`load_junction`] on the text of a network: `shown` names it in errors and in the map's
/// name (`{shown}:{id}`), `file` (its file name) makes the map's wire id.
pub fn load_junction_text(text: &str, shown: &str, file: &str, id: &str) -> Result<Map, MapError> {
    let bad = |reason: String| MapError::BadNetwork {
        path: shown.to_string(),
        reason,
    };
    let doc = parse_xml(text).map_err(bad)?;
    let net = Net::parse(&doc).map_err(bad)?;
    let junction = find_junction(&doc, id).map_err(bad)?;
    let name = format!("{shown}:{id}");
    let built = build(&net, junction, name, map_id(file, id)).map_err(bad)?;
    let Built { map, yields } = built;
    let mut map = map.finish()?;
    match yields {
        Some(y) => {
            for (m, y) in map.movements.iter_mut().zip(y) {
                m.yields_to = y;
            }
        }
        None => builtin::assign_priority_yields(&mut map),
    }
    Ok(map)
}

fn read(path: &Path, shown: &str) -> Result<String, MapError> {
    std::fs::read_to_string(path).map_err(|source| MapError::Io {
        path: shown.to_string(),
        source,
    })
}

fn parse_xml(text: &str) -> Result<roxmltree::Document<'_>, String> {
    let doc = roxmltree::Document::parse(text).map_err(|e| format!("not XML: {e}"))?;
    let root = doc.root_element().tag_name().name();
    if root != "net" {
        return Err(format!(
            "not a SUMO network: the root element is <{root}>, expected <net>"
        ));
    }
    Ok(doc)
}

/// The wire id of junction `id` in file `file` (see the module documentation).
fn map_id(file: &str, id: &str) -> u32 {
    let h = runtime::obs::fnv1a(format!("{file}:{id}").as_bytes()) as u32;
    if h < 16 {
        h + 16
    } else {
        h
    }
}

// ---------------------------------------------------------------------------------------------
// The network, as far as the reader needs it.

struct EdgeRec<'a> {
    id: &'a str,
    from: &'a str,
    to: &'a str,
    normal: bool,
    /// Lanes (indices into `Net::lanes`), by lane index.
    lanes: Vec<usize>,
}

struct LaneRec<'a> {
    id: &'a str,
    edge: usize,
    index: u32,
    shape: Option<&'a str>,
    width: Option<&'a str>,
    speed: Option<&'a str>,
    for_cars: bool,
}

struct ConnRec<'a> {
    from: usize,
    to: usize,
    from_lane: u32,
    to_lane: u32,
    via: Option<&'a str>,
    state: &'a str,
}

struct Net<'a> {
    edges: Vec<EdgeRec<'a>>,
    lanes: Vec<LaneRec<'a>>,
    lane_ix: HashMap<&'a str, usize>,
    conns: Vec<ConnRec<'a>>,
    /// Connections leaving each (edge, lane index), in file order.
    conns_from: HashMap<(usize, u32), Vec<usize>>,
    /// Connections from normal edges reaching each (edge, lane index), in file order.
    conns_to: HashMap<(usize, u32), Vec<usize>>,
}

fn passenger_allowed(allow: Option<&str>, disallow: Option<&str>) -> bool {
    let names = |s: &str| s.split_whitespace().any(|c| c == "passenger" || c == "all");
    match (allow, disallow) {
        (Some(a), _) => names(a),
        (None, Some(d)) => !names(d),
        (None, None) => true,
    }
}

impl<'a> Net<'a> {
    fn parse(doc: &'a roxmltree::Document<'a>) -> Result<Net<'a>, String> {
        let mut net = Net {
            edges: Vec::new(),
            lanes: Vec::new(),
            lane_ix: HashMap::new(),
            conns: Vec::new(),
            conns_from: HashMap::new(),
            conns_to: HashMap::new(),
        };
        let mut edge_ix: HashMap<&str, usize> = HashMap::new();
        let root = doc.root_element();
        for e in root.children().filter(|n| n.has_tag_name("edge")) {
            let id = e
                .attribute("id")
                .ok_or_else(|| format!("an <edge> (line {}) has no id", line(doc, e)))?;
            let function = e.attribute("function").unwrap_or("normal");
            let normal = function == "normal";
            let ei = net.edges.len();
            if edge_ix.insert(id, ei).is_some() {
                return Err(format!("edge '{id}' is defined twice"));
            }
            let mut lanes = Vec::new();
            for l in e.children().filter(|n| n.has_tag_name("lane")) {
                let lid = l
                    .attribute("id")
                    .ok_or_else(|| format!("a lane of edge '{id}' has no id"))?;
                let index = l
                    .attribute("index")
                    .ok_or_else(|| format!("lane '{lid}' has no index"))?;
                let index: u32 = index
                    .parse()
                    .map_err(|_| format!("lane '{lid}': index '{index}' is not a lane number"))?;
                let kind = l.attribute("type");
                let li = net.lanes.len();
                net.lanes.push(LaneRec {
                    id: lid,
                    edge: ei,
                    index,
                    shape: l.attribute("shape"),
                    width: l.attribute("width"),
                    speed: l.attribute("speed"),
                    for_cars: normal
                        && passenger_allowed(l.attribute("allow"), l.attribute("disallow"))
                        && !kind.is_some_and(|k| NOT_FOR_CARS.contains(&k)),
                });
                if net.lane_ix.insert(lid, li).is_some() {
                    return Err(format!("lane '{lid}' is defined twice"));
                }
                lanes.push(li);
            }
            lanes.sort_by_key(|&li| net.lanes[li].index);
            for (k, &li) in lanes.iter().enumerate() {
                if net.lanes[li].index as usize != k {
                    return Err(format!(
                        "edge '{id}': lane indices are not 0..{} (lane '{}' has index {})",
                        lanes.len(),
                        net.lanes[li].id,
                        net.lanes[li].index
                    ));
                }
            }
            net.edges.push(EdgeRec {
                id,
                from: e.attribute("from").unwrap_or(""),
                to: e.attribute("to").unwrap_or(""),
                normal,
                lanes,
            });
        }
        for c in root.children().filter(|n| n.has_tag_name("connection")) {
            let attr = |name: &str| {
                c.attribute(name).ok_or_else(|| {
                    format!("a <connection> (line {}) has no '{name}'", line(doc, c))
                })
            };
            let edge = |name: &str| -> Result<usize, String> {
                let id = attr(name)?;
                edge_ix.get(id).copied().ok_or_else(|| {
                    format!(
                        "a <connection> (line {}) refers to edge '{id}', which is not in the network",
                        line(doc, c)
                    )
                })
            };
            let lane = |name: &str, edge: usize| -> Result<u32, String> {
                let v = attr(name)?;
                let k: u32 = v.parse().map_err(|_| {
                    format!(
                        "a <connection> (line {}): {name} '{v}' is not a lane number",
                        line(doc, c)
                    )
                })?;
                if k as usize >= net.edges[edge].lanes.len() {
                    return Err(format!(
                        "a <connection> (line {}): edge '{}' has no lane {k}",
                        line(doc, c),
                        net.edges[edge].id
                    ));
                }
                Ok(k)
            };
            let (from, to) = (edge("from")?, edge("to")?);
            let conn = ConnRec {
                from,
                to,
                from_lane: lane("fromLane", from)?,
                to_lane: lane("toLane", to)?,
                via: c.attribute("via"),
                state: c.attribute("state").unwrap_or(""),
            };
            let ci = net.conns.len();
            net.conns_from
                .entry((conn.from, conn.from_lane))
                .or_default()
                .push(ci);
            if net.edges[conn.from].normal {
                net.conns_to
                    .entry((conn.to, conn.to_lane))
                    .or_default()
                    .push(ci);
            }
            net.conns.push(conn);
        }
        Ok(net)
    }

    fn lane_of(&self, edge: usize, index: u32) -> Option<usize> {
        self.edges[edge].lanes.get(index as usize).copied()
    }

    /// The points of a lane's shape (internal lanes may be a single point).
    fn points(&self, lane: usize) -> Result<Vec<P2>, String> {
        let l = &self.lanes[lane];
        let s = l
            .shape
            .ok_or_else(|| format!("lane '{}' has no shape", l.id))?;
        parse_points(s).map_err(|e| format!("lane '{}': shape {e}", l.id))
    }

    /// The shape of a lane outside a junction: at least two distinct points.
    fn shape(&self, lane: usize) -> Result<Vec<P2>, String> {
        let l = &self.lanes[lane];
        let pts = self.points(lane)?;
        if Polyline::new(&pts).is_err() {
            return Err(format!(
                "lane '{}': shape has fewer than two distinct points",
                l.id
            ));
        }
        Ok(pts)
    }

    fn width(&self, lane: usize) -> Result<f64, String> {
        let l = &self.lanes[lane];
        match l.width {
            None => Ok(DEFAULT_LANE_WIDTH_M),
            Some(w) => match w.parse::<f64>() {
                Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
                _ => Err(format!("lane '{}': width '{w}' is not a width in m", l.id)),
            },
        }
    }

    fn speed(&self, lane: usize) -> Result<f64, String> {
        let l = &self.lanes[lane];
        let s = l
            .speed
            .ok_or_else(|| format!("lane '{}' has no speed", l.id))?;
        match s.parse::<f64>() {
            Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
            _ => Err(format!(
                "lane '{}': speed '{s}' is not a speed in m/s",
                l.id
            )),
        }
    }

    /// The points of the internal lanes a connection passes, following connections from internal
    /// lanes to further internal lanes.
    fn via_points(&self, conn: usize) -> Result<Vec<P2>, String> {
        let target = self.conns[conn].to;
        let mut pts = Vec::new();
        let mut via = self.conns[conn].via;
        let mut steps = 0;
        while let Some(v) = via {
            steps += 1;
            if steps > MAX_CHAIN {
                return Err(format!(
                    "the internal lanes after '{v}' do not lead out of the junction"
                ));
            }
            let li = *self
                .lane_ix
                .get(v)
                .ok_or_else(|| format!("internal lane '{v}' is not in the network"))?;
            append(&mut pts, &self.points(li)?);
            let l = &self.lanes[li];
            let next = self
                .conns_from
                .get(&(l.edge, l.index))
                .and_then(|cs| {
                    cs.iter()
                        .find(|&&c| self.conns[c].to == target)
                        .or(cs.first())
                })
                .map(|&c| &self.conns[c]);
            via = next.and_then(|c| c.via);
        }
        Ok(pts)
    }

    /// The straightest usable connection into `lane` at its upstream junction (not at `avoid`):
    /// `(lane before, internal points)`.
    fn predecessor(&self, lane: usize, avoid: &str) -> Result<Option<(usize, Vec<P2>)>, String> {
        let l = &self.lanes[lane];
        if self.edges[l.edge].from == avoid {
            return Ok(None);
        }
        let Some(list) = self.conns_to.get(&(l.edge, l.index)) else {
            return Ok(None);
        };
        let h = start_heading(&self.shape(lane)?);
        let mut best: Option<(f64, usize, usize)> = None;
        for &c in list {
            let conn = &self.conns[c];
            let Some(p) = self.lane_of(conn.from, conn.from_lane) else {
                continue;
            };
            if !self.lanes[p].for_cars {
                continue;
            }
            let d = geom::wrap(h - end_heading(&self.shape(p)?)).abs();
            if Turn::classify(d).is_some() && best.is_none_or(|b| d < b.0) {
                best = Some((d, c, p));
            }
        }
        match best {
            Some((_, c, p)) => Ok(Some((p, self.via_points(c)?))),
            None => Ok(None),
        }
    }

    /// The straightest usable connection out of `lane` at its downstream junction (not at
    /// `avoid`): `(internal points, lane after)`.
    fn successor(&self, lane: usize, avoid: &str) -> Result<Option<(Vec<P2>, usize)>, String> {
        let l = &self.lanes[lane];
        if self.edges[l.edge].to == avoid {
            return Ok(None);
        }
        let Some(list) = self.conns_from.get(&(l.edge, l.index)) else {
            return Ok(None);
        };
        let h = end_heading(&self.shape(lane)?);
        let mut best: Option<(f64, usize, usize)> = None;
        for &c in list {
            let conn = &self.conns[c];
            let Some(n) = self.lane_of(conn.to, conn.to_lane) else {
                continue;
            };
            if !self.lanes[n].for_cars {
                continue;
            }
            let d = geom::wrap(start_heading(&self.shape(n)?) - h).abs();
            if Turn::classify(d).is_some() && best.is_none_or(|b| d < b.0) {
                best = Some((d, c, n));
            }
        }
        match best {
            Some((_, c, n)) => Ok(Some((self.via_points(c)?, n))),
            None => Ok(None),
        }
    }

    /// `lane`'s centre line cut or extended (see the module documentation) to the control zone,
    /// built outwards from the junction: backwards for an incoming lane (`upstream`, the last
    /// [`APPROACH_LENGTH_M`]), forwards for an outgoing one (the first [`EXIT_LENGTH_M`]).
    /// `None` if the lane leads back into `junction` within that length (a stub, not a road).
    fn control_zone(
        &self,
        lane: usize,
        junction: &str,
        upstream: bool,
    ) -> Result<Option<Polyline>, String> {
        let target = if upstream {
            APPROACH_LENGTH_M
        } else {
            EXIT_LENGTH_M
        };
        let outwards = |mut v: Vec<P2>| {
            if upstream {
                v.reverse();
            }
            v
        };
        let mut line = outwards(self.shape(lane)?);
        let mut seen = vec![lane];
        let mut cur = lane;
        while length(&without_reversals(&line)) < target && seen.len() < MAX_CHAIN {
            let next = if upstream {
                self.predecessor(cur, junction)?
            } else {
                self.successor(cur, junction)?.map(|(inner, n)| (n, inner))
            };
            let Some((n, inner)) = next else {
                let l = &self.lanes[cur];
                let far_end = if upstream {
                    self.edges[l.edge].from
                } else {
                    self.edges[l.edge].to
                };
                if far_end == junction {
                    return Ok(None);
                }
                break;
            };
            if seen.contains(&n) {
                break;
            }
            append(&mut line, &outwards(inner));
            append(&mut line, &outwards(self.shape(n)?));
            seen.push(n);
            cur = n;
        }
        let mut line = without_reversals(&line);
        let short = target - length(&line);
        if short > 0.0 {
            // The network ends: straight on along the last few metres.
            let dir = geom::unit(end_heading(&line));
            let last = line[line.len() - 1];
            line.push(geom::add(last, geom::scale(dir, short + 0.01)));
        }
        let cut = polyline(&line, self.lanes[lane].id)?.slice(0.0, target);
        if upstream {
            let mut pts = cut.points().to_vec();
            pts.reverse();
            polyline(&pts, self.lanes[lane].id).map(Some)
        } else {
            Ok(Some(cut))
        }
    }
}

/// Junction `id` of the network, or an error listing some that exist.
fn find_junction<'a>(
    doc: &'a roxmltree::Document<'a>,
    id: &str,
) -> Result<roxmltree::Node<'a, 'a>, String> {
    let all = || {
        doc.root_element()
            .children()
            .filter(|n| n.has_tag_name("junction"))
    };
    if let Some(j) = all().find(|n| n.attribute("id") == Some(id)) {
        return Ok(j);
    }
    let named: Vec<&str> = all()
        .filter_map(|n| n.attribute("id"))
        .filter(|i| !i.starts_with(':'))
        .collect();
    if named.is_empty() {
        return Err(format!("no junction '{id}': the network has no junctions"));
    }
    let shown: Vec<&str> = named.iter().take(8).copied().collect();
    Err(format!(
        "no junction '{id}'; the network has {} junctions, e.g. {}{}",
        named.len(),
        shown.join(", "),
        if named.len() > shown.len() {
            ", ..."
        } else {
            ""
        }
    ))
}

fn line(doc: &roxmltree::Document<'_>, n: roxmltree::Node<'_, '_>) -> u32 {
    doc.text_pos_at(n.range().start).row
}

/// Parses a SUMO position list `x,y[,z] x,y[,z] ...` (z ignored).
fn parse_points(s: &str) -> Result<Vec<P2>, String> {
    let mut out = Vec::new();
    for (k, tok) in s.split_whitespace().enumerate() {
        let mut it = tok.split(',');
        let mut coord = || -> Option<f64> {
            it.next()
                .and_then(|v| v.parse::<f64>().ok())
                .filter(|v| v.is_finite())
        };
        let (x, y) = (coord(), coord());
        let rest = it.count();
        match (x, y) {
            (Some(x), Some(y)) if rest <= 1 => out.push([x, y]),
            _ => {
                return Err(format!(
                    "point {} ('{tok}') is not x,y or x,y,z in finite numbers",
                    k + 1
                ))
            }
        }
    }
    Ok(out)
}

/// Whether `p` is a point to drop when a piece of path continues from `end`, heading `dir`:
/// within [`JOIN_SNAP_M`], or within [`JOIN_OVERLAP_M`] and not ahead of `end`. SUMO's internal
/// lanes can start a little behind the lane they continue (by up to about half a metre on the
/// flat junctions where CARLA roads join), which would otherwise put a backwards zigzag into
/// the path.
fn overlaps(p: P2, end: P2, dir: P2) -> bool {
    let d = geom::dist(p, end);
    d < JOIN_SNAP_M || (d < JOIN_OVERLAP_M && geom::dot(geom::sub(p, end), dir) <= 0.0)
}

/// Direction of the last segment of `pts` (zero if there is none).
fn end_direction(pts: &[P2]) -> P2 {
    match pts {
        [.., a, b] => geom::sub(*b, *a),
        _ => [0.0, 0.0],
    }
}

/// `pts` without reversals: a point at which the line would turn back by more than 90° is
/// dropped, and so are the points before it, until the line runs on (the first point is always
/// kept). Where CARLA's conversion made a road run back over itself (overlapping junctions whose
/// internal lanes reverse for a few metres), this keeps the forward line.
fn without_reversals(pts: &[P2]) -> Vec<P2> {
    let mut out: Vec<P2> = Vec::with_capacity(pts.len());
    for &p in pts {
        if out.last().is_some_and(|&q| geom::dist(p, q) < 1e-3) {
            continue;
        }
        while let [.., a, b] = out[..] {
            if geom::dot(geom::sub(b, a), geom::sub(p, b)) >= 0.0 {
                break;
            }
            out.pop();
        }
        out.push(p);
    }
    out
}

/// Appends `more` to `pts`, skipping its leading points that [`overlaps`] the current end.
fn append(pts: &mut Vec<P2>, more: &[P2]) {
    let skip = match pts.last() {
        Some(&end) => {
            let dir = end_direction(pts);
            more.iter().take_while(|&&p| overlaps(p, end, dir)).count()
        }
        None => 0,
    };
    pts.extend_from_slice(&more[skip..]);
}

fn length(pts: &[P2]) -> f64 {
    pts.windows(2).map(|w| geom::dist(w[0], w[1])).sum()
}

fn polyline(pts: &[P2], what: &str) -> Result<Polyline, String> {
    Polyline::new(pts).map_err(|e| format!("lane '{what}': {e}"))
}

/// Heading over the last [`HEADING_CHORD_M`] of a point list with at least two distinct points.
fn end_heading(pts: &[P2]) -> f64 {
    match Polyline::new(pts) {
        Ok(l) => {
            let len = l.length();
            geom::heading(l.point_at(len - HEADING_CHORD_M.min(len)), l.point_at(len))
        }
        Err(_) => 0.0,
    }
}

/// Heading over the first [`HEADING_CHORD_M`] of a point list with at least two distinct points.
fn start_heading(pts: &[P2]) -> f64 {
    match Polyline::new(pts) {
        Ok(l) => geom::heading(l.point_at(0.0), l.point_at(HEADING_CHORD_M.min(l.length()))),
        Err(_) => 0.0,
    }
}

/// A cubic Bézier from `p0` (heading `h0`) to `p3` (heading `h3`), for networks without internal
/// lanes; the end points themselves are left out.
fn bridge(p0: P2, h0: f64, p3: P2, h3: f64) -> Vec<P2> {
    let k = geom::dist(p0, p3) * 0.42;
    let p1 = geom::add(p0, geom::scale(geom::unit(h0), k));
    let p2 = geom::sub(p3, geom::scale(geom::unit(h3), k));
    (1..16)
        .map(|q| {
            let t = f64::from(q) / 16.0;
            let u = 1.0 - t;
            let w = [u * u * u, 3.0 * u * u * t, 3.0 * u * t * t, t * t * t];
            [
                w[0] * p0[0] + w[1] * p1[0] + w[2] * p2[0] + w[3] * p3[0],
                w[0] * p0[1] + w[1] * p1[1] + w[2] * p2[1] + w[3] * p3[1],
            ]
        })
        .collect()
}

/// Twice the signed area of a polygon (positive counter-clockwise).
fn signed_area2(poly: &[P2]) -> f64 {
    let n = poly.len();
    (0..n)
        .map(|i| geom::cross(poly[i], poly[(i + 1) % n]))
        .sum()
}

fn point_segment_distance(p: P2, a: P2, b: P2) -> f64 {
    let d = geom::sub(b, a);
    let len2 = geom::dot(d, d);
    let t = if len2 > 0.0 {
        (geom::dot(geom::sub(p, a), d) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    geom::dist(p, geom::add(a, geom::scale(d, t)))
}

/// Distance between segment `a–b` and a polygon (0 if they touch or the segment is inside).
fn segment_polygon_distance(poly: &[P2], a: P2, b: P2) -> f64 {
    if geom::segment_hits_polygon(poly, a, b) {
        return 0.0;
    }
    let n = poly.len();
    let mut d = f64::INFINITY;
    for i in 0..n {
        let (c, e) = (poly[i], poly[(i + 1) % n]);
        d = d
            .min(point_segment_distance(a, c, e))
            .min(point_segment_distance(b, c, e))
            .min(point_segment_distance(c, a, b));
    }
    d
}

// ---------------------------------------------------------------------------------------------
// Building the map.

/// A kept connection through the junction.
struct Candidate {
    link: usize,
    in_lane: usize,
    out_lane: usize,
    inner: Vec<P2>,
    turn: Turn,
    major_state: bool,
}

/// A road meeting the junction: at most one incoming and one outgoing edge.
struct Road {
    inc: Option<usize>,
    out: Option<usize>,
    /// Map lanes (net lane indices), by lane index.
    in_lanes: Vec<usize>,
    out_lanes: Vec<usize>,
    bearing: f64,
    heading_in: f64,
}

struct Built {
    map: Map,
    /// Per movement, the movements it yields to, or `None` if the junction has no request rows.
    yields: Option<Vec<Vec<usize>>>,
}

fn build(
    net: &Net<'_>,
    j: roxmltree::Node<'_, '_>,
    name: String,
    id: u32,
) -> Result<Built, String> {
    let jid = j.attribute("id").unwrap_or("");
    let kind = j.attribute("type").unwrap_or("");
    if !UNSIGNALIZED.contains(&kind) {
        let why = match kind {
            "internal" => "is an internal junction (a waiting point inside another junction)",
            "dead_end" => "is a dead end",
            k if k.starts_with("traffic_light") => {
                "is signalized; the plant models unsignalized junctions"
            }
            "" => "has no type",
            _ => "is of a type this reader does not model",
        };
        return Err(format!(
            "junction '{jid}' (type=\"{kind}\") {why}; readable types are {}",
            UNSIGNALIZED.join(", ")
        ));
    }

    // The junction area, counter-clockwise, without repeated corners.
    let shape = j
        .attribute("shape")
        .ok_or_else(|| format!("junction '{jid}' has no shape"))?;
    let mut polygon = parse_points(shape).map_err(|e| format!("junction '{jid}': shape {e}"))?;
    polygon.dedup_by(|a, b| geom::dist(*a, *b) < 1e-3);
    while polygon.len() > 1 && geom::dist(polygon[0], polygon[polygon.len() - 1]) < 1e-3 {
        polygon.pop();
    }
    if polygon.len() < 3 || signed_area2(&polygon).abs() < 2.0 {
        return Err(format!(
            "junction '{jid}': its shape encloses no area ({} distinct corners)",
            polygon.len()
        ));
    }
    if signed_area2(&polygon) < 0.0 {
        polygon.reverse();
    }
    let n = polygon.len() as f64;
    let centre = [
        polygon.iter().map(|p| p[0]).sum::<f64>() / n,
        polygon.iter().map(|p| p[1]).sum::<f64>() / n,
    ];

    // Links in junction-index order: incoming lanes as listed, then connections in file order.
    let mut links: Vec<usize> = Vec::new();
    for lid in j.attribute("incLanes").unwrap_or("").split_whitespace() {
        if lid.starts_with(':') {
            continue;
        }
        let li = *net.lane_ix.get(lid).ok_or_else(|| {
            format!("junction '{jid}': incoming lane '{lid}' is not in the network")
        })?;
        let l = &net.lanes[li];
        if let Some(cs) = net.conns_from.get(&(l.edge, l.index)) {
            links.extend(cs);
        }
    }
    let requests = parse_requests(j, jid)?;
    if !requests.is_empty() && requests.len() < links.len() {
        return Err(format!(
            "junction '{jid}' has {} connections from its incoming lanes but only {} request rows",
            links.len(),
            requests.len()
        ));
    }

    // Connections the map keeps.
    let mut cands: Vec<Candidate> = Vec::new();
    let mut centres: HashMap<(usize, bool), Option<Polyline>> = HashMap::new();
    for (link, &c) in links.iter().enumerate() {
        let conn = &net.conns[c];
        let (Some(li), Some(lo)) = (
            net.lane_of(conn.from, conn.from_lane),
            net.lane_of(conn.to, conn.to_lane),
        ) else {
            continue;
        };
        if !net.lanes[li].for_cars || !net.lanes[lo].for_cars || net.edges[conn.to].from != jid {
            continue;
        }
        if cands.iter().any(|k| k.in_lane == li && k.out_lane == lo) {
            continue;
        }
        // Control-zone centre lines; a movement onto or from a stub that loops back is dropped.
        for (lane, upstream) in [(li, true), (lo, false)] {
            if let std::collections::hash_map::Entry::Vacant(v) = centres.entry((lane, upstream)) {
                v.insert(net.control_zone(lane, jid, upstream)?);
            }
        }
        let (Some(Some(cin)), Some(Some(cout))) =
            (centres.get(&(li, true)), centres.get(&(lo, false)))
        else {
            continue;
        };
        let (h_in, h_out) = (end_heading(cin.points()), start_heading(cout.points()));
        let Some(turn) = Turn::classify(h_out - h_in) else {
            continue;
        };
        let inner = if conn.via.is_some() {
            net.via_points(c)?
        } else {
            let end = cin.points()[cin.points().len() - 1];
            bridge(end, h_in, cout.points()[0], h_out)
        };
        cands.push(Candidate {
            link,
            in_lane: li,
            out_lane: lo,
            inner,
            turn,
            major_state: conn.state == "M",
        });
    }

    let roads = group_roads(net, &cands, centre)?;
    if roads.len() < 2 {
        return Err(format!(
            "junction '{jid}' has {} usable approach{} (roads with lanes for passenger cars \
             joined by a movement); at least 2 are needed",
            roads.len(),
            if roads.len() == 1 { "" } else { "es" }
        ));
    }
    if roads.len() > usize::from(u8::MAX) {
        return Err(format!(
            "junction '{jid}' has {} approaches, more than 255",
            roads.len()
        ));
    }

    // Lanes, by approach: incoming then outgoing, rightmost first.
    let mut lanes: Vec<Lane> = Vec::new();
    let mut lane_map: HashMap<usize, usize> = HashMap::new();
    let mut lane_road: HashMap<usize, u8> = HashMap::new();
    let mut approaches: Vec<Approach> = Vec::new();
    for (k, r) in roads.iter().enumerate() {
        let mut ids = |list: &[usize], upstream: bool| -> Result<Vec<usize>, String> {
            let mut out = Vec::new();
            for &li in list {
                let centre = centres
                    .get_mut(&(li, upstream))
                    .and_then(Option::take)
                    .ok_or_else(|| format!("lane '{}' has no centre line", net.lanes[li].id))?;
                lane_map.insert(li, lanes.len());
                lane_road.insert(li, k as u8);
                out.push(lanes.len());
                lanes.push(Lane {
                    id: net.lanes[li].id.to_string(),
                    centre,
                    width: net.width(li)?,
                });
            }
            Ok(out)
        };
        let in_lanes = ids(&r.in_lanes, true)?;
        let out_lanes = ids(&r.out_lanes, false)?;
        let name = match (r.inc, r.out) {
            (Some(i), Some(o)) => format!("in {}, out {}", net.edges[i].id, net.edges[o].id),
            (Some(i), None) => format!("in {}", net.edges[i].id),
            (None, Some(o)) => format!("out {}", net.edges[o].id),
            (None, None) => String::new(),
        };
        approaches.push(Approach {
            id: k as u8,
            name,
            heading_in: r.heading_in,
            in_lanes,
            out_lanes,
            major: false,
        });
    }

    let crosswalks = place_crosswalks(net, &roads, &approaches, &polygon, centre);

    // Movements, by entry, incoming lane (rightmost first), exit, outgoing lane.
    let mut order: Vec<usize> = (0..cands.len()).collect();
    let key = |c: &Candidate| {
        (
            lane_road.get(&c.in_lane).copied().unwrap_or(u8::MAX),
            net.lanes[c.in_lane].index,
            lane_road.get(&c.out_lane).copied().unwrap_or(u8::MAX),
            net.lanes[c.out_lane].index,
        )
    };
    order.sort_by_key(|&i| key(&cands[i]));
    let mut movements: Vec<Movement> = Vec::new();
    let mut link_movement: HashMap<usize, usize> = HashMap::new();
    for &i in &order {
        let c = &cands[i];
        let (Some(&mi), Some(&mo), Some(&entry), Some(&exit)) = (
            lane_map.get(&c.in_lane),
            lane_map.get(&c.out_lane),
            lane_road.get(&c.in_lane),
            lane_road.get(&c.out_lane),
        ) else {
            continue;
        };
        let (cin, cout) = (&lanes[mi].centre, &lanes[mo].centre);
        let mut pts: Vec<P2> = cin.points().to_vec();
        let s_entry = cin.length();
        append(&mut pts, &c.inner);
        // The outgoing lane starts at `s_exit`: internal points that overlap its start (seen
        // backwards from it) are dropped, and where the incoming lane's end already overlaps it
        // (a flat junction) the two are snapped together.
        let start = cout.points()[0];
        let back = geom::scale(geom::sub(cout.points()[1], start), -1.0);
        let near = |p: Option<&P2>| p.is_some_and(|&p| overlaps(p, start, back));
        while pts.len() > cin.points().len() && near(pts.last()) {
            pts.pop();
        }
        if !near(pts.last()) {
            pts.push(start);
        }
        let s_exit = length(&pts);
        append(&mut pts, &cout.points()[1..]);
        let path = polyline(&pts, net.lanes[c.in_lane].id)?;
        let s_stop = stop_line(&crosswalks, entry, cin, s_entry, &approaches);
        link_movement.insert(c.link, movements.len());
        movements.push(Movement {
            entry,
            exit,
            turn: c.turn,
            in_lane: mi,
            out_lane: mo,
            path,
            s_stop,
            s_entry,
            s_exit: s_exit.max(s_entry),
            yields_to: Vec::new(),
        });
    }
    if movements.is_empty() {
        return Err(format!(
            "junction '{jid}': no connection joins two lanes for passenger cars"
        ));
    }

    // Right of way.
    let yields = if requests.is_empty() {
        None
    } else {
        let mut y = vec![Vec::new(); movements.len()];
        for (&link, &m) in &link_movement {
            if let Some(row) = requests.get(link) {
                for (jl, &bit) in row.iter().enumerate().take(links.len()) {
                    if let Some(&other) = link_movement.get(&jl) {
                        if bit && other != m {
                            y[m].push(other);
                        }
                    }
                }
            }
            y[m].sort_unstable();
        }
        Some(y)
    };
    for (k, a) in approaches.iter_mut().enumerate() {
        let own: Vec<&Candidate> = order
            .iter()
            .map(|&i| &cands[i])
            .filter(|c| lane_road.get(&c.in_lane) == Some(&(k as u8)))
            .collect();
        let ranked: Vec<&&Candidate> = if own.iter().any(|c| c.turn != Turn::Left) {
            own.iter().filter(|c| c.turn != Turn::Left).collect()
        } else {
            own.iter().collect()
        };
        a.major = !ranked.is_empty()
            && if requests.is_empty() {
                ranked.iter().any(|c| c.major_state)
            } else {
                // Yielding to another lane of the same road (a parking strip, say) does not
                // make a road minor.
                let own_edge = net.conns[links[ranked[0].link]].from;
                ranked.iter().all(|c| match requests.get(c.link) {
                    Some(row) => !row
                        .iter()
                        .zip(&links)
                        .any(|(&b, &l)| b && net.conns[l].from != own_edge),
                    _ => false,
                })
            };
    }

    // Every movement has an incoming lane, so this is the highest of at least one limit.
    let speed_limit = roads
        .iter()
        .flat_map(|r| &r.in_lanes)
        .map(|&li| net.speed(li))
        .try_fold(0.0f64, |acc, s| s.map(|s| acc.max(s)))?;

    let mut map = Map {
        name,
        id,
        junction: polygon,
        centre,
        approaches,
        lanes,
        movements,
        conflicts: Vec::new(),
        crosswalks,
        buildings: Vec::new(),
        speed_limit,
    };
    map.buildings = place_buildings(net, &roads, &map);
    Ok(Built { map, yields })
}

/// The request rows, by index: `rows[i][j]` is whether link `i` yields to link `j` (empty if
/// the junction has none).
fn parse_requests(j: roxmltree::Node<'_, '_>, jid: &str) -> Result<Vec<Vec<bool>>, String> {
    let mut rows: Vec<Option<Vec<bool>>> = Vec::new();
    for r in j.children().filter(|n| n.has_tag_name("request")) {
        let index = r.attribute("index").unwrap_or("");
        let i: usize = index.parse().map_err(|_| {
            format!("junction '{jid}': request index '{index}' is not a link number")
        })?;
        let response = r
            .attribute("response")
            .ok_or_else(|| format!("junction '{jid}': request {i} has no response"))?;
        // The rightmost character is link 0.
        let bits: Vec<bool> = response
            .chars()
            .rev()
            .map(|ch| match ch {
                '0' => Ok(false),
                '1' => Ok(true),
                _ => Err(format!(
                    "junction '{jid}': request {i} response '{response}' is not a string of 0 and 1"
                )),
            })
            .collect::<Result<_, _>>()?;
        if rows.len() <= i {
            if i >= MAX_LINKS {
                return Err(format!(
                    "junction '{jid}': request index {i} is out of range (SUMO junctions have at \
                     most 256 links)"
                ));
            }
            rows.resize(i + 1, None);
        }
        if rows[i].is_some() {
            return Err(format!("junction '{jid}': request {i} appears twice"));
        }
        rows[i] = Some(bits);
    }
    if let Some(k) = rows.iter().position(Option::is_none) {
        return Err(format!("junction '{jid}': request row {k} is missing"));
    }
    Ok(rows.into_iter().flatten().collect())
}

/// Groups the map's incoming and outgoing edges into roads, sorted counter-clockwise.
fn group_roads(net: &Net<'_>, cands: &[Candidate], centre: P2) -> Result<Vec<Road>, String> {
    // Edges with map lanes, in first-use order, and their lanes.
    let mut in_edges: Vec<(usize, Vec<usize>)> = Vec::new();
    let mut out_edges: Vec<(usize, Vec<usize>)> = Vec::new();
    for c in cands {
        for (list, lane) in [(&mut in_edges, c.in_lane), (&mut out_edges, c.out_lane)] {
            let e = net.lanes[lane].edge;
            match list.iter_mut().find(|(x, _)| *x == e) {
                Some((_, ls)) if !ls.contains(&lane) => ls.push(lane),
                Some(_) => {}
                None => list.push((e, vec![lane])),
            }
        }
    }
    for (_, ls) in in_edges.iter_mut().chain(out_edges.iter_mut()) {
        ls.sort_by_key(|&l| net.lanes[l].index);
    }
    let end_of = |lanes: &[usize], incoming: bool| -> Result<P2, String> {
        let mut sum = [0.0, 0.0];
        for &l in lanes {
            let s = net.shape(l)?;
            sum = geom::add(sum, if incoming { s[s.len() - 1] } else { s[0] });
        }
        Ok(geom::scale(sum, 1.0 / lanes.len().max(1) as f64))
    };
    let bearing = |p: P2| geom::heading(centre, p);
    let in_b: Vec<f64> = in_edges
        .iter()
        .map(|(_, ls)| end_of(ls, true).map(bearing))
        .collect::<Result<_, _>>()?;
    let out_b: Vec<f64> = out_edges
        .iter()
        .map(|(_, ls)| end_of(ls, false).map(bearing))
        .collect::<Result<_, _>>()?;

    let mut partner: Vec<Option<usize>> = vec![None; in_edges.len()];
    let mut taken = vec![false; out_edges.len()];
    // Pairing rules, tried in this order over all incoming edges: reversed ids, the same far
    // junction (within 60°), then near bearings (within 25°).
    let allowed = |rule: usize, i: usize, o: usize| {
        let (ei, eo) = (&net.edges[in_edges[i].0], &net.edges[out_edges[o].0]);
        let apart = geom::wrap(in_b[i] - out_b[o]).abs();
        match rule {
            0 => ei.id.strip_prefix('-') == Some(eo.id) || eo.id.strip_prefix('-') == Some(ei.id),
            1 => !ei.from.is_empty() && ei.from == eo.to && apart < 60f64.to_radians(),
            _ => apart < 25f64.to_radians(),
        }
    };
    for rule in 0..3 {
        for i in 0..in_edges.len() {
            if partner[i].is_some() {
                continue;
            }
            // The closest (by bearing) free outgoing edge that the rule allows.
            let best = (0..out_edges.len())
                .filter(|&o| !taken[o] && allowed(rule, i, o))
                .min_by(|&a, &b| {
                    let da = geom::wrap(in_b[i] - out_b[a]).abs();
                    let db = geom::wrap(in_b[i] - out_b[b]).abs();
                    da.total_cmp(&db)
                });
            if let Some(o) = best {
                partner[i] = Some(o);
                taken[o] = true;
            }
        }
    }

    let mut roads = Vec::new();
    let mut make = |inc: Option<usize>, out: Option<usize>| -> Result<(), String> {
        let in_lanes = inc.map(|i| in_edges[i].1.clone()).unwrap_or_default();
        let out_lanes = out.map(|o| out_edges[o].1.clone()).unwrap_or_default();
        let mut ends = Vec::new();
        let mut dir = [0.0, 0.0];
        for &l in &in_lanes {
            let s = net.shape(l)?;
            ends.push(s[s.len() - 1]);
            dir = geom::add(dir, geom::unit(end_heading(&s)));
        }
        let mut out_dir = [0.0, 0.0];
        for &l in &out_lanes {
            let s = net.shape(l)?;
            ends.push(s[0]);
            out_dir = geom::add(out_dir, geom::unit(start_heading(&s)));
        }
        let heading_in = if geom::norm(dir) > 1e-9 {
            geom::heading([0.0, 0.0], dir)
        } else {
            geom::wrap(geom::heading([0.0, 0.0], out_dir) + std::f64::consts::PI)
        };
        let end = geom::scale(
            ends.iter().fold([0.0, 0.0], |a, &p| geom::add(a, p)),
            1.0 / ends.len().max(1) as f64,
        );
        roads.push(Road {
            inc: inc.map(|i| in_edges[i].0),
            out: out.map(|o| out_edges[o].0),
            in_lanes,
            out_lanes,
            bearing: {
                // Counter-clockwise from east in [0, 2π); a road due east is 0, not 2π − ε.
                let b = geom::heading(centre, end).rem_euclid(std::f64::consts::TAU);
                if std::f64::consts::TAU - b < 1e-9 {
                    0.0
                } else {
                    b
                }
            },
            heading_in,
        });
        Ok(())
    };
    for (i, p) in partner.iter().enumerate() {
        make(Some(i), *p)?;
    }
    for (o, t) in taken.iter().enumerate() {
        if !t {
            make(None, Some(o))?;
        }
    }
    roads.sort_by(|a, b| a.bearing.total_cmp(&b.bearing));
    Ok(roads)
}

/// Every lane of a road's edges (any type), with its junction-end point and width.
fn road_cross_section(net: &Net<'_>, r: &Road) -> Vec<(P2, f64)> {
    let mut out = Vec::new();
    for (edge, incoming) in [(r.inc, true), (r.out, false)] {
        let Some(e) = edge else { continue };
        for &l in &net.edges[e].lanes {
            let (Ok(s), Ok(w)) = (net.shape(l), net.width(l)) else {
                continue;
            };
            out.push((if incoming { s[s.len() - 1] } else { s[0] }, w));
        }
    }
    out
}

/// The crosswalks (one per approach) by the rule in the module documentation.
fn place_crosswalks(
    net: &Net<'_>,
    roads: &[Road],
    approaches: &[Approach],
    polygon: &[P2],
    centre: P2,
) -> Vec<Crosswalk> {
    let mut out = Vec::new();
    for (r, a) in roads.iter().zip(approaches) {
        let u = geom::unit(a.heading_in);
        let left = [-u[1], u[0]];
        let section = road_cross_section(net, r);
        if section.is_empty() {
            continue;
        }
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (p, w) in &section {
            let t = geom::dot(geom::sub(*p, centre), left);
            lo = lo.min(t - w / 2.0);
            hi = hi.max(t + w / 2.0);
        }
        // The most upstream of the lane ends and of the junction corners across the road (lane
        // stubs of a few decimetres can end inside the junction area).
        let across = |p: &P2| (lo..=hi).contains(&geom::dot(geom::sub(*p, centre), left));
        let along = section
            .iter()
            .map(|(p, _)| p)
            .chain(polygon.iter().filter(|p| across(p)))
            .map(|p| geom::dot(geom::sub(*p, centre), u))
            .fold(f64::INFINITY, f64::min);
        let base = geom::add(centre, geom::scale(u, along - CROSSWALK_OFFSET_M));
        out.push(Crosswalk {
            approach: a.id,
            a: geom::add(base, geom::scale(left, lo - KERB_MARGIN_M)),
            b: geom::add(base, geom::scale(left, hi + KERB_MARGIN_M)),
            width: CROSSWALK_WIDTH_M,
        });
    }
    out
}

/// Arc length of the stop line on an incoming centre line ending at `s_entry`.
fn stop_line(
    crosswalks: &[Crosswalk],
    entry: u8,
    centre_in: &Polyline,
    s_entry: f64,
    approaches: &[Approach],
) -> f64 {
    let Some(cw) = crosswalks.iter().find(|c| c.approach == entry) else {
        return s_entry;
    };
    let u = geom::unit(approaches[usize::from(entry)].heading_in);
    let end = centre_in.point_at(s_entry);
    // Signed distance (along the road) from the stop line to the lane end.
    let stop_along = geom::dot(cw.a, u) - cw.width / 2.0 - STOP_GAP_M;
    let back = (geom::dot(end, u) - stop_along).max(0.0);
    (s_entry - back).clamp(0.0, s_entry)
}

/// A polyline to keep buildings away from, with the distance to keep.
struct Obstacle {
    pts: Vec<P2>,
    clearance: f64,
}

/// The corner buildings by the rule in the module documentation.
fn place_buildings(net: &Net<'_>, roads: &[Road], map: &Map) -> Vec<Building> {
    let n = roads.len();
    if n < 2 {
        return Vec::new();
    }
    // Every lane of the network whose shape reads (a lane that does not read cannot be kept
    // clear of, and is not part of this map), every movement path and the junction's outline.
    let mut obstacles: Vec<Obstacle> = Vec::new();
    for li in 0..net.lanes.len() {
        if let (Ok(pts), Ok(w)) = (net.shape(li), net.width(li)) {
            obstacles.push(Obstacle {
                pts,
                clearance: w / 2.0 + BUILDING_CLEARANCE_M,
            });
        }
    }
    for m in &map.movements {
        let w = map
            .lanes
            .get(m.in_lane)
            .map_or(DEFAULT_LANE_WIDTH_M, |l| l.width);
        obstacles.push(Obstacle {
            pts: m.path.points().to_vec(),
            clearance: w / 2.0 + BUILDING_CLEARANCE_M,
        });
    }
    let mut ring = map.junction.clone();
    if let Some(&first) = map.junction.first() {
        ring.push(first);
    }
    obstacles.push(Obstacle {
        pts: ring,
        clearance: BUILDING_CLEARANCE_M,
    });

    let mut sizes: Vec<(f64, f64)> = BUILDING_DEPTHS_M
        .iter()
        .flat_map(|&a| BUILDING_DEPTHS_M.iter().map(move |&b| (a, b)))
        .collect();
    sizes.sort_by(|x, y| (y.0 * y.1).total_cmp(&(x.0 * x.1)));

    let mut out = Vec::new();
    for k in 0..n {
        let (ra, rb) = (&roads[k], &roads[(k + 1) % n]);
        let gap = (rb.bearing - ra.bearing).rem_euclid(std::f64::consts::TAU);
        if gap >= std::f64::consts::PI - 1e-6 || gap <= 1e-6 {
            continue; // reflex (or empty) sector: open ground
        }
        // Outward directions of both roads.
        let va = geom::unit(map.approaches[k].heading_in + std::f64::consts::PI);
        let vb = geom::unit(map.approaches[(k + 1) % n].heading_in + std::f64::consts::PI);
        let lat = |v: P2, p: P2| geom::cross(v, geom::sub(p, map.centre));
        // Road a's edge facing b is on its left looking outwards; road b's on its right.
        let da = road_cross_section(net, ra)
            .iter()
            .map(|&(p, w)| lat(va, p) + w / 2.0)
            .fold(f64::NEG_INFINITY, f64::max)
            + BUILDING_SETBACK_M;
        let db = road_cross_section(net, rb)
            .iter()
            .map(|&(p, w)| lat(vb, p) - w / 2.0)
            .fold(f64::INFINITY, f64::min)
            - BUILDING_SETBACK_M;
        // Solve cross(va, x) = da, cross(vb, x) = db for the corner offset x.
        let det = geom::cross(va, vb);
        if !(da.is_finite() && db.is_finite()) || det < 5f64.to_radians().sin() {
            continue;
        }
        let x = [
            (da * vb[0] - db * va[0]) / det,
            (da * vb[1] - db * va[1]) / det,
        ];
        let corner = geom::add(map.centre, x);
        let cb = geom::heading(map.centre, corner);
        let into = (cb - ra.bearing).rem_euclid(std::f64::consts::TAU);
        if !(into > 0.0 && into < gap) || geom::norm(x) > BUILDING_DEPTHS_M[0] {
            continue; // the corner is not in this sector
        }
        for &(la, lb) in &sizes {
            let polygon = vec![
                corner,
                geom::add(corner, geom::scale(va, la)),
                geom::add(corner, geom::add(geom::scale(va, la), geom::scale(vb, lb))),
                geom::add(corner, geom::scale(vb, lb)),
            ];
            if clear(&polygon, &obstacles) {
                out.push(Building::new(polygon));
                break;
            }
        }
    }
    out
}

/// Whether every obstacle keeps its clearance from the polygon.
fn clear(polygon: &[P2], obstacles: &[Obstacle]) -> bool {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in polygon {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    obstacles.iter().all(|o| {
        let c = o.clearance;
        o.pts.windows(2).all(|w| {
            let (a, b) = (w[0], w[1]);
            let outside_box =
                (0..2).any(|k| a[k].max(b[k]) < lo[k] - c || a[k].min(b[k]) > hi[k] + c);
            outside_box || segment_polygon_distance(polygon, a, b) >= c
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn response_bits_are_read_from_the_right() {
        let xml = r#"<net><junction id="j"><request index="0" response="001" foes="011"/>
            <request index="1" response="100" foes="100"/><request index="2" response="000" foes="0"/></junction></net>"#;
        let doc = roxmltree::Document::parse(xml).unwrap();
        let j = doc.root_element().first_element_child().unwrap();
        let rows = parse_requests(j, "j").unwrap();
        assert_eq!(rows[0], [true, false, false]);
        assert_eq!(rows[1], [false, false, true]);
        assert_eq!(rows[2], [false, false, false]);
    }

    #[test]
    fn passenger_permissions() {
        assert!(passenger_allowed(None, None));
        assert!(passenger_allowed(Some("passenger bus"), None));
        assert!(!passenger_allowed(Some("emergency authority"), None));
        assert!(!passenger_allowed(None, Some("pedestrian passenger")));
        assert!(passenger_allowed(None, Some("pedestrian tram rail")));
        assert!(!passenger_allowed(None, Some("all")));
    }

    #[test]
    fn points_parse_with_and_without_z_and_reject_junk() {
        assert_eq!(
            parse_points("1,2 3.5,4,0.2").unwrap(),
            vec![[1.0, 2.0], [3.5, 4.0]]
        );
        for bad in ["1,2 3", "1,x", "1,2,3,4", "nan,1", "1;2"] {
            assert!(parse_points(bad).is_err(), "{bad}");
        }
    }

    /// The junction index order this reader derives (incLanes, then connection order) agrees
    /// with the `intLanes` list SUMO writes in the same order, on every junction of the CARLA
    /// towns that has internal lanes.
    #[test]
    fn link_order_matches_int_lanes_on_the_carla_towns() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/maps/carla");
        let entries = std::fs::read_dir(dir).expect("the CARLA towns are in hil_sim/maps/carla");
        let mut checked = 0;
        for e in entries.flatten() {
            let p = e.path();
            if !p.to_string_lossy().ends_with(".net.xml") {
                continue;
            }
            let text = std::fs::read_to_string(&p).unwrap();
            let doc = parse_xml(&text).unwrap();
            let net = Net::parse(&doc).unwrap();
            for j in doc
                .root_element()
                .children()
                .filter(|n| n.has_tag_name("junction"))
            {
                if j.attribute("type") == Some("internal") {
                    continue;
                }
                let mut links = Vec::new();
                for lid in j.attribute("incLanes").unwrap_or("").split_whitespace() {
                    let l = &net.lanes[net.lane_ix[lid]];
                    if let Some(cs) = net.conns_from.get(&(l.edge, l.index)) {
                        links.extend(cs.iter().copied());
                    }
                }
                let int: Vec<&str> = j
                    .attribute("intLanes")
                    .unwrap_or("")
                    .split_whitespace()
                    .collect();
                if int.is_empty() {
                    continue;
                }
                assert_eq!(int.len(), links.len(), "{p:?} {:?}", j.attribute("id"));
                let rows = j.children().filter(|n| n.has_tag_name("request")).count();
                assert!(rows == 0 || rows == links.len());
                for (k, &c) in links.iter().enumerate() {
                    // intLanes[k] is one of the internal lanes link k passes.
                    let mut via = net.conns[c].via;
                    let mut found = false;
                    while let Some(v) = via {
                        found |= v == int[k];
                        let l = &net.lanes[net.lane_ix[v]];
                        via = net
                            .conns_from
                            .get(&(l.edge, l.index))
                            .and_then(|cs| cs.first())
                            .and_then(|&n| net.conns[n].via);
                    }
                    assert!(found, "{p:?} junction {:?} link {k}", j.attribute("id"));
                    checked += 1;
                }
            }
        }
        eprintln!("checked {checked} links");
    }
}
