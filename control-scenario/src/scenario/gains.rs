//! The laws' sections: `[ppf]`, `[surface]`, `[super_twisting]` (the APPTMC), `[usosmo]`, `[tosmo]` and
//! `[observer_initial]` (the observers), `[baseline]`, `[computed_torque]`, and `[initial]`'s position error,
//! which the band bounds.

use control_core::controller::{ApptmcParams, BaselineParams, ComputedTorqueParams};
use control_core::observer::{TosmoParams, UsosmoParams};
use control_core::ppf::PpfParams;
use control_core::sliding::{SuperTwistingParams, SurfaceParams};
use nalgebra::DVector;

use super::check::{any, check, check_joints, invalid, non_negative, positive};
use super::{
    BaselineSection, ComputedTorqueSection, InitialSection, ObserverInitialSection, PpfSection, ScenarioFile,
    ScenarioLoadError,
};

/// The `[ppf]` section checked: every constant positive, P0 >= P1 >= P_inf.
pub(super) fn ppf(p: &PpfSection) -> Result<PpfParams, ScenarioLoadError> {
    let ppf = PpfParams {
        upper_initial: check("ppf.upper_initial", p.upper_initial, positive, "must be positive")?,
        lower_initial: check("ppf.lower_initial", p.lower_initial, positive, "must be positive")?,
        steady_state: check("ppf.steady_state", p.steady_state, positive, "must be positive")?,
        decay_rate: check("ppf.decay_rate", p.decay_rate, positive, "must be positive")?,
    };
    if ppf.lower_initial > ppf.upper_initial {
        return Err(invalid("ppf.lower_initial", ppf.lower_initial, "must not exceed ppf.upper_initial (P0 >= P1)"));
    }
    if ppf.steady_state > ppf.lower_initial {
        return Err(invalid("ppf.steady_state", ppf.steady_state, "must not exceed ppf.lower_initial (P1 >= P_inf)"));
    }
    Ok(ppf)
}

/// `initial.position_error`: 0 < |z_e(0)| < P0 on every joint (Eq. 14).
pub(super) fn initial_position_error(
    initial: &InitialSection,
    n_joints: usize,
    ppf: &PpfParams,
) -> Result<DVector<f64>, ScenarioLoadError> {
    let errors = check_joints("initial.position_error", &initial.position_error, n_joints, any, "")?;
    for (joint_idx, e) in errors.iter().enumerate() {
        if *e == 0.0 || e.abs() >= ppf.upper_initial {
            return Err(invalid(
                &format!("initial.position_error[{joint_idx}]"),
                e,
                &format!("must satisfy 0 < |z_e(0)| < P0 = ppf.upper_initial = {} (Eq. 14)", ppf.upper_initial),
            ));
        }
    }
    Ok(errors)
}

/// The APPTMC's constants: `ppf` (checked) with the `[surface]` and `[super_twisting]` sections checked.
pub(super) fn apptmc(f: &ScenarioFile, ppf: PpfParams) -> Result<ApptmcParams, ScenarioLoadError> {
    let surface = SurfaceParams {
        beta: check("surface.beta", f.surface.beta, positive, "must be positive")?,
        h: check("surface.h", f.surface.h, |v| v >= 2.0 && v.fract() == 0.0, "must be an integer >= 2 (Lemma 2)")?,
        sigma0: check("surface.sigma0", f.surface.sigma0, positive, "must be positive")?,
        sigma1: check("surface.sigma1", f.surface.sigma1, positive, "must be positive")?,
    };
    let st = &f.super_twisting;
    let super_twisting = SuperTwistingParams {
        epsilon: check("super_twisting.epsilon", st.epsilon, positive, "must be positive")?,
        v10: check("super_twisting.v10", st.v10, positive, "must be positive")?,
        v20: check("super_twisting.v20", st.v20, positive, "must be positive")?,
        v30: check("super_twisting.v30", st.v30, positive, "must be positive")?,
        v40: check("super_twisting.v40", st.v40, positive, "must be positive")?,
        delta_omega: check("super_twisting.delta_omega", st.delta_omega, positive, "must be positive")?,
        rho_initial: check("super_twisting.rho_initial", st.rho_initial, positive, "must be positive")?,
        rho_max: if st.rho_max == f64::INFINITY {
            f64::INFINITY
        } else {
            check("super_twisting.rho_max", st.rho_max, positive, "must be positive (or inf for no cap)")?
        },
    };
    if super_twisting.rho_max < super_twisting.rho_initial {
        return Err(invalid("super_twisting.rho_max", st.rho_max, "must not be below super_twisting.rho_initial"));
    }
    let rearm_fill = check("super_twisting.rearm_fill", st.rearm_fill, |v| v > 0.0 && v < 1.0, "must be in (0, 1)")?;
    Ok(ApptmcParams { ppf, surface, super_twisting, rearm_fill })
}

/// The `[usosmo]` and `[tosmo]` sections checked.
pub(super) fn observers(f: &ScenarioFile) -> Result<(UsosmoParams, TosmoParams), ScenarioLoadError> {
    let usosmo = UsosmoParams {
        theta1: check("usosmo.theta1", f.usosmo.theta1, positive, "must be positive")?,
        theta2: check("usosmo.theta2", f.usosmo.theta2, positive, "must be positive")?,
        alpha: check("usosmo.alpha", f.usosmo.alpha, positive, "must be positive (Lemma 1: A > 0)")?,
    };
    let tosmo = TosmoParams::levant(check("tosmo.lipschitz", f.tosmo.lipschitz, positive, "must be positive")?);
    Ok((usosmo, tosmo))
}

/// The `[observer_initial]` section: the observers' initial velocity error and estimate.
pub(super) fn observer_initial(
    o: &ObserverInitialSection,
    n_joints: usize,
) -> Result<(DVector<f64>, DVector<f64>), ScenarioLoadError> {
    Ok((
        check_joints("observer_initial.velocity_error", &o.velocity_error, n_joints, any, "")?,
        check_joints("observer_initial.estimate", &o.estimate, n_joints, any, "")?,
    ))
}

/// The `[baseline]` section checked.
pub(super) fn baseline(b: &BaselineSection) -> Result<BaselineParams, ScenarioLoadError> {
    Ok(BaselineParams {
        c: check("baseline.c", b.c, positive, "must be positive")?,
        beta: check("baseline.beta", b.beta, positive, "must be positive")?,
        gamma: check("baseline.gamma", b.gamma, |v| v > 0.0 && v < 1.0, "must be in (0, 1)")?,
        switching_gain: check("baseline.switching_gain", b.switching_gain, non_negative, "must not be negative")?,
        error_floor: check("baseline.error_floor", b.error_floor, positive, "must be positive")?,
        use_estimate: b.use_estimate,
    })
}

/// The `[computed_torque]` section checked.
pub(super) fn computed_torque(c: &ComputedTorqueSection) -> Result<ComputedTorqueParams, ScenarioLoadError> {
    Ok(ComputedTorqueParams {
        natural_frequency: check(
            "computed_torque.natural_frequency",
            c.natural_frequency,
            positive,
            "must be positive",
        )?,
        damping_ratio: check("computed_torque.damping_ratio", c.damping_ratio, positive, "must be positive")?,
    })
}
