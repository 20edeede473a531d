"""The grid of a sweep: ``--vary KEY=V1,V2,...`` or ``--vary KEY=LO:HI:N`` per scenario key.

Each point is the scenario with the keys set, checked by the engine's own scenario parser
(``_tiptrack.scenario_point``: an unknown key or an impossible value is a ConfigError naming the
key) before any run starts. A point is known by the hash of its resolved TOML, so the cache does
not depend on how the grid was spelt.
"""

from __future__ import annotations

import hashlib
import itertools
from dataclasses import dataclass
from typing import Union

Value = Union[bool, int, float, str]


@dataclass(frozen=True)
class Axis:
    key: str
    values: tuple[Value, ...]


@dataclass(frozen=True)
class Point:
    index: int
    values: tuple[tuple[str, Value], ...]
    toml: str
    hash: str


def _scalar(key: str, text: str) -> Value:
    """A value as TOML spells it: 1 → int, 0.5 → float, true/false → bool, "x" → str; a bare word is a string."""
    text = text.strip()
    if not text:
        raise ValueError(f"--vary {key}: an empty value")
    if text in ("true", "false"):
        return text == "true"
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "\"'":
        return text[1:-1]
    for kind in (int, float):
        try:
            return kind(text.replace("_", ""))
        except ValueError:
            pass
    return text


def _linspace(key: str, spec: str) -> tuple[float, ...]:
    parts = spec.split(":")
    try:
        lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
    except (ValueError, IndexError):
        raise ValueError(f"--vary {key}={spec}: a range is LO:HI:N (N an integer ≥ 1)") from None
    if len(parts) != 3 or n < 1:
        raise ValueError(f"--vary {key}={spec}: a range is LO:HI:N (N an integer ≥ 1)")
    if n == 1:
        return (lo,)
    # Spelt as lo + k·step so that the end points are exact.
    return tuple(lo + (hi - lo) * k / (n - 1) for k in range(n))


def parse_axis(spec: str) -> Axis:
    """``KEY=V1,V2,...`` or ``KEY=LO:HI:N``."""
    key, sep, rest = spec.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"--vary {spec!r}: write KEY=V1,V2,... or KEY=LO:HI:N")
    if not rest.strip():
        raise ValueError(f"--vary {key}: no values (an empty grid)")
    if ":" in rest and "," not in rest and not rest.strip().startswith('"'):
        values: tuple[Value, ...] = _linspace(key, rest)
    else:
        values = tuple(_scalar(key, v) for v in rest.split(","))
    if len(set(values)) != len(values):
        raise ValueError(f"--vary {key}: a value is given twice")
    return Axis(key, values)


def points(scenario: str, axes: list[Axis], settings: str = "") -> list[Point]:
    """Every combination of the axes' values (the first axis slowest), each checked by the engine.
    `settings` (how the runs are scored, e.g. the clocks) is part of a point's hash."""
    from tiptrack import _tiptrack as native

    keys = [a.key for a in axes]
    if len(set(keys)) != len(keys):
        raise ValueError(f"--vary: a key is varied twice ({', '.join(k for k in keys if keys.count(k) > 1)})")
    out = []
    for i, combo in enumerate(itertools.product(*(a.values for a in axes))):
        values = tuple(zip(keys, combo))
        toml = native.scenario_point(scenario, list(values))
        out.append(Point(i, values, toml, hashlib.sha256(f"{settings}\n{toml}".encode()).hexdigest()[:16]))
    return out
