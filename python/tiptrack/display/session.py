"""Putting the display together for a command: the scene (a given volume, or the simulated
patient's phantom), the feed from the service, the page server; `close` ends them."""

from __future__ import annotations

import ipaddress
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from tiptrack.display.feed import Feed, Hub, ellipsoid_axes, sensor_row
from tiptrack.display.scene import Scene, make_scene, read_transform
from tiptrack.display.web import DisplayServer, parse_address


def log(msg: str) -> None:
    print(f"[display] {msg}", file=sys.stderr, flush=True)


@dataclass
class SceneOptions:
    """What the user said about the image (all optional)."""

    volume: str | None = None
    registration: str | None = None
    target: list[float] | None = None
    warn_mm: float = 3.0
    lps: bool = False
    scenario: str | dict[str, Any] | None = None  # a name, or a recording's resolved scenario
    seed: int = 1
    title: str = "tiptrack"
    tmp: list[Any] = field(default_factory=list)


def build_scene(o: SceneOptions) -> Scene:
    """The given volume and registration; with neither and a simulated scenario, its phantom."""
    reg: np.ndarray | None = None
    messages: list[str] = []
    if o.registration:
        try:
            reg = read_transform(o.registration)
        except (OSError, ValueError) as e:
            messages.append(f"registration {o.registration}: {e}")
    target = None if o.target is None else np.asarray(o.target, dtype=float)
    volume = o.volume
    if volume is None and o.scenario is not None:
        from tiptrack.display.phantom import make_phantom

        d = tempfile.TemporaryDirectory(prefix="tiptrack-phantom-")
        o.tmp.append(d)
        ph = make_phantom(o.scenario, d.name, o.seed)
        volume = str(ph.path)
        reg = ph.image_to_reference if reg is None else reg
        target = ph.target_mm if target is None else target
    scene = make_scene(volume, reg, target, o.warn_mm, o.title, lps=o.lps, log=log)
    for m in messages:
        log(m)
    scene.messages[:0] = messages
    return scene


def check_web_address(web: str, allow: list[str] | None) -> None:
    host, _ = parse_address(web)
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = host == "localhost"
    if not loopback and not allow:
        log(f"--web {web}: the page is open to the network (no --allow list): anyone who can reach this port sees it")


class LiveDisplay:
    """The page for a running service: reads the service at ``listen`` as a loopback client."""

    def __init__(self, web: str, listen: str, scene: Scene, allow: list[str] | None = None,
                 tmp: list[Any] | None = None) -> None:
        check_web_address(web, allow)
        self.hub = Hub()
        host, port = listen.rsplit(":", 1)
        if port == "0":
            raise ValueError("--web needs a fixed --listen port (the page reads the service there)")
        target = "127.0.0.1" if host in ("0.0.0.0", "", "[::]", "::") else host
        self.feed = Feed(f"{target}:{port}", self.hub, scene.reference_to_image, scene.warn_mm, log)
        self.server = DisplayServer(web, scene, self.hub, allow=allow, log=log)
        self._tmp = tmp or []

    def start(self) -> "LiveDisplay":
        self.feed.start()
        self.server.start()
        print(f"display: {self.server.url} (open it in a browser)", flush=True)
        return self

    def close(self) -> None:
        self.feed.stop()
        self.server.close()
        self.feed.join(timeout=2)
        for t in self._tmp:
            t.cleanup()


def replay_track(outputs: dict[str, np.ndarray], summary: dict[str, Any], scene: Scene) -> dict[str, Any]:
    """A replay's whole track in image mm, as the page plays it."""
    m = scene.reference_to_image @ np.asarray(outputs["tip_to_reference"])
    r = scene.reference_to_image[:3, :3]
    axes = [ellipsoid_axes(r @ c @ r.T) for c in np.asarray(outputs["position_cov"])]
    r95 = [float(np.linalg.norm(a, axis=0).max()) for a in axes]
    return {"t_ns": [int(t) for t in outputs["t_ns"]], "tip_mm": m[:, :3, 3].round(4).tolist(),
            "heading": m[:, :3, 2].round(5).tolist(), "axes_mm": [a.round(4).tolist() for a in axes], "r95_mm": r95,
            "warnings": [[f"uncertainty {v:.1f} mm at 95 % (limit {scene.warn_mm:g} mm)"] if v > scene.warn_mm else []
                         for v in r95],
            "sensors": [sensor_row(s) for s in summary.get("sensors", [])]}


class ReplayDisplay:
    def __init__(self, web: str, scene: Scene, track: Callable[[], dict[str, Any]], allow: list[str] | None = None,
                 tmp: list[Any] | None = None) -> None:
        check_web_address(web, allow)
        self.server = DisplayServer(web, scene, Hub(), allow=allow, track=track, log=log)
        self._tmp = tmp or []

    def start(self) -> "ReplayDisplay":
        self.server.start()
        print(f"display: {self.server.url} (open it in a browser)", flush=True)
        return self

    def close(self) -> None:
        self.server.close()
        for t in self._tmp:
            t.cleanup()


def add_scene_arguments(p: Any) -> None:
    """The options of the image shown, shared by serve --web, view and demo --live."""
    p.add_argument("--volume", metavar="FILE", help="pre-operative volume (.nii, .nii.gz, .nrrd, .nhdr, .mha, .mhd); "
                   "default with --scenario: a CT-like phantom of the simulated patient")
    p.add_argument("--registration", metavar="FILE", help="ImageToReference: `tiptrack calibrate register --json` output, "
                   "or 16 numbers (default with the phantom: its own; else the identity)")
    p.add_argument("--target", type=float, nargs=3, metavar=("X", "Y", "Z"), help="planned target in image mm")
    p.add_argument("--warn-mm", type=float, default=3.0, metavar="MM",
                   help="warn when the tip's 95%% uncertainty exceeds this (default 3)")
    p.add_argument("--image-lps", action="store_true", help="the registration and target are in LPS image coordinates "
                   "(DICOM / ITK) rather than RAS (NIfTI, the viewer's)")


def scene_options(args: Any, scenario: str | dict[str, Any] | None, seed: int, title: str) -> SceneOptions:
    return SceneOptions(volume=args.volume, registration=args.registration, target=args.target, warn_mm=args.warn_mm,
                        lps=args.image_lps, scenario=scenario, seed=seed, title=title)
