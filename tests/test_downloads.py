"""Long reads never hold the session: a map download stalled mid-stream by a client that
stops reading blocks neither ``/api/status`` nor Stop, and the session goes on; nor does a
landmark detection in progress; downloads beyond the per-client limit get 429 with
Retry-After, and a dropped client frees its slot.

Real HTTP against a session replaying a synthetic corridor drive fast (the map grows by
some 50,000 points per second), so that a CSV of the map is far larger than what the
sockets buffer."""

import io
import threading
import time

import numpy as np
import pytest
import requests
from plyfile import PlyData

import server.app.session as session_module
from server.app.api.app import create_app
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.sim.harness import StalledDownload, serve
from server.sim.synthetic import corridor_stream

pytestmark = pytest.mark.timeout(180)


def wait_for(cond, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@pytest.fixture(scope="module")
def api():
    session = Session(ReplaySource(lambda: corridor_stream(3600.0), speed=10.0)).start()
    app = create_app(session)
    with serve(app) as url:
        wait_for(lambda: session.status()["counts"]["points"] > 150_000, 60, "a large map")
        yield url, session, app.state.downloads
    session.close()


def status(url: str) -> dict:
    r = requests.get(f"{url}/api/status", timeout=10)
    assert r.status_code == 200
    return r.json()


def test_a_stalled_map_download_blocks_neither_status_nor_stop(api):
    url, _, downloads = api
    before = status(url)["counts"]["points"]
    slow = StalledDownload(url, "/api/map?format=csv")
    try:
        assert slow.status == 200 and slow.head.startswith(b"x,y,z,scan,t,range\n")
        assert downloads.active == 1  # mid-stream: the client reads no more
        scans = status(url)["counts"]["scans"]
        wait_for(lambda: status(url)["counts"]["scans"] > scans + 20, 30, "the session to go on")
        r = requests.post(f"{url}/api/session/start", json={"mode": "manual"}, timeout=10)
        assert r.status_code == 200, r.text
        r = requests.post(f"{url}/api/session/stop", timeout=10)
        assert r.status_code == 200, r.text
        assert status(url)["command"] == [0.0, 0.0, 0.0]
        after = status(url)["counts"]["points"]
        body = slow.finish()
    finally:
        slow.close()
    rows = body.count(b"\n") - 1
    # the map as it was when the download began: later points are not in it
    assert before <= rows < after
    table = np.loadtxt(io.BytesIO(body), delimiter=",", skiprows=1)
    assert table.shape == (rows, 6)
    np.testing.assert_array_equal(np.diff(table[:, 3]) >= 0, True)  # scans in map order
    wait_for(lambda: downloads.active == 0, 10, "the slot to be released")


def test_downloads_beyond_the_per_client_limit_get_429_and_slots_come_back(api):
    url, _, downloads = api
    stalled = [StalledDownload(url, "/api/map?format=ply") for _ in range(downloads.per_client)]
    try:
        assert [s.status for s in stalled] == [200] * downloads.per_client
        for path in ("/api/map?format=csv", "/api/trajectory"):
            r = requests.get(url + path, timeout=10)
            assert r.status_code == 429, (path, r.status_code)
            assert r.headers["Retry-After"] == str(downloads.retry_after_s)
            body = r.json()
            assert set(body) == {"error", "fields"} and "per client" in body["error"]
        assert status(url)["state"]  # status is never limited
    finally:
        for s in stalled:
            s.close()  # dropped mid-stream: the server must free the slots
    wait_for(lambda: downloads.active == 0, 10, "the dropped downloads' slots")
    r = requests.get(f"{url}/api/map", params={"format": "ply", "voxel": 0.5}, timeout=60)
    assert r.status_code == 200
    assert len(PlyData.read(io.BytesIO(r.content))["vertex"]) > 10
    assert requests.get(f"{url}/api/trajectory", timeout=10).text.startswith("t,x,y,theta\n")


def test_a_landmark_read_detects_outside_the_session_lock(api, monkeypatch):
    """``GET /api/landmarks`` held back inside its detection (the real one, delayed): the
    session goes on mapping and the status answers meanwhile, and the read then answers
    with the landmarks."""
    url, session, _ = api

    def stale() -> bool:
        with session.reading() as p:
            return p.fresh_landmarks() is None

    wait_for(stale, 60, "new wall-base points since the last detection")
    detect, inside, release = session_module.detect, threading.Event(), threading.Event()

    def held_detect(*args, **kwargs):
        inside.set()
        release.wait(60)
        return detect(*args, **kwargs)

    monkeypatch.setattr(session_module, "detect", held_detect)
    answer: list[requests.Response] = []
    reader = threading.Thread(
        target=lambda: answer.append(requests.get(f"{url}/api/landmarks", timeout=120))
    )
    reader.start()
    try:
        wait_for(inside.is_set, 30, "the detection to start")
        scans = status(url)["counts"]["scans"]
        wait_for(lambda: status(url)["counts"]["scans"] > scans + 20, 30, "the session to go on")
        assert reader.is_alive() and not answer  # still detecting
    finally:
        release.set()
        reader.join(120)
    assert answer and answer[0].status_code == 200, answer
    body = answer[0].json()
    assert set(body) == {"walls", "corners", "ceiling"} and len(body["walls"]) >= 2
