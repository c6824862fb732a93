"""Untrusted input over real HTTP: NaN, inf, huge numbers, path traversal, huge bodies.

Every numeric parameter is tried with the JSON literals NaN, Infinity, -Infinity and
1e999 (which Python's JSON parser reads as inf) and with +-1e308: each must be refused with
422 and leave the parameters in force unchanged.
"""

import http.client
import json
import math
import time
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest
import requests
from pydantic import ValidationError

from server.app.api.app import MAX_BODY_BYTES, create_app
from server.app.config import load_config
from server.app.recordings import NAME_RE, RecordingManager, default_name, recording_path
from server.app.session import Session, SessionError
from server.app.sources.replay import ReplaySource
from server.core.params import MIN_VARIANCE, Params
from server.io.replay import load_params_file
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
        cov = p.estimator.covariance
        assert np.isfinite(p.estimator.pose).all() and (cov is None or np.isfinite(cov).all())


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


@pytest.mark.parametrize(
    ("body", "where"),
    [
        ("not json", "line 1 column 1"),
        ('{"vx": 0.1,}', "line 1 column 12"),
        ('{"vx": 0.1,\n  "vy": ]}', "line 2 column 9"),
        ('{"vx": 0.1', "line 1 column 11"),
    ],
)
def test_malformed_json_is_400_naming_line_and_column_not_a_field(api, body, where):
    url, _, _ = api
    for method, path in (("POST", "/api/drive"), ("PATCH", "/api/params")):
        r = requests.request(
            method,
            f"{url}{path}",
            data=body,
            headers={"Content-Type": "application/json"},
            timeout=5,
        )
        assert r.status_code == 400, (path, r.text)
        assert r.json() == {"error": r.json()["error"], "fields": []}
        assert r.json()["error"].startswith(f"malformed JSON at {where}: "), r.json()


NOT_NUMBERS = [True, False, "0.1", "1", None, [0.1], {"v": 0.1}]


@pytest.mark.parametrize("path", LEAVES, ids=lambda p: ".".join(map(str, p)))
def test_every_numeric_parameter_is_strictly_a_number(path):
    for bad in NOT_NUMBERS:
        if bad is None and _optional(path):
            continue  # rb, rw, gear: None means "the preset's value"
        with pytest.raises(ValidationError) as err:
            Params().updated(change_at(path, bad))
        assert ".".join(map(str, path)) in str(err.value), (path, bad)


def _optional(path: tuple) -> bool:
    return path[0] == "robot" and path[-1] in ("rb", "rw", "gear")


def test_booleans_and_numeric_strings_over_rest_are_422_naming_the_field(api):
    url, session, _ = api
    before = session.params.model_dump()
    for value in (True, False, "0.1"):
        r = requests.patch(f"{url}/api/params", json={"ekf": {"r_theta": value}}, timeout=5)
        assert r.status_code == 422, (value, r.text)
        assert [f["field"] for f in r.json()["fields"]] == ["ekf.r_theta"]
    r = requests.patch(f"{url}/api/params", json={"ekf": {"heading_align_readings": 20.0}})
    assert r.status_code == 422 and "ekf.heading_align_readings" in r.json()["error"]
    r = requests.patch(f"{url}/api/params", json={"laser": {"deskew": "false"}}, timeout=5)
    assert r.status_code == 422 and "laser.deskew" in r.json()["error"]
    assert session.params.model_dump() == before
    # an integer where a real is asked for is a number
    r = requests.patch(f"{url}/api/params", json={"laser": {"max_range_m": 4}}, timeout=5)
    assert r.status_code == 200 and r.json()["laser"]["max_range_m"] == 4.0


VARIANCES = [p for p in LEAVES if p[0] == "ekf" and (p[1] == "q_wheel" or p[1].startswith("r_"))]


@pytest.mark.parametrize("path", VARIANCES, ids=lambda p: ".".join(map(str, p)))
def test_variances_have_a_physical_lower_bound(path):
    for tiny in (1e-320, 5e-324, 1e-13, 0.0, -1e-3):
        with pytest.raises(ValidationError, match="greater than"):
            Params().updated(change_at(path, tiny))
    assert Params().updated(change_at(path, MIN_VARIANCE))  # the bound itself is accepted
    for path2 in (("landmarks", "point_sigma_m"), ("slam", "point_sigma_m")):
        with pytest.raises(ValidationError):
            Params().updated(change_at(path2, 1e-320))


CROSS_FIELD = [
    ({"laser": {"min_range_m": 0.9, "max_range_m": 0.2}}, ["min_range_m", "max_range_m"]),
    ({"laser": {"min_range_m": 0.5, "max_range_m": 0.5}}, ["min_range_m", "max_range_m"]),
    ({"navigation": {"cruise_speed": 0.5, "max_speed": 0.3}}, ["cruise_speed", "max_speed"]),
    ({"navigation": {"turn_rate": 2.0, "max_omega": 1.0}}, ["turn_rate", "max_omega"]),
    (
        {"landmarks": {"wall_elevation_min_deg": 20.0, "wall_elevation_max_deg": 5.0}},
        ["wall_elevation_min_deg", "wall_elevation_max_deg"],
    ),
    (
        {"landmarks": {"wall_elevation_max_deg": 80.0}},
        ["wall_elevation_max_deg", "ceiling_elevation_min_deg"],
    ),
    ({"robot": {"model": "custom", "rb": 0.13}}, ["model", "rw", "gear"]),
]


@pytest.mark.parametrize(("change", "fields"), CROSS_FIELD, ids=lambda c: str(c)[:40])
def test_cross_field_checks_are_422_naming_every_field_and_change_nothing(api, change, fields):
    url, session, _ = api
    before = session.params.model_dump()
    r = requests.patch(f"{url}/api/params", json=change, timeout=5)
    assert r.status_code == 422, r.text
    section = next(iter(change))
    named = [f["field"] for f in r.json()["fields"]]
    assert named == [f"{section}.{f}" for f in fields], named
    for f in fields:
        assert f"{section}.{f}" in r.json()["error"]
    assert session.params.model_dump() == before


def test_config_files_and_replay_params_files_use_the_same_strict_model(tmp_path):
    cfg = tmp_path / "c.toml"
    for text, field in (
        ("[params.ekf]\nr_theta = true\n", "ekf.r_theta"),
        ('[params.ekf]\nr_theta = "0.1"\n', "ekf.r_theta"),
        ("[params.ekf]\nr_x = 1e-320\n", "ekf.r_x"),
        ("[params.laser]\nmin_range_m = 0.9\nmax_range_m = 0.2\n", "laser"),
        ('[server]\napi_port = "8000"\n', "server.api_port"),
    ):
        cfg.write_text(text)
        with pytest.raises(ValueError, match=field.replace(".", r"\.")):
            load_config(cfg)
    cfg.write_text("[params.laser]\nmax_range_m = 3\n[server]\napi_port = 8001\n")
    loaded = load_config(cfg)
    assert loaded.params.laser.max_range_m == 3.0 and loaded.server.api_port == 8001
    params = tmp_path / "p.json"
    params.write_text(json.dumps({"laser": {"min_range_m": 0.9, "max_range_m": 0.2}}))
    with pytest.raises(ValueError, match="min_range_m"):
        load_params_file(params)
    params.write_text(json.dumps({"ekf": {"r_theta": "0.1"}}))
    with pytest.raises(ValueError, match="r_theta"):
        load_params_file(params)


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
    "--help",
    "-",
    "-x.mcap",
    "_underscore",
]


@pytest.mark.parametrize("name", TRAVERSALS)
def test_recording_names_cannot_leave_the_folder(api, name):
    url, _, folder = api
    outside = set(Path(folder).parent.iterdir())
    inside = set(Path(folder).iterdir())
    r = requests.post(f"{url}/api/recordings/start", json={"name": name}, timeout=5)
    assert r.status_code == 422, (name, r.status_code, r.text)
    assert [f["field"] for f in r.json()["fields"]] == ["name"], r.json()
    assert set(Path(folder).parent.iterdir()) == outside
    assert set(Path(folder).iterdir()) == inside
    assert requests.get(f"{url}/api/recordings", timeout=5).json()["current"]["recording"] is False


def test_a_plain_name_records_inside_the_folder(api):
    url, _, folder = api
    r = requests.post(f"{url}/api/recordings/start", json={"name": "ok-1.2_x"}, timeout=5)
    assert r.status_code == 200, r.text
    assert requests.post(f"{url}/api/recordings/stop", timeout=5).status_code == 200
    made = Path(folder) / "ok-1.2_x.mcap"
    assert made.is_file() and made.resolve().parent == Path(folder).resolve()
    made.unlink()


def test_unnamed_recordings_started_in_the_same_second_never_collide(api):
    url, _, folder = api
    names = []
    t0 = time.monotonic()
    while len(names) < 6:
        r = requests.post(f"{url}/api/recordings/start", timeout=5)
        assert r.status_code == 200, r.text
        names.append(r.json()["name"])
        assert requests.post(f"{url}/api/recordings/stop", timeout=5).status_code == 200
    assert time.monotonic() - t0 < 60
    assert len(set(names)) == 6 and all(n[0].isdigit() for n in names)
    assert {p.name for p in Path(folder).iterdir()} >= set(names)
    # a default name another process took is skipped, not a 409
    taken = recording_path(Path(folder), None)
    taken.touch()
    r = requests.post(f"{url}/api/recordings/start", timeout=5)
    assert r.status_code == 200 and r.json()["name"] != taken.name
    names += [taken.name, r.json()["name"]]
    requests.post(f"{url}/api/recordings/stop", timeout=5)
    for name in names:
        (Path(folder) / name).unlink()


def test_default_names_in_one_millisecond_differ_by_their_attempt(tmp_path):
    """Within one millisecond the names differ only by the attempt the manager counts up
    while a name is taken; the manager so gives every recording of a storm its own file."""
    names = [default_name(k) for k in range(100)]
    assert len(set(names)) == len(names)
    assert all(NAME_RE.fullmatch(n) for n in names)
    session = Session(ReplaySource(lambda: corridor_stream(1.0)))  # never started
    manager = RecordingManager(session, tmp_path)
    started = []
    try:
        for _ in range(20):
            started.append(manager.start()["name"])
            manager.stop()
    finally:
        manager.close()
        session.close()
    assert len(set(started)) == 20
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(started)


def test_bodies_over_the_limit_are_refused_with_413(api):
    url, session, _ = api
    before = session.params.model_dump()
    big = json.dumps({"ekf": {"r_x": 0.5}, "pad": "x" * (MAX_BODY_BYTES + 10)})
    r = requests.patch(
        f"{url}/api/params", data=big, headers={"Content-Type": "application/json"}, timeout=5
    )
    assert r.status_code == 413 and f"over {MAX_BODY_BYTES} bytes" in r.json()["error"]
    assert r.json()["fields"] == []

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
