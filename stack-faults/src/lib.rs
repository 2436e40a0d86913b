//! Faults against a running control stack, and the runs that measure how it takes them: the hostile-sample
//! injector ([`hostile`], the process outside the stack that forges samples into its services), random faults of
//! every kind on every child checked episode by episode against the safety invariants ([`chaos`]), one child
//! killed many times with its restart and resume times ([`faultbench`]), and one long run with every process's
//! resident memory sampled ([`soak`]). The stack runs, the fault plan and its execution come from
//! [`stack_supervisor`]; this crate must not know the bench's latency measurements or the machine checks, and
//! the supervisor must not know this crate: it starts the injector only through its command line
//! ([`stack_supervisor::hostile_launch`]).

pub mod chaos;
pub mod faultbench;
pub mod hostile;
pub mod soak;
