"""The run configuration: one TOML file for every `rcvpose-edge run` option.

    rcvpose-edge run --config cell.toml [flags]     # flags override the file
    rcvpose-edge config check cell.toml             # validate, print the resolved settings

Settings are "section.key" names (SPEC: type, default, check, help). Resolution:
SPEC default <- the file <- command-line flags. Unknown sections or keys and
bad values are refused with one line naming the file and the key. Relative
paths in the file are relative to the file's folder (a service runs from /).
An example ships as config/cell.example.toml.
"""
from __future__ import annotations

import difflib
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from edge.register import MODES as REGISTER_MODES
from edge.zoom import MODES as ZOOM_MODES
from edge.zoom import SEARCH_SCALES

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

MAX_CONFIG_BYTES = 1 << 20
LOG_LEVELS = ("debug", "info", "warning", "error")


class ConfigError(ValueError):
    """A configuration that must not be used; the message names the file and the key."""


@dataclass(frozen=True)
class Setting:
    kind: str  # "int" | "float" | "bool" | "str" | "path" | "paths" | "threshold" (a float or "bundle")
    default: Any
    check: Callable[[Any], str | None] | None = None  # returns what is wrong, or None
    help: str = ""


def _range(lo: float, hi: float) -> Callable[[Any], str | None]:
    return lambda v: None if lo <= v <= hi else f"must be in [{lo:g}, {hi:g}]"


def _one_of(*names: str) -> Callable[[Any], str | None]:
    return lambda v: None if v in names else f"must be one of {', '.join(names)}"


SPEC: dict[str, Setting] = {
    "run.bundles": Setting("paths", [], lambda v: None if v else "must name at least one bundle folder",
                           "object bundle folders"),
    "run.frames": Setting("int", 0, _range(0, 2**63), "stop after this many frames (0 = until stopped)"),
    "run.max_failed": Setting("float", 0.0, _range(0, 1), "fraction of frames allowed to fail before exit 4"),
    "camera.device": Setting("str", "", None, "MXID, name or IP of the OAK ('' = the first found)"),
    "camera.width": Setting("int", 640, _range(64, 4096), "colour width, px"),
    "camera.height": Setting("int", 480, _range(64, 4096), "colour height, px"),
    "camera.fps": Setting("float", 30.0, _range(1, 120), "camera frame rate"),
    "camera.reconnect": Setting("bool", True, None, "reopen the camera with backoff when it goes away"),
    "camera.ir_dots": Setting("float", 0.5, _range(0, 1), "IR dot projector intensity on OAK-D Pro (0 = off)"),
    "serial.port": Setting("str", "", None, "serial port to the controller ('' = none), e.g. /dev/ttyACM0"),
    "serial.baudrate": Setting("int", 115200, _range(1200, 12_000_000), "line rate"),
    "serial.rate_hz": Setting("float", 0.0, _range(0, 10000), "max POSE/STATUS messages per second (0 = no cap)"),
    "serial.extrinsic": Setting("path", "", None, "camera_to_base JSON (metres); '' = poses in the camera frame"),
    "estimator.threads": Setting("int", 2, _range(1, 64), "onnxruntime intra-op threads per session"),
    "estimator.min_confidence": Setting("threshold", "bundle", lambda v: None if v == "bundle" else _range(0, 1)(v),
                                        "below this a pose is low_confidence; \"bundle\": each bundle's threshold "
                                        "chosen on held-out frames (0.98 for bundles without one)"),
    "estimator.zoom": Setting("str", "auto", _one_of(*ZOOM_MODES),
                              "the bundle's magnified second pass for small objects: auto (when the first "
                              "pass's pose is not ok), always, off"),
    "estimator.search_scale": Setting("float", 1.0, _range(*SEARCH_SCALES),
                                      "first pass on this fraction of the bundle's grid, to find the object "
                                      "(networks of any grid with a zoom pass; 1 = the bundle's grid)"),
    "estimator.register": Setting("str", "auto", _one_of(*REGISTER_MODES),
                                  "register the model on the posed pixels over SO(3), kept when the scene "
                                  "supports it more: auto (poses that are not ok), always, off"),
    "estimator.refine": Setting("bool", True, None,
                                "refine each pose on its own segmented points before the ok rule"),
    "estimator.min_voted_support": Setting("float", 0.5, _range(0, 1),
                                           "when no pose of an object's blobs has this voted support and the kept "
                                           "pose is not ok, every blob is registered and the best ranked kept (0: off)"),
    "estimator.ok_min_coverage": Setting("float", 0.9, _range(0, 1),
                                         "an ok pose explains at least this fraction of the surface it shows"),
    "estimator.ok_min_visible": Setting("float", 0.5, _range(0, 1),
                                        "an ok pose has at least this fraction of its camera-facing surface in view"),
    "estimator.ok_unique": Setting("bool", True, None,
                                   "an ok pose is the only pose the scene supports (registration on ok poses too)"),
    "estimator.ok_rival_margin": Setting("float", 0.04, _range(0, 1),
                                         "with ok_unique: a pose 0.1 d away whose support is within this of the "
                                         "pose's own makes it low_confidence"),
    "estimator.ok_blob_margin": Setting("float", 0.1, _range(0, 1),
                                        "with ok_unique and max_instances 1: a pose elsewhere in the frame whose "
                                        "rank is within this of the pose's own makes it low_confidence"),
    "estimator.ok_max_flush": Setting("float", 0.6, _range(0, 1),
                                      "an ok pose has a depth edge along its outline: above this share of it "
                                      "flush with the scene it is low_confidence (1: off)"),
    "estimator.ok_max_colour": Setting("float", 0.1, _range(0, 1),
                                       "for a bundle that knows its part's colour: above this chromaticity "
                                       "distance of the posed pixels from it a pose is low_confidence (1: off)"),
    "estimator.icp": Setting("bool", False, None, "refine each pose by ICP against the depth"),
    "estimator.radial_fit": Setting("bool", True, None, "fit the rigid model to every vote sphere after Horn"),
    "estimator.max_points": Setting("int", 2000, _range(3, 1_000_000), "voters per keypoint"),
    "estimator.candidates": Setting("int", 4, _range(0, 16),
                                    "pose up to this many mask blobs, keep the best supported (0: one pose)"),
    "estimator.max_instances": Setting("int", 1, _range(1, 255),
                                       "poses per object and frame, one per blob the scene supports (1: best only)"),
    "estimator.sensor": Setting("str", "none", _one_of("none", "oak-d", "kinect"),
                                "depth noise model for the confidence (edge.sensors): none, oak-d, kinect"),
    "estimator.object_threads": Setting("int", 2, _range(1, 16),
                                        "objects of a frame posed at once, one thread each (several objects)"),
    "estimator.max_side": Setting("int", 4096, _range(1, 65536), "frames wider or taller than this are refused"),
    "log.level": Setting("str", "info", _one_of(*LOG_LEVELS), "log level"),
    "log.status_every_s": Setting("float", 10.0, _range(0, 86400), "one status line every N s (0 = off)"),
    "log.per_frame": Setting("bool", False, None, "one log line per frame (debugging)"),
}


# flags whose names predate the file (the rest are --<key> with dashes)
FLAG_NAMES = {"run.bundles": "--bundle", "serial.port": "--serial", "serial.extrinsic": "--extrinsic",
              "serial.rate_hz": "--rate", "log.level": "--log-level", "log.status_every_s": "--status-every"}


def flag_name(key: str) -> str:
    return FLAG_NAMES.get(key, "--" + key.split(".")[1].replace("_", "-"))


def add_flags(p) -> None:
    """One command-line flag per setting (default None: not given, the file or SPEC decides)."""
    import argparse

    for key, s in SPEC.items():
        kw: dict[str, Any] = {"dest": key.replace(".", "__"), "default": None, "help": s.help}
        if s.kind == "bool":
            kw["action"] = argparse.BooleanOptionalAction
        elif s.kind == "paths":
            kw["action"] = "append"
        else:
            kw["type"] = {"int": int, "float": float, "threshold": _threshold_flag}.get(s.kind, str)
        p.add_argument(flag_name(key), **kw)


def _threshold_flag(text: str) -> float | str:
    """A threshold flag's text: "bundle", or a number (checked later, as the file's values are)."""
    if text == "bundle":
        return text
    try:
        return float(text)
    except ValueError:
        import argparse

        raise argparse.ArgumentTypeError(f"must be a number in [0, 1] or \"bundle\", got {text!r}") from None


def overrides(a) -> dict[str, Any]:
    """The settings given as flags (None where not given), from add_flags' namespace."""
    return {key: getattr(a, key.replace(".", "__")) for key in SPEC}


def defaults() -> dict[str, Any]:
    return {k: (list(s.default) if isinstance(s.default, list) else s.default) for k, s in SPEC.items()}


def _typed(where: str, kind: str, v: Any, base: Path | None) -> Any:
    """v as the setting's type, or ConfigError naming where."""
    bad = ConfigError(f"{where} must be {'a list of paths' if kind == 'paths' else 'a ' + kind}, got {v!r}")
    if kind == "bool":
        if not isinstance(v, bool):
            raise bad
        return v
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise bad
        return v
    if kind == "float":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise bad
        return float(v)
    if kind == "threshold":
        if v == "bundle":
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{where} must be a float or \"bundle\", got {v!r}")
        return float(v)
    if kind in ("str", "path"):
        if not isinstance(v, str):
            raise bad
        if kind == "path" and v and base is not None and not Path(v).is_absolute():
            return str((base / v).resolve())
        return v
    if kind == "paths":
        if not isinstance(v, list) or not all(isinstance(x, str) and x for x in v):
            raise bad
        return [x if base is None or Path(x).is_absolute() else str((base / x).resolve()) for x in v]
    raise AssertionError(kind)


def check_value(where: str, key: str, v: Any, base: Path | None = None) -> Any:
    """One setting's value, typed and checked; ConfigError '<where> ...' when wrong."""
    s = SPEC[key]
    v = _typed(where, s.kind, v, base)
    problem = s.check(v) if s.check else None
    if problem:
        raise ConfigError(f"{where} {problem}, got {v!r}")
    return v


def _suggest(name: str, names) -> str:
    close = difflib.get_close_matches(name, list(names), n=1)
    return f" (did you mean {close[0]}?)" if close else ""


def read_config(path: str | Path) -> dict[str, Any]:
    """The settings a TOML file sets, as {"section.key": value}; ConfigError naming file and key."""
    from edge import files

    p = Path(path)
    try:
        data = tomllib.loads(files.read_regular(p, str(p), MAX_CONFIG_BYTES).decode("utf-8"))
    except files.FileRefused as e:
        raise ConfigError(str(e)) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    except (UnicodeDecodeError, RecursionError) as e:
        raise ConfigError(f"{p}: cannot read: {' '.join(str(e).split())}") from None
    sections = {k.split(".")[0] for k in SPEC}
    base = p.resolve().parent
    out: dict[str, Any] = {}
    for sec, body in data.items():
        if sec not in sections:
            raise ConfigError(f"{p}: unknown section [{sec}]{_suggest(sec, sections)}")
        if not isinstance(body, dict):
            raise ConfigError(f"{p}: {sec} must be a [section] table, got {body!r}")
        for key, v in body.items():
            name = f"{sec}.{key}"
            if name not in SPEC:
                raise ConfigError(f"{p}: unknown key {name}{_suggest(name, SPEC)}")
            out[name] = check_value(f"{p}: {name}", name, v, base)
    return out


def resolve(config: str | Path | None, overrides: dict[str, Any]) -> dict[str, Any]:
    """SPEC defaults <- the config file (if any) <- overrides (flags given on the command line;
    None means not given). Every value is checked; ConfigError names the file or the flag."""
    settings = defaults()
    if config:
        settings.update(read_config(config))
    for key, v in overrides.items():
        if v is not None:
            settings[key] = check_value(flag_name(key), key, v)
    if not settings["run.bundles"]:
        raise ConfigError(f"{config or 'command line'}: no bundle (run.bundles in the file, or --bundle)")
    return settings


def format_settings(settings: dict[str, Any]) -> str:
    """The settings as TOML (what `config check` prints; it reads back as the same settings)."""
    lines, section = [], None
    for key in SPEC:
        sec, name = key.split(".")
        if sec != section:
            lines += ([""] if lines else []) + [f"[{sec}]"]
            section = sec
        lines.append(f"{name} = {json.dumps(settings[key])}")
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    """`rcvpose-edge config check FILE`: 0 and the resolved settings, or 2 and the one-line reason."""
    import argparse

    p = argparse.ArgumentParser(prog="rcvpose-edge config", description="check a run configuration (TOML)")
    sub = p.add_subparsers(dest="what", required=True)
    c = sub.add_parser("check", help="validate FILE and print the resolved settings")
    c.add_argument("file")
    c.add_argument("--no-load", action="store_true", help="do not load the bundles and the extrinsic")
    a = p.parse_args(argv)
    try:
        settings = resolve(a.file, {})
    except ConfigError as e:
        print(f"rcvpose-edge config: {e}", file=sys.stderr)
        return 2
    if not a.no_load:
        from edge.startup import load_startup

        if load_startup("rcvpose-edge config", settings["run.bundles"], settings["serial.extrinsic"] or None) is None:
            return 2
    sys.stdout.write(format_settings(settings))
    return 0
