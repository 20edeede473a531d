"""PLUS sequence files: every real recording in shared/data/plus, exact round trips, bad input."""

from __future__ import annotations

import contextlib
import re
import resource
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tiptrack import TiptrackError
from tiptrack.formats import FormatError, plus

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "plus"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason=f"shared PLUS recordings not found at {SHARED}")

# What each shared file holds, checked by hand against its header (see the final report).
# name: (frames, transform fields, not-OK frames per transform, image shape or None, compressed)
EXPECTED: dict[str, tuple[int, list[str], dict[str, int], tuple[int, ...] | None, bool]] = {
    "EightLandmarkPointsTrackedForPhantomRegistration.igs.mha": (
        1000, ["ReferenceToTrackerTransform", "StylusToTrackerTransform"], {}, None, False),
    "Prostate10_tracker.igs.mha": (10, ["ToolToTrackerTransform"], {}, (10, 1, 1), False),
    "SlidingProbeTrackingData.igs.mha": (
        85, ["NeedleToTrackerTransform", "ProbeToTrackerTransform", "ReferenceToTrackerTransform"], {}, None, False),
    "SyntheticTrackerBuffer20.igs.mha": (20, ["ToolToTrackerTransform"], {}, (20, 1, 1), False),
    "TimestampFilteringTest.igs.mha": (500, ["IdentityToIdentityTransform"], {}, (500, 1, 1), False),
    "TransformInterpolationTest.igs.mha": (
        500, ["ProbeToTrackerTransform", "ReferenceToTrackerTransform"], {"ProbeToTrackerTransform": 1}, (500, 1, 1), True),
}
FILES = sorted(EXPECTED)


def shared(name: str) -> Path:
    return SHARED / name


@needs_shared
def test_every_shared_sequence_file_is_covered() -> None:
    on_disk = sorted(p.name for p in SHARED.iterdir() if p.name.endswith((".mha", ".mhd", ".nrrd")))
    assert on_disk == FILES


@needs_shared
@pytest.mark.parametrize("name", FILES)
def test_frames_transforms_statuses(name: str) -> None:
    frames, transforms, not_ok, image_shape, compressed = EXPECTED[name]
    seq = plus.read(shared(name))
    assert seq.n_frames == frames
    assert sorted(seq.transforms) == transforms
    assert seq.invalid_counts() == {t: not_ok.get(t, 0) for t in transforms}
    assert seq.compressed is compressed
    assert (None if seq.image is None else seq.image.shape) == image_shape
    for t, mats in seq.transforms.items():
        assert mats.shape == (frames, 4, 4) and mats.dtype == np.float64
        ok = seq.statuses[t] == plus.OK
        assert np.all(np.isfinite(mats[ok])) and np.all(np.isnan(mats[~ok]))
        # Rigid homogeneous transforms: bottom row 0 0 0 1, orthonormal rotation (to the file's precision).
        np.testing.assert_array_equal(mats[ok][:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (int(ok.sum()), 1)))
        r = mats[ok][:, :3, :3]
        np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape), atol=1e-3)  # real data: up to 5.3e-4 off


@needs_shared
@pytest.mark.parametrize("name", FILES)
def test_timestamps_are_int64_ns_and_increasing(name: str) -> None:
    seq = plus.read(shared(name))
    assert seq.timestamps_ns.dtype == np.int64
    # None of the shared files has a non-increasing filtered timestamp (non_monotone() would list them).
    assert seq.non_monotone().tolist() == []
    if seq.unfiltered_timestamps_ns is not None:
        assert np.all(np.diff(seq.unfiltered_timestamps_ns) > 0)


@needs_shared
def test_timestamps_are_exact_decimal_conversions() -> None:
    seq = plus.read(shared("TransformInterpolationTest.igs.mha"))
    assert seq.timestamps_ns[0] == 1_898_165_100_000_000  # "1898165.100000"
    assert seq.timestamps_ns[1] == 1_898_165_121_000_000  # "1898165.121000"
    assert seq.frame_numbers is not None and seq.frame_numbers[:2].tolist() == [3, 5]
    # Digits below 1 ns are rounded: "280.4611428572264" s.
    eight = plus.read(shared("EightLandmarkPointsTrackedForPhantomRegistration.igs.mha"))
    assert eight.timestamps_ns[0] == 280_461_142_857
    span = (eight.timestamps_ns[-1] - eight.timestamps_ns[0]) / 1e9
    assert span == pytest.approx(66.6, abs=0.05)


@needs_shared
def test_timestamp_filtering_file_has_its_jitter() -> None:
    seq = plus.read(shared("TimestampFilteringTest.igs.mha"))
    assert seq.unfiltered_timestamps_ns is not None
    dt_ms = np.diff(seq.unfiltered_timestamps_ns) / 1e6
    assert 55 < dt_ms.std() < 70  # the README: unfiltered dt SD ~63 ms
    np.testing.assert_array_equal(seq.transforms["IdentityToIdentityTransform"], np.broadcast_to(np.eye(4), (500, 4, 4)))


@needs_shared
def test_invalid_frame_and_kept_fields() -> None:
    seq = plus.read(shared("TransformInterpolationTest.igs.mha"))
    st = seq.statuses["ProbeToTrackerTransform"]
    assert np.flatnonzero(st != plus.OK).tolist() == [7] and st[7] == "INVALID"
    assert np.all(np.isnan(seq.transforms["ProbeToTrackerTransform"][7]))
    # ReferenceToTracker has no status field in this file: read as OK, values kept.
    assert np.all(seq.statuses["ReferenceToTrackerTransform"] == plus.OK)
    # "Stylus" (16 numbers without the Transform suffix) and ImageStatus stay custom fields, as text.
    assert seq.frame_fields["Stylus"][0] == "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"
    assert set(seq.frame_fields["ImageStatus"]) == {"OK"}
    assert seq.header["UltrasoundImageOrientation"] == "MFA"
    # The zlib-compressed pixels are kept: 500 frames of 1x1 uint8.
    assert seq.image is not None and seq.image.dtype == np.uint8 and seq.pixel_type == "MET_UCHAR"


@needs_shared
def test_matrix_is_row_major() -> None:
    seq = plus.read(shared("SyntheticTrackerBuffer20.igs.mha"))
    # "1 0 0 10  0 1 0 20  0 0 1 30  0 0 0 1": the translation is the last column.
    np.testing.assert_array_equal(seq.transforms["ToolToTrackerTransform"][0][:3, 3], [10.0, 20.0, 30.0])
    assert seq.transform_names == ["ToolToTracker"]


@needs_shared
@pytest.mark.parametrize("name", FILES)
@pytest.mark.parametrize("suffix", [".igs.mha", ".igs.nrrd", ".mhd"])
@pytest.mark.parametrize("compressed", [False, True], ids=["raw", "compressed"])
def test_round_trip_is_exact(name: str, suffix: str, compressed: bool, tmp_path: Path) -> None:
    seq = plus.read(shared(name))
    out = plus.write(seq, tmp_path / f"copy{suffix}", compressed=compressed)
    back = plus.read(out)
    assert list(seq.differences(back)) == []
    assert back == seq and back.compressed is compressed
    # And a second generation writes the same bytes (deterministic writer).
    (tmp_path / "again").mkdir()
    again = plus.write(back, tmp_path / "again" / f"copy{suffix}", compressed=compressed)
    assert again.read_bytes() == out.read_bytes()


@pytest.mark.parametrize("suffix", [".mha", ".nrrd"])
@pytest.mark.parametrize("compressed", [False, True])
def test_round_trip_with_real_images(suffix: str, compressed: bool, tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    n = 3
    mats = np.tile(np.eye(4), (n, 1, 1))
    mats[:, :3, 3] = rng.normal(0, 100, (n, 3))
    mats[1] = np.nan
    for image, channels, met in (
        (rng.integers(0, 65535, (n, 4, 5), dtype=np.uint16), 1, "MET_USHORT"),
        (rng.integers(0, 255, (n, 2, 4, 5, 3), dtype=np.uint8), 3, "MET_UCHAR"),  # 3-D RGB frames
        (rng.normal(size=(n, 4, 5)).astype(np.float32), 1, "MET_FLOAT"),
    ):
        seq = plus.SequenceFile(
            timestamps_ns=np.array([-5, 1_000_000_001, 2_000_000_000_123], dtype=np.int64),
            transforms={"ProbeToTrackerTransform": mats}, statuses={"ProbeToTrackerTransform": np.array(["OK", "MISSING", "OK"])},
            frame_fields={"ImageStatus": ["OK", None, "OK"]}, image=image, pixel_type=met, channels=channels,
            header={"UltrasoundImageOrientation": "MF", "Kinds": "domain domain list"},
        )
        back = plus.read(plus.write(seq, tmp_path / f"img{suffix}", compressed=compressed))
        assert list(seq.differences(back)) == [], met


def test_negative_zero_and_tiny_numbers_survive(tmp_path: Path) -> None:
    m = np.eye(4)
    m[0, 1], m[0, 2], m[1, 0] = -0.0, -2.410080463769708e-18, 1 / 3
    seq = plus.SequenceFile(timestamps_ns=np.array([0], dtype=np.int64), transforms={"AToBTransform": m[None]},
                            statuses={"AToBTransform": np.array(["OK"])})
    back = plus.read(plus.write(seq, tmp_path / "z.mha"))
    got = back.transforms["AToBTransform"][0]
    assert np.signbit(got[0, 1]) and got[0, 2] == m[0, 2] and got[1, 0] == m[1, 0]


# ---------------------------------------------------------------------------- bad input


def tiny(tmp_path: Path, text: str, data: bytes = b"", name: str = "bad.mha") -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode() + data)
    return p


GOOD = """ObjectType = Image
NDims = 3
BinaryData = True
BinaryDataByteOrderMSB = False
CompressedData = False
DimSize = 1 1 2
ElementType = MET_UCHAR
Seq_Frame0000_ToolToTrackerTransform = 1 0 0 10 0 1 0 20 0 0 1 30 0 0 0 1
Seq_Frame0000_ToolToTrackerTransformStatus = OK
Seq_Frame0000_Timestamp = 1.0
Seq_Frame0001_ToolToTrackerTransform = 1 0 0 11 0 1 0 20 0 0 1 30 0 0 0 1
Seq_Frame0001_ToolToTrackerTransformStatus = OK
Seq_Frame0001_Timestamp = 1.5
ElementDataFile = LOCAL
"""


def line_of(text: str, fragment: str) -> int:
    return next(i for i, ln in enumerate(text.splitlines(), start=1) if fragment in ln)


def test_good_tiny_file_reads(tmp_path: Path) -> None:
    seq = plus.read(tiny(tmp_path, GOOD, b"\x07\x09"))
    assert seq.image is not None and seq.image.ravel().tolist() == [7, 9]


def test_format_error_is_a_tiptrack_error() -> None:
    assert issubclass(FormatError, TiptrackError)


def test_truncated_header(tmp_path: Path) -> None:
    p = tiny(tmp_path, GOOD[: GOOD.index("Seq_Frame0001_ToolToTrackerTransformStatus") + 20])
    with pytest.raises(FormatError, match="ElementDataFile") as e:
        plus.read(p)
    assert e.value.path == str(p) and e.value.field == "ElementDataFile" and str(p) in str(e.value)


def test_truncated_pixels(tmp_path: Path) -> None:
    p = tiny(tmp_path, GOOD, b"\x07")
    with pytest.raises(FormatError, match=r"claims 2 frames = 2 bytes of pixels, 1 present") as e:
        plus.read(p)
    assert e.value.field == "DimSize" and e.value.line == line_of(GOOD, "DimSize")


def test_header_claims_more_frames_than_present(tmp_path: Path) -> None:
    text = GOOD.replace("DimSize = 1 1 2", "DimSize = 1 1 5")
    with pytest.raises(FormatError, match="claims 5 frames but 3 have no fields") as e:
        plus.read(tiny(tmp_path, text, b"\x00" * 5))
    assert e.value.field == "DimSize" and e.value.line == 6


def test_compressed_header_claims_more_data_than_present(tmp_path: Path) -> None:
    import zlib

    z = zlib.compress(b"\x01\x02")
    text = GOOD.replace("CompressedData = False", f"CompressedData = True\nCompressedDataSize = {len(z) + 10}")
    with pytest.raises(FormatError, match="CompressedDataSize") as e:
        plus.read(tiny(tmp_path, text, z))
    assert e.value.field == "CompressedDataSize"
    text = GOOD.replace("CompressedData = False", f"CompressedData = True\nCompressedDataSize = {len(z)}").replace("1 1 2", "2 1 2")
    with pytest.raises(FormatError, match="compressed data holds 2"):
        plus.read(tiny(tmp_path, text, z))


def test_corrupt_compressed_data(tmp_path: Path) -> None:
    text = GOOD.replace("CompressedData = False", "CompressedData = True\nCompressedDataSize = 6")
    with pytest.raises(FormatError, match="corrupt"):
        plus.read(tiny(tmp_path, text, b"garbag"))


def test_unknown_compression(tmp_path: Path) -> None:
    text = GOOD.replace("CompressedData = False", "CompressedData = LZMA")
    with pytest.raises(FormatError, match="unknown compression 'LZMA'") as e:
        plus.read(tiny(tmp_path, text, b"\x00\x00"))
    assert e.value.field == "CompressedData" and e.value.line == 5


def test_unknown_nrrd_encoding(tmp_path: Path) -> None:
    text = "NRRD0005\ntype: uint8\ndimension: 3\nsizes: 1 1 1\nkinds: domain domain list\nencoding: bzip2\n" \
           "Seq_Frame0000_Timestamp:=0.5\n\n"
    with pytest.raises(FormatError, match="encoding 'bzip2'") as e:
        plus.read(tiny(tmp_path, text, b"\x00", name="bad.nrrd"))
    assert e.value.field == "encoding" and e.value.line == 6


@pytest.mark.parametrize(
    ("bad", "message"),
    [("1 0 0 11 0 1 0 20 0 0 1 30 0 0 0", "needs 16 numbers"), ("1 0 0 11 0 1 0 20 0 0 1 abc 0 0 0 1", "not a number: 'abc'"),
     ("1 0 0 nan 0 1 0 20 0 0 1 30 0 0 0 1", "non-finite")],
)
def test_malformed_matrix_names_field_and_line(tmp_path: Path, bad: str, message: str) -> None:
    text = GOOD.replace("1 0 0 11 0 1 0 20 0 0 1 30 0 0 0 1", bad)
    p = tiny(tmp_path, text, b"\x00\x00")
    with pytest.raises(FormatError, match=re.escape(message)) as e:
        plus.read(p)
    assert e.value.field == "Seq_Frame0001_ToolToTrackerTransform"
    assert e.value.line == line_of(text, "Seq_Frame0001_ToolToTrackerTransform =")
    assert f"{p}:{e.value.line}: Seq_Frame0001_ToolToTrackerTransform:" in str(e.value)


def test_malformed_matrix_of_an_invalid_frame_is_not_an_error(tmp_path: Path) -> None:
    # A non-OK frame's matrix is a placeholder: it is not read.
    text = GOOD.replace("1 0 0 11 0 1 0 20 0 0 1 30 0 0 0 1", "garbage").replace(
        "Seq_Frame0001_ToolToTrackerTransformStatus = OK", "Seq_Frame0001_ToolToTrackerTransformStatus = INVALID")
    seq = plus.read(tiny(tmp_path, text, b"\x00\x00"))
    assert np.isnan(seq.transforms["ToolToTrackerTransform"][1]).all()


def test_bad_timestamp_and_frame_beyond_dimsize(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="not a number of seconds") as e:
        plus.read(tiny(tmp_path, GOOD.replace("Timestamp = 1.5", "Timestamp = soon"), b"\x00\x00"))
    assert e.value.field == "Seq_Frame0001_Timestamp" and e.value.line == 13
    with pytest.raises(FormatError, match="frame 2 but the header claims 2 frames"):
        plus.read(tiny(tmp_path, GOOD.replace("Seq_Frame0001_Timestamp", "Seq_Frame0002_Timestamp"), b"\x00\x00"))


@contextlib.contextmanager
def _memory_cap(extra: int) -> Iterator[None]:
    """This process may allocate at most `extra` more bytes meanwhile (a MemoryError, not the
    machine's OOM killer, if a reader allocates what a header claims)."""
    vm = next(int(ln.split()[1]) * 1024 for ln in Path("/proc/self/status").read_text().splitlines() if ln.startswith("VmSize:"))
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (vm + extra, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def test_corrupted_sizes_are_refused_without_allocating_them(tmp_path: Path) -> None:
    # Found by tests/fuzz_readers.py: a frame count or timestamp no file could back (the reader
    # used to build a set of 10¹⁵ frame numbers, or raise a bare decimal / overflow error).
    tracking = GOOD.replace("DimSize = 1 1 2", "DimSize = 0 0 1000000000000000").replace("ElementType = MET_UCHAR\n", "")
    with _memory_cap(512 << 20), pytest.raises(FormatError, match="claims 1000000000000000 frames but 999999999999998 have no fields"):
        plus.read(tiny(tmp_path, tracking))
    with pytest.raises(FormatError, match="timestamp out of range"):
        plus.read(tiny(tmp_path, GOOD.replace("Timestamp = 1.5", "Timestamp = 1e309"), b"\x00\x00"))
    numbered = GOOD.replace("Seq_Frame0000_Timestamp = 1.0", "Seq_Frame0000_Timestamp = 1.0\nSeq_Frame0000_FrameNumber = 99999999999999999999")
    numbered = numbered.replace("Seq_Frame0001_Timestamp = 1.5", "Seq_Frame0001_Timestamp = 1.5\nSeq_Frame0001_FrameNumber = 2")
    with pytest.raises(FormatError, match="out of the 64-bit range"):
        plus.read(tiny(tmp_path, numbered, b"\x00\x00"))
    huge = GOOD.replace("CompressedData = False", "CompressedData = True").replace("DimSize = 1 1 2", "DimSize = 100000 100000 2")
    with pytest.raises(FormatError, match="more than 2 compressed bytes can hold"):
        plus.read(tiny(tmp_path, huge, b"\x78\x9c"))


def test_not_a_header_line(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="not a 'Name = value' line") as e:
        plus.read(tiny(tmp_path, GOOD.replace("NDims = 3", "NDims 3")))
    assert e.value.line == 2
