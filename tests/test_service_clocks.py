"""tiptrack serve's clock and input settings from Python: contradictory clock settings are a
ConfigError naming the key; pyigtl's PositionMessage (not the spec's POSITION) is counted as
malformed while the TRANSFORMs of the same tool keep being fused. Loopback only, seconds."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from tiptrack import ConfigError
from tiptrack.commands.serve import serve

OPTICAL = {"name": "optical", "device": "StylusToTracker", "kind": "optical"}
EM = {"name": "em2", "device": "EM2ToEmTracker", "kind": "em"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def quick(sensors: list[dict], **top: object) -> dict:
    return serve({"connect": ["127.0.0.1:9"], "listen": "127.0.0.1:0", "log": False, "sensors": sensors, **top},
                 duration_s=0.2)


def test_contradictory_clocks_are_config_errors_naming_the_key() -> None:
    with pytest.raises(ConfigError, match=r"sensors\[1\]\.clock_drift_ppm"):
        quick([OPTICAL, {**EM, "clock": "online", "clock_offset_ms": 80.0, "clock_drift_ppm": 20.0}])
    with pytest.raises(ConfigError, match=r"sensors\[1\]\.clock_offset_sd_ms"):
        quick([OPTICAL, {**EM, "clock_offset_ms": 80.0, "clock_offset_sd_ms": 10.0}])  # configured
    with pytest.raises(ConfigError, match=r"sensors\[1\]\.clock_offset_sd_ms.*calibrate temporal"):
        quick([OPTICAL, {**EM, "clock": "online", "clock_offset_sd_ms": 5000.0}])
    with pytest.raises(ConfigError, match=r"sensors\[0\]\.clock\b"):
        quick([{**OPTICAL, "clock": "online"}, EM])
    with pytest.raises(ConfigError, match="clock_reference"):
        quick([{**EM, "clock": "online"}])
    with pytest.raises(ConfigError, match="clock_reference"):
        quick([OPTICAL, EM], clock_reference="polaris")
    with pytest.raises(ConfigError, match=r"sensors\[1\]\.clock_via_offset_mm"):
        quick([OPTICAL, {**EM, "clock_via": "EM0ToEmTracker"}])
    with pytest.raises(ConfigError, match=r"sensors\[1\]\.clock_axis.*unit vector.*length 2"):
        quick([OPTICAL, {**EM, "clock_axis": [0.0, 0.0, 2.0]}])
    with pytest.raises(ConfigError, match=r"sensors\[0\]\.clock_axis.*em sensor"):
        quick([{**OPTICAL, "clock_axis": [0.0, 0.0, 1.0]}, EM])
    # The defaults: EM online against the optical sensor; a given offset is configured.
    s = quick([OPTICAL, EM])
    assert [r["clock"]["source"] for r in s["sensors"]] == ["configured", "online"]
    assert "streams" not in s["sensors"][1]["clock"]  # one stream: nothing to list
    # Read from the coil's axis too: each stream's own estimate is reported (here still the prior).
    c = quick([OPTICAL, {**EM, "clock_axis": [0.0, 0.0, 1.0]}])["sensors"][1]["clock"]
    assert [x["name"] for x in c["streams"]] == ["em2", "em2 axis"]
    # (the prior 0 ± 100 ms as the bank of hypotheses holds it: ± 99.0)
    assert all(x["offset_sd_ms"] == pytest.approx(100.0, rel=0.02) and not x["converged"] for x in c["streams"])
    assert s["sensors"][1]["clock"]["reference"] == "optical"
    s = quick([OPTICAL, {**EM, "clock_offset_ms": 80.0}])
    assert s["sensors"][1]["clock"] == {"source": "configured", "offset_ms": 80.0}
    # Online with an offset: the search starts there (no motion yet: the offset is the start's).
    s = quick([OPTICAL, {**EM, "clock": "online", "clock_offset_ms": 700.0, "clock_offset_sd_ms": 15.0}])
    c = s["sensors"][1]["clock"]
    assert c["source"] == "online" and c["offset_ms"] == pytest.approx(700.0) and c["offset_sd_ms"] == pytest.approx(15.0, rel=1e-3)


def test_pyigtl_position_message_is_counted_malformed_and_transforms_go_on() -> None:
    pyigtl = pytest.importorskip("pyigtl")
    up = free_port()
    server = pyigtl.OpenIGTLinkServer(port=up, local_server=True)
    cfg = {"connect": [f"127.0.0.1:{up}"], "listen": f"127.0.0.1:{free_port()}", "log": False,
           "sensors": [{**OPTICAL, "noise_mm": 0.1, "stale_timeout_ms": 300}]}
    out: dict = {}
    t = threading.Thread(target=lambda: out.update(s=serve(cfg, duration_s=2.0, keep_outputs=True)), daemon=True)
    t.start()
    try:
        deadline = time.monotonic() + 3
        while not server.is_connected() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert server.is_connected()
        n = 20
        for k in range(n):
            mat = np.eye(4)
            mat[:3, 3] = [10.0 + k, 20.0, 30.0]
            server.send_message(pyigtl.TransformMessage(mat, device_name="StylusToTracker", timestamp=time.time()),
                                wait=True)
            # pyigtl writes POINT-style 152-byte items under the type POSITION (not its 28 bytes).
            pos = pyigtl.PositionMessage([10.0 + k, 20.0, 30.0], [0.0, 0.0, 0.0, 1.0], device_name="StylusToTracker",
                                         timestamp=time.time())
            server.send_message(pos, wait=True)
            time.sleep(0.02)
    finally:
        t.join(10)
        server.stop()
    assert not t.is_alive()
    optical = out["s"]["sensors"][0]
    assert (optical["valid"], optical["malformed"]) == (n, n), optical
    assert len(out["s"]["outputs"]["t_ns"]) > 10


def test_serve_fuses_the_simulated_acoustic_box_and_reports_its_scale_and_clock() -> None:
    """``serve --scenario acoustic``: the stand-in plays the ranges as SENSOR messages (mm, NaN for a
    blocked path); every one is taken, the speed-of-sound scale is found within 3 % of 1 (the
    session's is within ±4.5 %, 3σ) and the box's clock is found online against the optical."""
    from tiptrack.commands.serve import scenario_config

    cfg = scenario_config("acoustic", seed=3)
    cfg.update(listen="127.0.0.1:0", log=False, method="acoustic_only")
    s = serve(cfg, duration_s=4.0, scenario="acoustic", seed=3, keep_outputs=True)
    a = next(r for r in s["sensors"] if r["sensor"] == "acoustic")
    assert a["valid"] == a["received"] > 60 and a["malformed"] == 0, a
    ranges = a["estimator"]["acoustic"]
    assert abs(ranges["scale"] - 1.0) < 0.045 and ranges["scale_sd"] < 0.01, ranges
    assert a["clock"]["source"] == "online" and a["clock"]["reference"] == "optical", a["clock"]
    assert len(s["outputs"]["t_ns"]) > 100
    # With a config error it is the key that is named: three beacons cannot fix the tip.
    three = {"name": "acoustic", "device": "AcousticRanges", "kind": "acoustic",
             "beacons_mm": [[-150, -150, -100], [150, -150, -120], [0, 170, -90]]}
    with pytest.raises(ConfigError, match="beacons_mm"):
        quick([OPTICAL, three])
