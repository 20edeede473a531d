"""A PLUS sequence file, converted, replayed through the service as PlusServer would have sent it:
`tiptrack convert FILE.igs.mha --out rec.jsonl`, then `tiptrack serve --replay rec.jsonl --config
cfg.toml`. The fused tip of one tracked tool follows that tool; the summary counts its frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tiptrack.cli import main
from tiptrack.commands.serve import load_config, replay
from tiptrack.formats import recording

PLUS = Path(__file__).resolve().parents[2] / "shared" / "data" / "plus" / "TransformInterpolationTest.igs.mha"

CONFIG = """
[[sensors]]
name = "probe"
device = "ProbeToTracker"
kind = "optical"
noise_mm = 0.25
"""


@pytest.mark.skipif(not PLUS.exists(), reason=f"{PLUS} not present")
def test_a_converted_plus_file_replays_through_the_fused_pipeline(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec_path, cfg_path, out = tmp_path / "rec.jsonl", tmp_path / "cfg.toml", tmp_path / "fused.npz"
    cfg_path.write_text(CONFIG)
    assert main(["convert", str(PLUS), "--out", str(rec_path)]) == 0
    assert main(["serve", "--replay", str(rec_path), "--config", str(cfg_path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "pipeline fused" in printed and "probe" in printed, printed

    s = replay(rec_path, config=load_config(cfg_path))
    o = s["outputs"]
    rec = recording.read(rec_path)
    probe = [x for x in rec.samples if x.device == "ProbeToTracker" and x.status == "OK"]
    (probe_report,) = [r for r in s["sensors"] if r["sensor"] == "probe"]
    assert probe_report["valid"] == len(probe)
    # 10 s at 60 Hz.
    assert 590 <= len(o["t_ns"]) <= 610
    t = np.array([x.t_sensor_ns for x in probe])
    p = np.array([np.asarray(x.payload["matrix"])[:3, 3] for x in probe])
    t_out = o["t_ns"] - s["started_ns"]
    along = np.stack([np.interp(t_out, t, p[:, i]) for i in range(3)], axis=1)
    d = np.linalg.norm(o["tip_to_reference"][:, :3, 3] - along, axis=1)
    # One tool: the fused tip is its local track, within its noise of the samples.
    assert np.median(d) < 0.1 and np.percentile(d, 95) < 0.5, (np.median(d), np.percentile(d, 95))
    np.testing.assert_array_equal(np.load(out)["tip_to_reference"], o["tip_to_reference"])


def test_a_recording_without_a_configured_sensor_is_a_config_error(tmp_path: Path) -> None:
    import tiptrack as tt

    rec_path = tmp_path / "rec.jsonl"
    assert main(["simulate", "async-linear", "--seed", "1", "--out", str(rec_path)]) == 0
    # async-linear's position sensors are configured from its devices (kind "position") ...
    r = replay(rec_path)
    assert len(r["outputs"]["t_ns"]) > 100
    # ... and a configuration naming none of the recording's devices is refused, naming them.
    with pytest.raises(tt.ConfigError, match="no sensor configured; the recording has devices"):
        replay(rec_path, config={"sensors": []})
