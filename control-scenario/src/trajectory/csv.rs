//! Joint trajectories from CSV: rows `t, q1, .., qN`, joined by a C2 cubic spline.
//!
//! Format: one row per sample, fields separated by commas, `#` starts a comment (to the end of the line),
//! blank lines are skipped, and the first row may be a header (a row whose first field is not a number).
//! Times are strictly increasing; every row has exactly N + 1 finite values.
//!
//! Interpolation: a cubic spline per joint through every row, clamped with zero velocity at the first and last
//! row ([`SplineEnds::Clamped`]). The table holds the first row before its time and the last row after its
//! time with zero velocity and acceleration, so position and velocity are continuous there; the acceleration
//! steps from the spline's end value to zero (a clamped spline fixes q', not q'', at its ends).

use std::path::Path;

use nalgebra::SVector;

use control_core::reference::spline::{JointSpline, SplineBuildError, SplineEnds};

/// A CSV text is not a joint trajectory. Lines and columns count from 1.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CsvParseError {
    #[error("line {line}: {found} columns, expected {expected} (t and {} joints)", expected - 1)]
    ColumnCount { line: usize, found: usize, expected: usize },
    #[error("line {line} column {column}: not a number")]
    NotANumber { line: usize, column: usize },
    #[error("line {line} column {column}: {value} is not finite")]
    NotFinite { line: usize, column: usize, value: f64 },
    #[error("line {line}: t = {time} is not after the previous {previous}")]
    TimeNotIncreasing { line: usize, time: f64, previous: f64 },
    #[error("{found} data rows, a trajectory needs at least 2")]
    TooFewRows { found: usize },
    #[error("the spline through the rows cannot be built: {0}")]
    Spline(#[from] SplineBuildError),
}

/// A CSV file could not be loaded as a joint trajectory.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CsvLoadError {
    #[error("cannot read {path}: {message}")]
    Io { path: String, message: String },
    #[error("{path}: {source}")]
    Parse { path: String, source: CsvParseError },
}

/// Parses CSV text into the C2 table described in the module doc.
pub fn parse_joint_csv<const N: usize>(text: &str) -> Result<JointSpline<N>, CsvParseError> {
    let expected = N + 1;
    let mut times = Vec::new();
    let mut samples = Vec::new();
    let mut seen_row = false;
    for (line_idx, raw) in text.lines().enumerate() {
        let line = line_idx + 1;
        let content = raw.split('#').next().unwrap_or("").trim();
        if content.is_empty() {
            continue;
        }
        let fields: Vec<&str> = content.split(',').map(str::trim).collect();
        let first_row = !seen_row;
        seen_row = true;
        if first_row && fields[0].parse::<f64>().is_err() {
            continue; // the header
        }
        if fields.len() != expected {
            return Err(CsvParseError::ColumnCount { line, found: fields.len(), expected });
        }
        let mut row = vec![0.0; expected];
        for (column_idx, field) in fields.iter().enumerate() {
            let column = column_idx + 1;
            let value: f64 = field.parse().map_err(|_| CsvParseError::NotANumber { line, column })?;
            if !value.is_finite() {
                return Err(CsvParseError::NotFinite { line, column, value });
            }
            row[column_idx] = value;
        }
        let time = row[0];
        if let Some(&previous) = times.last() {
            if time <= previous {
                return Err(CsvParseError::TimeNotIncreasing { line, time, previous });
            }
        }
        times.push(time);
        samples.push(SVector::<f64, N>::from_fn(|joint_idx, _| row[joint_idx + 1]));
    }
    if times.len() < 2 {
        return Err(CsvParseError::TooFewRows { found: times.len() });
    }
    let ends = SplineEnds::Clamped { start_velocity: SVector::zeros(), end_velocity: SVector::zeros() };
    Ok(JointSpline::from_knots(times, samples, ends)?)
}

/// Reads and parses a CSV file (see [`parse_joint_csv`]).
pub fn load_joint_csv<const N: usize>(path: &Path) -> Result<JointSpline<N>, CsvLoadError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| CsvLoadError::Io { path: path.display().to_string(), message: e.to_string() })?;
    parse_joint_csv(&text).map_err(|source| CsvLoadError::Parse { path: path.display().to_string(), source })
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector2;

    use super::*;
    use control_core::reference::test_support::{assert_c2_at, assert_derivatives_consistent};

    const GOOD: &str = "\
# a test trajectory
t, q1, q2
0.0, 0.0, 1.0
0.5, 0.2, 0.8   # a comment after a row

1.0, 0.5, 0.7
1.7, 0.4, 0.2
2.0, 0.1, 0.0
";

    #[test]
    fn spline_passes_every_row_and_is_c2() {
        let spline = parse_joint_csv::<2>(GOOD).expect("parses");
        let rows = [(0.0, [0.0, 1.0]), (0.5, [0.2, 0.8]), (1.0, [0.5, 0.7]), (1.7, [0.4, 0.2]), (2.0, [0.1, 0.0])];
        for (t, q) in rows {
            assert!((spline.joint_reference(t).position - Vector2::from(q)).norm() < 1e-14, "t = {t}");
        }
        for t in [0.5, 1.0, 1.7] {
            assert_c2_at(&|t| spline.joint_reference(t), t, 1e-8);
        }
        assert_derivatives_consistent(&|t| spline.joint_reference(t), 1e-5, 2.0 - 1e-5);
        // Zero velocity at both ends, then held.
        assert!(spline.joint_reference(1e-12).velocity.norm() < 1e-9);
        assert!(spline.joint_reference(2.0 - 1e-12).velocity.norm() < 1e-9);
        let after = spline.joint_reference(3.0);
        assert_eq!((after.position, after.velocity), (Vector2::new(0.1, 0.0), Vector2::zeros()));
    }

    #[test]
    fn a_file_without_header_parses() {
        assert!(parse_joint_csv::<1>("0, 1\n1, 2\n").is_ok());
    }

    #[test]
    fn bad_rows_name_line_and_column() {
        let cases: [(&str, &str); 7] = [
            ("t,a,b\n0,1,2\n0.5,1\n", "line 3: 2 columns, expected 3 (t and 2 joints)"),
            ("0,1,2\n0.5,1,2\n0.5,1,2\n", "line 3: t = 0.5 is not after the previous 0.5"),
            ("0,1,2\n1,1,x\n", "line 2 column 3: not a number"),
            ("t,a,b\n0,1,2\n1,inf,2\n", "line 3 column 2: inf is not finite"),
            ("# only a comment\n0,1,2\n", "1 data rows, a trajectory needs at least 2"),
            ("0,1,2\n1,,2\n", "line 2 column 2: not a number"),
            ("0,1,2\nt,a,b\n", "line 2 column 1: not a number"),
        ];
        for (text, expected) in cases {
            assert_eq!(parse_joint_csv::<2>(text).expect_err(text).to_string(), expected);
        }
        let seven = "t,q1,q2,q3,q4,q5,q6,q7\n0,0,0,0,0,0,0,0\n1,0,0,0,0,0,0,0\n\n\n\n1.5,0,0\n";
        assert_eq!(
            parse_joint_csv::<7>(seven).expect_err("short row").to_string(),
            "line 7: 3 columns, expected 8 (t and 7 joints)"
        );
    }

    #[test]
    fn a_missing_file_names_its_path() {
        let err = load_joint_csv::<2>(Path::new("/nonexistent/q.csv")).expect_err("missing");
        assert!(err.to_string().starts_with("cannot read /nonexistent/q.csv: "), "{err}");
    }
}
