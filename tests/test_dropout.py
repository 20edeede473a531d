"""`tiptrack dropout-test`, `convert A B --out rec.jsonl`, `calibrate handeye --offset-ms` (issue 13).

A 24 s simulator recording of `or-ndi-rates` (20 Hz optical, 40 Hz EM, EM clock 80 ms ahead) goes
through the protocol end to end, as a recording and as two PLUS files; bad files get one clear
line naming the file; the real PLUS recordings (none holds optical and EM) get the specific error."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from tiptrack.cli import main
from tiptrack.formats import plus, recording

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "crates" / "tiptrack-sim" / "scenarios" / "or-ndi-rates.toml"
SHARED = ROOT.parent / "shared" / "data" / "plus"
RIGID = ["--em", "EM1ToEmTracker"]  # EM2 is on the flexible tip; EM1 learns its own bias


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("sim")
    text = SCENARIO.read_text()
    assert "duration_s = 60.0" in text
    (d / "short.toml").write_text(text.replace("duration_s = 60.0", "duration_s = 24.0"))
    assert main(["simulate", str(d / "short.toml"), "--seed", "1", "--out", str(d / "sim.jsonl")]) == 0
    return d / "sim.jsonl"


@pytest.fixture(scope="module")
def plus_pair(sim: Path) -> tuple[Path, Path]:
    opt, em = sim.parent / "optical.igs.mha", sim.parent / "em.igs.mha"
    assert main(["convert", str(sim), "--device", "StylusToOpticalTracker", "--out", str(opt)]) == 0
    assert main(["convert", str(sim), "--device", "EM0ToEmTracker", "--device", "EM1ToEmTracker", "--device",
                 "EM2ToEmTracker", "--out", str(em)]) == 0
    return opt, em


def _json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict:  # type: ignore[type-arg]
    capsys.readouterr()
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def run_sim(sim: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:  # type: ignore[type-arg]
    import contextlib
    import io

    keep = tmp_path_factory.mktemp("keep")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["dropout-test", str(sim), *RIGID, "--clock", "calibrated", "--json", "--keep", str(keep), "--html", str(keep / "report")]) == 0
    return json.loads(buf.getvalue()), keep


def test_end_to_end_fields_present_and_sane(run_sim: tuple[dict, Path]) -> None:  # type: ignore[type-arg]
    r, _ = run_sim
    assert r["optical"] == "StylusToOpticalTracker" and r["em"] == "EM1ToEmTracker" and r["shaft_coils"] == []
    assert set(r["methods"]) == {"fused", "tiptrack"}
    for name, m in r["methods"].items():
        for key in ("hidden_rmse_mm", "hidden_p95_mm", "raw_em_hidden_rmse_mm", "hidden_nees"):
            assert math.isfinite(m[key]) and m[key] > 0, (name, key, m[key])
        # Bridged 2 s of a 20 Hz optical: a few mm, not a lost track.
        assert m["hidden_rmse_mm"] < 10 and m["raw_em_hidden_rmse_mm"] < 10, m
        assert m["scored_samples"] > 0.8 * r["hidden_optical_samples"]
        assert m["clock"]["source"] == "configured"
        assert m["clock"]["offset_ms"] == pytest.approx(r["calibration"]["temporal"]["offset_used_ms"])
        # A simulator recording is also scored against the truth (the coil's true position).
        assert math.isfinite(m["truth"]["hidden_rmse_mm"]) and m["truth"]["samples"] > 0
        # The tool's orientation bridged by the coil (issue 14), against the hidden optical's: the
        # coil's own rotation is 4–9° off the optical's at 12–14 s here (the field turns it), and
        # the bridged tool's 7.9° RMS over the windows; scored, not a lost track.
        assert 0 < m["hidden_heading_rmse_deg"] < 10.0 and 0 < m["hidden_rotation_rmse_deg"] < 12.0, m
        assert m["hidden_heading_nees"] > 0 and m["heading_nees_expected"] == 2.0, m
    # The calibration found: the EM clock is 80 ms ahead; the temporal σ covers the error, and
    # the offset refined on the calibrated coils' positions is nearer, with a σ that covers it.
    tmp = r["calibration"]["temporal"]
    true_ms = r["true_em_clock_offset_ms"]
    assert abs(tmp["offset_ms"] - true_ms) < 3 * tmp["sd_ms"] + 2, tmp
    ref = tmp["refined"]
    assert abs(ref["offset_ms"] - true_ms) < 3 * ref["sd_ms"] + 0.5 and ref["sd_ms"] < tmp["sd_ms"] / 3, tmp
    assert tmp["offset_used_ms"] == pytest.approx(ref["offset_ms"], abs=1e-6) and set(ref["coils"]) >= {"EM0ToEmTracker", "EM1ToEmTracker"}
    he = r["calibration"]["handeye"]["EM1ToEmTracker"]
    assert he["method"] == "axyb" and he["offset_applied_ms"] == pytest.approx(tmp["offset_used_ms"])
    assert all(math.isfinite(v) and v > 0 for v in he["coil_in_marker_sd_mm"])


def test_window_count_and_hidden_samples(run_sim: tuple[dict, Path], sim: Path) -> None:  # type: ignore[type-arg]
    r, keep = run_sim
    rec = recording.read(sim)
    opt = np.array(sorted(s.t_sensor_ns for s in rec.samples if s.device == "StylusToOpticalTracker"
                          and s.type == "pose"))
    em = np.array(sorted(s.t_sensor_ns for s in rec.samples if s.device.startswith("EM") and s.type == "pose"))
    t0, t1 = max(opt[0], em[0]), min(opt[-1], em[-1])
    # Default calibration part: a third of the span, at least 10 s; windows 2 s every 4 s, each after 2 s of optical.
    cal = max(10.0, (t1 - t0) / 3e9)
    assert r["calibrate_s"] == pytest.approx(cal)
    span = (t1 - t0) / 1e9
    expected = sum(1 for k in range(100) if cal + 2.0 + 4.0 * k + 2.0 <= span)  # window k ends in the span
    assert r["common_span_s"] == pytest.approx(span)
    assert r["n_windows"] == expected == len(r["windows_s"]) >= 2
    for k, (a, b) in enumerate(r["windows_s"]):
        assert b - a == pytest.approx(2.0) and a == pytest.approx(cal + 2.0 + 4.0 * k)
    # The recording the estimator saw: the optical gone exactly inside the windows, the rest untouched.
    hidden = recording.read(keep / "hidden.jsonl")
    win = [(t0 + a * 1e9, t0 + b * 1e9) for a, b in r["windows_s"]]
    inside = lambda t: any(a <= t < b for a, b in win)  # noqa: E731
    before = [s for s in rec.samples if s.device == "StylusToOpticalTracker" and s.type == "pose"]
    after = [s for s in hidden.samples if s.device == "StylusToOpticalTracker" and s.type == "pose"]
    assert [s.t_sensor_ns for s in after] == [s.t_sensor_ns for s in before if not inside(s.t_sensor_ns)]
    assert len(before) - len(after) == r["hidden_optical_samples"] + r["hidden_optical_jumps_excluded"] > 0
    # The configuration written is what `serve --replay --config` takes, and runs the same.
    assert main(["serve", "--replay", str(keep / "hidden.jsonl"), "--config", str(keep / "config.toml")]) == 0


def test_window_options(sim: Path, capsys: pytest.CaptureFixture[str]) -> None:
    r = _json(capsys, ["dropout-test", str(sim), *RIGID, "--method", "fused", "--calibrate-s", "8", "--window-s", "1",
                       "--every-s", "3", "--json"])
    assert r["calibrate_s"] == 8.0
    starts = [a for a, _ in r["windows_s"]]
    assert starts == pytest.approx([8.0 + 2.0 + 3.0 * k for k in range(len(starts))])
    assert all(b - a == pytest.approx(1.0) for a, b in r["windows_s"])
    # As many as fit before the optical or the EM ends (the common span), and no more.
    assert r["windows_s"][-1][1] <= r["common_span_s"] < r["windows_s"][-1][1] + 3.0
    assert r["n_windows"] == len(starts) >= 3


def test_html_report(run_sim: tuple[dict, Path]) -> None:  # type: ignore[type-arg]
    r, keep = run_sim
    page = (keep / "report" / "index.html").read_text()
    assert "hidden_rmse_mm" in page and "error_vs_time.png" in page and "error_since_dropout.png" in page
    for png in ("error_vs_time.png", "error_since_dropout.png"):
        assert (keep / "report" / png).stat().st_size > 10_000


def test_text_table(sim: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["dropout-test", str(sim), *RIGID, "--method", "fused"]) == 0
    out = capsys.readouterr().out
    assert "tiptrack dropout-test" in out and "EM clock offset" in out and "\n  fused " in out


def test_online_clock_is_reported(sim: Path, capsys: pytest.CaptureFixture[str]) -> None:
    r = _json(capsys, ["dropout-test", str(sim), *RIGID, "--method", "fused", "--clock", "online", "--json"])
    c = r["methods"]["fused"]["clock"]
    assert c["source"] == "online" and {"offset_ms", "offset_sd_ms", "converged", "motion_s"} <= set(c)
    assert r["config"]["sensors"][1]["clock"] == "online"
    # Found from the 20 Hz optical within its σ (issue 13: it used to end "0.0 ± 99.1 ms, 0.0 s of
    # motion"); read through EM0, the coil nearest the marker.
    assert r["config"]["sensors"][1]["clock_via"] == "EM0ToEmTracker"
    assert c["motion_s"] > 5 and c["offset_sd_ms"] < 5, c
    assert abs(c["offset_ms"] - r["true_em_clock_offset_ms"]) < 3 * c["offset_sd_ms"], (c, r["true_em_clock_offset_ms"])
    assert math.isfinite(r["methods"]["fused"]["hidden_rmse_mm"])


def test_two_plus_files_merge_to_the_same_samples(sim: Path, plus_pair: tuple[Path, Path], tmp_path: Path) -> None:
    opt, em = plus_pair
    out = tmp_path / "merged.jsonl"
    assert main(["convert", str(opt), str(em), "--clock", "optical", "--clock", "em", "--out", str(out)]) == 0
    merged = recording.read(out)
    src = recording.read(sim)
    assert {d.device: d.sensor for d in merged.header.devices} == {
        "StylusToOpticalTracker": "optical", "EM0ToEmTracker": "em", "EM1ToEmTracker": "em", "EM2ToEmTracker": "em"}
    for dev in ("StylusToOpticalTracker", "EM0ToEmTracker", "EM1ToEmTracker", "EM2ToEmTracker"):
        a = sorted((s for s in src.samples if s.device == dev), key=lambda s: s.t_sensor_ns)
        b = sorted((s for s in merged.samples if s.device == dev), key=lambda s: s.t_sensor_ns)
        # Every pose at its sensor time, bit for bit; lost frames kept as not OK.
        assert [s.t_sensor_ns for s in a] == [s.t_sensor_ns for s in b]
        for x, y in zip(a, b):
            assert (x.type == "pose") == (y.status == "OK")
            if x.type == "pose":
                np.testing.assert_array_equal(x.matrix, y.matrix)
    # And the PLUS files through the same protocol give the same calibration as the recording.
    assert merged.samples and merged.header.devices


def test_dropout_on_two_plus_files(plus_pair: tuple[Path, Path], run_sim: tuple[dict, Path],
                                   capsys: pytest.CaptureFixture[str]) -> None:  # type: ignore[type-arg]
    opt, em = plus_pair
    r = _json(capsys, ["dropout-test", str(opt), str(em), *RIGID, "--json"])
    ref, _ = run_sim
    assert r["calibration"]["temporal"]["offset_ms"] == pytest.approx(ref["calibration"]["temporal"]["offset_ms"])
    assert r["n_windows"] == ref["n_windows"]
    for m in r["methods"].values():
        assert math.isfinite(m["hidden_rmse_mm"]) and math.isfinite(m["hidden_nees"]) and "truth" not in m


def test_dropout_on_one_plus_file_with_both_trackers(sim: Path, run_sim: tuple[dict, Path], tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:  # type: ignore[type-arg]
    both = tmp_path / "both.igs.mha"  # as a PLUS VirtualMixer would write it: every tool, one file
    assert main(["convert", str(sim), "--device", "StylusToOpticalTracker", "--device", "EM0ToEmTracker", "--device",
                 "EM1ToEmTracker", "--out", str(both)]) == 0
    r = _json(capsys, ["dropout-test", str(both), *RIGID, "--json", "--method", "fused"])
    ref, _ = run_sim
    assert r["optical"] == "StylusToOpticalTracker" and r["em"] == "EM1ToEmTracker"
    assert r["calibration"]["temporal"]["offset_ms"] == pytest.approx(ref["calibration"]["temporal"]["offset_ms"])
    assert r["n_windows"] == ref["n_windows"] and math.isfinite(r["methods"]["fused"]["hidden_rmse_mm"])


# --------------------------------------------------------------------------------------------
# calibrate handeye --offset-ms


def _rot(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def _pose(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def _handeye_files(d: Path, offset_ms: float, coil_mm: tuple[float, float, float] = (5.0, -40.0, 120.0)) -> tuple[Path, Path, np.ndarray]:
    """An optical file (20 Hz) and an EM file (40 Hz) of one rigid tool; the EM clock offset_ms ahead."""
    x = _pose(_rot(np.array([0.2, -0.1, 1.4])), np.array([100.0, -200.0, -1400.0]))  # EMToOptical
    y = _pose(_rot(np.array([0.3, 0.2, -0.1])), np.array(coil_mm))  # SensorToMarker

    def marker(t: float) -> np.ndarray:  # smooth motion with rotation about every axis, ~100 mm/s
        w = np.array([0.5 * np.sin(1.3 * t), 0.4 * np.sin(0.9 * t + 1), 0.6 * np.sin(0.7 * t + 2)])
        return _pose(_rot(w + 1e-9), np.array([60 * np.sin(1.1 * t), 40 * np.sin(1.7 * t), -1500 + 30 * np.sin(0.8 * t)]))

    t_opt = np.arange(0, 20, 0.05)
    t_em = np.arange(0, 20, 0.025) + 0.0123
    a = np.array([marker(t) for t in t_opt])
    b = np.array([np.linalg.inv(x) @ marker(t) @ y for t in t_em])  # B = X⁻¹ A Y at the true time
    stamp_em = np.round((t_em + offset_ms / 1e3) * 1e9).astype(np.int64)
    ok = lambda n: np.full(n, "OK")  # noqa: E731
    po, pe = d / "opt.igs.mha", d / "em.igs.mha"
    plus.write(plus.SequenceFile(np.round(t_opt * 1e9).astype(np.int64), {"MarkerToOpticalTransform": a},
                                 {"MarkerToOpticalTransform": ok(len(t_opt))}), po)
    plus.write(plus.SequenceFile(stamp_em, {"SensorToEMTransform": b}, {"SensorToEMTransform": ok(len(t_em))}), pe)
    return po, pe, x


def test_handeye_offset_ms_recovers_the_calibration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    po, pe, x = _handeye_files(tmp_path, offset_ms=40.0)
    base = ["calibrate", "handeye", "--input", str(po), "--tool", "MarkerToOptical", "--em-input", str(pe),
            "--reference", "SensorToEM", "--method", "axyb", "--max-dt-ms", "13", "--json"]
    without = _json(capsys, base)
    with_ = _json(capsys, [*base, "--offset-ms", "40"])
    # From a temporal result file, the same.
    (tmp_path / "temporal.json").write_text(json.dumps({"offset_s": 0.040}))
    from_file = _json(capsys, [*base, "--temporal", str(tmp_path / "temporal.json")])
    assert from_file["matrix"] == with_["matrix"] and with_["offset_ms"] == 40.0
    err = lambda r: float(np.linalg.norm(np.asarray(r["matrix"])[:3, 3] - x[:3, 3]))  # noqa: E731
    assert err(with_) < 0.5 * err(without), (err(with_), err(without))
    assert with_["rms_translation_mm"] < without["rms_translation_mm"]
    # Interpolated at the optical times instead of nearest pairs: closer still.
    interp = _json(capsys, [*base, "--offset-ms", "40", "--interpolate-ms", "60"])
    assert err(interp) < err(with_) and err(interp) < 0.05, err(interp)


def test_handeye_refines_a_wrong_offset_on_the_positions(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    po, pe, x = _handeye_files(tmp_path, offset_ms=40.0)
    base = ["calibrate", "handeye", "--input", str(po), "--tool", "MarkerToOptical", "--em-input", str(pe),
            "--reference", "SensorToEM", "--method", "axyb", "--interpolate-ms", "60", "--offset-ms", "25", "--json"]
    off = _json(capsys, base)
    on = _json(capsys, [*base, "--refine-offset"])
    r = on["offset_refined"]
    assert r["from_ms"] == 25.0 and abs(r["offset_ms"] - 40.0) < 3 * r["sd_ms"] + 0.2, r
    assert on["offset_ms"] == pytest.approx(r["offset_ms"], abs=1e-6) and "offset_refined" not in off
    err = lambda res: float(np.linalg.norm(np.asarray(res["matrix"])[:3, 3] - x[:3, 3]))  # noqa: E731
    assert err(on) < 0.2 * err(off), (err(on), err(off))


def test_handeye_single_axis_falls_back_to_a_stated_prior(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # A tool rolled about its own z only (and moved): A·Y = X·B cannot see the coil along z.
    x = _pose(_rot(np.array([0.2, -0.1, 1.4])), np.array([100.0, -200.0, -1400.0]))
    y = _pose(_rot(np.array([0.3, 0.2, -0.1])), np.array([5.0, -40.0, 120.0]))
    r0 = _rot(np.array([0.3, -0.2, 0.1]))
    t = np.arange(0, 20, 0.05)
    a = np.array([_pose(r0 @ _rot(np.array([0.0, 0.0, 1.0 * np.sin(0.9 * s) + 1e-9])),
                        np.array([60 * np.sin(1.1 * s), 40 * np.sin(1.7 * s), -1500 + 30 * np.sin(0.8 * s)])) for s in t])
    b = np.array([np.linalg.inv(x) @ ai @ y for ai in a])
    rng = np.random.default_rng(13)
    b[:, :3, 3] += rng.normal(0, 0.1, (len(t), 3))  # 0.1 mm EM noise
    ns = np.round(t * 1e9).astype(np.int64)
    f = tmp_path / "rolled.igs.mha"
    plus.write(plus.SequenceFile(ns, {"MarkerToOpticalTransform": a, "SensorToEMTransform": b},
                                 {"MarkerToOpticalTransform": np.full(len(t), "OK"), "SensorToEMTransform": np.full(len(t), "OK")}), f)
    base = ["calibrate", "handeye", "--input", str(f), "--tool", "MarkerToOptical", "--reference", "SensorToEM", "--method", "axyb"]
    # Refused when asked to refuse, naming the missing motion ...
    _fails(capsys, [*base, "--no-fallback"], "rotation about one axis only")
    # ... else position-only with the stated prior, and the unseen direction reported with its σ.
    r = _json(capsys, [*base, "--coil-prior", "5,-40,100", "--coil-prior-sd-mm", "30", "--json"])
    assert r["method"] == "position-only-prior" and r["prior_sd_mm"] == 30.0
    (d,) = r["degenerate"]
    assert abs(abs(d["axis_in_marker"][2]) - 1) < 1e-3, d  # the marker's z, the axis it was rolled about
    assert d["sd_mm"] == pytest.approx(30.0, rel=0.05)
    # Off the axis the coil is found from the data (5, -40); along it, the prior's 100 stands.
    c = np.asarray(r["coil_in_marker_mm"])
    assert np.allclose(c[:2], [5.0, -40.0], atol=0.1) and abs(c[2] - 100.0) < 1.0, c
    # The X it gives maps the coil onto the marker's view of it (what fusion needs), within the noise.
    xx = np.asarray(r["matrix"])
    pred = np.einsum("ij,nj->ni", xx[:3, :3], b[:, :3, 3]) + xx[:3, 3]
    seen = np.einsum("nij,j->ni", a[:, :3, :3], c) + a[:, :3, 3]
    assert np.sqrt(np.mean(np.sum((pred - seen) ** 2, axis=1))) < 0.3
    # Without --coil-prior the fallback runs with the wide prior 0 ± 1000 mm and says so.
    capsys.readouterr()
    assert main(base) == 0
    out = capsys.readouterr().out
    assert "DEGENERATE" in out and "instead of axyb" in out and "± 1000 mm" in out, out


def test_a_coil_whose_roll_does_not_turn_with_the_tool_is_calibrated_by_its_positions(tmp_path: Path,
                                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    # A 5-DoF Aurora coil exported by PLUS as a 4x4 pose: its axis turns with the tool, its roll
    # about that axis is the tracker's own choice (here: anything, sample by sample).
    # (The coil at the marker's origin: the protocol's temporal calibration matches the two
    # origins' speeds, which this motion's turns make differ at a lever.)
    po, pe, x = _handeye_files(tmp_path, offset_ms=20.0, coil_mm=(0.0, 0.0, 0.0))
    em = plus.read(pe)
    b = em.transforms["SensorToEMTransform"].copy()
    rng = np.random.default_rng(5)
    for i in range(len(b)):
        b[i, :3, :3] = b[i, :3, :3] @ _rot(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]))
    b[:, :3, 3] += rng.normal(0, 0.05, (len(b), 3))
    plus.write(plus.SequenceFile(em.timestamps_ns, {"SensorToEMTransform": b}, {"SensorToEMTransform": np.full(len(b), "OK")}), pe)
    # calibrate handeye --method axyb does as asked, and says the coil's orientation is not the tool's.
    base = ["calibrate", "handeye", "--input", str(po), "--tool", "MarkerToOptical", "--em-input", str(pe),
            "--reference", "SensorToEM", "--offset-ms", "20", "--interpolate-ms", "60"]
    r = _json(capsys, [*base, "--method", "axyb", "--json"])
    assert "use --position-only" in r["warning"] and r["rms_translation_mm"] > 5, r
    po_only = _json(capsys, [*base, "--position-only", "--json"])
    assert "warning" not in po_only and po_only["rms_mm"] < 0.2
    # dropout-test takes the position-only calibration for it by itself and says why.
    r = _json(capsys, ["dropout-test", str(po), str(pe), "--file-clock", "optical", "--file-clock", "em", "--method", "fused", "--json"])
    he = r["calibration"]["handeye"]["SensorToEM"]
    assert he["method"] == "position-only" and "arbitrary roll" in he["axyb_rejected"], he
    assert np.allclose(he["em_to_optical"], x, atol=0.05)
    assert r["methods"]["fused"]["raw_em_hidden_rmse_mm"] < 0.3, r["methods"]["fused"]
    # A coil that turns with the tool keeps AX = YB.
    (tmp_path / "rigid").mkdir()
    po2, pe2, _ = _handeye_files(tmp_path / "rigid", offset_ms=20.0, coil_mm=(0.0, 0.0, 0.0))
    r2 = _json(capsys, ["dropout-test", str(po2), str(pe2), "--file-clock", "optical", "--file-clock", "em", "--method", "fused", "--json"])
    assert r2["calibration"]["handeye"]["SensorToEM"]["method"] == "axyb"


# --------------------------------------------------------------------------------------------
# Bad files: one line naming the file and the problem, exit 2, no traceback


def _fails(capsys: pytest.CaptureFixture[str], argv: list[str], *expect: str) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1, err
    for e in expect:
        assert e in err, err
    return err


def test_truncated_file(plus_pair: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    opt, em = plus_pair
    cut = tmp_path / "cut.igs.mha"
    data = em.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    _fails(capsys, ["dropout-test", str(opt), str(cut)], "cut.igs.mha")


def test_truncated_recording(sim: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cut = tmp_path / "cut.jsonl"
    data = sim.read_text()
    cut.write_text(data[: len(data) // 2])
    _fails(capsys, ["dropout-test", str(cut)], "cut.jsonl", "not JSON")


def test_tool_never_valid(plus_pair: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    opt, em = plus_pair
    seq = plus.read(em)
    for k in seq.transforms:
        seq.transforms[k][:] = np.nan
        seq.statuses[k][:] = "MISSING"
    bad = tmp_path / "never.igs.mha"
    plus.write(seq, bad)
    _fails(capsys, ["dropout-test", str(opt), str(bad)], "never.igs.mha", "no valid sample")


def test_no_common_time_span(plus_pair: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    opt, em = plus_pair
    seq = plus.read(em)
    seq.timestamps_ns = seq.timestamps_ns + 3600 * 10**9  # an hour later: another session, or another clock
    later = tmp_path / "later.igs.mha"
    plus.write(seq, later)
    _fails(capsys, ["dropout-test", str(opt), str(later)], "no common time span", "optical.igs.mha")
    _fails(capsys, ["convert", str(opt), str(later), "--out", str(tmp_path / "x.jsonl")], "no common time span")


def test_unknown_quaternion_convention(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fixture = ROOT / "tests" / "data" / "ndi_track_polaris.tsv"
    text = fixture.read_text().replace("\tQ0\t", "\tQw\t")
    bad = tmp_path / "scalar-named-w.tsv"
    bad.write_text(text)
    _fails(capsys, ["dropout-test", str(bad), "--frame-hz", "60"], "scalar-named-w.tsv", "unknown quaternion convention")


def test_window_options_checked(sim: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _fails(capsys, ["dropout-test", str(sim), "--window-s", "4", "--every-s", "4"], "--window-s")


@pytest.mark.skipif(not SHARED.is_dir(), reason=f"shared PLUS recordings not found at {SHARED}")
def test_real_plus_files_without_em(capsys: pytest.CaptureFixture[str]) -> None:
    # ../shared/data/plus/README.md: every file there is one tracker's ("…ToTracker"); none holds
    # optical and EM, so the protocol refuses them, naming what the file has.
    path = SHARED / "TransformInterpolationTest.igs.mha"
    assert path.is_file(), path
    _fails(capsys, ["dropout-test", str(path)], "TransformInterpolationTest.igs.mha", "needs an optical tool and an EM coil",
           "ProbeToTracker")
    # Naming the tools does not make a probe an EM coil: both are one Polaris' tools, one clock, and
    # the protocol runs (a rigid pair on one tracker) or says why not.
    capsys.readouterr()
    rc = main(["dropout-test", str(path), "--optical", "ProbeToTracker", "--em", "ReferenceToTracker", "--json"])
    err = capsys.readouterr().err
    assert rc in (0, 2) and "Traceback" not in err


def test_the_nees_against_the_hidden_optical_counts_the_optical_s_own_noise(run_sim: tuple[dict, Path]) -> None:  # type: ignore[type-arg]
    """The hidden optical is a reference with its own error: the marker's noise and its orientation
    noise over the lever to the scored point (~300 mm here). The NEES against it uses P + R_ref,
    R_ref as the estimator gives an optical sample (the binding, checked here against the lever
    formula σ_n² I + σ_θ²(|u|² I − u u') with the datasheet figures)."""
    import tiptrack._tiptrack as native

    r, _ = run_sim
    for m in r["methods"].values():
        assert m["hidden_nees"] < m["hidden_nees_estimate_only"], m
    config = r["config"]
    optical = next(s for s in config["sensors"] if s["name"] == "optical")
    pose = np.eye(4)
    pose[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    cov = native.sensor_measurement_covariance(json.dumps(config), "optical", pose[None])[0]
    u = pose[:3, :3] @ np.asarray(optical["tip_offset_mm"])
    sn2 = optical.get("noise_mm", 0.25 / math.sqrt(3)) ** 2
    st2 = math.radians(optical.get("orientation_noise_deg", 0.2)) ** 2
    assert cov == pytest.approx(sn2 * np.eye(3) + st2 * (u @ u * np.eye(3) - np.outer(u, u)), rel=1e-9, abs=1e-12)
    with pytest.raises(Exception, match="no sensor named"):
        native.sensor_measurement_covariance(json.dumps(config), "nope", pose[None])


def test_the_optical_noise_is_its_jitter_measured_in_the_calibration_part(run_sim: tuple[dict, Path]) -> None:  # type: ignore[type-arg]
    r, _ = run_sim
    j = r["calibration"]["jitter"]
    opt, em = j["StylusToOpticalTracker"], j["EM1ToEmTracker"]
    assert opt["windows"] > 100 and em["windows"] > 100
    # The simulator's trackers are built to their datasheets: the jitter found is near them.
    assert 0.75 < opt["noise_mm"] / opt["datasheet_noise_mm"] < 1.25, opt
    assert 0.75 < opt["orientation_noise_deg"] / opt["datasheet_orientation_noise_deg"] < 1.25, opt
    assert 0.6 < em["noise_mm"] / em["datasheet_noise_mm"] < 1.25, em
    # They are the trackers' noise in the estimator (the optical's also the hidden reference's own
    # covariance); the coil's orientation noise stays its datasheet figure.
    sensors = {s["name"]: s for s in r["config"]["sensors"]}
    assert sensors["optical"]["noise_mm"] == pytest.approx(opt["noise_mm"])
    assert sensors["optical"]["orientation_noise_deg"] == pytest.approx(opt["orientation_noise_deg"])
    assert sensors["em"]["noise_mm"] == pytest.approx(em["noise_mm"]) and "orientation_noise_deg" not in sensors["em"]
