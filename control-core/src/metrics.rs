//! Section 4's measures over a run's per-cycle records: RMSE (33), band violations (14), chattering, observer
//! convergence, and the SHA-256 of the trajectory used to prove bit-identity across modes.

use nalgebra::{SVector, Vector3};
use sha2::{Digest, Sha256};

use crate::arm::ArmModel;
use crate::ppf::Envelope;
use crate::safety::CommandSource;
use crate::state::{JointReference, JointState};
use crate::{unpad, Joints, MAX_JOINTS};

/// Record flag: the controller re-armed its envelope this cycle.
pub const FLAG_REARMED: u32 = 1;
/// Record flag: the controller ran on a stale estimate (observer late or dead).
pub const FLAG_DEGRADED: u32 = 2;
/// Record flag: the controller produced no command (error) this cycle.
pub const FLAG_CONTROLLER_ERROR: u32 = 4;

/// Everything recorded about one cycle k. Joint vectors are padded to [`MAX_JOINTS`] (see [`crate::pad`]): the
/// first n_joints values are the arm's, the rest zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleRecord {
    pub seq: u64,
    /// t_k (s).
    pub time: f64,
    /// x_k.
    pub state: JointState<MAX_JOINTS>,
    /// z_d(t_k).
    pub reference: JointReference<MAX_JOINTS>,
    /// The band the controller used (rad).
    pub band_high: Joints,
    pub band_low: Joints,
    /// The true lumped uncertainty over [t_k, t_(k+1)] (rad/s^2); NaN when unknown.
    pub uncertainty: Joints,
    /// Delta_hat_k of the observer feeding the controller.
    pub estimate: Joints,
    /// Delta_hat_k of the other observer run in the shadow (NaN when none).
    pub shadow_estimate: Joints,
    /// The torque applied over [t_k, t_(k+1)] (N m).
    pub torque: Joints,
    pub source: CommandSource,
    /// The controller's sliding variable.
    pub surface: Joints,
    /// FLAG_* bits.
    pub flags: u32,
}

impl CycleRecord {
    /// Cycle `seq` at `time` from `source`, every other value zero: a record to fill in field by field.
    pub fn zeroed(seq: u64, time: f64, source: CommandSource) -> Self {
        let zero = Joints::zeros();
        Self {
            seq,
            time,
            state: JointState { position: zero, velocity: zero },
            reference: JointReference { position: zero, velocity: zero, acceleration: zero },
            band_high: zero,
            band_low: zero,
            uncertainty: zero,
            estimate: zero,
            shadow_estimate: zero,
            torque: zero,
            source,
            surface: zero,
            flags: 0,
        }
    }

    pub fn position_error(&self) -> Joints {
        self.state.position - self.reference.position
    }
}

/// A state of N joints padded to [`MAX_JOINTS`].
pub fn pad_state<const N: usize>(state: &JointState<N>) -> JointState<MAX_JOINTS> {
    JointState { position: crate::pad(&state.position), velocity: crate::pad(&state.velocity) }
}

/// A reference of N joints padded to [`MAX_JOINTS`].
pub fn pad_reference<const N: usize>(reference: &JointReference<N>) -> JointReference<MAX_JOINTS> {
    JointReference {
        position: crate::pad(&reference.position),
        velocity: crate::pad(&reference.velocity),
        acceleration: crate::pad(&reference.acceleration),
    }
}

/// SHA-256 over the little-endian f64 bytes of p and p' of every cycle, in order.
#[derive(Debug, Clone, Default)]
pub struct TrajectoryHasher {
    hasher: Sha256,
}

impl TrajectoryHasher {
    pub fn new() -> Self {
        Self::default()
    }

    /// Hashes the first `n_joints` positions, then as many velocities.
    pub fn update<const M: usize>(&mut self, state: &JointState<M>, n_joints: usize) {
        for v in state.position.iter().take(n_joints).chain(state.velocity.iter().take(n_joints)) {
            self.hasher.update(v.to_le_bytes());
        }
    }

    /// The digest as lowercase hex.
    pub fn finish(self) -> String {
        self.hasher.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// RMSE figures of Eq. (33).
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct Rmse {
    /// m.
    pub x: f64,
    pub y: f64,
    pub z: f64,
    /// rad, per joint.
    pub joint: Vec<f64>,
    /// Records in the window left out because their position or reference was not finite (a corrupt state: an
    /// injected `nan` fault of the plant, or a broken sensor), so that one bad sample does not make every figure NaN.
    pub non_finite: u64,
}

/// Chattering: |tau_k - tau_(k-1)| after `chattering_from`, per joint (N m).
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct Chattering {
    pub mean: Vec<f64>,
    pub max: Vec<f64>,
}

/// Observer figures.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct ObserverFigures {
    /// First time after which |Delta_hat - Delta| stays under the threshold on every joint (s); None if never.
    pub convergence_s: Option<f64>,
    /// The same for the shadow observer.
    pub shadow_convergence_s: Option<f64>,
    /// RMS of Delta_hat - Delta after `rmse_from`, per joint (rad/s^2).
    pub error_rms: Vec<f64>,
    pub threshold: f64,
}

/// The control figures of a run.
#[derive(Debug, Clone, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct ControlFigures {
    pub rmse: Rmse,
    /// Cycles in which some joint's error was outside the paper's band (14) anchored at t = 0.
    pub ppf_violations: u64,
    pub ppf_violations_per_joint: Vec<u64>,
    /// The largest share of that band the error used, over every cycle and joint: |error| over the band's
    /// limit on the error's side (1 or more: a violation).
    pub band_use_peak: f64,
    pub observer: ObserverFigures,
    pub chattering: Chattering,
    /// Largest |z_e1| after `rmse_from`, per joint (rad).
    pub max_error_after: Vec<f64>,
    pub cycles: u64,
    pub hold_cycles: u64,
    pub rearm_cycles: u64,
    pub trajectory_sha256: String,
}

/// Where the measures start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MetricsWindow {
    pub rmse_from: f64,
    pub chattering_from: f64,
    pub observer_threshold: f64,
}

/// The first time after which an estimate error stays under a threshold on every joint, followed cycle by cycle.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Convergence {
    since: Option<f64>,
}

impl Convergence {
    fn push(&mut self, time: f64, error: f64, threshold: f64) {
        if !(error < threshold) {
            self.since = None;
        } else if self.since.is_none() {
            self.since = Some(time);
        }
    }
}

/// The figures of a run built one record at a time, in order, in constant memory: what a run that never ends
/// reports so far, and exactly what [`control_figures`] reports over the same records.
#[derive(Debug, Clone)]
pub struct FiguresAccumulator<const N: usize> {
    arm: ArmModel<N>,
    band: Envelope<N>,
    window: MetricsWindow,
    hasher: TrajectoryHasher,
    sum_cart: Vector3<f64>,
    sum_joint: SVector<f64, N>,
    samples: u64,
    non_finite: u64,
    violations: u64,
    per_joint: [u64; N],
    band_use_peak: f64,
    max_error: SVector<f64, N>,
    chatter_sum: SVector<f64, N>,
    chatter_max: SVector<f64, N>,
    chatter_n: u64,
    obs_sum: SVector<f64, N>,
    obs_n: u64,
    hold_cycles: u64,
    rearm_cycles: u64,
    cycles: u64,
    convergence: Convergence,
    shadow_convergence: Convergence,
    shadow_seen: bool,
    last_torque: Option<Joints>,
}

/// The figures of the records so far that a live view shows, per joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FiguresSoFar<const N: usize> {
    /// Tracking RMSE after `rmse_from` (NaN before).
    pub rmse: SVector<f64, N>,
    /// Largest |error| after `rmse_from`.
    pub max_error: SVector<f64, N>,
    pub ppf_violations: u64,
    pub cycles: u64,
}

impl<const N: usize> FiguresAccumulator<N> {
    /// Figures on `arm` against the paper's `band` anchored at t = 0, measured over `window`.
    pub fn new(arm: ArmModel<N>, band: Envelope<N>, window: MetricsWindow) -> Self {
        Self {
            arm,
            band,
            window,
            hasher: TrajectoryHasher::new(),
            sum_cart: Vector3::zeros(),
            sum_joint: SVector::zeros(),
            samples: 0,
            non_finite: 0,
            violations: 0,
            per_joint: [0; N],
            band_use_peak: 0.0,
            max_error: SVector::zeros(),
            chatter_sum: SVector::zeros(),
            chatter_max: SVector::zeros(),
            chatter_n: 0,
            obs_sum: SVector::zeros(),
            obs_n: 0,
            hold_cycles: 0,
            rearm_cycles: 0,
            cycles: 0,
            convergence: Convergence::default(),
            shadow_convergence: Convergence::default(),
            shadow_seen: false,
            last_torque: None,
        }
    }

    /// Adds the run's next record.
    pub fn push(&mut self, r: &CycleRecord) {
        self.hasher.update(&r.state, N);
        self.cycles += 1;
        let error: SVector<f64, N> = unpad(&r.position_error());
        let (upper, lower) = self.band.bounds(r.time);
        let mut outside = false;
        for j in 0..N {
            let signed = error[j] * self.band.reference_sign[j];
            let used = if signed >= 0.0 { signed / upper[j] } else { -signed / lower[j] };
            // NaN (a corrupt state) counts as the whole band and more.
            self.band_use_peak = if used.is_nan() { f64::INFINITY } else { self.band_use_peak.max(used) };
            if !(-lower[j] < signed && signed < upper[j]) {
                self.per_joint[j] += 1;
                outside = true;
            }
        }
        self.violations += u64::from(outside);
        self.hold_cycles += u64::from(r.source.is_hold());
        self.rearm_cycles += u64::from(r.flags & FLAG_REARMED != 0);
        if r.time >= self.window.rmse_from - 1e-12 {
            let arm = &self.arm;
            let cart = arm.tip_position(&unpad(&r.state.position)) - arm.tip_position(&unpad(&r.reference.position));
            if error.iter().chain(cart.iter()).all(|v| v.is_finite()) {
                self.sum_cart += cart.component_mul(&cart);
                self.sum_joint += error.component_mul(&error);
                self.samples += 1;
            } else {
                self.non_finite += 1;
            }
            self.max_error = self.max_error.zip_map(&error, |m, e| m.max(e.abs()));
            let obs: SVector<f64, N> = unpad(&(r.estimate - r.uncertainty));
            if obs.iter().all(|v| v.is_finite()) {
                self.obs_sum += obs.component_mul(&obs);
                self.obs_n += 1;
            }
        }
        if let Some(last) = self.last_torque.filter(|_| r.time >= self.window.chattering_from - 1e-12) {
            let step: SVector<f64, N> = unpad(&(r.torque - last));
            self.chatter_sum += step.abs();
            self.chatter_max = self.chatter_max.zip_map(&step, |m, s| m.max(s.abs()));
            self.chatter_n += 1;
        }
        self.last_torque = Some(r.torque);
        let threshold = self.window.observer_threshold;
        self.convergence.push(r.time, (r.estimate - r.uncertainty).amax(), threshold);
        self.shadow_seen |= r.shadow_estimate[0].is_finite();
        self.shadow_convergence.push(r.time, (r.shadow_estimate - r.uncertainty).amax(), threshold);
    }

    /// The per-joint figures so far.
    pub fn so_far(&self) -> FiguresSoFar<N> {
        let rms = |sum: f64| if self.samples == 0 { f64::NAN } else { (sum / self.samples as f64).sqrt() };
        FiguresSoFar {
            rmse: self.sum_joint.map(rms),
            max_error: self.max_error,
            ppf_violations: self.violations,
            cycles: self.cycles,
        }
    }

    /// The figures of every record pushed.
    pub fn finish(&self) -> ControlFigures {
        let rms = |sum: f64, n: u64| if n == 0 { f64::NAN } else { (sum / n as f64).sqrt() };
        let samples = self.samples;
        let chatter_n = self.chatter_n;
        ControlFigures {
            rmse: Rmse {
                x: rms(self.sum_cart[0], samples),
                y: rms(self.sum_cart[1], samples),
                z: rms(self.sum_cart[2], samples),
                joint: self.sum_joint.iter().map(|s| rms(*s, samples)).collect(),
                non_finite: self.non_finite,
            },
            ppf_violations: self.violations,
            ppf_violations_per_joint: self.per_joint.to_vec(),
            band_use_peak: self.band_use_peak,
            observer: ObserverFigures {
                convergence_s: self.convergence.since,
                shadow_convergence_s: if self.shadow_seen { self.shadow_convergence.since } else { None },
                error_rms: self.obs_sum.iter().map(|s| rms(*s, self.obs_n)).collect(),
                threshold: self.window.observer_threshold,
            },
            chattering: Chattering {
                mean: self
                    .chatter_sum
                    .iter()
                    .map(|s| if chatter_n == 0 { f64::NAN } else { s / chatter_n as f64 })
                    .collect(),
                max: self.chatter_max.iter().copied().collect(),
            },
            max_error_after: self.max_error.iter().copied().collect(),
            cycles: self.cycles,
            hold_cycles: self.hold_cycles,
            rearm_cycles: self.rearm_cycles,
            trajectory_sha256: self.hasher.clone().finish(),
        }
    }
}

/// Computes the figures of a run on an arm of N joints. `band` is the paper's band anchored at t = 0.
pub fn control_figures<const N: usize>(
    records: &[CycleRecord],
    arm: &ArmModel<N>,
    band: &Envelope<N>,
    window: &MetricsWindow,
) -> ControlFigures {
    let mut figures = FiguresAccumulator::new(arm.clone(), band.clone(), *window);
    for r in records {
        figures.push(r);
    }
    figures.finish()
}
