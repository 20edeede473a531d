"""tiptrack serve against pyigtl over loopback: a pyigtl client receives our TipToReference, and a
pyigtl server feeds our serve client (with TransformStatus metadata); recording + replay is
bit-exact. Every test ends on its own within seconds."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

pyigtl = pytest.importorskip("pyigtl")

from tiptrack.commands.serve import replay, scenario_config, serve  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_in_thread(fn, *args, **kwargs):  # type: ignore[no-untyped-def]
    out: dict = {}

    def target() -> None:
        try:
            out["result"] = fn(*args, **kwargs)
        except BaseException as e:  # noqa: BLE001 - re-raised in the test thread
            out["error"] = e

    t = threading.Thread(target=target, daemon=True)
    t.start()
    return t, out


def test_pyigtl_client_receives_tip_to_reference() -> None:
    port = free_port()
    cfg = scenario_config("nominal", seed=2)
    cfg.update(listen=f"127.0.0.1:{port}", log=False)
    t, out = run_in_thread(serve, cfg, duration_s=3.0, scenario="nominal", seed=2)
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
    try:
        msgs = []
        deadline = time.monotonic() + 2.5
        while len(msgs) < 5 and time.monotonic() < deadline:
            m = client.wait_for_message("TipToReference", timeout=0.5)
            if m is not None:
                msgs.append(m)
    finally:
        client.stop()
    t.join(10)
    assert not t.is_alive(), "serve must end by its duration"
    if "error" in out:
        raise out["error"]
    assert len(msgs) >= 5, f"pyigtl got {len(msgs)} TipToReference"
    m = np.asarray(msgs[-1].matrix)
    assert m.shape == (4, 4) and np.all(np.isfinite(m))
    r = m[:3, :3]
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-4), "float32 rotation stays orthonormal"
    assert abs(msgs[-1].timestamp - time.time()) < 10, "timestamp is the output time (UTC)"
    s = out["result"]
    assert s["ticks"] > 100 and s["outputs_sent"] > 50
    assert s["clients"]["accepted"] >= 1


def test_pyigtl_server_feeds_serve_and_replay_is_bit_exact(tmp_path) -> None:  # type: ignore[no-untyped-def]
    up = free_port()
    down = free_port()
    server = pyigtl.OpenIGTLinkServer(port=up, local_server=True)
    record = tmp_path / "pyigtl.ttrec"
    cfg = {
        "connect": [f"127.0.0.1:{up}"],
        "listen": f"127.0.0.1:{down}",
        "record": str(record),
        "log": False,
        "sensors": [{"name": "optical", "device": "StylusToTracker", "kind": "optical",
                     "tip_offset_mm": [0.0, 0.0, 100.0], "noise_mm": 0.1, "stale_timeout_ms": 300}],
    }
    t, out = run_in_thread(serve, cfg, duration_s=2.5, keep_outputs=True)
    try:
        deadline = time.monotonic() + 3
        while not server.is_connected() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert server.is_connected(), "serve connected to the pyigtl server"
        sent = invalid = 0
        t0 = time.time()
        while time.time() - t0 < 1.2:
            k = sent + invalid
            mat = np.eye(4)
            mat[:3, 3] = [10.0 + 0.2 * k, 20.0, 30.0]
            msg = pyigtl.TransformMessage(mat, device_name="StylusToTracker", timestamp=time.time())
            if k % 10 == 9:  # PLUS-style status metadata needs header version 2
                msg.header_version = 2
                msg.metadata = {"TransformStatus": "OUT_OF_VIEW"}
                invalid += 1
            else:
                sent += 1
            server.send_message(msg, wait=True)
            time.sleep(0.02)
    finally:
        t.join(10)
        server.stop()
    assert not t.is_alive()
    if "error" in out:
        raise out["error"]
    s = out["result"]
    optical = s["sensors"][0]
    assert optical["received"] == sent + invalid
    assert optical["invalid_status"] == invalid and optical["bad_crc"] == 0 and optical["malformed"] == 0
    o = s["outputs"]
    assert len(o["t_ns"]) > 20
    # The tip is the transform applied to the tip offset: z = 30 + 100.
    assert np.allclose(o["tip_to_reference"][:, 2, 3], 130.0, atol=1.0)
    assert np.all(o["position_cov"][:, 0, 0] > 0)

    r = replay(record)
    assert r["clean_end"] and r["torn_tail_bytes"] is None
    assert r["ticks"] == s["ticks"]
    for key in ("t_ns", "tip_to_reference", "position_cov"):
        a, b = np.ascontiguousarray(o[key]), np.ascontiguousarray(r["outputs"][key])
        assert a.shape == b.shape and a.tobytes() == b.tobytes(), key
