"""The session's event history: every event the pipeline consumed, kept in memory, lossless.

A whole-history re-tune (:mod:`server.app.retune`) feeds these events again through a fresh
pipeline, so they must come back *equal* to the consumed ones (bit for bit) and cost little
memory over hours of mapping. Events are appended to an open block; every :data:`BLOCK`
events the block is sealed into columns:

- the small events (odometry, drive commands, IR, bumper, NorthStar) as one float64 row
  each, by type (integers and booleans are exact in a float64; 8 B per field);
- laser scans as (t, time_increment, scan_time) rows, their beam angles once per distinct
  array (a laser sends the same angles with every scan), and their ranges as uint16
  decimal fixed point: q = rint(r x s) for the first scale s in :data:`RANGE_SCALES` [1/m]
  (1000: the Hokuyo's millimetres, r = mm / 1000.0; 10000: the Robotino's 0.1 mm
  ``/data/scan0``) for which q / s == r holds for every finite beam exactly and q < 65535;
  NaN is q = 65535. A scan no scale gives back exactly (an infinite or negative range, or
  ranges of arbitrary precision) keeps its float64 ranges;
- parameter changes as they are.

Memory per hour (:attr:`EventLog.nbytes`; ``benchmarks/retune.py`` prints
``history_mb_per_hour`` for the simulator's mix, which is the live robot's: 682-beam scans
at 10 Hz, odometry at 20 Hz, IR, bumper, NorthStar and drive commands at 10 Hz): 36,000
scans x (2 B x 682 beams + 40 B) + 252,000 small events x 17 to 81 B (a uint8 kind and
a float64 row), some 60 MB (57.5 MB measured on the simulator's fiee_corridor two-pass).

Thread safety: one thread appends (the session thread, under the session's lock); any
thread may read the events below a length it read before. The open block is replaced, never
changed once sealed, so a reader holding the old one still finds its events.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.core import events as ev
from server.core.events import Event, LaserScan, ParamChange

#: Events per sealed block.
BLOCK = 1024
#: Fixed-point scales tried for scan ranges [1/m], in order.
RANGE_SCALES = (1000.0, 10000.0)
#: The uint16 code of a NaN range (no return).
NAN_CODE = 65535
#: A scan's beam angles are looked for among this many of the last distinct arrays.
ANGLE_TRIES = 4

#: The small events as float64 rows: (to the row, from the row's Python floats).
_ROWS: dict[type, tuple[Callable[[Any], list[float]], Callable[[list[float]], Event]]] = {
    ev.OdometryReading: (
        lambda e: [e.t, e.x, e.y, e.phi, e.vx, e.vy, e.omega, e.seq],
        lambda r: ev.OdometryReading(*r[:7], int(r[7])),
    ),
    ev.DriveCommand: (lambda e: [e.t, e.vx, e.vy, e.omega], lambda r: ev.DriveCommand(*r)),
    ev.IrReading: (lambda e: [e.t, *e.distances_m], lambda r: ev.IrReading(r[0], tuple(r[1:]))),
    ev.BumperReading: (lambda e: [e.t, e.pressed], lambda r: ev.BumperReading(r[0], bool(r[1]))),
    ev.HeadingReading: (
        lambda e: [e.t, e.theta, e.x, e.y, e.spots_visible, e.ok],
        lambda r: ev.HeadingReading(*r[:4], int(r[4]), bool(r[5])),
    ),
}
_SCAN, _CHANGE = len(_ROWS), len(_ROWS) + 1
_KIND = {cls: k for k, cls in enumerate(_ROWS)} | {LaserScan: _SCAN, ParamChange: _CHANGE}
_DECODE = [decode for _, decode in _ROWS.values()]


def encode_ranges(ranges: np.ndarray) -> tuple[np.ndarray, float]:
    """(codes, scale): uint16 fixed point at the first exact scale of :data:`RANGE_SCALES`,
    or (the float64 ranges, 0.0) when none gives every range back exactly."""
    r = np.asarray(ranges, dtype=np.float64)
    nan = np.isnan(r)
    finite = r[~nan]
    if np.isfinite(finite).all() and not np.signbit(finite).any():  # -0.0 would read +0.0
        for scale in RANGE_SCALES:
            q = np.rint(finite * scale)
            if q.size and not (q.min() >= 0 and q.max() < NAN_CODE):
                continue
            if np.array_equal(q / scale, finite):
                codes = np.full(r.shape, NAN_CODE, dtype=np.uint16)
                codes[~nan] = q
                return codes, scale
    return r, 0.0


def decode_ranges(codes: np.ndarray, scale: float) -> np.ndarray:
    """The ranges [m] of :func:`encode_ranges`'s fixed-point (codes, scale > 0), a new
    float64 array."""
    r = codes / scale
    r[codes == NAN_CODE] = np.nan
    return r


@dataclass
class _Block:
    """:data:`BLOCK` events in columns (see the module docstring)."""

    kinds: np.ndarray  # uint8, one per event
    rows: list[np.ndarray]  # by small kind: (n, fields) float64
    scan_rows: np.ndarray  # (n, 3): t, time_increment, scan_time
    scan_angles: np.ndarray  # int32 index into the log's distinct angle arrays
    scan_scales: np.ndarray  # float64: the fixed-point scale, 0 for float64 ranges
    scan_bounds: np.ndarray  # int64 (n + 1,): scan i's codes are codes[b[i]:b[i + 1]]
    codes: np.ndarray  # uint16, every fixed-point scan's codes
    raw: list[np.ndarray]  # float64 ranges of the scans with scale 0, in order
    changes: list[ParamChange]

    @property
    def nbytes(self) -> int:
        arrays = [self.kinds, *self.rows, self.scan_rows, self.scan_angles, self.scan_scales]
        arrays += [self.scan_bounds, self.codes, *self.raw]
        return sum(a.nbytes for a in arrays) + 200 * len(self.changes)

    def events(self, angles: Sequence[np.ndarray]) -> list[Event]:
        rows = [r.tolist() for r in self.rows]  # Python floats, bit for bit
        scan_rows = self.scan_rows.tolist()
        next_row = [0] * len(rows)
        s = c = raw = 0
        out: list[Event] = []
        for kind in self.kinds.tolist():
            if kind == _SCAN:
                t, ti, st = scan_rows[s]
                scale = float(self.scan_scales[s])
                if scale:
                    lo, hi = self.scan_bounds[s], self.scan_bounds[s + 1]
                    ranges = decode_ranges(self.codes[lo:hi], scale)
                else:
                    ranges, raw = self.raw[raw].copy(), raw + 1
                out.append(LaserScan(t, angles[self.scan_angles[s]], ranges, ti, st))
                s += 1
            elif kind == _CHANGE:
                out.append(self.changes[c])
                c += 1
            else:
                out.append(_DECODE[kind](rows[kind][next_row[kind]]))
                next_row[kind] += 1
        return out


@dataclass(frozen=True)
class _Open:
    """The open block: the events from index ``base`` on, as appended."""

    base: int
    events: list[Event] = field(default_factory=list)


class EventLog:
    """Append-only, lossless history of pipeline events (see the module docstring)."""

    def __init__(self) -> None:
        self._blocks: list[_Block] = []
        self._open = _Open(0)
        self._angles: list[np.ndarray] = []  # the distinct beam angle arrays
        self._sealed_bytes = 0

    def __len__(self) -> int:
        op = self._open
        return op.base + len(op.events)

    @property
    def nbytes(self) -> int:
        """Bytes the history holds in its sealed blocks and angle arrays (the open block's
        :data:`BLOCK` events, at most some 1.5 MB, not counted)."""
        return self._sealed_bytes + sum(a.nbytes for a in self._angles)

    def append(self, event: Event) -> None:
        """Keep ``event``; every :data:`BLOCK` events the open block is sealed."""
        op = self._open
        op.events.append(event)
        if len(op.events) == BLOCK:
            block = self._seal(op.events)
            self._blocks.append(block)
            self._sealed_bytes += block.nbytes
            self._open = _Open(op.base + BLOCK)

    def events(self, start: int = 0, stop: int | None = None) -> Iterator[Event]:
        """The events ``start`` to ``stop`` (default: the length now), equal to the ones
        appended."""
        stop = len(self) if stop is None else stop
        i = start
        while i < stop:
            op = self._open
            if i >= op.base:
                yield from op.events[i - op.base : stop - op.base]
                return
            b, k = divmod(i, BLOCK)
            block = self._blocks[b].events(self._angles)
            take = block[k : min(BLOCK, stop - b * BLOCK)]
            yield from take
            i += len(take)

    def _seal(self, events: list[Event]) -> _Block:
        kinds = np.array([_KIND[type(e)] for e in events], dtype=np.uint8)
        rows: list[list[list[float]]] = [[] for _ in _ROWS]
        scan_rows: list[tuple[float, float, float]] = []
        scan_angles: list[int] = []
        scales: list[float] = []
        bounds = [0]
        codes: list[np.ndarray] = []
        raw: list[np.ndarray] = []
        changes: list[ParamChange] = []
        encoders = [encode for encode, _ in _ROWS.values()]
        for kind, e in zip(kinds.tolist(), events, strict=True):
            if kind == _SCAN:
                assert isinstance(e, LaserScan)
                scan_rows.append((e.t, e.time_increment, e.scan_time))
                scan_angles.append(self._angle_index(e.angles))
                q, scale = encode_ranges(e.ranges_m)
                scales.append(scale)
                if scale:
                    codes.append(q)
                    bounds.append(bounds[-1] + q.size)
                else:
                    raw.append(q.copy())
                    bounds.append(bounds[-1])
            elif kind == _CHANGE:
                assert isinstance(e, ParamChange)
                changes.append(e)
            else:
                rows[kind].append(encoders[kind](e))
        return _Block(
            kinds,
            [np.array(r, dtype=np.float64) for r in rows],
            np.array(scan_rows, dtype=np.float64).reshape(-1, 3),
            np.array(scan_angles, dtype=np.int32),
            np.array(scales, dtype=np.float64),
            np.array(bounds, dtype=np.int64),
            np.concatenate(codes) if codes else np.zeros(0, dtype=np.uint16),
            raw,
            changes,
        )

    def _angle_index(self, angles: np.ndarray) -> int:
        """The index of ``angles`` among the distinct arrays (the last :data:`ANGLE_TRIES`
        are tried, the newest first; an older one seen again is kept again)."""
        for k in range(len(self._angles) - 1, max(len(self._angles) - ANGLE_TRIES, 0) - 1, -1):
            known = self._angles[k]
            if known is angles or np.array_equal(known, angles):
                return k
        self._angles.append(angles.copy())
        return len(self._angles) - 1
