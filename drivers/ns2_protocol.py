"""NorthStar 2 serial protocol: a pure codec (no I/O).

Frame on the wire::

    0xAA | len_lo len_hi | body[len] | cks_lo cks_hi

``len`` counts the body bytes before escaping (little-endian). The checksum is
``0xFFFF & ((1 << 16) - (len_lo + len_hi + sum(body)))``, little-endian. Every byte after
the 0xAA header (length, body and checksum alike) that equals 0xAA or 0x55 is sent as
``0x55, byte ^ 0x20``; so a raw 0xAA on the wire always starts a frame, and a receiver that
meets one inside a frame knows the frame was cut and starts over.

The body is a sequence of TLVs ``tag(1) len(1) value[len]``. The container tags SET_PARAMS,
GET_PARAMS, RESPONSE and REPORT hold nested TLVs; a query inside GET_PARAMS is ``tag 00``.

Spot positions (MEAS_SPOT_POSITION) are 8 bytes per spot: id u16, x int16 / 32767,
y int16 / 32767, magnitude u16 (all little-endian); x and y are dimensionless detector
coordinates in [-1, 1].

Pose from a spot pair (x0, y0), (x1, y1), as the robot's daemon computes it::

    A = x1 - x0,  B = y1 - y0,  C = x1 + x0,  D = y1 + y0
    theta = atan2(-B, A)
    x = 0.5 (-C cos(theta) + D sin(theta)) / k
    y = 0.5 (-C sin(theta) - D cos(theta)) / k
    k = 77.0777 / (2 * 266) * ceiling_m

x, y [m] and theta [rad] are in the NorthStar frame of the projector whose spots were used.
Facts from docs/reference/northstar2-protocol.md (REC's host driver).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

HEAD = 0xAA
ESCAPE = 0x55
MANGLE = 0x20
MAX_BODY = 1024
"""Largest body the decoder accepts; real bodies are well under 200 bytes."""

# Tags
SET_PARAMS = 0x01
GET_PARAMS = 0x02
RESPONSE = 0x03
REPORT = 0x04
STATUS = 0x07
DATE_TIME = 0x08
SERIAL_BAUDRATE = 0x0A
RANGE = 0x0F
REPORT_PRE_SCALER = 0x10
SAMPLE_PERIOD = 0x11
NUMBER_SPOTS = 0x12
SPOT_ID = 0x13
REPORT_AUTO = 0x15
NUMBER_RECEPTORS = 0x17
SERIAL_NUMBER = 0x18
HW_VERSION = 0x19
SW_VERSION = 0x1A
PROTOCOL_VERSION = 0x1B
MEAS_AMBIENT_LIGHT_LEVEL = 0x1D
MEAS_CLIPPED = 0x1F
WAIT_NEXT_MEAS = 0x21
MEAS_INTENSITY = 0x25
MEAS_NUMBER_SPOTS = 0x26
MEAS_RANGE = 0x2D
MEAS_CALIBRATION_LATENCY = 0x33
MEAS_MEASUREMENT_LATENCY = 0x34
MEAS_SPOT_POSITION = 0x35
MAX_NUMBER_SPOTS = 0x43

CONTAINER_TAGS = frozenset({SET_PARAMS, GET_PARAMS, RESPONSE, REPORT})

ROOM_SPOT_IDS: dict[int, tuple[int, int]] = {3: (3025, 3925), 4: (3125, 4025), 5: (3225, 4125)}
"""Room number -> the spot-id pair of its projector."""
DAEMON_SPOT_IDS: tuple[int, ...] = (3025, 3925, 3125, 4025, 3225, 4125)
"""The SPOT_ID list the robot's daemon configures (rooms 3, 4, 5 in order)."""
MIN_SPOT_MAGNITUDE = 200
"""Below this magnitude of the strongest spot the daemon reports no fix."""
SPOT_SCALE = 32767.0


class NorthStarError(Exception):
    """Any NorthStar 2 failure: malformed frame or TLV, bad value, no answer from a device."""


# ---------------------------------------------------------------- frames and escaping


def checksum(body: bytes) -> int:
    """The frame checksum over the length bytes and the (unescaped) body."""
    n = len(body)
    total = (n & 0xFF) + (n >> 8) + sum(body)
    return 0xFFFF & ((1 << 16) - total)


def escape(data: bytes) -> bytes:
    """Replace every 0xAA / 0x55 by ``0x55, byte ^ 0x20``."""
    out = bytearray()
    for b in data:
        if b in (HEAD, ESCAPE):
            out.append(ESCAPE)
            out.append(b ^ MANGLE)
        else:
            out.append(b)
    return bytes(out)


def unescape(data: bytes) -> bytes:
    """Inverse of :func:`escape`; raises NorthStarError on a raw 0xAA or a bad escape."""
    out = bytearray()
    it = iter(data)
    for b in it:
        if b == HEAD:
            raise NorthStarError("raw 0xAA inside escaped data")
        if b == ESCAPE:
            nxt = next(it, None)
            if nxt is None:
                raise NorthStarError("escape byte 0x55 at end of data")
            val = nxt ^ MANGLE
            if val not in (HEAD, ESCAPE):
                raise NorthStarError(f"invalid escape sequence 55 {nxt:02x}")
            out.append(val)
        else:
            out.append(b)
    return bytes(out)


def encode_frame(body: bytes) -> bytes:
    """Wrap a body into a complete escaped frame."""
    if len(body) > MAX_BODY:
        raise NorthStarError(f"body of {len(body)} bytes exceeds {MAX_BODY}")
    raw = struct.pack("<H", len(body)) + body + struct.pack("<H", checksum(body))
    return bytes([HEAD]) + escape(raw)


def decode_frame(frame: bytes) -> bytes:
    """Decode exactly one complete frame and return its body; NorthStarError if malformed."""
    if not frame or frame[0] != HEAD:
        raise NorthStarError("frame does not start with 0xAA")
    raw = unescape(frame[1:])
    if len(raw) < 4:
        raise NorthStarError(f"frame too short ({len(raw)} bytes after header)")
    n = raw[0] | (raw[1] << 8)
    if len(raw) != n + 4:
        raise NorthStarError(f"frame length field {n} but {len(raw) - 4} body bytes")
    body = raw[2 : 2 + n]
    got = raw[2 + n] | (raw[3 + n] << 8)
    if got != checksum(body):
        raise NorthStarError(f"checksum mismatch: read {got:04x}, computed {checksum(body):04x}")
    return body


@dataclass
class DecoderStats:
    """Counters of a :class:`FrameDecoder`."""

    frames: int = 0
    bad_frames: int = 0
    skipped_bytes: int = 0


class FrameDecoder:
    """Streaming frame decoder: ``feed(bytes) -> list of bodies``; never raises, never blocks.

    Bytes before a 0xAA are skipped (counted in ``stats.skipped_bytes``). A frame is bad
    (counted in ``stats.bad_frames`` and dropped) when its checksum is wrong, it holds an
    invalid escape, its length exceeds :data:`MAX_BODY`, or a raw 0xAA arrives before it
    is complete (that 0xAA then starts the next frame).
    """

    def __init__(self) -> None:
        self.stats = DecoderStats()
        self._raw = bytearray()  # unescaped bytes after the header
        self._in_frame = False
        self._escaped = False

    def feed(self, data: bytes) -> list[bytes]:
        bodies: list[bytes] = []
        for b in data:
            if not self._in_frame:
                if b == HEAD:
                    self._start()
                else:
                    self.stats.skipped_bytes += 1
                continue
            if b == HEAD:  # a frame can never contain a raw 0xAA: the current one was cut
                self.stats.bad_frames += 1
                self._start()
                continue
            if self._escaped:
                self._escaped = False
                val = b ^ MANGLE
                if val not in (HEAD, ESCAPE):
                    self._drop()
                    continue
                self._raw.append(val)
            elif b == ESCAPE:
                self._escaped = True
                continue
            else:
                self._raw.append(b)
            body = self._complete()
            if body is not None:
                bodies.append(body)
        return bodies

    def reset(self) -> None:
        """Forget a partly received frame (after a reconnect); counters are kept."""
        self._in_frame = False
        self._escaped = False
        self._raw.clear()

    def _start(self) -> None:
        self._in_frame = True
        self._escaped = False
        self._raw.clear()

    def _drop(self) -> None:
        self.stats.bad_frames += 1
        self._in_frame = False
        self._escaped = False
        self._raw.clear()

    def _complete(self) -> bytes | None:
        raw = self._raw
        if len(raw) < 2:
            return None
        n = raw[0] | (raw[1] << 8)
        if n > MAX_BODY:
            self._drop()
            return None
        if len(raw) < n + 4:
            return None
        body = bytes(raw[2 : 2 + n])
        got = raw[2 + n] | (raw[3 + n] << 8)
        self._in_frame = False
        self._raw = bytearray()
        if got != checksum(body):
            self.stats.bad_frames += 1
            return None
        self.stats.frames += 1
        return body


# ---------------------------------------------------------------- TLVs


@dataclass(frozen=True)
class Tlv:
    """One TLV. A container tag (:data:`CONTAINER_TAGS`) carries ``children``, others ``value``."""

    tag: int
    value: bytes = b""
    children: tuple[Tlv, ...] = ()

    @property
    def is_container(self) -> bool:
        return self.tag in CONTAINER_TAGS


def container(tag: int, *children: Tlv) -> Tlv:
    """A container TLV holding ``children``."""
    if tag not in CONTAINER_TAGS:
        raise NorthStarError(f"tag {tag:02x} is not a container")
    return Tlv(tag, children=tuple(children))


def encode_tlvs(tlvs: Iterable[Tlv]) -> bytes:
    """Serialize TLVs (containers recursively); NorthStarError if a length exceeds 255."""
    out = bytearray()
    for t in tlvs:
        if not 0 <= t.tag <= 0xFF:
            raise NorthStarError(f"tag {t.tag} out of range")
        payload = encode_tlvs(t.children) if t.is_container else t.value
        if len(payload) > 0xFF:
            raise NorthStarError(f"tag {t.tag:02x}: value of {len(payload)} bytes exceeds 255")
        out.append(t.tag)
        out.append(len(payload))
        out += payload
    return bytes(out)


def decode_tlvs(body: bytes) -> tuple[Tlv, ...]:
    """Parse a body into TLVs, containers recursively; NorthStarError if malformed."""
    out: list[Tlv] = []
    i = 0
    while i < len(body):
        if i + 2 > len(body):
            raise NorthStarError(f"truncated TLV header at offset {i}")
        tag, n = body[i], body[i + 1]
        if i + 2 + n > len(body):
            raise NorthStarError(
                f"tag {tag:02x} length {n} but only {len(body) - i - 2} bytes left"
            )
        payload = bytes(body[i + 2 : i + 2 + n])
        if tag in CONTAINER_TAGS:
            out.append(Tlv(tag, children=decode_tlvs(payload)))
        else:
            out.append(Tlv(tag, value=payload))
        i += 2 + n
    return tuple(out)


def find_tag(tlvs: Sequence[Tlv], tag: int) -> Tlv | None:
    """The first TLV with ``tag``, searched depth-first through containers."""
    for t in tlvs:
        if t.tag == tag:
            return t
        found = find_tag(t.children, tag)
        if found is not None:
            return found
    return None


# ---------------------------------------------------------------- typed values


def u8(tag: int, value: int) -> Tlv:
    return Tlv(tag, struct.pack("<B", value))


def u16(tag: int, value: int) -> Tlv:
    return Tlv(tag, struct.pack("<H", value))


def u32(tag: int, value: int) -> Tlv:
    return Tlv(tag, struct.pack("<I", value))


def ascii_tlv(tag: int, text: str) -> Tlv:
    return Tlv(tag, text.encode("ascii"))


def decode_uint(t: Tlv) -> int:
    """A little-endian unsigned value of 1, 2 or 4 bytes."""
    if len(t.value) not in (1, 2, 4):
        raise NorthStarError(f"tag {t.tag:02x}: {len(t.value)} bytes is not an integer")
    return int.from_bytes(t.value, "little")


def decode_ascii(t: Tlv) -> str:
    try:
        return t.value.decode("ascii").rstrip("\x00")
    except UnicodeDecodeError as e:
        raise NorthStarError(f"tag {t.tag:02x}: not ascii") from e


def decode_status(t: Tlv) -> int:
    """STATUS byte 0 (0 = ok)."""
    if t.tag != STATUS or not t.value:
        raise NorthStarError("not a STATUS tag with a value")
    return t.value[0]


def status_tlv(code: int = 0) -> Tlv:
    return u8(STATUS, code)


def spot_id_tlv(ids: Sequence[int]) -> Tlv:
    """SPOT_ID: list of u16 spot ids."""
    return Tlv(SPOT_ID, b"".join(struct.pack("<H", i) for i in ids))


def decode_spot_ids(t: Tlv) -> tuple[int, ...]:
    if len(t.value) % 2:
        raise NorthStarError(f"SPOT_ID length {len(t.value)} is odd")
    return tuple(v[0] for v in struct.iter_unpack("<H", t.value))


def decode_serial_number(t: Tlv) -> str:
    """SERIAL_NUMBER (6 bytes) as 12 hex digits."""
    if len(t.value) != 6:
        raise NorthStarError(f"SERIAL_NUMBER has {len(t.value)} bytes, expected 6")
    return t.value.hex()


@dataclass(frozen=True)
class Spot:
    """One spot reading: id, detector coordinates x, y in [-1, 1], magnitude (counts)."""

    id: int
    x: float
    y: float
    magnitude: int


def _q(v: float) -> int:
    """Detector coordinate -> int16 (v * 32767); -32768 (v = -1.00003) is a valid code too."""
    q = round(v * SPOT_SCALE) if math.isfinite(v) else None
    if q is None or not -32768 <= q <= 32767:
        raise NorthStarError(f"spot coordinate {v} outside [-1, 1]")
    return q


def spot_position_tlv(spots: Sequence[Spot]) -> Tlv:
    """MEAS_SPOT_POSITION: 8 bytes per spot (id u16, x int16/32767, y int16/32767, mag u16)."""
    data = b"".join(
        struct.pack("<HhhH", s.id, _q(s.x), _q(s.y), min(max(s.magnitude, 0), 0xFFFF))
        for s in spots
    )
    return Tlv(MEAS_SPOT_POSITION, data)


def decode_spots(t: Tlv) -> tuple[Spot, ...]:
    if t.tag != MEAS_SPOT_POSITION:
        raise NorthStarError(f"tag {t.tag:02x} is not MEAS_SPOT_POSITION")
    if len(t.value) % 8:
        raise NorthStarError(f"MEAS_SPOT_POSITION length {len(t.value)} is not a multiple of 8")
    return tuple(
        Spot(i, x / SPOT_SCALE, y / SPOT_SCALE, m)
        for i, x, y, m in struct.iter_unpack("<HhhH", t.value)
    )


# ---------------------------------------------------------------- host requests


def set_auto_report_body(enable: bool) -> bytes:
    """SET_PARAMS{REPORT_AUTO}: ``01`` enables; disabling sends an empty REPORT_AUTO."""
    value = b"\x01" if enable else b""
    return encode_tlvs([container(SET_PARAMS, Tlv(REPORT_AUTO, value))])


def get_params_body(tags: Iterable[int]) -> bytes:
    """GET_PARAMS with a query (``tag 00``) for every tag."""
    return encode_tlvs([container(GET_PARAMS, *(Tlv(t) for t in tags))])


def set_spots_body(spot_ids: Sequence[int]) -> bytes:
    """SET_PARAMS{NUMBER_SPOTS n, SPOT_ID ids}."""
    return encode_tlvs(
        [container(SET_PARAMS, u8(NUMBER_SPOTS, len(spot_ids)), spot_id_tlv(spot_ids))]
    )


# ---------------------------------------------------------------- pose


def ceiling_k(ceiling_m: float) -> float:
    """k = 77.0777 / (2 * 266) * ceiling_m [1/m]: detector units per metre of pose."""
    if not ceiling_m > 0:
        raise NorthStarError(f"ceiling height {ceiling_m} must be positive")
    return 77.0777 / (2.0 * 266.0) * ceiling_m


def pose_from_spots(
    x0: float, y0: float, x1: float, y1: float, ceiling_m: float
) -> tuple[float, float, float]:
    """(x [m], y [m], theta [rad]) of the detector from one spot pair (see module doc)."""
    k = ceiling_k(ceiling_m)
    A, B, C, D = x1 - x0, y1 - y0, x1 + x0, y1 + y0
    theta = math.atan2(-B, A)
    c, s = math.cos(theta), math.sin(theta)
    return 0.5 * (-C * c + D * s) / k, 0.5 * (-C * s - D * c) / k, theta


def spots_for_pose(
    x: float, y: float, theta: float, ceiling_m: float, separation: float = 0.1
) -> tuple[float, float, float, float]:
    """Spot pair (x0, y0, x1, y1) that :func:`pose_from_spots` maps to (x, y, theta).

    The pose equations are ``2k [x, y] = M [C, D]`` with the rotation-like
    ``M = [[-cos, sin], [-sin, -cos]]`` (orthogonal), so ``[C, D] = 2k M^T [x, y]``;
    (A, B) = separation * (cos theta, -sin theta). Raises NorthStarError if a spot falls
    outside the detector's [-1, 1] range (the pose is then not representable).
    """
    if not separation > 0:
        raise NorthStarError("spot separation must be positive")
    k = ceiling_k(ceiling_m)
    c, s = math.cos(theta), math.sin(theta)
    C = 2.0 * k * (-x * c - y * s)
    D = 2.0 * k * (x * s - y * c)
    A, B = separation * c, -separation * s
    spots = ((C - A) / 2, (D - B) / 2, (C + A) / 2, (D + B) / 2)
    if any(abs(v) > 1.0 for v in spots):
        raise NorthStarError(
            f"pose ({x:.3f}, {y:.3f}) m is outside the detector's range at ceiling {ceiling_m} m"
        )
    return spots
