//! Loading a [`SerialChain`] from URDF, and the paper's arm as a URDF asset.
//!
//! The loader walks from the root link through the joints: revolute (and continuous) joints become chain joints,
//! fixed joints are folded in (their origin into the next joint's origin, their child link's inertial into the
//! moving link before them; inertials before the first revolute joint belong to the fixed base and are dropped).
//! Gravity is the standard (0, 0, -9.81) m/s^2 of a base frame whose z points up.
//! Loading happens at start-up, so it may allocate; the resulting chain does not.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Translation3, Unit, UnitQuaternion, Vector3};

use super::chain::{LinkInertial, RevoluteJoint, SerialChain};

/// The paper's 3-DOF arm (Table 2) in URDF: links base_link, link1..link3, tool; joints joint1..joint3, tool_joint.
pub const ARM3_URDF: &str = include_str!("../../assets/arm3.urdf");

/// Error of [`SerialChain::from_urdf_str`] and [`SerialChain::from_urdf_file`].
///
/// Not `Copy`: the variants carry the names of the offending links and joints, which only exist as strings.
/// Loading is a start-up step, never part of a control cycle.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UrdfLoadError {
    /// The URDF file could not be read.
    #[error("cannot read URDF file `{path}`: {reason}")]
    FileRead { path: String, reason: String },
    /// The text is not valid URDF XML.
    #[error("cannot parse URDF: {reason}")]
    Parse { reason: String },
    /// The chain has a different number of revolute joints than the model's N.
    #[error("the URDF chain has {found} revolute joints, the model expects {expected}")]
    JointCountMismatch { expected: usize, found: usize },
    /// A joint is prismatic, floating, planar or spherical.
    #[error("joint `{joint}` is {joint_type}; only revolute, continuous and fixed joints are supported")]
    NonRevoluteJoint { joint: String, joint_type: String },
    /// The links and joints do not form one unbranched chain.
    #[error("the URDF is not a serial chain: {defect}")]
    NotSerialChain { defect: ChainDefect },
    /// A revolute joint's axis has zero length or is not finite.
    #[error("joint `{joint}` has a zero or non-finite axis")]
    InvalidJointAxis { joint: String },
    /// A joint origin is not finite.
    #[error("joint `{joint}` has a non-finite origin")]
    InvalidJointOrigin { joint: String },
    /// A link's mass is negative or its inertial is not finite.
    #[error("link `{link}` has a negative mass or a non-finite inertial")]
    InvalidInertial { link: String },
}

/// Why a URDF's links and joints are not one serial chain.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ChainDefect {
    /// A joint names a parent or child link that is not declared.
    #[error("joint `{joint}` refers to the undeclared link `{link}`")]
    UnknownLink { joint: String, link: String },
    /// A link is the child of more than one joint.
    #[error("link `{link}` is the child of several joints")]
    SeveralParents { link: String },
    /// Every link is the child of some joint, so there is no root.
    #[error("there is no root link")]
    NoRootLink,
    /// More than one link is nobody's child.
    #[error("links `{first}` and `{second}` are both roots")]
    SeveralRootLinks { first: String, second: String },
    /// A link is the parent of more than one joint.
    #[error("link `{link}` branches into several joints")]
    BranchingLink { link: String },
    /// Some joints are not reachable from the root.
    #[error("joint `{joint}` is not connected to the root link")]
    DisconnectedJoint { joint: String },
}

impl<const N: usize> SerialChain<N> {
    /// Builds the chain from URDF text (see the module documentation for how fixed joints are folded in).
    pub fn from_urdf_str(text: &str) -> Result<Self, UrdfLoadError> {
        let robot = urdf_rs::read_from_string(text).map_err(|e| UrdfLoadError::Parse { reason: e.to_string() })?;
        Self::from_urdf_robot(&robot)
    }

    /// Reads and builds the chain from a URDF file.
    pub fn from_urdf_file(path: impl AsRef<Path>) -> Result<Self, UrdfLoadError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path)
            .map_err(|e| UrdfLoadError::FileRead { path: path.display().to_string(), reason: e.to_string() })?;
        Self::from_urdf_str(&text)
    }

    /// Builds the chain from a parsed URDF robot.
    fn from_urdf_robot(robot: &urdf_rs::Robot) -> Result<Self, UrdfLoadError> {
        let links: HashMap<&str, &urdf_rs::Link> = robot.links.iter().map(|l| (l.name.as_str(), l)).collect();
        let not_serial = |defect| UrdfLoadError::NotSerialChain { defect };
        let mut children_of: HashMap<&str, Vec<&urdf_rs::Joint>> = HashMap::new();
        let mut has_parent: HashSet<&str> = HashSet::new();
        for joint in &robot.joints {
            for link in [&joint.parent.link, &joint.child.link] {
                if !links.contains_key(link.as_str()) {
                    return Err(not_serial(ChainDefect::UnknownLink { joint: joint.name.clone(), link: link.clone() }));
                }
            }
            if !has_parent.insert(joint.child.link.as_str()) {
                return Err(not_serial(ChainDefect::SeveralParents { link: joint.child.link.clone() }));
            }
            children_of.entry(joint.parent.link.as_str()).or_default().push(joint);
        }
        let mut roots = robot.links.iter().filter(|l| !has_parent.contains(l.name.as_str()));
        let root = roots.next().ok_or(not_serial(ChainDefect::NoRootLink))?;
        if let Some(second) = roots.next() {
            return Err(not_serial(ChainDefect::SeveralRootLinks {
                first: root.name.clone(),
                second: second.name.clone(),
            }));
        }

        let mut bodies: Vec<(RevoluteJoint, LinkInertial)> = Vec::with_capacity(N);
        // Pose of the current URDF link in the frame of the last moving link (or of the base).
        let mut offset = Isometry3::identity();
        let mut current = root.name.as_str();
        let mut walked: Vec<&urdf_rs::Joint> = Vec::with_capacity(robot.joints.len());
        loop {
            let joint = match children_of.get(current).map(Vec::as_slice) {
                None | Some([]) => break,
                Some([joint]) => *joint,
                Some(_) => return Err(not_serial(ChainDefect::BranchingLink { link: current.to_owned() })),
            };
            walked.push(joint);
            let origin = pose_to_isometry(&joint.origin)
                .ok_or_else(|| UrdfLoadError::InvalidJointOrigin { joint: joint.name.clone() })?;
            let child = links.get(joint.child.link.as_str()).ok_or_else(|| {
                not_serial(ChainDefect::UnknownLink { joint: joint.name.clone(), link: joint.child.link.clone() })
            })?;
            let inertial = link_inertial(child)?;
            match joint.joint_type {
                urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => {
                    let axis = Vector3::from(joint.axis.xyz.0);
                    let axis = Unit::try_new(axis, 1e-12)
                        .filter(|a| a.iter().all(|v| v.is_finite()))
                        .ok_or_else(|| UrdfLoadError::InvalidJointAxis { joint: joint.name.clone() })?;
                    bodies.push((RevoluteJoint { origin: offset * origin, axis }, inertial));
                    offset = Isometry3::identity();
                }
                urdf_rs::JointType::Fixed => {
                    offset *= origin;
                    if let Some((_, body)) = bodies.last_mut() {
                        *body = body.combined(&inertial.transformed(&offset));
                    }
                }
                ref other => {
                    return Err(UrdfLoadError::NonRevoluteJoint {
                        joint: joint.name.clone(),
                        joint_type: format!("{other:?}").to_lowercase(),
                    })
                }
            }
            current = joint.child.link.as_str();
        }
        // With one root and at most one parent per link, joints off the walk can only form a detached cycle.
        if let Some(stray) = robot.joints.iter().find(|j| !walked.iter().any(|w| std::ptr::eq(*w, *j))) {
            return Err(not_serial(ChainDefect::DisconnectedJoint { joint: stray.name.clone() }));
        }
        if bodies.len() != N {
            return Err(UrdfLoadError::JointCountMismatch { expected: N, found: bodies.len() });
        }
        let joints = std::array::from_fn(|idx| bodies[idx].0);
        let inertials = std::array::from_fn(|idx| bodies[idx].1);
        Ok(SerialChain::new(joints, inertials, SerialChain::<N>::standard_gravity()))
    }
}

/// A URDF pose (xyz, then fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)) as an isometry, if finite.
fn pose_to_isometry(pose: &urdf_rs::Pose) -> Option<Isometry3<f64>> {
    let [x, y, z] = pose.xyz.0;
    let [roll, pitch, yaw] = pose.rpy.0;
    if [x, y, z, roll, pitch, yaw].iter().all(|v| v.is_finite()) {
        Some(Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_euler_angles(roll, pitch, yaw)))
    } else {
        None
    }
}

/// A link's URDF inertial expressed in the link frame: the inertia tensor is rotated from the inertial frame.
fn link_inertial(link: &urdf_rs::Link) -> Result<LinkInertial, UrdfLoadError> {
    let invalid = || UrdfLoadError::InvalidInertial { link: link.name.clone() };
    let inertial = &link.inertial;
    let pose = pose_to_isometry(&inertial.origin).ok_or_else(invalid)?;
    let i = &inertial.inertia;
    let tensor = Matrix3::new(i.ixx, i.ixy, i.ixz, i.ixy, i.iyy, i.iyz, i.ixz, i.iyz, i.izz);
    let mass = inertial.mass.value;
    if !(mass.is_finite() && mass >= 0.0) || tensor.iter().any(|v| !v.is_finite()) {
        return Err(invalid());
    }
    let in_inertial_frame = LinkInertial { mass, center_of_mass: Vector3::zeros(), inertia: tensor };
    Ok(in_inertial_frame.transformed(&pose))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{ArmParams, Dynamics};

    fn arm_chain() -> SerialChain<3> {
        match SerialChain::<3>::from_urdf_str(ARM3_URDF) {
            Ok(chain) => chain,
            Err(e) => panic!("the shipped URDF must load: {e}"),
        }
    }

    #[test]
    fn shipped_urdf_matches_table_2_exactly() {
        let chain = arm_chain();
        let params = ArmParams::paper();
        for (link_idx, link) in chain.links().iter().enumerate() {
            assert_eq!(link.mass, params.masses[link_idx]);
            assert_eq!(link.center_of_mass, Vector3::from(params.centers_of_mass[link_idx]));
            assert_eq!(link.inertia, Matrix3::from_diagonal(&Vector3::from(params.inertias[link_idx])));
        }
        let [l1, l2, _] = params.link_lengths;
        let origins: Vec<Vector3<f64>> = chain.joints().iter().map(|j| j.origin.translation.vector).collect();
        assert_eq!(origins, [Vector3::zeros(), Vector3::new(0.0, 0.0, l1), Vector3::new(l2, 0.0, 0.0)]);
        for joint in chain.joints() {
            assert_eq!(joint.axis.into_inner(), Vector3::z());
        }
        // Joint 2's axis is z1 = Rx(+pi/2) z = -y0 at q1 = 0 (DH alpha = +pi/2).
        let z1 = chain.joints()[1].origin.rotation * Vector3::z();
        assert!((z1 - Vector3::new(0.0, -1.0, 0.0)).amax() < 1e-15);
        assert_eq!(chain.gravity(), &Vector3::new(0.0, 0.0, -9.81));
    }

    #[test]
    fn shipped_urdf_file_loads_like_the_embedded_text() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/arm3.urdf");
        assert_eq!(SerialChain::<3>::from_urdf_file(&path), Ok(arm_chain()));
    }

    #[test]
    fn fixed_joints_fold_into_the_chain() {
        // Link 2 split at 0.4 m by a fixed joint that also turns the frame by 0.3 rad; its inertial moves to the
        // second piece. The chain must be the same arm as the shipped one.
        let (s, c) = 0.3_f64.sin_cos();
        let (dx, dy) = ((0.3477 - 0.4) * c, -(0.3477 - 0.4) * s);
        let (jx, jy) = (0.3 * c, -0.3 * s);
        let text = ARM3_URDF
            .replace(
                r#"<link name="link2">
    <inertial>
      <origin xyz="0.3477 0 0" rpy="0 0 0"/>"#,
                &format!(
                    r#"<link name="link2"/>
  <joint name="split" type="fixed">
    <parent link="link2"/><child link="link2b"/><origin xyz="0.4 0 0" rpy="0 0 0.3"/>
  </joint>
  <link name="link2b">
    <inertial>
      <origin xyz="{dx:.17} {dy:.17} 0" rpy="0 0 -0.3"/>"#
                ),
            )
            .replace(
                r#"<parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.7 0 0" rpy="0 0 0"/>"#,
                &format!(
                    r#"<parent link="link2b"/>
    <child link="link3"/>
    <origin xyz="{jx:.17} {jy:.17} 0" rpy="0 0 -0.3"/>"#
                ),
            );
        assert!(text.contains("link2b") && text.contains("0 0 -0.3"), "the test edit did not apply");
        let split = match SerialChain::<3>::from_urdf_str(&text) {
            Ok(chain) => chain,
            Err(e) => panic!("split URDF must load: {e}"),
        };
        let chain = arm_chain();
        for q in [[0.0, 0.0, 0.0], [0.4, -1.0, 2.1], [-2.0, 0.7, -0.4]] {
            let q = Vector3::from(q);
            let dq = Vector3::new(0.9, -1.3, 2.0);
            assert!((split.mass_matrix(&q) - chain.mass_matrix(&q)).amax() < 1e-12);
            assert!((split.bias_vector(&q, &dq) - chain.bias_vector(&q, &dq)).amax() < 1e-12);
        }
    }

    /// Loads `text` as a 3-joint chain and checks the error.
    fn check_error(text: &str, expected: UrdfLoadError) {
        assert_eq!(SerialChain::<3>::from_urdf_str(text).err(), Some(expected));
    }

    #[test]
    fn load_errors_name_the_cause() {
        let joint = |name: &str, kind: &str, parent: &str, child: &str| {
            format!(
                r#"<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>
                <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>"#
            )
        };
        let robot = |body: String| format!(r#"<robot name="r">{body}</robot>"#);
        let links = |names: &[&str]| names.iter().map(|n| format!(r#"<link name="{n}"/>"#)).collect::<String>();

        let prismatic = robot(
            links(&["a", "b", "c", "d"])
                + &joint("j1", "revolute", "a", "b")
                + &joint("j2", "prismatic", "b", "c")
                + &joint("j3", "revolute", "c", "d"),
        );
        check_error(&prismatic, UrdfLoadError::NonRevoluteJoint { joint: "j2".into(), joint_type: "prismatic".into() });

        let branching = robot(
            links(&["a", "b", "c", "d"])
                + &joint("j1", "revolute", "a", "b")
                + &joint("j2", "revolute", "b", "c")
                + &joint("j3", "revolute", "b", "d"),
        );
        check_error(
            &branching,
            UrdfLoadError::NotSerialChain { defect: ChainDefect::BranchingLink { link: "b".into() } },
        );

        let two_roots = robot(
            links(&["a", "b", "c", "d"]) + &joint("j1", "revolute", "a", "b") + &joint("j2", "revolute", "c", "d"),
        );
        check_error(
            &two_roots,
            UrdfLoadError::NotSerialChain {
                defect: ChainDefect::SeveralRootLinks { first: "a".into(), second: "c".into() },
            },
        );

        let unknown = robot(links(&["a", "b"]) + &joint("j1", "revolute", "a", "ghost"));
        check_error(
            &unknown,
            UrdfLoadError::NotSerialChain {
                defect: ChainDefect::UnknownLink { joint: "j1".into(), link: "ghost".into() },
            },
        );

        let two_parents =
            robot(links(&["a", "b", "c"]) + &joint("j1", "revolute", "a", "c") + &joint("j2", "revolute", "b", "c"));
        check_error(
            &two_parents,
            UrdfLoadError::NotSerialChain { defect: ChainDefect::SeveralParents { link: "c".into() } },
        );

        let cycle_aside = robot(
            links(&["a", "b", "c", "d"])
                + &joint("j1", "revolute", "a", "b")
                + &joint("j2", "revolute", "c", "d")
                + &joint("j3", "revolute", "d", "c"),
        );
        check_error(
            &cycle_aside,
            UrdfLoadError::NotSerialChain { defect: ChainDefect::DisconnectedJoint { joint: "j2".into() } },
        );

        let zero_axis = ARM3_URDF.replacen(r#"<axis xyz="0 0 1"/>"#, r#"<axis xyz="0 0 0"/>"#, 1);
        check_error(&zero_axis, UrdfLoadError::InvalidJointAxis { joint: "joint1".into() });

        let negative_mass = ARM3_URDF.replace(r#"<mass value="15.612"/>"#, r#"<mass value="-1"/>"#);
        check_error(&negative_mass, UrdfLoadError::InvalidInertial { link: "link3".into() });
    }

    #[test]
    fn bad_xml_is_a_parse_error() {
        for text in ["", "<robot name=\"r\"><link name=\"a\"></robot>", "not xml at all", "<robot><joint/></robot>"] {
            let result = SerialChain::<3>::from_urdf_str(text);
            assert!(matches!(result, Err(UrdfLoadError::Parse { .. })), "{text:?} gave {result:?}");
        }
    }

    #[test]
    fn wrong_joint_count_is_reported() {
        assert_eq!(
            SerialChain::<2>::from_urdf_str(ARM3_URDF).err(),
            Some(UrdfLoadError::JointCountMismatch { expected: 2, found: 3 })
        );
        assert_eq!(
            SerialChain::<4>::from_urdf_str(ARM3_URDF).err(),
            Some(UrdfLoadError::JointCountMismatch { expected: 4, found: 3 })
        );
    }

    #[test]
    fn missing_file_is_a_read_error() {
        let result = SerialChain::<3>::from_urdf_file("/nonexistent/arm3.urdf");
        assert!(
            matches!(&result, Err(UrdfLoadError::FileRead { path, .. }) if path == "/nonexistent/arm3.urdf"),
            "{result:?}"
        );
    }
}
