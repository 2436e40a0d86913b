//! `stack-bridge subscribe`: the statuses (or joint states) of every stack reachable from the endpoints, one JSON
//! document a line on stdout. `supervisor monitor --zenoh` reads this.

use std::io::Write;
use std::time::{Duration, Instant};

use stack_rt::StopSignal;
use stack_supervisor::remote::ZenohEndpoint;
use zenoh::Wait;

use crate::messages::{ALL_JOINT_STATES, ALL_STATUS};
use crate::session::{self, Problems, Role};

/// What `subscribe` is asked for.
#[derive(Debug, Clone)]
pub struct SubscribeArgs {
    pub endpoints: Vec<ZenohEndpoint>,
    pub role: Role,
    /// Print the first document, then end.
    pub once: bool,
    /// End (as [`Outcome::TimedOut`]) when no document came for this long.
    pub timeout: Option<Duration>,
    /// Joint states instead of statuses.
    pub joint_states: bool,
}

/// How a subscription ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// `--once` printed its document, a stop was requested, or stdout was closed.
    Done,
    /// No document within the timeout.
    TimedOut,
}

/// Why the subscription could not go on.
#[derive(Debug, thiserror::Error)]
pub enum SubscribeError {
    #[error("opening the Zenoh session on {endpoints}: {source}")]
    Open { endpoints: String, source: zenoh::Error },
    #[error("subscribing to {key}: {source}")]
    Subscribe { key: &'static str, source: zenoh::Error },
    #[error("the Zenoh session closed: {0}")]
    Closed(zenoh::Error),
    #[error("writing to stdout: {0}")]
    Stdout(#[source] std::io::Error),
}

/// How long one wait for a sample lasts at most (a stop request is seen within it).
const WAIT_STEP: Duration = Duration::from_millis(100);

/// Prints each document as it comes, until `--once` is satisfied, the timeout passes or a stop is requested.
pub fn subscribe(args: &SubscribeArgs, stop: &StopSignal) -> Result<Outcome, SubscribeError> {
    let endpoints = args.endpoints.iter().map(ZenohEndpoint::as_str).collect::<Vec<_>>().join(", ");
    let session = session::config(&args.endpoints, args.role)
        .and_then(|config| zenoh::open(config).wait())
        .map_err(|source| SubscribeError::Open { endpoints, source })?;
    let key = if args.joint_states { ALL_JOINT_STATES } else { ALL_STATUS };
    let subscriber =
        session.declare_subscriber(key).wait().map_err(|source| SubscribeError::Subscribe { key, source })?;
    let mut problems = Problems::default();
    let mut stdout = std::io::stdout().lock();
    let mut deadline = args.timeout.map(|t| Instant::now() + t);
    loop {
        if stop.is_stop_requested() {
            return Ok(Outcome::Done);
        }
        let now = Instant::now();
        if deadline.is_some_and(|d| now >= d) {
            return Ok(Outcome::TimedOut);
        }
        let step = deadline.map_or(WAIT_STEP, |d| (d - now).min(WAIT_STEP));
        let Some(sample) = subscriber.recv_timeout(step).map_err(SubscribeError::Closed)? else { continue };
        // One line per document whatever its layout; a payload that is not JSON is reported and skipped.
        let document = match serde_json::from_slice::<serde_json::Value>(&sample.payload().to_bytes()) {
            Ok(document) => document,
            Err(e) => {
                problems.report("payload", format_args!("{} is not JSON: {e}", sample.key_expr()));
                continue;
            }
        };
        let written = writeln!(stdout, "{document}").and_then(|()| stdout.flush());
        match written {
            Ok(()) => {}
            // The reader went away: nothing more to do.
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => return Ok(Outcome::Done),
            Err(e) => return Err(SubscribeError::Stdout(e)),
        }
        if args.once {
            return Ok(Outcome::Done);
        }
        deadline = args.timeout.map(|t| Instant::now() + t);
    }
}
