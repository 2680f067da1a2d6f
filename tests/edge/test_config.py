"""The run configuration (edge.config): TOML file, flags over the file, one-line refusals
naming the key, and `rcvpose-edge config check`."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from edge import config as C

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "docs" / "cell.example.toml"
BUNDLE = ROOT / "sim_inputs" / "duck" / "bundle"


def _write(tmp_path, text: str) -> Path:
    p = tmp_path / "cell.toml"
    p.write_text(text)
    return p


def test_the_shipped_example_is_valid_and_sets_every_key():
    got = C.read_config(EXAMPLE)
    assert set(got) == set(C.SPEC)  # the example documents every setting
    assert C.resolve(EXAMPLE, {}) == {**C.defaults(), "run.bundles": [str(BUNDLE.resolve())]}


def test_relative_paths_are_relative_to_the_file(tmp_path):
    (tmp_path / "sub").mkdir()
    p = _write(tmp_path / "sub", 'run.bundles = ["b"]\nserial.extrinsic = "T.json"\n')
    st = C.resolve(p, {})
    assert st["run.bundles"] == [str(tmp_path / "sub" / "b")]
    assert st["serial.extrinsic"] == str(tmp_path / "sub" / "T.json")


def test_flags_override_the_file(tmp_path):
    p = _write(tmp_path, '[run]\nbundles = ["a"]\n[estimator]\nicp = true\nthreads = 1\n')
    st = C.resolve(p, {"estimator.icp": False, "estimator.threads": None, "serial.port": "/dev/ttyACM0"})
    assert st["estimator.icp"] is False and st["estimator.threads"] == 1 and st["serial.port"] == "/dev/ttyACM0"


@pytest.mark.parametrize("text, message", [
    ('[run]\nbundles = ["a"]\n[estimator]\nmin_confidnce = 0.9\n',
     "unknown key estimator.min_confidnce (did you mean estimator.min_confidence?)"),
    ('[run]\nbundles = ["a"]\n[camra]\nfps = 5\n', "unknown section [camra] (did you mean camera?)"),
    ('[run]\nbundles = ["a"]\n[estimator]\nmin_confidence = "high"\n',
     "estimator.min_confidence must be a float or \"bundle\", got 'high'"),
    ('[run]\nbundles = ["a"]\n[estimator]\nmin_confidence = 1.5\n',
     "estimator.min_confidence must be in [0, 1], got 1.5"),
    ('[run]\nbundles = ["a"]\n[estimator]\nicp = "false"\n', "estimator.icp must be a bool, got 'false'"),
    ('[run]\nbundles = ["a"]\n[camera]\nwidth = 640.5\n', "camera.width must be a int, got 640.5"),
    ('[run]\nbundles = ["a"]\n[log]\nlevel = "loud"\n', "log.level must be one of debug, info, warning, error"),
    ('[run]\nbundles = "a"\n', "run.bundles must be a list of paths, got 'a'"),
    ('[run]\nbundles = []\n', "run.bundles must name at least one bundle folder"),
    ('[run\nbundles = ["a"]\n', "not valid TOML"),
    ('run = 3\n', "run must be a [section] table, got 3"),
    ('[run]\nbundles = ["a"]\n[estimator]\nregister = "sometimes"\n',
     "estimator.register must be one of off, auto, always"),
])
def test_bad_files_are_refused_naming_the_key(tmp_path, text, message):
    p = _write(tmp_path, text)
    with pytest.raises(C.ConfigError) as e:
        C.resolve(p, {})
    assert message in str(e.value) and str(p) in str(e.value) and "\n" not in str(e.value)


def test_a_bad_flag_is_refused_naming_the_flag():
    with pytest.raises(C.ConfigError, match=r"--min-confidence must be in \[0, 1\], got 2.0"):
        C.resolve(None, {"run.bundles": ["a"], "estimator.min_confidence": 2.0})
    with pytest.raises(C.ConfigError, match="no bundle"):
        C.resolve(None, {})


def test_a_missing_or_special_file_is_refused(tmp_path):
    with pytest.raises(C.ConfigError, match="no such file"):
        C.read_config(tmp_path / "nope.toml")
    os.mkfifo(tmp_path / "fifo.toml")
    with pytest.raises(C.ConfigError, match="not a regular file"):
        C.read_config(tmp_path / "fifo.toml")  # and it does not block


def test_printed_settings_read_back_as_the_same_settings(tmp_path):
    st = C.resolve(EXAMPLE, {"estimator.icp": True, "camera.fps": 15.0})
    p = _write(tmp_path, C.format_settings(st))
    assert C.resolve(p, {}) == st


def _cli(*args):
    env = dict(os.environ, DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0")
    return subprocess.run([sys.executable, "-m", "edge.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=120, cwd=ROOT)


def test_config_check_prints_the_resolved_settings():
    p = _cli("config", "check", EXAMPLE)
    assert p.returncode == 0, p.stderr
    assert f'bundles = ["{BUNDLE.resolve()}"]' in p.stdout and "[estimator]" in p.stdout


def test_config_check_refuses_a_bad_value_and_a_bad_bundle(tmp_path):
    p = _cli("config", "check", _write(tmp_path, '[run]\nbundles = ["x"]\n[serial]\nbaudrate = 12\n'))
    assert p.returncode == 2 and "serial.baudrate must be in [1200, 1.2e+07], got 12" in p.stderr
    p = _cli("config", "check", _write(tmp_path, '[run]\nbundles = ["missing-bundle"]\n'))
    assert p.returncode == 2 and "missing-bundle" in p.stderr and "does not exist" in p.stderr


def test_run_refuses_a_bad_config_before_looking_for_a_camera(tmp_path):
    p = _cli("run", "--config", _write(tmp_path, '[run]\nbundles = ["a"]\n[camera]\nfps = 0\n'))
    assert p.returncode == 2 and "camera.fps must be in [1, 120], got 0.0" in p.stderr
    assert "camera" not in p.stderr.split("camera.fps")[0]  # nothing else was tried


def test_the_estimator_defaults_are_the_estimator_configs():
    from edge.estimator import EstimatorConfig

    e = EstimatorConfig()
    for key, value in C.defaults().items():
        section, _, field = key.partition(".")
        if section == "estimator" and hasattr(e, field):
            want = "bundle" if field == "min_confidence" and e.min_confidence is None else getattr(e, field)
            assert value == want, key
