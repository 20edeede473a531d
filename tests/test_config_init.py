"""`tiptrack config init --plus-device-set FILE.xml`: a tiptrack.toml naming exactly what PlusServer
sends, with the sensor kinds of its trackers, that the engine accepts; refusals name the file or
the device. Seconds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tiptrack import _tiptrack
from tiptrack.cli import main
from tiptrack.commands.serve import estimator_part, load_config, serve
from tiptrack.formats import plus_device_set

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

DEVICE_SET = Path(__file__).resolve().parents[2] / "shared" / "data" / "plus" / "PlusDeviceSet_Server_NDIAurora_NDIPolaris.xml"
needs_device_set = pytest.mark.skipif(not DEVICE_SET.exists(), reason=f"{DEVICE_SET} not present")

# The shared device set's transforms, as PlusServer sends them, and what each one is.
EXPECTED = [("reference", "ReferenceToOpticalTracker", "reference"),
            ("stylus", "StylusToOpticalTracker", "optical"),
            ("pointer", "PointerToEmTracker", "em")]


def init(tmp_path: Path, xml: Path, *extra: str) -> tuple[int, Path]:
    out = tmp_path / "tiptrack.toml"
    return main(["config", "init", "--plus-device-set", str(xml), "--out", str(out), *extra]), out


def read_toml(path: Path) -> dict:
    """The file as TOML, without the engine's check (the tests of the engine use load_config)."""
    return tomllib.loads(path.read_text())


def write_xml(tmp_path: Path, body: str, name: str = "set.xml") -> Path:
    p = tmp_path / name
    p.write_text(body)
    return p


@needs_device_set
def test_the_shared_device_set_gives_plus_names_kinds_and_port(tmp_path: Path) -> None:
    rc, out = init(tmp_path, DEVICE_SET)
    assert rc == 0
    cfg = read_toml(out)
    assert [(s["name"], s["device"], s["kind"]) for s in cfg["sensors"]] == EXPECTED
    assert cfg["connect"] == ["127.0.0.1:18944"]
    # Calibrations the device set does not hold: zeros / identity, each with the command that measures it.
    for s in cfg["sensors"][1:]:
        assert s["tip_offset_mm"] == [0.0, 0.0, 0.0]
        np.testing.assert_array_equal(s["to_reference"], np.eye(4))
    text = out.read_text()
    assert "tiptrack calibrate pivot --input pivot.igs.mha --tool StylusToOpticalTracker" in text
    assert "tiptrack calibrate handeye --input session.jsonl --tool StylusToOpticalTracker --reference PointerToEmTracker" in text
    # AcquisitionRate 20 Hz: four periods are the 200 ms default.
    assert [s["stale_timeout_ms"] for s in cfg["sensors"]] == [200.0, 200.0, 200.0]
    # The reference carries no tool calibration (the engine refuses one on it).
    assert set(cfg["sensors"][0]) == {"name", "device", "kind", "stale_timeout_ms"}


@needs_device_set
def test_the_parser_reads_trackers_servers_and_sent_names() -> None:
    ds = plus_device_set.read(DEVICE_SET)
    assert [(d.id, d.type, d.acquisition_rate_hz, d.tool_reference_frame, d.tools) for d in ds.trackers] == [
        ("EmTracker", "AuroraTracker", 20.0, "EmTracker", ("Pointer",)),
        ("OpticalTracker", "PolarisTracker", 20.0, "OpticalTracker", ("Stylus", "Reference"))]
    assert [s.port for s in ds.servers] == [18944]
    assert ds.sent_transforms() == [d for _, d, _ in EXPECTED]


@needs_device_set
def test_the_engine_accepts_the_written_config_but_its_reference(tmp_path: Path) -> None:
    """Every sensor but the reference (which waits for the engine's `reference` kind), through the
    checks of `tiptrack replay --config` (EstimatorConfig) and `tiptrack serve --config` (ServiceConfig)."""
    rc, out = init(tmp_path, DEVICE_SET)
    assert rc == 0
    cfg = read_toml(out)
    cfg["sensors"] = [s for s in cfg["sensors"] if s["kind"] != "reference"]
    _engine_accepts(cfg, tmp_path)


@needs_device_set
def test_the_engine_accepts_the_written_config_with_its_reference(tmp_path: Path) -> None:
    """The whole file, `kind = "reference"` included (issue 19, item 2), read as `serve --config`
    reads it. The simulator sends no ReferenceToOpticalTracker: the stylus, which follows it, then
    gives nothing (its poses are refused for want of the reference), yet the file is accepted."""
    rc, out = init(tmp_path, DEVICE_SET)
    assert rc == 0
    _engine_accepts(load_config(out), tmp_path, outputs=False)


def _engine_accepts(cfg: dict, tmp_path: Path, outputs: bool = True) -> None:
    rec = tmp_path / "rec.jsonl"
    assert main(["simulate", "nominal", "--seed", "1", "--out", str(rec)]) == 0
    # `tiptrack replay --config`: the estimator's part, on a recording that has StylusToOpticalTracker.
    r = _tiptrack.replay(str(rec), "fused", config_json=json.dumps(estimator_part(cfg)))
    assert (len(r["t_ns"]) > 100) == outputs
    # `tiptrack serve --config`: the whole file (nothing listens on port 9; 0.2 s).
    s = serve({**cfg, "connect": ["127.0.0.1:9"], "listen": "127.0.0.1:0", "log": False}, duration_s=0.2)
    assert [x["sensor"] for x in s["sensors"]] == [x["name"] for x in cfg["sensors"]]


@needs_device_set
def test_an_existing_file_is_kept_without_force(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "tiptrack.toml"
    out.write_text("# mine\n")
    rc, _ = init(tmp_path, DEVICE_SET)
    assert rc == 2
    assert out.read_text() == "# mine\n"
    assert f"{out} exists; pass --force" in capsys.readouterr().err
    rc, _ = init(tmp_path, DEVICE_SET, "--force")
    assert rc == 0 and "PointerToEmTracker" in out.read_text()


def test_malformed_xml_is_one_line_naming_the_file_and_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    xml = write_xml(tmp_path, '<PlusConfiguration>\n  <DataCollection>\n    <Device Id="T"\n  </DataCollection>\n')
    rc, out = init(tmp_path, xml)
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists()
    assert err.count("\n") == 1 and f"{xml}:4: XML does not parse" in err, err


def test_a_file_that_is_not_a_device_set_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _ = init(tmp_path, write_xml(tmp_path, "<html/>"))
    assert rc == 2 and "not a PLUS device-set file" in capsys.readouterr().err


TWO_TRACKERS = """<PlusConfiguration version="2.1">
  <DataCollection>
    <Device Id="Cam" Type="{cam_type}" AcquisitionRate="10">
      <DataSources>
        <DataSource Type="Tool" Id="Tool" />
        <DataSource Type="Tool" Id="Patient" />
      </DataSources>
    </Device>
    <Device Id="Mixer" Type="VirtualMixer" />
  </DataCollection>
  <CoordinateDefinitions>
    <Transform From="ToolTip" To="Tool" Matrix="1 0 0 1.5  0 1 0 -2  0 0 1 150.25  0 0 0 1" />
  </CoordinateDefinitions>
  <PlusOpenIGTLinkServer ListeningPort="18950">
    <DefaultClientInfo>
      <TransformNames>{names}</TransformNames>
    </DefaultClientInfo>
  </PlusOpenIGTLinkServer>
</PlusConfiguration>
"""


def test_an_unknown_device_type_names_the_device_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    xml = write_xml(tmp_path, TWO_TRACKERS.format(cam_type="HomeMadeCam", names='<Transform Name="ToolToTracker" />'))
    rc, out = init(tmp_path, xml)
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists()
    assert str(xml) in err and 'Device Id="Cam" Type="HomeMadeCam"' in err and "--device-kind Cam=optical" in err, err
    # Said on the command line, it is configured.
    rc, out = init(tmp_path, xml, "--device-kind", "Cam=optical")
    assert rc == 0 and [s["kind"] for s in read_toml(out)["sensors"]] == ["optical"]


def test_one_sensor_per_tool_a_tip_calibration_and_a_reference_frame_tool(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Tool is sent three times: its own pose is the sensor, the others are the same measurement.
    names = "".join(f'<Transform Name="{n}" />' for n in
                    ["ToolTipToPatient", "ToolToPatient", "ToolToTracker", "PatientToTracker", "ImageToPatient"])
    xml = write_xml(tmp_path, TWO_TRACKERS.format(cam_type="MicronTracker", names=names))
    rc, out = init(tmp_path, xml)
    err = capsys.readouterr().err
    assert rc == 0
    cfg = read_toml(out)
    # Patient is what another sent transform is expressed in: the tracked reference.
    assert [(s["name"], s["device"], s["kind"]) for s in cfg["sensors"]] == [
        ("tool", "ToolToTracker", "optical"), ("patient", "PatientToTracker", "reference")]
    assert cfg["sensors"][0]["tip_offset_mm"] == [1.5, -2.0, 150.25]  # ToolTipToTool
    assert cfg["sensors"][0]["stale_timeout_ms"] == 400.0  # four periods at 10 Hz
    assert cfg["connect"] == ["127.0.0.1:18950"]
    for n in ("ToolTipToPatient", "ToolToPatient", "ImageToPatient"):
        assert f"{n} is sent but not configured" in err and f"# not configured: {n}" in out.read_text()


def test_two_tracked_references_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    names = '<Transform Name="ToolToPatient" /><Transform Name="PatientToTracker" /><Transform Name="ReferenceToTracker" />'
    xml = write_xml(tmp_path, TWO_TRACKERS.format(cam_type="OptiTrack", names=names).replace(
        '<DataSource Type="Tool" Id="Patient" />', '<DataSource Type="Tool" Id="Patient" /><DataSource Type="Tool" Id="Reference" />'))
    rc, out = init(tmp_path, xml)
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists() and "PatientToTracker and ReferenceToTracker are both" in err, err


def test_without_transform_names_every_tool_is_sent_to_its_reference_frame(tmp_path: Path) -> None:
    xml = write_xml(tmp_path, TWO_TRACKERS.format(cam_type="AuroraTracker", names="").replace(
        "<TransformNames></TransformNames>", ""))
    ds = plus_device_set.read(xml)
    # No ToolReferenceFrame: PLUS's default, Tracker.
    assert ds.sent_transforms() == ["ToolToTracker", "PatientToTracker"]
    rc, out = init(tmp_path, xml)
    assert rc == 0
    assert [(s["device"], s["kind"]) for s in read_toml(out)["sensors"]] == [("ToolToTracker", "em"),
                                                                               ("PatientToTracker", "em")]
