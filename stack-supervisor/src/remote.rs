//! The `[remote]` section of a scenario: whether a run's live status leaves the machine over Zenoh, on which
//! endpoint, and whether the bridge listens there or connects there. `supervisor run --zenoh` overrides
//! `remote.zenoh`. The bridge itself is the `stack-bridge` binary ([`crate::stack::bridge`] launches it).
//!
//! ```toml
//! [remote]
//! zenoh = "tcp/0.0.0.0:7447"   # no key: no bridge
//! listen = true                # false: connect to the endpoint (a Zenoh router, or a monitor that listens)
//! ```

use std::fmt;

use control_scenario::scenario::Scenario;
use serde::{Deserialize, Serialize};
use stack_rt::SettingsError;

/// The name of the section in a scenario file.
pub const SECTION: &str = "remote";

/// A Zenoh endpoint of the TCP transport, `tcp/HOST:PORT`: the only transport `stack-bridge` is built with.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct ZenohEndpoint {
    text: String,
}

/// Text that is not a `tcp/HOST:PORT` endpoint.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EndpointParseError {
    #[error("expected tcp/HOST:PORT, such as tcp/0.0.0.0:7447 (the bridge is built with the TCP transport only)")]
    Form,
    #[error("port `{port}` is not a number from 1 to 65535")]
    Port { port: String },
    #[error("host `{host}` is neither an IP address ([...] around IPv6) nor a host name")]
    Host { host: String },
}

impl ZenohEndpoint {
    /// Checks `text` as `tcp/HOST:PORT`, HOST an IPv4 address, a bracketed IPv6 address or a host name.
    pub fn parse(text: &str) -> Result<Self, EndpointParseError> {
        let address = text.strip_prefix("tcp/").ok_or(EndpointParseError::Form)?;
        let (host, port) = address.rsplit_once(':').ok_or(EndpointParseError::Form)?;
        if port.parse::<u16>().map_or(true, |p| p == 0) {
            return Err(EndpointParseError::Port { port: port.to_owned() });
        }
        let host_ok = match host.strip_prefix('[').and_then(|h| h.strip_suffix(']')) {
            Some(v6) => v6.parse::<std::net::Ipv6Addr>().is_ok(),
            None => is_host_name(host),
        };
        if !host_ok {
            return Err(EndpointParseError::Host { host: host.to_owned() });
        }
        Ok(Self { text: text.to_owned() })
    }

    pub fn as_str(&self) -> &str {
        &self.text
    }
}

/// An IPv4 address or a DNS name: labels of letters, digits and `-`, separated by dots.
fn is_host_name(host: &str) -> bool {
    !host.is_empty()
        && host.len() <= 253
        && host.split('.').all(|label| {
            !label.is_empty()
                && label.len() <= 63
                && label.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
                && !label.starts_with('-')
                && !label.ends_with('-')
        })
}

impl fmt::Display for ZenohEndpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.text)
    }
}

impl std::str::FromStr for ZenohEndpoint {
    type Err = EndpointParseError;
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        Self::parse(text)
    }
}

impl TryFrom<String> for ZenohEndpoint {
    type Error = EndpointParseError;
    fn try_from(text: String) -> Result<Self, Self::Error> {
        Self::parse(&text)
    }
}

impl From<ZenohEndpoint> for String {
    fn from(endpoint: ZenohEndpoint) -> Self {
        endpoint.text
    }
}

/// The `[remote]` section, validated.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RemoteSettings {
    /// Where the bridge listens (or connects); none: no bridge.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zenoh: Option<ZenohEndpoint>,
    /// Listen on `zenoh` (monitors connect to it), or connect to it (a router, or a monitor that listens).
    #[serde(default = "listen_by_default")]
    pub listen: bool,
}

fn listen_by_default() -> bool {
    true
}

impl Default for RemoteSettings {
    fn default() -> Self {
        Self { zenoh: None, listen: listen_by_default() }
    }
}

impl RemoteSettings {
    /// The section of a scenario file (none: no bridge); the error names the key, in the words the scenario
    /// loader uses for the other sections.
    pub fn from_section(section: Option<&toml::Value>) -> Result<Self, SettingsError> {
        let Some(section) = section else { return Ok(Self::default()) };
        if !section.is_table() {
            return Err(SettingsError::Key {
                key: SECTION.into(),
                message: format!("expected a table, found {}", section.type_str()),
            });
        }
        serde_path_to_error::deserialize(section.clone())
            .map_err(|e| SettingsError::Key { key: format!("{SECTION}.{}", e.path()), message: e.inner().to_string() })
    }

    /// The `[remote]` section of `scenario`.
    pub fn of(scenario: &Scenario) -> Result<Self, SettingsError> {
        Self::from_section(scenario.deployment.get(SECTION))
    }

    /// Points `scenario`'s bridge at `endpoint` (`supervisor run --zenoh`); `listen` stays as the section says.
    pub fn override_endpoint(scenario: &mut Scenario, endpoint: ZenohEndpoint) {
        // A loaded scenario's section was checked by the loader; one that was not is replaced whole.
        let mut settings = Self::of(scenario).unwrap_or_default();
        settings.zenoh = Some(endpoint);
        settings.store_in(scenario);
    }

    /// Writes the section into `scenario` (the resolved scenario.toml of a run carries it).
    pub fn store_in(&self, scenario: &mut Scenario) {
        // A struct of a string and a bool always serialises to a table.
        if let Ok(value) = toml::Value::try_from(self) {
            scenario.deployment.insert(SECTION.to_owned(), value);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_are_checked() {
        let good = ["tcp/0.0.0.0:7447", "tcp/127.0.0.1:1", "tcp/[::1]:7447", "tcp/[::]:7447", "tcp/robot-7.lab:65535"];
        for text in good {
            assert_eq!(ZenohEndpoint::parse(text).map(|e| e.to_string()), Ok(text.to_owned()), "{text}");
        }
        let bad = [
            ("not-an-endpoint", EndpointParseError::Form),
            ("udp/0.0.0.0:7447", EndpointParseError::Form),
            ("tcp/0.0.0.0", EndpointParseError::Form),
            ("tcp/0.0.0.0:0", EndpointParseError::Port { port: "0".into() }),
            ("tcp/0.0.0.0:70000", EndpointParseError::Port { port: "70000".into() }),
            ("tcp/:7447", EndpointParseError::Host { host: String::new() }),
            ("tcp/[::g]:7447", EndpointParseError::Host { host: "[::g]".into() }),
            ("tcp/a_b:7447", EndpointParseError::Host { host: "a_b".into() }),
            ("tcp/0.0.0.0:7447?x=1", EndpointParseError::Port { port: "7447?x=1".into() }),
        ];
        for (text, expected) in bad {
            assert_eq!(ZenohEndpoint::parse(text), Err(expected), "{text}");
        }
    }

    #[test]
    fn sections_are_read_and_bad_values_name_their_key() {
        let section = |text: &str| text.parse::<toml::Table>().map(toml::Value::Table).expect("toml");
        assert_eq!(RemoteSettings::from_section(None), Ok(RemoteSettings::default()));
        let read = RemoteSettings::from_section(Some(&section("zenoh = \"tcp/0.0.0.0:7447\""))).expect("valid");
        assert_eq!(read.zenoh.as_ref().map(ZenohEndpoint::as_str), Some("tcp/0.0.0.0:7447"));
        assert!(read.listen, "listens by default");
        let read = RemoteSettings::from_section(Some(&section("zenoh = \"tcp/10.0.0.1:7447\"\nlisten = false")));
        assert!(!read.expect("valid").listen);
        let cases = [
            ("zenoh = \"nowhere\"", "remote.zenoh", "expected tcp/HOST:PORT"),
            ("zenoh = 7447", "remote.zenoh", "invalid type"),
            ("listen = \"yes\"", "remote.listen", "invalid type"),
            ("zenhoh = \"tcp/0.0.0.0:7447\"", "remote.zenhoh", "unknown field `zenhoh`"),
        ];
        for (text, key, message) in cases {
            match RemoteSettings::from_section(Some(&section(text))) {
                Err(SettingsError::Key { key: k, message: m }) => {
                    assert_eq!(k, key, "{text}");
                    assert!(m.contains(message), "{text}: {m}");
                }
                other => panic!("{text}: {other:?}"),
            }
        }
        let not_a_table = RemoteSettings::from_section(Some(&toml::Value::Integer(1)));
        assert!(matches!(not_a_table, Err(SettingsError::Key { key, .. }) if key == "remote"));
    }

    #[test]
    fn a_stored_section_reads_back() {
        let mut scenario = Scenario::preset("paper").expect("preset");
        let settings =
            RemoteSettings { zenoh: Some(ZenohEndpoint::parse("tcp/127.0.0.1:7447").expect("valid")), listen: false };
        settings.store_in(&mut scenario);
        assert_eq!(RemoteSettings::of(&scenario), Ok(settings.clone()));
        let reloaded = Scenario::from_toml_str(&scenario.to_toml(), None).expect("the resolved scenario loads");
        assert_eq!(RemoteSettings::of(&reloaded), Ok(settings));
        let other = ZenohEndpoint::parse("tcp/0.0.0.0:7448").expect("valid");
        RemoteSettings::override_endpoint(&mut scenario, other.clone());
        assert_eq!(RemoteSettings::of(&scenario), Ok(RemoteSettings { zenoh: Some(other), listen: false }));
    }
}
