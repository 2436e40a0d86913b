//! Keeps `docs/protocol.md` equal to the wire types: every payload table (type name, size, alignment, and each
//! field's type, offset and size), the enum code tables, the flag bits, the constants, the services with their
//! payloads and QoS, the QoS tables and the `[stack]` deadline defaults.
//!
//! A number on the page that drifts from the code fails a test whose message names the table, the row, the
//! value on the page and the value in the code. A payload added to `ipc-types` without a table fails too: the
//! payloads are found in the crate's source by their `#[type_name(..)]` attribute, and each must be listed here
//! (with every one of its fields, which the compiler checks) and documented on the page.

use std::collections::BTreeMap;
use std::mem::{align_of, offset_of, size_of};

use iceoryx2::prelude::ZeroCopySend;
use ipc_types::{
    command_flags, estimate_flags, state_flags, ActuatorCommand, Checkpoint, ControlCommand, Estimate, EventQos,
    FaultCommand, FaultKind, Header, PlantState, ProcessKind, PubSubQos, ServiceNames, StatusSample, TopicSpec, Trust,
    CHECKPOINT_CAPACITY, CHECKPOINT_QOS, EVENT_ID_SAMPLE, EVENT_QOS, FAULT_QOS, MAX_JOINTS, MAX_PREFIX_LEN,
    MAX_SERVICE_NAME_LEN, SOURCE_CODES, SOURCE_CODE_HOLD_STARTUP, STATUS_JSON_CAPACITY, STATUS_QOS, STREAM_QOS,
    TRUST_QOS, WARMUP_RUN_ID,
};

const DOC_NAME: &str = "docs/protocol.md";

fn read(relative: &str) -> String {
    let path = format!("{}/../{relative}", env!("CARGO_MANIFEST_DIR"));
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {path}: {e}"))
}

fn doc_text() -> String {
    read(DOC_NAME)
}

/// Fails with every error found, one per line.
fn assert_no_errors(what: &str, errors: Vec<String>) {
    assert!(errors.is_empty(), "{DOC_NAME} does not match the code ({what}):\n  {}", errors.join("\n  "));
}

// ---------------------------------------------------------------------------------------------
// The page
// ---------------------------------------------------------------------------------------------

/// A Markdown table: the heading it is under, its header cells and its rows.
struct Table {
    /// The first backticked word of the last heading before the table, or the heading's text.
    heading: String,
    line: usize,
    header: Vec<String>,
    rows: Vec<Row>,
}

struct Row {
    line: usize,
    cells: Vec<String>,
}

/// A payload's `Type name `...`; size N bytes; alignment N bytes.` line.
struct TypeLine {
    heading: String,
    line: usize,
    text: String,
}

struct Doc {
    tables: Vec<Table>,
    type_lines: Vec<TypeLine>,
}

impl Doc {
    fn parse(text: &str) -> Self {
        let lines: Vec<&str> = text.lines().collect();
        let (mut tables, mut type_lines) = (Vec::new(), Vec::new());
        let mut heading = String::new();
        let mut in_code = false;
        let mut i = 0;
        while i < lines.len() {
            let line = lines[i].trim_end();
            if line.trim_start().starts_with("```") {
                in_code = !in_code;
                i += 1;
                continue;
            }
            if in_code {
                i += 1;
                continue;
            }
            if line.starts_with('#') {
                heading = heading_name(line);
            } else if line.starts_with("Type name ") {
                type_lines.push(TypeLine { heading: heading.clone(), line: i + 1, text: line.to_owned() });
            } else if line.starts_with('|') {
                let start = i;
                let header = cells(line);
                i += 1;
                if lines.get(i).is_some_and(|l| is_separator(l)) {
                    i += 1;
                }
                let mut rows = Vec::new();
                while let Some(row) = lines.get(i).filter(|l| l.trim_start().starts_with('|')) {
                    rows.push(Row { line: i + 1, cells: cells(row) });
                    i += 1;
                }
                tables.push(Table { heading: heading.clone(), line: start + 1, header, rows });
                continue;
            }
            i += 1;
        }
        Self { tables, type_lines }
    }

    /// The tables whose header is exactly `header`.
    fn tables_with(&self, header: &[&str]) -> Vec<&Table> {
        self.tables.iter().filter(|t| t.header.iter().map(String::as_str).eq(header.iter().copied())).collect()
    }

    /// The one table under `heading` with header `header`.
    fn table(&self, heading: &str, header: &[&str], errors: &mut Vec<String>) -> Option<&Table> {
        let found: Vec<&Table> = self.tables_with(header).into_iter().filter(|t| t.heading == heading).collect();
        match found.as_slice() {
            [table] => Some(table),
            [] => {
                errors.push(format!("no `{}` table under a heading `{heading}`", header_text(header)));
                None
            }
            [_, second, ..] => {
                errors.push(format!("{DOC_NAME}:{}: a second `{}` table for `{heading}`", second.line, header[0]));
                None
            }
        }
    }
}

fn header_text(header: &[&str]) -> String {
    format!("| {} |", header.join(" | "))
}

/// `### `PlantState`` -> `PlantState`; a heading without backticks -> its text.
fn heading_name(line: &str) -> String {
    let text = line.trim_start_matches('#').trim();
    match text.split('`').nth(1) {
        Some(name) if text.contains('`') => name.to_owned(),
        _ => text.to_owned(),
    }
}

fn is_separator(line: &str) -> bool {
    let line = line.trim();
    line.starts_with('|') && line.chars().all(|c| matches!(c, '|' | '-' | ':' | ' '))
}

/// The cells of a table row, split on `|` but not on `\|`, trimmed.
fn cells(line: &str) -> Vec<String> {
    let line = line.trim();
    let line = line.strip_prefix('|').unwrap_or(line);
    let line = line.strip_suffix('|').unwrap_or(line);
    let mut out = vec![String::new()];
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '\\' if chars.peek() == Some(&'|') => {
                out.last_mut().unwrap().push('|');
                chars.next();
            }
            '|' => out.push(String::new()),
            c => out.last_mut().unwrap().push(c),
        }
    }
    out.into_iter().map(|cell| cell.trim().to_owned()).collect()
}

/// A cell without the backticks around it.
fn plain(cell: &str) -> &str {
    cell.trim().trim_matches('`')
}

fn number(cell: &str) -> Option<u64> {
    let cell = plain(cell);
    match cell.strip_prefix("0x") {
        Some(hex) => u64::from_str_radix(hex, 16).ok(),
        None => cell.parse().ok(),
    }
}

/// The number after `key ` in `text`: `size 304 bytes` -> 304.
fn number_after(text: &str, key: &str) -> Option<usize> {
    let rest = &text[text.find(key)? + key.len()..];
    let digits: String = rest.trim_start().chars().take_while(char::is_ascii_digit).collect();
    digits.parse().ok()
}

// ---------------------------------------------------------------------------------------------
// The payloads
// ---------------------------------------------------------------------------------------------

struct Field {
    name: &'static str,
    ty: String,
    offset: usize,
    size: usize,
}

struct Layout {
    name: &'static str,
    type_name: &'static str,
    size: usize,
    align: usize,
    fields: Vec<Field>,
}

fn type_name_of<T: ZeroCopySend>() -> &'static str {
    // SAFETY: reading the name has no preconditions; the trait method is unsafe only because implementing it
    // wrongly breaks type safety across processes.
    unsafe { <T as ZeroCopySend>::type_name() }
}

/// A Rust type as the page writes it: `[f64; 7]`, `u64`, `Header`.
fn short_type_name<T: ?Sized>() -> String {
    std::any::type_name::<T>().replace("ipc_types::", "")
}

fn field<T, F>(name: &'static str, offset: usize, _access: fn(&T) -> &F) -> Field {
    Field { name, ty: short_type_name::<F>(), offset, size: size_of::<F>() }
}

/// The layout of a payload. The field list must name every field: a struct that gains or loses one does not
/// compile here.
macro_rules! layout {
    ($ty:ident { $($field:ident),+ $(,)? }) => {{
        #[allow(dead_code)]
        fn lists_every_field(value: &$ty) {
            let $ty { $($field: _),+ } = value;
        }
        Layout {
            name: stringify!($ty),
            type_name: type_name_of::<$ty>(),
            size: size_of::<$ty>(),
            align: align_of::<$ty>(),
            fields: vec![$(field::<$ty, _>(stringify!($field), offset_of!($ty, $field), |v| &v.$field)),+],
        }
    }};
}

/// Every payload of `ipc-types`.
fn layouts() -> Vec<Layout> {
    vec![
        layout!(Header { run_id, seq, cycle_start_ns, sent_ns }),
        layout!(PlantState {
            header,
            n_joints,
            reserved,
            position,
            velocity,
            applied_torque,
            applied_source,
            flags,
            sim_time,
            true_uncertainty,
            tick_lateness_ns,
            command_recv_ns,
            command_seq,
        }),
        layout!(Estimate { header, n_joints, reserved, delta_hat, flags, state_recv_ns, compute_ns }),
        layout!(ControlCommand {
            header,
            n_joints,
            reserved,
            torque,
            flags,
            estimate_seq,
            state_recv_ns,
            estimate_recv_ns,
            compute_ns,
            upper_bound,
            lower_bound,
        }),
        layout!(ActuatorCommand { header, n_joints, reserved, torque, source }),
        layout!(Checkpoint { header, process, kind, n_values, values }),
        layout!(FaultCommand { header, target, kind, at_seq, late_us }),
        layout!(StatusSample { header, len, reserved, json }),
        layout!(Trust { header, pids, reserved }),
    ]
}

const PAYLOAD_HEADER: [&str; 6] = ["field", "type", "offset", "size", "unit", "meaning"];
const PADDING: &str = "(padding)";

/// The payloads of `ipc-types/src/lib.rs`: each struct after a `#[type_name("...")]`, with that name.
fn payloads_in_source() -> Vec<(String, String)> {
    let source = read("ipc-types/src/lib.rs");
    let mut payloads = Vec::new();
    let mut pending: Option<String> = None;
    for line in source.lines().map(str::trim) {
        if let Some(rest) = line.strip_prefix("#[type_name(\"") {
            pending = rest.split('"').next().map(str::to_owned);
        } else if let (Some(rest), Some(type_name)) = (line.strip_prefix("pub struct "), pending.as_ref()) {
            let name: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
            payloads.push((name, type_name.clone()));
            pending = None;
        }
    }
    payloads
}

/// Compares a payload's type line and table with its layout.
fn check_payload(doc: &Doc, layout: &Layout, errors: &mut Vec<String>) {
    let name = layout.name;
    let lines: Vec<&TypeLine> = doc.type_lines.iter().filter(|t| t.heading == name).collect();
    match lines.as_slice() {
        [line] => {
            let at = format!("{DOC_NAME}:{}", line.line);
            match line.text.split('`').nth(1) {
                Some(doc_name) if doc_name != layout.type_name => errors.push(format!(
                    "{at}: {name}: type name `{doc_name}` in the doc, `{}` in the code",
                    layout.type_name
                )),
                Some(_) => {}
                None => errors.push(format!("{at}: {name}: the type line has no `type name`")),
            }
            for (key, actual) in [("size ", layout.size), ("alignment ", layout.align)] {
                match number_after(&line.text, key) {
                    Some(documented) if documented != actual => errors.push(format!(
                        "{at}: {name}: {}{documented} bytes in the doc, {actual} bytes in the code",
                        key
                    )),
                    Some(_) => {}
                    None => errors.push(format!("{at}: {name}: the type line gives no {}", key.trim())),
                }
            }
        }
        [] => errors.push(format!(
            "{name}: no line `Type name `{}`; size {} bytes; alignment {} bytes.` under `### `{name}``",
            layout.type_name, layout.size, layout.align
        )),
        [_, second, ..] => errors.push(format!("{DOC_NAME}:{}: {name}: a second type line", second.line)),
    }
    let Some(table) = doc.table(name, &PAYLOAD_HEADER, errors) else { return };
    // The rows must cover the struct from byte 0 to its end, in order, without gaps or overlaps.
    let mut cursor = 0usize;
    let mut listed = Vec::new();
    for row in &table.rows {
        let at = format!("{DOC_NAME}:{}", row.line);
        let [field_name, ty, offset, size, _unit, _meaning] = row.cells.as_slice() else {
            errors.push(format!("{at}: {name}: the row has {} cells, the table 6", row.cells.len()));
            continue;
        };
        let field_name = plain(field_name);
        let ty = plain(ty);
        let (Some(offset), Some(size)) = (number(offset), number(size)) else {
            errors.push(format!("{at}: {name}.{field_name}: offset `{offset}` or size `{size}` is not a number"));
            continue;
        };
        let (offset, size) = (offset as usize, size as usize);
        let in_code = layout.fields.iter().find(|f| f.name == field_name);
        // A field at another offset than the code's is reported below, against the code.
        if offset != cursor && in_code.is_none_or(|f| f.offset == offset) {
            errors.push(format!(
                "{at}: {name}.{field_name}: offset {offset} in the doc, but the rows before it end at byte {cursor}"
            ));
        }
        cursor = in_code.map_or(offset + size, |f| f.offset + f.size);
        if field_name == PADDING {
            let expected = format!("[u8; {size}]");
            if ty != expected {
                errors.push(format!("{at}: {name}: padding of {size} bytes has type `{ty}`, not `{expected}`"));
            }
            if layout.fields.iter().any(|f| f.offset < offset + size && offset < f.offset + f.size) {
                errors.push(format!(
                    "{at}: {name}: padding at bytes {offset}..{} in the doc, a field there in the code",
                    offset + size
                ));
            }
            continue;
        }
        listed.push(field_name.to_owned());
        let Some(field) = in_code else {
            errors.push(format!("{at}: {name}.{field_name} is in the doc but not in the code"));
            continue;
        };
        if offset != field.offset {
            errors.push(format!("{at}: {name}.{field_name}: offset {offset} in the doc, {} in the code", field.offset));
        }
        if size != field.size {
            errors.push(format!("{at}: {name}.{field_name}: size {size} in the doc, {} in the code", field.size));
        }
        if ty != field.ty {
            errors.push(format!("{at}: {name}.{field_name}: type `{ty}` in the doc, `{}` in the code", field.ty));
        }
    }
    if cursor != layout.size {
        errors.push(format!(
            "{DOC_NAME}:{}: {name}: the rows end at byte {cursor}, the struct is {} bytes",
            table.line, layout.size
        ));
    }
    for field in &layout.fields {
        if !listed.iter().any(|n| n == field.name) {
            errors.push(format!(
                "{DOC_NAME}:{}: {name}.{} (offset {}, {} bytes, `{}`) is in the code but not in the doc",
                table.line, field.name, field.offset, field.size, field.ty
            ));
        }
    }
}

fn check_payloads(doc: &Doc, layouts: &[Layout]) -> Vec<String> {
    let mut errors = Vec::new();
    for layout in layouts {
        check_payload(doc, layout, &mut errors);
    }
    for table in doc.tables_with(&PAYLOAD_HEADER) {
        if !layouts.iter().any(|l| l.name == table.heading) {
            errors.push(format!(
                "{DOC_NAME}:{}: a payload table for `{}`, no payload of ipc-types",
                table.line, table.heading
            ));
        }
    }
    errors
}

#[test]
fn payload_tables_match_the_types() {
    let doc = Doc::parse(&doc_text());
    assert_no_errors("payloads", check_payloads(&doc, &layouts()));
}

/// Every payload of the source is listed in `layouts` and has a table on the page, and nothing else is.
fn check_payload_list(doc: &Doc, layouts: &[Layout], in_source: &[(String, String)]) -> Vec<String> {
    let mut errors = Vec::new();
    for (name, type_name) in in_source {
        match layouts.iter().find(|l| l.name == name) {
            None => errors.push(format!(
                "{name} (`{type_name}`) is a payload of ipc-types but not listed in ipc-types/tests/protocol_doc.rs: \
                 add it to `layouts()` and give it a table in {DOC_NAME}"
            )),
            Some(layout) if layout.type_name != type_name => errors
                .push(format!("{name}: type name `{type_name}` in the source, `{}` from iceoryx2", layout.type_name)),
            Some(_) => {}
        }
        if !doc.tables_with(&PAYLOAD_HEADER).iter().any(|t| t.heading == *name) {
            errors.push(format!("{name} (`{type_name}`) has no payload table in {DOC_NAME}"));
        }
    }
    for layout in layouts {
        if !in_source.iter().any(|(name, _)| name == layout.name) {
            errors.push(format!(
                "{}: listed here, but no `#[type_name(..)]` struct in ipc-types/src/lib.rs",
                layout.name
            ));
        }
    }
    errors
}

#[test]
fn every_payload_of_the_crate_has_a_table() {
    let doc = Doc::parse(&doc_text());
    let in_source = payloads_in_source();
    assert!(in_source.len() >= 8, "found only {in_source:?} in ipc-types/src/lib.rs");
    assert_no_errors("payload list", check_payload_list(&doc, &layouts(), &in_source));
}

/// A drifted number is reported with the payload, the field and both values.
#[test]
fn a_drifted_offset_is_reported() {
    let text = doc_text();
    let row = "| position | [f64; 7] | 40 | 56 |";
    assert!(text.contains(row), "the PlantState table has changed: update this test's row");
    let doc = Doc::parse(&text.replace(row, "| position | [f64; 7] | 44 | 56 |"));
    let errors = check_payloads(&doc, &layouts());
    assert!(
        errors.iter().any(|e| e.contains("PlantState.position: offset 44 in the doc, 40 in the code")),
        "{errors:#?}"
    );
    let doc = Doc::parse(&text.replace("size 304 bytes", "size 296 bytes"));
    let errors = check_payloads(&doc, &layouts());
    assert!(
        errors.iter().any(|e| e.contains("PlantState: size 296 bytes in the doc, 304 bytes in the code")),
        "{errors:#?}"
    );
}

/// A payload of the crate without a table on the page is reported.
#[test]
fn an_undocumented_payload_is_reported() {
    let text = doc_text();
    let heading = "### `StatusSample`";
    assert!(text.contains(heading), "the StatusSample section has changed: update this test's heading");
    let doc = Doc::parse(&text.replace(heading, "### `Status`"));
    let errors = check_payload_list(&doc, &layouts(), &payloads_in_source());
    assert!(
        errors.iter().any(|e| e.contains("StatusSample (`robot_stack.Status.v1`) has no payload table")),
        "{errors:#?}"
    );
}

// ---------------------------------------------------------------------------------------------
// Codes, flags and constants
// ---------------------------------------------------------------------------------------------

const CODE_HEADER: [&str; 3] = ["name", "code", "meaning"];
const FLAG_HEADER: [&str; 3] = ["name", "bit value", "meaning"];

/// A row of a code, flag or constant table.
struct ValueRow {
    name: String,
    value: u64,
    meaning: String,
    line: usize,
}

/// Compares a table's (name, value) rows with `expected`, in order; returns the rows.
fn check_rows(
    doc: &Doc,
    heading: &str,
    header: &[&str],
    expected: &[(String, u64)],
    errors: &mut Vec<String>,
) -> Option<Vec<ValueRow>> {
    let table = doc.table(heading, header, errors)?;
    let errors_before = errors.len();
    let mut documented = Vec::new();
    for row in &table.rows {
        let at = format!("{DOC_NAME}:{}", row.line);
        let [name, value, meaning, ..] = row.cells.as_slice() else {
            errors.push(format!("{at}: {heading}: the row has {} cells", row.cells.len()));
            continue;
        };
        match number(value) {
            Some(value) => documented.push(ValueRow {
                name: plain(name).to_owned(),
                value,
                meaning: meaning.clone(),
                line: row.line,
            }),
            None => errors.push(format!("{at}: {heading}::{}: `{value}` is not a number", plain(name))),
        }
    }
    for (name, value) in expected {
        match documented.iter().find(|row| row.name == *name) {
            None => errors.push(format!(
                "{DOC_NAME}:{}: {heading}::{name} ({value:#x}) is in the code but not in the doc",
                table.line
            )),
            Some(row) if row.value != *value => errors.push(format!(
                "{DOC_NAME}:{}: {heading}::{name}: {} {} ({:#x}) in the doc, {value} ({value:#x}) in the code",
                row.line, header[1], row.value, row.value
            )),
            Some(_) => {}
        }
    }
    for row in &documented {
        if !expected.iter().any(|(name, _)| *name == row.name) {
            errors.push(format!(
                "{DOC_NAME}:{}: {heading}::{} ({}) is in the doc but not in the code",
                row.line, row.name, row.value
            ));
        }
    }
    let order: Vec<&str> = documented.iter().map(|row| row.name.as_str()).collect();
    let expected_order: Vec<&str> = expected.iter().map(|(name, _)| name.as_str()).collect();
    if order != expected_order && errors.len() == errors_before {
        errors.push(format!(
            "{DOC_NAME}:{}: {heading}: rows in the order {order:?}, the code's order is {expected_order:?}",
            table.line
        ));
    }
    Some(documented)
}

#[test]
fn enum_code_tables_match_the_enums() {
    let doc = Doc::parse(&doc_text());
    let mut errors = Vec::new();
    let process: Vec<(String, u64)> =
        ProcessKind::ALL.iter().map(|p| (format!("{p:?}"), u64::from(p.code()))).collect();
    if let Some(rows) = check_rows(&doc, "ProcessKind", &CODE_HEADER, &process, &mut errors) {
        for kind in ProcessKind::ALL {
            let lower = format!("`{}`", kind.as_str());
            if let Some(row) = rows.iter().find(|row| row.name == format!("{kind:?}")) {
                if !row.meaning.starts_with(&lower) {
                    errors.push(format!(
                        "{DOC_NAME}:{}: ProcessKind::{}: its meaning must start with its name {lower}",
                        row.line, row.name
                    ));
                }
            }
        }
    }
    let fault: Vec<(String, u64)> = FaultKind::ALL.iter().map(|f| (format!("{f:?}"), u64::from(f.code()))).collect();
    check_rows(&doc, "FaultKind", &CODE_HEADER, &fault, &mut errors);
    // The command sources' names belong to control-core; their codes are ipc-types' SOURCE_CODES.
    if let Some(table) = doc.table("CommandSource", &CODE_HEADER, &mut errors) {
        let rows: Vec<(String, Option<u64>)> =
            table.rows.iter().map(|r| (plain(&r.cells[0]).to_owned(), number(&r.cells[1]))).collect();
        let codes: Vec<Option<u64>> = rows.iter().map(|(_, code)| *code).collect();
        let expected: Vec<Option<u64>> = SOURCE_CODES.iter().map(|c| Some(u64::from(*c))).collect();
        if codes != expected {
            errors
                .push(format!("CommandSource: codes {codes:?} in the doc, SOURCE_CODES {SOURCE_CODES:?} in the code"));
        }
        match rows.iter().find(|(name, _)| name == "HoldStartup") {
            Some((_, Some(code))) if *code == u64::from(SOURCE_CODE_HOLD_STARTUP) => {}
            other => errors.push(format!(
                "CommandSource::HoldStartup: {other:?} in the doc, SOURCE_CODE_HOLD_STARTUP {SOURCE_CODE_HOLD_STARTUP} in the code"
            )),
        }
    }
    assert_no_errors("enum codes", errors);
}

/// A flag module: its name, its flags and their `ALL`.
struct FlagSet {
    module: &'static str,
    flags: Vec<(&'static str, u32)>,
    all: u32,
}

fn flags(list: &[(&str, u32)]) -> Vec<(String, u64)> {
    list.iter().map(|(name, bit)| ((*name).to_owned(), u64::from(*bit))).collect()
}

#[test]
fn flag_tables_match_the_bits() {
    let doc = Doc::parse(&doc_text());
    let mut errors = Vec::new();
    let cases = [
        FlagSet {
            module: "state_flags",
            flags: vec![
                ("SIMULATED", state_flags::SIMULATED),
                ("RESTORED", state_flags::RESTORED),
                ("WATCHDOG_HOLD", state_flags::WATCHDOG_HOLD),
                ("FINAL", state_flags::FINAL),
                ("GRID_SLIPPED", state_flags::GRID_SLIPPED),
                ("COMMAND_IN_TIME", state_flags::COMMAND_IN_TIME),
            ],
            all: state_flags::ALL,
        },
        FlagSet {
            module: "estimate_flags",
            flags: vec![
                ("INITIAL", estimate_flags::INITIAL),
                ("RESTORED", estimate_flags::RESTORED),
                ("STATE_GAP", estimate_flags::STATE_GAP),
            ],
            all: estimate_flags::ALL,
        },
        FlagSet {
            module: "command_flags",
            flags: vec![
                ("DEGRADED", command_flags::DEGRADED),
                ("ENVELOPE_REARMED", command_flags::ENVELOPE_REARMED),
                ("RESTORED", command_flags::RESTORED),
                ("SATURATED", command_flags::SATURATED),
                ("STEP_FAILED", command_flags::STEP_FAILED),
            ],
            all: command_flags::ALL,
        },
    ];
    for FlagSet { module, flags: list, all } in cases {
        let listed = list.iter().fold(0, |bits, (_, bit)| bits | bit);
        if listed != all {
            errors.push(format!(
                "{module}::ALL is {all:#x}, the bits this test lists make {listed:#x}: list the new flag here and in {DOC_NAME}"
            ));
        }
        check_rows(&doc, module, &FLAG_HEADER, &flags(&list), &mut errors);
    }
    assert_no_errors("flag bits", errors);
}

#[test]
fn constants_match() {
    let doc = Doc::parse(&doc_text());
    let mut errors = Vec::new();
    let expected: Vec<(String, u64)> = [
        ("MAX_JOINTS", MAX_JOINTS as u64),
        ("CHECKPOINT_CAPACITY", CHECKPOINT_CAPACITY as u64),
        ("STATUS_JSON_CAPACITY", STATUS_JSON_CAPACITY as u64),
        ("WARMUP_RUN_ID", WARMUP_RUN_ID),
        ("EVENT_ID_SAMPLE", EVENT_ID_SAMPLE as u64),
        ("MAX_PREFIX_LEN", MAX_PREFIX_LEN as u64),
        ("MAX_SERVICE_NAME_LEN", MAX_SERVICE_NAME_LEN as u64),
        ("SOURCE_CODE_HOLD_STARTUP", u64::from(SOURCE_CODE_HOLD_STARTUP)),
    ]
    .iter()
    .map(|(name, value)| ((*name).to_owned(), *value))
    .collect();
    check_rows(&doc, "Constants", &["constant", "value", "meaning"], &expected, &mut errors);
    assert_no_errors("constants", errors);
}

// ---------------------------------------------------------------------------------------------
// Services and QoS
// ---------------------------------------------------------------------------------------------

const SERVICE_HEADER: [&str; 8] =
    ["service", "pattern", "payload", "QoS", "publisher", "subscribers", "event service", "listeners"];

/// The prefix the page writes as `{prefix}`.
const PREFIX: &str = "run-tag";

struct Service {
    name: String,
    event: String,
    payload: String,
    qos: PubSubQos,
    event_qos: EventQos,
}

fn service<T>(spec: TopicSpec<T>) -> Service {
    Service {
        name: spec.name,
        event: spec.event.name,
        payload: short_type_name::<T>(),
        qos: spec.qos,
        event_qos: spec.event.qos,
    }
}

fn services(names: &ServiceNames) -> Vec<Service> {
    let mut services =
        vec![service(names.state()), service(names.estimate()), service(names.command()), service(names.actuator())];
    for process in [ProcessKind::Plant, ProcessKind::Observer, ProcessKind::Controller] {
        services.push(service(names.checkpoint(process)));
        services.push(service(names.restore(process)));
    }
    services.push(service(names.fault()));
    services.push(service(names.status()));
    services.push(service(names.trust()));
    services
}

/// The publish-subscribe QoS constants by name.
fn pubsub_qos() -> BTreeMap<&'static str, PubSubQos> {
    BTreeMap::from([
        ("STREAM_QOS", STREAM_QOS),
        ("CHECKPOINT_QOS", CHECKPOINT_QOS),
        ("FAULT_QOS", FAULT_QOS),
        ("STATUS_QOS", STATUS_QOS),
        ("TRUST_QOS", TRUST_QOS),
    ])
}

/// Every field of a `PubSubQos` as the page writes it (a field added to the struct does not compile here).
fn pubsub_fields(qos: &PubSubQos) -> Vec<(&'static str, String)> {
    let PubSubQos {
        max_publishers,
        max_subscribers,
        max_nodes,
        history_size,
        subscriber_buffer_size,
        subscriber_max_borrowed_samples,
        publisher_max_loaned_samples,
        safe_overflow,
    } = *qos;
    vec![
        ("max_publishers", max_publishers.to_string()),
        ("max_subscribers", max_subscribers.to_string()),
        ("max_nodes", max_nodes.to_string()),
        ("history_size", history_size.to_string()),
        ("subscriber_buffer_size", subscriber_buffer_size.to_string()),
        ("subscriber_max_borrowed_samples", subscriber_max_borrowed_samples.to_string()),
        ("publisher_max_loaned_samples", publisher_max_loaned_samples.to_string()),
        ("safe_overflow", safe_overflow.to_string()),
    ]
}

fn event_fields(qos: &EventQos) -> Vec<(&'static str, String)> {
    let EventQos { max_notifiers, max_listeners, max_nodes, event_id_max_value } = *qos;
    vec![
        ("max_notifiers", max_notifiers.to_string()),
        ("max_listeners", max_listeners.to_string()),
        ("max_nodes", max_nodes.to_string()),
        ("event_id_max_value", event_id_max_value.to_string()),
    ]
}

#[test]
fn services_match_the_names_payloads_and_qos() {
    let doc = Doc::parse(&doc_text());
    let names = ServiceNames::new(PREFIX).expect("a valid prefix");
    let services = services(&names);
    let mut errors = Vec::new();
    for (topic, event) in names.all_names() {
        if !services.iter().any(|s| s.name == topic && s.event == event) {
            errors.push(format!("{topic} is in ServiceNames::all_names() but not in this test's list of services"));
        }
    }
    let tables = doc.tables_with(&SERVICE_HEADER);
    let [table] = tables.as_slice() else {
        errors.push(format!("expected one `{}` table, found {}", header_text(&SERVICE_HEADER), tables.len()));
        assert_no_errors("services", errors);
        return;
    };
    let qos_by_name = pubsub_qos();
    let mut documented = Vec::new();
    for row in &table.rows {
        let at = format!("{DOC_NAME}:{}", row.line);
        let [name, pattern, payload, qos, _publisher, _subscribers, event, _listeners] = row.cells.as_slice() else {
            errors.push(format!("{at}: the row has {} cells, the table 8", row.cells.len()));
            continue;
        };
        if pattern != "publish-subscribe" {
            errors.push(format!("{at}: {name}: pattern `{pattern}`, every topic is publish-subscribe"));
        }
        let processes: &[&str] = if name.contains("{process}") { &["plant", "observer", "controller"] } else { &[""] };
        for process in processes {
            let expand = |cell: &str| plain(cell).replace("{prefix}", PREFIX).replace("{process}", process);
            let (name, event) = (expand(name), expand(event));
            documented.push(name.clone());
            let Some(service) = services.iter().find(|s| s.name == name) else {
                errors.push(format!("{at}: {name} is in the doc but is no service of ServiceNames"));
                continue;
            };
            if event != service.event {
                errors
                    .push(format!("{at}: {name}: event service `{event}` in the doc, `{}` in the code", service.event));
            }
            if plain(payload) != service.payload {
                errors.push(format!(
                    "{at}: {name}: payload `{}` in the doc, `{}` in the code",
                    plain(payload),
                    service.payload
                ));
            }
            match qos_by_name.get(plain(qos)) {
                Some(documented) if *documented == service.qos => {}
                Some(_) => {
                    let actual = qos_by_name.iter().find(|(_, q)| **q == service.qos).map_or("unnamed", |(n, _)| *n);
                    errors.push(format!("{at}: {name}: QoS `{}` in the doc, `{actual}` in the code", plain(qos)));
                }
                None => errors.push(format!("{at}: {name}: QoS `{}` is no QoS constant", plain(qos))),
            }
            if service.event_qos != EVENT_QOS {
                errors.push(format!("{name}: its event service's QoS is not EVENT_QOS, as the doc says"));
            }
        }
    }
    for service in &services {
        if !documented.contains(&service.name) {
            errors.push(format!("{} is a service in the code but not in the doc", service.name));
        }
    }
    assert_no_errors("services", errors);
}

/// The `pub const NAME: PubSubQos` and `EventQos` constants of the crate's source.
fn qos_constants_in_source() -> Vec<String> {
    read("ipc-types/src/lib.rs")
        .lines()
        .filter_map(|line| line.trim().strip_prefix("pub const "))
        .filter(|rest| rest.contains(": PubSubQos") || rest.contains(": EventQos"))
        .filter_map(|rest| rest.split(':').next().map(|name| name.trim().to_owned()))
        .collect()
}

#[test]
fn qos_tables_match_the_constants() {
    let doc = Doc::parse(&doc_text());
    let mut errors = Vec::new();
    let mut columns: BTreeMap<String, Vec<(&'static str, String)>> =
        pubsub_qos().iter().map(|(name, qos)| ((*name).to_owned(), pubsub_fields(qos))).collect();
    columns.insert("EVENT_QOS".into(), event_fields(&EVENT_QOS));
    for name in qos_constants_in_source() {
        if !columns.contains_key(&name) {
            errors.push(format!("{name} is a QoS constant of ipc-types but not checked here nor documented"));
        }
    }
    let mut seen = Vec::new();
    for table in doc.tables.iter().filter(|t| t.header.first().is_some_and(|h| h == "field") && t.header.len() > 1) {
        if !table.header[1..].iter().all(|h| h.ends_with("_QOS")) {
            continue;
        }
        for (column, qos_name) in table.header.iter().enumerate().skip(1) {
            let Some(fields) = columns.get(qos_name) else {
                errors.push(format!("{DOC_NAME}:{}: `{qos_name}` is no QoS constant", table.line));
                continue;
            };
            seen.push(qos_name.clone());
            for row in &table.rows {
                let field = plain(&row.cells[0]);
                let documented = row.cells.get(column).map(|c| plain(c)).unwrap_or("");
                match fields.iter().find(|(f, _)| *f == field) {
                    Some((_, value)) if value != documented => errors.push(format!(
                        "{DOC_NAME}:{}: {qos_name}.{field}: {documented} in the doc, {value} in the code",
                        row.line
                    )),
                    Some(_) => {}
                    None => errors.push(format!("{DOC_NAME}:{}: {qos_name} has no field `{field}`", row.line)),
                }
            }
            for (field, value) in fields {
                if !table.rows.iter().any(|r| plain(&r.cells[0]) == *field) {
                    errors.push(format!("{qos_name}.{field} ({value}) is in the code but not in the doc"));
                }
            }
        }
    }
    for name in columns.keys() {
        if !seen.contains(name) {
            errors.push(format!("{name} has no column in a QoS table of the doc"));
        }
    }
    assert_no_errors("QoS", errors);
}

// ---------------------------------------------------------------------------------------------
// The [stack] defaults
// ---------------------------------------------------------------------------------------------

/// `key = value` of `stack-rt/config/stack.toml`'s `[stack]` section, the comments cut off.
fn stack_defaults() -> BTreeMap<String, String> {
    read("stack-rt/config/stack.toml")
        .lines()
        .map(|line| line.split('#').next().unwrap_or("").trim())
        .filter_map(|line| line.split_once('='))
        .map(|(key, value)| (key.trim().to_owned(), value.trim().to_owned()))
        .collect()
}

#[test]
fn deadline_defaults_match_stack_toml() {
    let doc = Doc::parse(&doc_text());
    let defaults = stack_defaults();
    let mut errors = Vec::new();
    let tables = doc.tables_with(&["key", "default", "meaning"]);
    let mut documented = Vec::new();
    for table in tables {
        for row in &table.rows {
            let (key, value) = (plain(&row.cells[0]), plain(&row.cells[1]));
            documented.push(key.to_owned());
            match defaults.get(key) {
                Some(default) if default != value => errors.push(format!(
                    "{DOC_NAME}:{}: [stack].{key}: default {value} in the doc, {default} in stack-rt/config/stack.toml",
                    row.line
                )),
                Some(_) => {}
                None => {
                    errors.push(format!("{DOC_NAME}:{}: [stack].{key} is not in stack-rt/config/stack.toml", row.line))
                }
            }
        }
    }
    for key in ["plant_pre_wake_us", "controller_wait_us", "gate_budget_us", "watchdog_us"] {
        if !documented.iter().any(|k| k == key) {
            errors.push(format!(
                "the deadline [stack].{key} has no row in the doc's `| key | default | meaning |` table"
            ));
        }
    }
    assert_no_errors("[stack] defaults", errors);
}
