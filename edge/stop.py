"""The stop flag every loop polls: set by SIGINT / SIGTERM (or by a caller).

It lives on the bottom floor (no imports from the rest of edge/), so sources,
sinks and the frame loop can all share it without importing each other.
"""
from __future__ import annotations

import signal
import threading


def stopped(stop) -> bool:
    """stop: None, a threading.Event, a StopFlag, or anything with a truth value."""
    if stop is None:
        return False
    is_set = getattr(stop, "is_set", None)
    return bool(is_set()) if callable(is_set) else bool(stop)


class StopFlag:
    """Set by Ctrl-C or SIGTERM once install() ran; the loops poll it and stop cleanly.

    signal_name: the signal that set it (None when set by a caller or not set).
    """

    def __init__(self):
        self.event = threading.Event()
        self.signal_name: str | None = None

    def set(self, signal_name: str | None = None) -> None:
        if signal_name and self.signal_name is None:
            self.signal_name = signal_name
        self.event.set()

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self.event.wait(timeout)

    def install(self) -> "StopFlag":
        """Handle SIGINT and SIGTERM (main thread only; elsewhere signals stay as they are).

        The first signal sets the flag (the loop ends after the frame in hand and writes its
        summary); a second one raises KeyboardInterrupt at once, for a run stuck in a call.
        """
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, _frame) -> None:
        if self.event.is_set():
            raise KeyboardInterrupt(f"second {signal.Signals(signum).name}")
        self.set(signal.Signals(signum).name)

    def __bool__(self) -> bool:
        return self.event.is_set()
