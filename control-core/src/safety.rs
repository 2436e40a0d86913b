//! The safety pieces every layer shares: torque validation (the gate) and the hold law.

use nalgebra::SVector;

use crate::model::Dynamics;
use crate::state::JointState;

/// Why a torque command was rejected.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum TorqueCheckError {
    #[error("joint {joint_idx}: torque is not finite")]
    NonFinite { joint_idx: usize },
    #[error("joint {joint_idx}: torque {value:.3} N m exceeds the limit {limit:.3} N m")]
    OverLimit { joint_idx: usize, value: f64, limit: f64 },
}

/// Accepts a torque only if every entry is finite and within its limit (N m).
pub fn check_torque<const N: usize>(torque: &SVector<f64, N>, limit: &SVector<f64, N>) -> Result<(), TorqueCheckError> {
    for joint_idx in 0..N {
        let value = torque[joint_idx];
        if !value.is_finite() {
            return Err(TorqueCheckError::NonFinite { joint_idx });
        }
        if value.abs() > limit[joint_idx] {
            return Err(TorqueCheckError::OverLimit { joint_idx, value, limit: limit[joint_idx] });
        }
    }
    Ok(())
}

/// Gains of the hold law.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HoldGains<const N: usize> {
    /// Kp (N m / rad).
    pub stiffness: SVector<f64, N>,
    /// Kd (N m s / rad).
    pub damping: SVector<f64, N>,
}

/// The safe hold torque: tau = g0(p) + Kp (p_hold - p) - Kd p', gravity compensation on the nominal model plus a
/// joint PD towards the position latched when the hold began. It never chases the reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HoldLaw<M, const N: usize> {
    pub gains: HoldGains<N>,
    pub model: M,
    /// The latched position, if a hold is in progress.
    pub latched: Option<SVector<f64, N>>,
    /// The newest finite measured position ([`HoldLaw::observe`]): a hold that begins on a corrupt measurement
    /// latches this one, not the origin.
    pub last_finite: Option<SVector<f64, N>>,
}

impl<M: Dynamics<N>, const N: usize> HoldLaw<M, N> {
    pub fn new(gains: HoldGains<N>, model: M) -> Self {
        Self { gains, model, latched: None, last_finite: None }
    }

    /// Notes the cycle's measured state, held or not; its caller does this every cycle.
    pub fn observe(&mut self, state: &JointState<N>) {
        if state.is_finite() {
            self.last_finite = Some(state.position);
        }
    }

    /// The hold torque at `state`; latches the position at the first call after `release`. A non-finite state
    /// holds towards the latched position (or the last finite one, at the start of a hold) at rest, with no
    /// velocity feedback.
    pub fn torque(&mut self, state: &JointState<N>) -> SVector<f64, N> {
        let finite = state.is_finite();
        let fallback = self.last_finite.unwrap_or_else(SVector::zeros);
        let target = *self.latched.get_or_insert(if finite { state.position } else { fallback });
        let (position, velocity) = if finite { (state.position, state.velocity) } else { (target, SVector::zeros()) };
        self.model.gravity_vector(&position) + self.gains.stiffness.component_mul(&(target - position))
            - self.gains.damping.component_mul(&velocity)
    }

    /// [`HoldLaw::torque`], bounded: finite and within `limit` on every joint, whatever the state. A state that
    /// is finite but absurd (a glitching sensor: 1e300 rad) would give a feedback term beyond any actuator; that
    /// torque is the gravity of the held position alone, and every joint is clipped to its limit.
    pub fn bounded_torque(&mut self, state: &JointState<N>, limit: &SVector<f64, N>) -> SVector<f64, N> {
        let mut torque = self.torque(state);
        if !torque.iter().all(|t| t.is_finite()) {
            let target = self.latched.or(self.last_finite).unwrap_or_else(SVector::zeros);
            torque = self.model.gravity_vector(&target);
        }
        torque.zip_map(limit, |t, l| if t.is_finite() { t.clamp(-l, l) } else { 0.0 })
    }

    /// Ends the hold; the next `torque` latches anew.
    pub fn release(&mut self) {
        self.latched = None;
    }
}

/// Where the torque applied in a cycle came from. The discriminants are the codes on the wire (`ipc-types`
/// carries them as `u32`); they start at 1 so that a zeroed sample never decodes as the controller's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum CommandSource {
    /// The controller's u_k, accepted by the gate.
    Controller = 1,
    /// Hold: u_k did not arrive by the gate's deadline.
    HoldDeadline = 2,
    /// Hold: u_k was not finite or exceeded the torque limits.
    HoldInvalid = 3,
    /// Hold latched by the graded policy (repeated misses, a dead process, the safety envelope).
    HoldLatched = 4,
    /// Hold: the stack is starting and no command has been applied yet.
    HoldStartup = 5,
    /// Hold applied by the plant itself: no valid actuator command by its watchdog deadline.
    PlantWatchdog = 6,
    /// u_k missed the deadline once: the controller's previous command again (zero-order hold of a lost packet).
    RepeatLast = 8,
}

/// A wire code that names no [`CommandSource`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("command source code {0} is not one of 1-6, 8")]
pub struct UnknownSourceCode(pub u32);

impl CommandSource {
    pub const ALL: [CommandSource; 7] = [
        Self::Controller,
        Self::HoldDeadline,
        Self::HoldInvalid,
        Self::HoldLatched,
        Self::HoldStartup,
        Self::PlantWatchdog,
        Self::RepeatLast,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Self::Controller => "controller",
            Self::HoldDeadline => "hold_deadline",
            Self::HoldInvalid => "hold_invalid",
            Self::HoldLatched => "hold_latched",
            Self::HoldStartup => "hold_startup",
            Self::PlantWatchdog => "plant_watchdog",
            Self::RepeatLast => "repeat_last",
        }
    }

    /// The code on the wire.
    pub const fn code(self) -> u32 {
        self as u32
    }

    /// The hold torque was applied (by the gate or the plant).
    pub fn is_hold(self) -> bool {
        !matches!(self, Self::Controller | Self::RepeatLast)
    }

    /// Anything but the controller's u_k of this very cycle.
    pub fn is_fallback(self) -> bool {
        self != Self::Controller
    }

    /// The torque came from the controller (this cycle's or, repeated, the previous one): a later miss may
    /// repeat it.
    pub fn is_repeatable(self) -> bool {
        matches!(self, Self::Controller | Self::RepeatLast)
    }
}

impl TryFrom<u32> for CommandSource {
    type Error = UnknownSourceCode;

    fn try_from(code: u32) -> Result<Self, Self::Error> {
        Self::ALL.into_iter().find(|s| s.code() == code).ok_or(UnknownSourceCode(code))
    }
}

/// Constants of the graded policy (safety layer 3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyParams {
    /// This many consecutive bad cycles latch the hold.
    pub latch_after_misses: u32,
    /// A latched hold is released after this many consecutive healthy controller cycles.
    pub release_after_healthy: u32,
    /// A tracking error beyond this on any joint latches the hold (rad).
    pub safety_envelope: f64,
    /// A u_k that misses the deadline (not an invalid one) is replaced by the previous accepted command while
    /// fewer than `latch_after_misses` cycles in a row have missed; false: the hold torque at once.
    pub repeat_last_on_miss: bool,
}

impl PolicyParams {
    /// What replaces a command that did not come, for the gate and the plant's watchdog alike: the previous
    /// command again (`previous`, if it was the controller's) while fewer than `latch_after_misses` cycles in a
    /// row, this one included, have missed; `None`: the hold torque.
    pub fn repeat_on_miss<T>(&self, misses_in_a_row: u32, previous: Option<T>) -> Option<T> {
        if self.repeat_last_on_miss && misses_in_a_row < self.latch_after_misses {
            previous
        } else {
            None
        }
    }
}

/// What the controller delivered for this cycle, as the gate sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Candidate<const N: usize> {
    /// u_k arrived in time.
    Arrived(SVector<f64, N>),
    /// Nothing for this seq by the deadline.
    Missing,
}

/// The gate's decision for one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateDecision<const N: usize> {
    pub torque: SVector<f64, N>,
    pub source: CommandSource,
    /// Why the candidate was rejected, if it was invalid.
    pub rejection: Option<TorqueCheckError>,
    /// The hold became latched this cycle.
    pub latched_now: bool,
    /// A latched hold was released this cycle.
    pub released_now: bool,
}

/// The supervisor's per-cycle gate with the graded policy: a single late or invalid u_k holds for that cycle;
/// `latch_after_misses` consecutive ones, a dead process or a safety-envelope breach latch the hold until the
/// controller has been healthy for `release_after_healthy` cycles. The same object runs in the offline runner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gate<M, const N: usize> {
    pub hold: HoldLaw<M, N>,
    pub limit: SVector<f64, N>,
    pub policy: PolicyParams,
    pub consecutive_bad: u32,
    pub healthy_streak: u32,
    pub latched: bool,
    /// The breach limit in force: the safety envelope, widened after a release from a large error until the
    /// error is back under the envelope (so re-entry is not cut short by the error it starts from).
    pub breach_limit: f64,
    /// The command applied in the previous cycle if it was the controller's (the one a miss may repeat).
    pub last_accepted: Option<SVector<f64, N>>,
    /// Joint position range and speed limit (the arm's URDF limits; unbounded by default): a measured state
    /// outside them is a breach, as a tracking error beyond the safety envelope is.
    pub position_lower: SVector<f64, N>,
    pub position_upper: SVector<f64, N>,
    pub velocity_limit: SVector<f64, N>,
}

impl<M: Dynamics<N>, const N: usize> Gate<M, N> {
    pub fn new(hold: HoldLaw<M, N>, limit: SVector<f64, N>, policy: PolicyParams) -> Self {
        Self {
            hold,
            limit,
            policy,
            consecutive_bad: 0,
            healthy_streak: 0,
            latched: false,
            breach_limit: policy.safety_envelope,
            last_accepted: None,
            position_lower: SVector::repeat(f64::NEG_INFINITY),
            position_upper: SVector::repeat(f64::INFINITY),
            velocity_limit: SVector::repeat(f64::INFINITY),
        }
    }

    /// The same gate enforcing joint position and speed limits.
    pub fn with_joint_limits(self, lower: SVector<f64, N>, upper: SVector<f64, N>, velocity: SVector<f64, N>) -> Self {
        Self { position_lower: lower, position_upper: upper, velocity_limit: velocity, ..self }
    }

    /// Whether `state` is inside the joint limits (false for a non-finite state).
    pub fn within_joint_limits(&self, state: &JointState<N>) -> bool {
        (0..N).all(|j| {
            let (q, dq) = (state.position[j], state.velocity[j]);
            self.position_lower[j] <= q && q <= self.position_upper[j] && dq.abs() <= self.velocity_limit[j]
        })
    }

    /// Latches the hold now (a dead or stalled process, an operator request).
    pub fn latch(&mut self) {
        self.latched = true;
        self.healthy_streak = 0;
    }

    /// Decides the actuator command for cycle k from the state x_k, its tracking error and the candidate.
    /// `fault` reports a process known to be dead this cycle: it latches the hold.
    pub fn decide(
        &mut self,
        state: &JointState<N>,
        position_error: &SVector<f64, N>,
        candidate: Candidate<N>,
        fault: bool,
    ) -> GateDecision<N> {
        // The largest |error| over the joints; NaN if any is NaN (a corrupt measurement is a breach).
        let error = position_error.iter().fold(0.0_f64, |worst, e| {
            if worst.is_nan() || e.is_nan() {
                f64::NAN
            } else {
                worst.max(e.abs())
            }
        });
        if error <= self.policy.safety_envelope {
            self.breach_limit = self.policy.safety_envelope;
        }
        let (accepted, cause, rejection) = match candidate {
            Candidate::Missing => (None, CommandSource::HoldDeadline, None),
            Candidate::Arrived(torque) => match check_torque(&torque, &self.limit) {
                Ok(()) => (Some(torque), CommandSource::Controller, None),
                Err(e) => (None, CommandSource::HoldInvalid, Some(e)),
            },
        };
        let was_latched = self.latched;
        if accepted.is_some() {
            self.consecutive_bad = 0;
            self.healthy_streak = self.healthy_streak.saturating_add(1);
        } else {
            self.consecutive_bad = self.consecutive_bad.saturating_add(1);
            self.healthy_streak = 0;
        }
        let breach = !(error <= self.breach_limit) || !self.within_joint_limits(state);
        if fault || breach || self.consecutive_bad >= self.policy.latch_after_misses {
            self.latch();
        }
        let mut released_now = false;
        if self.latched && !fault && !breach && self.healthy_streak >= self.policy.release_after_healthy {
            self.latched = false;
            released_now = true;
            self.breach_limit = self.policy.safety_envelope.max(error + self.policy.safety_envelope);
        }
        let latched_now = self.latched && !was_latched;
        let repeat = if !self.latched && candidate == Candidate::Missing {
            self.policy.repeat_on_miss(self.consecutive_bad, self.last_accepted)
        } else {
            None
        };
        let decision = match (accepted, repeat) {
            (Some(torque), _) if !self.latched => {
                self.hold.release();
                GateDecision { torque, source: CommandSource::Controller, rejection, latched_now, released_now }
            }
            (None, Some(torque)) => {
                GateDecision { torque, source: CommandSource::RepeatLast, rejection, latched_now, released_now }
            }
            _ => {
                let source = if self.latched { CommandSource::HoldLatched } else { cause };
                let torque = self.hold.bounded_torque(state, &self.limit);
                GateDecision { torque, source, rejection, latched_now, released_now }
            }
        };
        // Only a command applied in the previous cycle may be repeated: a hold in between ends the chain.
        self.last_accepted = decision.source.is_repeatable().then_some(decision.torque);
        self.hold.observe(state);
        decision
    }
}

/// The plant's drive watchdog (safety layer 2): what the drive applies over a cycle, given the actuator command
/// that came by the watchdog deadline (or none). It follows the gate's policy ([`PolicyParams::repeat_on_miss`]):
/// a lost command repeats the controller's last torque while the misses in a row stay under the latch threshold;
/// otherwise, and for a command outside the limits, its own hold. A command that passes is applied as it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveWatchdog<M, const N: usize> {
    pub hold: HoldLaw<M, N>,
    pub limit: SVector<f64, N>,
    pub policy: PolicyParams,
    /// Cycles in a row that the watchdog closed without a command.
    pub misses_in_a_row: u32,
    /// What was applied over the last cycle.
    pub applied: SVector<f64, N>,
    pub applied_source: CommandSource,
}

impl<M: Dynamics<N>, const N: usize> DriveWatchdog<M, N> {
    pub fn new(hold: HoldLaw<M, N>, limit: SVector<f64, N>, policy: PolicyParams) -> Self {
        Self {
            hold,
            limit,
            policy,
            misses_in_a_row: 0,
            applied: SVector::zeros(),
            applied_source: CommandSource::HoldStartup,
        }
    }

    /// The torque to apply over this cycle at `state`, from the command that came (torque and the gate's
    /// source) or `None` at the deadline. Remembers it as the last applied.
    pub fn apply(
        &mut self,
        state: &JointState<N>,
        command: Option<(SVector<f64, N>, CommandSource)>,
    ) -> (SVector<f64, N>, CommandSource) {
        let applied = match command {
            Some((torque, source)) if check_torque(&torque, &self.limit).is_ok() => {
                if !source.is_hold() {
                    self.hold.release();
                }
                (torque, source)
            }
            Some(_) => (self.hold.bounded_torque(state, &self.limit), CommandSource::PlantWatchdog),
            None => {
                let previous = self.applied_source.is_repeatable().then_some(self.applied);
                match self.policy.repeat_on_miss(self.misses_in_a_row + 1, previous) {
                    Some(torque) => (torque, CommandSource::RepeatLast),
                    None => (self.hold.bounded_torque(state, &self.limit), CommandSource::PlantWatchdog),
                }
            }
        };
        self.misses_in_a_row = if command.is_some() { 0 } else { self.misses_in_a_row + 1 };
        self.hold.observe(state);
        (self.applied, self.applied_source) = applied;
        applied
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector2;

    #[test]
    fn the_hold_is_finite_and_within_the_limit_whatever_the_state() {
        for (position, velocity) in [(1e300, 0.0), (0.0, 1e300), (f64::INFINITY, 0.0), (1e308, -1e308), (0.1, 0.0)] {
            // A hold that began at a plausible state, then a measurement that is not.
            let plausible = JointState { position: Vector2::new(0.1, 0.2), velocity: Vector2::zeros() };
            let state = JointState { position: Vector2::new(position, 0.2), velocity: Vector2::new(velocity, 0.0) };
            let mut gate = gate();
            gate.decide(&plausible, &Vector2::zeros(), Candidate::Missing, false);
            let decision = gate.decide(&state, &Vector2::zeros(), Candidate::Missing, false);
            assert!(check_torque(&decision.torque, &gate.limit).is_ok(), "{state:?}: {:?}", decision.torque);
            let mut drive = DriveWatchdog::new(gate.hold, gate.limit, gate.policy);
            drive.apply(&plausible, None);
            let (torque, _) = drive.apply(&state, None);
            assert!(check_torque(&torque, &gate.limit).is_ok(), "drive at {state:?}: {torque:?}");
        }
    }

    #[test]
    fn a_state_beyond_a_joint_limit_latches_the_hold() {
        let mut gate =
            gate().with_joint_limits(Vector2::new(-1.0, -1.0), Vector2::new(1.0, 1.0), Vector2::new(2.0, 2.0));
        let torque = Candidate::Arrived(Vector2::new(1.0, 1.0));
        let inside = JointState { position: Vector2::new(0.5, -0.9), velocity: Vector2::new(1.0, -1.9) };
        assert_eq!(gate.decide(&inside, &Vector2::zeros(), torque, false).source, CommandSource::Controller);
        let cases = [
            JointState { position: Vector2::new(0.5, -1.1), velocity: Vector2::zeros() },
            JointState { position: Vector2::new(0.5, 0.0), velocity: Vector2::new(2.5, 0.0) },
        ];
        for beyond in cases {
            let mut gate = gate;
            let decision = gate.decide(&beyond, &Vector2::zeros(), torque, false);
            assert_eq!((decision.source, decision.latched_now), (CommandSource::HoldLatched, true), "{beyond:?}");
            // Back inside the limits, the hold is released only after the healthy streak.
            assert_eq!(gate.decide(&inside, &Vector2::zeros(), torque, false).source, CommandSource::HoldLatched);
        }
    }

    #[test]
    fn gate_rejects_non_finite_and_excessive_torques() {
        let limit = Vector2::new(10.0, 10.0);
        let cases = [
            (Vector2::new(1.0, -9.9), Ok(())),
            (Vector2::new(f64::NAN, 0.0), Err(TorqueCheckError::NonFinite { joint_idx: 0 })),
            (Vector2::new(0.0, f64::INFINITY), Err(TorqueCheckError::NonFinite { joint_idx: 1 })),
            (Vector2::new(0.0, -10.5), Err(TorqueCheckError::OverLimit { joint_idx: 1, value: -10.5, limit: 10.0 })),
        ];
        for (torque, expected) in cases {
            assert_eq!(check_torque(&torque, &limit), expected, "{torque:?}");
        }
    }

    /// A unit point mass per joint with no gravity.
    #[derive(Debug, Clone, Copy, PartialEq)]
    struct Free;

    impl Dynamics<2> for Free {
        fn mass_matrix(&self, _: &Vector2<f64>) -> nalgebra::Matrix2<f64> {
            nalgebra::Matrix2::identity()
        }
        fn coriolis_matrix(&self, _: &Vector2<f64>, _: &Vector2<f64>) -> nalgebra::Matrix2<f64> {
            nalgebra::Matrix2::zeros()
        }
        fn gravity_vector(&self, _: &Vector2<f64>) -> Vector2<f64> {
            Vector2::zeros()
        }
    }

    fn gate() -> Gate<Free, 2> {
        gate_with(false)
    }

    fn gate_with(repeat_last_on_miss: bool) -> Gate<Free, 2> {
        let gains = HoldGains { stiffness: Vector2::new(10.0, 10.0), damping: Vector2::new(1.0, 1.0) };
        let policy =
            PolicyParams { latch_after_misses: 3, release_after_healthy: 4, safety_envelope: 0.5, repeat_last_on_miss };
        Gate::new(HoldLaw::new(gains, Free), Vector2::new(100.0, 100.0), policy)
    }

    /// Feeds a script of candidates ('g' good, 'm' missing, 'n' NaN, 'd' good but a process is dead, 'b' good but
    /// the error breaches the envelope, 'x' good but the error is NaN) and returns the sources as letters:
    /// c controller, D deadline, I invalid, L latched.
    fn run(script: &str) -> String {
        run_with(script, false)
    }

    fn run_with(script: &str, repeat_last_on_miss: bool) -> String {
        let mut gate = gate_with(repeat_last_on_miss);
        let state = JointState { position: Vector2::new(0.1, 0.2), velocity: Vector2::zeros() };
        script
            .chars()
            .map(|c| {
                let (candidate, fault, error) = match c {
                    'g' => (Candidate::Arrived(Vector2::new(1.0, 1.0)), false, 0.01),
                    'm' => (Candidate::Missing, false, 0.01),
                    'n' => (Candidate::Arrived(Vector2::new(f64::NAN, 1.0)), false, 0.01),
                    'd' => (Candidate::Arrived(Vector2::new(1.0, 1.0)), true, 0.01),
                    'b' => (Candidate::Arrived(Vector2::new(1.0, 1.0)), false, 0.9),
                    'x' => (Candidate::Arrived(Vector2::new(1.0, 1.0)), false, f64::NAN),
                    other => panic!("bad script letter {other}"),
                };
                match gate.decide(&state, &Vector2::new(error, 0.0), candidate, fault).source {
                    CommandSource::Controller => 'c',
                    CommandSource::HoldDeadline => 'D',
                    CommandSource::HoldInvalid => 'I',
                    CommandSource::HoldLatched => 'L',
                    CommandSource::PlantWatchdog => 'W',
                    CommandSource::RepeatLast => 'R',
                    CommandSource::HoldStartup => 'S',
                }
            })
            .collect()
    }

    #[test]
    fn graded_policy() {
        let cases = [
            ("gggg", "cccc"),
            // A single late or invalid command holds for that cycle only.
            ("gmgng", "cDcIc"),
            // Three consecutive misses latch; four healthy cycles release.
            ("gmmmgggggg", "cDDLLLLccc"),
            // A dead process latches at once.
            ("gdgggggg", "cLLLLccc"),
            // A breach latches and keeps the hold while it lasts.
            ("gbbggggg", "cLLLLLcc"),
            // A non-finite error (a corrupt measurement) is a breach.
            ("gxgggggg", "cLLLLccc"),
            ("gxxggggg", "cLLLLLcc"),
        ];
        for (script, expected) in cases {
            assert_eq!(run(script), expected, "script {script}");
        }
    }

    #[test]
    fn graded_policy_with_repeat_of_the_last_command() {
        let cases = [
            // A single miss repeats the previous command; an invalid one still holds.
            ("gmgng", "cRcIc"),
            // Misses in a row repeat until the latch threshold, then latch.
            ("gmmmgggggg", "cRRLLLLccc"),
            // Nothing to repeat after a hold.
            ("gngmg", "cIcRc"),
            ("nmg", "IDc"),
        ];
        for (script, expected) in cases {
            assert_eq!(run_with(script, true), expected, "script {script}");
        }
    }

    #[test]
    fn source_codes_round_trip_and_the_startup_code_is_the_wires() {
        for source in CommandSource::ALL {
            assert_eq!(CommandSource::try_from(source.code()), Ok(source));
        }
        for code in [0, 7, 9, u32::MAX] {
            assert_eq!(CommandSource::try_from(code), Err(UnknownSourceCode(code)));
        }
        assert_eq!(CommandSource::HoldStartup.code(), 5);
    }

    /// Feeds the watchdog a script ('c' a valid command from the controller, 'h' a valid hold from the gate,
    /// 'x' a command over the limit, '-' nothing by the deadline) and returns what it applied: c controller,
    /// H the gate's hold, R repeat, W its own hold.
    fn watchdog_run(script: &str, repeat_last_on_miss: bool) -> String {
        let gains = HoldGains { stiffness: Vector2::new(10.0, 10.0), damping: Vector2::new(1.0, 1.0) };
        let policy =
            PolicyParams { latch_after_misses: 3, release_after_healthy: 4, safety_envelope: 0.5, repeat_last_on_miss };
        let mut watchdog = DriveWatchdog::new(HoldLaw::new(gains, Free), Vector2::new(100.0, 100.0), policy);
        let state = JointState { position: Vector2::new(0.1, 0.2), velocity: Vector2::zeros() };
        script
            .chars()
            .map(|c| {
                let command = match c {
                    'c' => Some((Vector2::new(1.0, 2.0), CommandSource::Controller)),
                    'h' => Some((Vector2::new(0.5, 0.5), CommandSource::HoldDeadline)),
                    'x' => Some((Vector2::new(1000.0, 0.0), CommandSource::Controller)),
                    '-' => None,
                    other => panic!("bad script letter {other}"),
                };
                let (torque, source) = watchdog.apply(&state, command);
                match source {
                    CommandSource::Controller => 'c',
                    CommandSource::HoldDeadline => 'H',
                    CommandSource::RepeatLast => {
                        assert_eq!(torque, Vector2::new(1.0, 2.0), "the repeat is the controller's last torque");
                        'R'
                    }
                    CommandSource::PlantWatchdog => 'W',
                    other => panic!("unexpected source {other:?}"),
                }
            })
            .collect()
    }

    #[test]
    fn the_drive_watchdog_follows_the_gates_policy() {
        let cases = [
            // Misses in a row repeat the last controller torque until the latch threshold, then hold.
            ("c--c", true, "cRRc"),
            ("c---", true, "cRRW"),
            // Nothing to repeat at start-up, after a hold or after an invalid command.
            ("-c", true, "Wc"),
            ("h-", true, "HW"),
            ("cx-", true, "cWW"),
            // Without the repeat, every miss holds.
            ("c-c", false, "cWc"),
        ];
        for (script, repeat, expected) in cases {
            assert_eq!(watchdog_run(script, repeat), expected, "script {script} repeat {repeat}");
        }
    }

    #[test]
    fn a_hold_that_begins_on_a_corrupt_measurement_latches_the_last_finite_position() {
        let mut gate = gate();
        let good = JointState { position: Vector2::new(0.1, 0.2), velocity: Vector2::zeros() };
        let corrupt = JointState { position: Vector2::new(f64::NAN, 0.2), velocity: Vector2::zeros() };
        gate.decide(&good, &Vector2::zeros(), Candidate::Arrived(Vector2::new(1.0, 1.0)), false);
        let held = gate.decide(&corrupt, &Vector2::new(f64::NAN, 0.0), Candidate::Missing, false);
        assert_eq!(held.source, CommandSource::HoldLatched, "a NaN error is a breach");
        assert_eq!(gate.hold.latched, Some(good.position));
        assert_eq!(held.torque, Vector2::zeros(), "at rest at the last finite position, no gravity here");

        // The drive watchdog's hold is the same law: a hold it starts on a corrupt measurement latches there too.
        let gains = HoldGains { stiffness: Vector2::new(10.0, 10.0), damping: Vector2::new(1.0, 1.0) };
        let policy = gate.policy;
        let mut watchdog = DriveWatchdog::new(HoldLaw::new(gains, Free), Vector2::new(100.0, 100.0), policy);
        watchdog.apply(&good, Some((Vector2::new(1.0, 1.0), CommandSource::Controller)));
        let (torque, source) = watchdog.apply(&corrupt, Some((Vector2::new(f64::NAN, 0.0), CommandSource::Controller)));
        assert_eq!((source, watchdog.hold.latched), (CommandSource::PlantWatchdog, Some(good.position)));
        assert_eq!(torque, Vector2::zeros());
    }

    #[test]
    fn hold_latches_the_position_where_it_began() {
        let mut gate = gate();
        let start = JointState { position: Vector2::new(0.1, 0.2), velocity: Vector2::zeros() };
        let moved = JointState { position: Vector2::new(0.15, 0.2), velocity: Vector2::new(0.0, 1.0) };
        let first = gate.decide(&start, &Vector2::zeros(), Candidate::Missing, false);
        assert_eq!(first.torque, Vector2::zeros());
        let second = gate.decide(&moved, &Vector2::zeros(), Candidate::Missing, false);
        // Kp (p_hold - p) - Kd p' = 10 (-0.05) and -1.
        assert!((second.torque - Vector2::new(-0.5, -1.0)).norm() < 1e-12, "{:?}", second.torque);
    }
}
