"""The session's event history: every event the pipeline consumed, kept in memory, lossless.

A whole-history re-tune (:mod:`server.app.retune`) feeds these events again through a fresh
pipeline, so they must come back *equal* to the consumed ones (bit for bit) and cost little
memory over hours of mapping.

Laser scans dominate (10 scans/s of 682 beams against some 30 small events/s), so they are
stored compactly and everything else as the event objects themselves:

- ranges as uint16 decimal fixed point: q = rint(r x s) for the first scale s in
  :data:`RANGE_SCALES` [1/m] (1000: the Hokuyo's millimetres, r = mm / 1000.0; 10000: the
  Robotino's 0.1 mm ``/data/scan0``) for which q / s == r holds for every finite beam
  exactly and q < 65535; NaN is q = 65535. A scan no scale gives back exactly (or one with
  an infinite or negative range) keeps its float64 ranges.
- beam angles once per distinct array (a laser sends the same angles with every scan):
  each scan refers to the last distinct array.

Memory per hour: 36,000 scans x (2 B x beams + about 150 B per record) plus about 450 B per
other event (``benchmarks/retune.py`` measures it: ``history_mb_per_hour``).

Thread safety: one thread appends (the session thread, under the session's lock); any
thread may read the events below a length it read before (records are never changed).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from server.core.events import Event, LaserScan

#: Fixed-point scales tried for scan ranges [1/m], in order.
RANGE_SCALES = (1000.0, 10000.0)
#: The uint16 code of a NaN range (no return).
NAN_CODE = 65535


class _Scan:
    """A LaserScan as stored: ``ranges`` uint16 codes at ``scale`` or float64 (scale 0)."""

    __slots__ = ("angles", "ranges", "scale", "scan_time", "t", "time_increment")

    def __init__(
        self,
        t: float,
        angles: np.ndarray,
        ranges: np.ndarray,
        scale: float,
        time_increment: float,
        scan_time: float,
    ) -> None:
        self.t = t
        self.angles = angles
        self.ranges = ranges
        self.scale = scale
        self.time_increment = time_increment
        self.scan_time = scan_time

    def event(self) -> LaserScan:
        """The LaserScan this stands for (equal to the appended one)."""
        if self.scale:
            r = self.ranges / self.scale
            r[self.ranges == NAN_CODE] = np.nan
        else:
            r = self.ranges.copy()
        return LaserScan(self.t, self.angles, r, self.time_increment, self.scan_time)


def encode_ranges(ranges: np.ndarray) -> tuple[np.ndarray, float]:
    """(codes, scale): uint16 fixed point at the first exact scale of :data:`RANGE_SCALES`,
    or (a float64 copy, 0.0) when none gives every range back exactly."""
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
    return r.copy(), 0.0


class EventLog:
    """Append-only, lossless history of pipeline events (see the module docstring)."""

    def __init__(self) -> None:
        self._items: list[Event | _Scan] = []
        self._angles: np.ndarray | None = None
        self._bytes = 0

    def __len__(self) -> int:
        return len(self._items)

    @property
    def nbytes(self) -> int:
        """Bytes held by the scans' range and angle arrays (the bulk of the history)."""
        return self._bytes

    def append(self, event: Event) -> None:
        """Keep ``event`` (a scan in compact form)."""
        if isinstance(event, LaserScan):
            angles = event.angles
            last = self._angles
            if last is None or not (last is angles or np.array_equal(last, angles)):
                last = self._angles = angles.copy()
                self._bytes += last.nbytes
            codes, scale = encode_ranges(event.ranges_m)
            self._bytes += codes.nbytes
            self._items.append(
                _Scan(event.t, last, codes, scale, event.time_increment, event.scan_time)
            )
        else:
            self._items.append(event)

    def events(self, start: int = 0, stop: int | None = None) -> Iterator[Event]:
        """The events ``start`` to ``stop`` (default: the length now), equal to the ones
        appended."""
        stop = len(self._items) if stop is None else stop
        for i in range(start, stop):
            item = self._items[i]
            yield item.event() if isinstance(item, _Scan) else item
