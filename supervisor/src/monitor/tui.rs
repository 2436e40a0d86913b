//! The terminal UI of `supervisor monitor`: the selected stack's header, children, latency, misses, holds, joints
//! and sparklines, and a fleet table when the source sees several stacks. Redrawn about ten times a second; `q`,
//! Esc or Ctrl-C quits. The terminal is restored on every way out, a panic included (ratatui's panic hook).

use std::collections::HashMap;
use std::time::Duration;

use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Cell, Paragraph, Row, Sparkline, Table, TableState};
use ratatui::Frame;
use stack_rt::StopSignal;
use stack_telemetry::live::LiveStatus;

use super::history::{History, Series};
use super::source::{StatusSource, GONE};
use super::text::{
    band_text, band_use, e2e_p99_text, elapsed_text, hold_causes, joint_name, miss_causes, uptime_text, verdict_text,
    window_cells,
};
use super::MonitorError;

/// How long the UI waits for a key before it polls the source and redraws.
const REDRAW_PERIOD: Duration = Duration::from_millis(100);
/// Characters of a joint's band bar.
const BAR_WIDTH: usize = 10;
const LATENCY_TITLE: &str = " latency (us) ";
const JOINTS_TITLE: &str = " joints (rad, N m) ";
/// Rows of the sparklines (with their frame).
const SPARKLINE_ROWS: u16 = 8;
/// The band use from which a joint is shown as near its band's edge.
const NEAR_BAND: f64 = 0.8;

/// Restores the terminal when dropped.
struct Restore;

impl Drop for Restore {
    fn drop(&mut self) {
        ratatui::restore();
    }
}

/// Runs the terminal UI on `source` until the user quits or `stop` is requested (SIGINT, SIGTERM).
pub fn run(source: &mut dyn StatusSource, waiting_for: &str, stop: &StopSignal) -> Result<(), MonitorError> {
    let terminal = ratatui::try_init();
    // Made before the error check: a terminal half set up is restored too.
    let _restore = Restore;
    let mut terminal = terminal.map_err(MonitorError::Terminal)?;
    let mut app = App { waiting_for: waiting_for.to_string(), ..App::default() };
    while !stop.is_stop_requested() {
        app.update(source.poll()?);
        terminal.draw(|frame| app.draw(frame)).map_err(MonitorError::Terminal)?;
        if !event::poll(REDRAW_PERIOD).map_err(MonitorError::Terminal)? {
            continue;
        }
        if let Event::Key(key) = event::read().map_err(MonitorError::Terminal)? {
            if key.kind != KeyEventKind::Press {
                continue;
            }
            match key.code {
                KeyCode::Char('q') | KeyCode::Esc => return Ok(()),
                KeyCode::Char('c') if key.modifiers.contains(KeyModifiers::CONTROL) => return Ok(()),
                KeyCode::Up => app.selected = app.selected.saturating_sub(1),
                KeyCode::Down => app.selected = (app.selected + 1).min(app.stacks.len().saturating_sub(1)),
                _ => {}
            }
        }
    }
    Ok(())
}

/// What the UI shows.
#[derive(Default)]
struct App {
    /// The run the UI waits for before its first status.
    waiting_for: String,
    stacks: Vec<LiveStatus>,
    /// The sparklines' series, by stack.
    histories: HashMap<String, History>,
    selected: usize,
}

fn stack_key(status: &LiveStatus) -> String {
    format!("{}/{}", status.host, status.run_tag)
}

impl App {
    fn update(&mut self, stacks: Vec<LiveStatus>) {
        for status in &stacks {
            self.histories.entry(stack_key(status)).or_default().add(status);
        }
        self.histories.retain(|key, _| stacks.iter().any(|s| stack_key(s) == *key));
        self.stacks = stacks;
        self.selected = self.selected.min(self.stacks.len().saturating_sub(1));
    }

    fn draw(&self, frame: &mut Frame) {
        let area = frame.area();
        let Some(status) = self.stacks.get(self.selected) else {
            let text = format!("waiting for the first status of {} ... (q quits)", self.waiting_for);
            frame.render_widget(Paragraph::new(text).block(Block::bordered().title(" supervisor monitor ")), area);
            return;
        };
        let fleet_rows = if self.stacks.len() > 1 { self.stacks.len().min(8) as u16 + 3 } else { 0 };
        let (_, failures) = verdict_text(status);
        let header_rows = 3 + failures.len().min(4) as u16 + 2;
        let latency_rows = status.latency.len().max(1) as u16 + 4;
        let joint_rows = status.joints.len().max(1) as u16 + 3;
        let [fleet, header, middle, latency, joints, sparks, _, footer] = Layout::vertical([
            Constraint::Length(fleet_rows),
            Constraint::Length(header_rows),
            Constraint::Length(9),
            Constraint::Length(latency_rows),
            Constraint::Length(joint_rows),
            Constraint::Length(SPARKLINE_ROWS),
            Constraint::Min(0),
            Constraint::Length(1),
        ])
        .areas(area);
        if fleet_rows > 0 {
            self.draw_fleet(frame, fleet);
        }
        draw_header(frame, header, status);
        let [children, misses, holds] =
            Layout::horizontal([Constraint::Percentage(46), Constraint::Percentage(26), Constraint::Percentage(28)])
                .areas(middle);
        draw_children(frame, children, status);
        frame.render_widget(cause_table(" misses by cause ", &miss_causes(&status.misses)), misses);
        frame.render_widget(cause_table(" holds by cause ", &hold_causes(&status.holds)), holds);
        draw_latency(frame, latency, status);
        draw_joints(frame, joints, status);
        if let Some(history) = self.histories.get(&stack_key(status)) {
            draw_sparklines(frame, sparks, status, history);
        }
        let mut keys = String::from(" q quit");
        if self.stacks.len() > 1 {
            keys.push_str(" | Up/Down select a stack");
        }
        if status.state == "finished" || status.state == GONE {
            keys.push_str(" | the run has ended: its last status stays on screen");
        }
        frame.render_widget(Paragraph::new(keys).style(Style::new().fg(Color::DarkGray)), footer);
    }

    fn draw_fleet(&self, frame: &mut Frame, area: Rect) {
        let rows = self.stacks.iter().map(|s| {
            let (verdict, _) = verdict_text(s);
            Row::new([
                Cell::from(s.host.clone()),
                Cell::from(s.run_tag.clone()),
                Cell::from(s.state.clone()).style(state_style(&s.state)),
                Cell::from(elapsed_text(s)),
                Cell::from(e2e_p99_text(s)),
                Cell::from(s.misses.total.to_string()),
                Cell::from(s.holds.total.to_string()),
                Cell::from(verdict).style(verdict_style(verdict)),
            ])
        });
        let widths = [
            Constraint::Length(16),
            Constraint::Length(28),
            Constraint::Length(10),
            Constraint::Length(22),
            Constraint::Length(14),
            Constraint::Length(8),
            Constraint::Length(8),
            Constraint::Length(8),
        ];
        let header = Row::new(["host", "run", "state", "elapsed", "e2e p99 1 s", "misses", "holds", "verdict"])
            .style(Style::new().add_modifier(Modifier::BOLD));
        let table = Table::new(rows, widths)
            .header(header)
            .block(Block::bordered().title(" stacks "))
            .row_highlight_style(Style::new().add_modifier(Modifier::REVERSED))
            .highlight_symbol("> ");
        let mut state = TableState::default().with_selected(Some(self.selected));
        frame.render_stateful_widget(table, area, &mut state);
    }
}

fn state_style(state: &str) -> Style {
    let color = match state {
        "running" => Color::Green,
        "starting" | "stopping" | "restoring" | "stalled" => Color::Yellow,
        "finished" => Color::Cyan,
        "stopped" => Color::DarkGray,
        _ => Color::Red,
    };
    Style::new().fg(color).add_modifier(Modifier::BOLD)
}

fn verdict_style(verdict: &str) -> Style {
    match verdict {
        "PASS" => Style::new().fg(Color::Green).add_modifier(Modifier::BOLD),
        "FAIL" => Style::new().fg(Color::Red).add_modifier(Modifier::BOLD),
        _ => Style::new(),
    }
}

fn bold() -> Style {
    Style::new().add_modifier(Modifier::BOLD)
}

fn draw_header(frame: &mut Frame, area: Rect, s: &LiveStatus) {
    let field = |name: &str, value: String| [Span::raw(format!("{name} ")), Span::styled(value, bold())];
    let sep = || Span::raw(" | ");
    let mut first = Vec::new();
    for (idx, (name, value)) in [
        ("host", s.host.clone()),
        ("pid", s.pid.to_string()),
        ("arm", s.arm.clone()),
        ("controller", s.controller.clone()),
        ("observer", s.observer.clone()),
        ("mode", s.mode.clone()),
    ]
    .into_iter()
    .enumerate()
    {
        if idx > 0 {
            first.push(sep());
        }
        first.extend(field(name, value));
    }
    let mut second = vec![Span::raw("state "), Span::styled(s.state.clone(), state_style(&s.state)), sep()];
    second.extend(field("elapsed", elapsed_text(s)));
    for (name, value) in [
        ("seq", s.seq),
        ("recorded", s.cycles_recorded),
        ("lost", s.lost_cycles),
        ("overflow", s.telemetry_overflow),
        ("degraded", s.degraded_cycles),
        ("band violations", s.band_violations),
    ] {
        second.push(sep());
        second.extend(field(name, value.to_string()));
    }
    let (verdict, failures) = verdict_text(s);
    let mut lines = vec![
        Line::from(first),
        Line::from(second),
        Line::from(vec![Span::raw("verdict "), Span::styled(verdict, verdict_style(verdict))]),
    ];
    let shown = failures.len().min(4);
    lines.extend(failures[..shown].iter().map(|f| Line::styled(format!("  {f}"), Style::new().fg(Color::Red))));
    if failures.len() > shown {
        lines.push(Line::raw(format!("  ... and {} more", failures.len() - shown)));
    }
    let title = format!(" run {} ", s.run_tag);
    frame.render_widget(Paragraph::new(lines).block(Block::bordered().title(title)), area);
}

fn header_row<const N: usize>(names: [&'static str; N]) -> Row<'static> {
    Row::new(names).style(bold())
}

fn draw_children(frame: &mut Frame, area: Rect, s: &LiveStatus) {
    let rows = s.children.iter().map(|c| {
        Row::new([
            Cell::from(c.name.clone()),
            Cell::from(if c.pid == 0 { "-".to_string() } else { c.pid.to_string() }),
            Cell::from(c.state.clone()).style(state_style(&c.state)),
            Cell::from(if c.pid == 0 { "-".to_string() } else { uptime_text(c.uptime_s) }),
            Cell::from(c.restarts.to_string()),
        ])
    });
    let widths = [
        Constraint::Length(11),
        Constraint::Length(8),
        Constraint::Length(10),
        Constraint::Length(13),
        Constraint::Length(8),
    ];
    let table = Table::new(rows, widths)
        .header(header_row(["process", "pid", "state", "up", "restarts"]))
        .block(Block::bordered().title(" children "));
    frame.render_widget(table, area);
}

/// A table of (cause, count) rows, the first (the total) in bold.
fn cause_table<'a>(title: &'a str, rows: &[(&'a str, u64)]) -> Table<'a> {
    let rows = rows.iter().enumerate().map(|(idx, (name, count))| {
        let style = if idx == 0 { bold() } else { Style::new() };
        let count_style = if *count > 0 && idx > 0 { Style::new().fg(Color::Yellow) } else { style };
        let count = Cell::from(Line::from(count.to_string()).right_aligned()).style(count_style);
        Row::new([Cell::from(*name).style(style), count])
    });
    Table::new(rows, [Constraint::Length(22), Constraint::Length(8)]).block(Block::bordered().title(title))
}

fn draw_latency(frame: &mut Frame, area: Rect, s: &LiveStatus) {
    // Two header lines: the window over the first of its columns, then the figure.
    let mut header = vec![Cell::from(vec![Line::raw(""), Line::raw("hop")])];
    for window in ["last 1 s", "last 10 s", "last 60 s"] {
        for (idx, figure) in ["p50", "p99", "p99.9", "max"].into_iter().enumerate() {
            let top = if idx == 0 { window } else { "" };
            header.push(Cell::from(vec![Line::raw(top), Line::from(figure).right_aligned()]));
        }
    }
    if s.latency.is_empty() {
        return no_figures(frame, area, LATENCY_TITLE);
    }
    let rows = s.latency.iter().map(|hop| {
        let mut cells = vec![Cell::from(hop.name.clone())];
        for window in [&hop.last_1s, &hop.last_10s, &hop.last_60s] {
            cells.extend(window_cells(window).map(|v| Cell::from(Line::from(v).right_aligned())));
        }
        Row::new(cells)
    });
    let mut widths = vec![Constraint::Length(26)];
    widths.extend([Constraint::Length(9); 12]);
    let table = Table::new(rows, widths)
        .header(Row::new(header).height(2).style(bold()))
        .block(Block::bordered().title(LATENCY_TITLE));
    frame.render_widget(table, area);
}

fn draw_joints(frame: &mut Frame, area: Rect, s: &LiveStatus) {
    if s.joints.is_empty() {
        return no_figures(frame, area, JOINTS_TITLE);
    }
    let number =
        |v: f64, text: String| Cell::from(Line::from(if v.is_finite() { text } else { "-".into() }).right_aligned());
    let rows = s.joints.iter().enumerate().map(|(idx, joint)| {
        Row::new([
            Cell::from(joint_name(s, idx)),
            number(joint.position, format!("{:.5}", joint.position)),
            number(joint.reference, format!("{:.5}", joint.reference)),
            number(joint.error, format!("{:+.3e}", joint.error)),
            Cell::from(band_text(joint)),
            Cell::from(band_bar(band_use(joint))),
            number(joint.max_error, format!("{:.3e}", joint.max_error)),
            number(joint.rmse, format!("{:.3e}", joint.rmse)),
            number(joint.torque, format!("{:+.3}", joint.torque)),
        ])
    });
    let widths = [
        Constraint::Length(14),
        Constraint::Length(11),
        Constraint::Length(11),
        Constraint::Length(11),
        Constraint::Length(22),
        Constraint::Length(BAR_WIDTH as u16 + 6),
        Constraint::Length(10),
        Constraint::Length(10),
        Constraint::Length(10),
    ];
    let header = Row::new([
        Cell::from("joint"),
        Cell::from(Line::from("position").right_aligned()),
        Cell::from(Line::from("reference").right_aligned()),
        Cell::from(Line::from("error").right_aligned()),
        Cell::from("band [low, high]"),
        Cell::from("band use"),
        Cell::from(Line::from("max error").right_aligned()),
        Cell::from(Line::from("RMSE").right_aligned()),
        Cell::from(Line::from("torque").right_aligned()),
    ])
    .style(bold());
    let table = Table::new(rows, widths).header(header).block(Block::bordered().title(JOINTS_TITLE));
    frame.render_widget(table, area);
}

/// How much of its band a joint uses, as a bar: green, yellow near the edge, red outside.
fn band_bar(band_use: Option<f64>) -> Line<'static> {
    let Some(used) = band_use else { return Line::raw("no band") };
    let filled = ((used * BAR_WIDTH as f64).round() as usize).min(BAR_WIDTH);
    let color = if used >= 1.0 {
        Color::Red
    } else if used >= NEAR_BAND {
        Color::Yellow
    } else {
        Color::Green
    };
    Line::from(vec![
        Span::styled("█".repeat(filled), Style::new().fg(color)),
        Span::styled("·".repeat(BAR_WIDTH - filled), Style::new().fg(Color::DarkGray)),
        Span::styled(format!("{:>5.0}%", used * 100.0), Style::new().fg(color)),
    ])
}

/// The sparklines, each titled with the current figure (`-` when there is none).
fn draw_sparklines(frame: &mut Frame, area: Rect, s: &LiveStatus, history: &History) {
    let [e2e, error, misses] = Layout::horizontal([Constraint::Ratio(1, 3); 3]).areas(area);
    let spark = |frame: &mut Frame, area: Rect, title: String, series: &Series, color: Color| {
        let block = Block::bordered().title(format!(" {title} "));
        let width = block.inner(area).width as usize;
        let sparkline = Sparkline::default().block(block).data(series.last(width)).style(Style::new().fg(color));
        frame.render_widget(sparkline, area);
    };
    let largest = s.joints.iter().map(|j| j.error.abs()).filter(|e| e.is_finite()).reduce(f64::max);
    let largest = largest.map_or_else(|| "-".to_string(), |e| format!("{e:.2e} rad"));
    let per_second = history.misses_per_s.newest().map_or_else(|| "-".to_string(), |v| v.to_string());
    spark(frame, e2e, format!("e2e p99 1 s: {}", e2e_p99_text(s)), &history.e2e_p99_us, Color::Cyan);
    spark(frame, error, format!("largest |error|: {largest}"), &history.max_error_urad, Color::Magenta);
    spark(frame, misses, format!("misses per second: {per_second}"), &history.misses_per_s, Color::Yellow);
}

/// A titled frame saying that no figures have come yet.
fn no_figures(frame: &mut Frame, area: Rect, title: &'static str) {
    let text = Paragraph::new("(no figures yet)").style(Style::new().fg(Color::DarkGray));
    frame.render_widget(text.block(Block::bordered().title(title)), area);
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratatui::backend::TestBackend;
    use ratatui::Terminal;
    use stack_telemetry::live::{ChildStatus, JointStatus, LatencyWindows, LiveVerdict, WindowPercentiles};

    fn status(run_tag: &str, host: &str) -> LiveStatus {
        let window = |p99: f64| WindowPercentiles { p50: 20.0, p99, p99_9: p99 * 2.0, max: p99 * 3.0, count: 1000 };
        let hop = |name: &str| LatencyWindows {
            name: name.into(),
            last_1s: window(84.0),
            last_10s: window(90.0),
            last_60s: window(120.5),
        };
        let child = |name: &str, pid, state: &str| ChildStatus {
            name: name.into(),
            pid,
            state: state.into(),
            uptime_s: 12.5,
            restarts: 1,
        };
        let joint = |error| JointStatus {
            position: 0.5,
            velocity: 0.1,
            reference: 0.5 - error,
            error,
            band_upper: Some(1e-3),
            band_lower: Some(-1e-3),
            torque: 3.25,
            max_error: 9e-4,
            rmse: 1e-4,
        };
        let mut status = LiveStatus {
            version: 1,
            run_tag: run_tag.into(),
            host: host.into(),
            pid: 4242,
            state: "running".into(),
            mode: "realtime".into(),
            arm: "panda".into(),
            controller: "apptmc".into(),
            observer: "usosmo".into(),
            joint_names: vec!["shoulder".into(), "elbow".into(), "wrist".into()],
            elapsed_s: 12.3,
            duration_s: Some(20.0),
            seq: 12300,
            cycles_recorded: 12300,
            latency: vec![hop("end_to_end"), hop("hop_state_to_observer")],
            children: vec![
                child("plant", 101, "running"),
                child("observer", 102, "restoring"),
                child("controller", 0, "dead"),
            ],
            joints: vec![joint(2e-4), joint(-8.5e-4), joint(1.5e-3)],
            verdict: LiveVerdict { pass: false, failures: vec!["end_to_end p99 312.4 us > 250 us".into()] },
            updated_unix_ms: 1,
            ..LiveStatus::default()
        };
        status.misses.total = 3;
        status.misses.plant_wakeup = 3;
        status
    }

    fn render(app: &App) -> String {
        let mut terminal = Terminal::new(TestBackend::new(160, 50)).expect("test terminal");
        terminal.draw(|frame| app.draw(frame)).expect("draw");
        let buffer = terminal.backend().buffer();
        (0..buffer.area.height)
            .map(|y| (0..buffer.area.width).map(|x| buffer[(x, y)].symbol()).collect::<String>())
            .collect::<Vec<_>>()
            .join("\n")
    }

    #[test]
    fn one_stack_shows_its_header_children_latency_joints_and_verdict() {
        let mut app = App::default();
        app.update(vec![status("ax-1-0-a", "vm")]);
        let screen = render(&app);
        for expected in [
            "run ax-1-0-a",
            "controller apptmc",
            "state running",
            "elapsed 12.3 / 20.0 s",
            "verdict FAIL",
            "end_to_end p99 312.4 us > 250 us",
            "restoring",
            "hop_state_to_observer",
            "last 10 s",
            "120.5",
            "shoulder",
            "late plant wake-up",
            "e2e p99 1 s: 84 us",
        ] {
            assert!(screen.contains(expected), "{expected:?} is not on the screen:\n{screen}");
        }
        assert!(!screen.contains("stacks"), "one stack has no fleet table:\n{screen}");
        let wrist = screen.lines().find(|l| l.contains("wrist")).expect("the wrist's row");
        assert!(wrist.contains("150%"), "the wrist is outside its band: {wrist}");
    }

    #[test]
    fn several_stacks_show_a_fleet_table_and_the_selected_ones_details() {
        let mut app = App::default();
        app.update(vec![status("ax-1-0-a", "left"), status("ax-2-0-b", "right")]);
        app.selected = 1;
        let screen = render(&app);
        assert!(screen.contains(" stacks "), "{screen}");
        assert!(screen.contains("left") && screen.contains("right"), "{screen}");
        assert!(screen.contains("run ax-2-0-b"), "the selected stack's details:\n{screen}");
        // A stack that leaves the source takes its history with it.
        app.update(vec![status("ax-1-0-a", "left")]);
        assert_eq!(app.selected, 0);
        assert_eq!(app.histories.len(), 1);
    }

    #[test]
    fn before_the_first_status_the_ui_says_what_it_waits_for() {
        let app = App { waiting_for: "ax-9".into(), ..App::default() };
        assert!(render(&app).contains("waiting for the first status of ax-9"));
    }
}
