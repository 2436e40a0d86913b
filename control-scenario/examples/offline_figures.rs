//! Prints the control figures of every controller on both presets (no files written).
//! `cargo run --release -p control-core --example offline_figures`

use control_scenario::scenario::{ControllerKind, ObserverKind, Scenario};
use control_scenario::sim::run_offline;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    for preset in ["paper", "tuned"] {
        let scenario = Scenario::preset(preset)?;
        for controller in ControllerKind::ALL {
            let s = scenario.with_laws(controller, ObserverKind::Usosmo);
            let started = std::time::Instant::now();
            let run = run_offline(&s, &control_scenario::sim::default_options(&s))?;
            let f = &run.figures;
            println!(
                "{preset:>5} {:>6}: joint RMSE {:.3e} {:.3e} {:.3e} | xyz {:.3e} {:.3e} {:.3e} | violations {} | holds {} | rearm {} | obs {:?}/{:?} | chatter {:.3?} | {:.0} ms",
                controller.name(),
                f.rmse.joint[0], f.rmse.joint[1], f.rmse.joint[2], f.rmse.x, f.rmse.y, f.rmse.z,
                f.ppf_violations, f.hold_cycles, f.rearm_cycles,
                f.observer.convergence_s, f.observer.shadow_convergence_s, f.chattering.mean,
                started.elapsed().as_secs_f64() * 1e3
            );
        }
    }
    Ok(())
}
