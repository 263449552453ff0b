//! Plots as PNG, drawn with plotters: every panel has a title, axes with ticks and units and
//! a legend. The font (DejaVu Sans, `fonts/`, with its licence) is compiled into the binary,
//! so a plot needs nothing installed on the machine that draws it.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};

pub const GROUND_TRUTH: RGBColor = RGBColor(20, 20, 20);
pub const ESTIMATE: RGBColor = RGBColor(40, 90, 200);
pub const HIGHLIGHT: RGBColor = RGBColor(210, 40, 40);

static FONT: &[u8] = include_bytes!("fonts/DejaVuSans.ttf");

#[derive(Debug, thiserror::Error)]
#[error("{path}: cannot draw the plot: {message}")]
pub struct PlotError {
    path: String,
    message: String,
}

/// One line of a panel: (x, y) points; a NaN y leaves a gap, and a lone point is a dot.
pub struct Line<'a> {
    pub label: &'a str,
    pub points: &'a [(f64, f64)],
    pub colour: RGBColor,
}

/// One panel: its lines on axes labelled with their units.
pub struct Panel<'a> {
    pub title: String,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub lines: Vec<Line<'a>>,
    /// The y range; `None` fits the data.
    pub y_range: Option<(f64, f64)>,
    /// Metres on both axes at the same scale (a path seen from above).
    pub equal_aspect: bool,
}

/// The panels in a grid of `columns`, each `panel` pixels, under one title.
pub fn panels(
    path: &Path,
    title: &str,
    columns: usize,
    panel: (u32, u32),
    panels: &[Panel],
) -> Result<(), PlotError> {
    let err = |e: &dyn std::fmt::Display| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    ensure_font();
    let columns = columns.max(1);
    let rows = panels.len().div_ceil(columns).max(1);
    let size = (panel.0 * columns as u32, panel.1 * rows as u32 + 40);
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let root = root
        .titled(title, ("sans-serif", 24))
        .map_err(|e| err(&e))?;
    for (area, p) in root.split_evenly((rows, columns)).iter().zip(panels) {
        draw_panel(area, p).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;
type DrawResult =
    Result<(), DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>>;

fn draw_panel(area: &Area, p: &Panel) -> DrawResult {
    let (mut xr, mut yr) = data_ranges(&p.lines);
    if let Some(r) = p.y_range {
        yr = r;
    }
    if p.equal_aspect {
        let (w, h) = area.dim_in_pixel();
        (xr, yr) = equal_aspect(
            xr,
            yr,
            (w.saturating_sub(80)) as f64,
            (h.saturating_sub(70)) as f64,
        );
    }
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, ("sans-serif", 17))
        .margin(8)
        .x_label_area_size(38)
        .y_label_area_size(62)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)?;
    chart
        .configure_mesh()
        .x_desc(p.x_label)
        .y_desc(p.y_label)
        .label_style(("sans-serif", 12))
        .axis_desc_style(("sans-serif", 14))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()?;
    for line in &p.lines {
        let colour = line.colour;
        for run in finite_runs(line.points) {
            if let [p] = run[..] {
                chart.draw_series(std::iter::once(Circle::new(p, 5, colour.filled())))?;
            } else {
                chart.draw_series(LineSeries::new(run, colour.stroke_width(2)))?;
            }
        }
        // An empty series carries the legend entry once, whatever the gaps.
        chart
            .draw_series(LineSeries::new(std::iter::empty::<(f64, f64)>(), colour))?
            .label(line.label)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(3)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .label_font(("sans-serif", 13))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
}

/// A bar histogram of `values` in `bins` bins over [0, max]; values above max fall in the
/// last bin.
pub fn histogram(
    path: &Path,
    title: &str,
    x_label: &str,
    values: &[f64],
    max: f64,
    bins: usize,
) -> Result<(), PlotError> {
    let err = |e: &dyn std::fmt::Display| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    ensure_font();
    let counts = bin_counts(values, max, bins);
    let top = counts.iter().copied().max().unwrap_or(0).max(1) as f64;
    let width = max / bins.max(1) as f64;
    let root = BitMapBackend::new(path, (640, 400)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..max, 0.0..top * 1.1)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc("queries")
        .label_style(("sans-serif", 12))
        .axis_desc_style(("sans-serif", 14))
        .draw()
        .map_err(|e| err(&e))?;
    chart
        .draw_series(counts.iter().enumerate().map(|(b, &c)| {
            let x0 = b as f64 * width;
            Rectangle::new(
                [(x0 + 0.05 * width, 0.0), (x0 + 0.95 * width, c as f64)],
                ESTIMATE.filled(),
            )
        }))
        .map_err(|e| err(&e))?
        .label(format!("{} queries, {bins} bins", values.len()))
        .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], ESTIMATE.filled()));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))
}

/// How many of `values` fall in each of `bins` equal bins over [0, max].
pub fn bin_counts(values: &[f64], max: f64, bins: usize) -> Vec<usize> {
    let bins = bins.max(1);
    let mut counts = vec![0usize; bins];
    for &v in values.iter().filter(|v| v.is_finite()) {
        let b = ((v.max(0.0) / max * bins as f64) as usize).min(bins - 1);
        counts[b] += 1;
    }
    counts
}

/// The x and y ranges of the lines' finite points, padded by 5%; a flat or empty range
/// becomes one unit wide so that the axes can be drawn.
pub fn data_ranges(lines: &[Line]) -> ((f64, f64), (f64, f64)) {
    let mut x = (f64::INFINITY, f64::NEG_INFINITY);
    let mut y = x;
    for &(px, py) in lines.iter().flat_map(|l| l.points) {
        if px.is_finite() && py.is_finite() {
            x = (x.0.min(px), x.1.max(px));
            y = (y.0.min(py), y.1.max(py));
        }
    }
    (padded(x), padded(y))
}

fn padded((lo, hi): (f64, f64)) -> (f64, f64) {
    if !(lo.is_finite() && hi.is_finite()) {
        return (-0.5, 0.5);
    }
    if hi - lo < 1e-9 {
        return (lo - 0.5, hi + 0.5);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}

/// Widens one of the ranges so that a metre is as many pixels along x as along y.
fn equal_aspect(x: (f64, f64), y: (f64, f64), w: f64, h: f64) -> ((f64, f64), (f64, f64)) {
    let (sx, sy) = (x.1 - x.0, y.1 - y.0);
    let (w, h) = (w.max(1.0), h.max(1.0));
    let widen = |r: (f64, f64), span: f64| {
        let c = 0.5 * (r.0 + r.1);
        (c - 0.5 * span, c + 0.5 * span)
    };
    if sx / w > sy / h {
        (x, widen(y, sx / w * h))
    } else {
        (widen(x, sy / h * w), y)
    }
}

/// A y range for `series` that spans their data but never less than `min_span`: a panel
/// fitted to its own data makes a few centimetres look like a divergence, so a plot of
/// metres is never narrower than, say, half a metre, and the ticks say how large an
/// offset is.
pub fn readable_range(series: &[&[(f64, f64)]], min_span: f64) -> (f64, f64) {
    let (lo, hi) = series
        .iter()
        .flat_map(|s| s.iter())
        .filter(|p| p.1.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |r, p| {
            (r.0.min(p.1), r.1.max(p.1))
        });
    if hi < lo {
        return (-0.5 * min_span, 0.5 * min_span);
    }
    let span = (hi - lo).max(min_span) * 1.1;
    let c = 0.5 * (lo + hi);
    (c - 0.5 * span, c + 0.5 * span)
}

/// The stretches of `points` between NaNs.
fn finite_runs(points: &[(f64, f64)]) -> impl Iterator<Item = Vec<(f64, f64)>> + '_ {
    points
        .split(|p| !(p.0.is_finite() && p.1.is_finite()))
        .filter(|run| !run.is_empty())
        .map(|run| run.to_vec())
}

fn ensure_font() {
    static REGISTERED: OnceLock<()> = OnceLock::new();
    REGISTERED.get_or_init(|| {
        // The bytes are compiled in and are a valid TrueType font: registering cannot fail
        // at run time, and a failure would show as missing text, not as a crash.
        let _ = register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scratch::ScratchDir;

    #[test]
    fn values_fall_in_their_bins_and_overflow_in_the_last() {
        assert_eq!(
            bin_counts(&[0.0, 0.1, 0.26, 0.99, 5.0, f64::NAN], 1.0, 4),
            [2, 1, 0, 2]
        );
    }

    #[test]
    fn a_small_offset_stays_small_on_a_readable_range() {
        let truth = [(0.0, 5.0), (1.0, 5.01)];
        let est = [(0.0, 5.05), (1.0, f64::NAN)];
        let r = readable_range(&[&truth, &est], 0.5);
        assert!(((r.1 - r.0) - 0.55).abs() < 1e-9, "{r:?}");
        assert!((0.5 * (r.0 + r.1) - 5.025).abs() < 1e-9, "{r:?}");
        // Data wider than the floor keep their own span (padded by 10%).
        let wide = [(0.0, 0.0), (1.0, 10.0)];
        let r = readable_range(&[&wide], 0.5);
        assert!(((r.1 - r.0) - 11.0).abs() < 1e-9, "{r:?}");
        assert_eq!(readable_range(&[], 2.0), (-1.0, 1.0));
    }

    #[test]
    fn equal_aspect_keeps_a_metre_the_same_on_both_axes() {
        let (x, y) = equal_aspect((0.0, 10.0), (0.0, 1.0), 400.0, 200.0);
        assert!(((x.1 - x.0) / 400.0 - (y.1 - y.0) / 200.0).abs() < 1e-12);
        assert_eq!(x, (0.0, 10.0));
    }

    #[test]
    fn a_plot_is_written_with_text_and_both_lines() {
        let dir = ScratchDir::new("plot").unwrap();
        let path = dir.join("p.png");
        let gt = [(0.0, 0.0), (1.0, 1.0), (2.0, 4.0)];
        let est = [(0.0, 0.1), (1.0, f64::NAN), (2.0, 3.9)];
        panels(
            &path,
            "test",
            1,
            (400, 300),
            &[Panel {
                title: "y".into(),
                x_label: "time [s]",
                y_label: "y [m]",
                lines: vec![
                    Line {
                        label: "truth",
                        points: &gt,
                        colour: GROUND_TRUTH,
                    },
                    Line {
                        label: "estimate",
                        points: &est,
                        colour: ESTIMATE,
                    },
                ],
                y_range: None,
                equal_aspect: false,
            }],
        )
        .unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (400, 340));
        let count = |c: RGBColor| img.pixels().filter(|p| p.0 == [c.0, c.1, c.2]).count();
        assert!(count(ESTIMATE) > 50, "the estimate is not drawn");
        // Text is antialiased grey-to-black: the title, ticks and labels leave many dark
        // pixels that are not the truth's line colour.
        let dark = img
            .pixels()
            .filter(|p| p.0.iter().all(|&v| v < 120) && p.0 != [20, 20, 20])
            .count();
        assert!(dark > 200, "no text drawn ({dark} dark pixels)");
        std::fs::remove_dir_all(&dir).ok();
    }
}
