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

/// The wall clock as `2026-12-13T05:01:02Z`.
pub fn utc_now_text() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    utc_text(secs)
}

fn utc_text(secs: u64) -> String {
    let (days, rem) = (secs / 86_400, secs % 86_400);
    let (y, m, d) = civil_from_days(days as i64);
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z", rem / 3600, rem / 60 % 60, rem % 60)
}

/// Days since 1970-01-01 to (year, month, day), proleptic Gregorian (H. Hinnant's algorithm; the same as
/// `cli::output_dir` uses for folder names).
fn civil_from_days(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_utc_times() {
        assert_eq!(utc_text(0), "1970-01-01T00:00:00Z");
        assert_eq!(utc_text(20_800 * 86_400 + 3_723), "2026-12-13T01:02:03Z");
    }

    #[test]
    fn parses_load_averages() {
        assert_eq!(parse_load_average("4.14 2.50 1.56 4/125 13967\n"), Some([4.14, 2.5, 1.56]));
        assert_eq!(parse_load_average("1.0 x"), None);
        assert_eq!(load_average_text(Some([0.1, 0.25, 1.0])), "0.10 0.25 1.00");
        assert_eq!(load_average_text(None), "unknown");
    }
}
