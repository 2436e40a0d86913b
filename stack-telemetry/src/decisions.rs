//! `decisions.csv`: what a run's timing decided, cycle by cycle, so that `supervisor replay` can re-execute it.
//!
//! The laws are deterministic; what else shapes a realtime run is which stage ran in each cycle, which output
//! came in time and where a restarted process resumed ([`Decisions`]). The gate loop learns these facts as samples
//! arrive ([`Arrival`]s, on a ring of their own, and the cycle's own facts in its record); the recorder thread
//! gathers them and writes a cycle [`LATE_ALLOWANCE`] cycles after its record (a late sample still adds to it),
//! one line per cycle that did not go the nominal way:
//!
//! ```text
//! # robot-stack decisions, format 1
//! seq,decisions
//! 3004,no_command controller_down plant_fallback
//! 3112,restore:controller@3001#5f0e3ab27c90d4e1
//! ```

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::{Path, PathBuf};

use control_core::replay::{decided, Decisions, Restartable, Resume};

pub use crate::record::Arrival;

/// The file's name in a run folder.
pub const DECISIONS_FILE_NAME: &str = "decisions.csv";

/// The format this build writes and replays.
pub const DECISIONS_FORMAT: u32 = 1;

pub(crate) const FORMAT_LINE_PREFIX: &str = "# robot-stack decisions, format ";
pub(crate) const HEADER: &str = "seq,decisions";

/// A deviation from the nominal cycle, as the file names it.
struct Token {
    name: &'static str,
    /// The nominal bits it clears.
    clears: u32,
    /// The bits it sets.
    sets: u32,
}

const TOKENS: [Token; 12] = [
    Token { name: "no_estimate", clears: decided::OBSERVER_STEPPED | decided::ESTIMATE_AT_GATE, sets: 0 },
    Token { name: "estimate_late", clears: decided::ESTIMATE_AT_GATE, sets: 0 },
    Token {
        name: "no_command",
        clears: decided::CONTROLLER_STEPPED | decided::CONTROLLER_FRESH | decided::COMMAND_ON_TIME,
        sets: 0,
    },
    Token { name: "degraded", clears: decided::CONTROLLER_FRESH, sets: 0 },
    Token { name: "command_late", clears: decided::COMMAND_ON_TIME, sets: 0 },
    Token { name: "plant_fallback", clears: decided::PLANT_COMMAND_IN_TIME, sets: 0 },
    Token { name: "controller_down", clears: 0, sets: decided::CONTROLLER_DOWN },
    Token { name: "nan:plant", clears: 0, sets: decided::NAN_PLANT },
    Token { name: "nan:observer", clears: 0, sets: decided::NAN_OBSERVER },
    Token { name: "nan:controller", clears: 0, sets: decided::NAN_CONTROLLER },
    Token { name: "grid_slip", clears: 0, sets: decided::GRID_SLIP },
    Token { name: "lost", clears: 0, sets: LOST },
];

/// The tokens of `decisions`, space-separated (empty for a nominal cycle). A stage that did not run is named
/// once (`no_estimate`, not also `estimate_late`).
pub fn format_decisions(decisions: &Decisions) -> String {
    let bits = decisions.bits;
    let missing = |bit: u32| bits & bit == 0;
    let mut words: Vec<String> = Vec::new();
    let mut say = |name: &str| words.push(name.to_owned());
    if missing(decided::OBSERVER_STEPPED) {
        say("no_estimate");
    } else if missing(decided::ESTIMATE_AT_GATE) {
        say("estimate_late");
    }
    if missing(decided::CONTROLLER_STEPPED) {
        say("no_command");
    } else {
        if missing(decided::CONTROLLER_FRESH) {
            say("degraded");
        }
        if missing(decided::COMMAND_ON_TIME) {
            say("command_late");
        }
    }
    if missing(decided::PLANT_COMMAND_IN_TIME) {
        say("plant_fallback");
    }
    for token in TOKENS.iter().filter(|t| t.sets != 0 && bits & t.sets != 0) {
        say(token.name);
    }
    for (index, restore) in decisions.restores.iter().enumerate() {
        if let Some(r) = restore {
            words.push(format!("restore:{}@{}#{:016x}", Restartable::ALL[index].name(), r.seq, r.digest));
        }
    }
    words.join(" ")
}

/// What is wrong with a line of decisions.csv.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecisionsParseError {
    #[error("unknown decision {0:?}")]
    UnknownToken(String),
    #[error("bad restore {0:?}: restore:PROCESS@SEQ#DIGEST with PROCESS one of plant, observer, controller")]
    BadRestore(String),
    #[error("bad line {0:?}: SEQ,DECISIONS")]
    BadLine(String),
}

/// Reads the tokens of one line back.
pub fn parse_decisions(text: &str) -> Result<Decisions, DecisionsParseError> {
    let mut decisions = Decisions::NOMINAL;
    for word in text.split_whitespace() {
        if let Some(spec) = word.strip_prefix("restore:") {
            let bad = || DecisionsParseError::BadRestore(word.to_owned());
            let (process, rest) = spec.split_once('@').ok_or_else(bad)?;
            let (seq, digest) = rest.split_once('#').ok_or_else(bad)?;
            let index = Restartable::ALL.iter().position(|p| p.name() == process).ok_or_else(bad)?;
            let seq = seq.parse().map_err(|_| bad())?;
            let digest = u64::from_str_radix(digest, 16).map_err(|_| bad())?;
            decisions.restores[index] = Some(Resume { seq, digest });
            continue;
        }
        let token =
            TOKENS.iter().find(|t| t.name == word).ok_or_else(|| DecisionsParseError::UnknownToken(word.to_owned()))?;
        decisions.bits = (decisions.bits & !token.clears) | token.sets;
    }
    Ok(decisions)
}

/// The recorder's side: the facts of each cycle gathered as they come (its own at its record, arrivals before and
/// after it), final [`LATE_ALLOWANCE`] cycles after the cycle's record; the [`DecisionsCsv`](crate::sink::decisions::DecisionsCsv)
/// sink writes them.
pub struct DecisionLog {
    /// `(seq, bits)` by `seq % slots.len()`.
    slots: Vec<Option<(u64, u32)>>,
    /// Restores not final yet, by seq.
    restores: Vec<(u64, u8, Resume)>,
    /// The next seq to make final.
    next_write: u64,
    /// The newest seq recorded.
    newest: Option<u64>,
    /// Facts that could not be placed (too late, or dropped by the gate loop); the first cycle after a loss is
    /// marked `lost`, and a replay stops there.
    pub lost: u64,
    lost_marked: u64,
    dropped_seen: u64,
}

/// Cycles after its record that a cycle's facts are still taken.
pub const LATE_ALLOWANCE: u64 = 64;

impl DecisionLog {
    /// A log whose gate loop can be up to `lead` cycles ahead of the recorder (the rings between them).
    pub fn new(lead: usize) -> Self {
        Self {
            slots: vec![None; 2 * lead.max(1)],
            restores: Vec::new(),
            next_write: 0,
            newest: None,
            lost: 0,
            lost_marked: 0,
            dropped_seen: 0,
        }
    }

    /// ORs `bits` into the facts of `seq`; false if `seq` is already final or its slot is taken.
    fn merge(&mut self, seq: u64, bits: u32) -> bool {
        if seq < self.next_write {
            return false;
        }
        let n = self.slots.len() as u64;
        let slot = &mut self.slots[(seq % n) as usize];
        match slot {
            None => {
                *slot = Some((seq, bits));
                true
            }
            Some((held, held_bits)) if *held == seq => {
                *held_bits |= bits;
                true
            }
            Some(_) => false,
        }
    }

    /// Takes one fact from the gate loop.
    pub fn arrive(&mut self, arrival: &Arrival) {
        if !self.merge(arrival.seq, arrival.bits) {
            self.lost += 1;
            return;
        }
        if let Some((index, resume)) = arrival.restore {
            self.restores.push((arrival.seq, index, resume));
        }
    }

    /// Takes every fact waiting on the ring.
    pub fn arrive_all(&mut self, ring: &mut rtrb::Consumer<Arrival>) {
        while let Ok(arrival) = ring.pop() {
            self.arrive(&arrival);
        }
    }

    /// Takes cycle `seq`'s own facts, notes `dropped` (the gate loop's count of facts it could not hand over), and
    /// moves the cycles that are [`LATE_ALLOWANCE`] behind, now final, into `done` in seq order.
    pub fn take(&mut self, seq: u64, own: Decisions, dropped: u64, done: &mut Vec<(u64, Decisions)>) {
        if !self.merge(seq, own.bits) {
            self.lost += 1;
        }
        self.lost += dropped.saturating_sub(self.dropped_seen);
        self.dropped_seen = self.dropped_seen.max(dropped);
        if self.lost > self.lost_marked {
            // Marks the cycle from which the file is incomplete.
            self.lost_marked = self.lost;
            self.merge(seq, LOST);
        }
        self.newest = Some(self.newest.map_or(seq, |n| n.max(seq)));
        self.final_through(seq.checked_sub(LATE_ALLOWANCE), done);
    }

    /// Makes every cycle up to `last` (inclusive) that was recorded final, into `done`.
    fn final_through(&mut self, last: Option<u64>, done: &mut Vec<(u64, Decisions)>) {
        let Some(last) = last else { return };
        let n = self.slots.len() as u64;
        while self.next_write <= last {
            let seq = self.next_write;
            self.next_write += 1;
            let slot = &mut self.slots[(seq % n) as usize];
            let Some((_, bits)) = slot.take_if(|(held, _)| *held == seq) else { continue };
            let mut decisions = Decisions { bits, restores: [None; 3] };
            self.restores.retain(|(at, index, resume)| {
                if *at == seq {
                    decisions.restores[usize::from(*index)] = Some(*resume);
                }
                *at > seq
            });
            done.push((seq, decisions));
        }
    }

    /// Makes the cycles still held final, into `done`.
    pub fn finish(&mut self, done: &mut Vec<(u64, Decisions)>) {
        self.final_through(self.newest, done);
    }
}

/// Set on a cycle from which the record of decisions is incomplete (`lost`).
pub const LOST: u32 = 1 << 31;

/// Why a run's decisions could not be read.
#[derive(Debug, thiserror::Error)]
pub enum DecisionsReadError {
    #[error(
        "{path} is missing: the run was recorded without decisions (before decisions format {DECISIONS_FORMAT}), \
         so it cannot be replayed"
    )]
    Missing { path: PathBuf },
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is in decisions format {found}; this build replays format {DECISIONS_FORMAT}")]
    Format { path: PathBuf, found: String },
    #[error("{path}, line {line}: {source}")]
    Line {
        path: PathBuf,
        line: usize,
        #[source]
        source: DecisionsParseError,
    },
}

/// The decisions of a run, by seq (cycles not listed went the nominal way), and the first cycle from which the
/// file is incomplete, if any.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunDecisions {
    pub by_seq: BTreeMap<u64, Decisions>,
    pub incomplete_from: Option<u64>,
}

impl RunDecisions {
    pub fn of(&self, seq: u64) -> Decisions {
        self.by_seq.get(&seq).copied().unwrap_or(Decisions::NOMINAL)
    }
}

/// Reads `decisions.csv` of the run folder `dir`.
pub fn read_decisions(dir: &Path) -> Result<RunDecisions, DecisionsReadError> {
    let path = dir.join(DECISIONS_FILE_NAME);
    let file = match std::fs::File::open(&path) {
        Ok(file) => file,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(DecisionsReadError::Missing { path }),
        Err(source) => return Err(DecisionsReadError::Io { path, source }),
    };
    let mut run = RunDecisions::default();
    for (index, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|source| DecisionsReadError::Io { path: path.clone(), source })?;
        let number = index + 1;
        if number == 1 {
            let found =
                line.strip_prefix(FORMAT_LINE_PREFIX).map_or_else(|| format!("unknown ({line:?})"), str::to_owned);
            if found != DECISIONS_FORMAT.to_string() {
                return Err(DecisionsReadError::Format { path, found });
            }
            continue;
        }
        if line.starts_with('#') || line == HEADER || line.is_empty() {
            continue;
        }
        let bad = |source| DecisionsReadError::Line { path: path.clone(), line: number, source };
        let (seq, text) = line.split_once(',').ok_or_else(|| bad(DecisionsParseError::BadLine(line.clone())))?;
        let seq: u64 = seq.parse().map_err(|_| bad(DecisionsParseError::BadLine(line.clone())))?;
        let decisions = parse_decisions(text).map_err(bad)?;
        if decisions.has(LOST) && run.incomplete_from.is_none() {
            run.incomplete_from = Some(seq);
        }
        run.by_seq.insert(seq, decisions);
    }
    Ok(run)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn any_decisions() -> impl Strategy<Value = Decisions> {
        let resume = prop::option::of(
            (any::<u64>().prop_map(|s| s >> 12), any::<u64>()).prop_map(|(seq, digest)| Resume { seq, digest }),
        );
        (any::<u32>(), resume.clone(), resume.clone(), resume).prop_map(|(bits, a, b, c)| {
            // The bits a line can say: the nominal ones (a stage that did not run clears what depends on it), the
            // facts, and lost.
            let mut bits = bits
                & (decided::NOMINAL
                    | decided::CONTROLLER_DOWN
                    | decided::NAN_PLANT
                    | decided::NAN_OBSERVER
                    | decided::NAN_CONTROLLER
                    | decided::GRID_SLIP
                    | LOST);
            if bits & decided::OBSERVER_STEPPED == 0 {
                bits &= !decided::ESTIMATE_AT_GATE;
            }
            if bits & decided::CONTROLLER_STEPPED == 0 {
                bits &= !(decided::CONTROLLER_FRESH | decided::COMMAND_ON_TIME);
            }
            Decisions { bits, restores: [a, b, c] }
        })
    }

    proptest! {
        #[test]
        fn every_decisions_line_reads_back(decisions in any_decisions()) {
            let text = format_decisions(&decisions);
            prop_assert_eq!(parse_decisions(&text), Ok(decisions), "{}", text);
        }

        #[test]
        fn any_text_reads_as_decisions_or_names_what_is_wrong(text in "[ -~]{0,80}") {
            if let Err(error) = parse_decisions(&text) {
                prop_assert!(!error.to_string().is_empty());
            }
        }
    }

    #[test]
    fn decisions_read_back_as_written() {
        let cases = [
            Decisions { bits: decided::NOMINAL & !decided::ESTIMATE_AT_GATE, restores: [None; 3] },
            Decisions {
                bits: decided::NOMINAL
                    & !(decided::CONTROLLER_STEPPED | decided::CONTROLLER_FRESH | decided::COMMAND_ON_TIME)
                    & !decided::PLANT_COMMAND_IN_TIME
                    | decided::CONTROLLER_DOWN,
                restores: [None; 3],
            },
            Decisions {
                bits: decided::NOMINAL & !(decided::OBSERVER_STEPPED | decided::ESTIMATE_AT_GATE) | decided::NAN_PLANT,
                restores: [Some(Resume { seq: 7, digest: u64::MAX }), None, Some(Resume { seq: 3001, digest: 1 })],
            },
            Decisions {
                bits: decided::NOMINAL & !decided::CONTROLLER_FRESH | decided::NAN_OBSERVER,
                restores: [None; 3],
            },
            Decisions { bits: decided::NOMINAL | decided::GRID_SLIP | decided::NAN_CONTROLLER, restores: [None; 3] },
            Decisions { bits: decided::NOMINAL & !decided::COMMAND_ON_TIME | LOST, restores: [None; 3] },
        ];
        for decisions in cases {
            let text = format_decisions(&decisions);
            assert_eq!(parse_decisions(&text), Ok(decisions), "{text}");
        }
        assert_eq!(format_decisions(&Decisions::NOMINAL), "");
        assert_eq!(parse_decisions("no_estimate bogus"), Err(DecisionsParseError::UnknownToken("bogus".into())));
        assert!(matches!(parse_decisions("restore:gate@1#0"), Err(DecisionsParseError::BadRestore(_))));
        assert!(matches!(parse_decisions("restore:plant@x#0"), Err(DecisionsParseError::BadRestore(_))));
    }
}
