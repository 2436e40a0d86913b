//! Percentiles of measured samples, for what a test prints (never for what it asserts).

/// Percentile `p` (0-100) of sorted values; 0 when there are none.
pub fn percentile(sorted: &[u64], p: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let rank = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[rank.min(sorted.len() - 1)]
}

/// "label: n=.. p50=..us .. max=..us" of nanosecond samples.
pub fn summary_us(label: &str, mut values_ns: Vec<u64>) -> String {
    values_ns.sort_unstable();
    let us = |ns: u64| ns as f64 / 1000.0;
    format!(
        "{label}: n={} p50={:.1}us p90={:.1}us p99={:.1}us p99.9={:.1}us max={:.1}us",
        values_ns.len(),
        us(percentile(&values_ns, 50.0)),
        us(percentile(&values_ns, 90.0)),
        us(percentile(&values_ns, 99.0)),
        us(percentile(&values_ns, 99.9)),
        us(values_ns.last().copied().unwrap_or(0)),
    )
}
