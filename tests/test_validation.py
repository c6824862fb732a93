"""Untrusted input over real HTTP: NaN, inf, huge numbers, path traversal, huge bodies.

Every numeric parameter is tried with the JSON literals NaN, Infinity, -Infinity and
1e999 (which Python's JSON parser reads as inf) and with +-1e308: each must be refused with
422 and leave the parameters in force unchanged.
"""

import http.client
import json
import math
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest
import requests
from pydantic import ValidationError

from server.app.api.app import MAX_BODY_BYTES, create_app
from server.app.recordings import RecordingManager
from server.app.session import Session, SessionError
from server.app.sources.replay import ReplaySource
from server.core.params import Params
from server.sim.harness import serve
from server.sim.synthetic import corridor_stream


def numeric_leaves(d: dict, prefix: tuple = ()) -> list[tuple]:
    """Paths to every number (tuple members by index) and optional number in ``d``."""
    out = []
    for key, value in d.items():
        path = (*prefix, key)
        if isinstance(value, dict):
            out += numeric_leaves(value, path)
        elif isinstance(value, list | tuple):
            out += [(*path, i) for i in range(len(value))]
        elif value is None or (isinstance(value, int | float) and not isinstance(value, bool)):
            out.append(path)
    return out


def change_at(path: tuple, value: object) -> dict:
    """The nested partial update setting ``path`` to ``value`` (tuples given whole)."""
    base = Params().model_dump()
    node = base
    for key in path[:-2]:
        node = node[key]
    if isinstance(path[-1], int):
        seq = list(node[path[-2]])
        seq[path[-1]] = value
        leaf: object = seq
        keys = path[:-1]
    else:
        leaf, keys = value, path
    out: dict = {}
    cur = out
    for key in keys[:-1]:
        cur = cur.setdefault(key, {})
    cur[keys[-1]] = leaf
    return out


LEAVES = numeric_leaves(Params().model_dump())
BAD_NUMBERS = [math.nan, math.inf, -math.inf, 1e308, -1e308]


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    session = Session(ReplaySource(lambda: corridor_stream(600.0), speed=5.0)).start()
    folder = tmp_path_factory.mktemp("recordings")
    manager = RecordingManager(session, folder)
    with serve(create_app(session, manager)) as url:
        yield url, session, folder
    manager.close()
    session.close()


def test_the_model_has_many_numeric_parameters():
    assert len(LEAVES) >= 50
    assert ("ekf", "q_wheel", 1) in LEAVES and ("slam", "gate_chi2") in LEAVES


@pytest.mark.parametrize("path", LEAVES, ids=lambda p: ".".join(map(str, p)))
def test_every_numeric_parameter_refuses_non_finite_and_huge_values(path):
    for bad in BAD_NUMBERS:
        with pytest.raises(ValidationError) as err:
            Params().updated(change_at(path, bad))
        assert ".".join(map(str, path)) in str(err.value), (path, bad)


def test_json_nan_and_infinity_literals_over_rest_change_nothing(api):
    url, session, _ = api
    before = session.params.model_dump()
    tried = 0
    for path in LEAVES:
        for literal in ("NaN", "Infinity", "-Infinity", "1e999"):
            body = json.dumps(change_at(path, "@@")).replace('"@@"', literal)
            r = requests.patch(
                f"{url}/api/params",
                data=body,
                headers={"Content-Type": "application/json"},
                timeout=5,
            )
            assert r.status_code == 422, (path, literal, r.status_code, r.text)
            assert ".".join(map(str, path)) in r.json()["error"]
            tried += 1
    assert tried == 4 * len(LEAVES)
    assert session.params.model_dump() == before
    with session.reading() as p:
        assert np.isfinite(p.ekf.state).all() and np.isfinite(p.ekf.covariance).all()


@pytest.mark.parametrize(
    "body",
    [
        '{"vx": NaN}',
        '{"vy": Infinity}',
        '{"omega": -Infinity}',
        '{"vx": 1e999}',
        '{"vx": 1e308}',
        '{"vx": "0.1"}',
        '{"vx": true, "x": 1}',
        '{"vx": [0.1]}',
        "[0.1, 0, 0]",
        "not json",
    ],
)
def test_drive_refuses_bad_velocities(api, body):
    url, session, _ = api
    r = requests.post(
        f"{url}/api/drive", data=body, headers={"Content-Type": "application/json"}, timeout=5
    )
    assert r.status_code == 422, r.text
    assert "error" in r.json()
    assert all(math.isfinite(v) for v in session.status()["command"])


def test_session_drive_refuses_nan_from_any_front_end(api):
    _, session, _ = api
    for v in ((math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, -math.inf)):
        with pytest.raises(SessionError, match="finite"):
            session.drive(*v)


@pytest.mark.parametrize("voxel", ["nan", "inf", "-inf", "0", "-1", "1e999", "x", "5e-324", "1e-4"])
def test_map_voxel_must_be_a_positive_finite_size(api, voxel):
    url, _, _ = api
    r = requests.get(f"{url}/api/map", params={"voxel": voxel}, timeout=5)
    assert r.status_code == 422, (voxel, r.status_code)


TRAVERSALS = [
    "../escape",
    "../../etc/passwd",
    "/tmp/absolute",
    "..",
    ".",
    ".hidden",
    "a/b",
    "a\\b",
    "..%2fescape",
    "name\x00.mcap",
    "name\n",
    "a" * 106,
    "",
    "trailing/",
    "~/home",
    "C:\\windows",
]


@pytest.mark.parametrize("name", TRAVERSALS)
def test_recording_names_cannot_leave_the_folder(api, name):
    url, _, folder = api
    outside = set(Path(folder).parent.iterdir())
    r = requests.post(f"{url}/api/recordings/start", json={"name": name}, timeout=5)
    assert r.status_code == 422, (name, r.status_code, r.text)
    assert "error" in r.json()
    assert set(Path(folder).parent.iterdir()) == outside
    assert list(Path(folder).iterdir()) == []
    assert requests.get(f"{url}/api/recordings", timeout=5).json()["current"]["recording"] is False


def test_a_plain_name_records_inside_the_folder(api):
    url, _, folder = api
    r = requests.post(f"{url}/api/recordings/start", json={"name": "ok-1.2_x"}, timeout=5)
    assert r.status_code == 200, r.text
    assert requests.post(f"{url}/api/recordings/stop", timeout=5).status_code == 200
    assert [p.name for p in Path(folder).iterdir()] == ["ok-1.2_x.mcap"]


def test_bodies_over_the_limit_are_refused_with_413(api):
    url, session, _ = api
    before = session.params.model_dump()
    big = json.dumps({"ekf": {"r_x": 0.5}, "pad": "x" * (MAX_BODY_BYTES + 10)})
    r = requests.patch(
        f"{url}/api/params", data=big, headers={"Content-Type": "application/json"}, timeout=5
    )
    assert r.status_code == 413 and f"over {MAX_BODY_BYTES} bytes" in r.json()["error"]

    def chunks():
        yield b'{"ekf": {"r_x": 0.5}, "pad": "'
        for _ in range(40):
            yield b"y" * 4096
        yield b'"}'

    r = requests.patch(
        f"{url}/api/params", data=chunks(), headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 413 and "over" in r.json()["error"]
    assert session.params.model_dump() == before
    # just under the limit is parsed (and refused for its unknown key, not its size)
    ok = json.dumps({"pad": "z" * (MAX_BODY_BYTES - 100)})
    r = requests.patch(
        f"{url}/api/params", data=ok, headers={"Content-Type": "application/json"}, timeout=5
    )
    assert r.status_code == 422


def test_a_lying_content_length_is_refused(api):
    url, _, _ = api
    u = urlsplit(url)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=5)
    conn.putrequest("PATCH", "/api/params")
    conn.putheader("Content-Type", "application/json")
    conn.putheader("Content-Length", "10000000")
    conn.endheaders()
    r = conn.getresponse()
    assert r.status == 413
    conn.close()
