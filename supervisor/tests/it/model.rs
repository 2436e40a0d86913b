//! `supervisor model` against Pinocchio: the Panda's JSON at the first state of control-core's Pinocchio fixture.

use std::path::Path;
use std::process::Command;

use serde_json::Value;

fn numbers(value: &Value, what: &str) -> Vec<f64> {
    match value.as_array() {
        Some(items) => {
            items.iter().map(|v| v.as_f64().unwrap_or_else(|| panic!("{what}: {v} is not a number"))).collect()
        }
        None => panic!("{what} is not an array: {value}"),
    }
}

fn rows(value: &Value, what: &str) -> Vec<Vec<f64>> {
    match value.as_array() {
        Some(items) => items.iter().map(|row| numbers(row, what)).collect(),
        None => panic!("{what} is not an array: {value}"),
    }
}

/// |ours - reference| <= 1e-9 max(1, |reference|), Frobenius norms.
fn check_close(what: &str, ours: &[Vec<f64>], reference: &[Vec<f64>]) {
    assert_eq!(ours.len(), reference.len(), "{what}: row count");
    let mut error = 0.0;
    let mut norm = 0.0;
    for (a, b) in ours.iter().zip(reference) {
        assert_eq!(a.len(), b.len(), "{what}: column count");
        for (x, y) in a.iter().zip(b) {
            error += (x - y) * (x - y);
            norm += y * y;
        }
    }
    let (error, bound) = (f64::sqrt(error), 1e-9 * f64::sqrt(norm).max(1.0));
    assert!(error <= bound, "{what} differs from Pinocchio by {error:e} (bound {bound:e})");
}

fn joined(values: &[f64]) -> String {
    values.iter().map(|v| format!("{v:?}")).collect::<Vec<_>>().join(",")
}

#[test]
fn model_json_of_the_panda_matches_pinocchio() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../control-scenario/tests/fixtures/pin_panda.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    let fixture: Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("parsing {}: {e}", path.display()));
    let state = &fixture["states"][0];
    let q = numbers(&state["q"], "q");
    let dq = numbers(&state["dq"], "dq");
    let output = Command::new(env!("CARGO_BIN_EXE_supervisor"))
        .args(["model", "--urdf", "panda", "--q", &joined(&q), "--dq", &joined(&dq), "--json"])
        .output()
        .unwrap_or_else(|e| panic!("running supervisor model: {e}"));
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "supervisor model failed: {}", String::from_utf8_lossy(&output.stderr));
    let report: Value = serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("parsing `{stdout}`: {e}"));
    assert_eq!(report["joints"], fixture["joints"]);
    check_close("mass_matrix", &rows(&report["mass_matrix"], "mass_matrix"), &rows(&state["mass_matrix"], "H"));
    for key in ["gravity", "coriolis", "tip_position"] {
        check_close(key, &[numbers(&report[key], key)], &[numbers(&state[key], key)]);
    }
    for key in ["tip_rotation", "jacobian"] {
        check_close(key, &rows(&report[key], key), &rows(&state[key], key));
    }
}

#[test]
fn model_command_errors_name_the_problem() {
    let cases: [(&[&str], &str); 4] = [
        (&["--urdf", "panda", "--q", "0,0"], "q has 2 values, the arm has 7 joints"),
        (&["--urdf", "ur5", "--q", "0,0,0,0,0,0", "--dq", "1"], "dq has 1 values, the arm has 6 joints"),
        (&["--urdf", "panda", "--tip", "nowhere", "--q", "0"], "unknown tip link `nowhere`"),
        (&["--urdf", "/nonexistent/arm.urdf", "--q", "0"], "/nonexistent/arm.urdf"),
    ];
    for (args, needle) in cases {
        let output = Command::new(env!("CARGO_BIN_EXE_supervisor"))
            .arg("model")
            .args(args)
            .output()
            .unwrap_or_else(|e| panic!("running supervisor model: {e}"));
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{args:?} succeeded");
        assert!(stderr.contains(needle), "{args:?}: `{stderr}` does not contain `{needle}`");
    }
}
