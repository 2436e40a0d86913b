//! The `[run]` and `[metrics]` sections: duration, period and cycle count, and where the measures start.

use control_core::metrics::MetricsWindow;

use super::check::{check, invalid, non_negative, positive};
use super::{MetricsSection, RunSection, ScenarioLoadError, UNTIL_STOPPED_CYCLES};

/// The run's timing.
pub(super) struct RunValues {
    /// s; infinite for a run until stopped.
    pub duration: f64,
    pub dt: f64,
    pub cycles: u64,
}

/// The `[run]` section checked: a positive duration (or `inf`), dt in (0, 0.01] s, 1 to 1e9 cycles.
pub(super) fn run(r: &RunSection) -> Result<RunValues, ScenarioLoadError> {
    // `inf`: the run goes on until it is stopped.
    let duration = if r.duration == f64::INFINITY {
        f64::INFINITY
    } else {
        check("run.duration", r.duration, positive, "must be positive, or inf to run until stopped")?
    };
    let dt = check("run.dt", r.dt, |v| v > 0.0 && v <= 0.01, "must be in (0, 0.01] s")?;
    let cycles_f = if duration.is_infinite() { UNTIL_STOPPED_CYCLES as f64 } else { (duration / dt).round() };
    if duration.is_finite() && (cycles_f < 1.0 || cycles_f > 1e9) {
        return Err(invalid("run.duration", duration, "must span between 1 and 1e9 cycles of run.dt"));
    }
    let cycles = if duration.is_infinite() { UNTIL_STOPPED_CYCLES } else { cycles_f as u64 };
    Ok(RunValues { duration, dt, cycles })
}

/// The `[metrics]` section checked.
pub(super) fn metrics(m: &MetricsSection) -> Result<MetricsWindow, ScenarioLoadError> {
    // A run shorter than these has no samples in the window; its figures are then null, not an error.
    check("metrics.rmse_from", m.rmse_from, non_negative, "must not be negative")?;
    check("metrics.chattering_from", m.chattering_from, non_negative, "must not be negative")?;
    check("metrics.observer_threshold", m.observer_threshold, positive, "must be positive")?;
    Ok(MetricsWindow {
        rmse_from: m.rmse_from,
        chattering_from: m.chattering_from,
        observer_threshold: m.observer_threshold,
    })
}
