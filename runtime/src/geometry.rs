//! The little map geometry the observation builder needs, so the runtime never depends on the
//! simulator: the junction area, and each route's centre line with where it enters and leaves the
//! junction.
//!
//! [`JunctionGeometry`] is the trait the builder reads; [`RouteMap`] is a fixed-capacity
//! implementation that any map source (hil_sim's built-in maps, a SUMO network, a surveyed
//! junction) can fill at set-up time.
//!
//! A map also says where two routes' swept paths overlap and who gives way there
//! ([`RouteConflict`]): the legal relation is the map's (a SUMO network's `<request>` table, the
//! priority rules of a built-in map), so the runtime reads it instead of guessing it.

use heapless::Vec as HVec;

/// Most points in one route's centre line.
pub const MAX_PATH_POINTS: usize = 64;
/// Most routes (entry → exit movements) in one map.
pub const MAX_ROUTES: usize = 48;
/// Most corners of the junction polygon.
pub const MAX_POLYGON_POINTS: usize = 32;
/// Most conflicts in one map. The busiest junction of the CARLA towns has 46 (Town07 169: 46 of
/// the 66 pairs of its 12 routes meet); a map with more is refused at set-up
/// ([`GeometryError::OverCapacity`]).
pub const MAX_CONFLICTS: usize = 256;

/// Where the swept paths of two routes `a` and `b` overlap, and who gives way there.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RouteConflict {
    /// Arc-length interval on `a`'s centre line in which a car on `a` can touch a car on `b`, m.
    pub a_span: [f32; 2],
    /// The same on `b`'s centre line, m.
    pub b_span: [f32; 2],
    /// A car on `a` must give way to one on `b`.
    pub a_yields: bool,
    /// A car on `b` must give way to one on `a`.
    pub b_yields: bool,
    /// Both leave by the same exit lane (a merge rather than a crossing).
    pub merge: bool,
}

impl RouteConflict {
    /// The same conflict seen from `b`.
    pub fn swapped(&self) -> RouteConflict {
        RouteConflict {
            a_span: self.b_span,
            b_span: self.a_span,
            a_yields: self.b_yields,
            b_yields: self.a_yields,
            merge: self.merge,
        }
    }
}

/// Where a point lies relative to a route's centre line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    /// Arc length of the nearest centre-line point from the path's start, m.
    pub s: f32,
    /// Signed distance from the centre line, m, positive to the left of travel.
    pub lateral: f32,
    /// Heading of the centre line there, rad.
    pub heading: f32,
    /// The nearest segment (its first point's index): a hint for [`RoutePath::project_near`].
    pub segment: usize,
}

/// What the observation builder needs to know about a junction.
pub trait JunctionGeometry {
    /// Centre of the junction area (map frame, m).
    fn centre(&self) -> [f32; 2];
    /// Radius of the smallest centre-based circle that covers the junction area, m.
    fn radius(&self) -> f32;
    /// Number of approaches (roads meeting at the junction).
    fn approach_count(&self) -> u32;
    /// Whether a point lies inside the junction area.
    fn contains(&self, p: [f32; 2]) -> bool;
    /// The route from approach `entry` to approach `exit`, if the map has that movement.
    fn route(&self, entry: u8, exit: u8) -> Option<&RoutePath>;
    /// How many routes [`JunctionGeometry::route_by_index`] has (none unless implemented).
    fn route_count(&self) -> usize {
        0
    }
    /// Route `k`, of [`JunctionGeometry::route_count`].
    fn route_by_index(&self, _k: usize) -> Option<&RoutePath> {
        None
    }
    /// The index (for [`JunctionGeometry::route_by_index`]) of the route `entry → exit`.
    fn route_index(&self, _entry: u8, _exit: u8) -> Option<usize> {
        None
    }
    /// The conflict between routes `a` and `b` (indices), seen from `a` (its `a_span` lies on
    /// route `a`); `None` if their paths do not meet (or the map has no conflict table).
    fn conflict(&self, _a: usize, _b: usize) -> Option<RouteConflict> {
        None
    }
}

/// Why a route or map could not be built.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GeometryError {
    /// A path needs at least 2 points.
    TooFewPoints,
    /// More points, routes, polygon corners or conflicts than the fixed capacity.
    OverCapacity,
    /// A coordinate is NaN or infinite.
    NonFinite,
    /// Two consecutive path points coincide.
    DegenerateSegment,
    /// The junction entry/exit arc lengths are not `0 ≤ entry ≤ exit ≤ length`.
    BadJunctionSpan,
    /// The same entry → exit route was added twice.
    DuplicateRoute,
    /// A conflict names a route the map does not have.
    UnknownRoute,
    /// A conflict of a route with itself, or one given twice.
    BadConflictPair,
    /// A conflict's arc-length span is not `0 ≤ start ≤ end ≤ path length`.
    BadConflictSpan,
}

impl core::fmt::Display for GeometryError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            GeometryError::TooFewPoints => "a route path needs at least 2 points",
            GeometryError::OverCapacity => {
                "more points, routes, corners or conflicts than the map capacity"
            }
            GeometryError::NonFinite => "a map coordinate is NaN or infinite",
            GeometryError::DegenerateSegment => "two consecutive path points coincide",
            GeometryError::BadJunctionSpan => {
                "junction entry/exit arc lengths must satisfy 0 <= entry <= exit <= path length"
            }
            GeometryError::DuplicateRoute => "the same entry -> exit route was added twice",
            GeometryError::UnknownRoute => "a conflict names a route the map does not have",
            GeometryError::BadConflictPair => {
                "a conflict pairs a route with itself, or the pair is given twice"
            }
            GeometryError::BadConflictSpan => {
                "conflict spans must satisfy 0 <= start <= end <= path length"
            }
        })
    }
}

impl std::error::Error for GeometryError {}

/// Rounding slack of [`RoutePath::project`]'s segment skipping, m.
const PROJECT_SLACK_M: f32 = 1e-3;
/// Segments per block of [`RoutePath::project`]'s skipping.
const BLOCK: usize = 8;

/// A route's centre line: a polyline from the start of the control zone through the junction to
/// the end of the exit lane, with the arc lengths where it enters and leaves the junction area.
#[derive(Clone, Debug, PartialEq)]
pub struct RoutePath {
    points: HVec<[f32; 2], MAX_PATH_POINTS>,
    /// Cumulative arc length at each point.
    s: HVec<f32, MAX_PATH_POINTS>,
    /// Per [`BLOCK`] segments: a centre and the radius about it that covers them.
    blocks: HVec<([f32; 2], f32), { MAX_PATH_POINTS / BLOCK + 1 }>,
    s_entry: f32,
    s_exit: f32,
    /// The largest curvature inside the junction, 1/m (see [`RoutePath::max_curvature`]).
    kmax: f32,
}

impl RoutePath {
    /// A path through `points`, entering the junction at arc length `s_entry` and leaving it at
    /// `s_exit` (both from the first point, m).
    pub fn new(points: &[[f32; 2]], s_entry: f32, s_exit: f32) -> Result<RoutePath, GeometryError> {
        if points.len() < 2 {
            return Err(GeometryError::TooFewPoints);
        }
        if points.len() > MAX_PATH_POINTS {
            return Err(GeometryError::OverCapacity);
        }
        if points.iter().flatten().any(|v| !v.is_finite())
            || !(s_entry.is_finite() && s_exit.is_finite())
        {
            return Err(GeometryError::NonFinite);
        }
        let mut pts = HVec::new();
        let mut s = HVec::new();
        let mut acc = 0.0f32;
        for (i, p) in points.iter().enumerate() {
            if i > 0 {
                let q = points[i - 1];
                let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt();
                if d < 1e-4 {
                    return Err(GeometryError::DegenerateSegment);
                }
                acc += d;
            }
            // Capacity was checked above, so neither push can fail.
            pts.push(*p).map_err(|_| GeometryError::OverCapacity)?;
            s.push(acc).map_err(|_| GeometryError::OverCapacity)?;
        }
        if !(0.0 <= s_entry && s_entry <= s_exit && s_exit <= acc + 1e-3) {
            return Err(GeometryError::BadJunctionSpan);
        }
        let mut blocks = HVec::new();
        let n = pts.len() - 1;
        for start in (0..n).step_by(BLOCK) {
            // The block's segments' end points.
            let q = &pts[start..=(start + BLOCK).min(n)];
            let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
            for v in q {
                lo = [lo[0].min(v[0]), lo[1].min(v[1])];
                hi = [hi[0].max(v[0]), hi[1].max(v[1])];
            }
            let c = [(lo[0] + hi[0]) * 0.5, (lo[1] + hi[1]) * 0.5];
            let r = q
                .iter()
                .map(|v| (v[0] - c[0]).hypot(v[1] - c[1]))
                .fold(0.0f32, f32::max);
            // At most 63 segments in blocks of BLOCK: within capacity.
            blocks
                .push((c, r))
                .map_err(|_| GeometryError::OverCapacity)?;
        }
        let mut path = RoutePath {
            points: pts,
            s,
            blocks,
            s_entry,
            s_exit,
            kmax: 0.0,
        };
        // At each vertex inside the junction part: the heading change over the arc between the
        // midpoints of its two segments.
        for i in 1..path.points.len() - 1 {
            if path.s[i] < s_entry || path.s[i] > s_exit {
                continue;
            }
            let (a, b, c) = (path.points[i - 1], path.points[i], path.points[i + 1]);
            let turn = wrap_angle(segment_heading(b, c) - segment_heading(a, b)).abs();
            let arc = 0.5 * (path.s[i + 1] - path.s[i - 1]);
            path.kmax = path.kmax.max(turn / arc);
        }
        Ok(path)
    }

    /// The largest curvature of the centre line between the junction entry and exit, 1/m: at
    /// each vertex there, its heading change over the arc between its segments' midpoints (so
    /// it does not grow with the spacing of the points). A driver takes the turn at about
    /// `√(a_lat / κ)`.
    pub fn max_curvature(&self) -> f32 {
        self.kmax
    }

    /// The centre-line points.
    pub fn points(&self) -> &[[f32; 2]] {
        &self.points
    }

    /// Total arc length, m.
    pub fn length(&self) -> f32 {
        self.s.last().copied().unwrap_or(0.0)
    }

    /// Arc length where the path enters the junction area, m.
    pub fn s_entry(&self) -> f32 {
        self.s_entry
    }

    /// Arc length where the path leaves the junction area, m.
    pub fn s_exit(&self) -> f32 {
        self.s_exit
    }

    /// Heading of the first segment (the direction of approach), rad.
    pub fn entry_heading(&self) -> f32 {
        segment_heading(self.points[0], self.points[1])
    }

    /// The nearest point of the centre line to `p` (the first segment's, on a tie).
    pub fn project(&self, p: [f32; 2]) -> Projection {
        // Every point of a block of segments is within its radius of its centre, so the nearest
        // segment is no farther than the least (distance to a centre + radius).
        let limit = self
            .blocks
            .iter()
            .map(|&(c, r)| dist2(p, c).sqrt() + r)
            .fold(f32::INFINITY, f32::min);
        self.project_within(p, limit)
    }

    /// The same as [`RoutePath::project`] (the same result, bit for bit), faster when segment
    /// `near` is at or next to the nearest: for a point that moved little since the projection
    /// that gave `near` (its [`Projection::segment`]), as along a predicted path. Any `near` is
    /// correct; an index past the end is taken as the last segment.
    pub fn project_near(&self, p: [f32; 2], near: usize) -> Projection {
        let mut hint = (f32::INFINITY, 0.0f32, 0.0f32, 0usize);
        self.consider(p, near.min(self.points.len() - 2), &mut hint);
        self.project_within(p, hint.0.sqrt())
    }

    /// Whether the centre line may come within `d` of `p`, m: false only if it does not (a
    /// quick test on the blocks of segments, before a [`RoutePath::project`] that would be
    /// thrown away beyond `d`).
    pub fn may_be_within(&self, p: [f32; 2], d: f32) -> bool {
        let d = d + PROJECT_SLACK_M;
        self.blocks
            .iter()
            .any(|&(c, r)| dist2(p, c) <= (d + r).powi(2))
    }

    /// [`RoutePath::project`] given `limit`, m: a distance the nearest segment is known to be
    /// within. A block, or a segment (its midpoint's distance less its half length), that cannot
    /// come within `limit` (plus a slack for rounding) is skipped; the segments left are
    /// scanned in order, so the same segment wins as in a full scan (every segment tied for
    /// the nearest is within `limit`).
    fn project_within(&self, p: [f32; 2], limit: f32) -> Projection {
        let limit = limit + PROJECT_SLACK_M;
        let n = self.points.len() - 1;
        let mut best = (f32::INFINITY, 0.0f32, 0.0f32, 0usize);
        for (k, &(c, r)) in self.blocks.iter().enumerate() {
            if dist2(p, c) > (limit + r).powi(2) {
                continue;
            }
            for i in k * BLOCK..((k + 1) * BLOCK).min(n) {
                let (a, b) = (self.points[i], self.points[i + 1]);
                let half = 0.5 * (self.s[i + 1] - self.s[i]);
                if dist2(p, [(a[0] + b[0]) * 0.5, (a[1] + b[1]) * 0.5]) > (limit + half).powi(2) {
                    continue;
                }
                self.consider(p, i, &mut best);
            }
        }
        let i = best.3;
        Projection {
            s: best.1,
            lateral: best.2,
            heading: segment_heading(self.points[i], self.points[i + 1]),
            segment: i,
        }
    }

    /// Keeps segment `i`'s nearest point to `p` in `best` (squared distance, arc length,
    /// signed lateral offset, segment) if it is nearer.
    fn consider(&self, p: [f32; 2], i: usize, best: &mut (f32, f32, f32, usize)) {
        let (a, b) = (self.points[i], self.points[i + 1]);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len2 = dx * dx + dy * dy;
        let t = (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0);
        let (cx, cy) = (a[0] + t * dx, a[1] + t * dy);
        let d2 = (p[0] - cx).powi(2) + (p[1] - cy).powi(2);
        if d2 < best.0 {
            let cross = dx * (p[1] - a[1]) - dy * (p[0] - a[0]);
            let lateral = d2.sqrt().copysign(cross);
            *best = (d2, self.s[i] + t * len2.sqrt(), lateral, i);
        }
    }

    /// The centre-line point and heading at arc length `s` (clamped to the path).
    pub fn point_at(&self, s: f32) -> ([f32; 2], f32) {
        let i = self.segment_at(s);
        let (a, b) = (self.points[i], self.points[i + 1]);
        let seg = self.s[i + 1] - self.s[i];
        let t = ((s - self.s[i]) / seg).clamp(0.0, 1.0);
        (
            [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])],
            segment_heading(a, b),
        )
    }

    /// For `s0 + k ds` (k = 1, 2, … `out.len()`): the centre-line point and heading there, past
    /// the end straight on along the last segment (one walk along the path, not a search per
    /// point).
    pub fn walk(&self, s0: f32, ds: f32, out: &mut [([f32; 2], f32)]) {
        let n = self.points.len();
        let mut i = 0;
        for (k, o) in out.iter_mut().enumerate() {
            let s = s0 + (k + 1) as f32 * ds;
            while i + 2 < n && self.s[i + 1] < s {
                i += 1;
            }
            let (a, b) = (self.points[i], self.points[i + 1]);
            let seg = self.s[i + 1] - self.s[i];
            let t = ((s - self.s[i]) / seg).max(0.0);
            *o = (
                [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])],
                segment_heading(a, b),
            );
        }
    }

    /// Heading of the centre line at arc length `s` (clamped to the path), rad.
    pub fn heading_at(&self, s: f32) -> f32 {
        let i = self.segment_at(s);
        segment_heading(self.points[i], self.points[i + 1])
    }

    /// The segment that arc length `s` falls in: the first whose end is at or past `s` (the
    /// last one past the path's end; the first for NaN).
    fn segment_at(&self, s: f32) -> usize {
        // The ends of all segments but the last, ascending: how many lie before `s`.
        let ends = &self.s[1..self.s.len() - 1];
        ends.partition_point(|&e| e < s)
    }
}

fn dist2(p: [f32; 2], q: [f32; 2]) -> f32 {
    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)
}

fn segment_heading(a: [f32; 2], b: [f32; 2]) -> f32 {
    (b[1] - a[1]).atan2(b[0] - a[0])
}

/// Wraps an angle to `(-π, π]`.
pub fn wrap_angle(a: f32) -> f32 {
    let tau = core::f32::consts::TAU;
    let mut x = a % tau;
    if x > core::f32::consts::PI {
        x -= tau;
    } else if x <= -core::f32::consts::PI {
        x += tau;
    }
    x
}

/// A junction with its routes, in fixed capacity: the runtime's own [`JunctionGeometry`].
#[derive(Clone, Debug, PartialEq)]
pub struct RouteMap {
    centre: [f32; 2],
    radius: f32,
    approaches: u32,
    polygon: HVec<[f32; 2], MAX_POLYGON_POINTS>,
    routes: HVec<(u8, u8, RoutePath), MAX_ROUTES>,
    /// Conflicts as `(route a, route b, conflict)` with `a < b`.
    conflicts: HVec<(u8, u8, RouteConflict), MAX_CONFLICTS>,
    /// Per route pair, 1 + the conflict's index in `conflicts`, or 0.
    conflict_at: [[u16; MAX_ROUTES]; MAX_ROUTES],
}

impl RouteMap {
    /// A map whose junction area is the polygon `area` (at least 3 corners, any orientation) with
    /// `approaches` roads meeting; routes are added with [`RouteMap::add_route`].
    pub fn new(area: &[[f32; 2]], approaches: u32) -> Result<RouteMap, GeometryError> {
        if area.len() < 3 {
            return Err(GeometryError::TooFewPoints);
        }
        if area.iter().flatten().any(|v| !v.is_finite()) {
            return Err(GeometryError::NonFinite);
        }
        let polygon = HVec::from_slice(area).map_err(|_| GeometryError::OverCapacity)?;
        let n = area.len() as f32;
        let centre = [
            area.iter().map(|p| p[0]).sum::<f32>() / n,
            area.iter().map(|p| p[1]).sum::<f32>() / n,
        ];
        let radius = area
            .iter()
            .map(|p| ((p[0] - centre[0]).powi(2) + (p[1] - centre[1]).powi(2)).sqrt())
            .fold(0.0, f32::max);
        Ok(RouteMap {
            centre,
            radius,
            approaches,
            polygon,
            routes: HVec::new(),
            conflicts: HVec::new(),
            conflict_at: [[0; MAX_ROUTES]; MAX_ROUTES],
        })
    }

    /// Adds the route from approach `entry` to approach `exit`.
    pub fn add_route(&mut self, entry: u8, exit: u8, path: RoutePath) -> Result<(), GeometryError> {
        if self.routes.iter().any(|r| r.0 == entry && r.1 == exit) {
            return Err(GeometryError::DuplicateRoute);
        }
        self.routes
            .push((entry, exit, path))
            .map_err(|_| GeometryError::OverCapacity)
    }

    /// All routes as `(entry, exit, path)`.
    pub fn routes(&self) -> impl Iterator<Item = (u8, u8, &RoutePath)> {
        self.routes.iter().map(|r| (r.0, r.1, &r.2))
    }

    /// Adds the conflict between the routes `a` and `b`, each given as `(entry, exit)` of a route
    /// added before; `c.a_span` lies on `a`.
    pub fn add_conflict(
        &mut self,
        a: (u8, u8),
        b: (u8, u8),
        c: RouteConflict,
    ) -> Result<(), GeometryError> {
        let ia = self
            .route_index(a.0, a.1)
            .ok_or(GeometryError::UnknownRoute)?;
        let ib = self
            .route_index(b.0, b.1)
            .ok_or(GeometryError::UnknownRoute)?;
        if ia == ib || self.conflict_at[ia][ib] != 0 {
            return Err(GeometryError::BadConflictPair);
        }
        let within = |span: [f32; 2], path: &RoutePath| {
            span.iter().all(|v| v.is_finite())
                && 0.0 <= span[0]
                && span[0] <= span[1]
                && span[1] <= path.length()
        };
        if !within(c.a_span, &self.routes[ia].2) || !within(c.b_span, &self.routes[ib].2) {
            return Err(GeometryError::BadConflictSpan);
        }
        let (lo, hi, c) = if ia < ib {
            (ia, ib, c)
        } else {
            (ib, ia, c.swapped())
        };
        self.conflicts
            .push((lo as u8, hi as u8, c))
            .map_err(|_| GeometryError::OverCapacity)?;
        let n = self.conflicts.len() as u16;
        self.conflict_at[lo][hi] = n;
        self.conflict_at[hi][lo] = n;
        Ok(())
    }

    /// All conflicts as `((entry, exit) of a, (entry, exit) of b, conflict)`.
    pub fn conflicts(&self) -> impl Iterator<Item = ((u8, u8), (u8, u8), &RouteConflict)> {
        self.conflicts.iter().map(|(a, b, c)| {
            let (ra, rb) = (&self.routes[*a as usize], &self.routes[*b as usize]);
            ((ra.0, ra.1), (rb.0, rb.1), c)
        })
    }

    /// Fills the conflict table from the geometry alone, for maps that come without one (the
    /// runtime's synthetic junction): two routes from different entries conflict where their
    /// centre lines come within `gap_m` of each other, and `yields(a, b)` says whether a car on
    /// route `a = (entry, exit)` gives way to one on `b`. Spans are sampled every 0.25 m. Unlike
    /// hil_sim's table, spans are of the centre lines' closeness only (not padded by half a car
    /// length), and a merge's runs to the end of the shared exit lane.
    pub fn derive_conflicts(
        &mut self,
        gap_m: f32,
        yields: impl Fn((u8, u8), (u8, u8)) -> bool,
    ) -> Result<(), GeometryError> {
        const STEP_M: f32 = 0.25;
        for ia in 0..self.routes.len() {
            for ib in ia + 1..self.routes.len() {
                let (ea, xa, pa) = (self.routes[ia].0, self.routes[ia].1, &self.routes[ia].2);
                let (eb, xb, pb) = (self.routes[ib].0, self.routes[ib].1, &self.routes[ib].2);
                if ea == eb {
                    continue;
                }
                let mut spans = (
                    [f32::INFINITY, f32::NEG_INFINITY],
                    [f32::INFINITY, f32::NEG_INFINITY],
                );
                let n = (pa.length() / STEP_M) as usize;
                for k in 0..=n {
                    let s = (k as f32 * STEP_M).min(pa.length());
                    let (p, _) = pa.point_at(s);
                    let q = pb.project(p);
                    let (near, _) = pb.point_at(q.s);
                    let d = ((near[0] - p[0]).powi(2) + (near[1] - p[1]).powi(2)).sqrt();
                    if d <= gap_m {
                        spans.0 = [spans.0[0].min(s), spans.0[1].max(s)];
                        spans.1 = [spans.1[0].min(q.s), spans.1[1].max(q.s)];
                    }
                }
                if spans.0[0] > spans.0[1] {
                    continue;
                }
                let c = RouteConflict {
                    a_span: spans.0,
                    b_span: spans.1,
                    a_yields: yields((ea, xa), (eb, xb)),
                    b_yields: yields((eb, xb), (ea, xa)),
                    merge: xa == xb,
                };
                self.add_conflict((ea, xa), (eb, xb), c)?;
            }
        }
        Ok(())
    }

    /// The junction polygon.
    pub fn polygon(&self) -> &[[f32; 2]] {
        &self.polygon
    }
}

impl JunctionGeometry for RouteMap {
    fn centre(&self) -> [f32; 2] {
        self.centre
    }

    fn radius(&self) -> f32 {
        self.radius
    }

    fn approach_count(&self) -> u32 {
        self.approaches
    }

    fn contains(&self, p: [f32; 2]) -> bool {
        // Even-odd rule.
        let poly = &self.polygon;
        let mut inside = false;
        let mut j = poly.len() - 1;
        for i in 0..poly.len() {
            let (a, b) = (poly[i], poly[j]);
            if (a[1] > p[1]) != (b[1] > p[1]) {
                let x = a[0] + (p[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]);
                if p[0] < x {
                    inside = !inside;
                }
            }
            j = i;
        }
        inside
    }

    fn route(&self, entry: u8, exit: u8) -> Option<&RoutePath> {
        self.routes
            .iter()
            .find(|r| r.0 == entry && r.1 == exit)
            .map(|r| &r.2)
    }

    fn route_count(&self) -> usize {
        self.routes.len()
    }

    fn route_by_index(&self, k: usize) -> Option<&RoutePath> {
        self.routes.get(k).map(|r| &r.2)
    }

    fn route_index(&self, entry: u8, exit: u8) -> Option<usize> {
        self.routes.iter().position(|r| r.0 == entry && r.1 == exit)
    }

    fn conflict(&self, a: usize, b: usize) -> Option<RouteConflict> {
        let at = *self.conflict_at.get(a)?.get(b)?;
        let &(lo, _, c) = self.conflicts.get(usize::from(at).checked_sub(1)?)?;
        Some(if usize::from(lo) == a { c } else { c.swapped() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn l_path() -> RoutePath {
        RoutePath::new(&[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]], 5.0, 15.0).unwrap()
    }

    #[test]
    fn max_curvature_is_the_sharpest_turn_inside_the_junction() {
        // A quarter circle of radius 10 m (points 3° apart) between two straights: κ = 0.1 /m,
        // within what the chords change.
        let mut pts = vec![[-20.0f32, -10.0]];
        for k in 0..=30 {
            let a = (3.0 * k as f32).to_radians();
            pts.push([10.0 * a.sin(), -10.0 * a.cos()]);
        }
        pts.push([10.0, 20.0]);
        let arc = core::f32::consts::FRAC_PI_2 * 10.0;
        let turn = RoutePath::new(&pts, 20.0, 20.0 + arc).unwrap();
        assert!(
            (turn.max_curvature() - 0.1).abs() < 0.01,
            "{}",
            turn.max_curvature()
        );
        // The same arc with every other point: the same curvature.
        let sparse: Vec<[f32; 2]> = (0..pts.len())
            .filter(|&i| i == 0 || i % 2 == 1 || i == pts.len() - 1)
            .map(|i| pts[i])
            .collect();
        let coarse = RoutePath::new(&sparse, 20.0, 20.0 + arc).unwrap();
        assert!(
            (coarse.max_curvature() - 0.1).abs() < 0.01,
            "{}",
            coarse.max_curvature()
        );
        // The corner of the L, inside its junction part: 90° over the 10 m between midpoints.
        let l = l_path();
        assert!((l.max_curvature() - core::f32::consts::FRAC_PI_2 / 10.0).abs() < 1e-5);
        // Straight through, or the corner outside the junction part: none.
        let straight = RoutePath::new(&[[0.0, 0.0], [30.0, 0.0]], 5.0, 25.0).unwrap();
        assert_eq!(straight.max_curvature(), 0.0);
        let before = RoutePath::new(&[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]], 12.0, 19.0).unwrap();
        assert_eq!(before.max_curvature(), 0.0);
    }

    #[test]
    fn projection_gives_arc_length_side_and_heading() {
        let p = l_path();
        assert_eq!(p.length(), 20.0);
        let a = p.project([3.0, 1.0]);
        assert!((a.s - 3.0).abs() < 1e-6 && (a.lateral - 1.0).abs() < 1e-6);
        assert!(a.heading.abs() < 1e-6);
        let b = p.project([11.0, 6.0]);
        assert!((b.s - 16.0).abs() < 1e-5 && (b.lateral + 1.0).abs() < 1e-5);
        assert!((b.heading - core::f32::consts::FRAC_PI_2).abs() < 1e-6);
        assert!((p.heading_at(14.0) - core::f32::consts::FRAC_PI_2).abs() < 1e-6);
        assert!(p.heading_at(-5.0).abs() < 1e-6);
    }

    #[test]
    fn projection_skipping_far_segments_matches_a_full_scan() {
        // A winding path of uneven segments (a quarter circle, a kink, a long straight) and a
        // grid of points around and far from it, ties included (points equidistant from two
        // segments).
        let mut pts: Vec<[f32; 2]> = (0..=12)
            .map(|k| {
                let a = k as f32 * core::f32::consts::FRAC_PI_2 / 12.0;
                [10.0 * a.sin(), 10.0 - 10.0 * a.cos()]
            })
            .collect();
        pts.extend([[12.0, 10.5], [12.5, 30.0], [-20.0, 31.0]]);
        let path = RoutePath::new(&pts, 5.0, 20.0).unwrap();
        // Every segment considered in order, none skipped.
        let full = |p: [f32; 2]| {
            let mut best = (f32::INFINITY, 0.0f32, 0.0f32, 0usize);
            for i in 0..pts.len() - 1 {
                path.consider(p, i, &mut best);
            }
            (
                best.1,
                best.2,
                segment_heading(pts[best.3], pts[best.3 + 1]),
            )
        };
        let n = pts.len() - 1;
        for x in -40..=40 {
            for y in -30..=50 {
                let p = [x as f32 * 0.75, y as f32 * 0.75];
                let got = path.project(p);
                assert_eq!((got.s, got.lateral, got.heading), full(p), "at {p:?}");
                // From any hint (one past the end too), the same projection, segment and all.
                for near in 0..=n {
                    assert_eq!(path.project_near(p, near), got, "at {p:?} from {near}");
                }
                // The quick test never rules out a point that is within the distance.
                for d in [0.1, 1.2, 4.0] {
                    if got.lateral.abs() <= d {
                        assert!(path.may_be_within(p, d), "at {p:?} within {d}");
                    }
                }
            }
        }
        // And it does rule out points far from the line.
        assert!(!path.may_be_within([100.0, -100.0], 1.2));
        assert!(!path.may_be_within([-5.0, -15.0], 1.2));
    }

    #[test]
    fn point_at_and_heading_at_find_the_segment_of_an_arc_length() {
        // Segments of 1, 2 and 3 m along x, then 4 m along y.
        let pts = [[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [6.0, 0.0], [6.0, 4.0]];
        let path = RoutePath::new(&pts, 1.0, 6.0).unwrap();
        for (s, want) in [
            (-1.0, [0.0, 0.0]),
            (0.5, [0.5, 0.0]),
            (1.0, [1.0, 0.0]),
            (2.9, [2.9, 0.0]),
            (6.0, [6.0, 0.0]),
            (8.0, [6.0, 2.0]),
            (20.0, [6.0, 4.0]),
        ] {
            let (p, _) = path.point_at(s);
            assert!(
                (p[0] - want[0]).abs() < 1e-5 && (p[1] - want[1]).abs() < 1e-5,
                "{s}: {p:?}"
            );
        }
        let up = core::f32::consts::FRAC_PI_2;
        assert!(path.heading_at(5.9).abs() < 1e-6);
        assert!((path.heading_at(6.1) - up).abs() < 1e-6);
        assert!((path.heading_at(99.0) - up).abs() < 1e-6);
        assert!(path.heading_at(f32::NAN).abs() < 1e-6);
    }

    #[test]
    fn bad_paths_are_refused() {
        assert_eq!(
            RoutePath::new(&[[0.0, 0.0]], 0.0, 0.0),
            Err(GeometryError::TooFewPoints)
        );
        assert_eq!(
            RoutePath::new(&[[0.0, 0.0], [f32::NAN, 1.0]], 0.0, 0.0),
            Err(GeometryError::NonFinite)
        );
        assert_eq!(
            RoutePath::new(&[[0.0, 0.0], [0.0, 0.0]], 0.0, 0.0),
            Err(GeometryError::DegenerateSegment)
        );
        assert_eq!(
            RoutePath::new(&[[0.0, 0.0], [1.0, 0.0]], 0.8, 0.5),
            Err(GeometryError::BadJunctionSpan)
        );
        let many = [[0.0f32, 0.0]; MAX_PATH_POINTS + 1];
        assert_eq!(
            RoutePath::new(&many, 0.0, 0.0),
            Err(GeometryError::OverCapacity)
        );
    }

    #[test]
    fn conflicts_are_looked_up_from_either_route() {
        let map = crate::synthetic::cross_map();
        let idx = |e, x| map.route_index(e, x).unwrap();
        let role = |e, x| crate::synthetic::cross_role(e, x).unwrap();
        // Approach 0's straight crosses approach 1's straight, inside the junction on both; the
        // minor road (1) gives way.
        let (a, b) = (idx(0, 2), idx(1, 3));
        let c = map.conflict(a, b).unwrap();
        let pa = map.route_by_index(a).unwrap();
        let pb = map.route_by_index(b).unwrap();
        assert!(
            pa.s_entry() <= c.a_span[0] && c.a_span[1] <= pa.s_exit(),
            "{c:?}"
        );
        assert!(
            pb.s_entry() <= c.b_span[0] && c.b_span[1] <= pb.s_exit(),
            "{c:?}"
        );
        assert!(!c.a_yields && c.b_yields && !c.merge);
        assert_eq!(map.conflict(b, a).unwrap(), c.swapped());
        // A left turn gives way to the oncoming straight on the same road.
        assert_eq!(role(0, 3), weights::Role::Left);
        let l = map.conflict(idx(0, 3), idx(2, 0)).unwrap();
        assert!(l.a_yields && !l.b_yields, "{l:?}");
        // Opposite straights and routes from one entry do not conflict; two routes into one exit
        // merge.
        assert_eq!(map.conflict(idx(0, 2), idx(2, 0)), None);
        assert_eq!(map.conflict(idx(0, 2), idx(0, 1)), None);
        assert!(map.conflict(idx(0, 2), idx(3, 2)).unwrap().merge);
        assert_eq!(map.conflict(a, a), None);
        assert_eq!(map.conflict(a, MAX_ROUTES + 5), None);
        // Every conflict of the table, from both sides.
        let n = map.conflicts().count();
        let seen = (0..map.route_count())
            .flat_map(|i| (0..map.route_count()).map(move |j| (i, j)))
            .filter(|&(i, j)| map.conflict(i, j).is_some())
            .count();
        assert_eq!(seen, 2 * n);
    }

    #[test]
    fn polygon_contains_and_routes_are_unique() {
        let mut m =
            RouteMap::new(&[[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]], 4).unwrap();
        assert!(m.contains([0.0, 0.5]));
        assert!(!m.contains([1.5, 0.0]));
        assert!((m.radius() - 2f32.sqrt()).abs() < 1e-6);
        m.add_route(0, 2, l_path()).unwrap();
        assert_eq!(
            m.add_route(0, 2, l_path()),
            Err(GeometryError::DuplicateRoute)
        );
        assert!(m.route(0, 2).is_some() && m.route(2, 0).is_none());
        assert!((wrap_angle(3.0 * core::f32::consts::PI) - core::f32::consts::PI).abs() < 1e-5);
    }
}
