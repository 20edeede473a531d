"""NDI Track exports: the synthetic fixture tests/data/ndi_track_polaris.tsv, CSV, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tiptrack.formats import FormatError, ndi

FIXTURE = Path(__file__).resolve().parent / "data" / "ndi_track_polaris.tsv"


def test_fixture_tools_rows_and_states() -> None:
    exp = ndi.read(FIXTURE)
    assert list(exp.tools) == ["Stylus", "Reference"] and exp.n_rows == 12
    sty, ref = exp.tools["Stylus"], exp.tools["Reference"]
    assert (sty.port, ref.port) == ("1", "2")
    assert (sty.device, ref.device) == ("StylusToTracker", "ReferenceToTracker")
    # Nothing dropped: every row is there for every tool, with its state.
    for tool in (sty, ref):
        assert tool.frames.tolist() == list(range(1200, 1236, 3))
        assert tool.matrices.shape == (12, 4, 4) and tool.lines.tolist() == list(range(2, 14))
    assert np.flatnonzero(sty.states != ndi.OK).tolist() == [3, 4] and set(sty.states[[3, 4]]) == {"MISSING"}
    assert np.flatnonzero(ref.states != ndi.OK).tolist() == [8] and ref.states[8] == "DISABLED"
    assert sty.invalid_count() == 2 and ref.invalid_count() == 1
    assert np.isnan(sty.matrices[[3, 4]]).all() and np.isnan(ref.matrices[8]).all()
    ok = sty.states == ndi.OK
    assert np.isfinite(sty.matrices[ok]).all()
    assert sty.markers[3] == 0 and sty.markers[0] == 4 and sty.errors[0] == pytest.approx(0.18)


def test_fixture_poses() -> None:
    exp = ndi.read(FIXTURE)
    sty = exp.tools["Stylus"]
    # Row k: rotation 2k degrees about z, x = -50 + 1.5 k mm (4 printed decimals in the quaternion).
    for k in (0, 1, 11):
        m = sty.matrices[k]
        a = np.radians(2.0 * k)
        np.testing.assert_allclose(m[:3, :3], [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], atol=2e-4)
        np.testing.assert_allclose(m[:3, 3], [-50 + 1.5 * k, 12.3, -1450.0])
        np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)  # normalised
    ref = exp.tools["Reference"].matrices[0]
    np.testing.assert_allclose(ref[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-4)  # 90 deg about x


def test_quaternion_to_matrix_maps_tool_points_into_the_tracker() -> None:
    q = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])  # 90 deg about z
    m = ndi.quaternion_to_matrix(q, np.array([10.0, 0.0, 0.0]))
    np.testing.assert_allclose(m @ [1.0, 0.0, 0.0, 1.0], [10.0, 1.0, 0.0, 1.0], atol=1e-15)


def test_csv_reads_the_same(tmp_path: Path) -> None:
    csv = tmp_path / "export.csv"
    csv.write_text(FIXTURE.read_text().replace("\t", ","))
    a, b = ndi.read(FIXTURE), ndi.read(csv)
    for name in a.tools:
        np.testing.assert_array_equal(a.tools[name].matrices, b.tools[name].matrices)
        np.testing.assert_array_equal(a.tools[name].states, b.tools[name].states)


def test_trailing_empty_cells_may_be_trimmed(tmp_path: Path) -> None:
    p = tmp_path / "trim.tsv"
    lines = FIXTURE.read_text().splitlines()
    lines[4] = "\t".join(lines[4].split("\t")[:-1])  # the last cell (Reference Markers) left out, as some tools do
    p.write_text("\n".join(lines) + "\n")
    assert ndi.read(p).tools["Reference"].markers[3] == -1


def edited(tmp_path: Path, row: int, col: int, value: str) -> Path:
    """The fixture with one cell changed (row 0 = header); returns the new file."""
    lines = [ln.split("\t") for ln in FIXTURE.read_text().splitlines()]
    lines[row][col] = value
    p = tmp_path / "edited.tsv"
    p.write_text("\n".join("\t".join(c) for c in lines) + "\n")
    return p


def col(name: str, block: int = 0) -> int:
    header = FIXTURE.read_text().splitlines()[0].split("\t")
    return [i for i, c in enumerate(header) if c == name][block]


def test_ok_row_with_missing_pose_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="State OK but the pose is incomplete") as e:
        ndi.read(edited(tmp_path, 4, col("State"), "OK"))  # the Missing row 3 said OK
    assert e.value.line == 5


def test_non_numeric_cell_names_column_and_line(tmp_path: Path) -> None:
    p = edited(tmp_path, 2, col("Ty", 1), "12,5x")
    with pytest.raises(FormatError, match="not a number: '12,5x'") as e:
        ndi.read(p)
    assert (e.value.field, e.value.line, e.value.path) == ("Ty", 3, str(p))


def test_bad_frame_number_and_bad_quaternion(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="frame number '' is not an integer") as e:
        ndi.read(edited(tmp_path, 6, col("Frame"), ""))
    assert e.value.line == 7
    with pytest.raises(FormatError, match="quaternion norm") as e:
        ndi.read(edited(tmp_path, 2, col("Q0"), "0.5"))
    assert e.value.field == "Q0" and e.value.line == 3


def test_missing_column_and_not_an_export(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="has no Tz column") as e:
        ndi.read(edited(tmp_path, 0, col("Tz", 1), "Tq"))
    assert e.value.line == 1
    p = tmp_path / "other.tsv"
    p.write_text("a\tb\n1\t2\n")
    with pytest.raises(FormatError, match="not an NDI Track export"):
        ndi.read(p)
    p.write_text("")
    with pytest.raises(FormatError, match="empty file"):
        ndi.read(p)


def test_too_many_cells(tmp_path: Path) -> None:
    p = tmp_path / "wide.tsv"
    lines = FIXTURE.read_text().splitlines()
    lines[5] += "\textra"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match="28 cells but the header has 27 columns") as e:
        ndi.read(p)
    assert e.value.line == 6
