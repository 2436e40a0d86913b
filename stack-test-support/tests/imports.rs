//! The workspace's modules import each other in one direction only: tools/import_cycles.py finds no circle in
//! any crate, and finds the circle it is shown.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the workspace holds this crate").to_path_buf()
}

fn check(crates: &[PathBuf]) -> Output {
    Command::new("python3")
        .arg(workspace().join("tools/import_cycles.py"))
        .args(crates)
        .output()
        .expect("python3 runs tools/import_cycles.py")
}

fn text(output: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr))
}

#[test]
fn no_crate_of_the_workspace_has_an_import_circle() {
    let output = check(&[]);
    assert!(output.status.success(), "import circles:\n{}", text(&output));
    let said = text(&output);
    let crates = std::fs::read_dir(workspace())
        .expect("the workspace folder")
        .flatten()
        .filter(|entry| entry.path().join("src").is_dir() && entry.path().join("Cargo.toml").is_file())
        .count();
    assert!(said.contains(&format!("no import circles in {crates} crate(s)")), "{said}");
}

#[test]
fn a_circle_between_two_modules_is_found() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/circle");
    let output = check(&[fixture]);
    assert_eq!(output.status.code(), Some(1), "{}", text(&output));
    let said = text(&output);
    assert!(said.contains("circle of 2: a -> b, b -> a"), "{said}");
}

#[test]
fn a_parent_using_its_child_is_no_circle() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tree");
    let output = check(&[fixture]);
    assert!(output.status.success(), "{}", text(&output));
}
