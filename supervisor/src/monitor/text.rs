//! A status as plain-text tables (`supervisor monitor --once`), and the value formats the terminal UI shares.

use std::fmt::Write;

use stack_telemetry::live::{HoldsByCause, JointStatus, LiveStatus, MissesByCause, WindowPercentiles};

/// `12.3 / 20.0 s`, or `12.3 s, until stopped`.
pub fn elapsed_text(status: &LiveStatus) -> String {
    match status.duration_s {
        Some(duration) => format!("{:.1} / {duration:.1} s", status.elapsed_s),
        None => format!("{:.1} s, until stopped", status.elapsed_s),
    }
}

/// The verdict so far: `PASS`, `FAIL`, or `-` before anything was judged; and the failed checks.
pub fn verdict_text(status: &LiveStatus) -> (&'static str, &[String]) {
    let verdict = &status.verdict;
    if verdict.pass {
        ("PASS", &verdict.failures)
    } else if verdict.failures.is_empty() && status.cycles_recorded == 0 {
        ("-", &verdict.failures)
    } else {
        ("FAIL", &verdict.failures)
    }
}

/// End-to-end p99 over the last second, e.g. `84 us`; `-` when the window saw no cycle.
#[cfg(feature = "tui")]
pub fn e2e_p99_text(status: &LiveStatus) -> String {
    status.e2e_p99_last_1s().map_or_else(|| "-".to_string(), |p99| format!("{p99:.0} us"))
}

/// p50, p99, p99.9 and max of a window (us), `-` each when it saw no sample.
pub fn window_cells(window: &WindowPercentiles) -> [String; 4] {
    if window.count == 0 {
        return ["-", "-", "-", "-"].map(String::from);
    }
    [window.p50, window.p99, window.p99_9, window.max].map(|v| format!("{v:.1}"))
}

/// How much of its band a joint's error uses: |error| over the band on the error's side (1 at the band's edge,
/// above 1 outside it); `None` when the cycle had no band.
pub fn band_use(joint: &JointStatus) -> Option<f64> {
    let (upper, lower) = (joint.band_upper?, joint.band_lower?);
    let side = if joint.error >= 0.0 { upper } else { -lower };
    (side > 0.0 && joint.error.is_finite()).then(|| joint.error.abs() / side)
}

/// The band as `[low, high]`, or `-`.
pub fn band_text(joint: &JointStatus) -> String {
    match (joint.band_lower, joint.band_upper) {
        (Some(low), Some(high)) => format!("[{low:+.2e}, {high:+.2e}]"),
        _ => "-".into(),
    }
}

/// Seconds as `12.3 s`, `4 min 05 s` or `2 h 03 min`.
pub fn uptime_text(seconds: f64) -> String {
    if seconds < 60.0 {
        return format!("{seconds:.1} s");
    }
    let whole = seconds as u64;
    if whole < 3600 {
        format!("{} min {:02} s", whole / 60, whole % 60)
    } else {
        format!("{} h {:02} min", whole / 3600, (whole % 3600) / 60)
    }
}

/// Missed cycles: the total first, then by cause.
pub fn miss_causes(m: &MissesByCause) -> [(&'static str, u64); 5] {
    [
        ("deadline misses", m.total),
        ("late plant wake-up", m.plant_wakeup),
        ("vCPU away", m.vcpu_away),
        ("injected", m.injected),
        ("stack", m.stack),
    ]
}

/// Held and repeated cycles: the total of holds first, then by cause.
pub fn hold_causes(h: &HoldsByCause) -> [(&'static str, u64); 6] {
    [
        ("holds", h.total),
        ("deadline", h.deadline),
        ("invalid", h.invalid),
        ("latched", h.latched),
        ("plant watchdog", h.plant_watchdog),
        ("repeated last command", h.repeat_last),
    ]
}

/// The name of joint `idx`: the status's, or `j<idx+1>`.
pub fn joint_name(status: &LiveStatus, idx: usize) -> String {
    status.joint_names.get(idx).cloned().unwrap_or_else(|| format!("j{}", idx + 1))
}

/// The whole status as plain-text tables.
pub fn status_text(status: &LiveStatus) -> String {
    let mut out = String::new();
    // Writing to a String cannot fail.
    let _ = write_status(&mut out, status);
    out.lines().map(|line| format!("{}\n", line.trim_end())).collect()
}

fn write_status(out: &mut String, s: &LiveStatus) -> std::fmt::Result {
    writeln!(out, "run {} on {} (supervisor pid {}), {}", s.run_tag, s.host, s.pid, s.out_dir)?;
    writeln!(out, "arm {} | controller {} | observer {} | mode {}", s.arm, s.controller, s.observer, s.mode)?;
    writeln!(
        out,
        "state {} | elapsed {} | seq {} | cycles recorded {}, lost {}, telemetry overflow {}, degraded {}, band \
         violations {}",
        s.state,
        elapsed_text(s),
        s.seq,
        s.cycles_recorded,
        s.lost_cycles,
        s.telemetry_overflow,
        s.degraded_cycles,
        s.band_violations
    )?;
    let (verdict, failures) = verdict_text(s);
    writeln!(out, "verdict {verdict}")?;
    for failure in failures {
        writeln!(out, "  {failure}")?;
    }
    writeln!(out)?;
    writeln!(out, "{:<12} {:>8} {:<10} {:>14} {:>8}", "children", "pid", "state", "up", "restarts")?;
    for child in &s.children {
        let pid = if child.pid == 0 { "-".to_string() } else { child.pid.to_string() };
        writeln!(
            out,
            "  {:<10} {pid:>8} {:<10} {:>14} {:>8}",
            child.name,
            child.state,
            uptime_text(child.uptime_s),
            child.restarts
        )?;
    }
    writeln!(out)?;
    write!(out, "{:<26}", "latency (us)")?;
    for window in ["last 1 s", "last 10 s", "last 60 s"] {
        write!(out, " | {window:<35}")?;
    }
    writeln!(out)?;
    write!(out, "{:<26}", "")?;
    for _ in 0..3 {
        write!(out, " | {:>8} {:>8} {:>8} {:>8}", "p50", "p99", "p99.9", "max")?;
    }
    writeln!(out)?;
    if s.latency.is_empty() {
        writeln!(out, "  (none yet)")?;
    }
    for hop in &s.latency {
        write!(out, "  {:<24}", hop.name)?;
        for window in [&hop.last_1s, &hop.last_10s, &hop.last_60s] {
            let [p50, p99, p999, max] = window_cells(window);
            write!(out, " | {p50:>8} {p99:>8} {p999:>8} {max:>8}")?;
        }
        writeln!(out)?;
    }
    writeln!(out)?;
    for causes in [&miss_causes(&s.misses)[..], &hold_causes(&s.holds)[..]] {
        let [(total_name, total), by_cause @ ..] = causes else { continue };
        let by_cause: Vec<String> = by_cause.iter().map(|(name, count)| format!("{name} {count}")).collect();
        writeln!(out, "{total_name} {total} ({})", by_cause.join(", "))?;
    }
    writeln!(out)?;
    writeln!(
        out,
        "{:<12} {:>11} {:>11} {:>11} {:>22} {:>6} {:>10} {:>10} {:>9}",
        "joints", "position", "reference", "error", "band", "use", "max error", "RMSE", "torque"
    )?;
    if s.joints.is_empty() {
        writeln!(out, "  (none yet)")?;
    }
    for (idx, joint) in s.joints.iter().enumerate() {
        let band_use = band_use(joint).map_or_else(|| "-".to_string(), |u| format!("{:.0}%", u * 100.0));
        writeln!(
            out,
            "  {:<10} {:>11.5} {:>11.5} {:>+11.3e} {:>22} {band_use:>6} {:>10.3e} {:>10.3e} {:>+9.3}",
            joint_name(s, idx),
            joint.position,
            joint.reference,
            joint.error,
            band_text(joint),
            joint.max_error,
            joint.rmse,
            joint.torque
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use stack_telemetry::live::{ChildStatus, LiveVerdict};

    #[test]
    fn band_use_measures_the_error_against_its_side_of_the_band() {
        let joint = |error, band: Option<(f64, f64)>| JointStatus {
            error,
            band_lower: band.map(|b| b.0),
            band_upper: band.map(|b| b.1),
            ..JointStatus::default()
        };
        let cases = [
            (joint(0.5e-3, Some((-2e-3, 1e-3))), Some(0.5)),
            (joint(-1e-3, Some((-2e-3, 1e-3))), Some(0.5)),
            (joint(3e-3, Some((-2e-3, 1e-3))), Some(3.0)),
            (joint(1e-3, None), None),
            (joint(f64::NAN, Some((-1.0, 1.0))), None),
        ];
        for (joint, expected) in cases {
            let found = band_use(&joint);
            assert!(
                match (found, expected) {
                    (Some(a), Some(b)) => (a - b).abs() < 1e-12,
                    (a, b) => a == b,
                },
                "{joint:?}: {found:?}"
            );
        }
    }

    #[test]
    fn the_text_names_the_run_its_children_and_its_verdict() {
        let mut status = LiveStatus {
            run_tag: "ax-1".into(),
            state: "running".into(),
            duration_s: Some(20.0),
            elapsed_s: 2.5,
            children: vec![ChildStatus {
                name: "plant".into(),
                pid: 42,
                state: "running".into(),
                uptime_s: 75.0,
                restarts: 1,
            }],
            ..LiveStatus::default()
        };
        let text = status_text(&status);
        assert!(text.contains("run ax-1"), "{text}");
        assert!(text.contains("state running | elapsed 2.5 / 20.0 s"), "{text}");
        assert!(text.contains("verdict -"), "{text}");
        assert!(text.lines().any(|l| l.contains("plant") && l.contains("42") && l.contains("1 min 15 s")), "{text}");
        status.cycles_recorded = 10;
        status.verdict = LiveVerdict { pass: false, failures: vec!["lost_cycles = 2 > 0".into()] };
        let text = status_text(&status);
        assert!(text.contains("verdict FAIL\n  lost_cycles = 2 > 0"), "{text}");
    }
}
