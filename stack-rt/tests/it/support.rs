//! Per-test isolation and the leftover check, from the workspace's test support.

pub use stack_test_support::shm::{assert_clean, isolation};
pub use stack_test_support::stats::summary_us;
