//! Integration tests of stack-rt: real iceoryx2 services between threads and processes.
//!
//! Every test uses its own `Isolation` (unique prefix and root path) and checks at the end
//! that nothing is left in /dev/shm or under the root path, so the tests run in parallel.

mod alloc_count;
mod latency;
mod process;
mod pubsub;
mod rt;
mod support;
mod wait;
