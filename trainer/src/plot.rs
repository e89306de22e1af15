//! A tiny dependency-free SVG line-chart writer for training logs.
//!
//! [`svg`] draws a grid of [`Panel`]s (one per metric, e.g. the losses of the paper's Fig. 4
//! over gradient steps), each with a frame, "nice" round ticks (1/2/5 × 10^k) on a linear
//! x and y axis, a title, an x label, a legend and one polyline per [`Series`]. Non-finite
//! points are skipped and break the line; a panel without finite points says "no data". The
//! output is deterministic: the same input always gives the same bytes.
//!
//! ```
//! use trainer::plot::{svg, Panel, Series};
//!
//! let critic = [(0.0, 1.0), (500.0, 0.4), (1000.0, 0.25)];
//! let actor = [(0.0, 0.8), (500.0, f64::NAN), (1000.0, 0.5)];
//! let panel = Panel {
//!     title: "Loss",
//!     x_label: "gradient step",
//!     series: vec![
//!         Series { name: "critic", points: &critic },
//!         Series { name: "actor", points: &actor },
//!     ],
//! };
//! let doc = svg("Fig. 4", &[panel], 2);
//! assert!(doc.starts_with("<svg") && doc.ends_with("</svg>\n"));
//! // std::fs::write("fig4.svg", doc)?;
//! ```

// Width and height of one panel, and the height of the document's title bar, in pixels.
const PW: f64 = 420.0;
const PH: f64 = 280.0;
const HEAD: f64 = 32.0;
/// Series colours, reused cyclically.
const PALETTE: [&str; 6] = [
    "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#17becf",
];

/// One curve.
pub struct Series<'a> {
    /// The name shown in the legend.
    pub name: &'a str,
    /// The `(x, y)` points in drawing order; a non-finite point breaks the line.
    pub points: &'a [(f64, f64)],
}

/// One panel: a title, an x-axis label, and its curves.
pub struct Panel<'a> {
    /// The title drawn above the panel.
    pub title: &'a str,
    /// The label drawn under the x axis.
    pub x_label: &'a str,
    /// The curves, coloured in order from a fixed palette.
    pub series: Vec<Series<'a>>,
}

/// A grid of panels as one SVG document (panels laid out `columns` per row).
///
/// `columns == 0` is treated as 1.
pub fn svg(title: &str, panels: &[Panel<'_>], columns: usize) -> String {
    let cols = columns.max(1);
    let rows = panels.len().div_ceil(cols);
    let w = cols.min(panels.len()).max(1) as f64 * PW;
    let h = HEAD + rows as f64 * PH;
    let mut out = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w:.0}\" height=\"{h:.0}\" \
         viewBox=\"0 0 {w:.0} {h:.0}\" font-family=\"sans-serif\">\n\
         <rect width=\"{w:.0}\" height=\"{h:.0}\" fill=\"white\"/>\n"
    );
    text(&mut out, w / 2.0, 21.0, "middle", 16, title);
    for (i, p) in panels.iter().enumerate() {
        let (x, y) = ((i % cols) as f64 * PW, HEAD + (i / cols) as f64 * PH);
        panel(&mut out, p, x, y);
    }
    out.push_str("</svg>\n");
    out
}

/// Draws one panel with its top-left corner at `(ox, oy)`.
fn panel(out: &mut String, p: &Panel<'_>, ox: f64, oy: f64) {
    let (l, r, t, b) = (ox + 60.0, ox + PW - 14.0, oy + 28.0, oy + PH - 42.0);
    text(out, (l + r) / 2.0, oy + 18.0, "middle", 13, p.title);
    text(out, (l + r) / 2.0, oy + PH - 8.0, "middle", 11, p.x_label);
    let frame = format!(
        "<rect x=\"{l:.1}\" y=\"{t:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"none\" \
         stroke=\"#333\"/>\n",
        r - l,
        b - t
    );
    let mut ext: Option<[f64; 4]> = None;
    for &(x, y) in p.series.iter().flat_map(|s| s.points) {
        if x.is_finite() && y.is_finite() {
            ext = Some(match ext {
                None => [x, x, y, y],
                Some([a, b, c, d]) => [a.min(x), b.max(x), c.min(y), d.max(y)],
            });
        }
    }
    let Some([x0, x1, y0, y1]) = ext else {
        out.push_str(&frame);
        text(out, (l + r) / 2.0, (t + b) / 2.0, "middle", 13, "no data");
        return;
    };
    let (ax, ay) = (axis(x0, x1), axis(y0, y1));
    let px = |v: f64| l + ax.frac(v) * (r - l);
    let py = |v: f64| b - ay.frac(v) * (b - t);
    for &v in &ax.ticks {
        let x = px(v);
        line(out, x, t, x, b, "#e4e4e4", 1.0);
        line(out, x, b, x, b + 4.0, "#333", 1.0);
        text(out, x, b + 15.0, "middle", 11, &label(v, ax.step));
    }
    for &v in &ay.ticks {
        let y = py(v);
        line(out, l, y, r, y, "#e4e4e4", 1.0);
        line(out, l - 4.0, y, l, y, "#333", 1.0);
        text(out, l - 6.0, y + 4.0, "end", 11, &label(v, ay.step));
    }
    out.push_str(&frame);
    for (i, s) in p.series.iter().enumerate() {
        let colour = PALETTE[i % PALETTE.len()];
        let mut run: Vec<String> = Vec::new();
        // A trailing NaN flushes the last run.
        for (x, y) in s.points.iter().copied().chain([(f64::NAN, f64::NAN)]) {
            if x.is_finite() && y.is_finite() {
                run.push(format!("{:.1},{:.1}", px(x), py(y)));
            } else if !run.is_empty() {
                if run.len() == 1 {
                    // A lone point: a zero-length segment with round caps draws a dot.
                    let first = run[0].clone();
                    run.push(first);
                }
                out.push_str(&format!(
                    "<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"1.5\" \
                     stroke-linejoin=\"round\" stroke-linecap=\"round\" points=\"{}\"/>\n",
                    run.join(" ")
                ));
                run.clear();
            }
        }
        let ly = t + 14.0 + 14.0 * i as f64;
        line(out, r - 24.0, ly - 4.0, r - 8.0, ly - 4.0, colour, 2.0);
        text(out, r - 28.0, ly, "end", 11, s.name);
    }
}

/// A linear axis: its bounds, its tick values and the spacing between them.
struct Axis {
    lo: f64,
    hi: f64,
    ticks: Vec<f64>,
    step: f64,
}

impl Axis {
    /// Where `v` lies between `lo` (0) and `hi` (1); halved to stay finite near ±f64::MAX.
    fn frac(&self, v: f64) -> f64 {
        (v * 0.5 - self.lo * 0.5) / (self.hi * 0.5 - self.lo * 0.5)
    }
}

/// An axis covering `lo..=hi` (finite, `lo <= hi`) with about five ticks at multiples of a
/// 1/2/5 × 10^k step, its bounds widened to whole steps; an (almost) empty range is padded
/// symmetrically instead, so its values sit in the middle.
fn axis(mut lo: f64, mut hi: f64) -> Axis {
    let flat = hi - lo < f64::MIN_POSITIVE;
    if flat {
        let mid = lo + (hi - lo) * 0.5;
        let pad = mid.abs() * 0.1;
        let pad = if pad.is_normal() { pad } else { 1.0 };
        (lo, hi) = ((mid - pad).max(-f64::MAX), (mid + pad).min(f64::MAX));
    }
    let raw = (hi * 0.5 - lo * 0.5) * 0.4; // a fifth of the range
    let mag = 10f64.powf(raw.log10().floor());
    let nice = match raw / mag {
        f if f < 1.5 => 1.0,
        f if f < 3.0 => 2.0,
        f if f < 7.0 => 5.0,
        _ => 10.0,
    };
    let step = nice * mag;
    let ok = step > 0.0 && step.is_finite();
    let (a, b) = ((lo / step).floor() * step, (hi / step).ceil() * step);
    if ok && !flat && a.is_finite() && b.is_finite() {
        (lo, hi) = (a, b);
    }
    let k0 = (lo / step).ceil();
    let n = (hi / step).floor() - k0;
    let ticks = if ok && (0.0..=20.0).contains(&n) {
        (0..=n as usize).map(|i| (k0 + i as f64) * step).collect()
    } else {
        vec![lo, hi]
    };
    Axis {
        lo,
        hi,
        ticks,
        step,
    }
}

/// A compact tick label for `v` on an axis with tick spacing `step`: `0`, `2.5`, `-0.03`,
/// `1e4`, `1.5e-4`.
fn label(v: f64, step: f64) -> String {
    if v == 0.0 || v.abs() <= step * 1e-9 {
        return "0".into();
    }
    let a = v.abs();
    let s = if step > 0.0 && step.is_finite() {
        step.log10().floor()
    } else {
        a.log10().floor() - 3.0
    };
    if (1e-3..1e4).contains(&a) {
        let d = (1.0 - s).clamp(0.0, 15.0) as usize;
        trim_zeros(&format!("{v:.d$}"))
    } else {
        let d = (a.log10().floor() - s).clamp(0.0, 15.0) as usize;
        let m = format!("{v:.d$e}");
        match m.split_once('e') {
            Some((mantissa, exp)) => format!("{}e{exp}", trim_zeros(mantissa)),
            None => m,
        }
    }
}

/// `"2.500"` → `"2.5"`, `"3.000"` → `"3"`; strings without a `.` are kept.
fn trim_zeros(s: &str) -> String {
    match s.contains('.') {
        true => s.trim_end_matches('0').trim_end_matches('.').to_string(),
        false => s.to_string(),
    }
}

/// Appends a line segment.
fn line(out: &mut String, x1: f64, y1: f64, x2: f64, y2: f64, stroke: &str, width: f64) {
    out.push_str(&format!(
        "<line x1=\"{x1:.1}\" y1=\"{y1:.1}\" x2=\"{x2:.1}\" y2=\"{y2:.1}\" stroke=\"{stroke}\" \
         stroke-width=\"{width:.1}\"/>\n"
    ));
}

/// Appends an escaped text element.
fn text(out: &mut String, x: f64, y: f64, anchor: &str, size: u32, s: &str) {
    out.push_str(&format!(
        "<text x=\"{x:.1}\" y=\"{y:.1}\" text-anchor=\"{anchor}\" font-size=\"{size}\">{}</text>\n",
        hil_sim::render::escape(s)
    ));
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ser<'a>(name: &'a str, points: &'a [(f64, f64)]) -> Series<'a> {
        Series { name, points }
    }

    fn pan<'a>(title: &'a str, series: Vec<Series<'a>>) -> Panel<'a> {
        let x_label = "step";
        Panel {
            title,
            x_label,
            series,
        }
    }

    fn one(points: &[(f64, f64)]) -> String {
        svg("t", &[pan("p", vec![ser("s", points)])], 1)
    }

    #[test]
    fn document_shape_and_one_polyline_per_non_empty_series() {
        let a = [(0.0, 1.0), (1.0, 0.5), (2.0, 0.2)];
        let b = [(0.0, 3.0), (2.0, 4.0)];
        let series = vec![ser("a", &a), ser("empty", &[]), ser("b", &b)];
        let doc = svg("t", &[pan("p", series)], 1);
        assert!(doc.starts_with("<svg"));
        assert!(doc.ends_with("</svg>\n"));
        assert_eq!(doc.matches("<polyline").count(), 2);
        assert!(doc.contains(PALETTE[0]) && doc.contains(PALETTE[2]));
        assert!(!doc.contains("no data"));
    }

    #[test]
    fn non_finite_points_split_the_line() {
        let nan = f64::NAN;
        let doc = one(&[(0.0, 1.0), (1.0, 2.0), (2.0, nan), (3.0, 1.5), (4.0, 1.0)]);
        assert_eq!(doc.matches("<polyline").count(), 2);
        let inf = f64::INFINITY;
        let doc = one(&[(inf, 1.0), (0.0, 1.0), (1.0, -inf), (2.0, 2.0), (3.0, 1.0)]);
        assert_eq!(doc.matches("<polyline").count(), 2);
        assert!(!doc.contains("NaN") && !doc.contains("inf"));
    }

    #[test]
    fn text_is_escaped() {
        let pts = [(0.0, 1.0), (1.0, 2.0)];
        let panel = Panel {
            title: "x>y",
            x_label: "\"q\"",
            series: vec![ser("<&>", &pts)],
        };
        let doc = svg("a<b&c", &[panel], 1);
        assert!(doc.contains(">a&lt;b&amp;c<"));
        assert!(doc.contains(">x&gt;y<") && doc.contains(">&quot;q&quot;<"));
        assert!(doc.contains(">&lt;&amp;&gt;<"));
        assert!(!doc.contains("a<b") && !doc.contains("<&"));
    }

    #[test]
    fn panels_without_finite_points_say_no_data() {
        let nan = [(f64::NAN, 1.0), (2.0, f64::INFINITY)];
        let panels = [pan("none", vec![]), pan("nan", vec![ser("s", &nan)])];
        let doc = svg("t", &panels, 2);
        assert_eq!(doc.matches(">no data<").count(), 2);
        assert_eq!(doc.matches("<polyline").count(), 0);
    }

    #[test]
    fn output_is_deterministic() {
        let pts: Vec<(f64, f64)> = (0..50).map(|i| (i as f64, (i as f64).sin())).collect();
        let panels = [pan("a", vec![ser("sin", &pts)]), pan("b", vec![])];
        let make = || svg("t", &panels, 3);
        assert_eq!(make(), make());
    }

    #[test]
    fn nice_ticks_for_0_to_1234_are_multiples_of_200() {
        let ax = axis(0.0, 1234.0);
        assert_eq!(ax.step, 200.0);
        assert_eq!((ax.lo, ax.hi), (0.0, 1400.0));
        let want: Vec<f64> = (0..=7).map(|k| k as f64 * 200.0).collect();
        assert_eq!(ax.ticks, want);
        let ax = axis(-0.07, 0.013);
        assert_eq!(ax.step, 0.02);
        let labels: Vec<String> = ax.ticks.iter().map(|&v| label(v, ax.step)).collect();
        assert_eq!(labels, ["-0.08", "-0.06", "-0.04", "-0.02", "0", "0.02"]);
    }

    #[test]
    fn labels_are_compact() {
        assert_eq!(label(0.0, 1.0), "0");
        assert_eq!(label(2.5, 0.5), "2.5");
        assert_eq!(label(1e4, 5e3), "1e4");
        assert_eq!(label(1.5e4, 5e3), "1.5e4");
        assert_eq!(label(-0.03, 0.01), "-0.03");
        assert_eq!(label(0.1 * 3.0, 0.1), "0.3");
        assert_eq!(label(1.5e-4, 5e-5), "1.5e-4");
        assert_eq!(label(1200.0, 200.0), "1200");
    }

    #[test]
    fn flat_series_is_drawn_in_the_middle() {
        let doc = one(&[(0.0, 1.234), (10.0, 1.234), (20.0, 1.234)]);
        let mid = (HEAD + 28.0 + HEAD + PH - 42.0) / 2.0;
        assert!(doc.contains(&format!("points=\"60.0,{mid:.1} ")));
        let ax = axis(1.234, 1.234);
        assert!(ax.lo < 1.234 && 1.234 < ax.hi && ax.frac(1.234) == 0.5);
    }

    #[test]
    fn zero_columns_means_one_and_extremes_do_not_break() {
        let (max, min) = (f64::MAX, f64::MIN_POSITIVE);
        let huge = [(-max, max), (max, -max), (0.0, min)];
        let tiny = [(5e-324, 0.0), (5e-324, 5e-324)];
        let panels = [
            pan("a", vec![ser("s", &huge)]),
            pan("b", vec![ser("s", &tiny)]),
        ];
        let doc = svg("t", &panels, 0);
        assert!(doc.starts_with("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"420\" "));
        assert!(doc.contains("height=\"592\""));
        assert_eq!(doc.matches("<polyline").count(), 2);
        assert!(!doc.contains("NaN") && !doc.contains("inf"));
        assert!(svg("empty", &[], 0).ends_with("</svg>\n"));
    }
}
