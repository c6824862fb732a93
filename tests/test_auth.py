"""Operator access control over real HTTP: 401 without the token, 403 with a wrong one."""

import pytest
import requests

from server.app.api.app import create_app
from server.app.auth import TOKEN_ENV, TokenGuard, is_loopback, operator_guard
from server.app.cli.main import build_parser
from server.app.runner import config_from_args
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.sim.harness import serve
from server.sim.synthetic import corridor_stream

TOKEN = "s3cret-operator-token"


@pytest.fixture(scope="module")
def session():
    s = Session(ReplaySource(lambda: corridor_stream(600.0), speed=5.0)).start()
    yield s
    s.close()


@pytest.fixture(scope="module")
def locked(session):
    with serve(create_app(session, guard=TokenGuard(TOKEN))) as url:
        yield url


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@pytest.mark.parametrize(
    ("host", "loop"),
    [
        ("127.0.0.1", True),
        ("127.8.9.1", True),
        ("localhost", True),
        ("::1", True),
        ("[::1]", True),
        ("0.0.0.0", False),
        ("::", False),
        ("192.168.0.20", False),
        ("robot-pc.lan", False),
    ],
)
def test_loopback_addresses(host, loop):
    assert is_loopback(host) is loop


def test_guard_resolution_order_and_generation():
    assert not operator_guard("127.0.0.1", None, environ={}).required
    gen = operator_guard("0.0.0.0", None, environ={})
    assert gen.required and gen.generated and len(gen.token) >= 32
    assert operator_guard("0.0.0.0", None, environ={}).token != gen.token  # random each start
    env = operator_guard("192.168.0.20", None, environ={TOKEN_ENV: "from-env"})
    assert env.token == "from-env" and not env.generated
    assert operator_guard("0.0.0.0", "given", environ={TOKEN_ENV: "env"}).token == "given"
    assert operator_guard("127.0.0.1", "on-loopback", environ={}).required  # asked for: kept
    assert not operator_guard("127.0.0.1", "", environ={}).required
    with pytest.raises(ValueError, match="white space"):
        operator_guard("0.0.0.0", "two words", environ={})


def test_check_is_exact():
    g = TokenGuard(TOKEN)
    assert g.check(TOKEN)
    assert not g.check(TOKEN[:-1]) and not g.check(TOKEN + "x") and not g.check("")
    assert not g.check(None) and not g.check(TOKEN.upper())
    assert TokenGuard(None).check(None) and TokenGuard(None).check("anything")


def test_cli_token_beats_environment_beats_config_file(tmp_path, monkeypatch):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[server]\ntoken = "from-file"\n')
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    args = build_parser().parse_args(["run", "--config", str(cfg)])
    assert config_from_args(args).server.token == "from-file"
    monkeypatch.setenv(TOKEN_ENV, "from-env")
    assert config_from_args(args).server.token == "from-env"
    args = build_parser().parse_args(["run", "--config", str(cfg), "--token", "from-cli"])
    assert config_from_args(args).server.token == "from-cli"


def test_missing_token_is_401_with_challenge(locked):
    r = requests.post(f"{locked}/api/session/stop", timeout=5)
    assert r.status_code == 401
    assert r.headers["WWW-Authenticate"].startswith("Bearer")
    assert "Authorization: Bearer" in r.json()["error"]
    r = requests.post(
        f"{locked}/api/session/stop", headers={"Authorization": f"Basic {TOKEN}"}, timeout=5
    )
    assert r.status_code == 401 and "malformed" in r.json()["error"]


def test_wrong_token_is_403_and_changes_nothing(locked, session):
    before = session.params.ekf.r_theta
    r = requests.patch(
        f"{locked}/api/params",
        json={"ekf": {"r_theta": 0.5}},
        headers=bearer("guess"),
        timeout=5,
    )
    assert r.status_code == 403 and "wrong operator token" in r.json()["error"]
    assert session.params.ekf.r_theta == before
    r = requests.post(f"{locked}/api/drive", json={"vx": 0.2}, headers=bearer(TOKEN + "x"))
    assert r.status_code == 403


def test_the_check_comes_before_the_body_is_read(locked):
    r = requests.post(f"{locked}/api/drive", json={"vx": "fast"}, timeout=5)
    assert r.status_code == 401  # no hint about the body to a caller without the token


def test_every_mutating_route_is_guarded_and_reads_stay_open(locked):
    spec = requests.get(f"{locked}/openapi.json", timeout=5).json()
    mutating = [
        (method, path)
        for path, ops in spec["paths"].items()
        for method in ops
        if method in ("post", "put", "patch", "delete")
    ]
    assert len(mutating) >= 7
    for method, path in mutating:
        r = requests.request(method, f"{locked}{path}", json={}, timeout=5)
        assert r.status_code == 401, (method, path, r.status_code)
    for path in ("/api/status", "/api/params", "/api/recordings", "/api/trajectory"):
        assert requests.get(f"{locked}{path}", timeout=5).status_code == 200, path


def test_right_token_controls(locked, session):
    h = bearer(TOKEN)
    r = requests.patch(f"{locked}/api/params", json={"ekf": {"r_theta": 0.03}}, headers=h)
    assert r.status_code == 200 and session.params.ekf.r_theta == 0.03
    r = requests.post(f"{locked}/api/session/start", json={"mode": "manual"}, headers=h)
    assert r.status_code == 200
    r = requests.post(f"{locked}/api/drive", json={"vx": 0.1}, headers=h, timeout=5)
    assert r.status_code == 200 and r.json()["vx"] == pytest.approx(0.1)
    assert requests.post(f"{locked}/api/session/stop", headers=h).status_code == 200


def test_open_app_needs_no_token(session):
    app = create_app(session)
    assert app.state.guard.required is False
    with serve(app) as url:
        assert requests.post(f"{url}/api/session/stop", timeout=5).status_code == 200
