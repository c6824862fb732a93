"""Operator access control: who may move the robot or change what the pipeline does.

The rule (one place for the REST API and the viewer):

- The server binds ``127.0.0.1`` by default. On a loopback address with no token
  configured, control is open: anyone who can reach the port is already on this computer.
- On any other address an operator token is required. It comes from ``--token``,
  ``--token-file PATH``, the environment variable ``ROBOTINO_SLAM_TOKEN``, the config
  file's ``server.token`` or ``server.token_file`` (in that order); when none is given one
  is generated (:func:`secrets.token_urlsafe`) and printed at start. ``--token`` is visible
  to every local user in the process list (``/proc/PID/cmdline``); a token file
  (:func:`read_token_file`, readable by its owner only) or the environment is not.
- A token configured on loopback is enforced too (the operator asked for it).

With a token in force, every mutating REST call, and every read of the map (map,
trajectory, landmarks, exports), needs ``Authorization: Bearer <token>``: no or a
malformed header -> 401 with ``WWW-Authenticate: Bearer``, a wrong token -> 403, both with
a JSON ``{"error": ..., "fields": []}``. Status, parameters and the recordings list stay
open, and so does ``POST /api/session/stop``, as the viewer's Stop: stopping the robot is
never locked. A client (IP address) that sent :data:`MAX_FAILURES` wrong or malformed
tokens within :data:`FAILURE_WINDOW_S` gets 429 with ``Retry-After`` [s] for every
further token attempt until the oldest failure is that old (:class:`FailureThrottle`).

The viewer uses the same :class:`TokenGuard` (``app.state.guard``): while
``guard.required`` its controls that move the robot or change parameters stay locked per
browser client until the text typed into its token field passes ``guard.check(text)``.
Comparisons are constant-time (:func:`hmac.compare_digest`).
"""

from __future__ import annotations

import hmac
import ipaddress
import math
import os
import secrets
import stat
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from fastapi import Request

#: The environment variable that may hold the operator token.
TOKEN_ENV = "ROBOTINO_SLAM_TOKEN"
#: Bytes of randomness in a generated token (its text is ~4/3 as many characters).
TOKEN_BYTES = 24
#: Failed token attempts a client may make within FAILURE_WINDOW_S [s] before 429.
MAX_FAILURES = 10
FAILURE_WINDOW_S = 60.0
#: Clients whose failures are remembered at most (the oldest are forgotten first).
MAX_CLIENTS = 4096


class OperatorAuthError(Exception):
    """A request without the operator token: ``status`` 401 (missing), 403 (wrong) or
    429 (too many failures; ``retry_after_s`` [s] says when to try again)."""

    def __init__(self, status: int, message: str, retry_after_s: int | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.retry_after_s = retry_after_s


class FailureThrottle:
    """Counts failed token attempts per client over a sliding window.

    A client with ``limit`` failures in the last ``window_s`` [s] is blocked until the
    oldest of them is ``window_s`` old: :meth:`retry_after` gives the seconds left (0 when
    not blocked). ``clock`` is monotonic seconds. Thread-safe; at most ``max_clients``
    clients are remembered (the least recently failed are dropped).
    """

    def __init__(
        self,
        limit: int = MAX_FAILURES,
        window_s: float = FAILURE_WINDOW_S,
        clock: Callable[[], float] = time.monotonic,
        max_clients: int = MAX_CLIENTS,
    ) -> None:
        self.limit = limit
        self.window_s = window_s
        self._clock = clock
        self._max_clients = max_clients
        self._failures: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def _recent(self, client: str, now: float) -> deque[float]:
        times = self._failures.get(client, deque())
        while times and now - times[0] >= self.window_s:
            times.popleft()
        return times

    def retry_after(self, client: str) -> float:
        """Seconds until ``client`` may try a token again (0: now)."""
        with self._lock:
            now = self._clock()
            times = self._recent(client, now)
            if len(times) < self.limit:
                return 0.0
            return self.window_s - (now - times[-self.limit])

    def fail(self, client: str) -> None:
        """Count one failed attempt of ``client``."""
        with self._lock:
            now = self._clock()
            times = self._recent(client, now)
            times.append(now)
            self._failures.pop(client, None)
            self._failures[client] = times  # most recent last
            while len(self._failures) > self._max_clients:
                del self._failures[next(iter(self._failures))]


def read_token_file(path: str | os.PathLike[str]) -> str:
    """The operator token in the file at ``path`` (its first line, without the newline).

    Raises ValueError naming the file when it cannot be read, is empty, or can be read
    by other users than its owner (group or other permission bits: ``chmod 600`` it).
    """
    p = Path(path)
    try:
        mode = p.stat().st_mode
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        raise ValueError(f"cannot read token file {p}: {reason}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(
            f"token file {p} is open to other users (mode {stat.filemode(mode)}): "
            f"run 'chmod 600 {p}'"
        )
    token = text.splitlines()[0].strip() if text.strip() else ""
    if not token:
        raise ValueError(f"token file {p} is empty")
    return token


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback IP addresses (127.0.0.0/8, ::1).

    Any other name or address (``0.0.0.0``, a LAN address, a host name) is not loopback:
    it may be reachable from other computers.
    """
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class TokenGuard:
    """The operator token in force (``token`` None: control is open).

    ``check(text)`` is the one test for both front ends; ``authorize(request)`` is the
    REST form of it (``app.state.authorize``, called by every mutating route).
    """

    token: str | None = None
    #: True when the token was generated at start (so it must be printed for the operator).
    generated: bool = False
    throttle: FailureThrottle = field(default_factory=FailureThrottle, compare=False)

    @property
    def required(self) -> bool:
        """Whether controls need the token."""
        return self.token is not None

    def check(self, token: str | None) -> bool:
        """True when ``token`` unlocks control: always when none is required, else only the
        exact token (constant-time over the bytes compared)."""
        if self.token is None:
            return True
        if token is None:
            return False
        return hmac.compare_digest(token.encode("utf-8"), self.token.encode("utf-8"))

    def authorize(self, request: Request) -> None:
        """Raise :class:`OperatorAuthError` unless ``request`` carries the bearer token
        (429 first when its client failed too often, see :class:`FailureThrottle`)."""
        if self.token is None:
            return
        client = request.client.host if request.client else "unknown"
        self._refuse_if_throttled(client)
        try:
            self._check_header(request)
        except OperatorAuthError:
            if request.headers.get("authorization"):  # a token was tried (not just absent)
                self.throttle.fail(client)
            raise

    def try_token(self, client: str, token: str | None) -> bool:
        """:meth:`check` under the same failure throttle as REST (the viewer's unlock field):
        raises :class:`OperatorAuthError` (429) while ``client`` is blocked; a wrong
        non-empty token counts as a failure of ``client``."""
        if self.token is None:
            return True
        self._refuse_if_throttled(client)
        ok = self.check(token)
        if not ok and token:
            self.throttle.fail(client)
        return ok

    def _refuse_if_throttled(self, client: str) -> None:
        wait = self.throttle.retry_after(client)
        if wait > 0:
            raise OperatorAuthError(
                429,
                f"too many wrong operator tokens from {client}: at most "
                f"{self.throttle.limit} per {self.throttle.window_s:g} s; try again later",
                retry_after_s=max(1, math.ceil(wait)),
            )

    def _check_header(self, request: Request) -> None:
        header = request.headers.get("authorization")
        if not header:
            raise OperatorAuthError(
                401,
                "this call moves the robot, changes the session or reads the map: send the "
                "operator token as 'Authorization: Bearer <token>' (printed when the server "
                "started)",
            )
        scheme, _, value = header.partition(" ")
        if scheme.lower() != "bearer" or not value.strip():
            raise OperatorAuthError(
                401, "malformed Authorization header: expected 'Authorization: Bearer <token>'"
            )
        if not self.check(value.strip()):
            raise OperatorAuthError(403, "wrong operator token: nothing was changed")


def operator_guard(
    host: str,
    token: str | None = None,
    environ: Mapping[str, str] | None = None,
) -> TokenGuard:
    """The guard for a server on ``host``: ``token`` (``server.token`` of the config, into
    which ``robotino-slam run`` puts ``--token``, ``--token-file``, ``$ROBOTINO_SLAM_TOKEN``
    or the config's token file, see :func:`server.app.config.load_config`) else
    ``environ[TOKEN_ENV]`` else, off loopback, a newly generated token.

    An empty string counts as no token. Raises ValueError for a token with white space
    (it could not be sent in a header as typed).
    """
    env = os.environ if environ is None else environ
    chosen = token or env.get(TOKEN_ENV) or None
    if chosen is not None:
        if chosen != chosen.strip() or any(c.isspace() for c in chosen):
            raise ValueError("the operator token must not contain white space")
        return TokenGuard(chosen)
    if is_loopback(host):
        return TokenGuard(None)
    return TokenGuard(secrets.token_urlsafe(TOKEN_BYTES), generated=True)
