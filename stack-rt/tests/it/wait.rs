//! The Waiter: deadlines, events, stop, several listeners, no allocation.

use std::sync::mpsc;
use std::thread;

use ipc_types::{Header, PlantState};
use stack_rt::{
    create_listener, create_node, create_notifier, monotonic_ns, sleep_until_ns, Inlet, Outlet, SeqGate, StopSignal,
    Waiter, Woken, NS_PER_MS, NS_PER_S, NS_PER_US,
};

use crate::{alloc_count, support};

#[test]
fn deadline_passes_when_nothing_arrives() {
    let isolation = support::isolation("deadline");
    let node = create_node(&isolation.config(), "waiter").unwrap();
    let mut waiter = Waiter::new(&StopSignal::new().unwrap()).unwrap();
    waiter.attach(create_listener(&node, &isolation.service_names().state().event).unwrap()).unwrap();

    let mut lateness_ns = Vec::new();
    for timeout_ns in [200 * NS_PER_US, NS_PER_MS, 3 * NS_PER_MS] {
        for _ in 0..5 {
            let deadline = monotonic_ns() + timeout_ns;
            assert_eq!(waiter.wait_until(deadline).unwrap(), Woken::Deadline);
            let now = monotonic_ns();
            assert!(now >= deadline, "woke {} ns early", deadline - now);
            lateness_ns.push(now - deadline);
        }
    }
    // A deadline in the past returns at once, also right after another deadline.
    assert_eq!(waiter.wait_until(monotonic_ns() - NS_PER_MS).unwrap(), Woken::Deadline);
    assert_eq!(waiter.wait_until(0).unwrap(), Woken::Deadline);
    eprintln!("{}", support::summary_us("timerfd deadline lateness (SCHED_OTHER)", lateness_ns));

    drop((waiter, node));
    support::assert_clean(&isolation);
}

#[test]
fn event_before_the_deadline_wakes_with_event() {
    let isolation = support::isolation("event");
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "listener").unwrap();
    let mut waiter = Waiter::new(&StopSignal::new().unwrap()).unwrap();
    let id = waiter.attach(create_listener(&node, &names.state().event).unwrap()).unwrap();

    let (go_tx, go_rx) = mpsc::channel::<u64>();
    let notifier = {
        let (config, spec) = (isolation.config(), names.state().event);
        thread::spawn(move || {
            let node = create_node(&config, "notifier").unwrap();
            let notifier = create_notifier(&node, &spec).unwrap();
            while let Ok(at_ns) = go_rx.recv() {
                sleep_until_ns(at_ns);
                notifier.notify().unwrap();
            }
        })
    };

    for _ in 0..5 {
        let start = monotonic_ns();
        go_tx.send(start + 2 * NS_PER_MS).unwrap();
        let deadline = start + 2 * NS_PER_S;
        match waiter.wait_until(deadline).unwrap() {
            Woken::Event(ready) => {
                assert!(ready.contains(id));
                assert_eq!(ready.len(), 1);
            }
            other => panic!("expected an event, got {other:?}"),
        }
        let now = monotonic_ns();
        assert!(now >= start + 2 * NS_PER_MS && now < deadline);
        // The listener was drained: with nothing new, the next short wait hits its deadline.
        assert_eq!(waiter.wait_until(monotonic_ns() + NS_PER_MS).unwrap(), Woken::Deadline);
    }
    drop(go_tx);
    notifier.join().unwrap();

    drop((waiter, node));
    support::assert_clean(&isolation);
}

#[test]
fn several_notifications_are_drained_in_one_wake_up() {
    let isolation = support::isolation("drain");
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "drain").unwrap();
    let notifier = create_notifier(&node, &names.state().event).unwrap();
    let mut waiter = Waiter::new(&StopSignal::new().unwrap()).unwrap();
    waiter.attach(create_listener(&node, &names.state().event).unwrap()).unwrap();
    for _ in 0..5 {
        notifier.notify().unwrap();
    }
    assert!(matches!(waiter.wait_until(monotonic_ns() + NS_PER_S).unwrap(), Woken::Event(_)));
    assert_eq!(waiter.wait_until(monotonic_ns() + NS_PER_MS).unwrap(), Woken::Deadline);

    drop((waiter, notifier, node));
    support::assert_clean(&isolation);
}

#[test]
fn ready_set_names_the_notified_listeners() {
    let isolation = support::isolation("ready");
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "ready").unwrap();
    let state_notifier = create_notifier(&node, &names.state().event).unwrap();
    let estimate_notifier = create_notifier(&node, &names.estimate().event).unwrap();
    let mut waiter = Waiter::new(&StopSignal::new().unwrap()).unwrap();
    let state_id = waiter.attach(create_listener(&node, &names.state().event).unwrap()).unwrap();
    let estimate_id = waiter.attach(create_listener(&node, &names.estimate().event).unwrap()).unwrap();

    let deadline = monotonic_ns() + NS_PER_S;
    estimate_notifier.notify().unwrap();
    let Woken::Event(ready) = waiter.wait_until(deadline).unwrap() else { panic!("no event") };
    assert!(ready.contains(estimate_id) && !ready.contains(state_id));

    state_notifier.notify().unwrap();
    estimate_notifier.notify().unwrap();
    let Woken::Event(ready) = waiter.wait_until(deadline).unwrap() else { panic!("no event") };
    assert!(ready.contains(estimate_id) && ready.contains(state_id));

    drop((waiter, estimate_notifier, state_notifier, node));
    support::assert_clean(&isolation);
}

#[test]
fn stop_wakes_an_infinite_wait_and_stays() {
    let isolation = support::isolation("stop");
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "stop").unwrap();
    let stop = StopSignal::new().unwrap();
    let mut waiter = Waiter::new(&stop).unwrap();
    waiter.attach(create_listener(&node, &names.state().event).unwrap()).unwrap();

    let stopper = {
        let stop = stop.clone();
        thread::spawn(move || {
            sleep_until_ns(monotonic_ns() + 5 * NS_PER_MS);
            stop.request_stop();
        })
    };
    assert_eq!(waiter.wait().unwrap(), Woken::Stop);
    stopper.join().unwrap();
    // Sticky, and it wins over a pending notification and a passed deadline.
    let notifier = create_notifier(&node, &names.state().event).unwrap();
    notifier.notify().unwrap();
    assert_eq!(waiter.wait_until(0).unwrap(), Woken::Stop);
    assert_eq!(waiter.wait().unwrap(), Woken::Stop);

    drop((notifier, waiter, node));
    support::assert_clean(&isolation);
}

/// After warm-up, `wait_until` (event and deadline paths) and `Inlet::receive` allocate nothing on the calling
/// thread, and `Outlet::publish` allocates exactly what iceoryx2's loan does and nothing of its own.
/// Heap allocations iceoryx2 0.10 makes in `Publisher::loan_uninit`.
const ICEORYX2_ALLOCATIONS_PER_LOAN: u64 = 1;

#[test]
fn wait_and_receive_do_not_allocate() {
    let isolation = support::isolation("alloc");
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "alloc").unwrap();
    let outlet = Outlet::create(&node, &names.state()).unwrap();
    let mut inlet = Inlet::create(&node, &names.state(), SeqGate::new(1)).unwrap();
    let mut waiter = Waiter::new(&StopSignal::new().unwrap()).unwrap();
    waiter.attach(create_listener(&node, &names.state().event).unwrap()).unwrap();

    let mut cycle = |seq: u64, counts: &mut [u64; 3]| {
        let state = PlantState { header: Header::new(1, seq, monotonic_ns()), n_joints: 1, ..PlantState::default() };
        let before = alloc_count::allocations();
        outlet.publish(&state).unwrap();
        let after_publish = alloc_count::allocations();
        let woken = waiter.wait_until(monotonic_ns() + NS_PER_S).unwrap();
        let deadline = waiter.wait_until(monotonic_ns() + 50 * NS_PER_US).unwrap();
        let after_wait = alloc_count::allocations();
        let received = inlet.receive().unwrap();
        let after_receive = alloc_count::allocations();
        assert!(matches!(woken, Woken::Event(_)));
        assert_eq!(deadline, Woken::Deadline);
        assert_eq!(received.map(|r| r.value.header.seq), Some(seq));
        counts[0] += after_publish - before;
        counts[1] += after_wait - after_publish;
        counts[2] += after_receive - after_wait;
    };
    let mut warm_up = [0; 3];
    for seq in 0..10 {
        cycle(seq, &mut warm_up);
    }
    const N: u64 = 200;
    let mut counts = [0; 3];
    for seq in 10..10 + N {
        cycle(seq, &mut counts);
    }
    eprintln!(
        "allocations per cycle after warm-up: publish {:.2}, wait_until x2 {:.2}, receive {:.2}",
        counts[0] as f64 / N as f64,
        counts[1] as f64 / N as f64,
        counts[2] as f64 / N as f64
    );
    // iceoryx2 0.10 allocates the shared state of every loaned sample (one small Arc, freed when the sample is
    // sent); its loan API offers no way around it. The stack's own publish path adds nothing to that.
    assert_eq!(counts[0], N * ICEORYX2_ALLOCATIONS_PER_LOAN, "Outlet::publish allocated beyond iceoryx2's loan");
    assert_eq!(counts[1], 0, "Waiter::wait_until allocated");
    assert_eq!(counts[2], 0, "Inlet::receive allocated");

    drop((waiter, inlet, outlet, node));
    support::assert_clean(&isolation);
}

/// The armed deadline survives an event: waiting again for the same deadline still ends at it (the timer is
/// not re-armed, and not lost), and `disarm` leaves a later deadline-free wait to the events alone.
#[test]
fn same_deadline_after_an_event_still_ends_at_the_deadline() {
    let isolation = support::isolation("rearm");
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "rearm").unwrap();
    let notifier = create_notifier(&node, &names.state().event).unwrap();
    let mut waiter = Waiter::new(&StopSignal::new().unwrap()).unwrap();
    waiter.attach(create_listener(&node, &names.state().event).unwrap()).unwrap();

    let deadline = monotonic_ns() + 20 * NS_PER_MS;
    notifier.notify().unwrap();
    assert!(matches!(waiter.wait_until(deadline).unwrap(), Woken::Event(_)));
    assert_eq!(waiter.wait_until(deadline).unwrap(), Woken::Deadline);
    assert!(monotonic_ns() >= deadline);
    // Expired and read: the same deadline again is in the past and returns at once.
    assert_eq!(waiter.wait_until(deadline).unwrap(), Woken::Deadline);

    // Disarmed before it passes, a deadline does not wake a later `wait`; an event does.
    let soon = monotonic_ns() + 3 * NS_PER_MS;
    notifier.notify().unwrap();
    assert!(matches!(waiter.wait_until(soon).unwrap(), Woken::Event(_)));
    waiter.disarm().unwrap();
    let sender = {
        let (config, spec) = (isolation.config(), names.state().event);
        thread::spawn(move || {
            let node = create_node(&config, "late-notifier").unwrap();
            let notifier = create_notifier(&node, &spec).unwrap();
            sleep_until_ns(soon + 10 * NS_PER_MS);
            notifier.notify().unwrap();
        })
    };
    assert!(matches!(waiter.wait().unwrap(), Woken::Event(_)));
    assert!(monotonic_ns() >= soon + 10 * NS_PER_MS, "woke before the notification");
    sender.join().unwrap();

    drop((waiter, notifier, node));
    support::assert_clean(&isolation);
}

/// `sleep_until` ends at its deadline whatever the listeners receive meanwhile, keeps their notifications
/// for the next wait, and ends at once on a stop.
#[test]
fn sleep_until_ignores_events_and_keeps_them() {
    let isolation = support::isolation("sleep");
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "sleeper").unwrap();
    let notifier = create_notifier(&node, &names.state().event).unwrap();
    let stop = StopSignal::new().unwrap();
    let mut waiter = Waiter::new(&stop).unwrap();
    let id = waiter.attach(create_listener(&node, &names.state().event).unwrap()).unwrap();

    // A deadline still armed from a wait is moved by the sleep.
    notifier.notify().unwrap();
    assert!(matches!(waiter.wait_until(monotonic_ns() + NS_PER_MS).unwrap(), Woken::Event(_)));
    notifier.notify().unwrap();
    let deadline = monotonic_ns() + 5 * NS_PER_MS;
    let next_deadline = deadline + 3 * NS_PER_MS;
    assert_eq!(waiter.sleep_until(deadline, Some(next_deadline)).unwrap(), Woken::Deadline);
    assert!(monotonic_ns() >= deadline);
    let Woken::Event(ready) = waiter.wait_until(monotonic_ns() + NS_PER_S).unwrap() else { panic!("no event") };
    assert!(ready.contains(id), "the notification sent during the sleep was lost");
    // The deadline armed with the sleep ends the next wait.
    assert_eq!(waiter.wait_until(next_deadline).unwrap(), Woken::Deadline);
    assert!(monotonic_ns() >= next_deadline);
    // A deadline in the past returns at once.
    assert_eq!(waiter.sleep_until(monotonic_ns() - NS_PER_MS, None).unwrap(), Woken::Deadline);

    stop.request_stop();
    let started = monotonic_ns();
    assert_eq!(waiter.sleep_until(started + 5 * NS_PER_S, None).unwrap(), Woken::Stop);
    assert!(monotonic_ns() - started < NS_PER_S);

    drop((waiter, notifier, node));
    support::assert_clean(&isolation);
}

/// A notification whose wake-up never reaches the listener's socket (a flood filled it, and the notifier's
/// datagram was lost while the event stayed pending) still ends a wait: the waiter looks at its listeners when
/// a deadline passes and every few milliseconds of an open-ended wait, so a lost wake-up costs that much, once,
/// instead of blocking forever.
#[test]
fn a_notification_whose_wake_up_was_lost_still_ends_the_wait() {
    use iceoryx2::prelude::FileDescriptorBased;
    let isolation = support::isolation("lostwake");
    let node = create_node(&isolation.config(), "waiter").unwrap();
    let event = isolation.service_names().state().event;
    let listener = create_listener(&node, &event).unwrap();
    // SAFETY: the listener's own socket, read below only to take its datagrams away.
    let fd = unsafe { listener.file_descriptor().native_handle() };
    let mut waiter = Waiter::new(&StopSignal::new().unwrap()).unwrap();
    waiter.attach(listener).unwrap();
    let notifier = create_notifier(&node, &event).unwrap();
    let steal_datagrams = || {
        let mut buffer = [0u8; 256];
        let mut stolen = 0;
        // SAFETY: non-blocking reads into a valid buffer from the listener's socket.
        while unsafe { libc::recv(fd, buffer.as_mut_ptr().cast(), buffer.len(), libc::MSG_DONTWAIT) } >= 0 {
            stolen += 1;
        }
        stolen
    };
    for open_ended in [false, true] {
        notifier.notify().unwrap();
        assert!(steal_datagrams() > 0, "the notification sent a datagram");
        let started = monotonic_ns();
        let woken = if open_ended { waiter.wait().unwrap() } else { waiter.wait_until(started + NS_PER_MS).unwrap() };
        assert!(matches!(woken, Woken::Event(_)), "open-ended {open_ended}: {woken:?}");
        assert!(monotonic_ns() - started < NS_PER_S, "open-ended {open_ended}: it took a second");
    }
    drop((waiter, notifier, node));
    support::assert_clean(&isolation);
}
