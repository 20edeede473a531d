"""Calibration from Python and `tiptrack calibrate`: scikit-surgery oracles, known truth, the PLUS
landmark recording, and bad input.

Oracles (test-only): scikit-surgerycalibration 1.2.6 (pivot: algebraic one step, sphere fit,
RANSAC; hand-eye through OpenCV's Park–Martin and Shah solvers) and scikit-surgerycore 0.8.3
(Arun/Procrustes, FRE, Fitzpatrick's TRE and expected FRE). scikit-surgerycore's own pivot
functions only raise NotImplementedError since 0.6, so the pivot oracle is scikit-surgerycalibration.
"""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest

import tiptrack as tt
from tiptrack.cli import main
from tiptrack.formats import plus, recording

PLUS_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "plus"
LANDMARKS = PLUS_DIR / "EightLandmarkPointsTrackedForPhantomRegistration.igs.mha"

TIP = np.array([3.0, -2.0, -160.0])
PIVOT = np.array([100.0, -50.0, 1200.0])


def rot(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w)
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def rigid(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, t
    return m


def pivot_poses(rng: np.random.Generator, n: int, amp_deg: float = 25.0, sigma_t: float = 0.0, spin_deg: float = 10.0) -> np.ndarray:
    """Tool rocked ±amp about x and y (±spin about z) about its tip on PIVOT; isotropic noise σ_t on t."""
    base = rot([0.3, -1.1, 0.4])
    out = []
    for _ in range(n):
        r = base @ rot(np.radians(rng.uniform(-1, 1, 3) * [amp_deg, amp_deg, spin_deg]))
        out.append(rigid(r, PIVOT - r @ TIP + rng.normal(0, sigma_t, 3)))
    return np.array(out)


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(["calibrate", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


# --------------------------------------------------------------------------------------------
# Oracles


def test_pivot_matches_scikit_surgerycalibration(rng: np.random.Generator) -> None:
    skp = pytest.importorskip("sksurgerycalibration.algorithms.pivot")
    poses = pivot_poses(rng, 120, sigma_t=0.3)

    # Algebraic one step: the same linear least squares, so equal to round-off.
    ours = tt.pivot_calibration(poses, "lsq")
    tip, piv, resid = skp.pivot_calibration(poses)
    assert np.abs(ours.tip_offset - tip.ravel()).max() < 1e-9
    assert np.abs(ours.pivot_point - piv.ravel()).max() < 1e-9
    assert ours.rms_component_mm == pytest.approx(resid, rel=1e-9)  # their RMS is per coordinate

    # Sphere fit: the same geometric optimum (ours Gauss–Newton, theirs scipy least_squares),
    # so equal to the optimisers' tolerances; 1e-4 mm is far below the 0.3 mm noise.
    ours = tt.pivot_calibration(poses, "sphere")
    tip, piv, _ = skp.pivot_calibration_sphere_fit(poses)
    assert np.abs(ours.pivot_point - piv.ravel()).max() < 1e-4
    assert np.abs(ours.tip_offset - tip.ravel()).max() < 1e-4


def test_pivot_ransac_matches_scikit_surgerycalibration_on_outliers(rng: np.random.Generator) -> None:
    skp = pytest.importorskip("sksurgerycalibration.algorithms.pivot")
    poses = pivot_poses(rng, 100, sigma_t=0.1)
    bad = rng.choice(100, 20, replace=False)
    poses[bad, :3, 3] += rng.normal(0, 20.0, (20, 3))  # gross outliers, ≥ mm-scale off the pivot
    clean = np.setdiff1d(np.arange(100), bad)
    # Both must pick exactly the clean poses as inliers, so both equal least squares on them.
    random.seed(7)
    tip, piv, _ = skp.pivot_calibration_with_ransac(poses, 200, 2.0, 0.6)
    ours = tt.pivot_calibration(poses, "ransac", ransac_threshold_mm=2.0)
    ref = tt.pivot_calibration(poses[clean], "lsq")
    assert sorted(ours.inliers) == list(clean)
    assert np.abs(ours.tip_offset - ref.tip_offset).max() < 1e-9
    assert np.abs(ours.tip_offset - tip.ravel()).max() < 1e-9
    assert np.abs(ours.pivot_point - piv.ravel()).max() < 1e-9


def test_register_matches_scikit_surgerycore(rng: np.random.Generator) -> None:
    from sksurgerycore.algorithms import errors, procrustes

    moving = rng.uniform(-80, 80, (7, 3))
    truth = rigid(rot([0.4, -0.2, 2.0]), [10.0, -300.0, 55.0])
    fixed = moving @ truth[:3, :3].T + truth[:3, 3] + rng.normal(0, 0.4, (7, 3))
    reg = tt.register_points(fixed, moving)
    r, t, fre = procrustes.orthogonal_procrustes(fixed, moving)
    assert np.abs(reg.rotation - r).max() < 1e-12
    assert np.abs(reg.translation - t.ravel()).max() < 1e-9
    assert reg.fre_mm == pytest.approx(fre, rel=1e-12)
    assert reg.fre_mm == pytest.approx(errors.compute_fre(fixed, moving, r, t), rel=1e-12)
    # Fitzpatrick's predictions: ours returns RMS values, theirs mean squares. compute_tre_from_fle
    # takes the principal axes as rows of np.linalg.eig's eigenvector matrix, whose columns they
    # are, so it is right only when that matrix is symmetric, e.g. for fiducials expressed in their
    # own principal frame. ⟨TRE²⟩ is invariant to a rigid motion of fiducials and target together,
    # so the oracle is evaluated there.
    fle = 0.5
    c = fixed.mean(axis=0)
    _, axes = np.linalg.eigh(np.cov(fixed.T))
    for target in ([0.0, 0.0, 0.0], [150.0, -20.0, 300.0], c):
        want = errors.compute_tre_from_fle((fixed - c) @ axes, fle**2, ((np.array(target) - c) @ axes).reshape(1, 3))
        assert reg.expected_tre(target, fle) ** 2 == pytest.approx(want, rel=1e-9)
    assert reg.expected_fre(fle) ** 2 == pytest.approx(errors.compute_fre_from_fle(fixed, fle**2), rel=1e-12)


def _hand_eye_data(rng: np.random.Generator, n: int, sigma_t: float, sigma_r: float):  # type: ignore[no-untyped-def]
    """A_i = MarkerToOptical, B_i = SensorToEM with A_i Y = X B_i; noise on both sensors."""
    x = rigid(rot([0.2, -0.4, 1.0]), [300.0, -20.0, -900.0])
    y = rigid(rot([0.1, 0.3, -0.2]), [5.0, -12.0, 40.0])
    a = np.array([rigid(rot(rng.uniform(-0.6, 0.6, 3)), rng.uniform(-100, 100, 3) + [0, 0, -1500]) for _ in range(n)])
    b = np.array([np.linalg.inv(x) @ ai @ y for ai in a])
    for m in (a, b):
        for k in range(n):
            m[k, :3, :3] = m[k, :3, :3] @ rot(rng.normal(0, sigma_r, 3))
            m[k, :3, 3] += rng.normal(0, sigma_t, 3)
    return a, b, x, y


def _opencv_hand_eye(a: np.ndarray, b: np.ndarray, method: str) -> tuple[np.ndarray, np.ndarray]:
    """(X, Y) from scikit-surgerycalibration's OpenCV wrappers. Mapping: tracking = A_i,
    "pattern to camera" = B_i⁻¹ (EMToSensor); both return "hand to eye" = Y⁻¹; the Shah solver
    also returns "world to base" = X. For Park, X = the chordal mean of A_i Y B_i⁻¹."""
    cv2 = pytest.importorskip("cv2")
    he = pytest.importorskip("sksurgerycalibration.video.video_calibration_hand_eye")
    vu = pytest.importorskip("sksurgerycalibration.video.video_calibration_utils")
    rv, tv = zip(*[vu.extrinsic_matrix_to_vecs(np.linalg.inv(bi)) for bi in b])
    if method == "axyb":
        h2e, x = he.calibrate_hand_eye_and_grid_to_world(list(rv), list(tv), list(a))
        return x, np.linalg.inv(h2e)
    y = np.linalg.inv(he.calibrate_hand_eye_using_stationary_pattern(list(rv), list(tv), list(a), method=cv2.CALIB_HAND_EYE_PARK))
    xs = np.array([ai @ y @ np.linalg.inv(bi) for ai, bi in zip(a, b)])
    u, _, vt = np.linalg.svd(xs[:, :3, :3].sum(axis=0))
    return rigid(u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt, xs[:, :3, 3].mean(axis=0)), y


def _angle_deg(r: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("method", ["axxb", "axyb"])
def test_hand_eye_matches_opencv_via_scikit_surgerycalibration(rng: np.random.Generator, method: str) -> None:
    # Noise-free: every exact solver must return the truth, so ours and OpenCV's agree to round-off.
    a, b, x, y = _hand_eye_data(rng, 30, 0.0, 0.0)
    cx, cy = _opencv_hand_eye(a, b, method)
    r = tt.hand_eye(a, b, method)
    assert np.abs(r.em_to_optical - cx).max() < 1e-8 and np.abs(r.sensor_to_marker - cy).max() < 1e-8
    assert np.abs(r.em_to_optical - x).max() < 1e-8

    # Noisy (0.25 mm, 0.1° per sensor, 60 poses): different least-squares criteria, so not equal.
    # Over 50 seeds of this set-up (1000–1049, measured when this was written) the largest errors: X
    # translation vs truth 1.4 mm (ours) and 1.6 / 2.2 mm (OpenCV Park / Shah): the 0.1° of
    # orientation noise acts over the 1.5 m lever to the EM tracker; X rotation vs truth 0.12°;
    # ours vs OpenCV 1.2 / 2.3 mm and 0.002° / 0.00001°. The bounds are twice those maxima.
    a, b, x, y = _hand_eye_data(rng, 60, 0.25, np.radians(0.1))
    cx, cy = _opencv_hand_eye(a, b, method)
    r = tt.hand_eye(a, b, method)
    for est in (r.em_to_optical, cx):
        assert np.linalg.norm(est[:3, 3] - x[:3, 3]) < 4.5
        assert _angle_deg(est[:3, :3].T @ x[:3, :3]) < 0.25
    assert np.linalg.norm(r.em_to_optical[:3, 3] - cx[:3, 3]) < {"axxb": 2.5, "axyb": 4.6}[method]
    assert _angle_deg(r.em_to_optical[:3, :3].T @ cx[:3, :3]) < 0.005


# --------------------------------------------------------------------------------------------
# Known truth, recovered within the stated uncertainty


def test_pivot_tip_offset_within_stated_covariance(rng: np.random.Generator) -> None:
    # ANEES of the tip offset over 200 runs against its own covariance, in the 99 % χ²(3) band.
    runs, nees = 200, []
    for _ in range(runs):
        r = tt.pivot_calibration(pivot_poses(rng, 100, sigma_t=0.25), "lsq")
        e = r.tip_offset - TIP
        nees.append(tt.nees(e, r.tip_offset_cov))
    lo, hi = tt.average_chi2_band(runs, 3, 0.99)
    assert lo <= np.mean(nees) <= hi, (np.mean(nees), lo, hi)


def _pose_error(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(rotation vector of R_trueᵀ R̂, t̂ − t_true): the order of the hand-eye covariances."""
    from scipy.spatial.transform import Rotation

    return np.r_[Rotation.from_matrix(truth[:3, :3].T @ est[:3, :3]).as_rotvec(), est[:3, 3] - truth[:3, 3]]


def test_hand_eye_covariance_is_consistent_over_monte_carlo(rng: np.random.Generator) -> None:
    # ANEES of X over 100 runs of this file's set-up (noise on both trackers, 1.5 m lever) in the
    # 95 % χ²(6) band, for each solver; crates/tiptrack-core/tests/calib_handeye_uncertainty.rs has
    # the full Monte Carlo (Y, the coil, near single-axis motion).
    runs, nees = 100, {"axxb": [], "axyb": [], "position-only": []}
    for _ in range(runs):
        a, b, x, _ = _hand_eye_data(rng, 60, 0.25, np.radians(0.1))
        for method in ("axxb", "axyb"):
            r = tt.hand_eye(a, b, method)
            nees[method].append(tt.nees(_pose_error(r.em_to_optical, x), r.em_to_optical_cov))
        p = tt.hand_eye_position_only(a, b[:, :3, 3])
        nees["position-only"].append(tt.nees(_pose_error(p.em_to_optical, x), p.em_to_optical_cov))
    lo, hi = tt.average_chi2_band(runs, 6, 0.95)
    for method, v in nees.items():
        assert lo <= np.mean(v) <= hi, (method, np.mean(v), lo, hi)


def test_hand_eye_covariance_api(rng: np.random.Generator) -> None:
    a, b, x, y = _hand_eye_data(rng, 60, 0.25, np.radians(0.1))
    for method in ("axxb", "axyb"):
        r = tt.hand_eye(a, b, method)
        for c in (r.em_to_optical_cov, r.sensor_to_marker_cov):
            assert c.shape == (6, 6) and np.allclose(c, c.T) and np.linalg.eigvalsh(c).min() > 0
        sd = np.sqrt(np.diag(r.em_to_optical_cov))
        assert np.allclose(r.rotation_sd_deg, np.degrees(sd[:3])) and np.allclose(r.translation_sd_mm, sd[3:])
        # 0.1° over the 1.5 m lever: X translation is known to ~0.5 mm, its rotation to ~0.04°.
        assert 0.1 < r.translation_sd_mm.max() < 2.0 and 0.01 < r.rotation_sd_deg.max() < 0.2
    p = tt.hand_eye_position_only(a, b[:, :3, 3])
    assert p.em_to_optical_cov.shape == (6, 6) and p.coil_in_marker_cov.shape == (3, 3)
    assert np.allclose(p.translation_sd_mm, np.sqrt(np.diag(p.em_to_optical_cov))[3:])
    assert p.rotation_sd_deg.shape == (3,)
    # Noise-free data: nothing is uncertain.
    a, b, _, _ = _hand_eye_data(rng, 20, 0.0, 0.0)
    assert tt.hand_eye(a, b).translation_sd_mm.max() < 1e-6


def test_hand_eye_and_registration_recover_truth_exactly(rng: np.random.Generator) -> None:
    a, b, x, y = _hand_eye_data(rng, 20, 0.0, 0.0)
    r = tt.hand_eye_position_only(a, b[:, :3, 3])
    assert np.abs(r.em_to_optical - x).max() < 1e-6
    assert np.abs(r.coil_in_marker - y[:3, 3]).max() < 1e-6
    moving = rng.uniform(-50, 50, (5, 3))
    truth = rigid(rot([1.0, 0.5, -0.3]), [1.0, 2.0, 3.0])
    reg = tt.register_points(moving @ (2.5 * truth[:3, :3]).T + truth[:3, 3], moving, scale=True)
    assert reg.scale == pytest.approx(2.5, rel=1e-12) and reg.fre_mm < 1e-9


def _path(seed: int):  # type: ignore[no-untyped-def]
    """A random smooth hand motion: per axis, eight sinusoids of 0.05–1 Hz, 15 mm each."""
    g = np.random.default_rng(seed)
    f, ph = g.uniform(0.05, 1.0, (3, 8)), g.uniform(0, 2 * np.pi, (3, 8))
    return lambda t: 15.0 * np.sin(2 * np.pi * f[None] * t[:, None, None] + ph[None]).sum(axis=2)


def _speed_stream(rng: np.random.Generator, t_ns: np.ndarray, lag_s: float, sigma: float, seed: int = 0) -> np.ndarray:
    """Positions of the tool on path `seed`, seen `lag_s` late, with per-stream noise σ."""
    p = _path(seed)(t_ns / 1e9 - lag_s)
    return p + rng.normal(0, sigma, p.shape)


def test_temporal_offset_within_stated_uncertainty() -> None:
    # 20 independent recordings with a 37.4 ms lag; mean (error / uncertainty)² in the 99 % χ²(1)
    # band: the jackknife uncertainty is neither optimistic nor very pessimistic.
    rng = np.random.default_rng(11)
    lag, runs, z2 = 0.0374, 20, []
    for k in range(runs):
        tf = np.arange(0, 30_000_000_000, 16_666_667, dtype=np.int64) + rng.integers(0, 1_000_000)
        tm = np.arange(0, 30_000_000_000, 25_000_000, dtype=np.int64) + rng.integers(0, 1_000_000)
        r = tt.temporal_calibration(tf, _speed_stream(rng, tf, 0.0, 0.3, k), tm, _speed_stream(rng, tm, lag, 0.5, k))
        z2.append(((r.offset_s - lag) / r.uncertainty_s) ** 2)
        assert abs(r.offset_s - lag) < 0.01
    lo, hi = tt.average_chi2_band(runs, 1, 0.99)
    assert lo <= np.mean(z2) <= hi, (np.mean(z2), lo, hi)


def test_pose_jitter_finds_a_tracker_s_white_noise() -> None:
    # A hand's sweeps (±40 mm at 0.4 Hz) and turns at 20 Hz with white noise of 0.12 mm and 0.15°
    # per axis: each σ within 12 % (the robust σ of ~1190 windows: 3.4 % each; 3.5σ), on seeds
    # the Rust unit test does not use.
    for seed, sp, sr_deg in ((21, 0.12, 0.15), (22, 0.3, 0.05)):
        rng = np.random.default_rng(seed)
        t = (np.arange(1200) * 50_000_000 + rng.integers(0, 2_000_000, 1200)).astype(np.int64)
        s = t * 1e-9
        poses = np.tile(np.eye(4), (len(t), 1, 1))
        for i, x in enumerate(s):
            smooth = rot(np.array([0.3 * np.sin(0.4 * x), 0.2 * np.cos(0.3 * x), 0.25 * x]))
            poses[i, :3, :3] = smooth @ rot(np.radians(sr_deg) * rng.standard_normal(3))
            poses[i, :3, 3] = [40 * np.sin(0.8 * np.pi * x), 15 * np.cos(0.5 * x), -900.0]
            poses[i, :3, 3] += sp * rng.standard_normal(3)
        j = tt.pose_jitter(t, poses)
        assert j.windows > 1100
        assert np.all(np.abs(np.asarray(j.position_sd_mm) / sp - 1) < 0.12), (j.position_sd_mm, sp)
        assert np.all(np.abs(np.asarray(j.orientation_sd_deg) / sr_deg - 1) < 0.12), (j.orientation_sd_deg, sr_deg)
        assert j.position_rms_sd_mm == pytest.approx(np.sqrt(np.mean(np.square(j.position_sd_mm))))
    # Bad input is named: seconds as floats, too few poses, time going back.
    with pytest.raises(tt.TiptrackError, match="int64 nanoseconds"):
        tt.pose_jitter(s, poses)
    with pytest.raises(tt.CalibrationError, match="need at least"):
        tt.pose_jitter(t[:10], poses[:10])
    back = t.copy()
    back[5] = back[4]
    with pytest.raises(tt.ConfigError, match="time stamps must increase"):
        tt.pose_jitter(back, poses)


def test_cli_jitter_measures_a_plus_file_and_writes_the_noise_into_tiptrack_toml(tmp_path: Path,
                                                                                capsys: pytest.CaptureFixture[str]) -> None:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python < 3.11
        import tomli as tomllib  # type: ignore[no-redef]
    rng = np.random.default_rng(23)
    t = (np.arange(900) * 50_000_000).astype(np.int64)
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    for i, x in enumerate(t * 1e-9):
        poses[i, :3, :3] = rot(np.array([0.2 * np.sin(0.5 * x), 0.1 * x, 0.0])) @ rot(np.radians(0.1) * rng.standard_normal(3))
        poses[i, :3, 3] = [30 * np.sin(0.6 * x), 10.0, -800.0 + 0.08 * rng.standard_normal()] + 0.08 * rng.standard_normal(3) * [1, 1, 0]
    f = _write_plus(tmp_path / "optical.igs.mha", t, {"ToolToTracker": poses})
    cfg = tmp_path / "tiptrack.toml"
    text = 'listen = "127.0.0.1:0"  # mine\n\n[[sensors]]\nname = "optical"\ndevice = "ToolToTracker"\nkind = "optical"\n'
    cfg.write_text(text)
    rc, out, _ = run_cli(capsys, "jitter", "--input", f, "--tool", "ToolToTracker", "--json", "--write-config", cfg, "--sensor", "optical")
    d = json.loads(out)
    assert rc == 0 and d["windows"] > 800
    assert all(abs(v / 0.08 - 1) < 0.15 for v in d["position_sd_mm"]), d
    assert all(abs(v / 0.1 - 1) < 0.15 for v in d["orientation_sd_deg"]), d
    opt = tomllib.loads(cfg.read_text())["sensors"][0]
    assert opt["noise_mm"] == pytest.approx(d["noise_mm"]) and opt["orientation_noise_deg"] == pytest.approx(d["orientation_noise_deg"])
    assert "# mine" in cfg.read_text()
    rc, out, _ = run_cli(capsys, "jitter", "--input", f, "--tool", "ToolToTracker")
    assert rc == 0 and "noise_mm" in out and "not the tracker's accuracy" in out
    rc, _, err = run_cli(capsys, "jitter", "--input", f, "--tool", "ToolToTracker", "--write-config", cfg, "--sensor", "em")
    assert rc == 2 and "no sensor named 'em'" in err
    rc, _, err = run_cli(capsys, "jitter", "--input", f, "--tool", "ToolToTracker", "--end-s", "0.5")
    assert rc == 2 and "need at least" in err


# --------------------------------------------------------------------------------------------
# The PLUS landmark recording, through the CLI


needs_plus = pytest.mark.skipif(not LANDMARKS.exists(), reason=f"shared PLUS data not found at {PLUS_DIR}")


@needs_plus
def test_cli_dwell_finds_the_eight_plus_landmarks(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = run_cli(capsys, "dwell", "--input", LANDMARKS, "--tool", "StylusToReference", "--json")
    assert rc == 0
    d = json.loads(out)
    marks = [x for x in d["dwells"] if x["landmark"]]
    assert d["landmarks"] == 8 and len(marks) == 8
    # The phantom: four landmarks on each of two parallel faces 133 mm apart (as the Rust test).
    z = np.sort([m["position_mm"][2] for m in marks])
    assert np.ptp(z[:4]) < 1.5 and np.ptp(z[4:]) < 1.5 and abs(z[4] - z[0] - 133.0) < 3.0
    assert all(m["rms_mm"] < 1.0 and m["samples"] >= 40 for m in marks)
    assert abs(np.linalg.norm(d["tip_offset_mm"]) - 111.4) < 2.0
    # Human output: one line per dwell, landmarks numbered, units printed.
    rc, out, _ = run_cli(capsys, "dwell", "--input", LANDMARKS, "--tool", "Stylus", "--reference", "ReferenceToTracker")
    assert rc == 0 and "10 dwells, 8 landmarks" in out and out.count("landmark\n") == 8 and "mm" in out


@needs_plus
def test_cli_pivot_and_register_on_the_plus_landmarks(capsys: pytest.CaptureFixture[str]) -> None:
    # The first touch (5.1–10.7 s) is a pivot about landmark 1: its tip offset agrees with the tip
    # the dwell detector estimates from all pivoting windows, within 1 mm (the touches' tip scatter).
    rc, out, _ = run_cli(capsys, "pivot", "--input", LANDMARKS, "--tool", "StylusToReference", "--start-s", "5.11",
                         "--end-s", "10.69", "--json")
    p = json.loads(out)
    assert rc == 0 and p["poses_used"] > 80 and p["rms_mm"] < 1.0
    assert abs(np.linalg.norm(p["tip_offset_mm"]) - 111.4) < 2.0
    # Its σ carries the residuals' pose-to-pose correlation (pivot.rs): ~0.5–0.8 mm, the scatter of
    # the eight touches' tip offsets (tests/test_calibration_sanity.py checks that χ²).
    assert 0.2 < max(p["tip_offset_sd_mm"]) < 1.5

    # The phantom stays put for the first four touches: registering the landmarks seen in the
    # reference frame onto the same touches in the tracker frame gives ReferenceToTracker, which
    # the tracker also reports; they must agree at the landmarks to the landmarks' own scatter
    # (dwell RMS ≤ 0.8 mm). One tip for both frames (the dwell detector's), so that a different
    # tip estimate per frame does not enter as a bias.
    rc, out, _ = run_cli(capsys, "dwell", "--input", LANDMARKS, "--tool", "StylusToReference", "--json")
    tip = ",".join(f"{v:.4f}" for v in json.loads(out)["tip_offset_mm"])
    rc, out, _ = run_cli(capsys, "register", "--fixed", f"{LANDMARKS}:StylusToTracker", "--moving",
                         f"{LANDMARKS}:StylusToReference", "--end-s", "31", "--tip", tip, "--radius-mm", "2", "--json")
    r = json.loads(out)
    assert rc == 0 and r["n_points"] == 4 and r["fre_mm"] < 1.0
    seq = plus.read(LANDMARKS)
    t = (seq.timestamps_ns - seq.timestamps_ns[0]) / 1e9
    ref = seq.transforms["ReferenceToTrackerTransform"][(t > 5) & (t < 30)].mean(axis=0)
    rc, out, _ = run_cli(capsys, "dwell", "--input", LANDMARKS, "--tool", "StylusToReference", "--end-s", "31", "--tip", tip,
                         "--radius-mm", "2", "--json")
    pts = np.array([x["position_mm"] for x in json.loads(out)["dwells"] if x["landmark"]])
    reg = np.array(r["matrix"])
    diff = (pts @ reg[:3, :3].T + reg[:3, 3]) - (pts @ ref[:3, :3].T + ref[:3, 3])
    assert np.linalg.norm(diff, axis=1).max() < 1.5


# --------------------------------------------------------------------------------------------
# CLI on synthetic files with known truth (PLUS, recording)


def _write_plus(path: Path, t_ns: np.ndarray, transforms: dict[str, np.ndarray]) -> Path:
    statuses = {}
    for name, m in transforms.items():
        st = np.where(np.isfinite(m).all(axis=(1, 2)), "OK", "INVALID")
        statuses[f"{name}Transform"] = st
    seq = plus.SequenceFile(timestamps_ns=t_ns, transforms={f"{n}Transform": m for n, m in transforms.items()}, statuses=statuses)
    return plus.write(seq, path)


def test_cli_pivot_handeye_on_plus_files(tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]) -> None:
    poses = pivot_poses(rng, 200, sigma_t=0.2)
    poses[[3, 50]] = np.nan  # two INVALID frames: dropped and counted
    t = np.arange(200, dtype=np.int64) * 50_000_000
    f = _write_plus(tmp_path / "pivot.igs.mha", t, {"StylusToTracker": poses})
    rc, out, _ = run_cli(capsys, "pivot", "--input", f, "--tool", "Stylus", "--json")
    d = json.loads(out)
    assert rc == 0 and d["poses_dropped"] == 2 and d["poses_used"] == 198
    err = np.array(d["tip_offset_mm"]) - TIP
    assert tt.nees(err, np.array(d["tip_offset_cov_mm2"])) < 16.27  # χ²(3) 99.9 % quantile
    rc, out, _ = run_cli(capsys, "pivot", "--input", f, "--tool", "StylusToTracker")
    assert "tip offset" in out and "RMS error" in out and "mm" in out

    a, b, x, _ = _hand_eye_data(rng, 40, 0.0, 0.0)
    f = _write_plus(tmp_path / "he.igs.mha", np.arange(40, dtype=np.int64) * 50_000_000, {"MarkerToOptical": a, "SensorToEM": b})
    rc, out, _ = run_cli(capsys, "handeye", "--input", f, "--tool", "MarkerToOptical", "--reference", "SensorToEM", "--json")
    assert rc == 0 and np.abs(np.array(json.loads(out)["matrix"]) - x).max() < 1e-6


def test_cli_handeye_states_its_uncertainty(tmp_path: Path, rng: np.random.Generator, capsys: pytest.CaptureFixture[str]) -> None:
    a, b, x, _ = _hand_eye_data(rng, 60, 0.25, np.radians(0.1))
    f = _write_plus(tmp_path / "he.igs.mha", np.arange(60, dtype=np.int64) * 50_000_000, {"MarkerToOptical": a, "SensorToEM": b})
    argv = ("handeye", "--input", f, "--tool", "MarkerToOptical", "--reference", "SensorToEM")
    rc, out, _ = run_cli(capsys, *argv, "--json")
    d = json.loads(out)
    old = {"matrix", "sensor_to_marker", "rms_translation_mm", "rms_rotation_deg", "method", "pairs", "rotation_spread_deg"}
    new = {"em_to_optical_cov", "rotation_sd_deg", "translation_sd_mm", "sensor_to_marker_cov",
           "sensor_to_marker_rotation_sd_deg", "sensor_to_marker_translation_sd_mm"}
    assert rc == 0 and old | new <= set(d)
    r = tt.hand_eye(a, b)
    assert np.allclose(d["em_to_optical_cov"], r.em_to_optical_cov) and np.allclose(d["translation_sd_mm"], r.translation_sd_mm)
    assert np.array(d["sensor_to_marker_cov"]).shape == (6, 6) and len(d["sensor_to_marker_rotation_sd_deg"]) == 3
    assert tt.nees(_pose_error(np.array(d["matrix"]), x), np.array(d["em_to_optical_cov"])) < 22.46  # χ²(6) 99.9 %
    rc, out, _ = run_cli(capsys, *argv)
    assert "X ± (1σ): rotation" in out and "Y ± (1σ): rotation" in out

    rc, out, _ = run_cli(capsys, *argv, "--position-only", "--json")
    d = json.loads(out)
    old = {"matrix", "coil_in_marker_mm", "rms_mm", "method", "pairs", "iterations"}
    new = {"em_to_optical_cov", "rotation_sd_deg", "translation_sd_mm", "coil_in_marker_cov_mm2", "coil_in_marker_sd_mm"}
    assert rc == 0 and old | new <= set(d) and np.array(d["coil_in_marker_cov_mm2"]).shape == (3, 3)


def test_cli_temporal_across_a_plus_file_and_a_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(5)
    lag = -0.052
    tf = np.arange(0, 30_000_000_000, 16_666_667, dtype=np.int64)
    tm = np.arange(0, 30_000_000_000, 25_000_000, dtype=np.int64) + 3_000_000
    pf, pm = _speed_stream(rng, tf, 0.0, 0.3), _speed_stream(rng, tm, lag, 0.5)

    def as_poses(p: np.ndarray) -> np.ndarray:
        m = np.repeat(np.eye(4)[None], len(p), axis=0)
        m[:, :3, 3] = p
        return m

    fa = _write_plus(tmp_path / "optical.igs.mha", tf, {"ToolToTracker": as_poses(pf)})
    seq = plus.read(_write_plus(tmp_path / "em.igs.mha", tm, {"SensorToEM": as_poses(pm)}))
    fb = recording.write(recording.from_sequence(seq), tmp_path / "em.jsonl")
    rc, out, _ = run_cli(capsys, "temporal", "--fixed", f"{fa}:ToolToTracker", "--moving", f"{fb}:SensorToEM", "--json")
    d = json.loads(out)
    assert rc == 0 and set(d) >= {"offset_s", "uncertainty_s"}
    assert abs(d["offset_s"] - lag) < 4 * d["uncertainty_s"] + 1e-4
    rc, out, _ = run_cli(capsys, "temporal", "--fixed", f"{fa}:ToolToTracker", "--moving", f"{fb}:SensorToEM")
    assert " ms ± " in out

    # Chained into tiptrack.toml: the EM sensor's online clock starts at the offset, within 3σ.
    try:
        import tomllib
    except ModuleNotFoundError:  # Python < 3.11
        import tomli as tomllib  # type: ignore[no-redef]
    cfg = tmp_path / "tiptrack.toml"
    text = ('listen = "127.0.0.1:0"  # mine\n\n[[sensors]]\nname = "optical"\ndevice = "ToolToTracker"\nkind = "optical"\n\n'
            '[[sensors]]\nname = "em"\ndevice = "SensorToEM"\nkind = "em"\nclock_offset_ms = 0.0  # a guess\n')
    cfg.write_text(text)
    rc, out, _ = run_cli(capsys, "temporal", "--fixed", f"{fa}:ToolToTracker", "--moving", f"{fb}:SensorToEM", "--json",
                         "--write-config", cfg, "--sensor", "em")
    d = json.loads(out)
    em = tomllib.loads(cfg.read_text())["sensors"][1]
    sd = max(5.0, 3e3 * d["uncertainty_s"])
    assert rc == 0 and em["clock"] == "online" and em["clock_offset_ms"] == d["offset_s"] * 1e3
    assert em["clock_offset_sd_ms"] == pytest.approx(sd) and d["written"]["clock_offset_sd_ms"] == pytest.approx(sd)
    assert "# mine" in cfg.read_text() and "# a guess" not in cfg.read_text()  # the old value's comment went with it
    from tiptrack.commands.serve import serve  # the service takes it: the search starts there

    status = serve({**tomllib.loads(cfg.read_text()), "connect": ["127.0.0.1:9"], "log": False}, duration_s=0.2)
    clock = status["sensors"][1]["clock"]
    assert clock["source"] == "online" and clock["offset_ms"] == pytest.approx(d["offset_s"] * 1e3, abs=1e-3)
    rc, _, err = run_cli(capsys, "temporal", "--fixed", f"{fa}:ToolToTracker", "--moving", f"{fb}:SensorToEM",
                         "--write-config", cfg, "--sensor", "us")
    assert rc == 2 and "no sensor named 'us'" in err
    cfg.write_text(text.replace("clock_offset_ms = 0.0  # a guess", "clock_drift_ppm = 20.0"))
    rc, _, err = run_cli(capsys, "temporal", "--fixed", f"{fa}:ToolToTracker", "--moving", f"{fb}:SensorToEM",
                         "--write-config", cfg, "--sensor", "em")
    assert rc == 2 and "clock_drift_ppm" in err and "set it by hand" in err
    assert "clock_drift_ppm = 20.0" in cfg.read_text() and "online" not in cfg.read_text()  # refused: nothing written


# --------------------------------------------------------------------------------------------
# Bad input


def test_degenerate_motion_says_what_is_missing(rng: np.random.Generator) -> None:
    # Hand-eye with pure translation: no rotation at all.
    a = np.array([rigid(np.eye(3), rng.uniform(-100, 100, 3)) for _ in range(20)])
    with pytest.raises(tt.CalibrationError, match=r"pure translation.*need ≥ 10° about two non-parallel axes"):
        tt.hand_eye(a, a)
    with pytest.raises(tt.CalibrationError, match=r"pure translation"):
        tt.hand_eye(a, a, "axyb")
    # Pivot rocked 2° only.
    with pytest.raises(tt.CalibrationError, match=r"pivot: rotation spread \d+\.\d° is too small, need ≥ 15°"):
        tt.pivot_calibration(pivot_poses(rng, 50, amp_deg=1.0, spin_deg=1.0))
    # Pivot rocked about one axis only.
    one = np.array([rigid(rot([np.radians(a), 0, 0]), PIVOT - rot([np.radians(a), 0, 0]) @ TIP) for a in np.linspace(-30, 30, 40)])
    with pytest.raises(tt.CalibrationError, match=r"one axis only.*need ≥ 15° about a second"):
        tt.pivot_calibration(one)
    # Temporal with a tool that never moves in the moving stream.
    t = np.arange(0, 20_000_000_000, 20_000_000, dtype=np.int64)
    with pytest.raises(tt.CalibrationError, match=r"no motion in the moving stream, speed std 0\.\d+ mm/s, need ≥ 1\.0 mm/s"):
        tt.temporal_calibration(t, _speed_stream(rng, t, 0, 0.1), t, np.zeros((t.size, 3)))
    # Collinear fiducials.
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    with pytest.raises(tt.CalibrationError, match="collinear"):
        tt.register_points(line, line)


def test_bad_arrays_get_their_specific_errors(rng: np.random.Generator) -> None:
    poses = pivot_poses(rng, 30)
    poses[4, 0, 0] = np.nan
    with pytest.raises(tt.InvalidInputError, match=r"tool_to_tracker\[4\] is not finite"):
        tt.pivot_calibration(poses)
    with pytest.raises(tt.DimensionError, match=r"\(n, 4, 4\)"):
        tt.pivot_calibration(np.zeros((5, 3, 4)))
    with pytest.raises(tt.DimensionError, match="marker_to_optical has 3 entries but sensor_to_em has 2"):
        tt.hand_eye(poses[:3], poses[:2])
    with pytest.raises(tt.TimeOrderError):
        tt.detect_dwells(np.array([0, 0], dtype=np.int64), poses[:2] * 0 + np.eye(4))
    with pytest.raises(tt.DimensionError, match="int64 nanoseconds"):
        tt.detect_dwells(np.array([0.0, 1.0]), np.repeat(np.eye(4)[None], 2, axis=0))
    with pytest.raises(tt.ConfigError, match="method"):
        tt.pivot_calibration(poses, "svd")
    # Every calibration failure is a TiptrackError and so a ValueError.
    assert issubclass(tt.CalibrationError, tt.TiptrackError) and issubclass(tt.CalibrationError, ValueError)


def test_cli_missing_tool_lists_the_names_there(capsys: pytest.CaptureFixture[str]) -> None:
    ndi = Path(__file__).parent / "data" / "ndi_track_polaris.tsv"
    rc, _, err = run_cli(capsys, "pivot", "--input", ndi, "--tool", "Needle")
    assert rc == 2
    assert "InvalidInputError" in err and "no transform 'Needle'" in err
    assert "StylusToTracker" in err and "ReferenceToTracker" in err


@needs_plus
def test_cli_degenerate_and_missing_on_the_plus_file(capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = run_cli(capsys, "pivot", "--input", LANDMARKS, "--tool", "NeedleToTracker")
    assert rc == 2 and "ReferenceToTracker, StylusToTracker" in err
    # The stylus lying still for the first 3 s: no rotation, and the CLI says how much is needed.
    rc, _, err = run_cli(capsys, "pivot", "--input", LANDMARKS, "--tool", "StylusToReference", "--end-s", "3")
    assert rc == 2 and "CalibrationError" in err and "need ≥ 15°" in err
    # An NDI export without --frame-hz has no time for a temporal calibration: said so.
    ndi = Path(__file__).parent / "data" / "ndi_track_polaris.tsv"
    rc, _, err = run_cli(capsys, "temporal", "--fixed", f"{ndi}:Stylus", "--moving", f"{LANDMARKS}:StylusToTracker")
    assert rc == 2 and "--frame-hz" in err
