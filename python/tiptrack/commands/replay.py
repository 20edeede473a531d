"""``tiptrack replay``: run one method over a recording and write the fused tip track.

    $ tiptrack replay or-hard-3.jsonl --method fused --out fused.jsonl

Methods: ``em_raw``, ``optical_rigid``, ``fused``, ``fused_independent``, ``fused_ci``,
``centralized`` (crates/tiptrack-eval/src/methods.rs says what each one is). Output times are on
the reference clock at ``--rate-hz`` and each uses only the messages that had arrived by then.

The fused-track file is JSON Lines. Line 1 is a header: ``{"format": "tiptrack-fused",
"version": 1, "method", "scenario", "seed", "rate_hz", "q_mm2_s3", "clocks", "nis": [{"sensor",
"count", "mean"}], "rejected", "dropped_us"}``. Every other line is one output time:
``{"t_ns": int, "tip_mm": [x, y, z], "cov_mm2": [[..], [..], [..]]}`` (Reference frame, mm, mm²).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("replay", help="run a method over a recording and write the fused tip track")
    p.add_argument("recording", type=Path, metavar="REC.jsonl")
    p.add_argument("--method", default="fused", help="em_raw, optical_rigid, fused, fused_independent, fused_ci, centralized (default fused)")
    p.add_argument("--out", type=Path, required=True, metavar="FUSED.jsonl")
    p.add_argument("--rate-hz", type=float, default=50.0, help="output rate on the reference clock (default 50)")
    p.add_argument("--q", type=float, default=None, metavar="MM2_S3",
                   help="process noise of the CV model (default: the true q of a point scenario, else the instrument default)")
    p.add_argument("--clocks", choices=["truth", "reference"], default="truth",
                   help="sensor clocks: the scenario's true clocks (until online clock estimation lands) or none")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from tiptrack import _tiptrack as native

    r = native.replay(str(args.recording), args.method, str(args.out), rate_hz=args.rate_hz, q_mm2_s3=args.q, clocks=args.clocks)
    print(f"tiptrack replay: {args.method} over {args.recording}: {len(r['t_ns'])} outputs at {args.rate_hz:g} Hz, "
          f"{r['rejected']} inputs refused -> {args.out}")
    return 0
