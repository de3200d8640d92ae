//! PNG figures with plotters' bitmap backend.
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
//! (`--no-default-features`, the flight binary alone) keeps [`Series`] and
//! [`PlotError`] and refuses every figure with an error saying so.

#[cfg(feature = "plots")]
use std::path::Path;
#[cfg(feature = "plots")]
use std::sync::OnceLock;

#[cfg(feature = "plots")]
use plotters::prelude::*;
#[cfg(feature = "plots")]
use plotters::style::register_font;

/// Where the font is looked for, in order (after `$METAFLY_FONT`).
pub const FONT_PATHS: [&str; 2] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Why a figure could not be drawn.
#[derive(Debug, thiserror::Error)]
#[error("drawing {path}: {message}")]
pub struct PlotError {
    /// The figure file.
    pub path: String,
    /// The backend's message.
    pub message: String,
}

#[cfg(feature = "plots")]
fn err(path: &Path, e: impl std::fmt::Display) -> PlotError {
    PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

#[cfg(feature = "plots")]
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

/// One curve: points `(x, mean, lo, hi)` (a band when `lo < hi`).
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend label.
    pub name: String,
    /// Points in x order.
    pub points: Vec<(f64, f64, f64, f64)>,
}

#[cfg(feature = "plots")]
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

#[cfg(feature = "plots")]
fn finite_bounds(it: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for v in it.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    (lo <= hi).then_some((lo, hi))
}

#[cfg(feature = "plots")]
/// Mean curves with shaded bands (e.g. 95 % confidence intervals).
pub fn line_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<(), PlotError> {
    let text = font_loaded();
    let all = || series.iter().flat_map(|s| s.points.iter());
    let (x0, x1) = finite_bounds(all().map(|p| p.0)).unwrap_or((0.0, 1.0));
    let (y0, y1) = finite_bounds(all().flat_map(|p| [p.1, p.2, p.3])).unwrap_or((0.0, 1.0));
    let pad = 0.05 * (y1 - y0).max(1.0);
    let (x1, y0, y1) = (x1.max(x0 + 1e-9), y0 - pad, y1 + pad);
    let root = BitMapBackend::new(path, (900, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(path, e))?;
    let mut b = ChartBuilder::on(&root);
    b.margin(12);
    if text {
        b.caption(title, ("sans-serif", 22))
            .x_label_area_size(44)
            .y_label_area_size(70);
    } else {
        b.x_label_area_size(8).y_label_area_size(8);
    }
    let mut chart = b
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(path, e))?;
    {
        let mut mesh = chart.configure_mesh();
        mesh.light_line_style(RGBColor(235, 235, 235));
        if text {
            mesh.x_desc(x_label)
                .y_desc(y_label)
                .label_style(("sans-serif", 14));
        } else {
            mesh.disable_x_axis().disable_y_axis();
        }
        mesh.draw().map_err(|e| err(path, e))?;
    }
    for (i, s) in series.iter().enumerate() {
        let c = COLORS[i % COLORS.len()];
        let pts: Vec<_> = s
            .points
            .iter()
            .filter(|p| p.1.is_finite())
            .copied()
            .collect();
        if pts.iter().any(|p| p.2 < p.3) {
            let mut poly: Vec<(f64, f64)> = pts.iter().map(|p| (p.0, p.3)).collect();
            poly.extend(pts.iter().rev().map(|p| (p.0, p.2)));
            chart
                .draw_series(std::iter::once(Polygon::new(poly, c.mix(0.18).filled())))
                .map_err(|e| err(path, e))?;
        }
        let line = chart
            .draw_series(LineSeries::new(
                pts.iter().map(|p| (p.0, p.1)),
                c.stroke_width(2),
            ))
            .map_err(|e| err(path, e))?;
        if text {
            line.label(s.name.clone()).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
            });
        }
    }
    if text {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(|e| err(path, e))?;
    }
    root.present().map_err(|e| err(path, e))
}

#[cfg(feature = "plots")]
/// Points in a plane with an arrow from each (Fig. 9/10).
pub fn quiver_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    points: &[(f64, f64)],
    arrows: &[(f64, f64)],
) -> Result<(), PlotError> {
    let text = font_loaded();
    let ends = points
        .iter()
        .zip(arrows)
        .flat_map(|(p, a)| [*p, (p.0 + a.0, p.1 + a.1)]);
    let (x0, x1) = finite_bounds(ends.clone().map(|p| p.0)).unwrap_or((0.0, 1.0));
    let (y0, y1) = finite_bounds(ends.map(|p| p.1)).unwrap_or((0.0, 1.0));
    let (px, py) = (0.05 * (x1 - x0).max(1e-6), 0.05 * (y1 - y0).max(1e-6));
    let root = BitMapBackend::new(path, (760, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(path, e))?;
    let mut b = ChartBuilder::on(&root);
    b.margin(12);
    if text {
        b.caption(title, ("sans-serif", 22))
            .x_label_area_size(44)
            .y_label_area_size(60);
    } else {
        b.x_label_area_size(8).y_label_area_size(8);
    }
    let mut chart = b
        .build_cartesian_2d((x0 - px)..(x1 + px), (y0 - py)..(y1 + py))
        .map_err(|e| err(path, e))?;
    {
        let mut mesh = chart.configure_mesh();
        mesh.light_line_style(RGBColor(235, 235, 235));
        if text {
            mesh.x_desc(x_label)
                .y_desc(y_label)
                .label_style(("sans-serif", 14));
        } else {
            mesh.disable_x_axis().disable_y_axis();
        }
        mesh.draw().map_err(|e| err(path, e))?;
    }
    let c = COLORS[0];
    chart
        .draw_series(
            points
                .iter()
                .map(|p| Circle::new(*p, 2, COLORS[1].mix(0.6).filled())),
        )
        .map_err(|e| err(path, e))?;
    chart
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
                c.stroke_width(1),
            )
        }))
        .map_err(|e| err(path, e))?;
    root.present().map_err(|e| err(path, e))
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
            name: "x".into(),
            points: (0..10)
                .map(|i| {
                    (
                        i as f64,
                        (i * i) as f64,
                        (i * i) as f64 - 3.0,
                        (i * i) as f64 + 3.0,
                    )
                })
                .collect(),
        };
        line_plot(
            &p,
            "t",
            "x",
            "y",
            &[
                s.clone(),
                Series {
                    name: "nan".into(),
                    points: vec![(0.0, f64::NAN, 0.0, 0.0)],
                },
            ],
        )
        .unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        let q = dir.path().join("q.png");
        quiver_plot(
            &q,
            "t",
            "a",
            "b",
            &[(0.0, 0.0), (1.0, 1.0)],
            &[(0.1, 0.2), (-0.3, 0.1)],
        )
        .unwrap();
        assert_eq!(&std::fs::read(&q).unwrap()[..4], b"\x89PNG");
    }
}

/// The figure functions of a build without the `plots` feature: each
/// refuses with an error that says so (no file is written).
#[cfg(not(feature = "plots"))]
mod without_plots {
    use super::{PlotError, Series};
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
    pub fn line_plot(
        path: &Path,
        _title: &str,
        _x_label: &str,
        _y_label: &str,
        _series: &[Series],
    ) -> Result<(), PlotError> {
        Err(refused(path))
    }

    /// Refused: this build has no plotting.
    pub fn quiver_plot(
        path: &Path,
        _title: &str,
        _x_label: &str,
        _y_label: &str,
        _points: &[(f64, f64)],
        _arrows: &[(f64, f64)],
    ) -> Result<(), PlotError> {
        Err(refused(path))
    }
}
#[cfg(not(feature = "plots"))]
pub use without_plots::{font_loaded, line_plot, quiver_plot};
