"""Operator access control over real HTTP: 401 without the token, 403 with a wrong one,
429 after too many wrong ones; the token from a file; map reads guarded, Stop open."""

import http.client
import json
from urllib.parse import urlsplit

import pytest
import requests

from server.app.api.app import create_app
from server.app.auth import (
    FAILURE_WINDOW_S,
    MAX_FAILURES,
    TOKEN_ENV,
    FailureThrottle,
    OperatorAuthError,
    TokenGuard,
    is_loopback,
    operator_guard,
    read_token_file,
)
from server.app.cli.main import build_parser
from server.app.runner import config_from_args
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.sim.harness import serve
from server.sim.synthetic import corridor_stream
from web.controls import VIEWER_CLIENT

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


def test_token_file_comes_after_the_command_line_and_before_the_environment(tmp_path, monkeypatch):
    secret = tmp_path / "token"
    secret.write_text("from-token-file\n")
    secret.chmod(0o600)
    assert read_token_file(secret) == "from-token-file"
    monkeypatch.setenv(TOKEN_ENV, "from-env")
    args = build_parser().parse_args(["run", "--token-file", str(secret)])
    assert config_from_args(args).server.token == "from-token-file"
    args = build_parser().parse_args(["run", "--token-file", str(secret), "--token", "cli"])
    assert config_from_args(args).server.token == "cli"
    # the config's server.token_file, when nothing else gives one
    monkeypatch.delenv(TOKEN_ENV)
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[server]\ntoken_file = "{secret}"\n')
    args = build_parser().parse_args(["run", "--config", str(cfg)])
    assert config_from_args(args).server.token == "from-token-file"


def test_a_token_file_others_can_read_or_an_empty_one_is_refused(tmp_path):
    secret = tmp_path / "token"
    secret.write_text("abc\n")
    secret.chmod(0o644)
    with pytest.raises(ValueError, match=r"open to other users .*chmod 600"):
        read_token_file(secret)
    secret.chmod(0o600)
    secret.write_text("\n")
    with pytest.raises(ValueError, match="empty"):
        read_token_file(secret)
    with pytest.raises(ValueError, match="cannot read token file"):
        read_token_file(tmp_path / "missing")


def test_run_refuses_a_bad_token_file_with_a_clear_message(tmp_path, capsys):
    from server.app.cli.main import main

    secret = tmp_path / "token"
    secret.write_text("abc\n")
    secret.chmod(0o640)
    assert main(["run", "--headless", "--token-file", str(secret)]) == 2
    assert f"token file {secret} is open to other users" in capsys.readouterr().err


def test_missing_token_is_401_with_challenge(locked):
    r = requests.post(f"{locked}/api/session/reset-estop", timeout=5)
    assert r.status_code == 401
    assert r.headers["WWW-Authenticate"].startswith("Bearer")
    assert "Authorization: Bearer" in r.json()["error"] and r.json()["fields"] == []
    r = requests.post(
        f"{locked}/api/session/reset-estop", headers={"Authorization": f"Basic {TOKEN}"}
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


#: The reads that need the token in token mode: the map and what is derived from it.
MAP_READS = ("/api/map", "/api/trajectory", "/api/landmarks")


def test_every_mutating_route_and_map_read_is_guarded_status_and_stop_stay_open(locked):
    spec = requests.get(f"{locked}/openapi.json", timeout=5).json()
    mutating = [
        (method, path)
        for path, ops in spec["paths"].items()
        for method in ops
        if method in ("post", "put", "patch", "delete") and path != "/api/session/stop"
    ]
    assert len(mutating) >= 6
    for method, path in mutating:
        r = requests.request(method, f"{locked}{path}", json={}, timeout=5)
        assert r.status_code == 401, (method, path, r.status_code)
    reads = [p for p, ops in spec["paths"].items() if "get" in ops]
    assert set(MAP_READS) <= set(reads)
    for path in reads:
        r = requests.get(f"{locked}{path}", timeout=30)
        if path in MAP_READS or path.startswith("/api/export"):
            assert r.status_code == 401, path
            assert requests.get(f"{locked}{path}", headers=bearer(TOKEN)).status_code == 200
        else:  # status, params, recordings: watching stays open
            assert r.status_code == 200, path
    # Stop is open on REST, as the viewer's Stop
    assert requests.post(f"{locked}/api/session/stop", timeout=5).status_code in (200, 409)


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


def _post_from(url: str, source_ip: str, token: str) -> http.client.HTTPResponse:
    """POST /api/session/reset-estop from ``source_ip`` (a loopback address) with ``token``."""
    u = urlsplit(url)
    conn = http.client.HTTPConnection(u.hostname, u.port, timeout=5, source_address=(source_ip, 0))
    conn.request("POST", "/api/session/reset-estop", headers=bearer(token))
    r = conn.getresponse()
    r.body = json.loads(r.read())
    conn.close()
    return r


def test_wrong_tokens_are_throttled_per_client_with_retry_after(session):
    now = [1000.0]
    guard = TokenGuard(TOKEN, throttle=FailureThrottle(clock=lambda: now[0]))
    with serve(create_app(session, guard=guard)) as url:
        for i in range(MAX_FAILURES):
            r = _post_from(url, "127.0.0.1", f"guess-{i}")
            assert r.status == 403, (i, r.status)
        now[0] += 15.0
        r = _post_from(url, "127.0.0.1", "guess-x")
        assert r.status == 429 and "too many wrong operator tokens" in r.body["error"]
        assert int(r.getheader("Retry-After")) == FAILURE_WINDOW_S - 15
        assert r.body["fields"] == []
        # even the right token waits (no guessing on), the status stays open
        assert _post_from(url, "127.0.0.1", TOKEN).status == 429
        assert requests.get(f"{url}/api/status", timeout=5).status_code == 200
        # another client is not blocked by this one's failures
        assert _post_from(url, "127.0.0.2", TOKEN).status in (200, 409)
        # once the oldest failures are a window old, the client may try again
        now[0] += FAILURE_WINDOW_S - 15
        assert _post_from(url, "127.0.0.1", TOKEN).status in (200, 409)
        assert _post_from(url, "127.0.0.1", "guess-again").status == 403


def test_the_throttle_forgets_the_least_recent_clients():
    t = FailureThrottle(limit=2, window_s=60.0, clock=lambda: 0.0, max_clients=3)
    for client in ("a", "a", "b", "c", "d"):
        t.fail(client)
    assert t.retry_after("a") == 0.0  # dropped: 4 clients, 3 remembered
    t.fail("d")
    assert t.retry_after("d") == 60.0


def test_the_viewer_token_field_is_throttled_like_rest():
    now = [0.0]
    guard = TokenGuard(TOKEN, throttle=FailureThrottle(limit=3, clock=lambda: now[0]))
    assert guard.try_token(VIEWER_CLIENT, "") is False  # an empty field is no attempt
    assert [guard.try_token(VIEWER_CLIENT, f"guess-{i}") for i in range(3)] == [False] * 3
    with pytest.raises(OperatorAuthError) as blocked:
        guard.try_token(VIEWER_CLIENT, TOKEN)  # even the right token waits
    assert blocked.value.status == 429 and blocked.value.retry_after_s == FAILURE_WINDOW_S
    assert guard.try_token("127.0.0.2", TOKEN) is True  # another client is not blocked
    now[0] += FAILURE_WINDOW_S
    assert guard.try_token(VIEWER_CLIENT, TOKEN) is True
    assert TokenGuard(None).try_token(VIEWER_CLIENT, None) is True  # open control
