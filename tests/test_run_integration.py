"""`robotino-slam run` end to end: a subprocess on free ports, the simulated robot behind
the real protocols, driven and read over real HTTP."""

from __future__ import annotations

import contextlib
import io
import os
import re
import signal
import subprocess
import sys
import time

import pytest
import requests
from plyfile import PlyData

from server.sim.harness import free_port


def wait_for(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def get(url: str, **kw):
    try:
        return requests.get(url, timeout=5, **kw)
    except requests.RequestException:
        return None


@contextlib.contextmanager
def running_app(cwd):
    """``robotino-slam run --headless`` in ``cwd``, ready; yields (url, process)."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.app.cli.main", "run", "--headless", "--api-port", str(port)],
        cwd=cwd,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_for(
            lambda: (r := get(f"{url}/api/status")) and r.json()["state"] == "ready", 120, "ready"
        )
        yield url, proc
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        print(out)


@pytest.fixture(scope="module")
def app_url(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("run")) as app:
        yield app


def sim_robot_url(status: dict) -> str:
    return re.match(r"(http://127\.0\.0\.1:\d+)", status["devices"]["robot"]["detail"]).group(1)


def test_drive_map_tune_export_and_stop(app_url):
    url, _ = app_url
    st = get(f"{url}/api/status").json()
    assert set(st["devices"]) == {"robot", "laser", "northstar"}
    assert all(d["ok"] for d in st["devices"].values()), st["devices"]
    robot = sim_robot_url(st)

    r = requests.post(f"{url}/api/session/start", json={"mode": "autonomous"}, timeout=5)
    assert r.status_code == 200, r.text
    assert get(f"{url}/api/status").json()["state"] == "running"
    first = get(f"{url}/api/status").json()
    moving = wait_for(
        lambda: (
            (s := get(f"{url}/api/status").json())["pose"]["x"] > first["pose"]["x"] + 0.3 and s
        ),
        30,
        "the robot to drive 0.3 m",
    )
    assert moving["counts"]["points"] > first["counts"]["points"]
    assert moving["counts"]["scans"] > first["counts"]["scans"]
    # the simulated robot really moves: its own odometry over its own REST API
    odo = requests.get(f"{robot}/data/odometry", timeout=5).json()
    assert odo[3] > 0.05  # vx [m/s]
    traj = requests.get(f"{url}/api/trajectory", params={"format": "csv"}, timeout=5).text
    assert traj.count("\n") > 20

    r = requests.patch(f"{url}/api/params", json={"ekf": {"r_theta": 0.05, "mode": "thesis"}})
    assert r.status_code == 200 and r.json()["ekf"]["mode"] == "thesis"
    assert get(f"{url}/api/params").json()["ekf"]["r_theta"] == 0.05

    ply = requests.get(f"{url}/api/map", params={"format": "ply"}, timeout=60)
    vertex = PlyData.read(io.BytesIO(ply.content))["vertex"]
    assert len(vertex) > 1000
    # corridor: the points lie within the walls (|y| <= 1.2 + noise) and under the ceiling
    assert abs(vertex["y"]).max() < 1.5 and vertex["z"].max() < 3.2

    assert requests.post(f"{url}/api/session/stop", timeout=5).status_code == 200
    assert get(f"{url}/api/status").json()["command"] == [0.0, 0.0, 0.0]
    stopped = wait_for(
        lambda: abs(requests.get(f"{robot}/data/odometry", timeout=5).json()[3]) < 0.01,
        5,
        "the simulated robot to stop",
    )
    assert stopped
    assert get(f"{url}/api/status").json()["state"] == "stopped"


def test_ctrl_c_stops_everything_cleanly(tmp_path):
    with running_app(tmp_path) as (url, proc):
        _ctrl_c(url, proc)


def _ctrl_c(url, proc):
    st = get(f"{url}/api/status").json()
    robot = sim_robot_url(st)
    requests.post(f"{url}/api/session/start", json={"mode": "manual"}, timeout=5)
    requests.post(f"{url}/api/drive", json={"vx": 0.3}, timeout=5)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=20) == 0
    # the simulator went with it
    wait_for(lambda: get(f"{robot}/data/odometry") is None, 10, "the simulated robot to exit")
