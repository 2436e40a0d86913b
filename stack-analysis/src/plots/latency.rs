//! Latency percentile plots: the percentile p on a log scale of 1/(1 - p) against the latency in microseconds.

use std::path::Path;

use hdrhistogram::Histogram;
use plotters::prelude::*;

use super::draw::*;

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

/// The position of percentile `quantile` on the percentile axis: log10(1 / (1 - quantile)).
pub(super) fn percentile_axis_position(quantile: f64) -> f64 {
    (1.0 / (1.0 - quantile)).log10()
}

/// The label of a position on the percentile axis: 0 is 0 %, 1 is 90 %, 2 is 99 %, 3 is 99.9 %, ...
pub(super) fn percentile_label(position: f64) -> String {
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
