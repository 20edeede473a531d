"""The tiptrack recording: JSON Lines, as ``tiptrack-sim`` writes it (crates/tiptrack-sim/src/recording.rs).

>>> rec = read("session.jsonl")                 # -> Recording
>>> rec.header.devices[0].device, len(rec.samples), len(rec.truth)
('StylusToOpticalTracker', 5213, 6001)
>>> write(rec, "copy.jsonl")                    # read(write(r)) == r
>>> rec = from_sequence(plus.read("TransformInterpolationTest.igs.mha"))
>>> rec.summary()["ProbeToTracker"]
DeviceSummary(samples=500, not_ok=1, t_first_ns=1898165100000000, t_last_ns=1898175172497000)

Line 1 is the header object (``format`` = ``tiptrack-recording``, ``version`` 1, ``scenario``,
``seed``, ``frames``, ``devices``, ``events``). Every other line is ``{"kind": "sample", …}`` or
``{"kind": "truth", …}``, samples and truth merged in time order (truth at ``t_ns`` before samples
arriving at the same instant). A sample has ``device``, ``sensor``, ``t_sensor_ns``,
``t_arrival_ns``, ``t_true_ns`` and a payload tagged by ``type``: ``pose`` (``matrix`` 4×4 row-major,
``dof``), ``position`` (``position_mm``), ``force`` (``force_n``), ``us_tip`` (``position_mm``).

Samples whose status is not OK. Version 1 of the format has no status field: a sample line is a
valid measurement, and a tracker that loses a tool says nothing (as PlusServer does). So that an
imported INVALID or MISSING frame is not lost, it is written into the header under the extra key
``not_ok_samples`` (a list of ``{device, sensor, t_sensor_ns, t_arrival_ns, t_true_ns, type,
status}``): the Rust reader ignores unknown header keys and so replays such a recording with a
gap there, while :func:`read` puts them back among the samples with their status.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from tiptrack.formats import FormatError

__all__ = [
    "FORMAT", "VERSION", "OK", "Device", "Header", "Sample", "Recording", "DeviceSummary", "read", "write",
    "from_sequence", "from_ndi", "merge", "to_sequence",
]

FORMAT = "tiptrack-recording"
VERSION = 1
OK = "OK"
NOT_OK_KEY = "not_ok_samples"
_COMMON = ("device", "sensor", "t_sensor_ns", "t_arrival_ns", "t_true_ns", "type")
_HEADER_KEYS = ("format", "version", "scenario", "seed", "frames", "devices", "events")
_EMPTY_EVENTS: dict[str, list[Any]] = {"occlusions_ns": [], "deflections": [], "contacts": [], "metal_ns": []}


@dataclass
class Device:
    """A device of the header: ``Device("StylusToTracker", "Tracker", "pose", 15.06)``."""

    device: str
    sensor: str
    type: str
    rate_hz: float


@dataclass
class Header:
    """The first line. ``scenario``, ``frames`` and ``events`` are kept as JSON values (dicts and
    lists), exactly as read; ``extra`` holds keys the format does not define (e.g. ``source``)."""

    scenario: dict[str, Any]
    seed: int
    frames: dict[str, list[list[float]]]
    devices: list[Device]
    events: dict[str, Any]
    extra: dict[str, Any] = field(default_factory=dict)
    format: str = FORMAT
    version: int = VERSION

    def frame(self, name: str) -> np.ndarray:
        """A fixed transform of the header as a 4×4 array: ``header.frame("EmTrackerToReference")``."""
        return np.array(self.frames[name], dtype=np.float64)


@dataclass
class Sample:
    """One message. ``payload`` holds the type's fields as JSON values (``{"matrix": [[…]×4], "dof": 6}``).
    A sample whose ``status`` is not OK has an empty payload (see the module docstring)."""

    device: str
    sensor: str
    t_sensor_ns: int
    t_arrival_ns: int
    t_true_ns: int
    type: str
    payload: dict[str, Any] = field(default_factory=dict)
    status: str = OK

    @property
    def matrix(self) -> np.ndarray:
        """The pose as a 4×4 array (NaN for a non-OK sample)."""
        if self.status != OK:
            return np.full((4, 4), np.nan)
        return np.array(self.payload["matrix"], dtype=np.float64)


class DeviceSummary(NamedTuple):
    samples: int
    not_ok: int
    t_first_ns: int
    t_last_ns: int


@dataclass
class Recording:
    """A whole recording: the header, samples (arrival order) and truth (time order; each a dict
    of the truth line without ``kind``, e.g. ``{"t_ns": 0, "tip_mm": [...], ...}``)."""

    header: Header
    samples: list[Sample] = field(default_factory=list)
    truth: list[dict[str, Any]] = field(default_factory=list)

    def samples_of(self, device: str) -> list[Sample]:
        return [s for s in self.samples if s.device == device]

    def summary(self) -> dict[str, DeviceSummary]:
        """Per device of the header (then any other device seen): counts and first/last sensor time."""
        out: dict[str, list[Sample]] = {d.device: [] for d in self.header.devices}
        for s in self.samples:
            out.setdefault(s.device, []).append(s)
        return {
            name: DeviceSummary(len(ss), sum(s.status != OK for s in ss), min((s.t_sensor_ns for s in ss), default=0),
                                max((s.t_sensor_ns for s in ss), default=0))
            for name, ss in out.items()
        }


# --------------------------------------------------------------------------------------------
# Reading and writing


def read(path: str | Path) -> Recording:
    """Read a recording; raises :class:`FormatError` naming the line and field of the first problem."""
    p = Path(path)
    with open(p, encoding="utf-8") as f:
        return _read_lines(f, p)


def _read_lines(lines: Iterable[str], p: Path) -> Recording:
    it = iter(lines)
    first = next(it, None)
    if first is None or not first.strip():
        raise FormatError("empty file (line 1 must be the header)", path=p, line=1)
    h = _json(first, p, 1)
    if h.get("format") != FORMAT or h.get("version") != VERSION:
        raise FormatError(f"format {h.get('format')!r} version {h.get('version')!r} (expected {FORMAT!r} version {VERSION})",
                          path=p, field="format", line=1)
    for k in _HEADER_KEYS:
        if k not in h:
            raise FormatError("header key is absent", path=p, field=k, line=1)
    try:
        devices = [Device(d["device"], d["sensor"], d["type"], float(d["rate_hz"])) for d in h["devices"]]
    except (KeyError, TypeError, ValueError) as e:
        raise FormatError(f"bad device entry ({e})", path=p, field="devices", line=1) from None
    extra = {k: v for k, v in h.items() if k not in _HEADER_KEYS}
    not_ok = extra.pop(NOT_OK_KEY, [])
    header = Header(scenario=h["scenario"], seed=_int(h, "seed", p, 1), frames=h["frames"], devices=devices,
                    events=h["events"], extra=extra)
    samples: list[Sample] = []
    truth: list[dict[str, Any]] = []
    for lineno, line in enumerate(it, start=2):
        if not line.strip():
            continue
        obj = _json(line, p, lineno)
        kind = obj.pop("kind", None)
        if kind == "sample":
            samples.append(_sample(obj, p, lineno))
        elif kind == "truth":
            if "t_ns" not in obj:
                raise FormatError("truth line has no t_ns", path=p, field="t_ns", line=lineno)
            _int(obj, "t_ns", p, lineno)
            truth.append(obj)
        else:
            raise FormatError(f"kind {kind!r} (expected 'sample' or 'truth')", path=p, field="kind", line=lineno)
    if not_ok:
        for entry in not_ok:
            status = entry.get("status") if isinstance(entry, dict) else None
            if not isinstance(status, str) or status == OK:
                raise FormatError(f"entry {entry!r} needs a status other than OK", path=p, field=NOT_OK_KEY, line=1)
            s = _sample({k: v for k, v in entry.items() if k != "status"}, p, 1)
            s.status, s.payload = status, {}
            samples.append(s)
        samples.sort(key=_order)  # stable: OK samples keep their order among themselves
    return Recording(header=header, samples=samples, truth=truth)


def _json(line: str, p: Path, lineno: int) -> dict[str, Any]:
    try:
        obj = json.loads(line)
    except json.JSONDecodeError as e:
        raise FormatError(f"not JSON: {e.msg} at column {e.colno}", path=p, line=lineno) from None
    if not isinstance(obj, dict):
        raise FormatError("a line must be a JSON object", path=p, line=lineno)
    return obj


def _int(obj: dict[str, Any], key: str, p: Path, lineno: int) -> int:
    v = obj.get(key)
    if not isinstance(v, int) or isinstance(v, bool):
        raise FormatError(f"expected an integer, got {v!r}", path=p, field=key, line=lineno)
    return v


def _sample(obj: dict[str, Any], p: Path, lineno: int) -> Sample:
    for k in _COMMON:
        if k not in obj:
            raise FormatError("sample has no such field", path=p, field=k, line=lineno)
    for k in ("device", "sensor", "type"):
        if not isinstance(obj[k], str):
            raise FormatError(f"expected a string, got {obj[k]!r}", path=p, field=k, line=lineno)
    return Sample(device=obj["device"], sensor=obj["sensor"], t_sensor_ns=_int(obj, "t_sensor_ns", p, lineno),
                  t_arrival_ns=_int(obj, "t_arrival_ns", p, lineno), t_true_ns=_int(obj, "t_true_ns", p, lineno),
                  type=obj["type"], payload={k: v for k, v in obj.items() if k not in _COMMON})


def _order(s: Sample) -> tuple[int, str, int]:
    # The simulator's order: by arrival, then device, then the sensor's own time.
    return (s.t_arrival_ns, s.device, s.t_sensor_ns)


def write(rec: Recording, path: str | Path) -> Path:
    """Write ``rec`` as JSON Lines (compact, NaN refused); returns the path."""
    p = Path(path)
    with open(p, "w", encoding="utf-8") as f:
        for line in lines(rec):
            f.write(line)
            f.write("\n")
    return p


def lines(rec: Recording) -> Iterator[str]:
    """The lines of the file, without newlines: header first, then samples and truth merged."""
    h = rec.header
    head: dict[str, Any] = {
        "format": h.format, "version": h.version, "scenario": h.scenario, "seed": h.seed, "frames": h.frames,
        "devices": [{"device": d.device, "sensor": d.sensor, "type": d.type, "rate_hz": d.rate_hz} for d in h.devices],
        "events": h.events, **h.extra,
    }
    ok = [s for s in rec.samples if s.status == OK]
    not_ok = [s for s in rec.samples if s.status != OK]
    if not_ok:
        head[NOT_OK_KEY] = [{**_common(s), "status": s.status} for s in not_ok]
    yield _dump(head)
    i = j = 0
    while i < len(ok) or j < len(rec.truth):
        if j < len(rec.truth) and (i == len(ok) or rec.truth[j]["t_ns"] <= ok[i].t_arrival_ns):
            yield _dump({"kind": "truth", **rec.truth[j]})
            j += 1
        else:
            yield _dump({"kind": "sample", **_common(ok[i]), **ok[i].payload})
            i += 1


def _common(s: Sample) -> dict[str, Any]:
    return {"device": s.device, "sensor": s.sensor, "t_sensor_ns": s.t_sensor_ns, "t_arrival_ns": s.t_arrival_ns,
            "t_true_ns": s.t_true_ns, "type": s.type}


def _dump(obj: dict[str, Any]) -> str:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError as e:
        raise ValueError(f"cannot write a non-finite number ({e}): {str(obj)[:120]}") from None


# --------------------------------------------------------------------------------------------
# Conversions from files


def _rate_hz(t_ns: np.ndarray) -> float:
    """Median rate of a stream (0 when it has fewer than two distinct times)."""
    dt = np.diff(np.sort(t_ns))
    dt = dt[dt > 0]
    return float(1e9 / np.median(dt)) if dt.size else 0.0


def _to_frame(device: str) -> str:
    """``StylusToTracker`` -> ``Tracker``: the frame (and so the tracker clock) a pose is given in."""
    _, sep, to = device.rpartition("To")
    return to if sep and to else device


def _import_header(devices: list[Device], samples: list[Sample], name: str, description: str,
                   source: dict[str, Any]) -> Header:
    ts = [s.t_sensor_ns for s in samples]
    span_s = (max(ts) - min(ts)) / 1e9 if ts else 0.0
    # Only keys the simulator's Scenario knows (it denies unknown ones and fills defaults for the rest).
    scenario = {"name": name, "description": description, "duration_s": span_s}
    return Header(scenario=scenario, seed=0, frames={}, devices=devices, events={k: [] for k in _EMPTY_EVENTS},
                  extra={"source": source})


def _pose_samples(device: str, sensor: str, t_ns: np.ndarray, mats: np.ndarray, statuses: np.ndarray) -> list[Sample]:
    out = []
    for k in range(t_ns.shape[0]):
        t = int(t_ns[k])
        st = str(statuses[k])
        payload = {"matrix": mats[k].tolist(), "dof": 6} if st == OK else {}
        # Files carry one time per frame: it is the sensor time, the arrival time and our only
        # guess at the true time (t_true_ns is required by the format; there is no ground truth).
        out.append(Sample(device, sensor, t, t, t, "pose", payload, st))
    return out


def from_sequence(seq: Any, *, sensor: str | None = None) -> Recording:
    """A recording from a PLUS :class:`~tiptrack.formats.plus.SequenceFile`.

    >>> rec = from_sequence(plus.read("EightLandmarkPointsTrackedForPhantomRegistration.igs.mha"))
    >>> [d.device for d in rec.header.devices]
    ['ReferenceToTracker', 'StylusToTracker']

    Each ``<Name>Transform`` becomes a ``pose`` device ``<Name>`` (6 DOF). ``t_sensor_ns`` is the
    file's (filtered) ``Timestamp`` and ``t_arrival_ns`` is the same: a sequence file carries no
    separate arrival time. ``t_true_ns`` is the same again (the format requires it; a file has no
    ground truth, so the recording has no truth lines). ``sensor`` defaults to the pose's target
    frame (``Tracker`` for ``StylusToTracker``): every transform of one PLUS file shares one clock.
    Frames whose status is not OK become samples with that status (see the module docstring).
    """
    t_ns = np.asarray(seq.timestamps_ns, dtype=np.int64)
    devices, samples = [], []
    for field_name, mats in seq.transforms.items():
        device = field_name[: -len("Transform")] if field_name.endswith("Transform") else field_name
        sens = sensor or _to_frame(device)
        devices.append(Device(device, sens, "pose", _rate_hz(t_ns)))
        samples += _pose_samples(device, sens, t_ns, mats, seq.statuses[field_name])
    samples.sort(key=_order)
    src = str(seq.path) if seq.path is not None else None
    stem = Path(src).name if src else "sequence"
    header = _import_header(
        devices, samples, f"import:{stem}", f"PLUS sequence file {stem} converted by tiptrack; no ground truth",
        {"format": "plus", "path": src, "n_frames": int(seq.n_frames),
         "note": "t_sensor_ns = t_arrival_ns = t_true_ns = the file's Timestamp (the file has no arrival time)"},
    )
    return Recording(header=header, samples=samples, truth=[])


def from_ndi(export: Any, *, frame_hz: float, sensor: str = "Tracker") -> Recording:
    """A recording from an NDI Track export (:class:`~tiptrack.formats.ndi.NdiExport`).

    >>> rec = from_ndi(ndi.read("session.tsv"), frame_hz=60.0)

    The export's only time is the tracker frame counter, so ``t_sensor_ns`` =
    (frame − first frame of the export) / ``frame_hz``; ``frame_hz`` is the rate of that counter,
    which depends on the tracker (ecosystem.md §5: a Polaris counter advances 3 per sample at
    ~20 Hz, i.e. 60 Hz; an Aurora 8 per sample at ~40 Hz). ``t_arrival_ns`` and ``t_true_ns`` are the
    same (no arrival time, no ground truth). Each tool becomes a ``pose`` device ``<Tool>ToTracker``.
    """
    if not (isinstance(frame_hz, (int, float)) and math.isfinite(frame_hz) and frame_hz > 0):
        raise ValueError(f"frame_hz must be a positive number, got {frame_hz!r}")
    tools = list(export.tools.values())
    firsts = [int(t.frames.min()) for t in tools if t.frames.size]
    frame0 = min(firsts) if firsts else 0
    devices, samples = [], []
    for tool in tools:
        # Integer arithmetic where possible: frame counts are exact, only the division rounds.
        t_ns = np.array([round((int(f) - frame0) * 1e9 / frame_hz) for f in tool.frames], dtype=np.int64)
        devices.append(Device(tool.device, sensor, "pose", _rate_hz(t_ns)))
        samples += _pose_samples(tool.device, sensor, t_ns, tool.matrices, tool.states)
    samples.sort(key=_order)
    src = str(export.path) if export.path is not None else None
    stem = Path(src).name if src else "export"
    header = _import_header(
        devices, samples, f"import:{stem}", f"NDI Track export {stem} converted by tiptrack; no ground truth",
        {"format": "ndi", "path": src, "n_rows": int(export.n_rows), "frame_hz": float(frame_hz), "first_frame": frame0,
         "note": "t_sensor_ns = t_arrival_ns = t_true_ns = (frame - first_frame) / frame_hz (the export has no host time)"},
    )
    return Recording(header=header, samples=samples, truth=[])


# --------------------------------------------------------------------------------------------
# Several files onto one time axis, and back out to PLUS


def merge(recs: list[Recording], clocks: list[str | None] | None = None) -> Recording:
    """Several recordings (e.g. one PLUS file per tracker, converted) as one, on one time axis.

    >>> rec = merge([from_sequence(plus.read("optical.igs.mha")), from_sequence(plus.read("em.igs.mha"))],
    ...             clocks=["optical", "em"])

    Every file's samples keep their times (``t_sensor_ns`` on that file's clock, ``t_arrival_ns``
    as the file says); ``clocks[i]``, when given, names the clock of file i (the ``sensor`` of its
    samples and devices; default: as in the file, e.g. the PLUS pose's target frame). Two files may
    not hold the same device, and their valid samples must share some time span (else the clocks
    are not one axis: a :class:`FormatError` naming both files and their spans). The header is the
    first file's with the devices of all; ``source`` lists each file's; truth lines are kept from
    the one file that has them."""
    if not recs:
        raise ValueError("merge: no recording")
    clocks = list(clocks) if clocks is not None else [None] * len(recs)
    if len(clocks) != len(recs):
        raise ValueError(f"merge: {len(clocks)} clock names for {len(recs)} files")

    def name_of(r: Recording) -> str:
        src = r.header.extra.get("source")
        path = src.get("path") if isinstance(src, dict) else None
        return str(path or r.header.scenario.get("name", "recording"))

    seen: dict[str, str] = {}
    devices: list[Device] = []
    samples: list[Sample] = []
    spans: list[tuple[str, int, int]] = []
    for r, clock in zip(recs, clocks):
        nm = name_of(r)
        for d in r.header.devices:
            if d.device in seen:
                raise FormatError(f"device {d.device!r} is in both {seen[d.device]} and this file: merge needs distinct "
                                  "device names (one file per tracker)", path=nm, field="devices")
            seen[d.device] = nm
            devices.append(Device(d.device, clock or d.sensor, d.type, d.rate_hz))
        ok = [s.t_sensor_ns for s in r.samples if s.status == OK]
        if not ok:
            raise FormatError("no valid sample (every frame's status is not OK)", path=nm)
        spans.append((nm, min(ok), max(ok)))
        for s in r.samples:
            samples.append(Sample(s.device, clock or s.sensor, s.t_sensor_ns, s.t_arrival_ns, s.t_true_ns, s.type,
                                  s.payload, s.status))
    lo, hi = max(s[1] for s in spans), min(s[2] for s in spans)
    if lo >= hi:
        raise FormatError("no common time span: " + "; ".join(f"{n} covers {a / 1e9:.3f} .. {b / 1e9:.3f} s" for n, a, b in spans)
                          + " (files on different clocks? PLUS files of one session share the host's clock)",
                          path=spans[0][0])
    samples.sort(key=_order)
    truths = [r.truth for r in recs if r.truth]
    if len(truths) > 1:
        raise ValueError("merge: more than one file has truth lines")
    h0 = recs[0].header
    extra = dict(h0.extra)
    extra["source"] = [r.header.extra.get("source", {"scenario": r.header.scenario.get("name")}) for r in recs]
    ts = [s.t_sensor_ns for s in samples]
    scenario = dict(h0.scenario)
    if "duration_s" in scenario and ts:
        scenario["duration_s"] = (max(ts) - min(ts)) / 1e9
    header = Header(scenario=scenario, seed=h0.seed, frames=dict(h0.frames), devices=devices, events=h0.events, extra=extra)
    return Recording(header=header, samples=samples, truth=truths[0] if truths else [])


def to_sequence(rec: Recording, devices: list[str]) -> Any:
    """The pose ``devices`` of a recording as one PLUS :class:`~tiptrack.formats.plus.SequenceFile`
    (one tracker's file): a frame per distinct ``t_sensor_ns`` of those devices, each device's pose
    there (status ``MISSING`` when it has no sample at that time), timestamps on the sensors' clock.

    >>> plus.write(to_sequence(read("sim.jsonl"), ["EM0ToEmTracker", "EM2ToEmTracker"]), "em.igs.mha")
    """
    from tiptrack.formats import plus

    have = {d.device: d for d in rec.header.devices}
    for d in devices:
        if d not in have:
            raise FormatError(f"no device {d!r}; the recording has: {', '.join(have) or 'none'}", field="devices")
        if have[d].type != "pose":
            raise FormatError(f"device {d!r} is of type {have[d].type!r}: a PLUS file holds poses only", field="devices")
    by = {d: [s for s in rec.samples if s.device == d] for d in devices}
    t = np.array(sorted({s.t_sensor_ns for ss in by.values() for s in ss}), dtype=np.int64)
    index = {int(v): k for k, v in enumerate(t)}
    transforms, statuses = {}, {}
    for d, ss in by.items():
        mats = np.full((t.size, 4, 4), np.nan)
        st = np.full(t.size, "MISSING", dtype=object)
        for s in ss:
            k = index[s.t_sensor_ns]
            # A simulator's lost frame is a sample of type "invalid" with its status in the payload.
            st[k] = str(s.payload.get("status", "INVALID")) if s.type == "invalid" else s.status
            if st[k] == OK:
                mats[k] = s.matrix
        transforms[f"{d}Transform"] = mats
        statuses[f"{d}Transform"] = st.astype(str)
    return plus.SequenceFile(timestamps_ns=t, transforms=transforms, statuses=statuses,
                             frame_numbers=np.arange(t.size, dtype=np.int64))
