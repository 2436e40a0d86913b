//! Closed-form rigid-body dynamics of the paper's 3-DOF anthropomorphic arm (Table 2).
//!
//! Convention (docs/method.md, "The arm"): an RRR arm whose joint 1 yaws about the vertical z0 and whose
//! joints 2 and 3 pitch about parallel horizontal axes. Denavit-Hartenberg rows:
//!
//! | joint | a  | alpha | d  | theta |
//! |-------|----|-------|----|-------|
//! | 1     | 0  | +pi/2 | l1 | q1    |
//! | 2     | l2 | 0     | 0  | q2    |
//! | 3     | l3 | 0     | 0  | q3    |
//!
//! q2 is link 2's elevation above the horizontal and q3 the elbow angle relative to link 2. The frames of links 2
//! and 3 sit at their proximal joint with x along the link and z along the joint axis; their centres of mass are at
//! (lc2x, 0, 0) and (lc3x, 0, 0). Link 1's frame sits at the base with z along the joint-1 axis and its centre of mass
//! on that axis, so only I1zz enters the dynamics. Gravity acts along -z0.
//!
//! Derivation (Lagrange). With s2 = sin q2, c23 = cos(q2 + q3) and so on, the angular velocity of link 2 in its own
//! frame is (q1' s2, q1' c2, q2') and that of link 3 is (q1' s23, q1' c23, q2' + q3'). The centre of mass of link 3 is
//! at horizontal radius r3 = l2 c2 + lc3 c23 and height l1 + l2 s2 + lc3 s23. The kinetic energy T = 1/2 p'^T H p'
//! then gives
//!
//! - H11 = I1zz + I2xx s2^2 + (I2yy + m2 lc2^2) c2^2 + I3xx s23^2 + I3yy c23^2 + m3 r3^2,
//! - H22 = I2zz + m2 lc2^2 + I3zz + m3 (l2^2 + lc3^2 + 2 l2 lc3 c3),
//! - H23 = I3zz + m3 (lc3^2 + l2 lc3 c3),  H33 = I3zz + m3 lc3^2,  H12 = H13 = 0,
//!
//! and the potential energy V = g (m1 lc1z + m2 (l1 + lc2 s2) + m3 (l1 + l2 s2 + lc3 s23)) gives
//! g(p) = dV/dp = (0, g ((m2 lc2 + m3 l2) c2 + m3 lc3 c23), g m3 lc3 c23).
//!
//! C(p, p') uses the Christoffel symbols c_ijk = 1/2 (dH_ij/dq_k + dH_ik/dq_j - dH_jk/dq_i), C_ij = sum_k c_ijk q_k',
//! so that H' - 2C is skew-symmetric. With A = dH11/dq2, B = dH11/dq3 and b = m3 l2 lc3 s3:
//!
//! ```text
//! C = [  (A q2' + B q3')/2   A q1'/2   B q1'/2         ]
//!     [ -A q1'/2            -b q3'    -b (q2' + q3')   ]
//!     [ -B q1'/2             b q2'     0               ]
//! ```

use nalgebra::{Matrix3, Vector3};

use super::{Dynamics, STANDARD_GRAVITY};

/// Physical parameters of the 3-DOF arm: link lengths, masses, centres of mass and inertias (Table 2).
///
/// Each centre of mass is given in its link's frame; each inertia is the diagonal [xx, yy, zz] of the inertia tensor
/// about the centre of mass in that frame. The closed form [`Arm3`] uses lc1z only in the (constant) potential energy,
/// and requires the other centre-of-mass entries of link 1 and the y and z entries of links 2 and 3 to be zero
/// (see [`ArmParams::validate`]).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize), serde(deny_unknown_fields))]
pub struct ArmParams {
    /// Link lengths l1, l2, l3 (m): shoulder height, upper arm, forearm.
    pub link_lengths: [f64; 3],
    /// Link masses m1, m2, m3 (kg).
    pub masses: [f64; 3],
    /// Centres of mass [lcx, lcy, lcz] of links 1 to 3, each in its link's frame (m).
    pub centers_of_mass: [[f64; 3]; 3],
    /// Diagonal inertias [Ixx, Iyy, Izz] of links 1 to 3 about their centres of mass (kg m^2).
    pub inertias: [[f64; 3]; 3],
    /// Magnitude of the gravitational acceleration along -z0 (m/s^2).
    pub gravity: f64,
}

impl ArmParams {
    /// Table 2 of the paper, with its "mm" read as metres, and g = 9.81 m/s^2.
    pub fn paper() -> Self {
        Self {
            link_lengths: [0.25, 0.7, 0.6],
            masses: [33.429, 34.129, 15.612],
            centers_of_mass: [[0.0, 0.0, -0.7461], [0.3477, 0.0, 0.0], [0.3142, 0.0, 0.0]],
            inertias: [[0.7486, 0.5518, 0.5570], [0.3080, 2.4655, 2.3938], [0.0446, 0.7092, 0.7207]],
            gravity: STANDARD_GRAVITY,
        }
    }

    /// Checks that every value is finite and physical and that the centres of mass fit the closed form of [`Arm3`].
    pub fn validate(&self) -> Result<(), ArmParamsValidateError> {
        let all_finite = self.link_lengths.iter().all(|v| v.is_finite())
            && self.masses.iter().all(|v| v.is_finite())
            && self.centers_of_mass.iter().flatten().all(|v| v.is_finite())
            && self.inertias.iter().flatten().all(|v| v.is_finite())
            && self.gravity.is_finite();
        if !all_finite {
            return Err(ArmParamsValidateError::NonFinite);
        }
        for (link_idx, &value) in self.link_lengths.iter().enumerate() {
            if value <= 0.0 {
                return Err(ArmParamsValidateError::NonPositiveLinkLength { link_idx, value });
            }
        }
        for (link_idx, &value) in self.masses.iter().enumerate() {
            if value <= 0.0 {
                return Err(ArmParamsValidateError::NonPositiveMass { link_idx, value });
            }
        }
        for (link_idx, inertia) in self.inertias.iter().enumerate() {
            let [xx, yy, zz] = *inertia;
            if xx <= 0.0 || yy <= 0.0 || zz <= 0.0 {
                return Err(ArmParamsValidateError::NonPositiveInertia { link_idx });
            }
            // Principal moments of a real body satisfy the triangle inequality.
            if xx > yy + zz || yy > xx + zz || zz > xx + yy {
                return Err(ArmParamsValidateError::InertiaTriangleViolated { link_idx });
            }
        }
        let [com1, com2, com3] = self.centers_of_mass;
        let off_axis = [(0, com1[0]), (0, com1[1]), (1, com2[1]), (1, com2[2]), (2, com3[1]), (2, com3[2])];
        for (link_idx, value) in off_axis {
            if value != 0.0 {
                return Err(ArmParamsValidateError::UnsupportedCenterOfMass { link_idx, value });
            }
        }
        if self.gravity < 0.0 {
            return Err(ArmParamsValidateError::NegativeGravity { value: self.gravity });
        }
        Ok(())
    }
}

impl Default for ArmParams {
    fn default() -> Self {
        Self::paper()
    }
}

/// Error of [`ArmParams::validate`].
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ArmParamsValidateError {
    /// A parameter is NaN or infinite.
    #[error("an arm parameter is not finite")]
    NonFinite,
    /// A link length is zero or negative.
    #[error("link_lengths[{link_idx}] = {value} m must be positive")]
    NonPositiveLinkLength { link_idx: usize, value: f64 },
    /// A link mass is zero or negative.
    #[error("masses[{link_idx}] = {value} kg must be positive")]
    NonPositiveMass { link_idx: usize, value: f64 },
    /// A principal moment of inertia is zero or negative.
    #[error("inertias[{link_idx}] must be positive")]
    NonPositiveInertia { link_idx: usize },
    /// The principal moments violate Ixx <= Iyy + Izz (or a permutation), so no rigid body has them.
    #[error("inertias[{link_idx}] violate the triangle inequality of principal moments")]
    InertiaTriangleViolated { link_idx: usize },
    /// A centre-of-mass entry that the closed form assumes to be zero is not.
    #[error("centers_of_mass[{link_idx}] has an off-axis entry {value} m that the closed-form model does not support")]
    UnsupportedCenterOfMass { link_idx: usize, value: f64 },
    /// The gravity magnitude is negative (gravity always acts along -z0).
    #[error("gravity = {value} m/s^2 must not be negative")]
    NegativeGravity { value: f64 },
}

/// Closed-form dynamics H(p), C(p, p'), g(p) of the paper's arm, Eq. (1), optionally scaled by a constant factor.
///
/// The factor models the controller's nominal model of Table 3: H0 = (1 - 0.2) H, C0 = 0.8 C, g0 = 0.8 g is
/// `Arm3::new(params).scaled(0.8)`. Every method is allocation-free.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arm3 {
    params: ArmParams,
    scale: f64,
}

/// Sines and cosines of q2, q3 and q2 + q3 shared by the closed-form terms.
#[derive(Clone, Copy)]
struct Trig {
    s2: f64,
    c2: f64,
    s3: f64,
    c3: f64,
    s23: f64,
    c23: f64,
}

impl Trig {
    fn new(position: &Vector3<f64>) -> Self {
        let (s2, c2) = position[1].sin_cos();
        let (s3, c3) = position[2].sin_cos();
        let (s23, c23) = (position[1] + position[2]).sin_cos();
        Self { s2, c2, s3, c3, s23, c23 }
    }
}

impl Arm3 {
    /// The true arm with the given parameters (scale 1). Validate untrusted parameters with [`ArmParams::validate`].
    pub fn new(params: ArmParams) -> Self {
        Self { params, scale: 1.0 }
    }

    /// The same arm with H, C, g and the energies multiplied by `factor` (the nominal model H0 = factor H, Table 3).
    ///
    /// Factors compose: `arm.scaled(a).scaled(b)` scales the true arm by `a * b`.
    pub fn scaled(&self, factor: f64) -> Arm3 {
        Self { params: self.params, scale: self.scale * factor }
    }

    /// The physical parameters (unscaled).
    pub fn params(&self) -> &ArmParams {
        &self.params
    }

    /// The factor applied to H, C and g (1 for the true arm).
    pub fn scale(&self) -> f64 {
        self.scale
    }

    /// Potential energy V(p) = g (m1 lc1z + m2 (l1 + lc2 s2) + m3 (l1 + l2 s2 + lc3 s23)), times the scale (J).
    ///
    /// Zero height is the base frame's origin. Its gradient is [`Dynamics::gravity_vector`].
    pub fn potential_energy(&self, position: &Vector3<f64>) -> f64 {
        let Trig { s2, s23, .. } = Trig::new(position);
        let p = &self.params;
        let [l1, l2, _] = p.link_lengths;
        let [m1, m2, m3] = p.masses;
        let lc1z = p.centers_of_mass[0][2];
        let lc2 = p.centers_of_mass[1][0];
        let lc3 = p.centers_of_mass[2][0];
        self.scale * p.gravity * (m1 * lc1z + m2 * (l1 + lc2 * s2) + m3 * (l1 + l2 * s2 + lc3 * s23))
    }

    /// Kinetic energy T(p, p') = 1/2 p'^T H(p) p', times the scale (J).
    pub fn kinetic_energy(&self, position: &Vector3<f64>, velocity: &Vector3<f64>) -> f64 {
        0.5 * velocity.dot(&(self.mass_matrix(position) * velocity))
    }

    /// Joint torques tau = H(p) p'' + C(p, p') p' + g(p), Eq. (1) without friction and disturbance (N m).
    pub fn inverse_dynamics(
        &self,
        position: &Vector3<f64>,
        velocity: &Vector3<f64>,
        acceleration: &Vector3<f64>,
    ) -> Vector3<f64> {
        super::inverse_dynamics(self, position, velocity, acceleration)
    }

    /// dH11/dq2 and dH11/dq3, the only non-constant derivatives of H besides those of H22 and H23.
    ///
    /// Symbols: A = dH11/dq2, B = dH11/dq3, r3 = l2 c2 + lc3 c23 (radius of link 3's centre of mass).
    fn yaw_inertia_derivatives(&self, t: &Trig) -> (f64, f64) {
        let p = &self.params;
        let [_, l2, _] = p.link_lengths;
        let [_, m2, m3] = p.masses;
        let lc2 = p.centers_of_mass[1][0];
        let lc3 = p.centers_of_mass[2][0];
        let [i2xx, i2yy, _] = p.inertias[1];
        let [i3xx, i3yy, _] = p.inertias[2];
        let r3 = l2 * t.c2 + lc3 * t.c23;
        let link3_twist = 2.0 * (i3xx - i3yy) * t.s23 * t.c23;
        let a = 2.0 * (i2xx - i2yy - m2 * lc2 * lc2) * t.s2 * t.c2 + link3_twist
            - 2.0 * m3 * r3 * (l2 * t.s2 + lc3 * t.s23);
        let b = link3_twist - 2.0 * m3 * r3 * lc3 * t.s23;
        (a, b)
    }
}

impl Dynamics<3> for Arm3 {
    /// Inertia matrix H(p) of the module-level derivation, times the scale.
    fn mass_matrix(&self, position: &Vector3<f64>) -> Matrix3<f64> {
        let t = Trig::new(position);
        let p = &self.params;
        let [_, l2, _] = p.link_lengths;
        let [_, m2, m3] = p.masses;
        let lc2 = p.centers_of_mass[1][0];
        let lc3 = p.centers_of_mass[2][0];
        let i1zz = p.inertias[0][2];
        let [i2xx, i2yy, i2zz] = p.inertias[1];
        let [i3xx, i3yy, i3zz] = p.inertias[2];
        let r3 = l2 * t.c2 + lc3 * t.c23;
        let h11 = i1zz
            + i2xx * t.s2 * t.s2
            + (i2yy + m2 * lc2 * lc2) * t.c2 * t.c2
            + i3xx * t.s23 * t.s23
            + i3yy * t.c23 * t.c23
            + m3 * r3 * r3;
        let h33 = i3zz + m3 * lc3 * lc3;
        let h23 = h33 + m3 * l2 * lc3 * t.c3;
        let h22 = i2zz + m2 * lc2 * lc2 + i3zz + m3 * (l2 * l2 + lc3 * lc3 + 2.0 * l2 * lc3 * t.c3);
        let k = self.scale;
        #[rustfmt::skip]
        let mass_matrix = Matrix3::new(
            k * h11, 0.0,     0.0,
            0.0,     k * h22, k * h23,
            0.0,     k * h23, k * h33,
        );
        mass_matrix
    }

    /// Christoffel-form C(p, p') of the module-level derivation, times the scale.
    fn coriolis_matrix(&self, position: &Vector3<f64>, velocity: &Vector3<f64>) -> Matrix3<f64> {
        let t = Trig::new(position);
        let (a, b) = self.yaw_inertia_derivatives(&t);
        let p = &self.params;
        let [_, l2, _] = p.link_lengths;
        let m3 = p.masses[2];
        let lc3 = p.centers_of_mass[2][0];
        let elbow = m3 * l2 * lc3 * t.s3;
        let (dq1, dq2, dq3) = (velocity[0], velocity[1], velocity[2]);
        let k = self.scale;
        #[rustfmt::skip]
        let coriolis = Matrix3::new(
             k * 0.5 * (a * dq2 + b * dq3), k * 0.5 * a * dq1,  k * 0.5 * b * dq1,
            -k * 0.5 * a * dq1,            -k * elbow * dq3,   -k * elbow * (dq2 + dq3),
            -k * 0.5 * b * dq1,             k * elbow * dq2,    0.0,
        );
        coriolis
    }

    /// Gravity vector g(p) = dV/dp of the module-level derivation, times the scale.
    fn gravity_vector(&self, position: &Vector3<f64>) -> Vector3<f64> {
        let t = Trig::new(position);
        let p = &self.params;
        let [_, l2, _] = p.link_lengths;
        let [_, m2, m3] = p.masses;
        let lc2 = p.centers_of_mass[1][0];
        let lc3 = p.centers_of_mass[2][0];
        let k = self.scale * p.gravity;
        let g3 = k * m3 * lc3 * t.c23;
        let g2 = k * (m2 * lc2 + m3 * l2) * t.c2 + g3;
        Vector3::new(0.0, g2, g3)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::forward_dynamics;

    /// Random-but-fixed joint positions (rad) and velocities (rad/s), including q_d(0) of trajectory (32).
    const STATES: [([f64; 3], [f64; 3]); 6] = [
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        ([0.2311, 1.1698, -1.1606], [0.1, -0.05, 0.08]),
        ([0.3, -0.7, 1.2], [1.5, -2.0, 0.7]),
        ([-2.1, 2.4, -0.35], [-0.4, 0.9, 3.1]),
        ([1.0, 0.5, -2.8], [2.2, 1.3, -1.7]),
        ([3.0, -1.9, 0.05], [-3.0, 0.2, 0.6]),
    ];

    fn state(case: &([f64; 3], [f64; 3])) -> (Vector3<f64>, Vector3<f64>) {
        (Vector3::from(case.0), Vector3::from(case.1))
    }

    fn arm() -> Arm3 {
        Arm3::new(ArmParams::paper())
    }

    /// Largest absolute entry of a matrix.
    fn max_abs(m: &Matrix3<f64>) -> f64 {
        m.iter().fold(0.0_f64, |acc, v| acc.max(v.abs()))
    }

    #[test]
    fn paper_params_are_valid() {
        assert_eq!(ArmParams::paper().validate(), Ok(()));
    }

    #[test]
    fn invalid_params_name_the_cause() {
        fn check(edit: fn(&mut ArmParams), expected: ArmParamsValidateError) {
            let mut params = ArmParams::paper();
            edit(&mut params);
            assert_eq!(params.validate(), Err(expected));
        }
        check(|p| p.masses[1] = f64::NAN, ArmParamsValidateError::NonFinite);
        check(|p| p.link_lengths[2] = 0.0, ArmParamsValidateError::NonPositiveLinkLength { link_idx: 2, value: 0.0 });
        check(|p| p.masses[0] = -1.0, ArmParamsValidateError::NonPositiveMass { link_idx: 0, value: -1.0 });
        check(|p| p.inertias[1][0] = 0.0, ArmParamsValidateError::NonPositiveInertia { link_idx: 1 });
        check(|p| p.inertias[2][1] = 5.0, ArmParamsValidateError::InertiaTriangleViolated { link_idx: 2 });
        check(
            |p| p.centers_of_mass[1][2] = 0.01,
            ArmParamsValidateError::UnsupportedCenterOfMass { link_idx: 1, value: 0.01 },
        );
        check(|p| p.gravity = -9.81, ArmParamsValidateError::NegativeGravity { value: -9.81 });
    }

    #[test]
    fn mass_matrix_is_symmetric_positive_definite() {
        for case in &STATES {
            let (q, _) = state(case);
            let h = arm().mass_matrix(&q);
            assert!(max_abs(&(h - h.transpose())) == 0.0, "H not symmetric at {q:?}");
            assert!(h.cholesky().is_some(), "H not positive definite at {q:?}");
        }
    }

    #[test]
    fn mass_matrix_derivative_minus_twice_coriolis_is_skew() {
        let step = 1e-6;
        for case in &STATES {
            let (q, dq) = state(case);
            let arm = arm();
            // H' along the motion, by central differences: (H(q + h dq) - H(q - h dq)) / 2h.
            let h_dot = (arm.mass_matrix(&(q + dq * step)) - arm.mass_matrix(&(q - dq * step))) / (2.0 * step);
            let n = h_dot - arm.coriolis_matrix(&q, &dq) * 2.0;
            assert!(max_abs(&(n + n.transpose())) < 1e-7, "H' - 2C not skew at {q:?}: {n}");
        }
    }

    #[test]
    fn gravity_is_the_gradient_of_potential_energy() {
        let step = 1e-6;
        for case in &STATES {
            let (q, _) = state(case);
            let arm = arm();
            let g = arm.gravity_vector(&q);
            for joint_idx in 0..3 {
                let dq = Vector3::ith(joint_idx, step);
                let slope = (arm.potential_energy(&(q + dq)) - arm.potential_energy(&(q - dq))) / (2.0 * step);
                assert!((slope - g[joint_idx]).abs() < 1e-6, "dV/dq{joint_idx} = {slope}, g = {}", g[joint_idx]);
            }
        }
    }

    #[test]
    fn scaled_model_scales_every_term() {
        let arm = arm();
        let nominal = arm.scaled(0.8);
        assert_eq!(nominal.params(), arm.params());
        assert!((nominal.scaled(0.5).scale() - 0.4).abs() < 1e-15);
        for case in &STATES {
            let (q, dq) = state(case);
            assert!(max_abs(&(nominal.mass_matrix(&q) - arm.mass_matrix(&q) * 0.8)) < 1e-12);
            assert!(max_abs(&(nominal.coriolis_matrix(&q, &dq) - arm.coriolis_matrix(&q, &dq) * 0.8)) < 1e-12);
            assert!((nominal.gravity_vector(&q) - arm.gravity_vector(&q) * 0.8).amax() < 1e-12);
            assert!((nominal.kinetic_energy(&q, &dq) - 0.8 * arm.kinetic_energy(&q, &dq)).abs() < 1e-12);
        }
    }

    #[test]
    fn free_arm_conserves_energy() {
        let arm = arm();
        let zero = Vector3::zeros();
        // State derivative of the free arm (tau = 0, no friction): (q', q'') with q'' = H^-1 (-C q' - g).
        let derivative = |q: &Vector3<f64>, dq: &Vector3<f64>| -> (Vector3<f64>, Vector3<f64>) {
            match forward_dynamics(&arm, q, dq, &zero) {
                Ok(ddq) => (*dq, ddq),
                Err(e) => panic!("forward dynamics failed at {q:?}: {e}"),
            }
        };
        let energy = |q: &Vector3<f64>, dq: &Vector3<f64>| arm.kinetic_energy(q, dq) + arm.potential_energy(q);
        for (q0, dq0) in [([0.3, 0.4, -0.9], [1.0, -0.5, 0.8]), ([-1.0, 2.0, 0.5], [0.5, 1.5, -2.0])] {
            let (mut q, mut dq) = (Vector3::from(q0), Vector3::from(dq0));
            let e0 = energy(&q, &dq);
            let kinetic0 = arm.kinetic_energy(&q, &dq);
            let dt = 1e-4;
            let mut max_drift = 0.0_f64;
            for _ in 0..20_000 {
                let (k1q, k1v) = derivative(&q, &dq);
                let (k2q, k2v) = derivative(&(q + k1q * (dt / 2.0)), &(dq + k1v * (dt / 2.0)));
                let (k3q, k3v) = derivative(&(q + k2q * (dt / 2.0)), &(dq + k2v * (dt / 2.0)));
                let (k4q, k4v) = derivative(&(q + k3q * dt), &(dq + k3v * dt));
                q += (k1q + k2q * 2.0 + k3q * 2.0 + k4q) * (dt / 6.0);
                dq += (k1v + k2v * 2.0 + k3v * 2.0 + k4v) * (dt / 6.0);
                max_drift = max_drift.max((energy(&q, &dq) - e0).abs());
            }
            // Relative to the initial kinetic energy: the total energy depends on the height datum, T0 does not.
            let relative = max_drift / kinetic0;
            assert!(relative < 1e-6, "energy drift {relative} of T0 from q0 = {q0:?}");
        }
    }
}
