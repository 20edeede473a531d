"""``tiptrack sweep``: a study: a grid of scenario keys × seeds × methods, one tidy table and a report.

    $ tiptrack sweep or-hard --vary distortion.static_rms_mm=0.5,1,2,4 --runs 50 --out study/
    $ tiptrack sweep or-hard --vary distortion.static_rms_mm=0.5:4:4 \\
          --vary sensors.em.clock.offset_ms=0,80,150 --runs 50 --workers 2 --out study/
    $ tiptrack sweep or-hard --vary duration_s=20 --vary distortion.static_rms_mm=1,2 --runs 200 \\
          --scheduler tcp://10.0.0.5:8786 --out study/        # a Dask cluster you already have

Every point (the scenario with the keys set) is checked by the engine's scenario parser before any
run starts: an unknown key, an impossible value, an empty grid or an unreachable scheduler is an
error, and nothing runs. Seeds SEED … SEED+N−1 run at every point (the same seeds everywhere, so
points differ only by the keys). Runs go to K local threads (default; the engine releases the GIL),
to a LocalCluster of K worker processes (``--scheduler local``) or to a Dask cluster
(``--scheduler tcp://HOST:PORT``, workers with tiptrack installed), in chunks of seeds. Finished
runs are cached in ``DIR/cache`` per (point hash, seed, method): the same command again, after an
interruption or with more seeds or methods, runs only what is missing. The numbers do not depend
on the number of workers or on the order in which they finish.

Writes ``DIR/results.parquet`` and ``DIR/results.csv`` (one row per point, seed and method; see
``tiptrack.study.table``) and ``DIR/index.html`` (each metric against each varied key, one line per
method, 95 % bands over seeds). ``--json`` prints the per-(point, method) summary:
``{"scenario", "seeds", "keys", "rows": [{"point", KEY..., "method", "seeds", "tip_rmse_mm",
"tip_rmse_mm_lo", "tip_rmse_mm_hi", ...(same for tip_rmse_occluded_mm, tip_p95_mm, tip_max_mm,
anees, nees_batch), "consistent_share"}]}``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("sweep", help="a study: scenario keys × seeds × methods, on threads or a Dask cluster")
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name (tiptrack simulate --list) or path of a scenario .toml")
    p.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2,...|KEY=LO:HI:N",
                   help="a scenario key (dotted TOML path, e.g. distortion.static_rms_mm) and its values; repeat for a grid")
    p.add_argument("--runs", type=int, default=20, help="seeds per point")
    p.add_argument("--seed", type=int, default=1, help="first seed (runs use SEED, SEED+1, ...)")
    p.add_argument("--methods", help="comma-separated methods (default: every method the scenario has the sensors for)")
    p.add_argument("--workers", type=int, default=2, help="local threads, or worker processes with --scheduler local")
    p.add_argument("--scheduler", metavar="local|tcp://HOST:PORT", help="run on Dask: a LocalCluster here, or a cluster's scheduler")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S", help="give up on an unreachable scheduler after S seconds")
    p.add_argument("--chunk", type=int, help="seeds per task (default: about four tasks per worker, at most 25)")
    p.add_argument("--clocks", choices=["online", "truth", "reference"], default="online",
                   help="sensor clocks: found live from the data (default), the scenario's true clocks, or none")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="results.parquet, results.csv, index.html and the cache")
    p.add_argument("--json", action="store_true", help="print the per-point summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def methods_arg(text: str | None) -> list[str] | None:
    if text is None:
        return None
    from tiptrack import _tiptrack as native

    names = [m.strip() for m in text.split(",") if m.strip()]
    known = native.method_names()
    bad = [m for m in names if m not in known]
    if bad or not names:
        raise ValueError(f"--methods: unknown {', '.join(bad) or '(none given)'}; known: {', '.join(known)} (the oracle row comes with tiptrack)")
    return names


def run(args: argparse.Namespace) -> int:
    from tiptrack.study import grid, report, table
    from tiptrack.study.cache import Cache
    from tiptrack.study.run import DaskRunner, Settings, ThreadRunner, progress_bar, sweep

    t0 = time.perf_counter()
    # Everything is checked before any run: grid, points, methods, counts, then the scheduler.
    if not args.vary:
        raise ValueError("sweep: nothing to vary (an empty grid): give at least one --vary KEY=V1,V2,...")
    if args.runs < 1:
        raise ValueError("--runs needs at least 1")
    if args.chunk is not None and args.chunk < 1:
        raise ValueError("--chunk needs at least 1")
    axes = [grid.parse_axis(v) for v in args.vary]
    settings = Settings(clocks=args.clocks)
    points = grid.points(args.scenario, axes, settings.tag())
    methods = methods_arg(args.methods)
    seeds = list(range(args.seed, args.seed + args.runs))
    runner = DaskRunner(args.scheduler, args.workers, args.connect_timeout) if args.scheduler else ThreadRunner(args.workers)
    try:
        cache = Cache(args.out / "cache")
        total = len(points) * len(seeds)
        show = None if args.quiet else progress_bar(total)
        runs = sweep(points, seeds, methods, cache, runner, settings, progress=show, chunk=args.chunk)
    finally:
        runner.close()
    t_runs = time.perf_counter() - t0
    rows = table.rows(points, seeds, methods, runs)
    parquet, csv = table.write(rows, args.out)
    keys = [a.key for a in axes]
    summary = table.summary(rows, keys)
    index = report.write_report(summary, axes, args.out, args.scenario, seeds, t_runs)
    elapsed = time.perf_counter() - t0
    where = f"{runner.workers} {'Dask worker thread(s)' if args.scheduler else 'thread(s)'}"
    if args.json:
        print(json.dumps({"scenario": args.scenario, "seeds": len(seeds), "keys": keys, "rows": summary}))
    else:
        print(f"{args.scenario}: {len(points)} point(s) × {len(seeds)} seeds, {len(rows)} rows; tip RMSE in mm, mean over seeds [95 % band]")
        for s in summary:
            at = ", ".join(f"{k}={s[k]}" for k in keys)
            lo, hi = s["tip_rmse_mm_lo"], s["tip_rmse_mm_hi"]
            band = f" [{lo:.3f}, {hi:.3f}]" if lo is not None else ""
            print(f"  {at:<40} {s['method']:<18} {s['tip_rmse_mm']:8.3f}{band}")
        print(f"  {elapsed:.1f} s on {where} (checks and runs {t_runs:.1f} s, table and report {elapsed - t_runs:.1f} s)")
    print(f"results: {parquet}, {csv}\nreport: {index}", file=sys.stderr if args.json else sys.stdout)
    return 0
