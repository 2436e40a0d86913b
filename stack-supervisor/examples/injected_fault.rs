//! Runs the stack as a library: three seconds of the paper scenario in realtime mode with the controller
//! killed at 1 s, then prints how the gate and the restart handled it.
//!
//! Build the children first (`cargo build --release --workspace`), then
//! `cargo run --release -p stack-supervisor --example injected_fault -- [OUT_DIR]`.
//! The children's binaries are looked for beside this example's executable's `target/release` folder, or in
//! the folder named by `STACK_BIN_DIR`.

use std::path::PathBuf;

use stack_supervisor::setup::{output_dir, ScenarioChoice};
use stack_supervisor::stack::{self, Injection, Mode, StackOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::env::args().nth(1).map(PathBuf::from);
    let out_dir = output_dir(out.as_deref(), "example")?;
    let scenario = ScenarioChoice { duration: Some(3.0), ..Default::default() }.load()?;
    let injection = Injection::parse("kill:controller@1s", scenario.dt, scenario.cycles)?;
    let bin_dir = match std::env::var_os("STACK_BIN_DIR") {
        Some(dir) => PathBuf::from(dir),
        // target/release/examples/injected_fault -> target/release
        None => stack::default_bin_dir()?.parent().map(PathBuf::from).unwrap_or_default(),
    };
    let mut options = StackOptions::new(scenario, Mode::Realtime, out_dir.clone(), bin_dir);
    options.injections.push(injection);
    let stop = stack_rt::install_stop_handler()?;
    let run = stack::run_stack(&options, &stop)?;
    let (_summary, verdict) = stack::report::write_stack_outputs(&options, &run)?;
    println!("{} cycles recorded in {:.1} s; restarts {:?}", run.records.len(), run.wall_time_s, run.restarts);
    for episode in &run.faults {
        println!(
            "{} {} at {:.3} s: held after {:?} us, restarted after {:?} ms, resumed after {:?} ms, {} held cycles",
            episode.kind,
            episode.target,
            episode.at_s,
            episode.hold_us,
            episode.restart_ms,
            episode.resume_ms,
            episode.hold_cycles
        );
    }
    println!("budget: {}", if verdict.pass { "PASS" } else { "FAIL" });
    println!("wrote {}", out_dir.display());
    Ok(())
}
