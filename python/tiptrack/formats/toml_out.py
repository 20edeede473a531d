"""Writes the configuration trees tiptrack reads (`tiptrack.toml`) as TOML.

Only what those trees hold: tables of scalars, arrays of numbers (and of arrays: 4×4 matrices),
inline tables and arrays of tables (`[[sensors]]`). Floats are written in Python's shortest round-trip form,
so a written configuration reads back to the same values.
"""

from __future__ import annotations

import json
import math
from typing import Any


def _scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML cannot hold {v}")
        r = repr(v)
        return r if ("." in r or "e" in r or "inf" in r) else r + ".0"
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_scalar(x) for x in v) + "]"
    if isinstance(v, dict):  # an inline table (e.g. a sensor's shaft_coils)
        return "{ " + ", ".join(f"{k} = {_scalar(x)}" for k, x in v.items() if x is not None) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def dumps(tree: dict[str, Any], header: str = "") -> str:
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]
    tables = {k: v for k, v in tree.items() if isinstance(v, list) and v and all(isinstance(x, dict) for x in v)}
    for k, v in tree.items():
        if k not in tables and v is not None:
            lines.append(f"{k} = {_scalar(v)}")
    for k, rows in tables.items():
        for row in rows:
            lines.append("")
            lines.append(f"[[{k}]]")
            lines.extend(f"{rk} = {_scalar(rv)}" for rk, rv in row.items() if rv is not None)
    return "\n".join(lines) + "\n"
