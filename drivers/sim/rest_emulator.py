"""An HTTP server on 127.0.0.1 that behaves like the Robotino REST API, fronting a robot backend.

Endpoints (``docs/reference/robotino-rest-api.md``; any ``?sid=`` is accepted):

=========== ============================ =================================================
method      path                         body / answer
=========== ============================ =================================================
PUT, POST   /data/omnidrive              ``[vx, vy, omega]`` (m/s, m/s, rad/s, robot frame)
GET         /data/odometry               ``[x, y, phi, vx, vy, omega, seq]``
GET         /data/distancesensorarray    ``[d1 .. d9]`` in the emulator's ``ir_unit``
GET         /data/bumper                 ``{"value": bool}``
GET         /data/powermanagement        ``{"voltage": V, "current": A, "batteryLow": bool}``
GET         /data/scan0                  ``{seq, stamp, angle_min, ..., ranges, intensities}``
GET         /cam0                        a small constant JPEG
GET         /data/digitalinputarray      8 booleans
GET         /data/analoginputarray       8 voltages [V]
GET         /data/relaystatus            2 booleans
=========== ============================ =================================================

Malformed omnidrive bodies get ``400 {"error": ...}``, unknown paths ``404``, a known path
with the wrong method ``405``, a backend exception ``500`` (all with a JSON ``error``). A
backend without a laser (``scan0()`` returns None) answers ``/data/scan0`` with 404.

Watchdog: like the robot, the emulator calls ``backend.set_velocity(0, 0, 0)`` when no
omnidrive command has arrived for ``watchdog_s`` (200 ms). The server is a
:class:`http.server.ThreadingHTTPServer` speaking HTTP/1.1 keep-alive with TCP_NODELAY (one
handler thread per client connection, so a slow read never delays another connection's
commands); it runs in daemon threads that :meth:`RestEmulator.close` joins.
"""

from __future__ import annotations

import base64
import collections
import contextlib
import json
import math
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Protocol
from urllib.parse import urlsplit

import numpy as np

#: Without a new omnidrive command for this long [s] the robot stops.
WATCHDOG_S = 0.2

#: Unit factors from metres to what the emulator sends as IR distances.
M_TO_IR_UNIT: dict[str, float] = {"m": 1.0, "cm": 100.0, "mm": 1000.0}

#: A 32x24 colour-gradient baseline JPEG (355 bytes), the camera's constant picture.
CAM0_JPEG = base64.b64decode(
    "/9j/4AAQSkZJRgABAQAAAQABAAD/2wBDAA0JCgsKCA0LCgsODg0PEyAVExISEyccHhcgLikxMC4pLSwzOko+"
    "MzZGNywtQFdBRkxOUlNSMj5aYVpQYEpRUk//2wBDAQ4ODhMREyYVFSZPNS01T09PT09PT09PT09PT09PT09P"
    "T09PT09PT09PT09PT09PT09PT09PT09PT09PT09PT0//wAARCAAYACADASIAAhEBAxEB/8QAGAABAQEBAQAA"
    "AAAAAAAAAAAABAAFAwb/xAAXEAADAQAAAAAAAAAAAAAAAAAAAwRh/8QAGAEAAgMAAAAAAAAAAAAAAAAABAYD"
    "BQf/xAAXEQADAQAAAAAAAAAAAAAAAAAAAgQD/9oADAMBAAIRAxEAPwDxapMGKkw0VSYMVJhY6UkEtZnKkwWq"
    "TDRVJgxUmAWlIyy1nFUmDFSYRATuxnUujC1SYMVJhEB6OwyS6Mf/2Q=="
)

#: The robot's I/O: 8 digital inputs, 8 analog inputs [V], 2 relays.
DIGITAL_INPUTS = [False] * 8
ANALOG_INPUTS = [0.0] * 8
RELAYS = [False, False]


class RobotBackend(Protocol):
    """The robot behind the emulator. SI units, robot frame (x forward, y left, CCW).

    - ``set_velocity(vx, vy, omega)``: the commanded velocity [m/s, m/s, rad/s];
    - ``odometry()``: ``(x, y, phi, vx, vy, omega, seq)`` as the robot reports it;
    - ``distances()``: the nine IR distances [m], sensor 1 forward, then CCW 40 deg apart;
    - ``bumper()``: True while pressed;
    - ``power()``: the /data/powermanagement object (``voltage`` [V], ``current`` [A],
      ``batteryLow``, ...);
    - ``scan0()``: the /data/scan0 object (ranges [m], 0 = no return), or None without laser.

    The emulator calls these from its handler and watchdog threads: they must be
    thread-safe. Calls to ``set_velocity`` are serialised by the emulator.
    """

    def set_velocity(self, vx: float, vy: float, omega: float) -> None: ...

    def odometry(self) -> tuple[float, float, float, float, float, float, int]: ...

    def distances(self) -> tuple[float, ...]: ...

    def bumper(self) -> bool: ...

    def power(self) -> dict[str, Any]: ...

    def scan0(self) -> dict[str, Any] | None: ...


@dataclass(frozen=True)
class ReceivedCommand:
    """An omnidrive command as it arrived: ``t`` [s, time.monotonic], vx, vy, omega, method."""

    t: float
    vx: float
    vy: float
    omega: float
    method: str


class _HttpError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def _json_default(o: Any) -> Any:
    """Let backends hand over numpy arrays and scalars."""
    if isinstance(o, np.ndarray | np.generic):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def _parse_omnidrive(body: bytes) -> tuple[float, float, float]:
    """``[vx, vy, omega]`` -> floats, or a 400 naming what is wrong."""
    try:
        d = json.loads(body)
    except (ValueError, UnicodeDecodeError) as e:
        raise _HttpError(400, f"body is not JSON: {e}") from e
    if (
        not isinstance(d, list)
        or len(d) != 3
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in d)
        or not all(math.isfinite(v) for v in d)
    ):
        raise _HttpError(400, f"expected [vx, vy, omega] (3 finite numbers), got {d!r:.100}")
    return float(d[0]), float(d[1]), float(d[2])


class _Server(ThreadingHTTPServer):
    """ThreadingHTTPServer that tracks its connections so close() can end them."""

    daemon_threads = True
    block_on_close = True  # server_close() joins the (daemon) handler threads

    def __init__(self, addr: tuple[str, int], emulator: RestEmulator) -> None:
        self.emulator = emulator
        self.connections: set[socket.socket] = set()
        self.connections_lock = threading.Lock()
        super().__init__(addr, _Handler)

    def process_request(self, request: Any, client_address: Any) -> None:
        with self.connections_lock:
            self.connections.add(request)
        super().process_request(request, client_address)

    def shutdown_request(self, request: Any) -> None:
        with self.connections_lock:
            self.connections.discard(request)
        super().shutdown_request(request)

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A client that hung up mid-answer (e.g. after its timeout) is not an error."""
        exc = sys.exc_info()[1]
        if not isinstance(exc, ConnectionError):
            super().handle_error(request, client_address)

    def end_connections(self) -> None:
        with self.connections_lock:
            conns = list(self.connections)
        for c in conns:
            with contextlib.suppress(OSError):  # already closed by the peer
                c.shutdown(socket.SHUT_RDWR)


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    disable_nagle_algorithm = True
    server: _Server

    def log_message(self, format: str, *args: Any) -> None:
        """Silent: the emulator runs inside tests and the simulator."""

    def _send(self, status: int, body: bytes, content_type: str = "application/json") -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def _read_body(self) -> bytes:
        n = self.headers.get("Content-Length")
        if n is None:
            if self.headers.get("Transfer-Encoding"):
                self.close_connection = True
                raise _HttpError(411, "send the body with a Content-Length")
            return b""
        try:
            length = int(n)
        except ValueError:
            self.close_connection = True
            raise _HttpError(400, f"bad Content-Length {n!r}") from None
        if not 0 <= length <= 1 << 20:
            self.close_connection = True
            raise _HttpError(413 if length > 0 else 400, f"bad Content-Length {length}")
        return self.rfile.read(length)

    def _dispatch(self, method: str) -> None:
        emu = self.server.emulator
        path = urlsplit(self.path).path
        try:
            body = self._read_body()
            routes = emu.routes.get(path)
            if routes is None:
                raise _HttpError(404, f"no such resource {path}")
            fn = routes.get(method)
            if fn is None:
                raise _HttpError(405, f"{method} not allowed on {path}; use {sorted(routes)}")
            status, payload, ctype = fn(method, body)
        except _HttpError as e:
            status, payload, ctype = e.status, _error_json(e.message), "application/json"
        except Exception as e:  # a backend failure is the robot's 500, not a dead server
            status, ctype = 500, "application/json"
            payload = _error_json(f"backend error: {type(e).__name__}: {e}")
        self._send(status, payload, ctype)

    def do_GET(self) -> None:
        self._dispatch("GET")

    def do_PUT(self) -> None:
        self._dispatch("PUT")

    def do_POST(self) -> None:
        self._dispatch("POST")

    def do_DELETE(self) -> None:
        self._dispatch("DELETE")

    def do_PATCH(self) -> None:
        self._dispatch("PATCH")


def _error_json(message: str) -> bytes:
    return json.dumps({"error": message}).encode()


Route = Callable[[str, bytes], tuple[int, bytes, str]]


class RestEmulator:
    """The Robotino REST API on ``http://127.0.0.1:<port>`` for ``backend``.

    ``port=0`` picks a free port; :attr:`url` is the base URL once started. ``ir_unit`` is
    the unit the IR distances are served in (the backend gives metres). ``watchdog_s`` is
    the command timeout after which the backend is told to stop (counted in
    :attr:`watchdog_stops`). Every omnidrive command is logged with its arrival time
    (:meth:`received_commands`, last ``log_len``) and answered ``200 {}``.
    """

    def __init__(
        self,
        backend: RobotBackend,
        port: int = 0,
        *,
        host: str = "127.0.0.1",
        ir_unit: str = "m",
        watchdog_s: float = WATCHDOG_S,
        log_len: int = 100_000,
    ) -> None:
        if ir_unit not in M_TO_IR_UNIT:
            raise ValueError(f"ir_unit must be one of {sorted(M_TO_IR_UNIT)}, got {ir_unit!r}")
        if not watchdog_s > 0:
            raise ValueError(f"watchdog_s must be > 0, got {watchdog_s}")
        self.backend = backend
        self.host = host
        self.port = port
        self.ir_unit = ir_unit
        self.watchdog_s = float(watchdog_s)
        self._log: collections.deque[ReceivedCommand] = collections.deque(maxlen=log_len)
        self._drive_lock = threading.Lock()  # serialises backend.set_velocity
        self._last_cmd_t = -math.inf
        self._armed = threading.Event()  # a command arrived since the watchdog last fired
        self._closing = threading.Event()
        self._server: _Server | None = None
        self._threads: list[threading.Thread] = []
        self.watchdog_stops = 0
        json_get = self._json_get
        self.routes: dict[str, dict[str, Route]] = {
            "/data/omnidrive": {"PUT": self._omnidrive, "POST": self._omnidrive},
            "/data/odometry": {"GET": json_get(self._odometry)},
            "/data/distancesensorarray": {"GET": json_get(self._distances)},
            "/data/bumper": {"GET": json_get(lambda: {"value": bool(backend.bumper())})},
            "/data/powermanagement": {"GET": json_get(backend.power)},
            "/data/scan0": {"GET": json_get(self._scan0)},
            "/data/digitalinputarray": {"GET": json_get(lambda: DIGITAL_INPUTS)},
            "/data/analoginputarray": {"GET": json_get(lambda: ANALOG_INPUTS)},
            "/data/relaystatus": {"GET": json_get(lambda: RELAYS)},
            "/cam0": {"GET": lambda m, b: (200, CAM0_JPEG, "image/jpeg")},
        }

    # ------------------------------------------------------------------ endpoints
    @staticmethod
    def _json_get(produce: Callable[[], Any]) -> Route:
        def route(method: str, body: bytes) -> tuple[int, bytes, str]:
            data = json.dumps(produce(), default=_json_default, allow_nan=False)
            return 200, data.encode(), "application/json"

        return route

    def _omnidrive(self, method: str, body: bytes) -> tuple[int, bytes, str]:
        vx, vy, omega = _parse_omnidrive(body)
        with self._drive_lock:
            t = time.monotonic()
            self._log.append(ReceivedCommand(t, vx, vy, omega, method))
            self._last_cmd_t = t
            self.backend.set_velocity(vx, vy, omega)
            self._armed.set()
        return 200, b"{}", "application/json"

    def _odometry(self) -> list[float | int]:
        o = self.backend.odometry()
        return [float(v) for v in o[:6]] + [int(o[6])]

    def _distances(self) -> list[float]:
        k = M_TO_IR_UNIT[self.ir_unit]
        return [float(d) * k for d in self.backend.distances()]

    def _scan0(self) -> dict[str, Any]:
        scan = self.backend.scan0()
        if scan is None:
            raise _HttpError(404, "no laser scanner on scan0")
        ranges = np.nan_to_num(np.asarray(scan["ranges"], dtype=float), nan=0.0, posinf=0.0)
        return {**scan, "ranges": ranges}

    # ------------------------------------------------------------------ watchdog
    def _watchdog_loop(self) -> None:
        """Stop the backend once no command arrived for ``watchdog_s``."""
        while not self._closing.is_set():
            if not self._armed.wait(0.5):
                continue
            with self._drive_lock:
                remaining = self._last_cmd_t + self.watchdog_s - time.monotonic()
                if remaining <= 0:
                    self.backend.set_velocity(0.0, 0.0, 0.0)
                    self._armed.clear()
                    self.watchdog_stops += 1
                    continue
            self._closing.wait(remaining)

    # ------------------------------------------------------------------ lifetime
    def start(self) -> RestEmulator:
        """Bind, serve and watch in daemon threads; returns self."""
        if self._server is not None:
            raise RuntimeError("emulator already started")
        self._closing.clear()
        self._server = _Server((self.host, self.port), self)
        self.port = self._server.server_address[1]
        self._threads = [
            threading.Thread(
                target=self._server.serve_forever,
                kwargs={"poll_interval": 0.05},
                name="rest-emulator-http",
                daemon=True,
            ),
            threading.Thread(
                target=self._watchdog_loop, name="rest-emulator-watchdog", daemon=True
            ),
        ]
        for t in self._threads:
            t.start()
        return self

    @property
    def url(self) -> str:
        """Base URL, e.g. ``http://127.0.0.1:54321`` (the port is known once started)."""
        if self._server is None:
            raise RuntimeError("emulator not started")
        return f"http://{self.host}:{self.port}"

    def received_commands(self) -> list[ReceivedCommand]:
        """The omnidrive commands received so far, oldest first."""
        with self._drive_lock:
            return list(self._log)

    def close(self) -> None:
        """Stop serving, end open connections, join every thread. Idempotent.

        The port is freed and may be reused by a new emulator (SO_REUSEADDR).
        """
        server, self._server = self._server, None
        if server is None:
            return
        self._closing.set()
        self._armed.set()
        server.shutdown()
        server.end_connections()
        server.server_close()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []

    def __enter__(self) -> RestEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
