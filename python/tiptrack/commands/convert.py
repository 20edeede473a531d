"""``tiptrack convert``: a PLUS sequence file or an NDI Track export into a tiptrack recording.

    $ tiptrack convert TransformInterpolationTest.igs.mha --out session.jsonl
    tiptrack convert: TransformInterpolationTest.igs.mha (plus, 500 frames) -> session.jsonl
      device               sensor      samples  not OK  span (s)
      ProbeToTracker       Tracker         500       1    10.072
      ...

The recording can then be replayed through the service like a live session, with the sensors of
a configuration file (``tiptrack serve --replay session.jsonl --config tiptrack.toml --out
fused.npz``; docs/serve.md). It has no truth lines: a file has no ground truth.
"""

from __future__ import annotations

import argparse
from pathlib import Path

_PLUS_SUFFIXES = (".mha", ".mhd", ".nrrd")
_NDI_SUFFIXES = (".tsv", ".csv")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("convert", help="convert a PLUS sequence file (.mha/.mhd/.nrrd) or an NDI Track export (.tsv/.csv) to a recording")
    p.add_argument("input", type=Path, metavar="INPUT")
    p.add_argument("--out", type=Path, required=True, metavar="FILE.jsonl")
    p.add_argument("--format", choices=["auto", "plus", "ndi"], default="auto", help="input format (default: by content and name)")
    p.add_argument("--frame-hz", type=float, default=None,
                   help="NDI only: rate of the tracker's frame counter, the export's only clock (Polaris 60; required for ndi)")
    p.set_defaults(run=run)


def detect(path: Path) -> str:
    """``plus`` or ``ndi``: NRRD magic or MetaIO ``ObjectType``/``NDims`` first line, else the name."""
    with open(path, "rb") as f:
        head = f.read(256)
    if head.startswith(b"NRRD") or head.split(b"\n", 1)[0].split(b"=")[0].strip() in (b"ObjectType", b"NDims"):
        return "plus"
    if head.lstrip().lower().startswith(b"tools"):
        return "ndi"
    name = path.name.lower()
    if name.endswith(_PLUS_SUFFIXES):
        return "plus"
    if name.endswith(_NDI_SUFFIXES):
        return "ndi"
    raise ValueError(f"cannot tell the format of {path}; pass --format plus or --format ndi")


def run(args: argparse.Namespace) -> int:
    from tiptrack.formats import ndi, plus, recording

    fmt = detect(args.input) if args.format == "auto" else args.format
    if fmt == "plus":
        seq = plus.read(args.input)
        rec = recording.from_sequence(seq)
        what = f"plus, {seq.n_frames} frames"
        bad = seq.non_monotone()
        if bad.size:
            what += f", timestamps not increasing at {bad.size} frames (first: {int(bad[0])})"
    else:
        if args.frame_hz is None:
            raise ValueError("an NDI export has no time but the tracker frame counter: pass --frame-hz "
                             "(the counter's rate, e.g. 60 for a Polaris whose counter advances 3 per 20 Hz sample)")
        exp = ndi.read(args.input)
        rec = recording.from_ndi(exp, frame_hz=args.frame_hz)
        what = f"ndi, {exp.n_rows} rows, {len(exp.tools)} tools, frame counter {args.frame_hz:g} Hz"
    recording.write(rec, args.out)

    print(f"tiptrack convert: {args.input.name} ({what}) -> {args.out}")
    print(f"  {'device':<28} {'sensor':<10} {'samples':>8} {'not OK':>7} {'rate Hz':>8} {'span (s)':>10}")
    sensors = {d.device: d for d in rec.header.devices}
    total, total_bad = 0, 0
    for name, s in rec.summary().items():
        d = sensors.get(name)
        print(f"  {name:<28} {d.sensor if d else '?':<10} {s.samples:>8} {s.not_ok:>7} {d.rate_hz if d else 0:>8.2f} "
              f"{(s.t_last_ns - s.t_first_ns) / 1e9:>10.3f}")
        total, total_bad = total + s.samples, total_bad + s.not_ok
    ts = [x.t_sensor_ns for x in rec.samples]
    if ts:
        print(f"  {total} samples ({total_bad} not OK, kept with their status), "
              f"t = {min(ts) / 1e9:.6f} .. {max(ts) / 1e9:.6f} s on the file's clock")
    return 0
