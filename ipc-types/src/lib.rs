//! Wire types of the robot control stack: the payloads that cross process boundaries as
//! zero-copy iceoryx2 samples, the integer codes that stand for enums on the wire, the service
//! names under a per-run prefix and the QoS sizes every process must agree on.
//!
//! Invariants:
//! - Every payload is `#[repr(C)]`, `Copy`, `ZeroCopySend` and made of fixed-size fields only.
//! - Every payload has an explicit, versioned `#[type_name(..)]`, so that its identity does not
//!   depend on module paths or the compiler. iceoryx2 compares the type name, the size and the
//!   alignment when a port opens a service; a mismatch fails with `IncompatibleTypes`.
//!   Change the `.vN` suffix whenever the layout of a payload changes.
//! - Enums travel as `u32` codes. Code 0 is never a valid variant, so a zeroed sample can not be
//!   mistaken for a real one. Decoding is `TryFrom<u32>`, which fails with [`CodeDecodeError`].
//! - No logic here beyond constructors, accessors and decoding.

use core::fmt;
use core::marker::PhantomData;

use iceoryx2::prelude::ZeroCopySend;

/// The most joints an arm may have. Every joint array on the wire has this length; a payload's `n_joints` says
/// how many of its leading values are the arm's (the rest are zero).
pub const MAX_JOINTS: usize = 7;

/// The first `N` values of a joint array whose payload says it carries `n_joints`, or `None` if that is not `N`
/// (a sample of another arm, or a zeroed one).
pub fn joints_of<const N: usize>(values: &[f64; MAX_JOINTS], n_joints: u32) -> Option<[f64; N]> {
    if n_joints as usize != N || N > MAX_JOINTS {
        return None;
    }
    let mut out = [0.0; N];
    out.copy_from_slice(&values[..N]);
    Some(out)
}

/// A joint array carrying `values` (at most [`MAX_JOINTS`]), zero after them.
pub fn joint_array<const N: usize>(values: &[f64; N]) -> [f64; MAX_JOINTS] {
    let mut out = [0.0; MAX_JOINTS];
    out[..N].copy_from_slice(values);
    out
}

/// Capacity of the generic checkpoint blob, in `f64` values.
pub const CHECKPOINT_CAPACITY: usize = 64;

// ---------------------------------------------------------------------------------------------
// Enum codes
// ---------------------------------------------------------------------------------------------

/// A `u32` code on the wire that names no variant of the expected enum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CodeDecodeError {
    /// The Rust enum the code was decoded into, for example `"CommandSource"`.
    pub enum_name: &'static str,
    /// The code that was received.
    pub code: u32,
}

impl fmt::Display for CodeDecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} is not a valid {} code", self.code, self.enum_name)
    }
}

impl std::error::Error for CodeDecodeError {}

/// Declares a fieldless enum with explicit, non-zero `u32` codes, plus `code()`, `From<Self> for
/// u32`, `TryFrom<u32>` and `ALL`.
macro_rules! wire_enum {
    (
        $(#[$meta:meta])*
        pub enum $name:ident {
            $( $(#[$vmeta:meta])* $variant:ident = $code:literal, )+
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        #[repr(u32)]
        pub enum $name {
            $( $(#[$vmeta])* $variant = $code, )+
        }

        impl $name {
            /// Every variant, in code order.
            pub const ALL: &'static [$name] = &[ $( $name::$variant, )+ ];

            /// The code of this variant on the wire.
            pub const fn code(self) -> u32 {
                self as u32
            }
        }

        impl From<$name> for u32 {
            fn from(value: $name) -> u32 {
                value.code()
            }
        }

        impl TryFrom<u32> for $name {
            type Error = CodeDecodeError;

            fn try_from(code: u32) -> Result<Self, Self::Error> {
                match code {
                    $( $code => Ok($name::$variant), )+
                    _ => Err(CodeDecodeError { enum_name: stringify!($name), code }),
                }
            }
        }
    };
}

/// Wire code of the hold the plant applies before any command came (`control_core::safety::CommandSource` owns
/// the codes of the command sources; this crate carries them as `u32`).
pub const SOURCE_CODE_HOLD_STARTUP: u32 = 5;

wire_enum! {
    /// The processes of the stack.
    pub enum ProcessKind {
        Plant = 1,
        Observer = 2,
        Controller = 3,
        Supervisor = 4,
    }
}

impl ProcessKind {
    /// Lower-case name, used in service names and logs.
    pub const fn as_str(self) -> &'static str {
        match self {
            ProcessKind::Plant => "plant",
            ProcessKind::Observer => "observer",
            ProcessKind::Controller => "controller",
            ProcessKind::Supervisor => "supervisor",
        }
    }
}

impl fmt::Display for ProcessKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

wire_enum! {
    /// Faults the supervisor can inject into a child, in band.
    pub enum FaultKind {
        /// The target publishes NaN in its output for cycle `at_seq`.
        Nan = 1,
        /// The target delays its output for cycle `at_seq` by `late_us`.
        Late = 2,
    }
}

// ---------------------------------------------------------------------------------------------
// Flag bits
// ---------------------------------------------------------------------------------------------

/// Bits of [`PlantState::flags`].
pub mod state_flags {
    /// `true_uncertainty` holds simulation truth (unset on hardware, where it is NaN).
    pub const SIMULATED: u32 = 1 << 0;
    /// The plant resumed from a checkpoint in this cycle.
    pub const RESTORED: u32 = 1 << 1;
    /// No actuator command for cycle k-1 reached the plant in time; it applied hold itself.
    pub const WATCHDOG_HOLD: u32 = 1 << 2;
    /// The plant is stopping; this is its last state.
    pub const FINAL: u32 = 1 << 3;
    /// The plant woke more than a period late and moved its grid forward instead of bursting through the missed
    /// ticks; `tick_lateness_ns` holds the lateness it woke with, the header the realigned tick.
    pub const GRID_SLIPPED: u32 = 1 << 4;
    /// Actuator command k-1 came by the watchdog deadline (the drive applied it, or held if its torque failed
    /// the drive's check); unset when none came and the drive fell back on its own.
    pub const COMMAND_IN_TIME: u32 = 1 << 5;
    /// Every bit above.
    pub const ALL: u32 = SIMULATED | RESTORED | WATCHDOG_HOLD | FINAL | GRID_SLIPPED | COMMAND_IN_TIME;
}

/// Bits of [`Estimate::flags`].
pub mod estimate_flags {
    /// First estimate of a run (no x_(k-1) yet); `delta_hat` is the initial value.
    pub const INITIAL: u32 = 1 << 0;
    /// The observer resumed from a checkpoint in this cycle.
    pub const RESTORED: u32 = 1 << 1;
    /// x_(k-1) was missing (seq gap); the update used the last state it had.
    pub const STATE_GAP: u32 = 1 << 2;
    /// Every bit above.
    pub const ALL: u32 = INITIAL | RESTORED | STATE_GAP;
}

/// Bits of [`ControlCommand::flags`].
pub mod command_flags {
    /// No estimate for this seq arrived in time: the controller used the last `delta_hat`.
    pub const DEGRADED: u32 = 1 << 0;
    /// The performance envelope was re-armed from the current error in this cycle.
    pub const ENVELOPE_REARMED: u32 = 1 << 1;
    /// The controller resumed from a checkpoint in this cycle.
    pub const RESTORED: u32 = 1 << 2;
    /// Reserved: a controller that clips its torque to the limits sets it (the controllers here never clip: the
    /// gate rejects a torque over the limits).
    pub const SATURATED: u32 = 1 << 3;
    /// The control step failed (a non-finite input, or the law's transform undefined): `torque` is NaN, and the
    /// gate holds in this cycle.
    pub const STEP_FAILED: u32 = 1 << 4;
    /// Every bit above.
    pub const ALL: u32 = DEGRADED | ENVELOPE_REARMED | RESTORED | SATURATED | STEP_FAILED;
}

// ---------------------------------------------------------------------------------------------
// Payloads
// ---------------------------------------------------------------------------------------------

/// Common header of every sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("robot_stack.Header.v1")]
pub struct Header {
    /// Identifies the run; a receiver drops samples of another run.
    pub run_id: u64,
    /// Cycle number k.
    pub seq: u64,
    /// CLOCK_MONOTONIC time of the cycle's grid tick t_k, in ns.
    pub cycle_start_ns: u64,
    /// CLOCK_MONOTONIC time at which the sample was sent, in ns.
    pub sent_ns: u64,
}

/// The run id of warm-up samples. Before tick 0 the plant sends one warm-up state and every process answers on
/// its outlets, so that each subscriber maps its publisher's data segment and each notifier connects to its
/// listeners then, not in cycle 0 (in which those first-use calls cost several hundred us here). No run has this
/// id; receivers drop warm-ups without counting them.
pub const WARMUP_RUN_ID: u64 = 0;

impl Header {
    /// A header for cycle `seq` of run `run_id`; `sent_ns` is filled in when sending.
    pub const fn new(run_id: u64, seq: u64, cycle_start_ns: u64) -> Self {
        Self { run_id, seq, cycle_start_ns, sent_ns: 0 }
    }

    /// The header of a warm-up sample ([`WARMUP_RUN_ID`]).
    pub const fn warmup() -> Self {
        Self::new(WARMUP_RUN_ID, 0, 0)
    }

    pub const fn is_warmup(&self) -> bool {
        self.run_id == WARMUP_RUN_ID
    }
}

/// A payload that starts with a [`Header`]. Lets generic transport code stamp `sent_ns`, filter by run and seq, and
/// refuse a malformed sample without knowing the payload.
pub trait WirePayload: Copy + fmt::Debug + ZeroCopySend + 'static {
    fn header(&self) -> &Header;
    fn header_mut(&mut self) -> &mut Header;
    /// Checks the fields whose every valid value is known here: joint counts, reserved words, enum codes, flag
    /// bits and lengths. Float values are the receiver's to judge (a NaN torque is a fault to cover, not a
    /// malformed sample).
    fn check(&self) -> Result<(), Malformed>;
}

/// Why a sample is malformed: a field holds a value that no sender of this build writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Malformed {
    /// `n_joints` is not 1..=[`MAX_JOINTS`].
    JointCount(u32),
    /// A joint array has a non-zero value after the arm's joints.
    UnusedJoint { field: &'static str },
    /// A reserved word is not zero.
    Reserved,
    /// An enum field holds a code of no variant.
    Code { field: &'static str, code: u32 },
    /// A flag word has bits no flag uses.
    Flags { field: &'static str, bits: u32 },
    /// A length exceeds its array.
    Length { field: &'static str, len: u32 },
}

impl fmt::Display for Malformed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::JointCount(n) => write!(f, "n_joints {n} is not 1 to {MAX_JOINTS}"),
            Self::UnusedJoint { field } => write!(f, "{field} has a value after the arm's joints"),
            Self::Reserved => write!(f, "a reserved word is not zero"),
            Self::Code { field, code } => write!(f, "{field} code {code} names no variant"),
            Self::Flags { field, bits } => write!(f, "{field} has unknown bits {bits:#x}"),
            Self::Length { field, len } => write!(f, "{field} length {len} exceeds its capacity"),
        }
    }
}

impl std::error::Error for Malformed {}

/// Wire codes of the command sources (`control_core::safety::CommandSource` owns them: 1-6 and 8).
pub const SOURCE_CODES: [u32; 7] = [1, 2, 3, 4, 5, 6, 8];

fn check_code(field: &'static str, code: u32, valid: bool) -> Result<(), Malformed> {
    if valid {
        Ok(())
    } else {
        Err(Malformed::Code { field, code })
    }
}

fn check_source(field: &'static str, code: u32) -> Result<(), Malformed> {
    check_code(field, code, SOURCE_CODES.contains(&code))
}

fn check_flags(field: &'static str, bits: u32, known: u32) -> Result<(), Malformed> {
    match bits & !known {
        0 => Ok(()),
        unknown => Err(Malformed::Flags { field, bits: unknown }),
    }
}

/// `n_joints` in range, the reserved word zero, and every array of `arrays` zero after the arm's joints.
fn check_joints(n_joints: u32, reserved: u32, arrays: &[(&'static str, &[f64; MAX_JOINTS])]) -> Result<(), Malformed> {
    if n_joints == 0 || n_joints as usize > MAX_JOINTS {
        return Err(Malformed::JointCount(n_joints));
    }
    if reserved != 0 {
        return Err(Malformed::Reserved);
    }
    for (field, values) in arrays {
        // Bit patterns, not values: -0.0 and NaN after the joints are malformed too.
        if values[n_joints as usize..].iter().any(|v| v.to_bits() != 0) {
            return Err(Malformed::UnusedJoint { field });
        }
    }
    Ok(())
}

macro_rules! impl_wire_payload {
    ($($payload:ty),+ $(,)?) => {
        $(
            impl WirePayload for $payload {
                fn header(&self) -> &Header {
                    &self.header
                }
                fn header_mut(&mut self) -> &mut Header {
                    &mut self.header
                }
                fn check(&self) -> Result<(), Malformed> {
                    self.check_fields()
                }
            }
        )+
    };
}

impl_wire_payload!(
    PlantState,
    Estimate,
    ControlCommand,
    ActuatorCommand,
    Checkpoint,
    FaultCommand,
    StatusSample,
    Trust
);

/// State x_k published by the plant at t_k.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("robot_stack.PlantState.v2")]
pub struct PlantState {
    pub header: Header,
    /// The arm's number of joints: the leading values of each joint array that are meaningful (1..=[`MAX_JOINTS`]).
    pub n_joints: u32,
    /// Zero; keeps the joint arrays 8-byte aligned without implicit padding.
    pub reserved: u32,
    /// Joint positions, rad.
    pub position: [f64; MAX_JOINTS],
    /// Joint velocities, rad/s.
    pub velocity: [f64; MAX_JOINTS],
    /// Torque applied over cycle k-1, N m.
    pub applied_torque: [f64; MAX_JOINTS],
    /// command source code (`control_core::safety::CommandSource`) of `applied_torque`.
    pub applied_source: u32,
    /// [`state_flags`] bits.
    pub flags: u32,
    /// Simulation time at t_k, s.
    pub sim_time: f64,
    /// Simulation truth of the lumped uncertainty over k-1, rad/s^2; NaN when not available.
    pub true_uncertainty: [f64; MAX_JOINTS],
    /// How late the plant woke for tick t_k, ns.
    pub tick_lateness_ns: u64,
    /// CLOCK_MONOTONIC time at which actuator command k-1 reached the plant, ns (0: none).
    pub command_recv_ns: u64,
    /// Seq of the actuator command applied over k-1.
    pub command_seq: u64,
}

impl Default for PlantState {
    fn default() -> Self {
        Self {
            header: Header::default(),
            n_joints: 0,
            reserved: 0,
            position: [0.0; MAX_JOINTS],
            velocity: [0.0; MAX_JOINTS],
            applied_torque: [0.0; MAX_JOINTS],
            applied_source: SOURCE_CODE_HOLD_STARTUP,
            flags: 0,
            sim_time: 0.0,
            true_uncertainty: [f64::NAN; MAX_JOINTS],
            tick_lateness_ns: 0,
            command_recv_ns: 0,
            command_seq: 0,
        }
    }
}

impl PlantState {
    /// Position and velocity for an arm of `N` joints, or `None` if the state is of another number of joints.
    pub fn joint_state<const N: usize>(&self) -> Option<([f64; N], [f64; N])> {
        Some((joints_of(&self.position, self.n_joints)?, joints_of(&self.velocity, self.n_joints)?))
    }
}

/// Uncertainty estimate Delta_hat_k published by the observer.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("robot_stack.Estimate.v2")]
pub struct Estimate {
    pub header: Header,
    /// The arm's number of joints: the leading values of each joint array that are meaningful (1..=[`MAX_JOINTS`]).
    pub n_joints: u32,
    /// Zero; keeps the joint arrays 8-byte aligned without implicit padding.
    pub reserved: u32,
    /// Estimated lumped uncertainty Delta_hat, rad/s^2.
    pub delta_hat: [f64; MAX_JOINTS],
    /// [`estimate_flags`] bits.
    pub flags: u32,
    /// CLOCK_MONOTONIC time at which state k reached the observer, ns.
    pub state_recv_ns: u64,
    /// Time spent in the observer update, ns.
    pub compute_ns: u64,
}

/// Control command u_k published by the controller.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("robot_stack.ControlCommand.v2")]
pub struct ControlCommand {
    pub header: Header,
    /// The arm's number of joints: the leading values of each joint array that are meaningful (1..=[`MAX_JOINTS`]).
    pub n_joints: u32,
    /// Zero; keeps the joint arrays 8-byte aligned without implicit padding.
    pub reserved: u32,
    /// Commanded joint torque, N m.
    pub torque: [f64; MAX_JOINTS],
    /// [`command_flags`] bits.
    pub flags: u32,
    /// Seq of the estimate that was used.
    pub estimate_seq: u64,
    /// CLOCK_MONOTONIC time at which state k reached the controller, ns.
    pub state_recv_ns: u64,
    /// CLOCK_MONOTONIC time at which the estimate reached the controller, ns (0: none).
    pub estimate_recv_ns: u64,
    /// Time spent in the control law, ns.
    pub compute_ns: u64,
    /// Upper bound of the prescribed band in use, rad (telemetry).
    pub upper_bound: [f64; MAX_JOINTS],
    /// Lower bound of the prescribed band in use, rad (telemetry).
    pub lower_bound: [f64; MAX_JOINTS],
}

/// Actuator command k published by the supervisor gate: what the plant shall apply.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("robot_stack.ActuatorCommand.v2")]
pub struct ActuatorCommand {
    pub header: Header,
    /// The arm's number of joints: the leading values of each joint array that are meaningful (1..=[`MAX_JOINTS`]).
    pub n_joints: u32,
    /// Zero; keeps the joint arrays 8-byte aligned without implicit padding.
    pub reserved: u32,
    /// Joint torque to apply over [t_k, t_(k+1)], N m.
    pub torque: [f64; MAX_JOINTS],
    /// command source code (`control_core::safety::CommandSource`).
    pub source: u32,
}

impl Default for ActuatorCommand {
    fn default() -> Self {
        Self {
            header: Header::default(),
            n_joints: 0,
            reserved: 0,
            torque: [0.0; MAX_JOINTS],
            source: SOURCE_CODE_HOLD_STARTUP,
        }
    }
}

/// The checkpoint blob does not have room for the values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CheckpointCapacityError {
    /// Number of values that were offered.
    pub n_values: usize,
}

impl fmt::Display for CheckpointCapacityError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} checkpoint values exceed the capacity of {CHECKPOINT_CAPACITY}", self.n_values)
    }
}

impl std::error::Error for CheckpointCapacityError {}

/// Full internal state of a stateful process after cycle `header.seq`, published every cycle.
/// The library code that owns the state serializes it into `values`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("robot_stack.Checkpoint.v1")]
pub struct Checkpoint {
    pub header: Header,
    /// [`ProcessKind`] code of the publisher.
    pub process: u32,
    /// Layout code chosen by the serializing library (which algorithm, which version), so that a
    /// restarted process can refuse a checkpoint it does not understand.
    pub kind: u32,
    /// Number of meaningful entries in `values`.
    pub n_values: u32,
    pub values: [f64; CHECKPOINT_CAPACITY],
}

impl Default for Checkpoint {
    fn default() -> Self {
        Self { header: Header::default(), process: 0, kind: 0, n_values: 0, values: [0.0; CHECKPOINT_CAPACITY] }
    }
}

impl Checkpoint {
    /// A checkpoint holding a copy of `values`.
    pub fn new(
        header: Header,
        process: ProcessKind,
        kind: u32,
        values: &[f64],
    ) -> Result<Self, CheckpointCapacityError> {
        if values.len() > CHECKPOINT_CAPACITY {
            return Err(CheckpointCapacityError { n_values: values.len() });
        }
        let mut checkpoint =
            Self { header, process: process.code(), kind, n_values: values.len() as u32, ..Self::default() };
        checkpoint.values[..values.len()].copy_from_slice(values);
        Ok(checkpoint)
    }

    /// A 64-bit FNV-1a digest of `values` (the bits of each f64, little-endian): a restarted process reports the
    /// digest of the checkpoint it resumed from, so that a replay can check it recomputed the same state.
    pub fn digest(values: &[f64]) -> u64 {
        let mut hash = 0xcbf2_9ce4_8422_2325u64;
        for byte in values.iter().flat_map(|v| v.to_bits().to_le_bytes()) {
            hash ^= u64::from(byte);
            hash = hash.wrapping_mul(0x0000_0100_0000_01b3);
        }
        hash
    }

    /// The meaningful values (at most [`CHECKPOINT_CAPACITY`], whatever `n_values` claims).
    pub fn values(&self) -> &[f64] {
        let n_values = (self.n_values as usize).min(CHECKPOINT_CAPACITY);
        &self.values[..n_values]
    }

    /// Decodes `process`.
    pub fn process(&self) -> Result<ProcessKind, CodeDecodeError> {
        ProcessKind::try_from(self.process)
    }
}

/// In-band fault injection, supervisor -> children.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("robot_stack.FaultCommand.v1")]
pub struct FaultCommand {
    pub header: Header,
    /// [`ProcessKind`] code of the process that shall misbehave.
    pub target: u32,
    /// [`FaultKind`] code.
    pub kind: u32,
    /// Cycle at which the fault happens.
    pub at_seq: u64,
    /// Delay for [`FaultKind::Late`], us.
    pub late_us: u64,
}

impl FaultCommand {
    /// Decodes `target`.
    pub fn target(&self) -> Result<ProcessKind, CodeDecodeError> {
        ProcessKind::try_from(self.target)
    }

    /// Decodes `kind`.
    pub fn kind(&self) -> Result<FaultKind, CodeDecodeError> {
        FaultKind::try_from(self.kind)
    }
}

/// The processes outside the supervisor's tree that the stack takes samples from: the external processes the
/// supervisor adopted (`supervisor run --external`), supervisor -> every process. A receiver takes it only from
/// the supervisor's own process, and trusts each pid named beside the supervisor's tree.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("robot_stack.Trust.v1")]
pub struct Trust {
    /// `seq` counts trust samples (not cycles); `cycle_start_ns` is the time it was made.
    pub header: Header,
    /// The pid of the process adopted for the plant, the observer and the controller, in that order; 0 for a role
    /// the supervisor runs itself (or one not adopted yet).
    pub pids: [u32; 3],
    pub reserved: u32,
}

impl Trust {
    /// The pids named, without the zeros.
    pub fn named(&self) -> impl Iterator<Item = u32> + '_ {
        self.pids.iter().copied().filter(|pid| *pid != 0)
    }
}

/// Bytes of JSON a [`StatusSample`] carries at most.
pub const STATUS_JSON_CAPACITY: usize = 16 * 1024;

/// The supervisor's live status, supervisor -> monitors, 10-20 times a second from a thread off the real-time
/// path. The body is a UTF-8 JSON document (the supervisor's `LiveStatus`, versioned inside); a status that does
/// not fit is not sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("robot_stack.Status.v1")]
pub struct StatusSample {
    /// `seq` counts status samples (not cycles); `cycle_start_ns` is the newest recorded cycle's tick.
    pub header: Header,
    /// Meaningful bytes of `json`.
    pub len: u32,
    pub reserved: u32,
    pub json: [u8; STATUS_JSON_CAPACITY],
}

impl Default for StatusSample {
    fn default() -> Self {
        Self { header: Header::default(), len: 0, reserved: 0, json: [0; STATUS_JSON_CAPACITY] }
    }
}

/// A status document longer than [`STATUS_JSON_CAPACITY`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StatusCapacityError {
    pub len: usize,
}

impl fmt::Display for StatusCapacityError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "status of {} bytes exceeds the sample's capacity of {STATUS_JSON_CAPACITY}", self.len)
    }
}

impl std::error::Error for StatusCapacityError {}

impl StatusSample {
    /// Copies `json` into the sample.
    pub fn set_json(&mut self, json: &[u8]) -> Result<(), StatusCapacityError> {
        if json.len() > STATUS_JSON_CAPACITY {
            return Err(StatusCapacityError { len: json.len() });
        }
        self.json[..json.len()].copy_from_slice(json);
        self.len = json.len() as u32;
        Ok(())
    }

    /// The meaningful bytes (at most [`STATUS_JSON_CAPACITY`], whatever `len` claims).
    pub fn json(&self) -> &[u8] {
        &self.json[..(self.len as usize).min(STATUS_JSON_CAPACITY)]
    }
}

impl PlantState {
    fn check_fields(&self) -> Result<(), Malformed> {
        check_joints(
            self.n_joints,
            self.reserved,
            &[("position", &self.position), ("velocity", &self.velocity), ("applied_torque", &self.applied_torque)],
        )?;
        // true_uncertainty is NaN after the joints too when the plant has no truth.
        check_source("applied_source", self.applied_source)?;
        check_flags("flags", self.flags, state_flags::ALL)
    }
}

impl Estimate {
    fn check_fields(&self) -> Result<(), Malformed> {
        check_joints(self.n_joints, self.reserved, &[("delta_hat", &self.delta_hat)])?;
        check_flags("flags", self.flags, estimate_flags::ALL)
    }
}

impl ControlCommand {
    fn check_fields(&self) -> Result<(), Malformed> {
        check_joints(
            self.n_joints,
            self.reserved,
            &[("torque", &self.torque), ("upper_bound", &self.upper_bound), ("lower_bound", &self.lower_bound)],
        )?;
        check_flags("flags", self.flags, command_flags::ALL)
    }
}

impl ActuatorCommand {
    fn check_fields(&self) -> Result<(), Malformed> {
        check_joints(self.n_joints, self.reserved, &[("torque", &self.torque)])?;
        check_source("source", self.source)
    }
}

impl Checkpoint {
    fn check_fields(&self) -> Result<(), Malformed> {
        check_code("process", self.process, ProcessKind::try_from(self.process).is_ok())?;
        if self.n_values as usize > CHECKPOINT_CAPACITY {
            return Err(Malformed::Length { field: "n_values", len: self.n_values });
        }
        if self.values[self.n_values as usize..].iter().any(|v| v.to_bits() != 0) {
            return Err(Malformed::UnusedJoint { field: "values" });
        }
        Ok(())
    }
}

impl FaultCommand {
    fn check_fields(&self) -> Result<(), Malformed> {
        check_code("target", self.target, ProcessKind::try_from(self.target).is_ok())?;
        check_code("kind", self.kind, FaultKind::try_from(self.kind).is_ok())
    }
}

impl Trust {
    fn check_fields(&self) -> Result<(), Malformed> {
        if self.reserved != 0 {
            return Err(Malformed::Reserved);
        }
        Ok(())
    }
}

impl StatusSample {
    fn check_fields(&self) -> Result<(), Malformed> {
        if self.reserved != 0 {
            return Err(Malformed::Reserved);
        }
        if self.len as usize > STATUS_JSON_CAPACITY {
            return Err(Malformed::Length { field: "len", len: self.len });
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// QoS
// ---------------------------------------------------------------------------------------------

/// Quality of service of a publish-subscribe service. Whoever creates the service sets these;
/// whoever opens it requests them as minimums, except `safe_overflow`, which must be equal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PubSubQos {
    /// Publishers at the same time: one live publisher, headroom for a restarted one whose dead
    /// predecessor has not been cleaned up yet, and one more, so that a stray process that opens the
    /// topic (its samples are dropped by origin) can not take a restarted process's place.
    pub max_publishers: usize,
    /// Subscribers at the same time: consumers, supervisor, telemetry, plus restart headroom.
    pub max_subscribers: usize,
    /// Nodes that may open the service at the same time.
    pub max_nodes: usize,
    /// Samples a publisher keeps for subscribers that connect later.
    pub history_size: usize,
    /// Samples a subscriber queues before the oldest is overwritten.
    pub subscriber_buffer_size: usize,
    /// Samples a subscriber may hold (borrow) at the same time.
    pub subscriber_max_borrowed_samples: usize,
    /// Samples a publisher may loan at the same time.
    pub publisher_max_loaned_samples: usize,
    /// A full subscriber buffer overwrites its oldest sample instead of blocking the publisher.
    pub safe_overflow: bool,
}

/// Per-cycle data (state, estimate, command, actuator). History 1 lets a subscriber that
/// connects late (startup race, restart) get the newest sample on the publisher's next
/// `send()` or `update_connections()`; receivers drop it by seq if it is stale. The buffer
/// holds 1024 cycles (1.024 s at 1 kHz): the supervisor records every state, runs last, and
/// after a stall of the VM (300 ms happen under load) it catches up from the queue. Each
/// publisher's segment grows with it: 8 subscribers x 1024 samples, a few MiB per topic.
pub const STREAM_QOS: PubSubQos = PubSubQos {
    max_publishers: 3,
    max_subscribers: 8,
    max_nodes: 16,
    history_size: 1,
    subscriber_buffer_size: 1024,
    subscriber_max_borrowed_samples: 2,
    publisher_max_loaned_samples: 2,
    safe_overflow: true,
};

/// Checkpoints: a subscriber only ever wants the newest one.
pub const CHECKPOINT_QOS: PubSubQos = PubSubQos {
    max_publishers: 3,
    max_subscribers: 4,
    max_nodes: 16,
    history_size: 1,
    subscriber_buffer_size: 4,
    subscriber_max_borrowed_samples: 1,
    publisher_max_loaned_samples: 2,
    safe_overflow: true,
};

/// Fault commands: rare, none may be lost.
pub const FAULT_QOS: PubSubQos = PubSubQos {
    max_publishers: 3,
    max_subscribers: 8,
    max_nodes: 16,
    history_size: 0,
    subscriber_buffer_size: 8,
    subscriber_max_borrowed_samples: 2,
    publisher_max_loaned_samples: 2,
    safe_overflow: true,
};

/// Live status: monitors come and go and only want the newest; several may watch at once. A monitor that does not
/// read costs the publisher nothing (its oldest sample is overwritten).
pub const STATUS_QOS: PubSubQos = PubSubQos {
    max_publishers: 1,
    max_subscribers: 16,
    max_nodes: 20,
    history_size: 1,
    subscriber_buffer_size: 2,
    subscriber_max_borrowed_samples: 1,
    publisher_max_loaned_samples: 2,
    safe_overflow: true,
};

/// Trust: the supervisor's one publisher sends it when the adopted processes change and in every cycle while any
/// role is external; a process that connects late gets the newest from the history.
pub const TRUST_QOS: PubSubQos = PubSubQos {
    max_publishers: 2,
    max_subscribers: 8,
    max_nodes: 20,
    history_size: 1,
    subscriber_buffer_size: 2,
    subscriber_max_borrowed_samples: 1,
    publisher_max_loaned_samples: 2,
    safe_overflow: true,
};

/// Quality of service of an event (wake-up) service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EventQos {
    pub max_notifiers: usize,
    pub max_listeners: usize,
    pub max_nodes: usize,
    /// Largest event id used on the service.
    pub event_id_max_value: usize,
}

/// Wake-up events: a notifier per publisher (plus restart headroom), a listener per consumer.
pub const EVENT_QOS: EventQos = EventQos { max_notifiers: 4, max_listeners: 8, max_nodes: 16, event_id_max_value: 15 };

/// Event id notified after a new sample was sent on the paired topic.
pub const EVENT_ID_SAMPLE: usize = 1;

// ---------------------------------------------------------------------------------------------
// Service names
// ---------------------------------------------------------------------------------------------

/// Longest service name iceoryx2 0.10 accepts.
pub const MAX_SERVICE_NAME_LEN: usize = 255;

/// Longest run prefix [`ServiceNames::new`] accepts, so that every name built from it fits.
pub const MAX_PREFIX_LEN: usize = 200;

/// A run prefix that can not be used to build service names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServiceNamesCreateError {
    /// The prefix is empty.
    Empty,
    /// The prefix is longer than [`MAX_PREFIX_LEN`].
    TooLong { len: usize },
    /// The prefix contains a character other than `[A-Za-z0-9_.-/]`, or starts or ends with `/`.
    InvalidCharacter,
}

impl fmt::Display for ServiceNamesCreateError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Empty => write!(f, "the service name prefix is empty"),
            Self::TooLong { len } => {
                write!(f, "the service name prefix has {len} bytes, at most {MAX_PREFIX_LEN} are allowed")
            }
            Self::InvalidCharacter => {
                write!(f, "the service name prefix may contain only [A-Za-z0-9_.-/] and must not start or end with '/'")
            }
        }
    }
}

impl std::error::Error for ServiceNamesCreateError {}

/// A publish-subscribe service: its name, QoS and payload type.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicSpec<T> {
    /// Full service name, for example `"run-42/state"`.
    pub name: String,
    pub qos: PubSubQos,
    /// The event service whose listeners are woken after a sample was sent on this topic.
    pub event: EventSpec,
    payload: PhantomData<fn() -> T>,
}

/// An event service: its name and QoS.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EventSpec {
    /// Full service name, for example `"run-42/event/state"`.
    pub name: String,
    pub qos: EventQos,
}

/// Builds every service name of one run under a common prefix.
///
/// Topics are `"{prefix}/{topic}"`, their wake-up events `"{prefix}/event/{topic}"`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    prefix: String,
}

impl ServiceNames {
    /// Names under `prefix`, which may contain `[A-Za-z0-9_.-/]` and must not start or end with `/`.
    pub fn new(prefix: &str) -> Result<Self, ServiceNamesCreateError> {
        if prefix.is_empty() {
            return Err(ServiceNamesCreateError::Empty);
        }
        if prefix.len() > MAX_PREFIX_LEN {
            return Err(ServiceNamesCreateError::TooLong { len: prefix.len() });
        }
        let valid_char = |c: char| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.' | '/');
        if !prefix.chars().all(valid_char) || prefix.starts_with('/') || prefix.ends_with('/') {
            return Err(ServiceNamesCreateError::InvalidCharacter);
        }
        Ok(Self { prefix: prefix.to_owned() })
    }

    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    fn topic<T>(&self, topic: &str, qos: PubSubQos) -> TopicSpec<T> {
        TopicSpec {
            name: format!("{}/{topic}", self.prefix),
            qos,
            event: EventSpec { name: format!("{}/event/{topic}", self.prefix), qos: EVENT_QOS },
            payload: PhantomData,
        }
    }

    /// Plant state x_k: `"{prefix}/state"`.
    pub fn state(&self) -> TopicSpec<PlantState> {
        self.topic("state", STREAM_QOS)
    }

    /// Observer estimate: `"{prefix}/estimate"`.
    pub fn estimate(&self) -> TopicSpec<Estimate> {
        self.topic("estimate", STREAM_QOS)
    }

    /// Controller command u_k: `"{prefix}/command"`.
    pub fn command(&self) -> TopicSpec<ControlCommand> {
        self.topic("command", STREAM_QOS)
    }

    /// Gated actuator command: `"{prefix}/actuator"`.
    pub fn actuator(&self) -> TopicSpec<ActuatorCommand> {
        self.topic("actuator", STREAM_QOS)
    }

    /// Checkpoints published by `process`: `"{prefix}/checkpoint/{process}"`.
    pub fn checkpoint(&self, process: ProcessKind) -> TopicSpec<Checkpoint> {
        self.topic(&format!("checkpoint/{process}"), CHECKPOINT_QOS)
    }

    /// Checkpoints handed back to a restarted `process` by a long-lived holder (the
    /// supervisor): `"{prefix}/restore/{process}"`. A restarted process can not read its own
    /// checkpoint topic's history, because that history died with its old publisher.
    pub fn restore(&self, process: ProcessKind) -> TopicSpec<Checkpoint> {
        self.topic(&format!("restore/{process}"), CHECKPOINT_QOS)
    }

    /// Fault injection commands: `"{prefix}/fault"`.
    pub fn fault(&self) -> TopicSpec<FaultCommand> {
        self.topic("fault", FAULT_QOS)
    }

    /// The supervisor's live status: `"{prefix}/status"`.
    pub fn status(&self) -> TopicSpec<StatusSample> {
        self.topic("status", STATUS_QOS)
    }

    /// The external processes the stack trusts: `"{prefix}/trust"`.
    pub fn trust(&self) -> TopicSpec<Trust> {
        self.topic("trust", TRUST_QOS)
    }

    /// Every topic of the run, as (name, event name) pairs; for listings and cleanup checks.
    pub fn all_names(&self) -> Vec<(String, String)> {
        fn pair<T>(spec: TopicSpec<T>) -> (String, String) {
            (spec.name, spec.event.name)
        }
        let mut names = vec![
            pair(self.state()),
            pair(self.estimate()),
            pair(self.command()),
            pair(self.actuator()),
            pair(self.fault()),
            pair(self.status()),
            pair(self.trust()),
        ];
        for process in [ProcessKind::Plant, ProcessKind::Observer, ProcessKind::Controller] {
            names.push(pair(self.checkpoint(process)));
            names.push(pair(self.restore(process)));
        }
        names
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::ZeroCopySend;

    fn type_name_of<T: ZeroCopySend>() -> &'static str {
        // SAFETY: reading the name has no preconditions; the trait method is unsafe only
        // because implementing it wrongly breaks type safety across processes.
        unsafe { <T as ZeroCopySend>::type_name() }
    }

    #[test]
    fn payload_type_names_are_explicit_and_unique() {
        let names = [
            type_name_of::<Header>(),
            type_name_of::<PlantState>(),
            type_name_of::<Estimate>(),
            type_name_of::<ControlCommand>(),
            type_name_of::<ActuatorCommand>(),
            type_name_of::<Checkpoint>(),
            type_name_of::<FaultCommand>(),
            type_name_of::<StatusSample>(),
            type_name_of::<Trust>(),
        ];
        for name in names {
            assert!(name.starts_with("robot_stack."), "{name}");
            let version = name.rsplit_once(".v").map(|(_, v)| v).unwrap_or("");
            assert!(!version.is_empty() && version.bytes().all(|b| b.is_ascii_digit()), "{name}");
        }
        let mut sorted = names.to_vec();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), names.len());
    }

    #[test]
    fn layouts_have_no_surprises() {
        // Sizes are part of the type identity iceoryx2 checks; pin them so a change is deliberate.
        let cases: [(&str, usize, usize); 7] = [
            ("Header", size_of::<Header>(), 32),
            ("PlantState", size_of::<PlantState>(), 32 + 8 + 3 * 56 + 8 + 8 + 56 + 24),
            ("Estimate", size_of::<Estimate>(), 32 + 8 + 56 + 8 + 16),
            ("ControlCommand", size_of::<ControlCommand>(), 32 + 8 + 56 + 8 + 32 + 2 * 56),
            ("ActuatorCommand", size_of::<ActuatorCommand>(), 32 + 8 + 56 + 8),
            ("Checkpoint", size_of::<Checkpoint>(), 32 + 16 + 8 * CHECKPOINT_CAPACITY),
            ("FaultCommand", size_of::<FaultCommand>(), 32 + 8 + 16),
        ];
        for (name, actual, expected) in cases {
            assert_eq!(actual, expected, "size of {name}");
        }
        assert_eq!(align_of::<Checkpoint>(), 8);
    }

    fn check_roundtrip<E>(all: &[E])
    where
        E: Copy + PartialEq + fmt::Debug + Into<u32> + TryFrom<u32, Error = CodeDecodeError>,
    {
        for &variant in all {
            let code: u32 = variant.into();
            assert_ne!(code, 0, "code 0 is reserved as invalid");
            assert_eq!(E::try_from(code), Ok(variant));
        }
    }

    #[test]
    fn enum_codes_roundtrip_and_zero_is_invalid() {
        check_roundtrip(ProcessKind::ALL);
        check_roundtrip(FaultKind::ALL);

        let cases: [(Result<(), CodeDecodeError>, &str, u32); 2] = [
            (ProcessKind::try_from(0).map(|_| ()), "ProcessKind", 0),
            (FaultKind::try_from(u32::MAX).map(|_| ()), "FaultKind", u32::MAX),
        ];
        for (result, enum_name, code) in cases {
            assert_eq!(result, Err(CodeDecodeError { enum_name, code }));
        }
        assert_eq!(CodeDecodeError { enum_name: "FaultKind", code: 9 }.to_string(), "9 is not a valid FaultKind code");
    }

    #[test]
    fn zeroed_samples_do_not_decode_as_valid() {
        // SAFETY: all fields are integers or floats, for which all-zero bytes are valid.
        let command: ActuatorCommand = unsafe { core::mem::zeroed() };
        assert_eq!(command.source, 0, "0 is no command source's code");
        assert_eq!(ActuatorCommand::default().source, SOURCE_CODE_HOLD_STARTUP);
        assert!(PlantState::default().true_uncertainty.iter().all(|u| u.is_nan()));
    }

    #[test]
    fn check_refuses_each_field_no_sender_writes() {
        let state = PlantState { n_joints: 3, applied_source: 1, ..PlantState::default() };
        assert_eq!(state.check(), Ok(()));
        let mut after_joints = state;
        after_joints.velocity[3] = -0.0;
        let cases = [
            (PlantState { n_joints: 0, ..state }, Malformed::JointCount(0)),
            (PlantState { n_joints: 8, ..state }, Malformed::JointCount(8)),
            (PlantState { reserved: 2, ..state }, Malformed::Reserved),
            (after_joints, Malformed::UnusedJoint { field: "velocity" }),
            (PlantState { applied_source: 7, ..state }, Malformed::Code { field: "applied_source", code: 7 }),
            (PlantState { flags: 1 << 6 | 1, ..state }, Malformed::Flags { field: "flags", bits: 1 << 6 }),
        ];
        for (sample, expected) in cases {
            assert_eq!(sample.check(), Err(expected));
        }
        let actuator = ActuatorCommand { n_joints: 7, source: 8, ..ActuatorCommand::default() };
        assert_eq!(actuator.check(), Ok(()));
        assert!(ActuatorCommand { source: 0, ..actuator }.check().is_err());
        assert!(Estimate { n_joints: 1, flags: 1 << 3, ..Estimate::default() }.check().is_err());
        assert!(ControlCommand { n_joints: 1, flags: 1 << 5, ..ControlCommand::default() }.check().is_err());
        let checkpoint = Checkpoint::new(Header::new(1, 2, 3), ProcessKind::Observer, 2, &[1.0, 2.0]).unwrap();
        assert_eq!(checkpoint.check(), Ok(()));
        assert!(Checkpoint { process: 0, ..checkpoint }.check().is_err());
        assert!(Checkpoint { n_values: CHECKPOINT_CAPACITY as u32 + 1, ..checkpoint }.check().is_err());
        assert!(Checkpoint { n_values: 1, ..checkpoint }.check().is_err(), "a value after n_values");
        let fault = FaultCommand { target: 3, kind: 2, ..FaultCommand::default() };
        assert_eq!(fault.check(), Ok(()));
        assert!(FaultCommand { kind: 3, ..fault }.check().is_err());
        assert!(StatusSample { len: STATUS_JSON_CAPACITY as u32 + 1, ..StatusSample::default() }.check().is_err());
        let trust = Trust { pids: [0, 41, 0], ..Trust::default() };
        assert_eq!(trust.check(), Ok(()));
        assert_eq!(trust.named().collect::<Vec<_>>(), [41]);
        assert!(Trust { reserved: 1, ..trust }.check().is_err());
    }

    #[test]
    fn checkpoint_holds_values_up_to_capacity() {
        let header = Header::new(7, 3, 1000);
        let checkpoint = Checkpoint::new(header, ProcessKind::Controller, 2, &[1.0, 2.0]).unwrap();
        assert_eq!(checkpoint.values(), &[1.0, 2.0]);
        assert_eq!(checkpoint.process(), Ok(ProcessKind::Controller));
        assert!(Checkpoint::new(header, ProcessKind::Plant, 0, &[0.0; CHECKPOINT_CAPACITY]).is_ok());
        assert_eq!(
            Checkpoint::new(header, ProcessKind::Plant, 0, &[0.0; CHECKPOINT_CAPACITY + 1]),
            Err(CheckpointCapacityError { n_values: CHECKPOINT_CAPACITY + 1 })
        );
        let lying = Checkpoint { n_values: 1000, ..checkpoint };
        assert_eq!(lying.values().len(), CHECKPOINT_CAPACITY);
    }

    #[test]
    fn service_names_follow_the_scheme() {
        let names = ServiceNames::new("run-1").unwrap();
        let cases = [
            (names.state().name, "run-1/state"),
            (names.state().event.name, "run-1/event/state"),
            (names.estimate().name, "run-1/estimate"),
            (names.command().name, "run-1/command"),
            (names.actuator().name, "run-1/actuator"),
            (names.checkpoint(ProcessKind::Plant).name, "run-1/checkpoint/plant"),
            (names.checkpoint(ProcessKind::Controller).event.name, "run-1/event/checkpoint/controller"),
            (names.restore(ProcessKind::Observer).name, "run-1/restore/observer"),
            (names.fault().name, "run-1/fault"),
            (names.status().name, "run-1/status"),
        ];
        for (actual, expected) in cases {
            assert_eq!(actual, expected);
        }
        assert_eq!(names.checkpoint(ProcessKind::Plant).qos.history_size, 1);

        let mut all: Vec<String> = names.all_names().into_iter().flat_map(|(topic, event)| [topic, event]).collect();
        let n_names = all.len();
        all.sort();
        all.dedup();
        assert_eq!(all.len(), n_names, "service names are unique");
    }

    #[test]
    fn service_name_prefixes_are_validated() {
        let long = "a".repeat(MAX_PREFIX_LEN + 1);
        let cases: [(&str, Result<(), ServiceNamesCreateError>); 7] = [
            ("run-1", Ok(())),
            ("stack/run_2.a", Ok(())),
            ("", Err(ServiceNamesCreateError::Empty)),
            (&long, Err(ServiceNamesCreateError::TooLong { len: MAX_PREFIX_LEN + 1 })),
            ("/run", Err(ServiceNamesCreateError::InvalidCharacter)),
            ("run/", Err(ServiceNamesCreateError::InvalidCharacter)),
            ("run 1", Err(ServiceNamesCreateError::InvalidCharacter)),
        ];
        for (prefix, expected) in cases {
            assert_eq!(ServiceNames::new(prefix).map(|_| ()), expected, "{prefix:?}");
        }
        let longest = ServiceNames::new(&"a".repeat(MAX_PREFIX_LEN)).unwrap();
        for (topic, event) in longest.all_names() {
            assert!(topic.len() <= MAX_SERVICE_NAME_LEN && event.len() <= MAX_SERVICE_NAME_LEN);
        }
    }
}
