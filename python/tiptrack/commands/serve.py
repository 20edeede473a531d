"""``tiptrack serve``: the real-time service between PlusServer and 3D Slicer.

Connects to PlusServer (OpenIGTLink client), fuses the tracked tools into one tip track and serves
``TipToReference`` with its covariance and per-sensor status to any number of OpenIGTLink clients
(Slicer). See docs/serve.md. The Python functions here are thin over the engine
(``tiptrack-service``): ``load_config``, ``serve``, ``simulate_serve``, ``replay``.
"""

from __future__ import annotations

import argparse
import json
import signal
from pathlib import Path
from typing import Any

import numpy as np

from tiptrack import _tiptrack
from tiptrack.display.session import add_scene_arguments


def load_config(path: str | Path) -> dict[str, Any]:
    """The service configuration from a TOML file (schema in docs/serve.md), as a dict.

    Checked by the engine as it will read it: a syntax error, an unknown key or a value of the
    wrong shape is a ``ConfigError`` naming the file, line, column and key; a value out of range
    names the key and the sensor.
    """
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10: the same parser as the tomli package
        import tomli as tomllib  # type: ignore[no-redef]
    text = Path(path).read_text(encoding="utf-8")
    _tiptrack.service_check_toml(text, str(path))
    return tomllib.loads(text)


def scenario_config(scenario: str, seed: int = 1) -> dict[str, Any]:
    """Sensors, tip offsets, registrations and noise for serving a built-in simulated scenario.

    The EM clock is left to be found online (``clock_via`` the EM0 coil), not copied from the
    scenario; :func:`serve`'s status reports what was found."""
    return json.loads(_tiptrack.service_scenario_config(scenario, seed))


#: Every method of the one estimator (tiptrack_estimator::Method), and ``interim``.
PIPELINES = (*_tiptrack.method_names(), "interim")

#: The keys of a service configuration that belong to the estimator (tiptrack_estimator::EstimatorConfig).
ESTIMATOR_KEYS = ("method", "process_noise", "adaptive_process_noise", "online_noise", "future_tolerance_ms", "clock_reference", "gate_probability",
                  "gate_reinit_after", "on_reference_lost", "sensors")


def estimator_part(config: dict[str, Any]) -> dict[str, Any]:
    """The estimator's part of a service configuration (``tiptrack replay --config`` takes a
    whole ``tiptrack.toml``; transport keys are the service's)."""
    return {k: v for k, v in config.items() if k in ESTIMATOR_KEYS}


def serve(config: dict[str, Any], duration_s: float | None = None, keep_outputs: bool = False,
          scenario: str | None = None, seed: int = 1, truth: bool = False,
          pipeline: str | None = None) -> dict[str, Any]:
    """Run the service (blocking) until ``duration_s`` or Ctrl-C; return its summary.

    ``pipeline``: a method name overriding the configuration's ``method`` (without one:
    ``"tiptrack"`` with an em and an optical sensor, EM distortion and deflection corrected;
    else ``"fused"``, local trackers + fusion center; ``"interim"``, ``"centralized"``, ...).

    With ``scenario``, a simulated PlusServer serving that scenario in real time is started and
    ``connect`` points at it. With ``keep_outputs``, ``summary["outputs"]`` holds ``t_ns`` (n,),
    ``tip_to_reference`` (n, 4, 4) and ``position_cov`` (n, 3, 3).
    """
    text, interrupted, outputs = _tiptrack.service_serve(json.dumps(config), duration_s, keep_outputs,
                                                         scenario, seed, truth, pipeline)
    summary: dict[str, Any] = json.loads(text)
    summary["interrupted"] = interrupted
    if outputs is not None:
        summary["outputs"] = outputs
    return summary


def simulate_serve(scenario: str, listen: str = "127.0.0.1:18944", seed: int = 1, realtime: bool = True,
                   truth: bool = False, duration_s: float | None = None, log: bool = True) -> dict[str, Any]:
    """Serve a built-in scenario like PlusServer would (blocking) until ``duration_s`` or Ctrl-C."""
    addr, text, interrupted = _tiptrack.service_simulate_serve(scenario, listen, seed, realtime, truth, duration_s, log)
    summary: dict[str, Any] = json.loads(text)
    summary.update(listen=addr, interrupted=interrupted)
    return summary


def replay(path: str | Path, pipeline: str | None = None, config: dict[str, Any] | None = None) -> dict[str, Any]:
    """Replay a ``--record`` file through the pipeline it was recorded with; the outputs are
    bit-identical to the live run's. With ``pipeline`` (``"fused"``, ``"interim"``), through that
    one instead, to compare pipelines on the same input.

    Or replay a tiptrack recording (``tiptrack simulate`` output, or a PLUS / NDI file through
    ``tiptrack convert``) as PlusServer would have sent it, through the sensors of ``config`` (a
    configuration as :func:`load_config` returns it; for a simulator recording it may be omitted:
    the one ``serve --scenario`` makes). Output times are the recording's plus ``started_ns``.

    Returns the summary with ``outputs`` as in :func:`serve`."""
    text, outputs = _tiptrack.service_replay(str(path), pipeline, None if config is None else json.dumps(config))
    summary: dict[str, Any] = json.loads(text)
    summary["outputs"] = outputs
    return summary


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("serve", help="fuse PlusServer's tools into one tip and serve it to Slicer (OpenIGTLink)",
                       description="Connect to PlusServer, fuse, serve TipToReference to Slicer. See docs/serve.md.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--config", metavar="FILE", help="TOML file: sensors, transforms, network (docs/serve.md)")
    src.add_argument("--scenario", metavar="NAME", help="take the instrument and sensors from a built-in scenario; "
                     "with --connect, fuse what that server streams (e.g. `tiptrack simulate NAME --igtl-serve`), "
                     "otherwise start a PlusServer stand-in for it inside this process")
    p.add_argument("--replay", metavar="FILE", help="replay a --record file offline and print its summary; or a "
                   "recording (tiptrack simulate / convert) through the sensors of --config, as PlusServer would send it")
    p.add_argument("--connect", action="append", metavar="HOST:PORT",
                   help="OpenIGTLink server to read from (repeatable; default from the config, else 127.0.0.1:18944)")
    p.add_argument("--listen", metavar="HOST:PORT", help="where Slicer connects (default 127.0.0.1:18945)")
    p.add_argument("--allow", action="append", metavar="IP", help="accept clients only from this IP (repeatable)")
    p.add_argument("--rate-hz", type=float, metavar="HZ", help="output rate (default: the config's rate_hz, else 60)")
    p.add_argument("--method", dest="pipeline", choices=PIPELINES, help="estimator (default: the config's method, else "
                   "tiptrack with an em and an optical sensor, else fused); with --replay, default the recorded one")
    # The former spelling, kept for scripts: `--method` is what replay, dropout-test and tiptrack.toml say.
    p.add_argument("--pipeline", dest="pipeline", choices=PIPELINES, help=argparse.SUPPRESS)
    p.add_argument("--record", metavar="FILE", help="record every received message (crash-safe) for replay")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--seed", type=int, default=None, help="with --scenario: seed of the simulated scenario (default 1)")
    p.add_argument("--truth", action="store_true", help="with --scenario: pass TrueTipToReference on to the clients "
                   "(the stand-in's; with --connect, what `tiptrack simulate NAME --igtl-serve --truth` sends)")
    p.add_argument("--out", metavar="FILE.npz", help="with --replay (or --duration): save the fused outputs")
    p.add_argument("--json", action="store_true", help="print the whole summary as JSON")
    p.add_argument("--web", metavar="HOST:PORT", help="also show the tip on the pre-operative image in a browser page "
                   "served here (e.g. 127.0.0.1:8080; docs/display.md); a non-loopback host only with --allow")
    add_scene_arguments(p)
    p.set_defaults(run=run, parser=p)


# Options of a live run that an offline replay has no use for.
_LIVE_ONLY = (("--connect", "connect"), ("--listen", "listen"), ("--allow", "allow"), ("--record", "record"),
              ("--duration", "duration"))


def check_options(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse (exit 2, naming the option needed) every combination in which an option would do nothing."""
    if args.replay:
        if args.scenario:
            p.error("--replay takes --config (for a recording), not --scenario")
        given = [flag for flag, dest in _LIVE_ONLY if getattr(args, dest) is not None]
        if given:
            p.error(f"{', '.join(given)}: not with --replay (it runs offline, from the file)")
        if args.rate_hz is not None and not args.config:
            p.error("--rate-hz with --replay needs --config (a --record file replays at its recorded rate)")
    elif not (args.config or args.scenario):
        p.error("one of --config, --scenario or --replay is required")
    if args.web and args.replay:
        p.error("--web with --replay: show a recording with `tiptrack view FILE` (play, pause, seek)")
    shown = [f for f, v in (("--volume", args.volume), ("--registration", args.registration), ("--target", args.target),
                            ("--image-lps", args.image_lps)) if v]
    if shown and not args.web:
        p.error(f"{', '.join(shown)}: only with --web (they say what the page shows)")
    if args.seed is not None and not args.scenario:
        p.error("--seed needs --scenario NAME (it seeds the simulated room)")
    if args.truth:
        if not args.scenario or args.replay:
            p.error("--truth needs --scenario NAME (the stand-in it starts sends TrueTipToReference)")


def _why(c: dict[str, Any]) -> str:
    """Where an unconverged clock's samples went (moving ones are what it learns from)."""
    n = c.get("samples")
    if c.get("converged") or not n:
        return ""
    return (f": {n['moving']} samples moving, {n['still']} still, {n['no_reference']} without a reference, "
            f"{n['gated']} gated")


def _print_summary(s: dict[str, Any]) -> None:
    n_out = len(s["outputs"]["t_ns"]) if "outputs" in s else s.get("outputs_sent", 0)
    print(f"pipeline {s.get('pipeline', '?')}: ticks {s.get('ticks', 0)}, fused outputs {n_out}, "
          f"frames received {s.get('frames', 0)}")
    if s.get("motion_q_mm2_s3") is not None:
        print(f"  motion q in force at the end: {s['motion_q_mm2_s3']:.3g} mm²/s³")
    for r in s.get("sensors", []):
        print(f"  {r['sensor']:<14} {r['device']:<22} received {r['received']:>6}  valid {r['valid']:>6}  "
              f"invalid-status {r['invalid_status']}  bad-crc {r['bad_crc']}  malformed {r['malformed']}  "
              f"{'STALE' if r['stale'] else 'live'}")
        c = r.get("clock") or {}
        if c.get("source") == "online":
            print(f"  {'':<14} clock found online against {c['reference']}: {c['offset_ms']:.1f} ± "
                  f"{c['offset_sd_ms']:.1f} ms, drift {c['drift_ppm']:.0f} ± {c['drift_sd_ppm']:.0f} ppm "
                  f"({'converged' if c['converged'] else 'NOT converged'}, {c['motion_s']:.1f} s of motion{_why(c)}); "
                  f"bias against it {r['bias_norm_mm']:.2f} mm")
            if c.get("streams"):
                # What each stream says alone: a clock not converged because they disagree shows it.
                print(f"  {'':<14} read from: " + "; ".join(
                    f"{x['name']} {x['offset_ms']:.1f} ± {x['offset_sd_ms']:.1f} ms" for x in c["streams"]))
        a = (r.get("estimator") or {}).get("acoustic")
        if a:
            k = f"{a['scale']:.4f} ± {a['scale_sd']:.4f}" if a.get("scale") is not None else "not started"
            print(f"  {'':<14} ranges: speed-of-sound scale {k}; missing {a['missing']}, absurd {a['absurd']}, "
                  f"outliers {a['outliers']}; epochs with < 3 ranges {a['underdetermined']}, not started "
                  f"{a['not_started']}, restarts {a['restarts']}")
        e = r.get("em_correction")
        if e:
            tip = e.get("tip_bias_mm")
            sd = np.sqrt(np.trace(np.asarray(e["tip_bias_cov"])) / 3) if e.get("tip_bias_cov") else float("nan")
            print(f"  {'':<14} EM correction ({e['method']}, learned at {e['coil']}): {e['frames']} optical frames, "
                  f"{e['map_points']} map points; at the tip {np.linalg.norm(tip) if tip else float('nan'):.2f} ± {sd:.2f} mm; "
                  f"change alarms {e['inflations']} inflate / {e['resets']} reset; "
                  f"tip samples rejected {sum(v for k, v in e['tip_gate'].items() if k not in ('accepted', 'volume_checked'))}"
                  + ("" if e["tip_gate"].get("volume_checked", True) else
                     "; volume test dropped (the first samples were all outside the field generator's volume: "
                     "the EM frame is not the generator's)"))
    unknown: dict[str, int] = {}
    for conn in (s.get("connections") or {}).values():
        for name, n in (conn.get("unknown_devices") or {}).items():
            unknown[name] = unknown.get(name, 0) + n
    if unknown:
        print("  not configured, ignored: " + ", ".join(f"{k} ({v})" for k, v in sorted(unknown.items())))
    for r in s.get("sensors", []):
        est = r.get("estimator") or {}
        if est.get("without_reference"):
            ref = next((x["device"] for x in s.get("sensors", []) if (x.get("estimator") or {}).get("reference")), "the reference")
            print(f"  warning: {r['sensor']}: {est['without_reference']} poses refused with no {ref} pose near their time "
                  "(the tracked reference not seen: is it in view, and named so?)")
        d = est.get("disagreement") or {}
        if d.get("alarms"):
            print(f"  warning: {r['sensor']} and {d['with']} disagreed {d['alarms']} time(s) beyond their stated errors "
                  f"(now {d['offset_norm_mm']:.1f} mm, χ² {d['chi2']:.0f} against {d['threshold']:.1f}): a registration, calibration or tool?")
        if r["received"] == 0:
            print(f"  warning: {r['sensor']} ({r['device']}) received nothing"
                  + (f"; the server sent {', '.join(sorted(unknown))}: is one of them this sensor's device?" if unknown
                     else ": is the tool connected, and named so in the server's config?"))
    c = s.get("clients")
    if c:
        dropped = sum(x["dropped"] for x in c["connected"] + c["finished"])
        print(f"  clients accepted {c['accepted']}, refused {c['rejected_not_allowed'] + c['rejected_full']}, "
              f"closed for malformed input {c['closed_malformed']}, messages dropped for slow clients {dropped}")
    rec = s.get("record")
    if rec:
        print(f"  recorded {rec['records']} records ({rec['bytes']} bytes) to {rec['path']}"
              + (f"; STOPPED: {rec['error']}" if rec.get("error") else ""))
    if s.get("torn_tail_bytes"):
        print(f"  torn tail of {s['torn_tail_bytes']} bytes skipped (the live run was killed)")


def _save(path: str, outputs: dict[str, np.ndarray]) -> None:
    np.savez(path, **outputs)
    print(f"  outputs saved to {path}")


def run(args: argparse.Namespace) -> int:
    check_options(args.parser, args)
    seed = 1 if args.seed is None else args.seed
    if args.replay:
        rcfg = load_config(args.config) if args.config else None
        if rcfg is not None and args.rate_hz is not None:
            rcfg["rate_hz"] = args.rate_hz
        return _report(replay(args.replay, args.pipeline, rcfg), args)
    cfg = load_config(args.config) if args.config else scenario_config(args.scenario, seed)
    if args.connect:
        cfg["connect"] = args.connect
    if args.listen:
        cfg["listen"] = args.listen
    if args.allow:
        cfg["allow"] = args.allow
    if args.rate_hz:
        cfg["rate_hz"] = args.rate_hz
    if args.record:
        cfg["record"] = args.record
    # Where Slicer connects is said by the engine once it is bound (a port in use is an error first).
    # --scenario with --connect: the scenario describes the room, the stream comes from that server.
    standin = args.scenario if not args.connect else None
    display = start_display(args, cfg, seed) if args.web else None
    # SIGTERM (`kill`, systemd, docker stop) ends the run as Ctrl-C does: the engine notices it
    # between waits, the recording gets its end record, the summary is printed.
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        s = serve(cfg, duration_s=args.duration, keep_outputs=bool(args.out), scenario=standin, seed=seed,
                  truth=args.truth, pipeline=args.pipeline)
    finally:
        signal.signal(signal.SIGTERM, previous)
        if display is not None:
            display.close()
    return _report(s, args)


def start_display(args: argparse.Namespace, cfg: dict[str, Any], seed: int) -> Any:
    """The page for this run (docs/display.md): one more loopback client of the service, so it is
    let through an allow-list; the page itself takes the same allow-list as Slicer's port."""
    from tiptrack.display.session import LiveDisplay, build_scene, scene_options

    allow = list(cfg.get("allow") or [])
    if allow and "127.0.0.1" not in allow:
        cfg["allow"] = allow + ["127.0.0.1"]
    o = scene_options(args, args.scenario, seed, f"tiptrack serve {args.scenario or args.config}")
    return LiveDisplay(args.web, cfg.get("listen", "127.0.0.1:18945"), build_scene(o), allow=allow, tmp=o.tmp).start()


def _terminate(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt("SIGTERM")


def _report(s: dict[str, Any], args: argparse.Namespace) -> int:
    """Save the outputs if asked (`--out`), then print the summary (as JSON with `--json`)."""
    if args.out:
        _save(args.out, s["outputs"])
    if args.json:
        print(json.dumps({k: v for k, v in s.items() if k != "outputs"}, indent=1))
    else:
        _print_summary(s)
    return 0
