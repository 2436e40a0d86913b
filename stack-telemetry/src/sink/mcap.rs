//! `telemetry.mcap`: the run for Foxglove and PlotJuggler ([`McapFile`]), in parts when the CSV rotates. A
//! failure stops this file alone (the CSV goes on) and is told in [`Sink::finish`]'s warnings.

use std::path::Path;

use super::csv::TELEMETRY_STEM;
use super::{Cycle, Sink, SinkError};
use crate::record::RunEvent;
use crate::stream::mcap::{McapError, McapFile};
use crate::stream::rotate::PartNames;

pub struct McapSink {
    file: Option<McapFile>,
    names: PartNames,
    joint_names: Vec<String>,
    cycles: u64,
    warnings: Vec<String>,
}

impl McapSink {
    /// Starts the first part in `dir` (numbered parts when `rotated`); a file that cannot be created is a warning.
    pub fn create(dir: &Path, joint_names: Vec<String>, rotated: bool) -> Self {
        let names = PartNames { dir: dir.to_path_buf(), stem: TELEMETRY_STEM, ext: "mcap", numbered: rotated };
        let mut warnings = Vec::new();
        let file = match McapFile::create(&names.path(0), &joint_names) {
            Ok(file) => Some(file),
            Err(e) => {
                warnings.push(format!("telemetry.mcap not written: {e}"));
                None
            }
        };
        Self { file, names, joint_names, cycles: 0, warnings }
    }

    /// Stops writing after the first error.
    fn failed(&mut self, error: McapError) {
        self.warnings.push(format!("telemetry.mcap stopped after {} cycles: {error}", self.cycles));
        self.file = None;
    }
}

impl Sink for McapSink {
    fn write(&mut self, cycle: &Cycle<'_>) -> Result<(), SinkError> {
        if let Some(file) = self.file.as_mut() {
            if let Err(e) = file.cycle(cycle.log_time_ns, cycle.record, cycle.timing) {
                self.failed(e);
            }
        }
        self.cycles += 1;
        Ok(())
    }

    fn event(&mut self, log_time_ns: u64, event: &RunEvent) -> Result<(), SinkError> {
        if let Some(file) = self.file.as_mut() {
            if let Err(e) = file.event(log_time_ns, event) {
                self.failed(e);
            }
        }
        Ok(())
    }

    fn rotate(&mut self, part: u32, _time_s: f64) -> Result<(), SinkError> {
        if let Some(old) = self.file.take() {
            match old.finish().and_then(|()| McapFile::create(&self.names.path(part), &self.joint_names)) {
                Ok(file) => self.file = Some(file),
                Err(e) => self.failed(e),
            }
        }
        Ok(())
    }

    fn finish(mut self: Box<Self>) -> Result<Vec<String>, SinkError> {
        if let Some(file) = self.file.take() {
            if let Err(e) = file.finish() {
                self.warnings.push(format!("telemetry.mcap not closed: {e}"));
            }
        }
        Ok(self.warnings)
    }
}
