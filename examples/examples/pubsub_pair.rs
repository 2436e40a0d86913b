//! An event-woken publisher/subscriber pair on the stack's own ports.
//!
//! The publisher sends a `PlantState` on an absolute 1 kHz grid; the subscriber blocks in a `Waiter` (epoll over
//! the topic's event listener plus a timerfd deadline) and is woken by each sample. It prints how many samples it
//! received and the latency from `sent_ns` (stamped by `Outlet::publish`) to `recv_ns` (stamped by
//! `Inlet::receive`).
//!
//! `cargo run --release -p examples --example pubsub_pair -- --samples 1000 --period-us 1000`

use std::sync::mpsc;
use std::thread;

use ipc_types::{Header, PlantState};
use stack_rt::{
    create_listener, create_node, monotonic_ns, sleep_until_ns, Inlet, Isolation, Outlet, SeqGate, StopSignal, Waiter,
    Woken, NS_PER_MS, NS_PER_S, NS_PER_US,
};

/// The run id stamped into every header; the subscriber's `SeqGate` drops samples of any other run.
const RUN_ID: u64 = 1;
/// The subscriber gives up when no sample arrives for this long.
const SILENCE_LIMIT_NS: u64 = 2 * NS_PER_S;

fn main() {
    let (samples, period_ns) = match parse_args(std::env::args().skip(1)) {
        Ok(args) => args,
        Err(message) => {
            eprintln!("pubsub_pair: {message}\nusage: pubsub_pair [--samples N] [--period-us US]");
            std::process::exit(2);
        }
    };
    if let Err(message) = run(samples, period_ns) {
        eprintln!("pubsub_pair: {message}");
        std::process::exit(1);
    }
}

fn parse_args(mut args: impl Iterator<Item = String>) -> Result<(u64, u64), String> {
    let (mut samples, mut period_us) = (1000u64, 1000u64);
    while let Some(flag) = args.next() {
        let target = match flag.as_str() {
            "--samples" => &mut samples,
            "--period-us" => &mut period_us,
            other => return Err(format!("unknown flag {other:?}")),
        };
        let value = args.next().ok_or(format!("{flag} needs a value"))?;
        *target = value.parse().map_err(|e| format!("{flag} {value:?}: {e}"))?;
        if *target == 0 {
            return Err(format!("{flag} must be at least 1"));
        }
    }
    Ok((samples, period_us * NS_PER_US))
}

fn run(samples: u64, period_ns: u64) -> Result<(), String> {
    // A fresh isolation per run: every shared-memory file, socket and service name carries its unique tag, so
    // two runs at the same time never see each other.
    let isolation = Isolation::unique("pubsub").map_err(|e| e.to_string())?;
    // iceoryx2's node and service files go below a root folder of the run's own on /dev/shm, removed at the end.
    let root = stack_rt::run_root(isolation.run_tag());
    let isolation = isolation.in_run_root().map_err(|e| e.to_string())?;
    println!("run tag: {}", isolation.run_tag());
    let stop = StopSignal::new().map_err(|e| format!("stop signal: {e:?}"))?;
    let (ready_tx, ready_rx) = mpsc::channel();

    // iceoryx2 ports are not Send: each thread creates its own node and ports from the (cloneable) config.
    let subscriber = {
        let (config, names, stop) = (isolation.config(), isolation.service_names(), stop.clone());
        thread::spawn(move || -> Result<Vec<u64>, String> {
            let node = create_node(&config, "subscriber").map_err(|e| e.to_string())?;
            let mut inlet = Inlet::create(&node, &names.state(), SeqGate::new(RUN_ID)).map_err(|e| e.to_string())?;
            let mut waiter = Waiter::new(&stop).map_err(|e| e.to_string())?;
            waiter
                .attach(create_listener(&node, &names.state().event).map_err(|e| e.to_string())?)
                .map_err(|e| e.to_string())?;
            let _ = ready_tx.send(());
            let mut latencies_ns = Vec::with_capacity(samples as usize);
            let mut last_seq = None;
            while last_seq != Some(samples - 1) {
                match waiter.wait_until(monotonic_ns() + SILENCE_LIMIT_NS).map_err(|e| e.to_string())? {
                    // The waiter drained the listener; take every sample queued since the last wake-up.
                    Woken::Event(_) => {
                        while let Some(received) = inlet.receive().map_err(|e| format!("receive: {e:?}"))? {
                            latencies_ns.push(received.recv_ns - received.value.header.sent_ns);
                            last_seq = Some(received.value.header.seq);
                        }
                    }
                    Woken::Deadline => break, // the publisher went quiet: report what arrived
                    Woken::Stop => break,
                }
            }
            Ok(latencies_ns)
        })
    };

    // The publisher starts once the subscriber exists, so the first sample already reaches it.
    ready_rx.recv().map_err(|_| "the subscriber failed to start")?;
    let published = publish(&isolation, samples, period_ns);
    if published.is_err() {
        stop.request_stop();
    }
    let received = subscriber.join().map_err(|_| "the subscriber panicked")?;
    // Every node is gone now: remove what iceoryx2 keeps per prefix on purpose (its management segment), so the
    // run leaves nothing in /dev/shm.
    let residue = stack_rt::remove_run_residue(&isolation.config());
    let _ = std::fs::remove_dir_all(&root);
    published?;
    let mut latencies_ns = received?;
    residue.map_err(|e| format!("cleaning up: {e}"))?;

    latencies_ns.sort_unstable();
    let us = |q: f64| {
        latencies_ns.get(((latencies_ns.len() as f64 - 1.0) * q).round() as usize).map_or(0.0, |&ns| ns as f64 / 1e3)
    };
    println!("received {} of {samples} samples", latencies_ns.len());
    println!("latency sent->recv: p50 {:.1} us, p99 {:.1} us, max {:.1} us", us(0.5), us(0.99), us(1.0));
    if latencies_ns.len() as u64 != samples {
        return Err(format!("{} samples were lost", samples - latencies_ns.len() as u64));
    }
    Ok(())
}

/// Sends `samples` states, sample k at `start + k * period` on the absolute grid (no drift: a late wake-up does
/// not push the later ticks back).
fn publish(isolation: &Isolation, samples: u64, period_ns: u64) -> Result<(), String> {
    let node = create_node(&isolation.config(), "publisher").map_err(|e| e.to_string())?;
    let outlet = Outlet::create(&node, &isolation.service_names().state()).map_err(|e| e.to_string())?;
    // A warm-up sample maps the segment and connects the notifier now, not in the first measured cycle; the
    // subscriber's inlet drops it uncounted.
    outlet.publish_warmup(&PlantState::default()).map_err(|e| e.to_string())?;
    let start_ns = monotonic_ns() + 10 * NS_PER_MS;
    for seq in 0..samples {
        let tick_ns = start_ns + seq * period_ns;
        sleep_until_ns(tick_ns);
        let state = PlantState { header: Header::new(RUN_ID, seq, tick_ns), n_joints: 1, ..PlantState::default() };
        outlet.publish(&state).map_err(|e| format!("publishing {seq}: {e}"))?;
    }
    Ok(())
}
