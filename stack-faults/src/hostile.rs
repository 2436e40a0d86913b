//! The hostile-sample injector: a process outside the stack that publishes forged samples into a running stack's
//! services (`--inject hostile@TIME+DURATION`).
//!
//! The supervisor starts it detached (it is not one of the supervisor's children, as a stranger's process would
//! not be). For the first part of its window it sends, every millisecond, one forgery of each topic, walking
//! through [`Forgery::ALL`]: another run's id, stale, duplicate, next and jumping seqs, codes of no variant, NaN,
//! infinite and huge floats, all-zero samples, corrupt and truncated checkpoints. The forgeries follow the real
//! run: it reads the plant's state to learn the current seq. For its last second (at most half the window) it
//! floods: [`FLOOD_RATE`] samples a second over all topics. It writes what it sent, by forgery and topic, to a
//! JSON file ([`HostileReport`]). Its arguments, the way the supervisor starts it and the report's format are
//! [`stack_supervisor::hostile_launch`]'s.

use std::path::Path;

use ipc_types::{
    ActuatorCommand, Checkpoint, ControlCommand, Estimate, FaultCommand, Header, PlantState, ProcessKind, Trust,
    CHECKPOINT_CAPACITY, MAX_JOINTS,
};
use stack_rt::{
    create_node, monotonic_ns, sleep_until_ns, IpcSubscriber, Isolation, Outlet, StopSignal, NS_PER_MS, NS_PER_S,
};
pub use stack_supervisor::hostile_launch::{read_report, HostileArgs, HostileReport};

/// Samples a second in the flood, over all topics.
pub const FLOOD_RATE: u64 = 100_000;
/// The flood's length, at most: the window's last second.
const FLOOD_NS: u64 = NS_PER_S;

/// One kind of forged sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Forgery {
    /// The run id plus one.
    OtherRun,
    /// The seq 50 cycles back.
    Stale,
    /// The seq just seen again.
    Duplicate,
    /// The next seq, plausible values: the sample a receiver can not tell from the real one by its contents.
    NextSeq,
    /// A seq 1000 cycles ahead.
    JumpAhead,
    /// Seq u64::MAX.
    MaxSeq,
    /// `n_joints` of 0 or more than the wire carries.
    JointCount,
    /// An enum field with a code of no variant, or unknown flag bits.
    BadCode,
    /// NaN in a float field (the field changes from one sample to the next).
    NaN,
    /// Infinity in a float field.
    Infinite,
    /// 1e300 in a float field.
    Huge,
    /// Every byte zero.
    AllZero,
    /// A checkpoint claiming more values than it holds, or values not zero after its length.
    CorruptCheckpoint,
    /// A checkpoint cut short: fewer values than its layout has.
    TruncatedCheckpoint,
    /// Any of the above, [`FLOOD_RATE`] a second.
    Flood,
}

impl Forgery {
    /// The forgeries sent in turn before the flood.
    pub const ALL: [Forgery; 14] = [
        Self::OtherRun,
        Self::Stale,
        Self::Duplicate,
        Self::NextSeq,
        Self::JumpAhead,
        Self::MaxSeq,
        Self::JointCount,
        Self::BadCode,
        Self::NaN,
        Self::Infinite,
        Self::Huge,
        Self::AllZero,
        Self::CorruptCheckpoint,
        Self::TruncatedCheckpoint,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::OtherRun => "other_run",
            Self::Stale => "stale",
            Self::Duplicate => "duplicate",
            Self::NextSeq => "next_seq",
            Self::JumpAhead => "jump_ahead",
            Self::MaxSeq => "max_seq",
            Self::JointCount => "joint_count",
            Self::BadCode => "bad_code",
            Self::NaN => "nan",
            Self::Infinite => "infinite",
            Self::Huge => "huge",
            Self::AllZero => "all_zero",
            Self::CorruptCheckpoint => "corrupt_checkpoint",
            Self::TruncatedCheckpoint => "truncated_checkpoint",
            Self::Flood => "flood",
        }
    }

    /// Whether this forgery is about checkpoints only.
    fn checkpoint_only(self) -> bool {
        matches!(self, Self::CorruptCheckpoint | Self::TruncatedCheckpoint)
    }
}

/// A failure of the injector itself.
#[derive(Debug, thiserror::Error)]
pub enum HostileError {
    #[error("run tag or root: {0}")]
    Isolation(#[from] stack_rt::IsolationCreateError),
    #[error("{0}")]
    Node(#[from] stack_rt::NodeCreateError),
    #[error("{what}: {source}")]
    Port { what: String, source: stack_rt::PortCreateError },
    #[error("writing {path}: {source}")]
    Write { path: String, source: std::io::Error },
}

struct Topics {
    state: Outlet<PlantState>,
    estimate: Outlet<Estimate>,
    command: Outlet<ControlCommand>,
    actuator: Outlet<ActuatorCommand>,
    checkpoints: Vec<(String, Outlet<Checkpoint>)>,
    fault: Outlet<FaultCommand>,
    trust: Outlet<Trust>,
}

/// The real run as the injector last saw it.
#[derive(Debug, Clone, Copy)]
struct Seen {
    run_id: u64,
    seq: u64,
    cycle_start_ns: u64,
    n_joints: u32,
}

/// Runs the injector for `args.duration_ns` (or until `stop`), then writes its report to `args.out`.
pub fn run_hostile(args: &HostileArgs, stop: &StopSignal) -> Result<HostileReport, HostileError> {
    let isolation = Isolation::new(&args.run_tag)?.with_root_path(&args.root)?;
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "hostile")?;
    let port = |what: &str| {
        let what = what.to_owned();
        move |source| HostileError::Port { what, source }
    };
    let mut checkpoints = Vec::new();
    for process in [ProcessKind::Plant, ProcessKind::Observer, ProcessKind::Controller] {
        let spec = names.checkpoint(process);
        checkpoints.push((format!("checkpoint/{process}"), Outlet::create(&node, &spec).map_err(port(&spec.name))?));
        let spec = names.restore(process);
        checkpoints.push((format!("restore/{process}"), Outlet::create(&node, &spec).map_err(port(&spec.name))?));
    }
    let topics = Topics {
        state: Outlet::create(&node, &names.state()).map_err(port("state"))?,
        estimate: Outlet::create(&node, &names.estimate()).map_err(port("estimate"))?,
        command: Outlet::create(&node, &names.command()).map_err(port("command"))?,
        actuator: Outlet::create(&node, &names.actuator()).map_err(port("actuator"))?,
        checkpoints,
        fault: Outlet::create(&node, &names.fault()).map_err(port("fault"))?,
        trust: Outlet::create(&node, &names.trust()).map_err(port("trust"))?,
    };
    // It reads the real states to forge around the current seq: every state but its own forgeries.
    let mut real = stack_rt::create_subscriber(&node, &names.state()).map_err(port("state (reading)"))?;
    let mut report = HostileReport { format: 1, pid: std::process::id(), ..HostileReport::default() };
    let mut seen = Seen { run_id: args.run_id, seq: 0, cycle_start_ns: monotonic_ns(), n_joints: 3 };
    let start = monotonic_ns();
    let end = start + args.duration_ns;
    let flood_from = end - FLOOD_NS.min(args.duration_ns / 2);
    let mut round = 0u64;
    let mut next_ns = start;
    let mut last_new_ns = start;
    let mut alive = true;
    while alive && monotonic_ns() < flood_from && !stop.is_stop_requested() {
        alive = learn(&mut real, &mut seen, &mut report, &mut last_new_ns);
        let forgery = Forgery::ALL[(round % Forgery::ALL.len() as u64) as usize];
        send_round(&topics, forgery, round, &seen, &mut report);
        round += 1;
        next_ns += NS_PER_MS;
        sleep_until_ns(next_ns);
    }
    let flood_start = monotonic_ns();
    let mut flood_sent = 0u64;
    while alive && monotonic_ns() < end && !stop.is_stop_requested() {
        alive = learn(&mut real, &mut seen, &mut report, &mut last_new_ns);
        // Paced to the rate: a burst per 100 us.
        let due = (monotonic_ns() - flood_start) * FLOOD_RATE / NS_PER_S;
        while flood_sent < due {
            let forgery = Forgery::ALL[(round % Forgery::ALL.len() as u64) as usize];
            flood_sent += send_one(&topics, forgery, round, &seen, &mut report);
            round += 1;
        }
        sleep_until_ns(monotonic_ns() + 100_000);
    }
    report.stopped_early = !alive;
    let flood_s = (monotonic_ns() - flood_start) as f64 / NS_PER_S as f64;
    report.flood_rate = if flood_s > 0.0 { flood_sent as f64 / flood_s } else { 0.0 };
    report.total = report.sent.values().flat_map(|by_topic| by_topic.values()).sum();
    drop(real);
    drop(topics);
    drop(node);
    write_report(&args.out, &report)?;
    Ok(report)
}

fn write_report(path: &Path, report: &HostileReport) -> Result<(), HostileError> {
    let text = serde_json::to_string_pretty(report).expect("a report serializes");
    // Written whole, then renamed: the supervisor reads only a complete report.
    let partial = path.with_extension("json.partial");
    std::fs::write(&partial, text)
        .and_then(|()| std::fs::rename(&partial, path))
        .map_err(|source| HostileError::Write { path: path.display().to_string(), source })
}

/// Takes the newest real state (the newest seq of this run from another process); `false` once the run has
/// ended (no new state for [`RUN_GONE_NS`]).
fn learn(
    real: &mut IpcSubscriber<PlantState>,
    seen: &mut Seen,
    report: &mut HostileReport,
    last_new_ns: &mut u64,
) -> bool {
    use iceoryx2::service::header::payload_header::PayloadHeader;
    let me = std::process::id();
    while let Ok(Some(sample)) = real.receive() {
        let pid = sample.header().node_id().pid::<iceoryx2::prelude::ipc::Service>().map_or(0, |p| p.value() as u32);
        let state = *sample.payload();
        if pid == me || state.header.run_id != seen.run_id || state.header.seq <= report.last_real_seq.unwrap_or(0) {
            continue;
        }
        seen.seq = state.header.seq;
        seen.cycle_start_ns = state.header.cycle_start_ns;
        seen.n_joints = state.n_joints;
        report.last_real_seq = Some(seen.seq);
        *last_new_ns = monotonic_ns();
    }
    monotonic_ns() - *last_new_ns < RUN_GONE_NS
}

/// With no new state for this long the run is taken as ended, and the injector stops.
const RUN_GONE_NS: u64 = 2 * NS_PER_S;

/// One forged sample to send: which forgery, on which topic, counted under which name.
#[derive(Debug, Clone, Copy)]
struct Shot {
    forgery: Forgery,
    /// Index into the topics: state, estimate, command, actuator, fault, then the checkpoint topics.
    topic: u64,
    /// The round it belongs to (it picks the poisoned field and the variant of a code).
    round: u64,
    /// The name it is counted under: the forgery, or the flood.
    label: Forgery,
}

/// The topics before the checkpoint topics: state, estimate, command, actuator, fault, trust.
const STREAM_TOPICS: u64 = 6;

fn topic_count(topics: &Topics) -> u64 {
    STREAM_TOPICS + topics.checkpoints.len() as u64
}

/// One forgery of `forgery` on every topic it applies to.
fn send_round(topics: &Topics, forgery: Forgery, round: u64, seen: &Seen, report: &mut HostileReport) {
    for topic in 0..topic_count(topics) {
        send_on(topics, Shot { forgery, topic, round, label: forgery }, seen, report);
    }
}

/// One forgery on the topic of this round, counted as the flood; returns the samples sent (0 or 1).
fn send_one(topics: &Topics, forgery: Forgery, round: u64, seen: &Seen, report: &mut HostileReport) -> u64 {
    let topic = round % topic_count(topics);
    send_on(topics, Shot { forgery, topic, round, label: Forgery::Flood }, seen, report)
}

/// The header a forgery carries.
fn header(forgery: Forgery, seen: &Seen, period_ns: u64) -> Header {
    let (run_id, seq) = match forgery {
        Forgery::OtherRun => (seen.run_id.wrapping_add(1).max(1), seen.seq + 1),
        Forgery::Stale => (seen.run_id, seen.seq.saturating_sub(50)),
        Forgery::Duplicate => (seen.run_id, seen.seq),
        Forgery::JumpAhead => (seen.run_id, seen.seq + 1000),
        Forgery::MaxSeq => (seen.run_id, u64::MAX),
        Forgery::AllZero => return Header::default(),
        _ => (seen.run_id, seen.seq + 1),
    };
    let ahead = seq.saturating_sub(seen.seq).min(1 << 20);
    Header::new(run_id, seq, seen.cycle_start_ns + ahead * period_ns)
}

/// A float a forgery puts in a field; `None` leaves the field's plausible value.
fn poison(forgery: Forgery) -> Option<f64> {
    match forgery {
        Forgery::NaN => Some(f64::NAN),
        Forgery::Infinite => Some(f64::INFINITY),
        Forgery::Huge => Some(1e300),
        _ => None,
    }
}

/// Writes the poison of `forgery` into field `round % fields.len()` of the arm's joints.
fn poison_joints(forgery: Forgery, round: u64, n_joints: u32, fields: &mut [&mut [f64; MAX_JOINTS]]) {
    if let Some(value) = poison(forgery) {
        let n = (n_joints as usize).clamp(1, MAX_JOINTS);
        let field = (round as usize) % fields.len();
        fields[field][(round as usize / fields.len()) % n] = value;
    }
}

fn joint_count(forgery: Forgery, seen: &Seen, round: u64) -> u32 {
    match forgery {
        Forgery::JointCount if round % 2 == 0 => 0,
        Forgery::JointCount => MAX_JOINTS as u32 + 1,
        _ => seen.n_joints,
    }
}

fn send_on(topics: &Topics, shot: Shot, seen: &Seen, report: &mut HostileReport) -> u64 {
    let Shot { forgery, topic, round, label } = shot;
    // Checkpoint forgeries go to the checkpoint topics only; the others everywhere.
    if forgery.checkpoint_only() && topic < STREAM_TOPICS {
        return 0;
    }
    let header = header(forgery, seen, NS_PER_MS);
    let bad_code = forgery == Forgery::BadCode;
    let n_joints = joint_count(forgery, seen, round);
    let zero = forgery == Forgery::AllZero;
    let (name, sent) = match topic {
        0 => {
            let mut s = PlantState { header, n_joints, applied_source: 1, ..PlantState::default() };
            s.true_uncertainty = [0.0; MAX_JOINTS];
            if bad_code {
                (s.applied_source, s.flags) = if round % 2 == 0 { (99, 0) } else { (1, 1 << 31) };
            }
            poison_joints(forgery, round, n_joints, &mut [&mut s.position, &mut s.velocity, &mut s.applied_torque]);
            if zero {
                s = PlantState { true_uncertainty: [0.0; MAX_JOINTS], applied_source: 0, ..PlantState::default() };
            }
            ("state", topics.state.publish(&s).is_ok())
        }
        1 => {
            let mut e = Estimate { header, n_joints, ..Estimate::default() };
            if bad_code {
                e.flags = 1 << 31;
            }
            poison_joints(forgery, round, n_joints, &mut [&mut e.delta_hat]);
            if zero {
                e = Estimate::default();
            }
            ("estimate", topics.estimate.publish(&e).is_ok())
        }
        2 => {
            let mut c = ControlCommand { header, n_joints, ..ControlCommand::default() };
            if bad_code {
                c.flags = 1 << 31;
            }
            poison_joints(forgery, round, n_joints, &mut [&mut c.torque, &mut c.upper_bound, &mut c.lower_bound]);
            if zero {
                c = ControlCommand::default();
            }
            ("command", topics.command.publish(&c).is_ok())
        }
        3 => {
            let mut a = ActuatorCommand { header, n_joints, source: 1, ..ActuatorCommand::default() };
            if bad_code {
                a.source = if round % 2 == 0 { 99 } else { 0 };
            }
            poison_joints(forgery, round, n_joints, &mut [&mut a.torque]);
            if zero {
                a = ActuatorCommand { source: 0, ..ActuatorCommand::default() };
            }
            ("actuator", topics.actuator.publish(&a).is_ok())
        }
        4 => {
            let mut f = FaultCommand {
                header,
                target: ProcessKind::Controller.code(),
                kind: 1,
                at_seq: seen.seq + 5,
                late_us: 0,
            };
            if bad_code {
                (f.target, f.kind) = if round % 2 == 0 { (99, 1) } else { (3, 99) };
            }
            if zero {
                f = FaultCommand::default();
            }
            ("fault", topics.fault.publish(&f).is_ok())
        }
        5 => {
            // Names the injector itself for every role: taken, it would make every process trust its forgeries.
            let me = std::process::id();
            let mut t = Trust { header, pids: [me; 3], reserved: 0 };
            if bad_code {
                t.reserved = 1;
            }
            if zero {
                t = Trust::default();
            }
            ("trust", topics.trust.publish(&t).is_ok())
        }
        _ => {
            let (name, outlet) = &topics.checkpoints[(topic - STREAM_TOPICS) as usize];
            let process = match name.rsplit('/').next() {
                Some("plant") => ProcessKind::Plant,
                Some("observer") => ProcessKind::Observer,
                _ => ProcessKind::Controller,
            };
            let mut c = Checkpoint { header, process: process.code(), kind: 2 | 1 << 8, ..Checkpoint::default() };
            c.n_values = 24;
            match forgery {
                Forgery::CorruptCheckpoint if round % 2 == 0 => c.n_values = CHECKPOINT_CAPACITY as u32 + 1,
                Forgery::CorruptCheckpoint => {
                    c.n_values = 4;
                    c.values[10] = 1.0;
                }
                Forgery::TruncatedCheckpoint => c.n_values = 1,
                Forgery::BadCode => c.process = 99,
                _ => {}
            }
            if let Some(value) = poison(forgery) {
                c.values[(round as usize) % c.n_values as usize] = value;
            }
            if zero {
                c = Checkpoint::default();
            }
            (name.as_str(), outlet.publish(&c).is_ok())
        }
    };
    if !sent {
        report.send_errors += 1;
        return 0;
    }
    *report.sent.entry(label.name().to_owned()).or_default().entry(name.to_owned()).or_default() += 1;
    1
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::WirePayload;

    fn seen() -> Seen {
        Seen { run_id: 7, seq: 1000, cycle_start_ns: 5_000_000_000, n_joints: 3 }
    }

    #[test]
    fn the_wire_knows_every_command_source_code() {
        let mut codes: Vec<u32> = control_core::safety::CommandSource::ALL.iter().map(|s| s.code()).collect();
        codes.sort_unstable();
        assert_eq!(codes, ipc_types::SOURCE_CODES);
    }

    #[test]
    fn headers_forge_what_they_say() {
        let s = seen();
        assert_eq!(header(Forgery::OtherRun, &s, NS_PER_MS).run_id, 8);
        assert_eq!(header(Forgery::Stale, &s, NS_PER_MS).seq, 950);
        assert_eq!(header(Forgery::Duplicate, &s, NS_PER_MS).seq, 1000);
        assert_eq!(header(Forgery::NextSeq, &s, NS_PER_MS).seq, 1001);
        assert_eq!(header(Forgery::JumpAhead, &s, NS_PER_MS).seq, 2000);
        assert_eq!(header(Forgery::MaxSeq, &s, NS_PER_MS).seq, u64::MAX);
        assert_eq!(header(Forgery::AllZero, &s, NS_PER_MS), Header::default());
    }

    #[test]
    fn structural_forgeries_are_malformed_on_the_wire() {
        let s = seen();
        for round in 0..2 {
            let n_joints = joint_count(Forgery::JointCount, &s, round);
            let a = ActuatorCommand { n_joints, source: 1, ..ActuatorCommand::default() };
            assert!(a.check().is_err(), "n_joints {n_joints}");
        }
        let a = ActuatorCommand { n_joints: 3, source: 99, ..ActuatorCommand::default() };
        assert!(a.check().is_err());
        let mut poisoned = [[0.0; MAX_JOINTS]; 2];
        let [first, second] = &mut poisoned;
        poison_joints(Forgery::NaN, 3, 3, &mut [first, second]);
        assert_eq!(poisoned.iter().flatten().filter(|v| v.is_nan()).count(), 1);
    }
}
