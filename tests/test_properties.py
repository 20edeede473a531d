"""Property tests: covariances stay symmetric positive definite over long runs with random
irregular intervals (including 0 and sub-microsecond) and random measurement noise."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import tiptrack as tt

dts = st.one_of(st.just(0), st.integers(1, 1_000), st.integers(1_000, 50_000_000), st.integers(50_000_000, 2_000_000_000))


def _spd(p: np.ndarray) -> bool:
    return bool(np.allclose(p, p.T, rtol=0, atol=1e-12 * max(1.0, np.abs(p).max())) and np.linalg.eigvalsh(p).min() > 0)


@settings(max_examples=40, deadline=None)
@given(st.lists(dts, min_size=50, max_size=300), st.integers(0, 2**32 - 1), st.floats(1e-4, 1e2), st.floats(1e-3, 1e5))
def test_kf_covariance_stays_spd(steps, seed, r_var, q):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    h = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf = tt.KalmanFilter(np.zeros(6), np.eye(6) * 100.0, model=tt.ConstantVelocity(q), H=h, R=np.eye(3) * r_var)
    for dt in steps:
        kf.predict(dt)
        kf.update(rng.normal(0, 100, 3))
        assert _spd(kf.P)


@settings(max_examples=25, deadline=None)
@given(st.lists(dts, min_size=50, max_size=200), st.integers(0, 2**32 - 1), st.sampled_from(["ca", "singer"]))
def test_nine_state_models_stay_spd(steps, seed, kind):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    model = tt.ConstantAcceleration(1e5) if kind == "ca" else tt.Singer(2.0, 500.0)
    trk = tt.LocalTracker("em", model, np.eye(3) * 0.5, gate_probability=None)  # 50 mm noise: no gate
    t = 0
    for dt in steps:
        t += max(dt, 1)
        track = trk.update(t, rng.normal(0, 50, 3))
        assert _spd(track.P)


@settings(max_examples=25, deadline=None)
@given(st.lists(dts, min_size=30, max_size=150), st.integers(0, 2**32 - 1))
def test_ukf_and_imm_covariances_stay_spd(steps, seed):  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(seed)
    cv = tt.ConstantVelocity(100.0)
    ukf = tt.UnscentedKalmanFilter(np.zeros(6), np.eye(6) * 10.0, model=cv, measurement=tt.PositionMeasurement(), R=np.eye(3))
    imm = tt.Imm(np.zeros(6), np.eye(6) * 10.0, models=[cv, tt.ConstantVelocity(1e4)], mu=[0.5, 0.5], R=np.eye(3), sojourn_times=[1.0, 0.2])
    for dt in steps:
        ukf.predict(dt)
        imm.predict(dt)
        z = rng.normal(0, 20, 3)
        ukf.update(z)
        imm.update(z)
        assert _spd(ukf.P) and _spd(imm.P)
        assert abs(sum(imm.mu) - 1) < 1e-12
