"""Fuzz the PLUS and NDI readers with mangled files (docs/reliability.md).

``python tests/fuzz_readers.py KIND [INPUTS] [SEED]``, KIND one of ``ndi``, ``plus-mha``,
``plus-nrrd``, ``plus-device-set`` (default 100 000 inputs, seed 1). Every input is a valid file
(tests/data, ../shared/data/plus) mutated: bytes flipped or replaced, lines dropped, duplicated or
cut, numbers swapped for edge values, the file truncated. The property: the reader returns a value
or raises :class:`FormatError` (naming the file), never another exception; the slowest input is
reported (a hang would show there). tests/test_fuzz_readers.py runs a small version.
"""

from __future__ import annotations

import random
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

from tiptrack.formats import FormatError, ndi, plus, plus_device_set

HERE = Path(__file__).resolve().parent
SHARED_PLUS = HERE.parents[0].parent / "shared" / "data" / "plus"

EDGE = [b"0", b"-1", b"nan", b"inf", b"-inf", b"1e309", b"99999999999999999999", b"", b" ", b"\x00", b"\xff\xfe",
        b"1,2", b"True", b"=", b":", b"\t"]


def corpus(kind: str, workdir: Path) -> tuple[list[bytes], str, Callable[[Path], Any]]:
    """Valid files of `kind` (their bytes), the suffix to write them with, and the reader."""
    if kind == "ndi":
        return [(HERE / "data" / "ndi_track_polaris.tsv").read_bytes()], ".tsv", ndi.read
    if kind == "plus-mha":
        names = ["SyntheticTrackerBuffer20.igs.mha", "Prostate10_tracker.igs.mha"]
        return [(SHARED_PLUS / n).read_bytes() for n in names], ".mha", plus.read
    if kind == "plus-nrrd":
        seq = plus.read(SHARED_PLUS / "SyntheticTrackerBuffer20.igs.mha")
        return [plus.write(seq, workdir / "seed.nrrd", compressed=False).read_bytes()], ".nrrd", plus.read
    if kind == "plus-device-set":
        xml = SHARED_PLUS / "PlusDeviceSet_Server_NDIAurora_NDIPolaris.xml"
        return [xml.read_bytes()], ".xml", plus_device_set.read
    raise SystemExit(f"unknown kind {kind!r}: ndi, plus-mha, plus-nrrd, plus-device-set")


def mutate(rng: random.Random, data: bytes) -> bytes:
    """A few mutations of a file, at the byte and at the line level."""
    b = bytearray(data)
    for _ in range(1 + rng.randrange(4)):
        if not b:
            break
        at = rng.randrange(len(b))
        op = rng.randrange(8)
        if op == 0:
            b[at] ^= 1 << rng.randrange(8)
        elif op == 1:
            b[at] = rng.randrange(256)
        elif op == 2:
            del b[at:at + rng.randrange(1, 32)]
        elif op == 3:
            b[at:at] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 16)))
        elif op == 4:
            del b[at:]
        else:
            # Line level: the text formats are line based.
            lines = bytes(b).split(b"\n")
            i = rng.randrange(len(lines))
            if op == 5:
                lines.insert(rng.randrange(len(lines) + 1), lines[i])
            elif op == 6:
                del lines[i]
            else:
                # A number (or a field's value) swapped for an edge value.
                words = lines[i].replace(b"\t", b" ").split(b" ")
                j = rng.randrange(len(words))
                words[j] = rng.choice(EDGE)
                lines[i] = b" ".join(words)
            b = bytearray(b"\n".join(lines))
    return bytes(b)


def run(kind: str, inputs: int, seed: int = 1) -> dict[str, Any]:
    """`inputs` mangled files of `kind` through the reader; raises AssertionError (with the input
    saved next to it) on anything but a value or a FormatError."""
    rng = random.Random(seed)
    # Each input is a file: in memory (tmpfs) where there is one, opening is half the cost.
    shm = Path("/dev/shm")
    with tempfile.TemporaryDirectory(prefix="tiptrack-fuzz-", dir=shm if shm.is_dir() else None) as tmp:
        work = Path(tmp)
        seeds, suffix, reader = corpus(kind, work)
        for s in seeds:
            path = work / f"seed{suffix}"
            path.write_bytes(s)
            reader(path)  # the corpus itself reads
        ok = errors = 0
        slowest, slowest_input = 0.0, b""
        t0 = time.perf_counter()
        path = work / f"input{suffix}"
        for _ in range(inputs):
            data = mutate(rng, rng.choice(seeds))
            path.write_bytes(data)
            t = time.perf_counter()
            try:
                reader(path)
                ok += 1
            except FormatError as e:
                assert str(path) in str(e), f"the error does not name the file: {e}"
                errors += 1
            except Exception as e:  # noqa: BLE001 - the point: anything else is a bug
                kept = Path.cwd() / f"fuzz-failure-{kind}{suffix}"
                kept.write_bytes(data)
                raise AssertionError(f"{kind}: {type(e).__name__}: {e} (input saved as {kept})") from e
            took = time.perf_counter() - t
            if took > slowest:
                slowest, slowest_input = took, data
        return {"kind": kind, "inputs": inputs, "seed": seed, "read": ok, "format_errors": errors,
                "seconds": time.perf_counter() - t0, "slowest_ms": slowest * 1e3, "slowest_input": slowest_input,
                "suffix": suffix}


if __name__ == "__main__":
    kind = sys.argv[1] if len(sys.argv) > 1 else "ndi"
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 100_000
    s = run(kind, n, int(sys.argv[3]) if len(sys.argv) > 3 else 1)
    # The slowest input is kept, to time it again on a quiet machine (a slow one is a hang's sign).
    slow = Path.cwd() / f"fuzz-slowest-{kind}{s['suffix']}"
    slow.write_bytes(s["slowest_input"])
    print(f"fuzz {s['kind']}: {s['inputs']} inputs (seed {s['seed']}) in {s['seconds']:.1f} s: {s['read']} read, "
          f"{s['format_errors']} FormatError, slowest input {s['slowest_ms']:.1f} ms (kept as {slow.name}), "
          "0 other exceptions")
