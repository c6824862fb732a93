"""Which map chunks can have moved: bounds that spare comparing the whole map with the smoother.

The map follows the smoother (:meth:`server.core.mapping.mapstore.MapStore.reproject`): a
chunk is re-projected once some part's kept poses are more than ``threshold`` from the
smoothed ones, by the bound ``|(dx, dy)| + L |dtheta|`` of
:func:`server.core.mapping.mapstore.pose_change` (``L`` the lever, metres). Comparing
every chunk after every smoother update costs time in proportion to the map, though most of
it did not move. :class:`FollowBounds` keeps, per chunk, an upper bound ``b_i`` on that
distance; only the chunks whose bound reaches the threshold are compared. The others could
not have been re-projected, so the map is the same as with every chunk compared.

The smoothed pose is ``P(t) = C(t) (+) O(t)`` (:meth:`server.core.estimation.smoother.
Smoother.poses_at`): corrections ``C`` (x, y, theta), linear in time between the keyframe
times ``t_k`` (theta unwrapped), applied to the odometry pose ``O`` (linear between its
readings). When the estimate changes from ``C`` to ``C'`` (keyframes are only added, so
``C`` is linear between the new keyframe times too), ``d_k = C'_k - C(t_k)`` and for
``t_k <= t <= t_{k+1}``::

    |P'(t) - P(t)|_L <= max(|dxy_k|, |dxy_k+1|) + max(|dth_k|, |dth_k+1|) (|O(t)| + L)

(``C'(t) (+) O(t)`` and ``C(t) (+) O(t)`` differ by ``dxy(t)`` and by ``O``'s position
turned through ``dth(t)``, which moves it by at most ``|dth(t)| |O(t)|``). Over a chunk
whose sample times lie in keyframe intervals ``a..b``, with ``R`` the largest ``|O|`` of
the odometry readings that bracket its span::

    beta = max_{a..b+1} |dxy| + max_{a..b+1} |dth| (R + L)

and by the triangle inequality the chunk's bound grows by ``beta`` at each change of the
estimate. It becomes the measured distance when the chunk is compared, and 0 when it is
re-projected (or kept with the current estimate's poses). A chunk with scans kept with
other poses (the EKF's: before the smoother's first keyframe, while catching up; or the
odometry held past its last reading, which later readings move), or re-projected by anyone
else, or any chunk once the lever changes, has no bound (infinity) until it is compared.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.angles import wrap_angle
from server.core.mapping.mapstore import MapStore
from server.core.mapping.trajectory import TrajectoryLog

#: A bound this close below the threshold [m] is compared all the same (rounding).
MARGIN_M = 1e-9


class FollowBounds:
    """Per map chunk, an upper bound [m] on how far its kept poses are from the smoothed
    ones (module docstring)."""

    def __init__(self) -> None:
        #: the bound of each chunk of the store [m] (inf: unknown)
        self.bound = np.zeros(0)
        #: per chunk: sample-time span (lo, hi) [s] and odometry radius R [m] (final for
        #: the chunks before ``_final``, which are full)
        self._span = np.zeros((0, 2))
        self._radius = np.zeros(0)
        self._final = 0
        #: per chunk, the re-projections it had when last bounded
        self._projections: list[int] = []
        self._corrections: TrajectoryLog | None = None
        self._lever_m = math.nan
        #: chunks compared so far, and comparisons (:meth:`compared` calls)
        self.chunks_compared = 0
        self.comparisons = 0

    def estimate(
        self, store: MapStore, corrections: TrajectoryLog, odometry: TrajectoryLog, lever_m: float
    ) -> None:
        """The smoother's estimate is now ``corrections`` (its keyframes' log, replaced at
        every change: the same object means the same estimate) over ``odometry``; grow
        every chunk's bound by its ``beta``."""
        self._resize(store)
        if lever_m != self._lever_m:
            self.bound[:] = np.inf
            self._lever_m = lever_m
        old, self._corrections = self._corrections, corrections
        if old is corrections or not len(self.bound):
            return
        if old is None or len(old) == 0 or len(corrections) == 0:
            self.bound[:] = np.inf
            return
        new = corrections.array
        was = old.interpolate(new[:, 0])
        dxy = np.hypot(new[:, 1] - was[:, 0], new[:, 2] - was[:, 1])
        dth = np.abs(wrap_angle(new[:, 3] - was[:, 2]))
        self._refresh_spans(store, odometry)
        t_k = new[:, 0]
        n = len(t_k)
        # the keyframe intervals a..b holding each span, and the keyframe after b
        a = np.clip(np.searchsorted(t_k, self._span[:, 0], "right") - 1, 0, n - 1)
        b = np.clip(np.searchsorted(t_k, self._span[:, 1], "right"), 0, n - 1)
        beta = _range_max(dxy, a, b) + _range_max(dth, a, b) * (self._radius + lever_m)
        self.bound += beta

    def unknown(self, store: MapStore, first_chunk: int) -> None:
        """Scans were kept in the chunks from ``first_chunk`` on with poses these bounds do
        not follow (scans kept with the current estimate's poses need no call: their
        distance is 0, the chunk's bound stands)."""
        self._resize(store)
        self.bound[first_chunk:] = np.inf

    def candidates(self, store: MapStore, threshold_m: float) -> np.ndarray:
        """The chunks to compare: a bound at or near ``threshold_m``, or re-projected by
        someone else since they were last bounded."""
        self._resize(store)
        outside = [i for i, c in enumerate(store.chunks) if c.projections != self._projections[i]]
        self.bound[outside] = np.inf
        return np.flatnonzero(self.bound > threshold_m - MARGIN_M)

    def compared(
        self, store: MapStore, indices: np.ndarray, moved_m: np.ndarray, changed: list[int]
    ) -> None:
        """The chunks ``indices`` were compared (their distances ``moved_m`` [m]); those in
        ``changed`` were re-projected with the estimate's poses."""
        self._resize(store)
        self.bound[indices] = moved_m
        self.bound[changed] = 0.0
        self.chunks_compared += len(indices)
        self.comparisons += 1
        for i in np.asarray(indices).tolist():
            self._projections[i] = store.chunks[i].projections

    def _resize(self, store: MapStore) -> None:
        n, have = len(store.chunks), len(self.bound)
        if n > have:
            self.bound = np.concatenate([self.bound, np.zeros(n - have)])
            self._span = np.concatenate([self._span, np.zeros((n - have, 2))])
            self._radius = np.concatenate([self._radius, np.zeros(n - have)])
            self._projections += [store.chunks[i].projections for i in range(have, n)]

    def _refresh_spans(self, store: MapStore, odometry: TrajectoryLog) -> None:
        """Spans and radii of the chunks not final yet (the open one is growing)."""
        odo = odometry.array
        t = odo[:, 0]
        r = np.hypot(odo[:, 1], odo[:, 2])
        for i in range(self._final, len(store.chunks)):
            ts = store.chunks[i].filled_parts["ts"]
            if not len(ts) or not len(t):
                self._span[i] = (-np.inf, np.inf)
                self._radius[i] = np.inf
                continue
            lo, hi = float(ts.min()), float(ts.max())
            j0 = max(int(np.searchsorted(t, lo, "right")) - 1, 0)
            j1 = min(int(np.searchsorted(t, hi, "left")) + 1, len(t))
            self._span[i] = (lo, hi)
            # beyond the last reading O(t) is held: the bracket's readings still bound it
            self._radius[i] = float(r[j0:j1].max()) if j1 > j0 else float(r[-1])
            if i == self._final and i < len(store.chunks) - 1 and t[-1] >= hi:
                self._final = i + 1


def _range_max(v: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``max(v[a_i .. b_i])`` for each i (inclusive; ``a_i <= b_i``)."""
    idx = np.empty(2 * len(a), dtype=np.int64)
    idx[0::2], idx[1::2] = a, b + 1
    ext = np.append(v, 0.0)  # b + 1 may be len(v)
    return np.maximum.reduceat(ext, idx)[0::2]
