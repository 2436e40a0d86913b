//! The counting allocator of this test binary (counted per thread, so parallel tests do not disturb each
//! other's counts).

use stack_test_support::alloc::CountingAllocator;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

pub use stack_test_support::alloc::allocations;
