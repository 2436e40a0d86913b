//! cyclictest (Debian's rt-tests), when it is installed: found on the PATH, run for the bench's duration with the
//! stack's priority and core, and its `-h` histogram parsed into an HDR histogram for the same table.
//!
//! cyclictest truncates each latency to whole microseconds and counts it in bucket `us` (`[us, us + 1)`); a
//! bucket is recorded here at its midpoint, `us + 0.5`, so that it compares without bias with the bench's own
//! nanosecond measurements. Latencies beyond the histogram's range are only counted (`# Histogram Overflows`):
//! one of them is recorded at cyclictest's reported maximum, the others at the end of the range, a lower bound.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use stack_rt::StopSignal;

use stack_telemetry::latency::{HIGHEST_TRACKABLE_NS, LOWEST_DISCERNIBLE_NS, SIGNIFICANT_DIGITS};

/// Range of cyclictest's histogram (`-h`), us: latencies beyond it are only counted.
pub const HISTOGRAM_RANGE_US: u64 = 20_000;

/// The histogram of one cyclictest thread, as printed by `-h`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ThreadHistogram {
    /// (latency in whole microseconds, count) of every non-empty bucket, in bucket order.
    pub buckets: Vec<(u64, u64)>,
    /// `# Total:` (the samples inside the histogram's range).
    pub total: Option<u64>,
    /// `# Min Latencies:`, `# Avg Latencies:`, `# Max Latencies:` (us).
    pub min_us: Option<u64>,
    pub avg_us: Option<u64>,
    pub max_us: Option<u64>,
    /// `# Histogram Overflows:` (samples beyond the histogram's range).
    pub overflows: u64,
}

impl ThreadHistogram {
    /// Samples in the histogram's buckets.
    pub fn bucket_count(&self) -> u64 {
        self.buckets.iter().map(|&(_, n)| n).sum()
    }

    /// Every sample cyclictest took: the buckets plus the overflows.
    pub fn sample_count(&self) -> u64 {
        self.bucket_count() + self.overflows
    }
}

/// cyclictest's output could not be read as a histogram.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CyclictestParseError {
    #[error("cyclictest printed no histogram rows (was it run with -h?)")]
    NoHistogram,
    #[error("cyclictest output line {line}: `{text}` is not a number")]
    BadNumber { line: usize, text: String },
    #[error("cyclictest output line {line}: {found} thread columns, the first row had {expected}")]
    RowWidth { line: usize, expected: usize, found: usize },
    #[error("cyclictest thread {thread}: `# Total: {total}` but the buckets hold {sum} samples")]
    TotalMismatch { thread: usize, total: u64, sum: u64 },
}

fn number(line: usize, text: &str) -> Result<u64, CyclictestParseError> {
    text.parse().map_err(|_| CyclictestParseError::BadNumber { line, text: text.to_owned() })
}

/// Parses cyclictest's `-h` output (with or without `-q`): histogram rows `<us> <count per thread>...` and the
/// summary lines `# Total:`, `# Min Latencies:`, `# Avg Latencies:`, `# Max Latencies:`, `# Histogram Overflows:`.
/// Other lines (`# Histogram`, `# /dev/cpu_dma_latency set to 0us`, the overflow cycle numbers, status lines)
/// are skipped. Returns one histogram per thread.
pub fn parse_histogram(text: &str) -> Result<Vec<ThreadHistogram>, CyclictestParseError> {
    let mut threads: Vec<ThreadHistogram> = Vec::new();
    // Summary values seen before the thread count is known are kept until the end.
    let mut summary: Vec<(&str, usize, Vec<u64>)> = Vec::new();
    for (index, raw) in text.lines().enumerate() {
        let line = index + 1;
        let trimmed = raw.trim();
        if let Some(comment) = trimmed.strip_prefix('#') {
            let comment = comment.trim();
            let keys = [
                ("Total:", "total"),
                ("Min Latencies:", "min"),
                ("Avg Latencies:", "avg"),
                ("Max Latencies:", "max"),
                ("Histogram Overflows:", "overflows"),
            ];
            for (prefix, key) in keys {
                if let Some(rest) = comment.strip_prefix(prefix) {
                    let values = rest.split_whitespace().map(|v| number(line, v)).collect::<Result<Vec<_>, _>>()?;
                    summary.push((key, line, values));
                }
            }
            continue;
        }
        let mut fields = trimmed.split_whitespace();
        let Some(first) = fields.next() else { continue };
        // Histogram rows consist of digits only; anything else (`T: 0 ( 123) P:80 ...`, `policy: fifo`) is a
        // status line.
        if !first.bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        let bucket_us = number(line, first)?;
        let counts = fields.map(|v| number(line, v)).collect::<Result<Vec<_>, _>>()?;
        if threads.is_empty() {
            if counts.is_empty() {
                return Err(CyclictestParseError::RowWidth { line, expected: 1, found: 0 });
            }
            threads = vec![ThreadHistogram::default(); counts.len()];
        }
        if counts.len() != threads.len() {
            return Err(CyclictestParseError::RowWidth { line, expected: threads.len(), found: counts.len() });
        }
        for (thread, count) in threads.iter_mut().zip(counts) {
            if count > 0 {
                thread.buckets.push((bucket_us, count));
            }
        }
    }
    if threads.is_empty() {
        return Err(CyclictestParseError::NoHistogram);
    }
    for (key, line, values) in summary {
        if values.len() != threads.len() {
            return Err(CyclictestParseError::RowWidth { line, expected: threads.len(), found: values.len() });
        }
        for (thread, value) in threads.iter_mut().zip(values) {
            match key {
                "total" => thread.total = Some(value),
                "min" => thread.min_us = Some(value),
                "avg" => thread.avg_us = Some(value),
                "max" => thread.max_us = Some(value),
                _ => thread.overflows = value,
            }
        }
    }
    for (index, thread) in threads.iter().enumerate() {
        let sum = thread.bucket_count();
        if let Some(total) = thread.total.filter(|&total| total != sum) {
            return Err(CyclictestParseError::TotalMismatch { thread: index, total, sum });
        }
    }
    Ok(threads)
}

/// An HDR histogram (ns, the bounds of [`stack_telemetry::latency::LatencySet`]) of one cyclictest thread: each bucket at
/// its midpoint; of the overflows, one at the reported maximum and the rest at the end of the range `range_us`.
pub fn to_hdr(thread: &ThreadHistogram, range_us: u64) -> Histogram<u64> {
    let mut histogram = Histogram::new_with_bounds(LOWEST_DISCERNIBLE_NS, HIGHEST_TRACKABLE_NS, SIGNIFICANT_DIGITS)
        .expect("the latency set's bounds are valid");
    for &(bucket_us, count) in &thread.buckets {
        histogram.saturating_record_n(bucket_us * 1_000 + 500, count);
    }
    if thread.overflows > 0 {
        let range_end_ns = range_us * 1_000;
        let mut rest = thread.overflows;
        if let Some(max_us) = thread.max_us.filter(|&max_us| max_us >= range_us) {
            histogram.saturating_record(max_us * 1_000);
            rest -= 1;
        }
        histogram.saturating_record_n(range_end_ns, rest);
    }
    histogram
}

/// How to run cyclictest.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CyclictestSpec {
    pub priority: i32,
    pub core: Option<usize>,
    /// Whole seconds (`-D`).
    pub duration_s: u64,
    pub range_us: u64,
    /// Pass `--default-system`: leave /dev/cpu_dma_latency alone, as the stack does unless
    /// `stack.zero_dma_latency` is set (cyclictest holds it at 0 by default).
    pub default_system: bool,
}

impl CyclictestSpec {
    /// `-m -p<prio> -i1000 -h<range> -q -D<s> [-a <core>] -t1 [--default-system]`.
    pub fn args(&self) -> Vec<String> {
        let mut args = vec![
            "-m".to_string(),
            format!("-p{}", self.priority),
            "-i1000".into(),
            format!("-h{}", self.range_us),
            "-q".into(),
            format!("-D{}", self.duration_s),
        ];
        if let Some(core) = self.core {
            args.extend(["-a".to_string(), core.to_string()]);
        }
        args.push("-t1".into());
        if self.default_system {
            args.push("--default-system".into());
        }
        args
    }
}

/// The cyclictest executable on the PATH, if any.
pub fn find() -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|dir| dir.join("cyclictest")).find(|candidate| is_executable(candidate))
}

fn is_executable(path: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(path).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
}

/// What `cyclictest --help` says about itself.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct CyclictestInfo {
    /// `2.40` from `cyclictest V 2.40`.
    pub version: Option<String>,
    pub supports_default_system: bool,
}

/// Reads the version and options from `cyclictest --help`.
pub fn info(path: &Path) -> CyclictestInfo {
    let Ok(output) = Command::new(path).arg("--help").stdin(Stdio::null()).output() else {
        return CyclictestInfo::default();
    };
    let text = format!("{}{}", String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr));
    parse_help(&text)
}

fn parse_help(text: &str) -> CyclictestInfo {
    let version = text.lines().find_map(|line| {
        let rest = line.trim().strip_prefix("cyclictest")?.trim_start();
        let version = rest.strip_prefix('V').or_else(|| rest.strip_prefix('v'))?.trim();
        (!version.is_empty()).then(|| version.split_whitespace().next().unwrap_or(version).to_owned())
    });
    CyclictestInfo { version, supports_default_system: text.contains("--default-system") }
}

/// A finished cyclictest run.
#[derive(Debug, Clone)]
pub struct CyclictestRun {
    pub command: String,
    pub thread: ThreadHistogram,
    pub histogram: Histogram<u64>,
    /// Non-histogram lines cyclictest wrote to stderr (warnings).
    pub stderr: String,
}

/// How long cyclictest may run past its duration before it is killed.
const OVERRUN_S: u64 = 30;

/// Why a cyclictest run gave no histogram. `command` is the command line as run.
#[derive(Debug, thiserror::Error)]
pub enum CyclictestError {
    #[error("starting `{command}`: {source}")]
    Start {
        command: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cyclictest's {0} is not piped")]
    NotPiped(&'static str),
    #[error("waiting for cyclictest: {0}")]
    Wait(#[source] std::io::Error),
    #[error("`{command}` did not finish within its duration + {OVERRUN_S} s; killed")]
    Overran { command: String },
    #[error("`{command}` failed ({status}): {stderr}")]
    Failed { command: String, status: std::process::ExitStatus, stderr: String },
    #[error("`{command}`: {source}")]
    Parse {
        command: String,
        #[source]
        source: CyclictestParseError,
    },
    #[error("cyclictest printed no thread")]
    NoThread,
}

/// Runs cyclictest as `spec` says and parses its histogram. A stop request sends it SIGINT (it then prints its
/// histogram and exits); it is killed if it overruns its duration by 30 s.
pub fn run(path: &Path, spec: &CyclictestSpec, stop: &StopSignal) -> Result<CyclictestRun, CyclictestError> {
    let args = spec.args();
    let command_text = format!("{} {}", path.display(), args.join(" "));
    let mut child = Command::new(path)
        .args(&args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|source| CyclictestError::Start { command: command_text.clone(), source })?;
    // The histogram is larger than a pipe's buffer: read while it runs.
    let mut stdout = child.stdout.take().ok_or(CyclictestError::NotPiped("stdout"))?;
    let mut stderr = child.stderr.take().ok_or(CyclictestError::NotPiped("stderr"))?;
    let out_reader = std::thread::spawn(move || {
        let mut text = String::new();
        let _ = stdout.read_to_string(&mut text);
        text
    });
    let err_reader = std::thread::spawn(move || {
        let mut text = String::new();
        let _ = stderr.read_to_string(&mut text);
        text
    });
    let deadline = Instant::now() + Duration::from_secs(spec.duration_s + OVERRUN_S);
    let mut interrupted = false;
    let status = loop {
        match child.try_wait() {
            Ok(Some(status)) => break Ok(status),
            Ok(None) => {}
            Err(e) => break Err(CyclictestError::Wait(e)),
        }
        if stop.is_stop_requested() && !interrupted {
            interrupted = true;
            // SAFETY: kill with the pid of a child we own and have not reaped.
            unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            break Err(CyclictestError::Overran { command: command_text.clone() });
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let out = out_reader.join().unwrap_or_default();
    let err = err_reader.join().unwrap_or_default();
    let status = status?;
    if !status.success() {
        return Err(CyclictestError::Failed { command: command_text, status, stderr: err.trim().to_owned() });
    }
    let threads =
        parse_histogram(&out).map_err(|source| CyclictestError::Parse { command: command_text.clone(), source })?;
    let thread = threads.into_iter().next().ok_or(CyclictestError::NoThread)?;
    let histogram = to_hdr(&thread, spec.range_us);
    Ok(CyclictestRun { command: command_text, thread, histogram, stderr: err })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// Whatever cyclictest (or something else) printed, the parser returns histograms or an error.
        #[test]
        fn any_output_parses_or_is_refused(text in "[ -~\n]{0,300}") {
            let _ = parse_histogram(&text);
        }

        #[test]
        fn a_cut_or_mangled_histogram_is_parsed_or_refused(cut in 0usize..2000, junk in "[ -~]{0,12}") {
            let cut = cut.min(ONE_THREAD.len());
            let _ = parse_histogram(&format!("{}{junk}", &ONE_THREAD[..cut]));
        }
    }

    /// Real output of `cyclictest -m -p80 -i1000 -h30 -q -D3 -a 1 -t1` on this kind of VM, cut to a 30 us range
    /// (the form is cyclictest 2.40's; the counts are made up to sum up).
    const ONE_THREAD: &str = "\
# /dev/cpu_dma_latency set to 0us
# Histogram
000000 000000
000001 000000
000002 000000
000003 000000
000004 000000
000005 000000
000006 000000
000007 000000
000008 000000
000009 000000
000010 000000
000011 000000
000012 000000
000013 000000
000014 000000
000015 000000
000016 000000
000017 000000
000018 000001
000019 000002
000020 000005
000021 000008
000022 000019
000023 000016
000024 000022
000025 000025
000026 000027
000027 000018
000028 000024
000029 000029
# Total: 000000196
# Min Latencies: 00018
# Avg Latencies: 00175
# Max Latencies: 100071
# Histogram Overflows: 00004
# Histogram Overflow at cycle number:
# Thread 0: 00281 00301 00380 00773
";

    #[test]
    fn parses_one_thread() {
        let threads = parse_histogram(ONE_THREAD).expect("parses");
        assert_eq!(threads.len(), 1);
        let t = &threads[0];
        assert_eq!(t.buckets.first(), Some(&(18, 1)));
        assert_eq!(t.buckets.last(), Some(&(29, 29)));
        assert_eq!(t.buckets.len(), 12);
        assert_eq!(t.bucket_count(), 196);
        assert_eq!(t.total, Some(196));
        assert_eq!((t.min_us, t.avg_us, t.max_us), (Some(18), Some(175), Some(100_071)));
        assert_eq!(t.overflows, 4);
        assert_eq!(t.sample_count(), 200);
    }

    #[test]
    fn converts_to_an_hdr_histogram_of_nanoseconds() {
        let thread = &parse_histogram(ONE_THREAD).expect("parses")[0];
        let h = to_hdr(thread, 30);
        assert_eq!(h.len(), 200);
        // Buckets at their midpoints (within the histogram's 0.1 %).
        assert!(h.equivalent(h.min(), 18_500), "min {}", h.min());
        assert_eq!(h.count_at(29_500), 29);
        // One overflow at the reported maximum, three at the end of the 30 us range.
        assert!(h.equivalent(h.max(), 100_071_000), "max {}", h.max());
        assert_eq!(h.count_at(30_000), 3);
    }

    #[test]
    fn parses_several_threads_and_status_lines() {
        let text = "\
policy: fifo: loadavg: 0.10 0.20 0.30 1/150 2022
T: 0 ( 2013) P:80 I:1000 C:   5 Min:      2 Act:    3 Avg:    3 Max:       4
# Histogram
000000 000000 000000
000002 000001 000003
000003 000003 000000
000004 000001 000002
# Total: 000000005 000000005
# Min Latencies: 00002 00002
# Avg Latencies: 00003 00003
# Max Latencies: 00004 00004
# Histogram Overflows: 00000 00000
# Histogram Overflow at cycle number:
# Thread 0:
# Thread 1:
";
        let threads = parse_histogram(text).expect("parses");
        assert_eq!(threads.len(), 2);
        assert_eq!(threads[0].buckets, vec![(2, 1), (3, 3), (4, 1)]);
        assert_eq!(threads[1].buckets, vec![(2, 3), (4, 2)]);
        assert!(threads.iter().all(|t| t.total == Some(5) && t.overflows == 0 && t.max_us == Some(4)));
        // Without overflows nothing lands at the end of the range.
        assert_eq!(to_hdr(&threads[1], 4).len(), 5);
    }

    #[test]
    fn rejects_what_is_not_a_histogram() {
        let cases: &[(&str, CyclictestParseError)] = &[
            ("", CyclictestParseError::NoHistogram),
            ("# Histogram\n# Total: 000000000\n", CyclictestParseError::NoHistogram),
            ("000001 000002\n000002 00x003\n", CyclictestParseError::BadNumber { line: 2, text: "00x003".into() }),
            (
                "000001 000002\n000002 000001 000004\n",
                CyclictestParseError::RowWidth { line: 2, expected: 1, found: 2 },
            ),
            ("000001\n", CyclictestParseError::RowWidth { line: 1, expected: 1, found: 0 }),
            (
                "000001 000002\n# Total: 000000003\n",
                CyclictestParseError::TotalMismatch { thread: 0, total: 3, sum: 2 },
            ),
            (
                "000001 000002\n# Max Latencies: 00001 00002\n",
                CyclictestParseError::RowWidth { line: 2, expected: 1, found: 2 },
            ),
        ];
        for (text, expected) in cases {
            assert_eq!(parse_histogram(text).as_ref(), Err(expected), "{text:?}");
        }
    }

    #[test]
    fn reads_version_and_options_from_help() {
        let help = "cyclictest V 2.40\nUsage:\ncyclictest <options>\n\n         --default-system  Don't attempt to tune the system from cyclictest.\n";
        assert_eq!(parse_help(help), CyclictestInfo { version: Some("2.40".into()), supports_default_system: true });
        assert_eq!(
            parse_help("cyclictest V 1.00\nUsage:\n"),
            CyclictestInfo { version: Some("1.00".into()), supports_default_system: false }
        );
        assert_eq!(parse_help("something else"), CyclictestInfo::default());
    }

    #[test]
    fn command_line_is_the_documented_one() {
        let spec =
            CyclictestSpec { priority: 80, core: Some(1), duration_s: 20, range_us: 20_000, default_system: true };
        assert_eq!(spec.args().join(" "), "-m -p80 -i1000 -h20000 -q -D20 -a 1 -t1 --default-system");
        let spec = CyclictestSpec { core: None, default_system: false, ..spec };
        assert_eq!(spec.args().join(" "), "-m -p80 -i1000 -h20000 -q -D20 -t1");
    }
}
