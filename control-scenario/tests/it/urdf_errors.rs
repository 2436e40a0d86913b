//! The URDF loader on small hand-written robots: what it accepts, and errors that name the offending link or joint.

use control_core::model::JointKind;
use control_scenario::urdf::{ArmDescription, UrdfLoadError};

/// A link with a unit point mass at its origin and a small diagonal inertia.
fn massive(name: &str) -> String {
    format!(
        r#"<link name="{name}"><inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>"#
    )
}

/// A link without an inertial.
fn empty(name: &str) -> String {
    format!(r#"<link name="{name}"/>"#)
}

fn joint(name: &str, kind: &str, parent: &str, child: &str) -> String {
    format!(
        r#"<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>
        <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="5" velocity="2"/></joint>"#
    )
}

fn robot(parts: &[String]) -> String {
    format!(r#"<robot name="r">{}</robot>"#, parts.concat())
}

/// Each case: (what it is, URDF, base, tip, substrings the error message must contain).
#[test]
fn bad_urdfs_fail_naming_the_offending_item() {
    let a_b_c = |j2_kind: &str, c: String| {
        robot(&[empty("a"), massive("b"), c, joint("j1", "revolute", "a", "b"), joint("j2", j2_kind, "b", "c")])
    };
    let siblings = robot(&[
        empty("a"),
        massive("b"),
        massive("c"),
        joint("j1", "revolute", "a", "b"),
        joint("j2", "revolute", "a", "c"),
    ]);
    let cases: Vec<(&str, String, Option<&str>, Option<&str>, Vec<&str>)> = vec![
        ("no chain between the links", siblings.clone(), Some("b"), Some("c"), vec!["`b`", "`c`", "no chain"]),
        ("tip above the base", a_b_c("revolute", massive("c")), Some("c"), Some("a"), vec!["`c`", "`a`", "no chain"]),
        ("missing inertia", a_b_c("revolute", empty("c")), None, None, vec!["`j2`", "`c`", "singular"]),
        (
            "a loop",
            robot(&[
                empty("a"),
                massive("b"),
                massive("c"),
                joint("j1", "revolute", "a", "b"),
                joint("j2", "revolute", "b", "c"),
                joint("j3", "revolute", "a", "c"),
            ]),
            None,
            None,
            vec!["`c`", "`j2`", "`j3`", "loop"],
        ),
        (
            "a detached loop",
            robot(&[
                empty("a"),
                massive("b"),
                massive("c"),
                massive("d"),
                joint("j1", "revolute", "a", "b"),
                joint("j2", "revolute", "c", "d"),
                joint("j3", "revolute", "d", "c"),
            ]),
            None,
            None,
            vec!["`j2`", "loop"],
        ),
        (
            "unknown tip",
            a_b_c("revolute", massive("c")),
            None,
            Some("ghost"),
            vec!["tip", "`ghost`", "`a`", "`b`", "`c`"],
        ),
        ("unknown base", a_b_c("revolute", massive("c")), Some("gost"), None, vec!["base", "`gost`", "`a`"]),
        ("ambiguous tip", siblings, None, None, vec!["`b`", "`c`", "--tip"]),
        (
            "several roots",
            robot(&[empty("a"), massive("b"), empty("x"), joint("j1", "revolute", "a", "b")]),
            None,
            None,
            vec!["`a`", "`x`", "--base"],
        ),
        ("floating on the chain", a_b_c("floating", massive("c")), None, None, vec!["`j2`", "floating"]),
        ("planar on the chain", a_b_c("planar", massive("c")), None, None, vec!["`j2`", "planar"]),
        (
            "undeclared link",
            robot(&[
                empty("a"),
                massive("b"),
                joint("j1", "revolute", "a", "b"),
                joint("j2", "revolute", "b", "nowhere"),
            ]),
            None,
            None,
            vec!["`j2`", "`nowhere`"],
        ),
        (
            "zero axis",
            a_b_c("revolute", massive("c")).replacen(r#"<axis xyz="0 0 1"/>"#, r#"<axis xyz="0 0 0"/>"#, 1),
            None,
            None,
            vec!["`j1`", "axis"],
        ),
        (
            "non-finite origin",
            a_b_c("revolute", massive("c")).replacen(r#"xyz="0 0 0.3""#, r#"xyz="0 NaN 0.3""#, 1),
            None,
            None,
            vec!["`j1`", "origin"],
        ),
        (
            "non-finite inertial",
            a_b_c("revolute", massive("c")).replacen(r#"<mass value="1"/>"#, r#"<mass value="inf"/>"#, 1),
            None,
            None,
            vec!["`b`", "inertial"],
        ),
        (
            "negative mass",
            a_b_c("revolute", massive("c")).replacen(r#"<mass value="1"/>"#, r#"<mass value="-1"/>"#, 1),
            None,
            None,
            vec!["`b`", "negative mass"],
        ),
        (
            "inverted limits",
            a_b_c("revolute", massive("c")).replacen(r#"lower="-1" upper="1""#, r#"lower="1" upper="-1""#, 1),
            None,
            None,
            vec!["`j1`", "limits"],
        ),
    ];
    for (what, text, base, tip, needles) in cases {
        let message = match ArmDescription::from_urdf_str(&text, base, tip) {
            Ok(arm) => panic!("{what}: loaded {} joints, expected an error", arm.dof()),
            Err(e) => e.to_string(),
        };
        for needle in needles {
            assert!(message.contains(needle), "{what}: `{message}` does not contain {needle}");
        }
    }
}

#[test]
fn prismatic_and_continuous_joints_are_accepted() {
    let text = robot(&[
        empty("a"),
        massive("b"),
        massive("c"),
        joint("slide", "prismatic", "a", "b"),
        joint("spin", "continuous", "b", "c"),
    ]);
    let arm = ArmDescription::from_urdf_str(&text, None, None).unwrap_or_else(|e| panic!("loads: {e}"));
    assert_eq!(arm.joint_names(), ["slide", "spin"]);
    assert_eq!(arm.link_names(), ["b", "c"]);
    assert_eq!(arm.joints()[0].kind, JointKind::Prismatic);
    assert_eq!(arm.joints()[1].kind, JointKind::Revolute);
    let [slide, spin] = [arm.limits()[0], arm.limits()[1]];
    assert_eq!((slide.position_lower, slide.position_upper, slide.velocity, slide.effort), (-1.0, 1.0, 2.0, 5.0));
    assert_eq!((spin.position_lower, spin.position_upper), (f64::NEG_INFINITY, f64::INFINITY));
    assert_eq!((arm.base_link(), arm.tip_link()), ("a", "c"));
    assert!(arm.chain::<2>().is_ok());
    assert_eq!(arm.chain::<3>().err(), Some(UrdfLoadError::JointCountMismatch { expected: 3, found: 2 }));
}

#[test]
fn branches_and_bodies_beyond_the_tip_are_payload() {
    // b carries a side branch (joint `side` locked at zero) and c a link beyond the tip; both become mass of the
    // chain link they hang from, moved by their joint origins (0.3 m up).
    let text = robot(&[
        empty("a"),
        massive("b"),
        massive("c"),
        massive("side_link"),
        massive("beyond"),
        joint("j1", "revolute", "a", "b"),
        joint("j2", "revolute", "b", "c"),
        joint("side", "revolute", "b", "side_link"),
        joint("past", "prismatic", "c", "beyond"),
    ]);
    let arm = ArmDescription::from_urdf_str(&text, Some("a"), Some("c")).unwrap_or_else(|e| panic!("loads: {e}"));
    assert_eq!(arm.dof(), 2);
    for body in arm.inertials() {
        assert_eq!(body.mass, 2.0);
        assert!((body.center_of_mass - nalgebra::Vector3::new(0.0, 0.0, 0.15)).amax() < 1e-15);
    }
    // Fixed joints fold in: the same arm with a fixed joint splitting the path at b gives the same bodies.
    let with_fixed = robot(&[
        empty("a"),
        massive("b"),
        empty("b_flange"),
        massive("c"),
        massive("side_link"),
        massive("beyond"),
        joint("j1", "revolute", "a", "b"),
        joint("flange", "fixed", "b", "b_flange"),
        joint("j2", "revolute", "b_flange", "c").replace(r#"xyz="0 0 0.3""#, r#"xyz="0 0 0""#),
        joint("side", "revolute", "b", "side_link"),
        joint("past", "prismatic", "c", "beyond"),
    ]);
    let folded = ArmDescription::from_urdf_str(&with_fixed, None, Some("c")).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(folded.inertials(), arm.inertials());
    assert_eq!(folded.joints(), arm.joints());
}
