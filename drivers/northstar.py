"""NorthStar 2 driver: the robot daemon's start-up and report decoding over pyserial.

Connection (REC's ftdid daemon, docs/reference/northstar2-protocol.md):

1. baud search: at 115200, 57600 and 19200 send GET_PARAMS{HW_VERSION} and keep the first
   speed that is answered with HW_VERSION (on a pty the speed is irrelevant, the search is
   the same);
2. disable auto report, expecting STATUS 0 (up to 4 tries);
3. GET_PARAMS{HW, SW, PROTOCOL_VERSION, DATE_TIME, NUMBER_RECEPTORS, MAX_NUMBER_SPOTS,
   SERIAL_NUMBER, REPORT_PRE_SCALER, RANGE, SAMPLE_PERIOD, NUMBER_SPOTS, SPOT_ID};
4. SET_PARAMS{NUMBER_SPOTS 6, SPOT_ID 3025 3925 3125 4025 3225 4125}, then read
   NUMBER_SPOTS and SPOT_ID back to check the device took them;
5. enable auto report (STATUS 0, up to 4 tries).

Every request waits at most ``timeout_s / 3`` for its answer, so when nothing answers the
baud search fails after ``timeout_s``. A daemon reader thread then decodes REPORT frames:
from MEAS_SPOT_POSITION it takes the pair of the selected room (3, 4, 5 -> spot ids
(3025, 3925), (3125, 4025), (3225, 4125)), or with ``room=None`` the pair of the strongest
spot as the daemon does. If the stronger spot of the pair is under 200 there is no fix
(x = y = theta = 0, 0 spots, ``ok=False``); otherwise the pose is
:func:`drivers.ns2_protocol.pose_from_spots` at the configured ceiling height: x, y [m],
theta [rad] in the NorthStar frame of that room's projector.

Bad frames are dropped and counted. When the device vanishes (read error) or stays silent
for ``silence_s``, the thread closes the port and repeats the whole start-up with
exponential back-off (0.2 s doubling to 5 s) until it succeeds or the driver is closed.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import serial

from drivers.ns2_protocol import (
    DAEMON_SPOT_IDS,
    DATE_TIME,
    HW_VERSION,
    MAX_NUMBER_SPOTS,
    MEAS_SPOT_POSITION,
    MIN_SPOT_MAGNITUDE,
    NUMBER_RECEPTORS,
    NUMBER_SPOTS,
    PROTOCOL_VERSION,
    RANGE,
    REPORT,
    REPORT_PRE_SCALER,
    RESPONSE,
    ROOM_SPOT_IDS,
    SAMPLE_PERIOD,
    SERIAL_NUMBER,
    SPOT_ID,
    STATUS,
    SW_VERSION,
    FrameDecoder,
    NorthStarError,
    Spot,
    Tlv,
    decode_ascii,
    decode_serial_number,
    decode_spot_ids,
    decode_spots,
    decode_status,
    decode_tlvs,
    decode_uint,
    encode_frame,
    find_tag,
    get_params_body,
    pose_from_spots,
    set_auto_report_body,
    set_spots_body,
)

BAUD_RATES = (115200, 57600, 19200)
INFO_TAGS = (
    HW_VERSION,
    SW_VERSION,
    PROTOCOL_VERSION,
    DATE_TIME,
    NUMBER_RECEPTORS,
    MAX_NUMBER_SPOTS,
    SERIAL_NUMBER,
    REPORT_PRE_SCALER,
    RANGE,
    SAMPLE_PERIOD,
    NUMBER_SPOTS,
    SPOT_ID,
)
STATUS_TRIES = 4
READ_CHUNK_TIMEOUT_S = 0.05
BACKOFF_START_S = 0.2
BACKOFF_MAX_S = 5.0
POSE_QUEUE = 1000

T = TypeVar("T")


@dataclass(frozen=True)
class NorthStarPose:
    """One decoded report. host_time_s: time.monotonic() at decoding [s]; x_m, y_m [m],
    theta_rad [rad] in the NorthStar frame of ``room``; spots_visible 2 with a fix, else 0;
    magnitudes of the pair's two spots; room: the room whose pair was evaluated (0 when
    ``room=None`` and no spot of rooms 3..5 was reported); ok false without a fix (pose
    fields then 0)."""

    host_time_s: float
    x_m: float
    y_m: float
    theta_rad: float
    spots_visible: int
    magnitudes: tuple[int, int]
    room: int
    ok: bool


@dataclass(frozen=True)
class NorthStarInfo:
    """What the device said about itself during start-up."""

    port: str
    baudrate: int
    hardware: str
    software: str
    protocol_version: int | None
    date_time: str
    receptors: int | None
    max_spots: int | None
    serial_number: str
    spot_ids: tuple[int, ...]


@dataclass(frozen=True)
class NorthStarStats:
    """Counters: good frames, bad frames (framing/checksum or undecodable body), reports
    turned into poses, poses dropped from a full queue, successful reconnects, failed
    start-up attempts."""

    frames: int
    bad_frames: int
    reports: int
    dropped_poses: int
    reconnects: int
    failed_starts: int


def pose_from_report(
    spots: tuple[Spot, ...], room: int | None, ceiling_m: float, host_time_s: float
) -> NorthStarPose:
    """The daemon's rule on one MEAS_SPOT_POSITION (see module doc)."""
    by_id = {s.id: s for s in spots}
    if room is None:
        known = [s for s in spots if any(s.id in pair for pair in ROOM_SPOT_IDS.values())]
        if not known:
            return NorthStarPose(host_time_s, 0.0, 0.0, 0.0, 0, (0, 0), 0, False)
        strongest = max(known, key=lambda s: s.magnitude)
        room = next(r for r, pair in ROOM_SPOT_IDS.items() if strongest.id in pair)
    id0, id1 = ROOM_SPOT_IDS[room]
    s0, s1 = by_id.get(id0), by_id.get(id1)
    mags = (s0.magnitude if s0 else 0, s1.magnitude if s1 else 0)
    if s0 is None or s1 is None or max(mags) < MIN_SPOT_MAGNITUDE:
        return NorthStarPose(host_time_s, 0.0, 0.0, 0.0, 0, mags, room, False)
    x, y, theta = pose_from_spots(s0.x, s0.y, s1.x, s1.y, ceiling_m)
    return NorthStarPose(host_time_s, x, y, theta, 2, mags, room, True)


class NorthStarDriver:
    """A NorthStar 2 on a serial port (FTDI adapter or a pty).

    ``start()`` connects (raises NorthStarError naming the port and what was tried) and
    starts the reader thread; ``read(timeout_s)`` returns the next pose, ``latest()`` the
    newest; ``close()`` stops and joins the thread.
    """

    def __init__(
        self,
        port: str,
        room: int | None = 3,
        ceiling_m: float = 2.8,
        timeout_s: float = 3.0,
        silence_s: float = 2.0,
        bauds: tuple[int, ...] = BAUD_RATES,
    ) -> None:
        self.port = port
        self.set_room(room)
        self.set_ceiling(ceiling_m)
        if not timeout_s > 0 or not silence_s > 0 or not bauds:
            raise NorthStarError("timeout_s and silence_s must be positive, bauds non-empty")
        self.timeout_s = timeout_s
        self.request_timeout_s = timeout_s / len(bauds)
        self.silence_s = silence_s
        self.bauds = tuple(bauds)
        self.info: NorthStarInfo | None = None
        self._ser: serial.Serial | None = None
        self._decoder = FrameDecoder()
        self._bad_bodies = 0
        self._reports = 0
        self._dropped = 0
        self._reconnects = 0
        self._failed_starts = 0
        self._poses: queue.Queue[NorthStarPose] = queue.Queue(POSE_QUEUE)
        self._latest: NorthStarPose | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------ configuration

    def set_room(self, room: int | None) -> None:
        """Select room 3, 4 or 5, or None for the strongest spot's room."""
        if room is not None and room not in ROOM_SPOT_IDS:
            raise NorthStarError(f"room {room} is not one of {sorted(ROOM_SPOT_IDS)} or None")
        self.room = room

    def set_ceiling(self, ceiling_m: float) -> None:
        """The ceiling calibration [m] used in the pose formula."""
        if not ceiling_m > 0:
            raise NorthStarError(f"ceiling height {ceiling_m} must be positive")
        self.ceiling_m = ceiling_m

    @property
    def stats(self) -> NorthStarStats:
        d = self._decoder.stats
        return NorthStarStats(
            frames=d.frames,
            bad_frames=d.bad_frames + self._bad_bodies,
            reports=self._reports,
            dropped_poses=self._dropped,
            reconnects=self._reconnects,
            failed_starts=self._failed_starts,
        )

    # ------------------------------------------------------------ life cycle

    def start(self) -> NorthStarInfo:
        """Connect, run the start-up sequence and start the reader thread."""
        if self._thread is not None:
            raise NorthStarError("driver already started")
        self._stop.clear()
        self._ser, info = self._connect()
        self._thread = threading.Thread(target=self._run, name="ns2-reader", daemon=True)
        self._thread.start()
        return info

    def close(self) -> None:
        """Stop the reader thread (joined) and close the port."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.timeout_s + 2 * BACKOFF_MAX_S)
            self._thread = None
        self._close_port()

    def __enter__(self) -> NorthStarDriver:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def read(self, timeout_s: float = 1.0) -> NorthStarPose:
        """The next pose in arrival order; NorthStarError if none within ``timeout_s``."""
        try:
            return self._poses.get(timeout=timeout_s)
        except queue.Empty:
            raise NorthStarError(
                f"no NorthStar report on {self.port} within {timeout_s} s"
            ) from None

    def latest(self) -> NorthStarPose | None:
        """The newest pose, or None before the first report."""
        with self._lock:
            return self._latest

    # ------------------------------------------------------------ start-up

    def _connect(self) -> tuple[serial.Serial, NorthStarInfo]:
        """Open the port and run the start-up sequence; sets ``self.info``."""
        try:
            ser = serial.Serial(
                self.port,
                self.bauds[0],
                timeout=READ_CHUNK_TIMEOUT_S,
                write_timeout=self.request_timeout_s,
            )
        except (serial.SerialException, OSError, ValueError) as e:
            self._failed_starts += 1
            raise NorthStarError(f"NorthStar 2: cannot open {self.port}: {e}") from e
        try:
            info = self._startup(ser)
        except (NorthStarError, serial.SerialException, OSError) as e:
            self._failed_starts += 1
            with contextlib.suppress(Exception):
                ser.close()
            if isinstance(e, NorthStarError):
                raise
            raise NorthStarError(f"NorthStar 2 on {self.port}: {e}") from e
        self._decoder.reset()
        self.info = info
        return ser, info

    def _startup(self, ser: serial.Serial) -> NorthStarInfo:
        baud = self._baud_search(ser)
        self._set_auto_report(ser, False)
        info_tlvs = self._request(ser, get_params_body(INFO_TAGS), _response, "GET_PARAMS info")
        self._expect_status(
            ser, set_spots_body(DAEMON_SPOT_IDS), "SET_PARAMS{NUMBER_SPOTS, SPOT_ID}"
        )
        check = self._request(
            ser, get_params_body((NUMBER_SPOTS, SPOT_ID)), _response, "GET_PARAMS spot ids"
        )
        n_tag, ids_tag = find_tag(check, NUMBER_SPOTS), find_tag(check, SPOT_ID)
        ids = decode_spot_ids(ids_tag) if ids_tag is not None else ()
        n = decode_uint(n_tag) if n_tag is not None else None
        if ids != DAEMON_SPOT_IDS or n != len(DAEMON_SPOT_IDS):
            raise NorthStarError(
                f"NorthStar 2 on {self.port}: spot ids not taken (reads {n} spots {ids})"
            )
        self._set_auto_report(ser, True)
        return _info(self.port, baud, info_tlvs, ids)

    def _baud_search(self, ser: serial.Serial) -> int:
        for baud in self.bauds:
            ser.baudrate = baud
            got = self._request(
                ser,
                get_params_body((HW_VERSION,)),
                _has(HW_VERSION),
                f"GET_PARAMS{{HW_VERSION}} at {baud} baud",
                required=False,
            )
            if got is not None:
                return baud
        rates = ", ".join(str(b) for b in self.bauds)
        raise NorthStarError(
            f"NorthStar 2 on {self.port}: no answer to GET_PARAMS{{HW_VERSION}} at {rates} baud"
            f" within {self.timeout_s} s"
        )

    def _set_auto_report(self, ser: serial.Serial, enable: bool) -> None:
        what = f"SET_PARAMS{{REPORT_AUTO {'on' if enable else 'off'}}}"
        last = None
        for _ in range(STATUS_TRIES):
            last = self._request(ser, set_auto_report_body(enable), _status, what)
            if last == 0:
                return
        raise NorthStarError(
            f"NorthStar 2 on {self.port}: {what} failed {STATUS_TRIES} times (status {last})"
        )

    def _expect_status(self, ser: serial.Serial, body: bytes, what: str) -> None:
        status = self._request(ser, body, _status, what)
        if status != 0:
            raise NorthStarError(f"NorthStar 2 on {self.port}: {what} answered status {status}")

    def _request(
        self,
        ser: serial.Serial,
        body: bytes,
        accept: Callable[[tuple[Tlv, ...]], T | None],
        what: str,
        required: bool = True,
    ) -> T | None:
        """Send one request and wait up to request_timeout_s for an answer ``accept`` takes.

        Frames it does not take (reports streaming in, stale answers) are skipped.
        """
        ser.reset_input_buffer()
        self._decoder.reset()
        ser.write(encode_frame(body))
        deadline = time.monotonic() + self.request_timeout_s
        while time.monotonic() < deadline:
            if self._stop.is_set():
                raise NorthStarError(f"NorthStar 2 on {self.port}: driver closed during {what}")
            for frame in self._decoder.feed(ser.read(max(1, ser.in_waiting))):
                tlvs = self._decode(frame)
                got = accept(tlvs) if tlvs is not None else None
                if got is not None:
                    return got
        if required:
            raise NorthStarError(
                f"NorthStar 2 on {self.port}: no answer to {what}"
                f" within {self.request_timeout_s:.2f} s"
            )
        return None

    def _decode(self, body: bytes) -> tuple[Tlv, ...] | None:
        try:
            return decode_tlvs(body)
        except NorthStarError:
            self._bad_bodies += 1
            return None

    # ------------------------------------------------------------ reader thread

    def _run(self) -> None:
        backoff = BACKOFF_START_S
        last_good = time.monotonic()
        while not self._stop.is_set():
            ser = self._ser
            if ser is None:
                try:
                    self._ser, _ = self._connect()
                except NorthStarError:
                    self._stop.wait(backoff)
                    backoff = min(2 * backoff, BACKOFF_MAX_S)
                    continue
                self._reconnects += 1
                backoff = BACKOFF_START_S
                last_good = time.monotonic()
                continue
            try:
                data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError):
                self._close_port()  # the device vanished
                continue
            for frame in self._decoder.feed(data):
                tlvs = self._decode(frame)
                if tlvs is None:
                    continue
                last_good = time.monotonic()
                self._handle(tlvs, last_good)
            if time.monotonic() - last_good > self.silence_s:
                self._close_port()  # silent device: start over

    def _handle(self, tlvs: tuple[Tlv, ...], now: float) -> None:
        report = find_tag(tlvs, REPORT)
        spots_tag = find_tag(report.children if report else tlvs, MEAS_SPOT_POSITION)
        if spots_tag is None:
            return
        try:
            spots = decode_spots(spots_tag)
        except NorthStarError:
            self._bad_bodies += 1
            return
        pose = pose_from_report(spots, self.room, self.ceiling_m, now)
        self._reports += 1
        with self._lock:
            self._latest = pose
        try:
            self._poses.put_nowait(pose)
        except queue.Full:
            with contextlib.suppress(queue.Empty):
                self._poses.get_nowait()
            self._dropped += 1
            self._poses.put_nowait(pose)

    def _close_port(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()


def _response(tlvs: tuple[Tlv, ...]) -> tuple[Tlv, ...] | None:
    resp = find_tag(tlvs, RESPONSE)
    return resp.children if resp is not None else None


def _status(tlvs: tuple[Tlv, ...]) -> int | None:
    resp = find_tag(tlvs, RESPONSE)
    st = find_tag(resp.children if resp else (), STATUS)
    return decode_status(st) if st is not None and st.value else None


def _has(tag: int) -> Callable[[tuple[Tlv, ...]], tuple[Tlv, ...] | None]:
    def accept(tlvs: tuple[Tlv, ...]) -> tuple[Tlv, ...] | None:
        t = find_tag(tlvs, tag)
        return tlvs if t is not None and t.value else None

    return accept


def _info(port: str, baud: int, tlvs: tuple[Tlv, ...], ids: tuple[int, ...]) -> NorthStarInfo:
    def text(tag: int) -> str:
        t = find_tag(tlvs, tag)
        return decode_ascii(t) if t is not None and t.value else ""

    def num(tag: int) -> int | None:
        t = find_tag(tlvs, tag)
        return decode_uint(t) if t is not None and len(t.value) in (1, 2, 4) else None

    sn = find_tag(tlvs, SERIAL_NUMBER)
    if not text(HW_VERSION):
        raise NorthStarError(f"NorthStar 2 on {port}: GET_PARAMS answered without HW_VERSION")
    return NorthStarInfo(
        port=port,
        baudrate=baud,
        hardware=text(HW_VERSION),
        software=text(SW_VERSION),
        protocol_version=num(PROTOCOL_VERSION),
        date_time=text(DATE_TIME),
        receptors=num(NUMBER_RECEPTORS),
        max_spots=num(MAX_NUMBER_SPOTS),
        serial_number=decode_serial_number(sn) if sn is not None and sn.value else "",
        spot_ids=ids,
    )


def probe_northstar(
    port: str, room: int = 3, ceiling_m: float = 2.8, timeout_s: float = 3.0
) -> dict[str, Any]:
    """Connect, read one pose, disconnect. Keys: x_m, y_m, theta_rad, spots_visible,
    magnitudes, room, hardware, software. NorthStarError (naming the port and what was
    tried) when the device does not answer within ``timeout_s``."""
    t0 = time.monotonic()
    drv = NorthStarDriver(port, room=room, ceiling_m=ceiling_m, timeout_s=timeout_s)
    try:
        info = drv.start()
        remaining = max(0.2, timeout_s - (time.monotonic() - t0))
        pose = drv.read(timeout_s=remaining)
    finally:
        drv.close()
    return {
        "x_m": pose.x_m,
        "y_m": pose.y_m,
        "theta_rad": pose.theta_rad,
        "spots_visible": pose.spots_visible,
        "magnitudes": list(pose.magnitudes),
        "room": pose.room,
        "hardware": info.hardware,
        "software": info.software,
    }
