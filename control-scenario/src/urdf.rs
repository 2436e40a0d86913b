//! Arms from URDF: an [`ArmDescription`] parsed at start-up, the [`SerialChain`] it builds, and the shipped arms.
//!
//! The chain is the path from a base link to a tip link in the URDF's link tree. Its revolute, continuous and
//! prismatic joints are the chain's joints (a mimic tag is ignored: every chain joint is independent); a floating,
//! planar or spherical joint on the path is an error. Fixed joints on the path are folded in: their origin into the
//! next joint's origin, their child link's inertial into the moving link before them. Everything else below the base
//! (the links beyond the tip and every branch off the path) is rigid payload of the chain link it hangs from, with
//! its joints locked at zero, as Pinocchio's `buildReducedModel` does: a Panda's hand and fingers become mass on its
//! last link. Inertials before the first moving joint, and everything not below the base, belong to the fixed base
//! and are dropped. The tip frame is kept as a fixed offset from the last moving link, so forward kinematics gives
//! the tip link's pose. Gravity is the standard (0, 0, -9.81) m/s^2 of a base frame whose z points up.
//! Loading happens at start-up, so it may allocate; the resulting chain does not.

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Translation3, Unit, UnitQuaternion, Vector3};

use control_core::model::{ChainJoint, JointKind, LinkInertial, SerialChain};

/// The paper's 3-DOF arm (Table 2) in URDF: links base_link, link1..link3, tool; joints joint1..joint3, tool_joint.
pub const ARM3_URDF: &str = include_str!("../assets/arm3.urdf");
/// The Universal Robots UR5 of example-robot-data (see `assets/README.md`).
pub const UR5_URDF: &str = include_str!("../assets/ur5.urdf");
/// The Franka Emika Panda of example-robot-data, with its hand and fingers (see `assets/README.md`).
pub const PANDA_URDF: &str = include_str!("../assets/panda.urdf");

/// An arm shipped with the crate: its URDF and the default ends of its chain.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShippedArm {
    /// The name it is selected by (`arm3`, `ur5`, `panda`).
    pub name: &'static str,
    /// The URDF text.
    pub urdf: &'static str,
    /// The default base link.
    pub base_link: &'static str,
    /// The default tip link.
    pub tip_link: &'static str,
    /// The number of joints between them.
    pub dof: usize,
}

impl ShippedArm {
    /// The arm's description between its default base and tip links.
    pub fn description(&self) -> Result<ArmDescription, UrdfLoadError> {
        ArmDescription::from_urdf_str(self.urdf, Some(self.base_link), Some(self.tip_link))
    }
}

/// The shipped arms. The Panda's chain ends at the flange (`panda_link8`), so its hand and fingers are payload.
pub const SHIPPED_ARMS: [ShippedArm; 3] = [
    ShippedArm { name: "arm3", urdf: ARM3_URDF, base_link: "base_link", tip_link: "tool", dof: 3 },
    ShippedArm { name: "ur5", urdf: UR5_URDF, base_link: "base_link", tip_link: "tool0", dof: 6 },
    ShippedArm { name: "panda", urdf: PANDA_URDF, base_link: "panda_link0", tip_link: "panda_link8", dof: 7 },
];

/// The shipped arm called `name` (`arm3`, `ur5` or `panda`).
pub fn shipped_arm(name: &str) -> Option<&'static ShippedArm> {
    SHIPPED_ARMS.iter().find(|arm| arm.name == name)
}

/// The URDF text of the shipped arm called `name` (`arm3`, `ur5` or `panda`).
pub fn shipped_urdf(name: &str) -> Option<&'static str> {
    shipped_arm(name).map(|arm| arm.urdf)
}

/// Which end of the chain a link name was given for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChainEnd {
    /// The base link.
    Base,
    /// The tip link.
    Tip,
}

impl std::fmt::Display for ChainEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Base => "base",
            Self::Tip => "tip",
        })
    }
}

/// Error of loading an arm from URDF ([`ArmDescription::from_urdf_str`], [`ArmDescription::chain`], ...).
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
    /// The chain has a different number of joints than the model's N.
    #[error("the URDF chain has {found} joints, the model expects {expected}")]
    JointCountMismatch { expected: usize, found: usize },
    /// Two links have the same name.
    #[error("link `{link}` is declared twice")]
    DuplicateLink { link: String },
    /// A joint names a parent or child link that is not declared.
    #[error("joint `{joint}` refers to the undeclared link `{link}`")]
    UndeclaredLink { joint: String, link: String },
    /// A link is the child of several joints, which closes a kinematic loop.
    #[error("link `{link}` is the child of several joints ({}): a kinematic loop, which a serial chain cannot have", quoted(.joints))]
    KinematicLoop { link: String, joints: Vec<String> },
    /// Some links form a closed loop with no root.
    #[error("joint `{joint}` is on a kinematic loop of links that no root link reaches")]
    DetachedLoop { joint: String },
    /// No base was given and the URDF has several root links.
    #[error("the URDF has several root links ({}); give the base link (--base / arm.base)", quoted(.roots))]
    SeveralRoots { roots: Vec<String> },
    /// A base or tip link name that the URDF does not declare.
    #[error("unknown {end} link `{link}`; the links are: {}", quoted(.available))]
    UnknownLink { end: ChainEnd, link: String, available: Vec<String> },
    /// The tip link is not below the base link in the link tree.
    #[error("no chain from base link `{base}` to tip link `{tip}`: `{tip}` is not below `{base}` in the link tree")]
    NoChain { base: String, tip: String },
    /// No tip was given and the tree below the base ends in several leaves.
    #[error("the links below `{base}` end in several leaves ({}); give the tip link (--tip / arm.tip)", quoted(.leaves))]
    AmbiguousTip { base: String, leaves: Vec<String> },
    /// A floating, planar or spherical joint on the chain.
    #[error("joint `{joint}` on the chain is {joint_type}; only revolute, continuous, prismatic and fixed joints can be on the chain")]
    UnsupportedJoint { joint: String, joint_type: String },
    /// A chain joint moves nothing with mass or inertia, so the mass matrix would be singular.
    #[error("joint `{joint}` moves no mass: link `{link}`, with everything fixed to it and beyond it, has no inertial, so the mass matrix would be singular")]
    MissingInertia { joint: String, link: String },
    /// A joint's axis has zero length or is not finite.
    #[error("joint `{joint}` has a zero or non-finite axis")]
    InvalidJointAxis { joint: String },
    /// A joint origin is not finite.
    #[error("joint `{joint}` has a non-finite origin")]
    InvalidJointOrigin { joint: String },
    /// A chain joint's limits are not finite, lower exceeds upper, or the velocity or effort limit is negative.
    #[error("joint `{joint}` has invalid limits (lower {lower}, upper {upper}, velocity {velocity}, effort {effort})")]
    InvalidJointLimit { joint: String, lower: f64, upper: f64, velocity: f64, effort: f64 },
    /// A link's mass is negative or its inertial is not finite.
    #[error("link `{link}` has a negative mass or a non-finite inertial")]
    InvalidInertial { link: String },
}

/// `a`, `b`, `c` for an error message.
fn quoted(names: &[String]) -> String {
    names.iter().map(|n| format!("`{n}`")).collect::<Vec<_>>().join(", ")
}

/// The limits of one chain joint, as the URDF gives them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    /// Lowest position (rad or m); -inf for a continuous joint.
    pub position_lower: f64,
    /// Highest position (rad or m); +inf for a continuous joint.
    pub position_upper: f64,
    /// Largest speed (rad/s or m/s).
    pub velocity: f64,
    /// Largest torque or force (N m or N).
    pub effort: f64,
}

/// A serial arm read from URDF at start-up: the chain from a base link to a tip link, with its names and limits.
///
/// Vec-based, so any number of joints; [`ArmDescription::chain`] turns it into the fixed-size [`SerialChain`].
#[derive(Debug, Clone, PartialEq)]
pub struct ArmDescription {
    joint_names: Vec<String>,
    link_names: Vec<String>,
    limits: Vec<JointLimits>,
    joints: Vec<ChainJoint>,
    inertials: Vec<LinkInertial>,
    tip_offset: Isometry3<f64>,
    base_link: String,
    tip_link: String,
}

impl ArmDescription {
    /// Reads the chain from `base` (default: the root link) to `tip` (default: the one leaf below the base, if the
    /// links below it form a single path) out of URDF text. See the module documentation for what is folded in.
    pub fn from_urdf_str(text: &str, base: Option<&str>, tip: Option<&str>) -> Result<Self, UrdfLoadError> {
        let robot = urdf_rs::read_from_string(text).map_err(|e| UrdfLoadError::Parse { reason: e.to_string() })?;
        Self::from_urdf_robot(&robot, base, tip)
    }

    /// Reads a URDF file and the chain from `base` to `tip` in it (see [`ArmDescription::from_urdf_str`]).
    pub fn from_urdf_file(
        path: impl AsRef<Path>,
        base: Option<&str>,
        tip: Option<&str>,
    ) -> Result<Self, UrdfLoadError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path)
            .map_err(|e| UrdfLoadError::FileRead { path: path.display().to_string(), reason: e.to_string() })?;
        Self::from_urdf_str(&text, base, tip)
    }

    /// The number of joints on the chain.
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// The chain joints' names, base to tip.
    pub fn joint_names(&self) -> &[String] {
        &self.joint_names
    }

    /// The name of each chain joint's child link, base to tip.
    pub fn link_names(&self) -> &[String] {
        &self.link_names
    }

    /// Each chain joint's limits, base to tip.
    pub fn limits(&self) -> &[JointLimits] {
        &self.limits
    }

    /// The chain joints (origins composed across fixed joints), base to tip.
    pub fn joints(&self) -> &[ChainJoint] {
        &self.joints
    }

    /// Each moving body's mass properties in its link frame: the link plus everything merged onto it.
    pub fn inertials(&self) -> &[LinkInertial] {
        &self.inertials
    }

    /// Pose of the tip link in the last moving link's frame (in the base frame if the chain has no joints).
    pub fn tip_offset(&self) -> &Isometry3<f64> {
        &self.tip_offset
    }

    /// The base link's name.
    pub fn base_link(&self) -> &str {
        &self.base_link
    }

    /// The tip link's name.
    pub fn tip_link(&self) -> &str {
        &self.tip_link
    }

    /// The fixed-size chain, with standard gravity; [`UrdfLoadError::JointCountMismatch`] unless `dof() == N`.
    pub fn chain<const N: usize>(&self) -> Result<SerialChain<N>, UrdfLoadError> {
        if self.dof() != N {
            return Err(UrdfLoadError::JointCountMismatch { expected: N, found: self.dof() });
        }
        let joints = std::array::from_fn(|idx| self.joints[idx]);
        let links = std::array::from_fn(|idx| self.inertials[idx]);
        Ok(SerialChain::new(joints, links, SerialChain::<N>::standard_gravity()).with_tip_offset(self.tip_offset))
    }

    /// Builds the description from a parsed URDF robot.
    fn from_urdf_robot(robot: &urdf_rs::Robot, base: Option<&str>, tip: Option<&str>) -> Result<Self, UrdfLoadError> {
        let tree = LinkTree::new(robot)?;
        let base_idx = match base {
            Some(name) => tree.find(robot, ChainEnd::Base, name)?,
            None => match tree.roots.as_slice() {
                [root] => *root,
                [] => return Err(tree.detached_loop(robot)),
                roots => {
                    return Err(UrdfLoadError::SeveralRoots {
                        roots: roots.iter().map(|&l| robot.links[l].name.clone()).collect(),
                    })
                }
            },
        };
        let below_base = tree.subtree(base_idx);
        let tip_idx = match tip {
            Some(name) => tree.find(robot, ChainEnd::Tip, name)?,
            None => {
                let leaves: Vec<usize> = below_base.iter().copied().filter(|&l| tree.children[l].is_empty()).collect();
                match leaves.as_slice() {
                    [leaf] => *leaf,
                    _ => {
                        return Err(UrdfLoadError::AmbiguousTip {
                            base: robot.links[base_idx].name.clone(),
                            leaves: leaves.iter().map(|&l| robot.links[l].name.clone()).collect(),
                        })
                    }
                }
            }
        };
        // The path, walked up from the tip to the base.
        let mut path = Vec::new();
        let mut link = tip_idx;
        while link != base_idx {
            match tree.parent[link] {
                Some(joint_idx) => {
                    path.push(joint_idx);
                    link = tree.joint_links[joint_idx].0;
                }
                None => {
                    return Err(UrdfLoadError::NoChain {
                        base: robot.links[base_idx].name.clone(),
                        tip: robot.links[tip_idx].name.clone(),
                    })
                }
            }
        }
        path.reverse();

        // Each path joint's body index (None for a fixed joint); a chain joint's kind and axis.
        let mut on_path: Vec<Option<Option<usize>>> = vec![None; robot.joints.len()];
        let mut arm = Self {
            joint_names: Vec::new(),
            link_names: Vec::new(),
            limits: Vec::new(),
            joints: Vec::new(),
            inertials: Vec::new(),
            tip_offset: Isometry3::identity(),
            base_link: robot.links[base_idx].name.clone(),
            tip_link: robot.links[tip_idx].name.clone(),
        };
        let mut axes = Vec::new();
        for &joint_idx in &path {
            let joint = &robot.joints[joint_idx];
            let kind = match joint.joint_type {
                urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => JointKind::Revolute,
                urdf_rs::JointType::Prismatic => JointKind::Prismatic,
                urdf_rs::JointType::Fixed => {
                    on_path[joint_idx] = Some(None);
                    continue;
                }
                ref other => {
                    return Err(UrdfLoadError::UnsupportedJoint {
                        joint: joint.name.clone(),
                        joint_type: format!("{other:?}").to_lowercase(),
                    })
                }
            };
            let axis = Unit::try_new(Vector3::from(joint.axis.xyz.0), 1e-12)
                .filter(|a| a.iter().all(|v| v.is_finite()))
                .ok_or_else(|| UrdfLoadError::InvalidJointAxis { joint: joint.name.clone() })?;
            on_path[joint_idx] = Some(Some(arm.joint_names.len()));
            arm.limits.push(joint_limits(joint)?);
            arm.joint_names.push(joint.name.clone());
            arm.link_names.push(joint.child.link.clone());
            axes.push((axis, kind));
        }
        let dof = arm.joint_names.len();

        // Every link below the base: the body it belongs to (None: the fixed base) and its pose in that body's frame.
        let mut placement: Vec<Option<(Option<usize>, Isometry3<f64>)>> = vec![None; robot.links.len()];
        placement[base_idx] = Some((None, Isometry3::identity()));
        let mut chain_joints: Vec<Option<ChainJoint>> = vec![None; dof];
        for &parent_idx in &below_base {
            let Some((body, pose)) = placement[parent_idx] else { continue };
            for &joint_idx in &tree.children[parent_idx] {
                let joint = &robot.joints[joint_idx];
                let origin = pose_to_isometry(&joint.origin)
                    .ok_or_else(|| UrdfLoadError::InvalidJointOrigin { joint: joint.name.clone() })?;
                let child_idx = tree.joint_links[joint_idx].1;
                placement[child_idx] = Some(match on_path[joint_idx] {
                    Some(Some(chain_idx)) => {
                        let (axis, kind) = axes[chain_idx];
                        chain_joints[chain_idx] = Some(ChainJoint { origin: pose * origin, axis, kind });
                        (Some(chain_idx), Isometry3::identity())
                    }
                    // A fixed joint on the path, or any joint off it locked at zero.
                    _ => (body, pose * origin),
                });
            }
        }
        arm.joints = chain_joints.into_iter().flatten().collect();
        debug_assert_eq!(arm.joints.len(), dof, "every path link is below the base");
        arm.inertials = vec![LinkInertial::zero(); dof];
        for &link_idx in &below_base {
            if let Some((Some(body), pose)) = placement[link_idx] {
                let inertial = link_inertial(&robot.links[link_idx])?.transformed(&pose);
                arm.inertials[body] = arm.inertials[body].combined(&inertial);
            }
        }
        if let Some((_, pose)) = placement[tip_idx] {
            arm.tip_offset = pose;
        }
        // The innermost joint from which on nothing has mass or inertia.
        let moving = arm.inertials.iter().rposition(|body| !body.is_empty()).map_or(0, |last| last + 1);
        if moving < dof {
            return Err(UrdfLoadError::MissingInertia {
                joint: arm.joint_names[moving].clone(),
                link: arm.link_names[moving].clone(),
            });
        }
        Ok(arm)
    }
}

/// The URDF's links and joints as a tree of indices.
struct LinkTree<'a> {
    /// Link index by name.
    index: HashMap<&'a str, usize>,
    /// Each link's parent joint.
    parent: Vec<Option<usize>>,
    /// Each link's child joints, in document order.
    children: Vec<Vec<usize>>,
    /// Each joint's parent and child link.
    joint_links: Vec<(usize, usize)>,
    /// Links that are nobody's child, in document order.
    roots: Vec<usize>,
}

impl<'a> LinkTree<'a> {
    fn new(robot: &'a urdf_rs::Robot) -> Result<Self, UrdfLoadError> {
        let mut index = HashMap::with_capacity(robot.links.len());
        for (link_idx, link) in robot.links.iter().enumerate() {
            if index.insert(link.name.as_str(), link_idx).is_some() {
                return Err(UrdfLoadError::DuplicateLink { link: link.name.clone() });
            }
        }
        let mut parent = vec![None; robot.links.len()];
        let mut children = vec![Vec::new(); robot.links.len()];
        let mut joint_links = Vec::with_capacity(robot.joints.len());
        for (joint_idx, joint) in robot.joints.iter().enumerate() {
            let lookup = |name: &String| {
                index
                    .get(name.as_str())
                    .copied()
                    .ok_or_else(|| UrdfLoadError::UndeclaredLink { joint: joint.name.clone(), link: name.clone() })
            };
            let parent_idx = lookup(&joint.parent.link)?;
            let child_idx = lookup(&joint.child.link)?;
            if parent[child_idx].is_some() {
                let joints = robot.joints.iter().filter(|j| j.child.link == joint.child.link).map(|j| j.name.clone());
                return Err(UrdfLoadError::KinematicLoop { link: joint.child.link.clone(), joints: joints.collect() });
            }
            parent[child_idx] = Some(joint_idx);
            children[parent_idx].push(joint_idx);
            joint_links.push((parent_idx, child_idx));
        }
        let roots = (0..robot.links.len()).filter(|&l| parent[l].is_none()).collect();
        let tree = Self { index, parent, children, joint_links, roots };
        // With at most one parent per link, a link that no root reaches is on a cycle.
        let mut reached = vec![false; robot.links.len()];
        for &root in &tree.roots {
            for link in tree.subtree(root) {
                reached[link] = true;
            }
        }
        if reached.iter().any(|r| !r) {
            return Err(tree.detached_loop_among(robot, &reached));
        }
        Ok(tree)
    }

    /// The index of the base or tip link called `name`.
    fn find(&self, robot: &urdf_rs::Robot, end: ChainEnd, name: &str) -> Result<usize, UrdfLoadError> {
        self.index.get(name).copied().ok_or_else(|| UrdfLoadError::UnknownLink {
            end,
            link: name.to_owned(),
            available: robot.links.iter().map(|l| l.name.clone()).collect(),
        })
    }

    /// `link` and every link below it, parents before children.
    fn subtree(&self, link: usize) -> Vec<usize> {
        let mut order = vec![link];
        let mut next = 0;
        while let Some(&current) = order.get(next) {
            next += 1;
            order.extend(self.children[current].iter().map(|&j| self.joint_links[j].1));
        }
        order
    }

    /// The error for a URDF whose every link has a parent.
    fn detached_loop(&self, robot: &urdf_rs::Robot) -> UrdfLoadError {
        self.detached_loop_among(robot, &vec![false; robot.links.len()])
    }

    /// The error naming the first joint whose parent link is not `reached`.
    fn detached_loop_among(&self, robot: &urdf_rs::Robot, reached: &[bool]) -> UrdfLoadError {
        let joint = robot.joints.iter().find(|j| self.index.get(j.parent.link.as_str()).is_some_and(|&l| !reached[l]));
        match joint {
            Some(joint) => UrdfLoadError::DetachedLoop { joint: joint.name.clone() },
            None => UrdfLoadError::Parse { reason: "the robot declares no links".to_owned() },
        }
    }
}

/// Builds the chain from the root link to the single leaf of URDF text (see [`ArmDescription::from_urdf_str`]).
pub fn chain_from_urdf_str<const N: usize>(text: &str) -> Result<SerialChain<N>, UrdfLoadError> {
    ArmDescription::from_urdf_str(text, None, None)?.chain()
}

/// Reads and builds the chain from a URDF file (see [`chain_from_urdf_str`]).
pub fn chain_from_urdf_file<const N: usize>(path: impl AsRef<Path>) -> Result<SerialChain<N>, UrdfLoadError> {
    ArmDescription::from_urdf_file(path, None, None)?.chain()
}

/// A chain joint's limits: continuous joints are unbounded in position.
fn joint_limits(joint: &urdf_rs::Joint) -> Result<JointLimits, UrdfLoadError> {
    let limit = &joint.limit;
    let (position_lower, position_upper) = match joint.joint_type {
        urdf_rs::JointType::Continuous => (f64::NEG_INFINITY, f64::INFINITY),
        _ => (limit.lower, limit.upper),
    };
    let limits = JointLimits { position_lower, position_upper, velocity: limit.velocity, effort: limit.effort };
    let bounded = joint.joint_type == urdf_rs::JointType::Continuous
        || (position_lower.is_finite() && position_upper.is_finite() && position_lower <= position_upper);
    let rates = [limits.velocity, limits.effort].iter().all(|v| v.is_finite() && *v >= 0.0);
    if bounded && rates {
        Ok(limits)
    } else {
        Err(UrdfLoadError::InvalidJointLimit {
            joint: joint.name.clone(),
            lower: position_lower,
            upper: position_upper,
            velocity: limits.velocity,
            effort: limits.effort,
        })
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
    use control_core::model::{ArmParams, Dynamics};

    fn arm_chain() -> SerialChain<3> {
        match chain_from_urdf_str::<3>(ARM3_URDF) {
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
        assert_eq!(chain_from_urdf_file::<3>(&path), Ok(arm_chain()));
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
        let split = match chain_from_urdf_str::<3>(&text) {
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

    #[test]
    fn bad_xml_is_a_parse_error() {
        for text in ["", "<robot name=\"r\"><link name=\"a\"></robot>", "not xml at all", "<robot><joint/></robot>"] {
            let result = chain_from_urdf_str::<3>(text);
            assert!(matches!(result, Err(UrdfLoadError::Parse { .. })), "{text:?} gave {result:?}");
        }
    }

    #[test]
    fn wrong_joint_count_is_reported() {
        assert_eq!(
            chain_from_urdf_str::<2>(ARM3_URDF).err(),
            Some(UrdfLoadError::JointCountMismatch { expected: 2, found: 3 })
        );
        assert_eq!(
            chain_from_urdf_str::<4>(ARM3_URDF).err(),
            Some(UrdfLoadError::JointCountMismatch { expected: 4, found: 3 })
        );
    }

    #[test]
    fn missing_file_is_a_read_error() {
        let result = chain_from_urdf_file::<3>("/nonexistent/arm3.urdf");
        assert!(
            matches!(&result, Err(UrdfLoadError::FileRead { path, .. }) if path == "/nonexistent/arm3.urdf"),
            "{result:?}"
        );
    }
}
