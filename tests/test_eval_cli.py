"""tiptrack simulate → replay → evaluate, and montecarlo: the CLI over the evaluation engine.

Short scenarios (a built-in one with a shorter duration, written as a TOML file) keep each test
to a few seconds; the statistics that need many runs are checked in crates/tiptrack-eval/tests.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

import tiptrack as tt
from tiptrack import _tiptrack as native
from tiptrack.cli import main
from tiptrack.formats import recording


def short_scenario(tmp_path: Path, name: str, duration_s: float) -> Path:
    """A built-in scenario, every default resolved, with a shorter run, as a TOML file."""
    _, _, text = native.scenario_info(name)
    head, sep, tables = text.partition("\n[")  # top-level keys come before the first table
    head, n = re.subn(r"(?m)^duration_s = .*$", f"duration_s = {duration_s}", head)
    assert n == 1
    text = head + sep + tables
    path = tmp_path / f"{name}-short.toml"
    path.write_text(text)
    return path


def test_simulate_list_and_toml(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--list"]) == 0
    listed = capsys.readouterr().out
    for name in ("nominal", "async-linear", "occlusion", "or-hard"):
        assert re.search(rf"(?m)^{re.escape(name)}\s", listed)
    toml = short_scenario(tmp_path, "nominal", 3.0)
    out = tmp_path / "rec.jsonl"
    assert main(["simulate", str(toml), "--seed", "4", "--out", str(out)]) == 0
    rec = recording.read(out)
    assert rec.header.seed == 4 and rec.header.scenario["duration_s"] == 3.0
    assert {d.device for d in rec.header.devices} >= {"StylusToOpticalTracker", "EM2ToEmTracker"}
    arrays = native.simulate(str(toml), 4)
    assert len(arrays["truth_t_ns"]) == len(rec.truth)
    assert arrays["samples"]["EM2ToEmTracker"]["matrix"].shape[1:] == (4, 4)


def test_round_trip_gives_the_montecarlo_numbers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    toml = short_scenario(tmp_path, "ultrasound", 8.0)
    rec, fused = tmp_path / "rec.jsonl", tmp_path / "fused.jsonl"
    assert main(["simulate", str(toml), "--seed", "9", "--out", str(rec)]) == 0
    assert main(["montecarlo", str(toml), "--runs", "1", "--seed", "9", "--workers", "1", "--json"]) == 0
    mc = json.loads(capsys.readouterr().out.splitlines()[-1])
    # Every method replays to its Monte Carlo numbers; the oracle is a yardstick (tiptrack on the
    # recording with the true distortion taken off: it reads the truth), not a method to replay.
    assert "oracle" in mc["methods"] and "tiptrack" in mc["methods"]
    for method in [m for m in mc["methods"] if m != "oracle"]:
        assert main(["replay", str(rec), "--method", method, "--out", str(fused)]) == 0
        capsys.readouterr()
        assert main(["evaluate", str(fused), "--truth", str(rec), "--json"]) == 0
        ev = json.loads(capsys.readouterr().out)
        assert ev["method"] == method
        for key in ("tip_rmse_mm", "tip_rmse_occluded_mm", "tip_p95_mm", "tip_max_mm", "anees", "anees_band", "nees_batch", "nees_batch_band", "nees_consistent",
                    "heading_rmse_deg", "heading_rmse_occluded_deg", "orientation_anees", "orientation_anees_band"):
            assert ev[key] == mc["methods"][method][key], (method, key)
    # The limit is the centralized filter on the same recording.
    assert ev["limit"]["centralized"]["tip_rmse_mm"] == mc["methods"]["centralized"]["tip_rmse_mm"]
    assert len(ev["over_time"]["err_mm"]) == ev["n"]


def test_montecarlo_json_is_exact_and_deterministic(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    toml = short_scenario(tmp_path, "async-linear", 4.0)
    outs = []
    for workers in ("1", "2"):
        assert main(["montecarlo", str(toml), "--runs", "3", "--seed", "5", "--workers", workers, "--json"]) == 0
        outs.append(capsys.readouterr().out)
    assert outs[0] == outs[1]
    r = json.loads(outs[0])
    assert set(r) == {"scenario", "runs", "methods"} and r["runs"] == 3
    # No EM or optical tracker in async-linear: those baselines are not applicable.
    assert list(r["methods"]) == ["fused", "fused_independent", "fused_ci", "centralized"]
    for m in r["methods"].values():
        assert set(m) == {"tip_rmse_mm", "tip_rmse_occluded_mm", "tip_p95_mm", "tip_max_mm", "anees", "anees_band", "nees_batch", "nees_batch_band", "nees_consistent",
                          "heading_rmse_deg", "heading_rmse_occluded_deg", "orientation_anees", "orientation_anees_band"}
        # A point has no axis: nothing to score there.
        assert m["heading_rmse_deg"] is None and m["orientation_anees"] is None
        assert m["anees_band"] == pytest.approx(list(tt.average_chi2_band(3, 3)))
        # The batch-means band is around the 3 degrees of freedom, and its verdict matches it.
        lo, hi = m["nees_batch_band"]
        assert lo < 3.0 < hi and m["nees_consistent"] == (lo <= m["nees_batch"] <= hi)


def test_progress_callback_and_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    toml = short_scenario(tmp_path, "async-linear", 3.0)
    seen: list[tuple[int, int]] = []
    r = native.montecarlo(str(toml), 4, 1, workers=2, progress=lambda d, n: seen.append((d, n)))
    assert sorted(seen) == [(k, 4) for k in range(1, 5)]
    assert r["pcrlb_rmse_mm"] is not None and r["pcrlb_rmse_mm"] <= r["methods"]["centralized"]["tip_rmse_mm"] * 1.2
    assert main(["montecarlo", str(toml), "--runs", "2"]) == 0
    captured = capsys.readouterr()
    assert "PCRLB" in captured.out and "fused_independent" in captured.out
    assert "2/2 runs" in captured.err  # the progress bar


def test_bad_input_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    toml = short_scenario(tmp_path, "async-linear", 2.0)
    rec = tmp_path / "rec.jsonl"
    native.simulate(str(toml), 1, str(rec))
    with pytest.raises(tt.ConfigError, match="kalman.*known: em_raw"):
        native.replay(str(rec), "kalman")
    with pytest.raises(tt.InvalidInputError, match="em_raw needs device EM2ToEmTracker"):
        native.replay(str(rec), "em_raw")
    with pytest.raises(tt.ConfigError, match="unknown built-in scenario"):
        native.montecarlo("no-such-room", 1, 1)
    with pytest.raises(FileNotFoundError):
        native.replay(str(tmp_path / "missing.jsonl"), "fused")
    with pytest.raises(tt.InvalidInputError, match="tiptrack-fused"):
        native.evaluate(str(rec), str(rec))  # a recording is not a fused track
    assert main(["replay", str(rec), "--method", "optical_rigid", "--out", str(tmp_path / "f.jsonl")]) == 2
    assert "StylusToOpticalTracker" in capsys.readouterr().err


def test_report_writes_index_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    toml = short_scenario(tmp_path, "occlusion", 6.0)
    out = tmp_path / "report"
    assert main(["montecarlo", str(toml), "--runs", "2", "--report", str(out)]) == 0
    index = (out / "index.html").read_text()
    for png in ("error_vs_time.png", "error_histogram.png", "anees.png", "path3d.png"):
        assert png in index
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "optical_rigid" in index


def test_replay_finds_the_clocks_live(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # or-hard's EM clock runs 80 ms ahead of the optical tracker's; 20 s hold enough motion.
    toml = short_scenario(tmp_path, "or-hard", 20.0)
    rec, out = tmp_path / "rec.jsonl", tmp_path / "fused.jsonl"
    assert main(["simulate", str(toml), "--seed", "2", "--out", str(rec)]) == 0
    assert main(["replay", str(rec), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert re.search(r"clock of em2: offset \+\d+\.\d\d ± \d\.\d\d ms, drift [+-]\d+ ± \d+ ppm \(converged", printed), printed
    header = json.loads(out.read_text().splitlines()[0])
    assert header["clocks"] == "online"
    em = next(c for c in header["clocks_found"] if c["sensor"] == "em2")
    assert em["converged"] and abs(em["offset_ms"] - 80.0) <= 4 * em["offset_sd_ms"] + 20e-6 * 20e3
    assert main(["evaluate", str(out), "--truth", str(rec)]) == 0
    evaluated = capsys.readouterr().out
    assert re.search(r"clock of em2 found live: error [+-]\d+\.\d\d ms against σ \d\.\d\d ms \(\d+\.\d σ\)", evaluated), evaluated
    err = next(c for c in native.evaluate(str(out), str(rec))["clock_errors"] if c["sensor"] == "em2")
    assert abs(err["offset_err_ms"]) <= 4 * err["offset_sd_ms"]
    # The same recording with the true clocks, and with none: the header says which.
    known = native.replay(str(rec), "fused", clocks="truth")
    assert known["clocks"] == "truth" and known["clocks_found"] == []
    with pytest.raises(tt.ConfigError, match='unknown clocks "lucky"; known: online'):
        native.replay(str(rec), "fused", clocks="lucky")


def test_montecarlo_scores_the_clocks_found(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    toml = short_scenario(tmp_path, "or-hard", 20.0)
    assert main(["montecarlo", str(toml), "--runs", "2", "--workers", "1"]) == 0
    table = capsys.readouterr().out
    assert re.search(r"clock of em2: offset error RMS \d+\.\d\d ms \(σ stated \d+\.\d\d\).*converged in \d/2 runs", table), table
    r = native.montecarlo(str(toml), 2, 1)
    em = next(c for c in r["clocks_found"] if c["sensor"] == "em2")
    assert set(em) == {"sensor", "runs", "converged_runs", "converged_quickly_runs", "offset_rmse_ms", "offset_sd_ms", "drift_rmse_ppm", "drift_sd_ppm",
                       "offset_nees", "drift_nees", "band"}
    assert em["runs"] == 2 and em["offset_rmse_ms"] < 10.0
    assert native.montecarlo(str(toml), 1, 1, clocks="truth")["clocks_found"] == []
