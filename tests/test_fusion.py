"""Fusion center through Python: the same numbers as numpy oracles over the center's own joint
covariance, bad input counted by reason (or a specific exception), and a small Monte Carlo."""

import numpy as np
import pytest

import tiptrack as tt
from tiptrack.bench import _FUSION_SENSORS, FUSION_Q, blue_numpy, fusion_stream

NAMES = ["optical", "em", "us"]
WINDOW = 150_000_000


def _trackers(r_scale: float = 1.0):  # type: ignore[no-untyped-def]
    return [
        tt.LocalTracker(n, tt.ConstantVelocity(FUSION_Q), np.eye(3) * (s * r_scale) ** 2, clock_offset_ns=off, init_velocity_var=2500.0)
        for n, (_, off, s) in zip(NAMES, _FUSION_SENSORS)
    ]


def _center():  # type: ignore[no-untyped-def]
    return tt.FusionCenter(NAMES, tt.ConstantVelocity(FUSION_Q), window_ns=WINDOW)


def _fed(seconds: float = 1.0):  # type: ignore[no-untyped-def]
    """A center fed track by track (the per-call path), and the last arrival time."""
    ev = fusion_stream(seconds)
    trackers, c = _trackers(), _center()
    for s, t, z, a in zip(ev["sensor"], ev["t_sensor_ns"], ev["z"], ev["arrival_ns"]):
        assert c.on_track(int(s), trackers[s].update(int(t), z), int(a))
    return c, int(ev["arrival_ns"][-1])


def test_optimal_fusion_is_the_blue_over_the_joint_covariance():
    c, t = _fed()
    f = c.fuse(t)
    names, xs, sigma = c.joint(t)
    assert names == NAMES == f.sensors and f.tracks_used == 3 and f.method == "optimal"
    x, p = blue_numpy(xs, sigma)
    assert np.allclose(f.x, x, rtol=0, atol=1e-9 * np.abs(x).max())
    assert np.allclose(f.P, p, rtol=0, atol=1e-9 * np.abs(p).max())
    # The gains sum to I and give the fused state; the cross-covariances are not negligible.
    g = c.gains()
    assert g.shape == (3, 6, 6) and np.allclose(g.sum(axis=0), np.eye(6), atol=1e-12)
    assert np.allclose(np.einsum("kij,kj->i", g, xs), f.x, atol=1e-9 * np.abs(x).max())
    assert np.abs(sigma[:6, 6:12]).max() > 0.1 * np.abs(sigma[:6, :6]).max()
    # The patent's form gives the same covariance: P_f = M_n − N'M⁻¹N.
    pt = c.patent_terms(t)
    assert pt["sensors"] == NAMES and pt["M"].shape == (12, 12) and pt["N"].shape == (12, 6)
    p_patent = pt["M_n"] - pt["N"].T @ np.linalg.solve(pt["M"], pt["N"])
    assert np.allclose(p_patent, f.P, rtol=0, atol=1e-8 * np.abs(p).max())


def test_independent_is_the_inverse_sum_and_ci_minimises_the_trace():
    c, t = _fed()
    _, xs, sigma = c.joint(t)
    ps = [sigma[6 * i : 6 * i + 6, 6 * i : 6 * i + 6] for i in range(3)]
    infos = [np.linalg.inv(p) for p in ps]
    ind = c.fuse(t, "independent")
    p_ind = np.linalg.inv(sum(infos))
    assert np.allclose(ind.P, p_ind, rtol=0, atol=1e-9 * np.abs(p_ind).max())
    assert np.allclose(ind.x, p_ind @ sum(i @ x for i, x in zip(infos, xs)), atol=1e-8)
    ci = c.fuse(t, "ci_full_trace")
    grid = [
        np.linalg.inv(a * infos[0] + b * infos[1] + (1 - a - b) * infos[2])
        for a in np.linspace(0, 1, 41)
        for b in np.linspace(0, 1 - a, max(2, int(41 * (1 - a))))
    ]
    # No ω on a grid of the simplex gives a smaller trace (of the whole P, or of its position block).
    assert np.trace(ci.P) <= min(np.trace(g) for g in grid) * (1 + 1e-9)
    ci_pos = c.fuse(t, "ci_trace")
    assert ci_pos.method == "ci_trace" and np.trace(ci_pos.P[:3, :3]) <= min(np.trace(g[:3, :3]) for g in grid) * (1 + 1e-9)
    assert np.trace(ci_pos.P[:3, :3]) <= np.trace(ci.P[:3, :3]) * (1 + 1e-9)
    ci_det = c.fuse(t, "ci_full_det")
    assert ci_det.method == "ci_full_det" and np.linalg.det(ci_det.P) <= np.linalg.det(ci.P) * (1 + 1e-9)
    ci_pdet = c.fuse(t, "ci_det")
    assert np.linalg.det(ci_pdet.P[:3, :3]) <= min(np.linalg.det(g[:3, :3]) for g in grid) * (1 + 1e-9)
    # The naive fusion claims less uncertainty than the optimum; CI more.
    opt = c.fuse(t)
    assert np.trace(ind.P) < np.trace(opt.P) < np.trace(ci.P)
    with pytest.raises(tt.ConfigError, match="ci_trace"):
        c.fuse(t, "bogus")


def test_batch_run_events_equals_the_per_track_path():
    ev = fusion_stream(1.0)
    trackers, c = _trackers(), _center()
    out = c.run_events(trackers, ev["sensor"], ev["t_sensor_ns"], ev["z"], ev["arrival_ns"], fusion_period_ns=20_000_000)
    assert out["accepted"] == len(ev["sensor"]) and out["tracker_errors"] == 0 and out["unknown_sensor"] == 0
    assert np.all(np.diff(out["t_ns"]) == 20_000_000) and out["x"].shape == (len(out["t_ns"]), 6)
    # The same stream one call per track, fusing at the same times once the same events are in.
    trackers2, c2 = _trackers(), _center()
    k = 0
    for t_f, x_f, p_f in zip(out["t_ns"], out["x"], out["P"]):
        while k < len(ev["sensor"]) and ev["arrival_ns"][k] <= t_f:
            s = int(ev["sensor"][k])
            c2.on_track(s, trackers2[s].update(int(ev["t_sensor_ns"][k]), ev["z"][k]), int(ev["arrival_ns"][k]))
            k += 1
        f = c2.fuse(int(t_f))
        assert np.array_equal(f.x, x_f) and np.array_equal(f.P, p_f)
    for k in range(k, len(ev["sensor"])):
        s = int(ev["sensor"][k])
        c2.on_track(s, trackers2[s].update(int(ev["t_sensor_ns"][k]), ev["z"][k]), int(ev["arrival_ns"][k]))
    # The trackers were given back with their state: they go on from the last measurement.
    assert [t.last_time_ns for t in trackers] == [t.last_time_ns for t in trackers2]
    assert c.reorder_stats() == c2.reorder_stats()


def test_bad_tracks_are_counted_by_reason_and_change_nothing():
    c, t = _fed(0.5)
    before = c.fuse(t)
    tr = tt.LocalTracker("optical", tt.ConstantVelocity(FUSION_Q), np.eye(3) * 0.0625, clock_offset_ns=3_000_000)
    first = tr.update(t + 3_000_000 - 1_000_000, [1.0, 2.0, 3.0])
    assert not c.on_track("nope", first, t)  # unknown name
    assert not c.on_track(7, first, t)  # unknown index
    track = tr.update(t + 3_000_000, [1.0, 2.0, 3.0])
    assert not c.on_track("optical", track, t - 10_000_000)  # 10 ms before it was made
    r = c.rejections()
    assert (r["unknown_sensor"], r["from_the_future"]) == (2, 1) and sum(r.values()) == 3
    assert "nope" in c.last_rejections[0] and "optical" in c.last_rejections[-1]
    assert np.array_equal(c.fuse(t).x, before.x) and np.array_equal(c.fuse(t).P, before.P)
    # A duplicate and an older track of one sensor.
    c2, t2 = _fed(0.5)
    tr2 = _trackers()
    ev = fusion_stream(0.5)
    tracks = [(int(s), tr2[s].update(int(ts), z), int(a)) for s, ts, z, a in zip(ev["sensor"], ev["t_sensor_ns"], ev["z"], ev["arrival_ns"])]
    s, last, a = tracks[-1]
    assert not c2.on_track(s, last, a)
    older = [x for x in tracks if x[0] == s][-2]
    assert not c2.on_track(s, older[1], a)
    r2 = c2.rejections()
    assert (r2["duplicate"], r2["out_of_order_within_sensor"]) == (1, 1)
    # Wiring mistakes and wrong sizes are exceptions, not data.
    optical = next(tr for si, tr, _ in tracks if si == 0)
    with pytest.raises(tt.InvalidInputError, match="given as sensor"):
        c2.on_track("em", optical, a)
    ca = tt.LocalTracker("optical", tt.ConstantAcceleration(10.0), np.eye(3))
    with pytest.raises(tt.DimensionError):
        c2.on_track(0, ca.update(0, [0.0, 0, 0]), 0)


def test_bad_measurements_in_the_batch_are_counted_and_the_rest_go_on():
    ev = fusion_stream(0.5)
    n = len(ev["sensor"])
    r = np.tile(np.eye(3) * 0.25, (n, 1, 1))
    r[10] = np.diag([1.0, -1.0, 1.0])  # not positive definite: the local tracker refuses it
    sensor = ev["sensor"].copy()
    sensor[20] = 5  # no such sensor
    c = _center()
    out = c.run_events(_trackers(), sensor, ev["t_sensor_ns"], ev["z"], ev["arrival_ns"], R=r)
    assert (out["tracker_errors"], out["unknown_sensor"], out["accepted"]) == (1, 1, n - 2)
    with pytest.raises(tt.DimensionError, match=r"\(%d, 3, 3\)" % n):
        c.run_events(_trackers(), sensor, ev["t_sensor_ns"], ev["z"], ev["arrival_ns"], R=r[:, :2])
    with pytest.raises(tt.TimeOrderError):
        c.run_events(_trackers(), sensor, ev["t_sensor_ns"], ev["z"], ev["arrival_ns"][::-1].copy())
    with pytest.raises(tt.ConfigError, match="one tracker per sensor"):
        c.run_events(_trackers()[:2], sensor, ev["t_sensor_ns"], ev["z"], ev["arrival_ns"])


def test_fusion_requests_outside_what_is_held_are_specific_errors():
    c = _center()
    with pytest.raises(tt.InvalidInputError, match="no track"):
        c.fuse(0)
    c, t = _fed(1.0)
    with pytest.raises(tt.TimeOrderError, match="oldest"):
        c.fuse(t - 500_000_000)
    with pytest.raises(tt.ConfigError):
        tt.FusionCenter(["a", "a"], tt.ConstantVelocity(1.0), window_ns=0)
    with pytest.raises(tt.ConfigError):
        tt.FusionCenter([], tt.ConstantVelocity(1.0), window_ns=0)


def test_centralized_filter_agrees_with_the_fused_track():
    ev = fusion_stream(1.0)
    trackers, c = _trackers(), _center()
    z_ref = tt.CentralizedFilter(NAMES, tt.ConstantVelocity(FUSION_Q), WINDOW, init_velocity_var=2500.0)
    c.run_events(trackers, ev["sensor"], ev["t_sensor_ns"], ev["z"], ev["arrival_ns"], centralized=z_ref)
    t = int(ev["arrival_ns"][-1])
    x, p = z_ref.estimate(t)
    f = c.fuse(t)
    assert sum(z_ref.rejections().values()) == 0 and z_ref.filter_failures == 0
    # Centralized is the optimum: never less certain in position than the distributed fusion.
    assert np.trace(p[:3, :3]) <= np.trace(f.P[:3, :3]) * (1 + 1e-9)
    assert np.linalg.norm(x[:3] - f.x[:3]) < 5.0
    assert not z_ref.on_measurement("em", t - 1_000_000_000, [0.0, 0, 0], np.eye(3), t)  # too late
    assert z_ref.rejections()["too_late"] == 1


def test_monte_carlo_fused_is_consistent_and_independent_is_overconfident():
    """Linear-Gaussian truth (CV, q = 200) seen by the three sensors with their delays, fused live
    every 20 ms; ANEES over 40 runs at 5 times after a 0.5 s warm-up, against the χ² band."""
    runs, model = 40, tt.ConstantVelocity(FUSION_Q)
    rng = np.random.default_rng(3)
    times = np.arange(6, 11) * 100_000_000
    anees = {"optimal": np.zeros(len(times)), "independent": np.zeros(len(times))}
    for _ in range(runs):
        per = [1 + int(rng.uniform() * p) + np.arange(int(1.1e9 / p)) * p for p, _, _ in _FUSION_SENSORS]
        grid = np.unique(np.concatenate(per + [times, [0]]))
        x = np.zeros((len(grid), 6))
        x[0, :3], x[0, 3:] = rng.normal(0, 50, 3), rng.normal(0, 50, 3)
        for k in range(1, len(grid)):
            dt = int(grid[k] - grid[k - 1])
            x[k] = model.transition(dt) @ x[k - 1] + np.linalg.cholesky(model.process_noise(dt)) @ rng.standard_normal(6)
        truth = dict(zip(grid.tolist(), x))
        sensor, ts, z, arrival = [], [], [], []
        for s, (t_ref, (_, off, sig)) in enumerate(zip(per, _FUSION_SENSORS)):
            sensor += [s] * len(t_ref)
            ts += list(t_ref + off)
            z += [truth[int(t)][:3] + rng.normal(0, sig, 3) for t in t_ref]
            arrival += list(np.maximum.accumulate(t_ref + rng.uniform(5e6, 120e6, len(t_ref)).astype(np.int64)))
        order = np.lexsort((sensor, arrival))
        ev = [np.array(sensor)[order], np.array(ts)[order], np.array(z)[order], np.array(arrival)[order]]
        for m in anees:
            out = _center().run_events(_trackers(), *ev, method=m)
            for i, t in enumerate(times):
                k = int(np.searchsorted(out["t_ns"], t))
                assert out["t_ns"][k] == t and out["tracks_used"][k] == 3
                anees[m][i] += tt.nees(truth[int(t)] - out["x"][k], out["P"][k]) / runs
    lo, hi = tt.average_chi2_band(runs, 6)
    # Each time's ANEES in the 95% band is ≈ 95% likely, so all 5 inside about 77%: require 4
    # of 5 and their mean in the band.
    opt = anees["optimal"]
    assert np.sum((opt >= lo) & (opt <= hi)) >= 4 and lo <= opt.mean() <= hi, (opt, lo, hi)
    assert anees["independent"].mean() > hi, anees["independent"]


def test_sequence_numbers_and_per_sensor_status():
    """A sensor's tracks carry sequence numbers; one arriving ahead of an earlier one is held and
    placed exactly; one that never comes is a counted gap and a visible fallback."""
    ev = fusion_stream(1.0)
    trackers = _trackers()
    tracks = [(int(s), trackers[s].update(int(t), z), int(a)) for s, t, z, a in zip(ev["sensor"], ev["t_sensor_ns"], ev["z"], ev["arrival_ns"])]
    assert [tr.seq for s, tr, _ in tracks if s == 0][:4] == [0, 1, 2, 3]
    # Swap two consecutive optical tracks: the later one is held, then both are placed.
    i, j = [k for k, (s, _, _) in enumerate(tracks) if s == 0][10:12]
    swapped = list(tracks)
    swapped[i], swapped[j] = (tracks[j][0], tracks[j][1], tracks[i][2]), (tracks[i][0], tracks[i][1], tracks[j][2])
    c, c2 = _center(), _center()
    for (s, tr, a), (s2, tr2, a2) in zip(tracks, swapped):
        assert c.on_track(s, tr, a) and c2.on_track(s2, tr2, a2)
    t = tracks[-1][2]
    assert np.array_equal(c.fuse(t).x, c2.fuse(t).x) and np.array_equal(c.fuse(t).P, c2.fuse(t).P)
    st = c2.sensor_status()
    assert [d["sensor"] for d in st] == NAMES and st[0]["reordered"] == 1 and all(d["exact"] and d["gaps"] == 0 for d in st)
    # Drop one EM track: counted, and the EM sensor is inexact (fused by CI) for a while.
    c3 = _center()
    drop = [k for k, (s, _, _) in enumerate(tracks) if s == 1][20]
    for k, (s, tr, a) in enumerate(tracks):
        if k == drop:
            continue
        assert c3.on_track(s, tr, a)
    em = c3.sensor_status()[1]
    assert em["gaps"] == 1 and em["fallbacks"] == 1, em
    assert c3.fuse(t).tracks_used == 3


def test_tracker_gate_refuses_a_jump_and_reinitialises():
    tr = tt.LocalTracker("em", tt.ConstantVelocity(100.0), np.eye(3) * 0.04, gate_probability=0.9999, reinit_after=3)
    assert tr.gate_threshold == pytest.approx(tt.chi2_quantile(0.9999, 3))
    rng = np.random.default_rng(3)
    for k in range(60):
        tr.update(k * 16_666_667, rng.normal(0, 0.2, 3))
    t = 60 * 16_666_667
    before = tr.predict_to(t)
    for k in range(2):
        with pytest.raises(tt.InvalidInputError, match="gated"):
            tr.update(t + k, [20.0, 0.0, 0.0])
    after = tr.predict_to(t)
    assert before is not None and after is not None and np.array_equal(before[0], after[0])
    track = tr.update(t + 2, [20.0, 0.0, 0.0])
    assert track.update is None and track.x[0] == 20.0
    r = tr.rejections()
    assert (r["gated"], r["reinitialised"]) == (2, 1) and sum(r.values()) == 3
    off = tt.LocalTracker("em", tt.ConstantVelocity(100.0), np.eye(3) * 0.04, gate_probability=None)
    off.update(0, [0.0, 0.0, 0.0])
    off.update(16_666_667, [0.0, 0.0, 0.0])
    assert off.update(33_333_333, [20.0, 0.0, 0.0]).update is not None and off.gate_threshold == float("inf")
    with pytest.raises(tt.ConfigError):
        tt.LocalTracker("em", tt.ConstantVelocity(100.0), np.eye(3), gate_probability=1.5)


def test_batch_nees_test_binding():
    rng = np.random.default_rng(11)
    x = np.zeros(3)
    series = []
    for _ in range(4000):
        x = 0.9 * x + np.sqrt(1 - 0.81) * rng.normal(size=3)
        series.append(float(x @ x))
    r = tt.batch_nees_test(series, 3)
    assert r is not None and set(r) == {"mean", "band", "p_value", "consistent", "batches", "batch_len", "corr_time", "short_blocks"}
    lo, hi = r["band"]
    assert lo < 3.0 < hi and r["consistent"] == (lo <= r["mean"] <= hi) and r["corr_time"] > 2.0
    # Doubled NEES (covariance halved): refused.
    assert not tt.batch_nees_test([2 * v for v in series], 3)["consistent"]
    assert tt.batch_nees_test([3.0] * 5, 3) is None
