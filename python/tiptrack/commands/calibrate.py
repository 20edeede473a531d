"""``tiptrack calibrate``: pivot, point registration, hand-eye, temporal and dwell detection on files.

    $ tiptrack calibrate pivot --input Pivot.igs.mha --tool StylusToReference
    $ tiptrack calibrate dwell --input EightLandmarkPoints...igs.mha --tool StylusToReference
    $ tiptrack calibrate register --fixed phantom.csv --moving landmarks.igs.mha:StylusToReference
    $ tiptrack calibrate handeye --input session.jsonl --tool StylusToOpticalTracker --reference StylusToEmTracker
    $ tiptrack calibrate temporal --fixed a.igs.mha:ProbeToTracker --moving b.jsonl:ProbeToEmTracker

Inputs: PLUS sequence files (.mha/.mhd/.nrrd), NDI Track exports (.tsv/.csv; time is the frame
counter over ``--frame-hz``) and tiptrack recordings (.jsonl). A transform is named as in the
file (``StylusToTracker``); ``AToB`` not in the file is composed from ``AToC`` and ``BToC``, and a
bare tool name (``Stylus``) picks the one transform ``StylusTo…``. Frames whose status is not OK
are dropped and counted. The maths is the engine's (tiptrack._tiptrack); this module only reads,
pairs and prints. ``--json`` prints one JSON object with the fields listed in docs/calibration.md.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

_PLUS = (".mha", ".mhd", ".nrrd")
_NDI = (".tsv", ".csv")
_RECORDING = (".jsonl",)


@dataclass
class Stream:
    """One pose stream of a file: (n,) int64 ns, (n, 4, 4) poses (NaN where not OK), its DOF."""

    name: str
    t_ns: np.ndarray
    poses: np.ndarray
    dof: int
    source: Path
    clock: str  # "file" (ns on the file's clock) or "frame" (NDI frame numbers, no --frame-hz)

    def valid(self) -> tuple[np.ndarray, np.ndarray, int]:
        """Times and poses of the OK frames, and how many were dropped."""
        ok = np.isfinite(self.poses[:, :3, 3]).all(axis=1)
        if self.dof == 6:
            ok &= np.isfinite(self.poses).all(axis=(1, 2))
        return self.t_ns[ok], self.poses[ok], int(np.count_nonzero(~ok))


# --------------------------------------------------------------------------------------------
# Reading


def _all_streams(path: Path, frame_hz: float | None) -> dict[str, Stream]:
    from tiptrack.formats import ndi, plus, recording

    name = path.name.lower()
    if name.endswith(_PLUS):
        seq = plus.read(path)
        t = np.asarray(seq.timestamps_ns, dtype=np.int64)
        return {n.removesuffix("Transform"): Stream(n.removesuffix("Transform"), t, m, 6, path, "file") for n, m in seq.transforms.items()}
    if name.endswith(_NDI):
        exp = ndi.read(path)
        out = {}
        for tool in exp.tools.values():
            if frame_hz is None:
                t, clock = tool.frames.astype(np.int64), "frame"
            else:
                t, clock = np.array([round(int(f) * 1e9 / frame_hz) for f in tool.frames], dtype=np.int64), "file"
            out[tool.device] = Stream(tool.device, t, tool.matrices, 6, path, clock)
        return out
    if name.endswith(_RECORDING):
        return recording_streams(recording.read(path), path)
    raise ValueError(f"cannot tell the format of {path}: expected a PLUS sequence file ({', '.join(_PLUS)}), "
                     f"an NDI Track export ({', '.join(_NDI)}) or a tiptrack recording (.jsonl)")


def recording_streams(rec: Any, path: Path) -> dict[str, Stream]:
    """The pose and position streams of a tiptrack recording (each device's samples by sensor time)."""
    from tiptrack.formats import recording

    by: dict[str, list[Any]] = {}
    for s in rec.samples:
        if s.type in ("pose", "position"):
            by.setdefault(s.device, []).append(s)
    out = {}
    for dev, ss in by.items():
        ss.sort(key=lambda s: s.t_sensor_ns)
        mats = np.full((len(ss), 4, 4), np.nan)
        for k, s in enumerate(ss):
            if s.status != recording.OK:
                continue
            if s.type == "pose":
                mats[k] = s.matrix
            else:  # a 3-DoF coil: its position, no orientation
                mats[k] = np.eye(4)
                mats[k, :3, 3] = s.payload["position_mm"]
        dof = 6 if all(s.type == "pose" and s.payload.get("dof", 6) == 6 for s in ss if s.status == recording.OK) else 3
        out[dev] = Stream(dev, np.array([s.t_sensor_ns for s in ss], dtype=np.int64), mats, dof, path, "file")
    return out


def relative(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """B⁻¹A for (n, 4, 4) stacks, B inverted as a rigid transform [R' −R't]. Tracker matrices are
    off SO(3) by ~5e-4 (PLUS files); their general inverse carries that error into every pose,
    which moves the tip of the PLUS landmark recording by 2 mm and its phantom faces from 133 to
    136.5 mm apart, while the rigid inverse keeps the phantom's geometry. The tolerance is the
    engine's for calibration poses (1e-2), which checks them next anyway."""
    import tiptrack as tt

    return tt.rigid_inverse(b, atol=1e-2) @ a


def pair(a: Stream, b: Stream, max_dt_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Valid samples of a and b nearest in time (|Δt| ≤ max_dt_ns): times of a, poses of a, poses of b."""
    ta, pa, _ = a.valid()
    tb, pb, _ = b.valid()
    if tb.size == 0 or ta.size == 0:
        return ta[:0], pa[:0], pb[:0]
    j = np.clip(np.searchsorted(tb, ta), 1, tb.size - 1) if tb.size > 1 else np.zeros(ta.size, dtype=int)
    if tb.size > 1:
        j = np.where(np.abs(tb[j - 1] - ta) <= np.abs(tb[j] - ta), j - 1, j)
    keep = np.abs(tb[j] - ta) <= max_dt_ns
    return ta[keep], pa[keep], pb[j[keep]]


def _log_so3(r: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations -> (n, 3) rotation vectors."""
    c = np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    th = np.arccos(c)
    v = np.stack([r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], axis=1)
    s = np.where(th > 1e-9, th / (2 * np.sin(np.maximum(th, 1e-12))), 0.5)
    return v * s[:, None]


def _exp_so3(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w, axis=1)
    k = np.where(th[:, None] > 1e-12, w / np.maximum(th, 1e-12)[:, None], 0.0)
    kx = np.zeros((w.shape[0], 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3)[None] + s * kx + (1 - c) * (kx @ kx)


def pair_interpolated(a: Stream, b: Stream, offset_ns: int, max_gap_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Valid samples of a, and b's pose at each of their times: b's stamps minus ``offset_ns``
    (b's clock − a's, as ``calibrate temporal`` finds it), b interpolated between its two valid
    neighbours (position linear, rotation along the geodesic) when they are at most
    ``max_gap_ns`` apart. Returns times of a, poses of a, poses of b."""
    ta, pa, _ = a.valid()
    tb, pb, _ = b.valid()
    tb = tb - offset_ns
    if tb.size < 2 or ta.size == 0:
        return ta[:0], pa[:0], pb[:0]
    j = np.searchsorted(tb, ta)
    keep = (j > 0) & (j < tb.size)
    j = np.clip(j, 1, tb.size - 1)
    gap = tb[j] - tb[j - 1]
    keep &= (gap > 0) & (gap <= max_gap_ns)
    ta, pa, j, gap = ta[keep], pa[keep], j[keep], gap[keep]
    w = (ta - tb[j - 1]) / gap
    b0, b1 = pb[j - 1], pb[j]
    out = np.repeat(np.eye(4)[None], ta.size, axis=0)
    out[:, :3, 3] = b0[:, :3, 3] + (b1[:, :3, 3] - b0[:, :3, 3]) * w[:, None]
    r0 = b0[:, :3, :3]
    d = _log_so3(np.transpose(r0, (0, 2, 1)) @ b1[:, :3, :3])
    out[:, :3, :3] = r0 @ _exp_so3(d * w[:, None])
    return ta, pa, out


def stream(path: Path, name: str, frame_hz: float | None = None, max_dt_ns: int = 0) -> Stream:
    """The stream ``name`` of a file: as stored, composed (AToB from AToC, BToC), or by tool name."""
    import tiptrack as tt

    all_ = _all_streams(path, frame_hz)
    key = name.removesuffix("Transform")
    if key in all_:
        return all_[key]
    a, sep, b = key.partition("To")
    if sep:
        for c_name, ac in all_.items():
            c = c_name.partition("To")[2]
            if c_name.partition("To")[0] == a and f"{b}To{c}" in all_:
                bc = all_[f"{b}To{c}"]
                t, m_ac, m_bc = pair(ac, bc, max_dt_ns)
                composed = relative(m_bc, m_ac)
                return Stream(key, t, composed, min(ac.dof, bc.dof), path, ac.clock)
    starts = [n for n in all_ if n.startswith(f"{key}To")]
    if len(starts) == 1:
        return all_[starts[0]]
    raise tt.InvalidInputError(f"{path.name}: no transform {name!r}; the file has: {', '.join(all_) or 'none'}"
                               + (f" (several start with {key}To: name one)" if starts else ""))


def _file_name(spec: str) -> tuple[Path, str]:
    """``FILE:NAME`` → (FILE, NAME); the name is after the last colon."""
    path, sep, name = spec.rpartition(":")
    if not sep or not path or not name:
        raise ValueError(f"expected FILE:NAME (e.g. session.igs.mha:StylusToTracker), got {spec!r}")
    return Path(path), name


def _tracked(args: argparse.Namespace, path: Path, tool: str) -> tuple[Stream, np.ndarray, np.ndarray, int]:
    """The tool's valid poses (relative to --reference when given) with their times and the dropped count."""
    s = stream(path, tool, args.frame_hz, _ms(args))
    ref = getattr(args, "reference", None)
    if ref:
        r = stream(path, ref, args.frame_hz)
        t, a, b = pair(s, r, _ms(args))
        t, p, dropped = t, relative(b, a), s.t_ns.size - t.size
    else:
        t, p, dropped = s.valid()
    # --start-s / --end-s: a time window, in seconds from the stream's first frame.
    t0 = int(s.t_ns[0]) if s.t_ns.size else 0
    keep = np.ones(t.size, dtype=bool)
    if args.start_s is not None:
        keep &= t - t0 >= round(args.start_s * 1e9)
    if args.end_s is not None:
        keep &= t - t0 <= round(args.end_s * 1e9)
    return s, t[keep], p[keep], dropped


def _ms(args: argparse.Namespace) -> int:
    return int(round(getattr(args, "max_dt_ms", 0.0) * 1e6))


def _need_time(s: Stream, what: str) -> None:
    if s.clock == "frame":
        raise ValueError(f"{what} needs time: {s.source.name} is an NDI export whose only clock is the frame counter; "
                         "pass --frame-hz (e.g. 60 for a Polaris)")


# --------------------------------------------------------------------------------------------
# Output


def _vec(v: Any) -> list[float]:
    return [float(x) for x in np.asarray(v).ravel()]


def _mat(m: Any) -> list[list[float]]:
    return [[float(x) for x in row] for row in np.asarray(m)]


def _emit(args: argparse.Namespace, out: dict[str, Any], lines: list[str]) -> int:
    if args.json:
        json.dump(out, sys.stdout, indent=2, allow_nan=True)
        sys.stdout.write("\n")
    else:
        print("\n".join(lines))
    return 0


def _xyz(v: Any, unit: str = "mm", digits: int = 3) -> str:
    x, y, z = _vec(v)
    return f"({x:.{digits}f}, {y:.{digits}f}, {z:.{digits}f}) {unit}"


def _matrix_lines(m: Any) -> list[str]:
    return ["    " + " ".join(f"{x:12.6f}" for x in row) for row in np.asarray(m)]


# --------------------------------------------------------------------------------------------
# Subcommands


# Is it one pivot, and is its stated σ honest?

# The most a tip that rests in one divot strays: the tracker's own error at the tip (NDI
# specifies 0.25 mm RMS for the Polaris Spectra, 0.48 / 0.70 mm RMS for 6- / 5-DoF Aurora coils
# in the planar field) plus the tip's play in its divot, a fraction of a mm. 2 mm is about 3×
# the worst of those: an RMS residual above it, or pivot points surely that far apart, are not
# one pivot.
DEFAULT_TOLERANCE_MM = 2.0
# Repeated pivots (rocked dwells, time segments) are fitted down to this rocking. Each is judged
# against its own covariance, which widens as its rotation shrinks, so less rocking costs the
# tests power, not validity; 5° is the dwell detector's own floor for a rocked touch.
PART_MIN_ROTATION_DEG = 5.0
# One-sided level of the χ² tests: with an honest σ on independent pivots, one warning in 1000.
CHI2_LEVEL = 0.999
NOT_ONE_PIVOT_HINT = ("use `tiptrack calibrate dwell` for landmark touches (it finds each rocked touch), "
                      "or --start-s/--end-s to keep the frames of one pivot")


@dataclass
class Check:
    """One sanity check of a pivot: verdict "ok", "warn" (refused with --strict), "fail"
    (refused) or "n/a"; one line of figures; the reason a refusal gives; the figures for JSON."""

    name: str
    verdict: str
    text: str
    reason: str = ""
    figures: dict[str, float] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        return {"name": self.name, "verdict": self.verdict, "text": self.text, **self.figures}


def spread_chi2(values: list[np.ndarray], covs: list[np.ndarray]) -> tuple[float, int]:
    """Σ (v_k − v̄)' C_k⁻¹ (v_k − v̄) about the weighted mean v̄ of K repeated 3-vector estimates,
    and its dof 3(K − 1): χ²-distributed when the estimates are independent and their stated
    covariances C_k honest."""
    w = [np.linalg.inv(c) for c in covs]
    mean = np.linalg.solve(sum(w), sum(wk @ v for wk, v in zip(w, values)))
    return float(sum((v - mean) @ wk @ (v - mean) for v, wk in zip(values, w))), 3 * (len(values) - 1)


def largest_move(points: list[np.ndarray], covs: list[np.ndarray]) -> tuple[float, float]:
    """The largest distance between two of the points, and the largest lower 3σ bound on one
    (|Δ| − 3σ along Δ, σ² = u'(C_j + C_k)u): how far apart two of them surely are."""
    apart, surely = 0.0, 0.0
    for j in range(len(points)):
        for k in range(j + 1, len(points)):
            d = points[k] - points[j]
            dist = float(np.linalg.norm(d))
            u = d / dist if dist > 0 else d
            apart = max(apart, dist)
            surely = max(surely, dist - 3.0 * float(np.sqrt(max(u @ (covs[j] + covs[k]) @ u, 0.0))))
    return apart, surely


def repeated_pivots(args: argparse.Namespace, s: Stream, t: np.ndarray, poses: np.ndarray) -> tuple[str, int, list[Any]]:
    """Independent pivots of the same tool inside the input: one per rocked dwell when the
    engine's dwell detector finds two or more (landmark touches, a divot visited twice), else one
    per time segment (``--segments``, equal numbers of poses). Returns what they are, how many
    parts there were, and the fits of those the engine accepts."""
    import tiptrack as tt

    parts: list[np.ndarray] = []
    kind = "per-segment"
    if s.clock == "file" and t.size:
        try:
            _, dwells = tt.detect_pivot_dwells(t, poses, min_rotation_deg=PART_MIN_ROTATION_DEG)
        except tt.TiptrackError:
            dwells = []
        rocked = [np.arange(d.first, d.last + 1) for d in dwells if d.rotation_deg >= PART_MIN_ROTATION_DEG]
        if len(rocked) >= 2:
            parts, kind = rocked, "per-dwell"
    if not parts:
        parts = np.array_split(np.arange(t.size), args.segments)
    fits = []
    for idx in parts:
        try:
            fits.append(tt.pivot_calibration(poses[idx], args.method, min_rotation_deg=PART_MIN_ROTATION_DEG,
                                             ransac_threshold_mm=args.ransac_threshold_mm))
        except tt.TiptrackError:
            pass  # too little rocking, or too few poses, in this part: it cannot take part
    return kind, len(parts), fits


def _chi2_text(chi2: float, limit: float, dof: int) -> str:
    return f"χ² {chi2:.1f} {'>' if chi2 > limit else '≤'} {limit:.1f} (its {CHI2_LEVEL:.1%} point, dof {dof})"


def pivot_checks(args: argparse.Namespace, r: Any, kind: str, n_parts: int, fits: list[Any]) -> list[Check]:
    """RMS residual, rotation spread, one pivot point across the repeated pivots, and the stated
    σ of the tip offset against their scatter."""
    import tiptrack as tt

    tol = args.tolerance_mm
    rms_ok = r.rms_mm <= tol
    checks = [Check("rms", "ok" if rms_ok else "fail", f"RMS residual {r.rms_mm:.3f} mm {'≤' if rms_ok else '>'} {tol:g} mm",
                    "" if rms_ok else f"RMS residual {r.rms_mm:.1f} mm > {tol:g} mm", {"rms_mm": r.rms_mm, "limit_mm": tol}),
                # The engine has refused less rocking than --min-rotation-deg about two axes already.
                Check("rotation", "ok", f"rotation spread {r.rotation_spread_deg[0]:.1f}° / {r.rotation_spread_deg[1]:.1f}° "
                                        f"≥ {args.min_rotation_deg:g}° about two axes")]
    what = f"{len(fits)} {kind} pivots" + (f" (of {n_parts}; the rest rock too little)" if len(fits) < n_parts else "")
    covs_ok = all(np.linalg.eigvalsh(c).min() > 0 for f in fits for c in (f.tip_offset_cov, f.pivot_point_cov))
    if len(fits) < 2 or not covs_ok:
        why = "fewer than two" if len(fits) < 2 else "a fit without residual (noise-free data)"
        return checks + [Check(n, "n/a", f"{label}: {what}: {why}, not testable")
                         for n, label in (("pivot_point", "pivot point"), ("sigma", "stated σ"))]

    pts, pcov = [f.pivot_point for f in fits], [f.pivot_point_cov for f in fits]
    chi2, dof = spread_chi2(pts, pcov)
    limit = tt.chi2_quantile(CHI2_LEVEL, dof)
    apart, surely = largest_move(pts, pcov)
    stat = _chi2_text(chi2, limit, dof)
    # Several places (or a drift) when the points differ beyond their σ *and* surely by more than
    # one divot allows; beyond their σ only, the pivot point creeps or its σ is optimistic.
    verdict = "fail" if chi2 > limit and surely > tol else "warn" if chi2 > limit else "ok"
    reason = {"fail": f"the pivot point is not one point: {what} up to {apart:.1f} mm apart",
              "warn": f"the pivot point moves beyond its stated σ across {what}, {stat}"}.get(verdict, "")
    checks.append(Check("pivot_point", verdict, f"pivot point: {what} up to {apart:.2f} mm apart (≥ {surely:.2f} mm at 3σ), {stat}",
                        reason, {"pivots": len(fits), "chi2": chi2, "dof": dof, "limit": limit, "apart_mm": apart,
                                 "apart_3sigma_mm": surely}))

    chi2, dof = spread_chi2([f.tip_offset for f in fits], [f.tip_offset_cov for f in fits])
    ratio = float(np.sqrt(chi2 / dof))
    stat = _chi2_text(chi2, limit, dof)
    verdict = "warn" if chi2 > limit else "ok"
    checks.append(Check("sigma", verdict, f"stated σ: the tip offsets of {what} scatter {ratio:.2f}× their stated σ, {stat}",
                        f"the stated σ is {ratio:.1f}× too small for the scatter of {what}, {stat}" if verdict == "warn" else "",
                        {"pivots": len(fits), "chi2": chi2, "dof": dof, "limit": limit, "ratio": ratio}))
    return checks


# Where a pivot's result goes: tiptrack.toml and a PLUS transform.


def _toml_line(line: str) -> tuple[int, int]:
    """Bracket depth change of one TOML line outside strings and comments, and where its comment starts."""
    depth, quote, k = 0, "", 0
    while k < len(line):
        ch = line[k]
        if quote:
            if ch == "\\" and quote == '"':
                k += 1
            elif ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            return depth, k
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        k += 1
    return depth, len(line.rstrip("\r\n"))


def set_sensor_key(text: str, index: int, key: str, value: str) -> str | None:
    """``text`` with ``key = value`` (``value`` may end in a comment) in its ``index``-th
    ``[[sensors]]`` table: the key's lines replaced, comment and all (it spoke of the old value),
    or the key added after the table's ``name``. None when the file is not laid out so (the
    caller then says to edit it by hand)."""
    import re

    lines = text.splitlines(keepends=True)
    depth, seen, inside = 0, -1, False
    name_at = start = end = None
    for i, line in enumerate(lines):
        delta, cut = _toml_line(line)
        code = line[:cut].strip()
        if depth == 0 and code.startswith("["):
            seen += re.fullmatch(r"\[\[\s*sensors\s*\]\]", code) is not None
            inside = seen == index and re.fullmatch(r"\[\[\s*sensors\s*\]\]", code) is not None
        elif depth == 0 and inside:
            if re.match(rf"{key}\s*=", code):
                start = i
            elif name_at is None and re.match(r"name\s*=", code):
                name_at = i
        depth += delta
        if start is not None and end is None and depth == 0:
            end = i
    eol = "\r\n" if "\r\n" in text else "\n"
    if start is not None and end is not None:
        indent = lines[start][: len(lines[start]) - len(lines[start].lstrip())]
        lines[start:end + 1] = [f"{indent}{key} = {value}{eol}"]
    elif name_at is not None and _toml_line(lines[name_at])[0] == 0:
        indent = lines[name_at][: len(lines[name_at]) - len(lines[name_at].lstrip())]
        if not lines[name_at].endswith(("\n", "\r")):
            lines[name_at] += eol
        lines.insert(name_at + 1, f"{indent}{key} = {value}{eol}")
    else:
        return None
    return "".join(lines)


def _toml_loads(text: str) -> dict[str, Any]:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10: the same parser as the tomli package
        import tomli as tomllib  # type: ignore[no-redef,import-not-found]
    return tomllib.loads(text)


def _read_toml(path: Path) -> tuple[str, dict[str, Any]]:
    import tiptrack as tt

    try:
        text = path.read_text()
        return text, _toml_loads(text)
    except OSError as e:
        raise tt.ConfigError(f"--write-config {path}: cannot read it ({e.strerror})") from None
    except ValueError as e:  # TOMLDecodeError
        raise tt.ConfigError(f"--write-config {path}: not valid TOML ({e})") from None


def sensor_index(path: Path, sensor: str) -> int:
    """Which ``[[sensors]]`` entry of ``path`` is named ``sensor``; a ConfigError naming both if none is."""
    import tiptrack as tt

    _, tree = _read_toml(path)
    names = [str(x.get("name")) for x in tree.get("sensors", []) if isinstance(x, dict)]
    if sensor not in names:
        raise tt.ConfigError(f"--write-config {path}: no sensor named {sensor!r} (its [[sensors]] are: {', '.join(names) or 'none'})")
    return names.index(sensor)


def write_tip_offset(path: Path, sensor: str, tip: Any, note: str, sd_mm: float | None = None) -> None:
    """Set ``tip_offset_mm`` of the sensor named ``sensor`` in the tiptrack.toml ``path``, with
    ``note`` as its comment, every other line as it was (and ``tip_offset_sd_mm``, the calibration's
    σ per axis, when ``sd_mm`` is given: the estimator's outputs carry it). The edited text must read
    back to the old tree with only those keys changed, or nothing is written."""
    import copy

    from tiptrack.formats.toml_out import _scalar

    k = sensor_index(path, sensor)
    text, tree = _read_toml(path)
    value = [float(v) for v in np.asarray(tip).ravel()]
    new = set_sensor_key(text, k, "tip_offset_mm", f"{_scalar(value)}  # {note}")
    want = copy.deepcopy(tree)
    want["sensors"][k]["tip_offset_mm"] = value
    by_hand = f"tip_offset_mm = {_scalar(value)}"
    if sd_mm is not None and new is not None:
        new = set_sensor_key(new, k, "tip_offset_sd_mm", f"{_scalar(float(sd_mm))}  # its σ per axis (RMS of the three)")
        want["sensors"][k]["tip_offset_sd_mm"] = float(sd_mm)
        by_hand += f", tip_offset_sd_mm = {_scalar(float(sd_mm))}"
    _replace_checked(path, new, want, f"cannot edit sensor {sensor!r} here (not a [[sensors]] table with a name line); "
                                      f"set it by hand: {by_hand}")


def _replace_checked(path: Path, new: str | None, want: dict[str, Any], why: str) -> None:
    """Write ``new`` over ``path`` if it reads back to ``want``; otherwise a ConfigError with ``why``
    and nothing written."""
    import os

    import tiptrack as tt

    if new is None or _toml_loads(new) != want:
        raise tt.ConfigError(f"--write-config {path}: {why}")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(new)
    os.replace(tmp, path)  # whole or not at all


def clock_search_sd_ms(uncertainty_s: float, most_ms: float = 1000.0) -> float:
    """The online clock search's 1σ around a temporal calibration's offset: 3 times its σ, at
    least 5 ms, at most ``most_ms``."""
    return min(most_ms, max(5.0, 3e3 * uncertainty_s))


def write_clock_start(path: Path, sensor: str, offset_ms: float, sd_ms: float, note: str) -> None:
    """Start the online clock of the sensor named ``sensor`` in the tiptrack.toml ``path`` at a
    temporal calibration: ``clock = "online"``, ``clock_offset_ms`` and ``clock_offset_sd_ms``
    (docs/serve.md **Clocks**), every other line as it was; the edited text must read back to the
    old tree with only those keys changed, or nothing is written. A ``clock_drift_ppm`` there is
    refused (the drift is found live)."""
    keys = {"clock": ("online", "found live"), "clock_offset_ms": (float(offset_ms), note),
            "clock_offset_sd_ms": (float(sd_ms), "where the online search starts, and its 1σ")}
    drift = "clock_drift_ppm" in _read_toml(path)[1]["sensors"][sensor_index(path, sensor)]
    write_sensor_keys(path, sensor, keys, refuse=drift, why=", or a clock_drift_ppm to remove")


def plus_tool_name(stream_name: str) -> str:
    """``Stylus`` of ``StylusToReference``: the name before the first ``To`` that starts a word."""
    import re

    m = re.match(r"(.+?)To(?=[A-Z0-9_])", stream_name)
    return m.group(1) if m else stream_name


def write_plus_transform(path: Path, frm: str, to: str, matrix: Any, error_mm: float) -> None:
    """A ``<Transform From To Matrix Error Date>`` in ``<PlusConfiguration><CoordinateDefinitions>``,
    as PLUS's fCal records a pivot calibration (Error: the RMS residual, mm; Date: MMDDYY_HHMMSS).
    An existing PLUS configuration (a device-set file) is updated in place: that From/To replaced
    or added, everything else kept; a new file holds just this element."""
    import os
    import xml.etree.ElementTree as ET

    import tiptrack as tt

    if path.exists():
        try:
            root = ET.parse(path, parser=ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))).getroot()
        except ET.ParseError as e:
            raise tt.ConfigError(f"--plus-out {path}: exists but is not XML ({e})") from None
        if root.tag != "PlusConfiguration":
            raise tt.ConfigError(f"--plus-out {path}: exists but its root is <{root.tag}>, not <PlusConfiguration>")
    else:
        root = ET.Element("PlusConfiguration")
    defs = root.find("CoordinateDefinitions")
    if defs is None:
        defs = ET.SubElement(root, "CoordinateDefinitions")
    el = next((e for e in defs.findall("Transform") if e.get("From") == frm and e.get("To") == to), None)
    if el is None:
        el = ET.SubElement(defs, "Transform")
    el.attrib.update({"From": frm, "To": to, "Matrix": " ".join(repr(float(v)) for v in np.asarray(matrix).ravel()),
                      "Error": repr(float(error_mm)), "Date": datetime.datetime.now().strftime("%m%d%y_%H%M%S")})
    ET.indent(root, space="  ")
    tmp = path.with_name(path.name + ".tmp")
    ET.ElementTree(root).write(tmp, encoding="utf-8", xml_declaration=True)
    os.replace(tmp, path)


def _pivot(args: argparse.Namespace) -> int:
    import tiptrack as tt

    if args.segments < 2 or not args.tolerance_mm > 0:
        raise ValueError(f"--segments takes 2 or more (got {args.segments}), --tolerance-mm a length > 0 (got {args.tolerance_mm:g})")
    if (args.write_config is None) != (args.sensor is None):
        raise ValueError("--write-config FILE and --sensor NAME go together: the sensor of FILE whose tip_offset_mm to set")
    if args.write_config is not None:
        sensor_index(args.write_config, args.sensor)  # a wrong file or name is said before the work, not after
    s, t, poses, dropped = _tracked(args, args.input, args.tool)
    try:
        r = tt.pivot_calibration(poses, args.method, min_rotation_deg=args.min_rotation_deg,
                                 ransac_threshold_mm=args.ransac_threshold_mm)
    except tt.CalibrationError as e:
        if "rotation" not in str(e):
            raise
        raise tt.CalibrationError(f"{e}; a pivot rocks the tool about its resting tip: {NOT_ONE_PIVOT_HINT}") from None
    checks = pivot_checks(args, r, *repeated_pivots(args, s, t, poses))
    fails = [c.reason for c in checks if c.verdict == "fail"]
    warns = [c.reason for c in checks if c.verdict == "warn"]
    refused = (f"pivot: not one pivot ({'; '.join(fails)}): {NOT_ONE_PIVOT_HINT}" if fails else
               f"pivot: --strict: {'; '.join(warns)}" if warns and args.strict else None)

    tip_sd, piv_sd = np.sqrt(np.diag(r.tip_offset_cov)), np.sqrt(np.diag(r.pivot_point_cov))
    frame = f"{s.name}" + (f" relative to {args.reference}" if args.reference else "")
    head = [f"tiptrack calibrate pivot: {args.input.name}, {frame}, method {args.method}",
            f"  poses        {len(r.inliers)} used of {poses.shape[0]} valid ({dropped} not OK dropped), "
            f"rotation spread {r.rotation_spread_deg[0]:.1f}° / {r.rotation_spread_deg[1]:.1f}°"]
    result = [f"  tip offset   {_xyz(r.tip_offset)}  ± {_xyz(tip_sd)} (1σ), |tip| = {np.linalg.norm(r.tip_offset):.3f} mm",
              f"  pivot point  {_xyz(r.pivot_point)}  ± {_xyz(piv_sd)} (1σ)",
              f"  RMS error    {r.rms_mm:.3f} mm (3-D tip scatter; {r.rms_component_mm:.3f} mm per coordinate)"]
    if r.correlation_inflation > 1.0:
        result.append(f"  σ widened    ×{np.sqrt(r.correlation_inflation):.2f}: consecutive residuals correlate "
                      f"(lag-1 ρ = {r.residual_lag1:.2f}), so the poses count for fewer")
    report = [f"  checks       one pivot? (--tolerance-mm {args.tolerance_mm:g})",
              *(f"    {c.verdict.upper() if c.verdict in ('warn', 'fail') else c.verdict:<5} {c.text}" for c in checks)]
    out: dict[str, Any] = {
        "rms_mm": r.rms_mm, "rms_component_mm": r.rms_component_mm, "method": args.method, "poses_used": len(r.inliers),
        "residual_lag1": r.residual_lag1, "correlation_inflation": r.correlation_inflation,
        "poses_valid": int(poses.shape[0]), "poses_dropped": dropped, "rotation_spread_deg": list(r.rotation_spread_deg),
        "checks": [c.as_json() for c in checks], "refused": refused, "warnings": warns,
    }
    if refused is not None:  # no tip offset to copy from a refused calibration, and nothing written
        _emit(args, out, head + report)
        raise tt.CalibrationError(refused)
    out |= {"tip_offset_mm": _vec(r.tip_offset), "pivot_point_mm": _vec(r.pivot_point),
            "tip_offset_sd_mm": _vec(tip_sd), "pivot_point_sd_mm": _vec(piv_sd),
            "tip_offset_cov_mm2": _mat(r.tip_offset_cov), "pivot_point_cov_mm2": _mat(r.pivot_point_cov),
            "tip_to_tool": _mat(r.tip_to_tool())}
    written = []
    if args.write_config is not None:
        note = f"tiptrack calibrate pivot, {args.input.name}, RMS {r.rms_mm:.3f} mm, {datetime.date.today().isoformat()}"
        sd = float(np.sqrt(np.mean(np.square(tip_sd))))
        write_tip_offset(args.write_config, args.sensor, r.tip_offset, note, sd)
        written.append(f"  written      tip_offset_mm and tip_offset_sd_mm ({sd:.3f}) of sensor {args.sensor!r} in {args.write_config}")
    if args.plus_out is not None:
        tool = plus_tool_name(s.name)
        frm, to = args.plus_from or f"{tool}Tip", args.plus_to or tool
        write_plus_transform(args.plus_out, frm, to, r.tip_to_tool(), r.rms_mm)
        written.append(f"  written      {frm}To{to} (PLUS <Transform From={frm!r} To={to!r}>) in {args.plus_out}")
    for w in warns:
        print(f"tiptrack calibrate pivot: WARNING: {w} (--strict refuses)", file=sys.stderr)
    return _emit(args, out, head + result + report + written)


def _dwells(args: argparse.Namespace, path: Path, tool: str) -> tuple[Stream, np.ndarray | None, list[Any], int]:
    import tiptrack as tt

    s, t, poses, dropped = _tracked(args, path, tool)
    _need_time(s, "dwell detection")
    kw = {"radius_mm": args.radius_mm, "min_duration_ns": int(round(args.min_duration_s * 1e9))}
    if args.tip is not None:
        tip = np.array([float(x) for x in args.tip.split(",")])
        return s, tip, tt.detect_dwells(t, poses, tip_offset=tip, **kw), dropped
    est_tip, d = tt.detect_pivot_dwells(t, poses, min_rotation_deg=args.min_rotation_deg, **kw)
    return s, est_tip, d, dropped


def _landmarks(args: argparse.Namespace, tip: np.ndarray | None, dwells: list[Any]) -> list[Any]:
    """The pivoted touches (rocked by ≥ --min-rotation-deg) when there are any: a stylus lying still
    is not a landmark; every dwell when none pivots (a stylus held still on each landmark)."""
    pivoted = [d for d in dwells if d.rotation_deg >= args.min_rotation_deg]
    return pivoted if pivoted else list(dwells)


def _dwell(args: argparse.Namespace) -> int:
    s, tip, dwells, dropped = _dwells(args, args.input, args.tool)
    marks = _landmarks(args, tip, dwells)
    t0 = int(s.t_ns[0]) if s.t_ns.size else 0
    rows = [{
        "start_s": (d.start_ns - t0) / 1e9, "end_s": (d.end_ns - t0) / 1e9, "position_mm": _vec(d.position),
        "rms_mm": d.rms_mm, "samples": d.samples, "rotation_deg": d.rotation_deg, "landmark": any(d is m for m in marks),
    } for d in dwells]
    out = {"tip_offset_mm": None if tip is None else _vec(tip), "landmarks": sum(r["landmark"] for r in rows),
           "dwells": rows, "poses_dropped": dropped}
    frame = s.name + (f" relative to {args.reference}" if args.reference else "")
    how = ("tip given" if args.tip is not None else
           "tip from the pivoting windows" if tip is not None else "no pivoting found: tool origin")
    lines = [f"tiptrack calibrate dwell: {args.input.name}, {frame}, {len(dwells)} dwells, {out['landmarks']} landmarks ({how})"]
    if tip is not None:
        lines.append(f"  tip offset {_xyz(tip, digits=2)}, |tip| = {np.linalg.norm(tip):.2f} mm")
    lines.append(f"  {'#':>2} {'start s':>8} {'end s':>8}  {'x mm':>9} {'y mm':>9} {'z mm':>9}  {'rms mm':>6} {'n':>4} {'rot °':>6}  kind")
    k = 0
    for r in rows:
        k += r["landmark"]
        x, y, z = r["position_mm"]
        lines.append(f"  {k if r['landmark'] else '-':>2} {r['start_s']:8.2f} {r['end_s']:8.2f}  {x:9.2f} {y:9.2f} {z:9.2f}  "
                     f"{r['rms_mm']:6.2f} {r['samples']:4d} {r['rotation_deg']:6.1f}  {'landmark' if r['landmark'] else 'still'}")
    if args.csv:
        np.savetxt(args.csv, np.array([r["position_mm"] for r in rows if r["landmark"]]).reshape(-1, 3), fmt="%.4f",
                   delimiter=",", header="x_mm,y_mm,z_mm", comments="")
        lines.append(f"  landmarks written to {args.csv}")
    return _emit(args, out, lines)


def read_points(spec: str, args: argparse.Namespace) -> tuple[np.ndarray, str]:
    """Points from ``FILE`` (CSV or whitespace text, x y z per row; '#' comments and a header
    row allowed) or ``FILE:NAME`` (a tracked file: the landmark dwells of that transform)."""
    p = Path(spec)
    if not p.exists() and ":" in spec:
        path, name = _file_name(spec)
        s, tip, dwells, _ = _dwells(args, path, name)
        marks = _landmarks(args, tip, dwells)
        return np.array([d.position for d in marks]).reshape(-1, 3), f"{path.name}:{s.name}, {len(marks)} landmark dwells"
    rows: list[list[float]] = []
    for i, line in enumerate(p.read_text().splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        cells = line.replace(",", " ").split()
        try:
            vals = [float(c) for c in cells]
        except ValueError:
            if not rows:  # a header row
                continue
            raise ValueError(f"{p}:{i}: expected three numbers x y z, got {line!r}") from None
        if len(vals) != 3:
            raise ValueError(f"{p}:{i}: expected three numbers x y z, got {len(vals)}")
        rows.append(vals)
    return np.array(rows, dtype=float).reshape(-1, 3), f"{p.name}, {len(rows)} points"


def _register(args: argparse.Namespace) -> int:
    import tiptrack as tt

    fixed, fdesc = read_points(args.fixed, args)
    moving, mdesc = read_points(args.moving, args)
    if fixed.shape[0] != moving.shape[0]:
        raise ValueError(f"fixed has {fixed.shape[0]} points but moving has {moving.shape[0]}; they are paired in order")
    reg = tt.register_points(fixed, moving, scale=args.scale)
    out: dict[str, Any] = {"matrix": _mat(reg.matrix), "fre_mm": reg.fre_mm, "n_points": int(fixed.shape[0]), "scale": reg.scale,
                           "residuals_mm": _vec(np.linalg.norm(reg.apply(moving) - fixed, axis=1))}
    lines = [f"tiptrack calibrate register: moving {mdesc} -> fixed {fdesc}",
             "  MovingToFixed =", *_matrix_lines(reg.matrix),
             f"  FRE {reg.fre_mm:.3f} mm RMS over {fixed.shape[0]} points" + (f", scale {reg.scale:.6f}" if args.scale else ""),
             "  residuals mm: " + " ".join(f"{e:.2f}" for e in out["residuals_mm"])]
    if args.fle_mm is not None:
        centroid = fixed.mean(axis=0)
        out["expected_fre_mm"] = reg.expected_fre(args.fle_mm)
        out["expected_tre_at_centroid_mm"] = reg.expected_tre(centroid, args.fle_mm)
        lines.append(f"  for FLE {args.fle_mm:.3f} mm RMS: expected FRE {out['expected_fre_mm']:.3f} mm, "
                     f"expected TRE at the fiducial centroid {out['expected_tre_at_centroid_mm']:.3f} mm (Fitzpatrick 1998)")
    return _emit(args, out, lines)


def _sd_line(name: str, rot_sd_deg: Any, t_sd_mm: Any, axes: str) -> str:
    return f"  {name} ± (1σ): rotation {_xyz(rot_sd_deg, '°')} about the {axes} axes, translation {_xyz(t_sd_mm)}"


def _offset_ns(args: argparse.Namespace) -> int:
    """B's clock − A's clock in ns: ``--offset-ms``, or the ``offset_s`` of a ``calibrate temporal
    --json`` result (``--temporal FILE``, run with ``--fixed`` the optical and ``--moving`` the EM)."""
    if args.offset_ms is not None and args.temporal is not None:
        raise ValueError("give --offset-ms or --temporal, not both")
    if args.temporal is not None:
        try:
            obj = json.loads(Path(args.temporal).read_text())
            return int(round(float(obj["offset_s"]) * 1e9))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{args.temporal}: not a `calibrate temporal --json` result ({type(e).__name__}: {e})") from None
    return int(round((args.offset_ms or 0.0) * 1e6))


def _start_end(args: argparse.Namespace, s: Stream) -> tuple[int, int]:
    """--start-s / --end-s as ns bounds on A's clock (from A's first frame)."""
    t0 = int(s.t_ns[0]) if s.t_ns.size else 0
    lo = t0 + round(args.start_s * 1e9) if args.start_s is not None else np.iinfo(np.int64).min
    hi = t0 + round(args.end_s * 1e9) if args.end_s is not None else np.iinfo(np.int64).max
    return int(lo), int(hi)


POORLY_ROTATED = ("rotation about one axis only", "pure translation")
DEFAULT_PRIOR_SD_MM = 1000.0


def poorly_rotated(e: Exception) -> bool:
    """Whether a hand-eye refusal is for lack of rotation (the prior-regularised fallback applies)."""
    return any(k in str(e) for k in POORLY_ROTATED)


def position_only_with_prior(a: np.ndarray, coil_in_em: np.ndarray, prior_mm: Any, prior_sd_mm: float) -> tuple[Any, list[dict[str, Any]]]:
    """Position-only hand-eye with the prior y ~ N(prior_mm, prior_sd_mm² I) on the coil in the
    marker (the engine's), and the directions of y the data did not see: eigenvectors of y's
    covariance whose σ is over half the prior's (there the prior, not the recording, sets y)."""
    import tiptrack as tt

    r = tt.hand_eye_position_only(a, coil_in_em, coil_prior_mm=[float(v) for v in prior_mm], coil_prior_sd_mm=prior_sd_mm,
                                  max_iterations=200)
    w, v = np.linalg.eigh(np.asarray(r.coil_in_marker_cov))
    degenerate = [{"axis_in_marker": _vec(v[:, k]), "sd_mm": float(np.sqrt(max(w[k], 0.0)))}
                  for k in range(3) if np.sqrt(max(w[k], 0.0)) > 0.5 * prior_sd_mm]
    return r, degenerate


def _prior(args: argparse.Namespace) -> tuple[list[float], float]:
    if args.coil_prior is None:
        return [0.0, 0.0, 0.0], args.coil_prior_sd_mm or DEFAULT_PRIOR_SD_MM
    try:
        v = [float(x) for x in args.coil_prior.split(",")]
    except ValueError:
        v = []
    if len(v) != 3:
        raise ValueError(f"--coil-prior takes X,Y,Z in mm (the coil in the marker frame), got {args.coil_prior!r}")
    return v, args.coil_prior_sd_mm or 10.0


def _handeye_prior(args: argparse.Namespace, a_s: Stream, b_s: Stream, t: np.ndarray, a: np.ndarray, b: np.ndarray,
                   pairs: str, offset_ns: int, refused: str | None) -> int:
    prior, sd = _prior(args)
    p, degenerate = position_only_with_prior(a, b[:, :3, 3], prior, sd)
    coil_sd = np.sqrt(np.diag(p.coil_in_marker_cov))
    out = {"matrix": _mat(p.em_to_optical), "coil_in_marker_mm": _vec(p.coil_in_marker), "rms_mm": p.rms_mm,
           "method": "position-only-prior", "pairs": int(t.size), "iterations": p.iterations, "offset_ms": offset_ns / 1e6,
           "prior_mm": prior, "prior_sd_mm": sd, "refused": refused, "degenerate": degenerate,
           "em_to_optical_cov": _mat(p.em_to_optical_cov), "rotation_sd_deg": _vec(p.rotation_sd_deg),
           "translation_sd_mm": _vec(p.translation_sd_mm), "coil_in_marker_cov_mm2": _mat(p.coil_in_marker_cov),
           "coil_in_marker_sd_mm": _vec(coil_sd), "rotation_spread_deg": list(p.rotation_spread_deg)}
    lines = [f"tiptrack calibrate handeye: {args.input.name}, A = {a_s.name}, coil = {b_s.name}, {pairs}, "
             f"position-only with the prior coil in marker {_xyz(prior)} ± {sd:g} mm"]
    if refused:
        lines.append(f"  (instead of {args.method}, which refused: {refused})")
    lines += ["  EMToOptical (X) =", *_matrix_lines(p.em_to_optical),
              _sd_line("X", p.rotation_sd_deg, p.translation_sd_mm, "EM"),
              f"  coil in marker {_xyz(p.coil_in_marker)}  ± {_xyz(coil_sd)} (1σ)",
              f"  RMS residual {p.rms_mm:.3f} mm ({p.iterations} iterations); "
              f"rotation spread {p.rotation_spread_deg[0]:.1f}° / {p.rotation_spread_deg[1]:.1f}°"]
    for d in degenerate:
        lines.append(f"  DEGENERATE: the motion does not see the coil along {_xyz(d['axis_in_marker'], '', 3)} (marker frame): "
                     f"there it is the prior's, ± {d['sd_mm']:.1f} mm, and X's translation moves with it")
    if not degenerate:
        lines.append("  every direction of the coil is seen by the motion (the prior barely matters)")
    return _emit_handeye(args, out, lines)


#: AX = YB's translation residual above this many times the position-only fit's (and by more
#: than `_AXYB_SLACK_MM`): the coil's orientation does not turn with the tool. A 5-DoF Aurora coil
#: exported as a 4×4 pose has an arbitrary roll (14 mm against 0.7 mm on a simulator export); a
#: real 6-DoF coil's AX = YB is within a few % of the position-only fit (1.91 against 1.81 mm,
#: or-ndi-rates seed 201).
_AXYB_FACTOR = 1.5
_AXYB_SLACK_MM = 0.5


def axyb_misfit(r: Any, a: np.ndarray, b: np.ndarray, min_rotation_deg: float) -> str | None:
    """Why AX = YB's solution `r` misses the coil's origin, or None: its translation residual
    against the position-only fit's over the same pairs."""
    import tiptrack as tt

    try:
        p = tt.hand_eye_position_only(a, b[:, :3, 3], min_rotation_deg=min_rotation_deg, max_iterations=5000, tolerance_mm=1e-6)
    except tt.CalibrationError:
        return None
    if r.rms_translation_mm > _AXYB_FACTOR * p.rms_mm + _AXYB_SLACK_MM:
        return (f"AX = YB leaves {r.rms_translation_mm:.2f} mm RMS (rotation {r.rms_rotation_deg:.1f}°) where the coil's "
                f"positions alone fit to {p.rms_mm:.2f} mm: its orientation does not turn with the tool (a 5-DoF coil "
                f"exported as a 4x4 pose has an arbitrary roll; a coil on a segment that bends turns on its own)")
    return None


#: Rounds of offset refinement and hand-eye at most, and the move of the offset below which
#: (or below a quarter of its σ) they stop.
REFINE_ROUNDS = 8
REFINE_STILL_NS = 200_000


def refine_until_still(offset_ns: int, refine: Any, recalibrate: Any = None) -> tuple[int, dict[str, Any], Any]:
    """The offset refined by ``refine(offset_ns)`` (a ``tiptrack.temporal_refine`` on the
    calibration at that offset), the calibration made again at each new offset
    (``recalibrate(offset_ns)``), until the offset stays: a hand-eye made at a wrong offset takes
    up part of the error, so each round goes part of the way. Returns the offset, what was found
    (or why not: ``refused``; a refusal after a round is ``stopped``) and the last result."""
    import tiptrack as tt

    found: dict[str, Any] = {}
    last = None
    for rounds in range(1, REFINE_ROUNDS + 1):
        try:
            r = refine(offset_ns)
        except tt.TiptrackError as e:
            found["refused" if last is None else "stopped"] = f"{type(e).__name__}: {e}"
            break
        moved_ns, offset_ns, last = abs(r.offset_ns - offset_ns), r.offset_ns, r
        found = {"offset_ms": r.offset_s * 1e3, "sd_ms": r.uncertainty_s * 1e3, "jackknife_sd_ms": r.jackknife_s * 1e3,
                 "points": r.points, "outliers": r.outliers, "rms_mm": r.rms_mm, "rounds": rounds}
        if recalibrate is not None:
            recalibrate(offset_ns)
        if moved_ns < max(REFINE_STILL_NS, r.uncertainty_s * 1e9 / 4):
            break
    return offset_ns, found, last


def _refine_handeye_offset(a_s: Stream, b_s: Stream, offset_ns: int, start: tuple[int, int],
                           args: argparse.Namespace) -> tuple[int, dict[str, Any]]:
    """B's offset refined on the positions (`refine_until_still`): the coil through a
    position-only hand-eye at the offset against the same point through the marker. Returns the
    offset used and what was found."""
    import tiptrack as tt

    gap_ns = int(round((args.interpolate_ms if args.interpolate_ms is not None else 100.0) * 1e6))
    (ta, pa, _), (tb, pb, _) = a_s.valid(), b_s.valid()
    keep = (ta >= start[0]) & (ta <= start[1])

    def refine(off_ns: int) -> Any:
        t, a, b = pair_interpolated(a_s, b_s, off_ns, gap_ns)
        k = (t >= start[0]) & (t <= start[1])
        p = tt.hand_eye_position_only(a[k], b[k][:, :3, 3], min_rotation_deg=args.min_rotation_deg)
        x, y = np.asarray(p.em_to_optical), np.asarray(p.coil_in_marker)
        fixed = np.einsum("nij,j->ni", pa[keep][:, :3, :3], y) + pa[keep][:, :3, 3]
        moving = np.einsum("ij,nj->ni", x[:3, :3], pb[:, :3, 3]) + x[:3, 3]
        return tt.temporal_refine([(ta[keep], fixed, tb, moving)], off_ns)

    first = offset_ns
    offset_ns, found, _ = refine_until_still(offset_ns, refine)
    return offset_ns, {"from_ms": first / 1e6, **found}


def _emit_handeye(args: argparse.Namespace, out: dict[str, Any], lines: list[str]) -> int:
    """`_emit`, with the offset refined on the positions (`--refine-offset`) said."""
    r = getattr(args, "refined_offset", None)
    if r is not None:
        out["offset_refined"] = r
        lines.insert(1, f"  B's offset refined on the positions: {r['from_ms']:+.3f} → {r['offset_ms']:+.3f} ± {r['sd_ms']:.3f} ms "
                        f"({r['points']} points, {r['outliers']} outliers left out, residual {r['rms_mm']:.3f} mm); the calibration below is at it"
                     if "offset_ms" in r else f"  B's offset not refined ({r['refused']})")
    return _emit(args, out, lines)


def _handeye(args: argparse.Namespace) -> int:
    import tiptrack as tt

    a_s = stream(args.input, args.tool, args.frame_hz)
    b_s = stream(args.em_input or args.input, args.reference, args.frame_hz)
    offset_ns = _offset_ns(args)
    start = _start_end(args, a_s)
    refined: dict[str, Any] | None = None
    if args.refine_offset:
        offset_ns, refined = _refine_handeye_offset(a_s, b_s, offset_ns, start, args)
    args.refined_offset = refined
    if args.interpolate_ms is not None:
        t, a, b = pair_interpolated(a_s, b_s, offset_ns, int(round(args.interpolate_ms * 1e6)))
    else:
        b_shift = Stream(b_s.name, b_s.t_ns - offset_ns, b_s.poses, b_s.dof, b_s.source, b_s.clock)
        t, a, b = pair(a_s, b_shift, _ms(args))
    keep = (t >= start[0]) & (t <= start[1])
    t, a, b = t[keep], a[keep], b[keep]
    if args.interpolate_ms is not None:
        pairs = f"{t.size} poses of A with B interpolated at their times (B's neighbours ≤ {args.interpolate_ms:g} ms apart)"
    else:
        pairs = f"{t.size} pose pairs (|Δt| ≤ {args.max_dt_ms:g} ms)"
    if offset_ns:
        pairs += f", B's time stamps minus the offset {offset_ns / 1e6:+.3f} ms"
    if args.coil_prior is not None:
        return _handeye_prior(args, a_s, b_s, t, a, b, pairs, offset_ns, None)
    if args.position_only or b_s.dof == 3:
        try:
            p = tt.hand_eye_position_only(a, b[:, :3, 3], min_rotation_deg=args.min_rotation_deg)
        except tt.CalibrationError as e:
            if args.no_fallback or not poorly_rotated(e):
                raise
            return _handeye_prior(args, a_s, b_s, t, a, b, pairs, offset_ns, str(e))
        coil_sd = np.sqrt(np.diag(p.coil_in_marker_cov))
        out = {"matrix": _mat(p.em_to_optical), "coil_in_marker_mm": _vec(p.coil_in_marker), "rms_mm": p.rms_mm,
               "method": "position-only", "pairs": int(t.size), "iterations": p.iterations, "offset_ms": offset_ns / 1e6,
               "em_to_optical_cov": _mat(p.em_to_optical_cov), "rotation_sd_deg": _vec(p.rotation_sd_deg),
               "translation_sd_mm": _vec(p.translation_sd_mm), "coil_in_marker_cov_mm2": _mat(p.coil_in_marker_cov),
               "coil_in_marker_sd_mm": _vec(coil_sd), "rotation_spread_deg": list(p.rotation_spread_deg)}
        lines = [f"tiptrack calibrate handeye: {args.input.name}, A = {a_s.name}, coil = {b_s.name}, {pairs}, position-only",
                 "  EMToOptical (X) =", *_matrix_lines(p.em_to_optical),
                 _sd_line("X", p.rotation_sd_deg, p.translation_sd_mm, "EM"),
                 f"  coil in marker {_xyz(p.coil_in_marker)}  ± {_xyz(coil_sd)} (1σ)",
                 f"  RMS residual {p.rms_mm:.3f} mm ({p.iterations} iterations); "
                 f"rotation spread {p.rotation_spread_deg[0]:.1f}° / {p.rotation_spread_deg[1]:.1f}°"]
        return _emit_handeye(args, out, lines)
    try:
        r = tt.hand_eye(a, b, args.method, min_rotation_deg=args.min_rotation_deg)
    except tt.CalibrationError as e:
        if args.no_fallback or not poorly_rotated(e):
            raise
        return _handeye_prior(args, a_s, b_s, t, a, b, pairs, offset_ns, str(e))
    y_sd = np.sqrt(np.diag(r.sensor_to_marker_cov))
    y_rot_sd, y_t_sd = np.degrees(y_sd[:3]), y_sd[3:]
    out = {"matrix": _mat(r.em_to_optical), "sensor_to_marker": _mat(r.sensor_to_marker), "rms_translation_mm": r.rms_translation_mm,
           "rms_rotation_deg": r.rms_rotation_deg, "method": args.method, "pairs": int(t.size), "offset_ms": offset_ns / 1e6,
           "rotation_spread_deg": list(r.rotation_spread_deg),
           "em_to_optical_cov": _mat(r.em_to_optical_cov), "rotation_sd_deg": _vec(r.rotation_sd_deg),
           "translation_sd_mm": _vec(r.translation_sd_mm), "sensor_to_marker_cov": _mat(r.sensor_to_marker_cov),
           "sensor_to_marker_rotation_sd_deg": _vec(y_rot_sd), "sensor_to_marker_translation_sd_mm": _vec(y_t_sd)}
    lines = [f"tiptrack calibrate handeye: {args.input.name}, A = {a_s.name}, B = {b_s.name}, {pairs}, method {args.method}",
             "  EMToOptical (X) =", *_matrix_lines(r.em_to_optical),
             _sd_line("X", r.rotation_sd_deg, r.translation_sd_mm, "EM"),
             "  SensorToMarker (Y) =", *_matrix_lines(r.sensor_to_marker),
             _sd_line("Y", y_rot_sd, y_t_sd, "sensor"),
             f"  RMS residual of A·Y = X·B: {r.rms_translation_mm:.3f} mm, {r.rms_rotation_deg:.3f}°; "
             f"rotation spread {r.rotation_spread_deg[0]:.1f}° / {r.rotation_spread_deg[1]:.1f}°"]
    misfit = axyb_misfit(r, a, b, args.min_rotation_deg) if args.method == "axyb" else None
    if misfit:
        out["warning"] = misfit + ": use --position-only"
        lines.append(f"  WARNING: {out['warning']}")
    return _emit_handeye(args, out, lines)


def _temporal(args: argparse.Namespace) -> int:
    import tiptrack as tt

    fpath, fname = _file_name(args.fixed)
    mpath, mname = _file_name(args.moving)
    f, m = stream(fpath, fname, args.frame_hz), stream(mpath, mname, args.frame_hz)
    for s in (f, m):
        _need_time(s, "temporal calibration")
    (tf, pf, _), (tm, pm, _) = f.valid(), m.valid()
    # --start-s / --end-s: seconds from the fixed stream's first frame, on both streams' stamps.
    lo, hi = _start_end(args, f)
    kf, km = (tf >= lo) & (tf <= hi), (tm >= lo) & (tm <= hi)
    tf, pf, tm, pm = tf[kf], pf[kf], tm[km], pm[km]
    if (args.write_config is None) != (args.sensor is None):
        raise ValueError("--write-config FILE and --sensor NAME go together: the sensor of FILE whose online clock to start")
    if args.write_config is not None:
        sensor_index(args.write_config, args.sensor)  # a wrong file or name is said before the work, not after
    r = tt.temporal_calibration(tf, pf, tm, pm, signal=args.signal, max_lag_ns=int(round(args.max_lag_s * 1e9)))
    out = {"offset_s": r.offset_s, "uncertainty_s": r.uncertainty_s, "offset_ns": r.offset_ns,
           "peak_correlation": r.peak_correlation, "signal": args.signal}
    lines = [f"tiptrack calibrate temporal: fixed {fpath.name}:{f.name}, moving {mpath.name}:{m.name}, signal {args.signal}",
             f"  offset {r.offset_s * 1e3:+.3f} ms ± {r.uncertainty_s * 1e3:.3f} ms (1σ, block jackknife); "
             f"peak correlation {r.peak_correlation:.3f}",
             "  moving(t) ≈ fixed(t − offset): subtract the offset from the moving stream's time stamps"]
    if args.write_config is not None:
        # The online search starts there, within 3σ (5–1000 ms): the estimator refines it and
        # follows the drift; a configured offset would be taken as exact.
        sd_ms = clock_search_sd_ms(r.uncertainty_s)
        write_clock_start(args.write_config, args.sensor, r.offset_s * 1e3, sd_ms,
                          f"tiptrack calibrate temporal, {mpath.name}:{m.name} against {fpath.name}:{f.name}")
        out["written"] = {"config": str(args.write_config), "sensor": args.sensor, "clock_offset_ms": r.offset_s * 1e3,
                          "clock_offset_sd_ms": sd_ms}
        lines.append(f"  written      clock = \"online\", clock_offset_ms ({r.offset_s * 1e3:+.3f}) and clock_offset_sd_ms "
                     f"({sd_ms:.1f}) of sensor {args.sensor!r} in {args.write_config}")
    return _emit(args, out, lines)


def write_sensor_keys(path: Path, sensor: str, keys: dict[str, tuple[Any, str]], refuse: bool = False, why: str = "") -> None:
    """Set each key of ``keys`` (value, its comment) in the sensor named ``sensor`` of the
    tiptrack.toml ``path``, every other line as it was; the edited text must read back to the old
    tree with only those keys changed, or nothing is written (nor when ``refuse``: ``why`` says
    what to remove first)."""
    import copy

    from tiptrack.formats.toml_out import _scalar

    k = sensor_index(path, sensor)
    text, tree = _read_toml(path)
    want = copy.deepcopy(tree)
    new: str | None = None if refuse else text
    for key, (value, comment) in keys.items():
        new = None if new is None else set_sensor_key(new, k, key, f"{_scalar(value)}  # {comment}")
        want["sensors"][k][key] = value
    by_hand = ", ".join(f"{key} = {_scalar(v)}" for key, (v, _) in keys.items())
    _replace_checked(path, new, want, f"cannot edit sensor {sensor!r} here (not a [[sensors]] table with a name line{why}); "
                                      f"set it by hand: {by_hand}")


def jitter_noise(j: Any, dof: int) -> tuple[float, float | None]:
    """A measured jitter (tiptrack.pose_jitter) as a sensor's ``noise_mm`` and
    ``orientation_noise_deg``: the RMS over the axes, a 5-DoF coil's arbitrary roll left out, no
    orientation for a 3-DoF tool."""
    rot = np.asarray(j.orientation_sd_deg)
    rot_rms = None if dof < 5 else float(np.sqrt(np.mean(rot[:2] ** 2))) if dof == 5 else float(j.orientation_rms_sd_deg)
    return float(j.position_rms_sd_mm), rot_rms


def _jitter(args: argparse.Namespace) -> int:
    import tiptrack as tt

    s = stream(args.input, args.tool, args.frame_hz)
    _need_time(s, "jitter")
    t, poses, _ = s.valid()
    lo, hi = _start_end(args, s)
    keep = (t >= lo) & (t <= hi)
    if (args.write_config is None) != (args.sensor is None):
        raise ValueError("--write-config FILE and --sensor NAME go together: the sensor of FILE whose noise to set")
    if args.write_config is not None:
        sensor_index(args.write_config, args.sensor)  # a wrong file or name is said before the work, not after
    j = tt.pose_jitter(t[keep], poses[keep])
    _, rot_rms = jitter_noise(j, s.dof)
    rot = np.asarray(j.orientation_sd_deg)
    out = {"tool": s.name, "position_sd_mm": _vec(j.position_sd_mm), "orientation_sd_deg": _vec(rot) if s.dof >= 5 else None,
           "noise_mm": j.position_rms_sd_mm, "orientation_noise_deg": rot_rms, "windows": j.windows}
    lines = [f"tiptrack calibrate jitter: {args.input.name}:{s.name}, {j.windows} windows of 7 samples",
             f"  position σ per axis {_xyz(j.position_sd_mm)} (RMS {j.position_rms_sd_mm:.3f} mm: noise_mm)"]
    if rot_rms is not None:
        lines.append(f"  orientation σ per axis {_xyz(rot, '°')}"
                     + (" (the roll of a 5-DoF coil left out)" if s.dof == 5 else "")
                     + f" (RMS {rot_rms:.3f}°: orientation_noise_deg)")
    lines.append("  sample-to-sample noise (each pose against a cubic through its neighbours), not the tracker's accuracy")
    if args.write_config is not None:
        note = f"tiptrack calibrate jitter, {args.input.name}:{s.name}"
        keys = {"noise_mm": (float(j.position_rms_sd_mm), note)}
        if rot_rms is not None:
            keys["orientation_noise_deg"] = (rot_rms, note)
        write_sensor_keys(args.write_config, args.sensor, keys)
        out["written"] = {"config": str(args.write_config), "sensor": args.sensor}
        lines.append(f"  written      noise_mm{' and orientation_noise_deg' if rot_rms is not None else ''} of sensor "
                     f"{args.sensor!r} in {args.write_config}")
    return _emit(args, out, lines)


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("calibrate", help="pivot, point registration, hand-eye, temporal calibration, dwell detection and jitter on files")
    cs = p.add_subparsers(dest="calibration", required=True, metavar="CALIBRATION")

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--json", action="store_true", help="print one JSON object instead of text")
        q.add_argument("--frame-hz", type=float, default=None, help="NDI exports: rate of the tracker frame counter (Polaris 60)")
        q.add_argument("--max-dt-ms", type=float, default=0.0,
                       help="pair samples of two streams at most this far apart in time (default 0: same frame)")
        q.add_argument("--start-s", type=float, default=None, help="use frames from this time on (s from the file's first frame)")
        q.add_argument("--end-s", type=float, default=None, help="use frames up to this time (s from the file's first frame)")

    def dwell_opts(q: argparse.ArgumentParser) -> None:
        q.add_argument("--radius-mm", type=float, default=1.5, help="a dwell's samples stay this close to its mean (default 1.5)")
        q.add_argument("--min-duration-s", type=float, default=1.0, help="shortest dwell (default 1 s)")
        q.add_argument("--min-rotation-deg", type=float, default=5.0, help="rocking that makes a dwell a pivoted landmark (default 5°)")
        q.add_argument("--tip", default=None, metavar="X,Y,Z", help="known tip offset in the tool frame, mm (default: from the pivoting)")
        q.add_argument("--reference", default=None, metavar="NAME", help="express the tool relative to this transform (e.g. ReferenceToTracker)")

    q = cs.add_parser("pivot", help="tip offset of a tool rocked about its tip")
    q.add_argument("--input", type=Path, required=True)
    q.add_argument("--tool", required=True, help="the tool's transform, e.g. StylusToTracker (or StylusToReference)")
    q.add_argument("--reference", default=None, metavar="NAME", help="express the tool relative to this transform")
    q.add_argument("--method", choices=["lsq", "sphere", "ransac"], default="lsq")
    q.add_argument("--min-rotation-deg", type=float, default=15.0, help="least rocking about each of two axes (default 15°)")
    q.add_argument("--ransac-threshold-mm", type=float, default=2.0)
    q.add_argument("--tolerance-mm", type=float, default=DEFAULT_TOLERANCE_MM,
                   help=f"most a tip resting in one divot strays (default {DEFAULT_TOLERANCE_MM:g}): a larger RMS residual, or "
                        "pivot points surely farther apart, are refused as not one pivot")
    q.add_argument("--segments", type=int, default=4,
                   help="time segments whose pivots are compared when the input has fewer than two rocked dwells (default 4)")
    q.add_argument("--strict", action="store_true",
                   help="refuse (exit 2) on a warning too: a pivot point that moves or a stated σ its repeats contradict")
    q.add_argument("--write-config", type=Path, default=None, metavar="TIPTRACK.TOML",
                   help="set the tip_offset_mm of --sensor in this existing tiptrack.toml (the rest of the file kept)")
    q.add_argument("--sensor", default=None, metavar="NAME", help="with --write-config: the [[sensors]] name to set")
    q.add_argument("--plus-out", type=Path, default=None, metavar="FILE.xml",
                   help="write the result as a PLUS <Transform> (as fCal does); an existing PLUS configuration is updated")
    q.add_argument("--plus-from", default=None, metavar="NAME", help="its From frame (default: the tool's name + Tip, e.g. StylusTip)")
    q.add_argument("--plus-to", default=None, metavar="NAME", help="its To frame (default: the tool's name, e.g. Stylus)")
    common(q)
    q.set_defaults(run=_pivot)

    q = cs.add_parser("dwell", help="list where a tracked stylus rested (landmark touches)")
    q.add_argument("--input", type=Path, required=True)
    q.add_argument("--tool", required=True)
    q.add_argument("--csv", type=Path, default=None, help="also write the landmark positions to this CSV")
    dwell_opts(q)
    common(q)
    q.set_defaults(run=_dwell)

    q = cs.add_parser("register", help="paired-point registration MovingToFixed")
    q.add_argument("--fixed", required=True, help="FILE of x y z rows (CSV or whitespace), or TRACKED_FILE:NAME for its landmark dwells")
    q.add_argument("--moving", required=True, help="as --fixed")
    q.add_argument("--scale", action="store_true", help="estimate a scale too (Umeyama)")
    q.add_argument("--fle-mm", type=float, default=None, help="RMS fiducial localisation error: also print the expected FRE and TRE")
    dwell_opts(q)
    common(q)
    q.set_defaults(run=_register)

    q = cs.add_parser("handeye", help="EMToOptical from paired optical-marker and EM-sensor poses (A·Y = X·B)")
    q.add_argument("--input", type=Path, required=True)
    q.add_argument("--tool", required=True, help="A: the optical marker pose, MarkerToOptical")
    q.add_argument("--reference", required=True, help="B: the EM sensor pose, SensorToEM (a 3-DoF coil runs position-only)")
    q.add_argument("--em-input", type=Path, default=None, help="file holding --reference, if not --input (pair with --max-dt-ms)")
    q.add_argument("--method", choices=["axxb", "axyb"], default="axxb")
    q.add_argument("--position-only", action="store_true", help="use only the EM sensor's position")
    q.add_argument("--min-rotation-deg", type=float, default=10.0)
    q.add_argument("--offset-ms", type=float, default=None,
                   help="B's clock − A's clock (what `calibrate temporal --fixed A --moving B` prints): subtracted from "
                        "B's time stamps before pairing")
    q.add_argument("--temporal", type=Path, default=None, metavar="FILE.json",
                   help="read that offset from a `calibrate temporal --json` result")
    q.add_argument("--refine-offset", action="store_true",
                   help="refine that offset on the positions first (the coil through a position-only hand-eye against "
                        "the same point through the marker: tiptrack.temporal_refine), then calibrate at it")
    q.add_argument("--interpolate-ms", type=float, default=None, metavar="GAP_MS",
                   help="instead of pairing nearest samples, interpolate B at each time of A between B's neighbours at most "
                        "GAP_MS apart (position linear, rotation geodesic)")
    q.add_argument("--coil-prior", default=None, metavar="X,Y,Z",
                   help="position-only with this prior on the coil's origin in the marker frame, mm (e.g. from the tool's "
                        "drawing); the fallback when the motion rotates about one axis only")
    q.add_argument("--coil-prior-sd-mm", type=float, default=None,
                   help=f"σ of that prior per axis (default 10 with --coil-prior; {DEFAULT_PRIOR_SD_MM:g} for the fallback's 0,0,0)")
    q.add_argument("--no-fallback", action="store_true",
                   help="refuse a recording that rotates too little instead of falling back to position-only with a prior")
    common(q)
    q.set_defaults(run=_handeye)

    q = cs.add_parser("temporal", help="time offset between two streams from their speeds")
    q.add_argument("--fixed", required=True, metavar="FILE:NAME")
    q.add_argument("--moving", required=True, metavar="FILE:NAME")
    q.add_argument("--signal", choices=["speed", "angular"], default="speed")
    q.add_argument("--max-lag-s", type=float, default=1.0)
    q.add_argument("--write-config", type=Path, default=None, metavar="TIPTRACK.TOML",
                   help="start the online clock of --sensor there: clock = \"online\", clock_offset_ms = the offset, "
                        "clock_offset_sd_ms = 3σ (5–1000 ms); every other line kept")
    q.add_argument("--sensor", default=None, metavar="NAME", help="with --write-config: the [[sensors]] name (the moving stream's)")
    common(q)
    q.set_defaults(run=_temporal)

    q = cs.add_parser("jitter", help="a tracker's sample-to-sample noise from a recording of a moving tool")
    q.add_argument("--input", type=Path, required=True)
    q.add_argument("--tool", required=True, help="the tool's transform, e.g. StylusToTracker")
    q.add_argument("--write-config", type=Path, default=None, metavar="TIPTRACK.TOML",
                   help="set noise_mm and orientation_noise_deg of --sensor there; every other line kept")
    q.add_argument("--sensor", default=None, metavar="NAME", help="with --write-config: the [[sensors]] name to set")
    common(q)
    q.set_defaults(run=_jitter)
