"""The display's server side without a browser (issue 15): the codec binding the page server reads
the service through, the 95 % ellipsoid, the page queues, the checks of what is shown, the
phantom's geometry, and the page server's endpoints."""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from tiptrack import InvalidInputError, _tiptrack
from tiptrack.display.feed import CHI2_3_95, Hub, Subscriber, ellipsoid_axes, sensor_row, sensor_state
from tiptrack.display.phantom import HU, SPACING_MM, make_phantom, scenario_geometry
from tiptrack.display.scene import make_scene, read_transform, rigid_problem

pyigtl = pytest.importorskip("pyigtl")


def test_igtl_stream_decodes_what_pyigtl_encodes_in_any_chunking() -> None:
    m = np.eye(4)
    m[:3, 3] = [1.5, -2.0, 30.25]
    t = pyigtl.TransformMessage(m, device_name="TipToReference", timestamp=1_700_000_000.5)
    s = pyigtl.StringMessage('{"sensor": "em"}', device_name="emStatus")
    wire = t.pack() + s.pack()
    stream = _tiptrack.IgtlStream()
    got = []
    for i in range(0, len(wire), 7):  # split inside headers and bodies
        got += stream.push(wire[i:i + 7])
    assert [(g[0], g[1]) for g in got] == [("TRANSFORM", "TipToReference"), ("STRING", "emStatus")]
    np.testing.assert_allclose(got[0][3], m, atol=1e-6)  # float32 on the wire
    assert abs(got[0][2] - 1_700_000_000_500_000_000) < 1000
    assert json.loads(got[1][3]) == {"sensor": "em"}
    assert stream.errors == 0


def test_igtl_stream_counts_a_bad_frame_and_refuses_a_broken_stream() -> None:
    good = pyigtl.StringMessage("ok", device_name="A").pack()
    bad = bytearray(good)
    bad[-1] ^= 0xFF  # the body no longer matches its CRC
    stream = _tiptrack.IgtlStream()
    assert [g[1] for g in stream.push(bytes(bad) + good)] == ["A"]
    assert stream.errors == 1
    header = bytearray(good[:58])
    header[42:50] = (2**40).to_bytes(8, "big")  # BODY_SIZE beyond any limit
    with pytest.raises(InvalidInputError, match="stream broken"):
        _tiptrack.IgtlStream().push(bytes(header))


def test_ellipsoid_axes_are_the_95_percent_contour() -> None:
    from scipy.stats import chi2

    assert CHI2_3_95 == pytest.approx(chi2.ppf(0.95, 3))
    rng = np.random.default_rng(3)
    a = rng.normal(size=(3, 3))
    cov = a @ a.T + 0.1 * np.eye(3)
    axes = ellipsoid_axes(cov)
    # Each semi-axis end lies on x^T Σ^-1 x = χ²₃(0.95), and the axes are orthogonal.
    for k in range(3):
        x = axes[:, k]
        assert x @ np.linalg.solve(cov, x) == pytest.approx(CHI2_3_95)
    g = axes.T @ axes
    np.testing.assert_allclose(g - np.diag(np.diag(g)), 0, atol=1e-9)


def test_a_page_queue_is_bounded_and_tips_go_on_credit() -> None:
    s = Subscriber(maxlen=3)
    for i in range(5):
        s.put(str(i), "sensors")
    assert s.take(timeout=0) == ["2", "3", "4"] and s.dropped == 2
    for i in range(4):
        s.put(f"tip{i}", "tip")  # newest only: three replaced before a page took them
    assert s.take(timeout=0) == ["tip3"] and s.dropped == 5
    s.put("tip4", "tip")
    assert s.take(timeout=0) == ["tip4"]
    s.put("tip5", "tip")
    assert s.take(timeout=0) == []  # both credits spent: nothing until the page has drawn
    s.ack()
    assert s.take(timeout=0) == ["tip5"]
    hub = Hub()
    hub.publish("tip", {"seq": 1})
    late = hub.subscribe("page-a")  # a page opening late gets the newest of each kind at once
    assert [json.loads(e)["seq"] for e in late.take(timeout=0)] == [1]
    assert hub.ack("page-a") and not hub.ack("page-b")


def test_sensor_state_and_row() -> None:
    assert sensor_state({"stale": True, "line_of_sight": False}) == "stale"
    assert sensor_state({"stale": False, "line_of_sight": False}) == "out of view"
    assert sensor_state({"stale": False, "line_of_sight": True}) == "live"
    r = sensor_row({"sensor": "em2", "device": "EM2ToEmTracker", "stale": False, "line_of_sight": True, "received": 10,
                    "valid": 9, "invalid_status": 1, "bad_crc": 0, "malformed": 0,
                    "estimator": {"updates": 8, "rejected": 1},
                    "clock": {"source": "online", "reference": "optical", "offset_ms": 80.1, "offset_sd_ms": 0.5,
                              "drift_ppm": 20.0, "converged": True},
                    "em_correction": {"method": "tiptrack", "tip_bias_mm": [3.0, 4.0, 0.0],
                                      "tip_bias_cov": np.diag([0.04, 0.04, 0.04]).tolist()}})
    assert r["state"] == "live" and r["used"] == 8
    assert r["rejected"] == {"invalid_status": 1, "bad_crc": 0, "malformed": 0, "by_estimator": 1}
    assert r["em_distortion_mm"] == pytest.approx(5.0) and r["em_distortion_sd_mm"] == pytest.approx(0.2)
    assert r["clock"]["converged"] is True


def test_rigid_check_and_transform_files(tmp_path: Path) -> None:
    rot = np.eye(4)
    rot[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    rot[:3, 3] = [1, 2, 3]
    assert rigid_problem(rot) is None
    scaled = rot.copy()
    scaled[:3, :3] *= 1.05
    assert "is not rigid: rotation is not orthonormal" in (rigid_problem(scaled) or "")
    mirrored = np.diag([-1.0, 1, 1, 1])
    assert "reflection" in (rigid_problem(mirrored) or "")
    assert "bottom row" in (rigid_problem(np.vstack([rot[:3], [0, 0, 1, 1]])) or "")
    (tmp_path / "reg.json").write_text(json.dumps({"matrix": rot.tolist(), "fre_mm": 0.3}))
    (tmp_path / "reg.txt").write_text("\n".join(" ".join(map(str, row)) for row in rot))
    (tmp_path / "short.txt").write_text("1 0 0")
    for name in ("reg.json", "reg.txt"):
        np.testing.assert_array_equal(read_transform(tmp_path / name), rot)
    with pytest.raises(ValueError, match="16 numbers, found 3"):
        read_transform(tmp_path / "short.txt")


def test_scene_says_each_problem_and_goes_on(tmp_path: Path) -> None:
    said: list[str] = []
    scaled = np.diag([1.1, 1.0, 1.0, 1.0])
    s = make_scene(tmp_path / "missing.nrrd", scaled, None, 3.0, "t", log=said.append)
    assert s.volume is None and np.array_equal(s.image_to_reference, np.eye(4))
    assert len(said) == 2 and "no such file" in said[0] and "not rigid" in said[1]
    assert s.as_json()["messages"] == said
    (tmp_path / "ct.png").write_bytes(b"x")
    assert "not a format" in make_scene(tmp_path / "ct.png", None, None, 3.0, "t", log=said.append).messages[0]


def test_lps_registration_is_turned_into_the_viewers_ras() -> None:
    lps_to_ref = np.eye(4)
    lps_to_ref[:3, 3] = [10, 20, 30]
    s = make_scene(None, lps_to_ref, np.array([1.0, 2.0, 3.0]), 3.0, "t", lps=True, log=lambda m: None)
    # The point (1, 2, 3) in LPS is (-1, -2, 3) in RAS; both land on the same Reference point.
    assert s.target_mm.tolist() == [-1.0, -2.0, 3.0]
    np.testing.assert_allclose(s.image_to_reference @ [-1, -2, 3, 1], lps_to_ref @ [1, 2, 3, 1])


def test_phantom_is_placed_with_the_scenarios_geometry(tmp_path: Path) -> None:
    import nibabel as nib

    ph = make_phantom("nominal", tmp_path)
    fulcrum, axis, reach = scenario_geometry("nominal")
    # The trocar site (image origin) is the scenario's fulcrum; image -y runs along the trocar axis.
    np.testing.assert_allclose(ph.image_to_reference @ [0, 0, 0, 1], [*fulcrum, 1])
    np.testing.assert_allclose(ph.image_to_reference[:3, :3] @ [0, -1, 0], axis)
    assert rigid_problem(ph.image_to_reference) is None
    img = nib.load(ph.path)
    vox = np.linalg.inv(img.affine) @ [*ph.target_mm, 1]
    data = np.asarray(img.dataobj)
    i, j, k = np.round(vox[:3]).astype(int)
    assert abs(float(data[i, j, k]) - HU["lesion"]) < 60  # the target is the lesion, inside the volume
    assert ph.target_mm[1] == pytest.approx(-reach)
    # Air above the skin, the port's metal at the trocar site.
    o = np.round(np.linalg.inv(img.affine) @ [0, 0, 0, 1]).astype(int)[:3]
    assert data[o[0], o[1] + int(40 / SPACING_MM), o[2]] < -800
    assert data[o[0] + 2, o[1], o[2]] > 1500


@pytest.fixture
def server(tmp_path: Path):  # type: ignore[no-untyped-def]
    from tiptrack.display.web import DisplayServer, niivue_bundle

    try:
        niivue_bundle()
    except FileNotFoundError as e:
        pytest.skip(str(e))
    vol = tmp_path / "ct.nii"
    vol.write_bytes(b"\0" * 400)
    scene = make_scene(vol, np.eye(4), np.array([1.0, 2.0, 3.0]), 2.5, "test", log=lambda m: None)
    logged: list[str] = []
    srv = DisplayServer("127.0.0.1:0", scene, Hub(), allow=["127.0.0.2"], log=logged.append)
    srv.allow.clear()  # open for the endpoint tests; the allow-list has its own test below
    srv.start()
    yield srv, logged
    srv.close()


def get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def test_page_server_endpoints(server) -> None:  # type: ignore[no-untyped-def]
    srv, logged = server
    status, body = get(srv.url)
    assert status == 200 and b"/static/display.js" in body
    status, body = get(srv.url + "vendor/niivue.js")
    assert status == 200 and len(body) > 1_000_000
    scene = json.loads(get(srv.url + "api/scene")[1])
    assert scene["volume"] == "/volume/ct.nii" and scene["target_mm"] == [1.0, 2.0, 3.0] and scene["mode"] == "live"
    assert get(srv.url + "volume/ct.nii") == (200, b"\0" * 400)
    for path in ("volume/other.nii", "static/../web.py", "api/track", "nothing"):
        assert get(srv.url + path)[0] == 404, path
    req = urllib.request.Request(srv.url + "api/log", data=json.dumps({"message": "volume x could not be read"}).encode(),
                                 method="POST")
    with urllib.request.urlopen(req, timeout=5) as r:
        assert r.status == 200
    assert logged == ["page: volume x could not be read"]
    assert json.loads(get(srv.url + "api/scene")[1])["page_reports"][0]["message"] == "volume x could not be read"


def test_page_server_allow_list(server) -> None:  # type: ignore[no-untyped-def]
    import ipaddress

    srv, logged = server
    srv.allow.add(ipaddress.ip_address("127.0.0.2"))  # loopback's 127.0.0.1 is then not on it
    assert get(srv.url)[0] == 403
    assert "not on the allow-list" in logged[-1]


def test_view_serves_a_recordings_track_on_its_phantom(tmp_path: Path) -> None:
    import subprocess
    import sys

    from tiptrack.display.web import niivue_bundle

    try:
        niivue_bundle()
    except FileNotFoundError as e:
        pytest.skip(str(e))
    rec = tmp_path / "rec.jsonl"
    cli = [sys.executable, "-m", "tiptrack.cli"]
    subprocess.run(cli + ["simulate", "nominal", "--duration", "4", "--out", str(rec)], check=True, capture_output=True)
    p = subprocess.Popen(cli + ["view", str(rec), "--web", "127.0.0.1:0", "--duration", "60"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None
        summary, url = p.stdout.readline(), p.stdout.readline().split()[1]
        assert summary.startswith(f"view: {rec}: ") and "fused outputs" in summary, summary
        scene = json.loads(get(url + "api/scene")[1])
        assert scene["mode"] == "replay" and scene["volume"] == "/volume/phantom.nii.gz" and scene["messages"] == []
        track = json.loads(get(url + "api/track")[1])
        n = len(track["t_ns"])
        assert n > 100 and all(len(track[k]) == n for k in ("tip_mm", "heading", "axes_mm", "r95_mm", "warnings"))
        assert np.all(np.diff(track["t_ns"]) > 0)
        assert {s["sensor"] for s in track["sensors"]} >= {"optical", "em2"}
        # The track is in image mm: inside the phantom's trunk, below the port (image -y).
        tip = np.asarray(track["tip_mm"])
        assert np.all(tip[:, 1] < 0) and np.all(np.abs(tip[:, 0]) < 170)
    finally:
        p.send_signal(2)
        p.communicate(timeout=30)
