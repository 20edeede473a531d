"""Issue 19: a tracked patient reference on a real PLUS recording.

The landmark recording has `StylusToTracker` and `ReferenceToTracker` from one Polaris; the
reference (the phantom) moves 170 mm in the camera's frame during it. Configured with
`kind = "reference"`, `tiptrack replay` gives the tip relative to the phantom, i.e. what
ReferenceToTracker⁻¹ · StylusToTracker · tip computes frame by frame; without it, the tip is in
the camera's frame, hundreds of mm away.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from test_calibration import LANDMARKS, needs_plus
from tiptrack.cli import main
from tiptrack.formats import plus

# The stylus tip from the first touch's pivot (docs/calibration.md).
TIP = [110.866, 6.100, 2.915]


def _config(path: Path, reference_kind: str) -> Path:
    path.write_text(f"""\
[[sensors]]
name = "reference"
device = "ReferenceToTracker"
kind = "{reference_kind}"

[[sensors]]
name = "stylus"
device = "StylusToTracker"
kind = "optical"
tip_offset_mm = {TIP}
""")
    return path


def _errors(out: Path) -> np.ndarray:
    """|output − ReferenceToTracker⁻¹ · StylusToTracker · tip| at each frame (the first output at
    or after it)."""
    seq = plus.read(LANDMARKS)
    s, r, t = seq.transforms["StylusToTrackerTransform"], seq.transforms["ReferenceToTrackerTransform"], seq.timestamps_ns
    ok = np.isfinite(s).all(axis=(1, 2)) & np.isfinite(r).all(axis=(1, 2))
    tip = np.append(TIP, 1.0)
    direct = np.array([np.linalg.solve(r[i], s[i] @ tip)[:3] for i in np.flatnonzero(ok)])
    o = np.load(out)
    idx = np.searchsorted(o["t_ns"], t[ok])
    keep = idx < len(o["t_ns"])
    return np.linalg.norm(o["tip_to_reference"][idx[keep], :3, 3] - direct[keep], axis=1)


@needs_plus
def test_the_tip_follows_the_moving_phantom_reference(tmp_path: Path) -> None:
    rec = tmp_path / "lm.jsonl"
    assert main(["convert", str(LANDMARKS), "--out", str(rec)]) == 0
    seq = plus.read(LANDMARKS)
    moved = np.nanmax(np.linalg.norm(seq.transforms["ReferenceToTrackerTransform"][:, :3, 3]
                                     - seq.transforms["ReferenceToTrackerTransform"][0, :3, 3], axis=1))
    assert moved > 100.0, "the phantom moves in the camera's frame: the test means something"

    for kind, out in (("reference", tmp_path / "ref.npz"), ("optical", tmp_path / "camera.npz")):
        cfg = _config(tmp_path / f"{kind}.toml", kind)
        assert main(["replay", str(rec), "--config", str(cfg), "--method", "fused", "--out", str(out)]) == 0
    d = _errors(tmp_path / "ref.npz")
    # The estimator's own filtering lags fast moves by a frame or two at 15 Hz; at rest it is the
    # composition itself.
    assert np.median(d) < 0.1 and np.mean(d < 1.0) > 0.8, (np.median(d), np.mean(d < 1.0))
    assert np.median(_errors(tmp_path / "camera.npz")) > 100.0, "without the reference: the camera's frame"
