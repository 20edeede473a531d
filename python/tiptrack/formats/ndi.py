"""NDI Track exports (``.tsv``, or ``.csv``): one row per tracker frame, one column block per tool.

>>> exp = read("session.tsv")
>>> list(exp.tools), exp.n_rows
(['Stylus', 'Reference'], 12)
>>> exp.tools["Stylus"].states[:4], exp.tools["Stylus"].matrices.shape
(array(['OK', 'OK', 'MISSING', 'OK'], dtype='<U7'), (12, 4, 4))

The layout (shared/notes/ecosystem.md §5): a header row ``Tools``, then per tool a block
``Port N: <name>``, ``Frame``, ``Face``, ``State``, ``Q0 Qx Qy Qz`` (unit quaternion, scalar first),
``Tx Ty Tz`` (mm), ``Error`` (RMS, mm), ``Markers``. Only ``Frame``, ``State`` and the seven pose
columns are required; the others may be absent. Column names are matched without regard to case.

Rules:

- A row whose ``State`` is not ``OK`` (``Missing``, ``Disabled``, …) is kept: its state is kept
  (upper-cased) and its matrix is NaN. Nothing is dropped.
- A row with state OK must have all seven pose numbers; the quaternion is normalised (NDI prints
  4 decimals) and one whose norm is off by more than 0.005 is an error.
- Every row must have the tool's ``Frame`` number: it is the only time the export carries
  (the tracker's own frame counter; there is no host timestamp).
- The pose is ``<Tool>ToTracker``: the rotation of the quaternion and the translation map points
  from the tool frame into the tracker frame.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tiptrack.formats import FormatError

__all__ = ["NdiTool", "NdiExport", "read", "quaternion_to_matrix", "OK"]

OK = "OK"
_PORT = re.compile(r"^\s*port\s*:?\s*(\w+)\s*(?::\s*(.*?))?\s*$", re.IGNORECASE)
_POSE_COLUMNS = ("q0", "qx", "qy", "qz", "tx", "ty", "tz")
_KNOWN = {"frame", "face", "state", "error", "markers", *_POSE_COLUMNS}
_QUAT_TOLERANCE = 0.005


@dataclass(eq=False)
class NdiTool:
    """One tool's column block, one entry per row of the export.

    ``frames`` are the tracker frame numbers (int64); ``states`` the upper-cased State text;
    ``quaternions`` (n, 4) ``[q0, qx, qy, qz]`` and ``translations`` (n, 3) mm as printed (NaN when
    blank); ``matrices`` (n, 4, 4) ``<name>ToTracker``, NaN where the state is not OK; ``errors``
    (n,) RMS mm (NaN when blank or absent); ``markers`` (n,) int64 (-1 when blank or absent);
    ``lines`` the 1-based line of each row in the file.
    """

    port: str
    name: str
    frames: np.ndarray
    states: np.ndarray
    quaternions: np.ndarray
    translations: np.ndarray
    matrices: np.ndarray
    errors: np.ndarray
    markers: np.ndarray
    lines: np.ndarray

    @property
    def device(self) -> str:
        """``StylusToTracker``: the tool name with every character that is not a letter or digit removed."""
        return f"{_frame_name(self.name, self.port)}ToTracker"

    def invalid_count(self) -> int:
        return int(np.count_nonzero(self.states != OK))


@dataclass(eq=False)
class NdiExport:
    """A whole export: ``tools`` by name, in column order."""

    tools: dict[str, NdiTool] = field(default_factory=dict)
    n_rows: int = 0
    path: Path | None = None


def _frame_name(name: str, port: str) -> str:
    clean = re.sub(r"[^A-Za-z0-9]", "", name)
    return clean or f"Port{re.sub(r'[^A-Za-z0-9]', '', port)}"


def quaternion_to_matrix(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4×4 rigid transform from a unit quaternion ``[q0, qx, qy, qz]`` (scalar first) and a translation.

    >>> quaternion_to_matrix(np.array([1.0, 0, 0, 0]), np.array([1.0, 2, 3]))[:3, 3]
    array([1., 2., 3.])
    """
    w, x, y, z = q
    m = np.eye(4)
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = t
    return m


@dataclass
class _Block:
    port: str
    name: str
    columns: dict[str, int]  # lower-case column name -> index in the row


def read(path: str | Path) -> NdiExport:
    """Read an NDI Track export; tab-separated, or comma-separated when the header has no tab."""
    p = Path(path)
    text = p.read_text(encoding="utf-8-sig", errors="replace")
    lines = text.splitlines()
    first = next((i for i, ln in enumerate(lines) if ln.strip()), None)
    if first is None:
        raise FormatError("empty file", path=p, line=1)
    sep = "\t" if "\t" in lines[first] else ","
    header = [c.strip() for c in lines[first].split(sep)]
    blocks = _blocks(header, p, first + 1)

    rows: list[tuple[int, list[str]]] = []
    for i in range(first + 1, len(lines)):
        if not lines[i].strip():
            continue
        cells = [c.strip() for c in lines[i].split(sep)]
        if len(cells) > len(header):
            raise FormatError(f"{len(cells)} cells but the header has {len(header)} columns", path=p, line=i + 1)
        cells += [""] * (len(header) - len(cells))  # exports trim trailing empty cells
        rows.append((i + 1, cells))

    tools: dict[str, NdiTool] = {}
    for b in blocks:
        tool = _tool(b, rows, header, p)
        key = tool.name if tool.name not in tools else f"{tool.name} (port {tool.port})"
        tools[key] = tool
    return NdiExport(tools=tools, n_rows=len(rows), path=p)


def _blocks(header: list[str], p: Path, line: int) -> list[_Block]:
    blocks: list[_Block] = []
    for i, col in enumerate(header):
        m = _PORT.match(col)
        if m:
            blocks.append(_Block(port=m.group(1), name=(m.group(2) or "").strip() or f"Port {m.group(1)}", columns={}))
        elif blocks:
            key = col.lower()
            if key in _KNOWN and key not in blocks[-1].columns:
                blocks[-1].columns[key] = i
    if not blocks:
        raise FormatError("no 'Port N: <name>' column: not an NDI Track export", path=p, line=line)
    for b in blocks:
        for need in ("frame", "state", *_POSE_COLUMNS):
            if need not in b.columns and need in ("q0", "qx", "qy", "qz"):
                raise FormatError(f"tool block {b.name!r} has no {need.capitalize()} column: unknown quaternion convention "
                                  "(NDI Track writes Q0 Qx Qy Qz, scalar first; rename the columns if yours are e.g. "
                                  "Qw or scalar-last X Y Z W)", path=p, field=need.capitalize(), line=line)
            if need not in b.columns:
                raise FormatError(f"tool block {b.name!r} has no {need.capitalize()} column", path=p,
                                  field=need.capitalize(), line=line)
    return blocks


def _number(cells: list[str], b: _Block, col: str, p: Path, line: int, header: list[str]) -> float:
    text = cells[b.columns[col]]
    if not text:
        return float("nan")
    try:
        return float(text)
    except ValueError:
        raise FormatError(f"not a number: {text!r} (tool {b.name!r})", path=p, field=header[b.columns[col]], line=line) from None


def _tool(b: _Block, rows: list[tuple[int, list[str]]], header: list[str], p: Path) -> NdiTool:
    n = len(rows)
    frames = np.zeros(n, dtype=np.int64)
    states = np.empty(n, dtype=object)
    quats = np.full((n, 4), np.nan)
    trans = np.full((n, 3), np.nan)
    mats = np.full((n, 4, 4), np.nan)
    errors = np.full(n, np.nan)
    markers = np.full(n, -1, dtype=np.int64)
    line_of = np.zeros(n, dtype=np.int64)
    for k, (line, cells) in enumerate(rows):
        line_of[k] = line
        ftext = cells[b.columns["frame"]]
        try:
            frames[k] = int(ftext)
        except ValueError:
            raise FormatError(f"frame number {ftext!r} is not an integer (tool {b.name!r}); it is the only time the "
                              "export carries", path=p, field=header[b.columns["frame"]], line=line) from None
        state = cells[b.columns["state"]].upper()
        if not state:
            raise FormatError(f"empty State (tool {b.name!r})", path=p, field=header[b.columns["state"]], line=line)
        states[k] = state
        q = np.array([_number(cells, b, c, p, line, header) for c in _POSE_COLUMNS[:4]])
        t = np.array([_number(cells, b, c, p, line, header) for c in _POSE_COLUMNS[4:]])
        quats[k], trans[k] = q, t
        if "error" in b.columns:
            errors[k] = _number(cells, b, "error", p, line, header)
        if "markers" in b.columns and cells[b.columns["markers"]]:
            mk = _number(cells, b, "markers", p, line, header)
            markers[k] = int(mk) if np.isfinite(mk) else -1
        if state == OK:
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
                raise FormatError(f"State OK but the pose is incomplete (tool {b.name!r})", path=p, field="Q0..Tz", line=line)
            norm = float(np.linalg.norm(q))
            if abs(norm - 1.0) > _QUAT_TOLERANCE:
                raise FormatError(f"quaternion norm {norm:.4f} is not 1 (tool {b.name!r})", path=p,
                                  field=header[b.columns["q0"]], line=line)
            mats[k] = quaternion_to_matrix(q / norm, t)
    return NdiTool(port=b.port, name=b.name, frames=frames, states=states.astype(str), quaternions=quats,
                   translations=trans, matrices=mats, errors=errors, markers=markers, lines=line_of)
