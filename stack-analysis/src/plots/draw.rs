//! What every figure shares: sizes, fonts and colours, the errors, lines and panels, rendering to an SVG file,
//! legends, axis ranges and tick labels, and the min/max-preserving decimation of long series.

use std::io;
use std::ops::Range;
use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::element::ComposedElement;
use plotters::prelude::*;

/// The most points drawn for one line of a time plot.
pub(super) const MAX_POINTS_PER_LINE: usize = 4000;

/// The most points drawn for one smooth line (the prescribed band, a 3-D path).
pub(super) const MAX_POINTS_PER_SMOOTH_LINE: usize = 1200;

/// Font family of every text; the SVG viewer picks the actual face.
pub(super) const FONT: &str = "sans-serif";

pub(super) const FIGURE_CAPTION_SIZE: u32 = 24;

pub(super) const PANEL_CAPTION_SIZE: u32 = 17;

pub(super) const AXIS_DESCRIPTION_SIZE: u32 = 15;

pub(super) const TICK_LABEL_SIZE: u32 = 13;

pub(super) const LEGEND_SIZE: u32 = 14;

/// Width of a figure with one column of panels, and with two (px).
pub(super) const ONE_COLUMN_WIDTH: u32 = 1100;

pub(super) const TWO_COLUMN_WIDTH: u32 = 1700;

/// Height of one row of panels and of the figure caption (px).
pub(super) const PANEL_ROW_HEIGHT: u32 = 320;

pub(super) const CAPTION_HEIGHT: u32 = 50;

/// Colours of successive series (the usual ten-colour qualitative palette).
pub(super) const SERIES_COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// Colour of the true value and of the reference.
pub(super) const TRUTH_COLOR: RGBColor = RGBColor(40, 40, 40);

/// Colour of the prescribed band.
pub(super) const BAND_COLOR: RGBColor = RGBColor(160, 0, 0);

pub(super) const GRID_BOLD_COLOR: RGBColor = RGBColor(200, 200, 200);

pub(super) const GRID_LIGHT_COLOR: RGBColor = RGBColor(238, 238, 238);

/// The most labelled ticks on a time axis and on a value axis, and the light grid lines between two ticks.
pub(super) const X_TICKS: usize = 10;

pub(super) const Y_TICKS: usize = 6;

pub(super) const LIGHT_LINES_PER_TICK: usize = 4;

/// Why a figure could not be produced.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("cannot create the figure directory `{path}`: {source}")]
    CreateDirectory {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("cannot write the figure `{path}`: {source}")]
    WriteFigure {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("cannot draw the figure `{path}`: {reason}")]
    DrawFigure { path: PathBuf, reason: String },
    #[error("run `{label}` has no records to plot")]
    EmptyRun { label: String },
    #[error("no runs to compare")]
    NoRuns,
    #[error("no observer convergence case to plot")]
    NoConvergenceCases,
    #[error("no latency histogram with samples to plot in `{path}`")]
    NoLatencySamples { path: PathBuf },
}

/// The style of one line.
#[derive(Debug, Clone, Copy)]
pub(super) struct LineStyle {
    pub(super) color: RGBColor,
    pub(super) width: u32,
    pub(super) dashed: bool,
    pub(super) max_points: usize,
}

impl LineStyle {
    pub(super) fn solid(color: RGBColor, width: u32) -> Self {
        Self { color, width, dashed: false, max_points: MAX_POINTS_PER_LINE }
    }

    /// A dashed line for smooth curves, which need fewer points.
    pub(super) fn dashed(color: RGBColor, width: u32) -> Self {
        Self { color, width, dashed: true, max_points: MAX_POINTS_PER_SMOOTH_LINE }
    }

    pub(super) fn shape(&self) -> ShapeStyle {
        self.color.stroke_width(self.width)
    }
}

/// One line of a 2-D chart: (x, y) samples in order, NaN where unknown.
#[derive(Debug, Clone)]
pub(super) struct Line {
    /// The legend entry; `None` draws the line without one (the second edge of a band).
    pub(super) label: Option<String>,
    pub(super) points: Vec<(f64, f64)>,
    pub(super) style: LineStyle,
}

impl Line {
    pub(super) fn new(label: impl Into<String>, points: Vec<(f64, f64)>, style: LineStyle) -> Self {
        Self { label: Some(label.into()), points, style }
    }

    pub(super) fn unlabelled(points: Vec<(f64, f64)>, style: LineStyle) -> Self {
        Self { label: None, points, style }
    }
}

/// A line cut to an x window, split at its gaps and decimated, ready to draw.
pub(super) struct PreparedLine<'a> {
    pub(super) line: &'a Line,
    pub(super) segments: Vec<Vec<(f64, f64)>>,
}

impl<'a> PreparedLine<'a> {
    pub(super) fn new(line: &'a Line, x_window: &Range<f64>) -> Self {
        let in_window: Vec<(f64, f64)> =
            line.points.iter().copied().filter(|&(x, _)| x >= x_window.start && x <= x_window.end).collect();
        let segments = finite_segments(&in_window);
        let total_points: usize = segments.iter().map(Vec::len).sum();
        let segments = segments
            .into_iter()
            .map(|segment| {
                let budget = (line.style.max_points * segment.len()).div_ceil(total_points.max(1)).max(4);
                decimate_min_max(&segment, budget)
            })
            .collect();
        Self { line, segments }
    }

    pub(super) fn y_values(&self) -> impl Iterator<Item = f64> + '_ {
        self.segments.iter().flatten().map(|&(_, y)| y)
    }
}

/// One chart of a figure of time plots.
#[derive(Debug, Clone)]
pub(super) struct Panel {
    pub(super) title: String,
    pub(super) y_label: String,
    pub(super) lines: Vec<Line>,
    /// The x range shown; `None` shows all the data.
    pub(super) x_window: Option<Range<f64>>,
}

impl Panel {
    pub(super) fn new(title: impl Into<String>, y_label: impl Into<String>, lines: Vec<Line>) -> Self {
        Self { title: title.into(), y_label: y_label.into(), lines, x_window: None }
    }

    pub(super) fn with_x_window(mut self, x_window: Range<f64>) -> Self {
        self.x_window = Some(x_window);
        self
    }
}

/// A failure inside plotters, kept as text because its error type is generic over the backend.
pub(super) struct DrawFailure(pub(super) String);

impl<E: std::error::Error + Send + Sync> From<DrawingAreaErrorKind<E>> for DrawFailure {
    fn from(error: DrawingAreaErrorKind<E>) -> Self {
        Self(error.to_string())
    }
}

pub(super) type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

pub(super) fn create_directory(dir: &Path) -> Result<(), PlotError> {
    std::fs::create_dir_all(dir).map_err(|source| PlotError::CreateDirectory { path: dir.to_path_buf(), source })
}

/// Draws a figure of `size` pixels with `draw` into memory, then writes it to `path`.
pub(super) fn render_svg(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&Area) -> Result<(), DrawFailure>,
) -> Result<(), PlotError> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        let drawn = root
            .fill(&WHITE)
            .map_err(DrawFailure::from)
            .and_then(|()| draw(&root))
            .and_then(|()| root.present().map_err(DrawFailure::from));
        drawn.map_err(|failure| PlotError::DrawFigure { path: path.to_path_buf(), reason: failure.0 })?;
    }
    std::fs::write(path, svg).map_err(|source| PlotError::WriteFigure { path: path.to_path_buf(), source })
}

/// Writes a figure of time plots laid out in `columns` columns, row by row.
pub(super) fn write_panel_figure(
    path: &Path,
    caption: &str,
    x_label: &str,
    panels: &[Panel],
    columns: usize,
) -> Result<(), PlotError> {
    let columns = columns.max(1);
    let rows = panels.len().div_ceil(columns).max(1);
    let width = if columns == 1 { ONE_COLUMN_WIDTH } else { TWO_COLUMN_WIDTH };
    let height = CAPTION_HEIGHT + PANEL_ROW_HEIGHT * rows as u32;
    render_svg(path, (width, height), |root| {
        let body = root.titled(caption, (FONT, FIGURE_CAPTION_SIZE))?;
        let areas = body.split_evenly((rows, columns));
        for (area, panel) in areas.iter().zip(panels) {
            draw_panel(area, panel, x_label)?;
        }
        Ok(())
    })
}

pub(super) fn draw_panel(area: &Area, panel: &Panel, x_label: &str) -> Result<(), DrawFailure> {
    let x_range = panel.x_window.clone().unwrap_or_else(|| x_extent(&panel.lines));
    let prepared: Vec<PreparedLine> = panel.lines.iter().map(|line| PreparedLine::new(line, &x_range)).collect();
    let y_range = linear_extent(prepared.iter().flat_map(PreparedLine::y_values));
    let x_format = TickFormat::for_range(&x_range, X_TICKS);
    let y_format = TickFormat::for_range(&y_range, Y_TICKS);
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, (FONT, PANEL_CAPTION_SIZE))
        .margin(10)
        .x_label_area_size(45)
        .y_label_area_size(85)
        .build_cartesian_2d(x_range, y_range)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(panel.y_label.as_str())
        .label_style((FONT, TICK_LABEL_SIZE))
        .axis_desc_style((FONT, AXIS_DESCRIPTION_SIZE))
        .x_labels(X_TICKS)
        .y_labels(Y_TICKS)
        .x_label_formatter(&|value| x_format.format(*value))
        .y_label_formatter(&|value| y_format.format(*value))
        .max_light_lines(LIGHT_LINES_PER_TICK)
        .bold_line_style(GRID_BOLD_COLOR)
        .light_line_style(GRID_LIGHT_COLOR)
        .draw()?;
    let any_labelled = draw_prepared_lines(&mut chart, &prepared)?;
    if any_labelled {
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    }
    Ok(())
}

/// Draws the segments of each line; the first segment carries the legend entry. Returns whether any entry was
/// made.
pub(super) fn draw_prepared_lines<'a, CT>(
    chart: &mut ChartContext<'a, SVGBackend<'a>, CT>,
    prepared: &[PreparedLine],
) -> Result<bool, DrawFailure>
where
    CT: CoordTranslate<From = (f64, f64)>,
{
    let mut any_labelled = false;
    for prepared_line in prepared {
        let style = prepared_line.line.style;
        let shape = style.shape();
        for (segment_idx, segment) in prepared_line.segments.iter().enumerate() {
            let annotation = if style.dashed {
                chart.draw_series(DashedLineSeries::new(segment.iter().copied(), 8, 5, shape))?
            } else {
                chart.draw_series(LineSeries::new(segment.iter().copied(), shape))?
            };
            if let (0, Some(label)) = (segment_idx, &prepared_line.line.label) {
                annotation.label(legend_text(label)).legend(move |anchor| legend_mark(anchor, style));
                any_labelled = true;
            }
        }
    }
    Ok(any_labelled)
}

/// A legend's short line, in pixels relative to its anchor.
pub(super) type LegendMark<DB> = ComposedElement<(i32, i32), DB, PathElement<(i32, i32)>, PathElement<(i32, i32)>>;

/// The short line shown in a legend: two pieces with a gap for a dashed line, joined for a solid one.
pub(super) fn legend_mark<DB: DrawingBackend>(anchor: (i32, i32), style: LineStyle) -> LegendMark<DB> {
    let shape = style.shape();
    let gap = if style.dashed { 5 } else { 0 };
    EmptyElement::at(anchor)
        + PathElement::new(vec![(0, 0), (9, 0)], shape)
        + PathElement::new(vec![(9 + gap, 0), (22, 0)], shape)
}

/// A legend entry padded with trailing spaces, which SVG does not render. Plotters sizes the legend box from
/// a fixed estimate of 0.455 em per byte, which falls short for capitals and digits in common sans-serif faces
/// and lets long labels run out of the box; each space widens the box by one such estimate.
pub(super) fn legend_text(label: &str) -> String {
    const ESTIMATED_EM_PER_BYTE: f64 = 0.455;
    let likely_em: f64 = label
        .chars()
        .map(|character| match character {
            'A'..='Z' | 'm' | 'w' => 0.78,
            ' ' | '.' | ',' | ':' | ';' | 'i' | 'l' | 'j' | '|' | '(' | ')' => 0.32,
            '0'..='9' | 'a'..='z' => 0.62,
            _ => 0.7,
        })
        .sum();
    let shortfall_em = likely_em - ESTIMATED_EM_PER_BYTE * label.len() as f64;
    let padding = (shortfall_em / ESTIMATED_EM_PER_BYTE).ceil().max(0.0) as usize + 1;
    format!("{label}{}", " ".repeat(padding))
}

pub(super) fn draw_legend<'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, SVGBackend<'a>, CT>,
    position: SeriesLabelPosition,
) -> Result<(), DrawFailure> {
    chart
        .configure_series_labels()
        .position(position)
        .label_font((FONT, LEGEND_SIZE))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(120, 120, 120))
        .draw()?;
    Ok(())
}

/// The x range covered by the finite points of `lines`.
pub(super) fn x_extent(lines: &[Line]) -> Range<f64> {
    padded_range(lines.iter().flat_map(|line| line.points.iter()).filter(|(_, y)| y.is_finite()).map(|&(x, _)| x), 0.0)
}

/// The range of `values` with 6 % of margin on each side.
pub(super) fn linear_extent(values: impl Iterator<Item = f64>) -> Range<f64> {
    padded_range(values, 0.06)
}

/// The finite range of `values` widened by `margin` of its span on each side; never empty.
pub(super) fn padded_range(values: impl Iterator<Item = f64>, margin: f64) -> Range<f64> {
    let (low, high) = values
        .filter(|value| value.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(low, high), value| (low.min(value), high.max(value)));
    if !low.is_finite() {
        return -1.0..1.0;
    }
    let span = high - low;
    if span > 1e-300 && span > 1e-12 * low.abs().max(high.abs()) {
        (low - margin * span)..(high + margin * span)
    } else {
        let half_width = if low.abs() > 0.0 { 0.1 * low.abs() } else { 1.0 };
        (low - half_width)..(high + half_width)
    }
}

/// The positive range of `values` rounded out to whole decades, for a log axis.
pub(super) fn log_extent(values: impl Iterator<Item = f64>) -> Range<f64> {
    let (low, high) = values
        .filter(|value| value.is_finite() && *value > 0.0)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(low, high), value| (low.min(value), high.max(value)));
    if !low.is_finite() {
        return 1e-6..1.0;
    }
    let low_decade = low.log10().floor();
    let high_decade = high.log10().ceil().max(low_decade + 1.0);
    10f64.powf(low_decade)..10f64.powf(high_decade)
}

/// Splits `points` at every non-finite sample into runs of finite points.
pub(super) fn finite_segments(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut segments = Vec::new();
    let mut current = Vec::new();
    for &(x, y) in points {
        if x.is_finite() && y.is_finite() {
            current.push((x, y));
        } else if !current.is_empty() {
            segments.push(std::mem::take(&mut current));
        }
    }
    if !current.is_empty() {
        segments.push(current);
    }
    segments
}

/// Keeps at most about `max_points` of `points`: they are cut into `max_points / 2` consecutive buckets and each
/// bucket keeps its lowest and its highest point, in their order, so that peaks and chattering survive.
pub(super) fn decimate_min_max(points: &[(f64, f64)], max_points: usize) -> Vec<(f64, f64)> {
    let bucket_count = (max_points / 2).max(1);
    if points.len() <= max_points.max(2) {
        return points.to_vec();
    }
    let bucket_len = points.len().div_ceil(bucket_count);
    let mut kept = Vec::with_capacity(2 * bucket_count + 1);
    for bucket in points.chunks(bucket_len) {
        let mut lowest_idx = 0;
        let mut highest_idx = 0;
        for (point_idx, point) in bucket.iter().enumerate() {
            if point.1 < bucket[lowest_idx].1 {
                lowest_idx = point_idx;
            }
            if point.1 > bucket[highest_idx].1 {
                highest_idx = point_idx;
            }
        }
        let (first_idx, second_idx) =
            if lowest_idx <= highest_idx { (lowest_idx, highest_idx) } else { (highest_idx, lowest_idx) };
        kept.push(bucket[first_idx]);
        if second_idx != first_idx {
            kept.push(bucket[second_idx]);
        }
    }
    // The last sample closes the line where the data ends.
    if let (Some(&last), Some(&last_kept)) = (points.last(), kept.last()) {
        if last != last_kept {
            kept.push(last);
        }
    }
    kept
}

/// Keeps every k-th point of a smooth path so that at most `MAX_POINTS_PER_SMOOTH_LINE` remain, and the last.
pub(super) fn decimate_path(points: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let stride = points.len().div_ceil(MAX_POINTS_PER_SMOOTH_LINE).max(1);
    let mut kept: Vec<[f64; 3]> = points.iter().step_by(stride).copied().collect();
    if let (Some(&last), Some(&last_kept)) = (points.last(), kept.last()) {
        if last != last_kept {
            kept.push(last);
        }
    }
    kept
}

/// How the tick labels of one axis are written: a precision fitted to the tick spacing, scientific notation
/// for very small or very large magnitudes, and an exact "0" where floating-point steps land next to zero.
#[derive(Debug, Clone, Copy)]
pub(super) struct TickFormat {
    /// The smallest tick spacing plotters may choose for the axis.
    pub(super) step: f64,
    pub(super) scientific: bool,
}

impl TickFormat {
    /// The format of an axis over `range` with at most `max_ticks` labelled ticks.
    pub(super) fn for_range(range: &Range<f64>, max_ticks: usize) -> Self {
        let span = (range.end - range.start).abs();
        let step = if span > 0.0 { span / max_ticks.max(1) as f64 } else { 1.0 };
        let magnitude = range.start.abs().max(range.end.abs());
        Self { step, scientific: !(1e-3..1e4).contains(&magnitude) }
    }

    pub(super) fn format(&self, value: f64) -> String {
        if value.abs() < 1e-6 * self.step {
            return "0".to_string();
        }
        if self.scientific {
            let mantissa_decimals = (value.abs() / self.step).log10().ceil().clamp(0.0, 4.0) as usize;
            return format!("{value:.mantissa_decimals$e}");
        }
        let decimals = (-self.step.log10().floor()).clamp(0.0, 10.0) as usize;
        let fixed = format!("{value:.decimals$}");
        if decimals == 0 {
            fixed
        } else {
            fixed.trim_end_matches('0').trim_end_matches('.').to_string()
        }
    }
}
