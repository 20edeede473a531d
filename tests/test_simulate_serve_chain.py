"""simulate → serve → a client, on one machine, as three commands (issue: PlusServer stand-in):
`tiptrack simulate nominal --igtl-serve` plays PlusServer, `tiptrack serve --scenario nominal
--connect` fuses its stream, and a pyigtl client (Slicer's place) receives TipToReference and the
EM sensor's status, whose clock offset (30 ms in the scenario, not given to serve) is found live.
Loopback only; every process ends by its --duration."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

pyigtl = pytest.importorskip("pyigtl")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_simulate_serve_client_chain() -> None:
    plus, slicer = free_port(), free_port()
    cli = [sys.executable, "-m", "tiptrack.cli"]
    sim = subprocess.Popen(cli + ["simulate", "nominal", "--igtl-serve", f"127.0.0.1:{plus}", "--realtime", "--truth",
                                  "--duration", "26"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)
    srv = subprocess.Popen(cli + ["serve", "--scenario", "nominal", "--connect", f"127.0.0.1:{plus}",
                                  "--listen", f"127.0.0.1:{slicer}", "--duration", "22", "--json"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(1.0)
        client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=slicer)
        msgs = []
        deadline = time.monotonic() + 3.0
        while len(msgs) < 5 and time.monotonic() < deadline:
            m = client.wait_for_message("TipToReference", timeout=0.5)
            if m is not None:
                msgs.append(m)
        # The EM status (2 Hz) until its clock has converged or serve ends (22 s of the stream:
        # with the datasheet noise figures the clock needs ~5 s of motion; 11 s of nominal held
        # 3.5 s of it, σ 2.18 ms, not yet converged).
        em: dict = {}
        deadline = time.monotonic() + 21.0
        while not em.get("clock", {}).get("converged") and time.monotonic() < deadline:
            m = client.wait_for_message("em2Status", timeout=0.6)
            if m is not None:
                em = json.loads(m.string)
        client.stop()
        out, err = srv.communicate(timeout=30)
    finally:
        for p in (srv, sim):
            if p.poll() is None:
                p.kill()
        sim.communicate(timeout=30)
    assert srv.returncode == 0, err
    assert len(msgs) >= 5, f"the client got {len(msgs)} TipToReference; serve said: {err[-500:]}"
    assert np.all(np.isfinite(np.asarray(msgs[-1].matrix)))
    summary = json.loads(out)
    assert summary["pipeline"] == "tiptrack", "the default with an em and an optical sensor"
    assert summary["outputs_sent"] > 50, summary
    # Found, not configured: nominal's EM clock runs 30 ms ahead with 20 ppm of drift (≤ 0.2 ms
    # in these seconds); the offset must be within 4σ of that once converged (σ ≤ 2 ms).
    clock = em["clock"]
    assert clock["source"] == "online" and clock["reference"] == "optical", em
    assert clock["converged"], f"EM clock not found within the run: {clock}"
    assert abs(clock["offset_ms"] - 30.0) <= 4 * clock["offset_sd_ms"] + 0.2, clock
    assert len(em["bias_mm"]) == 3 and em["bias_norm_mm"] >= 0, em
