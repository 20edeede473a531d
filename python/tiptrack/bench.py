"""Benchmark harness: every case and implementation measured in the same run, same model.

Cases: ``kf_cv3d`` (6-state constant velocity, 3-D position measurement, dt = 1/60 s),
``ukf_cv3d`` (the same model through the UKF), ``imm2_cv3d`` (two CV models, q = 0.5 and 500).
A row's ``median_us`` is the median over repeats of the mean cycle time; ``p99_us`` comes from
timing single cycles (Python rows; includes ~0.05 µs of clock overhead) or blocks of 64 cycles
(``tiptrack-native`` rows). Later issues register more cases with :func:`case`.

Every row also carries ``vs_c``: its median over that of a hand-written fixed-size C Kalman filter
of the kf_cv3d model (``bench_c/kf6.c``, built with the system compiler at -O2, row ``c-O2``), run
around the row in the same process, the figure that survives the shared machine's load.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import statistics
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

DT_NS = 16_666_667
DT = DT_NS * 1e-9
Q = 0.5
R_VAR = 0.01


@dataclass
class Row:
    case: str
    impl: str
    median_us: float
    p99_us: float
    note: str = ""
    # median_us over the C loop's median µs per cycle (the C loop run around this row: see
    # run_bench), and that C median. NaN when there is no C compiler.
    vs_c: float = float("nan")
    c_us: float = float("nan")


# (case, impl) -> factory returning a zero-argument function that runs one cycle on the next
# measurement, or None when the implementation is not installed.
Factory = Callable[[np.ndarray], "Callable[[], None] | None"]
_CASES: dict[tuple[str, str], Factory] = {}
_NATIVE: dict[str, Callable[[int], list[float]]] = {}


def case(name: str, impl: str) -> Callable[[Factory], Factory]:
    def deco(f: Factory) -> Factory:
        _CASES[(name, impl)] = f
        return f

    return deco


def native_case(name: str) -> Callable[[Callable[[int], list[float]]], Callable[[int], list[float]]]:
    def deco(f: Callable[[int], list[float]]) -> Callable[[int], list[float]]:
        _NATIVE[name] = f
        return f

    return deco


def measurements(n: int) -> np.ndarray:
    rng = np.random.default_rng(7)
    t = np.arange(n) * DT
    path = np.stack([50 * np.sin(t), 30 * np.cos(0.7 * t), 10 * t], axis=1)
    return path + rng.normal(0, 0.1, size=path.shape)


def _cycler(zs: np.ndarray, step: Callable[[np.ndarray], None]) -> Callable[[], None]:
    it: Iterator[np.ndarray] = iter(())
    rows = list(zs)

    def run() -> None:
        nonlocal it
        try:
            z = next(it)
        except StopIteration:
            it = iter(rows)
            z = next(it)
        step(z)

    return run


def _cv_matrices() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    from tiptrack import ConstantVelocity

    m = ConstantVelocity(Q)
    h = np.zeros((3, 6))
    h[:, :3] = np.eye(3)
    return m.transition(DT_NS), m.process_noise(DT_NS), h, np.eye(3) * R_VAR


P0 = np.diag([1.0, 1, 1, 100, 100, 100])


# --- tiptrack through Python -------------------------------------------------------------------
@case("kf_cv3d", "tiptrack")
def _tt_kf(zs: np.ndarray) -> Callable[[], None]:
    import tiptrack as tt

    _, _, h, r = _cv_matrices()
    kf = tt.KalmanFilter(np.zeros(6), P0, model=tt.ConstantVelocity(Q), H=h, R=r)

    def step(z: np.ndarray) -> None:
        kf.predict(DT_NS)
        kf.update(z)

    return _cycler(zs, step)


@case("ukf_cv3d", "tiptrack")
def _tt_ukf(zs: np.ndarray) -> Callable[[], None]:
    import tiptrack as tt

    ukf = tt.UnscentedKalmanFilter(
        np.zeros(6), P0, model=tt.ConstantVelocity(Q), measurement=tt.PositionMeasurement(), R=np.eye(3) * R_VAR
    )

    def step(z: np.ndarray) -> None:
        ukf.predict(DT_NS)
        ukf.update(z)

    return _cycler(zs, step)


@case("imm2_cv3d", "tiptrack")
def _tt_imm(zs: np.ndarray) -> Callable[[], None]:
    import tiptrack as tt

    imm = tt.Imm(
        np.zeros(6),
        P0,
        models=[tt.ConstantVelocity(Q), tt.ConstantVelocity(500.0)],
        mu=[0.9, 0.1],
        R=np.eye(3) * R_VAR,
        sojourn_times=[2.0, 0.5],
    )

    def step(z: np.ndarray) -> None:
        imm.predict(DT_NS)
        imm.update(z)

    return _cycler(zs, step)


# --- tiptrack, native Rust loop ------------------------------------------------------------------
for _name in ("kf_cv3d", "ukf_cv3d", "imm2_cv3d"):

    def _native(blocks: int, _n: str = _name) -> list[float]:
        from tiptrack._tiptrack import bench_native

        return bench_native(_n, blocks)

    native_case(_name)(_native)


# --- filterpy --------------------------------------------------------------------------------
def _filterpy_kf(q: float = Q):  # type: ignore[no-untyped-def]
    from filterpy.kalman import KalmanFilter

    f, qm, h, r = _cv_matrices()
    if q != Q:
        from tiptrack import ConstantVelocity

        qm = ConstantVelocity(q).process_noise(DT_NS)
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x = np.zeros(6)
    kf.P = P0.copy()
    kf.F, kf.Q, kf.H, kf.R = f, qm, h, r
    return kf


@case("kf_cv3d", "filterpy")
def _fp_kf(zs: np.ndarray) -> Callable[[], None] | None:
    try:
        kf = _filterpy_kf()
    except ImportError:
        return None

    def step(z: np.ndarray) -> None:
        kf.predict()
        kf.update(z)

    return _cycler(zs, step)


@case("ukf_cv3d", "filterpy")
def _fp_ukf(zs: np.ndarray) -> Callable[[], None] | None:
    try:
        from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
    except ImportError:
        return None
    f, qm, _, r = _cv_matrices()
    pts = MerweScaledSigmaPoints(6, alpha=0.5, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(dim_x=6, dim_z=3, dt=DT, fx=lambda x, dt: f @ x, hx=lambda x: x[:3], points=pts)
    ukf.x, ukf.P, ukf.Q, ukf.R = np.zeros(6), P0.copy(), qm, r

    def step(z: np.ndarray) -> None:
        ukf.predict()
        ukf.update(z)

    return _cycler(zs, step)


@case("imm2_cv3d", "filterpy")
def _fp_imm(zs: np.ndarray) -> Callable[[], None] | None:
    try:
        from filterpy.kalman import IMMEstimator
    except ImportError:
        return None
    from tiptrack._tiptrack import Imm  # noqa: F401 - same model as the tiptrack row

    p = _transition_per_step()
    imm = IMMEstimator([_filterpy_kf(Q), _filterpy_kf(500.0)], np.array([0.9, 0.1]), p)

    def step(z: np.ndarray) -> None:
        imm.predict()
        imm.update(z)

    return _cycler(zs, step)


def _transition_per_step() -> np.ndarray:
    # expm(Λ dt) for sojourn times 2 s and 0.5 s (two-state closed form).
    a, b = 1 / 2.0, 1 / 0.5
    e = np.exp(-(a + b) * DT)
    return np.array([[b + a * e, a - a * e], [b - b * e, a + b * e]]) / (a + b)


# --- Stone Soup ------------------------------------------------------------------------------
def _stonesoup(ukf: bool):  # type: ignore[no-untyped-def]
    from datetime import datetime, timedelta

    from stonesoup.models.measurement.linear import LinearGaussian
    from stonesoup.models.transition.linear import CombinedLinearGaussianTransitionModel, ConstantVelocity
    from stonesoup.predictor.kalman import KalmanPredictor, UnscentedKalmanPredictor
    from stonesoup.types.detection import Detection
    from stonesoup.types.hypothesis import SingleHypothesis
    from stonesoup.types.state import GaussianState
    from stonesoup.updater.kalman import KalmanUpdater, UnscentedKalmanUpdater

    tm = CombinedLinearGaussianTransitionModel([ConstantVelocity(Q)] * 3)
    mm = LinearGaussian(ndim_state=6, mapping=(0, 2, 4), noise_covar=np.eye(3) * R_VAR)
    pred = (UnscentedKalmanPredictor if ukf else KalmanPredictor)(tm)
    upd = (UnscentedKalmanUpdater if ukf else KalmanUpdater)(mm)
    t0 = datetime(2026, 1, 1)
    # Stone Soup time is datetime (1 µs resolution): 1/60 s becomes 16 667 µs.
    step_dt = timedelta(microseconds=16_667)
    state = {"s": GaussianState(np.zeros((6, 1)), np.diag([1.0, 100, 1, 100, 1, 100]), timestamp=t0), "t": t0}

    def make_step() -> Callable[[np.ndarray], None]:
        def step(z: np.ndarray) -> None:
            t = state["t"] + step_dt
            det = Detection(z.reshape(3, 1), timestamp=t, measurement_model=mm)
            prediction = pred.predict(state["s"], timestamp=t)
            state["s"] = upd.update(SingleHypothesis(prediction, det))
            state["t"] = t

        return step

    return make_step()


@case("kf_cv3d", "stonesoup")
def _ss_kf(zs: np.ndarray) -> Callable[[], None] | None:
    try:
        step = _stonesoup(False)
    except ImportError:
        return None
    return _cycler(zs, step)


@case("ukf_cv3d", "stonesoup")
def _ss_ukf(zs: np.ndarray) -> Callable[[], None] | None:
    try:
        step = _stonesoup(True)
    except ImportError:
        return None
    return _cycler(zs, step)


# --- numpy, hand-written ---------------------------------------------------------------------
@case("kf_cv3d", "numpy")
def _np_kf(zs: np.ndarray) -> Callable[[], None]:
    f, qm, h, r = _cv_matrices()
    st = {"x": np.zeros(6), "P": P0.copy()}
    eye = np.eye(6)

    def step(z: np.ndarray) -> None:
        x = f @ st["x"]
        p = f @ st["P"] @ f.T + qm
        s = h @ p @ h.T + r
        k = p @ h.T @ np.linalg.inv(s)
        x = x + k @ (z - h @ x)
        a = eye - k @ h
        st["x"], st["P"] = x, a @ p @ a.T + k @ r @ k.T

    return _cycler(zs, step)


# --- fusion (issue 3): fuse3 and replay_events ------------------------------------------------
# fuse3: three asynchronous tracks (optical 60 Hz, EM 40 Hz, ultrasound 20 Hz, own delays) with
# their exact cross-covariances; one fusion per call. The numpy row is the same BLUE written by
# hand over the same joint covariance; Stone Soup has no cross-covariance fusion, so its row is
# its CovarianceIntersection of the three tracks (fixed equal ω: it does not optimise ω).
FUSION_Q = 200.0
FUSION_PERIOD_NS = 20_000_000


def fusion_stream(seconds: float = 2.0, seed: int = 3) -> dict[str, np.ndarray]:
    """The issue-3 event stream: arrays sensor, t_sensor_ns, z (k, 3), arrival_ns (arrival order)."""
    rng = np.random.default_rng(seed)
    rows = []
    for s, (period, offset, sigma) in enumerate(_FUSION_SENSORS):
        t = 1 + int(rng.uniform() * period) + np.arange(int(seconds * 1e9 / period)) * period
        ts = t * 1e-9
        z = np.stack([50 * np.sin(ts), 30 * np.cos(0.7 * ts), 10 * ts], axis=1) + rng.normal(0, sigma, (len(t), 3))
        arrival = np.maximum.accumulate(t + rng.uniform(5e6, 120e6, len(t)).astype(np.int64))
        rows.append((np.full(len(t), s), t + offset, z, arrival))
    sensor, t_sensor, z, arrival = (np.concatenate(c) for c in zip(*rows))
    order = np.lexsort((sensor, arrival))
    return {"sensor": sensor[order], "t_sensor_ns": t_sensor[order], "z": z[order], "arrival_ns": arrival[order]}


# (period, clock offset, σ) per sensor.
_FUSION_SENSORS = [(16_666_667, 3_000_000, 0.25), (25_000_000, -47_000_123, 0.6), (50_000_000, 1_234_567_891, 0.8)]


def fusion_setup():  # type: ignore[no-untyped-def]
    """Trackers and a fusion center fed with 2 s of the stream; returns (center, t_fuse)."""
    import tiptrack as tt

    names = ["optical", "em", "us"]
    trackers = [
        tt.LocalTracker(n, tt.ConstantVelocity(FUSION_Q), np.eye(3) * s**2, clock_offset_ns=off, init_velocity_var=2500.0)
        for n, (_, off, s) in zip(names, _FUSION_SENSORS)
    ]
    center = tt.FusionCenter(names, tt.ConstantVelocity(FUSION_Q), window_ns=150_000_000)
    ev = fusion_stream()
    center.run_events(trackers, ev["sensor"], ev["t_sensor_ns"], ev["z"], ev["arrival_ns"], fusion_period_ns=FUSION_PERIOD_NS)
    return center, int(ev["arrival_ns"][-1])


@case("fuse3", "tiptrack")
def _tt_fuse3(zs: np.ndarray) -> Callable[[], None]:
    center, t = fusion_setup()

    def run() -> None:
        center.fuse(t)

    return run


@case("fuse3", "tiptrack-ci")
def _tt_fuse3_ci(zs: np.ndarray) -> Callable[[], None]:
    center, t = fusion_setup()

    def run() -> None:
        center.fuse(t, "ci_trace")

    return run


def blue_numpy(xs: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """BLUE of stacked tracks xs (m, n) with joint covariance sigma (mn, mn): P = (e'Σ⁻¹e)⁻¹, x = P e'Σ⁻¹x."""
    m, n = xs.shape
    e = np.tile(np.eye(n), (m, 1))
    c = np.linalg.cholesky(sigma)
    w = np.linalg.solve(c.T, np.linalg.solve(c, e))  # Σ⁻¹e
    p = np.linalg.inv(e.T @ w)
    return p @ (w.T @ xs.reshape(-1)), p


@case("fuse3", "numpy")
def _np_fuse3(zs: np.ndarray) -> Callable[[], None]:
    center, t = fusion_setup()
    _, xs, sigma = center.joint(t)

    def run() -> None:
        blue_numpy(xs, sigma)

    return run


@case("fuse3", "stonesoup")
def _ss_fuse3(zs: np.ndarray) -> Callable[[], None] | None:
    try:
        from stonesoup.mixturereducer.gaussianmixture import CovarianceIntersection
        from stonesoup.types.state import GaussianState
    except ImportError:
        return None
    center, t = fusion_setup()
    _, xs, sigma = center.joint(t)
    n = xs.shape[1]
    states = [GaussianState(xs[i].reshape(n, 1), sigma[i * n : (i + 1) * n, i * n : (i + 1) * n]) for i in range(len(xs))]

    def run() -> None:
        CovarianceIntersection.merge_components(*states)

    return run


# replay_events: native only (one event per cycle through tracker + center, fusion every 20 ms);
# events/s = 1e6 / median_us.
for _name in ("fuse3", "replay_events"):

    def _native_fusion(blocks: int, _n: str = _name) -> list[float]:
        from tiptrack._tiptrack import bench_native

        # replay_events makes its whole stream up front: 2 000 blocks are 128 000 events (18 min).
        return bench_native(_n, min(blocks, 2_000) if _n == "replay_events" else blocks)

    native_case(_name)(_native_fusion)


# --- the C yardstick: a hand-written fixed-size KF (python/tiptrack/bench_c/kf6.c) -------------
# The model and inputs of the native kf_cv3d loop (crates/tiptrack-py/src/bench.rs): 6-state CV,
# q = 0.5, dt = 16 666 667 ns, H = [I 0], R = 0.01 I, P0 = diag(1, 1, 1, 100, 100, 100), the
# same measurement sequence and the same timing (4 warm-up blocks, then blocks of 64 cycles).
# Built with the system C compiler at -O2 into a temporary directory and loaded with ctypes. Every
# speed row is also given as a ratio to this loop, run again around that row (``vs_c``).
C_IMPL = "c-O2"
C_CASE = "kf_cv3d"
BLOCK = 64
C_BLOCKS = 20_000
C_SOURCE = Path(__file__).with_name("bench_c") / "kf6.c"


def c_compiler() -> str | None:
    """$CC, else cc, else gcc, as found on PATH."""
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


class CKalman:
    """kf6.c compiled (``cc -O2 -shared -fPIC``) into a temporary directory and loaded."""

    def __init__(self, compiler: str, source: Path = C_SOURCE) -> None:
        self._dir = tempfile.TemporaryDirectory(prefix="tiptrack-bench-c-")
        lib = Path(self._dir.name) / "libkf6.so"
        cmd = [compiler, "-O2", "-std=c99", "-D_POSIX_C_SOURCE=199309L", "-shared", "-fPIC", str(source), "-o", str(lib), "-lm"]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr}")
        self.command = " ".join([Path(compiler).name, "-O2"])
        self._lib = ctypes.CDLL(str(lib))
        dp = ctypes.POINTER(ctypes.c_double)
        self._lib.kf6_measurements.restype = None
        self._lib.kf6_measurements.argtypes = [dp, ctypes.c_long]
        lng, dbl = ctypes.c_long, ctypes.c_double
        # kf6_run(zs, n, dt_s, q, r9, x, p); kf6_bench(zs, n, block, dt_s, q, r9, x, p, ns_out)
        self._lib.kf6_run.argtypes = [dp, lng, dbl, dbl, dp, dp, dp]
        self._lib.kf6_bench.argtypes = [dp, lng, lng, dbl, dbl, dp, dp, dp, dp]
        self._lib.kf6_run.restype = self._lib.kf6_bench.restype = lng
        self.zs = self.measurements(BLOCK * C_BLOCKS)

    def measurements(self, n: int) -> np.ndarray:
        """The native kf_cv3d loop's first n measurements (bench.rs ``measurements``), (n, 3)."""
        out = np.empty((n, 3))
        self._lib.kf6_measurements(self._ptr(out), n)
        return out

    @staticmethod
    def _ptr(a: np.ndarray):  # type: ignore[no-untyped-def]
        return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))

    def run(self, zs: np.ndarray, x0: np.ndarray | None = None, p0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Final (x, P) after one predict + update per row of zs, from x0, P0 (default: the bench's)."""
        zs = np.ascontiguousarray(zs, dtype=float)
        x = np.array(np.zeros(6) if x0 is None else x0, dtype=float)
        p = np.ascontiguousarray(P0 if p0 is None else p0, dtype=float).copy()
        r = np.eye(3) * R_VAR
        bad = self._lib.kf6_run(self._ptr(zs), len(zs), DT, Q, self._ptr(r), self._ptr(x), self._ptr(p))
        if bad:
            raise RuntimeError(f"{bad} C updates rejected (S not positive definite)")
        return x, p

    def bench(self, blocks: int = C_BLOCKS) -> list[float]:
        """Per-cycle ns of each of ``blocks`` blocks of 64 cycles (after 4 warm-up blocks)."""
        blocks = min(blocks, C_BLOCKS)
        x, p, r = np.zeros(6), P0.copy(), np.eye(3) * R_VAR
        ns = np.empty(blocks)
        self._lib.kf6_bench(self._ptr(self.zs), BLOCK * blocks, BLOCK, DT, Q, self._ptr(r), self._ptr(x), self._ptr(p), self._ptr(ns))
        return list(ns)


def _c_loop() -> "CKalman | str":
    """The compiled C yardstick, or why there is none."""
    cc = c_compiler()
    if cc is None:
        return "no C compiler (cc, gcc or $CC) on PATH: no C row, no vs_c ratios"
    try:
        return CKalman(cc)
    except (OSError, RuntimeError) as e:
        return f"C yardstick failed to build: {e}"


# --- the harness -----------------------------------------------------------------------------
def _time_python(run: Callable[[], None], budget_s: float, repeats: int) -> tuple[float, float]:
    for _ in range(200):
        run()
    n, t = 1, 0.0
    while t < budget_s / repeats / 4:
        n *= 2
        t0 = time.perf_counter_ns()
        for _ in range(n):
            run()
        t = (time.perf_counter_ns() - t0) * 1e-9
    n = max(1, int(n * (budget_s / repeats) / max(t, 1e-9)))
    means = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            run()
        means.append((time.perf_counter_ns() - t0) / n / 1e3)
    singles = []
    clock = time.perf_counter_ns
    for _ in range(min(max(n, 500), 5000)):
        t0 = clock()
        run()
        singles.append((clock() - t0) / 1e3)
    return statistics.median(means), float(np.percentile(singles, 99))


# Native rows whose loop can be split into rounds (the set-up is cheap and the cycle does not
# depend on how far the loop has run): each round is timed between two runs of the C loop.
# replay_events: each round is its own pipeline over its own (shorter) stream, set up untimed.
_ROUNDS = {"kf_cv3d": 5, "ukf_cv3d": 5, "imm2_cv3d": 5, "fuse3": 5, "replay_events": 5}


def run_bench(cases: list[str] | None = None, impls: list[str] | None = None, budget_s: float = 1.0, repeats: int = 5) -> list[Row]:
    """Every selected row, each with its ratio to the C loop (``vs_c``): the C loop is run just
    before and just after the row (and between the rounds of a native row in ``_ROUNDS``), and the
    ratio is the row's median over the mean of the two C medians around it (median over rounds)."""
    zs = measurements(600)
    names = sorted({c for c, _ in _CASES} | set(_NATIVE) | set(_ROWS), key=_order)
    c_loop = _c_loop()
    rows: list[Row] = []

    def c_now(blocks: int = C_BLOCKS) -> float:
        return float(np.median(c_loop.bench(blocks))) / 1e3 if isinstance(c_loop, CKalman) else float("nan")

    def timed_against_c(measure: Callable[[], Row]) -> Row:
        before = c_now()
        row = measure()
        row.c_us = (before + c_now()) / 2
        row.vs_c = row.median_us / row.c_us
        return row

    for name in names:
        if cases and name not in cases:
            continue
        for (c, impl), factory in _CASES.items():
            if c != name or (impls and impl not in impls):
                continue
            run = factory(zs)
            if run is None:
                rows.append(Row(c, impl, float("nan"), float("nan"), "not installed"))
                continue
            rows.append(timed_against_c(lambda: Row(c, impl, *_time_python(run, budget_s, repeats))))
        if name in _NATIVE and (not impls or "tiptrack-native" in impls):
            blocks = 20_000 if "imm" not in name else 4_000
            note = "p99 over 64-cycle blocks"
            if name in _ROUNDS:
                n = _ROUNDS[name]
                c_around, got, ratios = [c_now(C_BLOCKS // n)], [], []
                for _ in range(n):
                    part = np.asarray(_NATIVE[name](blocks // n)) / 1e3
                    c_around.append(c_now(C_BLOCKS // n))
                    got.append(part)
                    ratios.append(float(np.median(part)) / ((c_around[-2] + c_around[-1]) / 2))
                blocks_us = np.concatenate(got)
                row = Row(name, "tiptrack-native", float(np.median(blocks_us)), float(np.percentile(blocks_us, 99)), note + f"; {n} rounds between C runs")
                row.c_us, row.vs_c = float(np.mean(c_around)), float(np.median(ratios))
            else:

                def whole(name: str = name, blocks: int = blocks) -> Row:
                    blocks_us = np.asarray(_NATIVE[name](blocks)) / 1e3
                    return Row(name, "tiptrack-native", float(np.median(blocks_us)), float(np.percentile(blocks_us, 99)), note)

                row = timed_against_c(whole)
            if name in _PER_EVENT:
                row.note += f"; {1e6 / row.median_us:,.0f} events/s"
            rows.append(row)
        if name == C_CASE and (not impls or C_IMPL in impls):
            if isinstance(c_loop, CKalman):
                blocks_us = np.asarray(c_loop.bench()) / 1e3
                med = float(np.median(blocks_us))
                note = f"hand-written fixed-size C ({c_loop.command}, bench_c/kf6.c); p99 over 64-cycle blocks"
                rows.append(Row(name, C_IMPL, med, float(np.percentile(blocks_us, 99)), note, vs_c=1.0, c_us=med))
            else:
                rows.append(Row(name, C_IMPL, float("nan"), float("nan"), c_loop))
        if name in _ROWS and (not impls or "tiptrack-native" in impls):
            rows.append(timed_against_c(_ROWS[name]))
    return rows


_ORDER = ["kf_cv3d", "ukf_cv3d", "imm2_cv3d"]
# Cases whose cycle is one sensor event: their native row also says events per second.
_PER_EVENT = {"replay_events"}


def _order(name: str) -> tuple[int, str]:
    return (_ORDER.index(name) if name in _ORDER else len(_ORDER), name)


def format_table(rows: list[Row]) -> str:
    """The rows; ``vs tiptrack`` is over the case's Python-facing tiptrack row, ``vs C`` over the
    C loop run around the row (the ratio the machine's load changes least)."""
    lines = [f"{'case':<14} {'impl':<16} {'median_us':>10} {'p99_us':>10}  {'vs tiptrack':>11}  {'vs C':>7}  note"]
    base = {r.case: r.median_us for r in rows if r.impl == "tiptrack"}
    for r in rows:
        ratio = r.median_us / base[r.case] if r.case in base and base[r.case] > 0 else float("nan")
        lines.append(f"{r.case:<14} {r.impl:<16} {r.median_us:>10.3f} {r.p99_us:>10.3f}  {ratio:>10.1f}x  {r.vs_c:>6.2f}x  {r.note}")
    c = [r.c_us for r in rows if r.c_us == r.c_us]
    if c:
        lines.append(f"(C loop medians around the rows: {min(c):.3f}-{max(c):.3f} µs per cycle)")
    return "\n".join(lines)


# --- service over loopback (issue 5): igtl_latency and igtl_throughput ------------------------
# Whole rows measured by the engine (crates/tiptrack-service/src/bench.rs; what each number means
# is in the row's note). igtl_latency: four streams at their real rates (optical 60 Hz, EM 40 Hz
# x2, US 25 Hz) through the default method (tiptrack: an em and an optical sensor; the _fused rows:
# method fused) in on-arrival output mode, timed by a client in the same
# process from just before the write of a sample to the read that returns its TipToReference (two
# loopback hops included; goal p99 <= 500 us); igtl_latency_online: the same with the EM and US
# clocks found online (the default configuration), the clock estimation in the path; igtl_relay:
# the floor under them, the same streams, threads and hops through a bare relay (the machine's
# share of the latency: compare the rows of one run, not runs of different loads).
# igtl_throughput: the four streams sent as fast as the service takes them; median_us = us per message (median of 5 bursts), p99_us = the slowest
# burst; the note gives messages/s and the counts on both ends (goal >= 50 000 msgs/s, none lost).
_ROWS: dict[str, Callable[[], Row]] = {}


def _service_row(name: str) -> Callable[[], Row]:
    def run() -> Row:
        from tiptrack._tiptrack import service_bench

        med, p99, note = service_bench(name)
        return Row(name, "tiptrack-native", med, p99, note)

    return run


for _name in ("igtl_latency", "igtl_latency_online", "igtl_latency_fused", "igtl_relay", "igtl_throughput", "igtl_throughput_fused"):
    _ROWS[_name] = _service_row(_name)


# replay_estimator (method tiptrack) / replay_estimator_fused: the one estimator over 120 s of
# or-hard (optical, EM with two shaft coils, tracked ultrasound), every input in arrival order with
# an output every 1/60 s, no transport; median_us = µs per input (goal: >= 250 000 inputs/s, 4 µs),
# p99_us = one input's own time (the tail a live service's latency carries).
def _estimator_row(name: str, method: str) -> Callable[[], Row]:
    def run() -> Row:
        from tiptrack._tiptrack import estimator_replay_bench

        med, p99, note = estimator_replay_bench(method)
        return Row(name, "tiptrack-native", med, p99, note)

    return run


_ROWS["replay_estimator"] = _estimator_row("replay_estimator", "tiptrack")
_ROWS["replay_estimator_fused"] = _estimator_row("replay_estimator_fused", "fused")
