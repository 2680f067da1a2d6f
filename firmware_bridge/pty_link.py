"""A simulated serial cable: host port <-> pty relay <-> C pose_decoder (the controller).

Only the slave end of a pty has a path, so the cable is two pty pairs whose
masters are relayed by a thread, like `socat PTY,link=... PTY,link=...`:

    PoseStreamer --open(link.port)--> slave A | master A <-relay-> master B | slave B <-- pose_decoder

``link.port`` is a symlink to slave A (stable across unplug()/replug(),
like /dev/serial/by-id), ``link.controller_path`` is slave B. The decoder's
JSON lines are collected in ``link.messages``; its final counters line in
``link.counters``.

    with PtyLink() as link:
        s = PoseStreamer(link.port, rate_hz=50).start()
        s.submit(pose); link.wait_for(lambda m: m["type"] == "POSE", 1)
        s.close()
    print(link.counters)

Demo: python -m firmware_bridge.pty_link --poses 100 --rate 50
"""
from __future__ import annotations

import fcntl
import json
import os
import select
import signal
import subprocess
import tempfile
import termios
import threading
import time
import tty
from pathlib import Path
from typing import Callable, Iterable

DECODER_PATH = Path(__file__).resolve().parent / "c" / "pose_decoder"


def build_decoder() -> Path:
    """Build c/pose_decoder with make if missing; returns its path (raises RuntimeError)."""
    if not DECODER_PATH.exists():
        res = subprocess.run(["make", "-s", "-C", str(DECODER_PATH.parent), "pose_decoder"],
                             capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"make -C {DECODER_PATH.parent} failed:\n{res.stdout}{res.stderr}")
    return DECODER_PATH


def open_raw_pty() -> tuple[int, int, str]:
    """os.openpty() with the slave in raw mode; returns (master_fd, slave_fd, slave_path)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


class PtyLink:
    """Two relayed pty pairs with the C decoder on the controller end.

    Args:
        decoder: run pose_decoder on the controller end (False: a bare cable;
            read the controller end yourself from ``controller_path``).
        decoder_args: extra pose_decoder arguments (e.g. ["--idle-exit", "5"]).
        directory: where the ``port`` symlink lives (default: a temp dir).
    """

    def __init__(self, decoder: bool = True, decoder_args: Iterable[str] = (), directory: str | None = None,
                 decoder_path: str | Path | None = None):
        self._tmp = tempfile.TemporaryDirectory(prefix="ptylink-") if directory is None else None
        self.port = str(Path(directory or self._tmp.name) / "ttyHOST")
        self._lock = threading.Lock()
        self._host: tuple[int, int, str] | None = None
        self._ctrl_master, self._ctrl_slave, self.controller_path = open_raw_pty()
        self._plug()
        self.messages: list[dict] = []
        self.counters: dict | None = None
        self.decoder_stderr = ""
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self.bytes_to_controller = 0
        self._relay_busy = False
        self._relay = threading.Thread(target=self._relay_loop, name="PtyLink relay", daemon=True)
        self._relay.start()
        self._proc: subprocess.Popen | None = None
        if decoder:
            path = Path(decoder_path) if decoder_path else build_decoder()
            self._proc = subprocess.Popen([str(path), *decoder_args, self.controller_path],
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            self._reader = threading.Thread(target=self._read_decoder, name="PtyLink decoder", daemon=True)
            self._reader.start()

    # ------------------------------------------------------------- the cable
    def _plug(self) -> None:
        host = open_raw_pty()
        tmp_link = self.port + ".new"
        if os.path.lexists(tmp_link):
            os.unlink(tmp_link)
        os.symlink(host[2], tmp_link)
        os.replace(tmp_link, self.port)
        with self._lock:
            self._host = host

    def unplug(self) -> None:
        """The USB cable comes out: the host pty closes and ``port`` vanishes."""
        with self._lock:
            host, self._host = self._host, None
        if os.path.lexists(self.port):
            os.unlink(self.port)
        if host is not None:
            os.close(host[0])
            os.close(host[1])

    def replug(self) -> None:
        """The cable goes back in: a fresh host pty appears at ``port``."""
        if self._host is None:
            self._plug()

    def send_to_host(self, data: bytes, timeout: float = 5.0) -> None:
        """Bytes from the controller to the host (as if the controller wrote them), every one.

        The pty holds a few KiB: larger writes wait (select) for the host to
        read. Raises TimeoutError if the host has not taken them all within
        ``timeout`` seconds, OSError if the cable is (or gets) unplugged.
        """
        n = self._write_host(data, timeout)
        if n < len(data):
            raise TimeoutError(f"PtyLink.send_to_host: {n} of {len(data)} bytes written in {timeout:g} s "
                               f"(the host end {self.port} is not reading)")

    def _write_host(self, data: bytes, timeout: float) -> int:
        """Write into the host pty until done or ``timeout``; returns the bytes written.

        Each os.write runs under the lock (unplug() cannot close the fd under
        it); the waits do not, so the relay keeps moving host -> controller bytes.
        """
        view = memoryview(bytes(data))
        deadline = time.monotonic() + timeout
        done = 0
        while done < len(view):
            with self._lock:
                if self._host is None:
                    raise OSError(f"PtyLink is unplugged ({done} of {len(view)} bytes written)")
                fd = self._host[0]
                try:
                    done += os.write(fd, view[done:])
                    continue
                except (BlockingIOError, InterruptedError):
                    pass
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                select.select([], [fd], [], min(left, 0.05))
            except (OSError, ValueError):
                pass  # closed by unplug() meanwhile: the loop reports it
        return done

    def _relay_loop(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                host_master = self._host[0] if self._host else None
            fds = [self._ctrl_master] + ([host_master] if host_master is not None else [])
            try:
                ready, _, _ = select.select(fds, [], [], 0.02)
            except (OSError, ValueError):
                continue  # a fd closed under us by unplug()
            self._relay_busy = bool(ready)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    data = b""  # EIO: no slave open right now
                if not data:
                    continue
                if fd == host_master:
                    self._write_all(self._ctrl_master, data)
                    self.bytes_to_controller += len(data)
                else:
                    try:  # what the host does not take within 0.5 s is lost, as in a UART overrun
                        self._write_host(data, 0.5)
                    except OSError:
                        pass
            self._relay_busy = False

    def _write_all(self, fd: int, data: bytes) -> None:
        view = memoryview(data)
        while view and not self._stop.is_set():
            try:
                n = os.write(fd, view)
                view = view[n:]
            except BlockingIOError:
                select.select([], [fd], [], 0.05)

    # ----------------------------------------------------------- the decoder
    def _read_decoder(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        for line in self._proc.stdout:
            try:
                d = json.loads(line)
            except ValueError:
                d = {"type": "UNPARSABLE", "line": line}
            with self._cond:
                if d.get("type") == "COUNTERS":
                    self.counters = d
                else:
                    self.messages.append(d)
                self._cond.notify_all()

    def wait_for(self, predicate: Callable[[dict], bool] | None = None, count: int = 1,
                 timeout: float = 5.0) -> list[dict]:
        """Wait until ``count`` decoded messages match ``predicate``; returns them (maybe fewer on timeout)."""
        pred = predicate or (lambda m: True)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                hits = [m for m in self.messages if pred(m)]
                left = deadline - time.monotonic()
                if len(hits) >= count or left <= 0 or self.counters is not None:
                    return hits
                self._cond.wait(left)

    def _pending(self) -> bool:
        with self._lock:
            host_master = self._host[0] if self._host else None
            if host_master is not None and select.select([host_master], [], [], 0)[0]:
                return True
        if self._relay_busy:
            return True
        waiting = fcntl.ioctl(self._ctrl_slave, termios.FIONREAD, b"\0\0\0\0")
        return int.from_bytes(waiting, "little") > 0

    def drain(self, timeout: float = 5.0) -> bool:
        """Wait until every byte written to ``port`` has been read by the controller end."""
        deadline = time.monotonic() + timeout
        quiet = 0
        while time.monotonic() < deadline:
            quiet = 0 if self._pending() else quiet + 1
            if quiet >= 3:
                return True
            time.sleep(0.01)
        return False

    def close(self, timeout: float = 5.0) -> dict | None:
        """Drain, hang up the controller pty (the decoder reads EIO = end of input),
        collect its counters line; returns the counters. Idempotent."""
        if self._ctrl_slave < 0:
            return self.counters
        deadline = time.monotonic() + timeout
        self.drain(timeout)
        if self._proc is not None and self._proc.poll() is None:
            os.close(self._ctrl_master)  # decoder's read() gets EIO -> counters line
            self._ctrl_master = -1
            try:
                self._proc.wait(max(deadline - time.monotonic(), 0.5))
            except subprocess.TimeoutExpired:
                self._proc.send_signal(signal.SIGTERM)
                try:
                    self._proc.wait(2.0)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait()
            self._reader.join(2.0)
            if self._proc.stderr is not None:
                self.decoder_stderr = self._proc.stderr.read()
                self._proc.stderr.close()
            if self._proc.stdout is not None:
                self._proc.stdout.close()
        self._stop.set()
        self._relay.join(2.0)
        self.unplug()
        for fd in (self._ctrl_master, self._ctrl_slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._ctrl_master = self._ctrl_slave = -1
        if self._tmp is not None:
            self._tmp.cleanup()
        return self.counters

    @property
    def decoder_returncode(self) -> int | None:
        return None if self._proc is None else self._proc.returncode

    def __enter__(self) -> "PtyLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _demo() -> None:
    import argparse
    import math

    import numpy as np

    from .protocol import Status
    from .streamer import PoseStreamer, monotonic_us
    from .transform import pose_from_rt

    ap = argparse.ArgumentParser(description="stream synthetic poses through a pty into the C decoder")
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--rate", type=float, default=50.0, help="pose rate limit, Hz")
    ap.add_argument("--quiet", action="store_true", help="print only the counters")
    args = ap.parse_args()
    with PtyLink() as link:
        s = PoseStreamer(link.port, rate_hz=args.rate, heartbeat_hz=1.0, queue_size=64).start()
        for i in range(args.poses):
            a = 2 * math.pi * i / max(args.poses, 1)
            R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
            now = monotonic_us()
            s.submit(pose_from_rt(1, R, (0.05 * math.cos(a), 0.05 * math.sin(a), 0.6), Status.OK, 0.95, i, now, 0))
            time.sleep(1.0 / args.rate)
        link.wait_for(lambda m: m["type"] == "POSE", args.poses, timeout=5.0)
        s.close()
        stats = s.stats()
        counters = link.close()
    if not args.quiet:
        for m in link.messages:
            print(json.dumps(m))
    print(json.dumps(counters))
    print(json.dumps({k: stats[k] for k in ("submitted", "sent", "dropped", "heartbeats", "bytes_written")}))


if __name__ == "__main__":
    _demo()
