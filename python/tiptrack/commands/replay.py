"""``tiptrack replay``: run one method over a recording and write the fused tip track.

    $ tiptrack replay or-hard-3.jsonl --method fused --out fused.jsonl

Methods: ``em_raw``, ``optical_rigid``, ``fused``, ``fused_independent``, ``fused_ci``,
``centralized`` (crates/tiptrack-eval/src/methods.rs says what each one is). Output times are on
the reference clock at ``--rate-hz`` and each uses only the messages that had arrived by then.
Sensor clocks are found live from the data (``--clocks online``, the default: the optical tracker
is the reference clock) or taken from the scenario (``truth``) or ignored (``reference``).

The fused-track file is JSON Lines. Line 1 is a header: ``{"format": "tiptrack-fused",
"version": 1, "method", "scenario", "seed", "rate_hz", "q_mm2_s3", "clocks", "nis": [{"sensor",
"count", "mean"}], "rejected", "dropped_us"}``, and with ``--clocks online`` (the default) also
``"clocks_found": [{"sensor", "offset_ms", "offset_sd_ms", "drift_ppm", "drift_sd_ppm", "converged",
"motion_s", "bias_mm"}]`` and ``"clock_held"``. Every other line is one output time:
``{"t_ns": int, "tip_mm": [x, y, z], "cov_mm2": [[..], [..], [..]]}`` (Reference frame, mm, mm²).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("replay", help="run a method over a recording and write the fused tip track")
    p.add_argument("recording", type=Path, metavar="REC.jsonl")
    p.add_argument("--method", default=None,
                   help="tiptrack, patent, fused, fused_independent, fused_ci, centralized, em_raw, optical_rigid "
                        "(default: the config's method, else tiptrack where the recording has what it needs, "
                        "else fused: as serve)")
    p.add_argument("--out", type=Path, required=True, metavar="FUSED.jsonl")
    p.add_argument("--config", type=Path, metavar="CFG.toml",
                   help="the sensors and method as in tiptrack.toml (e.g. from `tiptrack simulate --config-out`); "
                        "default: the configuration a user would have for the recording")
    p.add_argument("--rate-hz", type=float, default=None,
                   help="output rate on the reference clock (default 50; with --config its rate_hz, else 60 as serve)")
    p.add_argument("--q", type=float, default=None, metavar="MM2_S3",
                   help="process noise of the CV model (default: the true q of a point scenario, else the instrument default)")
    p.add_argument("--clocks", choices=["online", "truth", "reference"], default="online",
                   help="sensor clocks: found live from the data (default), the scenario's true clocks, or none")
    p.set_defaults(run=run)


def _norm(v: list[float]) -> float:
    return float(sum(x * x for x in v) ** 0.5)


def run(args: argparse.Namespace) -> int:
    from tiptrack import _tiptrack as native

    config_json = None
    cfg = None
    if args.config is not None:
        import json

        from tiptrack.commands.serve import estimator_part, load_config

        cfg = load_config(args.config)
        config_json = json.dumps(estimator_part(cfg))
    if args.method is None:
        args.method = (cfg or {}).get("method") or (
            "tiptrack" if "tiptrack" in native.applicable_methods(str(args.recording)) else "fused")
    # With a configuration, its output rate (as `serve --replay --config` uses it).
    if args.rate_hz is None:
        args.rate_hz = float(cfg.get("rate_hz", 60.0)) if cfg is not None else 50.0
    r = native.replay(str(args.recording), args.method, str(args.out), rate_hz=args.rate_hz, q_mm2_s3=args.q,
                      clocks=args.clocks, config_json=config_json)
    print(f"tiptrack replay: {args.method} over {args.recording}: {len(r['t_ns'])} outputs at {args.rate_hz:g} Hz, "
          f"{r['rejected']} inputs refused -> {args.out}")
    for c in r["clocks_found"]:
        print(f"  clock of {c['sensor']}: offset {c['offset_ms']:+.2f} ± {c['offset_sd_ms']:.2f} ms, "
              f"drift {c['drift_ppm']:+.0f} ± {c['drift_sd_ppm']:.0f} ppm ({'converged' if c['converged'] else 'not converged'}, "
              f"{c['motion_s']:.0f} s of motion); bias there {_norm(c['bias_mm']):.2f} mm")
    return 0
