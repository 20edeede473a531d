"""``tiptrack simulate``: one run of a simulated operating room, written as a JSONL recording.

    $ tiptrack simulate or-hard --seed 3 --out or-hard-3.jsonl
    $ tiptrack simulate my-room.toml --seed 1 --out room.jsonl   # a scenario file (SCHEMA.md)
    $ tiptrack simulate --list                                   # the built-in scenarios
    $ tiptrack simulate or-hard --seed 3 --duration 5 --out first-5s.jsonl    # the first 5 s only
    $ tiptrack simulate or-hard --igtl-serve 127.0.0.1:18944 --realtime --truth   # a PlusServer stand-in
    $ tiptrack simulate rec.jsonl --igtl-serve 127.0.0.1:18944 --realtime   # a recording played as PlusServer

The recording holds every sensor message as it would arrive plus the ground truth; its format is
crates/tiptrack-sim/SCHEMA.md (read it from Python with ``tiptrack.formats.recording.read``).

``--duration S`` with ``--out``: the engine always simulates the scenario's whole ``duration_s``;
the file then keeps what had arrived by S (samples with ``t_arrival_ns`` <= S, truth with ``t_ns``
<= S) and its header says ``duration_s = S``: the first S seconds of the same session, seed for
seed. Options that only mean something with another one (``--realtime``, ``--truth`` without
``--igtl-serve``; ``--config-out`` without ``--out``) are refused, naming it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("simulate", help="simulate a built-in or TOML scenario and write the recording (JSONL)")
    p.add_argument("scenario", nargs="?", metavar="SCENARIO", help="built-in name (see --list), path of a scenario .toml, or (with --igtl-serve) a recording .jsonl "
                   "to play as it is (a converted PLUS file, device names and all)")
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
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds: with --out, the file holds the "
                   "first S s of the session; with --igtl-serve, serving stops then")
    p.set_defaults(run=run, parser=p)


def check_options(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse (exit 2, naming the option needed) every combination in which an option would do nothing."""
    if args.list:
        given = [o for o, v in (("SCENARIO", args.scenario), ("--out", args.out), ("--config-out", args.config_out),
                                ("--igtl-serve", args.igtl_serve)) if v is not None]
        if given:
            p.error(f"--list prints the scenarios and exits: it takes no {', '.join(given)}")
        return
    if args.duration is not None and not args.duration > 0:
        p.error(f"--duration must be > 0 s, got {args.duration:g}")
    if args.igtl_serve:
        if args.out is not None or args.config_out is not None:
            p.error("--igtl-serve serves instead of writing a file: drop --out / --config-out")
    elif args.scenario is not None and str(args.scenario).endswith(".jsonl"):
        p.error(f"{args.scenario} is a recording: it can only be served as it is (--igtl-serve HOST:PORT), not simulated")
    else:
        if args.realtime:
            p.error("--realtime needs --igtl-serve HOST:PORT (it paces what is served; a file has no pace)")
        if args.truth:
            p.error("--truth needs --igtl-serve HOST:PORT (it adds TrueTipToReference to what is served; a file "
                    "always holds the truth)")
        if args.config_out is not None and args.out is None:
            p.error("--config-out needs --out FILE.jsonl (the configuration is for that recording)")
    if args.scenario is None:
        p.error("give SCENARIO (a built-in name, see --list, or a scenario .toml)")
    if not args.igtl_serve and args.out is None:
        p.error("give --out FILE.jsonl (or --igtl-serve HOST:PORT, or --list)")


def first_seconds(path: Path, duration_s: float) -> tuple[int, int]:
    """Keep the first ``duration_s`` of the recording at ``path`` (rewritten in place): what had
    arrived by then and the truth up to then; returns (messages, truth samples) kept.

    The engine's simulate has no duration of its own (only the scenario's ``duration_s``), so the
    whole run is simulated and cut here; the cut file is the same session's beginning, seed for
    seed, where a shorter scenario would draw other random events."""
    from tiptrack.formats import recording

    rec = recording.read(path)
    end_ns = round(duration_s * 1e9)
    rec.samples = [s for s in rec.samples if s.t_arrival_ns <= end_ns]
    rec.truth = [t for t in rec.truth if t["t_ns"] <= end_ns]
    rec.header.scenario = {**rec.header.scenario, "duration_s": duration_s}
    recording.write(rec, path)
    return len(rec.samples), len(rec.truth)


def scenario_duration_s(scenario: str) -> float:
    """The scenario's ``duration_s``, defaults resolved (from the engine's TOML of it)."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10: the same parser as the tomli package
        import tomli as tomllib  # type: ignore[no-redef]

    from tiptrack import _tiptrack as native

    return float(tomllib.loads(native.scenario_info(scenario)[2])["duration_s"])


def list_scenarios() -> str:
    from tiptrack import _tiptrack as native

    rows = [native.scenario_info(n) for n in native.scenario_names()]
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{name:<{width}}  {desc}" for name, desc, _ in rows)


def run(args: argparse.Namespace) -> int:
    from tiptrack import _tiptrack as native

    check_options(args.parser, args)
    if args.list:
        print(list_scenarios())
        return 0
    if args.igtl_serve:
        from tiptrack.commands.serve import simulate_serve

        print(f"tiptrack simulate: serving {args.scenario} (seed {args.seed}) on {args.igtl_serve}; Ctrl-C stops",
              file=sys.stderr)
        s = simulate_serve(args.scenario, args.igtl_serve, args.seed, args.realtime, args.truth, args.duration)
        print(f"tiptrack simulate: served {s.get('listen')}, interrupted={s.get('interrupted')}: "
              + ", ".join(f"{k}={v}" for k, v in s.items() if k not in ("listen", "interrupted")))
        return 0
    if args.duration is not None and args.duration > (full_s := scenario_duration_s(args.scenario)):
        # Refused before anything is written.
        raise ValueError(f"--duration {args.duration:g} s is longer than {args.scenario} ({full_s:g} s): set duration_s "
                         "in a scenario .toml (crates/tiptrack-sim/SCHEMA.md) to simulate longer")
    r = native.simulate(args.scenario, args.seed, str(args.out))
    n = sum(len(d["t_arrival_ns"]) for d in r["samples"].values())
    n_truth = len(r["truth_t_ns"])
    cut = ""
    if args.duration is not None:
        n, n_truth = first_seconds(args.out, args.duration)
        cut = f" (the first {args.duration:g} s)"
    print(f"tiptrack simulate: {r['scenario']} seed {args.seed}{cut}: {n} messages from {len(r['samples'])} devices, "
          f"{n_truth} truth samples -> {args.out}")
    if args.config_out is not None:
        import json

        from tiptrack.formats.toml_out import dumps

        tree = json.loads(native.config_for_recording(str(args.out)))
        head = (f"tiptrack configuration for {args.out} ({r['scenario']}, seed {args.seed}): what a user of this set-up\n"
                "would have. Calibrations as measured, noise figures from the datasheets, clocks found online.")
        args.config_out.write_text(dumps(tree, head))
        print(f"tiptrack simulate: configuration ({len(tree['sensors'])} sensors) -> {args.config_out}")
    return 0
