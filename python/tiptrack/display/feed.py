"""The display's view of the service: one more loopback OpenIGTLink client of ``serve``.

It reads what Slicer reads (``TipToReference``, ``TipCovariance``, ``<sensor>Status``,
``TipTrackStatus``, ``TrueTipToReference`` with ``--truth``) through the project's codec, turns
each fused tip into what the page draws (image mm, heading, the 95 % ellipsoid's axes, the
warnings) and hands it to every open page through a bounded drop-oldest queue. The service
already gives this client its own bounded queue, so neither a slow page nor this thread can make
the estimator, Slicer's stream or the recording wait.
"""

from __future__ import annotations

import json
import socket
import sys
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from tiptrack import _tiptrack

#: χ²(3) quantile at 0.95: the 95 % ellipsoid of a 3-D Gaussian is xᵀΣ⁻¹x ≤ 7.815 (scipy.stats.chi2.ppf(0.95, 3)).
CHI2_3_95 = 7.814727903251178
#: Status events a page may fall behind before the oldest is dropped.
PAGE_QUEUE = 64
#: Tip positions in the trail: the last 1.5 s at 60 Hz (sent every second one).
TRAIL = 90


class Subscriber:
    """One page's queue, bounded: status events drop their oldest (counted) when full; tips are
    sent on credit, newest only. A page returns a credit for each tip it has drawn, so a page that
    draws slowly gets fewer, newer tips instead of a backlog in the browser (the browser reads the
    socket eagerly, so the socket alone would not hold one back)."""

    CREDIT = 2  # one tip being drawn, one on the way

    def __init__(self, maxlen: int = PAGE_QUEUE) -> None:
        self.events: deque[str] = deque(maxlen=maxlen)
        self.tip: str | None = None
        self.credit = self.CREDIT
        self.dropped = 0
        self.ready = threading.Condition()

    def put(self, text: str, kind: str = "") -> None:
        with self.ready:
            if kind == "tip":
                if self.tip is not None:
                    self.dropped += 1  # replaced by a newer one before it could be sent
                self.tip = text
            else:
                if len(self.events) == self.events.maxlen:
                    self.dropped += 1
                self.events.append(text)
            self.ready.notify()

    def ack(self) -> None:
        with self.ready:
            self.credit = min(self.credit + 1, self.CREDIT)
            self.ready.notify()

    def _has(self) -> bool:
        return bool(self.events) or (self.tip is not None and self.credit > 0)

    def take(self, timeout: float) -> list[str]:
        with self.ready:
            if not self._has():
                self.ready.wait(timeout)
            out = list(self.events)
            self.events.clear()
            if self.tip is not None and self.credit > 0:
                out.append(self.tip)
                self.tip = None
                self.credit -= 1
            return out


class Hub:
    """Fan-out to the open pages; `publish` never blocks on a page."""

    def __init__(self) -> None:
        self._subs: dict[str, Subscriber] = {}
        self._lock = threading.Lock()
        self.last: dict[str, str] = {}  # the newest event of each kind, for a page that opens late

    def subscribe(self, page: str) -> Subscriber:
        s = Subscriber()
        with self._lock:
            self._subs[page] = s
            for kind, text in self.last.items():
                s.put(text, kind)
        return s

    def unsubscribe(self, page: str, s: Subscriber) -> None:
        with self._lock:
            if self._subs.get(page) is s:
                del self._subs[page]

    def ack(self, page: str) -> bool:
        with self._lock:
            s = self._subs.get(page)
        if s is not None:
            s.ack()
        return s is not None

    def publish(self, kind: str, event: dict[str, Any]) -> None:
        event["kind"] = kind
        text = json.dumps(event, separators=(",", ":"))
        with self._lock:
            self.last[kind] = text
            subs = list(self._subs.values())
        for s in subs:
            s.put(text, kind)

    @property
    def dropped(self) -> int:
        with self._lock:
            return sum(s.dropped for s in self._subs.values())


def ellipsoid_axes(cov: np.ndarray) -> np.ndarray:
    """The 95 % ellipsoid's semi-axes as the columns of a 3×3 matrix (mm)."""
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    return v * np.sqrt(CHI2_3_95 * np.clip(w, 0.0, None))


def sensor_state(r: dict[str, Any]) -> str:
    """live / out of view (samples arrive, none valid) / stale (nothing arrives)."""
    if r.get("stale"):
        return "stale"
    return "live" if r.get("line_of_sight") else "out of view"


def sensor_row(r: dict[str, Any]) -> dict[str, Any]:
    """What the sensor panel shows of a ``<sensor>Status`` report."""
    row: dict[str, Any] = {"sensor": r.get("sensor"), "device": r.get("device"), "state": sensor_state(r),
                           "ms_since_valid": r.get("ms_since_valid"), "received": r.get("received", 0),
                           "valid": r.get("valid", 0),
                           "rejected": {k: r.get(k, 0) for k in ("invalid_status", "bad_crc", "malformed")}}
    est = r.get("estimator") or {}
    if est:
        # Refused by the estimator (held back by a clock, gated, clutter, no reference pose, ...).
        row["rejected"]["by_estimator"] = est.get("rejected", 0)
        row["used"] = est.get("updates", 0)
        d = est.get("disagreement") or {}
        if d.get("alarms"):
            row["disagreement"] = {"with": d.get("with"), "alarms": d["alarms"], "offset_mm": d.get("offset_norm_mm")}
    c = r.get("clock") or {}
    if c:
        row["clock"] = {k: c.get(k) for k in ("source", "reference", "offset_ms", "offset_sd_ms", "drift_ppm", "converged")}
    e = r.get("em_correction")
    if e and e.get("tip_bias_mm") is not None:
        cov = e.get("tip_bias_cov")
        row["em_distortion_mm"] = float(np.linalg.norm(e["tip_bias_mm"]))
        row["em_distortion_sd_mm"] = float(np.sqrt(np.trace(np.asarray(cov)) / 3)) if cov else None
        row["em_method"] = e.get("method")
    if r.get("bias_norm_mm") is not None:
        row["bias_mm"] = r["bias_norm_mm"]  # against the clock reference, where its clock is found online
    return row


class Feed(threading.Thread):
    """Connect to the service at ``address`` (retrying while it starts), decode, publish."""

    def __init__(self, address: str, hub: Hub, reference_to_image: np.ndarray, warn_mm: float = 3.0,
                 log: Any = None) -> None:
        super().__init__(name="tiptrack-display-feed", daemon=True)
        host, port = address.rsplit(":", 1)
        self.address = (host.strip("[]"), int(port))
        self.hub = hub
        self.reference_to_image = np.asarray(reference_to_image, dtype=float)
        self.warn_mm = warn_mm
        self.log = log or (lambda msg: print(f"[display] {msg}", file=sys.stderr, flush=True))
        self._halt = threading.Event()
        self._tip: tuple[int, np.ndarray] | None = None
        self._truth: np.ndarray | None = None
        self.sensors: dict[str, dict[str, Any]] = {}
        self.service: dict[str, Any] = {}
        self.tips = 0
        self.trail: deque[list[float]] = deque(maxlen=TRAIL)
        self.connected = threading.Event()

    def stop(self) -> None:
        self._halt.set()

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                with socket.create_connection(self.address, timeout=0.5) as s:
                    s.settimeout(0.2)
                    self.connected.set()
                    self._read(s)
            except OSError:
                pass  # the service not listening yet, or gone: try again
            self._halt.wait(0.1)

    def _read(self, s: socket.socket) -> None:
        stream = _tiptrack.IgtlStream()
        while not self._halt.is_set():
            try:
                data = s.recv(65536)
            except socket.timeout:
                continue
            if not data:
                return
            for type_name, device, t_ns, payload in stream.push(data):
                self._on_message(type_name, device, t_ns, payload)

    def _image(self, m: np.ndarray) -> np.ndarray:
        return self.reference_to_image @ m

    def _on_message(self, type_name: str, device: str, t_ns: int, payload: Any) -> None:
        if type_name == "TRANSFORM" and device == "TipToReference":
            self._tip = (t_ns, np.asarray(payload))
        elif type_name == "TRANSFORM" and device == "TrueTipToReference":
            self._truth = self._image(np.asarray(payload))[:3, 3]
        elif type_name == "STRING" and device == "TipCovariance" and self._tip is not None:
            self._on_tip(json.loads(payload))
        elif type_name == "STRING" and device == "TipTrackStatus":
            self.service = json.loads(payload)
        elif type_name == "STRING" and device.endswith("Status"):
            r = json.loads(payload)
            self.sensors[r.get("sensor", device[:-6])] = sensor_row(r)
            self.hub.publish("sensors", {"t_ns": t_ns, "sensors": list(self.sensors.values()),
                                         "warnings": self._sensor_warnings()})

    def _sensor_warnings(self) -> list[str]:
        live = [n for n, r in self.sensors.items() if r["state"] == "live"]
        if len(self.sensors) > 1 and len(live) <= 1:
            return [f"only {live[0]} is left" if live else "no sensor is live"]
        return []

    def _on_tip(self, c: dict[str, Any]) -> None:
        _, m = self._tip  # type: ignore[misc]
        recv_ns = time.time_ns()
        tip = self._image(m)
        r_img = self.reference_to_image[:3, :3]
        cov = r_img @ np.asarray(c["position_covariance_mm2"], dtype=float) @ r_img.T
        axes = ellipsoid_axes(cov)
        r95 = float(np.linalg.norm(axes, axis=0).max())
        warnings = self._sensor_warnings()
        if r95 > self.warn_mm:
            warnings.insert(0, f"uncertainty {r95:.1f} mm at 95 % (limit {self.warn_mm:g} mm)")
        self.tips += 1
        self.trail.append(tip[:3, 3].round(3).tolist())
        self.hub.publish("tip", {
            "t_ns": c["t_ns"], "recv_ns": recv_ns, "seq": self.tips,
            "tip_mm": tip[:3, 3].tolist(), "heading": tip[:3, 2].tolist(), "axes_mm": axes.tolist(), "r95_mm": r95,
            "sources": c.get("sources", []), "truth_mm": None if self._truth is None else self._truth.tolist(),
            "warnings": warnings, "dropped": self.hub.dropped, "trail_mm": list(self.trail)[::-2][::-1]})
