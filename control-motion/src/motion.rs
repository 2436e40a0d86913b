//! Planning one motion with Ruckig from a reference state, tabulated per cycle.

use control_core::state::JointReference;
use nalgebra::SVector;
use ruckig::{ControlInterface, InputParameter, Ruckig, Synchronization, Trajectory};

use control_core::reference::motion::Motion;

/// Per-joint limits of a motion: velocity (rad/s), acceleration (rad/s^2) and jerk (rad/s^3), each positive and
/// finite.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits<const N: usize> {
    pub velocity: SVector<f64, N>,
    pub acceleration: SVector<f64, N>,
    pub jerk: SVector<f64, N>,
}

/// A limit that is not a positive finite number.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("joint {joint}: the {quantity} limit {value} is not a positive finite number")]
pub struct LimitsError {
    pub quantity: &'static str,
    /// 1-based.
    pub joint: usize,
    pub value: f64,
}

impl<const N: usize> Limits<N> {
    pub fn check(&self) -> Result<(), LimitsError> {
        for (quantity, values) in
            [("velocity", &self.velocity), ("acceleration", &self.acceleration), ("jerk", &self.jerk)]
        {
            if let Some((j, &value)) = values.iter().enumerate().find(|(_, v)| !(v.is_finite() && **v > 0.0)) {
                return Err(LimitsError { quantity, joint: j + 1, value });
            }
        }
        Ok(())
    }

    /// The limits of the same motion run slower by `1 / scale`: velocity times scale, acceleration times its
    /// square, jerk times its cube.
    fn scaled(&self, scale: f64) -> Self {
        Limits {
            velocity: self.velocity * scale,
            acceleration: self.acceleration * (scale * scale),
            jerk: self.jerk * (scale * scale * scale),
        }
    }
}

/// Where a motion goes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Target<const N: usize> {
    /// To `position` at rest: in `duration` seconds when given (it must be at least the shortest the limits
    /// allow), else as fast as the limits allow, all joints arriving together.
    Goal { position: SVector<f64, N>, duration: Option<f64> },
    /// To rest as fast as the limits allow, holding where the arm stops.
    Stop,
}

/// A motion that cannot be planned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("joint {joint}: the {what} {value} is not finite")]
    NotFinite { what: &'static str, joint: usize, value: f64 },
    #[error("a duration of {requested} s is not a positive finite number")]
    Duration { requested: f64 },
    #[error("a duration of {requested} s is shorter than the {shortest:.4} s the limits allow")]
    TooShort { requested: f64, shortest: f64 },
    #[error("the motion would last {duration:.3} s, longer than the {longest} s a motion may")]
    TooLong { duration: f64, longest: f64 },
    #[error("the motion generator refused the request ({0})")]
    Ruckig(String),
}

/// Plans motions for an arm of N joints with fixed limits and period. Planning allocates (the table); it is done
/// when a request is accepted, not in a cycle.
pub struct Planner<const N: usize> {
    ruckig: Ruckig,
    input: InputParameter,
    trajectory: Trajectory,
    limits: Limits<N>,
    dt: f64,
    longest: f64,
}

/// How close a motion with a stated duration comes to it: a tenth of a cycle.
const DURATION_TOLERANCE_CYCLES: f64 = 0.1;

impl<const N: usize> Planner<N> {
    /// A planner for the period `dt` (s) whose motions last at most `longest` seconds (their table is
    /// `longest / dt` samples at most).
    pub fn new(limits: Limits<N>, dt: f64, longest: f64) -> Result<Self, LimitsError> {
        limits.check()?;
        assert!(dt > 0.0 && dt.is_finite() && longest > 0.0, "dt {dt}, longest {longest}");
        let mut input = InputParameter::new(N);
        input.synchronization = Synchronization::Time;
        Ok(Planner {
            ruckig: Ruckig::new_direct_and_offline(N),
            input,
            trajectory: Trajectory::new_direct(N),
            limits,
            dt,
            longest,
        })
    }

    /// The motion from `from`, the reference of cycle `start_seq`, to `target`. Its first sample is `from`
    /// itself, so the reference goes on without a jump.
    pub fn plan(
        &mut self,
        from: &JointReference<N>,
        target: &Target<N>,
        start_seq: u64,
    ) -> Result<Motion<N>, PlanError> {
        for (what, values) in
            [("position", &from.position), ("velocity", &from.velocity), ("acceleration", &from.acceleration)]
        {
            finite(what, values)?;
        }
        if let Target::Goal { position, duration } = target {
            finite("goal position", position)?;
            if let Some(requested) = *duration {
                if !(requested.is_finite() && requested > 0.0) {
                    return Err(PlanError::Duration { requested });
                }
            }
        }
        let shortest = self.calculate(from, target, 1.0)?;
        let duration = match target {
            Target::Goal { duration: Some(requested), .. } if *requested > shortest => {
                self.stretch(from, target, *requested)?
            }
            Target::Goal { duration: Some(requested), .. } if *requested < shortest - 1e-9 => {
                return Err(PlanError::TooShort { requested: *requested, shortest })
            }
            _ => shortest,
        };
        if duration > self.longest {
            return Err(PlanError::TooLong { duration, longest: self.longest });
        }
        let cycles = (duration / self.dt).ceil() as usize;
        let mut samples = Vec::with_capacity(cycles + 1);
        samples.push(*from);
        for i in 1..=cycles {
            let (position, velocity, acceleration) = self.trajectory.at_time((i as f64 * self.dt).min(duration));
            samples.push(JointReference {
                position: SVector::from_column_slice(&position),
                velocity: SVector::from_column_slice(&velocity),
                acceleration: SVector::from_column_slice(&acceleration),
            });
        }
        Ok(Motion::new(start_seq, duration, samples).expect("a motion has its first sample"))
    }

    /// Plans with the limits scaled by `scale` into `self.trajectory`; its duration.
    fn calculate(&mut self, from: &JointReference<N>, target: &Target<N>, scale: f64) -> Result<f64, PlanError> {
        let limits = self.limits.scaled(scale);
        let input = &mut self.input;
        input.current_position = from.position.as_slice().to_vec();
        input.current_velocity = from.velocity.as_slice().to_vec();
        input.current_acceleration = from.acceleration.as_slice().to_vec();
        input.max_velocity = limits.velocity.as_slice().to_vec();
        input.max_acceleration = limits.acceleration.as_slice().to_vec();
        input.max_jerk = limits.jerk.as_slice().to_vec();
        input.target_velocity = vec![0.0; N];
        input.target_acceleration = vec![0.0; N];
        match target {
            Target::Goal { position, .. } => {
                input.control_interface = ControlInterface::Position;
                input.target_position = position.as_slice().to_vec();
            }
            Target::Stop => {
                input.control_interface = ControlInterface::Velocity;
                input.target_position = from.position.as_slice().to_vec();
            }
        }
        match self.ruckig.calculate(input, &mut self.trajectory) {
            ruckig::Result::Working | ruckig::Result::Finished => Ok(self.trajectory.get_duration()),
            other => Err(PlanError::Ruckig(format!("{other:?}"))),
        }
    }

    /// Plans the motion to last `requested` seconds by running it slower (all limits scaled down together),
    /// bisecting on the scale until the duration is within a tenth of a cycle; its duration.
    fn stretch(&mut self, from: &JointReference<N>, target: &Target<N>, requested: f64) -> Result<f64, PlanError> {
        let (mut fast, mut slow) = (1.0_f64, 0.0_f64);
        let mut duration = f64::INFINITY;
        for _ in 0..100 {
            let scale = 0.5 * (fast + slow);
            duration = self.calculate(from, target, scale)?;
            if (duration - requested).abs() <= DURATION_TOLERANCE_CYCLES * self.dt {
                return Ok(duration);
            }
            if duration > requested {
                slow = scale;
            } else {
                fast = scale;
            }
        }
        Ok(duration)
    }
}

fn finite<const N: usize>(what: &'static str, values: &SVector<f64, N>) -> Result<(), PlanError> {
    match values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        Some((j, &value)) => Err(PlanError::NotFinite { what, joint: j + 1, value }),
        None => Ok(()),
    }
}
