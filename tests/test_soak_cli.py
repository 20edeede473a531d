"""`tiptrack soak` as a user runs it, in small (CI; the hour-long run's figures are in
docs/reliability.md): the summary is printed, soak.json has the report's keys, nothing sent is
missing from the recording, the replay is bit-exact, the plot is written and the recording removed."""

from __future__ import annotations

import json
import subprocess
import sys


def test_short_soak_reports_and_checks(tmp_path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "soak"
    cmd = [sys.executable, "-m", "tiptrack.cli", "soak", "--minutes", "0.1", "--row-seconds", "2", "--tool-hz", "200",
           "--out", str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "bit-exact" in p.stdout and "lost 0" in p.stdout, p.stdout
    r = json.loads((out / "soak.json").read_text())
    for key in ("rss_growth_mb", "lost", "refused", "replay_bit_exact", "p99_latency_us_max"):
        assert key in r, key
    assert r["lost"] == 0 and r["in_flight_at_stop"] == 0 and r["sent"] == r["frames_recorded"] > 1000
    assert r["replay_bit_exact"] and r["replay_outputs"] == r["outputs_sent"] > 0
    assert len(r["tools"]) == 4 and len(r["outputs_received"]) == 2
    assert len(r["rows"]) >= 3
    assert (out / "soak.png").stat().st_size > 1000
    assert not (out / "soak.ttrec").exists(), "the recording is removed after its check"


def test_bad_rate_is_refused() -> None:
    p = subprocess.run([sys.executable, "-m", "tiptrack.cli", "soak", "--tool-hz", "fast"], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and "--tool-hz" in p.stderr
