//! Where a realtime run's threads may run: the chain and the gate on the stack's core, the supervisor's helper
//! threads off it. A helper thread on the chain's core costs the chain its wake-ups: on a kernel without
//! preemption a woken real-time task waits until the system call in progress on its core gives way. And where its
//! grid lies in time: the kernel's tick between the gate's deadline and the next pre-wake.

use std::time::{Duration, Instant};

use crate::support::{run_children, spawn_supervisor, stack_lock, GroupGuard, TempDir};

/// The cores of a `Cpus_allowed_list` value: `0`, `0-1`, `0,2-3`.
fn parse_core_list(list: &str) -> Vec<usize> {
    let mut cores = Vec::new();
    for part in list.trim().split(',').filter(|p| !p.is_empty()) {
        let bound = |s: &str| s.parse::<usize>().unwrap_or_else(|e| panic!("core `{s}` in `{list}`: {e}"));
        match part.split_once('-') {
            Some((first, last)) => cores.extend(bound(first)..=bound(last)),
            None => cores.push(bound(part)),
        }
    }
    cores
}

/// The cores a thread (or a process's main thread) may run on, from its `status` file.
fn allowed_cores(status_path: &std::path::Path) -> Vec<usize> {
    let status = std::fs::read_to_string(status_path).unwrap_or_else(|e| panic!("{}: {e}", status_path.display()));
    let line = status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .unwrap_or_else(|| panic!("{} has no Cpus_allowed_list", status_path.display()));
    parse_core_list(line)
}

/// Each thread of process `pid`: (name, tid, allowed cores).
fn threads(pid: u32) -> Vec<(String, u32, Vec<usize>)> {
    let dir = format!("/proc/{pid}/task");
    let mut found = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{dir}: {e}")).flatten() {
        let Some(tid) = entry.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        let Ok(name) = std::fs::read_to_string(entry.path().join("comm")) else { continue };
        found.push((name.trim().to_string(), tid, allowed_cores(&entry.path().join("status"))));
    }
    found
}

/// The cores this test process may use.
fn own_cores() -> Vec<usize> {
    allowed_cores(std::path::Path::new("/proc/self/status"))
}

/// Starts a realtime run of the default scenario, calls `look` with the supervisor's pid once the run has
/// started (every helper thread and child is up), then stops the run with SIGINT and checks that it ended well.
fn look_at_a_started_run<R>(name: &str, look: impl FnOnce(u32) -> R) -> R {
    let _stack = stack_lock();
    let tmp = TempDir::new(name);
    let out = tmp.join("run");
    // Stopped by SIGINT once looked at; the paper's reference drifts, so the run is given an end.
    let args = ["run", "--duration", "20", "--out", &out.display().to_string()];
    let running = spawn_supervisor(&tmp, "run", args, Duration::from_secs(60));
    let pid = running.pid();
    let _group = GroupGuard(pid);
    // The status thread writes status.json once a second, after every other helper thread has started. A stop
    // during start-up would fail the run.
    let until = Instant::now() + Duration::from_secs(30);
    while !out.join("status.json").is_file() || run_children(pid).len() < 3 {
        assert!(Instant::now() < until, "the run did not start within 30 s");
        std::thread::sleep(Duration::from_millis(50));
    }
    let seen = look(pid);
    running.signal(libc::SIGINT);
    running.finish().assert_success();
    seen
}

#[test]
fn a_core_list_is_read_in_every_form_the_kernel_writes() {
    assert_eq!(parse_core_list("1\n"), vec![1]);
    assert_eq!(parse_core_list("0-1"), vec![0, 1]);
    assert_eq!(parse_core_list("0,2-3"), vec![0, 2, 3]);
}

#[test]
fn the_supervisors_helper_threads_run_off_the_stacks_core_and_the_chain_on_it() {
    // The default scenario puts the whole chain on core 1; the helpers go to the first other core.
    const STACK_CORE: usize = 1;
    let cores = own_cores();
    assert!(cores.contains(&STACK_CORE), "this test needs core {STACK_CORE}; it may use {cores:?}");
    let helper = *cores.iter().find(|c| **c != STACK_CORE).expect("this test needs a second core for the helpers");
    let (pid, supervisor_threads, children) = look_at_a_started_run("placement", |pid| {
        let children: Vec<(String, Vec<usize>)> = run_children(pid)
            .into_iter()
            .map(|(child, name)| (name, allowed_cores(std::path::Path::new(&format!("/proc/{child}/status")))))
            .collect();
        (pid, threads(pid), children)
    });

    for helper_name in ["warden", "status", "recorder"] {
        let found: Vec<_> = supervisor_threads.iter().filter(|(name, ..)| name == helper_name).collect();
        assert_eq!(found.len(), 1, "one `{helper_name}` thread among {supervisor_threads:?}");
        assert_eq!(found[0].2, vec![helper], "the `{helper_name}` thread's cores");
    }
    let gate = supervisor_threads.iter().find(|(_, tid, _)| *tid == pid).expect("the gate's thread");
    assert_eq!(gate.2, vec![STACK_CORE], "the gate's thread ({}) cores", gate.0);
    let keeper = supervisor_threads.iter().find(|(name, ..)| name.starts_with("keep-core")).expect("the core keeper");
    assert_eq!(keeper.2, vec![STACK_CORE], "the core keeper's cores");
    assert_eq!(children.len(), 3, "{children:?}");
    for (name, allowed) in &children {
        assert_eq!(allowed, &vec![STACK_CORE], "{name}'s cores");
    }
}

/// The `--start-ns` the supervisor gave the plant of the run of `supervisor_pid`.
fn plant_start_ns(supervisor_pid: u32) -> Option<u64> {
    let (plant, _) = run_children(supervisor_pid).into_iter().find(|(_, name)| name.ends_with("plant-proc"))?;
    let cmdline = std::fs::read(format!("/proc/{plant}/cmdline")).ok()?;
    let args: Vec<&[u8]> = cmdline.split(|b| *b == 0).collect();
    let value = args.windows(2).find(|w| w[0] == b"--start-ns")?[1];
    std::str::from_utf8(value).ok()?.parse().ok()
}

#[test]
fn the_plants_grid_keeps_the_kernels_tick_out_of_the_busy_part_of_each_cycle() {
    // The kernel's tick falls on whole milliseconds; each cycle is busy from the plant's pre-wake to the gate's
    // budget. The default scenario runs at 1 kHz with the default deadlines.
    let settings = stack_rt::StackSettings::default();
    let (period_ns, before_ns, after_ns) =
        (1_000_000u64, settings.plant_pre_wake_us * 1000, settings.gate_budget_us * 1000);
    let start_ns = look_at_a_started_run("grid-placement", |pid| plant_start_ns(pid).expect("the plant's --start-ns"));
    // Where the next whole millisecond falls in its cycle, and how far it is from the busy parts on either side.
    let offset = (start_ns / 1_000_000 + 1) * 1_000_000 - start_ns;
    let offset = offset % period_ns;
    let clearance = (offset as i64 - after_ns as i64).min(period_ns as i64 - before_ns as i64 - offset as i64);
    let half_free = (period_ns - before_ns - after_ns) as i64 / 2;
    assert!(
        clearance >= half_free - 1_000,
        "tick 0 at {start_ns} ns puts the whole milliseconds {offset} ns after each tick, {clearance} ns clear of a \
         busy part from -{before_ns} to +{after_ns} ns (half the free part: {half_free} ns)"
    );
}
