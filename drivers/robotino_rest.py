"""Client for the Robotino REST API (Robotino OS 4+, ``restapid`` on port 80): the real driver.

Reads are plain ``GET`` requests with short timeouts, from the caller's thread. Driving is
a stored command that a keep-alive re-sends, because the robot stops when
``/data/omnidrive`` is not re-sent at least every 200 ms. The keep-alive is a small child
process (:mod:`drivers.robotino_keepalive`), not a thread: a thread waits for the GIL after
every blocking call and misses the 200 ms under CPU load from the rest of the program.
Every request carries ``?sid=<client name>``.

Units and frames (reference: ``docs/reference/robotino-rest-api.md``):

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

import contextlib
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import requests

from drivers import robotino_keepalive
from drivers.robotino_keepalive import SharedBlock, describe_transport_error, snippet

#: Factor from the robot's IR unit to metres.
IR_UNIT_TO_M: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001}

#: The robot stops when omnidrive commands are further apart than this [s].
ROBOT_COMMAND_TIMEOUT_S = 0.2
#: How long :meth:`RobotinoClient.start_keepalive` waits for the child process [s].
KEEPALIVE_START_TIMEOUT_S = 10.0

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
    """A finite JSON number (Python's parser also reads NaN, Infinity and 1e999 as floats:
    those are malformed answers, they must never reach the filter)."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v: Any) -> bool:
    return _is_number(v) and math.isfinite(v) and float(v) == int(v)


class RobotinoClient:
    """One Robotino over its REST API: sensor reads and a kept-alive drive command.

    ``base_url`` e.g. ``http://192.168.0.1``; ``sid`` is sent as ``?sid=`` with every request;
    ``timeout_s`` bounds every read (connect and read timeouts); ``ir_unit`` is the unit the
    robot reports IR distances in (``"m"``, ``"cm"`` or ``"mm"``).

    Driving: :meth:`set_velocity` stores the command; the keep-alive child process
    (started by the first drive call or :meth:`start_keepalive`, so a read-only client never
    touches ``/data/omnidrive``) PUTs it every ``keepalive_s`` on an absolute schedule with
    its own HTTP session. Dead-man: a command not refreshed for ``deadman_s`` is replaced
    by zero, also when this process hangs or dies.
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

        self._cmd_lock = threading.Lock()  # guards the command, the stop counter, the child
        self._cmd: tuple[float, float, float] = _ZERO
        self._stop_req = 0
        self._closed = False
        self._proc: subprocess.Popen[bytes] | None = None
        self._shm_file: Any = None
        self._shm: SharedBlock | None = None
        self._direct_error: RobotinoError | None = None
        # the keep-alive's status and send log as they were when close() ended it
        self._final_status: dict[str, Any] | None = None
        self._final_send_times: list[float] | None = None

    # ------------------------------------------------------------------ HTTP plumbing
    def _session(self) -> requests.Session:
        """This thread's read session (requests sessions are not shared between threads)."""
        if self._closed:
            raise RobotinoError(self.base_url, "client is closed")
        s = getattr(self._local, "session", None)
        if s is None:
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
            raise RobotinoError(url, describe_transport_error(e, timeout_s)) from e
        if r.status_code >= 400:
            raise RobotinoError(url, f"HTTP {r.status_code} {r.reason}: {snippet(r.text)!r}")
        return r

    def _get_json(self, path: str, timeout_s: float | None = None) -> Any:
        t = self.timeout_s if timeout_s is None else timeout_s
        r = self._request(self._session(), "GET", path, t)
        try:
            return r.json()
        except ValueError as e:
            raise RobotinoError(
                self.base_url + path, f"malformed JSON {snippet(r.text)!r} ({e})"
            ) from e

    def _malformed(self, path: str, data: Any, expected: str) -> RobotinoError:
        return RobotinoError(
            self.base_url + path, f"unexpected answer {snippet(repr(data))}: {expected}"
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
        keep-alive sends the command (at once when it changed, then every ``keepalive_s``)
        until it is replaced or goes stale (``deadman_s``). The first call starts the
        keep-alive process, whose first send comes some 0.2-0.5 s later; call
        :meth:`start_keepalive` beforehand to avoid that delay.
        """
        cmd = (float(vx), float(vy), float(omega))
        if not all(math.isfinite(v) for v in cmd):
            raise ValueError(f"velocity must be finite, got {cmd}")
        with self._cmd_lock:
            if self._closed:
                raise RuntimeError("RobotinoClient is closed")
            self._start_child()
            changed = cmd != self._cmd
            self._write_command(cmd)
            if changed:
                self._kick()

    def stop(self) -> bool:
        """Command zero now; True once the robot acknowledged a zero.

        With the keep-alive running the zero goes out through it at once (no later send
        can overtake it) and this waits for the acknowledgement, at most about
        ``timeout_s + 0.2`` s; otherwise one zero is PUT directly. Never raises on network
        errors (the robot stops by itself without commands); see :attr:`last_error`.
        """
        with self._cmd_lock:
            if self._closed:
                return False
            self._cmd = _ZERO
            if self._shm is None:
                return self._put_zero_directly()
            self._stop_req += 1
            req = self._stop_req
            self._write_command(_ZERO)
            self._kick()
        deadline = time.monotonic() + self.timeout_s + 0.2
        while time.monotonic() < deadline:
            if self._status()["stop_ack"] >= req:
                return True
            time.sleep(0.002)
        return False

    def start_keepalive(self, timeout_s: float = KEEPALIVE_START_TIMEOUT_S) -> None:
        """Start the keep-alive process and wait until its first send (a zero) is done.

        Raises :class:`RobotinoError` when it does not start within ``timeout_s``.
        """
        with self._cmd_lock:
            if self._closed:
                raise RuntimeError("RobotinoClient is closed")
            self._start_child()
        deadline = time.monotonic() + timeout_s
        while (st := self._status())["n_sends"] + st["n_errors"] == 0:
            assert self._proc is not None
            if self._proc.poll() is not None or time.monotonic() > deadline:
                raise RobotinoError(
                    self.base_url + "/data/omnidrive",
                    f"keep-alive process did not start (exit code {self._proc.poll()})",
                )
            time.sleep(0.005)

    def _put_zero_directly(self) -> bool:
        try:
            self._request(self._session(), "PUT", "/data/omnidrive", self.timeout_s, [0, 0, 0])
        except RobotinoError as e:
            self._direct_error = e
            return False
        return True

    def _write_command(self, cmd: tuple[float, float, float]) -> None:
        """Store ``cmd`` with the refresh time ``time.monotonic()`` (caller holds the lock)."""
        self._cmd = cmd
        assert self._shm is not None
        self._shm.write_command(cmd, time.monotonic(), self._stop_req)

    def _kick(self) -> None:
        """Ask the child to send now (one byte on its stdin; a full pipe already asks)."""
        assert self._proc is not None and self._proc.stdin is not None
        with contextlib.suppress(BlockingIOError, BrokenPipeError):
            os.write(self._proc.stdin.fileno(), b"k")

    def _start_child(self) -> None:
        """Start the keep-alive process unless it runs (caller holds ``_cmd_lock``).

        A keep-alive that died (killed from outside) is replaced by a new one.
        """
        if self._proc is not None:
            if self._proc.poll() is None:
                return
            assert self._shm is not None and self._proc.stdin is not None
            self._proc.stdin.close()
            self._shm.mem.close()
            self._shm_file.close()
        f = tempfile.TemporaryFile()  # noqa: SIM115 - lives until close()
        f.truncate(robotino_keepalive.SHARED_SIZE)
        shm = SharedBlock(f.fileno())
        shm.write_command(self._cmd, time.monotonic(), self._stop_req)
        args = [self.base_url, self.sid, self.keepalive_s, self.deadman_s, self._ka_timeout_s]
        args += [f.fileno(), os.getpid()]
        self._proc = subprocess.Popen(
            # -P: no script directory on sys.path (the child needs only stdlib + requests)
            [sys.executable, "-P", robotino_keepalive.__file__, *map(str, args)],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            pass_fds=(f.fileno(),),
            # its own session: a Ctrl-C meant for the owner must not kill the keep-alive
            # before the owner has sent zero through it
            start_new_session=True,
        )
        assert self._proc.stdin is not None
        os.set_blocking(self._proc.stdin.fileno(), False)
        self._shm_file, self._shm = f, shm

    def _status(self) -> dict[str, Any]:
        if self._final_status is not None:
            return self._final_status
        if self._shm is None:
            return {"connected": False, "stop_ack": 0, "error": "", "n_sends": 0, "n_errors": 0}
        return self._shm.read_status()

    # ------------------------------------------------------------------ status
    @property
    def connected(self) -> bool:
        """Whether the keep-alive's last omnidrive send reached the robot."""
        return self._status()["connected"]

    @property
    def last_error(self) -> RobotinoError | None:
        """The most recent omnidrive send failure (kept after the link recovers)."""
        st = self._status()
        if st["n_errors"] == 0:
            return self._direct_error
        return RobotinoError(self.base_url + "/data/omnidrive", st["error"])

    @property
    def keepalive_running(self) -> bool:
        """Whether the keep-alive process is alive."""
        return self._proc is not None and self._proc.poll() is None

    def keepalive_send_times(self) -> np.ndarray:
        """``time.monotonic()`` [s] of the keep-alive's last successful omnidrive sends."""
        if self._final_send_times is not None:
            return np.array(self._final_send_times, dtype=float)
        if self._shm is None:
            return np.zeros(0)
        return np.array(self._shm.send_times(), dtype=float)

    def keepalive_intervals(self) -> np.ndarray:
        """Intervals [s] between consecutive successful keep-alive sends."""
        return np.diff(self.keepalive_send_times())

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Stop driving: the keep-alive sends a final zero and exits; close the sessions.

        Waits up to 2 s for the keep-alive (then kills it). Never raises on network errors.
        Idempotent.
        """
        with self._cmd_lock:
            if self._closed:
                return
            self._closed = True
            proc = self._proc
            if proc is not None:
                self._cmd = _ZERO
                self._write_command(_ZERO)
                assert proc.stdin is not None
                proc.stdin.close()  # end of stdin: send zero and exit
        if proc is not None:
            try:
                proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            assert self._shm is not None
            self._final_status = self._shm.read_status()
            self._final_send_times = self._shm.send_times()
            self._shm.mem.close()
            self._shm_file.close()
        with self._sessions_lock:
            sessions, self._sessions = self._sessions, []
        for s in sessions:
            s.close()

    def __enter__(self) -> RobotinoClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


PROBE_PATHS = ("/data/odometry", "/data/distancesensorarray", "/data/bumper")
#: probe_robot makes no new attempt with less time left than this [s].
PROBE_MIN_TRY_S = 0.1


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
    causes: list[str] = []  # every distinct cause is reported, in order
    with RobotinoClient(url, timeout_s=min(timeout_s, 1.0)) as c:

        def remaining() -> float:
            return deadline - time.monotonic()

        while True:
            left = remaining()
            if left <= 0 or (tries and left < PROBE_MIN_TRY_S):  # a hopeless last try
                seen = "; ".join(dict.fromkeys(causes)) or "no time to try"
                raise RobotinoError(
                    c.base_url + PROBE_PATHS[0],
                    f"no answer within {timeout_s:g} s "
                    f"(tried GET {PROBE_PATHS[0]} {tries} times; errors: {seen})",
                ) from last
            tries += 1
            try:
                odo = c.odometry(timeout_s=min(left, 1.0))
                break
            except RobotinoError as e:
                last = e
                causes.append(e.cause)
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
