"""``tiptrack dropout-test``: calibrate on the first part of a hybrid recording, hide the optical in
windows of the rest, and score the EM-bridged tip against the hidden optical (Feuerstein 2009;
Vaccarella 2013).

    $ tiptrack dropout-test session.igs.mha                       # one PLUS file, both trackers
    $ tiptrack dropout-test optical.igs.mha em.igs.mha --json     # one file per tracker
    $ tiptrack dropout-test rec.jsonl --html report/              # a tiptrack recording (simulate / convert)

What it does, in order (docs/real-data.md):

1. Reads the files onto one time axis (``tiptrack convert``'s merge) and picks the optical tool
   (``--optical``) and the EM coils on it (``--em``: the coil whose origin is the tip scored;
   ``--shaft-coil``: coils whose bias is carried to the tip coil, the patent's flexible-tip layout;
   by default none: on one rigid tool the tip coil learns its own bias). Without names: the
   devices whose name or clock says optical / EM; among several optical tools the one whose speed
   correlates best with the EM coils'; the tip coil is the coil farthest from the marker.
2. Calibrates on the first ``--calibrate-s`` seconds (default a third of the common span, at least
   10 s): the EM clock's offset against the optical from the speeds of the marker and of the
   best-correlated coil (``calibrate temporal``), then hand-eye of every coil
   (``calibrate handeye --method axyb``, or position-only for a 5-DoF or 3-DoF coil or a
   recording that rotates about one axis) with that offset applied: the EM pose at each optical
   time, interpolated between its neighbours.
3. Hides the optical in windows of ``--window-s`` every ``--every-s`` after the calibration part
   (each window preceded by ``every − window`` seconds of optical), writes that recording and runs
   each ``--method`` over it through the service engine exactly as ``tiptrack serve --replay
   REC --config CFG`` does (the configuration it writes: ``--keep DIR``). The EM clock is found
   online by the estimator (``--clock online``, the default) or the calibrated offset
   (``--clock calibrated``); the clock the estimator used or found is reported.
4. Scores the tip in the hidden windows against the hidden optical (the coil's origin through the
   marker pose and the hand-eye), beside the calibrated raw EM coil (same calibration, same offset,
   interpolated to the optical times), with the NEES of the covariance the estimator states. On a
   simulator recording also against the truth (the coil's true position).

A file carries no arrival times (its only time is each tracker's stamp): for file inputs each
sample arrives at its stamp placed on the optical clock with the calibrated offset (zero latency).
A simulator recording keeps its arrival times.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

_OPTICAL = re.compile(r"optical|polaris|vega|vicra|spectra|camera", re.I)
_EM = re.compile(r"(^|[^a-z])em(?![a-z])|^em|emtracker|aurora|ascension|3dg|trakstar|driveBay", re.I)
METHODS_DEFAULT = ["fused", "tiptrack"]


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("dropout-test", help="calibrate on the first part, hide the optical in windows, score the EM-bridged tip",
                       description="The optical-dropout protocol on a hybrid optical + EM recording (docs/real-data.md).")
    p.add_argument("inputs", type=Path, nargs="+", metavar="FILE",
                   help="PLUS sequence files (.mha/.mhd/.nrrd), NDI Track exports (.tsv/.csv) or a tiptrack recording (.jsonl)")
    p.add_argument("--optical", metavar="DEVICE", help="the optical tool's pose, e.g. StylusToOpticalTracker (default: found)")
    p.add_argument("--em", metavar="DEVICE", help="the EM coil whose origin is the tip scored (default: the coil farthest from the marker)")
    p.add_argument("--shaft-coil", action="append", metavar="DEVICE",
                   help="a shaft coil whose bias tiptrack/patent carry to the tip coil (repeatable; a flexible "
                        "tip's layout; default: none, the tip coil learns its own bias against the optical)")
    p.add_argument("--file-clock", action="append", metavar="NAME",
                   help="the clock of each input file, in order (as `convert --clock`; e.g. optical, em)")
    p.add_argument("--frame-hz", type=float, default=None, help="NDI exports: rate of the tracker frame counter (Polaris 60)")
    p.add_argument("--calibrate-s", type=float, default=None,
                   help="calibrate on this first part, s (default: a third of the common span, at least 10 s)")
    p.add_argument("--window-s", type=float, default=2.0, help="length of each optical dropout, s (default 2)")
    p.add_argument("--every-s", type=float, default=4.0, help="a dropout every this many s after the calibration part (default 4)")
    p.add_argument("--method", action="append", metavar="NAME",
                   help="method of the estimator to score (repeatable; default fused and tiptrack)")
    p.add_argument("--clock", choices=["calibrated", "online"], default="online",
                   help="the EM clock in the estimator: found online from the data, the search started at the temporal "
                        "calibration's offset (default; clock = \"online\" with clock_offset_ms and clock_offset_sd_ms), "
                        "or fixed at that offset (calibrated)")
    p.add_argument("--max-lag-s", type=float, default=1.0,
                   help="temporal calibration: largest clock offset searched, s (default 1; two NDI Track exports each "
                        "start their clock at their first frame: raise it)")
    p.add_argument("--max-gap-ms", type=float, default=100.0,
                   help="hand-eye: the EM pose at each optical time, interpolated between EM samples at most this far "
                        "apart, after the offset (default 100)")
    p.add_argument("--min-rotation-deg", type=float, default=10.0, help="hand-eye: least rotation about two axes (default 10)")
    p.add_argument("--position-only", action="store_true",
                   help="hand-eye from the coils' positions only (5-DoF Aurora coils exported as 4x4 poses whose roll is arbitrary)")
    p.add_argument("--coil-prior", default=None, metavar="X,Y,Z",
                   help="hand-eye position-only with this prior on the tip coil's origin in the marker frame, mm; without it "
                        "a recording that rotates about one axis only falls back to the prior 0,0,0 ± 1000 mm, reported")
    p.add_argument("--coil-prior-sd-mm", type=float, default=None, help="σ of that prior per axis (default 10 mm)")
    p.add_argument("--rate-hz", type=float, default=60.0, help="output rate of the estimator (default 60, as serve)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--html", type=Path, default=None, metavar="DIR", help="also write DIR/index.html with plots")
    p.add_argument("--keep", type=Path, default=None, metavar="DIR",
                   help="keep the recording with the optical hidden and the configuration (`serve --replay` them)")
    p.set_defaults(run=run)


from tiptrack import InvalidInputError  # noqa: E402


class DropoutError(InvalidInputError):  # type: ignore[misc]  # from the extension module
    """The recording cannot be put through the protocol (it names the file and the problem)."""


# --------------------------------------------------------------------------------------------
# Reading and choosing the tools


@dataclass
class Tool:
    device: str
    clock: str
    t_ns: np.ndarray  # valid samples only, own clock
    poses: np.ndarray  # (n, 4, 4); 3-DoF coils: identity rotation
    dof: int


def _tools(rec: Any, where: str) -> dict[str, Tool]:
    from tiptrack.commands.calibrate import recording_streams

    sensor_of = {d.device: d.sensor for d in rec.header.devices}
    out = {}
    for name, s in recording_streams(rec, Path(where)).items():
        t, p, _ = s.valid()
        order = np.argsort(t, kind="stable")
        dof = s.dof
        if dof == 6:
            dofs = {x.payload.get("dof", 6) for x in rec.samples if x.device == name and x.status == "OK"}
            dof = min(dofs) if dofs else 6
        out[name] = Tool(name, sensor_of.get(name, "?"), t[order], p[order], dof)
    return out


def _kind(tool: Tool) -> str | None:
    to = tool.device.rpartition("To")[2]
    for text in (tool.clock, to, tool.device):
        if _OPTICAL.search(text):
            return "optical"
        if _EM.search(text):
            return "em"
    return None


def _temporal(opt: Tool, em: Tool, t_end: int, max_lag_s: float) -> Any:
    import tiptrack as tt

    lag = int(round(max_lag_s * 1e9))
    fo = opt.t_ns < t_end
    fe = em.t_ns < t_end + lag
    return tt.temporal_calibration(opt.t_ns[fo], opt.poses[fo], em.t_ns[fe], em.poses[fe], signal="speed", max_lag_ns=lag)


def _pair(opt: Tool, em: Tool, offset_ns: int, t_end: int, max_gap_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Optical samples of the calibration part and the EM pose at each of their times, the offset
    applied (EM interpolated between its two neighbours at most max_gap_ns apart)."""
    from tiptrack.commands.calibrate import Stream, pair_interpolated

    keep_o = opt.t_ns < t_end
    a = Stream(opt.device, opt.t_ns[keep_o], opt.poses[keep_o], 6, Path(opt.device), "file")
    b = Stream(em.device, em.t_ns, em.poses, em.dof, Path(em.device), "file")
    return pair_interpolated(a, b, offset_ns, max_gap_ns)


@dataclass
class HandEye:
    method: str
    x: np.ndarray  # EMToOptical
    y: np.ndarray  # coil origin in the marker frame, mm
    out: dict[str, Any]


def _hand_eye(opt: Tool, em: Tool, offset_ns: int, t_end: int, args: argparse.Namespace) -> HandEye:
    import tiptrack as tt
    from tiptrack.commands.calibrate import axyb_misfit

    t, a, b = _pair(opt, em, offset_ns, t_end, int(round(args.max_gap_ms * 1e6)))
    if t.size < 10:
        raise DropoutError(f"{em.device}: only {t.size} optical samples of the calibration part have EM samples around them "
                           f"within {args.max_gap_ms:g} ms (offset {offset_ns / 1e6:+.1f} ms applied); raise --max-gap-ms or --calibrate-s")
    base = {"pairs": int(t.size), "offset_applied_ms": offset_ns / 1e6, "em_interpolated_max_gap_ms": args.max_gap_ms}
    if em.dof == 6 and not args.position_only:
        try:
            r = tt.hand_eye(a, b, "axyb", min_rotation_deg=args.min_rotation_deg)
        except tt.CalibrationError as e:
            base["axyb_refused"] = str(e)
        else:
            y_sd = np.sqrt(np.diag(r.sensor_to_marker_cov))
            rejected = axyb_misfit(r, a, b, args.min_rotation_deg)
            if rejected:
                base["axyb_rejected"] = rejected + ": the position-only calibration is used"
        if "axyb_refused" not in base and "axyb_rejected" not in base:
            return HandEye("axyb", np.asarray(r.em_to_optical), np.asarray(r.sensor_to_marker)[:3, 3], {
                **base, "method": "axyb", "em_to_optical": r.em_to_optical.tolist(), "sensor_to_marker": r.sensor_to_marker.tolist(),
                "rotation_sd_deg": list(map(float, r.rotation_sd_deg)), "translation_sd_mm": list(map(float, r.translation_sd_mm)),
                "coil_in_marker_mm": list(map(float, np.asarray(r.sensor_to_marker)[:3, 3])),
                "coil_in_marker_sd_mm": list(map(float, y_sd[3:])),
                "rms_translation_mm": r.rms_translation_mm, "rms_rotation_deg": r.rms_rotation_deg,
                "rotation_spread_deg": list(r.rotation_spread_deg)})
    from tiptrack.commands.calibrate import _prior, poorly_rotated, position_only_with_prior

    method, extra = "position-only", {}
    try:
        # The alternation creeps at the end (steps of 1e-6 mm after 500 iterations): 1 nm is plenty.
        if args.coil_prior is not None:
            raise tt.CalibrationError("hand-eye: rotation about one axis only (a --coil-prior was given)")
        p = tt.hand_eye_position_only(a, b[:, :3, 3], min_rotation_deg=args.min_rotation_deg, max_iterations=5000,
                                      tolerance_mm=1e-6)
    except tt.CalibrationError as e:
        if not poorly_rotated(e):
            raise
        # Too little rotation: position-only with a stated prior on the coil in the marker; the
        # directions the motion does not see are reported with the prior's σ.
        prior, sd = _prior(args)
        p, degenerate = position_only_with_prior(a, b[:, :3, 3], prior, sd)
        method, extra = "position-only-prior", {"refused": str(e), "prior_mm": prior, "prior_sd_mm": sd, "degenerate": degenerate}
    return HandEye(method, np.asarray(p.em_to_optical), np.asarray(p.coil_in_marker), {
        **base, **extra, "method": method, "em_to_optical": p.em_to_optical.tolist(),
        "rotation_sd_deg": list(map(float, p.rotation_sd_deg)), "translation_sd_mm": list(map(float, p.translation_sd_mm)),
        "coil_in_marker_mm": list(map(float, p.coil_in_marker)),
        "coil_in_marker_sd_mm": list(map(float, np.sqrt(np.diag(p.coil_in_marker_cov)))),
        "rms_mm": p.rms_mm, "rotation_spread_deg": list(p.rotation_spread_deg)})


def _refine(opt: Tool, coils: list[Tool], he: dict[str, HandEye], off_ns: int, t_end: int) -> Any:
    """The EM clock offset refined from `off_ns` on the calibration part: each calibrated coil's
    EM position mapped by its hand-eye against its origin through the marker."""
    import tiptrack as tt

    keep = opt.t_ns < t_end
    pairs = [(opt.t_ns[keep], _through_marker(opt.poses[keep], he[e.device].y), e.t_ns, _apply(he[e.device].x, e.poses[:, :3, 3]))
             for e in coils]
    return tt.temporal_refine(pairs, off_ns)


def _optical_jumps(t: np.ndarray, p: np.ndarray, floor_mm: float = 3.0, k_mad: float = 8.0) -> np.ndarray:
    """Optical frames off the line through their two neighbours by more than max(floor_mm,
    k_mad robust σ) and more than either neighbour is (so a wrong frame, not the two beside it)."""
    bad = np.zeros(t.size, dtype=bool)
    if t.size < 3:
        return bad
    w = ((t[1:-1] - t[:-2]) / np.maximum(t[2:] - t[:-2], 1))[:, None]
    d = np.full(t.size, 0.0)
    d[1:-1] = np.linalg.norm(p[1:-1] - (p[:-2] + (p[2:] - p[:-2]) * w), axis=1)
    sigma = 1.4826 * float(np.median(d[1:-1]))
    thr = max(floor_mm, k_mad * sigma)
    loc = np.zeros(t.size, dtype=bool)
    loc[1:-1] = (d[1:-1] >= d[:-2]) & (d[1:-1] >= d[2:])
    return (d > thr) & loc


def _apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ m[:3, :3].T + m[:3, 3]


def _through_marker(poses: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("nij,j->ni", poses[:, :3, :3], y) + poses[:, :3, 3]


def _interp(t_src: np.ndarray, x: np.ndarray, t: np.ndarray, max_gap_ns: int) -> np.ndarray:
    """x (n, d) at times t by linear interpolation; NaN outside or across a gap longer than max_gap_ns."""
    out = np.full((t.size, x.shape[1]), np.nan)
    if t_src.size < 2:
        return out
    j = np.searchsorted(t_src, t)
    ok = (j > 0) & (j < t_src.size)
    jj = np.clip(j, 1, t_src.size - 1)
    gap = t_src[jj] - t_src[jj - 1]
    ok &= gap <= max_gap_ns
    w = np.where(gap > 0, (t - t_src[jj - 1]) / np.maximum(gap, 1), 0.0)
    v = x[jj - 1] + (x[jj] - x[jj - 1]) * w[:, None]
    out[ok] = v[ok]
    return out


# --------------------------------------------------------------------------------------------
# The protocol


def run(args: argparse.Namespace) -> int:
    result, series = dropout_test(args)
    if args.html is not None:
        write_html(result, series, args.html)
        result["html"] = str(args.html / "index.html")
    if args.json:
        json.dump(result, sys.stdout, indent=1, allow_nan=True)
        sys.stdout.write("\n")
    else:
        print("\n".join(table(result)))
    return 0


def dropout_test(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any]]:
    from tiptrack.commands.convert import load_many
    from tiptrack.commands.serve import replay
    from tiptrack.formats import recording

    for x, name in ((args.window_s, "--window-s"), (args.every_s, "--every-s")):
        if not (x > 0):
            raise ValueError(f"{name} must be positive, got {x}")
    if args.window_s >= args.every_s:
        raise ValueError(f"--window-s {args.window_s:g} must be shorter than --every-s {args.every_s:g} (the optical must be seen between dropouts)")
    where = " + ".join(str(p) for p in args.inputs)
    rec, _ = load_many(list(args.inputs), args.file_clock, "auto", args.frame_hz)
    tools = _tools(rec, where)

    # The tools.
    def named(name: str | None, what: str) -> Tool | None:
        if name is None:
            return None
        if name not in tools:
            raise DropoutError(f"{where}: no pose device {name!r} ({what}); the recording has: {', '.join(tools) or 'none'}")
        return tools[name]

    kinds = {n: _kind(t) for n, t in tools.items()}
    opt_named, em_named = named(args.optical, "--optical"), named(args.em, "--em")
    shaft_named = [named(n, "--shaft-coil") for n in (args.shaft_coil or [])]
    opticals = [opt_named] if opt_named else [t for n, t in tools.items() if kinds[n] == "optical"]
    ems = [t for n, t in tools.items() if kinds[n] == "em"]
    if em_named is not None and em_named not in ems:
        ems.append(em_named)
    for t in shaft_named:
        if t is not None and t not in ems:
            ems.append(t)
    if not opticals or not ems:
        listing = ", ".join(f"{n} (clock {t.clock})" for n, t in tools.items()) or "none"
        raise DropoutError(f"{where}: needs an optical tool and an EM coil on it, found {len(opticals)} optical and {len(ems)} EM "
                           f"pose devices among: {listing}; name them with --optical and --em (or each file's clock with --file-clock)")
    for t in [*opticals, *ems]:
        if t.t_ns.size < 10:
            raise DropoutError(f"{where}: {t.device} has {t.t_ns.size} valid samples (a tool never valid?)")

    # The common time span, on each tool's own clock (the offset is at most a second).
    t0 = max(int(t.t_ns[0]) for t in [*opticals, *ems])
    t1 = min(int(t.t_ns[-1]) for t in [*opticals, *ems])
    if t1 - t0 < 10_000_000_000:
        spans = "; ".join(f"{t.device} {t.t_ns[0] / 1e9:.3f} .. {t.t_ns[-1] / 1e9:.3f} s" for t in [*opticals, *ems])
        raise DropoutError(f"{where}: the optical and EM tools share {max(t1 - t0, 0) / 1e9:.1f} s (need 10 s): {spans}")
    cal_s = args.calibrate_s if args.calibrate_s is not None else max(10.0, (t1 - t0) / 3e9)
    t_cal = t0 + int(round(cal_s * 1e9))
    if t_cal + int(args.every_s * 1e9) > t1:
        raise DropoutError(f"{where}: {(t1 - t0) / 1e9:.1f} s of common span leave no dropout window after {cal_s:g} s of calibration")

    # 1. The EM clock against the optical, from the tools' speeds (the best-correlated pair).
    import tiptrack as tt

    cands = []
    for o in opticals:
        for e in ems:
            try:
                r = _temporal(o, e, t_cal, args.max_lag_s)
            except tt.TiptrackError as err:
                cands.append((-1.0, o, e, None, str(err)))
            else:
                cands.append((r.peak_correlation, o, e, r, ""))
    best = max(cands, key=lambda c: c[0])
    if best[3] is None:
        raise DropoutError(f"{where}: no temporal calibration between the optical and EM tools in the first {cal_s:g} s: "
                           + "; ".join(f"{c[1].device}/{c[2].device}: {c[4]}" for c in cands))
    opt = best[1]
    # The coils on the tool: those whose speed follows the marker's (a patient reference coil does
    # not), on the clock of the best one, and any named.
    moving = {c[2].device for c in cands if c[1] is opt and c[3] is not None}
    named_devs = {t.device for t in [em_named, *shaft_named] if t is not None}
    coils = [e for e in ems if (e.clock == best[2].clock and e.device in moving) or e.device in named_devs]
    temporal1 = best[3]
    off_ns = temporal1.offset_ns

    # 2. Hand-eye of every coil with that offset applied.
    he = {}
    refused: dict[str, str] = {}
    for e in coils:
        try:
            he[e.device] = _hand_eye(opt, e, off_ns, t_cal, args)
            if "axyb_rejected" in he[e.device].out:
                e.dof = 5  # its roll is not the tool's: its axis alone is measured, as a 5-DoF coil's
        except (tt.TiptrackError, DropoutError) as err:
            refused[e.device] = f"{type(err).__name__}: {err}"
            if e is em_named:
                raise DropoutError(f"{where}: hand-eye of {e.device} against {opt.device}: {err}") from None
    if not he:
        raise DropoutError(f"{where}: no EM coil could be calibrated against {opt.device} in the first {cal_s:g} s")
    tip = em_named or max((e for e in coils if e.device in he), key=lambda e: float(np.linalg.norm(he[e.device].y)))
    if tip.device not in he:
        raise DropoutError(f"{where}: {tip.device} could not be calibrated against {opt.device}")

    temporal = temporal1
    # 2b. The offset refined on the calibrated coils' positions against the same points through
    # the marker (calib/temporal_refine.rs: the speeds compare two points of a turning tool,
    # the positions one), then the hand-eye again with it, until the offset stays (a hand-eye
    # made at a wrong offset takes up part of the error: each round goes part of the way).
    from tiptrack.commands.calibrate import refine_until_still

    calibrated = [e for e in coils if e.device in he]

    def recalibrate(at_ns: int) -> None:
        for e in calibrated:
            why = he[e.device].out.get("axyb_rejected")
            try:
                he[e.device] = _hand_eye(opt, e, at_ns, t_cal, args)
            except (tt.TiptrackError, DropoutError):
                continue  # its calibration at the last offset stands
            if why is not None:
                he[e.device].out.setdefault("axyb_rejected", why)  # (now a 5-DoF coil: position-only at once)
            if "axyb_rejected" in he[e.device].out:
                e.dof = 5

    off_ns, refined, rr = refine_until_still(off_ns, lambda at_ns: _refine(opt, calibrated, he, at_ns, t_cal), recalibrate)
    off_sd_ns = int(round((rr.uncertainty_s if rr is not None else temporal1.uncertainty_s) * 1e9))
    if rr is not None:
        refined.update(coils=[e.device for e in calibrated],
                       per_coil_ms={e.device: float(x) * 1e3 for e, x in zip(calibrated, rr.pair_offsets_s)})
    # On one rigid tool the tip coil learns its own bias against the optical (the estimator's
    # rigid-tool mode); shaft coils (a flexible tip's, the patent's layout) only when named.
    shaft = [t.device for t in shaft_named if t is not None and t.device in he and t.device != tip.device]
    # The online clock is read from the other coil nearest the marker if there is one (the
    # shortest lever arm: the least orientation noise on the reference point).
    others = sorted((d for d in he if d != tip.device), key=lambda d: float(np.linalg.norm(he[d].y)))
    via = others[0] if others else None
    hx, hy = he[tip.device].x, he[tip.device].y

    # 4. The windows (reference = optical clock), inside the span of the tools chosen.
    t1 = min(int(opt.t_ns[-1]), int(tip.t_ns[-1]) - off_ns)
    windows = []
    w0 = t_cal + int(round((args.every_s - args.window_s) * 1e9))
    while w0 + int(round(args.window_s * 1e9)) <= t1:
        windows.append((w0, w0 + int(round(args.window_s * 1e9))))
        w0 += int(round(args.every_s * 1e9))
    win = np.array(windows, dtype=np.int64)

    def in_windows(t: np.ndarray) -> np.ndarray:
        k = np.searchsorted(win[:, 0], t, side="right") - 1
        return (k >= 0) & (t < win[np.clip(k, 0, None), 1])

    def since_start(t: np.ndarray) -> np.ndarray:
        k = np.clip(np.searchsorted(win[:, 0], t, side="right") - 1, 0, None)
        return (t - win[k, 0]) / 1e9

    # The recording the estimator sees: the optical tool silent in the windows (PlusServer sends
    # nothing for an occluded tool). Files have no arrival times: EM samples arrive at their stamp
    # on the optical clock (calibrated offset), every sample with zero latency.
    from_files = all(s.t_arrival_ns == s.t_sensor_ns for s in rec.samples)
    coil_clock = tip.clock
    kept = []
    for s in rec.samples:
        if s.device == opt.device and in_windows(np.array([s.t_sensor_ns]))[0]:
            continue
        if from_files and s.sensor == coil_clock:
            t_ref = s.t_sensor_ns - off_ns
            s = recording.Sample(s.device, s.sensor, s.t_sensor_ns, t_ref, t_ref, s.type, s.payload, s.status)
        kept.append(s)
    kept.sort(key=lambda s: (s.t_arrival_ns, s.device, s.t_sensor_ns))
    hidden = recording.Recording(rec.header, kept, rec.truth)

    # 3. Each tracker's jitter over the calibration part: the optical's are its noise figures in
    # the estimator and the hidden reference's own covariance (the datasheet's are a volume's
    # accuracy, a bias the reference shares with what is scored against it, not this tracker's
    # sample-to-sample noise here).
    jitter = {t.device: _jitter(t, t_cal if t is opt else t_cal + off_ns, args.position_only) for t in (opt, tip)}
    config = build_config(opt, tip, he, shaft, via, off_ns, args, off_sd_ms=off_sd_ns / 1e6, jitter=jitter)
    work = Path(tempfile.mkdtemp(prefix="tiptrack-dropout-")) if args.keep is None else args.keep
    work.mkdir(parents=True, exist_ok=True)
    hidden_path = recording.write(hidden, work / "hidden.jsonl")

    # The reference: the coil's origin through the optical marker (hidden), and the raw EM coil.
    # Optical frames that jump off their two neighbours (a wrong pose: a phantom or mismatched
    # marker) are not a reference; found from the optical alone, counted and reported.
    ref_t = opt.t_ns
    ref_p = _through_marker(opt.poses, hy)
    jumps = _optical_jumps(ref_t, ref_p)
    hid = in_windows(ref_t)
    n_jumps = int((hid & jumps).sum())
    hid &= ~jumps
    em_t = tip.t_ns - off_ns
    em_p = _apply(hx, tip.poses[:, :3, 3])
    em_gap = int(3 * np.median(np.diff(em_t))) if em_t.size > 2 else 0
    raw_at = _interp(em_t, em_p, ref_t[hid], em_gap)
    raw_err = np.linalg.norm(raw_at - ref_p[hid], axis=1)

    truth = _truth(rec, tip.device)
    methods = args.method or METHODS_DEFAULT
    result: dict[str, Any] = {
        "inputs": [str(p) for p in args.inputs], "optical": opt.device, "em": tip.device, "shaft_coils": shaft,
        "calibrate_s": cal_s, "window_s": args.window_s, "every_s": args.every_s, "n_windows": len(windows),
        "windows_s": [[(a - t0) / 1e9, (b - t0) / 1e9] for a, b in windows], "t0_ns": t0, "common_span_s": (t1 - t0) / 1e9,
        "hidden_optical_samples": int(hid.sum()), "hidden_optical_jumps_excluded": n_jumps,
        "calibration": {
            "temporal": {"offset_ms": temporal.offset_s * 1e3, "sd_ms": temporal.uncertainty_s * 1e3,
                         "peak_correlation": temporal.peak_correlation,
                         "signal": f"speed of {opt.device} and {best[2].device}",
                         "em_coil": best[2].device, "refined": refined, "offset_used_ms": off_ns / 1e6,
                         "offset_used_sd_ms": off_sd_ns / 1e6},
            "handeye": {d: h.out for d, h in he.items()},
            "handeye_refused": refused,
            "jitter": jitter,
        },
        "clock_mode": args.clock,
        "config": config,
        "methods": {},
    }
    if args.keep is not None:
        from tiptrack.formats.toml_out import dumps

        (work / "config.toml").write_text(dumps(config, f"tiptrack dropout-test configuration for {hidden_path}"))
        result["kept"] = {"recording": str(hidden_path), "config": str(work / "config.toml")}
    series: dict[str, Any] = {"t0_ns": t0, "windows": windows, "ref_t": ref_t[hid], "raw_err": raw_err,
                              "since": since_start(ref_t[hid]), "methods": {}}

    # The hidden optical is a reference with its own noise (the marker's, and its orientation noise
    # over the lever to the scored point): the estimator's error against it has covariance
    # P + R_ref, R_ref as the estimator gives the optical's samples (datasheet figures).
    from tiptrack import _tiptrack

    ref_cov = np.asarray(_tiptrack.sensor_measurement_covariance(json.dumps(config), "optical",
                                                                 np.ascontiguousarray(opt.poses[hid], dtype=np.float64)))
    try:
        for m in methods:
            cfg = dict(config, method=m)
            try:
                s = replay(hidden_path, config=cfg)
            except tt.TiptrackError as err:
                result["methods"][m] = {"error": f"{type(err).__name__}: {err}"}
                continue
            o = s["outputs"]
            t_out = np.asarray(o["t_ns"], dtype=np.int64) - int(s["started_ns"])
            tip_out = np.asarray(o["tip_to_reference"])[:, :3, 3]
            cov_out = np.asarray(o["position_cov"])
            gap = int(3e9 / args.rate_hz)
            at = _interp(t_out, tip_out, ref_t[hid], gap)
            kcov = np.clip(np.searchsorted(t_out, ref_t[hid]), 0, max(t_out.size - 1, 0))
            err = at - ref_p[hid]
            good = np.isfinite(err).all(axis=1) & np.isfinite(raw_at).all(axis=1)
            e = np.linalg.norm(err, axis=1)
            nees = np.full(e.size, np.nan)
            nees_own = np.full(e.size, np.nan)
            if t_out.size:
                for i in np.flatnonzero(good):
                    try:
                        nees[i] = float(err[i] @ np.linalg.solve(cov_out[kcov[i]] + ref_cov[i], err[i]))
                        nees_own[i] = float(err[i] @ np.linalg.solve(cov_out[kcov[i]], err[i]))
                    except np.linalg.LinAlgError:
                        pass
            heading = _heading_scores(o, kcov, opt.poses[hid][:, :3, :3], good, config["sensors"][0].get("orientation_noise_deg"))
            em_rep = next((r for r in s.get("sensors", []) if r["sensor"] == "em"), {})
            mres: dict[str, Any] = {
                "hidden_rmse_mm": _rms(e[good]), "hidden_p95_mm": _pct(e[good], 95), "hidden_max_mm": _pct(e[good], 100),
                "raw_em_hidden_rmse_mm": _rms(raw_err[good]), "raw_em_hidden_p95_mm": _pct(raw_err[good], 95),
                "ratio_to_raw_em": _rms(e[good]) / _rms(raw_err[good]) if good.any() and _rms(raw_err[good]) > 0 else float("nan"),
                "hidden_nees": float(np.nanmean(nees[good])) if np.isfinite(nees[good]).any() else float("nan"),
                # Without the reference's own covariance (as if the hidden optical were the truth).
                "hidden_nees_estimate_only": float(np.nanmean(nees_own[good])) if np.isfinite(nees_own[good]).any() else float("nan"),
                "nees_expected": 3.0, "scored_samples": int(good.sum()),
                "clock": em_rep.get("clock", {}), "bias_norm_mm": em_rep.get("bias_norm_mm"),
                "pipeline": s.get("pipeline"), "outputs": int(t_out.size),
                **heading,
            }
            if truth is not None:
                mres["truth"] = _truth_scores(truth, windows, t_out, tip_out, cov_out, em_t, em_p, ref_t, ref_p, gap, em_gap)
            result["methods"][m] = mres
            series["methods"][m] = {"err": e, "good": good, "nees": nees}
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    if truth is not None:
        result["truth_note"] = ("simulator recording: 'truth' scores the same outputs against the coil's true position "
                                "(truth line EM_mm), at the truth times inside the windows")
        result["true_em_clock_offset_ms"] = _true_offset_ms(rec, tip.device)
    return result, series


def _heading_scores(o: dict[str, Any], k: np.ndarray, r_ref: np.ndarray, good: np.ndarray, ref_sd_deg: float | None) -> dict[str, Any]:
    """The output's rotation at the hidden optical frames (the output at or after each, index k)
    against the optical tool's own (its frame is the one the estimator tracks): the rotation's
    and the tool z's RMS error (degrees), and the z's NEES (2 dof, across it) with the output's
    axis covariance plus the reference's orientation noise σ²(I − aa')."""
    if not good.any() or len(o["t_ns"]) == 0:
        return {}
    r_out = np.asarray(o["tip_to_reference"])[k, :3, :3]
    rel = np.einsum("nji,njk->nik", r_out, r_ref)
    angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)))
    a, z = r_out[:, :, 2], r_ref[:, :, 2]
    heading = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", a, z), -1.0, 1.0)))
    out: dict[str, Any] = {"hidden_rotation_rmse_deg": _rms(angle[good]), "hidden_heading_rmse_deg": _rms(heading[good])}
    cov = np.asarray(o.get("axis_cov", np.full((len(o["t_ns"]), 3, 3), np.nan)))[k]
    ref_var = np.radians(ref_sd_deg) ** 2 if ref_sd_deg else 0.0
    nees = []
    for i in np.flatnonzero(good & np.isfinite(cov).all(axis=(1, 2))):
        h = np.array([1.0, 0.0, 0.0]) if abs(a[i, 0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        b1 = h - a[i] * (a[i] @ h)
        b1 /= np.linalg.norm(b1)
        b = np.stack([b1, np.cross(a[i], b1)])
        c = b @ (cov[i] + ref_var * (np.eye(3) - np.outer(a[i], a[i]))) @ b.T
        e = b @ (z[i] - a[i])
        try:
            nees.append(float(e @ np.linalg.solve(c, e)))
        except np.linalg.LinAlgError:
            pass
    if nees:
        out.update({"hidden_heading_nees": float(np.mean(nees)), "heading_nees_expected": 2.0})
    return out


def _jitter(tool: Tool, t_end: int, position_only: bool) -> dict[str, Any]:
    """The tool's jitter over its samples before t_end (tiptrack.pose_jitter), as the noise
    figures the estimator is configured with; a 5-DoF coil's roll is arbitrary, left out."""
    import tiptrack as tt
    from tiptrack import _tiptrack
    from tiptrack.commands.calibrate import jitter_noise

    keep = tool.t_ns < t_end
    kind = _kind(tool) or "em"
    # A 5-DoF coil (or a 6-DoF one taken position-only) has the 5-DoF datasheet figures.
    ds_dof = 5 if kind == "em" and (tool.dof != 6 or position_only) else 6
    pos_ds, rot_ds = _tiptrack.datasheet_noise(kind, ds_dof)
    # A measured jitter below this share of the datasheet's figure is not taken (a tracker that
    # smooths its output shows less jitter than its noise, correlated in time): the estimator's
    # own floor for the noise it finds online (noise_jitter.rs).
    floor = _tiptrack.JITTER_FLOOR
    try:
        j = tt.pose_jitter(tool.t_ns[keep], tool.poses[keep])
    except tt.TiptrackError as err:
        return {"error": f"{type(err).__name__}: {err}", "noise_mm": None, "orientation_noise_deg": None}
    pos, rot = jitter_noise(j, ds_dof)
    assert rot is not None  # ds_dof ≥ 5
    if not (np.isfinite(pos) and np.isfinite(rot)):
        return {"error": "jitter not finite", "noise_mm": None, "orientation_noise_deg": None}
    out: dict[str, Any] = {"position_sd_mm": [float(v) for v in j.position_sd_mm], "orientation_sd_deg": [float(v) for v in j.orientation_sd_deg],
                           "windows": int(j.windows), "datasheet_noise_mm": pos_ds, "datasheet_orientation_noise_deg": rot_ds}
    out["noise_mm"] = max(pos, floor * pos_ds)
    # 3-DoF tools carry no orientation (identity rotations): nothing measured, nothing configured.
    out["orientation_noise_deg"] = max(rot, floor * rot_ds) if tool.dof >= 5 and not (kind == "em" and position_only) else None
    out["floored"] = [k for k, v, m in (("noise_mm", pos, pos_ds), ("orientation_noise_deg", rot, rot_ds)) if v < floor * m]
    return out


def build_config(opt: Tool, tip: Tool, he: dict[str, HandEye], shaft: list[str], via: str | None, off_ns: int,
                 args: argparse.Namespace, off_sd_ms: float = 0.0, jitter: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """The configuration `tiptrack serve --replay REC --config CFG` runs: Reference = the optical
    tracker's frame, the tip = the EM coil's origin (in the marker frame from the hand-eye), each
    tracker's noise as its jitter measured in the calibration part (the datasheet's where it could
    not be; the coil's orientation noise stays the datasheet's). The EM's jitter is what its
    samples scatter by between two of them; the datasheet's figure is a volume's accuracy, the
    field's error with it, which the map carries. (Once the tracker bridging a dropout took the
    coil's own noise without its clock's error, docs/results.md session 20, the coil's jitter
    made the bridged NEES honest: 1.8 → 2.9 on ten lab rooms, the ratio to the raw coil the same.)"""
    from tiptrack.commands.calibrate import clock_search_sd_ms

    jitter = jitter or {}

    def noise(device: str) -> dict[str, float]:
        j = jitter.get(device, {})
        return {k: float(j[k]) for k in ("noise_mm", "orientation_noise_deg") if j.get(k) is not None}

    eye = np.eye(4).tolist()
    em: dict[str, Any] = {"name": "em", "device": tip.device, "kind": "em", "tip_offset_mm": [0.0, 0.0, 0.0],
                          "to_reference": he[tip.device].x.tolist(), "dof": 6 if tip.dof == 6 and not args.position_only else 5}
    if args.clock == "calibrated":
        em.update(clock="configured", clock_offset_ms=off_ns / 1e6)
    else:
        # The online search starts at the temporal calibration's offset (two NDI Track exports can
        # be seconds apart, beyond the default 0 ± 100 ms), within 3σ of it (5–100 ms).
        em.update(clock="online", clock_offset_ms=off_ns / 1e6, clock_offset_sd_ms=clock_search_sd_ms(off_sd_ms * 1e-3, most_ms=100.0))
        if via is not None:
            em.update(clock_via=via, clock_via_offset_mm=[float(v) for v in he[via].y])
        # The clock coil's axis in the marker frame, where the hand-eye gives its rotation: a
        # second timing signal (the coil turning with the marker).
        coil = he[via if via is not None else tip.device]
        if coil.method == "axyb":
            z = np.asarray(coil.out["sensor_to_marker"], dtype=float)[:3, 2]
            em["clock_axis"] = [float(v) for v in z / np.linalg.norm(z)]
    em.update({k: v for k, v in noise(tip.device).items() if k == "noise_mm"})
    if shaft:
        em["shaft_coils"] = [{"device": d, "offset_mm": [float(v) for v in he[d].y]} for d in shaft]
    return {"rate_hz": args.rate_hz, "method": "fused", "clock_reference": "optical", "sensors": [
        {"name": "optical", "device": opt.device, "kind": "optical", "tip_offset_mm": [float(v) for v in he[tip.device].y],
         # The hand-eye's σ of the coil in the marker: a bias of every optical tip (as `calibrate pivot` writes it).
         "tip_offset_sd_mm": float(np.sqrt(np.mean(np.square(he[tip.device].out["coil_in_marker_sd_mm"])))),
         "to_reference": eye, **noise(opt.device)},
        em]}


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def _pct(e: np.ndarray, q: float) -> float:
    return float(np.percentile(e, q)) if e.size else float("nan")


def _coil_index(device: str) -> int | None:
    m = re.match(r"EM(\d+)To", device)
    return int(m.group(1)) if m else None


def _truth(rec: Any, device: str) -> tuple[np.ndarray, np.ndarray] | None:
    k = _coil_index(device)
    if not rec.truth or k is None or "EM_mm" not in rec.truth[0]:
        return None
    t = np.array([x["t_ns"] for x in rec.truth], dtype=np.int64)
    p = np.array([x["EM_mm"][k] for x in rec.truth], dtype=np.float64)
    return t, p


def _true_offset_ms(rec: Any, device: str) -> float | None:
    ss = [s for s in rec.samples if s.device == device and s.status == "OK"]
    if not ss:
        return None
    return float(np.median([s.t_sensor_ns - s.t_true_ns for s in ss]) / 1e6)


def _truth_scores(truth: tuple[np.ndarray, np.ndarray], windows: list[tuple[int, int]], t_out: np.ndarray, tip_out: np.ndarray,
                  cov_out: np.ndarray, em_t: np.ndarray, em_p: np.ndarray, ref_t: np.ndarray, ref_p: np.ndarray, gap: int,
                  em_gap: int) -> dict[str, Any]:
    t, p = truth
    inside = np.zeros(t.size, dtype=bool)
    for a, b in windows:
        inside |= (t >= a) & (t < b)
    tt_, pp = t[inside], p[inside]
    err = _interp(t_out, tip_out, tt_, gap) - pp
    fused = np.linalg.norm(err, axis=1)
    raw = np.linalg.norm(_interp(em_t, em_p, tt_, em_gap) - pp, axis=1)
    opt = np.linalg.norm(_interp(ref_t, ref_p, tt_, 3 * int(np.median(np.diff(ref_t)))) - pp, axis=1)
    ok = np.isfinite(fused) & np.isfinite(raw)
    nees = []
    if t_out.size:
        k = np.clip(np.searchsorted(t_out, tt_), 0, t_out.size - 1)
        for i in np.flatnonzero(ok):
            try:
                nees.append(float(err[i] @ np.linalg.solve(cov_out[k[i]], err[i])))
            except np.linalg.LinAlgError:
                pass
    return {"hidden_rmse_mm": _rms(fused[ok]), "hidden_p95_mm": _pct(fused[ok], 95), "raw_em_hidden_rmse_mm": _rms(raw[ok]),
            "hidden_nees": float(np.mean(nees)) if nees else float("nan"),
            "hidden_optical_rmse_mm": _rms(opt[ok & np.isfinite(opt)]), "samples": int(ok.sum())}


# --------------------------------------------------------------------------------------------
# Output


def table(r: dict[str, Any]) -> list[str]:
    c = r["calibration"]
    tmp = c["temporal"]
    h = c["handeye"][r["em"]]
    sd = h.get("coil_in_marker_sd_mm", [float("nan")] * 3)
    lines = [
        f"tiptrack dropout-test: {' + '.join(Path(p).name for p in r['inputs'])}: optical {r['optical']}, tip = origin of {r['em']}"
        + (f", shaft coils {', '.join(r['shaft_coils'])}" if r["shaft_coils"] else ""),
        f"  calibration on the first {r['calibrate_s']:.1f} s: EM clock offset {tmp['offset_ms']:+.2f} ± {tmp['sd_ms']:.2f} ms "
        f"(peak correlation {tmp['peak_correlation']:.3f})"
        + (f", refined on the coils' positions to {tmp['refined']['offset_ms']:+.2f} ± {tmp['refined']['sd_ms']:.2f} ms"
           if "offset_ms" in tmp.get("refined", {}) else f", not refined ({tmp['refined']['refused']})" if tmp.get("refined") else "")
        + f"; hand-eye {h['method']} over {h['pairs']} pairs "
        f"(offset applied, EM interpolated): coil in marker ({', '.join(f'{v:.1f}' for v in h['coil_in_marker_mm'])}) "
        f"± ({', '.join(f'{v:.2f}' for v in sd)}) mm, EMToOptical ± rotation "
        f"({', '.join(f'{v:.3f}' for v in h['rotation_sd_deg'])})°, translation ({', '.join(f'{v:.2f}' for v in h['translation_sd_mm'])}) mm",
        "  jitter over it (datasheet in brackets; the estimator's noise figures, bar the coil's orientation): " + "; ".join(
            f"{d} " + (f"{j['noise_mm']:.3f} mm ({j['datasheet_noise_mm']:.3f})"
                       + (f", {j['orientation_noise_deg']:.3f}° ({j['datasheet_orientation_noise_deg']:.2f})" if j.get("orientation_noise_deg") is not None else "")
                       + (f" [floored: {', '.join(j['floored'])}]" if j.get("floored") else "")
                       if "error" not in j else f"not measured, datasheet figures ({j['error']})")
            for d, j in c.get("jitter", {}).items()),
        f"  {r['n_windows']} optical dropouts of {r['window_s']:g} s every {r['every_s']:g} s after it "
        f"({r['hidden_optical_samples']} optical samples hidden and scored, {r['hidden_optical_jumps_excluded']} more that jump "
        f"off their neighbours not used as reference); EM clock in the estimator: {r['clock_mode']}",
    ]
    for d, x in c["handeye"].items():
        if "axyb_rejected" in x:
            lines.append(f"  {d}: {x['axyb_rejected']}")
    if r.get("true_em_clock_offset_ms") is not None:
        lines.append(f"  (simulator: the EM clock's true offset is {r['true_em_clock_offset_ms']:+.2f} ms)")
    lines.append(f"  {'method':<12} {'RMSE':>7} {'p95':>7} {'raw EM':>7} {'ratio':>6} {'NEES':>7}   clock in the estimator"
                 + ("   | truth: RMSE  raw EM   NEES" if any("truth" in m for m in r["methods"].values()) else ""))
    for name, m in r["methods"].items():
        if "error" in m:
            lines.append(f"  {name:<12} not run: {m['error']}")
            continue
        ck = m["clock"]
        if ck.get("source") == "online":
            clock = (f"online {ck['offset_ms']:+.1f} ± {ck['offset_sd_ms']:.1f} ms "
                     f"({'converged' if ck['converged'] else 'NOT converged'}, {ck['motion_s']:.1f} s of motion)")
        else:
            clock = f"configured {ck.get('offset_ms', float('nan')):+.2f} ms"
        line = (f"  {name:<12} {m['hidden_rmse_mm']:7.3f} {m['hidden_p95_mm']:7.3f} {m['raw_em_hidden_rmse_mm']:7.3f} "
                f"{m['ratio_to_raw_em']:6.2f} {m['hidden_nees']:7.2f}   {clock}")
        if "truth" in m:
            line += f"   | {m['truth']['hidden_rmse_mm']:6.3f} {m['truth']['raw_em_hidden_rmse_mm']:7.3f} {m['truth']['hidden_nees']:6.2f}"
        lines.append(line)
    lines.append("  mm in the hidden windows against the hidden optical (the coil's origin through the marker); raw EM = the "
                 "calibrated coil at the same times; ratio = RMSE / raw EM; NEES of the stated covariance plus the hidden optical's own (3 if honest)")
    if r.get("html"):
        lines.append(f"  report: {r['html']}")
    return lines


def write_html(r: dict[str, Any], series: dict[str, Any], out: Path) -> Path:
    import html

    from tiptrack.report import _plt

    out.mkdir(parents=True, exist_ok=True)
    plt = _plt()
    t0 = series["t0_ns"]
    ts = (series["ref_t"] - t0) / 1e9
    fig, ax = plt.subplots(figsize=(11, 4.5), dpi=100)
    for k, (a, b) in enumerate(series["windows"]):
        ax.axvspan((a - t0) / 1e9, (b - t0) / 1e9, color="0.55", alpha=0.2, lw=0, label="optical hidden" if k == 0 else None)
    ax.plot(ts, series["raw_err"], ".", ms=3, label="raw EM (calibrated)")
    for name, m in series["methods"].items():
        ax.plot(ts[m["good"]], m["err"][m["good"]], ".", ms=3, label=name)
    ax.set_xlabel(f"time (s from the first common sample; calibration until {r['calibrate_s']:.1f} s)")
    ax.set_ylabel("error against the hidden optical (mm)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "error_vs_time.png")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
    since = series["since"]
    bins = np.linspace(0, r["window_s"], 11)
    centre = 0.5 * (bins[1:] + bins[:-1])

    def binned(e: np.ndarray, keep: np.ndarray) -> np.ndarray:
        k = np.digitize(since[keep], bins) - 1
        return np.array([_rms(e[keep][k == i]) for i in range(len(centre))])

    allk = np.isfinite(series["raw_err"])
    ax.plot(since[allk], series["raw_err"][allk], ".", ms=2, alpha=0.3, color="C0")
    ax.plot(centre, binned(series["raw_err"], allk), "-o", color="C0", label="raw EM (calibrated), RMS per bin")
    for i, (name, m) in enumerate(series["methods"].items(), start=1):
        ax.plot(since[m["good"]], m["err"][m["good"]], ".", ms=2, alpha=0.3, color=f"C{i}")
        ax.plot(centre, binned(m["err"], m["good"]), "-o", color=f"C{i}", label=f"{name}, RMS per bin")
    ax.set_xlabel("time since the dropout began (s)")
    ax.set_ylabel("error against the hidden optical (mm)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "error_since_dropout.png")
    plt.close(fig)

    rows = "".join(
        f"<tr><td>{html.escape(n)}</td>" + ("<td colspan=5>" + html.escape(m["error"]) + "</td></tr>" if "error" in m else
        f"<td>{m['hidden_rmse_mm']:.3f}</td><td>{m['hidden_p95_mm']:.3f}</td><td>{m['raw_em_hidden_rmse_mm']:.3f}</td>"
        f"<td>{m['ratio_to_raw_em']:.2f}</td><td>{m['hidden_nees']:.2f}</td></tr>")
        for n, m in r["methods"].items())
    text = "\n".join(table(r))
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>tiptrack dropout-test</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto}} td,th{{padding:2px 10px;text-align:right}}</style></head><body>
<h1>tiptrack dropout-test</h1>
<p>{html.escape(' + '.join(r['inputs']))}</p>
<table><tr><th>method</th><th>RMSE mm</th><th>p95 mm</th><th>raw EM RMSE mm</th><th>ratio</th><th>NEES</th></tr>{rows}</table>
<pre>{html.escape(text)}</pre>
<h2>Error against time, the hidden windows shaded</h2><img src="error_vs_time.png">
<h2>Error against time since the dropout began</h2><img src="error_since_dropout.png">
<h2>Everything (JSON)</h2><pre>{html.escape(json.dumps(r, indent=1))}</pre>
</body></html>"""
    (out / "index.html").write_text(page, encoding="utf-8")
    return out / "index.html"
