"""Checks on where a run writes, made before the first frame.

Rules: an output never lands inside an input (a bundle folder, a scene
folder, an input file), even with --overwrite; an existing output file is
refused unless overwrite; the output must be creatable (its nearest existing
parent is a writable folder). The serial port must exist and be a character
device we may read and write (a pyserial URL such as socket:// is taken as is).
Each refusal is an OutputError with one line naming the option and the path.
"""
from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path
from typing import Iterable


class OutputError(ValueError):
    """An output path or port that must not be used; the message says why."""


def _inside(path: Path, root: Path) -> bool:
    return path == root or root in path.parents


def _refuse_inputs(option: str, path: Path, inputs: Iterable[str | Path]) -> None:
    for inp in inputs:
        root = Path(inp).resolve()
        if _inside(path, root):
            kind = "folder" if root.is_dir() else "file"
            raise OutputError(f"{option} {path}: would write into the input {kind} {root}")


def _writable_parent(option: str, path: Path) -> None:
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{option} {path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{option} {path}: folder {parent} is not writable")


def check_output_file(option: str, path: str | Path, inputs: Iterable[str | Path] = (),
                      overwrite: bool = False) -> Path:
    """A file the run will create (e.g. --results); returns it resolved."""
    p = Path(path).resolve()
    _refuse_inputs(option, p, inputs)
    if p.exists() or p.is_symlink():
        st = os.stat(p) if p.exists() else None
        if st is not None and stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{option} {p}: is a folder, expected a file path")
        if st is None or not stat.S_ISREG(st.st_mode):
            raise OutputError(f"{option} {p}: exists and is not a regular file")
        if not overwrite:
            raise OutputError(f"{option} {p}: exists (pass --overwrite to replace it)")
    _writable_parent(option, p)
    return p


def check_output_dir(option: str, path: str | Path, inputs: Iterable[str | Path] = (),
                     overwrite: bool = False) -> Path:
    """A folder the run will write files into (e.g. --overlays); created and probed now."""
    p = Path(path).resolve()
    _refuse_inputs(option, p, inputs)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{option} {p}: exists and is not a folder")
    if p.is_dir() and any(p.iterdir()) and not overwrite:
        raise OutputError(f"{option} {p}: folder is not empty (pass --overwrite to write into it)")
    _writable_parent(option, p)
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=p, prefix=".probe-"):
            pass
    except OSError as e:
        raise OutputError(f"{option} {p}: cannot write there ({e.strerror or e})") from None
    return p


def check_serial_port(option: str, port: str) -> str:
    """A serial device path that exists and is a readable, writable character device, or a pyserial URL."""
    if "://" in port:
        return port
    p = Path(port)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise OutputError(f"{option} {port}: no such device (is the controller plugged in?)") from None
    except OSError as e:
        raise OutputError(f"{option} {port}: {e.strerror or e}") from None
    if not stat.S_ISCHR(st.st_mode):
        raise OutputError(f"{option} {port}: not a serial device (not a character device)")
    if not os.access(p, os.R_OK | os.W_OK):
        raise OutputError(f"{option} {port}: no permission to read and write it (dialout group?)")
    return port
