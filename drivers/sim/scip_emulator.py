"""A Hokuyo URG-04LX that speaks SCIP 2.0 on a pseudo-terminal.

The real driver opens :attr:`ScipEmulator.device_path` exactly as it would open
``/dev/ttyACM0``. The emulator answers, byte for byte as the URG-04LX firmware 3.1.04 of
the recorded session does:

- ``SCIP2.0`` -> status ``0E`` (the device is already in SCIP 2.0);
- ``VV``, ``PP``, ``II`` -> identity, parameters and state (II shows LASR and the clock);
- ``BM`` -> laser on (``00``; ``02`` if already on); ``QT`` -> stop and laser off;
  ``RS`` -> stop, laser off, speed back to default; ``CRnn`` -> ``00``/``01``/``02``/``03``;
- ``GDssssEEEEcc`` / ``GS...`` -> one scan at the next mirror turn; ``10`` while the laser is
  off, ``01``..``05`` for bad parameters;
- ``MDssssEEEEccsnn`` / ``MS...`` -> ``00`` acknowledgement, then one scan every
  (s + 1) turns (100 ms per turn at 600 rpm) echoing the remaining count with status ``99``;
  ``nn = 00`` streams until ``QT``/``RS``; ``06``/``07`` for bad interval/count;
- anything else -> status ``0E``. Garbage never stops the emulator.

Time stamps are the emulator clock in ms modulo 2**24 (or the scan source's own).

Steps inside AMIN..AMAX come from ``scan_source``; steps outside the field (0..AMIN-1 and
AMAX+1..768) read :data:`OUT_OF_FIELD_CODE`. With clustering each group reports its
smallest valid distance (or its first error code when none is valid).

Test hooks: :meth:`ScipEmulator.corrupt_next_scans` breaks one data-line checksum in the
next scans, :meth:`ScipEmulator.inject` writes raw bytes between replies,
:meth:`ScipEmulator.unplug` / :meth:`ScipEmulator.replug` pull and re-insert the cable
(with ``link_path`` the same path then points at the new pseudo-terminal).
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from drivers import scip

URG04LX_VERSION = scip.ScipVersion(
    vendor="Hokuyo Automatic Co.,Ltd.",
    product="SOKUIKI Sensor URG-04LX",
    firmware="3.1.04(02/Aug./2007)",
    protocol="SCIP 2.0",
    serial="H0706400",
)
URG04LX_PARAMETERS = scip.ScipParameters(
    model="URG-04LX(Hokuyo Automatic Co.,Ltd.)",
    dmin_mm=20,
    dmax_mm=5600,
    ares=1024,
    amin=44,
    amax=725,
    afrt=384,
    scan_rpm=600,
)
URG04LX_STATUS = scip.ScipStatusInfo(
    model="URG-04LX(Hokuyo Automatic Co.,Ltd.)",
    laser_on=False,
    scan_speed="Initial(600[rpm])<-Default setting by user",
    measurement_mode="CLASSIC",
    bit_rate="19200[bps]<-Default setting by user",
    time_ms=0,
    sensor_status="Sensor works well.",
)
MAX_STEP = 768
"""Highest step a GD/MD command may name on the URG-04LX."""
OUT_OF_FIELD_CODE = 1
"""Range value the emulator reports for steps outside AMIN..AMAX (an error code)."""
TWO_CHAR_MAX = 64**2 - 1
"""GS/MS write 2 characters per value: longer ranges are clamped to 4095 mm."""
RECEIVED_KEPT = 10_000
"""How many received command lines :attr:`ScipEmulator.received` keeps."""
MAX_LINE = 256
"""Input without LF beyond this many bytes is discarded (as a real device's buffer would)."""

ScanSource = Callable[[], tuple[np.ndarray, int]]

_DEFAULT_SCAN = Path(__file__).with_name("data") / "urg04lx_default_scan.csv"


def default_scan_mm() -> np.ndarray:
    """The fixed scene: the 682 ranges [mm] of a real URG-04LX capture (steps 44..725)."""
    return np.loadtxt(_DEFAULT_SCAN, dtype=np.int64, comments="#")


class ScipEmulator:
    """A URG-04LX on a pseudo-terminal, served by a daemon thread.

    ``scan_source()`` returns ``(ranges_mm, timestamp_ms)`` with one range per step
    AMIN..AMAX (error codes 0..19 allowed); by default the fixed real capture stamped with
    the emulator clock. ``clock_ms()`` is the device clock [ms] (default: ms since
    power-up). ``scan_source`` must not raise and must return AMAX - AMIN + 1
    ranges; otherwise the serving thread stops with that error. ``link_path``, if given, is
    a symlink kept pointing at the current pseudo-terminal so a driver can reopen the same
    path after :meth:`replug`. The clock restarts at 0 on :meth:`replug` (a power cycle).
    """

    def __init__(
        self,
        scan_source: ScanSource | None = None,
        *,
        version: scip.ScipVersion = URG04LX_VERSION,
        parameters: scip.ScipParameters = URG04LX_PARAMETERS,
        status: scip.ScipStatusInfo = URG04LX_STATUS,
        link_path: str | os.PathLike[str] | None = None,
        clock_ms: Callable[[], int] | None = None,
        laser_on: bool = False,
    ) -> None:
        self.version = version
        self.parameters = parameters
        self._status_template = status
        self._link_path = Path(link_path) if link_path is not None else None
        self._custom_clock = clock_ms
        self._scan_source = scan_source
        self._default_scan = default_scan_mm()
        self._initial_laser_on = laser_on
        self._period_s = parameters.scan_period_s
        self._lock = threading.Lock()
        self._received: deque[bytes] = deque(maxlen=RECEIVED_KEPT)
        self._injections: deque[bytes] = deque()
        self._corrupt_pending = 0
        self._master = -1
        self._slave = -1
        self._slave_name = ""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._plug_in()

    # ------------------------------------------------------------------ public API

    @property
    def device_path(self) -> str:
        """The path a driver opens: ``link_path`` if given, else the pty slave's name."""
        return str(self._link_path) if self._link_path is not None else self._slave_name

    @property
    def slave_name(self) -> str:
        """The current pseudo-terminal slave (changes on every :meth:`replug`)."""
        return self._slave_name

    @property
    def received(self) -> list[bytes]:
        """The last :data:`RECEIVED_KEPT` command lines received (without LF), oldest first."""
        with self._lock:
            return list(self._received)

    @property
    def plugged(self) -> bool:
        """True while a pseudo-terminal is open and served."""
        return self._thread is not None

    def corrupt_next_scans(self, n: int = 1) -> None:
        """Break one data-line checksum in each of the next ``n`` scan replies."""
        with self._lock:
            self._corrupt_pending += n

    def inject(self, data: bytes) -> None:
        """Write ``data`` raw onto the line before the next reply (or within ~20 ms)."""
        with self._lock:
            self._injections.append(bytes(data))

    def unplug(self) -> None:
        """Pull the cable: stop serving, close the pty and remove ``link_path``."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1
        if self._link_path is not None:
            with contextlib.suppress(FileNotFoundError):
                self._link_path.unlink()

    def replug(self) -> None:
        """Re-insert the cable: a powered-up device (laser off) on a new pty."""
        if self.plugged:
            self.unplug()
        self._plug_in()

    def close(self) -> None:
        """Stop the thread and close every file descriptor."""
        self.unplug()

    def __enter__(self) -> ScipEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ pty lifecycle

    def _plug_in(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._slave_name = os.ttyname(slave)
        if self._link_path is not None:
            tmp = self._link_path.with_name(self._link_path.name + ".new")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(self._slave_name)
            tmp.replace(self._link_path)
        self._t0 = time.monotonic()
        self._laser_on = self._initial_laser_on
        self._speed = 0
        self._stream: scip.ScanCommand | None = None
        self._stream_remaining = 0
        self._stream_skip = 0
        self._pending_gd: tuple[bytes, scip.ScanCommand, float] | None = None
        self._lines: deque[bytes] = deque()
        self._buffer = b""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="scip-emulator", daemon=True)
        self._thread.start()

    def _clock_ms(self, at: float | None = None) -> int:
        """Device clock [ms]: ``clock_ms()`` if given, else ms since power-up (at ``at``)."""
        if self._custom_clock is not None:
            return int(self._custom_clock())
        return round(((time.monotonic() if at is None else at) - self._t0) * 1000.0)

    def _next_tick(self, now: float) -> float:
        """Monotonic time at which the mirror completes its next turn."""
        k = int((now - self._t0) / self._period_s) + 1
        return self._t0 + k * self._period_s

    def _serve(self) -> None:
        next_scan = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            waits = [0.02]
            if self._stream is not None:
                waits.append(next_scan - now)
            if self._pending_gd is not None:
                waits.append(self._pending_gd[2] - now)
            wait = max(0.0, min(waits))
            try:
                readable, _, _ = select.select([self._master], [], [], wait)
                if readable:
                    self._receive(os.read(self._master, 4096))
            except OSError:
                return
            self._flush_injections()
            now = time.monotonic()
            if self._pending_gd is not None and now >= self._pending_gd[2]:
                echo, request, tick = self._pending_gd
                self._pending_gd = None
                self._write(self._scan_reply(request, echo, tick))
            if self._pending_gd is None:
                started = self._stream
                while self._lines and self._pending_gd is None:
                    self._handle(self._lines.popleft())
                if self._stream is not None and self._stream is not started:
                    next_scan = self._next_tick(time.monotonic())
            if self._stream is not None and time.monotonic() >= next_scan:
                tick = next_scan
                next_scan = self._next_tick(time.monotonic())
                self._stream_tick(tick)

    def _receive(self, data: bytes) -> None:
        self._buffer += data
        *lines, self._buffer = (
            self._buffer.replace(b"\r\n", b"\n").replace(b"\r", b"\n").split(b"\n")
        )
        if len(self._buffer) > MAX_LINE:
            self._buffer = b""
        for line in lines:
            if line:
                with self._lock:
                    self._received.append(line)
                self._lines.append(line)

    def _flush_injections(self) -> None:
        with self._lock:
            pending = list(self._injections)
            self._injections.clear()
        for data in pending:
            self._write(data)

    def _write(self, data: bytes) -> None:
        """Write all of ``data``; drop what the host does not read within 0.2 s."""
        view = memoryview(data)
        deadline = time.monotonic() + 0.2
        while view and time.monotonic() < deadline:
            try:
                view = view[os.write(self._master, view) :]
            except BlockingIOError:
                select.select([], [self._master], [], 0.02)
            except OSError:
                return

    # ------------------------------------------------------------------ commands

    def _handle(self, line: bytes) -> None:
        command, _, _tag = line.partition(b";")
        if command in (b"VV", b"PP", b"II"):
            self._write(self._info_reply(command, line))
        elif command == b"BM":
            self._write(scip.encode_reply(line, "02" if self._laser_on else "00"))
            self._laser_on = True
        elif command in (b"QT", b"RS"):
            self._stream = None
            self._laser_on = False
            if command == b"RS":
                self._speed = 0
            self._write(scip.encode_reply(line, "00"))
        elif command[:2] == b"CR" and len(command) == 4:
            self._write(scip.encode_reply(line, self._change_speed(command[2:])))
        elif command[:2] in (b"GD", b"GS", b"MD", b"MS"):
            self._scan_command(line, command)
        else:
            self._write(scip.encode_reply(line, "0E"))

    def _info_reply(self, command: bytes, echo: bytes) -> bytes:
        if command == b"VV":
            return self.version.to_reply(echo)
        if command == b"PP":
            return self.parameters.to_reply(echo)
        info = replace(self._status_template, laser_on=self._laser_on, time_ms=self._clock_ms())
        return info.to_reply(echo)

    def _change_speed(self, arg: bytes) -> str:
        """CRnn: 00 default speed, 01..10 slower levels, 99 reset to default."""
        if not arg.isdigit():
            return "01"
        level = int(arg)
        if level == 99:
            level = 0
        if level > 10:
            return "02"
        if level == self._speed:
            return "03"
        self._speed = level
        return "00"

    def _validate(self, command: bytes) -> tuple[str, scip.ScanCommand | None]:
        """Status code and request for a GD/GS/MD/MS line (parameters before any ';')."""
        name = command[:2].decode("ascii")
        continuous = name in ("MD", "MS")
        spans = [(2, 6, "01"), (6, 10, "02"), (10, 12, "03")]
        if continuous:
            spans += [(12, 13, "06"), (13, 15, "07")]
        end = spans[-1][1]
        values = []
        for lo, hi, code in spans:
            field = command[lo:hi]
            if len(field) != hi - lo or not field.isdigit() or (hi == end and len(command) > end):
                return code, None
            values.append(int(field))
        first, last, cluster = values[:3]
        if last > MAX_STEP:
            return "04", None
        if last < first:
            return "05", None
        if not continuous and not self._laser_on:
            return "10", None
        interval, count = (values[3], values[4]) if continuous else (None, None)
        return "00", scip.ScanCommand(name, first, last, cluster, interval, count)

    def _scan_command(self, line: bytes, command: bytes) -> None:
        status, request = self._validate(command)
        if request is None:
            self._write(scip.encode_reply(line, status))
            return
        tag = line[len(command) :]
        request = replace(request, tag=tag)
        if request.command in ("GD", "GS"):
            self._pending_gd = (line, request, self._next_tick(time.monotonic()))
            return
        self._write(scip.encode_reply(line, "00"))
        self._laser_on = True
        self._stream = request
        self._stream_remaining = request.count or 0
        self._stream_skip = 0

    def _stream_tick(self, tick: float) -> None:
        request = self._stream
        if request is None:
            return
        if self._stream_skip > 0:
            self._stream_skip -= 1
            return
        self._stream_skip = request.interval or 0
        finite = (request.count or 0) > 0
        if finite:
            self._stream_remaining -= 1
        echoed = replace(request, count=self._stream_remaining if finite else 0)
        self._write(self._scan_reply(echoed, echoed.encode(), tick))
        if finite and self._stream_remaining == 0:
            self._stream = None
            self._laser_on = False

    def _scan_reply(self, request: scip.ScanCommand, echo: bytes, tick: float) -> bytes:
        """The reply for the turn completed at monotonic time ``tick``."""
        if self._scan_source is None:
            ranges, stamp = self._default_scan, self._clock_ms(tick)
        else:
            ranges, stamp = self._scan_source()
        values = self._select_steps(np.asarray(ranges, dtype=np.int64), request)
        if request.width == 2:
            values = np.minimum(values, TWO_CHAR_MAX)
        reply = scip.encode_scan_reply(request, int(stamp), values)
        reply = echo + reply[reply.index(b"\n") :]
        with self._lock:
            corrupt = self._corrupt_pending > 0
            self._corrupt_pending -= int(corrupt)
        return _break_a_checksum(reply) if corrupt else reply

    def _select_steps(self, ranges: np.ndarray, request: scip.ScanCommand) -> np.ndarray:
        p = self.parameters
        if ranges.shape != (p.amax - p.amin + 1,):
            raise ValueError(
                f"scan_source gave {ranges.shape} ranges, expected ({p.amax - p.amin + 1},)"
            )
        full = np.full(MAX_STEP + 1, OUT_OF_FIELD_CODE, dtype=np.int64)
        full[p.amin : p.amax + 1] = ranges
        wanted = full[request.first_step : request.last_step + 1]
        c = max(request.cluster, 1)
        if c == 1:
            return wanted
        groups = np.array_split(wanted, np.arange(c, wanted.size, c))
        return np.array(
            [
                g[g > scip.ERROR_CODE_MAX].min() if (g > scip.ERROR_CODE_MAX).any() else g[0]
                for g in groups
            ],
            dtype=np.int64,
        )


def _break_a_checksum(reply: bytes) -> bytes:
    """Change the checksum of the first range-data line (the fourth line) of ``reply``."""
    lines = reply.split(b"\n")
    bad = lines[3]
    wrong = 0x30 + ((bad[-1] - 0x30 + 1) % 64)
    lines[3] = bad[:-1] + bytes((wrong,))
    return b"\n".join(lines)
