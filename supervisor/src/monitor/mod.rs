//! `supervisor monitor`: watches a running stack through its live status.
//!
//! The monitor finds the stack in the registry of running stacks, subscribes to its status topic (never to the
//! cycle's topics), and shows the status as a terminal UI, or prints one status as JSON or plain text. It runs at
//! normal priority, unpinned, and reads nothing the gate loop writes: attaching or quitting it does not change
//! the stack's timing.
//!
//! - [`source`]: where statuses come from ([`source::StatusSource`]; the local one is iceoryx2).
//! - [`zenoh`]: the statuses of stacks on other hosts, read through `stack-bridge subscribe`.
//! - [`text`]: the plain-text tables of `--once`, and the value formats the terminal UI shares.
//! - [`history`]: the small ring buffers behind the sparklines.
//! - [`tui`]: the terminal UI.

#[cfg(feature = "tui")]
pub mod history;
pub mod source;
pub mod text;
#[cfg(feature = "tui")]
pub mod tui;
pub mod zenoh;

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use clap::Args;
use stack_rt::StopSignal;
use stack_telemetry::live::{self, LiveStatus, LiveStatusParseError, ResolveError};

use source::{LocalSource, StatusSource};
use zenoh::{ZenohSource, ZenohSourceError};

/// `supervisor monitor`'s arguments.
#[derive(Debug, Clone, Args)]
pub struct MonitorArgs {
    /// The run: its run tag, or its output folder (--out of `supervisor run`). Default: the newest running stack.
    #[arg(value_name = "RUN", conflicts_with = "zenoh")]
    pub run: Option<String>,
    /// Watch the stacks whose bridges are reachable through this Zenoh endpoint (tcp/HOST:PORT) instead of a
    /// local one; repeat it for several hosts. Every stack heard of is a row of the fleet table.
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh: Vec<String>,
    /// Print one status and exit, instead of the terminal UI.
    #[arg(long)]
    pub once: bool,
    /// With --once: print the status as JSON (the `status.json` document; with --zenoh, an array of them, one
    /// per stack heard of).
    #[arg(long, requires = "once")]
    pub json: bool,
    /// With --once: how long to wait for a status (s).
    #[arg(long, value_name = "S", default_value_t = 5.0)]
    pub timeout: f64,
}

/// Why the monitor could not attach or show a status; printed as `supervisor: <message>` with exit status 2.
#[derive(Debug, thiserror::Error)]
pub enum MonitorError {
    #[cfg(not(feature = "tui"))]
    #[error(
        "this supervisor is built without the terminal UI (cargo feature `tui`): use --once, or build it with its \
         default features"
    )]
    NoTerminalUi,
    #[error(transparent)]
    Resolve(#[from] ResolveError),
    #[error("{run_tag}: the run has ended ({root} is gone)")]
    Ended { run_tag: String, root: String },
    #[error("{run_tag}: iceoryx2 isolation: {source}")]
    Isolation {
        run_tag: String,
        #[source]
        source: stack_rt::IsolationCreateError,
    },
    #[error("{run_tag}: iceoryx2 node: {source}")]
    Node {
        run_tag: String,
        #[source]
        source: stack_rt::NodeCreateError,
    },
    #[error("{run_tag}: status topic: {source}")]
    Port {
        run_tag: String,
        #[source]
        source: stack_rt::PortCreateError,
    },
    #[error("{run_tag}: receiving a status: {source}")]
    Receive {
        run_tag: String,
        #[source]
        source: iceoryx2::port::ReceiveError,
    },
    #[error("{run_tag}: {source}")]
    Parse {
        run_tag: String,
        #[source]
        source: LiveStatusParseError,
    },
    #[error("{run_tag}: no status within {timeout_s} s (is the stack still starting?)")]
    NoStatus { run_tag: String, timeout_s: f64 },
    #[error("--timeout {0}: must be a positive number of seconds")]
    BadTimeout(f64),
    #[error("the terminal UI needs a terminal on stdout; use --once (and --json) to print a status")]
    NotATerminal,
    #[cfg(feature = "tui")]
    #[error("terminal: {0}")]
    Terminal(#[source] std::io::Error),
    #[error("stop handler: {0}")]
    StopHandler(#[source] stack_rt::StopSignalCreateError),
    #[error("interrupted before a status came")]
    Interrupted,
    #[error(transparent)]
    Zenoh(#[from] ZenohSourceError),
    #[error("{0}")]
    SubscriberExited(String),
    #[error(
        "no status within {timeout_s} s through {endpoints} (is a stack's bridge running and reachable?){rejected}"
    )]
    NoRemoteStatus { endpoints: String, timeout_s: f64, rejected: String },
}

/// With `--once --zenoh`: how long the monitor goes on listening after the first status, so that each stack
/// reachable (each publishes ten times a second) is heard of.
const FLEET_SETTLE: Duration = Duration::from_millis(600);

/// Runs `supervisor monitor`.
pub fn monitor_command(args: &MonitorArgs) -> Result<(), MonitorError> {
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        return Err(MonitorError::BadTimeout(args.timeout));
    }
    // A stack that cannot be found is named first; then the terminal is asked for.
    let entry = if args.zenoh.is_empty() { Some(live::resolve(args.run.as_deref())?) } else { None };
    if !args.once && !std::io::stdout().is_terminal() {
        return Err(MonitorError::NotATerminal);
    }
    let Some(entry) = entry else { return remote_command(args) };
    // SIGINT and SIGTERM end the monitor through its own way out, which leaves the run's iceoryx2 files.
    let stop = stack_rt::install_stop_handler().map_err(MonitorError::StopHandler)?;
    let mut source = LocalSource::attach(entry)?;
    if args.once {
        let status = first_status(&mut source, Duration::from_secs_f64(args.timeout), &stop)?;
        if args.json {
            // Serialising a parsed document cannot fail.
            println!("{}", serde_json::to_string_pretty(&status).unwrap_or_default());
        } else {
            print!("{}", text::status_text(&status));
        }
        return Ok(());
    }
    let run_tag = source.run_tag().to_string();
    show(&mut source, &run_tag, &stop)
}

/// The terminal UI on `source` until `q` or a stop.
#[cfg(feature = "tui")]
fn show(source: &mut dyn StatusSource, waiting_for: &str, stop: &StopSignal) -> Result<(), MonitorError> {
    tui::run(source, waiting_for, stop)
}

/// Without the terminal UI built in, only `--once` shows a status.
#[cfg(not(feature = "tui"))]
fn show(_: &mut dyn StatusSource, _: &str, _: &StopSignal) -> Result<(), MonitorError> {
    Err(MonitorError::NoTerminalUi)
}

/// `supervisor monitor --zenoh ENDPOINT...`: the stacks on other hosts, as a fleet.
fn remote_command(args: &MonitorArgs) -> Result<(), MonitorError> {
    let bin_dir = std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent().map(std::path::Path::to_path_buf))
        .unwrap_or_else(|| ".".into());
    let stop = stack_rt::install_stop_handler().map_err(MonitorError::StopHandler)?;
    let mut source = ZenohSource::spawn(&bin_dir, &args.zenoh)?;
    let endpoints = args.zenoh.join(", ");
    if !args.once {
        return show(&mut source, &format!("stacks through {endpoints}"), &stop);
    }
    let timeout = Duration::from_secs_f64(args.timeout);
    let until = Instant::now() + timeout;
    let mut first_at = None;
    let statuses = loop {
        let statuses = source.poll()?;
        let now = Instant::now();
        if !statuses.is_empty() && first_at.is_none() {
            first_at = Some(now);
        }
        if first_at.is_some_and(|first| now >= first + FLEET_SETTLE) {
            break statuses;
        }
        if stop.is_stop_requested() {
            return Err(MonitorError::Interrupted);
        }
        if first_at.is_none() && now >= until {
            let rejected = match source.rejected() {
                (0, _) => String::new(),
                (count, last) => {
                    format!("; {count} documents were not a status this build reads: {}", last.unwrap_or(""))
                }
            };
            return Err(MonitorError::NoRemoteStatus { endpoints, timeout_s: args.timeout, rejected });
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&statuses).unwrap_or_default());
    } else {
        let texts: Vec<String> = statuses.iter().map(text::status_text).collect();
        print!("{}", texts.join("\n"));
    }
    Ok(())
}

/// The first status `source` delivers within `timeout`.
fn first_status(source: &mut LocalSource, timeout: Duration, stop: &StopSignal) -> Result<LiveStatus, MonitorError> {
    let until = Instant::now() + timeout;
    loop {
        if let Some(status) = source.poll()?.into_iter().next() {
            return Ok(status);
        }
        if stop.is_stop_requested() {
            return Err(MonitorError::Interrupted);
        }
        if Instant::now() >= until {
            return Err(MonitorError::NoStatus {
                run_tag: source.run_tag().to_string(),
                timeout_s: timeout.as_secs_f64(),
            });
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}
