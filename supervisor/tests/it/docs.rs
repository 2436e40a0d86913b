//! The user documentation's relative links resolve: every link and image of README.md, ARCHITECTURE.md, docs/
//! and examples/ (inline or by reference, read by a CommonMark parser) names a file of the repository and, for a
//! Markdown file, a heading of it (by the anchor GitHub gives a heading).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Component, Path, PathBuf};

use pulldown_cmark::{Event, Options, Parser, Tag, TagEnd};

fn repository_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the workspace root").to_path_buf()
}

/// The Markdown files of the user documentation, relative to the root: README.md, ARCHITECTURE.md and those under
/// docs/ and examples/, but for hidden folders (a Python venv) and build output.
fn documentation_files(root: &Path) -> Vec<PathBuf> {
    fn walk(root: &Path, dir: &Path, found: &mut Vec<PathBuf>) {
        let entries = std::fs::read_dir(root.join(dir)).unwrap_or_else(|e| panic!("{dir:?}: {e}"));
        for entry in entries {
            let entry = entry.expect("a directory entry");
            let name = entry.file_name().to_string_lossy().into_owned();
            let path = dir.join(&name);
            if entry.file_type().expect("a file type").is_dir() {
                if !name.starts_with('.') && name != "target" && name != "runs" {
                    walk(root, &path, found);
                }
            } else if name.ends_with(".md") {
                found.push(path);
            }
        }
    }
    let mut files = vec![PathBuf::from("README.md"), PathBuf::from("ARCHITECTURE.md")];
    let mut found = Vec::new();
    for dir in ["docs", "examples"] {
        walk(root, Path::new(dir), &mut found);
    }
    found.sort();
    files.extend(found);
    files
}

/// The headings' text and the link and image targets of a Markdown text, as GitHub renders it (with tables).
fn headings_and_targets(text: &str) -> (Vec<String>, Vec<String>) {
    let (mut headings, mut targets) = (Vec::new(), Vec::new());
    let mut heading: Option<String> = None;
    for event in Parser::new_ext(text, Options::ENABLE_TABLES | Options::ENABLE_STRIKETHROUGH) {
        match event {
            Event::Start(Tag::Heading { .. }) => heading = Some(String::new()),
            Event::End(TagEnd::Heading(_)) => headings.extend(heading.take()),
            Event::Text(t) | Event::Code(t) => {
                if let Some(h) = heading.as_mut() {
                    h.push_str(&t);
                }
            }
            Event::Start(Tag::Link { dest_url, .. } | Tag::Image { dest_url, .. }) => {
                targets.push(dest_url.to_string())
            }
            _ => {}
        }
    }
    (headings, targets)
}

/// GitHub's anchors of a text's headings: lower case, spaces to hyphens, every other character but letters,
/// digits, `-` and `_` dropped; a repeated anchor gets `-1`, `-2`, ...
fn anchors(text: &str) -> BTreeSet<String> {
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    let mut anchors = BTreeSet::new();
    for heading in headings_and_targets(text).0 {
        let slug: String = heading
            .trim()
            .chars()
            .filter_map(|c| match c {
                ' ' => Some('-'),
                c if c.is_alphanumeric() || c == '-' || c == '_' => Some(c),
                _ => None,
            })
            .flat_map(char::to_lowercase)
            .collect();
        let count = seen.entry(slug.clone()).or_insert(0);
        anchors.insert(if *count == 0 { slug.clone() } else { format!("{slug}-{count}") });
        *count += 1;
    }
    anchors
}

/// `path` with `.` and `..` taken out.
fn normalised(path: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for component in path.components() {
        match component {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            other => out.push(other),
        }
    }
    out
}

/// The broken links of the files: (file, target, why).
fn broken_links(root: &Path, files: &[PathBuf]) -> Vec<(PathBuf, String, &'static str)> {
    let texts: BTreeMap<PathBuf, String> = files
        .iter()
        .map(|file| {
            (file.clone(), std::fs::read_to_string(root.join(file)).unwrap_or_else(|e| panic!("{file:?}: {e}")))
        })
        .collect();
    let mut broken = Vec::new();
    for (file, text) in &texts {
        for target in headings_and_targets(text).1 {
            if target.contains("://") || target.starts_with("mailto:") {
                continue;
            }
            let (path, anchor) = match target.split_once('#') {
                Some((path, anchor)) => (path, Some(anchor)),
                None => (target.as_str(), None),
            };
            let linked = if path.is_empty() {
                file.clone()
            } else if let Some(from_root) = path.strip_prefix('/') {
                normalised(Path::new(from_root))
            } else {
                normalised(&file.parent().unwrap_or(Path::new("")).join(path))
            };
            if !root.join(&linked).exists() {
                broken.push((file.clone(), target.clone(), "no such file"));
                continue;
            }
            let (Some(anchor), Some(ext)) = (anchor, linked.extension()) else { continue };
            if ext != "md" {
                continue;
            }
            let linked_text = match texts.get(&linked) {
                Some(text) => text.clone(),
                None => std::fs::read_to_string(root.join(&linked)).expect("a linked Markdown file"),
            };
            if !anchors(&linked_text).contains(anchor) {
                broken.push((file.clone(), target.clone(), "no such heading"));
            }
        }
    }
    broken
}

#[test]
fn every_relative_link_of_the_documentation_resolves() {
    let root = repository_root();
    let files = documentation_files(&root);
    assert!(files.len() > 10, "found only {files:?}");
    let broken = broken_links(&root, &files);
    assert!(broken.is_empty(), "broken links (file, target, why): {broken:#?}");
}

#[test]
fn a_link_to_a_missing_heading_or_file_is_found() {
    let root = std::env::temp_dir().join(format!("docs-links-{}", std::process::id()));
    std::fs::create_dir_all(root.join("docs")).expect("temp dir");
    let readme = "# Top\n\n\
        See [a](docs/a.md#the-rate-ceiling), [b](docs/a.md#the-rate-floor), [c](docs/none.md), `[d](docs/none.md)`,\n\
        [e](#top), [f](https://example.org/x#y), [g](docs/a.md \"a title\"), [h][ref] and ![i](/docs/a.md#a).\n\n\
        | table | [j](docs/a.md#b-and-c) |\n|---|---|\n\n\
        [ref]: docs/gone.md\n";
    std::fs::write(root.join("README.md"), readme).expect("write");
    let a = "# A\n\n## The rate ceiling\n\n~~~\n# not a heading\n~~~\n\nB *and* `c`\n---\n";
    std::fs::write(root.join("docs/a.md"), a).expect("write");
    let broken = broken_links(&root, &[PathBuf::from("README.md"), PathBuf::from("docs/a.md")]);
    let _ = std::fs::remove_dir_all(&root);
    let found: Vec<(&str, &str)> = broken.iter().map(|(_, target, why)| (target.as_str(), *why)).collect();
    assert_eq!(
        found,
        [
            ("docs/a.md#the-rate-floor", "no such heading"),
            ("docs/none.md", "no such file"),
            ("docs/gone.md", "no such file"),
        ]
    );
}

#[test]
fn anchors_are_the_ones_github_gives() {
    let text = "# Measured results\n## 6. Latency against the machine's floor\n### The ceiling on 2026-12-24\n\
                ## `supervisor`: the command line\n## Tests\n## Tests\n#not a heading\n\n```\n# code\n```\n";
    let expected = [
        "6-latency-against-the-machines-floor",
        "measured-results",
        "supervisor-the-command-line",
        "tests",
        "tests-1",
        "the-ceiling-on-2026-12-24",
    ];
    assert_eq!(anchors(text), expected.iter().map(|s| s.to_string()).collect());
}
