"""Logging for the runtime: the standard logging module, one set-up for every command.

Under systemd (JOURNAL_STREAM names our stderr) lines carry no timestamp (the
journal adds one) and start with the syslog priority prefix "<N>" that journald
reads as the line's level (sd-daemon(3)); on a terminal they carry the time.
"""
from __future__ import annotations

import logging
import os
import sys

ROOT = "rcvpose"
_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


def under_journald(stream=None) -> bool:
    """True when stream (stderr) is the journal's stream ($JOURNAL_STREAM = "device:inode")."""
    js = os.environ.get("JOURNAL_STREAM", "")
    try:
        dev, ino = (int(x) for x in js.split(":"))
        st = os.fstat((stream or sys.stderr).fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


class _JournalFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        prio = _PRIORITY.get(record.levelno, 6)
        return "\n".join(f"<{prio}>{line}" for line in super().format(record).splitlines())


def setup(level: str = "info", stream=None) -> logging.Logger:
    """Configure the "rcvpose" logger (idempotent); returns it."""
    stream = stream or sys.stderr
    log = logging.getLogger(ROOT)
    log.setLevel(getattr(logging, level.upper()))
    for h in list(log.handlers):
        log.removeHandler(h)
    h = logging.StreamHandler(stream)
    if under_journald(stream):
        h.setFormatter(_JournalFormatter("%(name)s: %(message)s"))
    else:
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S"))
    log.addHandler(h)
    log.propagate = False
    return log


def get(name: str) -> logging.Logger:
    """The logger "rcvpose.<name>"."""
    return logging.getLogger(f"{ROOT}.{name}")
