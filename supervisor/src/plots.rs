//! The figures of the paper's Section 4 (Figures 4-11), the controller comparison, the observer convergence
//! study and the latency percentile plots, written as SVG files with plotters.
//!
//! Every figure is drawn into a string first and written to disk in one call, so that an I/O failure comes back
//! as a typed error with the path instead of being swallowed by the backend's `Drop`. Long series are decimated
//! with a min/max-preserving rule (at most `MAX_POINTS_PER_LINE` points per line) so that chattering stays
//! visible while the files stay small. Non-finite samples (NaN marks "unknown" in the records) are skipped and
//! leave a gap in the line.

use std::io;
use std::ops::Range;
use std::path::{Path, PathBuf};

use control_core::kinematics::Arm3Kinematics;
use control_core::metrics::CycleRecord;
use hdrhistogram::Histogram;
use plotters::coord::Shift;
use plotters::element::ComposedElement;
use plotters::prelude::*;

/// The most points drawn for one line of a time plot.
const MAX_POINTS_PER_LINE: usize = 4000;
/// The most points drawn for one smooth line (the prescribed band, a 3-D path).
const MAX_POINTS_PER_SMOOTH_LINE: usize = 1200;
/// Length of the zoom on the start of a run in Figures 6-8 (s).
const ZOOM_DURATION_S: f64 = 0.6;
/// Fraction of the run after which the observer-error zoom of Figure 5 starts.
const TRANSIENT_FRACTION: f64 = 0.1;

/// Font family of every text; the SVG viewer picks the actual face.
const FONT: &str = "sans-serif";
const FIGURE_CAPTION_SIZE: u32 = 24;
const PANEL_CAPTION_SIZE: u32 = 17;
const AXIS_DESCRIPTION_SIZE: u32 = 15;
const TICK_LABEL_SIZE: u32 = 13;
const LEGEND_SIZE: u32 = 14;

/// Width of a figure with one column of panels, and with two (px).
const ONE_COLUMN_WIDTH: u32 = 1100;
const TWO_COLUMN_WIDTH: u32 = 1700;
/// Height of one row of panels and of the figure caption (px).
const PANEL_ROW_HEIGHT: u32 = 320;
const CAPTION_HEIGHT: u32 = 50;

/// Colours of successive series (the usual ten-colour qualitative palette).
const SERIES_COLORS: [RGBColor; 8] = [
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
const TRUTH_COLOR: RGBColor = RGBColor(40, 40, 40);
/// Colour of the prescribed band.
const BAND_COLOR: RGBColor = RGBColor(160, 0, 0);
const GRID_BOLD_COLOR: RGBColor = RGBColor(200, 200, 200);
const GRID_LIGHT_COLOR: RGBColor = RGBColor(238, 238, 238);
/// The most labelled ticks on a time axis and on a value axis, and the light grid lines between two ticks.
const X_TICKS: usize = 10;
const Y_TICKS: usize = 6;
const LIGHT_LINES_PER_TICK: usize = 4;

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

/// The records of one run and the name its lines carry in legends and captions.
#[derive(Debug, Clone, Copy)]
pub struct RunSeries<'a> {
    pub label: &'a str,
    pub records: &'a [CycleRecord],
}

/// Writes Figures 4-11 of one run into `dir` (created if missing) and returns the files written, in order.
///
/// `active_observer` names the observer whose estimate fed the controller, `shadow_observer` the one run in the
/// shadow, if any; they label the lines of Figures 4 and 5.
pub fn write_run_figures(
    dir: &Path,
    run: &RunSeries,
    active_observer: &str,
    shadow_observer: Option<&str>,
    kinematics: &Arm3Kinematics,
) -> Result<Vec<PathBuf>, PlotError> {
    let records = run.records;
    if records.is_empty() {
        return Err(PlotError::EmptyRun { label: run.label.to_string() });
    }
    create_directory(dir)?;
    let mut written = Vec::new();
    let shadow_label = shadow_observer.unwrap_or("shadow observer");

    // Figure 4: the true lumped uncertainty and the two estimates, one panel per joint.
    let panels: Vec<Panel> = (0..3)
        .map(|joint_idx| {
            let mut lines = vec![
                Line::new(
                    "true Δ",
                    time_series(records, |record| record.uncertainty[joint_idx]),
                    LineStyle::solid(TRUTH_COLOR, 3),
                ),
                Line::new(
                    format!("{active_observer} estimate (active)"),
                    time_series(records, |record| record.estimate[joint_idx]),
                    LineStyle::solid(SERIES_COLORS[0], 1),
                ),
            ];
            if shadow_observer.is_some() {
                lines.push(Line::new(
                    format!("{shadow_label} estimate (shadow)"),
                    time_series(records, |record| record.shadow_estimate[joint_idx]),
                    LineStyle::solid(SERIES_COLORS[1], 1),
                ));
            }
            Panel::new(format!("joint {}", joint_idx + 1), "Δ (rad/s²)", lines)
        })
        .collect();
    let path = dir.join("fig04_observer_estimates.svg");
    let caption = format!("Fig. 4: lumped uncertainty Δ and its estimates — {}", run.label);
    write_panel_figure(&path, &caption, "time (s)", &panels, 1)?;
    written.push(path);

    // Figure 5: the signed estimation errors, the whole run on the left and after the transient on the right.
    let (start_s, end_s) = time_extent(records);
    let settled_s = start_s + TRANSIENT_FRACTION * (end_s - start_s);
    let mut panels = Vec::new();
    for joint_idx in 0..3 {
        let mut lines = vec![Line::new(
            format!("{active_observer} (active)"),
            time_series(records, |record| record.estimate[joint_idx] - record.uncertainty[joint_idx]),
            LineStyle::solid(SERIES_COLORS[0], 1),
        )];
        if shadow_observer.is_some() {
            lines.push(Line::new(
                format!("{shadow_label} (shadow)"),
                time_series(records, |record| record.shadow_estimate[joint_idx] - record.uncertainty[joint_idx]),
                LineStyle::solid(SERIES_COLORS[1], 1),
            ));
        }
        let y_label = "estimate − Δ (rad/s²)";
        panels.push(Panel::new(format!("joint {}, whole run", joint_idx + 1), y_label, lines.clone()));
        panels.push(
            Panel::new(format!("joint {}, t ≥ {settled_s:.2} s", joint_idx + 1), y_label, lines)
                .with_x_window(settled_s..end_s),
        );
    }
    let path = dir.join("fig05_observer_errors.svg");
    let caption = format!("Fig. 5: observer estimation error (estimate − true Δ) — {}", run.label);
    write_panel_figure(&path, &caption, "time (s)", &panels, 2)?;
    written.push(path);

    // Figures 6-8: each joint's tracking error inside its prescribed band.
    for joint_idx in 0..3 {
        let mut lines = band_lines(records, joint_idx, "prescribed band");
        lines.push(Line::new(
            format!("p{0} − pd{0}", joint_idx + 1),
            time_series(records, |record| record.position_error()[joint_idx]),
            LineStyle::solid(SERIES_COLORS[0], 1),
        ));
        let path = dir.join(format!("fig{:02}_joint{}_error.svg", 6 + joint_idx, joint_idx + 1));
        let caption = format!(
            "Fig. {}: joint {} tracking error and prescribed band — {}",
            6 + joint_idx,
            joint_idx + 1,
            run.label
        );
        write_error_with_zoom(&path, &caption, lines, (start_s, end_s))?;
        written.push(path);
    }

    // Figure 9: the end-effector path against the reference.
    let reference_path = tip_path(records, kinematics, PathSource::Reference);
    let actual_path = tip_path(records, kinematics, PathSource::Measured);
    let path = dir.join("fig09_path_3d.svg");
    let caption = format!("Fig. 9: end-effector path vs reference — {}", run.label);
    write_path_figure(&path, &caption, &reference_path, &[(run.label.to_string(), actual_path)])?;
    written.push(path);

    // Figure 10: the Cartesian errors of the end effector.
    let cartesian_errors = cartesian_error_series(records, kinematics);
    let panels: Vec<Panel> = AXIS_NAMES
        .iter()
        .zip(cartesian_errors)
        .map(|(axis_name, points)| {
            Panel::new(
                format!("{axis_name} axis"),
                format!("{axis_name} error (m)"),
                vec![Line::new(format!("{axis_name} − {axis_name}d"), points, LineStyle::solid(SERIES_COLORS[0], 1))],
            )
        })
        .collect();
    let path = dir.join("fig10_xyz_errors.svg");
    let caption = format!("Fig. 10: end-effector X, Y, Z errors — {}", run.label);
    write_whole_and_steady_figure(&path, &caption, panels, (start_s, end_s))?;
    written.push(path);

    // Figure 11: the applied torques.
    let panels: Vec<Panel> = (0..3)
        .map(|joint_idx| {
            Panel::new(
                format!("joint {}", joint_idx + 1),
                format!("τ{} (N m)", joint_idx + 1),
                vec![Line::new(
                    format!("applied τ{}", joint_idx + 1),
                    time_series(records, |record| record.torque[joint_idx]),
                    LineStyle::solid(SERIES_COLORS[joint_idx], 1),
                )],
            )
        })
        .collect();
    let path = dir.join("fig11_torques.svg");
    let caption = format!("Fig. 11: applied joint torques — {}", run.label);
    write_whole_and_steady_figure(&path, &caption, panels, (start_s, end_s))?;
    written.push(path);

    Ok(written)
}

/// Writes the controller comparison (the multi-controller versions of Figures 6-11) into `dir` (created if
/// missing) and returns the files written, in order.
///
/// The prescribed band drawn in the joint-error figures is the first run's, labelled with its name.
pub fn write_comparison_figures(
    dir: &Path,
    runs: &[RunSeries],
    kinematics: &Arm3Kinematics,
) -> Result<Vec<PathBuf>, PlotError> {
    let Some(first_run) = runs.first() else {
        return Err(PlotError::NoRuns);
    };
    if let Some(empty_run) = runs.iter().find(|run| run.records.is_empty()) {
        return Err(PlotError::EmptyRun { label: empty_run.label.to_string() });
    }
    create_directory(dir)?;
    let mut written = Vec::new();
    let (start_s, end_s) = time_extent(first_run.records);
    let run_style = |run_idx: usize| LineStyle::solid(SERIES_COLORS[run_idx % SERIES_COLORS.len()], 1);

    for joint_idx in 0..3 {
        let band_label = format!("prescribed band ({})", first_run.label);
        let mut lines = band_lines(first_run.records, joint_idx, &band_label);
        for (run_idx, run) in runs.iter().enumerate() {
            lines.push(Line::new(
                run.label,
                time_series(run.records, |record| record.position_error()[joint_idx]),
                run_style(run_idx),
            ));
        }
        let path = dir.join(format!("cmp_joint{}_error.svg", joint_idx + 1));
        let caption = format!("Joint {0} tracking error p{0} − pd{0}: controller comparison", joint_idx + 1);
        write_error_with_zoom(&path, &caption, lines, (start_s, end_s))?;
        written.push(path);
    }

    let reference_path = tip_path(first_run.records, kinematics, PathSource::Reference);
    let actual_paths: Vec<(String, Vec<[f64; 3]>)> = runs
        .iter()
        .map(|run| (run.label.to_string(), tip_path(run.records, kinematics, PathSource::Measured)))
        .collect();
    let path = dir.join("cmp_path_3d.svg");
    write_path_figure(&path, "End-effector paths vs reference: controller comparison", &reference_path, &actual_paths)?;
    written.push(path);

    let run_errors: Vec<[Vec<(f64, f64)>; 3]> =
        runs.iter().map(|run| cartesian_error_series(run.records, kinematics)).collect();
    let panels: Vec<Panel> = AXIS_NAMES
        .iter()
        .enumerate()
        .map(|(axis_idx, axis_name)| {
            let lines = runs
                .iter()
                .zip(&run_errors)
                .enumerate()
                .map(|(run_idx, (run, errors))| Line::new(run.label, errors[axis_idx].clone(), run_style(run_idx)))
                .collect();
            Panel::new(format!("{axis_name} axis"), format!("{axis_name} error (m)"), lines)
        })
        .collect();
    let path = dir.join("cmp_xyz_errors.svg");
    let caption = "End-effector X, Y, Z errors: controller comparison";
    write_whole_and_steady_figure(&path, caption, panels, (start_s, end_s))?;
    written.push(path);

    let panels: Vec<Panel> = (0..3)
        .map(|joint_idx| {
            let lines = runs
                .iter()
                .enumerate()
                .map(|(run_idx, run)| {
                    Line::new(
                        run.label,
                        time_series(run.records, |record| record.torque[joint_idx]),
                        run_style(run_idx),
                    )
                })
                .collect();
            Panel::new(format!("joint {}", joint_idx + 1), format!("τ{} (N m)", joint_idx + 1), lines)
        })
        .collect();
    let path = dir.join("cmp_torques.svg");
    write_whole_and_steady_figure(&path, "Applied joint torques: controller comparison", panels, (start_s, end_s))?;
    written.push(path);

    Ok(written)
}

/// Writes `observer_convergence.svg` into `dir` (created if missing): for each labelled case, the samples
/// (time in s, max over joints of |estimate − Δ| in rad/s²) on a logarithmic error axis.
///
/// Samples that are zero, negative or not finite cannot be shown on a log axis and leave a gap.
pub fn write_observer_convergence(dir: &Path, cases: &[(String, Vec<(f64, f64)>)]) -> Result<PathBuf, PlotError> {
    if cases.is_empty() {
        return Err(PlotError::NoConvergenceCases);
    }
    create_directory(dir)?;
    let path = dir.join("observer_convergence.svg");
    let lines: Vec<Line> = cases
        .iter()
        .enumerate()
        .map(|(case_idx, (label, samples))| {
            let positive = samples
                .iter()
                .map(|&(time, error)| if error > 0.0 { (time, error) } else { (time, f64::NAN) })
                .collect();
            Line::new(label.as_str(), positive, LineStyle::solid(SERIES_COLORS[case_idx % SERIES_COLORS.len()], 2))
        })
        .collect();
    let prepared: Vec<PreparedLine> = {
        let x_range = x_extent(&lines);
        lines.iter().map(|line| PreparedLine::new(line, &x_range)).collect()
    };
    let x_range = x_extent(&lines);
    let y_range = log_extent(prepared.iter().flat_map(PreparedLine::y_values));
    render_svg(&path, (ONE_COLUMN_WIDTH, 650), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption("Observer convergence: max over joints of |estimate − Δ|", (FONT, FIGURE_CAPTION_SIZE))
            .margin(16)
            .x_label_area_size(50)
            .y_label_area_size(90)
            .build_cartesian_2d(x_range, y_range.log_scale())?;
        chart
            .configure_mesh()
            .x_desc("time (s)")
            .y_desc("max over joints |estimate − Δ| (rad/s²)")
            .label_style((FONT, TICK_LABEL_SIZE))
            .axis_desc_style((FONT, AXIS_DESCRIPTION_SIZE))
            .y_label_formatter(&|value| format!("{value:.0e}"))
            .max_light_lines(LIGHT_LINES_PER_TICK)
            .bold_line_style(GRID_BOLD_COLOR)
            .light_line_style(GRID_LIGHT_COLOR)
            .draw()?;
        let any_labelled = draw_prepared_lines(&mut chart, &prepared)?;
        if any_labelled {
            draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        }
        Ok(())
    })?;
    Ok(path)
}

/// Writes the percentile distribution of latency histograms to `path`: x is the percentile p on a log scale of
/// 1/(1 - p), y the latency in microseconds (the histograms hold nanoseconds), one line per non-empty histogram.
/// The folder of `path` must exist.
pub fn write_percentile_plot(path: &Path, title: &str, series: &[(String, Histogram<u64>)]) -> Result<(), PlotError> {
    // Each point is (log10(1/(1 - p)), latency in us); p = 1 lies at infinity and is left out, the maximum is in
    // the legend.
    let mut lines = Vec::new();
    let mut most_samples = 0_u64;
    for (series_idx, (name, histogram)) in series.iter().enumerate() {
        if histogram.is_empty() {
            continue;
        }
        most_samples = most_samples.max(histogram.len());
        let points: Vec<(f64, f64)> = histogram
            .iter_quantiles(5)
            .filter(|step| step.quantile_iterated_to() < 1.0)
            .map(|step| {
                (percentile_axis_position(step.quantile_iterated_to()), nanoseconds_to_us(step.value_iterated_to()))
            })
            .collect();
        let label = format!(
            "{name} (n = {}, p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs)",
            histogram.len(),
            nanoseconds_to_us(histogram.value_at_quantile(0.5)),
            nanoseconds_to_us(histogram.value_at_quantile(0.99)),
            nanoseconds_to_us(histogram.max())
        );
        lines.push(Line::new(label, points, LineStyle::solid(SERIES_COLORS[series_idx % SERIES_COLORS.len()], 2)));
    }
    if lines.is_empty() {
        return Err(PlotError::NoLatencySamples { path: path.to_path_buf() });
    }
    // The axis reaches 99.999 % at least, and the decade of the largest sample count beyond that.
    let decades = ((most_samples as f64).log10().ceil() as usize).clamp(5, 7);
    let x_end = decades as f64;
    let x_range = 0.0..x_end;
    let prepared: Vec<PreparedLine> = lines.iter().map(|line| PreparedLine::new(line, &x_range)).collect();
    let y_high = prepared.iter().flat_map(PreparedLine::y_values).fold(0.0_f64, f64::max);
    let y_range = 0.0..if y_high > 0.0 { y_high * 1.08 } else { 1.0 };
    let y_format = TickFormat::for_range(&y_range, 10);
    render_svg(path, (ONE_COLUMN_WIDTH, 650), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, FIGURE_CAPTION_SIZE))
            .margin(16)
            .margin_right(70)
            .x_label_area_size(50)
            .y_label_area_size(80)
            .build_cartesian_2d(x_range, y_range)?;
        chart
            .configure_mesh()
            .x_desc("percentile")
            .x_labels(decades + 1)
            .y_desc("latency (µs)")
            .label_style((FONT, TICK_LABEL_SIZE))
            .axis_desc_style((FONT, AXIS_DESCRIPTION_SIZE))
            .x_label_formatter(&|position| percentile_label(*position))
            .y_label_formatter(&|value| y_format.format(*value))
            .max_light_lines(LIGHT_LINES_PER_TICK)
            .bold_line_style(GRID_BOLD_COLOR)
            .light_line_style(GRID_LIGHT_COLOR)
            .draw()?;
        draw_prepared_lines(&mut chart, &prepared)?;
        draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        Ok(())
    })
}

/// Names of the Cartesian axes, in order.
const AXIS_NAMES: [&str; 3] = ["X", "Y", "Z"];

/// The style of one line.
#[derive(Debug, Clone, Copy)]
struct LineStyle {
    color: RGBColor,
    width: u32,
    dashed: bool,
    max_points: usize,
}

impl LineStyle {
    fn solid(color: RGBColor, width: u32) -> Self {
        Self { color, width, dashed: false, max_points: MAX_POINTS_PER_LINE }
    }

    /// A dashed line for smooth curves, which need fewer points.
    fn dashed(color: RGBColor, width: u32) -> Self {
        Self { color, width, dashed: true, max_points: MAX_POINTS_PER_SMOOTH_LINE }
    }

    fn shape(&self) -> ShapeStyle {
        self.color.stroke_width(self.width)
    }
}

/// One line of a 2-D chart: (x, y) samples in order, NaN where unknown.
#[derive(Debug, Clone)]
struct Line {
    /// The legend entry; `None` draws the line without one (the second edge of a band).
    label: Option<String>,
    points: Vec<(f64, f64)>,
    style: LineStyle,
}

impl Line {
    fn new(label: impl Into<String>, points: Vec<(f64, f64)>, style: LineStyle) -> Self {
        Self { label: Some(label.into()), points, style }
    }

    fn unlabelled(points: Vec<(f64, f64)>, style: LineStyle) -> Self {
        Self { label: None, points, style }
    }
}

/// A line cut to an x window, split at its gaps and decimated, ready to draw.
struct PreparedLine<'a> {
    line: &'a Line,
    segments: Vec<Vec<(f64, f64)>>,
}

impl<'a> PreparedLine<'a> {
    fn new(line: &'a Line, x_window: &Range<f64>) -> Self {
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

    fn y_values(&self) -> impl Iterator<Item = f64> + '_ {
        self.segments.iter().flatten().map(|&(_, y)| y)
    }
}

/// One chart of a figure of time plots.
#[derive(Debug, Clone)]
struct Panel {
    title: String,
    y_label: String,
    lines: Vec<Line>,
    /// The x range shown; `None` shows all the data.
    x_window: Option<Range<f64>>,
}

impl Panel {
    fn new(title: impl Into<String>, y_label: impl Into<String>, lines: Vec<Line>) -> Self {
        Self { title: title.into(), y_label: y_label.into(), lines, x_window: None }
    }

    fn with_x_window(mut self, x_window: Range<f64>) -> Self {
        self.x_window = Some(x_window);
        self
    }
}

/// A failure inside plotters, kept as text because its error type is generic over the backend.
struct DrawFailure(String);

impl<E: std::error::Error + Send + Sync> From<DrawingAreaErrorKind<E>> for DrawFailure {
    fn from(error: DrawingAreaErrorKind<E>) -> Self {
        Self(error.to_string())
    }
}

type Area<'a> = DrawingArea<SVGBackend<'a>, Shift>;

fn create_directory(dir: &Path) -> Result<(), PlotError> {
    std::fs::create_dir_all(dir).map_err(|source| PlotError::CreateDirectory { path: dir.to_path_buf(), source })
}

/// Draws a figure of `size` pixels with `draw` into memory, then writes it to `path`.
fn render_svg(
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
fn write_panel_figure(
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

/// Writes a tracking-error figure: the whole run, a zoom on its first `ZOOM_DURATION_S` seconds (the transient)
/// and the rest of the run on its own scale (the steady state the band's floor bounds).
fn write_error_with_zoom(
    path: &Path,
    caption: &str,
    lines: Vec<Line>,
    (start_s, end_s): (f64, f64),
) -> Result<(), PlotError> {
    let zoom_end_s = start_s + ZOOM_DURATION_S;
    let mut panels = vec![
        Panel::new("whole run", "error (rad)", lines.clone()),
        Panel::new(format!("zoom on the first {ZOOM_DURATION_S} s"), "error (rad)", lines.clone())
            .with_x_window(start_s..zoom_end_s),
    ];
    if end_s > zoom_end_s {
        panels.push(
            Panel::new(format!("steady state, t ≥ {zoom_end_s:.1} s"), "error (rad)", lines)
                .with_x_window(zoom_end_s..end_s),
        );
    }
    write_panel_figure(path, caption, "time (s)", &panels, 1)
}

/// Writes each panel twice, side by side: over the whole run, and after the first `ZOOM_DURATION_S` seconds on
/// its own scale so that the steady state is not flattened by the transient.
fn write_whole_and_steady_figure(
    path: &Path,
    caption: &str,
    panels: Vec<Panel>,
    (start_s, end_s): (f64, f64),
) -> Result<(), PlotError> {
    let steady_from_s = start_s + ZOOM_DURATION_S;
    if end_s <= steady_from_s {
        return write_panel_figure(path, caption, "time (s)", &panels, 1);
    }
    let mut both = Vec::with_capacity(2 * panels.len());
    for panel in panels {
        let mut whole = panel.clone();
        whole.title = format!("{}, whole run", panel.title);
        let mut steady = panel.with_x_window(steady_from_s..end_s);
        steady.title = format!("{}, t ≥ {steady_from_s:.1} s", steady.title);
        both.push(whole);
        both.push(steady);
    }
    write_panel_figure(path, caption, "time (s)", &both, 2)
}

fn draw_panel(area: &Area, panel: &Panel, x_label: &str) -> Result<(), DrawFailure> {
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
fn draw_prepared_lines<'a, CT>(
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
type LegendMark<DB> = ComposedElement<(i32, i32), DB, PathElement<(i32, i32)>, PathElement<(i32, i32)>>;

/// The short line shown in a legend: two pieces with a gap for a dashed line, joined for a solid one.
fn legend_mark<DB: DrawingBackend>(anchor: (i32, i32), style: LineStyle) -> LegendMark<DB> {
    let shape = style.shape();
    let gap = if style.dashed { 5 } else { 0 };
    EmptyElement::at(anchor)
        + PathElement::new(vec![(0, 0), (9, 0)], shape)
        + PathElement::new(vec![(9 + gap, 0), (22, 0)], shape)
}

/// A legend entry padded with trailing spaces, which SVG does not render. Plotters sizes the legend box from
/// a fixed estimate of 0.455 em per byte, which falls short for capitals and digits in common sans-serif faces
/// and lets long labels run out of the box; each space widens the box by one such estimate.
fn legend_text(label: &str) -> String {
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

fn draw_legend<'a, CT: CoordTranslate>(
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

/// Writes the end-effector path figure: a 3-D view on the left, the Y-Z and X-Z projections on the right.
fn write_path_figure(
    path: &Path,
    caption: &str,
    reference: &[[f64; 3]],
    actual_paths: &[(String, Vec<[f64; 3]>)],
) -> Result<(), PlotError> {
    let reference = decimate_path(reference);
    let actual_paths: Vec<(&str, Vec<[f64; 3]>)> =
        actual_paths.iter().map(|(label, points)| (label.as_str(), decimate_path(points))).collect();
    let projection = |first_axis: usize, second_axis: usize| {
        let pick = |points: &[[f64; 3]]| -> Vec<(f64, f64)> {
            points.iter().map(|point| (point[first_axis], point[second_axis])).collect()
        };
        let mut lines = vec![Line::new("reference", pick(&reference), LineStyle::dashed(TRUTH_COLOR, 2))];
        for (path_idx, (label, points)) in actual_paths.iter().enumerate() {
            lines.push(Line::new(
                *label,
                pick(points),
                LineStyle::solid(SERIES_COLORS[path_idx % SERIES_COLORS.len()], 1),
            ));
        }
        Panel::new(
            format!("{}-{} projection", AXIS_NAMES[first_axis], AXIS_NAMES[second_axis]),
            format!("{} (m)", AXIS_NAMES[second_axis]),
            lines,
        )
    };
    let side_panels = [(projection(1, 2), "Y (m)"), (projection(0, 2), "X (m)")];
    render_svg(path, (TWO_COLUMN_WIDTH, 900), |root| {
        let body = root.titled(caption, (FONT, FIGURE_CAPTION_SIZE))?;
        let (left, right) = body.split_horizontally(TWO_COLUMN_WIDTH * 3 / 5);
        draw_path_3d(&left, &reference, &actual_paths)?;
        for (area, (panel, x_label)) in right.split_evenly((2, 1)).iter().zip(&side_panels) {
            draw_panel(area, panel, x_label)?;
        }
        Ok(())
    })
}

/// The 3-D view of the paths. Plotters draws its y axis upwards, so the robot's (X, Y, Z) is drawn as (X, Z, Y)
/// and the axes get a common span so that the path keeps its shape.
fn draw_path_3d(
    area: &Area,
    reference: &[[f64; 3]],
    actual_paths: &[(&str, Vec<[f64; 3]>)],
) -> Result<(), DrawFailure> {
    let all_points = || reference.iter().chain(actual_paths.iter().flat_map(|(_, points)| points.iter()));
    let mut low = [f64::INFINITY; 3];
    let mut high = [f64::NEG_INFINITY; 3];
    for point in all_points() {
        for axis_idx in 0..3 {
            low[axis_idx] = low[axis_idx].min(point[axis_idx]);
            high[axis_idx] = high[axis_idx].max(point[axis_idx]);
        }
    }
    let span =
        (0..3).map(|axis_idx| high[axis_idx] - low[axis_idx]).filter(|span| span.is_finite()).fold(0.0, f64::max);
    let half_span = if span > 0.0 { 0.55 * span } else { 0.5 };
    let axis_range = |axis_idx: usize| {
        let center = if low[axis_idx].is_finite() { 0.5 * (low[axis_idx] + high[axis_idx]) } else { 0.0 };
        (center - half_span)..(center + half_span)
    };
    let (x_range, y_range, z_range) = (axis_range(0), axis_range(1), axis_range(2));
    let to_drawn = |point: &[f64; 3]| (point[0], point[2], point[1]);
    let tick_formats = [&x_range, &y_range, &z_range].map(|range| TickFormat::for_range(range, 5));

    let mut chart = ChartBuilder::on(area)
        .caption("3-D view (axes in m)", (FONT, PANEL_CAPTION_SIZE))
        .margin(20)
        .build_cartesian_3d(x_range.clone(), z_range.clone(), y_range.clone())?;
    chart.with_projection(|mut builder| {
        builder.yaw = 0.7;
        builder.pitch = 0.35;
        builder.scale = 0.85;
        builder.into_matrix()
    });
    chart
        .configure_axes()
        .label_style((FONT, TICK_LABEL_SIZE))
        .light_grid_style(GRID_LIGHT_COLOR)
        .bold_grid_style(GRID_BOLD_COLOR)
        .max_light_lines(2)
        .x_labels(5)
        .y_labels(5)
        .z_labels(5)
        .x_formatter(&|value| tick_formats[0].format(*value))
        .y_formatter(&|value| tick_formats[2].format(*value))
        .z_formatter(&|value| tick_formats[1].format(*value))
        .draw()?;

    // Axis names beside the edges that carry the tick labels: plotters labels its x axis on the front edge of the
    // floor (largest z), its z axis on the right edge of the floor (largest x) and its y axis on the front
    // vertical edge.
    let name_style = (FONT, AXIS_DESCRIPTION_SIZE).into_font().color(&BLACK);
    let offset = 0.22 * half_span;
    let middle = |range: &Range<f64>| 0.5 * (range.start + range.end);
    let axis_names = [
        ("X (m)", (middle(&x_range), z_range.start - offset, y_range.end + offset)),
        ("Y (m)", (x_range.end + offset, z_range.start - offset, middle(&y_range))),
        ("Z (m)", (x_range.start, z_range.end + 0.5 * offset, y_range.end)),
    ];
    for (name, position) in axis_names {
        chart.draw_series(std::iter::once(Text::new(name, position, name_style.clone())))?;
    }

    let reference_style = LineStyle::dashed(TRUTH_COLOR, 2);
    chart
        .draw_series(DashedLineSeries::new(reference.iter().map(to_drawn), 8, 5, reference_style.shape()))?
        .label("reference")
        .legend(move |anchor| legend_mark(anchor, reference_style));
    for (path_idx, (label, points)) in actual_paths.iter().enumerate() {
        let style = LineStyle::solid(SERIES_COLORS[path_idx % SERIES_COLORS.len()], 1);
        chart
            .draw_series(LineSeries::new(points.iter().map(to_drawn), style.shape()))?
            .label(legend_text(label))
            .legend(move |anchor| legend_mark(anchor, style));
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)
}

/// (t_k, value(record_k)) for every record.
fn time_series(records: &[CycleRecord], value: impl Fn(&CycleRecord) -> f64) -> Vec<(f64, f64)> {
    records.iter().map(|record| (record.time, value(record))).collect()
}

/// The two edges of a joint's prescribed band; only the upper one carries the legend entry.
fn band_lines(records: &[CycleRecord], joint_idx: usize, label: &str) -> Vec<Line> {
    let style = LineStyle::dashed(BAND_COLOR, 2);
    vec![
        Line::new(label, time_series(records, |record| record.band_high[joint_idx]), style),
        Line::unlabelled(time_series(records, |record| record.band_low[joint_idx]), style),
    ]
}

/// Which joint positions of a record a path follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PathSource {
    /// The measured positions p.
    Measured,
    /// The desired positions pd.
    Reference,
}

/// The end-effector position X(q) of every record, with q the positions `source` picks (m).
fn tip_path(records: &[CycleRecord], kinematics: &Arm3Kinematics, source: PathSource) -> Vec<[f64; 3]> {
    records
        .iter()
        .map(|record| {
            let joint_position = match source {
                PathSource::Measured => &record.state.position,
                PathSource::Reference => &record.reference.position,
            };
            let tip = kinematics.forward_kinematics(joint_position);
            [tip[0], tip[1], tip[2]]
        })
        .filter(|tip| tip.iter().all(|coordinate| coordinate.is_finite()))
        .collect()
}

/// The X, Y, Z errors X(p) - X(pd) of the end effector over time (m).
fn cartesian_error_series(records: &[CycleRecord], kinematics: &Arm3Kinematics) -> [Vec<(f64, f64)>; 3] {
    let mut errors: [Vec<(f64, f64)>; 3] = Default::default();
    for record in records {
        let actual = kinematics.forward_kinematics(&record.state.position);
        let desired = kinematics.forward_kinematics(&record.reference.position);
        for (axis_idx, axis_errors) in errors.iter_mut().enumerate() {
            axis_errors.push((record.time, actual[axis_idx] - desired[axis_idx]));
        }
    }
    errors
}

/// The first and last time of a run (s).
fn time_extent(records: &[CycleRecord]) -> (f64, f64) {
    let range = padded_range(records.iter().map(|record| record.time), 0.0);
    (range.start, range.end)
}

/// The x range covered by the finite points of `lines`.
fn x_extent(lines: &[Line]) -> Range<f64> {
    padded_range(lines.iter().flat_map(|line| line.points.iter()).filter(|(_, y)| y.is_finite()).map(|&(x, _)| x), 0.0)
}

/// The range of `values` with 6 % of margin on each side.
fn linear_extent(values: impl Iterator<Item = f64>) -> Range<f64> {
    padded_range(values, 0.06)
}

/// The finite range of `values` widened by `margin` of its span on each side; never empty.
fn padded_range(values: impl Iterator<Item = f64>, margin: f64) -> Range<f64> {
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
fn log_extent(values: impl Iterator<Item = f64>) -> Range<f64> {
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
fn finite_segments(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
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
fn decimate_min_max(points: &[(f64, f64)], max_points: usize) -> Vec<(f64, f64)> {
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
fn decimate_path(points: &[[f64; 3]]) -> Vec<[f64; 3]> {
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
struct TickFormat {
    /// The smallest tick spacing plotters may choose for the axis.
    step: f64,
    scientific: bool,
}

impl TickFormat {
    /// The format of an axis over `range` with at most `max_ticks` labelled ticks.
    fn for_range(range: &Range<f64>, max_ticks: usize) -> Self {
        let span = (range.end - range.start).abs();
        let step = if span > 0.0 { span / max_ticks.max(1) as f64 } else { 1.0 };
        let magnitude = range.start.abs().max(range.end.abs());
        Self { step, scientific: !(1e-3..1e4).contains(&magnitude) }
    }

    fn format(&self, value: f64) -> String {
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

/// The position of percentile `quantile` on the percentile axis: log10(1 / (1 - quantile)).
fn percentile_axis_position(quantile: f64) -> f64 {
    (1.0 / (1.0 - quantile)).log10()
}

/// The label of a position on the percentile axis: 0 is 0 %, 1 is 90 %, 2 is 99 %, 3 is 99.9 %, ...
fn percentile_label(position: f64) -> String {
    let decades = position.round();
    if (position - decades).abs() > 1e-6 || decades < 0.0 {
        return String::new();
    }
    match decades as usize {
        0 => "0%".to_string(),
        1 => "90%".to_string(),
        decades => format!("99.{}%", "9".repeat(decades - 2)).replace(".%", "%"),
    }
}

fn nanoseconds_to_us(nanoseconds: u64) -> f64 {
    nanoseconds as f64 / 1000.0
}

#[cfg(test)]
mod tests {
    use super::*;

    use control_core::safety::CommandSource;

    type TestResult = Result<(), Box<dyn std::error::Error>>;

    /// A run of `n_cycles` cycles of `dt` seconds on the paper's trajectory: an error decaying inside an
    /// exponential band with a little chattering, a sinusoidal uncertainty and two observers converging to it.
    fn synthetic_records(n_cycles: u64, dt: f64) -> Result<Vec<CycleRecord>, Box<dyn std::error::Error>> {
        let trajectory = control_core::laws::trajectory();
        let mut records = Vec::new();
        for seq in 0..n_cycles {
            let time = seq as f64 * dt;
            let reference = trajectory.joint_reference(time)?;
            let chatter = if seq % 2 == 0 { 1.0 } else { -1.0 };
            let decay = (-5.0 * time).exp();
            let error: [f64; 3] = std::array::from_fn(|joint_idx| {
                (0.05 + 0.02 * joint_idx as f64) * decay + 2e-4 * chatter + 1e-3 * (3.0 * time).sin()
            });
            let band: [f64; 3] = std::array::from_fn(|joint_idx| (0.1 + 0.02 * joint_idx as f64) * decay + 0.005);
            let uncertainty: [f64; 3] =
                std::array::from_fn(|joint_idx| 2.0 * (time * (1.0 + joint_idx as f64)).sin() + 0.5 * joint_idx as f64);
            let estimate: [f64; 3] =
                std::array::from_fn(|joint_idx| uncertainty[joint_idx] * (1.0 - (-20.0 * time).exp()) + 0.01 * chatter);
            let shadow_estimate: [f64; 3] =
                std::array::from_fn(|joint_idx| uncertainty[joint_idx] * (1.0 - (-4.0 * time).exp()));
            let torque: [f64; 3] = std::array::from_fn(|joint_idx| {
                (5.0 - joint_idx as f64) * (time + joint_idx as f64).cos() + 0.3 * chatter
            });
            let mut position = reference.position;
            for (joint_idx, joint_error) in error.iter().enumerate() {
                position[joint_idx] += joint_error;
            }
            records.push(CycleRecord {
                seq,
                time,
                state: control_core::state::JointState { position, velocity: reference.velocity },
                reference,
                band_high: band.into(),
                band_low: band.map(|edge| -edge).into(),
                uncertainty: uncertainty.into(),
                estimate: estimate.into(),
                shadow_estimate: shadow_estimate.into(),
                torque: torque.into(),
                source: CommandSource::Controller,
                surface: error.into(),
                flags: 0,
            });
        }
        Ok(records)
    }

    /// A fresh directory for one test, removed by `cleanup`.
    fn test_directory(test_name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("supervisor-plots-{}-{test_name}", std::process::id()))
    }

    fn cleanup(dir: &Path) -> TestResult {
        if dir.exists() {
            std::fs::remove_dir_all(dir)?;
        }
        Ok(())
    }

    /// Checks that `path` is a non-empty SVG document that shows `title`.
    fn check_svg(path: &Path, title: &str) -> TestResult {
        let svg = std::fs::read_to_string(path)?;
        assert!(!svg.is_empty(), "{} is empty", path.display());
        assert!(svg.starts_with("<svg"), "{} does not start with <svg", path.display());
        assert!(svg.trim_end().ends_with("</svg>"), "{} is not closed", path.display());
        assert!(svg.contains(title), "{} lacks the title {title:?}", path.display());
        Ok(())
    }

    fn file_names(paths: &[PathBuf]) -> Vec<String> {
        paths.iter().filter_map(|path| path.file_name()).map(|name| name.to_string_lossy().into_owned()).collect()
    }

    #[test]
    fn run_figures_are_written_with_their_titles() -> TestResult {
        let dir = test_directory("run");
        cleanup(&dir)?;
        let records = synthetic_records(800, 1e-3)?;
        let run = RunSeries { label: "APPTMC", records: &records };
        let kinematics = control_core::laws::trajectory().kinematics;
        let written = write_run_figures(&dir, &run, "USOSMO", Some("TOSMO"), &kinematics)?;
        let expected = [
            ("fig04_observer_estimates.svg", "Fig. 4: lumped uncertainty"),
            ("fig05_observer_errors.svg", "Fig. 5: observer estimation error"),
            ("fig06_joint1_error.svg", "Fig. 6: joint 1 tracking error"),
            ("fig07_joint2_error.svg", "Fig. 7: joint 2 tracking error"),
            ("fig08_joint3_error.svg", "Fig. 8: joint 3 tracking error"),
            ("fig09_path_3d.svg", "Fig. 9: end-effector path"),
            ("fig10_xyz_errors.svg", "Fig. 10: end-effector X, Y, Z errors"),
            ("fig11_torques.svg", "Fig. 11: applied joint torques"),
        ];
        assert_eq!(file_names(&written), expected.map(|(name, _)| name.to_string()));
        for (path, (_, title)) in written.iter().zip(expected) {
            check_svg(path, title)?;
        }
        let estimates = std::fs::read_to_string(dir.join("fig04_observer_estimates.svg"))?;
        assert!(estimates.contains("USOSMO estimate (active)"));
        assert!(estimates.contains("TOSMO estimate (shadow)"));
        let joint_error = std::fs::read_to_string(dir.join("fig06_joint1_error.svg"))?;
        assert!(joint_error.contains("prescribed band"));
        assert!(joint_error.contains("zoom on the first 0.6 s"));
        cleanup(&dir)
    }

    #[test]
    fn run_figures_without_a_shadow_observer_or_a_known_uncertainty() -> TestResult {
        let dir = test_directory("run-no-shadow");
        cleanup(&dir)?;
        let mut records = synthetic_records(300, 1e-3)?;
        for record in &mut records {
            record.shadow_estimate = [f64::NAN; 3].into();
            record.uncertainty = [f64::NAN; 3].into();
            record.band_high = [f64::NAN; 3].into();
            record.band_low = [f64::NAN; 3].into();
        }
        let run = RunSeries { label: "SMC", records: &records };
        let kinematics = control_core::laws::trajectory().kinematics;
        let written = write_run_figures(&dir, &run, "TOSMO", None, &kinematics)?;
        assert_eq!(written.len(), 8);
        check_svg(&dir.join("fig04_observer_estimates.svg"), "Fig. 4")?;
        let estimates = std::fs::read_to_string(dir.join("fig04_observer_estimates.svg"))?;
        assert!(!estimates.contains("shadow"));
        cleanup(&dir)
    }

    #[test]
    fn a_single_cycle_of_zeros_still_draws() -> TestResult {
        let dir = test_directory("single-cycle");
        cleanup(&dir)?;
        let mut records = synthetic_records(1, 1e-3)?;
        for record in &mut records {
            record.state.position = record.reference.position;
            record.torque = [0.0; 3].into();
            record.estimate = record.uncertainty;
        }
        let run = RunSeries { label: "still", records: &records };
        let kinematics = control_core::laws::trajectory().kinematics;
        let written = write_run_figures(&dir, &run, "USOSMO", Some("TOSMO"), &kinematics)?;
        for path in &written {
            check_svg(path, "still")?;
        }
        let comparison = write_comparison_figures(&dir, &[run, run], &kinematics)?;
        assert_eq!(comparison.len(), 6);
        cleanup(&dir)
    }

    #[test]
    fn comparison_figures_are_written_with_their_titles() -> TestResult {
        let dir = test_directory("comparison");
        cleanup(&dir)?;
        let proposed = synthetic_records(600, 1e-3)?;
        let mut baseline = proposed.clone();
        for record in &mut baseline {
            record.state.position *= 1.002;
            record.torque *= 1.5;
        }
        let runs = [RunSeries { label: "APPTMC", records: &proposed }, RunSeries { label: "SMC", records: &baseline }];
        let kinematics = control_core::laws::trajectory().kinematics;
        let written = write_comparison_figures(&dir, &runs, &kinematics)?;
        let expected = [
            ("cmp_joint1_error.svg", "Joint 1 tracking error"),
            ("cmp_joint2_error.svg", "Joint 2 tracking error"),
            ("cmp_joint3_error.svg", "Joint 3 tracking error"),
            ("cmp_path_3d.svg", "End-effector paths vs reference"),
            ("cmp_xyz_errors.svg", "End-effector X, Y, Z errors"),
            ("cmp_torques.svg", "Applied joint torques"),
        ];
        assert_eq!(file_names(&written), expected.map(|(name, _)| name.to_string()));
        for (path, (_, title)) in written.iter().zip(expected) {
            check_svg(path, title)?;
        }
        let joint_error = std::fs::read_to_string(dir.join("cmp_joint1_error.svg"))?;
        assert!(joint_error.contains("prescribed band (APPTMC)"));
        assert!(joint_error.contains("SMC"));
        cleanup(&dir)
    }

    #[test]
    fn observer_convergence_is_written_on_a_log_axis() -> TestResult {
        let dir = test_directory("convergence");
        cleanup(&dir)?;
        let case = |rate: f64| -> Vec<(f64, f64)> {
            (0..500).map(|k| k as f64 * 1e-3).map(|time| (time, 10.0 * (-rate * time).exp() + 1e-5)).collect()
        };
        let mut with_gap = case(5.0);
        with_gap[100].1 = 0.0;
        with_gap[101].1 = f64::NAN;
        let cases = vec![("USOSMO e0=1".to_string(), case(30.0)), ("TOSMO e0=1".to_string(), with_gap)];
        let path = write_observer_convergence(&dir, &cases)?;
        check_svg(&path, "Observer convergence")?;
        let svg = std::fs::read_to_string(&path)?;
        assert!(svg.contains("USOSMO e0=1") && svg.contains("TOSMO e0=1"));
        cleanup(&dir)
    }

    #[test]
    fn percentile_plot_of_known_latencies() -> TestResult {
        let dir = test_directory("percentile");
        cleanup(&dir)?;
        create_directory(&dir)?;
        let mut cycle = Histogram::<u64>::new_with_bounds(1, 10_000_000, 3)?;
        // 9,990 cycles of 20 us and 10 of 400 us: the 99.9th percentile is the step.
        cycle.record_n(20_000, 9_990)?;
        cycle.record_n(400_000, 10)?;
        let mut wake = Histogram::<u64>::new_with_bounds(1, 10_000_000, 3)?;
        for latency_ns in 1..=1000_u64 {
            wake.record(latency_ns * 50)?;
        }
        let path = dir.join("latency.svg");
        let series = vec![("cycle".to_string(), cycle), ("wake-up".to_string(), wake)];
        write_percentile_plot(&path, "Cycle latency percentiles", &series)?;
        check_svg(&path, "Cycle latency percentiles")?;
        let svg = std::fs::read_to_string(&path)?;
        for label in ["90%", "99%", "99.9%", "99.99%", "99.999%", "latency (µs)", "max 400.", "wake-up"] {
            assert!(svg.contains(label), "the percentile plot lacks {label:?}");
        }
        cleanup(&dir)
    }

    #[test]
    fn empty_inputs_are_errors() -> TestResult {
        let dir = test_directory("empty");
        cleanup(&dir)?;
        let kinematics = control_core::laws::trajectory().kinematics;
        let run = RunSeries { label: "none", records: &[] };
        assert!(matches!(write_run_figures(&dir, &run, "USOSMO", None, &kinematics), Err(PlotError::EmptyRun { .. })));
        assert!(matches!(write_comparison_figures(&dir, &[], &kinematics), Err(PlotError::NoRuns)));
        assert!(matches!(write_observer_convergence(&dir, &[]), Err(PlotError::NoConvergenceCases)));
        let empty = Histogram::<u64>::new(3)?;
        let path = dir.join("latency.svg");
        assert!(matches!(
            write_percentile_plot(&path, "nothing", &[("empty".to_string(), empty)]),
            Err(PlotError::NoLatencySamples { .. })
        ));
        cleanup(&dir)
    }

    #[test]
    fn an_unwritable_figure_is_a_write_error() -> TestResult {
        let dir = test_directory("unwritable");
        cleanup(&dir)?;
        let mut histogram = Histogram::<u64>::new(3)?;
        histogram.record(1000)?;
        let path = dir.join("missing-subdirectory").join("latency.svg");
        let result = write_percentile_plot(&path, "latency", &[("cycle".to_string(), histogram)]);
        assert!(matches!(result, Err(PlotError::WriteFigure { .. })));
        cleanup(&dir)
    }

    #[test]
    fn percentile_axis_labels() {
        let check = |position: f64, expected: &str| assert_eq!(percentile_label(position), expected, "at {position}");
        check(0.0, "0%");
        check(1.0, "90%");
        check(2.0, "99%");
        check(3.0, "99.9%");
        check(4.0, "99.99%");
        check(5.0, "99.999%");
        check(2.5, "");
        let check_position = |quantile: f64, expected: f64| {
            assert!((percentile_axis_position(quantile) - expected).abs() < 1e-9, "at {quantile}");
        };
        check_position(0.0, 0.0);
        check_position(0.9, 1.0);
        check_position(0.999, 3.0);
    }

    #[test]
    fn decimation_keeps_extremes_and_bounds_the_point_count() {
        let points: Vec<(f64, f64)> =
            (0..100_000).map(|k| (k as f64, if k == 54_321 { 9.0 } else { (k as f64 * 0.01).sin() })).collect();
        let kept = decimate_min_max(&points, 4000);
        assert!(kept.len() <= 4001, "{} points kept", kept.len());
        assert!(kept.contains(&(54_321.0, 9.0)));
        assert!(kept.windows(2).all(|pair| pair[0].0 < pair[1].0));
        assert_eq!(kept.last(), points.last());
        let short = [(0.0, 1.0), (1.0, 2.0)];
        assert_eq!(decimate_min_max(&short, 4000), short.to_vec());
    }

    #[test]
    fn non_finite_samples_split_a_line() {
        let points = [(0.0, 1.0), (1.0, f64::NAN), (2.0, 2.0), (3.0, 3.0), (f64::NAN, 1.0), (5.0, f64::INFINITY)];
        assert_eq!(finite_segments(&points), vec![vec![(0.0, 1.0)], vec![(2.0, 2.0), (3.0, 3.0)]]);
    }

    #[test]
    fn tick_labels_fit_the_axis() {
        let check = |range: Range<f64>, value: f64, expected: &str| {
            assert_eq!(TickFormat::for_range(&range, 6).format(value), expected, "{value} on {range:?}");
        };
        check(-0.1..0.1, -1.4e-17, "0");
        check(-0.1..0.1, 0.05, "0.05");
        check(-2.0..2.0, -1.5, "-1.5");
        check(-2.0..2.0, 1.0, "1");
        check(0.0..20.0, 12.0, "12");
        check(0.0..1200.0, 400.0, "400");
        check(-3e-4..3e-4, 1e-4, "1.0e-4");
        check(-3e-4..3e-4, -2e-4, "-2.0e-4");
        check(0.0..5e4, 2e4, "2.0e4");
    }
}
