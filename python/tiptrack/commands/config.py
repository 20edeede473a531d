"""``tiptrack config init``: a ``tiptrack.toml`` from a PLUS device-set file.

    $ tiptrack config init --plus-device-set PlusDeviceSet_Server_NDIAurora_NDIPolaris.xml
    tiptrack config: PlusDeviceSet_Server_NDIAurora_NDIPolaris.xml -> tiptrack.toml (connect 127.0.0.1:18944)
      reference      ReferenceToOpticalTracker  reference  OpticalTracker (PolarisTracker, 20 Hz)
      stylus         StylusToOpticalTracker     optical    OpticalTracker (PolarisTracker, 20 Hz)  to measure: tip offset: ...
      pointer        PointerToEmTracker         em         EmTracker (AuroraTracker, 20 Hz)  to measure: tip offset: ...

The sensors are exactly the transforms PlusServer sends (``TransformNames``, or every tool's
``<Tool>To<ToolReferenceFrame>`` where the file lists none), so their names match what arrives.
Each tool's kind comes from its tracker's ``Type`` (optical or em); a tool named ``Reference``, or
one the other sent transforms are expressed in, is the tracked patient reference (``kind =
"reference"``). What the device set does not know — tip offsets (unless its
``CoordinateDefinitions`` hold a ``<Tool>TipTo<Tool>``), the EM tracker's registration — is
written as zeros / identity with a comment naming the ``tiptrack calibrate`` command that
measures it.

A tracker type not known here is an error naming the device (its kind decides the noise model, so
it is not guessed); ``--device-kind ID=KIND`` says it. Sent transforms that are not a tool's pose
(an image, a second name for a tool already configured) are listed as comments, and on stderr.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tiptrack.formats.plus_device_set import DeviceSet, TrackerDevice, read
from tiptrack.formats.toml_out import _scalar

# PLUS Device Type -> sensor kind (types as PlusLib's docs/devices name them). NDITracker is
# missing on purpose: it is either a Vega (optical) or an Aurora (em), so it needs --device-kind.
DEVICE_KINDS = {
    "PolarisTracker": "optical",
    "MicronTracker": "optical",
    "OptiTrack": "optical",
    "AtracsysTracker": "optical",
    "CertusTracker": "optical",
    "AuroraTracker": "em",
    "Ascension3DG": "em",
}
KINDS = ("optical", "em")
MAX_NAME = 14  # sensor names: the status STRING "<name>Status" fits OpenIGTLink's 20-byte device name


@dataclass(frozen=True)
class Sensor:
    """One ``[[sensors]]`` entry as config init writes it."""

    name: str
    device: str
    kind: str
    tracker: TrackerDevice
    tool: str
    tip_offset_mm: tuple[float, float, float] | None  # None: not in the device set


@dataclass(frozen=True)
class Plan:
    sensors: list[Sensor]
    ignored: list[tuple[str, str]]  # (sent transform, why it is not a sensor)


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("config", help="write a tiptrack.toml (from a PLUS device-set file)")
    cs = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    q = cs.add_parser("init", help="a tiptrack.toml naming exactly the transforms a PLUS device set sends",
                      description="Write a tiptrack.toml from a PLUS device-set file (see docs/serve.md).")
    q.add_argument("--plus-device-set", type=Path, required=True, metavar="FILE.xml", help="the PlusServer configuration file")
    q.add_argument("--out", type=Path, default=Path("tiptrack.toml"), metavar="FILE", help="where to write (default tiptrack.toml)")
    q.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    q.add_argument("--device-kind", action="append", default=[], metavar="ID=KIND",
                   help="the sensor kind (optical, em) of a tracker Device whose Type is not known here (repeatable)")
    q.add_argument("--host", default="127.0.0.1", help="where PlusServer runs (default 127.0.0.1; the port is the file's)")
    q.set_defaults(run=run)


def _overrides(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        dev, sep, kind = item.partition("=")
        if not sep or kind not in KINDS:
            raise ValueError(f"--device-kind {item!r}: expected ID=KIND with KIND one of {', '.join(KINDS)}")
        out[dev] = kind
    return out


def _kind(d: TrackerDevice, ds: DeviceSet, overrides: dict[str, str]) -> str:
    from tiptrack import ConfigError

    if d.id in overrides:
        return overrides[d.id]
    if d.type in DEVICE_KINDS:
        return DEVICE_KINDS[d.type]
    raise ConfigError(
        f'{ds.path}: Device Id="{d.id}" Type="{d.type}": not a tracker type tiptrack knows '
        f"(known: {', '.join(sorted(DEVICE_KINDS))}); say what it is with --device-kind {d.id}=optical or {d.id}=em")


def _resolve(name: str, ds: DeviceSet) -> tuple[TrackerDevice, str, str] | None:
    """(tracker, tool, target frame) of a sent transform ``<Tool>To<Frame>``, or None if no tool's.
    The longest tool id wins (a tool ``Tool`` must not swallow ``ToolTipToTracker``), and the
    tracker whose frame or tools hold the target, when a tool id repeats across trackers."""
    found = []
    for d in ds.trackers:
        for t in d.tools:
            if name.startswith(t + "To") and len(name) > len(t) + 2:
                frame = name[len(t) + 2:]
                found.append((len(t), frame == d.tool_reference_frame or frame in d.tools, d, t, frame))
    if not found:
        return None
    _, _, d, t, frame = max(found, key=lambda f: (f[0], f[1]))
    return d, t, frame


def _tip_offset(tool: str, ds: DeviceSet) -> tuple[float, float, float] | None:
    """The tip in the tool's frame from a ``<Tool>TipTo<Tool>`` coordinate definition (a pivot
    calibration PLUS already holds), mm."""
    m = ds.coordinates.get((tool + "Tip", tool))
    if m is None:
        return None
    x, y, z = (float(v) for v in m[:3, 3])
    return (x, y, z)


def plan(ds: DeviceSet, overrides: dict[str, str] | None = None) -> Plan:
    """The sensors for a device set: one per tool PlusServer sends, in the order it lists them."""
    overrides = overrides or {}
    sent = ds.sent_transforms()
    resolved = {n: _resolve(n, ds) for n in sent}
    # A tool other sent transforms are expressed in (StylusToPatient) is a reference, as is one named so.
    frames = {r[2] for r in resolved.values() if r is not None}
    # One sensor per tool: two names of one tool are one measurement, which fused twice would
    # count twice. The tool's own <Tool>To<ToolReferenceFrame> is kept over a name PLUS composes.
    chosen: dict[tuple[str, str], str] = {}
    own: set[tuple[str, str]] = set()  # tools whose chosen name is their own
    for n in sent:
        r = resolved[n]
        if r is None:
            continue
        d, tool, frame = r
        key = (d.id, tool)
        if key not in own and (key not in chosen or frame == d.tool_reference_frame):
            chosen[key] = n
            if frame == d.tool_reference_frame:
                own.add(key)
    sensors: list[Sensor] = []
    ignored: list[tuple[str, str]] = []
    names: set[str] = set()
    for n in sent:
        r = resolved[n]
        if r is None:
            ignored.append((n, "not a tracker tool's own pose (an image, or a frame PLUS composes from CoordinateDefinitions)"))
            continue
        d, tool, _ = r
        if chosen[(d.id, tool)] != n:
            ignored.append((n, f"the same {tool} measurement as {chosen[(d.id, tool)]}"))
            continue
        kind = _kind(d, ds, overrides)
        if tool.lower() == "reference" or tool in frames:
            kind = "reference"
        name = _unique(tool.lower()[:MAX_NAME], names)
        tip = None if kind == "reference" else _tip_offset(tool, ds)
        sensors.append(Sensor(name, n, kind, d, tool, tip))
    refs = [s for s in sensors if s.kind == "reference"]
    if len(refs) > 1:
        from tiptrack import ConfigError

        raise ConfigError(f"{ds.path}: {refs[0].device} and {refs[1].device} are both a tracked patient reference; "
                          "the output has one frame: leave one out of TransformNames")
    return Plan(sensors, ignored)


def _unique(base: str, taken: set[str]) -> str:
    name, i = base or "tool", 2
    while name in taken:
        suffix = str(i)
        name, i = base[:MAX_NAME - len(suffix)] + suffix, i + 1
    taken.add(name)
    return name


def _rate(d: TrackerDevice) -> str:
    return f"{d.acquisition_rate_hz:g} Hz" if d.acquisition_rate_hz is not None else "rate not given"


def _stale_ms(d: TrackerDevice) -> float:
    # At least the service default (200 ms), and four sample periods of a slow tracker.
    if d.acquisition_rate_hz is None:
        return 200.0
    return max(200.0, round(4000.0 / d.acquisition_rate_hz, 1))


def _matrix_lines(key: str, m: np.ndarray) -> list[str]:
    rows = [_scalar([float(v) for v in r]) for r in m]
    pad = " " * (len(key) + 4)
    return [f"{key} = [{rows[0]},"] + [f"{pad}{r}," for r in rows[1:-1]] + [f"{pad}{rows[-1]}]"]


def render(ds: DeviceSet, p: Plan, host: str = "127.0.0.1") -> str:
    """The tiptrack.toml text: the schema of docs/serve.md, commented."""
    refs = {s.tracker.id: s for s in p.sensors if s.kind == "reference"}
    optical = next((s for s in p.sensors if s.kind == "optical"), None)
    out = [
        f"# tiptrack.toml written by `tiptrack config init` from {ds.path.name}"
        + (f' ("{" ".join(ds.name.split())}")' if ds.name else ""),
        "# The sensors are the transforms this PlusServer sends. tiptrack fuses every tip sensor below",
        "# into ONE instrument tip: keep only tools on the same instrument (an EM coil in the optical",
        "# stylus, say) and delete the others. Schema: docs/serve.md.",
        "",
        f"connect = {_scalar([f'{host}:{s.port}' for s in ds.servers])}   # PlusServer (ListeningPort)",
        'listen = "127.0.0.1:18945"      # where Slicer connects',
        "rate_hz = 60                    # output rate; the trackers' own rates are below",
        "status_rate_hz = 2",
    ]
    for n, why in p.ignored:
        out.append(f"# not configured: {n}: {why}")
    for s in p.sensors:
        d = s.tracker
        out += ["", "[[sensors]]",
                f"# {s.tool} on {d.id} ({d.type}, {_rate(d)})",
                f"name = {_scalar(s.name)}",
                f"device = {_scalar(s.device)}",
                f"kind = {_scalar(s.kind)}"]
        if s.kind == "reference":
            out.append(f"# the patient reference: outputs are relative to it; the other tools of {_c(d.id)} follow it")
        elif s.tip_offset_mm is not None:
            out.append(f"tip_offset_mm = {_scalar(list(s.tip_offset_mm))}   # from CoordinateDefinitions {_c(s.tool)}TipTo{_c(s.tool)}")
        else:
            out.append(f"tip_offset_mm = [0.0, 0.0, 0.0]   # not in the device set: tiptrack calibrate pivot --input pivot.igs.mha --tool {s.device}")
        registration = None
        if s.kind == "reference":
            pass
        elif d.id in refs:
            out.append(f"# to_reference: identity; this tool follows the tracked {refs[d.id].device}")
        elif (found := _registration(ds, d, next(iter(refs.values()), None))) is not None:
            # fCal and PLUS keep calibrations in CoordinateDefinitions: a measured registration is used.
            registration, follows, name = found
            out.append(f"# to_reference: from CoordinateDefinitions {name}")
            if follows:
                out.append("follows_reference = true   # mapped to the reference's tracker, then through the tracked reference")
        else:
            out += _registration_comment(s, next(iter(refs.values()), None), optical)
        if s.kind != "reference":
            out += _matrix_lines("to_reference", np.eye(4) if registration is None else registration)
        why = f"four samples at {_rate(d)}, at least 200" if d.acquisition_rate_hz is not None else "AcquisitionRate not given"
        out.append(f"stale_timeout_ms = {_scalar(_stale_ms(d))}   # {why}")
    return "\n".join(out) + "\n"


def _registration(ds: DeviceSet, d: TrackerDevice, ref: Sensor | None) -> tuple[np.ndarray, bool, str] | None:
    """A registration of tracker ``d``'s frame in the device set's CoordinateDefinitions: to the
    reference tool (fixed to the patient: ``EmTrackerToReference``), or to the reference's tracker
    (``EmTrackerToOpticalTracker``: the sensor then follows the tracked reference). Without a
    reference, to any other tracker's frame (the output frame is then that tracker's)."""
    frame = d.tool_reference_frame
    if ref is not None:
        candidates = [((frame, ref.tool), False), ((frame, ref.tracker.tool_reference_frame), True)]
    else:
        candidates = [((frame, t.tool_reference_frame), False) for t in ds.trackers if t.id != d.id]
    for key, follows in candidates:
        if key in ds.coordinates:
            return ds.coordinates[key], follows, f"{key[0]}To{key[1]}"
    return None


def _registration_comment(s: Sensor, ref: Sensor | None, optical: Sensor | None) -> list[str]:
    """Where a tool of a tracker without the reference gets its to_reference, and what measures it."""
    d = s.tracker.id
    if ref is None:
        out = [f"# to_reference: {_c(d)} into the output frame; identity until measured:"]
        if s.kind == "em" and optical is not None:
            out.append(f"#   tiptrack calibrate handeye --input session.jsonl --tool {optical.device} --reference {s.device}")
            out.append("#   (an optical marker and this sensor on one instrument; gives EmTrackerToOpticalTracker)")
        else:
            out.append("#   tiptrack calibrate register (the same landmarks touched in both frames)")
        return out
    fixed = f"optical.igs.mha:{_c(optical.tool)}To{_c(ref.tool)}" if optical is not None else "landmarks_in_reference.csv"
    out = [f"# to_reference: {_c(d)} into the patient reference frame, a fixed registration; identity until",
           f"#   measured (the same landmarks touched with both tools): tiptrack calibrate register --fixed {fixed} --moving em.igs.mha:{s.device}"]
    if optical is not None:
        out += ["# or set follows_reference = true and give the tracker-to-tracker map instead (hand-eye):",
                f"#   tiptrack calibrate handeye --input session.jsonl --tool {optical.device} --reference {s.device}"]
    return out


def _c(text: str) -> str:
    """Text from the XML inside a TOML comment: on one line."""
    return " ".join(text.split())


def _warn(msg: str) -> None:
    print(f"tiptrack config: warning: {msg}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    ds = read(args.plus_device_set)
    p = plan(ds, _overrides(args.device_kind))
    if not p.sensors:
        from tiptrack import ConfigError

        raise ConfigError(f"{ds.path}: PlusServer sends no tracked tool ({', '.join(ds.sent_transforms()) or 'no transforms'})")
    text = render(ds, p, args.host)
    try:
        with open(args.out, "w" if args.force else "x", encoding="utf-8") as f:
            f.write(text)
    except FileExistsError:
        print(f"tiptrack config: {args.out} exists; pass --force to overwrite it", file=sys.stderr)
        return 2
    for n, why in p.ignored:
        _warn(f"{n} is sent but not configured: {why}")
    print(f"tiptrack config: {ds.path.name} -> {args.out} (connect {', '.join(f'{args.host}:{s.port}' for s in ds.servers)})")
    refs = {x.tracker.id: x for x in p.sensors if x.kind == "reference"}
    has_ref = bool(refs)
    for s in p.sensors:
        todo = [] if s.kind == "reference" or s.tip_offset_mm is not None else ["tip offset: calibrate pivot"]
        if s.kind == "em" and s.tracker.id not in refs and _registration(ds, s.tracker, next(iter(refs.values()), None)) is None:
            todo.append("registration: calibrate register (or handeye)" if has_ref else "registration: calibrate handeye")
        print(f"  {s.name:<14} {s.device:<26} {s.kind:<10} {s.tracker.id} ({s.tracker.type}, {_rate(s.tracker)})"
              + (f"  to measure: {', '.join(todo)}" if todo else ""))
    return 0
