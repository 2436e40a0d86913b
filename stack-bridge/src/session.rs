//! The Zenoh session both commands open: peer mode, multicast scouting off, listening on the endpoints given or
//! connecting to them; and the one-line reports of what went wrong on the way.

use std::collections::HashMap;
use std::fmt::Display;
use std::time::{Duration, Instant};

use stack_supervisor::remote::ZenohEndpoint;

/// Whether a session listens on its endpoints or connects to them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Others connect here (a monitor to a bridge, or bridges to a monitor).
    Listen,
    /// Connect there (a router, or a peer that listens); Zenoh retries in the background until it can.
    Connect,
}

/// The session's configuration. A peer that only connects listens nowhere (Zenoh's peer default would open a
/// port on every interface).
pub fn config(endpoints: &[ZenohEndpoint], role: Role) -> Result<zenoh::Config, zenoh::Error> {
    let list = serde_json::Value::from(endpoints.iter().map(ZenohEndpoint::as_str).collect::<Vec<_>>()).to_string();
    let (listen, connect) = match role {
        Role::Listen => (list.as_str(), "[]"),
        Role::Connect => ("[]", list.as_str()),
    };
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", "\"peer\"")?;
    config.insert_json5("scouting/multicast/enabled", "false")?;
    config.insert_json5("listen/endpoints", listen)?;
    config.insert_json5("connect/endpoints", connect)?;
    Ok(config)
}

/// How often a problem that lasts is reported again.
const REPEAT: Duration = Duration::from_secs(30);

/// One stderr line per kind of problem when it starts, again every [`REPEAT`] while it lasts, and one when it
/// clears: a network that is gone fills no log.
#[derive(Debug, Default)]
pub struct Problems {
    /// The problems going on, and when each was last reported.
    reported: HashMap<&'static str, Instant>,
}

impl Problems {
    pub fn report(&mut self, kind: &'static str, message: impl Display) {
        let due = self.reported.get(kind).is_none_or(|at| at.elapsed() >= REPEAT);
        if due {
            eprintln!("stack-bridge: {kind}: {message}");
            self.reported.insert(kind, Instant::now());
        }
    }

    /// `kind` works again.
    pub fn clear(&mut self, kind: &'static str) {
        if self.reported.remove(kind).is_some() {
            eprintln!("stack-bridge: {kind}: working again");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_config_listens_or_connects() {
        let endpoints = [ZenohEndpoint::parse("tcp/127.0.0.1:7447").expect("valid")];
        for (role, listen, connect) in
            [(Role::Listen, "[\"tcp/127.0.0.1:7447\"]", "[]"), (Role::Connect, "[]", "[\"tcp/127.0.0.1:7447\"]")]
        {
            let config = config(&endpoints, role).expect("config");
            let text = |key: &str| config.get_json(key).expect(key).replace(' ', "");
            assert_eq!(text("mode"), "\"peer\"", "{role:?}");
            assert_eq!(text("scouting/multicast/enabled"), "false", "{role:?}");
            assert_eq!(text("listen/endpoints"), listen, "{role:?}");
            assert_eq!(text("connect/endpoints"), connect, "{role:?}");
        }
    }
}
