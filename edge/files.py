"""Reading the files a run is given (bundle, scene, config, calibration): one rule for all.

Only regular files are opened: open() or read() on a FIFO blocks forever and a
device may never end, so anything else is refused from its stat, and checked
again with fstat after a non-blocking open (in case the path was swapped).
Sizes are capped before reading. JSON is parsed with repeated keys refused
(json keeps the last one silently) and deep nesting reported, not raised as
RecursionError. Every refusal is a FileRefused whose message starts with the
caller's `where` (the file as the user should read it).
"""
from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any

_FLAGS = (os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_BINARY", 0))
_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


class FileRefused(ValueError):
    """A file that must not be read; the message is one line starting with where."""


def _one_line(e: BaseException) -> str:
    return " ".join(str(getattr(e, "strerror", None) or e).split())


def _check(st: os.stat_result, where: str, max_bytes: int | None) -> None:
    if not stat.S_ISREG(st.st_mode):
        kind = next((name for test, name in _KINDS if test(st.st_mode)), "a special file")
        raise FileRefused(f"{where}: is {kind}, not a regular file")
    if max_bytes is not None and st.st_size > max_bytes:
        raise FileRefused(f"{where}: {st.st_size} bytes, over the {max_bytes}-byte cap")


def read_regular(path: str | Path, where: str, max_bytes: int | None = None) -> bytes:
    """The bytes of the regular file path (at most max_bytes); FileRefused otherwise."""
    try:
        _check(os.stat(path), where, max_bytes)
        with os.fdopen(os.open(path, _FLAGS), "rb") as f:
            _check(os.fstat(f.fileno()), where, max_bytes)
            data = f.read() if max_bytes is None else f.read(max_bytes + 1)
    except FileNotFoundError:
        raise FileRefused(f"{where}: no such file") from None
    except (OSError, ValueError) as e:
        if isinstance(e, FileRefused):
            raise
        raise FileRefused(f"{where}: cannot read ({_one_line(e)})") from None
    if max_bytes is not None and len(data) > max_bytes:
        raise FileRefused(f"{where}: grew over the {max_bytes}-byte cap while read")
    return data


def unique_keys(pairs: list[tuple[str, Any]]) -> dict:
    """json object_pairs_hook: a repeated key is ambiguous."""
    d = dict(pairs)
    if len(d) != len(pairs):
        seen: set[str] = set()
        dup = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise ValueError(f"duplicate key {dup[:40]!r}")
    return d


def parse_json(data: bytes | str, where: str) -> Any:
    """JSON text -> Python, FileRefused naming where on bad JSON, repeated keys or deep nesting."""
    try:
        return json.loads(data, object_pairs_hook=unique_keys)
    except RecursionError:
        raise FileRefused(f"{where}: not valid JSON: nested too deeply") from None
    except json.JSONDecodeError as e:
        raise FileRefused(f"{where}: not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except UnicodeDecodeError as e:
        raise FileRefused(f"{where}: not valid JSON: undecodable byte at offset {e.start}") from None
    except ValueError as e:  # repeated keys; integers too long to convert
        raise FileRefused(f"{where}: not valid JSON: {_one_line(e)}") from None


def read_json(path: str | Path, where: str, max_bytes: int) -> Any:
    """read_regular + parse_json."""
    return parse_json(read_regular(path, where, max_bytes), where)
