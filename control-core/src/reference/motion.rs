//! Commanded motions as data: a [`Motion`] is a reference tabulated on the cycle grid from the cycle it takes
//! over; a [`Timeline`] is the reference of a commanded run, a base reference until the first motion, then each
//! motion from its first cycle on. Planning a motion (from limits, to a goal) is `control-motion`'s; here
//! evaluating one is a lookup that allocates nothing.

use nalgebra::SVector;

use crate::state::JointReference;

/// The state at rest at `position`.
pub fn at_rest<const N: usize>(position: SVector<f64, N>) -> JointReference<N> {
    JointReference { position, velocity: SVector::zeros(), acceleration: SVector::zeros() }
}

/// A planned motion on the cycle grid: the reference of cycles `start_seq ..= end_seq`, then at rest at its end.
#[derive(Debug, Clone, PartialEq)]
pub struct Motion<const N: usize> {
    start_seq: u64,
    duration: f64,
    /// Sample i is cycle start_seq + i; sample 0 is the state the motion was planned from.
    samples: Vec<JointReference<N>>,
}

impl<const N: usize> Motion<N> {
    /// The motion whose sample i is the reference of cycle `start_seq + i`, planned to last `duration` seconds;
    /// None without a sample.
    pub fn new(start_seq: u64, duration: f64, samples: Vec<JointReference<N>>) -> Option<Self> {
        (!samples.is_empty()).then_some(Motion { start_seq, duration, samples })
    }

    pub fn start_seq(&self) -> u64 {
        self.start_seq
    }

    /// The last cycle of the motion; from it on the reference is at rest at [`Self::end`].
    pub fn end_seq(&self) -> u64 {
        self.start_seq + self.samples.len() as u64 - 1
    }

    /// The planned duration (s); the table covers it, rounded up to whole cycles.
    pub fn duration(&self) -> f64 {
        self.duration
    }

    /// Where the motion ends, at rest.
    pub fn end(&self) -> JointReference<N> {
        at_rest(self.samples.last().expect("a motion has at least its first sample").position)
    }

    /// The reference of cycle `seq` (at or after [`Self::start_seq`]): a lookup, no allocation.
    pub fn at(&self, seq: u64) -> JointReference<N> {
        debug_assert!(seq >= self.start_seq, "cycle {seq} is before the motion's start {}", self.start_seq);
        match self.samples.get(seq.saturating_sub(self.start_seq) as usize) {
            Some(sample) if seq < self.end_seq() => *sample,
            _ => self.end(),
        }
    }

    /// The per-cycle samples, from the start state to the end.
    pub fn samples(&self) -> &[JointReference<N>] {
        &self.samples
    }
}

/// The motions of a run in the order of their first cycles. A cycle before the first motion follows the base
/// reference; from a motion's first cycle on, that motion (until the next one starts), holding its end after
/// its last cycle.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Timeline<const N: usize> {
    motions: Vec<Motion<N>>,
}

/// A motion that would start before the one in effect started.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("a motion from cycle {start} cannot follow one from cycle {after}")]
pub struct OutOfOrder {
    pub start: u64,
    pub after: u64,
}

impl<const N: usize> Timeline<N> {
    pub fn new() -> Self {
        Timeline { motions: Vec::new() }
    }

    /// The motion in effect at `seq`: the last one that started at or before it.
    pub fn active(&self, seq: u64) -> Option<&Motion<N>> {
        let after = self.motions.partition_point(|m| m.start_seq() <= seq);
        after.checked_sub(1).map(|i| &self.motions[i])
    }

    /// Cycle `seq`'s reference: the motion in effect, else `base(seq)`. A lookup (a binary search over the
    /// motions and an index), no allocation.
    pub fn reference<E>(
        &self,
        seq: u64,
        base: impl FnOnce(u64) -> Result<JointReference<N>, E>,
    ) -> Result<JointReference<N>, E> {
        match self.active(seq) {
            Some(motion) => Ok(motion.at(seq)),
            None => base(seq),
        }
    }

    /// Adds `motion`, which takes over at its first cycle; one added earlier that starts at the same cycle is
    /// replaced. A motion must not start before the last one added.
    pub fn push(&mut self, motion: Motion<N>) -> Result<(), OutOfOrder> {
        if let Some(last) = self.motions.last() {
            if motion.start_seq() < last.start_seq() {
                return Err(OutOfOrder { start: motion.start_seq(), after: last.start_seq() });
            }
            if motion.start_seq() == last.start_seq() {
                self.motions.pop();
            }
        }
        self.motions.push(motion);
        Ok(())
    }

    pub fn motions(&self) -> &[Motion<N>] {
        &self.motions
    }
}
