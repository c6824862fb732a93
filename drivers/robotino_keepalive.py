"""The Robotino drive keep-alive: a child process that re-sends the drive command.

The robot stops when ``/data/omnidrive`` is not re-sent at least every 200 ms. A thread in
the driving program cannot promise that: under CPU load from other Python threads it waits
for the GIL after every blocking call (measured with 3 busy threads: gaps of 230 ms; with 6:
350 ms). So the keep-alive runs as its own small process, started by
:class:`drivers.robotino_rest.RobotinoClient`, with its own ``requests.Session``. It shares
one memory block with its parent (an unlinked temporary file, mmap-ed by both):

- the parent writes the command ``(vx, vy, omega)`` [m/s, m/s, rad/s, robot frame], the
  ``time.monotonic()`` of its last refresh and a stop counter (under a seqlock);
- the child writes its status (ready, connected, last error, the times of its successful
  sends in a ring of :data:`SEND_LOG_LEN`, the last stop counter it delivered).

The child PUTs the effective command (zero once the refresh is older than ``deadman_s``)
on the absolute schedule ``t0 + k * keepalive_s``. A byte on its stdin means "the command
changed: send now"; end of stdin (the parent closed it or died) means "send zero and exit".
After a failed send it retries after 20, 40, 80 ms ... capped at 150 ms while a non-zero
command is live (well inside the robot's 200 ms) and 1 s when idle.

``time.monotonic`` is CLOCK_MONOTONIC, one clock for all processes on Linux, so send times
compare with the parent's and an in-process emulator's. POSIX only (fd passing, select on a
pipe). This file runs as a script in the child and imports only the standard library and
requests.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import os
import select
import struct
import sys
import time
from typing import Any

import requests

#: Number of send times kept in the shared ring.
SEND_LOG_LEN = 4096
#: Retry back-off after failed sends [s]: first delay, cap while driving, cap while idle.
BACKOFF_FIRST_S = 0.02
BACKOFF_CAP_DRIVING_S = 0.15
BACKOFF_CAP_IDLE_S = 1.0
#: A changed command is sent at once, but at most this often [s].
MIN_SEND_GAP_S = 0.02
#: Scheduling the child asks for (each needs CAP_SYS_NICE; without it, it runs as it is):
#: real-time round-robin at this priority, else this nice value.
KEEPALIVE_RT_PRIORITY = 1
KEEPALIVE_NICE = -10
#: Room for the last error message [bytes].
ERROR_LEN = 400

_CMD = struct.Struct("<Qddddq")  # seq, vx, vy, omega, t_refresh, stop_req
_STATUS = struct.Struct(f"<Qqqqqqdq{ERROR_LEN}s")
# seq, ready, connected, n_sends, stop_ack, n_errors, last_send_t, error length, error
_STATUS_OFF = 64
_RING_OFF = _STATUS_OFF + ((_STATUS.size + 7) // 8) * 8
SHARED_SIZE = _RING_OFF + 8 * SEND_LOG_LEN


def snippet(text: str, n: int = 120) -> str:
    """``text`` cut to ``n`` characters."""
    return text if len(text) <= n else text[:n] + "..."


def describe_transport_error(exc: requests.RequestException, timeout_s: float) -> str:
    """A short reason for a failed request: refused, reset, timed out, or the error text."""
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
    return f"connection failed ({type(exc).__name__}: {snippet(str(exc), 200)})"


class SharedBlock:
    """The parent/child memory block; each side writes only its own half (seqlocked)."""

    def __init__(self, fd: int) -> None:
        self.mem = mmap.mmap(fd, SHARED_SIZE)

    def _read(self, st: struct.Struct, off: int) -> tuple[Any, ...]:
        while True:
            s1 = struct.unpack_from("<Q", self.mem, off)[0]
            data = st.unpack_from(self.mem, off)
            s2 = struct.unpack_from("<Q", self.mem, off)[0]
            if s1 == s2 == data[0] and s1 % 2 == 0:
                return data[1:]
            time.sleep(0)

    def _write(self, st: struct.Struct, off: int, values: tuple[Any, ...]) -> None:
        s = struct.unpack_from("<Q", self.mem, off)[0]
        struct.pack_into("<Q", self.mem, off, s + 1)
        st.pack_into(self.mem, off, s + 1, *values)
        struct.pack_into("<Q", self.mem, off, s + 2)

    # parent side
    def write_command(self, cmd: tuple[float, float, float], t: float, stop_req: int) -> None:
        self._write(_CMD, 0, (*cmd, t, stop_req))

    def read_status(self) -> dict[str, Any]:
        ready, connected, n, ack, n_err, last_t, elen, err = self._read(_STATUS, _STATUS_OFF)
        return {
            "ready": bool(ready),
            "connected": bool(connected),
            "n_sends": n,
            "stop_ack": ack,
            "n_errors": n_err,
            "last_send_t": last_t,
            "error": err[:elen].decode("utf-8", "replace"),
        }

    def send_times(self) -> list[float]:
        """The logged send times, oldest first (entries overwritten while reading dropped)."""
        n1 = self.read_status()["n_sends"]
        k = min(n1, SEND_LOG_LEN)
        ring = struct.unpack_from(f"<{SEND_LOG_LEN}d", self.mem, _RING_OFF)
        n2 = self.read_status()["n_sends"]
        first = max(n1 - k, n2 - SEND_LOG_LEN)
        return [ring[i % SEND_LOG_LEN] for i in range(first, n1)]

    # child side
    def read_command(self) -> tuple[tuple[float, float, float], float, int]:
        vx, vy, om, t, stop_req = self._read(_CMD, 0)
        return (vx, vy, om), t, stop_req

    def write_status(self, status: dict[str, Any]) -> None:
        err = status["error"].encode("utf-8")[:ERROR_LEN]
        self._write(
            _STATUS,
            _STATUS_OFF,
            (
                int(status["ready"]),
                int(status["connected"]),
                status["n_sends"],
                status["stop_ack"],
                status["n_errors"],
                status["last_send_t"],
                len(err),
                err,
            ),
        )

    def log_send(self, n: int, t: float) -> None:
        struct.pack_into("<d", self.mem, _RING_OFF + 8 * (n % SEND_LOG_LEN), t)


def raise_priority() -> str:
    """Put the calling thread (and the threads it starts later) ahead of ordinary load, where
    permitted: SCHED_RR at :data:`KEEPALIVE_RT_PRIORITY`, else nice :data:`KEEPALIVE_NICE`.
    Returns ``"rr"``, ``"nice"`` or ``"none"``.

    Real-time is safe here because the callers sleep between short pieces of work; it is
    needed because a nice value alone loses to a browser: run as root, chromium raises its
    display threads to nice -8, and its GPU process then draws a large map on a whole core.
    """
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(KEEPALIVE_RT_PRIORITY))
        return "rr"
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, KEEPALIVE_NICE)
        return "nice"
    return "none"


def run(
    base_url: str,
    sid: str,
    keepalive_s: float,
    deadman_s: float,
    timeout_s: float,
    fd: int,
    parent_pid: int,
) -> None:
    """The child's loop (see the module docstring); returns after the final zero."""
    raise_priority()
    shm = SharedBlock(fd)
    url = base_url + "/data/omnidrive"
    session = requests.Session()
    status: dict[str, Any] = {
        "ready": True,
        "connected": False,
        "n_sends": 0,
        "stop_ack": 0,
        "n_errors": 0,
        "last_send_t": -math.inf,
        "error": "",
    }
    shm.write_status(status)
    stdin = sys.stdin.fileno()
    zero = (0.0, 0.0, 0.0)

    def send(cmd: tuple[float, float, float], stop_req: int) -> bool:
        t = time.monotonic()
        try:
            r = session.put(url, params={"sid": sid}, json=list(cmd), timeout=timeout_s)
            if r.status_code >= 400:
                raise OSError(f"HTTP {r.status_code} {r.reason}: {snippet(r.text)!r}")
        except Exception as e:  # whatever goes wrong, the keep-alive keeps going
            cause = (
                describe_transport_error(e, timeout_s)
                if isinstance(e, requests.RequestException)
                else str(e) or type(e).__name__
            )
            status.update(connected=False, n_errors=status["n_errors"] + 1, error=cause)
            shm.write_status(status)
            return False
        shm.log_send(status["n_sends"], t)
        status.update(
            connected=True, n_sends=status["n_sends"] + 1, stop_ack=stop_req, last_send_t=t
        )
        shm.write_status(status)
        return True

    failures = 0
    next_t = time.monotonic()
    while True:
        raw, t_refresh, stop_req = shm.read_command()
        cmd = raw if time.monotonic() - t_refresh <= deadman_s else zero
        if send(cmd, stop_req):
            failures = 0
            next_t += keepalive_s
        else:
            failures += 1
            cap = BACKOFF_CAP_IDLE_S if cmd == zero else BACKOFF_CAP_DRIVING_S
            next_t = time.monotonic() + min(BACKOFF_FIRST_S * 2 ** (failures - 1), cap)
        now = time.monotonic()
        next_t = max(next_t, now)
        ready, _, _ = select.select([stdin], [], [], next_t - now)
        if ready:
            if not os.read(stdin, 4096) or os.getppid() != parent_pid:
                break
            next_t = max(time.monotonic(), status["last_send_t"] + MIN_SEND_GAP_S)
            time.sleep(max(0.0, next_t - time.monotonic()))
        elif os.getppid() != parent_pid:
            break
    # The parent is gone or closing: leave the robot standing still.
    for _ in range(3):
        if send(zero, shm.read_command()[2]):
            break
        time.sleep(BACKOFF_FIRST_S)


if __name__ == "__main__":
    a = sys.argv[1:]
    run(a[0], a[1], float(a[2]), float(a[3]), float(a[4]), int(a[5]), int(a[6]))
