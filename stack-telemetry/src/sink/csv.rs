//! The run's CSV files: `telemetry.csv` (one row per cycle: the offline record's columns, then the stack's
//! timing columns; numbered parts when rotated) and `misses.csv` (one row per missed cycle).

use std::io::Write;
use std::path::{Path, PathBuf};

use control_core::metrics::CycleRecord;

use super::{Cycle, Sink, SinkError};
use crate::record::{CycleTiming, Miss};
use crate::stream::rotate::{RotatingText, Rotation};

/// The name of the run folder's per-cycle file (numbered parts when rotated).
pub const TELEMETRY_STEM: &str = "telemetry";

/// The header line of `telemetry.csv` (without its newline): `seq,t`, then `p1..pN, dp1..dpN, pd1..pdN, e1..eN,
/// upper1..upperN, lower1..lowerN, delta1..deltaN, delta_hat1..delta_hatN, tau1..tauN`, `source`,
/// `delta_hat_shadow1..N, s1..sN`, `flags`, for the arm's N joints.
pub fn telemetry_header(n_joints: usize) -> String {
    let columns = |names: &[&str]| -> String {
        names.iter().flat_map(|name| (1..=n_joints).map(move |j| format!(",{name}{j}"))).collect()
    };
    format!(
        "seq,t{},source{},flags",
        columns(&["p", "dp", "pd", "e", "upper", "lower", "delta", "delta_hat", "tau"]),
        columns(&["delta_hat_shadow", "s"])
    )
}

/// One record as a `telemetry.csv` row (without its newline). Values are written with Rust's shortest round-trip
/// formatting, so they read back exactly.
pub fn write_record_row(out: &mut impl Write, r: &CycleRecord, n_joints: usize) -> std::io::Result<()> {
    let e = r.position_error();
    write!(out, "{},{}", r.seq, r.time)?;
    for v in [
        &r.state.position,
        &r.state.velocity,
        &r.reference.position,
        &e,
        &r.band_high,
        &r.band_low,
        &r.uncertainty,
        &r.estimate,
        &r.torque,
    ] {
        for value in v.iter().take(n_joints) {
            write!(out, ",{value}")?;
        }
    }
    write!(out, ",{}", r.source.name())?;
    for v in [&r.shadow_estimate, &r.surface] {
        for value in v.iter().take(n_joints) {
            write!(out, ",{value}")?;
        }
    }
    write!(out, ",{}", r.flags)
}

/// The header of the stack's timing columns, after the record's own (see [`telemetry_header`]).
pub const TIMING_HEADER: &str = ",gate_source,tick_lateness_us,observer_recv_us,estimate_sent_us,controller_recv_us,\
    command_sent_us,supervisor_recv_us,actuator_sent_us,plant_recv_us,observer_compute_us,controller_compute_us,\
    command_flags,estimate_flags,miss_cause,miss_site";

/// The run folder's list of missed cycles.
pub const MISSES_FILE_NAME: &str = "misses.csv";

/// Writes the timing columns of one cycle, each with a leading comma.
fn write_timing_columns(out: &mut Vec<u8>, t: &CycleTiming, miss: Option<&Miss>) -> std::io::Result<()> {
    // Stamps relative to the cycle's tick, in microseconds; empty when unknown.
    let rel = |out: &mut Vec<u8>, ns: u64| -> std::io::Result<()> {
        if ns == 0 {
            out.push(b',');
            Ok(())
        } else {
            write!(out, ",{:.1}", (ns as f64 - t.tick_ns as f64) / 1e3)
        }
    };
    write!(out, ",{},{:.1}", t.gate_source.map_or("", |s| s.name()), t.lateness_ns as f64 / 1e3)?;
    for ns in [
        t.observer_state_recv_ns,
        t.estimate_sent_ns,
        t.controller_state_recv_ns,
        t.command_sent_ns,
        t.supervisor_command_recv_ns,
        t.actuator_sent_ns,
        t.plant_command_recv_ns,
    ] {
        rel(out, ns)?;
    }
    write!(
        out,
        ",{:.2},{:.2},{},{},{},{}",
        t.observer_compute_ns as f64 / 1e3,
        t.controller_compute_ns as f64 / 1e3,
        t.command_flags,
        t.estimate_flags,
        miss.map_or("", |m| m.cause.as_str()),
        miss.and_then(|m| m.site).map_or("", |s| s.as_str()),
    )
}

/// `telemetry.csv`: every cycle's record and timing, in parts when rotated (this file decides when).
pub struct TelemetryCsv {
    text: RotatingText,
    n_joints: usize,
    row: Vec<u8>,
}

impl TelemetryCsv {
    /// Creates the first part in `dir` with its header.
    pub fn create(dir: &Path, n_joints: usize, rotation: Option<Rotation>) -> Result<Self, SinkError> {
        let header = format!("{}{TIMING_HEADER}", telemetry_header(n_joints));
        let text = RotatingText::create(dir, TELEMETRY_STEM, "csv", rotation, header)?;
        Ok(Self { text, n_joints, row: Vec::with_capacity(4096) })
    }
}

impl Sink for TelemetryCsv {
    fn write(&mut self, cycle: &Cycle<'_>) -> Result<(), SinkError> {
        self.row.clear();
        let written = write_record_row(&mut self.row, cycle.record, self.n_joints)
            .and_then(|()| write_timing_columns(&mut self.row, cycle.timing, cycle.miss));
        // Writing into a Vec cannot fail; the file's errors come from write_line.
        let _ = written;
        self.text.write_line(&self.row)
    }

    fn rotation_due(&self, time_s: f64) -> bool {
        self.text.due(time_s)
    }

    fn rotate(&mut self, _part: u32, time_s: f64) -> Result<(), SinkError> {
        self.text.rotate(time_s).map(|_| ())
    }

    fn flush(&mut self) -> Result<(), SinkError> {
        self.text.flush()
    }

    fn finish(mut self: Box<Self>) -> Result<Vec<String>, SinkError> {
        self.text.flush()?;
        Ok(Vec::new())
    }
}

/// `misses.csv`: one row per missed cycle, with its cause and evidence.
pub struct MissesCsv {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
}

impl MissesCsv {
    pub fn create(dir: &Path) -> Result<Self, SinkError> {
        let path = dir.join(MISSES_FILE_NAME);
        let mut out = std::fs::File::create(&path).map(std::io::BufWriter::new).map_err(SinkError::create(&path))?;
        writeln!(out, "seq,t,cause,site,evidence_us,tick_lateness_us").map_err(SinkError::write(&path))?;
        Ok(Self { path, out })
    }
}

impl Sink for MissesCsv {
    fn write(&mut self, cycle: &Cycle<'_>) -> Result<(), SinkError> {
        let Some(miss) = cycle.miss else { return Ok(()) };
        writeln!(
            self.out,
            "{},{:.3},{},{},{:.1},{:.1}",
            cycle.record.seq,
            cycle.record.time,
            miss.cause.as_str(),
            miss.site.map_or("", |s| s.as_str()),
            miss.evidence_ns as f64 / 1e3,
            cycle.timing.lateness_ns as f64 / 1e3,
        )
        .map_err(SinkError::write(&self.path))
    }

    fn flush(&mut self) -> Result<(), SinkError> {
        self.out.flush().map_err(SinkError::write(&self.path))
    }

    fn finish(mut self: Box<Self>) -> Result<Vec<String>, SinkError> {
        self.flush()?;
        Ok(Vec::new())
    }
}
