"""``tiptrack replay``: run one method over a recording and write the fused tip track.

    $ tiptrack replay or-hard-3.jsonl --method fused --out fused.jsonl
    $ tiptrack replay session.jsonl --config tiptrack.toml --out fused.igs.mha   # a converted PLUS file, for Slicer

The recording is a simulator's (``tiptrack simulate --out``) or a converted PLUS / NDI file
(``tiptrack convert``; its device names are a user's, so give ``--config`` naming them). The
suffix of ``--out`` chooses what is written:

- ``.jsonl``: the fused-track file below (what ``tiptrack evaluate`` reads);
- ``.npz``: ``t_ns`` (n,), ``tip_to_reference`` (n, 4, 4), ``position_cov`` (n, 3, 3) as ``serve
  --out`` writes them, ``status`` (n,) ``OK`` / ``INVALID``, ``tip_axis`` (n, 3: the tip's axis,
  z of the rotation ``serve`` streams) and ``axis_cov`` (n, 3, 3: its covariance across the axis,
  rad², where the method estimates it — the tracked orientation's, or ``tiptrack``'s through the
  bend — NaN elsewhere) and ``rotation_cov`` (n, 3, 3: the covariance of TipToReference's rotation
  vector, rad², Reference axes; NaN where the orientation is not tracked);
- ``.igs.mha`` (or ``.mha``, ``.nrrd``): a PLUS sequence file Slicer's Sequences module opens:
  per frame ``TipToReferenceTransform`` with ``TipToReferenceTransformStatus`` and the position
  covariance as the field ``TipToReferencePositionCovariance`` (mm², 9 numbers row-major), read
  back by ``tiptrack.formats.plus.read``.

The rotation of ``tip_to_reference`` here is the identity; ``serve`` streams the estimated one
(``tiptrack``: the optical tool's turned through the bend state onto the tip's axis; the other
methods: the freshest valid pose's, as it came), whose axis is ``tip_axis``. A time whose tip or covariance is not
finite is ``INVALID``.

Methods: ``em_raw``, ``optical_rigid``, ``fused``, ``fused_independent``, ``fused_ci``,
``centralized``, ``patent``, ``tiptrack``, ``acoustic_only`` (crates/tiptrack-estimator/src/method.rs says
what each one is). Output times are on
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
import json
from pathlib import Path
from typing import Any

import numpy as np

_PLUS_SUFFIXES = (".mha", ".mhd", ".nrrd")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("replay", help="run a method over a recording and write the fused tip track")
    p.add_argument("recording", type=Path, metavar="REC.jsonl")
    p.add_argument("--method", default=None,
                   help="tiptrack, patent, fused, fused_independent, fused_ci, centralized, em_raw, optical_rigid, acoustic_only "
                        "(default: the config's method, else tiptrack where the recording has what it needs, "
                        "else fused: as serve)")
    p.add_argument("--out", type=Path, required=True, metavar="OUT",
                   help="FUSED.jsonl (the fused-track file), FUSED.npz, or FUSED.igs.mha (a PLUS sequence for Slicer)")
    p.add_argument("--config", type=Path, metavar="CFG.toml",
                   help="the sensors and method as in tiptrack.toml (e.g. from `tiptrack simulate --config-out`); "
                        "default: the configuration a user would have for the recording")
    p.add_argument("--rate-hz", type=float, default=None,
                   help="output rate on the reference clock (default 50; with --config its rate_hz, else 60 as serve)")
    p.add_argument("--q", type=float, default=None, metavar="MM2_S3",
                   help="process noise of the CV model (default: the true q of a point scenario, else the instrument default)")
    p.add_argument("--clocks", choices=["online", "truth", "reference"], default="online",
                   help="sensor clocks: found live from the data (default), the scenario's true clocks, or none")
    p.set_defaults(run=run, parser=p)


def out_kind(out: Path) -> str | None:
    """``jsonl``, ``npz`` or ``plus`` by the suffix of ``out`` (None: not one we write)."""
    name = out.name.lower()
    if name.endswith(".jsonl"):
        return "jsonl"
    if name.endswith(".npz"):
        return "npz"
    if name.endswith(_PLUS_SUFFIXES):
        return "plus"
    return None


def track_arrays(r: dict[str, Any]) -> dict[str, np.ndarray]:
    """A replay's track as ``serve --out`` arrays, plus the status of each output time."""
    t = np.asarray(r["t_ns"], dtype=np.int64)
    tip = np.asarray(r["tip_mm"], dtype=np.float64).reshape(-1, 3)
    cov = np.asarray(r["cov_mm2"], dtype=np.float64).reshape(-1, 3, 3)
    m = np.broadcast_to(np.eye(4), (t.size, 4, 4)).copy()
    m[:, :3, 3] = tip
    ok = np.isfinite(tip).all(axis=1) & np.isfinite(cov).all(axis=(1, 2))
    out = {"t_ns": t, "tip_to_reference": m, "position_cov": cov, "status": np.where(ok, "OK", "INVALID")}
    if "tip_axis" in r:  # the tip's axis, and its covariance where the method estimates it (NaN: not)
        out["tip_axis"] = np.asarray(r["tip_axis"], dtype=np.float64).reshape(-1, 3)
        out["axis_cov"] = np.asarray(r["axis_cov"], dtype=np.float64).reshape(-1, 3, 3)
    if "rotation_cov" in r:  # the rotation vector's covariance where the orientation is tracked
        out["rotation_cov"] = np.asarray(r["rotation_cov"], dtype=np.float64).reshape(-1, 3, 3)
    return out


def write_track(r: dict[str, Any], out: Path, kind: str, method: str, source: Path) -> None:
    """Write the track of ``r`` (``native.replay``'s dict) as ``.npz`` or a PLUS sequence file."""
    a = track_arrays(r)
    if kind == "npz":
        np.savez(out, **a)
        return
    from tiptrack.formats import plus

    header = {"TiptrackMethod": method, "TiptrackSource": source.name, "TiptrackRotation": "identity (position fused only)"}
    plus.write(plus.tip_track(a["t_ns"], a["tip_to_reference"], a["position_cov"], a["status"], header), out)


def _is_converted(path: Path) -> bool:
    """Whether a recording is a converted file (its header has ``source``) rather than a simulation."""
    try:
        with open(path, encoding="utf-8") as f:
            return "source" in json.loads(f.readline())
    except (OSError, ValueError):
        return False


def _norm(v: list[float]) -> float:
    return float(sum(x * x for x in v) ** 0.5)


def run(args: argparse.Namespace) -> int:
    from tiptrack import TiptrackError
    from tiptrack import _tiptrack as native

    kind = out_kind(args.out)
    if kind is None:
        args.parser.error(f"--out {args.out}: name it .jsonl, .npz or .igs.mha (the suffix chooses the format)")
        return 2  # not reached: error() exits
    config_json = None
    cfg = None
    if args.config is not None:
        from tiptrack.commands.serve import estimator_part, load_config

        cfg = load_config(args.config)
        config_json = json.dumps(estimator_part(cfg))
    if args.method is None:
        args.method = (cfg or {}).get("method") or (
            "tiptrack" if "tiptrack" in native.applicable_methods(str(args.recording)) else "fused")
    # With a configuration, its output rate (as `serve --replay --config` uses it).
    if args.rate_hz is None:
        args.rate_hz = float(cfg.get("rate_hz", 60.0)) if cfg is not None else 50.0
    try:
        r = native.replay(str(args.recording), args.method, str(args.out) if kind == "jsonl" else None,
                          rate_hz=args.rate_hz, q_mm2_s3=args.q, clocks=args.clocks, config_json=config_json)
    except TiptrackError as e:
        if cfg is None and _is_converted(args.recording):
            # The default configuration knows the simulator's device names only.
            raise type(e)(f"{e}; {args.recording} is a converted file: give --config CFG.toml with a sensor per "
                          "device (docs/serve.md)") from None
        raise
    if kind != "jsonl":
        write_track(r, args.out, kind, args.method, args.recording)
    print(f"tiptrack replay: {args.method} over {args.recording}: {len(r['t_ns'])} outputs at {args.rate_hz:g} Hz, "
          f"{r['rejected']} inputs refused -> {args.out}")
    for c in r["clocks_found"]:
        print(f"  clock of {c['sensor']}: offset {c['offset_ms']:+.2f} ± {c['offset_sd_ms']:.2f} ms, "
              f"drift {c['drift_ppm']:+.0f} ± {c['drift_sd_ppm']:.0f} ppm ({'converged' if c['converged'] else 'not converged'}, "
              f"{c['motion_s']:.0f} s of motion); bias there {_norm(c['bias_mm']):.2f} mm")
    return 0
