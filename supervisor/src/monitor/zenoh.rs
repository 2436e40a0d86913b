//! Statuses of stacks on other hosts, for `supervisor monitor --zenoh`: a `stack-bridge subscribe` child reads
//! them off Zenoh (this binary does not link Zenoh) and prints one JSON document a line; a thread parses the
//! lines, and [`ZenohSource::newest`] hands out the newest status of each stack, by (host, run tag).

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{self, Receiver, TryRecvError};
use std::sync::{Arc, Mutex, PoisonError};

use stack_supervisor::remote::{EndpointParseError, ZenohEndpoint};
use stack_telemetry::live::LiveStatus;

use super::source::StatusSource;
use super::MonitorError;

/// The program that reads Zenoh, found beside this one.
const BRIDGE_BINARY: &str = "stack-bridge";

/// Why the source could not be started.
#[derive(Debug, thiserror::Error)]
pub enum ZenohSourceError {
    #[error("--zenoh: at least one endpoint is needed")]
    NoEndpoint,
    #[error("--zenoh {text}: {source}")]
    Endpoint { text: String, source: EndpointParseError },
    #[error("{BRIDGE_BINARY} not found in {} (build the workspace first: cargo build --release --workspace)", dir.display())]
    NotFound { dir: PathBuf },
    #[error("spawning {}: {source}", path.display())]
    Spawn {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// The newest status of every stack a `stack-bridge subscribe` child hears of.
pub struct ZenohSource {
    child: Child,
    lines: Receiver<Result<LiveStatus, String>>,
    newest: BTreeMap<(String, String), LiveStatus>,
    /// Lines that were not a status this build reads, and the reason for the last one.
    rejected: u64,
    last_rejection: Option<String>,
    /// The child's last line on stderr (why it stopped, if it did).
    last_stderr: Arc<Mutex<Option<String>>>,
}

impl ZenohSource {
    /// Starts `stack-bridge subscribe` from `bin_dir`, connected to `endpoints` (each `tcp/HOST:PORT`).
    pub fn spawn(bin_dir: &Path, endpoints: &[String]) -> Result<Self, ZenohSourceError> {
        if endpoints.is_empty() {
            return Err(ZenohSourceError::NoEndpoint);
        }
        for text in endpoints {
            ZenohEndpoint::parse(text).map_err(|source| ZenohSourceError::Endpoint { text: text.clone(), source })?;
        }
        let path = bin_dir.join(BRIDGE_BINARY);
        if !path.is_file() {
            return Err(ZenohSourceError::NotFound { dir: bin_dir.to_path_buf() });
        }
        let mut command = Command::new(&path);
        command.arg("subscribe");
        for endpoint in endpoints {
            command.arg("--endpoint").arg(endpoint);
        }
        let mut child = command
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|source| ZenohSourceError::Spawn { path: path.clone(), source })?;
        let (sender, lines) = mpsc::channel();
        if let Some(stdout) = child.stdout.take() {
            std::thread::spawn(move || {
                for line in BufReader::new(stdout).lines() {
                    let Ok(line) = line else { break };
                    let status = LiveStatus::from_json(line.as_bytes()).map_err(|e| e.to_string());
                    if sender.send(status).is_err() {
                        break;
                    }
                }
            });
        }
        let last_stderr = Arc::new(Mutex::new(None));
        if let Some(stderr) = child.stderr.take() {
            let last = Arc::clone(&last_stderr);
            std::thread::spawn(move || {
                for line in BufReader::new(stderr).lines() {
                    let Ok(line) = line else { break };
                    *last.lock().unwrap_or_else(PoisonError::into_inner) = Some(line);
                }
            });
        }
        Ok(Self { child, lines, newest: BTreeMap::new(), rejected: 0, last_rejection: None, last_stderr })
    }

    /// The newest status of each stack heard of so far (sorted by host, then run tag); never blocks. A stack
    /// stays in the list after its last status: its `updated_unix_ms` and `state` tell how current it is.
    pub fn newest(&mut self) -> Vec<LiveStatus> {
        loop {
            match self.lines.try_recv() {
                Ok(Ok(status)) => {
                    let key = (status.host.clone(), status.run_tag.clone());
                    let newer =
                        self.newest.get(&key).is_none_or(|known| known.updated_unix_ms <= status.updated_unix_ms);
                    if newer {
                        self.newest.insert(key, status);
                    }
                }
                Ok(Err(reason)) => {
                    self.rejected += 1;
                    self.last_rejection = Some(reason);
                }
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => break,
            }
        }
        self.newest.values().cloned().collect()
    }

    /// Lines that were not a status this build reads, and why the last one was not.
    pub fn rejected(&self) -> (u64, Option<&str>) {
        (self.rejected, self.last_rejection.as_deref())
    }

    /// Why the subscriber stopped, once it has (it does not stop by itself while the endpoints are fine or
    /// unreachable: Zenoh keeps trying).
    pub fn exited(&mut self) -> Option<String> {
        let status = self.child.try_wait().ok().flatten()?;
        let last = self.last_stderr.lock().unwrap_or_else(PoisonError::into_inner).clone();
        Some(match last {
            Some(line) => format!("{BRIDGE_BINARY} subscribe exited ({status}): {line}"),
            None => format!("{BRIDGE_BINARY} subscribe exited ({status})"),
        })
    }
}

impl StatusSource for ZenohSource {
    fn poll(&mut self) -> Result<Vec<LiveStatus>, MonitorError> {
        let statuses = self.newest();
        match self.exited() {
            Some(reason) => Err(MonitorError::SubscriberExited(reason)),
            None => Ok(statuses),
        }
    }
}

impl Drop for ZenohSource {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;
    use std::time::{Duration, Instant};

    use stack_telemetry::live::LIVE_STATUS_VERSION;

    /// A folder with a stand-in `stack-bridge` that prints `lines` and then waits to be killed.
    fn fake_bridge(label: &str, lines: &[String]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("zenoh-source-{label}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let body: String = lines.iter().map(|l| format!("printf '%s\\n' '{l}'\n")).collect();
        let script = format!("#!/bin/sh\n{body}echo 'stack-bridge: gone' >&2\nexec sleep 30\n");
        let path = dir.join(BRIDGE_BINARY);
        std::fs::write(&path, script).expect("script");
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).expect("chmod");
        dir
    }

    fn status(host: &str, run_tag: &str, seq: u64, updated_unix_ms: u64) -> String {
        let status = LiveStatus {
            version: LIVE_STATUS_VERSION,
            host: host.into(),
            run_tag: run_tag.into(),
            seq,
            updated_unix_ms,
            ..Default::default()
        };
        serde_json::to_string(&status).expect("json")
    }

    /// Polls until `done` holds for what came, or fails after a while.
    fn poll_until(source: &mut ZenohSource, done: impl Fn(&[LiveStatus]) -> bool) -> Vec<LiveStatus> {
        let until = Instant::now() + Duration::from_secs(10);
        loop {
            let statuses = source.newest();
            if done(&statuses) || Instant::now() > until {
                return statuses;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    #[test]
    fn keeps_the_newest_status_of_each_stack() {
        let lines = [
            status("a", "run-1", 10, 100),
            status("b", "run-1", 5, 100),
            status("a", "run-1", 20, 200),
            "not json".to_string(),
            status("a", "run-2", 1, 100),
            // Older than what came from a/run-1: kept out.
            status("a", "run-1", 15, 150),
            // The last line: once it is in, every line before it was read.
            status("z", "last", 0, 0),
        ];
        let dir = fake_bridge("newest", &lines);
        let mut source = ZenohSource::spawn(&dir, &["tcp/127.0.0.1:7447".to_string()]).expect("spawn");
        let statuses = poll_until(&mut source, |s| s.iter().any(|s| s.host == "z"));
        let seen: Vec<(&str, &str, u64)> =
            statuses.iter().map(|s| (s.host.as_str(), s.run_tag.as_str(), s.seq)).collect();
        assert_eq!(seen, [("a", "run-1", 20), ("a", "run-2", 1), ("b", "run-1", 5), ("z", "last", 0)]);
        assert_eq!(source.rejected().0, 1, "the line that is not a status");
        assert_eq!(source.exited(), None, "the subscriber still runs");
        let pid = source.child.id();
        drop(source);
        assert!(!std::path::Path::new(&format!("/proc/{pid}")).exists(), "the subscriber is gone after drop");
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn bad_endpoints_and_a_missing_bridge_are_named() {
        let dir = std::env::temp_dir();
        let error = ZenohSource::spawn(&dir, &["not-an-endpoint".to_string()]).err().expect("refused");
        assert!(error.to_string().starts_with("--zenoh not-an-endpoint: expected tcp/HOST:PORT"), "{error}");
        assert!(matches!(ZenohSource::spawn(&dir, &[]), Err(ZenohSourceError::NoEndpoint)));
        let empty = std::env::temp_dir().join(format!("zenoh-source-none-{}", std::process::id()));
        std::fs::create_dir_all(&empty).expect("temp dir");
        let error = ZenohSource::spawn(&empty, &["tcp/127.0.0.1:7447".to_string()]).err().expect("refused");
        assert!(matches!(error, ZenohSourceError::NotFound { .. }), "{error}");
        let _ = std::fs::remove_dir_all(empty);
    }
}
