"""Interop with the official OpenIGTLink C++ library (Debian libopenigtlink-dev): tests/cpp/peer.cxx
is built with cmake into a temp dir; it receives our TipToReference (the library checks the CRC)
and, as a PlusServer, feeds tiptrack serve. Skipped only when the library is not installed
(CI installs it in .ci/run)."""

from __future__ import annotations

import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tiptrack.commands.serve import scenario_config, serve

HERE = Path(__file__).parent / "cpp"
IGTL_CONFIG = Path("/usr/lib/openigtlink/OpenIGTLinkConfig.cmake")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def peer(tmp_path_factory) -> Path:  # type: ignore[no-untyped-def]
    if not IGTL_CONFIG.exists() and subprocess.run(["dpkg", "-s", "libopenigtlink-dev"], capture_output=True).returncode:
        pytest.skip("OpenIGTLink C++ library not installed: apt-get install -y libopenigtlink-dev")
    if shutil.which("cmake") is None or shutil.which("g++") is None:
        pytest.skip("cmake and g++ are needed to build the C++ peer")
    build = tmp_path_factory.mktemp("cpp-peer")
    for cmd in (["cmake", "-S", str(HERE), "-B", str(build), "-DCMAKE_BUILD_TYPE=Release"],
                ["cmake", "--build", str(build)]):
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, f"{' '.join(cmd)} failed:\n{r.stdout}\n{r.stderr}"
    return build / "peer"


def test_cpp_client_receives_tip_to_reference(peer: Path) -> None:
    port = free_port()
    cfg = scenario_config("nominal", seed=4)
    cfg.update(listen=f"127.0.0.1:{port}", log=False)
    out: dict = {}
    t = threading.Thread(target=lambda: out.update(s=serve(cfg, duration_s=3.0, scenario="nominal", seed=4)),
                         daemon=True)
    t.start()
    r = None
    for _ in range(50):  # the service binds within milliseconds; retry until it listens
        r = subprocess.run([str(peer), "client", "127.0.0.1", str(port), "30"], capture_output=True, text=True,
                           timeout=10)
        if "cannot connect" not in r.stderr:
            break
        time.sleep(0.05)
    t.join(10)
    assert r is not None and r.returncode == 0, r.stderr
    lines = [ln.split() for ln in r.stdout.splitlines() if ln.startswith("RECV TipToReference ")]
    assert len(lines) == 30
    vals = np.array([[float(v) for v in ln[4:]] for ln in lines])
    assert np.all(np.isfinite(vals))
    rot = vals[:, :9].reshape(-1, 3, 3)  # column-major R11 R21 R31 ...: rows of rot are columns
    assert np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-4)
    stamps = [int(ln[2]) + int(ln[3]) / 2**32 for ln in lines]
    assert all(b > a for a, b in zip(stamps, stamps[1:])), "one output per tick, increasing times"
    s = out["s"]
    assert s["clients"]["accepted"] >= 1
    # The peer sent 3 TRANSFORMs back; the client is taken, counted, and closes cleanly.
    assert any(c["received"] == 3 for c in s["clients"]["finished"] + s["clients"]["connected"])


def test_cpp_server_feeds_serve(peer: Path) -> None:
    up = free_port()
    proc = subprocess.Popen([str(peer), "server", str(up), "150"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().startswith("LISTENING")
        cfg = {
            "connect": [f"127.0.0.1:{up}"],
            "listen": "127.0.0.1:0",
            "log": False,
            "sensors": [{"name": "optical", "device": "StylusToTracker", "kind": "optical",
                         "tip_offset_mm": [0.0, 0.0, 100.0], "noise_mm": 0.1}],
        }
        s = serve(cfg, duration_s=2.5, keep_outputs=True)
    finally:
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "SENT 150" in out
    optical = s["sensors"][0]
    assert optical["received"] == 150 and optical["valid"] == 150
    assert optical["bad_crc"] == 0 and optical["malformed"] == 0, "the library's CRC-64 matches ours"
    o = s["outputs"]
    assert len(o["t_ns"]) > 30
    assert np.allclose(o["tip_to_reference"][:, 1:3, 3], [20.0, 130.0], atol=0.5)
    # Timestamps from the library's igtl::TimeStamp (UTC) against our reference clock (UTC).
    assert abs(optical["clock_offset_plus_latency_min_ms"]) < 1000


@pytest.mark.parametrize("mode", ["ranges", "ndranges"])
def test_cpp_sensor_ranges_feed_an_acoustic_sensor(peer: Path, mode: str) -> None:
    """The library's SENSOR (its packed milli·metre unit, igtl::Unit), or its NDARRAY (float32, one
    value per beacon, mm), read as ranges: every message taken, and the acoustic track at the point
    the C++ peer measured from."""
    up = free_port()
    proc = subprocess.Popen([str(peer), mode, str(up), "40"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().startswith("LISTENING")
        cfg = {
            "connect": [f"127.0.0.1:{up}"],
            "listen": "127.0.0.1:0",
            "log": False,
            "method": "acoustic_only",
            "sensors": [{"name": "acoustic", "device": "AcousticRanges", "kind": "acoustic",
                         "beacons_mm": [[-150, -150, -100], [150, -150, -120], [0, 170, -90], [20, 10, 150]]}],
        }
        s = serve(cfg, duration_s=2.8, keep_outputs=True)
    finally:
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "SENT 40" in out
    acoustic = s["sensors"][0]
    assert acoustic["received"] == 40 and acoustic["valid"] == 40, acoustic
    assert acoustic["malformed"] == 0 and acoustic.get("wrong_unit", 0) == 0, acoustic
    o = s["outputs"]
    assert len(o["t_ns"]) > 20
    assert np.allclose(o["tip_to_reference"][-1, :3, 3], [10.0, 20.0, 30.0], atol=0.05)
