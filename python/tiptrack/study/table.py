"""The tidy results table of a sweep: one row per (scenario point, seed, method), in that order,
written as ``results.parquet`` and ``results.csv`` (pyarrow), and its per-point summary.

Columns: ``point``, ``point_hash``, one column per varied key (its value), ``seed``, ``method``,
the engine's numbers of that run (``tip_rmse_mm``, ``tip_rmse_occluded_mm``, ``tip_p95_mm``,
``tip_max_mm``, ``anees`` with ``anees_lo``/``anees_hi``, the batch-means test ``nees_batch``,
``nees_batch_lo``/``nees_batch_hi``, ``nees_consistent``, ``rejected``, ``n``) and per clock found
online ``clock_<sensor>_offset_err_ms``, ``_drift_err_ppm``, ``_converged``. Null where the engine
gives none (never occluded, too short to test, no online clock).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

from tiptrack.study.grid import Point
from tiptrack.study.run import ORACLE

METRICS = ("tip_rmse_mm", "tip_rmse_occluded_mm", "tip_p95_mm", "tip_max_mm", "anees", "nees_batch")


def method_order() -> list[str]:
    from tiptrack import _tiptrack as native

    order = native.method_names()
    return order[: order.index("tiptrack") + 1] + [ORACLE] + order[order.index("tiptrack") + 1:] if "tiptrack" in order else order + [ORACLE]


def rows(points: Sequence[Point], seeds: Sequence[int], methods: Sequence[str] | None, runs: dict[tuple[int, int], dict[str, Any]]) -> list[dict[str, Any]]:
    """The table's rows, ordered by point, seed, then the methods' order in the engine."""
    order = method_order()
    wanted = None if methods is None else set(methods) | ({ORACLE} if "tiptrack" in methods else set())
    sensors = sorted({c["sensor"] for r in runs.values() for c in r["clocks_found"]})
    out = []
    for p in points:
        for s in seeds:
            r = runs[(p.index, s)]
            clocks = {c["sensor"]: c for c in r["clocks_found"]}
            for name in sorted(r["methods"], key=order.index):
                if wanted is not None and name not in wanted:
                    continue
                m = r["methods"][name]
                row: dict[str, Any] = {"point": p.index, "point_hash": p.hash, **dict(p.values), "seed": s, "method": name}
                for k in ("tip_rmse_mm", "tip_rmse_occluded_mm", "tip_p95_mm", "tip_max_mm", "anees"):
                    row[k] = m[k]
                row["anees_lo"], row["anees_hi"] = m["anees_band"]
                row["nees_batch"] = m["nees_batch"]
                row["nees_batch_lo"], row["nees_batch_hi"] = m["nees_batch_band"] or (None, None)
                row["nees_consistent"] = m["nees_consistent"]
                row["rejected"] = m["rejected"]
                row["n"] = m["n"]
                for sensor in sensors:
                    c = clocks.get(sensor)
                    row[f"clock_{sensor}_offset_err_ms"] = c["offset_err_ms"] if c else None
                    row[f"clock_{sensor}_drift_err_ppm"] = c["drift_err_ppm"] if c else None
                    row[f"clock_{sensor}_converged"] = c["converged"] if c else None
                out.append(row)
    return out


def write(table_rows: list[dict[str, Any]], out: Path) -> tuple[Path, Path]:
    """``out/results.parquet`` and ``out/results.csv``."""
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    out.mkdir(parents=True, exist_ok=True)
    t = pa.Table.from_pylist(table_rows)
    pq.write_table(t, out / "results.parquet")
    pacsv.write_csv(t, out / "results.csv")
    return out / "results.parquet", out / "results.csv"


def mean_band(values: Sequence[float | None], confidence: float = 0.95) -> tuple[float | None, float | None, float | None, int]:
    """Mean over seeds and its two-sided Student-t confidence interval (nulls and NaN left out;
    None where there is nothing to average, no band from one value)."""
    from tiptrack import _tiptrack as native

    v = [x for x in values if x is not None and not math.isnan(x)]
    n = len(v)
    if n == 0:
        return None, None, None, 0
    mean = math.fsum(v) / n
    if n == 1:
        return mean, None, None, 1
    sd = math.sqrt(math.fsum((x - mean) ** 2 for x in v) / (n - 1))
    h = native.student_t_quantile(0.5 * (1 + confidence), n - 1) * sd / math.sqrt(n)
    return mean, mean - h, mean + h, n


def summary(table_rows: list[dict[str, Any]], keys: Sequence[str]) -> list[dict[str, Any]]:
    """Per (point, method): the varied keys, the number of seeds, and per metric its mean over seeds
    with the 95 % band (``<metric>``, ``<metric>_lo``, ``<metric>_hi``), and the share of seeds whose
    batch-means test says consistent."""
    groups: dict[tuple[int, str], list[dict[str, Any]]] = {}
    for r in table_rows:
        groups.setdefault((r["point"], r["method"]), []).append(r)
    out = []
    for (point, method), rs in groups.items():
        s: dict[str, Any] = {"point": point, **{k: rs[0][k] for k in keys}, "method": method, "seeds": len(rs)}
        for m in METRICS:
            s[m], s[f"{m}_lo"], s[f"{m}_hi"], _ = mean_band([r[m] for r in rs])
        tested = [r["nees_consistent"] for r in rs if r["nees_consistent"] is not None]
        s["consistent_share"] = sum(tested) / len(tested) if tested else None
        out.append(s)
    return out
