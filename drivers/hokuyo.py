"""Hokuyo URG-04LX driver: SCIP 2.0 over a serial port (USB CDC, RS-232 or a pty).

Handshake: ``QT`` (stop anything left streaming), ``SCIP2.0`` (status 00, or 0E when the
device already speaks SCIP 2.0), ``VV``, ``PP``, ``II`` -> :class:`HokuyoInfo`, ``BM``
(00, or 02 when the laser is already on). Then a daemon reader thread either streams with
``MD`` (default) or polls with ``GD`` and delivers :class:`HokuyoScan` objects to a
callback or a bounded queue.

Integrity: every data line's checksum is verified; a scan with one bad line is dropped
and counted (``stats.bad_scans``), never half used. After garbage the reader skips to the
next ``LF LF``-terminated reply that holds a valid echo (``stats.resyncs``). If the device
disappears (OSError / SerialException) or stays silent, the thread reopens the port with
exponential back-off and redoes the handshake (``stats.reconnects``). Every read has a
timeout. :meth:`HokuyoDriver.close` sends ``QT`` (stop, laser off).

Geometry: step ``s`` points at ``(s - AFRT) * 2 pi / ARES`` [rad] in the scan plane,
counter-clockwise positive, 0 straight ahead; ranges [m], NaN for the error codes 0..19.
"""

from __future__ import annotations

import logging
import queue
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import serial

from drivers import scip

log = logging.getLogger(__name__)

DEFAULT_BAUDRATE = 115200
"""USB CDC ignores the rate; an RS-232 URG-04LX starts at 19200."""

_HANDSHAKE_COMMANDS = 6
"""QT, SCIP2.0, VV, PP, II, BM."""
_ECHO = re.compile(
    rb"(SCIP2\.0|VV|PP|II|BM|QT|RS|CR\d\d|TM\d|(GD|GS)\d{10}|(MD|MS)\d{13})(;[\x20-\x7e]*)?"
)


class HokuyoError(RuntimeError):
    """The laser on ``port`` failed; the message names the port and the cause."""

    def __init__(self, port: str, cause: str) -> None:
        super().__init__(f"Hokuyo on {port}: {cause}")
        self.port = port
        self.cause = cause


@dataclass(frozen=True, eq=False)
class HokuyoScan:
    """One scan as the driver delivers it.

    ``host_time_s`` is ``time.monotonic()`` when the reply's last byte was read [s];
    ``timestamp_ms`` the device clock [ms, modulo 2**24]; ``first_step``..``last_step``
    the steps covered. ``ranges_m`` [m] (float64) has NaN for error codes;
    ``angles_rad`` = (step - AFRT) * 2 pi / ARES, the centre step of each cluster.
    """

    host_time_s: float
    timestamp_ms: int
    first_step: int
    last_step: int
    ranges_m: np.ndarray
    angles_rad: np.ndarray


@dataclass(frozen=True)
class HokuyoInfo:
    """What the handshake learned: VV, PP and II replies."""

    version: scip.ScipVersion
    parameters: scip.ScipParameters
    status: scip.ScipStatusInfo


@dataclass(frozen=True)
class HokuyoStats:
    """Counters since the driver was made.

    ``scans`` delivered; ``bad_scans`` dropped for a checksum or structure error;
    ``resyncs`` stretches of garbage or stray replies skipped; ``reconnects`` successful
    re-handshakes after the device was lost; ``dropped`` scans discarded because the queue
    was full; ``callback_errors`` exceptions raised by ``on_scan``.
    """

    scans: int = 0
    bad_scans: int = 0
    resyncs: int = 0
    reconnects: int = 0
    dropped: int = 0
    callback_errors: int = 0


def scan_from_scip(
    raw: scip.ScipScan, parameters: scip.ScipParameters, host_time_s: float
) -> HokuyoScan:
    """Convert a decoded SCIP scan to metres and radians (error codes -> NaN)."""
    mm = raw.ranges_mm.astype(np.float64)
    ranges = np.where(raw.ranges_mm <= scip.ERROR_CODE_MAX, np.nan, mm / 1000.0)
    cluster = max(raw.cluster, 1)
    steps = raw.first_step + cluster * np.arange(mm.size, dtype=np.float64)
    centre = np.minimum(steps + (cluster - 1) / 2.0, (steps + raw.last_step) / 2.0)
    angles = (centre - parameters.afrt) * (2.0 * np.pi / parameters.ares)
    return HokuyoScan(
        host_time_s=host_time_s,
        timestamp_ms=raw.timestamp_ms,
        first_step=raw.first_step,
        last_step=raw.last_step,
        ranges_m=ranges,
        angles_rad=angles,
    )


class _Link:
    """One open serial connection cut into replies; counts the garbage it skips."""

    def __init__(self, port: str, baudrate: int, read_timeout_s: float) -> None:
        self.port = port
        self.resyncs = 0
        self._buffer = b""
        self._read_timeout_s = read_timeout_s
        try:
            self._serial = serial.serial_for_url(
                port, baudrate=baudrate, timeout=read_timeout_s, write_timeout=1.0
            )
        except (OSError, ValueError) as exc:
            raise HokuyoError(port, f"cannot open the port ({exc})") from exc

    def close(self) -> None:
        try:
            self._serial.close()
        except OSError as exc:
            log.debug("closing %s: %s", self.port, exc)

    def write(self, line: bytes) -> None:
        self._serial.write(line + b"\n")
        self._serial.flush()

    def discard_input(self) -> None:
        self._serial.reset_input_buffer()
        self._buffer = b""

    def read_frame(self, deadline: float, stop: threading.Event | None = None) -> bytes | None:
        """The next reply (from a valid echo line to ``LF LF``), or None at the deadline/stop."""
        while True:
            end = self._buffer.find(b"\n\n")
            while end >= 0:
                chunk, self._buffer = self._buffer[: end + 2], self._buffer[end + 2 :]
                frame = self._realign(chunk)
                if frame is not None:
                    return frame
                end = self._buffer.find(b"\n\n")
            now = time.monotonic()
            if now >= deadline or (stop is not None and stop.is_set()):
                return None
            data = self._serial.read(max(1, self._serial.in_waiting))
            self._buffer += data
            if len(self._buffer) > 1 << 16:
                self._buffer = self._buffer[-(1 << 15) :]
                self.resyncs += 1

    def _realign(self, chunk: bytes) -> bytes | None:
        """Cut ``chunk`` to start at its first valid echo line; None if it has none."""
        start = 0
        while start < len(chunk) - 2:
            nl = chunk.index(b"\n", start)
            if _ECHO.fullmatch(chunk[start:nl]):
                if start:
                    self.resyncs += 1
                return chunk[start:]
            start = nl + 1
        self.resyncs += 1
        return None

    def command(self, line: bytes, timeout_s: float) -> bytes:
        """Send ``line`` and return its reply; stale replies to earlier commands (e.g. MD
        scans still in flight) are skipped without counting them as garbage."""
        self.write(line)
        deadline = time.monotonic() + timeout_s
        while True:
            frame = self.read_frame(deadline)
            if frame is None:
                raise HokuyoError(
                    self.port, f"no reply to {line.decode()!r} within {timeout_s:.2f} s"
                )
            if frame.startswith(line + b"\n"):
                return frame


def _handshake(link: _Link, timeout_s: float, deadline: float, sent: list[str]) -> HokuyoInfo:
    """QT, SCIP2.0, VV, PP, II, BM; each command waits at most ``timeout_s`` and ends by
    ``deadline``. ``sent`` collects the commands tried (for error messages)."""

    def ask(line: bytes, accepted: tuple[str, ...] = ("00",)) -> bytes:
        sent.append(line.decode())
        left = deadline - time.monotonic()
        if left <= 0:
            raise HokuyoError(link.port, f"timed out before {line.decode()!r}")
        frame = link.command(line, min(timeout_s, left))
        try:
            reply = scip.split_reply(frame)
        except scip.ScipError as exc:
            raise HokuyoError(link.port, f"malformed reply to {line.decode()!r}: {exc}") from exc
        if reply.status not in accepted:
            raise HokuyoError(link.port, f"{line.decode()!r} answered status {reply.status!r}")
        return frame

    sent.append("QT")
    link.write(b"QT")
    stop_deadline = min(deadline, time.monotonic() + min(timeout_s, 0.3))
    while (frame := link.read_frame(stop_deadline)) is not None and not frame.startswith(b"QT\n"):
        pass
    link.discard_input()
    ask(b"SCIP2.0", ("0", "00", "0E"))
    try:
        version = scip.ScipVersion.from_reply(ask(b"VV"))
        parameters = scip.ScipParameters.from_reply(ask(b"PP"))
        status = scip.ScipStatusInfo.from_reply(ask(b"II"))
    except scip.ScipError as exc:
        raise HokuyoError(link.port, f"malformed identity reply: {exc}") from exc
    ask(b"BM", ("00", "02"))
    return HokuyoInfo(version, parameters, status)


class HokuyoDriver:
    """A URG-04LX on ``port``, delivering :class:`HokuyoScan` from a reader thread.

    ``mode`` "md" streams continuously (MD, one scan per mirror turn); "gd" polls with GD.
    ``first_step``/``last_step`` default to AMIN/AMAX from PP; ``cluster`` groups that many
    neighbouring steps per value. Scans go to ``on_scan`` (called in the reader thread)
    if given, else to a queue read with :meth:`get_scan` (oldest dropped when full).
    ``command_timeout_s`` bounds each handshake reply, ``scan_timeout_s`` the wait for the
    next scan before the device is considered lost; reconnect back-off doubles from
    ``reconnect_min_s`` to ``reconnect_max_s``.
    """

    def __init__(
        self,
        port: str,
        *,
        mode: Literal["md", "gd"] = "md",
        first_step: int | None = None,
        last_step: int | None = None,
        cluster: int = 1,
        baudrate: int = DEFAULT_BAUDRATE,
        on_scan: Callable[[HokuyoScan], None] | None = None,
        queue_size: int = 32,
        command_timeout_s: float = 1.0,
        scan_timeout_s: float = 1.0,
        read_timeout_s: float = 0.1,
        reconnect_min_s: float = 0.1,
        reconnect_max_s: float = 2.0,
    ) -> None:
        if mode not in ("md", "gd"):
            raise HokuyoError(port, f"mode must be 'md' or 'gd', not {mode!r}")
        if not 1 <= cluster <= 99:
            raise HokuyoError(port, f"cluster must be 1..99, not {cluster}")
        self.port = port
        self.mode = mode
        self._first = first_step
        self._last = last_step
        self._cluster = cluster
        self._baudrate = baudrate
        self._on_scan = on_scan
        self._queue: queue.Queue[HokuyoScan] = queue.Queue(maxsize=queue_size)
        self._command_timeout_s = command_timeout_s
        self._scan_timeout_s = scan_timeout_s
        self._read_timeout_s = read_timeout_s
        self._backoff = (reconnect_min_s, reconnect_max_s)
        self._link: _Link | None = None
        self._info: HokuyoInfo | None = None
        self._stats = HokuyoStats()
        self._stats_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.last_error: Exception | None = None

    # ------------------------------------------------------------------ public API

    @property
    def info(self) -> HokuyoInfo | None:
        """The handshake's result (None before :meth:`open`)."""
        return self._info

    @property
    def stats(self) -> HokuyoStats:
        """A snapshot of the counters."""
        with self._stats_lock:
            link_resyncs = self._link.resyncs if self._link is not None else 0
            return replace(self._stats, resyncs=self._stats.resyncs + link_resyncs)

    @property
    def running(self) -> bool:
        """True while the reader thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def open(self) -> HokuyoInfo:
        """Open the port and do the handshake; raises :class:`HokuyoError`."""
        if self._link is None:
            self._connect()
        assert self._info is not None
        return self._info

    def start(self) -> None:
        """Open if needed, then start the reader thread (MD streaming or GD polling)."""
        if self.running:
            return
        self.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"hokuyo {self.port}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the reader thread and send QT; the port stays open."""
        self._stop.set()
        if self._thread is not None:
            # every read in the thread is bounded, a handshake by _HANDSHAKE_COMMANDS timeouts
            self._thread.join(
                timeout=_HANDSHAKE_COMMANDS * self._command_timeout_s + self._scan_timeout_s + 1.0
            )
            self._thread = None
        if self._link is not None:
            self._quit(self._link)

    def close(self) -> None:
        """Stop, send QT (laser off) and close the port."""
        self.stop()
        self._drop_link()

    def get_scan(self, timeout_s: float = 1.0) -> HokuyoScan | None:
        """The oldest queued scan, or None if none arrives within ``timeout_s``."""
        try:
            return self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def __enter__(self) -> HokuyoDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _count(self, **increments: int) -> None:
        with self._stats_lock:
            self._stats = replace(
                self._stats, **{k: getattr(self._stats, k) + v for k, v in increments.items()}
            )

    def _connect(self) -> None:
        link = _Link(self.port, self._baudrate, self._read_timeout_s)
        sent: list[str] = []
        try:
            deadline = time.monotonic() + _HANDSHAKE_COMMANDS * self._command_timeout_s
            info = _handshake(link, self._command_timeout_s, deadline, sent)
        except (OSError, HokuyoError) as exc:
            link.close()
            if isinstance(exc, HokuyoError):
                raise
            raise HokuyoError(self.port, f"handshake failed after {sent}: {exc}") from exc
        p = info.parameters
        first = p.amin if self._first is None else self._first
        last = p.amax if self._last is None else self._last
        if not p.amin <= first <= last <= p.amax:
            link.close()
            raise HokuyoError(
                self.port, f"steps {first}..{last} outside the field {p.amin}..{p.amax}"
            )
        self._request = scip.ScanCommand(
            "MD" if self.mode == "md" else "GD",
            first,
            last,
            self._cluster,
            0 if self.mode == "md" else None,
            0 if self.mode == "md" else None,
        )
        self._info = info
        self._link = link

    def _drop_link(self) -> None:
        if self._link is not None:
            with self._stats_lock:
                self._stats = replace(self._stats, resyncs=self._stats.resyncs + self._link.resyncs)
                link, self._link = self._link, None
            link.close()

    def _quit(self, link: _Link) -> None:
        try:
            link.command(b"QT", min(self._command_timeout_s, 0.5))
        except (OSError, HokuyoError) as exc:
            log.debug("QT on %s: %s", self.port, exc)

    def _run(self) -> None:
        delay = self._backoff[0]
        while not self._stop.is_set():
            if self._link is None:
                try:
                    self._connect()
                except HokuyoError as exc:
                    self.last_error = exc
                    self._stop.wait(delay)
                    delay = min(delay * 2, self._backoff[1])
                    continue
                self._count(reconnects=1)
                delay = self._backoff[0]
            try:
                if self.mode == "md":
                    self._stream()
                else:
                    self._poll()
            except (OSError, HokuyoError) as exc:
                self.last_error = exc
                log.warning("%s: %s; reconnecting", self.port, exc)
                self._drop_link()

    def _stream(self) -> None:
        link = self._link
        assert link is not None
        command = self._request.encode()
        prefix = command[:13]
        link.write(command)
        while not self._stop.is_set():
            frame = link.read_frame(time.monotonic() + self._scan_timeout_s, self._stop)
            if frame is None:
                if self._stop.is_set():
                    return
                raise HokuyoError(self.port, f"no scan within {self._scan_timeout_s} s")
            host_time = time.monotonic()
            if not frame.startswith(prefix):
                self._count(resyncs=1)
                continue
            if frame.startswith(command + b"\n") and not frame.startswith(command + b"\n99"):
                self._check_ack(frame)
                continue
            self._decode(frame, host_time)

    def _check_ack(self, frame: bytes) -> None:
        try:
            reply = scip.split_reply(frame)
        except scip.ScipError:
            self._count(bad_scans=1)
            return
        if reply.status != "00":
            raise HokuyoError(self.port, f"{reply.echo.decode()!r} refused: {reply.status!r}")

    def _poll(self) -> None:
        link = self._link
        assert link is not None
        command = self._request.encode()
        while not self._stop.is_set():
            link.write(command)
            deadline = time.monotonic() + self._scan_timeout_s
            while True:
                frame = link.read_frame(deadline, self._stop)
                if frame is None:
                    if self._stop.is_set():
                        return
                    raise HokuyoError(self.port, f"no reply to GD within {self._scan_timeout_s} s")
                if frame.startswith(command + b"\n"):
                    break
                self._count(resyncs=1)
            self._decode(frame, time.monotonic())

    def _decode(self, frame: bytes, host_time: float) -> None:
        assert self._info is not None
        try:
            raw = scip.parse_scan(frame)
        except scip.ScipStatusError as exc:
            raise HokuyoError(self.port, str(exc)) from exc
        except scip.ScipError as exc:
            log.debug("%s: dropped scan: %s", self.port, exc)
            self._count(bad_scans=1)
            return
        self._deliver(scan_from_scip(raw, self._info.parameters, host_time))

    def _deliver(self, scan: HokuyoScan) -> None:
        self._count(scans=1)
        if self._on_scan is not None:
            try:
                self._on_scan(scan)
            except Exception:
                log.exception("%s: on_scan raised", self.port)
                self._count(callback_errors=1)
            return
        while True:
            try:
                self._queue.put_nowait(scan)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self._count(dropped=1)
                except queue.Empty:
                    pass


def probe_laser(port: str, timeout_s: float = 3.0) -> dict:
    """Handshake and one GD scan of the whole field (AMIN..AMAX, no clustering).

    Returns {"vendor", "product", "firmware", "serial", "dmin_mm", "dmax_mm", "ares",
    "amin", "amax", "afrt", "scan_rpm", "scan": {"first_step", "last_step",
    "timestamp_ms", "ranges_m"}} with ``ranges_m`` in metres and None for error codes.
    Raises :class:`HokuyoError` naming the port and the commands tried if the device does
    not answer within ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    sent: list[str] = []
    link = _Link(port, DEFAULT_BAUDRATE, 0.1)
    try:
        info = _handshake(link, timeout_s, deadline, sent)
        p = info.parameters
        command = scip.ScanCommand("GD", p.amin, p.amax, 1).encode()
        sent.append(command.decode())
        left = deadline - time.monotonic()
        if left <= 0:
            raise HokuyoError(port, "timed out before GD")
        raw = scip.parse_scan(link.command(command, left))
        try:
            link.command(b"QT", min(0.3, max(deadline - time.monotonic(), 0.05)))
        except HokuyoError as exc:
            log.debug("QT after probe on %s: %s", port, exc)
    except HokuyoError as exc:
        raise HokuyoError(port, f"{exc.cause} (tried {', '.join(sent)})") from exc
    except (OSError, scip.ScipError) as exc:
        raise HokuyoError(port, f"{exc} (tried {', '.join(sent)})") from exc
    finally:
        link.close()
    scan = scan_from_scip(raw, p, time.monotonic())
    v = info.version
    return {
        "vendor": v.vendor,
        "product": v.product,
        "firmware": v.firmware,
        "serial": v.serial,
        "dmin_mm": p.dmin_mm,
        "dmax_mm": p.dmax_mm,
        "ares": p.ares,
        "amin": p.amin,
        "amax": p.amax,
        "afrt": p.afrt,
        "scan_rpm": p.scan_rpm,
        "scan": {
            "first_step": scan.first_step,
            "last_step": scan.last_step,
            "timestamp_ms": scan.timestamp_ms,
            "ranges_m": [None if np.isnan(r) else float(r) for r in scan.ranges_m],
        },
    }
