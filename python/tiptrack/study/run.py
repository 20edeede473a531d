"""Running a sweep: the runs still missing from the cache, in chunks of seeds of one point, on
local threads (the engine releases the GIL) or on Dask workers (``dask.distributed``).

A chunk is a pure function of (point, seeds, methods, settings): whichever worker runs it, and in
whatever order chunks finish, it gives the same rows, and the driver files them by (point, seed),
never by arrival. A chunk lost with its worker is run again by the Dask scheduler; its rows are
filed once, when a result arrives, so nothing is lost or counted twice.
"""

from __future__ import annotations

import math
import random
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

from tiptrack.study.cache import Cache
from tiptrack.study.grid import Point

ORACLE = "oracle"
# Largest chunk: a lost worker costs at most this many runs, and the progress bar moves.
MAX_CHUNK = 25


@dataclass(frozen=True)
class Settings:
    """How each run is scored; part of every point's hash."""

    clocks: str = "online"
    rate_hz: float = 50.0

    def tag(self) -> str:
        return f"clocks={self.clocks} rate_hz={self.rate_hz!r}"


@dataclass(frozen=True)
class Task:
    point: Point
    seeds: tuple[int, ...]
    # None: every method the scenario has the sensors for.
    methods: tuple[str, ...] | None


def run_chunk(toml: str, seeds: Sequence[int], methods: Sequence[str] | None, settings: Settings) -> list[dict[str, Any]]:
    """One chunk on a worker: each seed of the point through the methods (the engine, GIL released)."""
    from tiptrack import _tiptrack as native

    return native.montecarlo_seeds(toml, list(seeds), None if methods is None else list(methods),
                                   rate_hz=settings.rate_hz, clocks=settings.clocks)


def missing_methods(run: dict[str, Any] | None, methods: Sequence[str] | None) -> tuple[str, ...] | None | bool:
    """What a cached run still needs: False (nothing), None (every method) or the methods to run."""
    if run is None:
        return None if methods is None else tuple(methods)
    if methods is None:
        return False if run.get("all") else None
    rows = run["methods"]
    need = [m for m in methods if m not in rows]
    if "tiptrack" in methods and ORACLE not in rows and "tiptrack" not in need:
        need.append("tiptrack")  # the oracle row comes with tiptrack
    return tuple(need) if need else False


def chunk_size(runs: int, workers: int) -> int:
    """About four chunks per worker (balance at the end), at most MAX_CHUNK runs each."""
    return max(1, min(MAX_CHUNK, math.ceil(runs / (4 * max(1, workers)))))


def plan(points: Sequence[Point], seeds: Sequence[int], methods: Sequence[str] | None, cache: Cache,
         workers: int, chunk: int | None = None) -> tuple[list[Task], int]:
    """The chunks still to run, and how many runs the cache already holds."""
    todo: dict[tuple[int, tuple[str, ...] | None], list[int]] = {}
    cached = 0
    for p in points:
        for s in seeds:
            need = missing_methods(cache.get(p.hash, s), methods)
            if need is False:
                cached += 1
            else:
                todo.setdefault((p.index, need), []).append(s)  # type: ignore[arg-type]
    runs = sum(len(v) for v in todo.values())
    size = chunk or chunk_size(runs, workers)
    tasks = [Task(points[i], tuple(ss[k:k + size]), need) for (i, need), ss in todo.items() for k in range(0, len(ss), size)]
    return tasks, cached


class ThreadRunner:
    """K threads in this process: the engine releases the GIL while it runs."""

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise ValueError("--workers needs at least 1")
        self.workers = workers

    def results(self, tasks: Sequence[Task], settings: Settings) -> Iterator[tuple[Task, list[dict[str, Any]]]]:
        with ThreadPoolExecutor(self.workers) as pool:
            futures = {pool.submit(run_chunk, t.point.toml, t.seeds, t.methods, settings): t for t in tasks}
            try:
                for f in as_completed(futures):
                    yield futures[f], f.result()
            finally:
                for f in futures:
                    f.cancel()

    def close(self) -> None:
        pass


class DaskRunner:
    """A Dask cluster: a scheduler address (``tcp://HOST:8786``), or ``local`` for a LocalCluster of
    K worker processes on this machine (loopback)."""

    def __init__(self, scheduler: str, workers: int = 2, connect_timeout_s: float = 10.0) -> None:
        from distributed import Client, LocalCluster

        self.cluster = None
        if scheduler == "local":
            if workers < 1:
                raise ValueError("--workers needs at least 1")
            import dask

            # The nanny's default MALLOC_TRIM_THRESHOLD_ (64 KiB) switches off glibc's dynamic mmap
            # threshold: the engine's buffers are then mapped and unmapped on every run (1.6× the
            # page faults, 5–20 % more CPU per run, measured in docs/studies.md). Leave glibc be.
            with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
                self.cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                            dashboard_address=None)
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(scheduler, timeout=connect_timeout_s)
            except (OSError, TimeoutError) as e:
                raise ConnectionError(f"cannot reach the Dask scheduler at {scheduler} within {connect_timeout_s:g} s: {e}") from None
        self.workers = max(1, sum(self.client.nthreads().values()))

    def results(self, tasks: Sequence[Task], settings: Settings) -> Iterator[tuple[Task, list[dict[str, Any]]]]:
        from distributed import as_completed as dask_completed

        futures = {}
        for t in tasks:
            key = f"tiptrack-sweep-{t.point.hash}-{t.seeds[0]}-{len(t.seeds)}-{'all' if t.methods is None else '+'.join(t.methods)}"
            futures[self.client.submit(run_chunk, t.point.toml, t.seeds, t.methods, settings, key=key, pure=False)] = t
        try:
            for f in dask_completed(list(futures)):
                yield futures[f], f.result()
        finally:
            for f in futures:
                f.release()

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def progress_bar(total: int, stream: Any = None) -> Callable[[int], None]:
    """``[#####.....]  370/600 runs (120 cached)  41 s, ETA 52 s`` on `stream` (default stderr); the
    first count it is shown is what the cache held, and the ETA is from the runs made since."""
    t0 = time.perf_counter()
    stream = sys.stderr if stream is None else stream
    width = len(str(total))
    first: list[int] = []

    def show(done: int) -> None:
        elapsed = time.perf_counter() - t0
        if not first:
            first.append(done)
        cached = first[0]
        new = done - cached
        eta = f", ETA {elapsed / new * (total - done):.0f} s" if 0 < new and done < total else ""
        filled = round(30 * done / max(1, total))
        note = f" ({cached} cached)" if cached else ""
        stream.write(f"\r[{'#' * filled}{'.' * (30 - filled)}] {done:>{width}}/{total} runs{note}  {elapsed:.0f} s{eta}   ")
        if done >= total:
            stream.write("\n")
        stream.flush()

    return show


def sweep(points: Sequence[Point], seeds: Sequence[int], methods: Sequence[str] | None, cache: Cache,
          runner: ThreadRunner | DaskRunner, settings: Settings, progress: Callable[[int], None] | None = None,
          chunk: int | None = None, shuffle: int | None = None) -> dict[tuple[int, int], dict[str, Any]]:
    """Runs what the cache lacks and returns every run, by (point index, seed). `shuffle` (a seed)
    submits the chunks in a random order (tests: the order must not matter)."""
    for p in points:
        cache.describe(p.hash, p.toml)
    tasks, cached = plan(points, seeds, methods, cache, runner.workers, chunk)
    if shuffle is not None:
        random.Random(shuffle).shuffle(tasks)
    done = cached
    if progress:
        progress(done)
    for task, runs in runner.results(tasks, settings):
        for r in runs:
            # "all": run with every method the point has, so a later sweep asking for all is served.
            cache.put(task.point.hash, {**r, "all": True} if task.methods is None else r)
        done += len(runs)
        if progress:
            progress(done)
    out: dict[tuple[int, int], dict[str, Any]] = {}
    for p in points:
        for s in seeds:
            got = cache.get(p.hash, s)
            if got is None:
                raise RuntimeError(f"run of point {p.index} seed {s} missing after the sweep (cache at {cache.root} not writable?)")
            out[(p.index, s)] = got
    return out
