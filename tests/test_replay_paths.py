"""One replay path (issue 19, item 6): `tiptrack replay FILE [--config F] --method M --out OUT`
takes a simulator recording and a converted PLUS file alike, and writes .jsonl, .npz or a PLUS
.igs.mha (for Slicer's Sequences module) by the suffix of OUT; the three hold the same track, and
formats/plus.py reads the .igs.mha back to the .npz's tip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from test_replay_recording import CONFIG, PLUS  # the same PLUS file and its one-sensor configuration

from tiptrack.cli import main
from tiptrack.formats import plus


def replay_all(rec: Path, tmp: Path, extra: list[str]) -> dict[str, Path]:
    """Replay `rec` once per output kind; the paths written."""
    outs = {k: tmp / f"fused.{k}" for k in ("jsonl", "npz", "igs.mha")}
    for out in outs.values():
        assert main(["replay", str(rec), "--method", "fused", "--out", str(out), *extra]) == 0
    return outs


def check_same_track(outs: dict[str, Path]) -> int:
    """The three files hold one track: times, tip and covariance equal bit for bit; returns n."""
    lines = outs["jsonl"].read_text().splitlines()
    head, rows = json.loads(lines[0]), [json.loads(x) for x in lines[1:]]
    assert head["method"] == "fused"
    t = np.array([r["t_ns"] for r in rows], dtype=np.int64)
    tip = np.array([r["tip_mm"] for r in rows])
    cov = np.array([r["cov_mm2"] for r in rows])

    a = np.load(outs["npz"])
    assert sorted(a.files) == ["axis_cov", "position_cov", "rotation_cov", "status", "t_ns", "tip_axis", "tip_to_reference"]
    np.testing.assert_array_equal(a["t_ns"], t)
    # The tip's axis as the jsonl has it (a unit vector), its covariance and the rotation's where the
    # orientation is tracked (issue 14: fused gives the tracked tool's), as the jsonl has them.
    np.testing.assert_array_equal(a["tip_axis"], np.array([r["heading"] for r in rows]))
    assert np.allclose(np.linalg.norm(a["tip_axis"], axis=1), 1.0)
    tracked = np.isfinite(a["rotation_cov"]).all(axis=(1, 2))
    assert tracked.mean() > 0.5 and (np.isfinite(a["axis_cov"]).all(axis=(1, 2)) == tracked).all()
    for k in np.flatnonzero(tracked)[:50]:
        np.testing.assert_array_equal(a["rotation_cov"][k], rows[k]["rotation_cov"])
        assert np.all(np.linalg.eigvalsh(a["rotation_cov"][k]) > 0)
    np.testing.assert_array_equal(a["tip_to_reference"][:, :3, 3], tip)
    np.testing.assert_array_equal(a["position_cov"], cov)
    assert set(a["status"]) <= {"OK", "INVALID"} and (a["status"] == "OK").any()

    seq = plus.read(outs["igs.mha"])
    assert list(seq.transforms) == [plus.TIP_TRANSFORM]
    np.testing.assert_array_equal(seq.timestamps_ns, t)
    np.testing.assert_array_equal(seq.statuses[plus.TIP_TRANSFORM], a["status"])
    ok = a["status"] == "OK"
    m = seq.transforms[plus.TIP_TRANSFORM]
    np.testing.assert_array_equal(m[ok], a["tip_to_reference"][ok])
    assert np.isnan(m[~ok]).all()
    seq_cov = np.array([[float(v) for v in c.split()] for c in seq.frame_fields[plus.TIP_COVARIANCE]]).reshape(-1, 3, 3)
    np.testing.assert_array_equal(seq_cov, a["position_cov"])
    # What Slicer needs of a tracking-only sequence file.
    text = outs["igs.mha"].read_text(encoding="latin-1")
    assert f"DimSize = 0 0 {t.size}\n" in text and "ElementType = MET_UCHAR\n" in text
    assert "Seq_Frame0000_TipToReferenceTransformStatus = " in text
    return int(t.size)


def test_a_simulator_recording_replays_to_each_format(tmp_path: Path) -> None:
    rec = tmp_path / "nominal.jsonl"
    assert main(["simulate", "nominal", "--duration", "5", "--out", str(rec)]) == 0
    n = check_same_track(replay_all(rec, tmp_path, []))
    assert 240 <= n <= 260  # 5 s at 50 Hz


@pytest.mark.skipif(not PLUS.exists(), reason=f"{PLUS} not present")
def test_a_converted_plus_file_replays_to_each_format(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec, cfg = tmp_path / "session.jsonl", tmp_path / "tiptrack.toml"
    cfg.write_text(CONFIG)
    assert main(["convert", str(PLUS), "--out", str(rec)]) == 0
    n = check_same_track(replay_all(rec, tmp_path, ["--config", str(cfg)]))
    assert 590 <= n <= 610  # 10 s at 60 Hz (the config's default rate, as serve)
    # On the file's own clock: the PLUS timestamps (1898165.1 s ...) round-trip.
    assert plus.read(tmp_path / "fused.igs.mha").timestamps_ns[0] >= 1_898_165_100_000_000

    # Without a configuration the user's device names mean nothing to tiptrack: it says what to give.
    capsys.readouterr()
    assert main(["replay", str(rec), "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert "converted file: give --config" in err and "ProbeToTracker" in err, err
