"""PoseStreamer: poses from the vision loop to the controller over pyserial.

One I/O thread owns the port. ``submit`` only appends to a bounded deque
under a lock (the vision loop never waits for the port); when the deque is
full the oldest message is dropped and counted. The thread sends heartbeats,
answers PING, applies SET_RATE / SELECT_OBJECTS, rate-limits POSE/STATUS
with a token bucket, and when the port fails (USB unplug) closes it and
reopens it with exponential backoff, queued poses kept (oldest dropped).

PONGs go ahead of poses but have their own token bucket: a PONG (23 bytes)
is longer than a PING (19), so answering a PING flood would fill the line.
At most PONG_LINE_SHARE of the line's bytes go to PONGs,

    pong_rate_hz = PONG_LINE_SHARE * (baudrate / 10) / 23    (50 Hz at 115200 8N1),

with bursts of PONG_BURST; the other PINGs are counted (``pings_unanswered``).

Every POSE carries its frame (protocol v2, POSE.frame): BASE when the
streamer has camera_to_base (it moves the camera-frame poses it is given),
else the pose's own frame (CAMERA from pose_from_rt). POSE and STATUS carry
the instance they were given (protocol v3), camera_to_base or not.

Capture-to-serial latency: for every POSE/STATUS written, the host monotonic
time just after the port took its bytes minus its ``capture_ts_us``, kept in
1 ms bins (LatencyHistogram, constant memory); stats() gives ``latency_ms``
{"p50", "p95", "p99"} (None before the first one), ``latency_n`` and
``latency_max_ms``.

    s = PoseStreamer("/dev/ttyACM0", baudrate=115200, rate_hz=30, heartbeat_hz=1.0,
                     queue_size=64, camera_to_base=None)
    s.start(); s.submit(pose); s.stats(); s.close()
"""
from __future__ import annotations

import collections
import dataclasses
import math
import threading
import time
from typing import Callable, Sequence

import numpy as np
import serial

from . import protocol as P
from .transform import CameraToBase

MAX_RATE_HZ = 10000.0
PONG_LINE_SHARE = 0.1  # of the line's bytes/s, at most, for PONGs
PONG_BURST = 4.0  # PONGs answered back to back before the bucket limits them
RX_CHUNK = 1024  # bytes read per loop turn, so a flood of input cannot starve the writes

# stats() keys, stable for the application (edge/app.py).
STATS_COUNTERS = (
    "submitted",         # submit() calls accepted (validated)
    "sent",              # POSE/STATUS frames written to the port (older name of poses_written)
    "poses_written",     # POSE/STATUS frames written to the port (not just queued)
    "dropped",           # queued POSE/STATUS dropped because the queue was full (oldest first)
    "filtered",          # POSE/STATUS discarded: object not selected by the controller
    "unsent_at_close",   # POSE/STATUS still queued when the streamer stopped (never written)
    "heartbeats",        # HEARTBEAT frames written
    "pongs",             # PONG frames written
    "pings",             # PING frames received
    "pings_unanswered",  # PINGs not answered: PONG budget spent (see pong_rate_hz) or closed first
    "commands",          # controller -> host messages applied (PING, SET_RATE, SELECT_OBJECTS)
    "write_errors",      # writes that timed out (port then reopened)
    "disconnects",       # times the port failed and was closed
    "reconnects",        # reopenings after a disconnect
    "open_failures",     # failed open attempts
    "bytes_written",     # bytes written to the port, all frame types
    "frames_written",    # frames written to the port, all frame types
    "latency_unknown",   # POSE/STATUS written with capture_ts_us 0 (unset) or later than the write
                         # (not on the monotonic_us clock): left out of latency_ms
)
LATENCY_MAX_MS = 5000  # 1 ms bins for 0 .. 5 s; the last bin holds everything slower


class LatencyHistogram:
    """Latencies in 1 ms bins [k, k+1) ms for k < max_ms, and one bin for >= max_ms:
    percentiles to 1 ms in constant memory (max_ms + 1 counters), however long a run lasts.

    percentile(q) is the upper edge of the bin holding the q-th percentile (nearest
    rank), so the true value is at most 1 ms below it; in the last bin it is the
    largest latency seen (also an upper bound). Not thread-safe (the streamer locks).
    """

    def __init__(self, max_ms: int = LATENCY_MAX_MS):
        if max_ms < 1:
            raise ValueError(f"max_ms must be >= 1, got {max_ms}")
        self.bins = np.zeros(max_ms + 1, np.int64)
        self.n = 0
        self.max_us = 0

    def add_us(self, latency_us: int) -> None:
        """Count one latency (µs, >= 0)."""
        self.bins[min(int(latency_us) // 1000, len(self.bins) - 1)] += 1
        self.n += 1
        self.max_us = max(self.max_us, int(latency_us))

    def percentile(self, q: float) -> float | None:
        """q in (0, 100]: ms (see the class docstring); None when empty."""
        if not self.n:
            return None
        rank = max(1, math.ceil(q / 100.0 * self.n))  # nearest rank, 1-based
        k = int(np.searchsorted(np.cumsum(self.bins), rank))
        if k >= len(self.bins) - 1:
            return self.max_us / 1000.0
        return float(k + 1)

    def as_dict(self) -> dict | None:
        """{"p50", "p95", "p99"} in ms, or None when nothing was counted."""
        return {f"p{q}": self.percentile(q) for q in (50, 95, 99)} if self.n else None


def pong_rate_hz(baudrate: int) -> float:
    """PONGs per second that use PONG_LINE_SHARE of a baudrate 8N1 line (10 bits per byte)."""
    return PONG_LINE_SHARE * baudrate / 10.0 / P.frame_size(P.MsgType.PONG)


def monotonic_us() -> int:
    """Host monotonic clock in microseconds (the clock for capture_ts_us)."""
    return time.monotonic_ns() // 1000


def _open_serial(port: str, baudrate: int, write_timeout: float) -> serial.SerialBase:
    return serial.serial_for_url(port, baudrate=baudrate, timeout=0, write_timeout=write_timeout)


class PoseStreamer:
    """Send Pose / ObjectStatus messages to the controller without blocking the caller.

    Args:
        port: serial device path or pyserial URL (e.g. /dev/ttyACM0, a pty path).
        baudrate: line rate; a POSE frame is 66 bytes, 174 frames/s at 115200 8N1.
        rate_hz: max POSE+STATUS messages per second (None or 0: unlimited).
            The controller may change it with SET_RATE (0 there pauses).
        heartbeat_hz: HEARTBEAT rate (0 disables heartbeats).
        queue_size: bounded queue length; when full the oldest message is dropped.
        camera_to_base: None (poses stay in the camera frame), a 4x4 array,
            a CameraToBase, or a path to a .json/.npy 4x4; validated here.
        reconnect_min_s / reconnect_max_s: backoff between reopen attempts.
        write_timeout_s: a write blocked longer than this counts as an error
            (the port is then reopened).
        open_port: factory (port, baudrate, write_timeout) -> pyserial object.
    """

    def __init__(self, port: str, baudrate: int = 115200, rate_hz: float | None = None,
                 heartbeat_hz: float = 1.0, queue_size: int = 64,
                 camera_to_base: CameraToBase | np.ndarray | Sequence | str | None = None,
                 reconnect_min_s: float = 0.05, reconnect_max_s: float = 2.0,
                 write_timeout_s: float = 0.5,
                 open_port: Callable[[str, int, float], serial.SerialBase] = _open_serial):
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        if rate_hz is not None and not (0 <= rate_hz <= MAX_RATE_HZ):
            raise ValueError(f"rate_hz must be in [0, {MAX_RATE_HZ}] or None, got {rate_hz}")
        if not (0 <= heartbeat_hz <= 1000):
            raise ValueError(f"heartbeat_hz must be in [0, 1000], got {heartbeat_hz}")
        if not 0 < reconnect_min_s <= reconnect_max_s:
            raise ValueError("need 0 < reconnect_min_s <= reconnect_max_s")
        self.port = port
        self.baudrate = int(baudrate)
        self.heartbeat_hz = float(heartbeat_hz)
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        self.write_timeout_s = write_timeout_s
        self._open_port = open_port
        if camera_to_base is None or isinstance(camera_to_base, CameraToBase):
            self.camera_to_base = camera_to_base
        elif isinstance(camera_to_base, str) or hasattr(camera_to_base, "__fspath__"):
            self.camera_to_base = CameraToBase.load(camera_to_base)
        else:
            self.camera_to_base = CameraToBase(camera_to_base)

        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._queue: collections.deque = collections.deque(maxlen=queue_size)
        self._urgent: collections.deque = collections.deque(maxlen=16)  # PONGs
        self._pong_rate_hz = pong_rate_hz(self.baudrate)
        self._pong_tokens = PONG_BURST
        self._pong_fill = time.monotonic()
        self._rate_hz = float(rate_hz) if rate_hz else 0.0  # 0 = unlimited
        self._paused = False
        self._selected: frozenset[int] = frozenset()  # empty = all objects
        self._state = P.LinkState.STARTING
        self._app_flags = 0
        self._stop = threading.Event()
        self._flush_on_close = True
        self._flush_timeout = 2.0
        self._thread: threading.Thread | None = None
        self._decoder = P.Decoder()
        self._seq = 0
        self._stats = collections.Counter()
        self._connected = False
        self._ever_connected = False
        self._last_error: str | None = None
        # flags accumulated between heartbeats
        self._drops_since_hb = 0
        self._restored_since_hb = False
        self._rx_bad_seen = 0
        self._sent_since_hb = 0
        self._last_hb_time = time.monotonic()
        self._latency = LatencyHistogram()

    # ------------------------------------------------------------ producer side
    def start(self) -> "PoseStreamer":
        """Start the I/O thread (opens the port there; never raises on a missing port)."""
        if self._thread is not None:
            raise RuntimeError("PoseStreamer already started")
        self._thread = threading.Thread(target=self._run, name=f"PoseStreamer({self.port})", daemon=True)
        self._thread.start()
        return self

    def submit(self, msg: P.Pose | P.ObjectStatus) -> bool:
        """Queue a Pose or ObjectStatus.

        With camera_to_base, a Pose must be in the camera frame (frame CAMERA);
        it goes out in the base frame, frame BASE (NOT_FOUND/ERROR poses keep
        t = 0, q = 1 and are marked BASE too). Without it, a Pose goes out in the
        frame it says (CAMERA by default).
        Never blocks. Returns False when the object is not selected by the
        controller (discarded). Raises ValueError for a message that cannot be
        encoded (bad field) or a BASE pose given to a streamer with camera_to_base,
        TypeError for another type, RuntimeError after close().
        """
        if not isinstance(msg, (P.Pose, P.ObjectStatus)):
            raise TypeError(f"submit takes Pose or ObjectStatus, got {type(msg).__name__}")
        if self._stop.is_set():
            raise RuntimeError("PoseStreamer is closed")
        if isinstance(msg, P.Pose) and self.camera_to_base is not None:
            if isinstance(msg.frame, bool) or msg.frame != P.TargetFrame.CAMERA:
                raise ValueError(f"frame={msg.frame!r}: this streamer applies camera_to_base, so it takes "
                                 f"camera-frame poses (frame CAMERA) only")
            if msg.status in (P.Status.OK, P.Status.LOW_CONFIDENCE):
                msg = self.camera_to_base.apply(msg)
            else:  # no pose: t, q stay 0, 1; the frame still says what the link's poses are in
                msg = dataclasses.replace(msg, frame=P.TargetFrame.BASE)
        P.validate(msg)
        with self._lock:
            self._stats["submitted"] += 1
            if self._selected and msg.obj_id not in self._selected:
                self._stats["filtered"] += 1
                return False
            if len(self._queue) == self._queue.maxlen:
                self._stats["dropped"] += 1
                self._drops_since_hb += 1
            self._queue.append(msg)
            self._wake.notify()
        return True

    def set_state(self, state: P.LinkState, error_flags: int = 0) -> None:
        """Application health for the heartbeat (e.g. DEGRADED with ErrorFlag.CAMERA)."""
        with self._lock:
            self._state = P.LinkState(state)
            self._app_flags = int(error_flags) & 0xFFFF

    def stats(self) -> dict:
        """Counters (STATS_COUNTERS, each documented there) and state:

        ever_connected: the port was opened at least once (False: nothing ever reached it),
        connected: the port is open now, last_error: the last open/write error, naming
        the port (None if none), queue_len, rate_hz, paused, selected, pong_rate_hz,
        rx: the decoder counters of what the controller sent,
        latency_ms: capture -> written to the port over the POSE/STATUS written,
        {"p50", "p95", "p99"} in ms (LatencyHistogram: upper bin edges, 1 ms bins),
        None before the first; latency_n: how many it covers; latency_max_ms: the
        largest (None before the first).
        """
        with self._lock:
            lat = self._latency
            d = {k: self._stats.get(k, 0) for k in STATS_COUNTERS}
            d.update(latency_ms=lat.as_dict(), latency_n=lat.n,
                     latency_max_ms=lat.max_us / 1000.0 if lat.n else None)
            d.update(ever_connected=self._ever_connected, connected=self._connected, last_error=self._last_error,
                     queue_len=len(self._queue), rate_hz=self._rate_hz, paused=self._paused,
                     selected=sorted(self._selected), pong_rate_hz=self._pong_rate_hz,
                     rx=dict(self._decoder.counters))
        return d

    def close(self, flush: bool = True, timeout: float = 2.0) -> None:
        """Stop: with flush, send what is queued (up to timeout) and a STOPPING heartbeat; close the port."""
        self._flush_on_close = flush
        self._flush_timeout = timeout
        self._stop.set()
        with self._lock:
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join(timeout + self.write_timeout_s + 1.0)
        else:
            self._finish()  # never started: what was queued never goes out

    def __enter__(self) -> "PoseStreamer":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    # --------------------------------------------------------------- I/O thread
    def _next_seq(self) -> int:
        s = self._seq
        self._seq = (self._seq + 1) & 0xFFFF
        return s

    def _frame(self, msg: P.Message) -> bytes:
        msg = dataclasses.replace(msg, seq=self._next_seq(), timestamp_us=monotonic_us() & 0xFFFFFFFF)
        return P.encode(msg)

    def _send(self, ser: serial.SerialBase, msg: P.Message) -> None:
        """Encode and write one message; count it (by type) only once the port took it."""
        frame = self._frame(msg)
        n = ser.write(frame)
        written_us = monotonic_us()  # the port took the bytes
        with self._lock:
            self._stats["bytes_written"] += n or len(frame)
            self._stats["frames_written"] += 1
            if isinstance(msg, (P.Pose, P.ObjectStatus)):
                self._stats["sent"] += 1
                self._stats["poses_written"] += 1
                self._sent_since_hb += 1
                if 0 < msg.capture_ts_us <= written_us:
                    self._latency.add_us(written_us - msg.capture_ts_us)
                else:
                    self._stats["latency_unknown"] += 1
            elif isinstance(msg, P.Pong):
                self._stats["pongs"] += 1
            elif isinstance(msg, P.Heartbeat):
                self._stats["heartbeats"] += 1

    def _answer_ping(self, ping: P.Ping, now: float) -> None:
        """Queue PONG(nonce) if the PONG bucket has a token, else count the PING unanswered (lock held)."""
        self._stats["pings"] += 1
        self._pong_tokens = min(PONG_BURST, self._pong_tokens + (now - self._pong_fill) * self._pong_rate_hz)
        self._pong_fill = now
        if self._pong_tokens < 1.0:
            self._stats["pings_unanswered"] += 1
            return
        self._pong_tokens -= 1.0
        if len(self._urgent) == self._urgent.maxlen:  # the port is stuck: the oldest PONG goes
            self._stats["pings_unanswered"] += 1
        self._urgent.append(P.Pong(nonce=ping.nonce, ping_timestamp_us=ping.timestamp_us))

    def _heartbeat(self, now: float, stopping: bool = False) -> P.Heartbeat:
        with self._lock:
            dt = max(now - self._last_hb_time, 1e-6)
            flags = self._app_flags
            if self._drops_since_hb:
                flags |= P.ErrorFlag.QUEUE_OVERFLOW
            if self._restored_since_hb:
                flags |= P.ErrorFlag.LINK_RESTORED
            if self._decoder.frames_bad > self._rx_bad_seen:
                flags |= P.ErrorFlag.RX_ERRORS
            if stopping:
                state = P.LinkState.STOPPING
            elif self._paused:
                state = P.LinkState.PAUSED
            elif self._state == P.LinkState.STARTING:
                state = P.LinkState.RUNNING
            else:
                state = self._state
            hb = P.Heartbeat(state=state, error_flags=int(flags), rate_limit_hz=self._rate_hz,
                             pose_rate_hz=self._sent_since_hb / dt, poses_dropped=self._stats["dropped"] & 0xFFFFFFFF)
            self._drops_since_hb = 0
            self._restored_since_hb = False
            self._rx_bad_seen = self._decoder.frames_bad
            self._sent_since_hb = 0
            self._last_hb_time = now
        return hb

    def _handle(self, msg: P.Message, now: float) -> None:
        with self._lock:
            if isinstance(msg, P.Ping):
                self._answer_ping(msg, now)
                self._stats["commands"] += 1
            elif isinstance(msg, P.SetRate):
                if msg.rate_hz == 0:
                    self._paused = True
                else:
                    self._paused = False
                    self._rate_hz = min(float(msg.rate_hz), MAX_RATE_HZ)
                self._stats["commands"] += 1
            elif isinstance(msg, P.SelectObjects):
                self._selected = frozenset(msg.obj_ids)
                # queued messages of deselected objects go now
                if self._selected:
                    keep = [m for m in self._queue if m.obj_id in self._selected]
                    self._stats["filtered"] += len(self._queue) - len(keep)
                    self._queue.clear()
                    self._queue.extend(keep)
                self._stats["commands"] += 1
            # host -> controller messages arriving here are ignored

    def _connect(self) -> serial.SerialBase | None:
        try:
            ser = self._open_port(self.port, self.baudrate, self.write_timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            with self._lock:
                self._stats["open_failures"] += 1
                self._last_error = f"open {self.port}: {exc}"
            return None
        with self._lock:
            if self._stats["disconnects"]:
                self._stats["reconnects"] += 1
                self._restored_since_hb = True
            self._connected = True
            self._ever_connected = True
        return ser

    def _disconnect(self, ser: serial.SerialBase, exc: BaseException) -> None:
        try:
            ser.close()
        except Exception:  # noqa: BLE001 - the port is already gone
            pass
        with self._lock:
            self._connected = False
            self._stats["disconnects"] += 1
            self._stats["write_errors"] += isinstance(exc, serial.SerialTimeoutException)
            self._last_error = f"{self.port}: {type(exc).__name__}: {exc}"

    def _run(self) -> None:
        ser = None
        backoff = self.reconnect_min_s
        hb_period = 1.0 / self.heartbeat_hz if self.heartbeat_hz > 0 else math.inf
        next_hb = time.monotonic()
        tokens, last_fill = 1.0, time.monotonic()
        while True:
            stopping = self._stop.is_set()
            if ser is None:
                if stopping:
                    break
                ser = self._connect()
                if ser is None:
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, self.reconnect_max_s)
                    continue
                next_hb = time.monotonic()  # announce ourselves at once
            try:
                waiting = ser.in_waiting
                if waiting:
                    now = time.monotonic()
                    for m in self._decoder.feed(ser.read(min(waiting, RX_CHUNK))):
                        self._handle(m, now)
                now = time.monotonic()
                if stopping:
                    self._drain(ser)
                    break
                if now >= next_hb:
                    self._send(ser, self._heartbeat(now))
                    next_hb = max(next_hb + hb_period, now)
                    backoff = self.reconnect_min_s  # the port works again
                msg = None
                with self._lock:
                    if self._urgent:
                        msg = self._urgent.popleft()
                    elif self._queue and not self._paused:
                        if self._rate_hz > 0:
                            tokens = min(1.0, tokens + (now - last_fill) * self._rate_hz)
                            last_fill = now
                        if self._rate_hz <= 0 or tokens >= 1.0:
                            msg = self._queue.popleft()
                            tokens -= 1.0 if self._rate_hz > 0 else 0.0
                    if msg is None:
                        wait = min(next_hb - now, 0.01)
                        if self._queue and self._rate_hz > 0 and not self._paused:
                            wait = min(wait, (1.0 - tokens) / self._rate_hz)
                        self._wake.wait(max(wait, 0.0005))
                        continue
                self._send(ser, msg)
                backoff = self.reconnect_min_s
            except (serial.SerialException, OSError) as exc:
                self._disconnect(ser, exc)
                ser = None
                # a port that opens but fails at once must not spin
                self._stop.wait(backoff)
                backoff = min(backoff * 2, self.reconnect_max_s)
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001
                pass
        self._finish()

    def _finish(self) -> None:
        """Stopped: what is still queued was never written; count it and let it go."""
        with self._lock:
            self._connected = False
            self._stats["unsent_at_close"] += len(self._queue)
            self._stats["pings_unanswered"] += len(self._urgent)
            self._queue.clear()
            self._urgent.clear()

    def _drain(self, ser: serial.SerialBase) -> None:
        """On close: send the queue (if flushing and not paused) and a STOPPING heartbeat."""
        deadline = time.monotonic() + self._flush_timeout
        while self._flush_on_close and time.monotonic() < deadline:
            with self._lock:
                if not self._queue or self._paused:
                    break
                msg = self._queue.popleft()
            self._send(ser, msg)
        if self.heartbeat_hz > 0:
            self._send(ser, self._heartbeat(time.monotonic(), stopping=True))
        ser.flush()
