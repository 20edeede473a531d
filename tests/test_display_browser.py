"""The display in a real browser (issue 15): `tiptrack serve --scenario S --connect --truth --web`
on loopback, headless Debian Chromium driven by Playwright (its own browser download is never used).

The page is opened first; only once it has loaded and drawn the volume does `tiptrack simulate S
--igtl-serve --realtime --truth` start playing PlusServer (tests/data/display-occlusion.toml:
nominal, a 10 s optical blackout at 90 s), so the scenario's clock and the page's start do not
race on a slow machine. The tests follow the run in order: the page loads with nothing fetched from off the
machine and the volume renders; the tip marker (NiiVue's crosshair, found in the pixels) sits
where the page's own projection puts the true tip and moves with it; the warning appears and
the optical reads stale during the blackout; the latency records are consistent. Screenshots go
to $TIPTRACK_DISPLAY_SHOTS if set (docs/display.md's were made so), else to a temporary folder.
Nothing is timed: every wait is for a state, with a generous limit.
"""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pytest

playwright_api = pytest.importorskip("playwright.sync_api")
from PIL import Image  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
# Debian's chromium as root, headless, with nothing phoning out (the machine's network is closed).
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SCENARIO = Path(__file__).parent / "data" / "display-occlusion.toml"
OCCLUSION_S = (90.0, 100.0)
WAIT_MS = 90_000  # a limit for a state to be reached on a loaded machine, not a speed claim

if not Path(CHROMIUM).exists():
    pytest.skip(f"{CHROMIUM} is missing (Debian's chromium; .ci/run installs it)", allow_module_level=True)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_serve(*extra: str, duration: float = 300.0) -> tuple[subprocess.Popen[str], str]:
    """`tiptrack serve --web` in a subprocess; returns it and the page's URL once printed."""
    web, listen = free_port(), free_port()
    cmd = [sys.executable, "-m", "tiptrack.cli", "serve", "--listen", f"127.0.0.1:{listen}",
           "--web", f"127.0.0.1:{web}", "--duration", str(duration), *extra]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout is not None
    line = p.stdout.readline()
    if not line.startswith("display: "):
        p.kill()
        raise AssertionError(f"serve --web did not print the page's URL: {line!r}; stderr: {p.communicate()[1]}")
    return p, line.split()[1]


def stop(p: subprocess.Popen[str]) -> tuple[str, str]:
    if p.poll() is None:
        p.send_signal(signal.SIGINT)  # Ctrl-C: the service ends cleanly and prints its summary
    try:
        return p.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.communicate()


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = Path(os.environ.get("TIPTRACK_DISPLAY_SHOTS") or tmp_path_factory.mktemp("display-shots"))
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with playwright_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


class Live:
    """The module's live run: the service, its page, and what the page fetched."""

    def __init__(self, browser: Any) -> None:
        plus = free_port()
        self.proc, self.url = start_serve("--scenario", str(SCENARIO), "--connect", f"127.0.0.1:{plus}", "--truth")
        self.page = browser.new_page(viewport={"width": 1400, "height": 850}, device_scale_factor=1)
        self.page.set_default_timeout(WAIT_MS)
        self.requests: list[str] = []
        self.page.on("request", lambda r: self.requests.append(r.url))
        self.page.goto(self.url)
        self.wait("window.tiptrack && window.tiptrack.ready")
        self.sim = subprocess.Popen([sys.executable, "-m", "tiptrack.cli", "simulate", str(SCENARIO), "--igtl-serve",
                                     f"127.0.0.1:{plus}", "--realtime", "--truth"],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.wait("window.tiptrack.shown !== null")

    def wait(self, js: str) -> None:
        # Polled on a timer: the page's own frames are what is being tested.
        self.page.wait_for_function(js, polling=100, timeout=WAIT_MS)

    def scenario_s(self) -> float:
        """The scenario's time of the tip shown: from the first output the page received."""
        return float(self.js("(tiptrack.shown.t_ns - tiptrack.firstTipNs) / 1e9"))

    def js(self, expr: str) -> Any:
        return self.page.evaluate(expr)

    def canvas(self) -> np.ndarray:
        """The canvas' pixels as shown (a clip of the page: no wait for a 'stable' element, which
        a page drawing a frame a second on a loaded machine may never be)."""
        box = self.js("(() => { const r = document.getElementById('gl').getBoundingClientRect(); "
                      "return {x: r.x, y: r.y, width: r.width, height: r.height}; })()")
        png = self.page.screenshot(clip=box)
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)

    def axial(self) -> tuple[int, int, int, int]:
        tiles = self.js("tiptrack.tiles()")
        lt = next(t["ltwh"] for t in tiles if t["axCorSag"] == 0)
        return tuple(int(round(v)) for v in lt)  # type: ignore[return-value]


@pytest.fixture(scope="module")
def live(browser: Any) -> Iterator[Live]:
    lv = Live(browser)
    yield lv
    if not lv.page.is_closed():
        lv.page.close()
    for p in (lv.proc, lv.sim):
        if p.poll() is None:
            stop(p)


def crosshair(img: np.ndarray, ltwh: tuple[int, int, int, int]) -> tuple[float, float]:
    """Where NiiVue's crosshair (pure green, the tip marker) crosses in a tile: the middle of the
    columns and of the rows that its lines fill (a line may be more than a pixel wide)."""
    x0, y0, w, h = ltwh
    tile = img[y0:y0 + h, x0:x0 + w]
    green = (tile[..., 1] > 180) & (tile[..., 0] < 90) & (tile[..., 2] < 90)
    cols, rows = green.sum(axis=0), green.sum(axis=1)
    assert cols.max() > 0.3 * h and rows.max() > 0.3 * w, "no crosshair line found in the axial tile"

    def middle(counts: np.ndarray) -> float:
        idx = np.flatnonzero(counts >= 0.5 * counts.max())
        assert idx.max() - idx.min() < 6, f"not one line: {idx}"
        return float(idx.mean()) + 0.5

    return x0 + middle(cols), y0 + middle(rows)


def test_page_loads_from_loopback_and_the_volume_renders(live: Live, shots: Path) -> None:
    img = live.canvas()
    x0, y0, w, h = live.axial()
    tile = img[y0:y0 + h, x0:x0 + w].mean(axis=2)
    back = img[2, 2].mean()  # the canvas' background colour, outside the tiles
    # A blank canvas is one colour; the phantom's slice has air, fat, soft tissue and bone.
    assert np.mean(np.abs(tile - back) > 10) > 0.3
    assert tile.std() > 20
    assert live.js("tiptrack.volumeLoaded") and live.js("tiptrack.messages") == []
    off = [u for u in live.requests if not u.startswith(live.url)]
    assert off == [], f"the page fetched from off the machine: {off}"
    assert any(u.endswith("/vendor/niivue.js") for u in live.requests)
    live.page.screenshot(path=str(shots / "display-live.png"))


def test_tip_marker_follows_the_projected_truth(live: Live, shots: Path) -> None:
    axial = live.js("tiptrack.SLICE_TYPE.AXIAL")
    positions = []
    for k in range(3):
        if k:
            # Let the tip move on (in the slice's plane) before looking again.
            first = json.dumps(positions[0][1])
            live.js("tiptrack.resume()")
            live.wait(f"Math.hypot(tiptrack.shown.tip_mm[0] - {first}[0], tiptrack.shown.tip_mm[1] - {first}[1]) > {6 * k}")
        # Freeze: the page keeps the frame it shows; its state says which tip that frame is.
        live.js("tiptrack.freeze()")
        live.wait("tiptrack.painting === null")
        shown = live.js("tiptrack.shown")
        assert shown["truth_mm"] is not None, "the page got no TrueTipToReference (serve --truth)"
        marker = crosshair(live.canvas(), live.axial())
        at_tip = live.js(f"tiptrack.canvasPos({json.dumps(shown['tip_mm'])}, {axial})")
        # The truth projected onto the axial slice shown (which is at the fused tip's z).
        truth_in_slice = [*shown["truth_mm"][:2], shown["tip_mm"][2]]
        at_truth = live.js(f"tiptrack.canvasPos({json.dumps(truth_in_slice)}, {axial})")
        # The marker is drawn where the fused tip projects (to the pixel), and the fused tip is
        # within a few pixels of the truth (≈ 1 px per mm here; the fusion error is ~1 mm).
        assert np.hypot(marker[0] - at_tip["x"], marker[1] - at_tip["y"]) <= 1.5
        assert np.hypot(marker[0] - at_truth["x"], marker[1] - at_truth["y"]) <= 4.0
        positions.append((marker, shown["tip_mm"]))
    live.js("tiptrack.resume()")
    moved = [np.hypot(*np.subtract(p[0], positions[0][0])) for p in positions]
    assert moved[1] > 3 and moved[2] > 3, f"the marker did not move with the tip: {positions}"
    live.page.screenshot(path=str(shots / "display-tracking.png"))


def test_warning_and_stale_optical_during_the_blackout_and_clear_after(live: Live, shots: Path) -> None:
    live.wait("document.querySelector('#sensors tr[data-sensor=optical]')?.dataset.state === 'stale'")
    live.wait("!document.getElementById('warning').hidden")
    # (Scenario time counted from the first fused output, which comes a little after the start.)
    assert OCCLUSION_S[0] - 3 <= live.scenario_s() <= OCCLUSION_S[1] + 1, live.scenario_s()
    text = live.js("document.getElementById('warning').textContent")
    assert "only em2 is left" in text, text  # the one sensor left is named
    assert live.js("document.querySelector('#sensors tr[data-sensor=em2]')?.dataset.state") == "live"
    live.wait(f"(tiptrack.shown.t_ns - tiptrack.firstTipNs) / 1e9 > {OCCLUSION_S[0] + 4}")  # EM alone for a while
    r95_em_only = live.js("tiptrack.shown.r95_mm")
    live.js("tiptrack.freeze()")
    live.wait("tiptrack.painting === null")
    live.page.screenshot(path=str(shots / "display-occluded.png"))
    live.js("tiptrack.resume()")
    # The optical back: live again, the warning gone, the ellipsoid shrunk.
    live.wait("document.querySelector('#sensors tr[data-sensor=optical]')?.dataset.state === 'live'")
    live.wait("document.getElementById('warning').hidden")
    live.wait(f"(tiptrack.shown.t_ns - tiptrack.firstTipNs) / 1e9 > {OCCLUSION_S[1] + 2}")
    r95_both = live.js("tiptrack.shown.r95_mm")
    assert r95_em_only > r95_both, (r95_em_only, r95_both)


def test_latency_records_are_consistent(live: Live, shots: Path) -> None:
    lat = live.js("tiptrack.latency")
    assert len(lat) > 10
    seq = [x["seq"] for x in lat]
    assert seq == sorted(seq)
    for x in lat:
        # Each drawn tip: stamped by the service, read by the page server, arrived in the page,
        # then painted, in that order (one machine, one wall clock).
        assert x["t_ns"] <= x["recv_ns"] <= x["arrived_ms"] * 1e6 + 1e6
        assert x["arrived_ms"] <= x["painted_ms"]
    to_pixel = np.array([x["painted_ms"] - x["t_ns"] / 1e6 for x in lat])
    fps = live.js("tiptrack.frames.length")
    figures = {"n": len(lat), "output_to_pixel_ms": {"p50": float(np.percentile(to_pixel, 50)),
                                                    "p95": float(np.percentile(to_pixel, 95))},
               "frames_last_second": fps, "tips_drawn_last_second": live.js("tiptrack.updates.length"),
               "load_average": os.getloadavg()}
    print("display latency:", json.dumps(figures))
    (shots / "latency.json").write_text(json.dumps(figures, indent=1))


def test_summary_counts_the_page_as_a_client(live: Live) -> None:
    live.page.close()
    stop(live.sim)
    out, err = stop(live.proc)
    assert "clients accepted" in out, out
    assert "Traceback" not in err, err


def _messages(browser: Any, *extra: str) -> tuple[list[str], str]:
    """The page's messages for a run with a problem; the service fuses on (the page gets tips)."""
    proc, url = start_serve("--scenario", str(SCENARIO), *extra)
    page = browser.new_page(viewport={"width": 1200, "height": 700})
    try:
        page.goto(url)
        page.wait_for_function("window.tiptrack && window.tiptrack.ready && window.tiptrack.shown !== null",
                               polling=100, timeout=WAIT_MS)
        msgs = page.evaluate("tiptrack.messages")
    finally:
        page.close()
        _, err = stop(proc)
    return msgs, err


def test_unreadable_volume_and_non_rigid_registration_are_said(browser: Any, tmp_path: Path) -> None:
    bad = tmp_path / "broken.nii.gz"
    bad.write_bytes(b"not a volume at all" * 50)
    reg = tmp_path / "scaled.txt"
    reg.write_text("1.1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    msgs, err = _messages(browser, "--volume", str(bad), "--registration", str(reg))
    text = " ".join(msgs)
    assert "broken.nii.gz could not be read by the viewer" in text, msgs
    assert "ImageToReference is not rigid" in text, msgs
    # Both in the service's log too; the service fused on (the tip reached the page).
    assert "page: volume broken.nii.gz could not be read" in err and "is not rigid" in err, err


def test_target_outside_the_volume_is_said(browser: Any) -> None:
    msgs, err = _messages(browser, "--target", "0", "0", "900")
    assert any("outside the volume" in m for m in msgs), msgs
    assert "outside the volume" in err, err
