"""Monte Carlo consistency, fixed seeds: ANEES and average NIS inside their 95 % χ² bands
(Bar-Shalom, Li & Kirubarajan 2001, §5.4), for the KF (linear) and the UKF (range/bearing)."""

import numpy as np

import tiptrack as tt
from conftest import cv_truth

RUNS = 100
LAST = 299


def _run_kf(rng):  # type: ignore[no-untyped-def]
    cv = tt.ConstantVelocity(500.0)
    r = np.diag([0.04, 0.09, 0.25])
    h = np.hstack([np.eye(3), np.zeros((3, 3))])
    p0 = np.diag([1.0, 1, 1, 400, 400, 400])
    nees = np.zeros((RUNS, 300))
    nis = np.zeros((RUNS, 300))
    for m in range(RUNS):
        dts = rng.integers(5_000_000, 30_000_000, 300)
        x = cv_truth(cv, dts, rng)
        kf = tt.KalmanFilter(x[0] + rng.multivariate_normal(np.zeros(6), p0), p0, model=cv, H=h, R=r)
        for k in range(300):
            kf.predict(int(dts[k]))
            up = kf.update(x[k + 1, :3] + rng.multivariate_normal(np.zeros(3), r))
            nees[m, k] = tt.nees(kf.x - x[k + 1], kf.P)
            nis[m, k] = up.nis
    return nees, nis


def _run_ukf(rng):  # type: ignore[no-untyped-def]
    cv = tt.ConstantVelocity(200.0)
    origin = np.array([-300.0, 250.0, -400.0])
    meas = tt.RangeBearing(origin)
    r = np.diag([0.5**2, 2e-3**2, 2e-3**2])
    p0 = np.diag([4.0, 4, 4, 100, 100, 100])
    nees = np.zeros((RUNS, 300))
    nis = np.zeros((RUNS, 300))

    def hx(x):  # type: ignore[no-untyped-def]
        d = x[:3] - origin
        return np.array([np.linalg.norm(d), np.arctan2(d[1], d[0]), np.arctan2(d[2], np.hypot(d[0], d[1]))])

    for m in range(RUNS):
        dts = rng.integers(10_000_000, 40_000_000, 300)
        x = cv_truth(cv, dts, rng, v0_sigma=10.0)
        ukf = tt.UnscentedKalmanFilter(x[0] + rng.multivariate_normal(np.zeros(6), p0), p0, model=cv, measurement=meas, R=r)
        for k in range(300):
            ukf.predict(int(dts[k]))
            up = ukf.update(hx(x[k + 1]) + rng.multivariate_normal(np.zeros(3), r))
            nees[m, k] = tt.nees(ukf.x - x[k + 1], ukf.P)
            nis[m, k] = up.nis
    return nees, nis


def _assert_inside(nees, nis):  # type: ignore[no-untyped-def]
    """At the final step: ANEES over the M runs ~ χ²(6M)/M and average NIS ~ χ²(3M)/M. Over
    steps 50..299 the time average of those must also lie inside the same bands (a time average
    of correlated per-step values varies less than one step, so this band is conservative)."""
    lo6, hi6 = tt.average_chi2_band(RUNS, 6)
    lo3, hi3 = tt.average_chi2_band(RUNS, 3)
    for what, v, lo, hi in [
        ("ANEES at the last step", nees[:, LAST].mean(), lo6, hi6),
        ("average NIS at the last step", nis[:, LAST].mean(), lo3, hi3),
        ("ANEES averaged over steps 50..299", nees[:, 50:].mean(), lo6, hi6),
        ("average NIS over steps 50..299", nis[:, 50:].mean(), lo3, hi3),
    ]:
        assert lo <= v <= hi, f"{what} = {v:.3f} outside [{lo:.3f}, {hi:.3f}]"


def test_kf_is_consistent():  # type: ignore[no-untyped-def]
    _assert_inside(*_run_kf(np.random.default_rng(11)))


def test_ukf_is_consistent_on_range_bearing():  # type: ignore[no-untyped-def]
    _assert_inside(*_run_ukf(np.random.default_rng(12)))


def test_an_overconfident_filter_is_caught():  # type: ignore[no-untyped-def]
    """The same check fails when R is understated by 4x: the test can fail."""
    rng = np.random.default_rng(13)
    cv = tt.ConstantVelocity(500.0)
    r_true = np.eye(3) * 0.25
    h = np.hstack([np.eye(3), np.zeros((3, 3))])
    p0 = np.diag([1.0, 1, 1, 400, 400, 400])
    nis = []
    for _ in range(RUNS):
        dts = rng.integers(5_000_000, 30_000_000, 100)
        x = cv_truth(cv, dts, rng)
        kf = tt.KalmanFilter(x[0], p0, model=cv, H=h, R=r_true / 4)
        for k in range(100):
            kf.predict(int(dts[k]))
            last = kf.update(x[k + 1, :3] + rng.multivariate_normal(np.zeros(3), r_true))
        nis.append(last.nis)
    assert np.mean(nis) > tt.average_chi2_band(RUNS, 3)[1]
