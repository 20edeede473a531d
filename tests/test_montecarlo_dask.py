"""`tiptrack montecarlo --scheduler` (issue 16): the runs made anywhere, pooled by the engine, give
the numbers the threads give — bit for bit, whatever the order the runs come back in."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

import pytest

from tiptrack import _tiptrack as native
from tiptrack.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def short(tmp_path_factory: pytest.TempPathFactory) -> Path:
    text = (ROOT / "crates" / "tiptrack-sim" / "scenarios" / "or-hard.toml").read_text()
    assert "duration_s = 60.0" in text
    p = tmp_path_factory.mktemp("mc") / "short.toml"
    p.write_text(text.replace("duration_s = 60.0", "duration_s = 8.0"))
    return p


def _same(a: dict, b: dict) -> None:  # type: ignore[type-arg]
    assert a["methods"].keys() == b["methods"].keys()
    for m in a["methods"]:
        for k, v in a["methods"][m].items():
            w = b["methods"][m][k]
            same = (v == w) or (isinstance(v, float) and math.isnan(v) and math.isnan(w))
            assert same, (m, k, v, w)
    assert json.dumps(a["clocks_found"], sort_keys=True) == json.dumps(b["clocks_found"], sort_keys=True)


def test_runs_pooled_in_any_order_are_the_threads_numbers(short: Path) -> None:
    threads = native.montecarlo(str(short), 4, 11, workers=2)
    parts = [native.montecarlo_run(short.read_text(), 4, 11, k) for k in range(4)]
    random.Random(5).shuffle(parts)
    _same(threads, native.montecarlo_combine(str(short), 4, 11, parts))
    with pytest.raises(Exception, match="given twice"):
        native.montecarlo_combine(str(short), 4, 11, parts + parts[:1])
    with pytest.raises(Exception, match="3 runs given, 4 expected"):
        native.montecarlo_combine(str(short), 4, 11, parts[:3])
    with pytest.raises(Exception, match="not one of the 4 runs"):
        native.montecarlo_run(str(short), 4, 11, 4)


def test_montecarlo_on_a_local_dask_cluster(short: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert main(["montecarlo", str(short), "--runs", "4", "--seed", "11", "--json"]) == 0
    threads = json.loads(capsys.readouterr().out)
    assert main(["montecarlo", str(short), "--runs", "4", "--seed", "11", "--json", "--scheduler", "local", "--workers", "2"]) == 0
    dask = json.loads(capsys.readouterr().out)
    assert dask == threads


def test_an_unreachable_scheduler_is_one_clear_error(short: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    capsys.readouterr()
    assert main(["montecarlo", str(short), "--runs", "2", "--scheduler", f"tcp://127.0.0.1:{port}", "--connect-timeout", "1"]) == 2
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err


def test_montecarlo_runs_the_methods_asked_for_and_refuses_one_the_room_cannot_run(short: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 10: methods selectable in montecarlo; the rows asked for are the rows of the full run."""
    capsys.readouterr()
    assert main(["montecarlo", str(short), "--runs", "2", "--seed", "11", "--json", "--method", "fused", "--method", "tiptrack"]) == 0
    picked = json.loads(capsys.readouterr().out)
    assert list(picked["methods"]) == ["fused", "tiptrack", "oracle"], "tiptrack brings its yardstick"
    assert main(["montecarlo", str(short), "--runs", "2", "--seed", "11", "--json"]) == 0
    full = json.loads(capsys.readouterr().out)
    assert {m: full["methods"][m] for m in picked["methods"]} == picked["methods"], "the same numbers as in the full run"
    parts = [native.montecarlo_run(short.read_text(), 2, 11, k, methods=["fused"]) for k in range(2)]
    assert list(native.montecarlo_combine(str(short), 2, 11, parts, methods=["fused"])["methods"]) == ["fused"]
    with pytest.raises(Exception, match="acoustic_only.*has not the sensors"):
        native.montecarlo(str(short), 2, 11, methods=["acoustic_only"])
    with pytest.raises(Exception, match="no_such"):
        native.montecarlo(str(short), 2, 11, methods=["no_such"])
