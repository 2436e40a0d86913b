//! Section 4's measures over a run's per-cycle records: RMSE (33), band violations (14), chattering, observer
//! convergence, and the SHA-256 of the trajectory used to prove bit-identity across modes.

use nalgebra::{SVector, Vector3};
use serde::Serialize;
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
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Rmse {
    /// m.
    pub x: f64,
    pub y: f64,
    pub z: f64,
    /// rad, per joint.
    pub joint: Vec<f64>,
}

/// Chattering: |tau_k - tau_(k-1)| after `chattering_from`, per joint (N m).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Chattering {
    pub mean: Vec<f64>,
    pub max: Vec<f64>,
}

/// Observer figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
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
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ControlFigures {
    pub rmse: Rmse,
    /// Cycles in which some joint's error was outside the paper's band (14) anchored at t = 0.
    pub ppf_violations: u64,
    pub ppf_violations_per_joint: Vec<u64>,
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

fn convergence_time(records: &[CycleRecord], estimate: impl Fn(&CycleRecord) -> Joints, threshold: f64) -> Option<f64> {
    let mut converged_at = None;
    for r in records {
        let error = (estimate(r) - r.uncertainty).amax();
        if !(error < threshold) {
            converged_at = None;
        } else if converged_at.is_none() {
            converged_at = Some(r.time);
        }
    }
    converged_at
}

/// Computes the figures of a run on an arm of N joints. `band` is the paper's band anchored at t = 0.
pub fn control_figures<const N: usize>(
    records: &[CycleRecord],
    arm: &ArmModel<N>,
    band: &Envelope<N>,
    window: &MetricsWindow,
) -> ControlFigures {
    let mut hasher = TrajectoryHasher::new();
    let mut sum_cart = Vector3::zeros();
    let mut sum_joint = SVector::<f64, N>::zeros();
    let mut samples = 0u64;
    let mut violations = 0u64;
    let mut per_joint = vec![0u64; N];
    let mut max_error = vec![0.0f64; N];
    let mut chatter_sum = vec![0.0f64; N];
    let mut chatter_max = vec![0.0f64; N];
    let mut chatter_n = 0u64;
    let mut obs_sum = SVector::<f64, N>::zeros();
    let mut obs_n = 0u64;
    let mut hold_cycles = 0u64;
    let mut rearm_cycles = 0u64;
    for (idx, r) in records.iter().enumerate() {
        hasher.update(&r.state, N);
        let error: SVector<f64, N> = unpad(&r.position_error());
        let (upper, lower) = band.bounds(r.time);
        let mut outside = false;
        for j in 0..N {
            let signed = error[j] * band.reference_sign[j];
            if !(-lower[j] < signed && signed < upper[j]) {
                per_joint[j] += 1;
                outside = true;
            }
        }
        violations += u64::from(outside);
        hold_cycles += u64::from(r.source.is_hold());
        rearm_cycles += u64::from(r.flags & crate::metrics::FLAG_REARMED != 0);
        if r.time >= window.rmse_from - 1e-12 {
            let cart = arm.tip_position(&unpad(&r.state.position)) - arm.tip_position(&unpad(&r.reference.position));
            sum_cart += cart.component_mul(&cart);
            sum_joint += error.component_mul(&error);
            samples += 1;
            for j in 0..N {
                max_error[j] = max_error[j].max(error[j].abs());
            }
            let obs: SVector<f64, N> = unpad(&(r.estimate - r.uncertainty));
            if obs.iter().all(|v| v.is_finite()) {
                obs_sum += obs.component_mul(&obs);
                obs_n += 1;
            }
        }
        if idx > 0 && r.time >= window.chattering_from - 1e-12 {
            let step = r.torque - records[idx - 1].torque;
            for j in 0..N {
                chatter_sum[j] += step[j].abs();
                chatter_max[j] = chatter_max[j].max(step[j].abs());
            }
            chatter_n += 1;
        }
    }
    let rms = |sum: f64, n: u64| if n == 0 { f64::NAN } else { (sum / n as f64).sqrt() };
    ControlFigures {
        rmse: Rmse {
            x: rms(sum_cart[0], samples),
            y: rms(sum_cart[1], samples),
            z: rms(sum_cart[2], samples),
            joint: sum_joint.iter().map(|s| rms(*s, samples)).collect(),
        },
        ppf_violations: violations,
        ppf_violations_per_joint: per_joint,
        observer: ObserverFigures {
            convergence_s: convergence_time(records, |r| r.estimate, window.observer_threshold),
            shadow_convergence_s: if records.iter().any(|r| r.shadow_estimate[0].is_finite()) {
                convergence_time(records, |r| r.shadow_estimate, window.observer_threshold)
            } else {
                None
            },
            error_rms: obs_sum.iter().map(|s| rms(*s, obs_n)).collect(),
            threshold: window.observer_threshold,
        },
        chattering: Chattering {
            mean: chatter_sum.iter().map(|s| if chatter_n == 0 { f64::NAN } else { s / chatter_n as f64 }).collect(),
            max: chatter_max,
        },
        max_error_after: max_error,
        cycles: records.len() as u64,
        hold_cycles,
        rearm_cycles,
        trajectory_sha256: hasher.finish(),
    }
}

/// [`control_figures`] of a run of `scenario`, on its arm and its paper band.
pub fn scenario_figures(records: &[CycleRecord], scenario: &crate::scenario::Scenario) -> ControlFigures {
    crate::with_joints!(scenario.n_joints, N => control_figures(
        records,
        &crate::laws::true_model::<N>(scenario),
        &crate::laws::paper_band::<N>(scenario),
        &scenario.metrics,
    ))
}
