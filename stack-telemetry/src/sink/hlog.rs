//! `latency.hlog`: the interval log of the run's latency histograms, as the recorder closes each interval.

use std::io::Write;
use std::path::{Path, PathBuf};

use super::{Cycle, Sink, SinkError};
use crate::latency::HLOG_FILE_NAME;

/// The HdrHistogram V2 interval log file (written through: each interval as it closes).
pub struct HlogFile {
    path: PathBuf,
    out: std::fs::File,
}

impl HlogFile {
    pub fn create(dir: &Path) -> Result<Self, SinkError> {
        let path = dir.join(HLOG_FILE_NAME);
        let out = std::fs::File::create(&path).map_err(SinkError::create(&path))?;
        Ok(Self { path, out })
    }
}

impl Sink for HlogFile {
    fn write(&mut self, _cycle: &Cycle<'_>) -> Result<(), SinkError> {
        Ok(())
    }

    fn interval_log(&mut self, text: &[u8]) -> Result<(), SinkError> {
        self.out.write_all(text).map_err(SinkError::write(&self.path))
    }

    fn finish(self: Box<Self>) -> Result<Vec<String>, SinkError> {
        Ok(Vec::new())
    }
}
