//! The figures of the paper's Section 4 (Figures 4-11), the controller comparison, the observer convergence
//! study and the latency percentile plots, written as SVG files with plotters.
//!
//! Every figure is drawn into a string first and written to disk in one call, so that an I/O failure comes back
//! as a typed error with the path instead of being swallowed by the backend's `Drop`. Long series are decimated
//! with a min/max-preserving rule (at most `MAX_POINTS_PER_LINE` points per line) so that chattering stays
//! visible while the files stay small. Non-finite samples (NaN marks "unknown" in the records) are skipped and
//! leave a gap in the line.
//!
//! [`paper`] has the paper's figures, [`latency`] the latency plots, `draw` what they share.

mod draw;
pub mod latency;
pub mod paper;

pub use draw::PlotError;
pub use latency::write_percentile_plot;
pub use paper::{write_comparison_figures, write_observer_convergence, write_run_figures, RunSeries};

#[cfg(test)]
mod tests {
    use std::ops::Range;
    use std::path::{Path, PathBuf};

    use control_core::metrics::CycleRecord;
    use hdrhistogram::Histogram;

    use super::draw::*;
    use super::latency::*;
    use super::paper::*;

    use control_core::safety::CommandSource;

    type TestResult = Result<(), Box<dyn std::error::Error>>;

    /// A run of `n_cycles` cycles of `dt` seconds on the paper's trajectory: an error decaying inside an
    /// exponential band with a little chattering, a sinusoidal uncertainty and two observers converging to it.
    fn synthetic_records(n_cycles: u64, dt: f64) -> Result<Vec<CycleRecord>, Box<dyn std::error::Error>> {
        let scenario = control_scenario::scenario::Scenario::preset("paper")?;
        let trajectory = control_scenario::laws::trajectory::<3>(&scenario)?;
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
            let reference = control_core::metrics::pad_reference(&reference);
            let mut position = reference.position;
            for (joint_idx, joint_error) in error.iter().enumerate() {
                position[joint_idx] += joint_error;
            }
            let pad = |v: [f64; 3]| control_core::pad(&nalgebra::Vector3::from(v));
            records.push(CycleRecord {
                seq,
                time,
                state: control_core::state::JointState { position, velocity: reference.velocity },
                reference,
                band_high: pad(band),
                band_low: pad(band.map(|edge| -edge)),
                uncertainty: pad(uncertainty),
                estimate: pad(estimate),
                shadow_estimate: pad(shadow_estimate),
                torque: pad(torque),
                source: CommandSource::Controller,
                surface: pad(error),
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
        let kinematics = control_scenario::laws::ArmView::of(&control_scenario::scenario::Scenario::preset("paper")?);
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
            record.shadow_estimate = control_core::Joints::repeat(f64::NAN);
            record.uncertainty = control_core::Joints::repeat(f64::NAN);
            record.band_high = control_core::Joints::repeat(f64::NAN);
            record.band_low = control_core::Joints::repeat(f64::NAN);
        }
        let run = RunSeries { label: "SMC", records: &records };
        let kinematics = control_scenario::laws::ArmView::of(&control_scenario::scenario::Scenario::preset("paper")?);
        let written = write_run_figures(&dir, &run, "TOSMO", None, &kinematics)?;
        assert_eq!(written.len(), 8);
        check_svg(&dir.join("fig04_observer_estimates.svg"), "Fig. 4")?;
        let estimates = std::fs::read_to_string(dir.join("fig04_observer_estimates.svg"))?;
        assert!(!estimates.contains("shadow"));
        cleanup(&dir)
    }

    /// Only the paper's three-joint arm numbers its joint-error figures as the paper does (6-8): a 7-joint
    /// arm's joint 7 is not the paper's Fig. 12.
    #[test]
    fn joint_error_figures_carry_paper_numbers_only_on_the_paper_arm() {
        assert_eq!(
            joint_error_figure(3, 2),
            ("fig08_joint3_error.svg".to_owned(), "Fig. 8: joint 3 tracking error and prescribed band".to_owned())
        );
        for joint_idx in 0..7 {
            let (file, title) = joint_error_figure(7, joint_idx);
            assert_eq!(file, format!("joint{}_error.svg", joint_idx + 1));
            assert!(!title.contains("Fig."), "{title}");
        }
        assert_eq!(joint_error_figure(7, 6).1, "Joint 7 tracking error and prescribed band");
    }

    #[test]
    fn a_single_cycle_of_zeros_still_draws() -> TestResult {
        let dir = test_directory("single-cycle");
        cleanup(&dir)?;
        let mut records = synthetic_records(1, 1e-3)?;
        for record in &mut records {
            record.state.position = record.reference.position;
            record.torque = control_core::Joints::zeros();
            record.estimate = record.uncertainty;
        }
        let run = RunSeries { label: "still", records: &records };
        let kinematics = control_scenario::laws::ArmView::of(&control_scenario::scenario::Scenario::preset("paper")?);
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
        let kinematics = control_scenario::laws::ArmView::of(&control_scenario::scenario::Scenario::preset("paper")?);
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
        let kinematics = control_scenario::laws::ArmView::of(&control_scenario::scenario::Scenario::preset("paper")?);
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
