//! Facts about the machine a bench ran on, read from /proc and /sys (each `None` where it is not readable).

use serde::Serialize;

/// The machine, as far as latency is concerned.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Machine {
    /// `std::thread::available_parallelism`.
    pub nproc: usize,
    /// Ids of the cores this process may run on.
    pub usable_cores: Vec<usize>,
    /// `uname -r`.
    pub kernel: Option<String>,
    /// `uname -v` (says PREEMPT, PREEMPT_DYNAMIC or PREEMPT_RT).
    pub kernel_version: Option<String>,
    pub cpu_model: Option<String>,
    pub clocksource: Option<String>,
    /// RT throttling: SCHED_FIFO threads may run this long per `sched_rt_period_us` (-1: unlimited).
    pub sched_rt_runtime_us: Option<i64>,
    pub sched_rt_period_us: Option<i64>,
}

fn read_trimmed(path: &str) -> Option<String> {
    std::fs::read_to_string(path).ok().map(|text| text.trim().to_owned()).filter(|text| !text.is_empty())
}

impl Machine {
    pub fn read() -> Machine {
        Machine {
            nproc: std::thread::available_parallelism().map_or(1, usize::from),
            usable_cores: stack_rt::available_cores(),
            kernel: read_trimmed("/proc/sys/kernel/osrelease"),
            kernel_version: read_trimmed("/proc/sys/kernel/version"),
            cpu_model: std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|text| {
                text.lines()
                    .find(|line| line.starts_with("model name"))
                    .and_then(|line| line.split_once(':'))
                    .map(|(_, model)| model.trim().to_owned())
            }),
            clocksource: read_trimmed("/sys/devices/system/clocksource/clocksource0/current_clocksource"),
            sched_rt_runtime_us: read_trimmed("/proc/sys/kernel/sched_rt_runtime_us").and_then(|v| v.parse().ok()),
            sched_rt_period_us: read_trimmed("/proc/sys/kernel/sched_rt_period_us").and_then(|v| v.parse().ok()),
        }
    }
}

/// CPU time spent so far, seconds: all cores' idle and steal time (/proc/stat) and this process's own with its
/// reaped children (getrusage).
///
/// Busy time is derived from idle time, which the kernel accounts exactly on a tickless kernel; its user and
/// system counters are sampled at the tick, and a 1 kHz workload aligned with the tick fools them by tens of
/// percent of a core.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CpuTimes {
    /// idle + iowait over all cores.
    pub idle_s: f64,
    /// Time the hypervisor ran something else while a vCPU wanted to run, over all cores.
    pub steal_s: f64,
    /// This process and its children that have been waited for.
    pub own_s: f64,
    /// Cores counted in /proc/stat.
    pub n_cpus: usize,
}

/// What the machine did during a measurement beside the measurement itself.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Contention {
    pub wall_s: f64,
    /// CPU time of other processes and of the kernel's interrupt work, seconds.
    pub other_cpu_s: f64,
    /// Steal time, seconds (all vCPUs).
    pub steal_s: f64,
}

impl Contention {
    /// Between two readings taken `wall_s` apart: busy = wall x cores - idle - steal, other = busy - own.
    pub fn between(start: &CpuTimes, end: &CpuTimes, wall_s: f64) -> Contention {
        let idle = end.idle_s - start.idle_s;
        let steal = (end.steal_s - start.steal_s).max(0.0);
        let busy = wall_s * end.n_cpus as f64 - idle - steal;
        Contention { wall_s, other_cpu_s: (busy - (end.own_s - start.own_s)).max(0.0), steal_s: steal }
    }

    /// Adds a later measurement's times (for measurements taken in slices).
    pub fn add(&mut self, other: &Contention) {
        self.wall_s += other.wall_s;
        self.other_cpu_s += other.other_cpu_s;
        self.steal_s += other.steal_s;
    }

    /// Other processes' CPU as a share of one core.
    pub fn other_share(&self) -> f64 {
        if self.wall_s > 0.0 {
            self.other_cpu_s / self.wall_s
        } else {
            0.0
        }
    }

    /// Steal as a share of one core.
    pub fn steal_share(&self) -> f64 {
        if self.wall_s > 0.0 {
            self.steal_s / self.wall_s
        } else {
            0.0
        }
    }
}

/// Reads [`CpuTimes`] now.
pub fn cpu_times() -> Option<CpuTimes> {
    let text = std::fs::read_to_string("/proc/stat").ok()?;
    // SAFETY: sysconf has no preconditions.
    let ticks_per_s = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    let (idle_s, steal_s, n_cpus) = parse_proc_stat(&text, if ticks_per_s > 0 { ticks_per_s as f64 } else { 100.0 })?;
    let own = |who| {
        // SAFETY: `usage` is a valid, writable rusage.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        if unsafe { libc::getrusage(who, &mut usage) } != 0 {
            return 0.0;
        }
        let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        tv(usage.ru_utime) + tv(usage.ru_stime)
    };
    Some(CpuTimes { idle_s, steal_s, own_s: own(libc::RUSAGE_SELF) + own(libc::RUSAGE_CHILDREN), n_cpus })
}

/// (idle + iowait, steal) seconds from /proc/stat's `cpu` line, and the number of `cpuN` lines.
fn parse_proc_stat(text: &str, ticks_per_s: f64) -> Option<(f64, f64, usize)> {
    let line = text.lines().find(|l| l.starts_with("cpu "))?;
    let v: Vec<f64> = line.split_whitespace().skip(1).map(|f| f.parse::<f64>().ok()).collect::<Option<_>>()?;
    // user nice system idle iowait irq softirq steal [guest guest_nice]
    if v.len() < 8 {
        return None;
    }
    let n_cpus =
        text.lines().filter(|l| l.starts_with("cpu") && l.as_bytes().get(3).is_some_and(u8::is_ascii_digit)).count();
    Some(((v[3] + v[4]) / ticks_per_s, v[7] / ticks_per_s, n_cpus.max(1)))
}

/// The 1, 5 and 15 minute load averages.
pub fn load_average() -> Option<[f64; 3]> {
    let text = std::fs::read_to_string("/proc/loadavg").ok()?;
    parse_load_average(&text)
}

fn parse_load_average(text: &str) -> Option<[f64; 3]> {
    let mut fields = text.split_whitespace().map(str::parse::<f64>);
    Some([fields.next()?.ok()?, fields.next()?.ok()?, fields.next()?.ok()?])
}

/// `0.12 0.30 0.25`, or `unknown`.
pub fn load_average_text(load: Option<[f64; 3]>) -> String {
    load.map_or_else(|| "unknown".to_owned(), |[a, b, c]| format!("{a:.2} {b:.2} {c:.2}"))
}

pub use stack_supervisor::setup::utc_now_text;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_idle_and_steal_time_from_proc_stat() {
        let text = "cpu  482253 0 169596 618588 3836 100 875 43729 0 0\n\
                    cpu0 244284 0 21844 369037 2165 0 244 23176 0 0\n\
                    cpu1 237968 0 147752 249550 1671 0 631 20552 0 0\nintr 1 2 3\n";
        let (idle, steal, n_cpus) = parse_proc_stat(text, 100.0).expect("parses");
        assert!((idle - (618_588.0 + 3_836.0) / 100.0).abs() < 1e-9);
        assert!((steal - 437.29).abs() < 1e-9);
        assert_eq!(n_cpus, 2);
        assert_eq!(parse_proc_stat("cpu  1 2 3\n", 100.0), None);
        // 10 s on 2 cores: 12 s idle, 1 s stolen, so 7 s busy, of which this process used 5 s.
        let c = Contention::between(
            &CpuTimes { idle_s: 100.0, steal_s: 1.0, own_s: 5.0, n_cpus: 2 },
            &CpuTimes { idle_s: 112.0, steal_s: 2.0, own_s: 10.0, n_cpus: 2 },
            10.0,
        );
        assert!((c.other_cpu_s - 2.0).abs() < 1e-9 && (c.steal_s - 1.0).abs() < 1e-9, "{c:?}");
        assert!((c.other_share() - 0.2).abs() < 1e-9 && (c.steal_share() - 0.1).abs() < 1e-9);
    }

    #[test]
    fn parses_load_averages() {
        assert_eq!(parse_load_average("4.14 2.50 1.56 4/125 13967\n"), Some([4.14, 2.5, 1.56]));
        assert_eq!(parse_load_average("1.0 x"), None);
        assert_eq!(load_average_text(Some([0.1, 0.25, 1.0])), "0.10 0.25 1.00");
        assert_eq!(load_average_text(None), "unknown");
    }
}
