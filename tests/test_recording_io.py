"""Recording JSONL: exact round trips, the simulator's layout, conversions from PLUS and NDI files, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tiptrack import cli
from tiptrack.formats import FormatError, ndi, plus
from tiptrack.formats import recording as rio

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "plus"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason=f"shared PLUS recordings not found at {SHARED}")
FIXTURE = Path(__file__).resolve().parent / "data" / "ndi_track_polaris.tsv"
PLUS_FILES = sorted(p.name for p in SHARED.glob("*.igs.mha")) if SHARED.is_dir() else []


def small_recording() -> rio.Recording:
    m = np.eye(4)
    m[:3, 3] = [1 / 3, -0.0, 1e-300]
    header = rio.Header(
        scenario={"name": "t", "duration_s": 1.0}, seed=7, frames={"EmTrackerToReference": np.eye(4).tolist()},
        devices=[rio.Device("StylusToOpticalTracker", "optical", "pose", 60.0), rio.Device("TipForce", "force", "force", 500.0)],
        events={"occlusions_ns": [[5, 9]], "deflections": [], "contacts": [], "metal_ns": []}, extra={"note": "x"},
    )
    samples = [
        rio.Sample("StylusToOpticalTracker", "optical", 0, 10, 0, "pose", {"matrix": m.tolist(), "dof": 6}),
        rio.Sample("TipForce", "force", 3, 10, 2, "force", {"force_n": [0.1, 0.2, 0.30000000000000004]}),
        rio.Sample("StylusToOpticalTracker", "optical", 16, 26, 16, "pose", status="MISSING"),
        rio.Sample("StylusToOpticalTracker", "optical", 33, 43, 33, "pose", {"matrix": m.tolist(), "dof": 6}),
    ]
    truth = [{"t_ns": 0, "tip_mm": [0.0, 0.0, 0.0], "tip_velocity_mm_s": [1.0, 2.0, 3.0]},
             {"t_ns": 10, "tip_mm": [0.1, 0.0, 0.0], "tip_velocity_mm_s": [1.0, 2.0, 3.0], "in_contact": True}]
    return rio.Recording(header, samples, truth)


def test_round_trip_is_exact(tmp_path: Path) -> None:
    rec = small_recording()
    p = rio.write(rec, tmp_path / "r.jsonl")
    back = rio.read(p)
    assert back == rec
    assert back.samples[0].matrix[0, 3] == 1 / 3 and np.signbit(back.samples[0].matrix[1, 3])
    assert np.isnan(back.samples[2].matrix).all() and back.samples[2].status == "MISSING"
    assert rio.write(back, tmp_path / "again.jsonl").read_bytes() == p.read_bytes()


def test_layout_follows_the_simulator(tmp_path: Path) -> None:
    lines = rio.write(small_recording(), tmp_path / "r.jsonl").read_text().splitlines()
    head = json.loads(lines[0])
    assert list(head)[:7] == ["format", "version", "scenario", "seed", "frames", "devices", "events"]
    assert head["format"] == "tiptrack-recording" and head["version"] == 1
    body = [json.loads(ln) for ln in lines[1:]]
    # Truth at t_ns before samples arriving at the same instant; merged in time order.
    assert [(b["kind"], b.get("t_ns", b.get("t_arrival_ns"))) for b in body] == [
        ("truth", 0), ("truth", 10), ("sample", 10), ("sample", 10), ("sample", 43)]
    assert list(body[2]) == ["kind", "device", "sensor", "t_sensor_ns", "t_arrival_ns", "t_true_ns", "type", "matrix", "dof"]
    # A sample line is always a valid measurement: the MISSING one lives in the header only.
    assert all("status" not in b for b in body)
    assert head["not_ok_samples"] == [{"device": "StylusToOpticalTracker", "sensor": "optical", "t_sensor_ns": 16,
                                       "t_arrival_ns": 26, "t_true_ns": 16, "type": "pose", "status": "MISSING"}]


def test_non_finite_numbers_are_refused(tmp_path: Path) -> None:
    rec = small_recording()
    rec.samples[0].payload["matrix"][0][0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        rio.write(rec, tmp_path / "nan.jsonl")


@pytest.mark.parametrize(
    ("line", "field", "message"),
    [
        ('{"kind":"sample","device":"A","sensor":"s","t_sensor_ns":1,"t_arrival_ns":1,"type":"pose"}', "t_true_ns", "no such field"),
        ('{"kind":"sample","device":"A","sensor":"s","t_sensor_ns":1.5,"t_arrival_ns":1,"t_true_ns":1,"type":"pose"}',
         "t_sensor_ns", "expected an integer"),
        ('{"kind":"event"}', "kind", "kind 'event'"),
        ('{"kind":"truth","tip_mm":[0,0,0]}', "t_ns", "no t_ns"),
        ('{"kind":"sample",', None, "not JSON"),
    ],
)
def test_bad_lines_name_field_and_line(tmp_path: Path, line: str, field: str | None, message: str) -> None:
    good = rio.write(small_recording(), tmp_path / "r.jsonl").read_text().splitlines()
    p = tmp_path / "bad.jsonl"
    p.write_text("\n".join([*good[:3], line, *good[3:]]) + "\n")
    with pytest.raises(FormatError, match=message) as e:
        rio.read(p)
    assert e.value.line == 4 and e.value.field == field and e.value.path == str(p)


def test_bad_header(tmp_path: Path) -> None:
    p = tmp_path / "h.jsonl"
    p.write_text('{"format":"tiptrack-recording","version":2}\n')
    with pytest.raises(FormatError, match="version 2"):
        rio.read(p)
    p.write_text('{"format":"tiptrack-recording","version":1,"scenario":{},"seed":0,"frames":{},"devices":[]}\n')
    with pytest.raises(FormatError, match="header key is absent") as e:
        rio.read(p)
    assert e.value.field == "events" and e.value.line == 1
    p.write_text("")
    with pytest.raises(FormatError, match="empty file"):
        rio.read(p)


@needs_shared
@pytest.mark.parametrize("name", PLUS_FILES)
def test_from_sequence(name: str, tmp_path: Path) -> None:
    seq = plus.read(SHARED / name)
    rec = rio.from_sequence(seq)
    assert [d.device for d in rec.header.devices] == seq.transform_names
    assert {d.sensor for d in rec.header.devices} == {n.rpartition("To")[2] for n in seq.transform_names}
    summary = rec.summary()
    for field_name, mats in seq.transforms.items():
        device = field_name[: -len("Transform")]
        ss = rec.samples_of(device)
        assert summary[device].samples == seq.n_frames and summary[device].not_ok == seq.invalid_counts()[field_name]
        t = np.array([s.t_sensor_ns for s in ss])
        assert sorted(t.tolist()) == sorted(seq.timestamps_ns.tolist())
        assert all(s.t_arrival_ns == s.t_sensor_ns == s.t_true_ns for s in ss)
        # Bit-exact matrices and kept statuses, frame by frame.
        by_t = {s.t_sensor_ns: s for s in ss}
        for k in range(seq.n_frames):
            s = by_t[int(seq.timestamps_ns[k])]
            assert s.status == seq.statuses[field_name][k]
            got = s.matrix
            assert np.array_equal(got.view(np.uint64), mats[k].view(np.uint64)) or (np.isnan(got).all() and np.isnan(mats[k]).all())
    assert rec.truth == [] and rec.header.extra["source"]["format"] == "plus"
    assert rio.read(rio.write(rec, tmp_path / "r.jsonl")) == rec


@needs_shared
def test_invalid_plus_frame_is_kept_with_its_status(tmp_path: Path) -> None:
    rec = rio.from_sequence(plus.read(SHARED / "TransformInterpolationTest.igs.mha"))
    bad = [s for s in rec.samples if s.status != rio.OK]
    assert [(s.device, s.t_sensor_ns, s.status) for s in bad] == [("ProbeToTracker", 1_898_165_241_000_000, "INVALID")]
    back = rio.read(rio.write(rec, tmp_path / "r.jsonl"))
    assert [s.status for s in back.samples_of("ProbeToTracker")].count("INVALID") == 1


def test_from_ndi(tmp_path: Path) -> None:
    rec = rio.from_ndi(ndi.read(FIXTURE), frame_hz=60.0)
    assert [d.device for d in rec.header.devices] == ["StylusToTracker", "ReferenceToTracker"]
    assert [d.rate_hz for d in rec.header.devices] == [20.0, 20.0]  # 3 counts per sample at 60 Hz
    sty = rec.samples_of("StylusToTracker")
    assert [s.t_sensor_ns for s in sty] == [k * 50_000_000 for k in range(12)]
    assert [s.status for s in sty][2:6] == ["OK", "MISSING", "MISSING", "OK"]
    assert rec.summary()["ReferenceToTracker"].not_ok == 1
    assert rio.read(rio.write(rec, tmp_path / "n.jsonl")) == rec
    with pytest.raises(ValueError, match="frame_hz"):
        rio.from_ndi(ndi.read(FIXTURE), frame_hz=0.0)


@needs_shared
def test_cli_convert_plus(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t.jsonl"
    assert cli.main(["convert", str(SHARED / "TransformInterpolationTest.igs.mha"), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "500 frames" in text and "ProbeToTracker" in text and "1000 samples (1 not OK" in text
    assert len(rio.read(out).samples) == 1000


def test_cli_convert_ndi(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "n.jsonl"
    assert cli.main(["convert", str(FIXTURE), "--out", str(out)]) == 2  # no --frame-hz: the export has no clock
    assert "--frame-hz" in capsys.readouterr().err
    assert cli.main(["convert", str(FIXTURE), "--out", str(out), "--format", "ndi", "--frame-hz", "60"]) == 0
    text = capsys.readouterr().out
    assert "24 samples (3 not OK" in text and "StylusToTracker" in text


def test_cli_convert_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "bad.igs.mha"
    p.write_text("ObjectType = Image\nDimSize = 0 0 1\n")
    assert cli.main(["convert", str(p), "--out", str(tmp_path / "x.jsonl")]) == 2
    err = capsys.readouterr().err
    assert "FormatError" in err and "ElementDataFile" in err and str(p) in err
