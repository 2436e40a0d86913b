//! A replayable random source for randomized tests.

/// Marsaglia's xorshift64: enough randomness to pick fault times, and replayable from its seed.
pub struct XorShift(u64);

impl XorShift {
    pub fn new(seed: u64) -> Self {
        Self(seed.max(1))
    }

    pub fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        self.0 = x;
        x
    }

    /// Uniform in lo..=hi.
    pub fn between(&mut self, lo: u64, hi: u64) -> u64 {
        lo + self.next_u64() % (hi - lo + 1)
    }
}

/// The seed of a randomized test: APPTMC_TEST_SEED if set (to replay a failure), else from the clock. Printed.
pub fn test_seed(test: &str) -> u64 {
    let seed = match std::env::var("APPTMC_TEST_SEED") {
        Ok(text) => text.parse().unwrap_or_else(|e| panic!("APPTMC_TEST_SEED={text}: {e}")),
        Err(_) => std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(1, |d| d.as_nanos() as u64),
    };
    eprintln!("{test}: seed {seed} (APPTMC_TEST_SEED={seed} replays it)");
    seed
}
