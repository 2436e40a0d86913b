//! The harness: where the binaries are, temporary run folders, running `supervisor` as a subprocess with a
//! timeout (and never leaving it behind), and reading what a run wrote (summary.json, telemetry.csv, logs/).

use std::collections::HashMap;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde_json::Value;
pub use stack_test_support::process::{Finished, GroupGuard, Running};
pub use stack_test_support::rng::{test_seed, XorShift};
pub use stack_test_support::shm::{assert_no_residue, is_alive, residue_after, run_children, run_residue};
pub use stack_test_support::stack_lock;
pub use stack_test_support::temp::TempDir;
pub use stack_test_support::tmux::Tmux;

/// The children a stack run launches; `supervisor run` finds them beside its own executable.
const CHILD_BINARIES: [&str; 3] = ["plant-proc", "observer-proc", "controller-proc"];

/// The `supervisor` binary under test, after checking that the children's binaries are beside it.
pub fn supervisor_bin() -> PathBuf {
    let bin = PathBuf::from(env!("CARGO_BIN_EXE_supervisor"));
    let dir = bin.parent().expect("the supervisor binary has a folder");
    for child in CHILD_BINARIES {
        assert!(
            dir.join(child).is_file(),
            "{child} is missing from {}: the stack tests launch the real child processes; run \
             `cargo build --release --workspace` first (and the tests with `cargo test --release`)",
            dir.display()
        );
    }
    bin
}

/// A fixture file of this test binary.
pub fn fixture(name: &str) -> PathBuf {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/it/fixtures").join(name);
    assert!(path.is_file(), "fixture {} is missing", path.display());
    path
}

/// Starts `supervisor ARGS` in its own process group, its output going to files in `tmp`.
pub fn spawn_supervisor<I, S>(tmp: &TempDir, label: &str, args: I, timeout: Duration) -> Running
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    Running::spawn(&supervisor_bin(), tmp, label, args, timeout)
}

/// Runs `supervisor ARGS` to its end.
pub fn run_supervisor<I, S>(tmp: &TempDir, label: &str, args: I, timeout: Duration) -> Finished
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    spawn_supervisor(tmp, label, args, timeout).finish()
}

/// What a run wrote to its folder.
pub struct RunOutput {
    pub dir: PathBuf,
    pub summary: Value,
    pub telemetry: Telemetry,
}

impl RunOutput {
    pub fn read(dir: &Path) -> Self {
        let text = std::fs::read_to_string(dir.join("summary.json"))
            .unwrap_or_else(|e| panic!("reading {}/summary.json: {e}", dir.display()));
        let summary = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}/summary.json: {e}", dir.display()));
        Self { dir: dir.to_path_buf(), summary, telemetry: Telemetry::read(&dir.join("telemetry.csv")) }
    }

    /// A counter of summary.json (a dotted path like `restarts.plant`).
    pub fn count(&self, key: &str) -> u64 {
        self.value(key).as_u64().unwrap_or_else(|| panic!("summary.json: {key} is not a count: {}", self.value(key)))
    }

    pub fn text(&self, key: &str) -> &str {
        self.value(key).as_str().unwrap_or_else(|| panic!("summary.json: {key} is not a string"))
    }

    pub fn value(&self, key: &str) -> &Value {
        key.split('.').fold(&self.summary, |v, part| {
            v.get(part).unwrap_or_else(|| panic!("summary.json has no {key} (missing {part:?})"))
        })
    }

    /// `[section] key` of the resolved scenario.toml the run wrote beside its outputs, as written there.
    pub fn scenario_value(&self, section: &str, key: &str) -> String {
        let text = std::fs::read_to_string(self.dir.join("scenario.toml")).expect("the run's scenario.toml");
        let header = format!("[{section}]");
        let mut in_section = false;
        for line in text.lines().map(str::trim) {
            if line.starts_with('[') {
                in_section = line.starts_with(&header);
                continue;
            }
            let Some((name, value)) = line.split_once('=') else { continue };
            if in_section && name.trim() == key {
                return value.split('#').next().unwrap_or("").trim().to_string();
            }
        }
        panic!("the run's scenario.toml has no {section}.{key}");
    }

    /// misses.csv: (seq, cause, site) of every missed cycle.
    pub fn misses(&self) -> Vec<(u64, String, String)> {
        let path = self.dir.join("misses.csv");
        let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some("seq,t,cause,site,evidence_us,tick_lateness_us"), "misses.csv header");
        lines
            .map(|line| {
                let fields: Vec<&str> = line.split(',').collect();
                let seq = fields[0].parse().unwrap_or_else(|e| panic!("misses.csv: seq {:?}: {e}", fields[0]));
                (seq, fields[2].to_string(), fields[3].to_string())
            })
            .collect()
    }

    /// The fault entries of summary.json.
    pub fn faults(&self) -> &[Value] {
        self.value("faults").as_array().map(Vec::as_slice).unwrap_or_else(|| panic!("summary.json: faults"))
    }
}

/// telemetry.csv: one row per cycle, read as text (the floats are written in Rust's shortest round-trip form,
/// so equal strings are equal bits).
pub struct Telemetry {
    columns: HashMap<String, usize>,
    rows: Vec<Vec<String>>,
}

/// The command sources a telemetry row can name.
pub const CONTROLLER: &str = "controller";
pub const HOLDS: [&str; 4] = ["hold_deadline", "hold_invalid", "hold_latched", "plant_watchdog"];
/// FLAG_DEGRADED of the record: the controller ran on a stale estimate.
pub const FLAG_DEGRADED: u32 = 2;
/// The state and velocity columns the trajectory hash covers.

impl Telemetry {
    pub fn read(path: &Path) -> Self {
        let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
        let mut lines = text.lines();
        let header = lines.next().unwrap_or_else(|| panic!("{} is empty", path.display()));
        let columns = header.split(',').enumerate().map(|(i, c)| (c.to_string(), i)).collect();
        let rows = lines.map(|l| l.split(',').map(str::to_owned).collect()).collect();
        Self { columns, rows }
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    fn column(&self, name: &str) -> usize {
        *self.columns.get(name).unwrap_or_else(|| panic!("telemetry.csv has no column {name}"))
    }

    pub fn get(&self, row: usize, name: &str) -> &str {
        let column = self.column(name);
        self.rows[row].get(column).map_or("", String::as_str)
    }

    pub fn seq(&self, row: usize) -> u64 {
        self.get(row, "seq").parse().unwrap_or_else(|e| panic!("row {row}: seq: {e}"))
    }

    pub fn source(&self, row: usize) -> &str {
        self.get(row, "source")
    }

    pub fn gate_source(&self, row: usize) -> &str {
        self.get(row, "gate_source")
    }

    pub fn flags(&self, row: usize) -> u32 {
        self.get(row, "flags").parse().unwrap_or_else(|e| panic!("row {row}: flags: {e}"))
    }

    pub fn number(&self, row: usize, name: &str) -> f64 {
        self.get(row, name).parse().unwrap_or_else(|e| panic!("row {row}: {name} = {:?}: {e}", self.get(row, name)))
    }

    /// The row of cycle `seq` (rows are seq-continuous in every run the tests accept).
    pub fn row_of(&self, seq: u64) -> usize {
        let row = seq as usize;
        assert!(row < self.len() && self.seq(row) == seq, "telemetry.csv has no row for seq {seq} at {row}");
        row
    }

    /// The hold torque was applied (by the gate or the plant's watchdog).
    pub fn is_hold(&self, row: usize) -> bool {
        HOLDS.contains(&self.source(row))
    }

    /// The controller's torque applied, the gate agreeing, on a fresh estimate: the offline run's cycle.
    pub fn is_nominal(&self, row: usize) -> bool {
        self.source(row) == CONTROLLER && self.gate_source(row) == CONTROLLER && self.flags(row) & FLAG_DEGRADED == 0
    }

    /// Seq runs 0..N-1 without a gap or repeat.
    pub fn assert_seq_continuous(&self, label: &str) {
        for row in 0..self.len() {
            assert_eq!(self.seq(row), row as u64, "{label}: telemetry.csv seq is not continuous at row {row}");
        }
    }

    /// Every applied torque is finite.
    /// The joint columns `{prefix}1..{prefix}N` of the file, for its arm's N joints.
    pub fn joint_columns(&self, prefix: &str) -> Vec<String> {
        (1..).map(|j| format!("{prefix}{j}")).take_while(|name| self.columns.contains_key(name)).collect()
    }

    pub fn assert_applied_torque_finite(&self, label: &str) {
        let names = self.joint_columns("tau");
        assert!(!names.is_empty(), "{label}: telemetry.csv has no torque columns");
        for row in 0..self.len() {
            for name in &names {
                let tau = self.number(row, name);
                assert!(tau.is_finite(), "{label}: seq {}: applied {name} = {tau}", self.seq(row));
            }
        }
    }
}

/// A stack run that went to its end: its exit, its outputs, checked for the invariants every run keeps.
pub struct StackRun {
    pub finished: Finished,
    pub out: RunOutput,
}

impl std::ops::Deref for StackRun {
    type Target = RunOutput;
    fn deref(&self) -> &RunOutput {
        &self.out
    }
}

/// The arguments of `supervisor run --out DIR --duration S --mode MODE` plus `extra`.
pub fn run_args(out: &Path, mode: &str, duration_s: f64, extra: &[String]) -> Vec<String> {
    let mut args = vec![
        "run".to_string(),
        "--out".into(),
        out.display().to_string(),
        "--mode".into(),
        mode.into(),
        "--duration".into(),
        duration_s.to_string(),
    ];
    args.extend(extra.iter().cloned());
    args
}

/// A generous bound for a run of `duration_s` of plant time.
pub fn timeout_for(duration_s: f64) -> Duration {
    Duration::from_secs_f64(30.0 + 6.0 * duration_s)
}

/// Runs a stack to its end and checks what every finished run must show: exit 0, every cycle recorded with a
/// continuous seq, no non-finite torque applied, and nothing left in /dev/shm.
pub fn run_stack(tmp: &TempDir, label: &str, mode: &str, duration_s: f64, extra: &[String]) -> StackRun {
    let out = tmp.join(label);
    let finished = run_supervisor(tmp, label, run_args(&out, mode, duration_s, extra), timeout_for(duration_s));
    finished.assert_success();
    let run = StackRun { out: RunOutput::read(&out), finished };
    run.assert_complete(duration_s);
    run
}

impl StackRun {
    /// Every cycle of the run is in the record, seq-continuous, and no non-finite torque reached the arm; the
    /// run left nothing behind.
    pub fn assert_complete(&self, duration_s: f64) {
        let label = &self.finished.label;
        let expected = (duration_s * 1000.0).round() as u64;
        assert_eq!(self.count("records"), expected, "{label}: records");
        assert_eq!(self.count("cycles"), expected, "{label}: cycles");
        assert_eq!(self.count("lost_cycles"), 0, "{label}: lost_cycles");
        assert_eq!(self.count("non_finite_applied"), 0, "{label}: non_finite_applied");
        assert_eq!(self.count("bad_torque_published"), 0, "{label}: bad_torque_published");
        assert_eq!(self.telemetry.len() as u64, expected, "{label}: telemetry.csv rows");
        self.telemetry.assert_seq_continuous(label);
        self.telemetry.assert_applied_torque_finite(label);
        assert_no_residue(label, self.finished.pid);
        let children = run_children(self.finished.pid);
        assert!(children.is_empty(), "{label}: children still running after the supervisor exited: {children:?}");
    }
}

/// The single-process reference run of the same scenario.
pub fn offline(tmp: &TempDir, label: &str, duration_s: f64, extra: &[String]) -> RunOutput {
    let out = tmp.join(label);
    let mut args = vec![
        "offline".to_string(),
        "--out".into(),
        out.display().to_string(),
        "--duration".into(),
        duration_s.to_string(),
    ];
    args.extend(extra.iter().cloned());
    run_supervisor(tmp, label, args, timeout_for(duration_s)).assert_success();
    RunOutput::read(&out)
}
