"""The hand-written stubs match the compiled module (mypy.stubtest), so users' type checkers see
the real API."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_stubs_match_the_compiled_module():  # type: ignore[no-untyped-def]
    pytest.importorskip("mypy")
    r = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "--ignore-disjoint-bases", "--allowlist", str(ROOT / ".mypy-stubtest-allowlist"), "tiptrack._tiptrack"],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_package_is_marked_typed():  # type: ignore[no-untyped-def]
    import tiptrack

    assert (Path(tiptrack.__file__).parent / "py.typed").exists()
