"""Issue 19: docs/serve.md "What to type", word for word, with PLUS's device-set names.

PlusServer is played by a recording with exactly the names PLUS's device set
(`PlusDeviceSet_Server_NDIAurora_NDIPolaris.xml`) sends — `ReferenceToOpticalTracker`,
`StylusToOpticalTracker`, `PointerToEmTracker` — made from a simulated session (an EM coil at the
tip of the optical stylus, the patient reference marker beside the trocar, still). The device set
is the shared one with the calibrations a user keeps in it after fCal (CoordinateDefinitions:
`StylusTipToStylus`, `PointerTipToPointer`, `EmTrackerToOpticalTracker`, the figures the
simulated session measured) and its port moved to a free one. Then the commands of "What to type":
`tiptrack config init --plus-device-set …`, `tiptrack serve --config tiptrack.toml --record
session.ttrec` (here with `--listen` on a free port and `--duration`, so that the test ends), a
client for Slicer, and `tiptrack serve --replay session.ttrec --out fused.npz`.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tiptrack.commands.serve import load_config

DEVICE_SET = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "plus" / "PlusDeviceSet_Server_NDIAurora_NDIPolaris.xml"
needs_device_set = pytest.mark.skipif(not DEVICE_SET.exists(), reason=f"shared PLUS device set not found at {DEVICE_SET}")

# nominal without its random deflections: the EM pointer is a rigid tool to PLUS (the device set
# knows no flexible segment), so a bent tip would be a true disagreement.
SCENARIO = """\
name = "what-to-type"
duration_s = 8.0
[motion.random_deflections]
per_minute = 0.0
"""


# ReferenceToOpticalTracker: a marker on the patient beside the trocar (Reference axes = the camera's).
REFERENCE = np.eye(4)
REFERENCE[:3, 3] = [0.0, 150.0, -1450.0]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tiptrack.cli", *args], capture_output=True, text=True, timeout=timeout)


def _matrix_attr(m: np.ndarray) -> str:
    return " ".join(f"{v:.12g}" for v in np.asarray(m).reshape(-1))


def _plus_recording(tmp: Path) -> tuple[Path, dict[str, np.ndarray]]:
    """A simulated session with PLUS's names, and the calibrations it measured."""
    scenario = tmp / "room.toml"
    scenario.write_text(SCENARIO)
    rec, cfg = tmp / "sim.jsonl", tmp / "sim.toml"
    r = _cli("simulate", str(scenario), "--seed", "7", "--out", str(rec), "--config-out", str(cfg))
    assert r.returncode == 0, r.stderr
    sensors = {s["device"]: s for s in load_config(cfg)["sensors"]}
    calib = {"StylusTipToStylus": np.eye(4), "PointerTipToPointer": np.eye(4),
             "EmTrackerToOpticalTracker": np.asarray(sensors["EM2ToEmTracker"]["to_reference"])}
    calib["StylusTipToStylus"][:3, 3] = sensors["StylusToOpticalTracker"]["tip_offset_mm"]
    calib["PointerTipToPointer"][:3, 3] = sensors["EM2ToEmTracker"]["tip_offset_mm"]
    rename = {"StylusToOpticalTracker": "StylusToOpticalTracker", "EM2ToEmTracker": "PointerToEmTracker"}
    lines = rec.read_text().splitlines()
    header = json.loads(lines[0])
    header["devices"] = [dict(d, device=rename[d["device"]]) for d in header["devices"] if d["device"] in rename]
    header["devices"].append({"device": "ReferenceToOpticalTracker", "sensor": "optical", "type": "pose", "rate_hz": 60.0})
    out = [json.dumps(header)]
    for line in lines[1:]:
        e = json.loads(line)
        if e.get("kind") != "sample":
            out.append(line)
            continue
        if e["device"] not in rename:
            continue
        e["device"] = rename[e["device"]]
        out.append(json.dumps(e))
        if e["device"] == "StylusToOpticalTracker":
            # The patient reference in the same camera frame (seen even when the stylus is not).
            ref = {k: e[k] for k in ("kind", "sensor", "t_sensor_ns", "t_arrival_ns", "t_true_ns") if k in e}
            out.append(json.dumps({**ref, "device": "ReferenceToOpticalTracker", "type": "pose", "matrix": REFERENCE.tolist(), "dof": 6}))
    plus_rec = tmp / "plusserver.jsonl"
    plus_rec.write_text("\n".join(out) + "\n")
    return plus_rec, calib


def _device_set(tmp: Path, port: int, calib: dict[str, np.ndarray]) -> Path:
    """The shared device set with the user's calibrations (as fCal keeps them) and a free port."""
    text = DEVICE_SET.read_text()
    text = text.replace('ListeningPort="18944"', f'ListeningPort="{port}"')
    defs = "\n".join(f'    <Transform From="{k.split("To")[0]}" To="{k.split("To", 1)[1]}" Matrix="{_matrix_attr(m)}" />'
                     for k, m in calib.items())
    text = text.replace("</DataCollection>", f"</DataCollection>\n  <CoordinateDefinitions>\n{defs}\n  </CoordinateDefinitions>")
    path = tmp / "PlusDeviceSet_Server_NDIAurora_NDIPolaris.xml"
    path.write_text(text)
    return path


@needs_device_set
def test_what_to_type_with_plus_names_gives_a_tip_fused_from_every_sensor(tmp_path: Path) -> None:
    plus_rec, calib = _plus_recording(tmp_path)
    port, slicer_port = _free_port(), _free_port()
    device_set = _device_set(tmp_path, port, calib)

    # 1. tiptrack config init --plus-device-set PlusDeviceSet_Server_NDIAurora_NDIPolaris.xml
    r = subprocess.run([sys.executable, "-m", "tiptrack.cli", "config", "init", "--plus-device-set", device_set.name],
                       capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    toml = (tmp_path / "tiptrack.toml").read_text()
    for device in ("ReferenceToOpticalTracker", "StylusToOpticalTracker", "PointerToEmTracker"):
        assert f'device = "{device}"' in toml
    assert "from CoordinateDefinitions StylusTipToStylus" in toml and "follows_reference = true" in toml, toml

    # 2. PlusServer --config-file=…: the recording played with PLUS's names, in real time.
    plus = subprocess.Popen([sys.executable, "-m", "tiptrack.cli", "simulate", str(plus_rec), "--igtl-serve",
                             f"127.0.0.1:{port}", "--realtime", "--duration", "12"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(1.0)
        # 3. tiptrack serve --config tiptrack.toml --record session.ttrec
        r = subprocess.run([sys.executable, "-m", "tiptrack.cli", "serve", "--config", "tiptrack.toml", "--record",
                            "session.ttrec", "--listen", f"127.0.0.1:{slicer_port}", "--duration", "9",
                            "--out", "live.npz", "--json"], capture_output=True, text=True, cwd=tmp_path, timeout=60)
    finally:
        plus.terminate()
        plus.wait(timeout=10)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout[r.stdout.index("{"):])
    by_name = {s["sensor"]: s for s in summary["sensors"]}
    assert set(by_name) == {"reference", "stylus", "pointer"}, by_name.keys()
    for name in ("reference", "stylus", "pointer"):
        est = by_name[name]["estimator"]
        assert by_name[name]["valid"] > 100 and est["updates"] > 100, (name, by_name[name])
    # The tip rests on both: the pointer's clock was found, and the two agree (a wrong
    # calibration or name would raise the disagreement alarm).
    for name in ("stylus", "pointer"):
        d = by_name[name]["estimator"].get("disagreement")
        assert d is not None and d["alarms"] == 0, (name, d)
    assert not any(c.get("unknown_devices") for c in summary.get("connections", {}).values()), summary["connections"]
    live = np.load(tmp_path / "live.npz")
    assert len(live["t_ns"]) > 200

    # Not vacuous: the same session through a registration off by 20 mm raises the alarm
    # (offline, through the same engine: serve --replay of the recording).
    bad = dict(calib, EmTrackerToOpticalTracker=calib["EmTrackerToOpticalTracker"].copy())
    bad["EmTrackerToOpticalTracker"][0, 3] += 20.0
    (tmp_path / "wrong").mkdir()
    wrong_set = _device_set(tmp_path / "wrong", port, bad)
    wrong = tmp_path / "wrong" / "tiptrack.toml"
    r = _cli("config", "init", "--plus-device-set", str(wrong_set), "--out", str(wrong))
    assert r.returncode == 0, r.stderr
    r = _cli("serve", "--replay", str(plus_rec), "--config", str(wrong), "--json")
    assert r.returncode == 0, r.stderr
    off = {s["sensor"]: s for s in json.loads(r.stdout[r.stdout.index("{"):])["sensors"]}
    d = off["pointer"]["estimator"]["disagreement"]
    assert d["alarms"] >= 1 and d["offset_norm_mm"] > 15.0, d

    # 5. tiptrack serve --replay session.ttrec --out fused.npz: the same outputs, bit for bit.
    r = _cli("serve", "--replay", str(tmp_path / "session.ttrec"), "--out", str(tmp_path / "fused.npz"))
    assert r.returncode == 0, r.stderr
    again = np.load(tmp_path / "fused.npz")
    assert np.array_equal(again["t_ns"], live["t_ns"]) and np.array_equal(again["tip_to_reference"], live["tip_to_reference"])
