"""Client for the Robotino REST API (Robotino OS 4+, ``restapid`` on port 80): the real driver.

Reads are plain ``GET`` requests with short timeouts; driving is a stored command that a
keep-alive thread re-sends, because the robot stops when ``/data/omnidrive`` is not re-sent
at least every 200 ms. Every request carries ``?sid=<client name>``.

Units and frames (reference: ``/work/shared/reference/robotino-rest-api.md``):

- odometry ``[x, y, phi, vx, vy, omega, seq]``: x, y [m] and phi [rad] in the odometry frame
  (origin where the robot's controller started; no REST call resets it), vx, vy [m/s] and
  omega [rad/s] in the robot frame (x forward, y left, counter-clockwise positive);
- omnidrive ``[vx, vy, omega]``: m/s, m/s, rad/s in the robot frame;
- IR distances: nine sensors, sensor 1 facing +x, then counter-clockwise 40 deg apart; the
  robot's unit is undocumented, so it is the ``ir_unit`` setting and reads are returned in m;
- ``/data/scan0``: metres, radians, seconds; a range of 0 means "no return".

Errors: connection failures, timeouts, HTTP errors and malformed answers all become one
:class:`RobotinoError` naming the URL and the cause. Reads raise it in the caller's thread;
the drive calls (:meth:`RobotinoClient.set_velocity`, :meth:`~RobotinoClient.stop`,
:meth:`~RobotinoClient.close`) never raise it: the keep-alive keeps retrying and reports
:attr:`~RobotinoClient.connected` and :attr:`~RobotinoClient.last_error`.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import requests

#: Factor from the robot's IR unit to metres.
IR_UNIT_TO_M: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}

#: The robot stops when omnidrive commands are further apart than this [s].
ROBOT_COMMAND_TIMEOUT_S = 0.2

#: Keep-alive retry back-off caps [s]: while driving, retries stay well inside the robot's
#: 200 ms command timeout; while idle (zero command) the client backs off further.
BACKOFF_CAP_DRIVING_S = 0.15
BACKOFF_CAP_IDLE_S = 1.0
#: First retry delay after a failed keep-alive send [s]; doubles per consecutive failure.
BACKOFF_FIRST_S = 0.02

#: A changed command is sent at once, but at most this often [s].
MIN_SEND_GAP_S = 0.02

#: How many keep-alive send times are kept for :meth:`RobotinoClient.keepalive_intervals`.
SEND_LOG_LEN = 4096

_ZERO = (0.0, 0.0, 0.0)


class RobotinoError(Exception):
    """A request to the robot failed: ``url`` is the full URL, ``cause`` says why.

    ``cause`` is a short human-readable reason (``"connection refused"``, ``"timed out
    after 0.3 s"``, ``"HTTP 500 Internal Server Error"``, ``"malformed JSON ..."``); the
    underlying exception, if any, is chained as ``__cause__``.
    """

    def __init__(self, url: str, cause: str) -> None:
        super().__init__(f"Robotino request to {url} failed: {cause}")
        self.url = url
        self.cause = cause


@dataclass(frozen=True)
class Odometry:
    """``GET /data/odometry``: pose x, y [m], phi [rad] in the odometry frame; vx, vy [m/s],
    omega [rad/s] in the robot frame; ``seq`` the robot's integer reading counter."""

    x: float
    y: float
    phi: float
    vx: float
    vy: float
    omega: float
    seq: int


@dataclass(frozen=True)
class Power:
    """``GET /data/powermanagement``: battery ``voltage`` [V], ``current`` [A], ``battery_low``.

    The robot's field list is not fully documented: a field it does not send is ``None``;
    ``raw`` is the whole answer.
    """

    voltage: float | None
    current: float | None
    battery_low: bool | None
    raw: dict[str, Any]


@dataclass(frozen=True)
class RestScan:
    """``GET /data/scan0``: one laser scan as the robot's laser daemon reports it.

    Beam i has angle ``angle_min + i * angle_increment`` [rad] in the laser frame and was
    measured ``i * time_increment`` [s] after the scan's first beam; ``scan_time`` [s] is the
    time between scans; ``stamp`` is the robot's time stamp as sent. ``ranges`` [m] holds NaN
    where the robot sent 0 ("no return"); ``intensities`` may be empty.
    """

    seq: int
    stamp: float
    angle_min: float
    angle_max: float
    angle_increment: float
    time_increment: float
    scan_time: float
    range_min: float
    range_max: float
    ranges: np.ndarray
    intensities: np.ndarray


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _is_int(v: Any) -> bool:
    return _is_number(v) and math.isfinite(v) and float(v) == int(v)


def _snippet(text: str, n: int = 120) -> str:
    return text if len(text) <= n else text[:n] + "..."


def _describe_transport_error(exc: requests.RequestException, timeout_s: float) -> str:
    """A short reason for a failed request: refused, reset, timed out, name not found."""
    if isinstance(exc, requests.Timeout):
        return f"timed out after {timeout_s:g} s"
    seen: set[int] = set()
    stack: list[BaseException | None] = [exc]
    while stack:
        e = stack.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, ConnectionRefusedError):
            return "connection refused"
        if isinstance(e, ConnectionResetError):
            return "connection reset by the server"
        if isinstance(e, TimeoutError):
            return f"timed out after {timeout_s:g} s"
        stack.extend([e.__cause__, e.__context__, getattr(e, "reason", None)])
        stack.extend(a for a in e.args if isinstance(a, BaseException))
    return f"connection failed ({type(exc).__name__}: {_snippet(str(exc), 200)})"


class RobotinoClient:
    """One Robotino over its REST API: sensor reads and a kept-alive drive command.

    ``base_url`` e.g. ``http://192.168.0.1``; ``sid`` is sent as ``?sid=`` with every request;
    ``timeout_s`` bounds every read (connect and read timeouts); ``ir_unit`` is the unit the
    robot reports IR distances in (``"m"``, ``"cm"`` or ``"mm"``).

    Driving: :meth:`set_velocity` stores the command; a daemon keep-alive thread (started by
    the first drive call, so a read-only client never touches ``/data/omnidrive``) PUTs it
    every ``keepalive_s`` on an absolute schedule with its own HTTP session, so slow reads
    cannot delay it. Dead-man: a command not refreshed for ``deadman_s`` is replaced by zero.
    """

    def __init__(
        self,
        base_url: str,
        sid: str = "robotino-slam",
        timeout_s: float = 0.3,
        ir_unit: str = "m",
        deadman_s: float = 0.5,
        keepalive_s: float = 0.1,
    ) -> None:
        if ir_unit not in IR_UNIT_TO_M:
            raise ValueError(f"ir_unit must be one of {sorted(IR_UNIT_TO_M)}, got {ir_unit!r}")
        if not timeout_s > 0 or not deadman_s > 0:
            raise ValueError("timeout_s and deadman_s must be > 0")
        if not 0 < keepalive_s < ROBOT_COMMAND_TIMEOUT_S:
            raise ValueError(
                f"keepalive_s must be in (0, {ROBOT_COMMAND_TIMEOUT_S}) s, got {keepalive_s}"
            )
        self.base_url = base_url.rstrip("/")
        self.sid = sid
        self.timeout_s = float(timeout_s)
        self.ir_unit = ir_unit
        self.deadman_s = float(deadman_s)
        self.keepalive_s = float(keepalive_s)
        #: Keep-alive request timeout [s]: one slow send must not outlast the robot's 200 ms.
        self._ka_timeout_s = min(self.timeout_s, 1.5 * self.keepalive_s)

        self._local = threading.local()
        self._sessions: list[requests.Session] = []
        self._sessions_lock = threading.Lock()

        self._cmd_lock = threading.Lock()  # guards _cmd, _cmd_t
        self._cmd: tuple[float, float, float] = _ZERO
        self._cmd_t = -math.inf
        self._drive_lock = threading.Lock()  # serialises omnidrive PUTs (keep-alive vs stop)
        self._wake = threading.Event()
        self._closing = False
        self._closed = False
        self._thread: threading.Thread | None = None
        self._ka_session: requests.Session | None = None
        self._last_send_t = -math.inf
        self._send_times: collections.deque[float] = collections.deque(maxlen=SEND_LOG_LEN)
        self._connected = False
        self._last_error: RobotinoError | None = None

    # ------------------------------------------------------------------ HTTP plumbing
    def _session(self) -> requests.Session:
        """This thread's read session (requests sessions are not shared between threads)."""
        s = getattr(self._local, "session", None)
        if s is None:
            if self._closed:
                raise RobotinoError(self.base_url, "client is closed")
            s = requests.Session()
            self._local.session = s
            with self._sessions_lock:
                self._sessions.append(s)
        return s

    def _request(
        self,
        session: requests.Session,
        method: str,
        path: str,
        timeout_s: float,
        body: Any = None,
    ) -> requests.Response:
        url = self.base_url + path
        try:
            r = session.request(
                method,
                url,
                params={"sid": self.sid},
                json=body,
                timeout=(timeout_s, timeout_s),
            )
        except requests.RequestException as e:
            raise RobotinoError(url, _describe_transport_error(e, timeout_s)) from e
        if r.status_code >= 400:
            raise RobotinoError(url, f"HTTP {r.status_code} {r.reason}: {_snippet(r.text)!r}")
        return r

    def _get_json(self, path: str, timeout_s: float | None = None) -> Any:
        t = self.timeout_s if timeout_s is None else timeout_s
        r = self._request(self._session(), "GET", path, t)
        try:
            return r.json()
        except ValueError as e:
            raise RobotinoError(
                self.base_url + path, f"malformed JSON {_snippet(r.text)!r} ({e})"
            ) from e

    def _malformed(self, path: str, data: Any, expected: str) -> RobotinoError:
        return RobotinoError(
            self.base_url + path, f"unexpected answer {_snippet(repr(data))}: {expected}"
        )

    # ------------------------------------------------------------------ reads
    def odometry(self, timeout_s: float | None = None) -> Odometry:
        """``GET /data/odometry`` -> :class:`Odometry` (m, rad, m/s, rad/s, seq)."""
        path = "/data/odometry"
        d = self._get_json(path, timeout_s)
        if (
            not isinstance(d, list)
            or len(d) < 7
            or not all(_is_number(v) for v in d[:6])
            or not _is_int(d[6])
        ):
            raise self._malformed(path, d, "expected [x, y, phi, vx, vy, omega, seq]")
        x, y, phi, vx, vy, omega = (float(v) for v in d[:6])
        return Odometry(x, y, phi, vx, vy, omega, int(d[6]))

    def distances(self, timeout_s: float | None = None) -> tuple[float, ...]:
        """``GET /data/distancesensorarray`` -> the nine IR distances [m], sensor 1 first."""
        path = "/data/distancesensorarray"
        d = self._get_json(path, timeout_s)
        if not isinstance(d, list) or len(d) != 9 or not all(_is_number(v) for v in d):
            raise self._malformed(path, d, "expected a list of 9 numbers")
        k = IR_UNIT_TO_M[self.ir_unit]
        return tuple(float(v) * k for v in d)

    def bumper(self, timeout_s: float | None = None) -> bool:
        """``GET /data/bumper`` -> True while the bumper is pressed."""
        path = "/data/bumper"
        d = self._get_json(path, timeout_s)
        if not isinstance(d, dict) or not isinstance(d.get("value"), bool):
            raise self._malformed(path, d, 'expected {"value": bool}')
        return d["value"]

    def power(self, timeout_s: float | None = None) -> Power:
        """``GET /data/powermanagement`` -> :class:`Power` (V, A, battery-low flag)."""
        path = "/data/powermanagement"
        d = self._get_json(path, timeout_s)
        if not isinstance(d, dict):
            raise self._malformed(path, d, "expected a JSON object")
        bad = [k for k in ("voltage", "current") if k in d and not _is_number(d[k])]
        if bad or ("batteryLow" in d and not isinstance(d["batteryLow"], bool)):
            raise self._malformed(path, d, "voltage/current must be numbers, batteryLow bool")
        v, c = d.get("voltage"), d.get("current")
        return Power(
            voltage=None if v is None else float(v),
            current=None if c is None else float(c),
            battery_low=d.get("batteryLow"),
            raw=d,
        )

    _SCAN_NUMBERS = (
        "stamp",
        "angle_min",
        "angle_max",
        "angle_increment",
        "time_increment",
        "scan_time",
        "range_min",
        "range_max",
    )

    def scan0(self, timeout_s: float | None = None) -> RestScan:
        """``GET /data/scan0`` -> :class:`RestScan`; ranges [m] with 0 ("no return") as NaN."""
        path = "/data/scan0"
        d = self._get_json(path, timeout_s)
        expected = "expected a scan object (seq, stamp, angle_*, ..., ranges, intensities)"
        if not isinstance(d, dict):
            raise self._malformed(path, d, expected)
        seq = d.get("seq")
        ranges, intens = d.get("ranges"), d.get("intensities", [])
        if (
            not _is_int(seq)
            or not all(_is_number(d.get(k)) for k in self._SCAN_NUMBERS)
            or not isinstance(ranges, list)
            or not isinstance(intens, list)
            or not all(_is_number(v) for v in ranges)
            or not all(_is_number(v) for v in intens)
        ):
            raise self._malformed(path, d, expected)
        r = np.asarray(ranges, dtype=float)
        r[r == 0.0] = np.nan
        return RestScan(
            int(seq),
            *(float(d[k]) for k in self._SCAN_NUMBERS),
            ranges=r,
            intensities=np.asarray(intens, dtype=float),
        )

    # ------------------------------------------------------------------ drive
    def set_velocity(self, vx: float, vy: float, omega: float) -> None:
        """Command vx, vy [m/s], omega [rad/s] (robot frame) and refresh the dead-man.

        Never blocks on the network and never raises a :class:`RobotinoError`: the
        keep-alive thread sends the command (at once when it changed, then every
        ``keepalive_s``) until it is replaced or goes stale (``deadman_s``).
        """
        cmd = (float(vx), float(vy), float(omega))
        if not all(math.isfinite(v) for v in cmd):
            raise ValueError(f"velocity must be finite, got {cmd}")
        if self._closed or self._closing:
            raise RuntimeError("RobotinoClient is closed")
        with self._cmd_lock:
            changed = cmd != self._cmd
            self._cmd, self._cmd_t = cmd, time.monotonic()
        if not self._ensure_keepalive() and changed:
            self._wake.set()

    def stop(self) -> bool:
        """Send zero velocity now and keep sending it; True when the robot acknowledged.

        Never raises on network errors (the robot stops by itself without commands); the
        failure is in :attr:`last_error`.
        """
        with self._cmd_lock:
            self._cmd, self._cmd_t = _ZERO, time.monotonic()
        if self._closed:
            return False
        self._ensure_keepalive()
        ok, _ = self._send_command(self._session(), _ZERO)
        return ok

    def _effective_command(self, now: float) -> tuple[float, float, float]:
        """The stored command, or zero when it is older than ``deadman_s`` (dead-man)."""
        with self._cmd_lock:
            return self._cmd if now - self._cmd_t <= self.deadman_s else _ZERO

    def _send_command(
        self, session: requests.Session, cmd: tuple[float, float, float] | None = None
    ) -> tuple[bool, tuple[float, float, float]]:
        """PUT ``cmd`` (default: the effective command) to /data/omnidrive.

        PUTs are serialised and the effective command is read under the same lock, so a
        keep-alive send can never overtake a :meth:`stop`. Returns (acknowledged, command
        sent); records the outcome and never raises :class:`RobotinoError`.
        """
        with self._drive_lock:
            t = time.monotonic()
            if cmd is None:
                cmd = self._effective_command(t)
            try:
                self._request(session, "PUT", "/data/omnidrive", self._ka_timeout_s, list(cmd))
            except RobotinoError as e:
                self._connected, self._last_error = False, e
                return False, cmd
            self._send_times.append(t)
            self._connected = True
            self._last_send_t = t
            return True, cmd

    def _ensure_keepalive(self) -> bool:
        """Start the keep-alive thread unless it runs; True when it was started now."""
        with self._sessions_lock:
            if self._thread is not None or self._closing:
                return False
            self._ka_session = requests.Session()
            self._thread = threading.Thread(
                target=self._keepalive_loop,
                args=(self._ka_session,),
                name="robotino-keepalive",
                daemon=True,
            )
            self._thread.start()
            return True

    def _keepalive_loop(self, session: requests.Session) -> None:
        """Send the effective command on an absolute schedule ``t0 + k * keepalive_s``.

        After a failed send the next attempt comes after ``BACKOFF_FIRST_S * 2**(n-1)``
        (n consecutive failures), capped at ``BACKOFF_CAP_DRIVING_S`` while a non-zero
        command is live and ``BACKOFF_CAP_IDLE_S`` otherwise. A late wake-up skips the
        missed slots instead of bursting to catch up. A changed command (``_wake``) is sent
        at once, but never sooner than ``MIN_SEND_GAP_S`` after the previous send.
        """
        failures = 0
        next_t = time.monotonic()
        while not self._closing:
            try:
                ok, cmd = self._send_command(session)
            except Exception as e:  # the keep-alive must never die
                self._connected = False
                self._last_error = RobotinoError(
                    self.base_url + "/data/omnidrive", f"keep-alive: {type(e).__name__}: {e}"
                )
                ok, cmd = False, self.command
            if ok:
                failures = 0
                next_t += self.keepalive_s
            else:
                failures += 1
                cap = BACKOFF_CAP_IDLE_S if cmd == _ZERO else BACKOFF_CAP_DRIVING_S
                next_t = time.monotonic() + min(BACKOFF_FIRST_S * 2 ** (failures - 1), cap)
            now = time.monotonic()
            if next_t < now:
                next_t = now
            if self._wake.wait(next_t - now):
                self._wake.clear()
                if self._closing:
                    break
                earliest = self._last_send_t + MIN_SEND_GAP_S
                now = time.monotonic()
                if earliest > now and failures == 0:
                    time.sleep(earliest - now)
                next_t = time.monotonic()

    # ------------------------------------------------------------------ status
    @property
    def connected(self) -> bool:
        """Whether the last omnidrive send (keep-alive or stop) reached the robot."""
        return self._connected

    @property
    def last_error(self) -> RobotinoError | None:
        """The most recent omnidrive send failure (kept after the link recovers)."""
        return self._last_error

    @property
    def command(self) -> tuple[float, float, float]:
        """The command the keep-alive sends now: the stored one, or zero after the dead-man."""
        return self._effective_command(time.monotonic())

    def keepalive_send_times(self) -> np.ndarray:
        """Monotonic times [s] (``time.monotonic``) of the last successful omnidrive sends."""
        return np.array(self._send_times, dtype=float)

    def keepalive_intervals(self) -> np.ndarray:
        """Intervals [s] between consecutive successful omnidrive sends."""
        return np.diff(self.keepalive_send_times())

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Send zero (if this client ever drove), stop the keep-alive, close the sessions.

        Never raises on network errors. Idempotent.
        """
        if self._closed:
            return
        with self._sessions_lock:
            self._closing = True
            thread = self._thread
        if thread is not None:
            self._wake.set()
            thread.join(timeout=2.0)
            with self._cmd_lock:
                self._cmd, self._cmd_t = _ZERO, time.monotonic()
            assert self._ka_session is not None
            self._send_command(self._ka_session, _ZERO)
            self._ka_session.close()
        self._closed = True
        with self._sessions_lock:
            sessions, self._sessions = self._sessions, []
        for s in sessions:
            s.close()

    def __enter__(self) -> RobotinoClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


PROBE_PATHS = ("/data/odometry", "/data/distancesensorarray", "/data/bumper")


def probe_robot(url: str, timeout_s: float = 3.0) -> dict[str, Any]:
    """Check that a Robotino answers at ``url`` without ever moving it (no omnidrive call).

    Retries the odometry read until ``timeout_s`` has passed (a robot may still be booting),
    then reads the IR sensors, the bumper and the battery. Returns::

        {"odometry": {"x", "y", "phi", "vx", "vy", "omega", "seq"},
         "distances_m": [9 floats], "bumper": bool, "battery_voltage": float | None}

    ``battery_voltage`` is None when /data/powermanagement gives no voltage. Raises
    :class:`RobotinoError` naming the URL and what was tried when the robot does not answer
    within ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    tries = 0
    last: RobotinoError | None = None
    with RobotinoClient(url, timeout_s=min(timeout_s, 1.0)) as c:

        def remaining() -> float:
            return deadline - time.monotonic()

        while True:
            left = remaining()
            if left <= 0:
                cause = last.cause if last is not None else "no time to try"
                raise RobotinoError(
                    c.base_url + PROBE_PATHS[0],
                    f"no answer within {timeout_s:g} s "
                    f"(tried GET {PROBE_PATHS[0]} {tries} times; last error: {cause})",
                ) from last
            tries += 1
            try:
                odo = c.odometry(timeout_s=min(left, 1.0))
                break
            except RobotinoError as e:
                last = e
                time.sleep(max(0.0, min(0.2, remaining())))
        try:
            dist = c.distances(timeout_s=max(remaining(), 0.05))
            bump = c.bumper(timeout_s=max(remaining(), 0.05))
        except RobotinoError as e:
            raise RobotinoError(
                e.url, f"robot answered GET {PROBE_PATHS[0]} but then: {e.cause}"
            ) from e
        try:
            voltage = c.power(timeout_s=max(remaining(), 0.05)).voltage
        except RobotinoError:
            voltage = None
    return {
        "odometry": {
            "x": odo.x,
            "y": odo.y,
            "phi": odo.phi,
            "vx": odo.vx,
            "vy": odo.vy,
            "omega": odo.omega,
            "seq": odo.seq,
        },
        "distances_m": list(dist),
        "bumper": bump,
        "battery_voltage": voltage,
    }
