"""Issue 19: the errors a new user meets first name the file, line, key, sensor or option."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import tiptrack as tt
from tiptrack.commands.serve import load_config

GOOD = """\
connect = ["127.0.0.1:18944"]

[[sensors]]
name = "stylus"
device = "StylusToOpticalTracker"
kind = "optical"

[[sensors]]
name = "pointer"
device = "PointerToEmTracker"
kind = "em"
"""


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tiptrack.cli", *args], capture_output=True, text=True, timeout=60)


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "tiptrack.toml"
    p.write_text(text)
    return p


def test_an_unknown_key_is_named_with_the_files_line_and_column(tmp_path: Path) -> None:
    p = _write(tmp_path, GOOD.replace('kind = "em"', 'kind = "em"\nnoise = 0.3'))
    with pytest.raises(tt.ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert str(p) in msg and "line 12" in msg and "noise" in msg, msg


def test_a_3x3_matrix_names_the_key_and_its_line(tmp_path: Path) -> None:
    p = _write(tmp_path, GOOD + "to_reference = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n")
    with pytest.raises(tt.ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert str(p) in msg and "line 12" in msg and "to_reference" in msg and "length 3" in msg, msg


def test_a_scale_in_to_reference_is_refused_naming_the_sensor(tmp_path: Path) -> None:
    scaled = "to_reference = [[2.0, 0.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0], [0.0, 0.0, 0.0, 1.0]]\n"
    p = _write(tmp_path, GOOD + scaled)
    with pytest.raises(tt.ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert str(p) in msg and "sensors[1].to_reference" in msg and '"pointer"' in msg and "not a rotation" in msg, msg


def test_a_toml_syntax_error_is_one_line_with_exit_2_naming_the_file(tmp_path: Path) -> None:
    p = _write(tmp_path, GOOD.replace('kind = "optical"', 'kind = optical'))
    r = _cli("serve", "--config", str(p), "--duration", "0.1")
    assert r.returncode == 2, r.stderr
    assert str(p) in r.stderr and "line 6" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_port_in_use_is_one_line_exit_2_before_anything_claims_to_listen(tmp_path: Path) -> None:
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    try:
        p = _write(tmp_path, GOOD)
        r = _cli("serve", "--config", str(p), "--listen", f"127.0.0.1:{port}", "--duration", "0.5")
    finally:
        busy.close()
    assert r.returncode == 2, r.stderr
    assert f"127.0.0.1:{port}" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert "listening" not in r.stderr and "Slicer connects" not in r.stderr, r.stderr


def test_an_unresolvable_host_is_refused_at_start(tmp_path: Path) -> None:
    p = _write(tmp_path, GOOD)
    r = _cli("serve", "--config", str(p), "--connect", "nohost.invalid:18944", "--duration", "5")
    assert r.returncode == 2, r.stderr
    assert "nohost.invalid:18944" in r.stderr and "resolve" in r.stderr, r.stderr


def test_times_of_any_integer_dtype_are_taken_and_floats_refused_naming_the_dtype() -> None:
    r = np.eye(3) * 0.04
    ts = np.arange(5) * 20_000_000
    z = np.zeros((5, 3))
    want = tt.LocalTracker("a", tt.ConstantVelocity(100.0), r).run(ts.astype(np.int64), z)
    for dtype in (np.int32, np.uint64):
        got = tt.LocalTracker("a", tt.ConstantVelocity(100.0), r).run(ts.astype(dtype), z.astype(np.float32))
        assert np.array_equal(got["t_ns"], want["t_ns"]) and np.allclose(got["x"], want["x"])
    with pytest.raises(tt.InvalidInputError, match="integer nanoseconds.*float64"):
        tt.LocalTracker("a", tt.ConstantVelocity(100.0), r).run(ts * 1e-9, z)


def test_the_summary_says_why_a_live_sensor_gives_nothing(capsys: pytest.CaptureFixture[str]) -> None:
    from tiptrack.commands.serve import _print_summary

    sensor = {"received": 180, "valid": 180, "invalid_status": 0, "bad_crc": 0, "malformed": 0, "stale": False}
    s = {"pipeline": "tiptrack", "ticks": 180, "outputs_sent": 0, "frames": 537, "sensors": [
        {**sensor, "sensor": "reference", "device": "ReferenceToOpticalTracker", "received": 0, "valid": 0, "stale": True,
         "estimator": {"reference": {"state": "never_seen"}}},
        {**sensor, "sensor": "stylus", "device": "StylusToOpticalTracker",
         "estimator": {"without_reference": 180, "disagreement": {"with": "pointer", "alarms": 2, "offset_norm_mm": 20.4,
                                                                   "chi2": 260.0, "threshold": 30.7}}}],
         "connections": {"1": {"unknown_devices": {"EM2ToEmTracker": 119}}}}
    _print_summary(s)
    out = capsys.readouterr().out
    assert "stylus: 180 poses refused with no ReferenceToOpticalTracker pose near their time" in out, out
    assert "stylus and pointer disagreed 2 time(s)" in out and "20.4 mm" in out, out
    assert "not configured, ignored: EM2ToEmTracker (119)" in out and "reference (ReferenceToOpticalTracker) received nothing" in out, out


def test_a_scenario_file_is_served_like_a_built_in_one(tmp_path: Path) -> None:
    # A room of one's own (crates/tiptrack-sim/SCHEMA.md) through `serve --scenario FILE.toml`, as
    # `simulate FILE.toml` already took it; before, only built-in names were served.
    room = tmp_path / "my-room.toml"
    room.write_text('name = "my-room"\nduration_s = 3.0\n')
    r = _cli("serve", "--scenario", str(room), "--duration", "1.5", "--listen", "127.0.0.1:0", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout[r.stdout.index("{"):])
    assert s["outputs_sent"] > 30 and all(x["valid"] > 0 for x in s["sensors"]), s["sensors"]
