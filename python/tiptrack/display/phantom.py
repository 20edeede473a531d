"""The simulated patient as a pre-operative CT: a synthetic volume placed with the scenario's
own geometry (its trocar point and axis, its insertion depths), the trocar site and a target.

Image axes are the NIfTI convention (RAS+: x towards the patient's right, y anterior, z
superior), origin at the trocar site; the trocar axis (into the body) is image −y,
so the patient lies supine under an anterior port. ``ImageToReference`` maps these image mm
into the scenario's Reference (the optical tracker's frame).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tiptrack import _tiptrack

#: Hounsfield units of the phantom's tissues (typical CT values).
HU = {"air": -1000, "fat": -100, "soft": 40, "liver": 60, "vessel": 200, "bone": 700, "lesion": 110, "port": 2000}
SPACING_MM = 2.5


@dataclass(frozen=True)
class Phantom:
    path: Path
    image_to_reference: np.ndarray
    #: The planned target in image mm, and the trocar site (the image origin).
    target_mm: np.ndarray
    trocar_mm: np.ndarray


def resolved_scenario(scenario: str | dict[str, Any]) -> dict[str, Any]:
    """A scenario with every default filled in: by name (or .toml path), or as a recording's
    header carries it."""
    if isinstance(scenario, dict):
        return scenario
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10: the same parser as the tomli package
        import tomli as tomllib  # type: ignore[no-redef]
    _, _, text = _tiptrack.scenario_info(scenario)
    return tomllib.loads(text)


def scenario_geometry(scenario: str | dict[str, Any]) -> tuple[np.ndarray, np.ndarray, float]:
    """Fulcrum (mm, Reference), trocar axis (unit, into the body), mean reach past the fulcrum (mm)."""
    s = resolved_scenario(scenario)
    motion = s["motion"]
    axis = np.asarray(motion["trocar_axis"], dtype=float)
    depth = motion["depth_mm"]
    reach = 0.5 * (depth[0] + depth[1]) + float(s.get("instrument", {}).get("flexible_length_mm", 0.0))
    return np.asarray(motion["fulcrum_mm"], dtype=float), axis / np.linalg.norm(axis), reach


def image_to_reference(fulcrum: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Image origin at the fulcrum, image −y along the trocar axis, image z as close to
    Reference −z as the axis allows."""
    y = -axis
    up = np.array([0.0, 0.0, -1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    z = up - y * (up @ y)
    z /= np.linalg.norm(z)
    m = np.eye(4)
    m[:3, :3] = np.column_stack([np.cross(y, z), y, z])
    m[:3, 3] = fulcrum
    return m


def make_phantom(scenario: str | dict[str, Any], out_dir: str | Path, seed: int = 1) -> Phantom:
    """Write ``phantom.nii.gz`` for ``scenario`` into ``out_dir`` (deterministic for a seed)."""
    import nibabel as nib

    fulcrum, axis, reach = scenario_geometry(scenario)
    name = resolved_scenario(scenario).get("name", "scenario")
    # Extent (mm): the trunk about the port, and the instrument's reach inside it.
    lo, hi = np.array([-200.0, -300.0, -160.0]), np.array([200.0, 50.0, 160.0])
    shape = tuple(int(round(v)) + 1 for v in (hi - lo) / SPACING_MM)
    x, y, z = (lo[i] + SPACING_MM * np.arange(shape[i]) for i in range(3))
    X, Y, Z = np.meshgrid(x, y, z, indexing="ij", sparse=True)
    # Trunk: an elliptic cylinder along z whose anterior skin is at the port (y = 0).
    a, b, cy = 170.0, 125.0, -125.0
    r_body = np.sqrt((X / a) ** 2 + ((Y - cy) / b) ** 2) + 0 * Z
    vol = np.full(shape, HU["air"], dtype=np.float32)
    inside = (r_body <= 1.0) & (np.abs(Z) <= 150.0)
    vol[inside] = HU["fat"]
    vol[inside & (r_body <= 0.88)] = HU["soft"]

    def ball(c: tuple[float, float, float], r: tuple[float, float, float]) -> np.ndarray:
        return ((X - c[0]) / r[0]) ** 2 + ((Y - c[1]) / r[1]) ** 2 + ((Z - c[2]) / r[2]) ** 2 <= 1.0

    def rod(cx: float, cyy: float, r: float) -> np.ndarray:
        return ((X - cx) ** 2 + (Y - cyy) ** 2 <= r * r) & inside

    vol[ball((-70.0, -115.0, 40.0), (85.0, 70.0, 75.0)) & inside] = HU["liver"]
    vol[rod(-30.0, -185.0, 12.0)] = HU["vessel"]  # aorta (contrast)
    vol[rod(0.0, -220.0, 20.0)] = HU["bone"]  # vertebral bodies
    vol[rod(0.0, -220.0, 8.0)] = HU["soft"]  # spinal canal
    target = np.array([12.0, -reach, 8.0])
    vol[ball(tuple(target), (9.0, 9.0, 9.0))] = HU["lesion"]
    # The port: a metal ring through the skin at the image origin, along y.
    ring = (np.sqrt(X ** 2 + Z ** 2 + 0 * Y) <= 6.0) & (np.sqrt(X ** 2 + Z ** 2 + 0 * Y) >= 3.5) & (Y >= -12.0) & (Y <= 25.0)
    vol[ring] = HU["port"]
    vol += np.random.default_rng(seed).normal(0.0, 12.0, shape).astype(np.float32)  # CT noise
    affine = np.diag([SPACING_MM, SPACING_MM, SPACING_MM, 1.0])
    affine[:3, 3] = lo
    img = nib.Nifti1Image(np.round(vol).astype(np.int16), affine)
    img.set_sform(affine, code=1)  # scanner (patient) mm
    img.set_qform(affine, code=1)
    img.header["descrip"] = f"tiptrack phantom of {name}"[:79].encode()
    out = Path(out_dir) / "phantom.nii.gz"
    nib.save(img, out)
    return Phantom(out, image_to_reference(fulcrum, axis), target, np.zeros(3))
