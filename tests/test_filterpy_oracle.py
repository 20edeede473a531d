"""Cross-checks against filterpy on identical inputs: KF, UKF and IMM agree to 1e-9 (relative)."""

import numpy as np
import pytest

import tiptrack as tt

filterpy = pytest.importorskip("filterpy")
from filterpy.kalman import IMMEstimator, KalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter  # noqa: E402

H = np.hstack([np.eye(3), np.zeros((3, 3))])


def close(a, b, rtol=1e-9):  # type: ignore[no-untyped-def]
    a, b = np.asarray(a), np.asarray(b)
    scale = max(np.max(np.abs(b)), 1e-300)
    return np.max(np.abs(a - b)) <= rtol * scale


def test_kf_matches_filterpy_with_irregular_intervals(rng):  # type: ignore[no-untyped-def]
    cv = tt.ConstantVelocity(300.0)
    p0 = np.diag([4.0, 4, 4, 400, 400, 400])
    r = np.array([[0.3, 0.05, 0.0], [0.05, 0.2, 0.01], [0.0, 0.01, 0.5]])
    ours = tt.KalmanFilter(np.zeros(6), p0, model=cv, H=H, R=r)
    ref = KalmanFilter(dim_x=6, dim_z=3)
    ref.x, ref.P = np.zeros(6), p0.copy()
    for k in range(300):
        dt = int(rng.integers(1, 60_000_000))
        ours.predict(dt)
        ref.predict(F=cv.transition(dt), Q=cv.process_noise(dt))
        z = rng.normal(0, 10, 3) + k
        up = ours.update(z)
        ref.update(z, R=r, H=H)
        assert close(ours.x, ref.x) and close(ours.P, ref.P), f"step {k}"
        assert close(up.K, ref.K) and close(up.S, ref.S) and close(up.innovation, ref.y)
        assert np.isclose(up.log_likelihood, ref.log_likelihood, rtol=1e-9)


def _rb(origin):  # type: ignore[no-untyped-def]
    def hx(x):  # type: ignore[no-untyped-def]
        d = x[:3] - origin
        return np.array([np.linalg.norm(d), np.arctan2(d[1], d[0]), np.arctan2(d[2], np.hypot(d[0], d[1]))])

    return hx


@pytest.mark.parametrize("nonlinear", [False, True])
def test_ukf_matches_filterpy(rng, nonlinear):  # type: ignore[no-untyped-def]
    cv = tt.ConstantVelocity(100.0)
    origin = np.array([400.0, -300.0, -200.0])
    if nonlinear:
        meas, hx, r = tt.RangeBearing(origin), _rb(origin), np.diag([0.25, 1e-6, 1e-6])
    else:
        meas, hx, r = tt.PositionMeasurement(), (lambda x: x[:3]), np.eye(3) * 0.1
    x0 = np.array([10.0, 20.0, 30.0, 5.0, -3.0, 1.0])
    p0 = np.diag([4.0, 4, 4, 100, 100, 100])
    ours = tt.UnscentedKalmanFilter(x0, p0, model=cv, measurement=meas, R=r, alpha=0.5, beta=2.0, kappa=0.0)
    pts = MerweScaledSigmaPoints(6, alpha=0.5, beta=2.0, kappa=0.0)
    dt_box = {"dt": 0}
    ref = UnscentedKalmanFilter(6, 3, 0.01, hx=hx, fx=lambda x, dt: cv.transition(dt_box["dt"]) @ x, points=pts)
    ref.x, ref.P, ref.R = x0.copy(), p0.copy(), r
    truth = x0.copy()
    for k in range(200):
        dt = int(rng.integers(5_000_000, 40_000_000))
        dt_box["dt"] = dt
        truth = cv.transition(dt) @ truth
        ours.predict(dt)
        ref.Q = cv.process_noise(dt)
        ref.predict()
        # Our UKF draws the update's sigma points from the predicted (x, P), Q included
        # (Wan & van der Merwe); filterpy reuses the propagated ones unless told otherwise.
        ref.sigmas_f = pts.sigma_points(ref.x, ref.P)
        z = hx(truth) + rng.multivariate_normal(np.zeros(3), r)
        ours.update(z)
        ref.update(z)
        assert close(ours.x, ref.x) and close(ours.P, ref.P), f"step {k}"


def test_imm_matches_filterpy(rng):  # type: ignore[no-untyped-def]
    dt = 16_666_667
    slow, fast = tt.ConstantVelocity(1.0), tt.ConstantVelocity(5_000.0)
    p0 = np.diag([1.0, 1, 1, 100, 100, 100])
    r = np.eye(3) * 0.04
    m = np.array([[0.97, 0.03], [0.10, 0.90]])
    ours = tt.Imm(np.zeros(6), p0, models=[slow, fast], mu=[0.6, 0.4], R=r, transition=m)

    def fp(model):  # type: ignore[no-untyped-def]
        kf = KalmanFilter(dim_x=6, dim_z=3)
        kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = np.zeros(6), p0.copy(), model.transition(dt), model.process_noise(dt), H, r
        return kf

    ref = IMMEstimator([fp(slow), fp(fast)], np.array([0.6, 0.4]), m)
    pos = np.zeros(3)
    for k in range(300):
        vel = np.array([30.0, 0, 0]) if (k // 50) % 2 else np.array([0.0, 5, 0])
        pos = pos + vel * dt * 1e-9 + (rng.normal(0, 2, 3) if k % 37 == 0 else 0)
        z = pos + rng.normal(0, 0.2, 3)
        ours.predict(dt)
        ref.predict()
        ours.update(z)
        ref.update(z)
        assert close(ours.mu, ref.mu) and close(ours.x, ref.x) and close(ours.P, ref.P), f"step {k}"
