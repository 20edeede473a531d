"""The resumable cache of a sweep: ``DIR/cache/<point hash>/<seed>.json`` holds that run's rows,
one per method (the engine's summary of the run), plus its clocks.

Only the process that drives the sweep writes here (workers may be other machines), each file
whole or not at all (written beside, then renamed), so an interrupted sweep leaves finished runs
and nothing half-written. A run whose file lacks a method asked for now is run again for the
missing methods only, and the rows merged.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


class Cache:
    def __init__(self, root: Path) -> None:
        self.root = root

    def _path(self, point_hash: str, seed: int) -> Path:
        return self.root / point_hash / f"{seed}.json"

    def get(self, point_hash: str, seed: int) -> dict[str, Any] | None:
        """The cached run {"seed", "methods": {name: row}, "clocks_found"}, or None."""
        try:
            return json.loads(self._path(point_hash, seed).read_text())  # type: ignore[no-any-return]
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return None  # unreadable: run it again

    def put(self, point_hash: str, run: dict[str, Any]) -> None:
        """Stores a run, merged over what is cached for it (new rows win)."""
        old = self.get(point_hash, run["seed"])
        if old is not None:
            run = {**old, **run, "methods": {**old["methods"], **run["methods"]}}
        p = self._path(point_hash, run["seed"])
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(json.dumps(run))
        os.replace(tmp, p)

    def describe(self, point_hash: str, toml: str) -> None:
        """Leaves the point's scenario beside its runs, for a person reading the cache."""
        p = self.root / point_hash / "scenario.toml"
        if not p.exists():
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(toml)
