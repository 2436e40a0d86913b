//! A stack run's telemetry as an MCAP file: per cycle one message on each of [`JOINT_STATES`], [`REFERENCE`],
//! [`ESTIMATE`], [`COMMAND`] and [`TIMING`], and the run's events on [`EVENTS`].
//!
//! Every channel carries JSON (message encoding `json`) described by a JSON Schema (schema encoding
//! `jsonschema`), which Foxglove and PlotJuggler open without plugins. The schemas keep to what Foxglove's schema
//! reader accepts: an object at the root, one `type` per property (it refuses a list such as
//! `["number", "null"]`), and a typed `items` for each array. So a number that is not finite, or a stamp that is
//! unknown, is written as `null` although its schema says `number`; the property's description says when.
//!
//! Each cycle is formatted as text into one buffer kept across calls (no `serde_json::Value` per message). The
//! writer closes a chunk once about [`CHUNK_SIZE`] bytes of messages are in it, compressing with zstd on the
//! calling thread as the chunk fills (no compression worker threads). Memory is one chunk's message index and
//! the compressor's window, plus an entry of a few hundred bytes per chunk for the file's summary (a chunk holds
//! about 370 cycles of a 7-joint arm: a few MB per hour of run).

use std::collections::BTreeMap;
use std::fmt;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use ::mcap::records::MessageHeader;
use ::mcap::{Compression, WriteOptions, Writer};
use control_core::metrics::CycleRecord;
use control_core::{Joints, MAX_JOINTS};
use serde_json::ser::{CompactFormatter, Formatter};
use serde_json::Value;

use crate::record::CycleTiming;

/// x_k, the joint names and the applied torque.
pub const JOINT_STATES: &str = "/joint_states";
/// z_d(t_k).
pub const REFERENCE: &str = "/reference";
/// The observer's Delta_hat_k, the true lumped uncertainty and the shadow observer's estimate.
pub const ESTIMATE: &str = "/estimate";
/// The applied torque, its source, the gate's decision, the band and the flags.
pub const COMMAND: &str = "/command";
/// The cycle's stamps relative to its tick.
pub const TIMING: &str = "/timing";
/// Whatever [`McapFile::event`] is given.
pub const EVENTS: &str = "/events";
/// Every topic of the file.
pub const TOPICS: [&str; 6] = [JOINT_STATES, REFERENCE, ESTIMATE, COMMAND, TIMING, EVENTS];

/// Uncompressed bytes of messages after which the writer closes a chunk.
pub const CHUNK_SIZE: u64 = 1 << 20;

/// zstd's level 1: on this telemetry it compresses about 4:1, as the default level 3 does, for about a third less
/// CPU.
const ZSTD_LEVEL: u32 = 1;

/// Bytes of compressed output buffered before a write to the file.
const WRITE_BUFFER: usize = 1 << 16;

/// Why the MCAP file of a run could not be written.
#[derive(Debug, thiserror::Error)]
pub enum McapError {
    #[error("{}: {n_joints} joint names; an arm has 1 to {MAX_JOINTS} joints", path.display())]
    JointCount { path: PathBuf, n_joints: usize },
    #[error("creating {}: {source}", path.display())]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("writing {}: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: ::mcap::McapError,
    },
    #[error("writing {}: cannot serialise {what} as JSON: {source}", path.display())]
    Json {
        path: PathBuf,
        what: &'static str,
        #[source]
        source: serde_json::Error,
    },
    #[error("closing {}: {source}", path.display())]
    Close {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// The channel id of each topic.
struct Channels {
    joint_states: u16,
    reference: u16,
    estimate: u16,
    command: u16,
    timing: u16,
    events: u16,
}

/// An MCAP file being written, one cycle at a time.
pub struct McapFile {
    path: PathBuf,
    writer: Writer<BufWriter<File>>,
    channels: Channels,
    n_joints: usize,
    /// The joint names as a JSON array, escaped once.
    names: String,
    /// The message being formatted.
    text: JsonText,
    /// The event being serialised.
    event_text: Vec<u8>,
    cycles_written: u64,
    events_written: u64,
}

impl fmt::Debug for McapFile {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("McapFile")
            .field("path", &self.path)
            .field("n_joints", &self.n_joints)
            .field("cycles_written", &self.cycles_written)
            .field("events_written", &self.events_written)
            .finish_non_exhaustive()
    }
}

impl McapFile {
    /// Creates `path` and writes the schemas and channels. `joint_names` has n_joints entries.
    pub fn create(path: &Path, joint_names: &[String]) -> Result<Self, McapError> {
        let n_joints = joint_names.len();
        if !(1..=MAX_JOINTS).contains(&n_joints) {
            return Err(McapError::JointCount { path: path.to_owned(), n_joints });
        }
        let json_error = |what| move |source| McapError::Json { path: path.to_owned(), what, source };
        let write_error = |source| McapError::Write { path: path.to_owned(), source };
        let names = serde_json::to_string(joint_names).map_err(json_error("the joint names"))?;
        let file = File::create(path).map_err(|source| McapError::Create { path: path.to_owned(), source })?;
        let mut writer = WriteOptions::new()
            .compression(Some(Compression::Zstd))
            .compression_level(ZSTD_LEVEL)
            .chunk_size(Some(CHUNK_SIZE))
            .compression_threads(0)
            .create(BufWriter::with_capacity(WRITE_BUFFER, file))
            .map_err(write_error)?;
        let mut add = |topic: &str, schema_name: &str, schema: Value| -> Result<u16, McapError> {
            let schema = serde_json::to_vec(&schema).map_err(json_error("a schema"))?;
            let schema_id = writer.add_schema(schema_name, "jsonschema", &schema).map_err(write_error)?;
            writer.add_channel(schema_id, topic, "json", &BTreeMap::new()).map_err(write_error)
        };
        let channels = Channels {
            joint_states: add(JOINT_STATES, "robot_stack.JointStates", schemas::joint_states(n_joints))?,
            reference: add(REFERENCE, "robot_stack.Reference", schemas::reference(n_joints))?,
            estimate: add(ESTIMATE, "robot_stack.Estimate", schemas::estimate(n_joints))?,
            command: add(COMMAND, "robot_stack.Command", schemas::command(n_joints))?,
            timing: add(TIMING, "robot_stack.Timing", schemas::timing())?,
            events: add(EVENTS, "robot_stack.RunEvent", schemas::events())?,
        };
        Ok(Self {
            path: path.to_owned(),
            writer,
            channels,
            n_joints,
            names,
            text: JsonText::default(),
            event_text: Vec::new(),
            cycles_written: 0,
            events_written: 0,
        })
    }

    /// One cycle: one message on each of /joint_states, /reference, /estimate, /command, /timing, all with
    /// log_time = publish_time = `log_time_ns` (the cycle's tick, ns since the Unix epoch; the caller converts).
    /// The messages' MCAP sequence is the cycle's seq modulo 2^32.
    pub fn cycle(&mut self, log_time_ns: u64, record: &CycleRecord, timing: &CycleTiming) -> Result<(), McapError> {
        let n = self.n_joints;
        let sequence = record.seq as u32;

        self.text.begin().integer("seq", record.seq).number("t", record.time).raw("name", &self.names);
        self.text
            .numbers("position", arm(&record.state.position, n))
            .numbers("velocity", arm(&record.state.velocity, n));
        self.text.numbers("effort", arm(&record.torque, n));
        self.put(self.channels.joint_states, sequence, log_time_ns)?;
        self.cycles_written += 1;

        self.text.begin().integer("seq", record.seq).number("t", record.time);
        self.text.numbers("position", arm(&record.reference.position, n));
        self.text.numbers("velocity", arm(&record.reference.velocity, n));
        self.text.numbers("acceleration", arm(&record.reference.acceleration, n));
        self.put(self.channels.reference, sequence, log_time_ns)?;

        self.text.begin().integer("seq", record.seq).number("t", record.time);
        self.text.numbers("delta_hat", arm(&record.estimate, n)).numbers("delta", arm(&record.uncertainty, n));
        self.text.numbers("delta_hat_shadow", arm(&record.shadow_estimate, n));
        self.text.integer("estimate_flags", u64::from(timing.estimate_flags));
        self.put(self.channels.estimate, sequence, log_time_ns)?;

        self.text.begin().integer("seq", record.seq).number("t", record.time);
        self.text.numbers("torque", arm(&record.torque, n)).name("source", Some(record.source.name()));
        self.text.name("gate_source", timing.gate_source.map(|source| source.name()));
        self.text.numbers("band_upper", arm(&record.band_high, n)).numbers("band_lower", arm(&record.band_low, n));
        self.text.numbers("surface", arm(&record.surface, n)).integer("flags", u64::from(record.flags));
        self.text.integer("command_flags", u64::from(timing.command_flags));
        self.put(self.channels.command, sequence, log_time_ns)?;

        let tick = timing.tick_ns;
        // A stamp after (or before) the tick in us; unknown when either is 0.
        let since_tick = |ns: u64| (ns != 0 && tick != 0).then(|| ns.wrapping_sub(tick) as i64 as f64 / 1e3);
        let duration = |ns: u64| (ns != 0).then(|| ns as f64 / 1e3);
        self.text.begin().integer("seq", record.seq).integer("tick_ns", tick);
        self.text.number("lateness_us", timing.lateness_ns as f64 / 1e3);
        for (key, stamp) in [
            ("state_sent_us", timing.state_sent_ns),
            ("supervisor_state_recv_us", timing.supervisor_state_recv_ns),
            ("observer_state_recv_us", timing.observer_state_recv_ns),
            ("estimate_sent_us", timing.estimate_sent_ns),
            ("controller_state_recv_us", timing.controller_state_recv_ns),
            ("controller_estimate_recv_us", timing.controller_estimate_recv_ns),
            ("command_sent_us", timing.command_sent_ns),
            ("supervisor_command_recv_us", timing.supervisor_command_recv_ns),
            ("actuator_sent_us", timing.actuator_sent_ns),
            ("plant_command_recv_us", timing.plant_command_recv_ns),
        ] {
            self.text.optional_number(key, since_tick(stamp));
        }
        self.text.optional_number("observer_compute_us", duration(timing.observer_compute_ns));
        self.text.optional_number("controller_compute_us", duration(timing.controller_compute_ns));
        self.put(self.channels.timing, sequence, log_time_ns)
    }

    /// One message on /events (any serde-serialisable value; the caller passes a RunEvent). Its schema describes
    /// an object with `event` and `seq` members, which is what a RunEvent serialises to.
    pub fn event(&mut self, log_time_ns: u64, event: &impl serde::Serialize) -> Result<(), McapError> {
        self.event_text.clear();
        serde_json::to_writer(&mut self.event_text, event).map_err(|source| McapError::Json {
            path: self.path.clone(),
            what: "an event",
            source,
        })?;
        let header = MessageHeader {
            channel_id: self.channels.events,
            sequence: self.events_written as u32,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        self.writer
            .write_to_known_channel(&header, &self.event_text)
            .map_err(|source| McapError::Write { path: self.path.clone(), source })?;
        self.events_written += 1;
        Ok(())
    }

    /// Messages written so far on /joint_states.
    pub fn cycles_written(&self) -> u64 {
        self.cycles_written
    }

    /// Writes the summary and footer and closes the file.
    pub fn finish(self) -> Result<(), McapError> {
        let McapFile { path, mut writer, .. } = self;
        if let Err(source) = writer.finish() {
            return Err(McapError::Write { path, source });
        }
        // The buffer's last bytes are written here, where an error can still be reported.
        match writer.into_inner().into_inner() {
            Ok(_file) => Ok(()),
            Err(error) => Err(McapError::Close { path, source: error.into_error() }),
        }
    }

    /// Writes the formatted message on `channel_id`.
    fn put(&mut self, channel_id: u16, sequence: u32, log_time: u64) -> Result<(), McapError> {
        let header = MessageHeader { channel_id, sequence, log_time, publish_time: log_time };
        self.writer
            .write_to_known_channel(&header, self.text.end())
            .map_err(|source| McapError::Write { path: self.path.clone(), source })
    }
}

/// The arm's `n` values of a padded joint vector.
fn arm(values: &Joints, n: usize) -> impl Iterator<Item = f64> + '_ {
    values.iter().take(n).copied()
}

/// The JSON text of one message (an object), formatted into a buffer kept across messages. Keys are written as
/// given, unescaped: they are this module's identifiers. Numbers are formatted by serde_json's own formatter
/// (the shortest text that reads back as the same value), without building a `serde_json::Value`.
#[derive(Default)]
struct JsonText {
    bytes: Vec<u8>,
}

impl JsonText {
    /// Starts a new object, dropping the previous one.
    fn begin(&mut self) -> &mut Self {
        self.bytes.clear();
        self.bytes.push(b'{');
        self
    }

    fn key(&mut self, key: &str) -> &mut Self {
        if self.bytes.len() > 1 {
            self.bytes.push(b',');
        }
        self.bytes.push(b'"');
        self.bytes.extend_from_slice(key.as_bytes());
        self.bytes.extend_from_slice(b"\":");
        self
    }

    fn integer(&mut self, key: &str, value: u64) -> &mut Self {
        self.key(key);
        // Writing into a Vec cannot fail.
        let _ = CompactFormatter.write_u64(&mut self.bytes, value);
        self
    }

    fn number(&mut self, key: &str, value: f64) -> &mut Self {
        self.key(key);
        push_number(&mut self.bytes, value);
        self
    }

    fn optional_number(&mut self, key: &str, value: Option<f64>) -> &mut Self {
        self.number(key, value.unwrap_or(f64::NAN))
    }

    fn numbers(&mut self, key: &str, values: impl Iterator<Item = f64>) -> &mut Self {
        self.key(key);
        self.bytes.push(b'[');
        for (index, value) in values.enumerate() {
            if index > 0 {
                self.bytes.push(b',');
            }
            push_number(&mut self.bytes, value);
        }
        self.bytes.push(b']');
        self
    }

    /// A name such as [`CommandSource::name`](control_core::safety::CommandSource::name): snake case, which
    /// needs no escaping; `null` for none.
    fn name(&mut self, key: &str, value: Option<&str>) -> &mut Self {
        self.key(key);
        match value {
            Some(value) => {
                self.bytes.push(b'"');
                self.bytes.extend_from_slice(value.as_bytes());
                self.bytes.push(b'"');
            }
            None => self.bytes.extend_from_slice(b"null"),
        }
        self
    }

    /// A member whose value is JSON text already.
    fn raw(&mut self, key: &str, json: &str) -> &mut Self {
        self.key(key);
        self.bytes.extend_from_slice(json.as_bytes());
        self
    }

    /// Closes the object and returns its text.
    fn end(&mut self) -> &[u8] {
        self.bytes.push(b'}');
        &self.bytes
    }
}

/// Appends `value` as a JSON number, the shortest text that reads back as the same f64; `null` if it is not
/// finite (JSON has no NaN or infinity).
fn push_number(bytes: &mut Vec<u8>, value: f64) {
    if value.is_finite() {
        // Writing into a Vec cannot fail.
        let _ = CompactFormatter.write_f64(bytes, value);
    } else {
        bytes.extend_from_slice(b"null");
    }
}

/// The JSON Schema of each channel.
mod schemas {
    use serde_json::{json, Map, Value};

    /// An object whose `properties` are all required.
    fn object(title: &str, description: &str, properties: Value) -> Value {
        let required: Vec<&String> = properties.as_object().map(Map::keys).into_iter().flatten().collect();
        json!({
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": title,
            "description": description,
            "type": "object",
            "properties": properties,
            "required": required,
        })
    }

    /// One number per joint.
    fn joints(n_joints: usize, description: &str) -> Value {
        json!({
            "type": "array",
            "items": { "type": "number" },
            "minItems": n_joints,
            "maxItems": n_joints,
            "description": format!("{description}; null where not finite"),
        })
    }

    fn seq() -> Value {
        json!({ "type": "integer", "description": "The cycle k" })
    }

    fn time() -> Value {
        json!({ "type": "number", "description": "t_k = k dt (s)" })
    }

    pub(super) fn joint_states(n: usize) -> Value {
        object(
            "robot_stack.JointStates",
            "The arm's state x_k at the cycle's tick and the torque applied over [t_k, t_(k+1)]",
            json!({
                "seq": seq(),
                "t": time(),
                "name": {
                    "type": "array",
                    "items": { "type": "string" },
                    "minItems": n,
                    "maxItems": n,
                    "description": "The joints, base to tip",
                },
                "position": joints(n, "Joint position (rad)"),
                "velocity": joints(n, "Joint velocity (rad/s)"),
                "effort": joints(n, "Torque applied over [t_k, t_(k+1)] (N m)"),
            }),
        )
    }

    pub(super) fn reference(n: usize) -> Value {
        object(
            "robot_stack.Reference",
            "The joint reference z_d(t_k) the run tracks",
            json!({
                "seq": seq(),
                "t": time(),
                "position": joints(n, "Reference position (rad)"),
                "velocity": joints(n, "Reference velocity (rad/s)"),
                "acceleration": joints(n, "Reference acceleration (rad/s^2)"),
            }),
        )
    }

    pub(super) fn estimate(n: usize) -> Value {
        object(
            "robot_stack.Estimate",
            "The lumped uncertainty: the observer's estimate, the true value and the shadow observer's estimate",
            json!({
                "seq": seq(),
                "t": time(),
                "delta_hat": joints(n, "Delta_hat_k of the observer feeding the controller (rad/s^2)"),
                "delta": joints(n, "The true lumped uncertainty over [t_k, t_(k+1)] (rad/s^2); null when unknown"),
                "delta_hat_shadow": joints(n, "Delta_hat_k of the observer run in the shadow (rad/s^2); null when none"),
                "estimate_flags": { "type": "integer", "description": "The flag bits of the observer's Estimate" },
            }),
        )
    }

    pub(super) fn command(n: usize) -> Value {
        object(
            "robot_stack.Command",
            "The torque applied over [t_k, t_(k+1)], where it came from, and the controller's band and surface",
            json!({
                "seq": seq(),
                "t": time(),
                "torque": joints(n, "Torque applied (N m)"),
                "source": {
                    "type": "string",
                    "description": "Where the applied torque came from: controller, hold_deadline, hold_invalid, \
                                    hold_latched, hold_startup, plant_watchdog or repeat_last",
                },
                "gate_source": {
                    "type": "string",
                    "description": "What the gate decided (the plant may still have held on its own); null when \
                                    the gate did not decide",
                },
                "band_upper": joints(n, "Upper edge of the band the controller used (rad)"),
                "band_lower": joints(n, "Lower edge of the band the controller used (rad)"),
                "surface": joints(n, "The controller's sliding variable"),
                "flags": { "type": "integer", "description": "The record's flag bits: 1 re-armed, 2 degraded, \
                                                              4 controller error" },
                "command_flags": { "type": "integer", "description": "The flag bits of the controller's command" },
            }),
        )
    }

    pub(super) fn timing() -> Value {
        let stamp = |what: &str| {
            json!({
                "type": "number",
                "description": format!("{what}, after the tick (us); null when unknown"),
            })
        };
        object(
            "robot_stack.Timing",
            "The cycle's stamps (CLOCK_MONOTONIC) relative to the plant's tick",
            json!({
                "seq": seq(),
                "tick_ns": { "type": "integer", "description": "The plant's grid tick (CLOCK_MONOTONIC ns)" },
                "lateness_us": { "type": "number", "description": "How late the plant woke for its tick (us)" },
                "state_sent_us": stamp("The plant published x_k"),
                "supervisor_state_recv_us": stamp("The supervisor received x_k"),
                "observer_state_recv_us": stamp("The observer received x_k"),
                "estimate_sent_us": stamp("The observer published Delta_hat_k"),
                "controller_state_recv_us": stamp("The controller received x_k"),
                "controller_estimate_recv_us": stamp("The controller received Delta_hat_k"),
                "command_sent_us": stamp("The controller published u_k"),
                "supervisor_command_recv_us": stamp("The gate received u_k"),
                "actuator_sent_us": stamp("The gate published the actuator command"),
                "plant_command_recv_us": stamp("The plant received the actuator command"),
                "observer_compute_us": {
                    "type": "number",
                    "description": "The observer's step (us); null when unknown",
                },
                "controller_compute_us": {
                    "type": "number",
                    "description": "The controller's step (us); null when unknown",
                },
            }),
        )
    }

    pub(super) fn events() -> Value {
        json!({
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "robot_stack.RunEvent",
            "description": "Something that happened in the run; the other members depend on the kind",
            "type": "object",
            "properties": {
                "event": {
                    "type": "string",
                    "description": "The kind: miss, hold_started, hold_ended, restart, gave_up, fault or overflow",
                },
                "seq": { "type": "integer", "description": "The cycle it happened in" },
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use std::collections::{BTreeSet, HashMap};
    use std::time::{Duration, Instant};

    use control_core::safety::CommandSource;
    use control_core::state::{JointReference, JointState};
    use serde_json::{json, Value};

    use super::*;
    use crate::record::{MissCause, RunEvent, StallSite};

    type TestResult = Result<(), Box<dyn std::error::Error>>;

    /// The first cycle's log time: 2024-01-01T00:00:00Z (ns since the Unix epoch).
    const START_NS: u64 = 1_704_067_200_000_000_000;
    const DT_NS: u64 = 1_000_000;

    // The recorder moves the sink to its thread.
    const _: fn() = || {
        fn send<T: Send>() {}
        send::<McapFile>();
    };

    /// A file for one test, removed when dropped.
    struct TestFile(PathBuf);

    impl TestFile {
        fn new(test_name: &str) -> Self {
            Self(std::env::temp_dir().join(format!("supervisor-mcap-{}-{test_name}.mcap", std::process::id())))
        }
    }

    impl Drop for TestFile {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.0);
        }
    }

    /// Names with a quote and a backslash, which the file must escape.
    fn joint_names(n_joints: usize) -> Vec<String> {
        (1..=n_joints).map(|j| if j == 1 { "shoulder \"pan\" \\ 1".to_string() } else { format!("joint{j}") }).collect()
    }

    /// Cycle `seq` of a smooth run on `n_joints` joints, padded to MAX_JOINTS as the recorder's records are. Odd
    /// seqs have no shadow observer (NaN) and an unknown true uncertainty on the last joint (infinite); every
    /// fifth cycle the gate did not decide and the controller's stamps are unknown (0).
    fn cycle(seq: u64, n_joints: usize) -> (CycleRecord, CycleTiming) {
        let t = seq as f64 * 1e-3;
        let per_joint = |f: &dyn Fn(f64) -> f64| {
            Joints::from_fn(|j, _| if j < n_joints { f(t * (1.0 + j as f64) + 0.3 * j as f64) } else { 0.0 })
        };
        let mut uncertainty = per_joint(&|x| 2.0 * x.sin());
        let mut shadow_estimate = per_joint(&|x| 1.9 * x.sin());
        if seq % 2 == 1 {
            shadow_estimate = Joints::repeat(f64::NAN);
            uncertainty[n_joints - 1] = f64::INFINITY;
        }
        let record = CycleRecord {
            seq,
            time: t,
            state: JointState {
                position: per_joint(&|x| 0.5 * x.sin() + 1e-7),
                velocity: per_joint(&|x| 0.5 * x.cos()),
            },
            reference: JointReference {
                position: per_joint(&|x| 0.5 * x.sin()),
                velocity: per_joint(&|x| 0.5 * x.cos()),
                acceleration: per_joint(&|x| -0.5 * x.sin()),
            },
            band_high: per_joint(&|x| 0.1 * (-x).exp() + 0.005),
            band_low: per_joint(&|x| -0.1 * (-x).exp() - 0.005),
            uncertainty,
            estimate: per_joint(&|x| 2.0 * x.sin() + 1e-3 * (37.0 * x).sin()),
            shadow_estimate,
            torque: per_joint(&|x| 12.0 * x.cos() + 3e-20),
            source: CommandSource::ALL[seq as usize % CommandSource::ALL.len()],
            surface: per_joint(&|x| 1e-3 * (50.0 * x).sin()),
            flags: (seq % 8) as u32,
        };
        let tick_ns = 5_000_000_000 + seq * DT_NS;
        // u64::is_multiple_of needs Rust 1.87; the workspace's rust-version is 1.85.
        #[allow(clippy::manual_is_multiple_of)]
        let controller_known = seq % 5 != 0;
        let stamp = |after_ns: u64| if controller_known { tick_ns + after_ns } else { 0 };
        let timing = CycleTiming {
            tick_ns,
            lateness_ns: 3_000 + seq % 17,
            state_sent_ns: tick_ns + 9_000,
            supervisor_state_recv_ns: tick_ns + 11_000,
            observer_state_recv_ns: tick_ns + 12_000,
            estimate_sent_ns: tick_ns + 20_000,
            observer_compute_ns: 6_500,
            controller_state_recv_ns: stamp(13_000),
            controller_estimate_recv_ns: stamp(21_000),
            command_sent_ns: stamp(40_123),
            controller_compute_ns: if controller_known { 18_750 } else { 0 },
            supervisor_command_recv_ns: stamp(42_000),
            actuator_sent_ns: tick_ns + 43_000,
            plant_command_recv_ns: tick_ns + 45_000,
            gate_source: controller_known.then_some(CommandSource::Controller),
            command_flags: (seq % 3) as u32,
            estimate_flags: (seq % 2) as u32,
            states_missed: 0,
        };
        (record, timing)
    }

    fn events(seq: u64) -> [RunEvent; 3] {
        [
            RunEvent::Miss { seq, cause: MissCause::VcpuAway, site: Some(StallSite::GateStep), evidence_us: f64::NAN },
            RunEvent::HoldStarted { seq, source: CommandSource::HoldDeadline.name() },
            RunEvent::Restart { seq: seq + 1, process: "controller", count: 1 },
        ]
    }

    /// Writes `n_cycles` cycles with the events of [`events`] at cycle 100, and finishes.
    fn write_run(path: &Path, n_joints: usize, n_cycles: u64) -> Result<u64, McapError> {
        let mut sink = McapFile::create(path, &joint_names(n_joints))?;
        for seq in 0..n_cycles {
            let (record, timing) = cycle(seq, n_joints);
            sink.cycle(START_NS + seq * DT_NS, &record, &timing)?;
            if seq == 100 {
                for event in events(seq) {
                    sink.event(START_NS + seq * DT_NS, &event)?;
                }
            }
        }
        let written = sink.cycles_written();
        sink.finish()?;
        Ok(written)
    }

    /// Checks that `schema` is an object schema Foxglove reads: every property has one type of those it knows, and
    /// every array typed items. Returns the schema's property names.
    fn foxglove_properties(topic: &str, schema: &Value) -> BTreeSet<String> {
        assert_eq!(schema["type"], "object", "{topic}: the root is not an object");
        let properties = schema["properties"].as_object().unwrap_or_else(|| panic!("{topic}: no properties"));
        for (name, property) in properties {
            let kind = property["type"].as_str().unwrap_or_else(|| panic!("{topic}.{name}: not one type"));
            assert!(["boolean", "string", "number", "integer", "array"].contains(&kind), "{topic}.{name}: {kind}");
            if kind == "array" {
                let item = property["items"]["type"].as_str();
                assert!(matches!(item, Some("number" | "string")), "{topic}.{name}: items {item:?}");
            }
        }
        properties.keys().cloned().collect()
    }

    /// The members of a message that are arrays and the length of each.
    fn array_lengths(message: &Value) -> Vec<(String, usize)> {
        let members = message.as_object().into_iter().flatten();
        members.filter_map(|(key, value)| value.as_array().map(|a| (key.clone(), a.len()))).collect()
    }

    fn numbers(message: &Value, key: &str) -> Vec<Option<f64>> {
        message[key].as_array().map(|a| a.iter().map(Value::as_f64).collect()).unwrap_or_default()
    }

    /// Checks the array `key` of `message` against the arm's values of `expected`, non-finite ones as null.
    /// serde_json's default parser may miss the written value by an ulp (the exact round trip is checked by
    /// `numbers_are_shortest_round_trip_json`), hence the tolerance.
    fn check_joints(message: &Value, key: &str, expected: &Joints, n_joints: usize) {
        let read = numbers(message, key);
        let close = |(read, written): (&Option<f64>, f64)| match read {
            Some(read) => (read - written).abs() <= 2.0 * f64::EPSILON * written.abs(),
            None => !written.is_finite(),
        };
        assert!(read.len() == n_joints && read.iter().zip(expected.iter().copied()).all(close), "{key}: {message}");
    }

    #[test]
    fn a_run_reads_back_message_by_message() -> TestResult {
        const CYCLES: u64 = 2000;
        for n_joints in [7, 3] {
            let file = TestFile::new(&format!("read-back-{n_joints}"));
            assert_eq!(write_run(&file.0, n_joints, CYCLES)?, CYCLES);
            let bytes = std::fs::read(&file.0)?;

            let summary = ::mcap::Summary::read(&bytes)?.ok_or("no summary")?;
            let topics: BTreeSet<&str> = summary.channels.values().map(|c| c.topic.as_str()).collect();
            assert_eq!(topics, TOPICS.into_iter().collect());
            let mut declared = HashMap::new();
            for channel in summary.channels.values() {
                assert_eq!(channel.message_encoding, "json", "{}", channel.topic);
                let schema = channel.schema.as_ref().ok_or("a channel without a schema")?;
                assert_eq!(schema.encoding, "jsonschema", "{}", channel.topic);
                let schema: Value = serde_json::from_slice(&schema.data)?;
                declared.insert(channel.topic.clone(), foxglove_properties(&channel.topic, &schema));
            }
            let stats = summary.stats.as_ref().ok_or("no statistics")?;
            assert_eq!(stats.message_count, 5 * CYCLES + 3);

            let names = joint_names(n_joints);
            let mut per_topic: HashMap<String, u64> = HashMap::new();
            let mut joint_state_seqs = Vec::new();
            for message in ::mcap::MessageStream::new(&bytes)? {
                let message = message?;
                let topic = message.channel.topic.as_str();
                *per_topic.entry(topic.to_string()).or_default() += 1;
                let value: Value = serde_json::from_slice(&message.data)
                    .map_err(|e| format!("{topic}: {e}: {}", String::from_utf8_lossy(&message.data)))?;
                assert_eq!(message.publish_time, message.log_time, "{topic}");
                let seq = value["seq"].as_u64().ok_or_else(|| format!("{topic}: no seq in {value}"))?;
                if topic == EVENTS {
                    assert_eq!(message.log_time, START_NS + 100 * DT_NS);
                    assert!(value["event"].as_str().is_some(), "{value}");
                    if value["event"] == "miss" {
                        assert!(value["evidence_us"].is_null(), "NaN evidence: {value}");
                    }
                    continue;
                }
                assert_eq!(message.log_time, START_NS + seq * DT_NS, "{topic} seq {seq}");
                assert_eq!(message.sequence as u64, seq, "{topic}");
                let members: BTreeSet<String> = value.as_object().ok_or("not an object")?.keys().cloned().collect();
                assert_eq!(&members, &declared[topic], "{topic}: members against the schema's required ones");
                for (key, len) in array_lengths(&value) {
                    assert_eq!(len, n_joints, "{topic}.{key} at seq {seq}");
                }
                let (record, timing) = cycle(seq, n_joints);
                match topic {
                    JOINT_STATES => {
                        joint_state_seqs.push(seq);
                        assert_eq!(value["name"], json!(names));
                        let t = value["t"].as_f64().ok_or("no t")?;
                        assert!((t - record.time).abs() <= 2.0 * f64::EPSILON * record.time, "t {t} at seq {seq}");
                        check_joints(&value, "position", &record.state.position, n_joints);
                        check_joints(&value, "effort", &record.torque, n_joints);
                    }
                    REFERENCE => check_joints(&value, "acceleration", &record.reference.acceleration, n_joints),
                    ESTIMATE => {
                        let shadow = numbers(&value, "delta_hat_shadow");
                        assert_eq!(shadow.iter().all(Option::is_none), seq % 2 == 1, "seq {seq}: {shadow:?}");
                        assert_eq!(numbers(&value, "delta")[n_joints - 1].is_none(), seq % 2 == 1, "seq {seq}");
                        check_joints(&value, "delta_hat", &record.estimate, n_joints);
                    }
                    COMMAND => {
                        assert_eq!(value["source"], record.source.name());
                        assert_eq!(value["gate_source"], json!(timing.gate_source.map(|s| s.name())));
                        check_joints(&value, "band_lower", &record.band_low, n_joints);
                        assert_eq!(value["flags"], record.flags);
                    }
                    TIMING => {
                        assert_eq!(value["tick_ns"], timing.tick_ns);
                        assert_eq!(value["state_sent_us"], 9.0);
                        let command_sent = value["command_sent_us"].as_f64();
                        assert_eq!(command_sent, (seq % 5 != 0).then_some(40.123), "seq {seq}");
                        assert_eq!(value["controller_compute_us"].is_null(), seq % 5 == 0, "seq {seq}");
                    }
                    _ => return Err(format!("a message on {topic}").into()),
                }
            }
            assert_eq!(joint_state_seqs, (0..CYCLES).collect::<Vec<_>>());
            for topic in [JOINT_STATES, REFERENCE, ESTIMATE, COMMAND, TIMING] {
                assert_eq!(per_topic.get(topic).copied(), Some(CYCLES), "{topic}");
            }
            assert_eq!(per_topic.get(EVENTS).copied(), Some(3));
        }
        Ok(())
    }

    #[test]
    fn numbers_are_shortest_round_trip_json() -> TestResult {
        for value in [0.0, -0.0, 1.0, -2.5, 0.1, 1e-5, 9.99e-6, 1e16, 1e300, -3e-300, f64::MIN_POSITIVE, 123456.789] {
            let mut bytes = Vec::new();
            push_number(&mut bytes, value);
            let text = String::from_utf8(bytes)?;
            // Rust's parser, which is exact (serde_json's default one may miss by an ulp); JSON's grammar is
            // checked by serde_json.
            serde_json::from_str::<f64>(&text)?;
            let back: f64 = text.parse()?;
            assert_eq!(back.to_bits(), value.to_bits(), "{value} as {text}");
            assert!(text.len() <= 24, "{value} as {text}");
        }
        for value in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let mut bytes = Vec::new();
            push_number(&mut bytes, value);
            assert_eq!(bytes, b"null");
        }
        Ok(())
    }

    #[test]
    fn creating_in_a_missing_folder_names_the_path() {
        let path = std::env::temp_dir().join(format!("supervisor-mcap-{}-no-such-folder", std::process::id()));
        let path = path.join("run.mcap");
        let error = McapFile::create(&path, &joint_names(3)).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(error.starts_with(&format!("creating {}: ", path.display())), "{error:?}");
    }

    #[test]
    fn a_joint_count_outside_1_to_7_is_refused_before_the_file_is_created() {
        for n_joints in [0, MAX_JOINTS + 1] {
            let file = TestFile::new(&format!("joint-count-{n_joints}"));
            let error = McapFile::create(&file.0, &joint_names(n_joints)).err().map(|e| e.to_string());
            assert!(error.is_some_and(|e| e.contains(&format!("{n_joints} joint names"))), "{n_joints} joints");
            assert!(!file.0.exists());
        }
    }

    /// This thread's CPU time (us): the cost of a call apart from the time other work on the core took.
    fn thread_cpu_us() -> f64 {
        let mut now = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: `now` is a valid, writable timespec; CLOCK_THREAD_CPUTIME_ID always exists on Linux.
        unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut now) };
        now.tv_sec as f64 * 1e6 + now.tv_nsec as f64 / 1e3
    }

    /// The cost of `cycle` on a 7-joint arm, printed (run with `--release --nocapture`), and the chunks that
    /// bound the writer's memory.
    #[test]
    fn cost_per_cycle_and_chunks_of_bounded_size() -> TestResult {
        let cycles: u64 = if cfg!(debug_assertions) { 10_000 } else { 100_000 };
        let file = TestFile::new("cost");
        let mut sink = McapFile::create(&file.0, &joint_names(7))?;
        let inputs: Vec<_> = (0..1000).map(|seq| cycle(seq, 7)).collect();
        let mut slowest = Duration::ZERO;
        let (start, start_cpu_us) = (Instant::now(), thread_cpu_us());
        for seq in 0..cycles {
            let (mut record, timing) = inputs[(seq % 1000) as usize];
            record.seq = seq;
            let call = Instant::now();
            sink.cycle(START_NS + seq * DT_NS, &record, &timing)?;
            slowest = slowest.max(call.elapsed());
        }
        sink.finish()?;
        let (wall_us, cpu_us) = (start.elapsed().as_secs_f64() * 1e6, thread_cpu_us() - start_cpu_us);
        let bytes = std::fs::read(&file.0)?;
        println!(
            "{cycles} cycles of 7 joints, finish included: {:.2} us/cycle CPU, {:.2} us/cycle wall (slowest call \
             {:.0} us), {:.1} MB written, {:.0} bytes/cycle",
            cpu_us / cycles as f64,
            wall_us / cycles as f64,
            slowest.as_secs_f64() * 1e6,
            bytes.len() as f64 / 1e6,
            bytes.len() as f64 / cycles as f64,
        );
        let summary = ::mcap::Summary::read(&bytes)?.ok_or("no summary")?;
        assert_eq!(summary.stats.as_ref().map(|s| s.message_count), Some(5 * cycles));
        assert!(summary.chunk_indexes.len() > 1, "{} chunks", summary.chunk_indexes.len());
        for chunk in &summary.chunk_indexes {
            // A chunk closes at the first message that finds it over CHUNK_SIZE.
            assert!(chunk.uncompressed_size <= CHUNK_SIZE + 4096, "a chunk of {} bytes", chunk.uncompressed_size);
            assert_eq!(chunk.compression, "zstd");
        }
        Ok(())
    }
}
