"""A NorthStar 2 detector on a pseudo-terminal, speaking the real serial protocol.

The emulator owns a pty pair (``os.openpty``, slave in raw mode); the driver opens
``device_path`` (the slave) exactly as it would open the FTDI port. A daemon thread:

* decodes host frames (:class:`drivers.ns2_protocol.FrameDecoder`) and answers
  GET_PARAMS with ``RESPONSE{requested values..., STATUS}`` and SET_PARAMS with
  ``RESPONSE{STATUS}`` (status 0 = ok, 1 = a tag it does not know);
* while auto report is on (the power-up state; SET_PARAMS{REPORT_AUTO 01} turns it on, an
  empty or 00 REPORT_AUTO off) sends ``REPORT{MEAS_SPOT_POSITION}`` every 0.1 s with one
  spot for each configured SPOT_ID.

Each report asks ``measure()`` for a :class:`NorthStarMeasurement`. With a fix, the two
spots of the measurement's room are placed with :func:`spots_for_pose` so that
:func:`pose_from_spots` at ``ceiling_m`` gives back (x, y, theta) up to int16 quantization,
and carry the measurement's magnitudes; every other spot reads magnitude 0. A pose beyond
the detector's [-1, 1] field is pulled in radially to the edge of the field (the real
sensor saturates too). Without a fix (``None``, ``ok=False`` or a non-finite pose) all
magnitudes are 0, under the daemon's threshold of 200. SET_PARAMS of more than
MAX_NUMBER_SPOTS (10) spots is refused with STATUS 1.

With ``baudrate`` set, the emulator only understands the host (and only reports) while
the pty's termios speed, which the host sets through pyserial, equals it: on a pty the
speed carries no meaning, but the driver's baud search is exercised for real.

Fault hooks for tests: :meth:`corrupt_next_frame`, :meth:`send_garbage`,
:meth:`set_silent`, :meth:`fail_next_status`.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import struct
import termios
import threading
import time
import tty
from collections.abc import Callable

from drivers.ns2_protocol import (
    DAEMON_SPOT_IDS,
    DATE_TIME,
    GET_PARAMS,
    HEAD,
    HW_VERSION,
    MAX_NUMBER_SPOTS,
    NUMBER_RECEPTORS,
    NUMBER_SPOTS,
    PROTOCOL_VERSION,
    RANGE,
    REPORT,
    REPORT_AUTO,
    REPORT_PRE_SCALER,
    RESPONSE,
    ROOM_SPOT_IDS,
    SAMPLE_PERIOD,
    SERIAL_BAUDRATE,
    SERIAL_NUMBER,
    SET_PARAMS,
    SPOT_ID,
    SW_VERSION,
    FrameDecoder,
    NorthStarError,
    Spot,
    Tlv,
    ascii_tlv,
    ceiling_k,
    checksum,
    container,
    decode_spot_ids,
    decode_tlvs,
    encode_tlvs,
    escape,
    spot_id_tlv,
    spot_position_tlv,
    spots_for_pose,
    status_tlv,
    u8,
    u16,
    u32,
)
from drivers.sim.northstar_model import NorthStarMeasurement

REPORT_PERIOD_S = 0.1
SPOT_SEPARATION = 0.1
"""Distance between the two spots of a pair in detector units."""
DEFAULT_MEASUREMENT = NorthStarMeasurement(0.3, 0.5, -0.2, 2, (3000, 2900), 3, True)
"""What the emulator reports until a ``measure`` callable is given."""
HARDWARE = "NS2 emulator hw 1"
SOFTWARE = "robotino-slam ns2 emulator 1.0"


class NorthStarEmulator:
    """A NorthStar 2 on a pty; ``device_path`` is the port for the driver."""

    def __init__(
        self,
        measure: Callable[[], NorthStarMeasurement | None] | None = None,
        ceiling_m: float = 2.8,
        baudrate: int | None = None,
    ) -> None:
        ceiling_k(ceiling_m)  # validates
        self.ceiling_m = ceiling_m
        self.baudrate = baudrate
        self._speed = getattr(termios, f"B{baudrate}") if baudrate is not None else None
        self._measure = measure if measure is not None else (lambda: DEFAULT_MEASUREMENT)
        self._lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._decoder = FrameDecoder()
        self._requests: list[tuple[Tlv, ...]] = []
        self._silent = False
        self._corrupt_next = False
        self._status_failures = 0
        self.auto_report = True
        self.max_spots = 10
        self.params: dict[int, Tlv] = {
            HW_VERSION: ascii_tlv(HW_VERSION, HARDWARE),
            SW_VERSION: ascii_tlv(SW_VERSION, SOFTWARE),
            PROTOCOL_VERSION: u8(PROTOCOL_VERSION, 2),
            DATE_TIME: ascii_tlv(DATE_TIME, "Dec 14 2026 12:00:00"),
            NUMBER_RECEPTORS: u8(NUMBER_RECEPTORS, 1),
            MAX_NUMBER_SPOTS: u8(MAX_NUMBER_SPOTS, self.max_spots),
            SERIAL_NUMBER: Tlv(SERIAL_NUMBER, bytes.fromhex("0052534c414d")),
            REPORT_PRE_SCALER: u8(REPORT_PRE_SCALER, 1),
            RANGE: u8(RANGE, 0),
            SAMPLE_PERIOD: u16(SAMPLE_PERIOD, int(REPORT_PERIOD_S * 1000)),
            SERIAL_BAUDRATE: u32(SERIAL_BAUDRATE, 115200),
            NUMBER_SPOTS: u8(NUMBER_SPOTS, len(DAEMON_SPOT_IDS)),
            SPOT_ID: spot_id_tlv(DAEMON_SPOT_IDS),
        }
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.device_path = os.ttyname(self._slave)
        self._thread = threading.Thread(target=self._run, name="ns2-emulator", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ control

    def set_measure(self, measure: Callable[[], NorthStarMeasurement | None]) -> None:
        """Replace the source of measurements (e.g. the simulator's sensor model)."""
        with self._lock:
            self._measure = measure

    def requests(self) -> list[tuple[Tlv, ...]]:
        """Every host request decoded so far, oldest first."""
        with self._lock:
            return list(self._requests)

    @property
    def bad_frames(self) -> int:
        """Host frames the emulator dropped as malformed."""
        return self._decoder.stats.bad_frames

    def corrupt_next_frame(self) -> None:
        """Send the next frame with a wrong checksum."""
        with self._lock:
            self._corrupt_next = True

    def send_garbage(self, data: bytes) -> None:
        """Write raw bytes to the host now, outside any frame."""
        self._write(data)

    def set_silent(self, silent: bool) -> None:
        """While silent the emulator reads and drops requests and sends nothing."""
        with self._lock:
            self._silent = silent

    def fail_next_status(self, n: int) -> None:
        """Answer the next ``n`` SET_PARAMS with STATUS 1 (failure)."""
        with self._lock:
            self._status_failures = n

    def close(self) -> None:
        """Stop the thread and close the pty (the device vanishes for the host)."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> NorthStarEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ thread

    def _run(self) -> None:
        next_report = time.monotonic()
        while not self._stop.is_set():
            timeout = max(0.0, min(0.02, next_report - time.monotonic()))
            try:
                ready, _, _ = select.select([self._master], [], [], timeout)
            except (OSError, ValueError):
                return
            if ready:
                try:
                    data = os.read(self._master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:  # no host has the slave open (EIO): keep waiting
                    data = b""
                    time.sleep(0.01)
                if self._speed_matches():
                    for body in self._decoder.feed(data):
                        self._handle(body)
            now = time.monotonic()
            if now >= next_report:
                next_report = now + REPORT_PERIOD_S
                with self._lock:
                    send = self.auto_report and not self._silent
                send = send and self._speed_matches()
                if send:
                    self._send_frame(self._report_body())

    def _speed_matches(self) -> bool:
        """Whether the host set the pty to the emulated device's speed (always if None)."""
        if self._speed is None:
            return True
        try:
            attrs = termios.tcgetattr(self._slave)
        except termios.error:
            return False
        return attrs[4] == self._speed and attrs[5] == self._speed

    def _handle(self, body: bytes) -> None:
        try:
            tlvs = decode_tlvs(body)
        except NorthStarError:
            return
        with self._lock:
            self._requests.append(tlvs)
            if self._silent:
                return
        for t in tlvs:
            if t.tag == GET_PARAMS:
                self._send_frame(encode_tlvs([self._get(t)]))
            elif t.tag == SET_PARAMS:
                self._send_frame(encode_tlvs([self._set(t)]))

    def _get(self, req: Tlv) -> Tlv:
        values = [self.params[c.tag] for c in req.children if c.tag in self.params]
        known = len(values) == len(req.children)
        return container(RESPONSE, *values, status_tlv(0 if known else 1))

    def _set(self, req: Tlv) -> Tlv:
        with self._lock:
            if self._status_failures > 0:
                self._status_failures -= 1
                return container(RESPONSE, status_tlv(1))
        status = 0
        for c in req.children:
            if c.tag == REPORT_AUTO:
                with self._lock:
                    self.auto_report = bool(c.value) and c.value[0] != 0
            elif c.tag == SPOT_ID:
                try:
                    ok = 0 < len(decode_spot_ids(c)) <= self.max_spots
                except NorthStarError:
                    ok = False
                if ok:
                    self.params[SPOT_ID] = c
                else:
                    status = 1
            elif c.tag == NUMBER_SPOTS:
                if len(c.value) == 1 and 0 < c.value[0] <= self.max_spots:
                    self.params[NUMBER_SPOTS] = c
                else:
                    status = 1
            elif c.tag in self.params and c.tag not in (HW_VERSION, SW_VERSION, SERIAL_NUMBER):
                self.params[c.tag] = c
            else:
                status = 1
        return container(RESPONSE, status_tlv(status))

    def _report_body(self) -> bytes:
        with self._lock:
            measure = self._measure
        m = measure()
        ids = decode_spot_ids(self.params[SPOT_ID])[: self.params[NUMBER_SPOTS].value[0]]
        placed: dict[int, Spot] = {}
        fix = m is not None and m.ok and m.room in ROOM_SPOT_IDS
        if m is not None and fix and all(math.isfinite(v) for v in (m.x, m.y, m.theta)):
            x0, y0, x1, y1 = self._spot_pair(m.x, m.y, m.theta)
            id0, id1 = ROOM_SPOT_IDS[m.room]
            placed[id0] = Spot(id0, x0, y0, m.magnitudes[0])
            placed[id1] = Spot(id1, x1, y1, m.magnitudes[1])
        spots = [placed.get(i, Spot(i, 0.0, 0.0, 0)) for i in ids]
        return encode_tlvs([container(REPORT, spot_position_tlv(spots))])

    def _spot_pair(self, x: float, y: float, theta: float) -> tuple[float, float, float, float]:
        r_max = (1.0 - SPOT_SEPARATION / 2) / ceiling_k(self.ceiling_m)
        r = math.hypot(x, y)
        if r > r_max:
            x, y = x * r_max / r, y * r_max / r
        return spots_for_pose(x, y, theta, self.ceiling_m, SPOT_SEPARATION)

    def _send_frame(self, body: bytes) -> None:
        cks = checksum(body)
        with self._lock:
            if self._corrupt_next:
                self._corrupt_next = False
                cks ^= 0x0101
        raw = struct.pack("<H", len(body)) + body + struct.pack("<H", cks)
        self._write(bytes([HEAD]) + escape(raw))

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        with self._write_lock:
            while view:
                try:
                    n = os.write(self._master, view)
                except OSError:  # buffer full or pty closed: a UART with no listener drops
                    return
                view = view[n:]
