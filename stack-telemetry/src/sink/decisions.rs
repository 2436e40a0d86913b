//! `decisions.csv`: one line per cycle that did not go the nominal way, once its decisions are final (see
//! [`crate::decisions`]).

use std::io::Write;
use std::path::{Path, PathBuf};

use control_core::replay::Decisions;

use super::{Cycle, Sink, SinkError};
use crate::decisions::{format_decisions, DECISIONS_FILE_NAME, DECISIONS_FORMAT, FORMAT_LINE_PREFIX, HEADER};

pub struct DecisionsCsv {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
}

impl DecisionsCsv {
    pub fn create(dir: &Path) -> Result<Self, SinkError> {
        let path = dir.join(DECISIONS_FILE_NAME);
        let file = std::fs::File::create(&path).map_err(SinkError::create(&path))?;
        let mut out = std::io::BufWriter::new(file);
        writeln!(out, "{FORMAT_LINE_PREFIX}{DECISIONS_FORMAT}")
            .and_then(|()| writeln!(out, "{HEADER}"))
            .map_err(SinkError::create(&path))?;
        Ok(Self { path, out })
    }
}

impl Sink for DecisionsCsv {
    fn write(&mut self, _cycle: &Cycle<'_>) -> Result<(), SinkError> {
        Ok(())
    }

    fn decided(&mut self, seq: u64, decisions: &Decisions) -> Result<(), SinkError> {
        if decisions.is_nominal() {
            return Ok(());
        }
        writeln!(self.out, "{seq},{}", format_decisions(decisions)).map_err(SinkError::write(&self.path))
    }

    fn finish(mut self: Box<Self>) -> Result<Vec<String>, SinkError> {
        self.out.flush().map_err(SinkError::write(&self.path))?;
        Ok(Vec::new())
    }
}
