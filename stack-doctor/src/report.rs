//! The doctor's report: the counts of each verdict, the printed table and the JSON document.

use serde::Serialize;
use stack_rt::NS_PER_US;

use crate::interruptions::Interruptions;
use crate::item::{Item, Verdict, TIMER_LATENCY};
use crate::probe::ProbeSummary;
use crate::target::StackTarget;

/// How many items got each verdict.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counts {
    pub pass: usize,
    pub warn: usize,
    pub fail: usize,
}

/// Everything the doctor found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// What the stack asks of the machine.
    pub stack: StackTarget,
    pub items: Vec<Item>,
    /// `None` when the probe did not run.
    pub probe: Option<ProbeSummary>,
    /// The spinning probe's gaps and periodic sources; `None` when the probe did not run.
    pub interruptions: Option<Interruptions>,
    pub counts: Counts,
}

impl Report {
    pub fn new(stack: StackTarget, items: Vec<Item>, probe: Option<ProbeSummary>) -> Report {
        let mut counts = Counts::default();
        for item in &items {
            match item.verdict {
                Verdict::Pass => counts.pass += 1,
                Verdict::Warn => counts.warn += 1,
                Verdict::Fail => counts.fail += 1,
            }
        }
        Report { stack, items, probe, interruptions: None, counts }
    }

    pub fn has_fail(&self) -> bool {
        self.counts.fail > 0
    }

    /// `doctor: 9 PASS, 5 WARN, 2 FAIL`.
    pub fn counts_line(&self) -> String {
        format!("doctor: {} PASS, {} WARN, {} FAIL", self.counts.pass, self.counts.warn, self.counts.fail)
    }

    /// One JSON document.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("the report serialises")
    }

    /// The stack's target, the table (item, verdict, found, fix) and the counts line.
    pub fn to_text(&self) -> String {
        let s = &self.stack;
        let mut out = format!(
            "doctor: the stack's cores {} (the plant's {}), SCHED_FIFO {}..={}, period {} us\n",
            s.cores_text(),
            s.plant_core,
            s.realtime_priority,
            s.top_priority,
            s.period_ns / NS_PER_US
        );
        let name_width = self.items.iter().map(|i| i.name.len()).max().unwrap_or(4).max(4);
        let row = |out: &mut String, name: &str, verdict: &str, found: &[String], fix: &[String]| {
            for line in 0..found.len().max(fix.len()).max(1) {
                let (n, v) = if line == 0 { (name, verdict) } else { ("", "") };
                let f = found.get(line).map_or("", String::as_str);
                let x = fix.get(line).map_or("", String::as_str);
                let text = format!("{n:<name_width$}  {v:<7}  {f:<FOUND_WIDTH$}  {x}");
                out.push_str(text.trim_end());
                out.push('\n');
            }
        };
        row(&mut out, "item", "verdict", &["found".to_owned()], &["fix".to_owned()]);
        for item in &self.items {
            let fix = item.fix.as_deref().map(|f| wrap(f, FIX_WIDTH)).unwrap_or_default();
            row(&mut out, item.name, item.verdict.as_str(), &wrap(&item.found, FOUND_WIDTH), &fix);
        }
        if self.probe.is_none() && !self.items.iter().any(|i| i.name == TIMER_LATENCY) {
            out.push_str("no timer_latency item: the probe was given 0 s\n");
        }
        out.push_str(&self.counts_line());
        out.push('\n');
        out
    }
}

/// Width of the table's `found` column.
pub(crate) const FOUND_WIDTH: usize = 60;
/// Width of the table's `fix` column.
pub(crate) const FIX_WIDTH: usize = 56;

/// `text` in lines of at most `width` characters, broken between words (a longer word gets a line of its own).
pub(crate) fn wrap(text: &str, width: usize) -> Vec<String> {
    let mut lines = Vec::new();
    let mut line = String::new();
    for word in text.split_whitespace() {
        if !line.is_empty() && line.chars().count() + 1 + word.chars().count() > width {
            lines.push(std::mem::take(&mut line));
        }
        if !line.is_empty() {
            line.push(' ');
        }
        line.push_str(word);
    }
    if !line.is_empty() {
        lines.push(line);
    }
    lines
}

/// The checks that need no probe, in report order, with `steal` (measured by the caller) in its place.

#[cfg(test)]
mod tests {
    use super::*;
    use crate::item::{CLOCKSOURCE, PREEMPTION, SMT};
    use crate::target::testing::target;

    #[test]
    fn the_report_counts_and_prints_a_table_and_json() {
        let items = vec![
            Item::pass(CLOCKSOURCE, "tsc"),
            Item::warn(SMT, "on", "nosmt"),
            Item::fail(PREEMPTION, "none ".repeat(30), "preempt=full"),
        ];
        let report = Report::new(target(), items, None);
        assert_eq!(report.counts, Counts { pass: 1, warn: 1, fail: 1 });
        assert!(report.has_fail());
        let text = report.to_text();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.last(), Some(&"doctor: 1 PASS, 1 WARN, 1 FAIL"));
        assert!(lines[1].starts_with("item ") && lines[1].contains("verdict") && lines[1].ends_with("fix"), "{text}");
        // Columns line up: every row's verdict starts where the header's does.
        let column = lines[1].find("verdict").expect("the verdict column");
        for verdict in ["PASS", "WARN", "FAIL"] {
            let row = lines.iter().find(|l| l[column..].starts_with(verdict)).expect("a row");
            assert!(row.len() <= column + 9 + FOUND_WIDTH + 2 + FIX_WIDTH, "{row}");
        }
        // The long `found` wraps into the column.
        assert!(lines.iter().filter(|l| l.len() > column && l[..column].trim().is_empty()).count() >= 1, "{text}");
        let json: serde_json::Value = serde_json::from_str(&report.to_json()).expect("JSON");
        assert_eq!(json["counts"]["fail"], 1);
        assert_eq!(json["items"][2]["verdict"], "FAIL");
        assert!(json["items"][0]["fix"].is_null());
        assert!(json["probe"].is_null());
        assert_eq!(json["stack"]["cores"], serde_json::json!([1]));
    }

    #[test]
    fn wrapping_breaks_between_words() {
        assert_eq!(wrap("aa bb cc", 5), ["aa bb", "cc"]);
        assert_eq!(wrap("a verylongword b", 4), ["a", "verylongword", "b"]);
        assert!(wrap("", 5).is_empty());
    }
}
