//! Fault-episode analysis: what each injected fault did, measured from the record after the run.

use std::sync::atomic::Ordering;

use control_core::metrics::{CycleRecord, FLAG_DEGRADED};
use control_core::safety::CommandSource;
use ipc_types::ProcessKind;
use stack_rt::NS_PER_MS;

use super::children::Shared;
use super::inject::{FaultAction, Injection};
use super::record::{CycleTiming, FaultEpisode};

/// Measures each injected fault from the record: detection, hold, restart, resume and the largest error.
///
/// A cycle is affected by a fault on the controller or the plant when it was held; by a fault on the observer when
/// the controller ran degraded (the design keeps control going on the last estimate) or it was held.
pub(super) fn fault_episodes(
    injections: &[Injection],
    records: &[CycleRecord],
    timings: &[CycleTiming],
    shared: &Shared,
    dt: f64,
) -> Vec<FaultEpisode> {
    injections
        .iter()
        .enumerate()
        .map(|(idx, injection)| {
            let start = records.iter().position(|r| r.seq >= injection.at_seq).unwrap_or(records.len());
            let next_at = injections.iter().skip(idx + 1).map(|i| i.at_seq).min().unwrap_or(u64::MAX);
            let stop = records.iter().position(|r| r.seq >= next_at).unwrap_or(records.len());
            let injected_ns = match injection.action {
                FaultAction::Kill | FaultAction::Stall => shared.injected_ns[idx].load(Ordering::Acquire),
                FaultAction::Nan | FaultAction::Late => timings.get(start).map_or(0, |t| t.tick_ns),
            };
            // An in-band fault shows in its own cycle or not at all.
            let stop = match injection.action {
                FaultAction::Nan | FaultAction::Late => stop.min(start + 2),
                FaultAction::Kill | FaultAction::Stall => stop,
            };
            let since = |ns: u64| (ns > injected_ns && injected_ns != 0).then(|| (ns - injected_ns) as f64);
            let affected = |i: usize| {
                let r = &records[i];
                r.source.is_fallback() || (injection.target == ProcessKind::Observer && r.flags & FLAG_DEGRADED != 0)
            };
            let healthy =
                |i: usize| records[i].source == CommandSource::Controller && records[i].flags & FLAG_DEGRADED == 0;
            // Cycles that began before the injection cannot show its effect (a stall may hit mid-cycle).
            let first = (start..stop).find(|&i| affected(i) && timings[i].tick_ns + NS_PER_MS >= injected_ns);
            let first_hold =
                (start..stop).find(|&i| records[i].source.is_hold() && timings[i].tick_ns + NS_PER_MS >= injected_ns);
            let respawn_ns = shared.injection_respawn_ns[idx].load(Ordering::Acquire);
            let resume = match (injection.action, injection.target) {
                // A resumed plant: the first cycle it ticks after its restart with the controller in charge.
                (FaultAction::Kill, ProcessKind::Plant) => {
                    (start..stop).find(|&i| timings[i].tick_ns > respawn_ns && respawn_ns > injected_ns && healthy(i))
                }
                _ => first.and_then(|f| (f..stop).find(|&i| healthy(i))),
            };
            // Detected when the gate first decided differently because of the fault (hold, or degraded control).
            let detect_ns = first.map(|i| timings[i].actuator_sent_ns);
            let end = resume.unwrap_or(stop);
            // The plant being dead, nothing is gated: the arm (simulated) stands still until the plant is back.
            let first_hold = first_hold.filter(|&i| i <= end && injection.target != ProcessKind::Plant);
            let max_error =
                records[start.min(end)..end].iter().map(|r| r.position_error().amax()).fold(0.0f64, f64::max);
            FaultEpisode {
                kind: injection.action.name().into(),
                target: injection.target.as_str().into(),
                at_s: injection.at_seq as f64 * dt,
                detect_us: detect_ns.and_then(since).map(|v| v / 1e3),
                // The hold reached the plant (or, if the gate's command did not, the plant held on its own).
                hold_us: first_hold
                    .and_then(|i| {
                        let t = &timings[i];
                        since(if t.plant_command_recv_ns != 0 { t.plant_command_recv_ns } else { t.actuator_sent_ns })
                    })
                    .map(|v| v / 1e3),
                restart_ms: (injection.action == FaultAction::Kill)
                    .then(|| since(respawn_ns))
                    .flatten()
                    .map(|v| v / 1e6),
                resume_ms: resume.and_then(|i| since(timings[i].actuator_sent_ns)).map(|v| v / 1e6),
                hold_cycles: (start..end).filter(|&i| records[i].source.is_hold()).count() as u64,
                max_error_rad: max_error,
                cycles: start.min(end)..end,
            }
        })
        .collect()
}
