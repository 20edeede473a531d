"""``tiptrack demo``: the hard simulated operating room, every method, the comparison and a report.

Simulates ``or-hard`` (static + moving-metal EM distortion, a 10 s optical occlusion with a 60°
tip deflection inside it, the EM clock 80 ms ahead, tracked ultrasound) for ``--runs`` seeds, finds
every sensor's clock live in each run (no calibration step, nothing from the scenario), runs
every method (em_raw, optical_rigid, fused, fused_independent, fused_ci, centralized), prints the
comparison table and writes the report (index.html with plots) to ``--report`` (default
./tiptrack-demo/). What it shows honestly: fusion bridges the occlusion, but none of these methods
corrects EM distortion or models the deflection yet, so none is consistent on this room; that is
the work of the distortion and deflection issues (methods ``patent`` and ``tiptrack``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("demo", help="simulate the hard operating room, run every method, print the comparison and write the report")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--report", type=Path, default=Path("tiptrack-demo"), metavar="DIR", help="report directory (default ./tiptrack-demo)")
    p.add_argument("--live", action="store_true", help="instead: the room live, the simulator playing PlusServer, the "
                   "service fusing, the tip on the simulated patient's CT in a browser (docs/display.md)")
    p.add_argument("--web", metavar="HOST:PORT", default="127.0.0.1:8080", help="with --live: where the page is served "
                   "(default 127.0.0.1:8080)")
    p.add_argument("--duration", type=float, metavar="S", help="with --live: stop after S seconds (default: the "
                   "scenario's length, 60 s)")
    p.add_argument("--scenario", default="or-hard", help="with --live: the simulated room (default or-hard)")
    p.set_defaults(run=run)


def run_live(args: argparse.Namespace) -> int:
    """The whole live chain in one process, on loopback, with nothing of the user's."""
    from tiptrack.commands.serve import _print_summary, scenario_config, serve
    from tiptrack.display.phantom import resolved_scenario
    from tiptrack.display.session import LiveDisplay, SceneOptions, build_scene

    cfg = scenario_config(args.scenario, args.seed)
    duration = args.duration if args.duration is not None else float(resolved_scenario(args.scenario)["duration_s"])
    print(f"tiptrack demo --live: {args.scenario} played as PlusServer, fused by the service (Slicer may connect to "
          f"{cfg.get('listen', '127.0.0.1:18945')}), shown on a CT-like phantom of the simulated patient for {duration:.0f} s")
    o = SceneOptions(scenario=args.scenario, seed=args.seed, title=f"tiptrack demo --live: {args.scenario}")
    d = LiveDisplay(args.web, cfg.get("listen", "127.0.0.1:18945"), build_scene(o), tmp=o.tmp).start()
    try:
        s = serve(cfg, duration_s=duration, scenario=args.scenario, seed=args.seed)
    finally:
        d.close()
    _print_summary(s)
    return 0


def run(args: argparse.Namespace) -> int:
    from tiptrack.commands.montecarlo import format_table, run_montecarlo
    from tiptrack.report import write_report

    if args.live:
        return run_live(args)
    t0 = time.perf_counter()
    print("tiptrack demo: or-hard = static + moving-metal EM distortion, 10 s optical occlusion with a 60 deg deflection,")
    print("  EM clock 80 ms ahead (20 ppm drift), tracked ultrasound; every clock found live from the data, no calibration")
    r = run_montecarlo("or-hard", args.runs, args.seed, args.workers, details=True)
    print(format_table(r))
    m = r["methods"]
    if {"tiptrack", "em_raw"} <= m.keys():
        t, e = m["tiptrack"], m["em_raw"]
        print(f"  tiptrack (what `serve` runs by default) learns the EM field against the optical (shaft and tip coil maps,"
              f" the bend as state): {t['tip_rmse_mm']:.2f} mm, {e['tip_rmse_mm'] / t['tip_rmse_mm']:.1f}x below em_raw"
              f" ({e['tip_rmse_occluded_mm'] / t['tip_rmse_occluded_mm']:.1f}x while occluded).")
    if "oracle" in m:
        print(f"  oracle (tiptrack given the true field, a yardstick): {m['oracle']['tip_rmse_mm']:.2f} mm; the gap is the field"
              " the maps have not learned (the blackout's bend goes where no coil was seen).")
    index = write_report(r, args.report)
    print(f"  report: {index} (open it in a browser)")
    print(f"  time {time.perf_counter() - t0:.1f} s")
    print("  next: `tiptrack demo --live` shows the tip live on the simulated patient's CT in a browser (docs/display.md)")
    return 0
