//! `supervisor doctor`: whether this machine is ready for the stack's real-time cycle. It holds the checks, one
//! module each for the kernel, the limits, the cores, the virtualisation and the machine around them, every
//! item PASS, WARN or FAIL with what was found and a fix; the probes on the stack's core (timer wake-up lateness
//! on the machine's floor thread, [`floor`], and a spinning thread's interruptions, [`interruptions`]); and the
//! report. Every file is read through a [`Root`] (`/` on the machine, a fake /proc and /sys tree in the tests);
//! a source that cannot be read gives WARN "could not read ...", never a failure. The stack's cores and
//! priorities come from the scenario's `[stack]` section ([`StackTarget`]); `supervisor run` prints the quick
//! checks' FAILs at start-up ([`print_startup_fails`]). It reads the machine and the scenario only: it must not
//! know the stack's processes, its runs or the bench that measures them. The thresholds are in `docs/deploy.md`.

pub mod cores;
pub mod floor;
pub mod interruptions;
pub mod item;
pub mod kernel;
pub mod limits;
pub mod probe;
pub mod report;
pub mod root;
pub mod run;
pub mod system;
pub mod target;
pub mod virt;

pub use item::{Item, Verdict, ITEM_NAMES};
pub use probe::{percentile_us, ProbeSummary};
pub use report::{Counts, Report};
pub use root::Root;
pub use run::{doctor, print_startup_fails, quick_items, startup_fail_lines};
pub use target::{Context, StackTarget};
