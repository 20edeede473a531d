"""tiptrack sweep: the grid is checked by the engine's parser before any run, the rows are the
engine's per-run numbers, and they do not depend on the number of workers, their order, a resume
or a worker killed mid-sweep (Dask LocalCluster of processes on loopback).

Short points (`duration_s = 3`) and few seeds keep each test to seconds.
"""

from __future__ import annotations

import json
import os
import signal
import socket
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("distributed")
pytest.importorskip("pyarrow")

from tiptrack import ConfigError  # noqa: E402
from tiptrack import _tiptrack as native  # noqa: E402
from tiptrack.cli import main  # noqa: E402
from tiptrack.study import grid, table  # noqa: E402
from tiptrack.study.cache import Cache  # noqa: E402
from tiptrack.study.run import DaskRunner, Settings, ThreadRunner, sweep  # noqa: E402

SCENARIO = "nominal"
AXES = [grid.Axis("duration_s", (3.0,)), grid.Axis("sensors.optical.noise_mm", (0.1, 0.4))]
SEEDS = [3, 4, 5]
METHODS = ["em_raw", "fused", "tiptrack"]


def points() -> list[grid.Point]:
    return grid.points(SCENARIO, AXES, Settings().tag())


def run_sweep(runner: Any, cache_dir: Path, **kw: Any) -> list[dict[str, Any]]:
    pts = points()
    runs = sweep(pts, SEEDS, METHODS, Cache(cache_dir), runner, Settings(), **kw)
    return table.rows(pts, SEEDS, METHODS, runs)


def same(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> bool:
    """Bit for bit: floats compared through their exact repr (NaN equal to NaN)."""
    return json.dumps(a) == json.dumps(b)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, Any]]:
    return run_sweep(ThreadRunner(1), tmp_path_factory.mktemp("ref"))


def test_vary_specs_parse_to_values() -> None:
    assert grid.parse_axis("distortion.static_rms_mm=0.5,1,2").values == (0.5, 1, 2)
    assert grid.parse_axis("distortion.static_rms_mm=0.5:4:8").values[::7] == (0.5, 4.0)
    assert grid.parse_axis("sensors.ultrasound.enabled=true,false").values == (True, False)
    assert grid.parse_axis('motion.model="point"').values == ("point",)
    for bad in ("distortion.static_rms_mm", "distortion.static_rms_mm=", "x=1:2", "x=1:2:0", "x=1,,2", "x=1,1"):
        with pytest.raises(ValueError):
            grid.parse_axis(bad)


def test_a_point_is_the_scenario_with_the_keys_set() -> None:
    toml = native.scenario_point(SCENARIO, [("distortion.static_rms_mm", 3), ("motion.random_deflections.per_minute", 2.5)])
    base = native.scenario_info(SCENARIO)[2]
    assert toml != base
    assert "static_rms_mm = 3.0" in toml and "per_minute = 2.5" in toml
    # The same point however it is spelt: the identity is the resolved scenario.
    assert native.scenario_point(SCENARIO, [("distortion.static_rms_mm", 3.0), ("motion.random_deflections.per_minute", 2.5)]) == toml
    # An element of an array of tables by its index.
    hard = native.scenario_point("or-hard", [("motion.deflections.0.angle_deg", 30)])
    assert "angle_deg = 30.0" in hard


@pytest.mark.parametrize("key, value, named", [
    ("distortion.static_rms", 1.0, "distortion.static_rms"),         # unknown key in a table
    ("sensors.emm.rate_hz", 10.0, "sensors.emm"),                     # unknown table on the way
    ("durations_s", 10.0, "durations_s"),                             # unknown top-level key
    ("sensors.optical.rate_hz", -5.0, "sensors.optical.rate_hz"),     # out of range (validate)
    ("distortion.static_rms_mm", "big", "distortion.static_rms_mm"),  # wrong type
    ("motion.deflections.0.angle_deg", 10.0, "motion.deflections"),   # nominal has no deflection
])
def test_bad_points_name_the_key(key: str, value: Any, named: str) -> None:
    with pytest.raises(ConfigError, match=named.replace(".", r"\.")):
        native.scenario_point(SCENARIO, [(key, value)])


def test_bad_input_fails_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "study"
    base = ["sweep", SCENARIO, "--runs", "2", "--out", str(out), "--quiet"]
    cases = {
        "nothing to vary": [],
        "unknown scenario key": ["--vary", "sensors.optical.noise=1,2"],
        "rate_hz": ["--vary", "sensors.optical.rate_hz=60,-1"],
        "no values": ["--vary", "duration_s="],
        "--methods": ["--vary", "duration_s=3", "--methods", "fused,kalman"],
    }
    for message, extra in cases.items():
        assert main(base + extra) == 2, message
        assert message in capsys.readouterr().err
    # A scheduler nobody listens on: a free loopback port.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert main(base + ["--vary", "duration_s=3", "--scheduler", f"tcp://127.0.0.1:{port}", "--connect-timeout", "1"]) == 2
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err
    assert not out.exists()


def test_rows_are_the_engines_per_run_numbers(reference: list[dict[str, Any]], tmp_path: Path) -> None:
    pts = points()
    assert len(reference) == len(pts) * len(SEEDS) * (len(METHODS) + 1)  # + the oracle beside tiptrack
    assert [r["method"] for r in reference[:4]] == ["em_raw", "fused", "tiptrack", "oracle"]
    # A row is what `tiptrack montecarlo` says of that one seed of that point.
    point = tmp_path / "point.toml"
    point.write_text(pts[1].toml)
    mc = native.montecarlo(str(point), 1, SEEDS[2])
    for method in ("em_raw", "fused", "tiptrack", "oracle"):
        row = next(r for r in reference if r["point"] == 1 and r["seed"] == SEEDS[2] and r["method"] == method)
        for k in ("tip_rmse_mm", "tip_rmse_occluded_mm", "tip_p95_mm", "anees", "nees_batch", "nees_consistent"):
            assert json.dumps(row[k]) == json.dumps(mc["methods"][method][k]), (method, k)
    assert row["sensors.optical.noise_mm"] == 0.4 and row["duration_s"] == 3.0


def test_threads_and_order_do_not_change_a_bit(reference: list[dict[str, Any]], tmp_path: Path) -> None:
    assert same(run_sweep(ThreadRunner(2), tmp_path / "a", chunk=1, shuffle=7), reference)


def test_a_resumed_sweep_runs_only_what_is_missing(reference: list[dict[str, Any]], tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    pts = points()
    # First only one method, then all: the cache keeps per method and adds the rest.
    sweep(pts, SEEDS, ["fused"], Cache(cache), ThreadRunner(2), Settings())
    (cache / pts[0].hash / f"{SEEDS[1]}.json").unlink()  # as if interrupted before this run
    ran: list[int] = []

    class Counting(ThreadRunner):
        def results(self, tasks, settings):  # type: ignore[no-untyped-def]
            for task, runs in super().results(tasks, settings):
                ran.extend(len(r["methods"]) for r in runs)
                yield task, runs

    assert same(run_sweep(Counting(2), cache), reference)
    # One run with every method asked (and the oracle), five with the two missing methods
    # (em_raw, tiptrack, and the oracle with it) — never fused again where it was cached.
    assert sorted(ran) == [3] * 5 + [4]
    ran.clear()
    assert same(run_sweep(Counting(2), cache), reference) and ran == []


def test_a_local_dask_cluster_gives_the_same_bits(reference: list[dict[str, Any]], tmp_path: Path) -> None:
    runner = DaskRunner("local", workers=2)
    try:
        assert runner.workers == 2
        assert same(run_sweep(runner, tmp_path / "c", chunk=1, shuffle=3), reference)
        # The same cluster reached by its address, as `--scheduler tcp://HOST:PORT` does.
        address = runner.cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        remote = DaskRunner(address, connect_timeout_s=5)
        try:
            assert same(run_sweep(remote, tmp_path / "d", chunk=2, shuffle=4), reference)
        finally:
            remote.close()
    finally:
        runner.close()


def test_a_worker_killed_mid_sweep_costs_only_time(reference: list[dict[str, Any]], tmp_path: Path) -> None:
    runner = DaskRunner("local", workers=2)
    killed: dict[str, Any] = {}

    def kill_one_busy_worker(done: int) -> None:
        if killed or done == 0:
            return
        busy = {w: ts for w, ts in runner.client.processing().items() if ts}
        if not busy:
            return
        victim = next(iter(busy))
        pid = runner.client.run(os.getpid, workers=[victim])[victim]
        killed.update(worker=victim, tasks=list(busy[victim]), pid=pid)
        os.kill(pid, signal.SIGKILL)

    def times_started(dask_scheduler: Any, keys: list[str]) -> dict[str, int]:
        return {k: sum(1 for s in dask_scheduler.story(k) if s[2] == "processing") for k in keys}

    try:
        rows = run_sweep(runner, tmp_path / "k", chunk=1, progress=kill_one_busy_worker)
        assert killed and killed["tasks"], "no worker was killed while busy"
        started = runner.client.run_on_scheduler(times_started, keys=killed["tasks"])
    finally:
        runner.close()
    # The dead worker's tasks were started again elsewhere; the sweep has every row, once, bit
    # for bit as without the kill.
    assert all(n >= 2 for n in started.values()), started
    assert same(rows, reference)


def test_the_command_writes_table_and_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import pyarrow.parquet as pq

    out = tmp_path / "study"
    args = ["sweep", SCENARIO, "--vary", "duration_s=3", "--vary", "sensors.optical.noise_mm=0.1:0.4:2", "--runs", "3",
            "--seed", "3", "--methods", ",".join(METHODS), "--workers", "2", "--out", str(out), "--json"]
    assert main(args) == 0
    captured = capsys.readouterr()
    r = json.loads(captured.out)
    assert r["keys"] == ["duration_s", "sensors.optical.noise_mm"] and r["seeds"] == 3
    assert len(r["rows"]) == 2 * 4
    fused = [s for s in r["rows"] if s["method"] == "fused"]
    assert all(s["tip_rmse_mm_lo"] <= s["tip_rmse_mm"] <= s["tip_rmse_mm_hi"] for s in fused)
    t = pq.read_table(out / "results.parquet")
    assert t.num_rows == 2 * 3 * 4
    assert (out / "results.csv").read_text().count("\n") == 2 * 3 * 4 + 1
    html = (out / "index.html").read_text()
    assert "tip_rmse_mm_vs_sensors_optical_noise_mm.png" in html
    assert (out / "tip_rmse_mm_vs_sensors_optical_noise_mm.png").stat().st_size > 1000
    # Again: everything comes from the cache, the same table.
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out) == r


def test_the_progress_bar_counts_the_cache_apart_and_gives_an_eta() -> None:
    import io

    from tiptrack.study.run import progress_bar

    out = io.StringIO()
    show = progress_bar(10, out)
    show(4)  # what the cache held
    assert "4/10 runs (4 cached)" in out.getvalue() and "ETA" not in out.getvalue()
    show(6)
    assert out.getvalue().rsplit("\r", 1)[-1].count("ETA") == 1
    show(10)
    assert out.getvalue().endswith("\n") and "ETA" not in out.getvalue().rsplit("\r", 1)[-1]
