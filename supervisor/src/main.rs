//! `supervisor`: the stack's one user-facing command line.
//!
//! - `offline`: the library composed in one process (the reference run).
//! - `compare`: the four controllers on both presets beside Table 5, and the observer comparison.

mod cli;
mod offline;
mod plots;
mod report;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "supervisor", version, about = "APPTMC real-time control stack: run, compare and supervise")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Runs the scenario in one process and writes telemetry.csv, summary.json and the paper's figures.
    Offline {
        #[command(flatten)]
        scenario: cli::ScenarioArgs,
        /// Output folder (default: runs/offline-<time>).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
    /// Compares APPTMC, SMC, TSMC and FTSMC on both presets (Table 5) and USOSMO against TOSMO.
    Compare {
        /// A scenario whose non-gain settings (initial error, uncertainty, ...) the comparison uses.
        #[arg(long, value_name = "FILE")]
        scenario: Option<PathBuf>,
        /// Output folder (default: runs/compare-<time>).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Offline { scenario, out } => scenario
            .load()
            .map_err(|e| e.to_string())
            .and_then(|s| cli::output_dir(&out, "offline").map_err(|e| e.to_string()).map(|d| (s, d)))
            .and_then(|(s, d)| offline::offline(&s, &d)),
        Command::Compare { scenario, out } => {
            let args = cli::ScenarioArgs { scenario, preset: None, controller: None, observer: None, duration: None };
            args.load()
                .map_err(|e| e.to_string())
                .and_then(|s| cli::output_dir(&out, "compare").map_err(|e| e.to_string()).map(|d| (s, d)))
                .and_then(|(s, d)| offline::compare(&s, &d))
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("supervisor: {message}");
            ExitCode::from(2)
        }
    }
}
