//! Latency benchmarks of the control stack. [`bench`] (`supervisor bench`) sets every latency figure of the stack
//! beside the floor it cannot beat on this machine: a 1 kHz SCHED_FIFO thread ([`stack_doctor::floor`]) and
//! cyclictest, raw iceoryx2 round trips ([`pingpong`]), then the stack itself, with one percentile table, the
//! target ratios, an HdrHistogram interval log and percentile plots; [`rates`] (`supervisor bench --rates`) finds
//! the highest control rate the machine holds, each rate's stack run beside a relay of the chain's shape with no
//! work in it. The stack runs come from [`stack_supervisor`], the floor thread from [`stack_doctor`], and
//! `--soak` hands over to [`stack_faults::soak`]. It measures and reports; it must not judge the machine's
//! configuration (the doctor's checks) nor inject faults.

pub mod bench;
pub mod pingpong;
pub mod rates;
