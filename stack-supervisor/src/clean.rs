//! `supervisor clean`: removes what runs killed with SIGKILL left behind (their iceoryx2 shared memory under
//! /dev/shm and their root folders /dev/shm/iox2-<tag>), through iceoryx2's own cleanup, never by deleting files.
//! A run whose root folder is /tmp/iox2-<tag> instead is found, cleaned and removed too.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use stack_rt::Isolation;

/// The other folder a run's root folder may be in.
const OLD_ROOT_PARENT: &str = "/tmp";

/// Run tags (`ax-<pid>-<n>-<hex>`) found in /dev/shm (or as a root folder under /tmp) whose supervisor is no
/// longer alive.
fn stale_tags() -> BTreeSet<String> {
    let mut tags = BTreeSet::new();
    let mut add = |name: &str| {
        let Some(rest) = name.strip_prefix("ax-") else { return };
        let tag_end = rest.find('_').unwrap_or(rest.len());
        let tag = &rest[..tag_end];
        let Some(pid) = tag.split('-').next().and_then(|p| p.parse::<u32>().ok()) else { return };
        if !std::path::Path::new(&format!("/proc/{pid}")).exists() {
            tags.insert(format!("ax-{tag}"));
        }
    };
    // /dev/shm holds both the runs' shared memory and their root folders; /tmp only root folders.
    for (dir, roots_only) in [(stack_rt::ipc::RUN_ROOT_PARENT, false), (OLD_ROOT_PARENT, true)] {
        let Ok(entries) = std::fs::read_dir(dir) else { continue };
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            match name.strip_prefix(stack_rt::ipc::RUN_ROOT_PREFIX) {
                Some(tag) => add(tag),
                None if !roots_only => add(&name),
                None => {}
            }
        }
    }
    tags
}

/// The root folder of a stale run: its own under /dev/shm, or one under /tmp if only that exists.
fn stale_root(tag: &str) -> PathBuf {
    let root = stack_rt::run_root(tag);
    let old = Path::new(OLD_ROOT_PARENT).join(format!("{}{tag}", stack_rt::ipc::RUN_ROOT_PREFIX));
    if !root.is_dir() && old.is_dir() {
        old
    } else {
        root
    }
}

/// Cleans every stale run; returns one line per run.
pub fn clean() -> Vec<String> {
    let mut lines = Vec::new();
    for tag in stale_tags() {
        let root = stale_root(&tag);
        let isolation = match Isolation::new(&tag).and_then(|i| i.with_root_path(&root)) {
            Ok(isolation) => isolation,
            Err(e) => {
                lines.push(format!("{tag}: skipped ({e})"));
                continue;
            }
        };
        let config = isolation.config();
        let dead = stack_rt::cleanup_dead_nodes(&config).map(|c| format!("{c:?}")).unwrap_or_else(|e| format!("{e:?}"));
        let residue = stack_rt::remove_run_residue(&config);
        let _ = std::fs::remove_dir_all(&root);
        lines.push(match residue {
            Ok(_) => format!("{tag}: cleaned ({dead})"),
            Err(e) => format!("{tag}: not fully cleaned: {e}"),
        });
    }
    lines
}
