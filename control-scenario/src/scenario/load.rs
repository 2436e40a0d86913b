//! A scenario text as a TOML table: parsed, merged over its preset, its relative paths made absolute.

use std::path::Path;

use super::{ScenarioLoadError, PAPER_TOML, TUNED_TOML};
use crate::urdf::shipped_arm;

/// Recursively merges `overlay` into `base` (tables merge key by key, anything else replaces).
pub(super) fn merge(base: &mut toml::Table, overlay: toml::Table) {
    for (key, value) in overlay {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(inner)), toml::Value::Table(over)) => merge(inner, over),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

pub(super) fn parse_table(text: &str) -> Result<toml::Table, ScenarioLoadError> {
    text.parse::<toml::Table>().map_err(|e| ScenarioLoadError::Syntax { message: e.to_string() })
}

/// The value at `keys` in `table`, if there is one.
pub(super) fn path_of<'a>(table: &'a toml::Table, keys: &[&str]) -> Option<&'a toml::Value> {
    let (last, sections) = keys.split_last()?;
    let mut current = table;
    for key in sections {
        current = current.get(*key)?.as_table()?;
    }
    current.get(*last)
}

/// Makes `arm.urdf` (unless it names a shipped arm) and `trajectory.file` absolute, relative to `base_dir`.
pub(super) fn resolve_paths(table: &mut toml::Table, base_dir: &Path) {
    let base = std::path::absolute(base_dir).unwrap_or_else(|_| base_dir.to_path_buf());
    for (section, key) in [("arm", "urdf"), ("trajectory", "file")] {
        let Some(toml::Value::Table(t)) = table.get_mut(section) else { continue };
        let Some(toml::Value::String(path)) = t.get_mut(key) else { continue };
        if (section == "arm" && shipped_arm(path).is_some()) || Path::new(path.as_str()).is_absolute() {
            continue;
        }
        *path = base.join(&*path).display().to_string();
    }
}

/// The preset's full table.
pub(super) fn preset_table(name: &str) -> Result<toml::Table, ScenarioLoadError> {
    let mut base = parse_table(PAPER_TOML)?;
    match name {
        "paper" => {}
        "tuned" => merge(&mut base, parse_table(TUNED_TOML)?),
        other => return Err(ScenarioLoadError::UnknownPreset { name: other.to_owned() }),
    }
    Ok(base)
}
