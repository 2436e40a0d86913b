//! Where the checks read: `/` on the machine, or a fake tree of /proc and /sys files in the tests.

use std::path::PathBuf;

/// Where the checks read /proc, /sys, /dev/kmsg and /boot, and which `systemd-detect-virt` they run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Root {
    /// `/` on the machine; a folder holding `proc/`, `sys/`, ... in the tests.
    pub dir: PathBuf,
    /// `systemd-detect-virt`, where it is installed (`None`: not asked).
    pub detect_virt: Option<PathBuf>,
}

impl Default for Root {
    fn default() -> Root {
        Root::system()
    }
}

impl Root {
    /// This machine: `/`, and `systemd-detect-virt` if it is on the PATH.
    pub fn system() -> Root {
        Root { dir: PathBuf::from("/"), detect_virt: find_on_path("systemd-detect-virt") }
    }

    /// A fake tree under `dir`, with no `systemd-detect-virt`.
    pub fn at(dir: impl Into<PathBuf>) -> Root {
        Root { dir: dir.into(), detect_virt: None }
    }

    /// `path` (absolute, as on the machine) under this root.
    pub fn path(&self, path: &str) -> PathBuf {
        self.dir.join(path.trim_start_matches('/'))
    }

    /// The file's text, or `could not read PATH: REASON`.
    pub(crate) fn read(&self, path: &str) -> Result<String, String> {
        std::fs::read_to_string(self.path(path)).map_err(|e| unreadable(path, &e))
    }

    /// The file's text, trimmed.
    pub(crate) fn read_trimmed(&self, path: &str) -> Result<String, String> {
        self.read(path).map(|text| text.trim().to_owned())
    }

    /// The names in a folder, or `could not read PATH: REASON`.
    pub(crate) fn list(&self, path: &str) -> Result<Vec<String>, String> {
        let entries = std::fs::read_dir(self.path(path)).map_err(|e| unreadable(path, &e))?;
        Ok(entries.filter_map(|entry| entry.ok()?.file_name().into_string().ok()).collect())
    }
}

/// `could not read /proc/x: No such file or directory`.
pub(crate) fn unreadable(path: &str, error: &std::io::Error) -> String {
    let text = error.to_string();
    let reason = text.split(" (os error").next().unwrap_or(&text);
    format!("could not read {path}: {reason}")
}

fn find_on_path(name: &str) -> Option<PathBuf> {
    use std::os::unix::fs::PermissionsExt;
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|dir| dir.join(name)).find(|candidate| {
        std::fs::metadata(candidate).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
    })
}

/// The fix of an item whose source could not be read.
pub(crate) const UNREADABLE_FIX: &str = "run on Linux with /proc and /sys mounted and readable by this user";

#[cfg(test)]
pub(crate) mod testing {
    use super::Root;
    use std::path::PathBuf;

    /// A fake root in a temp folder, removed when dropped.
    pub(crate) struct Fake {
        dir: PathBuf,
    }

    impl Fake {
        pub(crate) fn new() -> Fake {
            static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
            let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let dir = std::env::temp_dir().join(format!("doctor-root-{}-{n}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).expect("temp root");
            Fake { dir }
        }

        pub(crate) fn with(files: &[(&str, &str)]) -> Fake {
            let fake = Fake::new();
            for (path, text) in files {
                let path = fake.root().path(path);
                std::fs::create_dir_all(path.parent().expect("a parent")).expect("folders");
                std::fs::write(&path, text).expect("a fake file");
            }
            fake
        }

        pub(crate) fn root(&self) -> Root {
            Root::at(&self.dir)
        }
    }

    impl Drop for Fake {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}
