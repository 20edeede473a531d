"""``tiptrack convert``: a PLUS sequence file or an NDI Track export into a tiptrack recording.

    $ tiptrack convert TransformInterpolationTest.igs.mha --out session.jsonl
    tiptrack convert: TransformInterpolationTest.igs.mha (plus, 500 frames) -> session.jsonl
      device               sensor      samples  not OK  span (s)
      ProbeToTracker       Tracker         500       1    10.072
      ...

The recording can then be replayed through the service like a live session, with the sensors of
a configuration file (``tiptrack serve --replay session.jsonl --config tiptrack.toml --out
fused.npz``; docs/serve.md). It has no truth lines: a file has no ground truth.

Several files (one per tracker: a PLUS file from the Polaris, one from the Aurora) are merged onto
one time axis, each file's clock named by ``--clock`` (in the order of the files; default: from the
file, the PLUS pose's target frame such as ``OpticalTracker``)::

    $ tiptrack convert optical.igs.mha em.igs.mha --clock optical --clock em --out rec.jsonl

And back: ``--out X.igs.mha`` (or .mhd / .nrrd) writes the pose devices ``--device`` of one
tiptrack recording as one PLUS sequence file, on their own clock (``t_sensor_ns``)::

    $ tiptrack convert sim.jsonl --device StylusToOpticalTracker --out optical.igs.mha
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

_PLUS_SUFFIXES = (".mha", ".mhd", ".nrrd")
_NDI_SUFFIXES = (".tsv", ".csv")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("convert", help="PLUS sequence files / NDI Track exports (one or several, merged) to a recording, "
                       "or a recording's devices to a PLUS file")
    p.add_argument("input", type=Path, nargs="+", metavar="INPUT",
                   help="PLUS (.mha/.mhd/.nrrd), NDI Track (.tsv/.csv) or tiptrack recording (.jsonl) files")
    p.add_argument("--out", type=Path, required=True, metavar="FILE",
                   help="FILE.jsonl: the recording (several inputs merged); FILE.igs.mha|.mhd|.nrrd: a PLUS file of --device")
    p.add_argument("--format", choices=["auto", "plus", "ndi"], default="auto", help="input format (default: by content and name)")
    p.add_argument("--frame-hz", type=float, default=None,
                   help="NDI only: rate of the tracker's frame counter, the export's only clock (Polaris 60; required for ndi)")
    p.add_argument("--clock", action="append", default=None, metavar="NAME",
                   help="the clock of each input, in order (repeatable; default: from the file's header)")
    p.add_argument("--device", action="append", default=None, metavar="NAME",
                   help="with --out X.igs.mha: the recording's pose devices to write (repeatable; default all poses)")
    p.set_defaults(run=run, parser=p)


def check_options(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse (exit 2, naming the option needed) every combination in which an option would do nothing."""
    to_plus = args.out.name.lower().endswith(_PLUS_SUFFIXES)
    if args.device is not None and not to_plus:
        p.error("--device needs --out X.igs.mha (it picks the devices written to a PLUS file)")
    if to_plus and args.clock is not None:
        p.error("--clock names the clocks of inputs merged into a recording: it needs --out FILE.jsonl")
    if args.frame_hz is not None and args.format != "ndi":
        kinds = [_kind(i, args.format) for i in args.input]
        if None not in kinds and "ndi" not in kinds:
            p.error("--frame-hz applies to NDI Track exports only, and none of the inputs is one (--format ndi says it is)")


def _kind(path: Path, fmt: str) -> str | None:
    """What load() will read ``path`` as; None when it cannot tell (load() then says why)."""
    if not path.is_file():
        return None
    if fmt == "auto" and path.name.lower().endswith(".jsonl"):
        return "recording"
    try:
        return fmt if fmt != "auto" else detect(path)
    except (OSError, ValueError):
        return None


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


def load(path: Path, fmt: str = "auto", frame_hz: float | None = None) -> tuple[Any, str]:
    """One input file as a recording, and a description of what it was."""
    from tiptrack.formats import ndi, plus, recording

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    if fmt == "auto" and path.name.lower().endswith(".jsonl"):
        rec = recording.read(path)
        return rec, f"recording, {len(rec.samples)} samples"
    fmt = detect(path) if fmt == "auto" else fmt
    if fmt == "plus":
        seq = plus.read(path)
        rec = recording.from_sequence(seq)
        what = f"plus, {seq.n_frames} frames"
        bad = seq.non_monotone()
        if bad.size:
            what += f", timestamps not increasing at {bad.size} frames (first: {int(bad[0])})"
        return rec, what
    if frame_hz is None:
        raise ValueError(f"{path}: an NDI export has no time but the tracker frame counter: pass --frame-hz "
                         "(the counter's rate, e.g. 60 for a Polaris whose counter advances 3 per 20 Hz sample)")
    exp = ndi.read(path)
    rec = recording.from_ndi(exp, frame_hz=frame_hz)
    return rec, f"ndi, {exp.n_rows} rows, {len(exp.tools)} tools, frame counter {frame_hz:g} Hz"


def load_many(paths: list[Path], clocks: list[str] | None = None, fmt: str = "auto",
              frame_hz: float | None = None) -> tuple[Any, list[str]]:
    """Several inputs merged onto one time axis (recording.merge), each file's clock named."""
    from tiptrack.formats import recording

    if clocks is not None and len(clocks) != len(paths):
        raise ValueError(f"--clock given {len(clocks)} times for {len(paths)} inputs: name every file's clock, in order")
    loaded = [load(p, fmt, frame_hz) for p in paths]
    whats = [w for _, w in loaded]
    if len(loaded) == 1 and clocks is None:
        return loaded[0][0], whats
    return recording.merge([r for r, _ in loaded], clocks), whats


def run(args: argparse.Namespace) -> int:
    from tiptrack.formats import plus, recording

    check_options(args.parser, args)
    if args.out.name.lower().endswith(_PLUS_SUFFIXES):
        if len(args.input) != 1:
            raise ValueError("--out to a PLUS file takes one input recording (.jsonl)")
        rec, _ = load(args.input[0], args.format, args.frame_hz)
        devices = args.device or [d.device for d in rec.header.devices if d.type == "pose"]
        seq = recording.to_sequence(rec, devices)
        plus.write(seq, args.out)
        print(f"tiptrack convert: {args.input[0].name} ({', '.join(devices)}) -> {args.out} (plus, {seq.n_frames} frames)")
        return 0
    rec, whats = load_many(args.input, args.clock, args.format, args.frame_hz)
    recording.write(rec, args.out)

    names = " + ".join(f"{p.name} ({w})" for p, w in zip(args.input, whats))
    print(f"tiptrack convert: {names} -> {args.out}")
    print(f"  {'device':<28} {'sensor':<14} {'samples':>8} {'not OK':>7} {'rate Hz':>8} {'span (s)':>10}")
    sensors = {d.device: d for d in rec.header.devices}
    total, total_bad = 0, 0
    for name, s in rec.summary().items():
        d = sensors.get(name)
        print(f"  {name:<28} {d.sensor if d else '?':<14} {s.samples:>8} {s.not_ok:>7} {d.rate_hz if d else 0:>8.2f} "
              f"{(s.t_last_ns - s.t_first_ns) / 1e9:>10.3f}")
        total, total_bad = total + s.samples, total_bad + s.not_ok
    ts = [x.t_sensor_ns for x in rec.samples]
    if ts:
        print(f"  {total} samples ({total_bad} not OK, kept with their status), "
              f"t = {min(ts) / 1e9:.6f} .. {max(ts) / 1e9:.6f} s on the file's clock")
    return 0
