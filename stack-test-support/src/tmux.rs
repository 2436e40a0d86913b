//! A tmux server of its own, to drive a terminal UI in a test.

use std::process::Command;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// A tmux server of its own (`-L`), killed when dropped, so that a failing test leaves no session behind.
pub struct Tmux {
    socket: String,
}

impl Tmux {
    pub fn start() -> Self {
        let installed = Command::new("tmux").arg("-V").output().is_ok_and(|o| o.status.success());
        assert!(
            installed,
            "tmux is not installed: the tests drive the monitor's terminal UI in tmux; .ci/run installs it \
             (apt-get install -y tmux)"
        );
        static SERVERS: AtomicU64 = AtomicU64::new(0);
        Self { socket: format!("monitor-it-{}-{}", std::process::id(), SERVERS.fetch_add(1, Ordering::Relaxed)) }
    }

    pub fn command(&self, args: &[&str]) -> std::process::Output {
        Command::new("tmux")
            .args(["-L", &self.socket, "-f", "/dev/null"])
            .args(args)
            .output()
            .unwrap_or_else(|e| panic!("tmux {args:?}: {e}"))
    }

    pub fn has_session(&self, name: &str) -> bool {
        self.command(&["has-session", "-t", name]).status.success()
    }

    pub fn capture(&self, name: &str) -> String {
        String::from_utf8_lossy(&self.command(&["capture-pane", "-p", "-t", name]).stdout).into_owned()
    }

    /// Sends `q` to the session's program and waits up to 5 s for it (and so the session) to end.
    pub fn quit_with_q(&self, name: &str) {
        let sent = self.command(&["send-keys", "-t", name, "q"]);
        assert!(sent.status.success(), "tmux send-keys: {}", String::from_utf8_lossy(&sent.stderr));
        let until = Instant::now() + Duration::from_secs(5);
        while self.has_session(name) {
            assert!(Instant::now() < until, "the program did not quit on q:\n{}", self.capture(name));
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = self.command(&["kill-server"]);
    }
}
