//! PNG figures with plotters' bitmap backend: the experiments' curves
//! ([`line_plot`]), Fig. 9/10's state maps ([`quiver_plot`]) and the
//! flight picture of `metafly demo` ([`flight_plot`]).
//!
//! What a reader is shown is what was measured: tick labels in engineering
//! notation ([`eng`]: 2M, 500k) and only whole numbers on an integer axis
//! ([`tick`]); markers at the measured points of an integer axis (the inner
//! steps K), joined by dashed lines only; every legend entry says over how
//! many seeds it is ([`with_seeds`]), and where the seeds are few
//! ([`FEW_SEEDS`]) each seed is drawn instead of a confidence band that
//! two or three values cannot support.
//!
//! Text needs a font: plotters' `ab_glyph` renderer is given DejaVu Sans,
//! loaded at run time from the Debian package `fonts-dejavu-core`
//! (`/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf`, present on this
//! machine kind) or from `$METAFLY_FONT`. Without a font the figures are
//! drawn without any text (axes, bands, lines and arrows only) and the
//! labels live in the CSV files and `docs/results.md`; [`font_loaded`] says
//! which happened.
//!
//! Plotting is the default-on cargo feature `plots`; a build without it
//! (`--no-default-features`, the flight binary alone) keeps the data types
//! and the tick formatting, and refuses every figure with an error saying
//! so.

/// Where the font is looked for, in order (after `$METAFLY_FONT`).
pub const FONT_PATHS: [&str; 2] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Up to this many seeds a series is drawn seed by seed (no band).
pub const FEW_SEEDS: usize = 3;

/// Why a figure could not be drawn.
#[derive(Debug, thiserror::Error)]
#[error("drawing {path}: {message}")]
pub struct PlotError {
    /// The figure file.
    pub path: String,
    /// The backend's message.
    pub message: String,
}

/// One curve of a [`line_plot`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Series {
    /// Legend label (with its seed count, [`with_seeds`]).
    pub name: String,
    /// `(x, mean, lo, hi)` in x order; a band (or whiskers) where `lo < hi`.
    pub points: Vec<(f64, f64, f64, f64)>,
    /// Each seed's measured `(x, y)` points, drawn thin (empty: none).
    pub seeds: Vec<Vec<(f64, f64)>>,
}

/// The frame of a [`line_plot`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Chart {
    /// First caption line.
    pub title: String,
    /// Second caption line: what the lines, bands and markers are.
    pub note: String,
    /// x axis label.
    pub x_label: String,
    /// y axis label.
    pub y_label: String,
    /// The x values are whole numbers measured one by one (the inner steps
    /// K): integer ticks, a marker per measured point with its interval as
    /// whiskers, and dashed joins instead of a continuous curve.
    pub measured_x: bool,
}

/// `v` in engineering notation for a tick label: 2M, 500k, 1.5k, 250, 0.3.
pub fn eng(v: f64) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    let a = v.abs();
    let (scaled, suffix) = if a >= 1e9 {
        (v / 1e9, "G")
    } else if a >= 1e6 {
        (v / 1e6, "M")
    } else if a >= 1e3 {
        (v / 1e3, "k")
    } else {
        (v, "")
    };
    // Three decimals and no trailing zeros: tick positions are round
    // numbers, this only removes the float noise (0.30000000000000004).
    let s = format!("{scaled:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    let s = if s == "-0" { "0" } else { s };
    format!("{s}{suffix}")
}

/// A tick label: [`eng`], and on an integer axis nothing at a fractional
/// position (so no K = 2.5 is ever printed).
pub fn tick(v: f64, integer: bool) -> String {
    if integer {
        if (v - v.round()).abs() > 1e-6 {
            return String::new();
        }
        return eng(v.round());
    }
    eng(v)
}

/// `"PPO (5 seeds)"`: a legend label with its seed count.
pub fn with_seeds(name: &str, seeds: usize) -> String {
    let s = if seeds == 1 { "" } else { "s" };
    format!("{name} ({seeds} seed{s})")
}

/// One answered state of a flight in [`flight_plot`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FlightSample {
    /// Time since the episode's first state \[s\].
    pub t_s: f64,
    /// North position \[m\].
    pub x_m: f64,
    /// Altitude \[m\].
    pub alt_m: f64,
    /// Pitch \[rad\], positive nose-up.
    pub pitch_rad: f64,
    /// Motor commands sent `[rear, front]` (normalised thrust), if any.
    pub thrust: Option<[f64; 2]>,
}

/// One episode of `metafly demo` as the companion saw it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Flight {
    /// The episode's seed, when the vehicle reported it.
    pub seed: Option<u64>,
    /// The episode's return, when the vehicle reported it.
    pub ret: Option<f64>,
    /// The states in time order.
    pub samples: Vec<FlightSample>,
    /// The target (x north, altitude) \[m\].
    pub target: Option<(f64, f64)>,
}

impl Flight {
    /// Legend label: `episode 2: seed 1001, return 8123.4`.
    pub fn label(&self, index: usize) -> String {
        let mut s = format!("episode {}", index + 1);
        if let Some(seed) = self.seed {
            s += &format!(": seed {seed}");
        }
        if let Some(r) = self.ret {
            s += &format!(", return {r:.1}");
        }
        s
    }
}

#[cfg(feature = "plots")]
pub use draw::{flight_plot, font_loaded, line_plot, quiver_plot, COLORS};

#[cfg(feature = "plots")]
mod draw {
    use std::path::Path;
    use std::sync::OnceLock;

    use plotters::coord::types::RangedCoordf64;
    use plotters::coord::Shift;
    use plotters::prelude::*;
    use plotters::style::register_font;

    use super::{eng, tick, Chart, Flight, PlotError, Series, FONT_PATHS};

    fn err(path: &Path, e: impl std::fmt::Display) -> PlotError {
        PlotError {
            path: path.display().to_string(),
            message: e.to_string(),
        }
    }

    /// Registers the font once; true when text can be drawn.
    pub fn font_loaded() -> bool {
        static LOADED: OnceLock<bool> = OnceLock::new();
        *LOADED.get_or_init(|| {
            let env = std::env::var("METAFLY_FONT").ok();
            let candidates = env.iter().map(String::as_str).chain(FONT_PATHS);
            for p in candidates {
                if let Ok(bytes) = std::fs::read(p) {
                    // plotters keeps fonts for the process's lifetime.
                    let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                    if register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                        return true;
                    }
                }
            }
            false
        })
    }

    /// The palette of the series, in order (eight, so that the eight
    /// scenarios of `experiment generalise` never share a colour).
    pub const COLORS: [RGBColor; 8] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
    ];

    fn finite_bounds(it: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for v in it.filter(|v| v.is_finite()) {
            lo = lo.min(v);
            hi = hi.max(v);
        }
        (lo <= hi).then_some((lo, hi))
    }

    /// Where the legend of `entries` lines goes on a plot area about
    /// `height_px` high: the first corner that no point falls in, else the
    /// upper right above the data, with the headroom (to add to the top of
    /// the y range) that makes room for it there.
    fn legend_place(
        pts: &[(f64, f64)],
        (x0, x1): (f64, f64),
        (y0, y1): (f64, f64),
        entries: usize,
        height_px: f64,
    ) -> (SeriesLabelPosition, f64) {
        let h = ((entries as f64 * 20.0 + 24.0) / height_px).min(0.8);
        let (wx, wy) = (0.5 * (x1 - x0), h * (y1 - y0));
        let count = |right: bool, top: bool| {
            pts.iter()
                .filter(|p| {
                    let inx = if right {
                        p.0 >= x1 - wx
                    } else {
                        p.0 <= x0 + wx
                    };
                    let iny = if top { p.1 >= y1 - wy } else { p.1 <= y0 + wy };
                    inx && iny
                })
                .count()
        };
        let corners = [
            (count(true, false), SeriesLabelPosition::LowerRight),
            (count(false, false), SeriesLabelPosition::LowerLeft),
            (count(true, true), SeriesLabelPosition::UpperRight),
            (count(false, true), SeriesLabelPosition::UpperLeft),
        ];
        match corners.into_iter().find(|c| c.0 == 0) {
            Some((_, pos)) => (pos, 0.0),
            None => (SeriesLabelPosition::UpperRight, h / (1.0 - h) * (y1 - y0)),
        }
    }

    /// The area under the figure's title, and a chart builder on it with
    /// the second caption line and room for the tick labels (the right
    /// margin keeps the last x label whole).
    fn frame<'b>(
        root: &DrawingArea<BitMapBackend<'b>, Shift>,
        title: &str,
        note: &str,
        text: bool,
    ) -> Result<DrawingArea<BitMapBackend<'b>, Shift>, String> {
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        if text {
            root.titled(title, ("sans-serif", 22))
                .map_err(|e| e.to_string())
                .and_then(|a| {
                    if note.is_empty() {
                        Ok(a)
                    } else {
                        a.titled(note, ("sans-serif", 14))
                            .map_err(|e| e.to_string())
                    }
                })
        } else {
            Ok(root.clone())
        }
    }

    /// Curves of a mean with a band or, with [`Chart::measured_x`],
    /// markers with whiskers at the measured x; thin lines (or hollow
    /// markers) for the seeds of [`Series::seeds`].
    pub fn line_plot(path: &Path, c: &Chart, series: &[Series]) -> Result<(), PlotError> {
        let text = font_loaded();
        let means = || series.iter().flat_map(|s| s.points.iter());
        let seeds = || series.iter().flat_map(|s| s.seeds.iter().flatten());
        let xs = || means().map(|p| p.0).chain(seeds().map(|p| p.0));
        let ys = || {
            means()
                .flat_map(|p| [p.1, p.2, p.3])
                .chain(seeds().map(|p| p.1))
        };
        let (x0, x1) = finite_bounds(xs()).unwrap_or((0.0, 1.0));
        let (y0, y1) = finite_bounds(ys()).unwrap_or((0.0, 1.0));
        let pad = 0.05 * (y1 - y0).max(1.0);
        let (y0, y1) = (y0 - pad, y1 + pad);
        // Measured points sit inside the frame, not on it.
        let (x0, x1) = if c.measured_x {
            (x0 - 0.4, x1 + 0.4)
        } else {
            (x0, x1.max(x0 + 1e-9))
        };
        let data: Vec<(f64, f64)> = means()
            .flat_map(|p| [(p.0, p.1), (p.0, p.2), (p.0, p.3)])
            .chain(seeds().copied())
            .collect();
        let (legend_at, headroom) = legend_place(&data, (x0, x1), (y0, y1), series.len(), 420.0);
        let y1 = y1 + if text { headroom } else { 0.0 };
        let root = BitMapBackend::new(path, (900, 580)).into_drawing_area();
        let area = frame(&root, &c.title, &c.note, text).map_err(|e| err(path, e))?;
        let axes = Axes {
            x: (x0, x1),
            y: (y0, y1),
            x_label: &c.x_label,
            y_label: &c.y_label,
            caption: "",
            integer_x: c.measured_x,
            y_label_px: 70,
        };
        let mut chart = panel(&area, &axes, text).map_err(|e| err(path, e))?;
        let n = series.len();
        for (i, s) in series.iter().enumerate() {
            let col = COLORS[i % COLORS.len()];
            let pts: Vec<_> = s
                .points
                .iter()
                .filter(|p| p.1.is_finite())
                .copied()
                .collect();
            if c.measured_x {
                // Series side by side around each measured x, so that
                // their whiskers do not hide each other.
                let dx = 0.05 * (i as f64 - (n as f64 - 1.0) / 2.0);
                for seed in &s.seeds {
                    chart
                        .draw_series(
                            seed.iter().filter(|p| p.1.is_finite()).map(|p| {
                                Circle::new((p.0 + dx, p.1), 3, col.mix(0.7).stroke_width(1))
                            }),
                        )
                        .map_err(|e| err(path, e))?;
                }
                chart
                    .draw_series(pts.iter().filter(|p| p.2 < p.3).map(|p| {
                        let x = p.0 + dx;
                        let cap = 0.03;
                        PathElement::new(
                            vec![
                                (x - cap, p.2),
                                (x + cap, p.2),
                                (x, p.2),
                                (x, p.3),
                                (x - cap, p.3),
                                (x + cap, p.3),
                            ],
                            col.stroke_width(1),
                        )
                    }))
                    .map_err(|e| err(path, e))?;
                chart
                    .draw_series(DashedLineSeries::new(
                        pts.iter().map(|p| (p.0 + dx, p.1)),
                        5,
                        5,
                        col.mix(0.6).stroke_width(1),
                    ))
                    .map_err(|e| err(path, e))?;
                let marks = chart
                    .draw_series(
                        pts.iter()
                            .map(|p| Circle::new((p.0 + dx, p.1), 5, col.filled())),
                    )
                    .map_err(|e| err(path, e))?;
                if text {
                    marks
                        .label(s.name.clone())
                        .legend(move |(x, y)| Circle::new((x + 10, y), 5, col.filled()));
                }
                continue;
            }
            if pts.iter().any(|p| p.2 < p.3) {
                let mut poly: Vec<(f64, f64)> = pts.iter().map(|p| (p.0, p.3)).collect();
                poly.extend(pts.iter().rev().map(|p| (p.0, p.2)));
                chart
                    .draw_series(std::iter::once(Polygon::new(poly, col.mix(0.18).filled())))
                    .map_err(|e| err(path, e))?;
            }
            for seed in &s.seeds {
                chart
                    .draw_series(LineSeries::new(
                        seed.iter().filter(|p| p.1.is_finite()).copied(),
                        col.mix(0.45).stroke_width(1),
                    ))
                    .map_err(|e| err(path, e))?;
            }
            let line = chart
                .draw_series(LineSeries::new(
                    pts.iter().map(|p| (p.0, p.1)),
                    col.stroke_width(2),
                ))
                .map_err(|e| err(path, e))?;
            if text {
                line.label(s.name.clone()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], col.stroke_width(2))
                });
            }
        }
        if text {
            draw_legend(&mut chart, legend_at).map_err(|e| err(path, e))?;
        }
        root.present().map_err(|e| err(path, e))
    }

    /// Points in a plane with an arrow from each (Fig. 9/10); `legend`
    /// names the points and the arrows.
    pub fn quiver_plot(
        path: &Path,
        c: &Chart,
        points: &[(f64, f64)],
        arrows: &[(f64, f64)],
        legend: [&str; 2],
    ) -> Result<(), PlotError> {
        let text = font_loaded();
        let ends = points
            .iter()
            .zip(arrows)
            .flat_map(|(p, a)| [*p, (p.0 + a.0, p.1 + a.1)]);
        let (x0, x1) = finite_bounds(ends.clone().map(|p| p.0)).unwrap_or((0.0, 1.0));
        let (y0, y1) = finite_bounds(ends.map(|p| p.1)).unwrap_or((0.0, 1.0));
        let (px, py) = (0.05 * (x1 - x0).max(1e-6), 0.05 * (y1 - y0).max(1e-6));
        let (x0, x1, y0, y1) = (x0 - px, x1 + px, y0 - py, y1 + py);
        let (legend_at, headroom) = legend_place(points, (x0, x1), (y0, y1), 2, 560.0);
        let y1 = y1 + if text { headroom } else { 0.0 };
        let root = BitMapBackend::new(path, (760, 720)).into_drawing_area();
        let area = frame(&root, &c.title, &c.note, text).map_err(|e| err(path, e))?;
        let axes = Axes {
            x: (x0, x1),
            y: (y0, y1),
            x_label: &c.x_label,
            y_label: &c.y_label,
            caption: "",
            integer_x: false,
            y_label_px: 60,
        };
        let mut chart = panel(&area, &axes, text).map_err(|e| err(path, e))?;
        let (pc, ac) = (COLORS[1].mix(0.6), COLORS[0]);
        let dots = chart
            .draw_series(points.iter().map(|p| Circle::new(*p, 2, pc.filled())))
            .map_err(|e| err(path, e))?;
        if text {
            dots.label(legend[0])
                .legend(move |(x, y)| Circle::new((x + 10, y), 3, pc.filled()));
        }
        let arrows = chart
            .draw_series(points.iter().zip(arrows).map(|(p, a)| {
                let tip = (p.0 + a.0, p.1 + a.1);
                // Arrow head: two short strokes back from the tip at ±25°.
                let (dx, dy) = (a.0, a.1);
                let head = |ang: f64| {
                    let (s, co) = ang.sin_cos();
                    (
                        tip.0 - 0.3 * (dx * co - dy * s),
                        tip.1 - 0.3 * (dx * s + dy * co),
                    )
                };
                PathElement::new(
                    vec![*p, tip, head(0.44), tip, head(-0.44)],
                    ac.stroke_width(1),
                )
            }))
            .map_err(|e| err(path, e))?;
        if text {
            arrows.label(legend[1]).legend(move |(x, y)| {
                PathElement::new(
                    vec![
                        (x, y),
                        (x + 20, y),
                        (x + 15, y - 4),
                        (x + 20, y),
                        (x + 15, y + 4),
                    ],
                    ac.stroke_width(1),
                )
            });
            draw_legend(&mut chart, legend_at).map_err(|e| err(path, e))?;
        }
        root.present().map_err(|e| err(path, e))
    }

    type Panel<'a, 'b> =
        ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

    /// The axes of a panel: what [`panel`] builds.
    struct Axes<'s> {
        x: (f64, f64),
        y: (f64, f64),
        x_label: &'s str,
        y_label: &'s str,
        /// A caption above the panel (16 px), if not empty.
        caption: &'s str,
        /// Whole-number x ticks only, one per whole number.
        integer_x: bool,
        /// Width of the y tick labels' area (px).
        y_label_px: u32,
    }

    /// A chart on `area` with `a`'s ranges, labels and engineering-notation
    /// ticks, its grid drawn (no text when `text` is false). The right
    /// margin keeps the last x tick label whole.
    fn panel<'a, 'b>(
        area: &'a DrawingArea<BitMapBackend<'b>, Shift>,
        a: &Axes,
        text: bool,
    ) -> Result<Panel<'a, 'b>, String> {
        let mut b = ChartBuilder::on(area);
        b.margin(12).margin_right(36);
        if text {
            b.x_label_area_size(44).y_label_area_size(a.y_label_px);
            if !a.caption.is_empty() {
                b.caption(a.caption, ("sans-serif", 16));
            }
        } else {
            b.x_label_area_size(8).y_label_area_size(8);
        }
        let mut chart = b
            .build_cartesian_2d(a.x.0..a.x.1, a.y.0..a.y.1)
            .map_err(|e| e.to_string())?;
        let integer = a.integer_x;
        let xfmt = |v: &f64| tick(*v, integer);
        let yfmt = |v: &f64| eng(*v);
        let mut mesh = chart.configure_mesh();
        mesh.light_line_style(RGBColor(235, 235, 235));
        if integer {
            // One tick per whole number (plotters picks steps of 1) and no
            // grid lines between them.
            mesh.x_labels(((a.x.1 - a.x.0).floor() as usize + 1).clamp(2, 11))
                .x_max_light_lines(0);
        } else {
            mesh.x_labels(10);
        }
        if text {
            mesh.x_desc(a.x_label)
                .y_desc(a.y_label)
                .x_label_formatter(&xfmt)
                .y_label_formatter(&yfmt)
                .label_style(("sans-serif", 14));
        } else {
            mesh.disable_x_axis().disable_y_axis();
        }
        mesh.draw().map_err(|e| e.to_string())?;
        Ok(chart)
    }

    /// The axes of a [`flight_plot`] panel against the time since each
    /// episode's first state, `0..t_end` s.
    fn against_time<'s>(t_end: f64, y: (f64, f64), y_label: &'s str, caption: &'s str) -> Axes<'s> {
        Axes {
            x: (0.0, t_end),
            y,
            x_label: "time since the episode's first state (s)",
            y_label,
            caption,
            integer_x: false,
            y_label_px: 56,
        }
    }

    /// Draws the legend of the labelled series at `at`.
    fn draw_legend<'a, 'b: 'a>(
        chart: &mut Panel<'a, 'b>,
        at: SeriesLabelPosition,
    ) -> Result<(), String> {
        chart
            .configure_series_labels()
            .position(at)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(|e| e.to_string())
    }

    /// `metafly demo`'s picture: on the left the paths in the flight box
    /// (metres; dot = start, ring = end, cross = target; a legend entry
    /// per episode with its seed and return), on the right pitch and both
    /// motor commands against time.
    pub fn flight_plot(path: &Path, flights: &[Flight], box_m: [f64; 2]) -> Result<(), PlotError> {
        let text = font_loaded();
        let e = |e: String| err(path, e);
        let root = BitMapBackend::new(path, (1400, 760)).into_drawing_area();
        let area = frame(
            &root,
            "metafly demo: the flights as the companion saw them over MAVLink",
            "",
            text,
        )
        .map_err(e)?;
        let (left, right) = area.split_horizontally(720);
        let (top, bottom) = right.split_vertically(360);
        let color = |i: usize| COLORS[i % COLORS.len()];
        // Paths in the box.
        {
            let axes = Axes {
                x: (0.0, box_m[0]),
                y: (0.0, box_m[1]),
                x_label: "x north (m)",
                y_label: "altitude (m)",
                caption: "paths (dot = start, ring = end, cross = target)",
                integer_x: true,
                y_label_px: 56,
            };
            let mut chart = panel(&left, &axes, text).map_err(e)?;
            for (i, f) in flights.iter().enumerate() {
                let c = color(i);
                let pts: Vec<(f64, f64)> = f.samples.iter().map(|s| (s.x_m, s.alt_m)).collect();
                let line = chart
                    .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                    .map_err(|x| e(x.to_string()))?;
                if text {
                    line.label(f.label(i)).legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                    });
                }
                if let Some(&p) = pts.first() {
                    chart
                        .draw_series([Circle::new(p, 5, c.filled())])
                        .map_err(|x| e(x.to_string()))?;
                }
                if let Some(&p) = pts.last() {
                    chart
                        .draw_series([Circle::new(p, 7, c.stroke_width(2))])
                        .map_err(|x| e(x.to_string()))?;
                }
                if let Some(p) = f.target {
                    chart
                        .draw_series([Cross::new(p, 9, c.stroke_width(3))])
                        .map_err(|x| e(x.to_string()))?;
                }
            }
            if text && !flights.is_empty() {
                let pts: Vec<(f64, f64)> = flights
                    .iter()
                    .flat_map(|f| f.samples.iter().map(|s| (s.x_m, s.alt_m)))
                    .collect();
                // The box is the flight area: the legend may cover its
                // emptiest corner but never moves the box.
                let (at, _) =
                    legend_place(&pts, (0.0, box_m[0]), (0.0, box_m[1]), flights.len(), 640.0);
                draw_legend(&mut chart, at).map_err(e)?;
            }
        }
        let t_end = flights
            .iter()
            .filter_map(|f| f.samples.last().map(|s| s.t_s))
            .fold(1.0, f64::max);
        // Pitch against time.
        {
            let deg = |r: f64| r.to_degrees();
            let (p0, p1) = finite_bounds(
                flights
                    .iter()
                    .flat_map(|f| f.samples.iter().map(|s| deg(s.pitch_rad))),
            )
            .unwrap_or((-10.0, 10.0));
            let pad = 0.05 * (p1 - p0).max(1.0);
            let y = ((p0 - pad), (p1 + pad));
            let axes = against_time(t_end, y, "pitch (°, nose up +)", "pitch");
            let mut chart = panel(&top, &axes, text).map_err(e)?;
            for (i, f) in flights.iter().enumerate() {
                chart
                    .draw_series(LineSeries::new(
                        f.samples.iter().map(|s| (s.t_s, deg(s.pitch_rad))),
                        color(i).stroke_width(1),
                    ))
                    .map_err(|x| e(x.to_string()))?;
            }
        }
        // Motor commands against time: rear solid, front dashed.
        {
            let us = || {
                flights
                    .iter()
                    .flat_map(|f| f.samples.iter().filter_map(|s| s.thrust))
                    .flatten()
            };
            let (u0, u1) = finite_bounds(us()).unwrap_or((0.0, 1.0));
            let y = (u0.min(0.0) - 0.03, u1.max(1.0) + 0.03);
            let axes = against_time(
                t_end,
                y,
                "normalised thrust u",
                "motor commands sent (rear solid, front dashed)",
            );
            let mut chart = panel(&bottom, &axes, text).map_err(e)?;
            for (i, f) in flights.iter().enumerate() {
                let c = color(i);
                let motor = |m: usize| {
                    f.samples
                        .iter()
                        .filter_map(move |s| s.thrust.map(|u| (s.t_s, u[m])))
                };
                chart
                    .draw_series(LineSeries::new(motor(0), c.stroke_width(1)))
                    .map_err(|x| e(x.to_string()))?;
                chart
                    .draw_series(DashedLineSeries::new(
                        motor(1),
                        4,
                        3,
                        c.mix(0.8).stroke_width(1),
                    ))
                    .map_err(|x| e(x.to_string()))?;
            }
        }
        root.present().map_err(|x| err(path, x))
    }
}

#[cfg(feature = "plots")]
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_are_written_as_png() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.png");
        let s = Series {
            name: with_seeds("x", 5),
            points: (0..10)
                .map(|i| {
                    let y = (i * i) as f64;
                    (i as f64, y, y - 3.0, y + 3.0)
                })
                .collect(),
            seeds: vec![(0..10).map(|i| (i as f64, (i * i) as f64 + 1.0)).collect()],
        };
        let nan = Series {
            name: "nan".into(),
            points: vec![(0.0, f64::NAN, 0.0, 0.0)],
            seeds: Vec::new(),
        };
        let mut chart = Chart {
            title: "t".into(),
            note: "n".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            measured_x: false,
        };
        line_plot(&p, &chart, &[s.clone(), nan.clone()]).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        chart.measured_x = true;
        let m = dir.path().join("m.png");
        line_plot(&m, &chart, &[s, nan]).unwrap();
        assert_eq!(&std::fs::read(&m).unwrap()[..4], b"\x89PNG");
        let q = dir.path().join("q.png");
        quiver_plot(
            &q,
            &chart,
            &[(0.0, 0.0), (1.0, 1.0)],
            &[(0.1, 0.2), (-0.3, 0.1)],
            ["states", "actions"],
        )
        .unwrap();
        assert_eq!(&std::fs::read(&q).unwrap()[..4], b"\x89PNG");
        let f = dir.path().join("f.png");
        let flight = Flight {
            seed: Some(1000),
            ret: Some(8000.0),
            samples: (0..50)
                .map(|i| FlightSample {
                    t_s: i as f64 / 60.0,
                    x_m: 4.0 + 0.01 * i as f64,
                    alt_m: 4.0,
                    pitch_rad: 0.01 * i as f64,
                    thrust: (i > 10).then_some([0.5, 0.55]),
                })
                .collect(),
            target: Some((5.0, 5.0)),
        };
        flight_plot(&f, &[flight, Flight::default()], [8.0, 8.0]).unwrap();
        assert_eq!(&std::fs::read(&f).unwrap()[..4], b"\x89PNG");
    }
}

#[cfg(test)]
mod tick_tests {
    use super::*;

    #[test]
    fn ticks_are_in_engineering_notation() {
        assert_eq!(eng(2_000_000.0), "2M");
        assert_eq!(eng(500_000.0), "500k");
        assert_eq!(eng(1_500_000.0), "1.5M");
        assert_eq!(eng(200_000.0), "200k");
        assert_eq!(eng(8_000.0), "8k");
        assert_eq!(eng(2_500.0), "2.5k");
        assert_eq!(eng(250.0), "250");
        assert_eq!(eng(0.0), "0");
        assert_eq!(eng(-0.0), "0");
        assert_eq!(eng(-2_000.0), "-2k");
        assert_eq!(eng(0.1 + 0.2), "0.3");
        assert_eq!(eng(12.5), "12.5");
        assert_eq!(eng(3e9), "3G");
    }

    #[test]
    fn an_integer_axis_has_whole_ticks_only() {
        assert_eq!(tick(3.0, true), "3");
        assert_eq!(tick(2.9999999999, true), "3");
        assert_eq!(tick(2.5, true), "");
        assert_eq!(tick(0.2, true), "");
        assert_eq!(tick(2.5, false), "2.5");
        assert_eq!(tick(1_000_000.0, true), "1M");
    }

    #[test]
    fn labels_carry_their_seed_count() {
        assert_eq!(with_seeds("PPO", 5), "PPO (5 seeds)");
        assert_eq!(with_seeds("N = 5", 1), "N = 5 (1 seed)");
        let f = Flight {
            seed: Some(1001),
            ret: Some(8123.46),
            ..Flight::default()
        };
        assert_eq!(f.label(1), "episode 2: seed 1001, return 8123.5");
        assert_eq!(Flight::default().label(0), "episode 1");
    }
}

/// The figure functions of a build without the `plots` feature: each
/// refuses with an error that says so (no file is written).
#[cfg(not(feature = "plots"))]
mod without_plots {
    use super::{Chart, Flight, PlotError, Series};
    use std::path::Path;

    fn refused(path: &Path) -> PlotError {
        PlotError {
            path: path.display().to_string(),
            message: "this metafly was built without plotting (cargo feature `plots`)".into(),
        }
    }

    /// No font is ever loaded without plotting.
    pub fn font_loaded() -> bool {
        false
    }

    /// Refused: this build has no plotting.
    pub fn line_plot(path: &Path, _c: &Chart, _series: &[Series]) -> Result<(), PlotError> {
        Err(refused(path))
    }

    /// Refused: this build has no plotting.
    pub fn quiver_plot(
        path: &Path,
        _c: &Chart,
        _points: &[(f64, f64)],
        _arrows: &[(f64, f64)],
        _legend: [&str; 2],
    ) -> Result<(), PlotError> {
        Err(refused(path))
    }

    /// Refused: this build has no plotting.
    pub fn flight_plot(
        path: &Path,
        _flights: &[Flight],
        _box_m: [f64; 2],
    ) -> Result<(), PlotError> {
        Err(refused(path))
    }
}
#[cfg(not(feature = "plots"))]
pub use without_plots::{flight_plot, font_loaded, line_plot, quiver_plot};
