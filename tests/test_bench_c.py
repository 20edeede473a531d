"""The C yardstick of `tiptrack bench` (python/tiptrack/bench_c/kf6.c) is the same filter on the
same inputs as the native kf_cv3d loop: compiled here with the system compiler, run, and compared
number for number (no timing)."""

from __future__ import annotations

import numpy as np
import pytest

import tiptrack as tt
from tiptrack import bench
from tiptrack._tiptrack import bench_native

CC = bench.c_compiler()
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler (cc, gcc or $CC) on PATH")


@pytest.fixture(scope="module")
def c_kf() -> bench.CKalman:
    assert CC is not None
    return bench.CKalman(CC)


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


def test_c_filter_ends_where_the_native_loop_ends(c_kf: bench.CKalman) -> None:
    blocks = 50  # 3 200 cycles, the native loop's own measurement sequence
    native = np.asarray(bench_native("kf_cv3d_state", blocks))
    x_native, p_native = native[:6], native[6:].reshape(6, 6)
    x, p = c_kf.run(c_kf.measurements(bench.BLOCK * blocks))
    assert _relative(x, x_native) < 1e-9
    assert _relative(p, p_native) < 1e-9
    assert np.allclose(p, p.T, rtol=0, atol=0)


def test_c_filter_equals_the_python_facing_filter_step_by_step(c_kf: bench.CKalman) -> None:
    # The same sequence through tiptrack's KalmanFilter from Python, checked after every cycle
    # (C from the previous tiptrack state, so errors cannot cancel or build up).
    zs = c_kf.measurements(200)
    h = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf = tt.KalmanFilter(np.zeros(6), bench.P0, model=tt.ConstantVelocity(bench.Q), H=h, R=np.eye(3) * bench.R_VAR)
    for z in zs:
        x0, p0 = np.array(kf.x), np.array(kf.P)
        kf.predict(bench.DT_NS)
        kf.update(z)
        x, p = c_kf.run(z[None, :], x0, p0)
        assert _relative(x, np.array(kf.x)) < 1e-9
        assert _relative(p, np.array(kf.P)) < 1e-9


def test_bench_gives_a_c_row_and_ratios() -> None:
    rows = bench.run_bench(["kf_cv3d"], ["tiptrack-native", bench.C_IMPL], budget_s=0.01)
    by_impl = {r.impl: r for r in rows}
    c = by_impl[bench.C_IMPL]
    assert c.median_us > 0 and c.vs_c == 1.0
    native = by_impl["tiptrack-native"]
    # the ratio is the median over rounds, each over the C runs around it: near, not equal to, this
    assert native.c_us > 0 and 0.5 < native.vs_c / (native.median_us / native.c_us) < 2


def test_without_a_compiler_the_row_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bench, "c_compiler", lambda: None)
    rows = bench.run_bench(["kf_cv3d"], [bench.C_IMPL], budget_s=0.01)
    assert len(rows) == 1 and np.isnan(rows[0].median_us) and "no C compiler" in rows[0].note
