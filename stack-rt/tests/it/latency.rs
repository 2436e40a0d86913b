//! Measurements, printed and not asserted (timing belongs in reports, not in pass/fail).
//! Run alone for clean numbers:
//! `cargo test -p stack-rt --release --test it latency -- --nocapture --test-threads=1`

use std::sync::mpsc;
use std::thread;

use ipc_types::{Header, PlantState};
use stack_rt::{
    apply_rt, create_listener, create_node, monotonic_ns, set_normal_scheduling, sleep_until_ns, Inlet, Isolation,
    Outlet, RtRequest, SeqGate, StopSignal, Waiter, Woken, NS_PER_MS, NS_PER_S,
};

use crate::support;

const N_SAMPLES: u64 = 1000;

#[derive(Clone, Copy)]
struct Placement {
    label: &'static str,
    notifier: RtRequest,
    listener: RtRequest,
}

/// Results of one placement.
struct Measured {
    /// Per sample: from `sent_ns` (stamped just before send + notify) to the return of
    /// `wait_until` in the wake-up that delivered it.
    wake_ns: Vec<u64>,
    n_wake_ups: usize,
    /// Samples that were received in an earlier wake-up than their own notification's.
    n_early: usize,
    /// Samples overwritten in the subscriber's buffer before they were received.
    n_missed: u64,
    /// Longest time between two wake-ups, ns.
    max_gap_ns: u64,
}

/// One thread publishes a state on an absolute 1 ms grid (`Outlet::publish`: send, then
/// notify); the other waits in `Waiter::wait_until`, takes the time as soon as it returns and
/// then receives every queued sample. A sample carries its seq and send stamp, so a wake-up that
/// arrives after the next send is not mistaken for a fast one.
fn publish_to_wake(isolation: &Isolation, placement: Placement) -> Measured {
    let stop = StopSignal::new().unwrap();
    let (ready_tx, ready_rx) = mpsc::channel();
    let listener = {
        let (config, names, stop) = (isolation.config(), isolation.service_names(), stop.clone());
        thread::spawn(move || {
            let report = apply_rt(&placement.listener);
            for denial in report.denials() {
                eprintln!("warning: {denial}");
            }
            let node = create_node(&config, "latency-listener").unwrap();
            let mut inlet = Inlet::create(&node, &names.state(), SeqGate::new(1)).unwrap();
            let mut waiter = Waiter::new(&stop).unwrap();
            waiter.attach(create_listener(&node, &names.state().event).unwrap()).unwrap();
            ready_tx.send(()).unwrap();
            let mut wake_ns = Vec::with_capacity(N_SAMPLES as usize);
            let mut n_wake_ups = 0;
            let mut n_early = 0;
            let mut last_wake_ns = None;
            let mut max_gap_ns = 0;
            loop {
                match waiter.wait_until(monotonic_ns() + 5 * NS_PER_S).unwrap() {
                    Woken::Event(_) => {
                        let woke_ns = monotonic_ns();
                        n_wake_ups += 1;
                        if let Some(last) = last_wake_ns {
                            max_gap_ns = max_gap_ns.max(woke_ns - last);
                        }
                        last_wake_ns = Some(woke_ns);
                        while let Some(received) = inlet.receive().unwrap() {
                            // A sample sent after this wake-up (and so before its own) has no
                            // wake latency of its own.
                            match woke_ns.checked_sub(received.value.header.sent_ns) {
                                Some(latency) => wake_ns.push(latency),
                                None => n_early += 1,
                            }
                        }
                    }
                    Woken::Deadline => panic!("no notification within 5 s"),
                    Woken::Stop => break,
                }
            }
            let _ = set_normal_scheduling();
            let n_missed = inlet.gate().counts().missed;
            Measured { wake_ns, n_wake_ups, n_early, n_missed, max_gap_ns }
        })
    };
    ready_rx.recv().unwrap();
    let publisher = {
        let (config, names) = (isolation.config(), isolation.service_names());
        thread::spawn(move || {
            let _ = apply_rt(&placement.notifier);
            let node = create_node(&config, "latency-publisher").unwrap();
            let outlet = Outlet::create(&node, &names.state()).unwrap();
            let start = monotonic_ns() + 10 * NS_PER_MS;
            for k in 0..N_SAMPLES {
                let tick = start + k * NS_PER_MS;
                sleep_until_ns(tick);
                outlet
                    .publish(&PlantState { header: Header::new(1, k, tick), n_joints: 1, ..PlantState::default() })
                    .unwrap();
            }
            // Let the last wake-up land before stopping.
            sleep_until_ns(monotonic_ns() + 20 * NS_PER_MS);
            let _ = set_normal_scheduling();
        })
    };
    publisher.join().unwrap();
    stop.request_stop();
    listener.join().unwrap()
}

#[test]
fn measure_notify_to_epoll_wake_between_two_threads() {
    let isolation = support::isolation("latency");
    let cores = stack_rt::available_cores();
    let (core_a, core_b) = (cores[0], *cores.last().unwrap());
    let placements = [
        Placement { label: "SCHED_OTHER, unpinned", notifier: RtRequest::default(), listener: RtRequest::default() },
        Placement {
            label: "SCHED_FIFO 80, both pinned to one core",
            notifier: RtRequest { core: Some(core_a), fifo_priority: Some(80), lock_memory: false },
            listener: RtRequest { core: Some(core_a), fifo_priority: Some(80), lock_memory: false },
        },
        Placement {
            label: "SCHED_FIFO 80, pinned to different cores",
            notifier: RtRequest { core: Some(core_a), fifo_priority: Some(80), lock_memory: false },
            listener: RtRequest { core: Some(core_b), fifo_priority: Some(80), lock_memory: false },
        },
    ];
    for placement in placements {
        let measured = publish_to_wake(&isolation, placement);
        assert!(!measured.wake_ns.is_empty(), "no sample at all");
        let n_samples = measured.wake_ns.len();
        eprintln!(
            "{} ({} wake-ups for {} samples, {} received before their own wake-up, {} overwritten unread, longest gap between wake-ups {:.2} ms)",
            support::summary_us(
                &format!("publish+notify -> epoll wake at 1 kHz, {}", placement.label),
                measured.wake_ns
            ),
            measured.n_wake_ups,
            n_samples + measured.n_early,
            measured.n_early,
            measured.n_missed,
            measured.max_gap_ns as f64 / 1e6
        );
    }
    support::assert_clean(&isolation);
}
