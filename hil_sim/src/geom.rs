//! Plane geometry for the plant, in `f64`: points, polylines with arc length, oriented boxes and
//! the intersection tests that collisions and line-of-sight need.

/// A point or vector in the map frame, m (x east, y north).
pub type P2 = [f64; 2];

/// `a + b`.
pub fn add(a: P2, b: P2) -> P2 {
    [a[0] + b[0], a[1] + b[1]]
}

/// `a − b`.
pub fn sub(a: P2, b: P2) -> P2 {
    [a[0] - b[0], a[1] - b[1]]
}

/// `k · a`.
pub fn scale(a: P2, k: f64) -> P2 {
    [a[0] * k, a[1] * k]
}

/// Dot product.
pub fn dot(a: P2, b: P2) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

/// z of the cross product `a × b`.
pub fn cross(a: P2, b: P2) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

/// Euclidean length. `sqrt(x² + y²)`, not `f64::hypot`: the plant's coordinates are metres, far
/// from overflow, and libm's careful `hypot` was 18 % of an evaluation's time (perf, session 8).
pub fn norm(a: P2) -> f64 {
    (a[0] * a[0] + a[1] * a[1]).sqrt()
}

/// Distance between two points.
pub fn dist(a: P2, b: P2) -> f64 {
    norm(sub(a, b))
}

/// The unit vector at `heading` (rad, counter-clockwise from +x).
pub fn unit(heading: f64) -> P2 {
    let (s, c) = heading.sin_cos();
    [c, s]
}

/// Wraps an angle to `(-π, π]`.
pub fn wrap(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let mut x = a % tau;
    if x > std::f64::consts::PI {
        x -= tau;
    } else if x <= -std::f64::consts::PI {
        x += tau;
    }
    x
}

/// Heading of the vector from `a` to `b`.
pub fn heading(a: P2, b: P2) -> f64 {
    (b[1] - a[1]).atan2(b[0] - a[0])
}

/// Why a polyline could not be made.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PolylineError {
    /// Fewer than two distinct points.
    TooFewPoints,
    /// A coordinate is NaN or infinite.
    NonFinite,
}

impl std::fmt::Display for PolylineError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            PolylineError::TooFewPoints => "a polyline needs at least two distinct points",
            PolylineError::NonFinite => "a polyline coordinate is NaN or infinite",
        })
    }
}

impl std::error::Error for PolylineError {}

/// The segments of a [`Polyline`] between two arc lengths ([`Polyline::window`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window(usize, usize);

/// A centre line with cumulative arc length.
///
/// Besides the points it keeps, per segment, its heading and a disc that holds it (centre at
/// the midpoint, radius half the length), so that a projection skips the segments that cannot
/// hold the nearest point. Both are functions of the points, so they change no result: the
/// projection visits the remaining segments in the same order with the same arithmetic.
#[derive(Clone, Debug, PartialEq)]
pub struct Polyline {
    pts: Vec<P2>,
    s: Vec<f64>,
    /// Heading of segment `i` (`heading(pts[i], pts[i + 1])`).
    headings: Vec<f64>,
    /// Midpoint and half length of segment `i`.
    discs: Vec<(P2, f64)>,
}

impl Polyline {
    /// A polyline through `points`; consecutive duplicates (closer than 1 mm) are dropped.
    pub fn new(points: &[P2]) -> Result<Polyline, PolylineError> {
        if points.iter().flatten().any(|v| !v.is_finite()) {
            return Err(PolylineError::NonFinite);
        }
        let mut pts: Vec<P2> = Vec::with_capacity(points.len());
        let mut s = Vec::with_capacity(points.len());
        for &p in points {
            match pts.last() {
                Some(&q) if dist(p, q) < 1e-3 => continue,
                Some(&q) => {
                    s.push(s.last().copied().unwrap_or(0.0) + dist(p, q));
                }
                None => s.push(0.0),
            }
            pts.push(p);
        }
        if pts.len() < 2 {
            return Err(PolylineError::TooFewPoints);
        }
        let headings = pts.windows(2).map(|w| heading(w[0], w[1])).collect();
        let discs = pts
            .windows(2)
            .map(|w| (scale(add(w[0], w[1]), 0.5), dist(w[0], w[1]) / 2.0))
            .collect();
        Ok(Polyline {
            pts,
            s,
            headings,
            discs,
        })
    }

    /// The points.
    pub fn points(&self) -> &[P2] {
        &self.pts
    }

    /// Total length, m.
    pub fn length(&self) -> f64 {
        self.s[self.s.len() - 1]
    }

    fn segment_at(&self, s: f64) -> usize {
        // Binary search on the cumulative lengths: the last segment whose start is ≤ s.
        let n = self.pts.len();
        match self.s.binary_search_by(|v| v.total_cmp(&s)) {
            Ok(i) => i.min(n - 2),
            Err(i) => i.saturating_sub(1).min(n - 2),
        }
    }

    /// Point at arc length `s` (clamped to the line).
    pub fn point_at(&self, s: f64) -> P2 {
        let i = self.segment_at(s);
        let (a, b) = (self.pts[i], self.pts[i + 1]);
        let t = ((s - self.s[i]) / (self.s[i + 1] - self.s[i])).clamp(0.0, 1.0);
        add(a, scale(sub(b, a), t))
    }

    /// Heading of the segment at arc length `s` (clamped).
    pub fn heading_at(&self, s: f64) -> f64 {
        self.headings[self.segment_at(s)]
    }

    /// Nearest point: `(s, lateral)`, lateral positive to the left of travel.
    pub fn project(&self, p: P2) -> (f64, f64) {
        self.project_segments(p, 0, self.pts.len() - 2)
    }

    /// Nearest point, searching only arc lengths within `[lo, hi]`: cheaper, and unambiguous on
    /// paths that come close to themselves.
    pub fn project_near(&self, p: P2, lo: f64, hi: f64) -> (f64, f64) {
        self.project_segments(p, self.segment_at(lo), self.segment_at(hi))
    }

    /// The segments that [`project_near`](Self::project_near)`(_, lo, hi)` searches, for
    /// projecting many points onto the same part of the line
    /// ([`project_window_within`](Self::project_window_within)).
    pub fn window(&self, lo: f64, hi: f64) -> Window {
        Window(self.segment_at(lo), self.segment_at(hi))
    }

    /// [`project_near`](Self::project_near) on `window`'s segments for a caller that only
    /// wants points within `max_lateral` of the line: the same `(s, lateral)` when
    /// `|lateral| ≤ max_lateral`, `None` when it is certainly larger (and may be either when
    /// within 1 µm above). Cheaper: the segments farther than `max_lateral` are not projected.
    pub fn project_window_within(
        &self,
        p: P2,
        window: Window,
        max_lateral: f64,
    ) -> Option<(f64, f64)> {
        let limit = max_lateral + 1e-6;
        self.project_from(p, window.0, window.1, limit * limit)
    }

    fn project_segments(&self, p: P2, i0: usize, i1: usize) -> (f64, f64) {
        self.project_from(p, i0, i1, f64::INFINITY)
            .unwrap_or((0.0, 0.0))
    }

    /// The nearest point of segments `i0 ..= i1` closer than `sqrt(limit2)`, visiting them in
    /// order (the first of equally near ones wins).
    fn project_from(&self, p: P2, i0: usize, i1: usize, limit2: f64) -> Option<(f64, f64)> {
        // (squared distance, s, lateral) of the nearest point so far, and its distance.
        let mut best = (limit2, f64::NAN, f64::NAN);
        let mut best_d = limit2.sqrt();
        let mut found = false;
        for i in i0..=i1 {
            // Every point of segment i is at least |p − mid| − half from p. If that exceeds
            // the best distance so far (by a margin far above the rounding of either), the
            // segment cannot replace the best (strict `<` below) and is skipped.
            let (mid, half) = self.discs[i];
            let reach = half + best_d + 1e-7;
            let dm = sub(p, mid);
            if dot(dm, dm) > reach * reach {
                continue;
            }
            let (a, b) = (self.pts[i], self.pts[i + 1]);
            let d = sub(b, a);
            let len2 = dot(d, d);
            let t = (dot(sub(p, a), d) / len2).clamp(0.0, 1.0);
            let c = add(a, scale(d, t));
            let d2 = dot(sub(p, c), sub(p, c));
            if d2 < best.0 {
                best_d = d2.sqrt();
                let lat = best_d.copysign(cross(d, sub(p, a)));
                best = (d2, self.s[i] + t * len2.sqrt(), lat);
                found = true;
            }
        }
        found.then_some((best.1, best.2))
    }

    /// The same line resampled to points every `step` m or less (ends kept), at most `max`
    /// points.
    pub fn resampled(&self, step: f64, max: usize) -> Polyline {
        let len = self.length();
        let n = ((len / step).ceil() as usize).clamp(1, max.max(2) - 1);
        let pts: Vec<P2> = (0..=n)
            .map(|k| self.point_at(len * k as f64 / n as f64))
            .collect();
        Polyline::new(&pts).unwrap_or_else(|_| self.clone())
    }

    /// The line offset sideways by `d` m (positive left), point by point along vertex normals.
    pub fn offset(&self, d: f64) -> Polyline {
        let n = self.pts.len();
        let pts: Vec<P2> = (0..n)
            .map(|i| {
                let h0 = heading(
                    self.pts[i.saturating_sub(1).min(n - 2)],
                    self.pts[i.min(n - 2) + 1],
                );
                let h = if i == 0 || i == n - 1 {
                    h0
                } else {
                    let a = heading(self.pts[i - 1], self.pts[i]);
                    let b = heading(self.pts[i], self.pts[i + 1]);
                    a + wrap(b - a) / 2.0
                };
                add(self.pts[i], scale(unit(h + std::f64::consts::FRAC_PI_2), d))
            })
            .collect();
        Polyline::new(&pts).unwrap_or_else(|_| self.clone())
    }

    /// Concatenation of `self` and `other` (the joint point once if they meet).
    pub fn join(&self, other: &Polyline) -> Polyline {
        let mut pts = self.pts.clone();
        pts.extend_from_slice(&other.pts);
        Polyline::new(&pts).unwrap_or_else(|_| self.clone())
    }

    /// The part between arc lengths `a` and `b`.
    pub fn slice(&self, a: f64, b: f64) -> Polyline {
        let (a, b) = (a.max(0.0), b.min(self.length()));
        let mut pts = vec![self.point_at(a)];
        for (i, &p) in self.pts.iter().enumerate() {
            if self.s[i] > a && self.s[i] < b {
                pts.push(p);
            }
        }
        pts.push(self.point_at(b));
        Polyline::new(&pts).unwrap_or_else(|_| self.clone())
    }
}

/// Half the extent, across a direction of travel `along` (rad), of a box with heading
/// `heading`, half length `hl` and half width `hw`.
pub fn half_extent_across(along: f64, heading: f64, hl: f64, hw: f64) -> f64 {
    let d = heading - along;
    hl * d.sin().abs() + hw * d.cos().abs()
}

/// The bounding box `[min x, min y, max x, max y]` of `points` (empty: an inverted box that
/// nothing is inside).
pub fn bounding_box(points: &[P2]) -> [f64; 4] {
    points.iter().fold(
        [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ],
        |b, p| {
            [
                b[0].min(p[0]),
                b[1].min(p[1]),
                b[2].max(p[0]),
                b[3].max(p[1]),
            ]
        },
    )
}

/// Whether segments `a0–a1` and `b0–b1` intersect (touching counts).
pub fn segments_intersect(a0: P2, a1: P2, b0: P2, b1: P2) -> bool {
    let d1 = cross(sub(a1, a0), sub(b0, a0));
    let d2 = cross(sub(a1, a0), sub(b1, a0));
    let d3 = cross(sub(b1, b0), sub(a0, b0));
    let d4 = cross(sub(b1, b0), sub(a1, b0));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    let on = |p: P2, q: P2, r: P2| {
        r[0] >= p[0].min(q[0]) - 1e-12
            && r[0] <= p[0].max(q[0]) + 1e-12
            && r[1] >= p[1].min(q[1]) - 1e-12
            && r[1] <= p[1].max(q[1]) + 1e-12
    };
    (d1 == 0.0 && on(a0, a1, b0))
        || (d2 == 0.0 && on(a0, a1, b1))
        || (d3 == 0.0 && on(b0, b1, a0))
        || (d4 == 0.0 && on(b0, b1, a1))
}

/// Even-odd point-in-polygon test.
pub fn polygon_contains(poly: &[P2], p: P2) -> bool {
    let mut inside = false;
    let mut j = poly.len().wrapping_sub(1);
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

/// Whether the segment `a–b` crosses or lies inside the polygon.
pub fn segment_hits_polygon(poly: &[P2], a: P2, b: P2) -> bool {
    if poly.len() < 3 {
        return false;
    }
    let mut j = poly.len() - 1;
    for i in 0..poly.len() {
        if segments_intersect(a, b, poly[j], poly[i]) {
            return true;
        }
        j = i;
    }
    polygon_contains(poly, a)
}

/// An oriented box: centre, heading, half length, half width.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Obb {
    /// Centre, m.
    pub c: P2,
    /// Heading of the length axis, rad.
    pub heading: f64,
    /// Half length, m.
    pub hl: f64,
    /// Half width, m.
    pub hw: f64,
}

impl Obb {
    /// The four corners, counter-clockwise from front-left.
    pub fn corners(&self) -> [P2; 4] {
        let u = unit(self.heading);
        let v = [-u[1], u[0]];
        let f = scale(u, self.hl);
        let l = scale(v, self.hw);
        [
            add(add(self.c, f), l),
            add(sub(self.c, f), l),
            sub(sub(self.c, f), l),
            sub(add(self.c, f), l),
        ]
    }

    /// Separating-axis overlap test (touching counts as overlap).
    pub fn overlaps(&self, o: &Obb) -> bool {
        let r = norm([self.hl, self.hw]) + norm([o.hl, o.hw]);
        if dist(self.c, o.c) > r {
            return false;
        }
        let (ua, ub) = (unit(self.heading), unit(o.heading));
        let axes = [ua, [-ua[1], ua[0]], ub, [-ub[1], ub[0]]];
        let d = sub(o.c, self.c);
        for ax in axes {
            let pa = self.hl * dot(ua, ax).abs() + self.hw * cross(ua, ax).abs();
            let pb = o.hl * dot(ub, ax).abs() + o.hw * cross(ub, ax).abs();
            if dot(d, ax).abs() > pa + pb {
                return false;
            }
        }
        true
    }

    /// Whether the segment `a–b` passes through the box.
    pub fn hits_segment(&self, a: P2, b: P2) -> bool {
        // In box coordinates the box is axis-aligned: slab test.
        let u = unit(self.heading);
        let to = |p: P2| {
            let d = sub(p, self.c);
            [dot(d, u), cross(u, d)]
        };
        let (p, q) = (to(a), to(b));
        let d = sub(q, p);
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for (k, half) in [(0usize, self.hl), (1, self.hw)] {
            if d[k].abs() < 1e-12 {
                if p[k].abs() > half {
                    return false;
                }
            } else {
                let (mut ta, mut tb) = ((-half - p[k]) / d[k], (half - p[k]) / d[k]);
                if ta > tb {
                    std::mem::swap(&mut ta, &mut tb);
                }
                t0 = t0.max(ta);
                t1 = t1.min(tb);
                if t0 > t1 {
                    return false;
                }
            }
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polyline_arc_length_projection_and_resampling() {
        let l = Polyline::new(&[[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [10.0, 10.0]]).unwrap();
        assert_eq!(l.points().len(), 3);
        assert_eq!(l.length(), 20.0);
        assert_eq!(l.point_at(15.0), [10.0, 5.0]);
        let (s, lat) = l.project([3.0, -1.0]);
        assert!((s - 3.0).abs() < 1e-12 && (lat + 1.0).abs() < 1e-12);
        let r = l.resampled(1.0, 64);
        assert!((r.length() - 20.0).abs() < 0.5 && r.points().len() <= 64);
        assert_eq!(
            Polyline::new(&[[1.0, 1.0], [1.0, 1.0]]),
            Err(PolylineError::TooFewPoints)
        );
        assert_eq!(
            Polyline::new(&[[1.0, f64::NAN], [1.0, 1.0]]),
            Err(PolylineError::NonFinite)
        );
    }

    /// The projection as first written: every segment of the window, in order.
    fn project_brute(l: &Polyline, p: P2, lo: f64, hi: f64) -> (f64, f64) {
        let pts = l.points();
        let mut best = (f64::INFINITY, 0.0, 0.0);
        for i in l.segment_at(lo)..=l.segment_at(hi) {
            let (a, b) = (pts[i], pts[i + 1]);
            let d = sub(b, a);
            let len2 = dot(d, d);
            let t = (dot(sub(p, a), d) / len2).clamp(0.0, 1.0);
            let c = add(a, scale(d, t));
            let d2 = dot(sub(p, c), sub(p, c));
            if d2 < best.0 {
                let lat = d2.sqrt().copysign(cross(d, sub(p, a)));
                best = (d2, l.s[i] + t * len2.sqrt(), lat);
            }
        }
        (best.1, best.2)
    }

    #[test]
    fn skipping_projection_equals_the_brute_force_one_bit_for_bit() {
        let mut rng = runtime::rng::Rng::new(31);
        let mut within_hits = 0;
        for case in 0..400 {
            // Random walks with short and long segments, sometimes folding back on themselves.
            let n = 2 + (case % 40);
            let mut p = [rng.range(-300.0, 300.0), rng.range(-300.0, 300.0)];
            let mut h = rng.range(-3.2, 3.2);
            let mut pts = vec![p];
            for _ in 1..n {
                h += rng.range(-1.5, 1.5);
                let len = if rng.uniform() < 0.2 {
                    rng.range(20.0, 90.0)
                } else {
                    rng.range(0.5, 4.0)
                };
                p = add(p, scale(unit(h), len));
                pts.push(p);
            }
            let l = Polyline::new(&pts).unwrap();
            for _ in 0..50 {
                let q = add(
                    l.point_at(rng.range(-5.0, l.length() + 5.0)),
                    [rng.range(-12.0, 12.0), rng.range(-12.0, 12.0)],
                );
                let lo = rng.range(-10.0, l.length());
                let hi = lo + rng.range(0.0, 80.0);
                let brute = project_brute(&l, q, lo, hi);
                let fast = l.project_near(q, lo, hi);
                assert_eq!(brute.0.to_bits(), fast.0.to_bits(), "case {case}: s");
                assert_eq!(brute.1.to_bits(), fast.1.to_bits(), "case {case}: lateral");
                let max_lat = rng.range(0.0, 6.0);
                match l.project_window_within(q, l.window(lo, hi), max_lat) {
                    Some(w) => {
                        assert!(brute.1.abs() <= max_lat + 1e-6);
                        assert_eq!(
                            (w.0.to_bits(), w.1.to_bits()),
                            (fast.0.to_bits(), fast.1.to_bits())
                        );
                        within_hits += 1;
                    }
                    None => assert!(brute.1.abs() > max_lat, "case {case}: missed a near point"),
                }
            }
        }
        // Both outcomes were exercised.
        assert!(within_hits > 1000 && within_hits < 19_000, "{within_hits}");
        // Cached headings equal the computed ones.
        let l = Polyline::new(&[[0.0, 0.0], [3.0, 4.0], [3.0, 9.0]]).unwrap();
        assert_eq!(l.heading_at(1.0), heading([0.0, 0.0], [3.0, 4.0]));
        assert_eq!(l.heading_at(7.0), heading([3.0, 4.0], [3.0, 9.0]));
        assert_eq!(
            bounding_box(&[[1.0, -2.0], [-3.0, 5.0], [0.5, 0.5]]),
            [-3.0, -2.0, 1.0, 5.0]
        );
    }

    #[test]
    fn boxes_overlap_and_block_segments() {
        let a = Obb {
            c: [0.0, 0.0],
            heading: 0.0,
            hl: 2.0,
            hw: 1.0,
        };
        let b = Obb {
            c: [3.5, 0.0],
            heading: 0.3,
            hl: 2.0,
            hw: 1.0,
        };
        let c = Obb {
            c: [0.0, 2.5],
            heading: 0.0,
            hl: 2.0,
            hw: 1.0,
        };
        assert!(a.overlaps(&b) && b.overlaps(&a));
        assert!(!a.overlaps(&c));
        // Rotated 45°: the corner reaches further.
        let d = Obb {
            c: [0.0, 2.5],
            heading: std::f64::consts::FRAC_PI_4,
            hl: 2.0,
            hw: 1.0,
        };
        assert!(a.overlaps(&d));
        assert!(a.hits_segment([-5.0, 0.5], [5.0, 0.5]));
        assert!(!a.hits_segment([-5.0, 1.5], [5.0, 1.5]));
        assert!(a.hits_segment([0.0, 0.0], [0.1, 0.1]));
    }

    #[test]
    fn polygon_tests() {
        let sq = [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]];
        assert!(polygon_contains(&sq, [1.0, 1.0]));
        assert!(!polygon_contains(&sq, [3.0, 1.0]));
        assert!(segment_hits_polygon(&sq, [-1.0, 1.0], [3.0, 1.0]));
        assert!(!segment_hits_polygon(&sq, [-1.0, 3.0], [3.0, 3.0]));
        assert!(segment_hits_polygon(&sq, [0.5, 0.5], [1.0, 1.0]));
        assert!((wrap(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
    }
}
