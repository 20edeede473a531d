"""`tiptrack simulate --config-out`, then `tiptrack replay --config` and `tiptrack serve --replay
--config`: the same tip at the same output times, bit for bit (the one estimator, fed from the
recording directly and through the OpenIGTLink engine)."""

from pathlib import Path

import numpy as np
import pytest

from tiptrack.cli import main
from tiptrack.commands.serve import load_config


@pytest.mark.parametrize("method", [None, "fused"])
def test_replay_and_serve_replay_agree_bit_for_bit(tmp_path: Path, method: str | None) -> None:
    """Issue 10's commands: the default method (tiptrack), and `--method fused` on both."""
    toml = tmp_path / "nominal.toml"
    toml.write_text('name = "nominal"\nduration_s = 10.0\n[motion.random_deflections]\nper_minute = 2.0\n')
    rec, cfg, fused, npz = (tmp_path / n for n in ("rec.jsonl", "cfg.toml", "f.jsonl", "f.npz"))
    assert main(["simulate", str(toml), "--seed", "5", "--out", str(rec), "--config-out", str(cfg)]) == 0
    config = load_config(cfg)
    assert [s["kind"] for s in config["sensors"]] == ["optical", "em"]
    assert "noise_mm" not in config["sensors"][0], "datasheet figures, not the simulator's"
    # Neither names a method: both run the default, tiptrack (an em and an optical sensor).
    assert config.get("method", "tiptrack") == "tiptrack"
    pick = ["--method", method] if method else []
    assert main(["replay", str(rec), "--config", str(cfg), "--out", str(fused), *pick]) == 0
    assert main(["serve", "--replay", str(rec), "--config", str(cfg), "--out", str(npz), *pick]) == 0
    import json

    assert json.loads(fused.read_text().splitlines()[0])["method"] == (method or "tiptrack")
    lines = fused.read_text().splitlines()[1:]
    offline = [json.loads(x) for x in lines]
    live = np.load(npz)
    t0 = int(live["started_ns"]) if "started_ns" in live else 1_700_000_000_000_000_000
    assert len(offline) == len(live["t_ns"]) > 400
    for k, o in enumerate(offline):
        assert o["t_ns"] == int(live["t_ns"][k]) - t0
        assert o["tip_mm"] == [float(v) for v in live["tip_to_reference"][k, :3, 3]], k
        assert o["cov_mm2"] == [[float(v) for v in row] for row in live["position_cov"][k]], k


def test_serve_streams_the_em_correction_in_the_em_sensors_status(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    """`method = "tiptrack"`: the em sensor's status carries the bias learned at its shaft coil and
    the correction applied at the tip coil with its covariance (issue 12, "Live")."""
    import json

    toml = tmp_path / "distortion.toml"
    toml.write_text('name = "d"\nduration_s = 10.0\n[distortion]\nstatic_rms_mm = 2.0\n')
    rec, cfg = tmp_path / "rec.jsonl", tmp_path / "cfg.toml"
    assert main(["simulate", str(toml), "--seed", "3", "--out", str(rec), "--config-out", str(cfg)]) == 0
    cfg.write_text(cfg.read_text().replace('method = "fused"', 'method = "tiptrack"'))
    assert 'method = "tiptrack"' in cfg.read_text()
    capsys.readouterr()
    assert main(["serve", "--replay", str(rec), "--config", str(cfg), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["pipeline"] == "tiptrack"
    em = [r for r in s["sensors"] if r["sensor"] == "em2"][0]
    e = em["em_correction"]
    assert e["method"] == "tiptrack" and e["sensor"] == "em2" and e["frames"] > 100, e
    cov = np.asarray(e["tip_bias_cov"])
    assert np.all(np.isfinite(e["tip_bias_mm"])) and np.all(np.linalg.eigvalsh(cov) > 0), e
    assert "em_correction" not in [r for r in s["sensors"] if r["sensor"] == "optical"][0]
