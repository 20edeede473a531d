"""``tiptrack soak``: the whole chain for ``--minutes``, measured (docs/reliability.md).

The simulator plays PlusServer (an optical tool and three EM coils at ``--tool-hz`` each, or their real
rates), the service fuses them on arrival and records them, ``--clients`` clients read the output.
A row a minute: RSS, in→out latency percentiles, messages in and out; at the end, messages sent /
recorded / refused / lost, the recording's size and a bit-exact replay check. Writes
``OUT/soak.json`` and ``OUT/soak.png``. The engine is ``tiptrack_service::soak``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from tiptrack import _tiptrack


def soak(minutes: float, out: str | Path, rate_hz: float | None = 1000.0, clients: int = 2, seed: int = 1,
         row_s: float = 60.0, warmup_s: float | None = None, keep_recording: bool = False,
         on_row: Any = None) -> dict[str, Any]:
    """Run the soak (blocking) and return its report (keys as in docs/reliability.md).

    ``on_row(row)`` is called with each row (a dict) as it completes. The recording goes to
    ``out/soak.ttrec`` and is deleted after the replay check unless ``keep_recording``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    record = out / "soak.ttrec"
    if warmup_s is None:
        # Five minutes of an hour; a quarter of a short run.
        warmup_s = min(300.0, minutes * 60.0 / 4)

    def progress(text: str) -> bool:
        if on_row is not None:
            on_row(json.loads(text))
        return True

    try:
        text, interrupted = _tiptrack.service_soak(minutes, str(record), progress, rate_hz=rate_hz, clients=clients,
                                                   seed=seed, row_s=row_s, rss_every_s=min(10.0, row_s),
                                                   warmup_s=warmup_s)
    finally:
        if not keep_recording:
            record.unlink(missing_ok=True)
    report: dict[str, Any] = json.loads(text)
    report["interrupted"] = interrupted
    return report


def busy_core() -> subprocess.Popen[bytes]:
    """Another process that keeps one core busy (the ``--load`` measurement)."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def plot(report: dict[str, Any], path: Path) -> None:
    """RSS over time and each row's latency percentiles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    t = [x[0] / 60 for x in report["rss"]]
    a.plot(t, [x[1] for x in report["rss"]])
    a.set_ylabel("RSS (MB)")
    a.set_title(f"tiptrack soak: {report['minutes']:g} min, {len(report['tools'])} tools at "
                f"{report['rate_hz'] or 'real'} Hz, {report['clients']} clients")
    rows = report["rows"]
    tr = [r["t_s"] / 60 for r in rows]
    for key, label in (("latency_p50_us", "p50"), ("latency_p99_us", "p99"), ("latency_p999_us", "p99.9")):
        b.plot(tr, [r[key] for r in rows], marker=".", label=label)
    b.set_yscale("log")
    b.set_ylabel("in→out latency (µs)")
    b.set_xlabel("minutes")
    b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _row_line(r: dict[str, Any]) -> str:
    return (f"{r['row']:>4} {r['t_s'] / 60:6.2f} min  RSS {r['rss_mb']:7.1f} MB  in {r['frames_in']:>7}  "
            f"out {r['outputs_received']:>7}  latency p50 {r['latency_p50_us']:6.0f}  p99 {r['latency_p99_us']:6.0f}  "
            f"p99.9 {r['latency_p999_us']:6.0f}  max {r['latency_max_us']:7.0f} µs  load {r['load_avg_1m']:.1f}  "
            f"cpu {r['cpu_s']:.1f} s")


def print_report(r: dict[str, Any]) -> None:
    print(f"sent {r['sent']}  processed {r['frames_in']}  recorded {r['frames_recorded']}  lost {r['lost']}  "
          f"in flight at stop {r['in_flight_at_stop']}  "
          f"refused {r['refused']} (transport {r['refused_transport']}, estimator {r['refused_estimator']})")
    print(f"outputs {r['outputs_sent']}  received per client {r['outputs_received']}  client drops {r['client_dropped']}")
    print(f"RSS {r['rss_warm_mb']:.1f} MB after warm-up, {r['rss_end_mb']:.1f} MB at the end: growth "
          f"{r['rss_growth_mb']:+.2f} MB (max {r['rss_max_after_warmup_mb']:.1f} MB)")
    print(f"recording {r['recording_bytes'] / 1e6:.1f} MB; replay {r['replay_outputs']} outputs in {r['replay_s']:.0f} s: "
          f"{'bit-exact' if r['replay_bit_exact'] else 'DIFFERS'}")
    print(f"worst row p99 in→out latency {r['p99_latency_us_max']:.0f} µs")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("soak", help="run simulated PlusServer → serve → clients for a long time; measure memory, "
                       "latency, losses and replay", description=__doc__)
    p.add_argument("--minutes", type=float, default=60.0, help="length of the run (default 60)")
    p.add_argument("--tool-hz", default="1000", metavar="HZ|real",
                   help="every tool's rate in Hz (default 1000), or `real` (optical 60 Hz, EM 40 Hz)")
    p.add_argument("--clients", type=int, default=2, help="clients reading the output (default 2)")
    p.add_argument("--row-seconds", type=float, default=60.0, metavar="S", help="length of a row (default 60)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default="soak-out", metavar="DIR", help="soak.json, soak.png (and the recording while "
                   "it is checked) go here (default soak-out)")
    p.add_argument("--keep-recording", action="store_true", help="keep DIR/soak.ttrec (a GB or more an hour at 1 kHz)")
    p.add_argument("--load", action="store_true",
                   help="keep another core busy with a second process during the run (the under-load measurement)")
    p.add_argument("--json", action="store_true", help="print the report as JSON instead of the summary")
    p.set_defaults(run=run, parser=p)


def run(args: argparse.Namespace) -> int:
    if args.tool_hz == "real":
        rate: float | None = None
    else:
        try:
            rate = float(args.tool_hz)
        except ValueError:
            args.parser.error(f"--tool-hz: a number of Hz or `real`, got {args.tool_hz!r}")
    if not (args.minutes > 0 and args.row_seconds > 0 and args.clients >= 1):
        args.parser.error("--minutes and --row-seconds must be > 0, --clients ≥ 1")
    out = Path(args.out)
    if not args.json:
        print(f"soak: {args.minutes:g} min, 4 tools at {args.tool_hz} Hz, {args.clients} clients, pid {os.getpid()}",
              flush=True)
    load = busy_core() if args.load else None
    try:
        report = soak(args.minutes, out, rate_hz=rate, clients=args.clients, seed=args.seed, row_s=args.row_seconds,
                      keep_recording=args.keep_recording,
                      on_row=None if args.json else (lambda r: print(_row_line(r), flush=True)))
    finally:
        if load is not None:
            load.kill()
            load.wait()
    report["load"] = bool(args.load)
    (out / "soak.json").write_text(json.dumps(report, indent=1), encoding="utf-8")
    plot(report, out / "soak.png")
    if args.json:
        print(json.dumps({k: v for k, v in report.items() if k not in ("rows", "rss")}))
    else:
        print_report(report)
        print(f"wrote {out / 'soak.json'}, {out / 'soak.png'}")
    return 0
