"""What the page shows besides the live tip: the volume, its registration, the target, and the
problems with them, each a clear message for the page and the log (the service fuses on)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: Formats NiiVue reads that a pre-operative volume comes in (a .mhd brings its data file).
VOLUME_SUFFIXES = (".nii", ".nii.gz", ".nrrd", ".nhdr", ".mha", ".mhd")
#: LPS (DICOM, ITK, most .nrrd / .mha) to RAS (NIfTI, NiiVue's world): x and y change sign.
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def read_transform(path: str | Path) -> np.ndarray:
    """A 4×4 from ``tiptrack calibrate register --json`` output (its ``matrix``), a JSON 4×4,
    or a text file of 16 numbers."""
    text = Path(path).read_text(encoding="utf-8")
    try:
        obj: Any = json.loads(text)
        m = np.asarray(obj["matrix"] if isinstance(obj, dict) else obj, dtype=float)
    except (ValueError, KeyError, TypeError):
        m = np.array(text.replace(",", " ").split(), dtype=float)
    if m.size != 16:
        raise ValueError(f"{path}: a 4x4 transform needs 16 numbers, found {m.size}")
    return m.reshape(4, 4)


def rigid_problem(m: np.ndarray) -> str | None:
    """Why ``m`` is not a rigid transform (the checks of ``tiptrack.rigid_inverse``), or None."""
    import tiptrack

    try:
        tiptrack.rigid_inverse(m)
    except tiptrack.TiptrackError as e:
        return "is not rigid: " + str(e).removeprefix("rigid_inverse: ").removeprefix("T's ").removeprefix("T ")
    return None


@dataclass
class Scene:
    """The volume to serve, ``ImageToReference`` (image = NiiVue's RAS world mm), the target."""

    volume: Path | None
    image_to_reference: np.ndarray
    target_mm: np.ndarray | None = None
    warn_mm: float = 3.0
    title: str = ""
    messages: list[str] = field(default_factory=list)

    @property
    def reference_to_image(self) -> np.ndarray:
        import tiptrack

        return tiptrack.rigid_inverse(self.image_to_reference)

    def files(self) -> dict[str, Path]:
        """Files the page may fetch by name: the volume and, for a .mhd / .nhdr, its data file."""
        if self.volume is None:
            return {}
        out = {self.volume.name: self.volume}
        if self.volume.suffix in (".mhd", ".nhdr"):
            for line in self.volume.read_text(errors="replace").splitlines():
                key, _, value = line.partition("=" if self.volume.suffix == ".mhd" else ":")
                if key.strip().lower() in ("elementdatafile", "data file", "datafile") and value.strip() != "LOCAL":
                    p = self.volume.parent / Path(value.strip()).name
                    out[p.name] = p
        return out

    def as_json(self) -> dict[str, Any]:
        return {"volume": None if self.volume is None else f"/volume/{self.volume.name}",
                "image_to_reference": self.image_to_reference.tolist(),
                "target_mm": None if self.target_mm is None else self.target_mm.tolist(),
                "warn_mm": self.warn_mm, "title": self.title, "messages": list(self.messages)}


def make_scene(volume: str | Path | None, registration: np.ndarray | None, target_mm: np.ndarray | None,
               warn_mm: float, title: str, lps: bool = False, log: Any = print) -> Scene:
    """Check what was given; every problem becomes a message (the page and the log say it) and
    the display goes on with what is usable: no volume, or the identity registration."""
    messages: list[str] = []
    vol: Path | None = None
    if volume is not None:
        p = Path(volume)
        name = p.name.lower()
        if not p.is_file():
            messages.append(f"volume {p}: no such file; showing the tip without an image")
        elif not name.endswith(VOLUME_SUFFIXES):
            messages.append(f"volume {p}: not a format the viewer reads ({', '.join(VOLUME_SUFFIXES)})")
        else:
            vol = p.resolve()
    reg = np.eye(4)
    if registration is not None:
        why = rigid_problem(registration)
        if why:
            messages.append(f"ImageToReference {why}; the tip is shown in Reference coordinates instead, "
                            "which do not match the image")
        else:
            reg = np.asarray(registration, dtype=float) @ (LPS_TO_RAS if lps else np.eye(4))
    if target_mm is not None and lps:
        target_mm = (LPS_TO_RAS @ np.append(target_mm, 1.0))[:3]
    for m in messages:
        log(m)
    return Scene(vol, reg, None if target_mm is None else np.asarray(target_mm, float), warn_mm, title, messages)
