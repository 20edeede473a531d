"""``tiptrack demo``: the main job on the embedded default scenario.

Until the operating-room simulator lands this is a small honest demonstration: one optical-like
sensor (60 Hz, σ = 0.25 mm) tracks a point moving with continuous white-noise acceleration;
M runs give the tip RMSE and the ANEES against its 95 % χ² band.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("demo", help="run the main job on the built-in simulated scenario and print the results")
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--seed", type=int, default=1)
    p.set_defaults(run=run)


def truth_path(model, dt_ns: int, n: int, rng: np.random.Generator) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Exact samples of the model's own process (x ← F x + w, w ~ N(0, Q))."""
    f, q = model.transition(dt_ns), model.process_noise(dt_ns)
    lq = np.linalg.cholesky(q)
    x = np.zeros((n, f.shape[0]))
    x[0, 3:6] = rng.normal(0, 20.0, 3)
    for k in range(1, n):
        x[k] = f @ x[k - 1] + lq @ rng.standard_normal(f.shape[0])
    return x


def run(args: argparse.Namespace) -> int:
    import tiptrack as tt

    t_start = time.perf_counter()
    dt_ns, n, sigma, q = 16_666_667, 600, 0.25, 2_000.0
    model = tt.ConstantVelocity(q)
    rng = np.random.default_rng(args.seed)
    sq_err, nees_pos = [], []
    for _ in range(args.runs):
        x = truth_path(model, dt_ns, n, rng)
        z = x[:, :3] + rng.normal(0, sigma, (n, 3))
        t_ns = np.arange(n, dtype=np.int64) * dt_ns
        trk = tt.LocalTracker("optical", model, np.eye(3) * sigma**2)
        out = trk.run(t_ns, z)
        err = out["x"][:, :3] - x[:, :3]
        settled = slice(30, None)  # after the initial transient
        sq_err.append(np.sum(err[settled] ** 2, axis=1))
        nees_pos.append([tt.nees(e, p[:3, :3]) for e, p in zip(err[settled], out["P"][settled])])
    sq = np.concatenate(sq_err)
    anees = np.mean(nees_pos, axis=0)  # ANEES per time step over runs
    lo, hi = tt.average_chi2_band(args.runs, 3)
    inside = np.mean((anees >= lo) & (anees <= hi))
    print("tiptrack demo: one 60 Hz position sensor, sigma 0.25 mm, CV target q = 2000 mm^2/s^3")
    print(f"  runs {args.runs} x {n} samples (10 s), seed {args.seed}")
    print(f"  tip RMSE        {np.sqrt(sq.mean()):.3f} mm   (raw measurement RMSE {sigma * np.sqrt(3):.3f} mm)")
    print(f"  tip p95 error   {np.sqrt(np.percentile(sq, 95)):.3f} mm")
    print(f"  position ANEES  {anees.mean():.3f}   95% band per step [{lo:.3f}, {hi:.3f}], inside at {100 * inside:.1f}% of steps")
    print(f"  time            {time.perf_counter() - t_start:.2f} s")
    return 0
