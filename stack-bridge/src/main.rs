//! `stack-bridge`: takes a running stack's live status off the machine over Zenoh, and reads it back elsewhere.
//!
//! - `publish`: launched by `supervisor run --zenoh` (or a scenario's `[remote]` section) beside a running stack;
//!   reads the run's iceoryx2 status topic and puts each status and its joint states on Zenoh under
//!   `robot_stack/<host>/<run_tag>/...`.
//! - `subscribe`: on any host, prints the statuses of the stacks reachable through the endpoints, one JSON line
//!   each (what `supervisor monitor --zenoh` reads).
//!
//! This is the only program of the workspace that links Zenoh. docs/remote.md describes the keys and messages.

mod messages;
mod publish;
mod session;
mod subscribe;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};
use stack_supervisor::remote::ZenohEndpoint;

use publish::{Ended, PublishArgs};
use session::Role;
use subscribe::{Outcome, SubscribeArgs};

#[derive(Debug, Parser)]
#[command(name = "stack-bridge", version, about = "Takes a running stack's live status off the machine over Zenoh")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Forwards one run's status (the supervisor launches this): iceoryx2 in, Zenoh out.
    Publish {
        /// The run's tag (its iceoryx2 prefix and the <run_tag> of the keys).
        #[arg(long, value_name = "TAG")]
        run_tag: String,
        /// The run's iceoryx2 root path.
        #[arg(long, value_name = "DIR")]
        root: PathBuf,
        /// The run's id: statuses of any other run are dropped.
        #[arg(long, value_name = "ID")]
        run_id: u64,
        /// The Zenoh endpoint, tcp/HOST:PORT.
        #[arg(long, value_name = "ENDPOINT")]
        endpoint: ZenohEndpoint,
        /// Listen on the endpoint: monitors connect to it (the default).
        #[arg(long, conflicts_with = "connect")]
        listen: bool,
        /// Connect to the endpoint instead: a Zenoh router, or a monitor that listens.
        #[arg(long)]
        connect: bool,
        /// The supervisor that launched this bridge: it stops when that process is gone.
        #[arg(long, value_name = "PID")]
        parent_pid: Option<u32>,
    },
    /// Prints every status reachable through the endpoints, one JSON document a line.
    Subscribe {
        /// A Zenoh endpoint, tcp/HOST:PORT (repeatable): a bridge that listens, or a router.
        #[arg(long, value_name = "ENDPOINT", required = true)]
        endpoint: Vec<ZenohEndpoint>,
        /// Listen on the endpoints instead, for bridges that connect here.
        #[arg(long)]
        listen: bool,
        /// Print the first document, then exit.
        #[arg(long)]
        once: bool,
        /// Exit with status 2 when no document came for this many seconds.
        #[arg(long, value_name = "S", value_parser = positive_seconds)]
        timeout: Option<f64>,
        /// Print the joint states (names, position, velocity, effort, seq, t) instead of the statuses.
        #[arg(long)]
        joint_states: bool,
    },
}

fn positive_seconds(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(s) if s.is_finite() && s > 0.0 => Ok(s),
        _ => Err("expected a positive number of seconds".into()),
    }
}

/// Why a command failed; printed as `stack-bridge: <message>` with exit status 1.
#[derive(Debug, thiserror::Error)]
enum CommandError {
    #[error("stop handler: {0}")]
    StopHandler(#[from] stack_rt::StopSignalCreateError),
    #[error(transparent)]
    Publish(#[from] publish::PublishError),
    #[error(transparent)]
    Subscribe(#[from] subscribe::SubscribeError),
}

fn main() -> ExitCode {
    match run(Cli::parse().command) {
        Ok(code) => code,
        Err(error) => {
            eprintln!("stack-bridge: {error}");
            ExitCode::FAILURE
        }
    }
}

fn run(command: Command) -> Result<ExitCode, CommandError> {
    let stop = stack_rt::install_stop_handler()?;
    match command {
        Command::Publish { run_tag, root, run_id, endpoint, listen: _, connect, parent_pid } => {
            let role = if connect { Role::Connect } else { Role::Listen };
            let args = PublishArgs { run_tag, root, run_id, endpoint, role, parent_pid };
            let ended = publish::publish(&args, &stop)?;
            let why = match ended {
                Ended::Stopped => "stopped",
                Ended::Finished => "the run finished",
                Ended::SupervisorGone => "the supervisor is gone",
            };
            eprintln!("stack-bridge: {why}; exiting");
            Ok(ExitCode::SUCCESS)
        }
        Command::Subscribe { endpoint, listen, once, timeout, joint_states } => {
            let role = if listen { Role::Listen } else { Role::Connect };
            let timeout = timeout.map(Duration::from_secs_f64);
            let args = SubscribeArgs { endpoints: endpoint, role, once, timeout, joint_states };
            match subscribe::subscribe(&args, &stop)? {
                Outcome::Done => Ok(ExitCode::SUCCESS),
                Outcome::TimedOut => {
                    let what = if joint_states { "joint states" } else { "status" };
                    let endpoints = args.endpoints.iter().map(ZenohEndpoint::as_str).collect::<Vec<_>>().join(", ");
                    let how = if listen { "listening on" } else { "through" };
                    eprintln!(
                        "stack-bridge: no {what} within {} s {how} {endpoints} (is a stack's bridge running and reachable?)",
                        args.timeout.map_or(0.0, |t| t.as_secs_f64())
                    );
                    Ok(ExitCode::from(2))
                }
            }
        }
    }
}
