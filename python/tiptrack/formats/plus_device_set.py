"""PLUS device-set files (``PlusDeviceSet_*.xml``): the trackers, their tools and what PlusServer sends.

>>> ds = read("PlusDeviceSet_Server_NDIAurora_NDIPolaris.xml")
>>> [(d.id, d.type, d.tools) for d in ds.trackers]
[('EmTracker', 'AuroraTracker', ('Pointer',)), ('OpticalTracker', 'PolarisTracker', ('Stylus', 'Reference'))]
>>> ds.servers[0].port, ds.sent_transforms()
(18944, ['ReferenceToOpticalTracker', 'StylusToOpticalTracker', 'PointerToEmTracker'])

Only what tiptrack needs is read: each ``DataCollection/Device`` with ``Tool`` data sources (its
``Id``, ``Type``, ``AcquisitionRate``, ``ToolReferenceFrame``), the fixed transforms of
``CoordinateDefinitions`` (e.g. a pivot calibration ``StylusTipToStylus``) and each
``PlusOpenIGTLinkServer`` (``ListeningPort`` and ``DefaultClientInfo/TransformNames``). Devices
without tools (``VirtualMixer``, video sources) are kept out. Errors are :class:`FormatError`s
naming the file (and the line, for XML that does not parse).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tiptrack.formats import FormatError

__all__ = ["TrackerDevice", "Server", "DeviceSet", "read", "DEFAULT_TOOL_REFERENCE_FRAME"]

# PLUS's default when a device gives no ToolReferenceFrame (PlusLib docs/devices, e.g. DeviceNDI.md).
DEFAULT_TOOL_REFERENCE_FRAME = "Tracker"


@dataclass(frozen=True)
class TrackerDevice:
    """A ``Device`` with tools: ``TrackerDevice("OpticalTracker", "PolarisTracker", 20.0, "OpticalTracker", ("Stylus",))``."""

    id: str
    type: str
    acquisition_rate_hz: float | None  # None: not given (the device's own default applies)
    tool_reference_frame: str
    tools: tuple[str, ...]

    def transform_of(self, tool: str) -> str:
        """The name PLUS gives the tool's pose on this tracker: ``<Tool>To<ToolReferenceFrame>``."""
        return f"{tool}To{self.tool_reference_frame}"


@dataclass(frozen=True)
class Server:
    """A ``PlusOpenIGTLinkServer``: its port and the transform names it sends (None: no list given)."""

    port: int
    transform_names: tuple[str, ...] | None


@dataclass(frozen=True)
class DeviceSet:
    path: Path
    name: str
    trackers: tuple[TrackerDevice, ...]
    servers: tuple[Server, ...]
    # ``CoordinateDefinitions``: (From, To) -> the 4×4 FromToTo, as written (mm).
    coordinates: dict[tuple[str, str], np.ndarray]

    def sent_transforms(self) -> list[str]:
        """Every transform name a PlusServer of this set sends, in file order, once each. A server
        without a ``TransformNames`` list is taken to send every tool's ``<Tool>To<ToolReferenceFrame>``."""
        names: list[str] = []
        for s in self.servers:
            listed = s.transform_names
            if listed is None:
                listed = tuple(d.transform_of(t) for d in self.trackers for t in d.tools)
            names.extend(n for n in listed if n not in names)
        return names


def read(path: str | Path) -> DeviceSet:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such file")
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as e:
        line, col = e.position
        # ParseError's text ends with the position, given here as the line and column instead.
        reason = str(e).rsplit(": line", 1)[0]
        raise FormatError(f"XML does not parse: {reason} (column {col + 1})", path=p, line=line) from None
    if root.tag != "PlusConfiguration":
        raise FormatError(f"the root element is <{root.tag}>, not <PlusConfiguration>: not a PLUS device-set file", path=p)
    dc = root.find("DataCollection")
    if dc is None:
        raise FormatError("no <DataCollection>: a device set lists its devices there", path=p)
    ds = dc.find("DeviceSet")
    trackers = tuple(t for t in (_device(d, p) for d in dc.findall("Device")) if t is not None)
    servers = tuple(_server(s, p) for s in root.findall("PlusOpenIGTLinkServer"))
    if not servers:
        raise FormatError("no <PlusOpenIGTLinkServer>: PlusServer would send nothing from this file", path=p)
    coordinates = {}
    for t in root.findall("CoordinateDefinitions/Transform"):
        frm, to = _required(t, "From", p), _required(t, "To", p)
        coordinates[(frm, to)] = _matrix(t.get("Matrix", ""), p, f"CoordinateDefinitions {frm}To{to} Matrix")
    return DeviceSet(p, "" if ds is None else ds.get("Name", ""), trackers, servers, coordinates)


def _required(el: ET.Element, key: str, p: Path) -> str:
    v = el.get(key)
    if not v:
        raise FormatError(f"<{el.tag}> has no {key}", path=p, field=el.tag)
    return v


def _device(el: ET.Element, p: Path) -> TrackerDevice | None:
    dev_id = _required(el, "Id", p)
    dev_type = el.get("Type")
    if not dev_type:
        raise FormatError(f'<Device Id="{dev_id}"> has no Type', path=p, field=dev_id)
    tools = tuple(_required(s, "Id", p) for s in el.findall("DataSources/DataSource") if s.get("Type") == "Tool")
    if not tools:
        return None
    rate = el.get("AcquisitionRate")
    try:
        rate_hz = None if rate is None else float(rate)
    except ValueError:
        rate_hz = float("nan")
    if rate_hz is not None and not (np.isfinite(rate_hz) and rate_hz > 0):
        raise FormatError(f"AcquisitionRate {rate!r} is not a positive number", path=p, field=dev_id)
    return TrackerDevice(dev_id, dev_type, rate_hz, el.get("ToolReferenceFrame") or DEFAULT_TOOL_REFERENCE_FRAME, tools)


def _server(el: ET.Element, p: Path) -> Server:
    text = el.get("ListeningPort")
    if text is None:
        raise FormatError("<PlusOpenIGTLinkServer> has no ListeningPort", path=p, field="PlusOpenIGTLinkServer")
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 < port < 65536:
        raise FormatError(f"ListeningPort {text!r} is not a TCP port (1-65535)", path=p, field="PlusOpenIGTLinkServer")
    names_el = el.find("DefaultClientInfo/TransformNames")
    names = None if names_el is None else tuple(_required(t, "Name", p) for t in names_el.findall("Transform"))
    return Server(port, names)


def _matrix(text: str, p: Path, field: str) -> np.ndarray:
    try:
        v = [float(x) for x in text.split()]
    except ValueError:
        v = []
    if len(v) != 16 or not all(np.isfinite(v)):
        raise FormatError("expected 16 finite numbers (a 4×4 matrix, row by row)", path=p, field=field)
    return np.array(v, dtype=np.float64).reshape(4, 4)
