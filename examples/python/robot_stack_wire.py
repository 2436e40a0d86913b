"""The robot stack's wire contract (docs/protocol.md) in Python: payloads, codes, QoS, ports, receiver rules.

Written from docs/protocol.md alone. Every payload is a `ctypes.Structure` whose layout is the C layout of the
doc's tables; `self_check()` asserts each size, alignment and field offset against the numbers copied from those
tables into `EXPECTED_LAYOUT` below. The only dependency outside the standard library is `iceoryx2==0.10.0`
(the PyPI binding), imported lazily so that the layouts and checks can be used without it.
"""

from __future__ import annotations

import ctypes
import math
import os
import re
import struct
import time
from dataclasses import dataclass
from typing import Callable, Dict, Optional, Tuple

# ----------------------------------------------------------------------------------------------------------
# Constants (protocol.md, "Constants")

MAX_JOINTS = 7
CHECKPOINT_CAPACITY = 64
STATUS_JSON_CAPACITY = 16384
WARMUP_RUN_ID = 0
EVENT_ID_SAMPLE = 1
MAX_PREFIX_LEN = 200
MAX_SERVICE_NAME_LEN = 255
SOURCE_CODE_HOLD_STARTUP = 5

# Checkpoint kinds (protocol.md, "Checkpoint" and "Checkpoints and restore")
CHECKPOINT_READY = 1
CHECKPOINT_STATE = 2
CHECKPOINT_KIND_MASK = 0xFF


def state_checkpoint_kind(version: int) -> int:
    """`kind` of a state checkpoint of layout version `version`: 2 + 256 v."""
    return CHECKPOINT_STATE | (version << 8)


# ----------------------------------------------------------------------------------------------------------
# Enum codes (protocol.md, "Enum codes"); code 0 is never valid.


class ProcessKind:
    PLANT = 1
    OBSERVER = 2
    CONTROLLER = 3
    SUPERVISOR = 4
    NAMES = {1: "plant", 2: "observer", 3: "controller", 4: "supervisor"}
    CODES = frozenset(NAMES)


class FaultKind:
    NAN = 1
    LATE = 2
    CODES = frozenset((1, 2))


class CommandSource:
    CONTROLLER = 1
    HOLD_DEADLINE = 2
    HOLD_INVALID = 3
    HOLD_LATCHED = 4
    HOLD_STARTUP = 5
    PLANT_WATCHDOG = 6
    REPEAT_LAST = 8
    # code 7 is not used
    CODES = frozenset((1, 2, 3, 4, 5, 6, 8))


# ----------------------------------------------------------------------------------------------------------
# Flag bits (protocol.md, "Flag bits"); any other bit makes a sample malformed.


class StateFlags:
    SIMULATED = 0x01
    RESTORED = 0x02
    WATCHDOG_HOLD = 0x04
    FINAL = 0x08
    GRID_SLIPPED = 0x10
    COMMAND_IN_TIME = 0x20
    ALL = 0x3F


class EstimateFlags:
    INITIAL = 0x01
    RESTORED = 0x02
    STATE_GAP = 0x04
    ALL = 0x07


class CommandFlags:
    DEGRADED = 0x01
    ENVELOPE_REARMED = 0x02
    RESTORED = 0x04
    SATURATED = 0x08
    STEP_FAILED = 0x10
    ALL = 0x1F


# ----------------------------------------------------------------------------------------------------------
# Payloads (protocol.md, "Payloads"). ctypes inserts the same padding as C; a fresh Structure is all zero, so
# the padding a sender writes is zero.

_u32 = ctypes.c_uint32
_u64 = ctypes.c_uint64
_f64 = ctypes.c_double
_Joints = ctypes.c_double * MAX_JOINTS


class Header(ctypes.Structure):
    _fields_ = [("run_id", _u64), ("seq", _u64), ("cycle_start_ns", _u64), ("sent_ns", _u64)]

    @staticmethod
    def type_name() -> str:
        return "robot_stack.Header.v1"


class PlantState(ctypes.Structure):
    _fields_ = [
        ("header", Header),
        ("n_joints", _u32),
        ("reserved", _u32),
        ("position", _Joints),
        ("velocity", _Joints),
        ("applied_torque", _Joints),
        ("applied_source", _u32),
        ("flags", _u32),
        ("sim_time", _f64),
        ("true_uncertainty", _Joints),
        ("tick_lateness_ns", _u64),
        ("command_recv_ns", _u64),
        ("command_seq", _u64),
    ]

    @staticmethod
    def type_name() -> str:
        return "robot_stack.PlantState.v2"


class Estimate(ctypes.Structure):
    _fields_ = [
        ("header", Header),
        ("n_joints", _u32),
        ("reserved", _u32),
        ("delta_hat", _Joints),
        ("flags", _u32),
        # 4 bytes of padding (offset 100)
        ("state_recv_ns", _u64),
        ("compute_ns", _u64),
    ]

    @staticmethod
    def type_name() -> str:
        return "robot_stack.Estimate.v2"


class ControlCommand(ctypes.Structure):
    _fields_ = [
        ("header", Header),
        ("n_joints", _u32),
        ("reserved", _u32),
        ("torque", _Joints),
        ("flags", _u32),
        # 4 bytes of padding (offset 100)
        ("estimate_seq", _u64),
        ("state_recv_ns", _u64),
        ("estimate_recv_ns", _u64),
        ("compute_ns", _u64),
        ("upper_bound", _Joints),
        ("lower_bound", _Joints),
    ]

    @staticmethod
    def type_name() -> str:
        return "robot_stack.ControlCommand.v2"


class ActuatorCommand(ctypes.Structure):
    _fields_ = [
        ("header", Header),
        ("n_joints", _u32),
        ("reserved", _u32),
        ("torque", _Joints),
        ("source", _u32),
        # 4 bytes of trailing padding (offset 100)
    ]

    @staticmethod
    def type_name() -> str:
        return "robot_stack.ActuatorCommand.v2"


class Checkpoint(ctypes.Structure):
    _fields_ = [
        ("header", Header),
        ("process", _u32),
        ("kind", _u32),
        ("n_values", _u32),
        # 4 bytes of padding (offset 44)
        ("values", ctypes.c_double * CHECKPOINT_CAPACITY),
    ]

    @staticmethod
    def type_name() -> str:
        return "robot_stack.Checkpoint.v1"


class FaultCommand(ctypes.Structure):
    _fields_ = [
        ("header", Header),
        ("target", _u32),
        ("kind", _u32),
        ("at_seq", _u64),
        ("late_us", _u64),
    ]

    @staticmethod
    def type_name() -> str:
        return "robot_stack.FaultCommand.v1"


class StatusSample(ctypes.Structure):
    _fields_ = [
        ("header", Header),
        ("len", _u32),
        ("reserved", _u32),
        ("json", ctypes.c_uint8 * STATUS_JSON_CAPACITY),
    ]

    @staticmethod
    def type_name() -> str:
        return "robot_stack.Status.v1"


class Trust(ctypes.Structure):
    _fields_ = [
        ("header", Header),
        ("pids", _u32 * 3),
        ("reserved", _u32),
    ]

    @staticmethod
    def type_name() -> str:
        return "robot_stack.Trust.v1"


PAYLOADS = (Header, PlantState, Estimate, ControlCommand, ActuatorCommand, Checkpoint, FaultCommand, StatusSample,
            Trust)

# ----------------------------------------------------------------------------------------------------------
# The layout tables of protocol.md, copied by hand: (type name, size, alignment, [(field, offset, size), ...]).
# A "(padding)" row of the doc is written as ("(padding)", offset, size); self_check() asserts that exactly those
# bytes are not covered by a field.

EXPECTED_LAYOUT: Dict[str, Tuple[str, int, int, list]] = {
    "Header": ("robot_stack.Header.v1", 32, 8, [
        ("run_id", 0, 8), ("seq", 8, 8), ("cycle_start_ns", 16, 8), ("sent_ns", 24, 8),
    ]),
    "PlantState": ("robot_stack.PlantState.v2", 304, 8, [
        ("header", 0, 32), ("n_joints", 32, 4), ("reserved", 36, 4), ("position", 40, 56),
        ("velocity", 96, 56), ("applied_torque", 152, 56), ("applied_source", 208, 4), ("flags", 212, 4),
        ("sim_time", 216, 8), ("true_uncertainty", 224, 56), ("tick_lateness_ns", 280, 8),
        ("command_recv_ns", 288, 8), ("command_seq", 296, 8),
    ]),
    "Estimate": ("robot_stack.Estimate.v2", 120, 8, [
        ("header", 0, 32), ("n_joints", 32, 4), ("reserved", 36, 4), ("delta_hat", 40, 56), ("flags", 96, 4),
        ("(padding)", 100, 4), ("state_recv_ns", 104, 8), ("compute_ns", 112, 8),
    ]),
    "ControlCommand": ("robot_stack.ControlCommand.v2", 248, 8, [
        ("header", 0, 32), ("n_joints", 32, 4), ("reserved", 36, 4), ("torque", 40, 56), ("flags", 96, 4),
        ("(padding)", 100, 4), ("estimate_seq", 104, 8), ("state_recv_ns", 112, 8),
        ("estimate_recv_ns", 120, 8), ("compute_ns", 128, 8), ("upper_bound", 136, 56),
        ("lower_bound", 192, 56),
    ]),
    "ActuatorCommand": ("robot_stack.ActuatorCommand.v2", 104, 8, [
        ("header", 0, 32), ("n_joints", 32, 4), ("reserved", 36, 4), ("torque", 40, 56), ("source", 96, 4),
        ("(padding)", 100, 4),
    ]),
    "Checkpoint": ("robot_stack.Checkpoint.v1", 560, 8, [
        ("header", 0, 32), ("process", 32, 4), ("kind", 36, 4), ("n_values", 40, 4), ("(padding)", 44, 4),
        ("values", 48, 512),
    ]),
    "FaultCommand": ("robot_stack.FaultCommand.v1", 56, 8, [
        ("header", 0, 32), ("target", 32, 4), ("kind", 36, 4), ("at_seq", 40, 8), ("late_us", 48, 8),
    ]),
    "StatusSample": ("robot_stack.Status.v1", 16424, 8, [
        ("header", 0, 32), ("len", 32, 4), ("reserved", 36, 4), ("json", 40, 16384),
    ]),
    "Trust": ("robot_stack.Trust.v1", 48, 8, [
        ("header", 0, 32), ("pids", 32, 12), ("reserved", 44, 4),
    ]),
}


def self_check() -> None:
    """Asserts every payload's type name, size, alignment and field offsets/sizes against EXPECTED_LAYOUT."""
    assert {p.__name__ for p in PAYLOADS} == set(EXPECTED_LAYOUT), "a payload without a layout row"
    for cls in PAYLOADS:
        type_name, size, align, rows = EXPECTED_LAYOUT[cls.__name__]
        assert cls.type_name() == type_name, f"{cls.__name__}: type name {cls.type_name()!r} != {type_name!r}"
        assert ctypes.sizeof(cls) == size, f"{cls.__name__}: size {ctypes.sizeof(cls)} != {size}"
        assert ctypes.alignment(cls) == align, f"{cls.__name__}: alignment {ctypes.alignment(cls)} != {align}"
        fields = [r for r in rows if r[0] != "(padding)"]
        assert [f[0] for f in cls._fields_] == [r[0] for r in fields], f"{cls.__name__}: field names or order"
        covered = bytearray(size)
        for name, offset, fsize in fields:
            desc = getattr(cls, name)
            assert desc.offset == offset, f"{cls.__name__}.{name}: offset {desc.offset} != {offset}"
            assert desc.size == fsize, f"{cls.__name__}.{name}: size {desc.size} != {fsize}"
            for i in range(offset, offset + fsize):
                covered[i] = 1
        padding = {i for name, offset, psize in rows if name == "(padding)" for i in range(offset, offset + psize)}
        uncovered = {i for i in range(size) if not covered[i]}
        assert uncovered == padding, f"{cls.__name__}: padding bytes {sorted(uncovered)} != table {sorted(padding)}"


# ----------------------------------------------------------------------------------------------------------
# QoS (protocol.md, "QoS")


@dataclass(frozen=True)
class PubSubQos:
    max_publishers: int
    max_subscribers: int
    max_nodes: int
    history_size: int
    subscriber_buffer_size: int
    subscriber_max_borrowed_samples: int
    publisher_max_loaned_samples: int
    safe_overflow: bool


@dataclass(frozen=True)
class EventQos:
    max_notifiers: int
    max_listeners: int
    max_nodes: int
    event_id_max_value: int


STREAM_QOS = PubSubQos(3, 8, 16, 1, 1024, 2, 2, True)
CHECKPOINT_QOS = PubSubQos(3, 4, 16, 1, 4, 1, 2, True)
FAULT_QOS = PubSubQos(3, 8, 16, 0, 8, 2, 2, True)
STATUS_QOS = PubSubQos(1, 16, 20, 1, 2, 1, 2, True)
TRUST_QOS = PubSubQos(2, 8, 20, 1, 2, 1, 2, True)
EVENT_QOS = EventQos(4, 8, 16, 15)

# ----------------------------------------------------------------------------------------------------------
# Isolation and service names (protocol.md, "Isolation: prefix, root path and service names")

_TAG_RE = re.compile(r"^[A-Za-z0-9.-]{1,40}$")
_PREFIX_RE = re.compile(r"^[A-Za-z0-9_./-]+$")


def validate_run_tag(tag: str) -> None:
    if not _TAG_RE.match(tag):
        raise ValueError(f"run tag {tag!r}: 1 to 40 characters of [A-Za-z0-9.-]")


def validate_root(root: str, tag: str) -> None:
    if not os.path.isabs(root):
        raise ValueError(f"root path {root!r} is not absolute")
    # a listener's socket is {root}/{tag}_{id}.event with an id of up to 39 digits; sun_path holds 107 bytes
    if len(root.rstrip("/")) + 1 + len(tag) + 1 + 45 > 107:
        raise ValueError(f"root path {root!r} and tag {tag!r} are too long for a unix socket path")


class ServiceNames:
    """The run's service names: `{prefix}/{topic}` and the paired event `{prefix}/event/{topic}`."""

    def __init__(self, prefix: str):
        if (not prefix or len(prefix) > MAX_PREFIX_LEN or not _PREFIX_RE.match(prefix)
                or prefix.startswith("/") or prefix.endswith("/")):
            raise ValueError(f"service-name prefix {prefix!r}")
        self.prefix = prefix

    def topic(self, topic: str) -> str:
        name = f"{self.prefix}/{topic}"
        assert len(name) <= MAX_SERVICE_NAME_LEN
        return name

    def event(self, topic: str) -> str:
        name = f"{self.prefix}/event/{topic}"
        assert len(name) <= MAX_SERVICE_NAME_LEN
        return name

    # the topics
    STATE = "state"
    ESTIMATE = "estimate"
    COMMAND = "command"
    ACTUATOR = "actuator"
    FAULT = "fault"
    STATUS = "status"
    TRUST = "trust"

    @staticmethod
    def checkpoint(process: int) -> str:
        return f"checkpoint/{ProcessKind.NAMES[process]}"

    @staticmethod
    def restore(process: int) -> str:
        return f"restore/{ProcessKind.NAMES[process]}"


# topic -> (payload, QoS); `checkpoint/...` and `restore/...` use CHECKPOINT_QOS
TOPICS = {
    "state": (PlantState, STREAM_QOS),
    "estimate": (Estimate, STREAM_QOS),
    "command": (ControlCommand, STREAM_QOS),
    "actuator": (ActuatorCommand, STREAM_QOS),
    "fault": (FaultCommand, FAULT_QOS),
    "status": (StatusSample, STATUS_QOS),
    "trust": (Trust, TRUST_QOS),
}


def topic_payload_qos(topic: str):
    if topic.startswith("checkpoint/") or topic.startswith("restore/"):
        return Checkpoint, CHECKPOINT_QOS
    return TOPICS[topic]


# ----------------------------------------------------------------------------------------------------------
# iceoryx2 helpers


def add_child_args(ap, role: str) -> None:
    """The command line every process of the stack takes (protocol.md, "The command line"), on parser `ap`."""
    ap.add_argument("--run-tag", required=True)
    ap.add_argument("--root")
    ap.add_argument("--run-id", required=True, type=int)
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--mode", required=True, choices=("realtime", "lockstep"))
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--parent-pid", type=int)
    ap.add_argument("--supervisor-pid", type=int,
                    help=f"started by hand for `supervisor run --external {role}`: trust the supervisor's tree")
    ap.add_argument("--core", type=int)
    ap.add_argument("--fifo-priority", type=int)
    ap.add_argument("--lock-memory", action="store_true")


def iox2():
    import iceoryx2  # noqa: PLC0415 (lazy: the layouts work without the binding)

    return iceoryx2


def make_config(tag: str, root: Optional[str]):
    """iceoryx2's built-in default config with the run's prefix `{tag}_` and root path `{root}/`."""
    iox = iox2()
    validate_run_tag(tag)
    config = iox.config.default()
    config.global_cfg.prefix = iox.FileName.new(tag + "_")
    if root is not None:
        validate_root(root, tag)
        config.global_cfg.root_path = iox.Path.new(root.rstrip("/") + "/")
    return config


def open_node(tag: str, root: Optional[str], name: str):
    """Creates a node with the run's isolation and iceoryx2's signal handling disabled. Returns (node, config)."""
    iox = iox2()
    config = make_config(tag, root)
    node = (
        iox.NodeBuilder.new()
        .name(iox.NodeName.new(name))
        .config(config)
        .signal_handling_mode(iox.SignalHandlingMode.Disabled)
        .create(iox.ServiceType.Ipc)
    )
    return node, config


def open_pubsub(node, service_name: str, payload, qos: PubSubQos):
    """Opens (or creates) a publish-subscribe service with exactly the documented QoS, no user header."""
    iox = iox2()
    return (
        node.service_builder(iox.ServiceName.new(service_name))
        .publish_subscribe(payload)
        .max_publishers(qos.max_publishers)
        .max_subscribers(qos.max_subscribers)
        .max_nodes(qos.max_nodes)
        .history_size(qos.history_size)
        .subscriber_max_buffer_size(qos.subscriber_buffer_size)
        .subscriber_max_borrowed_samples(qos.subscriber_max_borrowed_samples)
        .enable_safe_overflow(qos.safe_overflow)
        .open_or_create()
    )


def open_event(node, service_name: str, qos: EventQos = EVENT_QOS):
    """Opens (or creates) an event service with EVENT_QOS."""
    iox = iox2()
    return (
        node.service_builder(iox.ServiceName.new(service_name))
        .event()
        .max_notifiers(qos.max_notifiers)
        .max_listeners(qos.max_listeners)
        .max_nodes(qos.max_nodes)
        .event_id_max_value(qos.event_id_max_value)
        .open_or_create()
    )


@dataclass
class Topic:
    """A publish-subscribe service and its paired event service."""

    name: str
    payload: type
    qos: PubSubQos
    pubsub: object
    event: object

    def publisher(self):
        return self.pubsub.publisher_builder().max_loaned_samples(self.qos.publisher_max_loaned_samples).create()

    def subscriber(self):
        return self.pubsub.subscriber_builder().buffer_size(self.qos.subscriber_buffer_size).create()

    def notifier(self):
        iox = iox2()
        return self.event.notifier_builder().default_event_id(iox.EventId.new(EVENT_ID_SAMPLE)).create()

    def listener(self):
        return self.event.listener_builder().create()


def open_topic(node, names: ServiceNames, topic: str) -> Topic:
    """Opens `{prefix}/{topic}` with its payload and QoS, and its event service `{prefix}/event/{topic}`."""
    payload, qos = topic_payload_qos(topic)
    pubsub = open_pubsub(node, names.topic(topic), payload, qos)
    event = open_event(node, names.event(topic))
    return Topic(topic, payload, qos, pubsub, event)


class Outlet:
    """A publisher and its notifier: `send()` writes `sent_ns` just before the send, then notifies."""

    def __init__(self, topic: Topic):
        self.payload = topic.payload
        self.publisher = topic.publisher()
        self.notifier = topic.notifier()

    def send(self, value) -> None:
        assert type(value) is self.payload
        sample = self.publisher.loan_uninit()
        value.header.sent_ns = time.monotonic_ns()
        sample = sample.write_payload(value)
        sample.send()
        self.notifier.notify()

    def close(self) -> None:
        for port in (self.notifier, self.publisher):
            if port is not None:
                port.delete()
        self.notifier = self.publisher = None


def copy_payload(sample, payload):
    """Copies a received sample's payload out of shared memory (so the sample can be released at once)."""
    value = payload()
    ctypes.memmove(ctypes.addressof(value), sample.payload_ptr, ctypes.sizeof(payload))
    return value


def sample_pid(sample) -> int:
    """The pid of the process whose node sent `sample`."""
    iox = iox2()
    return sample.header.node_id.pid(iox.ServiceType.Ipc)


# ----------------------------------------------------------------------------------------------------------
# check() (protocol.md, "n_joints, zero padding and check()"): None if the sample is well-formed, else a reason.

_ZERO = struct.pack("<d", 0.0)


def _zero_after(array, n: int) -> bool:
    """Every entry after the first n is exactly +0.0, bit for bit (-0.0 and NaN fail)."""
    return bytes(memoryview(array).cast("B")[n * 8:]) == _ZERO * (len(array) - n)


def _joints_ok(n: int) -> bool:
    return 1 <= n <= MAX_JOINTS


def check(value) -> Optional[str]:
    """The Rust `WirePayload::check` as the doc states it: None if valid, else why the sample is malformed."""
    t = type(value)
    if t is PlantState:
        if not _joints_ok(value.n_joints):
            return f"n_joints {value.n_joints}"
        if value.reserved != 0:
            return "reserved not zero"
        for name in ("position", "velocity", "applied_torque"):
            if not _zero_after(getattr(value, name), value.n_joints):
                return f"{name} not zero after the joints"
        if value.applied_source not in CommandSource.CODES:
            return f"applied_source {value.applied_source}"
        if value.flags & ~StateFlags.ALL:
            return f"flags {value.flags:#x}"
        return None
    if t is Estimate:
        if not _joints_ok(value.n_joints):
            return f"n_joints {value.n_joints}"
        if value.reserved != 0:
            return "reserved not zero"
        if not _zero_after(value.delta_hat, value.n_joints):
            return "delta_hat not zero after the joints"
        if value.flags & ~EstimateFlags.ALL:
            return f"flags {value.flags:#x}"
        return None
    if t is ControlCommand:
        if not _joints_ok(value.n_joints):
            return f"n_joints {value.n_joints}"
        if value.reserved != 0:
            return "reserved not zero"
        for name in ("torque", "upper_bound", "lower_bound"):
            if not _zero_after(getattr(value, name), value.n_joints):
                return f"{name} not zero after the joints"
        if value.flags & ~CommandFlags.ALL:
            return f"flags {value.flags:#x}"
        return None
    if t is ActuatorCommand:
        if not _joints_ok(value.n_joints):
            return f"n_joints {value.n_joints}"
        if value.reserved != 0:
            return "reserved not zero"
        if not _zero_after(value.torque, value.n_joints):
            return "torque not zero after the joints"
        if value.source not in CommandSource.CODES:
            return f"source {value.source}"
        return None
    if t is Checkpoint:
        if value.process not in ProcessKind.CODES:
            return f"process {value.process}"
        if value.n_values > CHECKPOINT_CAPACITY:
            return f"n_values {value.n_values}"
        if not _zero_after(value.values, value.n_values):
            return "values not zero after n_values"
        return None
    if t is FaultCommand:
        if value.target not in ProcessKind.CODES:
            return f"target {value.target}"
        if value.kind not in FaultKind.CODES:
            return f"kind {value.kind}"
        return None
    if t is Trust:
        if value.reserved != 0:
            return "reserved not zero"
        return None
    if t is StatusSample:
        if value.reserved != 0:
            return "reserved not zero"
        if value.len > STATUS_JSON_CAPACITY:
            return f"len {value.len}"
        return None
    raise TypeError(f"not a payload: {t.__name__}")


# ----------------------------------------------------------------------------------------------------------
# The receiver rules (protocol.md, "What a receiver drops")


class TreeTrust:
    """Trusts the supervisor, the processes whose parent is the supervisor (decisions cached per pid), and the
    external processes the supervisor names on its trust topic (`add`)."""

    def __init__(self, supervisor_pid: int):
        self.supervisor_pid = supervisor_pid
        self.named: set = set()
        self.cache: Dict[int, bool] = {}

    @staticmethod
    def parent_of(pid: int) -> Optional[int]:
        try:
            with open(f"/proc/{pid}/stat", "rb") as f:
                stat = f.read()
        except OSError:
            return None
        # the comm field is in parentheses and may hold spaces: the ppid is the second field after ')'
        return int(stat[stat.rindex(b")") + 2:].split()[1])

    def add(self, pid: int) -> None:
        """Trusts `pid` too (a pid the supervisor named); verdicts against it are forgotten."""
        if pid and pid not in self.named:
            self.named.add(pid)
            self.cache.pop(pid, None)

    def __call__(self, pid: int) -> bool:
        verdict = self.cache.get(pid)
        if verdict is None:
            verdict = (pid == self.supervisor_pid or pid in self.named
                       or self.parent_of(pid) == self.supervisor_pid)
            self.cache[pid] = verdict
        return verdict


def process_tree_trust(supervisor_pid: int) -> TreeTrust:
    """The receivers' origin check of a process whose supervisor is `supervisor_pid`."""
    return TreeTrust(supervisor_pid)


def take_trust(receiver: "Receiver", trust: TreeTrust) -> None:
    """Adds every pid of the trust samples queued on `receiver` (which takes them from the supervisor alone)."""
    for sample in receiver.receive()[0]:
        for pid in sample.pids:
            trust.add(pid)


class Receiver:
    """A subscriber with the receiver rules: foreign, warm-up, malformed, other run, duplicate, stale, future.

    `trusted(pid)` decides the origin check (None: no origin check). `period_ns` enables the future rule
    (realtime runs of the per-cycle topics). `first_seq` is the lowest seq expected (after a resume).
    """

    DROP_REASONS = ("foreign", "malformed", "other_run", "duplicate", "stale", "future")

    def __init__(self, subscriber, payload, run_id: int, *, trusted: Optional[Callable[[int], bool]] = None,
                 period_ns: Optional[int] = None, first_seq: int = 0, expect_increasing: bool = True):
        self.subscriber = subscriber
        self.payload = payload
        self.run_id = run_id
        self.trusted = trusted
        self.period_ns = period_ns
        self.first_seq = first_seq
        self.expect_increasing = expect_increasing
        self.last_seq: Optional[int] = None
        self.origin_ns: Optional[int] = None
        self.drops = {r: 0 for r in self.DROP_REASONS}
        self.missed = 0
        self.accepted = 0
        self.warmups = 0
        self.last_drop: Optional[str] = None

    def _drop(self, reason: str, detail: str = "") -> None:
        self.drops[reason] += 1
        self.last_drop = f"{reason} {detail}".strip()

    def classify(self, value, pid: Optional[int]) -> Optional[str]:
        """The verdict on one sample: None (accept), 'warmup', or a drop reason. Updates no state."""
        if self.trusted is not None and pid is not None and not self.trusted(pid):
            return "foreign"
        if value.header.run_id == WARMUP_RUN_ID:
            return "warmup"
        if check(value) is not None:
            return "malformed"
        if value.header.run_id != self.run_id:
            return "other_run"
        seq = value.header.seq
        if self.expect_increasing:
            if self.last_seq is not None and seq == self.last_seq:
                return "duplicate"
            if (self.last_seq is not None and seq < self.last_seq) or seq < self.first_seq:
                return "stale"
        if self.period_ns and self.origin_ns is not None:
            if seq > (time.monotonic_ns() - self.origin_ns) // self.period_ns + 2:
                return "future"
        return None

    def accept(self, value) -> None:
        seq = value.header.seq
        if self.last_seq is not None and seq > self.last_seq + 1:
            self.missed += seq - self.last_seq - 1
        self.last_seq = seq
        self.accepted += 1
        if self.period_ns and self.origin_ns is None:
            self.origin_ns = value.header.cycle_start_ns - seq * self.period_ns

    def receive(self):
        """Receives every pending sample; returns (accepted samples in order, number of warm-ups seen)."""
        out = []
        warmups = 0
        while True:
            sample = self.subscriber.receive()
            if sample is None:
                return out, warmups
            try:
                value = copy_payload(sample, self.payload)
                pid = sample_pid(sample) if self.trusted is not None else None
            finally:
                sample.delete()
            verdict = self.classify(value, pid)
            if verdict is None:
                self.accept(value)
                out.append(value)
            elif verdict == "warmup":
                warmups += 1
                self.warmups += 1
            else:
                self._drop(verdict, f"seq {value.header.seq}")

    def newest(self):
        """(newest accepted sample or None, warm-ups seen): states a process did not get to are skipped."""
        values, warmups = self.receive()
        return (values[-1] if values else None), warmups

    def close(self) -> None:
        if self.subscriber is not None:
            self.subscriber.delete()
            self.subscriber = None


# ----------------------------------------------------------------------------------------------------------
# The checkpoint digest (protocol.md, "Checkpoints and restore"): 64-bit FNV-1a over the values' LE bytes.

FNV_OFFSET = 0xCBF29CE484222325
FNV_PRIME = 0x100000001B3


def fnv1a64(data: bytes) -> int:
    h = FNV_OFFSET
    for byte in data:
        h ^= byte
        h = (h * FNV_PRIME) & 0xFFFFFFFFFFFFFFFF
    return h


def digest(values) -> int:
    """The checkpoint digest: FNV-1a 64 over each value's IEEE 754 bits, little-endian, in order."""
    return fnv1a64(struct.pack(f"<{len(values)}d", *values))


def ready_checkpoint(run_id: int, process: int, resumed: Optional[Tuple[int, int]] = None) -> Checkpoint:
    """The ready announcement: kind 1, seq 0, cycle_start_ns now; after a resume (seq, digest) as 3 values."""
    cp = Checkpoint()
    cp.header.run_id = run_id
    cp.header.seq = 0
    cp.header.cycle_start_ns = time.monotonic_ns()
    cp.process = process
    cp.kind = CHECKPOINT_READY
    if resumed is not None:
        seq, dig = resumed
        vals = (float(seq), float(dig & 0xFFFFFFFF), float(dig >> 32))
        for i, v in enumerate(vals):
            cp.values[i] = v
        cp.n_values = 3
    return cp


def joints(array, n: int) -> list:
    return list(array[:n])


def all_finite(values) -> bool:
    return all(math.isfinite(v) for v in values)


if __name__ == "__main__":
    self_check()
    print("robot_stack_wire: every size, alignment and offset matches docs/protocol.md")
