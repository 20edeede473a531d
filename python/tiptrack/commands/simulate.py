"""``tiptrack simulate``: one run of a simulated operating room, written as a JSONL recording.

    $ tiptrack simulate or-hard --seed 3 --out or-hard-3.jsonl
    $ tiptrack simulate my-room.toml --seed 1 --out room.jsonl   # a scenario file (SCHEMA.md)
    $ tiptrack simulate --list                                   # the built-in scenarios
    $ tiptrack simulate or-hard --igtl-serve 127.0.0.1:18944 --realtime --truth   # a PlusServer stand-in

The recording holds every sensor message as it would arrive plus the ground truth; its format is
crates/tiptrack-sim/SCHEMA.md (read it from Python with ``tiptrack.formats.recording.read``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("simulate", help="simulate a built-in or TOML scenario and write the recording (JSONL)")
    p.add_argument("scenario", nargs="?", metavar="SCENARIO", help="built-in name (see --list) or path of a scenario .toml")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", type=Path, metavar="FILE.jsonl")
    p.add_argument("--config-out", type=Path, metavar="CFG.toml",
                   help="also write the configuration a user would have for this session (its devices, the "
                        "calibrations as measured, datasheet noise figures, clocks found online): "
                        "`tiptrack replay --config` and `tiptrack serve --replay --config` read it")
    p.add_argument("--list", action="store_true", help="list the built-in scenarios and exit")
    p.add_argument("--igtl-serve", metavar="HOST:PORT",
                   help="instead of writing a file, serve the sensors over OpenIGTLink as PlusServer would "
                        "(device names, timestamps, TransformStatus metadata); `tiptrack serve --scenario "
                        "SCENARIO --connect HOST:PORT` then fuses them")
    p.add_argument("--realtime", action="store_true", help="with --igtl-serve: send each message at its arrival "
                   "time (default: as fast as possible)")
    p.add_argument("--truth", action="store_true", help="with --igtl-serve: also send TrueTipToReference")
    p.add_argument("--duration", type=float, metavar="S", help="with --igtl-serve: stop after S seconds")
    p.set_defaults(run=run)


def list_scenarios() -> str:
    from tiptrack import _tiptrack as native

    rows = [native.scenario_info(n) for n in native.scenario_names()]
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{name:<{width}}  {desc}" for name, desc, _ in rows)


def run(args: argparse.Namespace) -> int:
    from tiptrack import _tiptrack as native

    if args.list:
        print(list_scenarios())
        return 0
    if args.igtl_serve:
        if args.scenario is None:
            print("tiptrack simulate: give SCENARIO with --igtl-serve", file=sys.stderr)
            return 2
        from tiptrack.commands.serve import simulate_serve

        print(f"tiptrack simulate: serving {args.scenario} (seed {args.seed}) on {args.igtl_serve}; Ctrl-C stops",
              file=sys.stderr)
        s = simulate_serve(args.scenario, args.igtl_serve, args.seed, args.realtime, args.truth, args.duration)
        print(f"tiptrack simulate: served {s.get('listen')}, interrupted={s.get('interrupted')}: "
              + ", ".join(f"{k}={v}" for k, v in s.items() if k not in ("listen", "interrupted")))
        return 0
    if args.scenario is None or args.out is None:
        print("tiptrack simulate: give SCENARIO and --out FILE (or --list)", file=sys.stderr)
        return 2
    r = native.simulate(args.scenario, args.seed, str(args.out))
    n = sum(len(d["t_arrival_ns"]) for d in r["samples"].values())
    print(f"tiptrack simulate: {r['scenario']} seed {args.seed}: {n} messages from {len(r['samples'])} devices, "
          f"{len(r['truth_t_ns'])} truth samples -> {args.out}")
    if args.config_out is not None:
        import json

        from tiptrack.formats.toml_out import dumps

        tree = json.loads(native.config_for_recording(str(args.out)))
        head = (f"tiptrack configuration for {args.out} ({r['scenario']}, seed {args.seed}): what a user of this set-up\n"
                "would have. Calibrations as measured, noise figures from the datasheets, clocks found online.")
        args.config_out.write_text(dumps(tree, head))
        print(f"tiptrack simulate: configuration ({len(tree['sensors'])} sensors) -> {args.config_out}")
    return 0
