//! The process's limits and capabilities, and what the kernel grants when asked: SCHED_FIFO, mlockall, pinning.

use stack_rt::RtSetupError;

use crate::item::{Item, MLOCKALL, PINNING, RLIMIT_MEMLOCK, RLIMIT_RTPRIO, SCHED_FIFO};
use crate::root::{Root, UNREADABLE_FIX};
use crate::target::{list_text, StackTarget};

/// A resource limit; `None` is unlimited.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limit {
    pub soft: Option<u64>,
    pub hard: Option<u64>,
}

/// The two limits the stack depends on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LimitKind {
    RtPrio,
    MemLock,
}

/// getrlimit of this process.
pub fn read_limit(kind: LimitKind) -> Result<Limit, String> {
    let mut rlim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    let (resource, name) = match kind {
        LimitKind::RtPrio => (libc::RLIMIT_RTPRIO, "RLIMIT_RTPRIO"),
        LimitKind::MemLock => (libc::RLIMIT_MEMLOCK, "RLIMIT_MEMLOCK"),
    };
    // SAFETY: `rlim` is a valid, writable rlimit.
    if unsafe { libc::getrlimit(resource, &mut rlim) } != 0 {
        return Err(format!("could not read {name}: getrlimit: {}", std::io::Error::last_os_error()));
    }
    // rlim_t is u64 on 64-bit Linux, u32 or u64 elsewhere.
    #[allow(clippy::unnecessary_cast)]
    let value = |v: libc::rlim_t| (v != libc::RLIM_INFINITY).then_some(v as u64);
    Ok(Limit { soft: value(rlim.rlim_cur), hard: value(rlim.rlim_max) })
}

/// CAP_IPC_LOCK: mlockall beyond RLIMIT_MEMLOCK.
pub const CAP_IPC_LOCK: u32 = 14;
/// CAP_SYS_NICE: SCHED_FIFO beyond RLIMIT_RTPRIO.
pub const CAP_SYS_NICE: u32 = 23;

/// This process's effective capabilities (`CapEff` of /proc/self/status).
pub fn read_capabilities(root: &Root) -> Result<u64, String> {
    const STATUS: &str = "/proc/self/status";
    let text = root.read(STATUS)?;
    let hex = text
        .lines()
        .find_map(|line| line.strip_prefix("CapEff:"))
        .ok_or_else(|| format!("could not read CapEff in {STATUS}"))?;
    u64::from_str_radix(hex.trim(), 16).map_err(|_| format!("could not read CapEff in {STATUS}: `{}`", hex.trim()))
}

fn has_capability(caps: &Result<u64, String>, cap: u32) -> Option<bool> {
    caps.as_ref().ok().map(|caps| caps & (1 << cap) != 0)
}

fn limit_text(value: Option<u64>, bytes: bool) -> String {
    match value {
        None => "unlimited".into(),
        Some(v) if bytes => bytes_text(v),
        Some(v) => v.to_string(),
    }
}

/// `8 MiB`, `1.5 GiB`, `64 KiB`, `512 B`.
pub(crate) fn bytes_text(v: u64) -> String {
    const UNITS: [(u64, &str); 3] = [(1 << 30, "GiB"), (1 << 20, "MiB"), (1 << 10, "KiB")];
    match UNITS.iter().find(|(size, _)| v >= *size) {
        Some((size, unit)) => {
            let text = format!("{:.1}", v as f64 / *size as f64);
            format!("{} {unit}", text.strip_suffix(".0").unwrap_or(&text))
        }
        None => format!("{v} B"),
    }
}

/// RLIMIT_RTPRIO: enough for the plant's priority, or CAP_SYS_NICE, passes; otherwise SCHED_FIFO is denied: FAIL.
pub fn check_rlimit_rtprio(limit: &Result<Limit, String>, caps: &Result<u64, String>, target: &StackTarget) -> Item {
    let limit = match limit {
        Ok(limit) => *limit,
        Err(error) => return Item::warn(RLIMIT_RTPRIO, error.clone(), UNREADABLE_FIX),
    };
    let needed = target.top_priority;
    let found = format!(
        "soft {}, hard {}; the stack needs {needed} (the plant's SCHED_FIFO priority)",
        limit_text(limit.soft, false),
        limit_text(limit.hard, false)
    );
    let enough = |v: Option<u64>| v.is_none_or(|v| v >= needed as u64);
    if has_capability(caps, CAP_SYS_NICE) == Some(true) {
        return Item::pass(RLIMIT_RTPRIO, format!("{found}; not needed: the process has CAP_SYS_NICE"));
    }
    if enough(limit.soft) {
        return Item::pass(RLIMIT_RTPRIO, found);
    }
    let caps_note = if caps.is_err() { "; capabilities unknown" } else { "; no CAP_SYS_NICE" };
    let fix = if enough(limit.hard) {
        format!("ulimit -r {needed} in the shell that starts the stack (the hard limit allows it)")
    } else {
        "add `USER - rtprio 99` to /etc/security/limits.d/99-realtime.conf and log in again \
         (systemd unit: LimitRTPRIO=99), or run as root"
            .to_owned()
    };
    Item::fail(RLIMIT_RTPRIO, format!("{found}{caps_note}: SCHED_FIFO {needed} is denied"), fix)
}

/// Below this RLIMIT_MEMLOCK (without CAP_IPC_LOCK) mlockall FAILs; at or above it, a finite limit WARNs.
pub const MEMLOCK_FAIL_BELOW: u64 = 1 << 30;

/// RLIMIT_MEMLOCK: unlimited, or CAP_IPC_LOCK, passes; a finite limit of 1 GiB or more warns (mlockall with
/// MCL_FUTURE fails once the process maps more); less fails.
pub fn check_rlimit_memlock(limit: &Result<Limit, String>, caps: &Result<u64, String>, target: &StackTarget) -> Item {
    let limit = match limit {
        Ok(limit) => *limit,
        Err(error) => return Item::warn(RLIMIT_MEMLOCK, error.clone(), UNREADABLE_FIX),
    };
    let found = format!("soft {}, hard {}", limit_text(limit.soft, true), limit_text(limit.hard, true));
    if !target.lock_memory {
        return Item::pass(RLIMIT_MEMLOCK, format!("{found}; not needed: stack.lock_memory = false"));
    }
    if has_capability(caps, CAP_IPC_LOCK) == Some(true) {
        return Item::pass(RLIMIT_MEMLOCK, format!("{found}; not needed: the process has CAP_IPC_LOCK"));
    }
    let Some(soft) = limit.soft else {
        return Item::pass(RLIMIT_MEMLOCK, found);
    };
    let fix = if limit.hard.is_none() {
        "ulimit -l unlimited in the shell that starts the stack (the hard limit allows it)".to_owned()
    } else {
        "add `USER - memlock unlimited` to /etc/security/limits.d/99-realtime.conf and log in again \
         (systemd unit: LimitMEMLOCK=infinity), or run as root"
            .to_owned()
    };
    let found = format!("{found}: mlockall(MCL_CURRENT|MCL_FUTURE) fails once a process maps more than that");
    if soft < MEMLOCK_FAIL_BELOW {
        Item::fail(RLIMIT_MEMLOCK, found, fix)
    } else {
        Item::warn(RLIMIT_MEMLOCK, found, fix)
    }
}

/// What a trial thread was granted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Grants {
    /// SCHED_FIFO at the plant's priority.
    pub fifo: Result<i32, RtSetupError>,
    /// mlockall (`None`: not asked, `stack.lock_memory = false`).
    pub memory: Option<Result<(), RtSetupError>>,
    /// Pinning to each of the stack's cores.
    pub pins: Vec<(usize, Result<(), RtSetupError>)>,
    /// The cores this process may run on.
    pub usable_cores: Vec<usize>,
}

/// Tries SCHED_FIFO at the plant's priority, mlockall (when the stack locks its memory) and pinning to each of
/// the stack's cores on a new thread, and undoes them: back to SCHED_OTHER, munlockall; the thread then ends,
/// and its pinning with it.
pub fn try_grants(target: &StackTarget) -> Result<Grants, String> {
    let target = target.clone();
    std::thread::Builder::new()
        .name("doctor-rt".into())
        .spawn(move || {
            let fifo = stack_rt::set_fifo_priority(target.top_priority).map(|()| target.top_priority);
            if fifo.is_ok() {
                let _ = stack_rt::set_normal_scheduling();
            }
            let memory = target.lock_memory.then(|| {
                let locked = stack_rt::lock_memory();
                if locked.is_ok() {
                    // SAFETY: plain syscall; it undoes the mlockall above.
                    unsafe { libc::munlockall() };
                }
                locked
            });
            let pins = target.cores.iter().map(|&core| (core, stack_rt::pin_current_thread(core))).collect();
            Grants { fifo, memory, pins, usable_cores: stack_rt::available_cores() }
        })
        .map_err(|e| format!("could not start the trial thread: {e}"))?
        .join()
        .map_err(|_| "the trial thread panicked".to_owned())
}

const FIFO_FIX: &str = "run as root, or add `USER - rtprio 99` to /etc/security/limits.d/99-realtime.conf \
     (systemd unit: LimitRTPRIO=99); as root under a cgroup with RT group scheduling, give the cgroup RT time \
     (cpu.rt_runtime_us)";

/// SCHED_FIFO at the plant's priority granted: PASS; denied: FAIL.
pub fn check_sched_fifo(grants: &Result<Grants, String>, target: &StackTarget) -> Item {
    let grants = match grants {
        Ok(grants) => grants,
        Err(error) => return Item::warn(SCHED_FIFO, error.clone(), "run supervisor doctor again"),
    };
    let range = format!("the stack runs at {}..={}", target.realtime_priority, target.top_priority);
    match &grants.fifo {
        Ok(priority) => Item::pass(SCHED_FIFO, format!("SCHED_FIFO {priority} granted and undone ({range})")),
        Err(error) => Item::fail(SCHED_FIFO, format!("{error} ({range})"), FIFO_FIX),
    }
}

/// mlockall granted (or not asked for): PASS; denied: FAIL.
pub fn check_mlockall(grants: &Result<Grants, String>) -> Item {
    let grants = match grants {
        Ok(grants) => grants,
        Err(error) => return Item::warn(MLOCKALL, error.clone(), "run supervisor doctor again"),
    };
    match &grants.memory {
        None => Item::pass(MLOCKALL, "not asked for: stack.lock_memory = false"),
        Some(Ok(())) => Item::pass(MLOCKALL, "mlockall(MCL_CURRENT|MCL_FUTURE) granted and undone"),
        Some(Err(error)) => {
            let fix = match error {
                RtSetupError::MemoryLockDenied { errno } if *errno == libc::ENOMEM => {
                    "add `USER - memlock unlimited` to /etc/security/limits.d/99-realtime.conf \
                     (systemd unit: LimitMEMLOCK=infinity), or run as root"
                }
                _ => "run as root, or give the binaries CAP_IPC_LOCK (setcap cap_ipc_lock+ep)",
            };
            Item::fail(MLOCKALL, error.to_string(), fix)
        }
    }
}

/// Pinning to every stack core granted: PASS; any denied: FAIL.
pub fn check_pinning(grants: &Result<Grants, String>, target: &StackTarget) -> Item {
    let grants = match grants {
        Ok(grants) => grants,
        Err(error) => return Item::warn(PINNING, error.clone(), "run supervisor doctor again"),
    };
    let denied: Vec<String> = grants.pins.iter().filter_map(|(_, r)| r.err()).map(|e| e.to_string()).collect();
    if denied.is_empty() {
        return Item::pass(PINNING, format!("core {} granted", target.cores_text()));
    }
    Item::fail(
        PINNING,
        format!("{} (this process may use core {})", denied.join("; "), list_text(&grants.usable_cores)),
        format!(
            "set [stack] cpu_plant, cpu_observer, cpu_controller and cpu_supervisor to usable cores ({}), or \
             widen the process's CPU set (taskset, the cgroup's cpuset.cpus)",
            list_text(&grants.usable_cores)
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::item::Verdict;
    use crate::root::testing::Fake;
    use crate::target::testing::target;

    /// (the limit, the capabilities, the verdict, a piece of `found`).
    type LimitCase<'a> = (Result<Limit, String>, &'a Result<u64, String>, Verdict, &'a str);

    #[test]
    fn limits_pass_when_enough_or_not_needed() {
        use Verdict::{Fail, Pass, Warn};
        let root_caps: Result<u64, String> = Ok(0x1ff_ffff_ffff);
        let no_caps: Result<u64, String> = Ok(0);
        let unknown: Result<u64, String> = Err("could not read /proc/self/status".into());
        let limit = |soft, hard| Ok(Limit { soft, hard });
        let t = target();
        let rtprio: [LimitCase; 6] = [
            (limit(Some(0), Some(0)), &root_caps, Pass, "CAP_SYS_NICE"),
            (limit(Some(99), Some(99)), &no_caps, Pass, "soft 99, hard 99"),
            (limit(None, None), &no_caps, Pass, "soft unlimited"),
            (limit(Some(0), Some(99)), &no_caps, Fail, "SCHED_FIFO 83 is denied"),
            (limit(Some(0), Some(0)), &unknown, Fail, "capabilities unknown"),
            (Err("could not read RLIMIT_RTPRIO: getrlimit: x".into()), &no_caps, Warn, "could not read RLIMIT_RTPRIO"),
        ];
        for (limit, caps, verdict, needle) in rtprio {
            let item = check_rlimit_rtprio(&limit, caps, &t);
            assert_eq!(item.verdict, verdict, "{limit:?} {caps:?}: {item:?}");
            assert!(item.found.contains(needle), "{item:?} lacks {needle:?}");
        }
        let item = check_rlimit_rtprio(&limit(Some(0), Some(99)), &no_caps, &t);
        assert!(item.fix.as_deref().is_some_and(|f| f.starts_with("ulimit -r 83")), "{item:?}");
        const MIB: u64 = 1 << 20;
        let memlock: [LimitCase; 5] = [
            (limit(Some(8 * MIB), Some(8 * MIB)), &root_caps, Pass, "CAP_IPC_LOCK"),
            (limit(None, None), &no_caps, Pass, "soft unlimited, hard unlimited"),
            (limit(Some(8 * MIB), Some(8 * MIB)), &no_caps, Fail, "soft 8 MiB"),
            (limit(Some(4096 * MIB), None), &no_caps, Warn, "soft 4 GiB, hard unlimited"),
            (Err("could not read RLIMIT_MEMLOCK: x".into()), &no_caps, Warn, "could not read"),
        ];
        for (limit, caps, verdict, needle) in memlock {
            let item = check_rlimit_memlock(&limit, caps, &t);
            assert_eq!(item.verdict, verdict, "{limit:?} {caps:?}: {item:?}");
            assert!(item.found.contains(needle), "{item:?} lacks {needle:?}");
        }
        let unlocked = StackTarget { lock_memory: false, ..t };
        assert_eq!(check_rlimit_memlock(&limit(Some(0), Some(0)), &no_caps, &unlocked).verdict, Pass);
        let fake = Fake::with(&[("/proc/self/status", "Name:\tx\nCapEff:\t0000000000800000\n")]);
        assert_eq!(read_capabilities(&fake.root()), Ok(1 << CAP_SYS_NICE));
    }

    #[test]
    fn granted_passes_and_denied_fails() {
        let t = target();
        let granted =
            Ok(Grants { fifo: Ok(83), memory: Some(Ok(())), pins: vec![(1, Ok(()))], usable_cores: vec![0, 1] });
        assert_eq!(check_sched_fifo(&granted, &t).verdict, Verdict::Pass);
        assert_eq!(check_mlockall(&granted).verdict, Verdict::Pass);
        assert_eq!(check_pinning(&granted, &t).verdict, Verdict::Pass);
        let denied = Ok(Grants {
            fifo: Err(RtSetupError::FifoDenied { priority: 83, errno: libc::EPERM }),
            memory: Some(Err(RtSetupError::MemoryLockDenied { errno: libc::ENOMEM })),
            pins: vec![(1, Err(RtSetupError::CoreNotAvailable { core: 1, n_cores: 1 }))],
            usable_cores: vec![0],
        });
        let cases = [
            (check_sched_fifo(&denied, &t), "SCHED_FIFO priority 83 denied", "rtprio"),
            (check_mlockall(&denied), "RLIMIT_MEMLOCK", "memlock unlimited"),
            (check_pinning(&denied, &t), "core 1 is not available", "usable cores (0)"),
        ];
        for (item, found, fix) in cases {
            assert_eq!(item.verdict, Verdict::Fail, "{item:?}");
            assert!(item.found.contains(found), "{item:?} lacks {found:?}");
            assert!(item.fix.as_deref().is_some_and(|f| f.contains(fix)), "{item:?} lacks {fix:?}");
        }
        let unasked = Ok(Grants { memory: None, ..granted.clone().unwrap() });
        assert!(check_mlockall(&unasked).found.contains("not asked for"));
        let failed: Result<Grants, String> = Err("could not start the trial thread: x".into());
        assert_eq!(check_sched_fifo(&failed, &t).verdict, Verdict::Warn);
    }

    #[test]
    fn the_trial_leaves_the_caller_as_it_was() {
        let core = *stack_rt::available_cores().first().expect("a usable core");
        let t = StackTarget { cores: vec![core], plant_core: core, lock_memory: false, ..target() };
        let grants = try_grants(&t).expect("the trial thread runs");
        assert_eq!(grants.pins.len(), 1);
        // SAFETY: plain syscall on the calling thread.
        assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_OTHER);
    }

    #[test]
    fn sizes_read_plainly() {
        let cases =
            [(8 << 20, "8 MiB"), (4 << 30, "4 GiB"), (3 << 29, "1.5 GiB"), (64 << 10, "64 KiB"), (512, "512 B")];
        for (bytes, text) in cases {
            assert_eq!(bytes_text(bytes), text);
        }
    }
}
