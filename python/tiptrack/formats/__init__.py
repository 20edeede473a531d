"""File formats: PLUS sequence files, NDI Track exports and the tiptrack recording (JSON Lines).

>>> from tiptrack.formats import plus, ndi, recording
>>> seq = plus.read("TransformInterpolationTest.igs.mha")       # -> plus.SequenceFile
>>> rec = recording.from_sequence(seq)                            # -> recording.Recording
>>> recording.write(rec, "session.jsonl")

Every reader raises :class:`FormatError` on bad input; the error names the file, the field (or
column) and the line, so a user can open the file at the right place.
"""

from __future__ import annotations

from pathlib import Path

from tiptrack import TiptrackError

__all__ = ["FormatError"]


class FormatError(TiptrackError):  # type: ignore[misc]  # TiptrackError comes from the extension module
    """A file does not follow its format.

    >>> raise FormatError("expected 16 numbers, got 15", path="a.mha", field="Seq_Frame0003_ProbeToTrackerTransform", line=42)
    Traceback (most recent call last):
    tiptrack.formats.FormatError: a.mha:42: Seq_Frame0003_ProbeToTrackerTransform: expected 16 numbers, got 15

    ``path``, ``field`` and ``line`` (1-based) are kept as attributes; any of them may be None
    when it does not apply (a file-level problem has no field, binary data has no line).
    """

    def __init__(self, message: str, *, path: str | Path | None = None, field: str | None = None, line: int | None = None) -> None:
        self.message = message
        self.path = None if path is None else str(path)
        self.field = field
        self.line = line
        where = self.path if self.path is not None else "<input>"
        if line is not None:
            where += f":{line}"
        super().__init__(f"{where}: {field}: {message}" if field else f"{where}: {message}")
