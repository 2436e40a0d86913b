//! What the bridge publishes: the key expressions and the joint states derived from a status.
//!
//! Keys are `robot_stack/<host>/<run_tag>/status` (the status document as the supervisor wrote it) and
//! `robot_stack/<host>/<run_tag>/joint_states` ([`JointStates`] as JSON).

use serde::{Deserialize, Serialize};
use stack_telemetry::live::LiveStatus;

/// The first chunk of every key the bridge publishes.
pub const KEY_ROOT: &str = "robot_stack";

/// Every stack's status.
pub const ALL_STATUS: &str = "robot_stack/**/status";

/// Every stack's joint states.
pub const ALL_JOINT_STATES: &str = "robot_stack/**/joint_states";

/// `text` as one chunk of a key expression: characters other than `[A-Za-z0-9._-]` (which include Zenoh's
/// `/ * $ ? #`) become `_`; empty text becomes `unknown`.
pub fn key_chunk(text: &str) -> String {
    if text.is_empty() {
        return "unknown".into();
    }
    text.chars().map(|c| if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') { c } else { '_' }).collect()
}

/// `robot_stack/<host>/<run_tag>`: the prefix of one stack's keys.
pub fn stack_prefix(host: &str, run_tag: &str) -> String {
    format!("{KEY_ROOT}/{}/{}", key_chunk(host), key_chunk(run_tag))
}

/// The joints at the newest recorded cycle, in the shape of a ROS `sensor_msgs/JointState`: `effort` is the
/// applied torque (N m; N for a prismatic joint), `t` the plant time (s) of cycle `seq`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointStates {
    pub names: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
    pub seq: u64,
    pub t: f64,
    /// Wall-clock time of the status it came from (ms since the Unix epoch).
    pub stamp_unix_ms: u64,
}

impl JointStates {
    /// The joint states a status carries; a joint the status names none for is `joint<i>` (from 1).
    pub fn of(status: &LiveStatus) -> Self {
        let names = (0..status.joints.len())
            .map(|i| status.joint_names.get(i).cloned().unwrap_or_else(|| format!("joint{}", i + 1)))
            .collect();
        Self {
            names,
            position: status.joints.iter().map(|j| j.position).collect(),
            velocity: status.joints.iter().map(|j| j.velocity).collect(),
            effort: status.joints.iter().map(|j| j.torque).collect(),
            seq: status.seq,
            t: status.elapsed_s,
            stamp_unix_ms: status.updated_unix_ms,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use stack_telemetry::live::JointStatus;

    #[test]
    fn key_chunks_hold_no_wildcard_or_separator() {
        let cases = [
            ("robot-7.lab", "robot-7.lab"),
            ("a/b", "a_b"),
            ("**", "__"),
            ("$*?#", "____"),
            ("host name", "host_name"),
            ("", "unknown"),
        ];
        for (text, chunk) in cases {
            assert_eq!(key_chunk(text), chunk, "{text:?}");
        }
        assert_eq!(stack_prefix("h", "ax-1-0-f"), "robot_stack/h/ax-1-0-f");
    }

    #[test]
    fn joint_states_follow_the_status() {
        let joint = |q: f64| JointStatus { position: q, velocity: 2.0 * q, torque: -q, ..Default::default() };
        let status = LiveStatus {
            joint_names: vec!["shoulder".into(), "elbow".into()],
            joints: vec![joint(0.1), joint(0.2), joint(0.3)],
            seq: 4321,
            elapsed_s: 4.321,
            updated_unix_ms: 99,
            ..Default::default()
        };
        let states = JointStates::of(&status);
        assert_eq!(states.names, ["shoulder", "elbow", "joint3"]);
        assert_eq!(states.position, [0.1, 0.2, 0.3]);
        assert_eq!(states.velocity, [0.2, 0.4, 0.6]);
        assert_eq!(states.effort, [-0.1, -0.2, -0.3]);
        assert_eq!((states.seq, states.t, states.stamp_unix_ms), (4321, 4.321, 99));
    }
}
