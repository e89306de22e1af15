//! Draws an episode as an SVG image: the map (buildings, road surface, lane centre lines, the
//! junction area, zebra crossings), every road user's trajectory with its start and its box at the
//! end (or at the collision), the collision if there was one, a title and a legend.
//!
//! [`render_svg`] is pure string building with no dependencies. The picture shows a square of
//! the map, by default ±60 m around the junction centre at 8 px per metre, with north up (SVG's y
//! axis points down, so map y is flipped), the title above it and the legend to its right.
//! Everything outside the square is clipped.
//!
//! Colours: CAVs strong blue and thick, human-driven vehicles (cars, trucks) grey and thin,
//! pedestrians orange, cyclists purple, the collision red. Every element carries a class or id
//! (`building`, `lane`, `crosswalk`, `traj cav`, `start`, `box`, `collision`, …) so that tests and
//! style sheets can find it.
//!
//! Output is deterministic: coordinates are written with two decimals (1/100 px), never in
//! exponent form and never as `-0.00`; the same inputs give the same bytes. Points that are NaN
//! or infinite cannot be drawn and are left out of the picture (the dataset writer rejects them
//! instead); unusable [`RenderOptions`] values fall back to the defaults.
//!
//! # Example
//!
//! ```
//! use hil_sim::map::builtin;
//! use hil_sim::record::Recording;
//! use hil_sim::render::{render_svg, RenderOptions};
//!
//! let map = builtin::cross4().unwrap();
//! let rec = Recording {
//!     map: map.name.clone(),
//!     dt: 0.1,
//!     speed_limit: map.speed_limit,
//!     tracks: Vec::new(),
//!     collision: None,
//! };
//! let svg = render_svg(&map, &rec, &RenderOptions::default());
//! assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
//! ```

use std::fmt::Write as _;

use crate::geom::{self, Obb, P2};
use crate::map::Map;
use crate::record::{AgentKind, Recording, Track, TrackPoint};

/// How to draw an episode.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderOptions {
    /// Centre of the view, m; `None` is the junction centre ([`Map::centre`]).
    pub centre: Option<P2>,
    /// Half the side of the square of map shown, m (default 60).
    pub half_extent_m: f64,
    /// Scale, pixels per metre (default 8: a 960 px square for ±60 m).
    pub px_per_m: f64,
    /// Title; `None` makes one from the map name and the outcome.
    pub title: Option<String>,
    /// Whether to draw the legend panel (default yes).
    pub legend: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            centre: None,
            half_extent_m: DEFAULT_HALF_EXTENT_M,
            px_per_m: DEFAULT_PX_PER_M,
            title: None,
            legend: true,
        }
    }
}

const DEFAULT_HALF_EXTENT_M: f64 = 60.0;
const DEFAULT_PX_PER_M: f64 = 8.0;
/// Height of the title band, px.
const TITLE_H: f64 = 44.0;
/// Width of the legend panel, px.
const LEGEND_W: f64 = 230.0;
/// Longest scale bar in the legend, px.
const SCALE_BAR_MAX_PX: f64 = 150.0;
/// Zebra stripe width and gap along the crossing, m.
const STRIPE_M: f64 = 0.5;
/// Radius of the drawn circle for a road user without a box size, m.
const POINT_RADIUS_M: f64 = 0.35;

const GROUND: &str = "#e9ecdf";
const BUILDING_FILL: &str = "#a3a3a3";
const BUILDING_STROKE: &str = "#6f6f6f";
const ROAD: &str = "#cdd1d6";
const JUNCTION_EDGE: &str = "#8c929a";
const CENTRE_LINE: &str = "#ffffff";
const CROSSWALK: &str = "#ffffff";
const COLLISION: &str = "#d40000";

/// Draw style of a kind of road user: colour, trajectory width (px), legend label.
fn style(kind: AgentKind) -> (&'static str, f64, &'static str) {
    match kind {
        AgentKind::Cav => ("#0050c8", 3.5, "CAV"),
        AgentKind::Car => ("#5b6770", 1.5, "car"),
        AgentKind::Truck => ("#3e474e", 1.5, "truck / bus"),
        AgentKind::Pedestrian => ("#e07800", 1.5, "pedestrian"),
        AgentKind::Bicycle => ("#8e44ad", 1.5, "cyclist"),
    }
}

fn class_of(kind: AgentKind) -> &'static str {
    match kind {
        AgentKind::Cav => "cav",
        AgentKind::Car | AgentKind::Truck => "vehicle",
        AgentKind::Pedestrian => "pedestrian",
        AgentKind::Bicycle => "bicycle",
    }
}

/// World → pixel transform of the map square.
struct View {
    x0: f64,
    y1: f64,
    k: f64,
    side: f64,
}

impl View {
    fn x(&self, x: f64) -> String {
        num((x - self.x0) * self.k)
    }

    fn y(&self, y: f64) -> String {
        num(TITLE_H + (self.y1 - y) * self.k)
    }

    fn pt(&self, p: P2) -> String {
        format!("{},{}", self.x(p[0]), self.y(p[1]))
    }

    fn points(&self, pts: &[P2]) -> String {
        let mut s = String::with_capacity(pts.len() * 16);
        for (i, &p) in pts.iter().enumerate() {
            if i > 0 {
                s.push(' ');
            }
            s.push_str(&self.pt(p));
        }
        s
    }

    fn px(&self, m: f64) -> String {
        num(m * self.k)
    }
}

/// Renders the episode `rec` on `map` as a standalone SVG document (see the module docs).
pub fn render_svg(map: &Map, rec: &Recording, opts: &RenderOptions) -> String {
    let half = if opts.half_extent_m.is_finite() && opts.half_extent_m > 0.0 {
        opts.half_extent_m
    } else {
        DEFAULT_HALF_EXTENT_M
    };
    let k = if opts.px_per_m.is_finite() && opts.px_per_m > 0.0 {
        opts.px_per_m
    } else {
        DEFAULT_PX_PER_M
    };
    let centre = match opts.centre {
        Some(c) if finite(c) => c,
        _ if finite(map.centre) => map.centre,
        _ => [0.0, 0.0],
    };
    let view = View {
        x0: centre[0] - half,
        y1: centre[1] + half,
        k,
        side: 2.0 * half * k,
    };
    let width = view.side + if opts.legend { LEGEND_W } else { 0.0 };
    let height = TITLE_H + view.side;

    let mut out = String::with_capacity(64 * 1024);
    let _ = writeln!(
        out,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="DejaVu Sans, Helvetica, Arial, sans-serif">"##,
        w = num(width),
        h = num(height),
    );
    let _ = writeln!(
        out,
        r##"<defs><clipPath id="map-area"><rect x="0" y="{}" width="{s}" height="{s}"/></clipPath></defs>"##,
        num(TITLE_H),
        s = num(view.side),
    );
    let _ = writeln!(
        out,
        r##"<rect class="page" x="0" y="0" width="{}" height="{}" fill="#ffffff"/>"##,
        num(width),
        num(height)
    );
    let _ = writeln!(out, r##"<g id="map" clip-path="url(#map-area)">"##);
    let _ = writeln!(
        out,
        r##"<rect class="ground" x="0" y="{}" width="{s}" height="{s}" fill="{GROUND}"/>"##,
        num(TITLE_H),
        s = num(view.side),
    );
    draw_map(&mut out, map, &view);

    let tracks: Vec<(&Track, Vec<TrackPoint>)> = rec
        .tracks
        .iter()
        .map(|t| (t, drawable_points(&t.points)))
        .collect();
    let collision = rec.collision.filter(|c| c.t.is_finite() && finite(c.at));
    draw_trajectories(&mut out, &tracks, &view);
    draw_boxes(&mut out, &tracks, collision.map(|c| (c.t, c.a, c.b)), &view);
    if let Some(c) = collision {
        let r = (3.0 * k).max(12.0);
        let (cx, cy) = (view.x(c.at[0]), view.y(c.at[1]));
        let _ = writeln!(out, r##"<g id="collision">"##);
        let _ = writeln!(
            out,
            r##"<circle class="collision-marker" cx="{cx}" cy="{cy}" r="{}" fill="{COLLISION}" fill-opacity="0.12" stroke="{COLLISION}" stroke-width="3"/>"##,
            num(r)
        );
        let arm = num(r * 0.45);
        let _ = writeln!(
            out,
            r##"<path d="M {cx} {cy} m -{arm} -{arm} l {d} {d} m 0 -{d} l -{d} {d}" stroke="{COLLISION}" stroke-width="3" fill="none"/>"##,
            d = num(r * 0.9)
        );
        let _ = writeln!(
            out,
            r##"<text x="{}" y="{}" font-size="13" font-weight="bold" fill="{COLLISION}" stroke="#ffffff" stroke-width="3" paint-order="stroke">collision t = {} s</text>"##,
            num((c.at[0] - view.x0) * k + r + 4.0),
            num(TITLE_H + (view.y1 - c.at[1]) * k - r),
            num(c.t)
        );
        let _ = writeln!(out, "</g>");
    }
    let _ = writeln!(out, "</g>");

    let title = match &opts.title {
        Some(t) => t.clone(),
        None => default_title(map, rec, &tracks),
    };
    let _ = writeln!(
        out,
        r##"<g id="title"><text x="12" y="{}" font-size="18" font-weight="bold" fill="#222222">{}</text></g>"##,
        num(TITLE_H * 0.64),
        escape(&title)
    );
    if opts.legend {
        draw_legend(&mut out, rec, &tracks, &view);
    }
    out.push_str("</svg>\n");
    out
}

fn draw_map(out: &mut String, map: &Map, view: &View) {
    let _ = writeln!(out, r##"<g id="buildings">"##);
    for b in &map.buildings {
        let pts: Vec<P2> = b.polygon.iter().copied().filter(|&p| finite(p)).collect();
        let _ = writeln!(
            out,
            r##"<polygon class="building" points="{}" fill="{BUILDING_FILL}" stroke="{BUILDING_STROKE}" stroke-width="1"/>"##,
            view.points(&pts)
        );
    }
    let _ = writeln!(out, "</g>");

    let _ = writeln!(out, r##"<g id="roads">"##);
    for lane in &map.lanes {
        let _ = writeln!(
            out,
            r##"<polyline class="lane" points="{}" fill="none" stroke="{ROAD}" stroke-width="{}" stroke-linejoin="round"/>"##,
            view.points(lane.centre.points()),
            view.px(lane.width)
        );
    }
    let junction: Vec<P2> = map
        .junction
        .iter()
        .copied()
        .filter(|&p| finite(p))
        .collect();
    let _ = writeln!(
        out,
        r##"<polygon class="junction" points="{}" fill="{ROAD}" stroke="{JUNCTION_EDGE}" stroke-width="1.5" stroke-dasharray="6 4"/>"##,
        view.points(&junction)
    );
    let _ = writeln!(out, "</g>");

    let _ = writeln!(out, r##"<g id="lane-centres">"##);
    for lane in &map.lanes {
        let _ = writeln!(
            out,
            r##"<polyline class="lane-centre" points="{}" fill="none" stroke="{CENTRE_LINE}" stroke-width="1.2" stroke-dasharray="8 8"/>"##,
            view.points(lane.centre.points())
        );
    }
    let _ = writeln!(out, "</g>");

    let _ = writeln!(out, r##"<g id="crosswalks">"##);
    for cw in &map.crosswalks {
        if !(finite(cw.a) && finite(cw.b) && cw.width.is_finite()) {
            continue;
        }
        let len = geom::dist(cw.a, cw.b);
        if len < STRIPE_M {
            continue;
        }
        let u = geom::scale(geom::sub(cw.b, cw.a), 1.0 / len);
        let n = geom::scale([-u[1], u[0]], cw.width / 2.0);
        // Stripes of STRIPE_M with gaps of STRIPE_M, centred on the crossing.
        let count = ((len + STRIPE_M) / (2.0 * STRIPE_M)).floor();
        let used = count * 2.0 * STRIPE_M - STRIPE_M;
        let mut s = (len - used) / 2.0;
        let _ = write!(out, r##"<g class="crosswalk">"##);
        for _ in 0..count as usize {
            let p0 = geom::add(cw.a, geom::scale(u, s));
            let p1 = geom::add(cw.a, geom::scale(u, s + STRIPE_M));
            let quad = [
                geom::add(p0, n),
                geom::add(p1, n),
                geom::sub(p1, n),
                geom::sub(p0, n),
            ];
            let _ = write!(
                out,
                r##"<polygon points="{}" fill="{CROSSWALK}"/>"##,
                view.points(&quad)
            );
            s += 2.0 * STRIPE_M;
        }
        let _ = writeln!(out, "</g>");
    }
    let _ = writeln!(out, "</g>");
}

fn draw_trajectories(out: &mut String, tracks: &[(&Track, Vec<TrackPoint>)], view: &View) {
    // Background road users first, CAVs on top.
    let _ = writeln!(out, r##"<g id="trajectories">"##);
    for cav_pass in [false, true] {
        for (track, pts) in tracks {
            if (track.kind == AgentKind::Cav) != cav_pass {
                continue;
            }
            let (colour, w, _) = style(track.kind);
            let xy: Vec<P2> = pts.iter().map(|p| [p.x, p.y]).collect();
            let _ = writeln!(
                out,
                r##"<polyline class="traj {}" data-track="{}" points="{}" fill="none" stroke="{colour}" stroke-width="{}" stroke-linejoin="round" stroke-linecap="round" stroke-opacity="0.9"/>"##,
                class_of(track.kind),
                track.id,
                view.points(&xy),
                num(w)
            );
        }
    }
    let _ = writeln!(out, "</g>");
    let _ = writeln!(out, r##"<g id="starts">"##);
    for (track, pts) in tracks {
        if let Some(p) = pts.first() {
            let (colour, _, _) = style(track.kind);
            let _ = writeln!(
                out,
                r##"<circle class="start" data-track="{}" cx="{}" cy="{}" r="3.5" fill="#ffffff" stroke="{colour}" stroke-width="1.5"/>"##,
                track.id,
                view.x(p.x),
                view.y(p.y)
            );
        }
    }
    let _ = writeln!(out, "</g>");
}

/// Boxes at the final pose, or at the collision time for every track alive then; the two parties
/// of the collision in red.
fn draw_boxes(
    out: &mut String,
    tracks: &[(&Track, Vec<TrackPoint>)],
    collision: Option<(f64, u32, u32)>,
    view: &View,
) {
    let _ = writeln!(out, r##"<g id="boxes">"##);
    for (track, pts) in tracks {
        let (Some(first), Some(last)) = (pts.first(), pts.last()) else {
            continue;
        };
        let t = collision.map_or(last.t, |(tc, _, _)| tc.clamp(first.t, last.t));
        let (x, y, heading) = pose_at(pts, t);
        let party = collision.is_some_and(|(_, a, b)| track.id == a || track.id == b);
        let (colour, _, _) = style(track.kind);
        let (fill, stroke, sw) = if party {
            (COLLISION, "#7a0000", "2.5")
        } else {
            (colour, "#1a1a1a", "1")
        };
        let class = if party { "box collision-party" } else { "box" };
        let valid_size = |v: f64| v.is_finite() && v > 0.0;
        if valid_size(track.length) && valid_size(track.width) {
            let obb = Obb {
                c: [x, y],
                heading,
                hl: track.length / 2.0,
                hw: track.width / 2.0,
            };
            let _ = writeln!(
                out,
                r##"<polygon class="{class}" data-track="{}" points="{}" fill="{fill}" fill-opacity="0.85" stroke="{stroke}" stroke-width="{sw}"/>"##,
                track.id,
                view.points(&obb.corners())
            );
            let nose = geom::add([x, y], geom::scale(geom::unit(heading), track.length / 2.0));
            let _ = writeln!(
                out,
                r##"<line class="heading" x1="{}" y1="{}" x2="{}" y2="{}" stroke="#ffffff" stroke-width="1.2"/>"##,
                view.x(x),
                view.y(y),
                view.x(nose[0]),
                view.y(nose[1])
            );
        } else {
            let _ = writeln!(
                out,
                r##"<circle class="{class}" data-track="{}" cx="{}" cy="{}" r="{}" fill="{fill}" fill-opacity="0.85" stroke="{stroke}" stroke-width="{sw}"/>"##,
                track.id,
                view.x(x),
                view.y(y),
                num((POINT_RADIUS_M * view.k).max(2.5))
            );
        }
        let _ = writeln!(
            out,
            r##"<text class="label" x="{}" y="{}" font-size="11" fill="#111111" stroke="#ffffff" stroke-width="2" stroke-opacity="0.8" paint-order="stroke">#{}</text>"##,
            num((x - view.x0) * view.k + 6.0),
            num(TITLE_H + (view.y1 - y) * view.k - 6.0),
            track.id
        );
    }
    let _ = writeln!(out, "</g>");
}

fn draw_legend(
    out: &mut String,
    rec: &Recording,
    tracks: &[(&Track, Vec<TrackPoint>)],
    view: &View,
) {
    let x = view.side + 16.0;
    let mut y = TITLE_H + 24.0;
    let _ = writeln!(out, r##"<g id="legend" font-size="13" fill="#222222">"##);
    let _ = writeln!(
        out,
        r##"<text x="{}" y="{}" font-size="15" font-weight="bold">Legend</text>"##,
        num(x),
        num(y)
    );
    y += 26.0;
    for kind in [
        AgentKind::Cav,
        AgentKind::Car,
        AgentKind::Truck,
        AgentKind::Pedestrian,
        AgentKind::Bicycle,
    ] {
        let n = tracks.iter().filter(|(t, _)| t.kind == kind).count();
        let (colour, w, label) = style(kind);
        let _ = writeln!(
            out,
            r##"<line class="legend-line" x1="{}" y1="{}" x2="{}" y2="{}" stroke="{colour}" stroke-width="{}"/><text x="{}" y="{}">{label} ({n})</text>"##,
            num(x),
            num(y - 4.0),
            num(x + 34.0),
            num(y - 4.0),
            num(w),
            num(x + 44.0),
            num(y)
        );
        y += 22.0;
    }
    let _ = writeln!(
        out,
        r##"<circle cx="{}" cy="{}" r="3.5" fill="#ffffff" stroke="#5b6770" stroke-width="1.5"/><text x="{}" y="{}">start</text>"##,
        num(x + 17.0),
        num(y - 4.0),
        num(x + 44.0),
        num(y)
    );
    y += 22.0;
    let _ = writeln!(
        out,
        r##"<rect x="{}" y="{}" width="22" height="10" fill="#5b6770" fill-opacity="0.85" stroke="#1a1a1a"/><text x="{}" y="{}">{}</text>"##,
        num(x + 6.0),
        num(y - 10.0),
        num(x + 44.0),
        num(y),
        if rec.collision.is_some() {
            "pose at the collision"
        } else {
            "final pose"
        }
    );
    y += 22.0;
    let _ = writeln!(
        out,
        r##"<circle cx="{}" cy="{}" r="7" fill="{COLLISION}" fill-opacity="0.12" stroke="{COLLISION}" stroke-width="2.5"/><text x="{}" y="{}">collision</text>"##,
        num(x + 17.0),
        num(y - 4.0),
        num(x + 44.0),
        num(y)
    );
    y += 22.0;
    let _ = writeln!(
        out,
        r##"<rect x="{}" y="{}" width="22" height="10" fill="{ROAD}" stroke="{JUNCTION_EDGE}" stroke-dasharray="4 3"/><text x="{}" y="{}">junction area</text>"##,
        num(x + 6.0),
        num(y - 10.0),
        num(x + 44.0),
        num(y)
    );
    y += 22.0;
    let _ = writeln!(
        out,
        r##"<rect x="{}" y="{}" width="22" height="10" fill="{BUILDING_FILL}" stroke="{BUILDING_STROKE}"/><text x="{}" y="{}">building</text>"##,
        num(x + 6.0),
        num(y - 10.0),
        num(x + 44.0),
        num(y)
    );
    y += 34.0;
    // Scale bar: the longest round length that fits the panel.
    let metres = [100.0, 50.0, 20.0, 10.0, 5.0, 2.0, 1.0, 0.5]
        .into_iter()
        .find(|m| m * view.k <= SCALE_BAR_MAX_PX)
        .unwrap_or(0.5);
    let bar = metres * view.k;
    let _ = writeln!(
        out,
        r##"<path class="scale-bar" d="M {x0} {y0} v 6 h {b} v -6" fill="none" stroke="#222222" stroke-width="1.5"/><text x="{xt}" y="{yt}">{metres} m</text>"##,
        x0 = num(x),
        y0 = num(y - 10.0),
        b = num(bar),
        xt = num(x + bar + 8.0),
        yt = num(y)
    );
    y += 30.0;
    let (t0, t1) = time_span(tracks);
    for line in [
        format!("map {}", rec.map),
        format!("t = {} … {} s, step {} s", num(t0), num(t1), num(rec.dt)),
        format!("speed limit {} m/s", num(rec.speed_limit)),
    ] {
        let _ = writeln!(
            out,
            r##"<text x="{}" y="{}" font-size="12">{}</text>"##,
            num(x),
            num(y),
            escape(&line)
        );
        y += 18.0;
    }
    let _ = writeln!(out, "</g>");
}

fn default_title(map: &Map, rec: &Recording, tracks: &[(&Track, Vec<TrackPoint>)]) -> String {
    let kind_of = |id: u32| {
        rec.tracks
            .iter()
            .find(|t| t.id == id)
            .map_or("?", |t| style(t.kind).2)
    };
    let outcome = match &rec.collision {
        Some(c) => format!(
            "collision: #{} ({}) and #{} ({}) at t = {} s",
            c.a,
            kind_of(c.a),
            c.b,
            kind_of(c.b),
            num(c.t)
        ),
        None => {
            let (t0, t1) = time_span(tracks);
            format!("no collision, {} s", num(t1 - t0))
        }
    };
    format!(
        "{} — {} — {} road users",
        map.name,
        outcome,
        rec.tracks.len()
    )
}

/// First and last sample time over all tracks (0, 0 without samples).
fn time_span(tracks: &[(&Track, Vec<TrackPoint>)]) -> (f64, f64) {
    let mut span: Option<(f64, f64)> = None;
    for (_, pts) in tracks {
        if let (Some(a), Some(b)) = (pts.first(), pts.last()) {
            span = Some(span.map_or((a.t, b.t), |(lo, hi)| (lo.min(a.t), hi.max(b.t))));
        }
    }
    span.unwrap_or((0.0, 0.0))
}

/// The samples that can be drawn: finite time, position and heading, in time order.
fn drawable_points(points: &[TrackPoint]) -> Vec<TrackPoint> {
    let mut pts: Vec<TrackPoint> = points
        .iter()
        .copied()
        .filter(|p| p.t.is_finite() && p.x.is_finite() && p.y.is_finite() && p.heading.is_finite())
        .collect();
    pts.sort_by(|a, b| a.t.total_cmp(&b.t));
    pts
}

/// Position and heading at time `t` (clamped to the samples), interpolated linearly, the heading
/// along the shorter arc. `pts` is non-empty and time-ordered.
fn pose_at(pts: &[TrackPoint], t: f64) -> (f64, f64, f64) {
    let i = pts.partition_point(|p| p.t <= t);
    match (i.checked_sub(1).and_then(|j| pts.get(j)), pts.get(i)) {
        (Some(a), Some(b)) if b.t > a.t => {
            let u = ((t - a.t) / (b.t - a.t)).clamp(0.0, 1.0);
            (
                a.x + (b.x - a.x) * u,
                a.y + (b.y - a.y) * u,
                a.heading + geom::wrap(b.heading - a.heading) * u,
            )
        }
        (Some(a), _) | (None, Some(a)) => (a.x, a.y, a.heading),
        (None, None) => (0.0, 0.0, 0.0),
    }
}

fn finite(p: P2) -> bool {
    p[0].is_finite() && p[1].is_finite()
}

/// A coordinate with two decimals, `-0.00` written as `0.00`.
fn num(v: f64) -> String {
    let s = format!("{v:.2}");
    if s == "-0.00" {
        "0.00".to_string()
    } else {
        s
    }
}

/// Text content escaped for XML (and SVG): `&`, `<`, `>`, `"` and `'` as entities, and the
/// control characters XML 1.0 forbids dropped (tab, line feed and carriage return are kept).
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            '\t' | '\n' | '\r' => out.push(c),
            c if c < ' ' => {}
            c => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_and_text_are_safe() {
        assert_eq!(num(-0.001), "0.00");
        assert_eq!(num(1.005e3), "1005.00");
        assert_eq!(escape("a<b & \"c\""), "a&lt;b &amp; &quot;c&quot;");
        assert_eq!(
            escape("it's\u{1}\tok"),
            "it&apos;s\tok",
            "control characters dropped"
        );
    }

    #[test]
    fn poses_interpolate_and_clamp() {
        let p = |t: f64, x: f64, heading: f64| TrackPoint {
            t,
            x,
            y: 0.0,
            heading,
            speed: 0.0,
            accel: 0.0,
            yaw_rate: 0.0,
        };
        let pts = [p(0.0, 0.0, 3.0), p(1.0, 10.0, -3.0)];
        let (x, _, h) = pose_at(&pts, 0.5);
        assert!((x - 5.0).abs() < 1e-12);
        assert!((geom::wrap(h).abs() - std::f64::consts::PI).abs() < 1e-9);
        assert_eq!(pose_at(&pts, -1.0).0, 0.0);
        assert_eq!(pose_at(&pts, 9.0).0, 10.0);
    }
}
