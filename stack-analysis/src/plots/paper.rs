//! The figures of the paper's Section 4 (Figures 4-11), the controller comparison and the observer convergence
//! study.

use std::ops::Range;
use std::path::{Path, PathBuf};

use control_core::metrics::CycleRecord;
use control_scenario::laws::ArmView;
use plotters::prelude::*;

use super::draw::*;

/// Length of the zoom on the start of a run in Figures 6-8 (s).
const ZOOM_DURATION_S: f64 = 0.6;

/// Fraction of the run after which the observer-error zoom of Figure 5 starts.
const TRANSIENT_FRACTION: f64 = 0.1;

/// The records of one run and the name its lines carry in legends and captions.
#[derive(Debug, Clone, Copy)]
pub struct RunSeries<'a> {
    pub label: &'a str,
    pub records: &'a [CycleRecord],
}

/// The file name and title of joint `joint_idx`'s tracking-error figure on an arm of `n_joints`: Figures 6-8 on
/// the paper's three-joint arm; on another arm no figure number (the paper has none for its joints, and its
/// Fig. 12 is another figure).
pub fn joint_error_figure(n_joints: usize, joint_idx: usize) -> (String, String) {
    let joint = joint_idx + 1;
    if n_joints == 3 {
        let number = 6 + joint_idx;
        (
            format!("fig{number:02}_joint{joint}_error.svg"),
            format!("Fig. {number}: joint {joint} tracking error and prescribed band"),
        )
    } else {
        (format!("joint{joint}_error.svg"), format!("Joint {joint} tracking error and prescribed band"))
    }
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
    arm: &ArmView,
) -> Result<Vec<PathBuf>, PlotError> {
    let records = run.records;
    if records.is_empty() {
        return Err(PlotError::EmptyRun { label: run.label.to_string() });
    }
    create_directory(dir)?;
    let mut written = Vec::new();
    let shadow_label = shadow_observer.unwrap_or("shadow observer");

    // Figure 4: the true lumped uncertainty and the two estimates, one panel per joint.
    let panels: Vec<Panel> = (0..arm.n_joints())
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
    for joint_idx in 0..arm.n_joints() {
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
    for joint_idx in 0..arm.n_joints() {
        let mut lines = band_lines(records, joint_idx, "prescribed band");
        lines.push(Line::new(
            format!("p{0} − pd{0}", joint_idx + 1),
            time_series(records, |record| record.position_error()[joint_idx]),
            LineStyle::solid(SERIES_COLORS[0], 1),
        ));
        let (file, title) = joint_error_figure(arm.n_joints(), joint_idx);
        let path = dir.join(file);
        let caption = format!("{title} — {}", run.label);
        write_error_with_zoom(&path, &caption, lines, (start_s, end_s))?;
        written.push(path);
    }

    // Figure 9: the end-effector path against the reference.
    let reference_path = tip_path(records, arm, PathSource::Reference);
    let actual_path = tip_path(records, arm, PathSource::Measured);
    let path = dir.join("fig09_path_3d.svg");
    let caption = format!("Fig. 9: end-effector path vs reference — {}", run.label);
    write_path_figure(&path, &caption, &reference_path, &[(run.label.to_string(), actual_path)])?;
    written.push(path);

    // Figure 10: the Cartesian errors of the end effector.
    let cartesian_errors = cartesian_error_series(records, arm);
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
    let panels: Vec<Panel> = (0..arm.n_joints())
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
pub fn write_comparison_figures(dir: &Path, runs: &[RunSeries], arm: &ArmView) -> Result<Vec<PathBuf>, PlotError> {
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

    for joint_idx in 0..arm.n_joints() {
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

    let reference_path = tip_path(first_run.records, arm, PathSource::Reference);
    let actual_paths: Vec<(String, Vec<[f64; 3]>)> =
        runs.iter().map(|run| (run.label.to_string(), tip_path(run.records, arm, PathSource::Measured))).collect();
    let path = dir.join("cmp_path_3d.svg");
    write_path_figure(&path, "End-effector paths vs reference: controller comparison", &reference_path, &actual_paths)?;
    written.push(path);

    let run_errors: Vec<[Vec<(f64, f64)>; 3]> =
        runs.iter().map(|run| cartesian_error_series(run.records, arm)).collect();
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

    let panels: Vec<Panel> = (0..arm.n_joints())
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

/// Names of the Cartesian axes, in order.
const AXIS_NAMES: [&str; 3] = ["X", "Y", "Z"];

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
fn tip_path(records: &[CycleRecord], arm: &ArmView, source: PathSource) -> Vec<[f64; 3]> {
    records
        .iter()
        .map(|record| {
            let joint_position = match source {
                PathSource::Measured => &record.state.position,
                PathSource::Reference => &record.reference.position,
            };
            let tip = arm.tip_position(joint_position);
            [tip[0], tip[1], tip[2]]
        })
        .filter(|tip| tip.iter().all(|coordinate| coordinate.is_finite()))
        .collect()
}

/// The X, Y, Z errors X(p) - X(pd) of the end effector over time (m).
fn cartesian_error_series(records: &[CycleRecord], arm: &ArmView) -> [Vec<(f64, f64)>; 3] {
    let mut errors: [Vec<(f64, f64)>; 3] = Default::default();
    for record in records {
        let actual = arm.tip_position(&record.state.position);
        let desired = arm.tip_position(&record.reference.position);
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
