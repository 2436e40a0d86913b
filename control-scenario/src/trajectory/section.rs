//! The `[trajectory]` section of a scenario file, and its validation into a [`TrajectorySpec`].
//!
//! ```toml
//! [trajectory]
//! kind = "circle"            # paper | circle | lemniscate | waypoints | csv | hold
//! center = [0.5, 0.0, 0.5]   # m
//! radius = 0.1               # m
//! u = [0.0, 1.0, 0.0]        # unit, orthogonal to v
//! v = [0.0, 0.0, 1.0]
//! period = 4.0               # s
//! phase = 0.0                # rad, optional
//! ```
//! A lemniscate has `center, a, b, u, v, period`; waypoints have `space = "joint" | "cartesian"`, `times` (s)
//! and `points` (one list per time: N joint angles or 3 coordinates); csv has `file`, relative to the
//! scenario file's directory; hold has `position` (N joint angles, rad): the reference stays there, at rest,
//! until a command moves it. Unknown keys are refused in every kind.

use std::path::Path;

use nalgebra::{SVector, Vector3};
use serde::{Deserialize, Serialize};

use control_core::reference::joint_trajectory::{CartesianPath, TrajectorySpec};
use control_core::reference::path::{CartesianPathError, Circle, Lemniscate, PLANE_TOLERANCE};
use control_core::reference::waypoints::{Waypoints, WaypointsBuildError};

use super::csv::{load_joint_csv, CsvLoadError};

/// The space waypoints are given in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WaypointSpace {
    /// Joint angles (rad), one per joint.
    Joint,
    /// Tip positions (m) in the base frame.
    Cartesian,
}

/// The `[trajectory]` section as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum TrajectorySection {
    /// The paper's Eq. (32).
    Paper {},
    Circle {
        center: [f64; 3],
        radius: f64,
        u: [f64; 3],
        v: [f64; 3],
        period: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        phase: Option<f64>,
    },
    Lemniscate {
        center: [f64; 3],
        a: f64,
        b: f64,
        u: [f64; 3],
        v: [f64; 3],
        period: f64,
    },
    Waypoints {
        space: WaypointSpace,
        times: Vec<f64>,
        points: Vec<Vec<f64>>,
    },
    Csv {
        file: String,
    },
    /// Regulation at one posture: the reference stays at `position`, at rest.
    Hold {
        position: Vec<f64>,
    },
}

/// A `[trajectory]` section is not valid. Every variant names the key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectorySectionError {
    #[error("scenario key `{key}` = {value}: {reason}")]
    Invalid { key: String, value: String, reason: String },
    #[error("scenario key `trajectory.points[{index}]` has {found} values, {expected}")]
    PointLength { index: usize, found: usize, expected: String },
    #[error("scenario key `trajectory.file` = \"{file}\": {source}")]
    Csv { file: String, source: CsvLoadError },
}

impl TrajectorySectionError {
    /// The scenario key at fault (`trajectory.radius`, `trajectory.points[2]`, ...).
    pub fn key(&self) -> String {
        match self {
            Self::Invalid { key, .. } => key.clone(),
            Self::PointLength { index, .. } => format!("trajectory.points[{index}]"),
            Self::Csv { .. } => "trajectory.file".to_owned(),
        }
    }
}

fn invalid(key: String, value: impl core::fmt::Display, reason: impl Into<String>) -> TrajectorySectionError {
    TrajectorySectionError::Invalid { key, value: value.to_string(), reason: reason.into() }
}

fn path_error(error: CartesianPathError) -> TrajectorySectionError {
    let key = |field: &str| format!("trajectory.{field}");
    match error {
        CartesianPathError::NotFinite { field, value } => invalid(key(field), value, "must be a finite number"),
        CartesianPathError::NotPositive { field, value } => invalid(key(field), value, "must be positive"),
        CartesianPathError::NotUnit { field, norm } => invalid(
            key(field),
            format!("a vector of length {norm}"),
            format!("must be a unit vector (length 1 within {PLANE_TOLERANCE})"),
        ),
        CartesianPathError::NotOrthogonal { dot } => invalid(
            key("v"),
            format!("a vector with u . v = {dot}"),
            format!("must be orthogonal to trajectory.u (within {PLANE_TOLERANCE})"),
        ),
    }
}

fn waypoints_error(error: WaypointsBuildError) -> TrajectorySectionError {
    match error {
        WaypointsBuildError::Empty => invalid("trajectory.times".to_owned(), "[]", "must list at least one time"),
        WaypointsBuildError::LengthMismatch { times, points } => invalid(
            "trajectory.points".to_owned(),
            format!("{points} points"),
            format!("expected one per time ({times})"),
        ),
        WaypointsBuildError::BadTime { index, time } => {
            invalid(format!("trajectory.times[{index}]"), time, "must be finite and not negative")
        }
        WaypointsBuildError::TimesNotIncreasing { index, time, previous } => {
            invalid(format!("trajectory.times[{index}]"), time, format!("must be after the previous time {previous}"))
        }
        WaypointsBuildError::PointNotFinite { index, coordinate, value } => {
            invalid(format!("trajectory.points[{index}][{coordinate}]"), value, "must be a finite number")
        }
    }
}

/// The points as fixed-size vectors of D values; `expected` says what D is, for the error.
fn fixed_points<const D: usize>(
    points: &[Vec<f64>],
    expected: &str,
) -> Result<Vec<SVector<f64, D>>, TrajectorySectionError> {
    points
        .iter()
        .enumerate()
        .map(|(index, point)| {
            if point.len() != D {
                return Err(TrajectorySectionError::PointLength {
                    index,
                    found: point.len(),
                    expected: expected.to_owned(),
                });
            }
            Ok(SVector::from_column_slice(point))
        })
        .collect()
}

impl TrajectorySection {
    /// Validates the section into domain types for an arm of N joints. A `csv` file is read here, relative to
    /// `base_dir` (the scenario file's directory).
    pub fn validate<const N: usize>(&self, base_dir: &Path) -> Result<TrajectorySpec<N>, TrajectorySectionError> {
        Ok(match self {
            Self::Paper {} => TrajectorySpec::Paper,
            Self::Circle { center, radius, u, v, period, phase } => {
                let circle = Circle::new(
                    Vector3::from(*center),
                    *radius,
                    Vector3::from(*u),
                    Vector3::from(*v),
                    *period,
                    phase.unwrap_or(0.0),
                )
                .map_err(path_error)?;
                TrajectorySpec::Cartesian(CartesianPath::Circle(circle))
            }
            Self::Lemniscate { center, a, b, u, v, period } => {
                let lemniscate =
                    Lemniscate::new(Vector3::from(*center), *a, *b, Vector3::from(*u), Vector3::from(*v), *period)
                        .map_err(path_error)?;
                TrajectorySpec::Cartesian(CartesianPath::Lemniscate(lemniscate))
            }
            Self::Waypoints { space: WaypointSpace::Joint, times, points } => {
                let points = fixed_points::<N>(points, &format!("the arm has {N} joints"))?;
                TrajectorySpec::JointWaypoints(Waypoints::new(times.clone(), points).map_err(waypoints_error)?)
            }
            Self::Waypoints { space: WaypointSpace::Cartesian, times, points } => {
                let points = fixed_points::<3>(points, "a Cartesian point has 3")?;
                let waypoints = Waypoints::new(times.clone(), points).map_err(waypoints_error)?;
                TrajectorySpec::Cartesian(CartesianPath::Waypoints(waypoints))
            }
            Self::Csv { file } => {
                let table = load_joint_csv::<N>(&base_dir.join(file))
                    .map_err(|source| TrajectorySectionError::Csv { file: file.clone(), source })?;
                TrajectorySpec::JointTable(table)
            }
            Self::Hold { position } => {
                if position.len() != N {
                    let found = format!("{} values", position.len());
                    return Err(invalid(
                        "trajectory.position".to_owned(),
                        found,
                        format!("expected one per joint ({N})"),
                    ));
                }
                if let Some((joint, value)) = position.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                    return Err(invalid(format!("trajectory.position[{joint}]"), value, "must be a finite number"));
                }
                let point = SVector::<f64, N>::from_column_slice(position);
                TrajectorySpec::JointWaypoints(Waypoints::new(vec![0.0], vec![point]).map_err(waypoints_error)?)
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct File {
        trajectory: TrajectorySection,
    }

    fn parse(text: &str) -> Result<TrajectorySection, String> {
        toml::from_str::<File>(text).map(|f| f.trajectory).map_err(|e| e.to_string())
    }

    fn validate<const N: usize>(text: &str) -> Result<TrajectorySpec<N>, String> {
        parse(text)?.validate::<N>(Path::new("/nonexistent/scenarios")).map_err(|e| e.to_string())
    }

    const CIRCLE: &str = "[trajectory]\nkind = \"circle\"\ncenter = [0.5, 0.0, 0.5]\nradius = 0.1\n\
                          u = [0.0, 1.0, 0.0]\nv = [0.0, 0.0, 1.0]\nperiod = 4.0\n";

    #[test]
    fn every_kind_parses_and_validates() {
        type Check = fn(&TrajectorySpec<7>) -> bool;
        let cases: [(&str, Check); 7] = [
            ("[trajectory]\nkind = \"paper\"\n", |s| matches!(s, TrajectorySpec::Paper)),
            (CIRCLE, |s| matches!(s, TrajectorySpec::Cartesian(CartesianPath::Circle(_)))),
            (
                "[trajectory]\nkind = \"lemniscate\"\ncenter = [0.5, 0.0, 0.5]\na = 0.2\nb = 0.1\n\
                 u = [0.0, 1.0, 0.0]\nv = [0.0, 0.0, 1.0]\nperiod = 6.0\n",
                |s| matches!(s, TrajectorySpec::Cartesian(CartesianPath::Lemniscate(_))),
            ),
            (
                "[trajectory]\nkind = \"waypoints\"\nspace = \"joint\"\ntimes = [0.0, 2.0]\n\
                 points = [[0, 0, 0, 0, 0, 0, 0], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]]\n",
                |s| matches!(s, TrajectorySpec::JointWaypoints(w) if w.points()[1][6] == 0.7),
            ),
            (
                "[trajectory]\nkind = \"waypoints\"\nspace = \"cartesian\"\ntimes = [1.0, 2.0]\n\
                 points = [[0.5, 0.0, 0.5], [0.6, 0.1, 0.4]]\n",
                |s| matches!(s, TrajectorySpec::Cartesian(CartesianPath::Waypoints(_))),
            ),
            (
                &format!("{CIRCLE}phase = 1.5\n"),
                |s| matches!(s, TrajectorySpec::Cartesian(CartesianPath::Circle(c)) if c.at(0.0).position.z > 0.59),
            ),
            (
                "[trajectory]\nkind = \"hold\"\nposition = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]\n",
                |s| matches!(s, TrajectorySpec::JointWaypoints(w) if w.points().len() == 1 && w.points()[0][6] == 0.7),
            ),
        ];
        for (text, check) in cases {
            let spec = validate::<7>(text).unwrap_or_else(|e| panic!("{text}: {e}"));
            assert!(check(&spec), "{text}: {spec:?}");
        }
    }

    #[test]
    fn unknown_keys_are_refused_in_every_kind() {
        let cases = [
            "[trajectory]\nkind = \"paper\"\nradius = 1.0\n",
            &format!("{CIRCLE}radius_m = 0.1\n"),
            "[trajectory]\nkind = \"csv\"\nfile = \"q.csv\"\nfiles = \"x\"\n",
            "[trajectory]\nkind = \"waypoints\"\nspace = \"joint\"\ntimes = [0.0]\npoints = [[0.0]]\nspeed = 1\n",
            "[trajectory]\nkind = \"hold\"\nposition = [0.0]\nduration = 1\n",
        ];
        for text in cases {
            let err = parse(text).expect_err(text);
            assert!(err.contains("unknown field"), "{text}: {err}");
        }
        let err = parse("[trajectory]\nkind = \"spiral\"\n").expect_err("unknown kind");
        assert!(err.contains("unknown variant `spiral`"), "{err}");
        let err = parse("[trajectory]\nkind = \"waypoints\"\nspace = \"polar\"\ntimes = []\npoints = []\n")
            .expect_err("unknown space");
        assert!(err.contains("unknown variant `polar`"), "{err}");
    }

    #[test]
    fn bad_values_name_the_key() {
        let circle_with =
            |key: &str, value: &str| {
                CIRCLE
                    .lines()
                    .map(|line| {
                        if line.starts_with(&format!("{key} =")) {
                            format!("{key} = {value}")
                        } else {
                            line.to_owned()
                        }
                    })
                    .collect::<Vec<_>>()
                    .join("\n")
            };
        let cases: Vec<(String, &str)> = vec![
            (circle_with("radius", "-0.1"), "scenario key `trajectory.radius` = -0.1: must be positive"),
            (circle_with("period", "0.0"), "scenario key `trajectory.period` = 0: must be positive"),
            (circle_with("radius", "nan"), "scenario key `trajectory.radius` = NaN: must be a finite number"),
            (
                circle_with("u", "[0.0, 2.0, 0.0]"),
                "scenario key `trajectory.u` = a vector of length 2: must be a unit vector (length 1 within 0.000000001)",
            ),
            (
                circle_with("v", "[0.0, 1.0, 0.0]"),
                "scenario key `trajectory.v` = a vector with u . v = 1: must be orthogonal to trajectory.u (within 0.000000001)",
            ),
            (
                "[trajectory]\nkind = \"waypoints\"\nspace = \"joint\"\ntimes = [0.0, 1.0, 2.0]\n\
                 points = [[0, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]]\n"
                    .to_owned(),
                "scenario key `trajectory.points[2]` has 6 values, the arm has 7 joints",
            ),
            (
                "[trajectory]\nkind = \"waypoints\"\nspace = \"cartesian\"\ntimes = [0.0, 1.0]\n\
                 points = [[0, 0, 0], [0, 0]]\n"
                    .to_owned(),
                "scenario key `trajectory.points[1]` has 2 values, a Cartesian point has 3",
            ),
            (
                "[trajectory]\nkind = \"waypoints\"\nspace = \"cartesian\"\ntimes = [0.0, 1.0, 1.0]\n\
                 points = [[0, 0, 0], [0, 0, 1], [0, 1, 0]]\n"
                    .to_owned(),
                "scenario key `trajectory.times[2]` = 1: must be after the previous time 1",
            ),
            (
                "[trajectory]\nkind = \"waypoints\"\nspace = \"cartesian\"\ntimes = [0.0]\n\
                 points = [[0, 0, 0], [0, 0, 1]]\n"
                    .to_owned(),
                "scenario key `trajectory.points` = 2 points: expected one per time (1)",
            ),
            (
                "[trajectory]\nkind = \"hold\"\nposition = [0, 0, 0]\n".to_owned(),
                "scenario key `trajectory.position` = 3 values: expected one per joint (7)",
            ),
            (
                "[trajectory]\nkind = \"hold\"\nposition = [0, 0, 0, 0, nan, 0, 0]\n".to_owned(),
                "scenario key `trajectory.position[4]` = NaN: must be a finite number",
            ),
        ];
        for (text, expected) in cases {
            assert_eq!(validate::<7>(&text).expect_err(&text), expected, "{text}");
        }
    }

    #[test]
    fn csv_is_read_relative_to_the_scenario_directory() {
        let dir = std::env::temp_dir().join(format!("reference-section-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("tables")).expect("temp dir");
        std::fs::write(dir.join("tables/q.csv"), "t,q1,q2\n0,0,0\n1,0.5,0.2\n").expect("writes");
        std::fs::write(dir.join("tables/bad.csv"), "t,q1,q2\n0,0,0\n1,0.5\n").expect("writes");
        let section = |file: &str| TrajectorySection::Csv { file: file.to_owned() };
        let spec = section("tables/q.csv").validate::<2>(&dir).expect("valid");
        assert!(matches!(spec, TrajectorySpec::JointTable(t) if t.end_time() == 1.0));
        let err = section("tables/bad.csv").validate::<2>(&dir).expect_err("short row");
        assert_eq!(err.key(), "trajectory.file");
        let expected = format!(
            "scenario key `trajectory.file` = \"tables/bad.csv\": {}: line 3: 2 columns, expected 3 (t and 2 joints)",
            dir.join("tables/bad.csv").display()
        );
        assert_eq!(err.to_string(), expected);
        let err = section("tables/q.csv").validate::<3>(&dir).expect_err("two joints, not three");
        assert!(err.to_string().ends_with("line 2: 3 columns, expected 4 (t and 3 joints)"), "{err}");
        std::fs::remove_dir_all(&dir).expect("cleans up");
    }
}
