"""`tiptrack calibrate pivot` refuses what is not one pivot, checks its stated σ against repeated
pivots, and writes its result into tiptrack.toml and a PLUS transform; `tiptrack.rigid_inverse`."""

from __future__ import annotations

import argparse
import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from test_calibration import LANDMARKS, TIP, _write_plus, needs_plus, pivot_poses, rigid, rot, run_cli

import tiptrack as tt
from tiptrack.commands.calibrate import Stream, pivot_checks, repeated_pivots

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef,import-not-found]

T_50MS = 50_000_000


def _good_pivot(tmp_path: Path, rng: np.random.Generator) -> tuple[Path, np.ndarray]:
    """200 poses over 10 s rocked ±25° about a fixed tip, 0.2 mm of independent noise."""
    poses = pivot_poses(rng, 200, sigma_t=0.2)
    return _write_plus(tmp_path / "pivot.igs.mha", np.arange(200, dtype=np.int64) * T_50MS, {"StylusToTracker": poses}), poses


def _verdicts(d: dict) -> dict[str, str]:
    return {c["name"]: c["verdict"] for c in d["checks"]}


# --------------------------------------------------------------------------------------------
# One pivot or not


@needs_plus
def test_landmark_file_is_refused_as_not_one_pivot(capsys: pytest.CaptureFixture[str]) -> None:
    # The whole file: a stylus rocked on eight landmarks 133 mm apart, and lying on the table.
    rc, out, err = run_cli(capsys, "pivot", "--input", LANDMARKS, "--tool", "StylusToTracker")
    assert rc == 2
    assert err.count("\n") == 1 and "not one pivot" in err and "RMS residual 48.7 mm > 2 mm" in err
    assert "calibrate dwell" in err and "--start-s/--end-s" in err and "pivot point is not one point" in err
    assert "  tip offset   (" not in out and "FAIL  RMS residual" in out  # no number to copy from a refused fit

    rc, out, _ = run_cli(capsys, "pivot", "--input", LANDMARKS, "--tool", "StylusToReference", "--json")
    d = json.loads(out)
    assert rc == 2 and d["refused"].startswith("pivot: not one pivot") and "tip_offset_mm" not in d
    assert _verdicts(d) == {"rms": "fail", "rotation": "ok", "pivot_point": "fail", "sigma": "ok"}


@needs_plus
def test_stated_sigma_against_the_per_landmark_pivots(capsys: pytest.CaptureFixture[str]) -> None:
    # The eight touches are eight pivots of one stylus: one tip offset. Their tip offsets scatter
    # ~1 mm about their mean. With σ̂²(A'A)⁻¹ alone (independent residuals) the stated σ was
    # ~0.1 mm, χ²(21) = 231.7, 3.3× too small; a real pivot's residuals are correlated from pose to
    # pose and the engine now says so (the AR(1) factor): the scatter is what it states.
    rc, out, _ = run_cli(capsys, "pivot", "--input", LANDMARKS, "--tool", "StylusToReference", "--json")
    sigma = next(c for c in json.loads(out)["checks"] if c["name"] == "sigma")
    assert sigma["pivots"] == 8 and sigma["dof"] == 21 and sigma["limit"] == pytest.approx(tt.chi2_quantile(0.999, 21))
    assert sigma["chi2"] <= sigma["limit"] and 0.5 < sigma["ratio"] < 1.5, sigma
    assert "8 per-dwell pivots" in sigma["text"] and "× their stated σ" in sigma["text"]


def test_good_pivot_is_accepted_with_every_check_ok(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Its own seed: with an honest σ each χ² test warns about once in 1000 runs (measured over
    # 4000 seeds of this set-up: 0.13 % and 0.20 %), and the conftest seed is such a run (χ² 35.9
    # and 41.5 at dof 9). The rate itself is the next test's.
    f, _ = _good_pivot(tmp_path, np.random.default_rng(1))
    rc, out, err = run_cli(capsys, "pivot", "--input", f, "--tool", "Stylus", "--json", "--strict")
    d = json.loads(out)
    assert rc == 0 and err == "" and d["refused"] is None and d["warnings"] == []
    assert _verdicts(d) == {"rms": "ok", "rotation": "ok", "pivot_point": "ok", "sigma": "ok"}
    assert tt.nees(np.array(d["tip_offset_mm"]) - TIP, np.array(d["tip_offset_cov_mm2"])) < 16.27  # χ²(3) 99.9 %
    sigma = next(c for c in d["checks"] if c["name"] == "sigma")
    assert sigma["pivots"] == 4 and sigma["chi2"] <= sigma["limit"]
    rc, out, _ = run_cli(capsys, "pivot", "--input", f, "--tool", "Stylus")
    assert rc == 0 and "  tip offset   (" in out and "ok    stated σ: the tip offsets of 4 per-segment pivots" in out


def test_honest_pivots_rarely_warn() -> None:
    # 200 honest recordings: two χ² tests at 99.9 % each (heavier-tailed a little, since every
    # segment's σ is estimated) warn in ~0.3 % of runs; 5 or more of 200 has probability < 1e-3.
    args = argparse.Namespace(method="lsq", ransac_threshold_mm=2.0, segments=4, tolerance_mm=2.0, min_rotation_deg=15.0)
    t = np.arange(200, dtype=np.int64) * T_50MS
    warned = 0
    for seed in range(200):
        poses = pivot_poses(np.random.default_rng(seed), 200, sigma_t=0.2)
        s = Stream("StylusToTracker", t, poses, 6, Path("synthetic"), "file")
        checks = pivot_checks(args, tt.pivot_calibration(poses), *repeated_pivots(args, s, t, poses))
        assert not any(c.verdict == "fail" for c in checks)
        warned += any(c.verdict == "warn" for c in checks)
    assert warned < 5, warned


def test_creeping_pivot_point_warns_and_strict_refuses(tmp_path: Path, rng: np.random.Generator,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    # The divot slides 1.5 mm over the recording: within what one pivot may stray (2 mm), so the
    # answer is given, but far beyond the 0.05 mm noise's σ, so it is said loudly.
    poses = pivot_poses(rng, 200, sigma_t=0.05)
    poses[:, :3, 3] += np.linspace(0.0, 1.5, 200)[:, None] * np.array([1.0, 0.0, 0.0])
    f = _write_plus(tmp_path / "creep.igs.mha", np.arange(200, dtype=np.int64) * T_50MS, {"StylusToTracker": poses})
    rc, out, err = run_cli(capsys, "pivot", "--input", f, "--tool", "Stylus")
    assert rc == 0 and "  tip offset   (" in out and "WARN  pivot point" in out
    assert "WARNING: the pivot point moves beyond its stated σ" in err and "--strict refuses" in err
    rc, out, err = run_cli(capsys, "pivot", "--input", f, "--tool", "Stylus", "--strict")
    assert rc == 2 and "CalibrationError: pivot: --strict: the pivot point moves" in err and "  tip offset   (" not in out


@needs_plus
def test_one_landmark_touch_is_accepted_with_an_honest_sigma(capsys: pytest.CaptureFixture[str]) -> None:
    # Touch 1 alone is one pivot (RMS 0.6 mm); its time segments agree within their stated σ once
    # that σ carries the residuals' correlation (without it: 2.8× too small, a warning): accepted,
    # --strict too.
    argv = ("pivot", "--input", LANDMARKS, "--tool", "StylusToReference", "--start-s", "5.11", "--end-s", "10.69")
    rc, out, err = run_cli(capsys, *argv, "--json")
    d = json.loads(out)
    assert rc == 0 and _verdicts(d) == {"rms": "ok", "rotation": "ok", "pivot_point": "ok", "sigma": "ok"}, d["checks"]
    assert "WARNING" not in err
    assert d["correlation_inflation"] > 2.0, "its residuals are correlated: the σ says so"
    rc, _, err = run_cli(capsys, *argv, "--strict")
    assert rc == 0, err


def test_too_little_rocking_points_to_dwell(capsys: pytest.CaptureFixture[str], tmp_path: Path, rng: np.random.Generator) -> None:
    poses = pivot_poses(rng, 100, amp_deg=1.0, spin_deg=1.0, sigma_t=0.1)
    f = _write_plus(tmp_path / "still.igs.mha", np.arange(100, dtype=np.int64) * T_50MS, {"StylusToTracker": poses})
    rc, _, err = run_cli(capsys, "pivot", "--input", f, "--tool", "Stylus")
    assert rc == 2 and "need ≥ 15°" in err and "calibrate dwell" in err


# --------------------------------------------------------------------------------------------
# Results into tiptrack.toml and a PLUS transform

CONFIG = """\
# my operating room
connect = ["127.0.0.1:18944"]
rate_hz = 60

[[sensors]]
name = "optical"                # the stylus marker
device = "StylusToTracker"
kind = "optical"
tip_offset_mm = [0.0, 0.0, 160.0]       # tip in the tool's frame (pivot calibration)
to_reference = [[1, 0, 0, 0],           # TrackerToReference
                [0, 1, 0, 0],
                [0, 0, 1, 0],
                [0, 0, 0, 1]]
noise_mm = 0.25

[[sensors]]
name = "em2"
device = "EM2ToEmTracker"
kind = "em"
to_reference = [[0, -1, 0, 250], [1, 0, 0, -40], [0, 0, 1, 80], [0, 0, 0, 1]]
"""


@pytest.mark.parametrize("sensor", ["optical", "em2"])  # the key replaced, and the key added
def test_write_config_round_trip(tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str], sensor: str) -> None:
    f, _ = _good_pivot(tmp_path, rng)
    cfg = tmp_path / "tiptrack.toml"
    cfg.write_text(CONFIG)
    rc, out, _ = run_cli(capsys, "pivot", "--input", f, "--tool", "Stylus", "--write-config", cfg, "--sensor", sensor, "--json")
    assert rc == 0
    res = json.loads(out)
    tip = res["tip_offset_mm"]
    before, after = tomllib.loads(CONFIG), tomllib.loads(cfg.read_text())
    k = [s["name"] for s in before["sensors"]].index(sensor)
    assert after["sensors"][k]["tip_offset_mm"] == tip  # exactly: floats written round-trip
    # The calibration's σ goes with it (RMS of its per-axis σ): the outputs anchored here carry it.
    sd = after["sensors"][k]["tip_offset_sd_mm"]
    assert sd == pytest.approx(float(np.sqrt(np.mean(np.square(res["tip_offset_sd_mm"])))), rel=1e-12) and sd > 0
    before["sensors"][k]["tip_offset_mm"] = tip
    before["sensors"][k]["tip_offset_sd_mm"] = sd
    assert after == before  # every other key unchanged
    text = cfg.read_text()
    assert "# my operating room" in text and "# TrackerToReference" in text and "# the stylus marker" in text
    # The key's own comment spoke of the old value: it now says where the new one comes from.
    assert ("# tip in the tool's frame" in text) == (sensor == "em2")
    assert text.count("  # tiptrack calibrate pivot, pivot.igs.mha, RMS ") == 1
    assert len(text.splitlines()) == len(CONFIG.splitlines()) + 1 + (sensor == "em2")


def test_write_config_refusals_name_the_file_and_sensor(tmp_path: Path, rng: np.random.Generator,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    f, _ = _good_pivot(tmp_path, rng)
    cfg = tmp_path / "tiptrack.toml"
    cfg.write_text(CONFIG)
    rc, _, err = run_cli(capsys, "pivot", "--input", f, "--tool", "Stylus", "--write-config", cfg, "--sensor", "us")
    assert rc == 2 and f"--write-config {cfg}: no sensor named 'us'" in err and "optical, em2" in err
    rc, _, err = run_cli(capsys, "pivot", "--input", f, "--tool", "Stylus", "--write-config", cfg)
    assert rc == 2 and "--sensor" in err
    rc, _, err = run_cli(capsys, "pivot", "--input", f, "--tool", "Stylus", "--write-config", tmp_path / "none.toml", "--sensor", "x")
    assert rc == 2 and "none.toml" in err
    assert cfg.read_text() == CONFIG  # a refused input changes nothing


def test_plus_transform_parses_and_equals_the_result(tmp_path: Path, rng: np.random.Generator,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    f, poses = _good_pivot(tmp_path, rng)
    xml = tmp_path / "StylusCalibration.xml"
    rc, out, _ = run_cli(capsys, "pivot", "--input", f, "--tool", "StylusToTracker", "--plus-out", xml, "--json")
    d = json.loads(out)
    assert rc == 0
    root = ET.parse(xml).getroot()
    assert root.tag == "PlusConfiguration"
    (el,) = root.findall("CoordinateDefinitions/Transform")
    assert el.get("From") == "StylusTip" and el.get("To") == "Stylus"
    m = np.array([float(v) for v in el.get("Matrix", "").split()]).reshape(4, 4)
    ref = tt.pivot_calibration(poses).tip_to_tool()
    assert np.array_equal(m, np.array(d["tip_to_tool"])) and np.array_equal(m, ref)
    assert np.array_equal(m[:3, 3], d["tip_offset_mm"]) and float(el.get("Error", "nan")) == d["rms_mm"]
    assert re.fullmatch(r"\d{6}_\d{6}", el.get("Date", ""))  # fCal's MMDDYY_HHMMSS

    # An existing PLUS configuration keeps everything else; the same From/To is replaced, not doubled.
    xml.write_text('<PlusConfiguration version="2.1"><DataCollection StartupDelaySec="1"/><CoordinateDefinitions>'
                   '<Transform From="Phantom" To="Reference" Matrix="1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"/>'
                   '<Transform From="NeedleTip" To="Needle" Matrix="1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"/>'
                   '</CoordinateDefinitions></PlusConfiguration>')
    rc, _, _ = run_cli(capsys, "pivot", "--input", f, "--tool", "Stylus", "--plus-out", xml, "--plus-from", "NeedleTip", "--plus-to", "Needle")
    root = ET.parse(xml).getroot()
    assert rc == 0 and root.get("version") == "2.1" and root.find("DataCollection") is not None
    assert [(e.get("From"), e.get("To")) for e in root.iter("Transform")] == [("Phantom", "Reference"), ("NeedleTip", "Needle")]
    needle = root.findall("CoordinateDefinitions/Transform")[1]
    assert np.array_equal(np.array([float(v) for v in needle.get("Matrix", "").split()]).reshape(4, 4), ref)


# --------------------------------------------------------------------------------------------
# tiptrack.rigid_inverse


def test_rigid_inverse_matches_numpy_and_refuses_what_is_not_rigid(rng: np.random.Generator) -> None:
    ts = np.array([rigid(rot(rng.normal(0, 1.5, 3)), rng.uniform(-500, 500, 3)) for _ in range(20)])
    for t in ts:
        assert np.abs(tt.rigid_inverse(t) - np.linalg.inv(t)).max() < 1e-12
        assert np.abs(tt.rigid_inverse(t) @ t - np.eye(4)).max() < 1e-12
    assert np.abs(tt.rigid_inverse(ts) - np.linalg.inv(ts)).max() < 1e-12  # a stack too
    # A tracker matrix with |R'R − I| = 5e-4 (as in PLUS files) is still a rigid motion: inverted as one.
    off = ts[0].copy()
    off[:3, :3] *= 1 + 2.5e-4
    assert np.array_equal(tt.rigid_inverse(off)[:3, :3], off[:3, :3].T)

    scaled = ts[1].copy()
    scaled[:3, :3] *= 2.0
    with pytest.raises(tt.InvalidInputError, match=r"rotation is not orthonormal \(\|R'R − I\| = 3\.00e\+00 > 0\.001\): a scale"):
        tt.rigid_inverse(scaled)
    with pytest.raises(tt.InvalidInputError, match="a reflection"):
        tt.rigid_inverse(np.diag([1.0, 1.0, -1.0, 1.0]))
    projective = np.eye(4)
    projective[3, 2] = 0.1
    with pytest.raises(tt.InvalidInputError, match=r"bottom row \[0\.0, 0\.0, 0\.1, 1\.0\], not \[0, 0, 0, 1\]"):
        tt.rigid_inverse(projective)
    bad = ts.copy()
    bad[7, 1, 2] = np.nan
    with pytest.raises(tt.InvalidInputError, match=r"T\[7\] is not finite"):
        tt.rigid_inverse(bad)
    with pytest.raises(tt.DimensionError, match=r"4×4 .* got shape \(3, 3\)"):
        tt.rigid_inverse(np.eye(3))
    assert issubclass(tt.InvalidInputError, ValueError) and tt.rigid_inverse.__doc__
    assert "rigid_inverse" in tt.__all__

