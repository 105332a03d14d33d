//! A small, dependency-free SVG plot writer for the figures `seam` writes.
//!
//! A [`Figure`] is a grid of [`Panel`]s (small multiples). A panel is either a line plot
//! (any number of [`Series`], shaded x-[`Span`]s such as the delay region, horizontal
//! reference lines) or a grouped bar chart ([`Panel::bars`]). Axes get "nice" ticks
//! (1, 2, 5 × 10ᵏ), labels and a legend; colours are assigned by series name across the
//! whole figure, so the same method has the same colour in every panel. Rendering returns
//! the SVG document as a `String`; nothing here touches fonts or system libraries (text is
//! laid out with a fixed per-character width estimate).
//!
//! ```
//! use seam_cli::figure::{Figure, Panel};
//! let svg = Figure::new("error vs overlap step")
//!     .columns(2)
//!     .panel(
//!         Panel::lines("arm")
//!             .x_label("overlap step")
//!             .y_label("MAE (rad)")
//!             .span(0.5, 8.5, "delay region")
//!             .line("async", &[(1.0, 0.30), (2.0, 0.28), (3.0, 0.25)])
//!             .line("train", &[(1.0, 0.0), (2.0, 0.0), (3.0, 0.0)]),
//!     )
//!     .panel(
//!         Panel::bars("RMS jerk", &["arm", "torso"])
//!             .bar_series("async", &[4.0, 2.0])
//!             .bar_series("train", &[1.0, 0.5]),
//!     )
//!     .render();
//! assert!(svg.starts_with("<?xml"));
//! ```

use std::fmt::Write as _;
use std::path::Path;

/// Default colours, assigned to series names in order of first appearance in a figure.
pub const PALETTE: [&str; 10] = [
    "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
    "#bcbd22", "#17becf",
];

/// Font size of tick labels, legend and axis labels (px).
const FONT: f64 = 11.0;
/// Estimated advance of one character at [`FONT`] (px).
const CHAR_W: f64 = FONT * 0.6;

/// One line of a line panel.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend label; also the key for the figure-wide colour.
    pub name: String,
    /// Points in data coordinates, drawn in order. Non-finite points break the line.
    pub points: Vec<(f64, f64)>,
    /// Explicit colour (any SVG colour); `None` takes the figure palette colour for `name`.
    pub color: Option<String>,
    /// Dashed stroke.
    pub dashed: bool,
    /// Draw a small circle at every point.
    pub markers: bool,
    /// Stroke width (px).
    pub width: f64,
}

impl Series {
    /// A solid line without markers, width 1.6 px.
    #[must_use]
    pub fn new(name: &str, points: &[(f64, f64)]) -> Self {
        Self {
            name: name.to_string(),
            points: points.to_vec(),
            color: None,
            dashed: false,
            markers: false,
            width: 1.6,
        }
    }

    /// A line from y values at x = 0, 1, 2, …
    #[must_use]
    pub fn from_y(name: &str, ys: &[f64]) -> Self {
        let pts: Vec<(f64, f64)> = ys.iter().enumerate().map(|(i, &y)| (i as f64, y)).collect();
        Self::new(name, &pts)
    }

    /// Sets an explicit colour.
    #[must_use]
    pub fn color(mut self, c: &str) -> Self {
        self.color = Some(c.to_string());
        self
    }

    /// Dashed stroke.
    #[must_use]
    pub fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }

    /// Circles at the points.
    #[must_use]
    pub fn markers(mut self) -> Self {
        self.markers = true;
        self
    }

    /// Stroke width in px.
    #[must_use]
    pub fn width(mut self, w: f64) -> Self {
        self.width = w;
        self
    }
}

/// A shaded band over an x interval, full panel height (e.g. the delay region).
#[derive(Debug, Clone, PartialEq)]
pub struct Span {
    /// Start (data x).
    pub x0: f64,
    /// End (data x).
    pub x1: f64,
    /// Text drawn at the top of the band (may be empty).
    pub label: String,
    /// Fill colour (drawn with opacity 0.15).
    pub color: String,
}

/// A horizontal reference line (a limit, a target).
#[derive(Debug, Clone, PartialEq)]
pub struct HLine {
    /// Data y.
    pub y: f64,
    /// Text at the right end (may be empty).
    pub label: String,
    /// Stroke colour.
    pub color: String,
}

/// What a panel draws.
#[derive(Debug, Clone, PartialEq)]
enum Body {
    Lines(Vec<Series>),
    Bars {
        categories: Vec<String>,
        series: Vec<(String, Vec<f64>)>,
        /// Per series (same order), an interval per category drawn as a whisker; empty
        /// for none.
        intervals: Vec<Vec<(f64, f64)>>,
    },
}

/// One plot of a figure.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    title: String,
    x_label: String,
    y_label: String,
    body: Body,
    spans: Vec<Span>,
    hlines: Vec<HLine>,
    x_min: Option<f64>,
    x_max: Option<f64>,
    y_min: Option<f64>,
    y_max: Option<f64>,
    legend: bool,
}

impl Panel {
    fn with_body(title: &str, body: Body) -> Self {
        Self {
            title: title.to_string(),
            x_label: String::new(),
            y_label: String::new(),
            body,
            spans: Vec::new(),
            hlines: Vec::new(),
            x_min: None,
            x_max: None,
            y_min: None,
            y_max: None,
            legend: true,
        }
    }

    /// An empty line panel.
    #[must_use]
    pub fn lines(title: &str) -> Self {
        Self::with_body(title, Body::Lines(Vec::new()))
    }

    /// A grouped bar panel: one group per category along x, one bar per series in a
    /// group. The y axis always includes 0.
    #[must_use]
    pub fn bars(title: &str, categories: &[&str]) -> Self {
        Self::with_body(
            title,
            Body::Bars {
                categories: categories.iter().map(|c| (*c).to_string()).collect(),
                series: Vec::new(),
                intervals: Vec::new(),
            },
        )
    }

    /// x-axis label.
    #[must_use]
    pub fn x_label(mut self, s: &str) -> Self {
        self.x_label = s.to_string();
        self
    }

    /// y-axis label.
    #[must_use]
    pub fn y_label(mut self, s: &str) -> Self {
        self.y_label = s.to_string();
        self
    }

    /// Adds a solid line (line panels; ignored on bar panels).
    #[must_use]
    pub fn line(self, name: &str, points: &[(f64, f64)]) -> Self {
        self.series(Series::new(name, points))
    }

    /// Adds a configured series (line panels; ignored on bar panels).
    #[must_use]
    pub fn series(mut self, s: Series) -> Self {
        if let Body::Lines(v) = &mut self.body {
            v.push(s);
        }
        self
    }

    /// Adds one bar per category for series `name` (bar panels; ignored on line panels).
    /// Missing values count as 0; extra values are ignored.
    #[must_use]
    pub fn bar_series(self, name: &str, values: &[f64]) -> Self {
        self.bar_series_with_intervals(name, values, &[])
    }

    /// [`Panel::bar_series`] with an interval `(lo, hi)` per category, drawn as a whisker
    /// over the bar (non-finite intervals are not drawn).
    #[must_use]
    pub fn bar_series_with_intervals(
        mut self,
        name: &str,
        values: &[f64],
        ranges: &[(f64, f64)],
    ) -> Self {
        if let Body::Bars {
            series, intervals, ..
        } = &mut self.body
        {
            series.push((name.to_string(), values.to_vec()));
            intervals.push(ranges.to_vec());
        }
        self
    }

    /// Shades `[x0, x1]` in grey with a label at the top.
    #[must_use]
    pub fn span(self, x0: f64, x1: f64, label: &str) -> Self {
        self.span_colored(x0, x1, label, "#808080")
    }

    /// Shades `[x0, x1]` in the given colour.
    #[must_use]
    pub fn span_colored(mut self, x0: f64, x1: f64, label: &str, color: &str) -> Self {
        self.spans.push(Span {
            x0,
            x1,
            label: label.to_string(),
            color: color.to_string(),
        });
        self
    }

    /// A dashed horizontal line at `y`.
    #[must_use]
    pub fn hline(mut self, y: f64, label: &str, color: &str) -> Self {
        self.hlines.push(HLine {
            y,
            label: label.to_string(),
            color: color.to_string(),
        });
        self
    }

    /// Fixes the x range (either bound may be `None` for automatic).
    #[must_use]
    pub fn x_range(mut self, min: Option<f64>, max: Option<f64>) -> Self {
        self.x_min = min;
        self.x_max = max;
        self
    }

    /// Fixes the y range (either bound may be `None` for automatic).
    #[must_use]
    pub fn y_range(mut self, min: Option<f64>, max: Option<f64>) -> Self {
        self.y_min = min;
        self.y_max = max;
        self
    }

    /// Shows or hides this panel's own legend (default shown; hidden anyway when the
    /// figure has a shared legend).
    #[must_use]
    pub fn legend(mut self, show: bool) -> Self {
        self.legend = show;
        self
    }

    fn names(&self) -> Vec<&str> {
        match &self.body {
            Body::Lines(v) => v.iter().map(|s| s.name.as_str()).collect(),
            Body::Bars { series, .. } => series.iter().map(|(n, _)| n.as_str()).collect(),
        }
    }
}

/// A grid of panels with a title and an optional shared legend.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    title: String,
    panels: Vec<Panel>,
    columns: usize,
    panel_w: f64,
    panel_h: f64,
    shared_legend: bool,
    colors: Vec<(String, String)>,
}

impl Figure {
    /// An empty figure: one column, panels 440 × 300 px, per-panel legends.
    #[must_use]
    pub fn new(title: &str) -> Self {
        Self {
            title: title.to_string(),
            panels: Vec::new(),
            columns: 1,
            panel_w: 440.0,
            panel_h: 300.0,
            shared_legend: false,
            colors: Vec::new(),
        }
    }

    /// Panels per row (at least 1).
    #[must_use]
    pub fn columns(mut self, n: usize) -> Self {
        self.columns = n.max(1);
        self
    }

    /// Size of each panel in px (the figure is the grid of them plus title and legend).
    #[must_use]
    pub fn panel_size(mut self, w: f64, h: f64) -> Self {
        self.panel_w = w.max(120.0);
        self.panel_h = h.max(100.0);
        self
    }

    /// One legend for the whole figure, below the title, instead of one per panel.
    #[must_use]
    pub fn shared_legend(mut self, on: bool) -> Self {
        self.shared_legend = on;
        self
    }

    /// Pins the colour of a series name (otherwise assigned from [`PALETTE`]).
    #[must_use]
    pub fn color(mut self, name: &str, color: &str) -> Self {
        self.colors.retain(|(n, _)| n != name);
        self.colors.push((name.to_string(), color.to_string()));
        self
    }

    /// Appends a panel (row-major).
    #[must_use]
    pub fn panel(mut self, p: Panel) -> Self {
        self.panels.push(p);
        self
    }

    /// Number of panels.
    #[must_use]
    pub fn len(&self) -> usize {
        self.panels.len()
    }

    /// True when there are no panels.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.panels.is_empty()
    }

    /// Writes [`Figure::render`] to `path`.
    ///
    /// # Errors
    /// The I/O error, with the path in its message.
    pub fn write(&self, path: &Path) -> Result<(), String> {
        std::fs::write(path, self.render()).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// Series names in order of first appearance across the panels.
    fn all_names(&self) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        for p in &self.panels {
            for n in p.names() {
                if !out.iter().any(|o| o == n) {
                    out.push(n.to_string());
                }
            }
        }
        out
    }

    fn color_of(&self, names: &[String], name: &str) -> String {
        if let Some((_, c)) = self.colors.iter().find(|(n, _)| n == name) {
            return c.clone();
        }
        let i = names.iter().position(|n| n == name).unwrap_or(0);
        PALETTE
            .iter()
            .cycle()
            .nth(i)
            .copied()
            .unwrap_or_default()
            .to_string()
    }

    /// The SVG document.
    #[must_use]
    pub fn render(&self) -> String {
        let names = self.all_names();
        let cols = self.columns.min(self.panels.len().max(1));
        let rows = self.panels.len().div_ceil(cols).max(1);
        let width = cols as f64 * self.panel_w;
        let title_h = if self.title.is_empty() { 8.0 } else { 30.0 };
        // Shared legend: entries flow in rows across the figure width.
        let legend_rows = if self.shared_legend && !names.is_empty() {
            legend_flow(&names, width - 20.0).len()
        } else {
            0
        };
        let legend_h = legend_rows as f64 * 18.0 + if legend_rows > 0 { 6.0 } else { 0.0 };
        let height = title_h + legend_h + rows as f64 * self.panel_h;

        let mut s = String::new();
        let _ = writeln!(s, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
        let _ = writeln!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{}" height="{}" viewBox="0 0 {} {}" font-family="sans-serif" font-size="{FONT}">"#,
            num(width),
            num(height),
            num(width),
            num(height)
        );
        let _ = writeln!(
            s,
            r#"<rect x="0" y="0" width="{}" height="{}" fill="white"/>"#,
            num(width),
            num(height)
        );
        if !self.title.is_empty() {
            let _ = writeln!(
                s,
                r#"<text x="{}" y="20" text-anchor="middle" font-size="15" font-weight="bold">{}</text>"#,
                num(width / 2.0),
                esc(&self.title)
            );
        }
        if legend_rows > 0 {
            let mut y = title_h + 10.0;
            for row in legend_flow(&names, width - 20.0) {
                let row_w: f64 = row.iter().map(|n| legend_entry_w(n)).sum();
                let mut x = (width - row_w) / 2.0;
                for n in row {
                    let c = self.color_of(&names, n);
                    legend_item(&mut s, x, y, n, &c, false);
                    x += legend_entry_w(n);
                }
                y += 18.0;
            }
        }
        for (i, p) in self.panels.iter().enumerate() {
            let ox = (i % cols) as f64 * self.panel_w;
            let oy = title_h + legend_h + (i / cols) as f64 * self.panel_h;
            self.render_panel(&mut s, i, p, ox, oy, &names);
        }
        s.push_str("</svg>\n");
        s
    }

    #[allow(clippy::too_many_arguments)]
    fn render_panel(
        &self,
        s: &mut String,
        idx: usize,
        p: &Panel,
        ox: f64,
        oy: f64,
        names: &[String],
    ) {
        let ml = 62.0;
        let mr = 14.0;
        let mt = if p.title.is_empty() { 10.0 } else { 26.0 };
        let mb = if p.x_label.is_empty() { 30.0 } else { 44.0 };
        let pw = (self.panel_w - ml - mr).max(10.0);
        let ph = (self.panel_h - mt - mb).max(10.0);
        let (px, py) = (ox + ml, oy + mt);

        let _ = writeln!(s, r#"<g class="panel" id="panel-{idx}">"#);
        if !p.title.is_empty() {
            let _ = writeln!(
                s,
                r#"<text x="{}" y="{}" text-anchor="middle" font-size="13" font-weight="bold">{}</text>"#,
                num(px + pw / 2.0),
                num(oy + 17.0),
                esc(&p.title)
            );
        }

        // Data ranges.
        let (mut xs, mut ys): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
        let bars = match &p.body {
            Body::Lines(v) => {
                for se in v {
                    for &(x, y) in &se.points {
                        if x.is_finite() && y.is_finite() {
                            xs.push(x);
                            ys.push(y);
                        }
                    }
                }
                for sp in &p.spans {
                    xs.extend([sp.x0, sp.x1].iter().filter(|v| v.is_finite()));
                }
                None
            }
            Body::Bars {
                categories,
                series,
                intervals,
            } => {
                ys.push(0.0);
                for (_, vals) in series {
                    ys.extend(vals.iter().filter(|v| v.is_finite()));
                }
                for (lo, hi) in intervals.iter().flatten() {
                    ys.extend([lo, hi].into_iter().filter(|v| v.is_finite()));
                }
                Some((categories, series))
            }
        };
        for h in &p.hlines {
            if h.y.is_finite() {
                ys.push(h.y);
            }
        }
        let (x_lo, x_hi, x_ticks) = if let Some((cats, _)) = bars {
            (0.0, cats.len().max(1) as f64, Vec::new())
        } else {
            axis(&xs, p.x_min, p.x_max, false)
        };
        let (y_lo, y_hi, y_ticks) = axis(&ys, p.y_min, p.y_max, true);
        let sx = |x: f64| px + (x - x_lo) / (x_hi - x_lo) * pw;
        let sy = |y: f64| py + ph - (y - y_lo) / (y_hi - y_lo) * ph;

        let clip = format!("clip-{idx}");
        let _ = writeln!(
            s,
            r#"<defs><clipPath id="{clip}"><rect x="{}" y="{}" width="{}" height="{}"/></clipPath></defs>"#,
            num(px),
            num(py),
            num(pw),
            num(ph)
        );

        // Spans under everything.
        for sp in &p.spans {
            let a = sx(sp.x0.max(x_lo).min(x_hi));
            let b = sx(sp.x1.max(x_lo).min(x_hi));
            let (a, b) = (a.min(b), a.max(b));
            let _ = writeln!(
                s,
                r#"<rect class="span" x="{}" y="{}" width="{}" height="{}" fill="{}" fill-opacity="0.15"/>"#,
                num(a),
                num(py),
                num(b - a),
                num(ph),
                esc(&sp.color)
            );
            if !sp.label.is_empty() {
                let _ = writeln!(
                    s,
                    r##"<text x="{}" y="{}" text-anchor="middle" fill="#555">{}</text>"##,
                    num((a + b) / 2.0),
                    num(py + 12.0),
                    esc(&sp.label)
                );
            }
        }

        // Grid and ticks.
        for &t in &y_ticks {
            let y = sy(t);
            let _ = writeln!(
                s,
                r##"<line x1="{}" y1="{}" x2="{}" y2="{}" stroke="#e0e0e0"/>"##,
                num(px),
                num(y),
                num(px + pw),
                num(y)
            );
            let _ = writeln!(
                s,
                r#"<text x="{}" y="{}" text-anchor="end">{}</text>"#,
                num(px - 5.0),
                num(y + 4.0),
                esc(&tick_label(t, &y_ticks))
            );
        }
        for &t in &x_ticks {
            let x = sx(t);
            let _ = writeln!(
                s,
                r##"<line x1="{}" y1="{}" x2="{}" y2="{}" stroke="#e0e0e0"/>"##,
                num(x),
                num(py),
                num(x),
                num(py + ph)
            );
            let _ = writeln!(
                s,
                r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
                num(x),
                num(py + ph + 15.0),
                esc(&tick_label(t, &x_ticks))
            );
        }

        // Body.
        let _ = writeln!(s, r#"<g clip-path="url(#{clip})">"#);
        match &p.body {
            Body::Lines(v) => {
                for se in v {
                    let c = se
                        .color
                        .clone()
                        .unwrap_or_else(|| self.color_of(names, &se.name));
                    let dash = if se.dashed {
                        r#" stroke-dasharray="6 4""#
                    } else {
                        ""
                    };
                    let mut seg: Vec<String> = Vec::new();
                    let flush = |seg: &mut Vec<String>, s: &mut String| {
                        if seg.len() >= 2 {
                            let _ = writeln!(
                                s,
                                r#"<polyline class="series" data-name="{}" fill="none" stroke="{}" stroke-width="{}"{dash} points="{}"/>"#,
                                esc(&se.name),
                                esc(&c),
                                num(se.width),
                                seg.join(" ")
                            );
                        }
                        seg.clear();
                    };
                    for &(x, y) in &se.points {
                        if x.is_finite() && y.is_finite() {
                            seg.push(format!("{},{}", num(sx(x)), num(sy(y))));
                        } else {
                            flush(&mut seg, s);
                        }
                    }
                    flush(&mut seg, s);
                    let single = se
                        .points
                        .iter()
                        .filter(|(x, y)| x.is_finite() && y.is_finite())
                        .count()
                        == 1;
                    if se.markers || single {
                        for &(x, y) in &se.points {
                            if x.is_finite() && y.is_finite() {
                                let _ = writeln!(
                                    s,
                                    r#"<circle class="marker" data-name="{}" cx="{}" cy="{}" r="2.5" fill="{}"/>"#,
                                    esc(&se.name),
                                    num(sx(x)),
                                    num(sy(y)),
                                    esc(&c)
                                );
                            }
                        }
                    }
                }
            }
            Body::Bars {
                categories,
                series,
                intervals,
            } => {
                let n = series.len().max(1) as f64;
                let group = 0.8;
                let bw = group / n;
                for (ci, _) in categories.iter().enumerate() {
                    for (si, (name, vals)) in series.iter().enumerate() {
                        let v = vals.get(ci).copied().unwrap_or(0.0);
                        if !v.is_finite() {
                            continue;
                        }
                        let x0 = ci as f64 + (1.0 - group) / 2.0 + si as f64 * bw;
                        let (ya, yb) = (sy(v.max(0.0)), sy(v.min(0.0)));
                        let c = self.color_of(names, name);
                        let _ = writeln!(
                            s,
                            r#"<rect class="bar" data-name="{}" x="{}" y="{}" width="{}" height="{}" fill="{}"><title>{}: {}</title></rect>"#,
                            esc(name),
                            num(sx(x0)),
                            num(ya),
                            num((sx(x0 + bw) - sx(x0)).max(0.5)),
                            num((yb - ya).max(0.0)),
                            esc(&c),
                            esc(name),
                            num(v)
                        );
                        let whisker = intervals.get(si).and_then(|iv| iv.get(ci));
                        if let Some(&(lo, hi)) =
                            whisker.filter(|(lo, hi)| lo.is_finite() && hi.is_finite())
                        {
                            let xm = sx(x0 + bw / 2.0);
                            let cap = 0.25 * (sx(x0 + bw) - sx(x0));
                            let _ = writeln!(
                                s,
                                r##"<path class="whisker" d="M{} {}V{}M{} {}H{}M{} {}H{}" stroke="#222" fill="none"><title>{}: 95 % interval {} to {}</title></path>"##,
                                num(xm),
                                num(sy(lo)),
                                num(sy(hi)),
                                num(xm - cap),
                                num(sy(lo)),
                                num(xm + cap),
                                num(xm - cap),
                                num(sy(hi)),
                                num(xm + cap),
                                esc(name),
                                num(lo),
                                num(hi)
                            );
                        }
                    }
                }
            }
        }
        for h in &p.hlines {
            let y = sy(h.y);
            let _ = writeln!(
                s,
                r#"<line class="hline" x1="{}" y1="{}" x2="{}" y2="{}" stroke="{}" stroke-dasharray="3 3"/>"#,
                num(px),
                num(y),
                num(px + pw),
                num(y),
                esc(&h.color)
            );
            if !h.label.is_empty() {
                let _ = writeln!(
                    s,
                    r#"<text x="{}" y="{}" text-anchor="end" fill="{}">{}</text>"#,
                    num(px + pw - 3.0),
                    num(y - 3.0),
                    esc(&h.color),
                    esc(&h.label)
                );
            }
        }
        s.push_str("</g>\n");

        // Category labels for bars.
        if let Some((cats, _)) = bars {
            for (ci, c) in cats.iter().enumerate() {
                let _ = writeln!(
                    s,
                    r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
                    num(sx(ci as f64 + 0.5)),
                    num(py + ph + 15.0),
                    esc(c)
                );
            }
        }

        // Frame and axis labels.
        let _ = writeln!(
            s,
            r#"<rect x="{}" y="{}" width="{}" height="{}" fill="none" stroke="black"/>"#,
            num(px),
            num(py),
            num(pw),
            num(ph)
        );
        if !p.x_label.is_empty() {
            let _ = writeln!(
                s,
                r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
                num(px + pw / 2.0),
                num(py + ph + 32.0),
                esc(&p.x_label)
            );
        }
        if !p.y_label.is_empty() {
            let (x, y) = (ox + 13.0, py + ph / 2.0);
            let _ = writeln!(
                s,
                r#"<text x="{}" y="{}" text-anchor="middle" transform="rotate(-90 {} {})">{}</text>"#,
                num(x),
                num(y),
                num(x),
                num(y),
                esc(&p.y_label)
            );
        }

        // Per-panel legend, top right inside the plot.
        let own: Vec<String> = {
            let mut v: Vec<String> = Vec::new();
            for n in p.names() {
                if !v.iter().any(|o| o == n) {
                    v.push(n.to_string());
                }
            }
            v
        };
        if p.legend && !self.shared_legend && !own.is_empty() {
            let w = own.iter().map(|n| legend_entry_w(n)).fold(0.0, f64::max) + 4.0;
            let h = own.len() as f64 * 15.0 + 6.0;
            let (lx, ly) = (px + pw - w - 4.0, py + 4.0);
            let _ = writeln!(
                s,
                r##"<rect class="legend" x="{}" y="{}" width="{}" height="{}" fill="white" fill-opacity="0.85" stroke="#bbb"/>"##,
                num(lx),
                num(ly),
                num(w),
                num(h)
            );
            for (k, n) in own.iter().enumerate() {
                let c = self.color_of(names, n);
                let dashed = matches!(&p.body, Body::Lines(v) if v.iter().any(|se| &se.name == n && se.dashed));
                legend_item(s, lx + 4.0, ly + 11.0 + k as f64 * 15.0, n, &c, dashed);
            }
        }
        s.push_str("</g>\n");
    }
}

/// Width of a legend entry: swatch, gap, text, trailing gap.
fn legend_entry_w(name: &str) -> f64 {
    22.0 + name.chars().count() as f64 * CHAR_W + 14.0
}

/// Splits legend entries into rows no wider than `w`.
fn legend_flow(names: &[String], w: f64) -> Vec<Vec<&str>> {
    let mut rows: Vec<Vec<&str>> = Vec::new();
    let mut cur: Vec<&str> = Vec::new();
    let mut cw = 0.0;
    for n in names {
        let ew = legend_entry_w(n);
        if !cur.is_empty() && cw + ew > w {
            rows.push(std::mem::take(&mut cur));
            cw = 0.0;
        }
        cur.push(n);
        cw += ew;
    }
    if !cur.is_empty() {
        rows.push(cur);
    }
    rows
}

fn legend_item(s: &mut String, x: f64, y: f64, name: &str, color: &str, dashed: bool) {
    let dash = if dashed {
        r#" stroke-dasharray="4 2""#
    } else {
        ""
    };
    let _ = writeln!(
        s,
        r#"<line class="legend-swatch" x1="{}" y1="{}" x2="{}" y2="{}" stroke="{}" stroke-width="3"{dash}/>"#,
        num(x),
        num(y - 4.0),
        num(x + 18.0),
        num(y - 4.0),
        esc(color)
    );
    let _ = writeln!(
        s,
        r#"<text class="legend-label" x="{}" y="{}">{}</text>"#,
        num(x + 22.0),
        num(y),
        esc(name)
    );
}

/// Range and ticks for one axis. `pad` adds a 5 % margin above the data (y axes).
fn axis(vals: &[f64], lo: Option<f64>, hi: Option<f64>, pad: bool) -> (f64, f64, Vec<f64>) {
    let dmin = vals.iter().copied().fold(f64::INFINITY, f64::min);
    let dmax = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let (mut a, mut b) = if dmin.is_finite() {
        (dmin, dmax)
    } else {
        (0.0, 1.0)
    };
    if pad && dmin.is_finite() && b > a {
        let m = 0.05 * (b - a);
        b += m;
        if a != 0.0 {
            a -= m;
        }
    }
    if let Some(l) = lo.filter(|v| v.is_finite()) {
        a = l;
    }
    if let Some(h) = hi.filter(|v| v.is_finite()) {
        b = h;
    }
    if b <= a {
        let m = if a == 0.0 { 1.0 } else { a.abs() * 0.1 };
        a -= m;
        b += m;
        if lo.is_some() {
            a += m;
            b += m;
        }
    }
    let step = nice_step((b - a) / 5.0);
    let mut ticks = Vec::new();
    let first = (a / step).ceil();
    let mut k = first;
    while k * step <= b + step * 1e-9 && ticks.len() < 50 {
        let t = k * step;
        ticks.push(if t.abs() < step * 1e-9 { 0.0 } else { t });
        k += 1.0;
    }
    (a, b, ticks)
}

/// The 1, 2, 5 × 10ᵏ step nearest to `raw` (so an axis gets about 4–8 ticks).
fn nice_step(raw: f64) -> f64 {
    if !(raw.is_finite() && raw > 0.0) {
        return 1.0;
    }
    let e = raw.log10().floor();
    let base = 10f64.powf(e);
    let f = raw / base;
    let m = if f < 1.5 {
        1.0
    } else if f < 3.0 {
        2.0
    } else if f < 7.0 {
        5.0
    } else {
        10.0
    };
    m * base
}

fn tick_label(v: f64, ticks: &[f64]) -> String {
    let step = match ticks {
        [a, b, ..] => (b - a).abs(),
        _ => 1.0,
    };
    let big = ticks.iter().fold(0.0f64, |m, t| m.max(t.abs()));
    if big >= 1e5 || (step < 1e-4 && big > 0.0) {
        return format!("{v:.1e}");
    }
    let dec = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    format!("{v:.dec$}")
}

/// A coordinate with at most two decimals, no trailing zeros.
fn num(v: f64) -> String {
    if !v.is_finite() {
        return "0".to_string();
    }
    let r = (v * 100.0).round() / 100.0;
    let mut t = format!("{r:.2}");
    while t.ends_with('0') {
        t.pop();
    }
    if t.ends_with('.') {
        t.pop();
    }
    if t == "-0" {
        t = "0".to_string();
    }
    t
}

/// XML text/attribute escaping.
#[must_use]
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&apos;"),
            c if (c as u32) < 0x20 && c != '\n' && c != '\t' => {}
            c => o.push(c),
        }
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nice_steps() {
        assert_eq!(nice_step(0.23), 0.2);
        assert_eq!(nice_step(1.0), 1.0);
        assert_eq!(nice_step(1.5), 2.0);
        assert_eq!(nice_step(4.0), 5.0);
        assert_eq!(nice_step(7.0), 10.0);
        assert_eq!(nice_step(0.0), 1.0);
    }

    #[test]
    fn axis_ticks_cover_range() {
        let (a, b, t) = axis(&[0.0, 1.0], None, None, true);
        assert_eq!(a, 0.0);
        assert!((b - 1.05).abs() < 1e-12);
        let labels: Vec<String> = t.iter().map(|v| tick_label(*v, &t)).collect();
        assert_eq!(labels, ["0.0", "0.2", "0.4", "0.6", "0.8", "1.0"]);
        let (a, b, _) = axis(&[2.0, 2.0], None, None, true);
        assert!(a < 2.0 && b > 2.0);
        let (a, b, _) = axis(&[], Some(0.0), None, true);
        assert_eq!((a, b), (0.0, 1.0));
    }

    #[test]
    fn numbers_and_escaping() {
        assert_eq!(num(1.0), "1");
        assert_eq!(num(1.256), "1.26");
        assert_eq!(num(-0.001), "0");
        assert_eq!(num(f64::NAN), "0");
        assert_eq!(esc("a<b & \"c\""), "a&lt;b &amp; &quot;c&quot;");
    }

    #[test]
    fn line_figure_is_well_formed_and_has_series() {
        let svg = Figure::new("t <1>")
            .columns(2)
            .panel(
                Panel::lines("arm")
                    .x_label("step")
                    .y_label("MAE")
                    .span(0.5, 8.5, "delay")
                    .line(
                        "async",
                        &[(1.0, 0.3), (2.0, f64::NAN), (3.0, 0.2), (4.0, 0.1)],
                    )
                    .series(Series::from_y("train", &[0.0, 0.0, 0.1]).dashed().markers())
                    .hline(0.25, "limit", "red"),
            )
            .panel(Panel::lines("torso").line("async", &[(1.0, 1.0)]))
            .panel(Panel::bars("jerk", &["a", "b"]).bar_series("async", &[1.0, -2.0]))
            .render();
        let doc = roxmltree::Document::parse(&svg).unwrap();
        assert!(doc.root_element().has_tag_name("svg"));
        assert!(doc.descendants().filter(|n| n.has_tag_name("g")).count() >= 3);
        // NaN breaks "async" into a lone point (drawn as marker) and a 2-point line.
        assert_eq!(
            svg.matches(r#"class="series" data-name="async""#).count(),
            1
        );
        assert_eq!(
            svg.matches(r#"class="series" data-name="train""#).count(),
            1
        );
        assert!(svg.contains("stroke-dasharray=\"6 4\""));
        assert_eq!(svg.matches(r#"class="span""#).count(), 1);
        assert_eq!(svg.matches(r#"class="bar""#).count(), 2);
        assert_eq!(svg.matches(r#"class="whisker""#).count(), 0);
        assert!(svg.contains("t &lt;1&gt;"));
        // Same name, same colour in every panel.
        let c0 = PALETTE[0];
        assert!(svg.contains(&format!(r#"data-name="async" fill="none" stroke="{c0}""#)));
        assert!(svg.contains(r#"class="bar" data-name="async""#));
    }

    #[test]
    fn bar_intervals_are_whiskers_within_the_axis() {
        let svg = Figure::new("ci")
            .panel(Panel::bars("score", &["a", "b"]).bar_series_with_intervals(
                "async",
                &[0.5, 0.8],
                &[(0.4, 0.6), (f64::NAN, 0.9)],
            ))
            .render();
        roxmltree::Document::parse(&svg).unwrap();
        // The finite interval is drawn, the one with a NaN end is not.
        assert_eq!(svg.matches(r#"class="whisker""#).count(), 1);
        assert!(svg.contains("95 % interval 0.4 to 0.6"));
    }

    #[test]
    fn shared_legend_lists_each_name_once() {
        let f = Figure::new("")
            .shared_legend(true)
            .color("train", "#000000")
            .panel(
                Panel::lines("a")
                    .line("x", &[(0.0, 0.0), (1.0, 1.0)])
                    .line("train", &[(0.0, 1.0), (1.0, 0.0)]),
            )
            .panel(Panel::lines("b").line("x", &[(0.0, 0.0), (1.0, 2.0)]));
        let svg = f.render();
        roxmltree::Document::parse(&svg).unwrap();
        assert_eq!(svg.matches(r#"class="legend-label""#).count(), 2);
        assert!(!svg.contains(r#"class="legend""#));
        assert!(svg.contains(r##"stroke="#000000""##));
        assert_eq!(f.len(), 2);
    }
}
