"""`tiptrack serve` as a user runs it: Ctrl-C (SIGINT) and SIGTERM (`kill`, systemd, docker stop)
end a recording run cleanly (summary printed, end record written), tiptrack is the default method (the scenario has an em and an optical
sensor), and `--replay` reproduces the
run's outputs bit for bit (`--pipeline interim` replays the same input through the other one)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_ends_cleanly_and_replay_matches(tmp_path, sig) -> None:  # type: ignore[no-untyped-def]
    rec, live, again = tmp_path / "run.ttrec", tmp_path / "live.npz", tmp_path / "replay.npz"
    cmd = [sys.executable, "-m", "tiptrack.cli", "serve", "--scenario", "nominal", "--listen", "127.0.0.1:0",
           "--record", str(rec), "--out", str(live)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # Interrupt only once the service is up (a loaded machine can take seconds to import
        # and start it), then let it run a while so that there is something to replay.
        err_lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = p.stderr.readline()  # type: ignore[union-attr]
            if not line:
                break
            err_lines.append(line)
            if "listening on" in line:
                break
        assert any("listening on" in x for x in err_lines), "".join(err_lines)
        time.sleep(1.5)
        p.send_signal(sig)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    err = "".join(err_lines) + err
    assert p.returncode == 0, err
    assert "fused outputs" in out and "recorded" in out, out
    assert "pipeline tiptrack" in out, "tiptrack is the default with an em and an optical sensor"

    r = subprocess.run([sys.executable, "-m", "tiptrack.cli", "serve", "--replay", str(rec), "--out", str(again),
                        "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert '"clean_end": true' in r.stdout
    assert '"recorded_pipeline": "tiptrack"' in r.stdout and '"pipeline": "tiptrack"' in r.stdout
    a, b = np.load(live), np.load(again)
    assert len(a["t_ns"]) > 30
    for key in ("t_ns", "tip_to_reference", "position_cov"):
        assert a[key].tobytes() == b[key].tobytes(), key

    r = subprocess.run([sys.executable, "-m", "tiptrack.cli", "serve", "--replay", str(rec), "--pipeline", "interim",
                        "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert '"pipeline": "interim"' in r.stdout
