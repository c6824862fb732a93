"""Operator access control: who may move the robot or change what the pipeline does.

The rule (one place for the REST API and the viewer):

- The server binds ``127.0.0.1`` by default. On a loopback address with no token
  configured, control is open: anyone who can reach the port is already on this computer.
- On any other address an operator token is required. It comes from ``--token``, the
  environment variable ``ROBOTINO_SLAM_TOKEN`` or the config file's ``server.token`` (in
  that order); when none is given one is generated (:func:`secrets.token_urlsafe`) and
  printed at start.
- A token configured on loopback is enforced too (the operator asked for it).

With a token in force, every mutating REST call needs ``Authorization: Bearer <token>``:
no or a malformed header -> 401 with ``WWW-Authenticate: Bearer``, a wrong token -> 403,
both with a JSON ``{"error": ...}``. Reads (status, params, map, trajectory, recordings
list) stay open: watching is never locked.

The viewer uses the same :class:`TokenGuard` (``app.state.guard``): while
``guard.required`` its controls that move the robot or change parameters stay locked per
browser client until the text typed into its token field passes ``guard.check(text)``.
Comparisons are constant-time (:func:`hmac.compare_digest`).
"""

from __future__ import annotations

import hmac
import ipaddress
import os
import secrets
from collections.abc import Mapping
from dataclasses import dataclass

from fastapi import Request

#: The environment variable that may hold the operator token.
TOKEN_ENV = "ROBOTINO_SLAM_TOKEN"
#: Bytes of randomness in a generated token (its text is ~4/3 as many characters).
TOKEN_BYTES = 24


class OperatorAuthError(Exception):
    """A mutating request without the operator token: ``status`` 401 (missing) or 403."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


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
        """Raise :class:`OperatorAuthError` unless ``request`` carries the bearer token."""
        if self.token is None:
            return
        header = request.headers.get("authorization")
        if not header:
            raise OperatorAuthError(
                401,
                "this call moves the robot or changes the session: send the operator token "
                "as 'Authorization: Bearer <token>' (printed when the server started)",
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
    which ``robotino-slam run`` puts ``--token`` or else ``$ROBOTINO_SLAM_TOKEN``) else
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
