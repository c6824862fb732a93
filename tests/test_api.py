"""The REST API over real HTTP, on a session replaying a synthetic corridor drive."""

import io
import re
import time

import numpy as np
import pytest
import requests
from plyfile import PlyData

from server.app.api.app import create_app
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.core.params import Params
from server.sim.harness import serve
from server.sim.synthetic import corridor_stream

JSON = {"Content-Type": "application/json"}


@pytest.fixture(scope="module")
def api():
    session = Session(ReplaySource(lambda: corridor_stream(600.0), speed=20.0)).start()
    with serve(create_app(session)) as url:
        deadline = time.monotonic() + 10
        while session.status()["counts"]["scans"] < 20 and time.monotonic() < deadline:
            time.sleep(0.05)
        yield url, session
    session.close()


def test_status_document(api):
    url, _ = api
    st = requests.get(f"{url}/api/status", timeout=5).json()
    assert st["state"] in ("ready", "running", "stopped")
    assert set(st["pose"]) == {"x", "y", "theta"}
    assert set(st["odometry_pose"]) == {"x", "y", "theta"}
    assert st["northstar_pose"] is None or set(st["northstar_pose"]) == {"x", "y", "theta"}
    assert st["counts"]["scans"] >= 20 and st["counts"]["points"] > 10_000
    assert {"walls", "corners"} <= set(st["counts"])
    assert st["devices"]["replay"]["ok"] is True
    assert st["pose"]["x"] > 0.3  # the replayed robot drives along +x


def test_params_patch_applies_live_and_invalid_values_change_nothing(api):
    url, session = api
    before = requests.get(f"{url}/api/params", timeout=5).json()
    assert before["ekf"]["mode"] == "slam" and before["smoother"]["enabled"] is True
    r = requests.patch(
        f"{url}/api/params", json={"ekf": {"r_theta": 0.02}, "navigation": {"cruise_speed": 0.3}}
    )
    assert r.status_code == 200, r.text
    after = requests.get(f"{url}/api/params", timeout=5).json()
    assert after["ekf"]["r_theta"] == 0.02 and after["navigation"]["cruise_speed"] == 0.3
    assert session.pipeline.params.ekf.r_theta == 0.02
    bad = requests.patch(
        f"{url}/api/params", json={"ekf": {"r_x": 0.5, "q_wheel": [0.1, -1, 0.1]}}, timeout=5
    )
    assert bad.status_code == 422
    body = bad.json()
    assert "ekf.q_wheel.1" in body["error"]
    assert requests.get(f"{url}/api/params", timeout=5).json()["ekf"]["r_x"] == before["ekf"]["r_x"]
    unknown = requests.patch(f"{url}/api/params", json={"ekf": {"gain": 2}}, timeout=5)
    assert unknown.status_code == 422 and "ekf.gain" in unknown.json()["error"]


def test_manual_drive_is_clamped_and_needs_manual_mode(api):
    url, _ = api
    requests.post(f"{url}/api/session/stop", timeout=5)
    r = requests.post(f"{url}/api/drive", json={"vx": 0.1}, timeout=5)
    assert r.status_code == 409 and "manual" in r.json()["error"]
    assert requests.post(f"{url}/api/session/start", json={"mode": "manual"}).status_code == 200
    r = requests.post(f"{url}/api/drive", json={"vx": 3.0, "vy": 0.0, "omega": -9.0}, timeout=5)
    assert r.status_code == 200
    assert r.json() == pytest.approx({"vx": 0.8, "vy": 0.0, "omega": -np.pi})
    st = requests.get(f"{url}/api/status", timeout=5).json()
    assert st["state"] == "running" and st["mode"] == "manual"
    bad = requests.post(f"{url}/api/drive", json={"vx": "fast"}, timeout=5)
    assert bad.status_code == 422 and "vx" in bad.json()["error"]
    requests.post(f"{url}/api/session/stop", timeout=5)
    st = requests.get(f"{url}/api/status", timeout=5).json()
    assert st["state"] == "stopped" and st["command"] == [0.0, 0.0, 0.0]


def test_reset_without_estop_is_a_clear_conflict(api):
    url, _ = api
    r = requests.post(f"{url}/api/session/reset-estop", timeout=5)
    assert r.status_code == 409 and "no e-stop" in r.json()["error"]


def test_map_export_parses_as_ply_and_csv(api):
    url, _ = api
    r = requests.get(f"{url}/api/map", params={"format": "ply"}, timeout=30)
    assert r.status_code == 200
    ply = PlyData.read(io.BytesIO(r.content))
    v = ply["vertex"]
    assert len(v) > 10_000
    assert set(v.data.dtype.names) == {"x", "y", "z", "scan", "t", "range"}
    assert np.all(np.isclose(np.abs(v["y"]), 1.2, atol=1e-3) | np.isclose(v["z"], 3.0, atol=1e-3))
    csv = requests.get(f"{url}/api/map", params={"format": "csv"}, timeout=30).text
    assert csv.startswith("x,y,z,scan,t,range\n") and csv.count("\n") > 10_000
    assert requests.get(f"{url}/api/map", params={"format": "obj"}, timeout=5).status_code == 422


def test_trajectory_export(api):
    url, _ = api
    tum = requests.get(f"{url}/api/trajectory", params={"format": "tum"}, timeout=5).text
    rows = np.loadtxt(io.StringIO(tum))
    assert rows.shape[1] == 8 and len(rows) > 10
    np.testing.assert_allclose(rows[:, 7], 1.0, atol=1e-6)  # heading 0: qw = 1
    assert np.all(np.diff(rows[:, 0]) > 0)
    csv = requests.get(f"{url}/api/trajectory", params={"source": "odometry"}, timeout=5).text
    assert csv.startswith("t,x,y,theta\n")


def test_smoothed_trajectory_is_refused_while_the_smoother_is_off():
    params = Params().updated({"smoother": {"enabled": False}})
    session = Session(ReplaySource(lambda: corridor_stream(2.0), speed=None), params).start()
    try:
        with serve(create_app(session)) as url:
            r = requests.get(f"{url}/api/trajectory", params={"source": "smoothed"}, timeout=5)
            assert r.status_code == 409
            body = r.json()
            assert "smoother is off" in body["error"] and body["fields"][0]["field"] == "source"
            assert requests.get(f"{url}/api/status", timeout=5).json()["smoother"] is None
    finally:
        session.close()


def test_smoothed_trajectory_and_the_map_export_follow_the_smoother():
    """Odometry curving by 0.02 rad/m in a straight corridor, the smoother on: the smoothed
    trajectory is the smoother's, and the PLY map is projected with it (within
    smoother.reproject_m), not with the filter's."""
    # the increment filter keeps the drift (slam's walls take it out too)
    params = Params().updated({"ekf": {"mode": "increment"}, "smoother": {"enabled": True}})
    stream = lambda: corridor_stream(20.0, drift_rad_per_m=0.02)  # noqa: E731
    session = Session(ReplaySource(stream, speed=None), params).start()
    try:
        deadline = time.monotonic() + 60
        while session.pipeline.counts.events < 4 * 200 and time.monotonic() < deadline:
            time.sleep(0.05)  # every event taken (the last scan waits for a flush)
        with serve(create_app(session)) as url:
            get = lambda **q: requests.get(f"{url}/api/trajectory", params=q, timeout=10)  # noqa: E731
            smoothed = np.loadtxt(
                io.StringIO(get(source="smoothed").text), delimiter=",", skiprows=1
            )
            ekf = np.loadtxt(io.StringIO(get(source="ekf").text), delimiter=",", skiprows=1)
            ply = requests.get(f"{url}/api/map", params={"format": "ply"}, timeout=30).content
            status = requests.get(f"{url}/api/status", timeout=10).json()["smoother"]
        p = session.pipeline
        assert status["keyframes"] == p.smoother.n_keyframes > 10
        assert status["failed_updates"] == 0 and status["last_failure"] is None
        assert status["factorization"] == "CHOLESKY"
        edges = p.smoother.sources["edges"]
        assert (status["edges"], status["edges_seen_again"]) == (edges.n_edges, edges.revisits)
        np.testing.assert_allclose(smoothed, p.smoother.trajectory(), atol=1e-6)
        assert abs(smoothed[-1, 2]) < 0.1 < abs(ekf[-1, 2])  # the drift taken out
        v = PlyData.read(io.BytesIO(ply))["vertex"].data
        xyz = np.column_stack([v["x"], v["y"], v["z"]])
        assert len(xyz) == len(p.map)
        assert np.abs(xyz - p.map.project(poses_at=p.smoother.poses_at).xyz).max() <= 0.011
        assert np.abs(xyz - p.map.project(poses_at=p.trajectory.interpolate).xyz).max() > 0.1
    finally:
        session.close()


def test_openapi_docs_are_served_from_the_installed_package(api):
    url, _ = api
    spec = requests.get(f"{url}/openapi.json", timeout=5).json()
    assert {"/api/status", "/api/params", "/api/drive", "/api/map"} <= set(spec["paths"])
    assert spec["paths"]["/api/params"]["patch"]["responses"]["422"]["content"]["application/json"][
        "schema"
    ] == {"$ref": "#/components/schemas/ErrorBody"}
    html = requests.get(f"{url}/docs", timeout=5).text
    assets = re.findall(r'(?:src|href)="([^"]+)"', html)
    assert assets and all(a.startswith("/docs-assets/") for a in assets), assets
    assert "http" not in html.replace("http-equiv", "")
    for asset in assets:
        r = requests.get(f"{url}{asset}", timeout=10)
        assert r.status_code == 200 and len(r.content) > 500, asset


@pytest.mark.parametrize(
    ("method", "path", "status", "error"),
    [
        ("GET", "/api/nothing-here", 404, "no such path: /api/nothing-here"),
        ("GET", "/docs-assets/missing.js", 404, "no such path: /docs-assets/missing.js"),
        ("DELETE", "/api/status", 405, "DELETE is not allowed on /api/status"),
        ("PUT", "/api/params", 405, "PUT is not allowed on /api/params"),
        ("GET", "/api/session/stop", 405, "GET is not allowed on /api/session/stop"),
    ],
)
def test_every_error_has_one_shape(api, method, path, status, error):
    url, _ = api
    r = requests.request(method, f"{url}{path}", timeout=5)
    assert r.status_code == status
    assert r.json() == {"error": error, "fields": []}


def test_errors_of_every_kind_share_the_shape(api):
    url, _ = api
    answers = [
        requests.post(f"{url}/api/session/reset-estop", timeout=5),  # 409
        requests.patch(f"{url}/api/params", json={"ekf": {"r_x": -1}}, timeout=5),  # 422
        requests.post(f"{url}/api/drive", data="{", headers=JSON, timeout=5),  # 400
        requests.get(f"{url}/api/map", params={"format": "obj"}, timeout=5),  # 422
    ]
    bodies = [r.json() for r in answers]
    assert [r.status_code for r in answers] == [409, 422, 400, 422]
    for body in bodies:
        assert set(body) == {"error", "fields"} and isinstance(body["error"], str), body
        assert all(set(f) == {"field", "message"} for f in body["fields"]), body


def test_landmarks_json_and_geojson(api):
    url, _ = api
    # walls need at least 1 m of wall-base points: wait for the replay to drive that far
    deadline = time.monotonic() + 20
    while requests.get(f"{url}/api/status", timeout=5).json()["pose"]["x"] < 2.0:
        assert time.monotonic() < deadline, "the replay did not drive 2 m"
        time.sleep(0.1)
    lm = requests.get(f"{url}/api/landmarks", timeout=10).json()
    assert {"walls", "corners", "ceiling"} <= set(lm)
    # the replayed corridor: two long straight walls at y = +-1.2 and a 3 m ceiling
    assert len(lm["walls"]) >= 2
    assert lm["ceiling"]["height_m"] == pytest.approx(3.0, abs=0.01)
    gj = requests.get(f"{url}/api/landmarks", params={"format": "geojson"}, timeout=10).json()
    assert gj["type"] == "FeatureCollection"
    lines = [f for f in gj["features"] if (f["geometry"] or {}).get("type") == "LineString"]
    assert len(lines) == len(lm["walls"])
    ys = sorted(round(line["geometry"]["coordinates"][0][1], 2) for line in lines)
    assert ys[0] == pytest.approx(-1.2, abs=0.01) and ys[-1] == pytest.approx(1.2, abs=0.01)
    st = requests.get(f"{url}/api/status", timeout=5).json()
    assert st["counts"]["walls"] == len(lm["walls"])
