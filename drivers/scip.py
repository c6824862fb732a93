"""SCIP 2.0 codec: the bytes of Hokuyo URG replies, both ways, with no I/O.

A reply is ``echo LF status LF (line LF)* LF``: the command echoed, a status line of two
characters plus checksum (SCIP 1.1 devices answer a bare ``0`` to ``SCIP2.0``), data
lines each ending in their own checksum, and an empty line.

Checksum of a line: ``c = (sum(bytes) & 0x3F) + 0x30``. On ``KEY:VALUE;c`` lines (VV, PP,
II) the ``;`` is not part of the sum.

Numbers are written 6 bits per character (``char - 0x30``), most significant first: two
characters for GS/MS ranges, three for GD/MD ranges, four for the time stamp [ms, modulo
2**24]. The encoded range data is cut into lines of at most 64 characters.

Range values 0..19 [mm] are error codes, not distances; the codec keeps them as integers.

Every malformed input raises :class:`ScipError`; a well-formed reply with a failure status
where success was required raises :class:`ScipStatusError` (a :class:`ScipError`).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields

import numpy as np

ERROR_CODE_MAX = 19
"""Range values at or below this [mm] are error codes."""
TIMESTAMP_MODULUS = 1 << 24
"""The 4-character time stamp counts milliseconds modulo 2**24."""
BLOCK_SIZE = 64
"""Encoded range data is cut into lines of this many characters."""
SUCCESS_STATUSES = frozenset({"00", "99"})


class ScipError(ValueError):
    """Malformed SCIP bytes: bad checksum, bad character, wrong length or structure."""


class ScipStatusError(ScipError):
    """A well-formed reply whose status says the command failed; ``status`` is its code."""

    def __init__(self, echo: bytes, status: str) -> None:
        super().__init__(f"{echo.decode('ascii', 'replace')!r} answered status {status!r}")
        self.echo = echo
        self.status = status


# ---------------------------------------------------------------------------- primitives


def checksum(data: bytes) -> int:
    """Return the checksum character code of ``data``: ``(sum & 0x3F) + 0x30``."""
    return (sum(data) & 0x3F) + 0x30


def encode_int(value: int, width: int) -> bytes:
    """Write ``0 <= value < 64**width`` in ``width`` 6-bit characters, most significant first."""
    if width < 1 or not 0 <= value < 1 << (6 * width):
        raise ScipError(f"{value} does not fit in {width} SCIP characters")
    return bytes(((value >> (6 * (width - 1 - i))) & 0x3F) + 0x30 for i in range(width))


def decode_int(chars: bytes) -> int:
    """Read a number written in 6-bit characters (each in 0x30..0x6F)."""
    if not chars:
        raise ScipError("empty SCIP number")
    value = 0
    for c in chars:
        if not 0x30 <= c <= 0x6F:
            raise ScipError(f"byte 0x{c:02x} is not a SCIP 6-bit character")
        value = (value << 6) | (c - 0x30)
    return value


def encode_ints(values: Iterable[int] | np.ndarray, width: int) -> bytes:
    """Write each value in ``width`` characters, concatenated."""
    arr = np.asarray(values, dtype=np.int64).reshape(-1)
    if arr.size and (arr.min() < 0 or arr.max() >= 1 << (6 * width)):
        raise ScipError(f"values outside 0..{(1 << (6 * width)) - 1} for width {width}")
    shifts = 6 * np.arange(width - 1, -1, -1, dtype=np.int64)
    digits = ((arr[:, None] >> shifts[None, :]) & 0x3F) + 0x30
    return digits.astype(np.uint8).tobytes()


def decode_ints(chars: bytes, width: int) -> np.ndarray:
    """Read ``len(chars) / width`` numbers of ``width`` characters each (int64 array)."""
    if width < 1 or len(chars) % width:
        raise ScipError(f"{len(chars)} characters is not a multiple of width {width}")
    raw = np.frombuffer(chars, dtype=np.uint8)
    if raw.size and (raw.min() < 0x30 or raw.max() > 0x6F):
        raise ScipError("range data holds a byte outside the SCIP character set 0x30..0x6F")
    digits = (raw.astype(np.int64) - 0x30).reshape(-1, width)
    value = np.zeros(digits.shape[0], dtype=np.int64)
    for i in range(width):
        value = (value << 6) | digits[:, i]
    return value


def frame_line(payload: bytes) -> bytes:
    """A data line: ``payload`` + its checksum + LF."""
    return payload + bytes((checksum(payload),)) + b"\n"


def check_line(line: bytes) -> bytes:
    """Verify a data line (without LF) and return its payload (checksum removed)."""
    if len(line) < 2:
        raise ScipError(f"data line {line!r} is too short to hold a checksum")
    payload = line[:-1]
    if checksum(payload) != line[-1]:
        raise ScipError(f"checksum mismatch on line {line!r}")
    return payload


def frame_field(key: str, value: str) -> bytes:
    """A ``KEY:VALUE;c`` line with LF (the ``;`` is not summed)."""
    text = f"{key}:{value}".encode("ascii")
    return text + b";" + bytes((checksum(text),)) + b"\n"


def parse_field(line: bytes) -> tuple[str, str]:
    """Verify a ``KEY:VALUE;c`` line (without LF) and return ``(KEY, VALUE)``."""
    if len(line) < 4 or line[-2:-1] != b";" or b":" not in line:
        raise ScipError(f"{line!r} is not a KEY:VALUE;checksum line")
    text = line[:-2]
    if checksum(text) != line[-1]:
        raise ScipError(f"checksum mismatch on field {line!r}")
    key, _, value = text.partition(b":")
    try:
        return key.decode("ascii"), value.decode("ascii")
    except UnicodeDecodeError as exc:
        raise ScipError(f"field {line!r} is not ASCII") from exc


def frame_status(status: str) -> bytes:
    """The status line with checksum and LF, e.g. ``"00"`` -> ``b"00P\\n"``."""
    code = status.encode("ascii")
    if len(code) != 2:
        raise ScipError(f"status {status!r} must be two characters")
    return code + bytes((checksum(code),)) + b"\n"


# ---------------------------------------------------------------------------- replies


@dataclass(frozen=True)
class ScipReply:
    """One reply split into its parts.

    ``echo`` is the command as echoed (no LF), ``status`` the two status characters after
    the checksum was verified (``"0"`` for the SCIP 1.1 answer to ``SCIP2.0``), ``lines``
    the body lines without LF and still carrying their checksums.
    """

    echo: bytes
    status: str
    lines: tuple[bytes, ...]

    @property
    def ok(self) -> bool:
        """True for the success statuses 00 and 99."""
        return self.status in SUCCESS_STATUSES


def split_reply(frame: bytes) -> ScipReply:
    """Split one whole reply (ending in ``LF LF``) and verify its status checksum."""
    if not frame.endswith(b"\n\n"):
        raise ScipError("reply does not end in an empty line (LF LF)")
    parts = frame[:-2].split(b"\n")
    if len(parts) < 2:
        raise ScipError(f"reply {frame[:40]!r} has no status line")
    echo, status_line, *lines = parts
    if not echo:
        raise ScipError("reply has an empty echo line")
    if any(not line for line in lines):
        raise ScipError("empty line inside a reply")
    if status_line == b"0":
        status = "0"
    elif len(status_line) == 3 and checksum(status_line[:2]) == status_line[2]:
        try:
            status = status_line[:2].decode("ascii")
        except UnicodeDecodeError as exc:
            raise ScipError(f"status line {status_line!r} is not ASCII") from exc
    else:
        raise ScipError(f"bad status line {status_line!r}")
    return ScipReply(echo=echo, status=status, lines=tuple(lines))


def encode_reply(echo: bytes, status: str, body: bytes = b"") -> bytes:
    """Build a reply: ``echo LF status+checksum LF body LF`` (``body`` lines end in LF)."""
    if b"\n" in echo:
        raise ScipError("an echo is one line")
    if body and not body.endswith(b"\n"):
        raise ScipError("body lines must end in LF")
    return echo + b"\n" + frame_status(status) + body + b"\n"


def _fields_of(reply: ScipReply) -> dict[str, str]:
    if not reply.ok:
        raise ScipStatusError(reply.echo, reply.status)
    out: dict[str, str] = {}
    for line in reply.lines:
        key, value = parse_field(line)
        out[key] = value
    return out


def _require(fields_: dict[str, str], keys: Sequence[str], echo: bytes) -> None:
    missing = [k for k in keys if k not in fields_]
    if missing:
        raise ScipError(f"{echo!r} reply lacks {', '.join(missing)}")


def _to_int(text: str, key: str) -> int:
    if not text.isdigit():
        raise ScipError(f"{key} value {text!r} is not a decimal integer")
    return int(text)


def encode_fields(pairs: Iterable[tuple[str, str]]) -> bytes:
    """Body of ``KEY:VALUE;c`` lines."""
    return b"".join(frame_field(k, v) for k, v in pairs)


@dataclass(frozen=True)
class ScipVersion:
    """The VV reply: vendor, product, firmware (as written, with date), protocol, serial."""

    vendor: str
    product: str
    firmware: str
    protocol: str
    serial: str

    _KEYS = ("VEND", "PROD", "FIRM", "PROT", "SERI")

    @classmethod
    def from_reply(cls, frame: bytes) -> ScipVersion:
        """Parse a whole VV reply."""
        reply = split_reply(frame)
        f = _fields_of(reply)
        _require(f, cls._KEYS, reply.echo)
        return cls(*(f[k] for k in cls._KEYS))

    def to_reply(self, echo: bytes = b"VV") -> bytes:
        """The exact VV reply bytes."""
        values = [getattr(self, fl.name) for fl in fields(self)]
        return encode_reply(echo, "00", encode_fields(zip(self._KEYS, values, strict=True)))


@dataclass(frozen=True)
class ScipParameters:
    """The PP reply.

    ``dmin_mm``/``dmax_mm`` the valid range interval [mm]; ``ares`` steps per full turn;
    ``amin``..``amax`` the measurable steps; ``afrt`` the step straight ahead; ``scan_rpm``
    the mirror speed [rev/min] (600 rpm = 100 ms per scan).
    """

    model: str
    dmin_mm: int
    dmax_mm: int
    ares: int
    amin: int
    amax: int
    afrt: int
    scan_rpm: int

    _KEYS = ("MODL", "DMIN", "DMAX", "ARES", "AMIN", "AMAX", "AFRT", "SCAN")

    @classmethod
    def from_reply(cls, frame: bytes) -> ScipParameters:
        """Parse a whole PP reply."""
        reply = split_reply(frame)
        f = _fields_of(reply)
        _require(f, cls._KEYS, reply.echo)
        ints = [_to_int(f[k], k) for k in cls._KEYS[1:]]
        return cls(f["MODL"], *ints)

    def to_reply(self, echo: bytes = b"PP") -> bytes:
        """The exact PP reply bytes."""
        values = [str(getattr(self, fl.name)) for fl in fields(self)]
        return encode_reply(echo, "00", encode_fields(zip(self._KEYS, values, strict=True)))

    @property
    def scan_period_s(self) -> float:
        """Time of one mirror turn [s] = 60 / SCAN."""
        return 60.0 / self.scan_rpm


@dataclass(frozen=True)
class ScipStatusInfo:
    """The II reply.

    ``laser_on`` from LASR (ON/OFF); ``time_ms`` the sensor clock [ms] (TIME, 6 hex
    digits); the other fields are kept as the device writes them.
    """

    model: str
    laser_on: bool
    scan_speed: str
    measurement_mode: str
    bit_rate: str
    time_ms: int
    sensor_status: str

    _KEYS = ("MODL", "LASR", "SCSP", "MESM", "SBPS", "TIME", "STAT")

    @classmethod
    def from_reply(cls, frame: bytes) -> ScipStatusInfo:
        """Parse a whole II reply."""
        reply = split_reply(frame)
        f = _fields_of(reply)
        _require(f, cls._KEYS, reply.echo)
        if f["LASR"] not in ("ON", "OFF"):
            raise ScipError(f"LASR value {f['LASR']!r} is neither ON nor OFF")
        if not re.fullmatch(r"[0-9A-Fa-f]{1,8}", f["TIME"]):
            raise ScipError(f"TIME value {f['TIME']!r} is not hexadecimal")
        return cls(
            model=f["MODL"],
            laser_on=f["LASR"] == "ON",
            scan_speed=f["SCSP"],
            measurement_mode=f["MESM"],
            bit_rate=f["SBPS"],
            time_ms=int(f["TIME"], 16),
            sensor_status=f["STAT"],
        )

    def to_reply(self, echo: bytes = b"II") -> bytes:
        """The exact II reply bytes (TIME as 6 upper-case hex digits)."""
        values = [
            self.model,
            "ON" if self.laser_on else "OFF",
            self.scan_speed,
            self.measurement_mode,
            self.bit_rate,
            f"{self.time_ms % TIMESTAMP_MODULUS:06X}",
            self.sensor_status,
        ]
        return encode_reply(echo, "00", encode_fields(zip(self._KEYS, values, strict=True)))


# ---------------------------------------------------------------------------- scans

_SCAN_ECHO = re.compile(rb"(GD|GS|MD|MS)(\d{4})(\d{4})(\d{2})(?:(\d)(\d{2}))?(;[^\n]*)?")


@dataclass(frozen=True)
class ScanCommand:
    """A GD/GS/MD/MS command (or its echo).

    ``cluster`` is as written (0 and 1 both mean no grouping); ``interval`` (scans skipped
    between two sent) and ``count`` (00 = endless; in a scan echo: scans remaining) exist
    only for MD/MS. ``tag`` is the optional ``;string`` the host may append.
    """

    command: str
    first_step: int
    last_step: int
    cluster: int
    interval: int | None = None
    count: int | None = None
    tag: bytes = b""

    @property
    def width(self) -> int:
        """Characters per range value: 2 for GS/MS, 3 for GD/MD."""
        return 2 if self.command in ("GS", "MS") else 3

    @property
    def n_values(self) -> int:
        """Values the reply carries: ceil((last - first + 1) / cluster)."""
        c = max(self.cluster, 1)
        return -(-(self.last_step - self.first_step + 1) // c)

    def encode(self) -> bytes:
        """The command line without LF, e.g. ``b"MD0044072501000"``."""
        text = f"{self.command}{self.first_step:04d}{self.last_step:04d}{self.cluster:02d}"
        if self.command in ("MD", "MS"):
            text += f"{self.interval or 0:01d}{self.count or 0:02d}"
        return text.encode("ascii") + self.tag


def parse_scan_command(line: bytes) -> ScanCommand:
    """Parse a scan command or echo line (no LF); MD/MS need interval and count."""
    m = _SCAN_ECHO.fullmatch(line)
    if m is None:
        raise ScipError(f"{line[:40]!r} is not a GD/GS/MD/MS command")
    cmd = m.group(1).decode()
    continuous = cmd in ("MD", "MS")
    if continuous != (m.group(5) is not None):
        raise ScipError(f"{line!r}: interval and count belong to MD/MS only")
    first, last, cluster = int(m.group(2)), int(m.group(3)), int(m.group(4))
    if last < first:
        raise ScipError(f"{line!r}: last step {last} before first step {first}")
    return ScanCommand(
        command=cmd,
        first_step=first,
        last_step=last,
        cluster=cluster,
        interval=int(m.group(5)) if continuous else None,
        count=int(m.group(6)) if continuous else None,
        tag=m.group(7) or b"",
    )


@dataclass(frozen=True, eq=False)
class ScipScan:
    """One decoded scan.

    ``ranges_mm`` (int64) holds one value per cluster from ``first_step`` to ``last_step``;
    values 0..19 are error codes. ``timestamp_ms`` is the device clock modulo 2**24.
    ``remaining`` is the scans-left count echoed by MD/MS (None for GD/GS).
    """

    command: str
    first_step: int
    last_step: int
    cluster: int
    timestamp_ms: int
    ranges_mm: np.ndarray
    remaining: int | None = None


def parse_scan(frame: bytes) -> ScipScan:
    """Decode a whole GD/GS reply (status 00) or MD/MS data reply (status 99).

    Every data line's checksum is verified; one bad line rejects the scan.
    """
    reply = split_reply(frame)
    request = parse_scan_command(reply.echo)
    expected = "99" if request.command in ("MD", "MS") else "00"
    if reply.status != expected:
        raise ScipStatusError(reply.echo, reply.status)
    if not reply.lines:
        raise ScipError(f"{reply.echo!r}: scan reply has no time stamp line")
    stamp = check_line(reply.lines[0])
    if len(stamp) != 4:
        raise ScipError(f"time stamp line {reply.lines[0]!r} must hold 4 characters")
    payloads = [check_line(line) for line in reply.lines[1:]]
    if any(len(p) != BLOCK_SIZE for p in payloads[:-1]):
        raise ScipError(f"{reply.echo!r}: data lines before the last must hold 64 characters")
    if payloads and not 0 < len(payloads[-1]) <= BLOCK_SIZE:
        raise ScipError(f"{reply.echo!r}: last data line longer than 64 characters")
    data = b"".join(payloads)
    n = request.n_values
    if len(data) != n * request.width:
        raise ScipError(
            f"{reply.echo!r}: {len(data)} data characters, expected {n * request.width}"
        )
    return ScipScan(
        command=request.command,
        first_step=request.first_step,
        last_step=request.last_step,
        cluster=request.cluster,
        timestamp_ms=decode_int(stamp),
        ranges_mm=decode_ints(data, request.width),
        remaining=request.count,
    )


def encode_scan_body(timestamp_ms: int, ranges_mm: np.ndarray | Sequence[int], width: int) -> bytes:
    """Time stamp line and range data cut into 64-character lines, each with checksum."""
    body = frame_line(encode_int(timestamp_ms % TIMESTAMP_MODULUS, 4))
    data = encode_ints(ranges_mm, width)
    return body + b"".join(
        frame_line(data[i : i + BLOCK_SIZE]) for i in range(0, len(data), BLOCK_SIZE)
    )


def encode_scan_reply(
    request: ScanCommand, timestamp_ms: int, ranges_mm: np.ndarray | Sequence[int]
) -> bytes:
    """The exact data reply for ``request`` (GD/GS status 00; MD/MS status 99).

    For MD/MS, ``request.count`` is the remaining count to echo.
    """
    arr = np.asarray(ranges_mm)
    if arr.size != request.n_values:
        raise ScipError(f"{arr.size} values for a request of {request.n_values}")
    status = "99" if request.command in ("MD", "MS") else "00"
    return encode_reply(
        request.encode(), status, encode_scan_body(timestamp_ms, arr, request.width)
    )
