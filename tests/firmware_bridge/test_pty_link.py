"""PtyLink, the simulated cable: bytes from the controller end all reach the host end."""
import os
import select
import threading

import pytest

from firmware_bridge.pty_link import PtyLink


def read_host_end(port: str, n: int, got: bytearray, stop: threading.Event) -> None:
    """Read the host end of the cable (as the streamer would) until n bytes or stop."""
    fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        while len(got) < n and not stop.is_set():
            if select.select([fd], [], [], 0.05)[0]:
                try:
                    got += os.read(fd, 65536)
                except BlockingIOError:
                    pass
    finally:
        os.close(fd)


def test_send_to_host_delivers_every_byte_of_a_large_write():
    """A pty holds a few KiB: a 200 KB write must wait for the reader, not stop short."""
    data = bytes((7 * i + 1) & 0xFF for i in range(200_000))
    got, stop = bytearray(), threading.Event()
    with PtyLink(decoder=False) as link:
        reader = threading.Thread(target=read_host_end, args=(link.port, len(data), got, stop))
        reader.start()
        try:
            link.send_to_host(data, timeout=30)
            reader.join(30)
        finally:
            stop.set()
            reader.join()
    assert len(got) == len(data) and bytes(got) == data


def test_send_to_host_raises_when_the_host_does_not_read():
    with PtyLink(decoder=False) as link:
        with pytest.raises(TimeoutError, match=r"send_to_host: \d+ of 1000000 bytes written in 0.2 s"):
            link.send_to_host(b"\x01" * 1_000_000, timeout=0.2)
        link.unplug()
        with pytest.raises(OSError, match="unplugged"):
            link.send_to_host(b"\x01")
