"""PLUS sequence files: MetaImage (``.igs.mha``, ``.mha``/``.mhd`` + raw/zraw) and NRRD (``.igs.nrrd``, ``.seq.nrrd``).

>>> seq = read("TransformInterpolationTest.igs.mha")
>>> seq.n_frames, sorted(seq.transforms)
(500, ['ProbeToTrackerTransform', 'ReferenceToTrackerTransform'])
>>> seq.transforms["ProbeToTrackerTransform"].shape, seq.statuses["ProbeToTrackerTransform"][7]
((500, 4, 4), 'INVALID')
>>> write(seq, "copy.igs.nrrd", compressed=True)   # read(write(x)) == x

What a file holds (PLUS ``docs/file-formats/FileSequenceFile.md``): a text header of fields, then
per-frame fields ``Seq_FrameNNNN_<Field>``, then the pixel data of every frame (possibly none).

- ``<Name>Transform``: 16 numbers, a row-major 4×4 matrix mapping points from frame A to frame B
  (``AToB``); ``<Name>TransformStatus``: ``OK``, ``INVALID``, ``MISSING``, … (kept verbatim).
- ``Timestamp`` (filtered, s), ``UnfilteredTimestamp`` (s), ``FrameNumber``: typed arrays.
- Anything else (``ImageStatus``, a custom matrix without the ``Transform`` suffix, …) is kept as
  a custom frame field, as text.

Our reading rules (choices, not PLUS behaviour):

- Timestamps become int64 ns, rounded half-even from the decimal text; digits below 1 ns (PLUS
  writes doubles such as ``280.4611428572264``) are lost, nothing else is.
- A transform whose status is not ``OK`` becomes NaN (its stored matrix is a placeholder: PLUS
  writes the identity there). A frame that lacks a transform other frames have reads as
  ``MISSING``. A transform present without a status field reads as ``OK`` (hand-made files such as
  ``TransformInterpolationTest.igs.mha`` omit it for a stream they mean as valid).
- Writing always emits a status field, writes the identity for a non-OK frame (as PLUS does) and
  formats numbers in shortest round-trip form, so ``read(write(x)) == x`` bit for bit.
"""

from __future__ import annotations

import gzip
import math
import re
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from tiptrack.formats import FormatError

__all__ = ["SequenceFile", "read", "write", "read_metaimage", "read_nrrd", "write_metaimage", "write_nrrd", "OK", "tip_track",
           "TIP_TRANSFORM", "TIP_COVARIANCE"]

OK = "OK"
_FRAME_FIELD = re.compile(r"^Seq_Frame(\d+)_(.+)$")

# MetaIO element types and their numpy dtypes (little-endian; the byte order is applied on read).
_MET_TYPES: dict[str, str] = {
    "MET_CHAR": "i1",
    "MET_UCHAR": "u1",
    "MET_SHORT": "i2",
    "MET_USHORT": "u2",
    "MET_INT": "i4",
    "MET_UINT": "u4",
    "MET_LONG": "i4",
    "MET_ULONG": "u4",
    "MET_LONG_LONG": "i8",
    "MET_ULONG_LONG": "u8",
    "MET_FLOAT": "f4",
    "MET_DOUBLE": "f8",
}
_DTYPE_TO_MET: dict[str, str] = {"i1": "MET_CHAR", "u1": "MET_UCHAR", "i2": "MET_SHORT", "u2": "MET_USHORT", "i4": "MET_INT",
                                 "u4": "MET_UINT", "i8": "MET_LONG_LONG", "u8": "MET_ULONG_LONG", "f4": "MET_FLOAT", "f8": "MET_DOUBLE"}
# NRRD type names (the spec's synonyms) onto the MetaIO names we keep in memory.
_NRRD_TYPES: dict[str, str] = {}
for _met, _names in {
    "MET_CHAR": ["signed char", "int8", "int8_t"],
    "MET_UCHAR": ["uchar", "unsigned char", "uint8", "uint8_t"],
    "MET_SHORT": ["short", "short int", "signed short", "signed short int", "int16", "int16_t"],
    "MET_USHORT": ["ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"],
    "MET_INT": ["int", "signed int", "int32", "int32_t"],
    "MET_UINT": ["uint", "unsigned int", "uint32", "uint32_t"],
    "MET_LONG_LONG": ["longlong", "long long", "long long int", "signed long long", "signed long long int", "int64", "int64_t"],
    "MET_ULONG_LONG": ["ulonglong", "unsigned long long", "unsigned long long int", "uint64", "uint64_t"],
    "MET_FLOAT": ["float"],
    "MET_DOUBLE": ["double"],
    "MET_OTHER": ["none", "block"],
}.items():
    for _n in _names:
        _NRRD_TYPES[_n] = _met
_MET_TO_NRRD = {"MET_CHAR": "int8", "MET_UCHAR": "uint8", "MET_SHORT": "int16", "MET_USHORT": "uint16", "MET_INT": "int32",
                "MET_UINT": "uint32", "MET_LONG": "int32", "MET_ULONG": "uint32", "MET_LONG_LONG": "int64",
                "MET_ULONG_LONG": "uint64", "MET_FLOAT": "float", "MET_DOUBLE": "double", "MET_OTHER": "none"}

# Header fields that describe the data layout: they are derived from the data on write, so they
# are not kept in `SequenceFile.header` (a copy with other compression must compare equal).
_MHA_LAYOUT = {"ObjectType", "BinaryData", "NDims", "DimSize", "ElementType", "ElementNumberOfChannels", "CompressedData", "CompressedDataSize",
               "ElementDataFile", "BinaryDataByteOrderMSB", "ElementByteOrderMSB"}
_NRRD_LAYOUT = {"type", "dimension", "sizes", "kinds", "endian", "encoding", "data file", "datafile", "byte skip", "line skip"}
# The NRRD spec's own field names (written "name: value"); every other key is a "key:=value".
_NRRD_FIELDS = {"dimension", "type", "sizes", "endian", "encoding", "content", "min", "max", "oldmin", "old min", "oldmax",
                "old max", "spacings", "thicknesses", "axis mins", "axismins", "axis maxs", "axismaxs", "centers",
                "centerings", "labels", "units", "kinds", "space", "space dimension", "space directions", "space origin",
                "space units", "measurement frame", "sample units", "block size", "blocksize", "byte skip", "byteskip",
                "line skip", "lineskip", "data file", "datafile", "number"}


@dataclass(eq=False)
class SequenceFile:
    """One PLUS sequence file in memory.

    >>> seq.timestamps_ns[:2]                      # int64 ns, the filtered ``Timestamp``
    array([1898165100000000, 1898165121000000])
    >>> seq.transforms["ProbeToTrackerTransform"][7]    # NaN: status INVALID
    >>> seq == read(path)                           # exact comparison (NaN equals NaN, bits equal)

    ``transforms`` maps the field name (``ProbeToTrackerTransform``) to an (n, 4, 4) float64 array,
    NaN where the status is not OK; ``statuses`` maps the same names to (n,) str arrays.
    ``frame_fields`` holds the other per-frame fields as text (None where a frame lacks one).
    ``image`` is (n, H, W) or (n, D, H, W), with a trailing channel axis when there are several
    channels, or None when the file has no pixels. ``pixel_type`` is the MetaIO element type
    (``MET_UCHAR``, …, ``MET_OTHER`` for none). ``header`` holds every header field that is not
    derived from the data (``Kinds``, ``AnatomicalOrientation``, ``UltrasoundImageOrientation``, …), as text.
    ``compressed`` and ``path`` say how the file was stored; they are not part of equality.
    """

    timestamps_ns: np.ndarray
    transforms: dict[str, np.ndarray] = field(default_factory=dict)
    statuses: dict[str, np.ndarray] = field(default_factory=dict)
    unfiltered_timestamps_ns: np.ndarray | None = None
    frame_numbers: np.ndarray | None = None
    frame_fields: dict[str, list[str | None]] = field(default_factory=dict)
    image: np.ndarray | None = None
    pixel_type: str = "MET_OTHER"
    channels: int = 1
    header: dict[str, str] = field(default_factory=dict)
    compressed: bool = False
    path: Path | None = None

    @property
    def n_frames(self) -> int:
        return int(self.timestamps_ns.shape[0])

    @property
    def transform_names(self) -> list[str]:
        """``['ProbeToTracker', …]``: the transform field names without the ``Transform`` suffix."""
        return [n[: -len("Transform")] for n in self.transforms]

    def invalid_counts(self) -> dict[str, int]:
        """Frames whose status is not OK, per transform: ``{'ProbeToTrackerTransform': 1, …}``."""
        return {n: int(np.count_nonzero(s != OK)) for n, s in self.statuses.items()}

    def non_monotone(self) -> np.ndarray:
        """Indices k where ``timestamps_ns[k] <= timestamps_ns[k-1]`` (empty when strictly increasing)."""
        return np.flatnonzero(np.diff(self.timestamps_ns) <= 0) + 1

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SequenceFile):
            return NotImplemented
        return not list(self.differences(other))

    def differences(self, other: SequenceFile) -> Iterator[str]:
        """What differs from ``other``, one line each (empty when equal): for test failure messages."""
        if not _same_array(self.timestamps_ns, other.timestamps_ns):
            yield "timestamps_ns"
        for name in ("unfiltered_timestamps_ns", "frame_numbers", "image"):
            if not _same_array(getattr(self, name), getattr(other, name)):
                yield name
        if list(self.transforms) != list(other.transforms) and set(self.transforms) != set(other.transforms):
            yield f"transform names {sorted(self.transforms)} != {sorted(other.transforms)}"
        for n in set(self.transforms) & set(other.transforms):
            if not _same_array(self.transforms[n], other.transforms[n]):
                yield f"transforms[{n!r}]"
        if set(self.statuses) != set(other.statuses) or any(
            not np.array_equal(self.statuses[n], other.statuses[n]) for n in self.statuses
        ):
            yield "statuses"
        if self.frame_fields != other.frame_fields:
            yield f"frame_fields {sorted(self.frame_fields)} vs {sorted(other.frame_fields)}"
        if self.channels != other.channels:
            yield f"channels {self.channels} != {other.channels}"
        if self.pixel_type != other.pixel_type:
            yield f"pixel_type {self.pixel_type} != {other.pixel_type}"
        if self.header != other.header:
            yield f"header {self.header} != {other.header}"

    __hash__ = None  # type: ignore[assignment]  # mutable arrays inside


def _same_array(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    """Equal shape, dtype and bits (so NaN == NaN and -0.0 != 0.0): the round trip must be exact."""
    if a is None or b is None:
        return a is None and b is None
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype.kind == "f":
        return bool(np.array_equal(a.view(f"u{a.dtype.itemsize}"), b.view(f"u{b.dtype.itemsize}")))
    return bool(np.array_equal(a, b))


# --------------------------------------------------------------------------------------------
# Reading


def read(path: str | Path) -> SequenceFile:
    """Read a PLUS sequence file, choosing the format by content (``NRRD000`` magic) then by name.

    >>> read("SlidingProbeTrackingData.igs.mha").n_frames
    85
    """
    p = Path(path)
    with open(p, "rb") as f:
        magic = f.read(8)
    if magic.startswith(b"NRRD"):
        return read_nrrd(p)
    return read_metaimage(p)


@dataclass
class _Entry:
    key: str
    value: str
    line: int


@dataclass
class _Layout:
    """What the header says about the pixel data, in one shape for both formats."""

    spatial: tuple[int, ...]  # (W, H) or (W, H, D), fastest axis first
    n_frames: int
    channels: int
    pixel_type: str
    compressed: bool
    big_endian: bool
    data: bytes  # as stored (compressed or not)
    compressed_size: int | None  # MetaIO CompressedDataSize, when given
    gzip_stream: bool
    size_field: str
    size_line: int


def read_metaimage(path: str | Path) -> SequenceFile:
    """Read a MetaImage sequence file (``.mha`` with local data, or ``.mhd`` + ``ElementDataFile``)."""
    p = Path(path)
    raw = p.read_bytes()
    entries: list[_Entry] = []
    pos, lineno, data_offset = 0, 0, -1
    while pos < len(raw):
        end = raw.find(b"\n", pos)
        lineno += 1
        if end < 0:
            break  # the last line has no end: the header is cut short (reported below)
        text = raw[pos:end].rstrip(b"\r").decode("latin-1")
        pos = end + 1
        if not text.strip():
            continue
        key, sep, value = text.partition("=")
        if not sep:
            raise FormatError(f"not a 'Name = value' line: {text[:80]!r}", path=p, line=lineno)
        entries.append(_Entry(key.strip(), value.strip(), lineno))
        if key.strip() == "ElementDataFile":
            data_offset = pos
            break
    if data_offset < 0:
        raise FormatError("header ends without an ElementDataFile line (truncated file?)", path=p, field="ElementDataFile", line=lineno)

    fields = {e.key: e for e in entries if not _FRAME_FIELD.match(e.key)}

    def need(name: str) -> _Entry:
        if name not in fields:
            raise FormatError("required header field is absent", path=p, field=name)
        return fields[name]

    dim = need("DimSize")
    try:
        dims = [int(v) for v in dim.value.split()]
    except ValueError:
        raise FormatError(f"DimSize must be integers, got {dim.value!r}", path=p, field="DimSize", line=dim.line) from None
    if not dims or any(d < 0 for d in dims):
        raise FormatError(f"bad DimSize {dim.value!r}", path=p, field="DimSize", line=dim.line)
    if "NDims" in fields and fields["NDims"].value.strip() != str(len(dims)):
        e = fields["NDims"]
        raise FormatError(f"NDims = {e.value} but DimSize has {len(dims)} numbers", path=p, field="NDims", line=e.line)
    if fields.get("BinaryData") and fields["BinaryData"].value.lower() != "true":
        e = fields["BinaryData"]
        raise FormatError("ASCII pixel data (BinaryData = False) is not supported", path=p, field="BinaryData", line=e.line)
    compressed = _bool_field(fields.get("CompressedData"), p, "CompressedData", default=False, what="compression")
    msb_entry = fields.get("BinaryDataByteOrderMSB") or fields.get("ElementByteOrderMSB")
    big = _bool_field(msb_entry, p, msb_entry.key if msb_entry else "BinaryDataByteOrderMSB", default=False, what="byte order")
    channels = _int_field(fields.get("ElementNumberOfChannels"), p, default=1)
    etype = fields.get("ElementType")
    pixel_type = etype.value if etype else "MET_OTHER"

    data_file = fields["ElementDataFile"].value
    if data_file.upper() == "LOCAL":
        data = raw[data_offset:]
    else:
        # .mhd: the pixels are in a separate file next to the header.
        ext = p.parent / data_file
        if not ext.is_file():
            raise FormatError(f"data file {data_file!r} not found next to the header", path=p, field="ElementDataFile",
                              line=fields["ElementDataFile"].line)
        data = ext.read_bytes()
    csize_entry = fields.get("CompressedDataSize")
    layout = _Layout(
        spatial=tuple(dims[:-1]), n_frames=dims[-1], channels=channels, pixel_type=pixel_type, compressed=compressed,
        big_endian=big, data=data, compressed_size=_int_field(csize_entry, p, default=None) if csize_entry else None,
        gzip_stream=False, size_field="DimSize", size_line=dim.line,
    )
    header = {e.key: e.value for e in entries if not _FRAME_FIELD.match(e.key) and e.key not in _MHA_LAYOUT}
    frame_entries = [e for e in entries if _FRAME_FIELD.match(e.key)]
    return _assemble(p, layout, header, frame_entries)


def read_nrrd(path: str | Path) -> SequenceFile:
    """Read a NRRD sequence file (raw or gzip encoding, local or ``data file``)."""
    p = Path(path)
    raw = p.read_bytes()
    first = raw.find(b"\n")
    if not raw.startswith(b"NRRD") or first < 0:
        raise FormatError("not a NRRD file (no NRRD000x magic line)", path=p, line=1)
    entries: list[_Entry] = []
    pos, lineno, data_offset = first + 1, 1, -1
    while pos < len(raw):
        end = raw.find(b"\n", pos)
        if end < 0:
            break  # a header must end with an empty line: this one is cut short
        lineno += 1
        text = raw[pos:end].rstrip(b"\r").decode("latin-1")
        pos = end + 1
        if not text.strip():
            data_offset = pos
            break
        if text.startswith("#"):
            continue
        kv, fd = text.find(":="), text.find(": ")
        if kv >= 0 and (fd < 0 or kv < fd):
            entries.append(_Entry(text[:kv].strip(), text[kv + 2 :].strip(), lineno))
        elif fd >= 0:
            entries.append(_Entry(text[:fd].strip().lower(), text[fd + 2 :].strip(), lineno))
        else:
            raise FormatError(f"not a 'field: value' or 'key:=value' line: {text[:80]!r}", path=p, line=lineno)
    if data_offset < 0:
        raise FormatError("header does not end with an empty line (truncated file?)", path=p, line=lineno)

    fields = {e.key: e for e in entries if e.key in _NRRD_FIELDS}
    if "sizes" not in fields:
        raise FormatError("required field is absent", path=p, field="sizes")
    sz = fields["sizes"]
    try:
        sizes = [int(v) for v in sz.value.split()]
    except ValueError:
        raise FormatError(f"sizes must be integers, got {sz.value!r}", path=p, field="sizes", line=sz.line) from None
    kinds = fields["kinds"].value.split() if "kinds" in fields else ["domain"] * (len(sizes) - 1) + ["list"]
    if len(kinds) != len(sizes):
        e = fields.get("kinds", sz)
        raise FormatError(f"{len(kinds)} kinds for {len(sizes)} sizes", path=p, field="kinds", line=e.line)
    spatial, channels, n_frames = [], 1, None
    for k, s in zip(kinds, sizes):
        if k.lower() == "domain" or k.lower() == "space":
            spatial.append(s)
        elif k.lower() in ("list", "time"):
            n_frames = s
        else:  # vector, RGB-color, … : the per-pixel components
            channels *= s
    if n_frames is None:
        e = fields.get("kinds", sz)
        raise FormatError("no 'list' or 'time' axis: cannot tell the frame count", path=p, field="kinds", line=e.line)
    enc_entry = fields.get("encoding")
    encoding = enc_entry.value.lower() if enc_entry else "raw"
    if encoding not in ("raw", "gzip", "gz"):
        raise FormatError(f"unknown or unsupported encoding {encoding!r} (raw and gzip are supported)", path=p,
                          field="encoding", line=enc_entry.line if enc_entry else None)
    type_entry = fields.get("type")
    tname = type_entry.value.lower() if type_entry else "none"
    if tname not in _NRRD_TYPES:
        raise FormatError(f"unknown type {tname!r}", path=p, field="type", line=type_entry.line if type_entry else None)
    endian = fields["endian"].value.lower() if "endian" in fields else "little"
    df = fields.get("data file") or fields.get("datafile")
    if df is not None:
        ext = p.parent / df.value
        if not ext.is_file():
            raise FormatError(f"data file {df.value!r} not found", path=p, field="data file", line=df.line)
        data = ext.read_bytes()
    else:
        data = raw[data_offset:]
    layout = _Layout(
        spatial=tuple(spatial), n_frames=n_frames, channels=channels, pixel_type=_NRRD_TYPES[tname],
        compressed=encoding != "raw", big_endian=endian == "big", data=data, compressed_size=None, gzip_stream=True,
        size_field="sizes", size_line=sz.line,
    )
    header = {e.key: e.value for e in entries if not _FRAME_FIELD.match(e.key) and e.key not in _NRRD_LAYOUT}
    frame_entries = [e for e in entries if _FRAME_FIELD.match(e.key)]
    return _assemble(p, layout, header, frame_entries)


def _bool_field(e: _Entry | None, p: Path, name: str, *, default: bool, what: str) -> bool:
    if e is None:
        return default
    v = e.value.strip().lower()
    if v in ("true", "1"):
        return True
    if v in ("false", "0"):
        return False
    raise FormatError(f"unknown {what} {e.value!r} (True or False)", path=p, field=name, line=e.line)


def _int_field(e: _Entry | None, p: Path, *, default: int | None) -> int | None:
    if e is None:
        return default
    try:
        return int(e.value)
    except ValueError:
        raise FormatError(f"expected an integer, got {e.value!r}", path=p, field=e.key, line=e.line) from None


def _int64(e: _Entry, p: Path) -> int:
    """A field's value as a 64-bit integer (a frame number)."""
    try:
        v = int(e.value)
    except ValueError:
        raise FormatError(f"not an integer: {e.value!r}", path=p, field=e.key, line=e.line) from None
    if not -(2**63) <= v < 2**63:
        raise FormatError(f"integer out of the 64-bit range: {e.value!r}", path=p, field=e.key, line=e.line)
    return v


def _seconds_to_ns(text: str, p: Path, e: _Entry) -> int:
    """Decimal seconds text to int ns, exactly (rounded half-even below 1 ns), without float error."""
    try:
        d = Decimal(text.strip())
    except InvalidOperation:
        raise FormatError(f"not a number of seconds: {text!r}", path=p, field=e.key, line=e.line) from None
    if not d.is_finite():
        raise FormatError(f"timestamp is not finite: {text!r}", path=p, field=e.key, line=e.line)
    # Integer ns must fit 64 bits (±292 years); a larger value is a corrupted field.
    if abs(d) >= Decimal(9_223_372_036):
        raise FormatError(f"timestamp out of range (|t| ≥ 9.2e9 s): {text!r}", path=p, field=e.key, line=e.line)
    return int((d * 1_000_000_000).quantize(Decimal(1), rounding=ROUND_HALF_EVEN))


def _assemble(p: Path, layout: _Layout, header: dict[str, str], frame_entries: list[_Entry]) -> SequenceFile:
    n = layout.n_frames
    per_frame: dict[str, dict[int, _Entry]] = {}
    order: list[str] = []  # field names in order of first appearance: keeps transform order stable
    for e in frame_entries:
        m = _FRAME_FIELD.match(e.key)
        assert m is not None
        k, name = int(m.group(1)), m.group(2)
        if k >= n:
            raise FormatError(f"frame {k} but the header claims {n} frames", path=p, field=e.key, line=e.line)
        if name not in per_frame:
            per_frame[name] = {}
            order.append(name)
        per_frame[name][k] = e
    seen = set().union(*[set(v) for v in per_frame.values()]) if per_frame else set()
    if len(seen) != n:
        # Lazily: a corrupted frame count can be 10¹⁹; the answer is within the first len(seen) + 1.
        first = next(k for k in range(n) if k not in seen)
        raise FormatError(f"the header claims {n} frames but {n - len(seen)} have no fields (first: frame {first})",
                          path=p, field=layout.size_field, line=layout.size_line)

    def typed_times(name: str, required: bool) -> np.ndarray | None:
        got = per_frame.get(name)
        if not got:
            if required:
                raise FormatError("no frame has this field", path=p, field=f"Seq_FrameNNNN_{name}")
            return None
        if len(got) != n:
            k = min(set(range(n)) - set(got))
            raise FormatError(f"frame {k} lacks it (other frames have it)", path=p, field=f"Seq_Frame{k:04d}_{name}")
        return np.array([_seconds_to_ns(got[k].value, p, got[k]) for k in range(n)], dtype=np.int64)

    timestamps = typed_times("Timestamp", required=True)
    assert timestamps is not None
    unfiltered = typed_times("UnfilteredTimestamp", required=False)
    frame_numbers = None
    if "FrameNumber" in per_frame:
        got = per_frame["FrameNumber"]
        if len(got) != n:
            k = min(set(range(n)) - set(got))
            raise FormatError("frame lacks it (other frames have it)", path=p, field=f"Seq_Frame{k:04d}_FrameNumber")
        frame_numbers = np.array([_int64(got[k], p) for k in range(n)], dtype=np.int64)

    transform_names = [f for f in order if f.endswith("Transform")]
    status_names = {f"{t}Status" for t in transform_names}
    transforms: dict[str, np.ndarray] = {}
    statuses: dict[str, np.ndarray] = {}
    for t in transform_names:
        mats = np.full((n, 4, 4), np.nan)
        st = np.full(n, "MISSING", dtype=object)
        got, got_status = per_frame[t], per_frame.get(f"{t}Status", {})
        for k in range(n):
            if k in got_status:
                st[k] = got_status[k].value.strip()
            elif k in got:
                st[k] = OK
            if k in got and st[k] == OK:
                mats[k] = _matrix(got[k], p)
        transforms[t] = mats
        statuses[t] = st.astype(str)
    orphan = [f for f in order if f.endswith("TransformStatus") and f not in status_names]
    typed = {"Timestamp", "UnfilteredTimestamp", "FrameNumber"} | set(transform_names) | status_names
    frame_fields = {f: [per_frame[f][k].value if k in per_frame[f] else None for k in range(n)]
                    for f in order if f not in typed or f in orphan}

    image = _pixels(p, layout)
    return SequenceFile(
        timestamps_ns=timestamps, transforms=transforms, statuses=statuses, unfiltered_timestamps_ns=unfiltered,
        frame_numbers=frame_numbers, frame_fields=frame_fields, image=image, pixel_type=layout.pixel_type,
        channels=layout.channels,
        header=header, compressed=layout.compressed, path=p,
    )


def _matrix(e: _Entry, p: Path) -> np.ndarray:
    parts = e.value.split()
    if len(parts) != 16:
        raise FormatError(f"a transform needs 16 numbers (row-major 4x4), got {len(parts)}", path=p, field=e.key, line=e.line)
    try:
        m = np.array([float(v) for v in parts], dtype=np.float64).reshape(4, 4)
    except ValueError:
        bad = next(v for v in parts if not _is_float(v))
        raise FormatError(f"not a number: {bad!r}", path=p, field=e.key, line=e.line) from None
    if not np.all(np.isfinite(m)):
        raise FormatError("non-finite value in a transform whose status is OK", path=p, field=e.key, line=e.line)
    return m


def _is_float(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def _pixels(p: Path, lay: _Layout) -> np.ndarray | None:
    n_pix = math.prod(lay.spatial) if lay.spatial else 0
    if n_pix == 0:
        return None  # tracking-only file: DimSize 0 0 N
    if lay.pixel_type not in _MET_TYPES:
        raise FormatError(f"unknown element type {lay.pixel_type!r} for a file with pixels", path=p,
                          field="ElementType" if lay.size_field == "DimSize" else "type")
    dt = np.dtype(_MET_TYPES[lay.pixel_type]).newbyteorder(">" if lay.big_endian else "<")
    expected = lay.n_frames * n_pix * lay.channels * dt.itemsize
    data = lay.data
    if lay.compressed:
        if lay.compressed_size is not None:
            if len(data) < lay.compressed_size:
                raise FormatError(f"CompressedDataSize = {lay.compressed_size} but only {len(data)} bytes follow the header",
                                  path=p, field="CompressedDataSize")
            data = data[: lay.compressed_size]
        # Deflate expands at most ~1032:1: a claim beyond that is a corrupted size, refused before
        # asking zlib for that much.
        if expected > 1100 * len(data) + 1024:
            raise FormatError(f"the header claims {expected} bytes of pixels, more than {len(data)} compressed bytes can hold",
                              path=p, field=lay.size_field, line=lay.size_line)
        try:
            # wbits 47 = 32 + 15: accept a zlib (MetaIO) or a gzip (NRRD) stream.
            d = zlib.decompressobj(47)
            out = d.decompress(data, expected + 1)  # one byte more than claimed tells "too much"
        except zlib.error as e:
            raise FormatError(f"compressed pixel data is corrupt: {e}", path=p, field="ElementDataFile" if lay.size_field == "DimSize" else "encoding") from None
        if len(out) < expected:
            raise FormatError(f"the header claims {lay.n_frames} frames = {expected} bytes of pixels, the compressed data "
                              f"holds {len(out)}", path=p, field=lay.size_field, line=lay.size_line)
        if len(out) > expected:
            raise FormatError(f"compressed data holds more than the {expected} bytes the header claims", path=p,
                              field=lay.size_field, line=lay.size_line)
        data = out
    else:
        if len(data) < expected:
            raise FormatError(f"the header claims {lay.n_frames} frames = {expected} bytes of pixels, {len(data)} present "
                              "(truncated file?)", path=p, field=lay.size_field, line=lay.size_line)
        if len(data) > expected:
            raise FormatError(f"{len(data) - expected} bytes after the {expected} bytes of pixels the header claims",
                              path=p, field=lay.size_field, line=lay.size_line)
    shape = (lay.n_frames, *reversed(lay.spatial)) + ((lay.channels,) if lay.channels > 1 else ())
    return np.frombuffer(data, dtype=dt).astype(dt.newbyteorder("="), copy=True).reshape(shape)


# --------------------------------------------------------------------------------------------
# Writing


def write(seq: SequenceFile, path: str | Path, *, compressed: bool | None = None) -> Path:
    """Write ``seq`` as MetaImage (``.mha``; ``.mhd`` writes the pixels to a ``.raw``/``.zraw``
    beside it) or NRRD (``.nrrd``), by the file name. ``compressed`` defaults to ``seq.compressed``.
    Returns the path written.

    >>> write(seq, "out.igs.mha", compressed=True)
    PosixPath('out.igs.mha')
    """
    p = Path(path)
    if p.suffix.lower() == ".nrrd":
        return write_nrrd(seq, p, compressed=compressed)
    return write_metaimage(seq, p, compressed=compressed)


def write_metaimage(seq: SequenceFile, path: str | Path, *, compressed: bool | None = None) -> Path:
    """Write a MetaImage sequence file; see :func:`write`."""
    p = Path(path)
    comp = seq.compressed if compressed is None else compressed
    spatial, channels, pixel_type, pixels = _image_layout(seq)
    payload = zlib.compress(pixels, 6) if comp and pixels else pixels
    lines = ["ObjectType = Image", f"NDims = {len(spatial) + 1}", "BinaryData = True", "BinaryDataByteOrderMSB = False",
             f"CompressedData = {'True' if comp else 'False'}"]
    if comp:
        lines.append(f"CompressedDataSize = {len(payload)}")
    lines += [f"{k} = {v}" for k, v in seq.header.items() if k not in _MHA_LAYOUT]
    lines += [f"DimSize = {' '.join(str(d) for d in (*spatial, seq.n_frames))}",
              f"ElementNumberOfChannels = {channels}", f"ElementType = {pixel_type}"]
    lines += [f"Seq_Frame{k:04d}_{name} = {value}" for k, name, value in _frame_lines(seq)]
    mhd = p.suffix.lower() == ".mhd"
    data_name = p.with_suffix(".zraw" if comp else ".raw").name if mhd else "LOCAL"
    lines.append(f"ElementDataFile = {data_name}")
    text = ("\n".join(lines) + "\n").encode("latin-1")
    if mhd:
        p.write_bytes(text)
        (p.parent / data_name).write_bytes(payload)
    else:
        p.write_bytes(text + payload)
    return p


def write_nrrd(seq: SequenceFile, path: str | Path, *, compressed: bool | None = None) -> Path:
    """Write a NRRD sequence file (gzip encoding when compressed); see :func:`write`."""
    p = Path(path)
    comp = seq.compressed if compressed is None else compressed
    spatial, channels, pixel_type, pixels = _image_layout(seq)
    sizes = ([channels] if channels > 1 else []) + [*spatial, seq.n_frames]
    kinds = (["vector"] if channels > 1 else []) + ["domain"] * len(spatial) + ["list"]
    lines = ["NRRD0005", "# PLUS sequence file written by tiptrack", f"type: {_MET_TO_NRRD.get(pixel_type, 'none')}",
             f"dimension: {len(sizes)}", f"sizes: {' '.join(map(str, sizes))}", f"kinds: {' '.join(kinds)}",
             "endian: little", f"encoding: {'gzip' if comp else 'raw'}"]
    for k, v in seq.header.items():
        lines.append(f"{k}: {v}" if k in _NRRD_FIELDS else f"{k}:={v}")
    lines += [f"Seq_Frame{k:04d}_{name}:={value}" for k, name, value in _frame_lines(seq)]
    payload = gzip.compress(pixels, compresslevel=6, mtime=0) if comp else pixels
    p.write_bytes(("\n".join(lines) + "\n\n").encode("latin-1") + payload)
    return p


def _image_layout(seq: SequenceFile) -> tuple[tuple[int, ...], int, str, bytes]:
    """(spatial dims fastest first, channels, MetaIO type, little-endian pixel bytes) of ``seq``."""
    if seq.image is None:
        return (0, 0), 1, seq.pixel_type, b""
    img = seq.image
    key = img.dtype.str[1:]
    if key not in _DTYPE_TO_MET:
        raise ValueError(f"image dtype {img.dtype} has no MetaIO element type")
    if img.shape[0] != seq.n_frames:
        raise ValueError(f"image has {img.shape[0]} frames, timestamps {seq.n_frames}")
    met = seq.pixel_type if _MET_TYPES.get(seq.pixel_type) == key else _DTYPE_TO_MET[key]
    channels = seq.channels
    spatial_axes = img.shape[1:-1] if channels > 1 else img.shape[1:]
    if channels > 1 and img.shape[-1] != channels:
        raise ValueError(f"image last axis {img.shape[-1]} != channels {channels}")
    if len(spatial_axes) not in (2, 3):
        raise ValueError(f"image shape {img.shape}: expected (n, H, W) or (n, D, H, W), plus channels")
    spatial = tuple(reversed(spatial_axes))
    data = np.ascontiguousarray(img, dtype=img.dtype.newbyteorder("<")).tobytes()
    return spatial, channels, met, data


def _fmt(v: float) -> str:
    """Shortest text that reads back to the same double; integers without a decimal point, as PLUS writes them."""
    if v.is_integer() and abs(v) < 1e15:
        return "-0" if v == 0 and math.copysign(1.0, v) < 0 else str(int(v))
    return repr(v)


def _ns_to_seconds(ns: int) -> str:
    """Exact decimal seconds of an int ns count (trailing zeros dropped, at least one decimal)."""
    sign, ns = ("-", -ns) if ns < 0 else ("", ns)
    frac = f"{ns % 1_000_000_000:09d}".rstrip("0") or "0"
    return f"{sign}{ns // 1_000_000_000}.{frac}"


_IDENTITY = " ".join(_fmt(v) for v in np.eye(4).ravel())


def _frame_lines(seq: SequenceFile) -> Iterator[tuple[int, str, str]]:
    n = seq.n_frames
    for name, mats in seq.transforms.items():
        if mats.shape != (n, 4, 4):
            raise ValueError(f"transforms[{name!r}] has shape {mats.shape}, expected ({n}, 4, 4)")
    for k in range(n):
        for name, mats in seq.transforms.items():
            status = str(seq.statuses[name][k]) if name in seq.statuses else OK
            if status == OK:
                if not np.all(np.isfinite(mats[k])):
                    raise ValueError(f"frame {k}: {name} is OK but not finite")
                yield k, name, " ".join(_fmt(float(v)) for v in mats[k].ravel())
            else:
                yield k, name, _IDENTITY  # the placeholder PLUS itself writes for a non-OK transform
            yield k, f"{name}Status", status
        for name, values in seq.frame_fields.items():
            if values[k] is not None:
                yield k, name, values[k]
        yield k, "Timestamp", _ns_to_seconds(int(seq.timestamps_ns[k]))
        if seq.unfiltered_timestamps_ns is not None:
            yield k, "UnfilteredTimestamp", _ns_to_seconds(int(seq.unfiltered_timestamps_ns[k]))
        if seq.frame_numbers is not None:
            yield k, "FrameNumber", str(int(seq.frame_numbers[k]))



# --------------------------------------------------------------------------------------------
# A fused tip track as a sequence file Slicer's Sequences module opens

TIP_TRANSFORM = "TipToReferenceTransform"
# Slicer reads every frame field whose name contains "Transform" (and not "Status") as a 4x4, so
# the covariance's name must not contain it.
TIP_COVARIANCE = "TipToReferencePositionCovariance"
# What Slicer itself writes for a tracking-only sequence (vtkMRMLLinearTransformSequenceStorageNode).
_TRACKING_HEADER = {"AnatomicalOrientation": "RAI", "ElementSpacing": "1 1 1", "Offset": "0 0 0",
                    "TransformMatrix": "1 0 0 0 1 0 0 0 1", "Kinds": "domain domain list"}


def tip_track(t_ns: np.ndarray, tip_to_reference: np.ndarray, position_cov: np.ndarray, status: np.ndarray,
              header: dict[str, str] | None = None) -> SequenceFile:
    """A tip track as one PLUS sequence (no pixels): per frame ``TipToReferenceTransform`` (4×4),
    ``TipToReferenceTransformStatus`` (``status``: OK or INVALID) and
    ``TipToReferencePositionCovariance`` (the 3×3 in mm², 9 numbers row-major; absent where not
    finite), at ``Timestamp`` = ``t_ns``. ``header`` adds text fields (e.g. the method).

    >>> write(tip_track(t, m, c, st, {"TiptrackMethod": "fused"}), "fused.igs.mha")
    """
    n = int(t_ns.shape[0])
    mats = np.array(tip_to_reference, dtype=np.float64).reshape(n, 4, 4)
    st = np.asarray(status).astype(str)
    mats[st != OK] = np.nan  # the reader's convention: a non-OK transform is NaN
    cov = np.asarray(position_cov, dtype=np.float64).reshape(n, 3, 3)
    cov_text: list[str | None] = [" ".join(_fmt(float(v)) for v in c.ravel()) if np.all(np.isfinite(c)) else None
                                  for c in cov]
    return SequenceFile(timestamps_ns=np.asarray(t_ns, dtype=np.int64), transforms={TIP_TRANSFORM: mats},
                        statuses={TIP_TRANSFORM: st}, frame_numbers=np.arange(n, dtype=np.int64),
                        frame_fields={TIP_COVARIANCE: cov_text}, pixel_type="MET_UCHAR",
                        header={**_TRACKING_HEADER, **(header or {})})
