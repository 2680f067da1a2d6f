"""The serial pose protocol, version 3: messages, encoder, streaming decoder.

See PROTOCOL.md beside this file for the byte layouts. A frame on the wire is

    0x00 | COBS(header(8) | payload | CRC-32C(header | payload), 4 bytes LE) | 0x00

with every multi-byte field little-endian. A POSE frame is exactly 66 bytes
(the longest frame). Version 2 added POSE.frame (TargetFrame: the frame t and q
are in), version 3 POSE.instance and STATUS.instance (which of several poses of
one object in one camera frame); this decoder speaks version 3 only and counts
any other version as ``bad_version`` (PROTOCOL.md section 6 says what version 1
and 2 receivers do).
Every message dataclass carries the header fields ``seq`` (u16) and
``timestamp_us`` (u32, the sender's microsecond clock modulo 2**32) last.
"""
from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass, field, fields
from typing import ClassVar, Sequence, Union

import numpy as np

from .cobs import CobsError, cobs_decode, cobs_encode
from .crc import crc32c

VERSION = 3  # header byte 0; v1 (no POSE.frame) and v2 (no instance) are refused as bad_version
HEADER_SIZE = 8
CRC_SIZE = 4
MAX_BODY = 63            # header + payload + CRC (POSE: 8 + 51 + 4)
MAX_ENCODED = MAX_BODY + 1   # COBS adds one byte below 254
MAX_FRAME = MAX_ENCODED + 2  # with both 0x00 delimiters: 66 bytes
MAX_SELECTED_OBJECTS = 24
MAX_INSTANCE = 254  # POSE/STATUS.instance 0..254; 255 is reserved, refused by senders and receivers
MIN_SENT_OBJ_ID = 1  # BOP object ids start at 1; the host never sends obj_id 0 (receivers accept any u16)
# Receivers reject | |q|^2 - 1 | above this; 0.002 rounded to binary32 (0x3B03126F), as the C side has it.
QUAT_NORM2_TOLERANCE = np.float32(2e-3)
FLOAT32_MAX = 3.4028234663852886e38

_HEADER = struct.Struct("<BBHI")


class MsgType(enum.IntEnum):
    """Message type byte (header offset 1)."""

    HEARTBEAT = 0x01  # host -> controller
    POSE = 0x02  # host -> controller
    STATUS = 0x03  # host -> controller
    PONG = 0x04  # host -> controller
    PING = 0x10  # controller -> host
    SET_RATE = 0x11  # controller -> host
    SELECT_OBJECTS = 0x12  # controller -> host


class Status(enum.IntEnum):
    """Per-object estimate status (POSE.status, STATUS.status)."""

    OK = 0
    NOT_FOUND = 1
    LOW_CONFIDENCE = 2
    ERROR = 3


class TargetFrame(enum.IntEnum):
    """POSE.frame: the coordinate frame of t and q (like MAVLink's MAV_FRAME).

    Values 2..255 are reserved; receivers refuse a POSE with a frame they do
    not know (bad_value), so a pose is never used in the wrong frame.
    """

    CAMERA = 0  # the camera's optical frame (OpenCV axes: x right, y down, z forward)
    BASE = 1  # the robot base frame (the host applied its camera-to-base transform)


class LinkState(enum.IntEnum):
    """Host state reported in HEARTBEAT.state."""

    STARTING = 0
    RUNNING = 1
    PAUSED = 2  # pose rate set to 0 by the controller
    DEGRADED = 3  # running with errors (see error_flags)
    ERROR = 4  # no poses can be produced
    STOPPING = 5  # last heartbeat before a clean close


class ErrorFlag(enum.IntFlag):
    """HEARTBEAT.error_flags bits; bits 8..15 are free for the application."""

    QUEUE_OVERFLOW = 1 << 0  # poses dropped since the previous heartbeat
    LINK_RESTORED = 1 << 1  # the port was reopened since the previous heartbeat
    RX_ERRORS = 1 << 2  # corrupt frames received since the previous heartbeat
    CAMERA = 1 << 3
    INFERENCE = 1 << 4
    CONFIG = 1 << 5


def _floats(values: Sequence[float], n: int, name: str) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    if len(out) != n:
        raise ValueError(f"{name} needs {n} values, got {len(out)}")
    return out


def confidence_to_wire(confidence: float) -> int:
    """Confidence in [0, 1] -> u16: floor(c * 65535 + 0.5)."""
    return int(math.floor(float(confidence) * 65535.0 + 0.5))


def confidence_from_wire(raw: int) -> float:
    """u16 -> confidence in [0, 1]: raw / 65535."""
    return raw / 65535.0


@dataclass(frozen=True)
class Heartbeat:
    """HEARTBEAT: host state at heartbeat_hz (default 1 Hz)."""

    state: LinkState = LinkState.RUNNING
    error_flags: int = 0
    rate_limit_hz: float = 0.0  # configured pose rate limit, 0 = unlimited
    pose_rate_hz: float = 0.0  # poses actually sent per second since the last heartbeat
    poses_dropped: int = 0  # cumulative queue drops
    seq: int = 0
    timestamp_us: int = 0

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT
    FORMAT: ClassVar[str] = "<BHffI"


@dataclass(frozen=True)
class Pose:
    """POSE: one object's 6-DoF pose in the target frame (camera or robot base).

    obj_id: object id (u16, as in the bundle manifest / BOP).
    status: Status; t and q are meaningful for OK and LOW_CONFIDENCE.
    confidence: [0, 1], sent as u16 (resolution 1/65535).
    frame_seq: camera frame sequence number (u32).
    capture_ts_us: capture time, microseconds (u64; host monotonic clock).
    latency_us: capture -> pose ready, microseconds (u32).
    t: translation (x, y, z) in metres, float32.
    q: rotation as a unit quaternion (w, x, y, z), float32.
    frame: TargetFrame of t and q (u8): CAMERA, or BASE once camera_to_base was applied.
    instance: which pose of obj_id in camera frame frame_seq this is (u8, 0..MAX_INSTANCE).
    x_target = R(q) x_model + t.
    """

    obj_id: int
    status: Status = Status.OK
    confidence: float = 1.0
    frame_seq: int = 0
    capture_ts_us: int = 0
    latency_us: int = 0
    t: tuple[float, float, float] = (0.0, 0.0, 0.0)
    q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    frame: TargetFrame = TargetFrame.CAMERA
    instance: int = 0
    seq: int = 0
    timestamp_us: int = 0

    TYPE: ClassVar[MsgType] = MsgType.POSE
    FORMAT: ClassVar[str] = "<HBHIQI3f4fBB"

    def __post_init__(self) -> None:
        object.__setattr__(self, "t", _floats(self.t, 3, "t"))
        object.__setattr__(self, "q", _floats(self.q, 4, "q"))


@dataclass(frozen=True)
class ObjectStatus:
    """STATUS: an object's status without a pose (e.g. NOT_FOUND); instance as in Pose."""

    obj_id: int
    status: Status = Status.NOT_FOUND
    confidence: float = 0.0
    frame_seq: int = 0
    capture_ts_us: int = 0
    instance: int = 0
    seq: int = 0
    timestamp_us: int = 0

    TYPE: ClassVar[MsgType] = MsgType.STATUS
    FORMAT: ClassVar[str] = "<HBHIQB"


@dataclass(frozen=True)
class Pong:
    """PONG: the host's answer to a PING (nonce and PING timestamp echoed)."""

    nonce: int
    ping_timestamp_us: int = 0
    seq: int = 0
    timestamp_us: int = 0

    TYPE: ClassVar[MsgType] = MsgType.PONG
    FORMAT: ClassVar[str] = "<II"


@dataclass(frozen=True)
class Ping:
    """PING (controller -> host): the host answers with PONG(nonce)."""

    nonce: int
    seq: int = 0
    timestamp_us: int = 0

    TYPE: ClassVar[MsgType] = MsgType.PING
    FORMAT: ClassVar[str] = "<I"


@dataclass(frozen=True)
class SetRate:
    """SET_RATE (controller -> host): pose rate limit in Hz; 0 pauses poses."""

    rate_hz: float
    seq: int = 0
    timestamp_us: int = 0

    TYPE: ClassVar[MsgType] = MsgType.SET_RATE
    FORMAT: ClassVar[str] = "<f"


@dataclass(frozen=True)
class SelectObjects:
    """SELECT_OBJECTS (controller -> host): send only these obj_ids; () = all."""

    obj_ids: tuple[int, ...] = field(default_factory=tuple)
    seq: int = 0
    timestamp_us: int = 0

    TYPE: ClassVar[MsgType] = MsgType.SELECT_OBJECTS

    def __post_init__(self) -> None:
        object.__setattr__(self, "obj_ids", tuple(int(i) for i in self.obj_ids))


Message = Union[Heartbeat, Pose, ObjectStatus, Pong, Ping, SetRate, SelectObjects]
MESSAGE_CLASSES: dict[MsgType, type] = {
    cls.TYPE: cls for cls in (Heartbeat, Pose, ObjectStatus, Pong, Ping, SetRate, SelectObjects)
}
PAYLOAD_SIZES: dict[MsgType, int] = {
    t: struct.calcsize(c.FORMAT) for t, c in MESSAGE_CLASSES.items() if t != MsgType.SELECT_OBJECTS
}


def frame_size(mtype: MsgType) -> int:
    """Wire bytes of a fixed-size message: 2 delimiters + 1 COBS byte + header + payload + CRC (POSE: 66)."""
    return 3 + HEADER_SIZE + PAYLOAD_SIZES[MsgType(mtype)] + CRC_SIZE


# ---------------------------------------------------------------- validation
def _check_int(name: str, value: int, lo: int, hi: int, what: str = "") -> None:
    if not isinstance(value, (int,)) or isinstance(value, bool):
        raise ValueError(f"{name} must be an int, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise ValueError(f"{name}={value} is outside {what}[{lo}, {hi}]")


def _check_uint(name: str, value: int, bits: int) -> None:
    _check_int(name, value, 0, (1 << bits) - 1, f"u{bits} ")


def _check_float32(name: str, value: float) -> None:
    if not math.isfinite(value) or abs(value) > FLOAT32_MAX:
        raise ValueError(f"{name}={value} is not a finite float32")


def quat_norm2_error(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """|q|^2 - 1 in binary32, step by step as rcvl_quat_norm_ok computes it (PROTOCOL.md section 4):

        d = (((w*w + x*x) + y*y) + z*z) - 1,   every * + - rounded to float32.

    q: (..., 4) as (w, x, y, z), rounded to float32 first -> d: (...) float32.
    numpy rounds each float32 ufunc result (no fused multiply-add, no wider
    intermediate), so this is bit for bit what a float32 controller gets.
    """
    with np.errstate(over="ignore", invalid="ignore"):  # huge or non-finite q: inf / NaN, then refused
        w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float32), -1, 0)
        n2 = w * w + x * x
        n2 = n2 + y * y
        n2 = n2 + z * z
        return n2 - np.float32(1.0)


def quat_norm_ok(q: Sequence[float] | np.ndarray) -> bool | np.ndarray:
    """The receivers' rule: -TOL <= quat_norm2_error(q) <= TOL, TOL = QUAT_NORM2_TOLERANCE (float32).

    q: (4,) -> bool, or (..., 4) -> bool array. Non-finite q is refused.
    """
    d = quat_norm2_error(q)
    ok = (d <= QUAT_NORM2_TOLERANCE) & (d >= -QUAT_NORM2_TOLERANCE)
    return bool(ok) if ok.ndim == 0 else ok


def validate(msg: Message, sender: bool = True) -> None:
    """Raise ValueError (with the field name) if ``msg`` cannot be sent as is.

    The receivers (Decoder, with sender=False, and rcvlink.h) apply the same
    rules, so a message that passes here is accepted at the other end. Senders
    are stricter in one rule: obj_id >= MIN_SENT_OBJ_ID (PROTOCOL.md section 4).
    """
    if type(msg) not in MESSAGE_CLASSES.values():
        raise TypeError(f"not a protocol message: {type(msg).__name__}")
    _check_uint("seq", msg.seq, 16)
    _check_uint("timestamp_us", msg.timestamp_us, 32)
    if isinstance(msg, (Pose, ObjectStatus)):
        if sender:
            _check_int("obj_id", msg.obj_id, MIN_SENT_OBJ_ID, 0xFFFF, "the u16 object ids ")
        else:
            _check_uint("obj_id", msg.obj_id, 16)
        if int(msg.status) not in Status._value2member_map_:
            raise ValueError(f"status={msg.status!r} is not a Status")
        if not (0.0 <= msg.confidence <= 1.0):  # also rejects NaN
            raise ValueError(f"confidence={msg.confidence} is outside [0, 1]")
        _check_uint("frame_seq", msg.frame_seq, 32)
        _check_uint("capture_ts_us", msg.capture_ts_us, 64)
        _check_int("instance", msg.instance, 0, MAX_INSTANCE, "the instance numbers ")
    if isinstance(msg, Pose):
        _check_uint("latency_us", msg.latency_us, 32)
        if isinstance(msg.frame, bool) or int(msg.frame) not in TargetFrame._value2member_map_:
            raise ValueError(f"frame={msg.frame!r} is not a TargetFrame (CAMERA=0, BASE=1)")
        for name, vec in (("t", msg.t), ("q", msg.q)):
            for i, v in enumerate(vec):
                _check_float32(f"{name}[{i}]", v)
        if not quat_norm_ok(msg.q):
            raise ValueError(f"q={msg.q} is not a unit quaternion (|q|^2 - 1 = {float(quat_norm2_error(msg.q)):.6g} "
                             f"in float32, tolerance {float(QUAT_NORM2_TOLERANCE):g})")
    elif isinstance(msg, Heartbeat):
        if int(msg.state) not in LinkState._value2member_map_:
            raise ValueError(f"state={msg.state!r} is not a LinkState")
        _check_uint("error_flags", int(msg.error_flags), 16)
        for name in ("rate_limit_hz", "pose_rate_hz"):
            v = getattr(msg, name)
            _check_float32(name, v)
            if v < 0:
                raise ValueError(f"{name}={v} is negative")
        _check_uint("poses_dropped", msg.poses_dropped, 32)
    elif isinstance(msg, Pong):
        _check_uint("nonce", msg.nonce, 32)
        _check_uint("ping_timestamp_us", msg.ping_timestamp_us, 32)
    elif isinstance(msg, Ping):
        _check_uint("nonce", msg.nonce, 32)
    elif isinstance(msg, SetRate):
        _check_float32("rate_hz", msg.rate_hz)
        if msg.rate_hz < 0:
            raise ValueError(f"rate_hz={msg.rate_hz} is negative")
    elif isinstance(msg, SelectObjects):
        if len(msg.obj_ids) > MAX_SELECTED_OBJECTS:
            raise ValueError(f"{len(msg.obj_ids)} obj_ids; at most {MAX_SELECTED_OBJECTS} fit in a frame")
        for i, oid in enumerate(msg.obj_ids):
            _check_uint(f"obj_ids[{i}]", oid, 16)


# ------------------------------------------------------------------ encoding
def _payload(msg: Message) -> bytes:
    if isinstance(msg, Pose):
        return struct.pack(Pose.FORMAT, msg.obj_id, int(msg.status), confidence_to_wire(msg.confidence),
                           msg.frame_seq, msg.capture_ts_us, msg.latency_us, *msg.t, *msg.q, int(msg.frame),
                           msg.instance)
    if isinstance(msg, ObjectStatus):
        return struct.pack(ObjectStatus.FORMAT, msg.obj_id, int(msg.status),
                           confidence_to_wire(msg.confidence), msg.frame_seq, msg.capture_ts_us, msg.instance)
    if isinstance(msg, Heartbeat):
        return struct.pack(Heartbeat.FORMAT, int(msg.state), int(msg.error_flags), msg.rate_limit_hz,
                           msg.pose_rate_hz, msg.poses_dropped)
    if isinstance(msg, Pong):
        return struct.pack(Pong.FORMAT, msg.nonce, msg.ping_timestamp_us)
    if isinstance(msg, Ping):
        return struct.pack(Ping.FORMAT, msg.nonce)
    if isinstance(msg, SetRate):
        return struct.pack(SetRate.FORMAT, msg.rate_hz)
    if isinstance(msg, SelectObjects):
        return struct.pack(f"<B{len(msg.obj_ids)}H", len(msg.obj_ids), *msg.obj_ids)
    raise TypeError(f"not a protocol message: {type(msg).__name__}")


def encode_body(msg: Message) -> bytes:
    """header | payload | CRC-32C, before COBS (validated first)."""
    validate(msg)
    body = _HEADER.pack(VERSION, int(msg.TYPE), msg.seq, msg.timestamp_us) + _payload(msg)
    return body + struct.pack("<I", crc32c(body))


def encode(msg: Message) -> bytes:
    """The complete wire frame: 0x00 | COBS(body) | 0x00. Raises ValueError on a bad field."""
    return b"\x00" + cobs_encode(encode_body(msg)) + b"\x00"


# ------------------------------------------------------------------ decoding
class DecodeError(ValueError):
    """Why one frame was refused; ``reason`` is the counter it goes to."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# Counter names, shared with the C decoder's final JSON line.
BAD_REASONS = ("bad_cobs", "bad_too_long", "bad_too_short", "bad_crc", "bad_version",
               "bad_type", "bad_length", "bad_value")


def decode_body(body: bytes) -> Message:
    """Check and parse one COBS-decoded body; raises DecodeError.

    Order: length, CRC (before anything else is trusted), version, type,
    payload length for the type, field values.
    """
    n = len(body)
    if n > MAX_BODY:
        raise DecodeError("bad_too_long", f"{n} bytes > {MAX_BODY}")
    if n < HEADER_SIZE + CRC_SIZE:
        raise DecodeError("bad_too_short", f"{n} bytes < {HEADER_SIZE + CRC_SIZE}")
    (crc_rx,) = struct.unpack_from("<I", body, n - CRC_SIZE)
    crc = crc32c(body[:n - CRC_SIZE])
    if crc != crc_rx:
        raise DecodeError("bad_crc", f"CRC 0x{crc_rx:08X} != computed 0x{crc:08X}")
    version, mtype, seq, ts = _HEADER.unpack_from(body, 0)
    if version != VERSION:
        raise DecodeError("bad_version", f"version {version}, this decoder speaks {VERSION} only")
    if mtype not in MsgType._value2member_map_:
        raise DecodeError("bad_type", f"unknown message type 0x{mtype:02X}")
    mtype = MsgType(mtype)
    payload = body[HEADER_SIZE:n - CRC_SIZE]
    if mtype == MsgType.SELECT_OBJECTS:
        if len(payload) < 1 or len(payload) != 1 + 2 * payload[0]:
            raise DecodeError("bad_length", f"SELECT_OBJECTS payload of {len(payload)} bytes")
        count = payload[0]
        if count > MAX_SELECTED_OBJECTS:
            raise DecodeError("bad_value", f"SELECT_OBJECTS count {count} > {MAX_SELECTED_OBJECTS}")
        return SelectObjects(struct.unpack_from(f"<{count}H", payload, 1), seq=seq, timestamp_us=ts)
    if len(payload) != PAYLOAD_SIZES[mtype]:
        raise DecodeError("bad_length", f"{mtype.name} payload of {len(payload)} bytes, expected {PAYLOAD_SIZES[mtype]}")
    cls = MESSAGE_CLASSES[mtype]
    values = struct.unpack(cls.FORMAT, payload)
    try:
        msg = _build(mtype, values, seq, ts)
        validate(msg, sender=False)
    except ValueError as exc:
        raise DecodeError("bad_value", str(exc)) from None
    return msg


def _build(mtype: MsgType, v: tuple, seq: int, ts: int) -> Message:
    if mtype == MsgType.POSE:
        return Pose(v[0], Status(v[1]), confidence_from_wire(v[2]), v[3], v[4], v[5], v[6:9], v[9:13],
                    TargetFrame(v[13]), v[14], seq=seq, timestamp_us=ts)
    if mtype == MsgType.STATUS:
        return ObjectStatus(v[0], Status(v[1]), confidence_from_wire(v[2]), v[3], v[4], v[5], seq=seq,
                            timestamp_us=ts)
    if mtype == MsgType.HEARTBEAT:
        return Heartbeat(LinkState(v[0]), v[1], v[2], v[3], v[4], seq=seq, timestamp_us=ts)
    cls = MESSAGE_CLASSES[mtype]
    return cls(*v, seq=seq, timestamp_us=ts)


def decode(frame: bytes) -> Message:
    """Decode exactly one frame (with or without its 0x00 delimiters); raises DecodeError."""
    block = frame.strip(b"\x00")
    if b"\x00" in block:
        raise DecodeError("bad_cobs", "more than one frame")
    if len(block) > MAX_ENCODED:
        raise DecodeError("bad_too_long", f"{len(block)} encoded bytes > {MAX_ENCODED}")
    try:
        body = cobs_decode(block)
    except CobsError as exc:
        raise DecodeError("bad_cobs", str(exc)) from None
    return decode_body(body)


class Decoder:
    """Streaming decoder: feed arbitrary chunks, get every intact message.

    Never raises on input. Each non-empty run of bytes between 0x00
    delimiters is one frame: it yields a message (``frames_ok``) or is counted
    in ``frames_bad`` and in one of BAD_REASONS. A run longer than
    MAX_ENCODED is dropped as soon as it gets too long (bounded memory).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._overflow = False
        self.counters: dict[str, int] = {"bytes": 0, "frames_ok": 0, "frames_bad": 0}
        self.counters.update({r: 0 for r in BAD_REASONS})
        self.last_error: str | None = None

    def _bad(self, reason: str, detail: str) -> None:
        self.counters["frames_bad"] += 1
        self.counters[reason] += 1
        self.last_error = f"{reason}: {detail}"

    def _end_frame(self, out: list) -> None:
        if self._overflow:
            self._bad("bad_too_long", f"more than {MAX_ENCODED} bytes before a delimiter")
        elif self._buf:
            try:
                body = cobs_decode(bytes(self._buf))
                out.append(decode_body(body))
                self.counters["frames_ok"] += 1
            except CobsError as exc:
                self._bad("bad_cobs", str(exc))
            except DecodeError as exc:
                self._bad(exc.reason, exc.detail)
        self._buf.clear()
        self._overflow = False

    def feed(self, data: bytes) -> list:
        """Consume ``data``; return the messages completed by it, in order."""
        out: list = []
        data = bytes(data)
        self.counters["bytes"] += len(data)
        start = 0
        n = len(data)
        while start < n:
            z = data.find(0, start)
            end = n if z < 0 else z
            if not self._overflow:
                self._buf += data[start:end]
                if len(self._buf) > MAX_ENCODED:
                    self._overflow = True
                    self._buf.clear()
            if z < 0:
                break
            self._end_frame(out)
            start = z + 1
        return out

    @property
    def frames_ok(self) -> int:
        return self.counters["frames_ok"]

    @property
    def frames_bad(self) -> int:
        return self.counters["frames_bad"]


def message_fields(msg: Message) -> dict:
    """The message as a dict with PROTOCOL.md's field names (type, seq, ...), JSON-ready."""
    d = {"type": msg.TYPE.name}
    for f in fields(msg):
        v = getattr(msg, f.name)
        d[f.name] = list(v) if isinstance(v, tuple) else (int(v) if isinstance(v, enum.IntEnum) else v)
    return d
