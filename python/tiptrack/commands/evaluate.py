"""``tiptrack evaluate``: a fused tip track against the ground truth of its recording.

    $ tiptrack evaluate fused.jsonl --truth or-hard-3.jsonl
    $ tiptrack evaluate fused.jsonl --truth or-hard-3.jsonl --json

Reports the tip error (RMSE, p95, max; ``--json`` adds it over time), the position NEES against
its single-run 95 % χ²(3) band, and beside it the batch-means test of the NEES series (blocks of
≥ 5 correlation times, a Student-t band for their mean: the verdict that respects the errors'
correlation in time), each local tracker's NIS against the band of its mean, and the
limit: the centralized filter on the same recording with the same model and, where the case is
linear-Gaussian (``async-linear``), the PCRLB. Output times before 1 s (start-up) are not scored.
For a track made with clocks found live, each clock against the scenario's true one (error at
the end of the run, in ms and in units of the σ the estimator stated).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("evaluate", help="tip error, NEES/NIS and the limit of a fused track against the recording's truth")
    p.add_argument("fused", type=Path, metavar="FUSED.jsonl")
    p.add_argument("--truth", type=Path, required=True, metavar="REC.jsonl")
    p.add_argument("--json", action="store_true", help="print everything as JSON (error over time included)")
    p.set_defaults(run=run, parser=p)


def as_json(r: dict[str, Any]) -> dict[str, Any]:
    """The evaluation with arrays as lists."""
    out = dict(r)
    out["over_time"] = {k: v.tolist() for k, v in r["over_time"].items()}
    return out


def format_batch(r: dict[str, Any]) -> str:
    """The batch-means consistency line of a summary dict (tiptrack-core ``batch_nees_test``)."""
    if r.get("nees_batch") is None:
        return "NEES batch-means test: too few scored times"
    a, b = r["nees_batch_band"]
    verdict = "consistent" if r["nees_consistent"] else "NOT consistent"
    return (f"NEES batch means {r['nees_batch']:.3f} in 95% band [{a:.3f}, {b:.3f}] (p = {r['nees_batch_p']:.3g}, "
            f"correlation time {r['nees_corr_time']:.1f} samples): {verdict}")


def format_text(r: dict[str, Any]) -> str:
    lo, hi = r["anees_band"]
    lines = [
        f"tiptrack evaluate: {r['method']} on {r['scenario']} seed {r['seed']} ({r['n']} output times scored)",
        f"  tip RMSE {r['tip_rmse_mm']:.3f} mm   p95 {r['tip_p95_mm']:.3f} mm   max {r['tip_max_mm']:.3f} mm",
        f"  position NEES mean {r['anees']:.3f}   inside the single-run 95% band [{lo:.3f}, {hi:.3f}] at {100 * r['nees_inside']:.1f}% of times",
        f"  {format_batch(r)}",
    ]
    for n in r["nis"]:
        a, b = n["band"]
        lines.append(f"  NIS {n['sensor']:<12} mean {n['mean']:.3f} over {n['count']} updates   95% band of the mean [{a:.3f}, {b:.3f}]")
    c = r["limit"]["centralized"]
    if c is not None:
        lines.append(f"  limit: centralized filter RMSE {c['tip_rmse_mm']:.3f} mm, NEES mean {c['anees']:.3f}")
    if r["limit"]["pcrlb_rmse_mm"] is not None:
        lines.append(f"  limit: PCRLB (linear-Gaussian) RMSE {r['limit']['pcrlb_rmse_mm']:.3f} mm")
    for c in r.get("clock_errors", []):
        state = "converged" if c["converged"] else "not converged"
        lines.append(f"  clock of {c['sensor']} found live: error {c['offset_err_ms']:+.2f} ms against σ {c['offset_sd_ms']:.2f} ms "
                     f"({abs(c['offset_err_ms']) / c['offset_sd_ms']:.1f} σ), drift error {c['drift_err_ppm']:+.0f} ppm "
                     f"against σ {c['drift_sd_ppm']:.0f}; {state}")
    if r["rejected"]:
        lines.append(f"  {r['rejected']} inputs were refused (counted by the engine)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from tiptrack import _tiptrack as native

    if args.fused.name.lower().endswith((".npz", ".mha", ".mhd", ".nrrd")):
        args.parser.error(f"{args.fused}: evaluate reads the fused-track .jsonl (`tiptrack replay ... --out FUSED.jsonl`)")
    r = native.evaluate(str(args.fused), str(args.truth))
    print(json.dumps(as_json(r)) if args.json else format_text(r))
    return 0
