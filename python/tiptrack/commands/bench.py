"""``tiptrack bench``: our filters against filterpy, Stone Soup and numpy, in one run."""

from __future__ import annotations

import argparse
import json
import platform


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("bench", help="benchmark the engine against its peers in the same run")
    p.add_argument("--json", action="store_true", help='print {"cases": [{"case", "impl", "median_us", "p99_us"}]}')
    p.add_argument("--case", action="append", help="only this case (repeatable)")
    p.add_argument("--impl", action="append", help="only this implementation (repeatable)")
    p.add_argument("--budget", type=float, default=1.0, help="seconds of timing per row (default 1)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from tiptrack.bench import format_table, run_bench

    rows = run_bench(args.case, args.impl, budget_s=args.budget)
    if args.json:
        print(json.dumps({"machine": platform.machine(), "python": platform.python_version(),
                          "cases": [r.__dict__ for r in rows]}, indent=1))
    else:
        print(format_table(rows))
    return 0
