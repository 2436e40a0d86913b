//! The one blocking call of a process loop: an epoll set with the iceoryx2 listeners' file
//! descriptors, a timerfd armed with an absolute CLOCK_MONOTONIC deadline and the stop eventfd.
//!
//! iceoryx2's own timeouts (`Listener::timed_wait`, `WaitSet`) are rounded to kernel ticks or
//! to 1 ms; a timerfd is an hrtimer and wakes within the scheduling latency of the deadline.

use std::fmt;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};

use iceoryx2::port::listener::ListenerWaitError;
use iceoryx2::prelude::FileDescriptorBased;

use crate::clock::ns_to_timespec;
use crate::ipc::IpcListener;
use crate::signal::{errno_text, last_errno, StopSignal};

/// Most listeners one [`Waiter`] can hold.
pub const MAX_LISTENERS: usize = 16;

const TOKEN_STOP: u64 = u64::MAX;
const TOKEN_TIMER: u64 = u64::MAX - 1;

/// Identifies a listener attached to a [`Waiter`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ListenerId(u8);

impl ListenerId {
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// The listeners that received at least one notification in a wake-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ReadySet(u32);

impl ReadySet {
    pub fn contains(self, id: ListenerId) -> bool {
        self.0 & (1 << id.0) != 0
    }

    pub fn is_empty(self) -> bool {
        self.0 == 0
    }

    pub fn len(self) -> usize {
        self.0.count_ones() as usize
    }

    fn insert(&mut self, index: usize) {
        self.0 |= 1 << index;
    }
}

/// Why a wait returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Woken {
    /// At least one listener was notified (and has been drained). Receive from the subscribers.
    Event(ReadySet),
    /// The deadline passed and no notification arrived.
    Deadline,
    /// A stop was requested (signal or [`StopSignal::request_stop`]).
    Stop,
}

/// A syscall of the waiter failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaiterError {
    /// epoll_create1, timerfd_create or epoll_ctl failed with errno.
    Setup { call: &'static str, errno: i32 },
    /// More than [`MAX_LISTENERS`] listeners.
    TooManyListeners,
    /// timerfd_settime or epoll_wait failed with errno.
    Wait { call: &'static str, errno: i32 },
    /// Draining a listener failed.
    Drain(ListenerWaitError),
}

impl fmt::Display for WaiterError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Setup { call, errno } | Self::Wait { call, errno } => {
                write!(f, "{call}() failed: {}", errno_text(*errno))
            }
            Self::TooManyListeners => write!(f, "a waiter holds at most {MAX_LISTENERS} listeners"),
            Self::Drain(e) => write!(f, "draining an iceoryx2 listener failed: {e:?}"),
        }
    }
}

impl std::error::Error for WaiterError {}

/// Waits for notifications on its listeners, an absolute deadline, or a stop request.
/// Create it, attach the listeners, then call [`Waiter::wait_until`] in the loop; the wait
/// allocates nothing.
pub struct Waiter {
    epoll: OwnedFd,
    timer: OwnedFd,
    /// The timer of [`Waiter::sleep_until`], outside the epoll set.
    sleep_timer: OwnedFd,
    stop: StopSignal,
    listeners: Vec<IpcListener>,
    events: [libc::epoll_event; MAX_LISTENERS + 2],
    /// The deadline the timerfd is armed with and has not yet been seen to pass; 0 when disarmed.
    armed_ns: u64,
}

impl fmt::Debug for Waiter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Waiter")
            .field("epoll", &self.epoll)
            .field("timer", &self.timer)
            .field("n_listeners", &self.listeners.len())
            .finish()
    }
}

fn epoll_add(epoll: RawFd, fd: RawFd, token: u64) -> Result<(), WaiterError> {
    let mut event = libc::epoll_event { events: libc::EPOLLIN as u32, u64: token };
    // SAFETY: both descriptors are open; `event` is a valid epoll_event.
    if unsafe { libc::epoll_ctl(epoll, libc::EPOLL_CTL_ADD, fd, &mut event) } != 0 {
        return Err(WaiterError::Setup { call: "epoll_ctl", errno: last_errno() });
    }
    Ok(())
}

impl Waiter {
    /// A waiter that wakes on `stop`. Pass the process's [`crate::install_stop_handler`]
    /// signal, or a [`StopSignal::new`] for a thread or a test.
    pub fn new(stop: &StopSignal) -> Result<Self, WaiterError> {
        // SAFETY: plain syscalls; results are checked and then owned.
        let epoll = unsafe { libc::epoll_create1(libc::EPOLL_CLOEXEC) };
        if epoll < 0 {
            return Err(WaiterError::Setup { call: "epoll_create1", errno: last_errno() });
        }
        // SAFETY: fresh descriptor, owned from here on.
        let epoll = unsafe { OwnedFd::from_raw_fd(epoll) };
        // SAFETY: see above.
        let timer = unsafe { libc::timerfd_create(libc::CLOCK_MONOTONIC, libc::TFD_NONBLOCK | libc::TFD_CLOEXEC) };
        if timer < 0 {
            return Err(WaiterError::Setup { call: "timerfd_create", errno: last_errno() });
        }
        // SAFETY: fresh descriptor, owned from here on.
        let timer = unsafe { OwnedFd::from_raw_fd(timer) };
        // SAFETY: see above.
        let sleep_timer =
            unsafe { libc::timerfd_create(libc::CLOCK_MONOTONIC, libc::TFD_NONBLOCK | libc::TFD_CLOEXEC) };
        if sleep_timer < 0 {
            return Err(WaiterError::Setup { call: "timerfd_create", errno: last_errno() });
        }
        // SAFETY: fresh descriptor, owned from here on.
        let sleep_timer = unsafe { OwnedFd::from_raw_fd(sleep_timer) };
        epoll_add(epoll.as_raw_fd(), timer.as_raw_fd(), TOKEN_TIMER)?;
        epoll_add(epoll.as_raw_fd(), stop.as_raw_fd(), TOKEN_STOP)?;
        Ok(Self {
            epoll,
            timer,
            sleep_timer,
            stop: stop.clone(),
            listeners: Vec::with_capacity(MAX_LISTENERS),
            events: [libc::epoll_event { events: 0, u64: 0 }; MAX_LISTENERS + 2],
            armed_ns: 0,
        })
    }

    /// Adds `listener` (its unix-datagram socket fd) to the epoll set. The waiter owns it.
    pub fn attach(&mut self, listener: IpcListener) -> Result<ListenerId, WaiterError> {
        let index = self.listeners.len();
        if index >= MAX_LISTENERS {
            return Err(WaiterError::TooManyListeners);
        }
        // SAFETY: the fd stays open as long as the listener, which the waiter now owns and
        // drops after the epoll fd (field order), so epoll never refers to a closed fd we use.
        let fd = unsafe { listener.file_descriptor().native_handle() };
        epoll_add(self.epoll.as_raw_fd(), fd, index as u64)?;
        self.listeners.push(listener);
        Ok(ListenerId(index as u8))
    }

    pub fn listener(&self, id: ListenerId) -> &IpcListener {
        &self.listeners[id.index()]
    }

    pub fn stop_signal(&self) -> &StopSignal {
        &self.stop
    }

    /// Blocks until a listener is notified, the absolute CLOCK_MONOTONIC time `deadline_ns`
    /// passes, or a stop is requested. A deadline in the past returns `Deadline` at once unless
    /// a notification or stop is already pending. Priority: `Stop`, then `Event`, then
    /// `Deadline`. Notified listeners are drained before returning, so the next wait blocks
    /// until a new notification.
    ///
    /// Waiting again for the same deadline after an event does not touch the timer: on a VM
    /// every programming of the timer hardware is a costly exit to the hypervisor.
    pub fn wait_until(&mut self, deadline_ns: u64) -> Result<Woken, WaiterError> {
        // An all-zero it_value would disarm the timer; 1 ns is in the past just the same.
        self.arm_timer(deadline_ns.max(1))?;
        self.wait_impl()
    }

    /// Blocks until a listener is notified or a stop is requested.
    pub fn wait(&mut self) -> Result<Woken, WaiterError> {
        self.disarm()?;
        self.wait_impl()
    }

    /// Sleeps until the absolute CLOCK_MONOTONIC time `wake_ns` or a stop request, whatever the
    /// listeners receive meanwhile (their notifications stay pending for the next wait).
    ///
    /// `next_deadline_ns` arms the deadline of the next [`Waiter::wait_until`] now, after the sleep's
    /// own timer: a timer that is not the earliest on its core costs no reprogramming of the timer
    /// hardware (on a VM, an exit to the hypervisor), and the wait after the wake-up, when time
    /// counts, finds its deadline armed. A deadline still armed from the last wait is moved, not left
    /// to expire for nothing.
    pub fn sleep_until(&mut self, wake_ns: u64, next_deadline_ns: Option<u64>) -> Result<Woken, WaiterError> {
        set_timerfd(&self.sleep_timer, wake_ns.max(1))?;
        if let Some(deadline_ns) = next_deadline_ns {
            self.arm_timer(deadline_ns.max(1))?;
        }
        let mut fds = [
            libc::pollfd { fd: self.sleep_timer.as_raw_fd(), events: libc::POLLIN, revents: 0 },
            libc::pollfd { fd: self.stop.as_raw_fd(), events: libc::POLLIN, revents: 0 },
        ];
        loop {
            if self.stop.is_stop_requested() {
                return Ok(Woken::Stop);
            }
            // SAFETY: `fds` is a valid array of two pollfd.
            let n_ready = unsafe { libc::poll(fds.as_mut_ptr(), fds.len() as libc::nfds_t, -1) };
            if n_ready < 0 {
                let errno = last_errno();
                if errno == libc::EINTR {
                    continue;
                }
                return Err(WaiterError::Wait { call: "poll", errno });
            }
            if fds[1].revents != 0 {
                return Ok(Woken::Stop);
            }
            if fds[0].revents != 0 {
                read_expirations(&self.sleep_timer);
                return Ok(Woken::Deadline);
            }
        }
    }

    /// Disarms the deadline of the last [`Waiter::wait_until`], if it has not passed, so that it
    /// does not fire for nothing later. Call it when the wait is over and the time-critical work
    /// of the cycle is done.
    pub fn disarm(&mut self) -> Result<(), WaiterError> {
        if self.armed_ns != 0 {
            self.set_timer(0)?;
        }
        Ok(())
    }

    fn arm_timer(&mut self, deadline_ns: u64) -> Result<(), WaiterError> {
        if deadline_ns == self.armed_ns {
            return Ok(());
        }
        self.set_timer(deadline_ns)
    }

    fn set_timer(&mut self, deadline_ns: u64) -> Result<(), WaiterError> {
        let armed = set_timerfd(&self.timer, deadline_ns);
        self.armed_ns = if armed.is_ok() { deadline_ns } else { 0 };
        armed
    }

    fn wait_impl(&mut self) -> Result<Woken, WaiterError> {
        loop {
            if self.stop.is_stop_requested() {
                return Ok(Woken::Stop);
            }
            // SAFETY: `events` is a valid buffer of the given length.
            let n_ready = unsafe {
                libc::epoll_wait(
                    self.epoll.as_raw_fd(),
                    self.events.as_mut_ptr(),
                    self.events.len() as i32,
                    LOST_WAKE_UP_POLL_MS,
                )
            };
            if n_ready < 0 {
                let errno = last_errno();
                if errno == libc::EINTR {
                    continue;
                }
                return Err(WaiterError::Wait { call: "epoll_wait", errno });
            }
            let n_ready = n_ready as usize;
            if self.events[..n_ready].iter().any(|e| e.u64 == TOKEN_STOP) {
                return Ok(Woken::Stop);
            }
            let mut ready = ReadySet::default();
            let mut deadline_passed = false;
            for i in 0..n_ready {
                let token = self.events[i].u64;
                if token == TOKEN_TIMER {
                    deadline_passed = true;
                    self.clear_timer();
                } else if let Some(listener) = self.listeners.get(token as usize) {
                    if drain(listener)? > 0 {
                        ready.insert(token as usize);
                    }
                }
            }
            // A deadline that passed, or a long quiet wait, looks at every listener: a notification whose
            // wake-up datagram was lost (the socket was full) stays pending without the fd becoming readable.
            if ready.is_empty() && (deadline_passed || n_ready == 0) {
                for (token, listener) in self.listeners.iter().enumerate() {
                    if drain(listener)? > 0 {
                        ready.insert(token);
                    }
                }
            }
            if !ready.is_empty() {
                return Ok(Woken::Event(ready));
            }
            if deadline_passed {
                return Ok(Woken::Deadline);
            }
            // A datagram without a pending event (the notifier's datagram raced a drain):
            // nothing to report, wait again.
        }
    }

    fn clear_timer(&mut self) {
        self.armed_ns = 0;
        read_expirations(&self.timer);
    }
}

/// Arms `timer` for the absolute CLOCK_MONOTONIC time `deadline_ns` (0 disarms it).
fn set_timerfd(timer: &OwnedFd, deadline_ns: u64) -> Result<(), WaiterError> {
    let spec = libc::itimerspec {
        it_interval: libc::timespec { tv_sec: 0, tv_nsec: 0 },
        it_value: ns_to_timespec(deadline_ns),
    };
    // SAFETY: valid timerfd and itimerspec; the old value is not requested. Setting the timer also resets a
    // pending expiration count.
    let rc = unsafe { libc::timerfd_settime(timer.as_raw_fd(), libc::TFD_TIMER_ABSTIME, &spec, core::ptr::null_mut()) };
    if rc != 0 {
        return Err(WaiterError::Wait { call: "timerfd_settime", errno: last_errno() });
    }
    Ok(())
}

/// Reads (and so clears) the expirations of a non-blocking timerfd; none pending is fine.
fn read_expirations(timer: &OwnedFd) {
    let mut expirations: u64 = 0;
    // SAFETY: reads 8 bytes into a valid u64 from a non-blocking timerfd; EAGAIN is fine.
    unsafe {
        libc::read(timer.as_raw_fd(), (&mut expirations as *mut u64).cast(), core::mem::size_of::<u64>());
    }
}

/// How long a wait blocks before it looks at its listeners without a wake-up (ms): the time a lost wake-up costs.
const LOST_WAKE_UP_POLL_MS: i32 = 5;

/// Collects all pending notifications of `listener`; returns how many there were.
fn drain(listener: &IpcListener) -> Result<u64, WaiterError> {
    loop {
        match listener.try_wait(|_| {}) {
            Ok(count) => return Ok(count),
            Err(ListenerWaitError::InterruptSignal) => continue,
            Err(e) => return Err(WaiterError::Drain(e)),
        }
    }
}
