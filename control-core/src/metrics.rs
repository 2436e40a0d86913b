//! Section 4's measures over a run's per-cycle records: RMSE (33), band violations (14), chattering, observer
//! convergence, and the SHA-256 of the trajectory used to prove bit-identity across modes.

use nalgebra::Vector3;
use serde::Serialize;
use sha2::{Digest, Sha256};

use crate::kinematics::Arm3Kinematics;
use crate::ppf::Envelope;
use crate::safety::CommandSource;
use crate::state::{JointReference, JointState};

/// Record flag: the controller re-armed its envelope this cycle.
pub const FLAG_REARMED: u32 = 1;
/// Record flag: the controller ran on a stale estimate (observer late or dead).
pub const FLAG_DEGRADED: u32 = 2;
/// Record flag: the controller produced no command (error) this cycle.
pub const FLAG_CONTROLLER_ERROR: u32 = 4;

/// Everything recorded about one cycle k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleRecord {
    pub seq: u64,
    /// t_k (s).
    pub time: f64,
    /// x_k.
    pub state: JointState<3>,
    /// z_d(t_k).
    pub reference: JointReference<3>,
    /// The band the controller used (rad).
    pub band_high: Vector3<f64>,
    pub band_low: Vector3<f64>,
    /// The true lumped uncertainty over [t_k, t_(k+1)] (rad/s^2); NaN when unknown.
    pub uncertainty: Vector3<f64>,
    /// Delta_hat_k of the observer feeding the controller.
    pub estimate: Vector3<f64>,
    /// Delta_hat_k of the other observer run in the shadow (NaN when none).
    pub shadow_estimate: Vector3<f64>,
    /// The torque applied over [t_k, t_(k+1)] (N m).
    pub torque: Vector3<f64>,
    pub source: CommandSource,
    /// The controller's sliding variable.
    pub surface: Vector3<f64>,
    /// FLAG_* bits.
    pub flags: u32,
}

impl CycleRecord {
    pub fn position_error(&self) -> Vector3<f64> {
        self.state.position - self.reference.position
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

    pub fn update(&mut self, state: &JointState<3>) {
        for v in state.position.iter().chain(state.velocity.iter()) {
            self.hasher.update(v.to_le_bytes());
        }
    }

    /// The digest as lowercase hex.
    pub fn finish(self) -> String {
        self.hasher.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// RMSE figures of Eq. (33).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Rmse {
    /// m.
    pub x: f64,
    pub y: f64,
    pub z: f64,
    /// rad, per joint.
    pub joint: [f64; 3],
}

/// Chattering: |tau_k - tau_(k-1)| after `chattering_from`, per joint (N m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Chattering {
    pub mean: [f64; 3],
    pub max: [f64; 3],
}

/// Observer figures.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ObserverFigures {
    /// First time after which |Delta_hat - Delta| stays under the threshold on every joint (s); None if never.
    pub convergence_s: Option<f64>,
    /// The same for the shadow observer.
    pub shadow_convergence_s: Option<f64>,
    /// RMS of Delta_hat - Delta after `rmse_from`, per joint (rad/s^2).
    pub error_rms: [f64; 3],
    pub threshold: f64,
}

/// The control figures of a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ControlFigures {
    pub rmse: Rmse,
    /// Cycles in which some joint's error was outside the paper's band (14) anchored at t = 0.
    pub ppf_violations: u64,
    pub ppf_violations_per_joint: [u64; 3],
    pub observer: ObserverFigures,
    pub chattering: Chattering,
    /// Largest |z_e1| after `rmse_from`, per joint (rad).
    pub max_error_after: [f64; 3],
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

fn convergence_time(
    records: &[CycleRecord],
    estimate: impl Fn(&CycleRecord) -> Vector3<f64>,
    threshold: f64,
) -> Option<f64> {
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

/// Computes the figures of a run. `band` is the paper's band anchored at t = 0.
pub fn control_figures(
    records: &[CycleRecord],
    kinematics: &Arm3Kinematics,
    band: &Envelope<3>,
    window: &MetricsWindow,
) -> ControlFigures {
    let mut hasher = TrajectoryHasher::new();
    let mut sum_cart = Vector3::zeros();
    let mut sum_joint = Vector3::zeros();
    let mut samples = 0u64;
    let mut violations = 0u64;
    let mut per_joint = [0u64; 3];
    let mut max_error = [0.0f64; 3];
    let mut chatter_sum = [0.0f64; 3];
    let mut chatter_max = [0.0f64; 3];
    let mut chatter_n = 0u64;
    let mut obs_sum = Vector3::zeros();
    let mut obs_n = 0u64;
    let mut hold_cycles = 0u64;
    let mut rearm_cycles = 0u64;
    for (idx, r) in records.iter().enumerate() {
        hasher.update(&r.state);
        let error = r.position_error();
        let (upper, lower) = band.bounds(r.time);
        let mut outside = false;
        for j in 0..3 {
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
            let cart =
                kinematics.forward_kinematics(&r.state.position) - kinematics.forward_kinematics(&r.reference.position);
            sum_cart += cart.component_mul(&cart);
            sum_joint += error.component_mul(&error);
            samples += 1;
            for j in 0..3 {
                max_error[j] = max_error[j].max(error[j].abs());
            }
            let obs = r.estimate - r.uncertainty;
            if obs.iter().all(|v| v.is_finite()) {
                obs_sum += obs.component_mul(&obs);
                obs_n += 1;
            }
        }
        if idx > 0 && r.time >= window.chattering_from - 1e-12 {
            let step = r.torque - records[idx - 1].torque;
            for j in 0..3 {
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
            joint: [rms(sum_joint[0], samples), rms(sum_joint[1], samples), rms(sum_joint[2], samples)],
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
            error_rms: [rms(obs_sum[0], obs_n), rms(obs_sum[1], obs_n), rms(obs_sum[2], obs_n)],
            threshold: window.observer_threshold,
        },
        chattering: Chattering {
            mean: chatter_sum.map(|s| if chatter_n == 0 { f64::NAN } else { s / chatter_n as f64 }),
            max: chatter_max,
        },
        max_error_after: max_error,
        cycles: records.len() as u64,
        hold_cycles,
        rearm_cycles,
        trajectory_sha256: hasher.finish(),
    }
}
