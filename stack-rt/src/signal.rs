//! Stop requests: an atomic flag plus an eventfd, so that a [`crate::Waiter`] blocked in
//! `epoll_wait` on any thread wakes up when a stop is requested, whichever thread the signal was
//! delivered to.
//!
//! The process-wide instance is fed by a SIGINT/SIGTERM handler ([`install_stop_handler`]).
//! Nodes created by [`crate::create_node`] disable iceoryx2's own signal handling, so the two
//! do not compete. Other signals keep their default action.

use std::fmt;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

/// The stop eventfd could not be created or the signal handler could not be installed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopSignalCreateError {
    /// `eventfd()` failed with this errno.
    EventFd { errno: i32 },
    /// `sigaction()` for this signal failed with this errno.
    SigAction { signal: i32, errno: i32 },
}

impl fmt::Display for StopSignalCreateError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::EventFd { errno } => {
                write!(f, "eventfd() for the stop signal failed: {}", errno_text(*errno))
            }
            Self::SigAction { signal, errno } => {
                write!(f, "sigaction() for signal {signal} failed: {}", errno_text(*errno))
            }
        }
    }
}

impl std::error::Error for StopSignalCreateError {}

pub(crate) fn errno_text(errno: i32) -> String {
    std::io::Error::from_raw_os_error(errno).to_string()
}

pub(crate) fn last_errno() -> i32 {
    std::io::Error::last_os_error().raw_os_error().unwrap_or(0)
}

#[derive(Debug)]
struct StopInner {
    requested: AtomicBool,
    /// Number of the signal that requested the stop, 0 if none did.
    signal: AtomicI32,
    /// Stays readable once written: it is never read, so every later wait sees the stop too.
    event_fd: OwnedFd,
}

impl StopInner {
    /// Async-signal-safe: atomics and `write(2)` only.
    fn request(&self, signal: i32) {
        if signal != 0 {
            let _ = self.signal.compare_exchange(0, signal, Ordering::SeqCst, Ordering::SeqCst);
        }
        self.requested.store(true, Ordering::SeqCst);
        let one: u64 = 1;
        // SAFETY: writes 8 bytes from a valid u64 to an eventfd we own. A failure (counter
        // overflow after 2^64 - 2 requests) leaves the fd readable, which is all we need.
        unsafe {
            libc::write(self.event_fd.as_raw_fd(), (&one as *const u64).cast(), core::mem::size_of::<u64>());
        }
    }
}

/// A shareable stop request. Clones refer to the same request.
#[derive(Debug, Clone)]
pub struct StopSignal {
    inner: Arc<StopInner>,
}

impl StopSignal {
    /// A new, independent stop request (not connected to any signal). Useful for threads and
    /// tests; a process normally uses [`install_stop_handler`].
    pub fn new() -> Result<Self, StopSignalCreateError> {
        // SAFETY: plain syscall; the returned fd is checked and then owned.
        let fd = unsafe { libc::eventfd(0, libc::EFD_CLOEXEC | libc::EFD_NONBLOCK) };
        if fd < 0 {
            return Err(StopSignalCreateError::EventFd { errno: last_errno() });
        }
        // SAFETY: `fd` is a freshly created descriptor nobody else owns.
        let event_fd = unsafe { OwnedFd::from_raw_fd(fd) };
        Ok(Self {
            inner: Arc::new(StopInner { requested: AtomicBool::new(false), signal: AtomicI32::new(0), event_fd }),
        })
    }

    /// Requests a stop: every current and future wait on this signal returns `Woken::Stop`.
    pub fn request_stop(&self) {
        self.inner.request(0);
    }

    pub fn is_stop_requested(&self) -> bool {
        self.inner.requested.load(Ordering::SeqCst)
    }

    /// The signal (SIGINT, SIGTERM) that requested the stop, if a signal did.
    pub fn stop_signal_number(&self) -> Option<i32> {
        match self.inner.signal.load(Ordering::SeqCst) {
            0 => None,
            signal => Some(signal),
        }
    }

    /// The eventfd that becomes readable on a stop request, for an epoll set.
    pub fn as_raw_fd(&self) -> RawFd {
        self.inner.event_fd.as_raw_fd()
    }
}

static PROCESS_STOP: OnceLock<StopSignal> = OnceLock::new();
static INSTALL_LOCK: Mutex<bool> = Mutex::new(false);

extern "C" fn on_termination_signal(signal: libc::c_int) {
    // SAFETY: errno is thread-local; saving and restoring it keeps the interrupted code correct.
    let saved_errno = unsafe { *libc::__errno_location() };
    if let Some(stop) = PROCESS_STOP.get() {
        stop.inner.request(signal);
    }
    // SAFETY: see above.
    unsafe { *libc::__errno_location() = saved_errno };
}

/// Installs a SIGINT and SIGTERM handler (once per process; later calls return the same
/// signal) that requests a stop on the returned process-wide [`StopSignal`]. The handler uses
/// `SA_RESTART`, so other blocking calls are not interrupted; `epoll_wait` and
/// `clock_nanosleep` return EINTR regardless and the wait functions of this crate handle it.
///
/// Call it before any code that might install iceoryx2's own handlers (a `WaitSet` or
/// `Node::wait` on a node with signal handling enabled), which would replace this one.
pub fn install_stop_handler() -> Result<StopSignal, StopSignalCreateError> {
    let mut installed = INSTALL_LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    let stop = match PROCESS_STOP.get() {
        Some(stop) => stop.clone(),
        None => {
            let stop = StopSignal::new()?;
            PROCESS_STOP.get_or_init(|| stop).clone()
        }
    };
    if *installed {
        return Ok(stop);
    }
    for signal in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: a zeroed sigaction is a valid starting point; we set handler, mask and flags.
        let mut action: libc::sigaction = unsafe { core::mem::zeroed() };
        action.sa_sigaction = on_termination_signal as extern "C" fn(libc::c_int) as usize;
        action.sa_flags = libc::SA_RESTART;
        // SAFETY: `action.sa_mask` is a valid sigset_t.
        unsafe { libc::sigemptyset(&mut action.sa_mask) };
        // SAFETY: installs a handler that only touches atomics and write(2).
        let rc = unsafe { libc::sigaction(signal, &action, core::ptr::null_mut()) };
        if rc != 0 {
            return Err(StopSignalCreateError::SigAction { signal, errno: last_errno() });
        }
    }
    *installed = true;
    Ok(stop)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stop_request_is_shared_by_clones_and_sticky() {
        let stop = StopSignal::new().unwrap();
        let clone = stop.clone();
        assert!(!clone.is_stop_requested());
        stop.request_stop();
        assert!(clone.is_stop_requested());
        assert_eq!(clone.stop_signal_number(), None);
        stop.request_stop();
        assert!(stop.is_stop_requested());
    }

    #[test]
    fn independent_stop_signals_do_not_affect_each_other() {
        let first = StopSignal::new().unwrap();
        let second = StopSignal::new().unwrap();
        first.request_stop();
        assert!(!second.is_stop_requested());
        assert_ne!(first.as_raw_fd(), second.as_raw_fd());
    }
}
