//! Samples through the typed helpers, between threads of one process.

use std::sync::mpsc;
use std::thread;

use iceoryx2::service::builder::publish_subscribe::{PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError};
use ipc_types::{Checkpoint, Estimate, Header, PlantState, ProcessKind, PubSubQos, TopicSpec};
use stack_rt::{
    create_listener, create_node, create_subscriber, monotonic_ns, node_census, open_pubsub, Inlet, Outlet,
    PortCreateError, SeqCounts, SeqGate, StopSignal, Waiter, Woken, NS_PER_S,
};

use crate::support;

const RUN_ID: u64 = 0xC0FFEE;

fn state(run_id: u64, seq: u64) -> PlantState {
    PlantState {
        header: Header::new(run_id, seq, monotonic_ns()),
        n_joints: 3,
        position: ipc_types::joint_array(&[seq as f64, 1.0, 2.0]),
        ..PlantState::default()
    }
}

/// A plant thread sends states, an observer thread answers each with an estimate of the same
/// seq. Between the real states the plant also sends one of another run and one stale
/// duplicate, which the observer's inlet must drop and count.
#[test]
fn two_threads_ping_pong_through_outlet_inlet_and_waiter() {
    const N_CYCLES: u64 = 40;
    let isolation = support::isolation("pingpong");
    let stop = StopSignal::new().unwrap();
    let (ready_tx, ready_rx) = mpsc::channel();

    let observer = {
        let (config, names, stop) = (isolation.config(), isolation.service_names(), stop.clone());
        thread::spawn(move || {
            let node = create_node(&config, "observer").unwrap();
            let mut states = Inlet::create(&node, &names.state(), SeqGate::new(RUN_ID)).unwrap();
            let estimates = Outlet::create(&node, &names.estimate()).unwrap();
            let mut waiter = Waiter::new(&stop).unwrap();
            waiter.attach(create_listener(&node, &names.state().event).unwrap()).unwrap();
            ready_tx.send(()).unwrap();
            let mut seqs = Vec::new();
            loop {
                match waiter.wait_until(monotonic_ns() + 5 * NS_PER_S).unwrap() {
                    Woken::Event(_) => {
                        while let Some(received) = states.receive().unwrap() {
                            let state = received.value;
                            assert_eq!(state.position[0], state.header.seq as f64);
                            assert!(received.recv_ns >= state.header.sent_ns);
                            seqs.push(state.header.seq);
                            let estimate = Estimate {
                                header: Header::new(RUN_ID, state.header.seq, state.header.cycle_start_ns),
                                delta_hat: state.position,
                                state_recv_ns: received.recv_ns,
                                n_joints: 3,
                                ..Estimate::default()
                            };
                            estimates.publish(&estimate).unwrap();
                        }
                    }
                    Woken::Deadline => panic!("observer timed out after {seqs:?}"),
                    Woken::Stop => return (seqs, states.gate().counts()),
                }
            }
        })
    };

    ready_rx.recv().unwrap();
    let config = isolation.config();
    let names = isolation.service_names();
    let node = create_node(&config, "plant").unwrap();
    let states = Outlet::create(&node, &names.state()).unwrap();
    let mut estimates = Inlet::create(&node, &names.estimate(), SeqGate::new(RUN_ID)).unwrap();
    let mut waiter = Waiter::new(&StopSignal::new().unwrap()).unwrap();
    waiter.attach(create_listener(&node, &names.estimate().event).unwrap()).unwrap();

    for seq in 0..N_CYCLES {
        if seq > 0 {
            states.publish(&state(RUN_ID + 1, seq)).unwrap();
            states.publish(&state(RUN_ID, seq - 1)).unwrap();
        }
        let sent_ns = states.publish(&state(RUN_ID, seq)).unwrap();
        let estimate = loop {
            match waiter.wait_until(monotonic_ns() + 5 * NS_PER_S).unwrap() {
                Woken::Event(_) => {
                    if let Some(received) = estimates.receive().unwrap() {
                        break received.value;
                    }
                }
                other => panic!("plant waited for estimate {seq}: {other:?}"),
            }
        };
        assert_eq!(estimate.header.seq, seq);
        assert_eq!(estimate.delta_hat, ipc_types::joint_array(&[seq as f64, 1.0, 2.0]));
        assert!(estimate.state_recv_ns >= sent_ns);
    }
    stop.request_stop();
    let (seqs, counts) = observer.join().unwrap();
    assert_eq!(seqs, (0..N_CYCLES).collect::<Vec<_>>());
    assert_eq!(
        counts,
        SeqCounts {
            accepted: N_CYCLES,
            missed: 0,
            other_run: N_CYCLES - 1,
            stale: 0,
            duplicate: N_CYCLES - 1,
            ..SeqCounts::default()
        }
    );
    drop((waiter, estimates, states, node));
    support::assert_clean(&isolation);
}

/// The same service name under two configs (two prefixes) is two different services.
#[test]
fn different_prefixes_do_not_see_each_other() {
    let first = support::isolation("isoa");
    let second = support::isolation("isob");
    // Deliberately the same service names for both: only the config separates them.
    let names = first.service_names();
    let node_a = create_node(&first.config(), "a").unwrap();
    let node_b = create_node(&second.config(), "b").unwrap();
    let publisher_a = Outlet::create(&node_a, &names.state()).unwrap();
    let mut subscriber_a = Inlet::create(&node_a, &names.state(), SeqGate::new(RUN_ID)).unwrap();
    let mut subscriber_b = Inlet::create(&node_b, &names.state(), SeqGate::new(RUN_ID)).unwrap();
    publisher_a.publish(&state(RUN_ID, 1)).unwrap();

    assert_eq!(subscriber_a.receive().unwrap().map(|r| r.value.header.seq), Some(1));
    assert_eq!(subscriber_b.receive().unwrap(), None);
    let service_b = open_pubsub(&node_b, &names.state()).unwrap();
    use iceoryx2::prelude::PortFactory;
    assert_eq!(service_b.dynamic_config().number_of_publishers(), 0);
    assert_eq!(node_census(&first.config()).unwrap().alive, 1);
    assert_eq!(node_census(&second.config()).unwrap().alive, 1);

    drop((service_b, subscriber_b, subscriber_a, publisher_a, node_b, node_a));
    support::assert_clean(&first);
    support::assert_clean(&second);
}

/// History: a subscriber that connects late gets the newest sample, but only once the
/// publisher runs `update_connections()` (or sends); when the publisher is gone, a new
/// subscriber gets nothing: the history lived in the publisher.
#[test]
fn history_reaches_late_subscribers_only_through_a_live_publisher() {
    let isolation = support::isolation("history");
    let names = isolation.service_names();
    let spec = names.checkpoint(ProcessKind::Controller);
    assert_eq!(spec.qos.history_size, 1);
    let node = create_node(&isolation.config(), "history").unwrap();
    let checkpoint =
        |seq| Checkpoint::new(Header::new(RUN_ID, seq, 0), ProcessKind::Controller, 1, &[seq as f64]).unwrap();

    let outlet = Outlet::create(&node, &spec).unwrap();
    let early = create_subscriber(&node, &spec).unwrap();
    for seq in 1..=3 {
        outlet.publish(&checkpoint(seq)).unwrap();
    }
    // The early subscriber's buffer (CHECKPOINT_QOS: 4) holds all three, oldest first.
    let mut seen = Vec::new();
    while let Some(sample) = early.receive().unwrap() {
        seen.push(sample.payload().header.seq);
    }
    assert_eq!(seen, vec![1, 2, 3]);

    let late = create_subscriber(&node, &spec).unwrap();
    assert!(late.receive().unwrap().is_none(), "history arrives only via the publisher");
    outlet.update_connections().unwrap();
    assert_eq!(late.receive().unwrap().map(|s| s.payload().values()[0]), Some(3.0));
    assert!(late.receive().unwrap().is_none());

    outlet.publish(&checkpoint(4)).unwrap();
    drop(outlet);
    // A connected subscriber keeps what was delivered before the publisher went away ...
    assert_eq!(early.receive().unwrap().map(|s| s.payload().header.seq), Some(4));
    // ... but a subscriber created afterwards (a restarted process) finds nothing.
    let restarted = create_subscriber(&node, &spec).unwrap();
    assert!(restarted.receive().unwrap().is_none());

    drop((restarted, late, early, node));
    support::assert_clean(&isolation);
}

/// Opening a service with another payload type, or another overflow setting, fails.
#[test]
fn service_identity_is_checked_on_open() {
    let isolation = support::isolation("identity");
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "identity").unwrap();
    let _state = open_pubsub(&node, &names.state()).unwrap();

    let wrong_type: TopicSpec<Estimate> = {
        let mut spec = names.estimate();
        spec.name = names.state().name;
        spec
    };
    assert_eq!(
        open_pubsub(&node, &wrong_type).err(),
        Some(PortCreateError::PubSubService(PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            PublishSubscribeOpenError::IncompatibleTypes
        )))
    );

    let mut other_overflow = names.state();
    other_overflow.qos = PubSubQos { safe_overflow: false, ..other_overflow.qos };
    assert_eq!(
        open_pubsub(&node, &other_overflow).err(),
        Some(PortCreateError::PubSubService(PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
            PublishSubscribeOpenError::IncompatibleOverflowBehavior
        )))
    );

    // Asking for less than the service offers is fine: QoS values are minimums.
    let mut smaller = names.state();
    smaller.qos = PubSubQos { max_subscribers: 1, ..smaller.qos };
    assert!(open_pubsub(&node, &smaller).is_ok());

    drop((_state, node));
    support::assert_clean(&isolation);
}

/// The restart pattern for checkpoints: a long-lived process (the supervisor) keeps the newest
/// checkpoint of a child and offers it on the child's restore topic (history 1). A restarted
/// child subscribes there and gets it on the supervisor's next `update_connections()`.
#[test]
fn supervisor_relay_hands_the_last_checkpoint_to_a_restarted_process() {
    let isolation = support::isolation("relay");
    let names = isolation.service_names();
    let config = isolation.config();
    let checkpoint =
        |seq| Checkpoint::new(Header::new(RUN_ID, seq, 0), ProcessKind::Controller, 1, &[seq as f64, 0.5]).unwrap();

    let supervisor = create_node(&config, "supervisor").unwrap();
    let mut checkpoints =
        Inlet::create(&supervisor, &names.checkpoint(ProcessKind::Controller), SeqGate::new(RUN_ID)).unwrap();
    let restore = Outlet::create(&supervisor, &names.restore(ProcessKind::Controller)).unwrap();
    let mut newest = None;

    {
        let first_life = create_node(&config, "controller").unwrap();
        let outlet = Outlet::create(&first_life, &names.checkpoint(ProcessKind::Controller)).unwrap();
        for seq in 1..=5 {
            outlet.publish(&checkpoint(seq)).unwrap();
            if let Some(received) = checkpoints.receive_latest().unwrap() {
                newest = Some(received.value);
            }
        }
    } // The controller dies here.
    let newest = newest.expect("the supervisor saw checkpoints");
    restore.publish(&newest).unwrap();

    let second_life = create_node(&config, "controller").unwrap();
    let mut resume =
        Inlet::create(&second_life, &names.restore(ProcessKind::Controller), SeqGate::new(RUN_ID)).unwrap();
    assert_eq!(resume.receive().unwrap(), None, "nothing until the supervisor updates connections");
    restore.update_connections().unwrap();
    let resumed = resume.receive().unwrap().expect("the restore sample").value;
    assert_eq!((resumed.header.seq, resumed.values()), (5, &[5.0, 0.5][..]));

    // The restarted controller carries on where it left off, and the supervisor accepts it.
    let outlet = Outlet::create(&second_life, &names.checkpoint(ProcessKind::Controller)).unwrap();
    outlet.publish(&checkpoint(resumed.header.seq + 1)).unwrap();
    assert_eq!(checkpoints.receive().unwrap().map(|r| r.value.header.seq), Some(6));

    drop((outlet, resume, second_life, restore, checkpoints, supervisor));
    support::assert_clean(&isolation);
}

/// A warm-up sample wakes the listener, is dropped by the inlet without counting as another run's, is reported
/// once by `take_warmup`, and leaves the real seqs as they were.
#[test]
fn warm_up_samples_are_dropped_uncounted_and_reported_once() {
    let isolation = support::isolation("warmup");
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "warmup").unwrap();
    let outlet = Outlet::<PlantState>::create(&node, &names.state()).unwrap();
    let mut inlet = Inlet::<PlantState>::create(&node, &names.state(), SeqGate::new(RUN_ID)).unwrap();
    let mut waiter = Waiter::new(&StopSignal::new().unwrap()).unwrap();
    waiter.attach(create_listener(&node, &names.state().event).unwrap()).unwrap();

    outlet.publish_warmup(&state(RUN_ID, 5)).unwrap();
    assert!(matches!(waiter.wait_until(monotonic_ns() + NS_PER_S).unwrap(), Woken::Event(_)));
    assert!(inlet.receive().unwrap().is_none());
    assert!(inlet.take_warmup());
    assert!(!inlet.take_warmup(), "reported twice");
    outlet.publish(&state(RUN_ID, 0)).unwrap();
    assert_eq!(inlet.receive().unwrap().map(|r| r.value.header.seq), Some(0));
    let counts = inlet.gate().counts();
    assert_eq!((counts.warmup, counts.other_run, counts.accepted), (1, 0, 1));

    drop((waiter, inlet, outlet, node));
    support::assert_clean(&isolation);
}

/// Every layer of an inlet, in its order: a process outside the tree it trusts is dropped before anything else;
/// then a malformed sample, another run's, a stale, a duplicate and (on a grid) a future seq, each counted by
/// why, none of them moving the gate: the next real sample is taken.
#[test]
fn an_inlet_drops_each_kind_of_bad_sample_and_counts_it() {
    const PERIOD: u64 = 1_000_000;
    let isolation = support::isolation("layers");
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "layers").unwrap();
    let outlet = Outlet::<PlantState>::create(&node, &names.state()).unwrap();
    let mut inlet = Inlet::<PlantState>::create(&node, &names.state(), SeqGate::new(RUN_ID).on_grid(PERIOD)).unwrap();
    // A real run whose tick 100 is now.
    let origin = monotonic_ns() - 100 * PERIOD;
    let at = |seq: u64| PlantState { header: Header::new(RUN_ID, seq, origin + seq * PERIOD), ..state(RUN_ID, seq) };
    let bad = [
        PlantState { n_joints: 0, ..at(101) },
        PlantState { n_joints: 8, ..at(101) },
        PlantState { reserved: 1, ..at(101) },
        PlantState { applied_source: 99, ..at(101) },
        PlantState { flags: 1 << 31, ..at(101) },
        PlantState { position: [1.0; ipc_types::MAX_JOINTS], ..at(101) },
    ];
    outlet.publish(&at(100)).unwrap();
    for sample in &bad {
        outlet.publish(sample).unwrap();
    }
    outlet.publish(&PlantState { header: Header::new(RUN_ID + 1, 101, origin + 101 * PERIOD), ..at(101) }).unwrap();
    outlet.publish(&at(100)).unwrap();
    outlet.publish(&at(50)).unwrap();
    outlet.publish(&at(100_000)).unwrap();
    outlet.publish(&PlantState { header: Header::new(RUN_ID, u64::MAX, origin), ..at(101) }).unwrap();
    outlet.publish(&at(101)).unwrap();
    let mut seqs = Vec::new();
    while let Some(received) = inlet.receive().unwrap() {
        seqs.push(received.value.header.seq);
    }
    assert_eq!(seqs, [100, 101], "only the real samples are taken");
    let counts = inlet.gate().counts();
    assert_eq!(
        counts,
        SeqCounts {
            accepted: 2,
            malformed: bad.len() as u64,
            other_run: 1,
            duplicate: 1,
            stale: 1,
            future: 2,
            ..SeqCounts::default()
        }
    );

    // Trusting another process tree, the same samples are foreign: dropped before they are looked at.
    let mut foreign = Inlet::<PlantState>::create(&node, &names.state(), SeqGate::new(RUN_ID))
        .unwrap()
        .with_filter(stack_rt::PublisherFilter::tree_of(u32::MAX - 1));
    outlet.publish(&at(102)).unwrap();
    outlet.publish(&PlantState { n_joints: 0, ..at(103) }).unwrap();
    assert!(foreign.receive().unwrap().is_none());
    // Two samples, and the publisher's history sample if it came.
    let counts = foreign.gate().counts();
    assert!((2..=3).contains(&counts.foreign), "{counts:?}");
    assert_eq!(counts, SeqCounts { foreign: counts.foreign, ..SeqCounts::default() });
    assert_eq!(inlet.receive().unwrap().map(|r| r.value.header.seq), Some(102));

    drop((inlet, foreign, outlet, node));
    support::assert_clean(&isolation);
}
