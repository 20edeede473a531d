"""``tiptrack montecarlo``: N seeds of a scenario, every method, one comparison table.

    $ tiptrack montecarlo nominal --runs 100 --seed 1 --workers 2
    $ tiptrack montecarlo or-hard --runs 20 --json
    $ tiptrack montecarlo occlusion --runs 20 --report out/    # index.html with plots
    $ tiptrack montecarlo or-hard --runs 20 --method fused --method tiptrack   # only these

Runs seeds SEED … SEED+N−1 (simulation, then every method the scenario has the sensors for, or
the ``--method`` ones; ``tiptrack`` brings its yardstick ``oracle``) on K
worker threads, or on Dask with ``--scheduler local`` (a LocalCluster of K worker processes) or
``--scheduler tcp://HOST:8786`` (a cluster you have), one task per run, pooled by the engine; the
numbers do not depend on K or on where the runs were made. The sensor clocks are found live in every run
(``--clocks online``, the default), or taken from the scenario (``truth``), or ignored. Per method: tip RMSE, p95 and max over every run
and scored output time (after 1 s), and the position ANEES (the time average of the per-time
average over runs) with its 95 % band for N runs, [χ²(3N)_{0.025}, χ²(3N)_{0.975}]/N, and beside
it the batch-means test of the same per-time series ("batch": blocks of ≥ 5 correlation times, a
Student-t band for their mean), which respects the errors' correlation in time where the N-run
band is lenient; "consistent" is its verdict.
``--json`` prints exactly ``{"scenario", "runs", "methods": {NAME: {"tip_rmse_mm",
"tip_rmse_occluded_mm", "tip_p95_mm", "tip_max_mm", "anees", "anees_band", "nees_batch",
"nees_batch_band", "nees_consistent", "heading_rmse_deg", "heading_rmse_occluded_deg",
"orientation_anees", "orientation_anees_band"}}}`` (``tip_rmse_occluded_mm``: the RMSE over the
output times while the stylus is occluded, null if it never is; the ``nees_batch*`` three null
where the series is too short to test; ``heading_*``: the RMS angle between the output's tip axis,
z of ``TipToReference``, and the true tip's; ``orientation_*``: that axis' NEES across it, 2 dof,
null where the method states no axis covariance).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable

JSON_KEYS = ("tip_rmse_mm", "tip_rmse_occluded_mm", "tip_p95_mm", "tip_max_mm", "anees", "anees_band", "nees_batch", "nees_batch_band", "nees_consistent",
             "heading_rmse_deg", "heading_rmse_occluded_deg", "orientation_anees", "orientation_anees_band")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("montecarlo", help="run every method over N simulated runs and compare them")
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name (tiptrack simulate --list) or path of a scenario .toml")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--seed", type=int, default=1, help="first seed (runs use SEED, SEED+1, ...)")
    p.add_argument("--workers", type=int, default=2, help="worker threads, or worker processes with --scheduler local "
                   "(results do not depend on it)")
    p.add_argument("--scheduler", metavar="local|tcp://HOST:PORT",
                   help="run the seeds on Dask: a LocalCluster here, or a cluster's scheduler (one task per run)")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S", help="give up on an unreachable scheduler after S seconds")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--report", type=Path, metavar="DIR", help="write DIR/index.html with plots")
    p.add_argument("--clocks", choices=["online", "truth", "reference"], default="online",
                   help="sensor clocks: found live from the data (default), the scenario's true clocks, or none")
    p.add_argument("--method", action="append", metavar="NAME", dest="methods",
                   help="only this method (repeatable; default: every method the scenario has the sensors for)")
    p.add_argument("--matched", action="store_true",
                   help="a point-target scenario (async-linear) with its own exact q and sensor noise instead of the datasheet's: "
                        "the yardstick for the filters' consistency")
    p.set_defaults(run=run)


def progress_bar(total: int, stream: Any = None) -> Callable[[int, int], None]:
    """A one-line progress bar on `stream` (default stderr): ``[#####.....]  37/100 runs  3.2 s``."""
    t0 = time.perf_counter()
    stream = sys.stderr if stream is None else stream

    def show(done: int, n: int) -> None:
        filled = round(30 * done / n)
        stream.write(f"\r[{'#' * filled}{'.' * (30 - filled)}] {done:>{len(str(n))}}/{n} runs  {time.perf_counter() - t0:.1f} s")
        if done == n:
            stream.write("\n")
        stream.flush()

    return show


def run_montecarlo(scenario: str, runs: int, seed: int, workers: int, details: bool, quiet: bool = False,
                   clocks: str = "online", methods: list[str] | None = None, matched: bool = False) -> dict[str, Any]:
    from tiptrack import _tiptrack as native

    return native.montecarlo(scenario, runs, seed, workers=workers, progress=None if quiet else progress_bar(runs),
                             details=details, clocks=clocks, methods=methods, matched=matched)


def _run_one(spec: str, runs: int, seed: int, index: int, clocks: str, methods: list[str] | None = None,
             matched: bool = False) -> dict[str, Any]:
    """One run on a Dask worker (module level: the workers import it)."""
    from tiptrack import _tiptrack as native

    return native.montecarlo_run(spec, runs, seed, index, clocks=clocks, methods=methods, matched=matched)


def run_distributed(scenario: str, runs: int, seed: int, scheduler: str, workers: int, quiet: bool = False,
                    clocks: str = "online", connect_timeout_s: float = 10.0, methods: list[str] | None = None,
                    matched: bool = False) -> dict[str, Any]:
    """`run_montecarlo` on Dask (``--scheduler``): one task per run, pooled here by the engine —
    the same numbers as on threads. A worker lost mid-way costs time only: Dask reruns its tasks."""
    from distributed import as_completed

    from tiptrack import _tiptrack as native
    from tiptrack.study.run import DaskRunner

    # A remote worker may not have the file: it gets the scenario's text.
    path = Path(scenario)
    spec = path.read_text() if path.is_file() else scenario
    runner = DaskRunner(scheduler, workers, connect_timeout_s)
    try:
        picked = ",".join(methods) if methods else "all"
        futures = [runner.client.submit(_run_one, spec, runs, seed, k, clocks, methods, matched,
                                        key=f"tiptrack-mc-{abs(hash(spec))}-{seed}-{runs}-{k}-{clocks}-{picked}-{matched}",
                                        pure=False) for k in range(runs)]
        show = None if quiet else progress_bar(runs)
        parts = []
        for f in as_completed(futures):
            parts.append(f.result())
            if show is not None:
                show(len(parts), runs)
    finally:
        runner.close()
    return native.montecarlo_combine(spec, runs, seed, parts, clocks=clocks, methods=methods, matched=matched)


def as_json(r: dict[str, Any]) -> dict[str, Any]:
    """Exactly the documented JSON: scenario, runs, and per method the numbers of JSON_KEYS."""
    return {"scenario": r["scenario"], "runs": r["runs"], "methods": {m: {k: v[k] for k in JSON_KEYS} for m, v in r["methods"].items()}}


def format_table(r: dict[str, Any]) -> str:
    """The comparison table: one row per method, with the PCRLB row where the case is linear."""
    lo, hi = next(iter(r["methods"].values()))["anees_band"]
    lines = [
        f"{r['scenario']}: {r['runs']} runs from seed {r['seed']}, clocks {r['clocks']}; tip error in mm; "
        f"position ANEES 95% band [{lo:.2f}, {hi:.2f}]",
        f"  {'method':<18} {'RMSE':>7} {'occl.':>7} {'p95':>7} {'max':>8} {'ANEES':>9}  in band   {'batch':>6} {'batch band':>15}  consistent",
    ]
    for name, m in r["methods"].items():
        inside = "yes" if lo <= m["anees"] <= hi else ("over" if m["anees"] > hi else "under")
        if m.get("nees_batch") is None:
            batch = f"{'-':>6} {'':>15}  too short"
        else:
            a, b = m["nees_batch_band"]
            batch = f"{m['nees_batch']:6.2f} {f'[{a:.2f}, {b:.2f}]':>15}  {'yes' if m['nees_consistent'] else 'no'}"
        occ = m.get("tip_rmse_occluded_mm")
        occ_s = f"{occ:7.3f}" if occ is not None else f"{'-':>7}"
        lines.append(f"  {name:<18} {m['tip_rmse_mm']:7.3f} {occ_s} {m['tip_p95_mm']:7.3f} {m['tip_max_mm']:8.3f} {m['anees']:9.2f}  {inside:<7}   {batch}")
    heads = [(n, m) for n, m in r["methods"].items() if m.get("heading_rmse_deg") is not None]
    if heads:
        def occl(m: dict[str, Any]) -> str:
            return f" ({m['heading_rmse_occluded_deg']:.2f})" if m.get("heading_rmse_occluded_deg") is not None else ""
        lines.append("  tip axis, RMS error in deg (occluded): " + ", ".join(f"{n} {m['heading_rmse_deg']:.2f}{occl(m)}" for n, m in heads))
        for n, m in heads:
            if m.get("orientation_anees") is not None:
                a, b = m["orientation_anees_band"]
                lines.append(f"  tip axis NEES of {n}: {m['orientation_anees']:.2f} in [{a:.2f}, {b:.2f}] (2 dof: the plane across the axis)")
    if r.get("pcrlb_rmse_mm") is not None:
        lines.append(f"  {'PCRLB':<18} {r['pcrlb_rmse_mm']:7.3f}   (sqrt of the mean trace of the position bound)")
    for c in r.get("clocks_found", []):
        clo, chi = c["band"]
        lines.append(f"  clock of {c['sensor']}: offset error RMS {c['offset_rmse_ms']:.2f} ms (σ stated {c['offset_sd_ms']:.2f}), "
                     f"drift {c['drift_rmse_ppm']:.0f} ppm (σ {c['drift_sd_ppm']:.0f}); NEES {c['offset_nees']:.2f} / "
                     f"{c['drift_nees']:.2f} in [{clo:.2f}, {chi:.2f}]; converged in {c['converged_runs']}/{c['runs']} runs "
                     f"({c.get('converged_quickly_runs', 0)} within 10 s of motion)")
    absent = [m for m in ("em_raw", "optical_rigid") if m not in r["methods"]]
    if absent:
        lines.append(f"  ({', '.join(absent)}: not applicable, the scenario has no such sensor)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    if args.scheduler is not None:
        if args.report is not None:
            raise SystemExit("tiptrack montecarlo: --report needs the first run's tracks, which --scheduler does not bring back; "
                             "run the report without --scheduler")
        r = run_distributed(args.scenario, args.runs, args.seed, args.scheduler, args.workers, clocks=args.clocks,
                            connect_timeout_s=args.connect_timeout, methods=args.methods, matched=args.matched)
    else:
        r = run_montecarlo(args.scenario, args.runs, args.seed, args.workers, details=args.report is not None, clocks=args.clocks,
                           methods=args.methods, matched=args.matched)
    elapsed = time.perf_counter() - t0
    if args.json:
        print(json.dumps(as_json(r)))
    else:
        print(format_table(r))
        on = f" on Dask ({args.scheduler})" if args.scheduler is not None else ""
        print(f"  {elapsed:.1f} s on {args.workers} worker(s){on}")
    if args.report is not None:
        from tiptrack.report import write_report

        index = write_report(r, args.report)
        print(f"report: {index}", file=sys.stderr if args.json else sys.stdout)
    return 0
