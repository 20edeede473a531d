"""Smoke run of the PLUS / NDI reader fuzzer (tests/fuzz_readers.py; the long runs' figures are
in docs/reliability.md): mangled files give a value or a FormatError naming the file, never
another exception."""

from __future__ import annotations

import pytest

import fuzz_readers  # tests/fuzz_readers.py


@pytest.mark.parametrize("kind", ["ndi", "plus-mha", "plus-nrrd", "plus-device-set"])
def test_mangled_files_read_or_raise_format_error(kind: str) -> None:
    s = fuzz_readers.run(kind, 300, seed=3)
    # Both outcomes are exercised: the mutations are neither all harmless nor all fatal.
    assert s["read"] > 0 and s["format_errors"] > 0, s
