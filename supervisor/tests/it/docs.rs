//! The user documentation's relative links resolve: every `[text](path#anchor)` in README.md, ARCHITECTURE.md,
//! docs/ and examples/ names a file of the repository and, for a Markdown file, a heading of it (by the anchor
//! GitHub gives a heading).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Component, Path, PathBuf};

fn repository_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the workspace root").to_path_buf()
}

/// The Markdown files of the user documentation, relative to the root.
fn documentation_files(root: &Path) -> Vec<PathBuf> {
    let mut files = vec![PathBuf::from("README.md"), PathBuf::from("ARCHITECTURE.md")];
    for dir in ["docs", "examples"] {
        let mut found: Vec<PathBuf> = std::fs::read_dir(root.join(dir))
            .unwrap_or_else(|e| panic!("{dir}: {e}"))
            .map(|entry| entry.expect("a directory entry").path())
            .filter(|path| path.extension().is_some_and(|ext| ext == "md"))
            .map(|path| path.strip_prefix(root).expect("under the root").to_path_buf())
            .collect();
        found.sort();
        files.extend(found);
    }
    files
}

/// The lines of `text` outside fenced code blocks.
fn prose_lines(text: &str) -> impl Iterator<Item = &str> {
    let mut in_code = false;
    text.lines().filter(move |line| {
        let fence = line.trim_start().starts_with("```");
        if fence {
            in_code = !in_code;
        }
        !fence && !in_code
    })
}

/// GitHub's anchor of a heading: lower case, spaces to hyphens, every other character but letters, digits, `-`
/// and `_` dropped; a repeated anchor gets `-1`, `-2`, ...
fn anchors(text: &str) -> BTreeSet<String> {
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    let mut anchors = BTreeSet::new();
    for line in prose_lines(text) {
        let Some(heading) = line.strip_prefix('#').map(|rest| rest.trim_start_matches('#')) else { continue };
        if !heading.starts_with(' ') {
            continue;
        }
        let slug: String = heading
            .trim()
            .chars()
            .filter_map(|c| match c {
                ' ' => Some('-'),
                c if c.is_alphanumeric() || c == '-' || c == '_' => Some(c.to_ascii_lowercase()),
                _ => None,
            })
            .collect();
        let count = seen.entry(slug.clone()).or_insert(0);
        anchors.insert(if *count == 0 { slug.clone() } else { format!("{slug}-{count}") });
        *count += 1;
    }
    anchors
}

/// The targets of the inline links of `text` outside code: what stands between `](` and the next `)`.
fn link_targets(text: &str) -> Vec<String> {
    let mut targets = Vec::new();
    for line in prose_lines(text) {
        // Inline code spans are not links.
        let prose: String = line.split('`').step_by(2).collect::<Vec<_>>().join(" ");
        let mut rest = prose.as_str();
        while let Some(start) = rest.find("](") {
            rest = &rest[start + 2..];
            let Some(end) = rest.find(')') else { break };
            targets.push(rest[..end].to_string());
            rest = &rest[end..];
        }
    }
    targets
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
        for target in link_targets(text) {
            if target.contains("://") || target.starts_with("mailto:") {
                continue;
            }
            let (path, anchor) = match target.split_once('#') {
                Some((path, anchor)) => (path, Some(anchor)),
                None => (target.as_str(), None),
            };
            let linked = if path.is_empty() {
                file.clone()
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
    std::fs::write(
        root.join("README.md"),
        "# Top\n\nSee [a](docs/a.md#the-rate-ceiling), [b](docs/a.md#the-rate-floor), [c](docs/none.md), \
         `[d](docs/none.md)`, [e](#top) and [f](https://example.org/x#y).\n",
    )
    .expect("write");
    std::fs::write(root.join("docs/a.md"), "# A\n\n## The rate ceiling\n\n```\n# not a heading\n```\n").expect("write");
    let broken = broken_links(&root, &[PathBuf::from("README.md"), PathBuf::from("docs/a.md")]);
    let _ = std::fs::remove_dir_all(&root);
    let found: Vec<(&str, &str)> = broken.iter().map(|(_, target, why)| (target.as_str(), *why)).collect();
    assert_eq!(found, [("docs/a.md#the-rate-floor", "no such heading"), ("docs/none.md", "no such file")]);
}

#[test]
fn anchors_are_the_ones_github_gives() {
    let text = "# Measured results\n## 6. Latency against the machine's floor\n### The ceiling on 2026-12-24\n\
                ## Tests\n## Tests\n#not a heading\n";
    let expected =
        ["6-latency-against-the-machines-floor", "measured-results", "tests", "tests-1", "the-ceiling-on-2026-12-24"];
    assert_eq!(anchors(text), expected.iter().map(|s| s.to_string()).collect());
}
