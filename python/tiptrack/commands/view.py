"""``tiptrack view RECORDING``: a recording's fused tip on the pre-operative image, in a browser,
with play / pause / seek (docs/display.md).

The recording goes through the estimator as ``serve --replay`` takes it (a ``--record`` file
through the pipeline it was recorded with; a simulator recording, or a converted PLUS / NDI file
with ``--config``, as PlusServer would have sent it); the page then plays the outputs at their
own pace. A simulator recording brings its patient: the phantom of its scenario is the default
volume.
"""

from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path
from typing import Any

from tiptrack.display.session import ReplayDisplay, add_scene_arguments, build_scene, replay_track, scene_options


def _simulator_header(path: str) -> dict[str, Any] | None:
    """The header of a simulator recording (.jsonl), else None."""
    try:
        with open(path, "rb") as f:
            first = f.readline(4_000_000)
        h = json.loads(first)
    except (OSError, ValueError):
        return None
    return h if isinstance(h, dict) and isinstance(h.get("scenario"), dict) else None


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("view", help="replay a recording's fused tip on the pre-operative image in a browser (play, pause, seek)",
                       description="Replay a recording through the estimator and show it in a browser. See docs/display.md.")
    p.add_argument("recording", metavar="RECORDING", help="a `serve --record` file, a `tiptrack simulate` recording, "
                   "or a converted PLUS / NDI recording (with --config)")
    p.add_argument("--config", metavar="FILE", help="tiptrack.toml with the sensors of a converted recording")
    p.add_argument("--method", help="estimator to replay through (default: the recorded or configured one)")
    p.add_argument("--scenario", metavar="NAME", help="show this scenario's phantom (default: a simulator recording's own)")
    p.add_argument("--web", metavar="HOST:PORT", default="127.0.0.1:8080", help="where the page is served (default 127.0.0.1:8080)")
    p.add_argument("--allow", action="append", metavar="IP", help="accept pages only from this IP (repeatable)")
    p.add_argument("--duration", type=float, metavar="S", help="stop serving after S seconds (default: until Ctrl-C)")
    add_scene_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from tiptrack.commands.serve import load_config, replay

    if not Path(args.recording).is_file():
        raise FileNotFoundError(f"{args.recording}: no such recording")
    header = _simulator_header(args.recording)
    scenario: str | dict[str, Any] | None = args.scenario or (header["scenario"] if header else None)
    seed = int(header.get("seed", 1)) if header else 1
    cfg = load_config(args.config) if args.config else None
    summary = replay(args.recording, args.method, cfg)
    outputs = summary.pop("outputs")
    n = len(outputs["t_ns"])
    print(f"view: {args.recording}: {n} fused outputs over {(outputs['t_ns'][-1] - outputs['t_ns'][0]) / 1e9 if n else 0:.1f} s "
          f"({summary.get('pipeline', '?')})")
    o = scene_options(args, scenario, seed, f"tiptrack view {Path(args.recording).name}")
    scene = build_scene(o)
    track = replay_track(outputs, summary, scene)
    d = ReplayDisplay(args.web, scene, lambda: track, allow=args.allow, tmp=o.tmp).start()
    try:
        threading.Event().wait(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        d.close()
    return 0
