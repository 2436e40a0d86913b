//! Integration tests of `stack-bridge` with real processes: statuses published on an isolated iceoryx2 run by
//! the test itself, the built `stack-bridge publish` forwarding them over Zenoh on a free loopback port, and
//! `stack-bridge subscribe` reading them back. They assert what arrives and when the bridge stops, never a
//! latency.

mod bridge;
mod support;
