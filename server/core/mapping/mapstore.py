"""The map: every mapped scan kept as measured; world points are a projection of them.

A scan is kept as its ranges in whole millimetres (uint16 ``round(1000 r)``, so at most
0.5 mm off; 0 marks a beam that added no point), the time ``t0`` [s] of its first beam and
the beam period ``dt`` [s] (beam i measured at ``t0 + i dt``), its beam geometry (angles
and mount, :class:`server.core.mapping.projection.BeamGeometry`, one shared by every scan
with the same ones) and the two robot poses it is projected with, ``P_a`` and ``P_b``
(x [m], y [m], theta [rad], world frame) at its *sample times* ``t_a <= t_b``: its first
and last beam's with de-skew, its middle time twice without. Beam i's pose is::

    f = (t_i - t_a) / (t_b - t_a)   (0 when t_a = t_b)
    P_i = (x_a + f (x_b - x_a), y_a + f (y_b - y_a), theta_a + f wrap(theta_b - theta_a))

and its world point ``P_i (+) (r_i d_i + t_m)`` (:func:`projection.robot_to_world`). So a
scan costs 2 bytes per beam and :data:`PART_DTYPE` (102 bytes); world xyz exist only while
someone reads them (:meth:`Chunk.project`: viewer, exports, metrics).

Scans fill chunks of ``chunk_size`` points in order; a scan that does not fit in the open
chunk is split, by beams, between it and the next (each piece is a *part*). Appends write
only the open chunk; a chunk's ``version`` counts its writes (appends and re-projections),
``projections`` its re-projections alone.

**Re-projection** (:meth:`MapStore.reproject`): when the best trajectory revises the past
(the smoother), every part's poses are compared with that trajectory's at its sample
times. A pose change (dx, dy, dtheta) moves a point whose horizontal distance from the
robot is at most ``lever_m`` by at most ``|(dx, dy)| + lever_m |dtheta|`` (z does not
depend on the pose); a chunk in which that bound exceeds ``threshold_m`` for some part
gets the trajectory's poses for all its parts. The pipeline compares only the chunks that
:mod:`server.core.mapping.follow_bounds` cannot rule out.

A :meth:`MapStore.snapshot` is cheap enough to take under the pipeline's lock: finished
chunks are shared and only the open chunk's filled part is copied (at most ``chunk_size``
ranges). Nothing writes a shared chunk: a re-projection replaces the chunk object in the
live store (its ranges shared, its parts copied), so a snapshot keeps the poses it had.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from drivers.angles import wrap_angle
from server.core.mapping.projection import BeamGeometry, robot_to_world

#: Largest range a part can keep [m] (uint16 millimetres).
MAX_RANGE_M = 65.535

#: One part of a scan: the pipeline's scan index, ``t0`` and ``dt`` [s], its geometry
#: (index into :attr:`MapStore.geometries`), its first beam and the number of beams it
#: spans, where its ranges start in the chunk's range buffer, its first point's index in
#: the chunk and its point count, the sample times ``ts`` [s] and poses (x, y, theta).
PART_DTYPE = np.dtype(
    [
        ("scan", "<u4"),
        ("t0", "<f8"),
        ("dt", "<f8"),
        ("geometry", "<u2"),
        ("beam0", "<u2"),
        ("beams", "<u2"),
        ("offset", "<u4"),
        ("first", "<u4"),
        ("points", "<u4"),
        ("ts", "<f8", (2,)),
        ("poses", "<f8", (2, 3)),
    ]
)

#: (N,) times [s] -> (N, 3) poses (x, y, theta): a trajectory to project with.
PosesAt = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Points:
    """Projected map points: ``xyz`` (N, 3) float32 [m] world, ``scan`` (N,) uint32 scan
    index, ``beam`` (N,) uint16, ``t`` (N,) float64 beam time [s], ``range`` (N,) float32 [m]
    (the kept millimetres)."""

    xyz: np.ndarray
    scan: np.ndarray
    beam: np.ndarray
    t: np.ndarray
    range: np.ndarray

    @classmethod
    def empty(cls) -> Points:
        """No points."""
        return cls(
            np.zeros((0, 3), np.float32),
            np.zeros(0, np.uint32),
            np.zeros(0, np.uint16),
            np.zeros(0),
            np.zeros(0, np.float32),
        )

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def concatenate(cls, parts: list[Points]) -> Points:
        """One block of several, in order."""
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in FIELDS))


#: The per-point fields of :class:`Points`.
FIELDS = ("xyz", "scan", "beam", "t", "range")


class Chunk:
    """Up to ``capacity`` map points, kept as the scan parts they come from (module
    docstring); ``size`` points are filled. Read with :meth:`project`."""

    def __init__(self, capacity: int, geometries: list[BeamGeometry]) -> None:
        self.capacity = capacity
        self.size = 0
        self.version = 0
        self.projections = 0
        self.geometries = geometries  # the store's list (append-only)
        self.parts = np.empty(16, dtype=PART_DTYPE)
        self.n_parts = 0
        self.ranges = np.empty(1024, dtype=np.uint16)
        self.n_ranges = 0

    @property
    def filled_parts(self) -> np.ndarray:
        """The parts so far (a view)."""
        return self.parts[: self.n_parts]

    def add(
        self,
        scan: int,
        t0: float,
        dt: float,
        geometry: int,
        beam0: int,
        points: int,
        ts: tuple[float, float],
        poses: np.ndarray,
        dense_mm: np.ndarray,
    ) -> None:
        """Append one part (:data:`PART_DTYPE`'s fields but ``beams``, ``offset`` and
        ``first``, which are set here) with its ranges over the beams it spans."""
        if self.n_parts == len(self.parts):
            self.parts = np.concatenate([self.parts, np.empty_like(self.parts)])
        n = len(dense_mm)
        while self.n_ranges + n > len(self.ranges):
            self.ranges = np.concatenate([self.ranges, np.empty_like(self.ranges)])
        # one record from a tuple in field order: a tenth of the cost of field by field
        self.parts[self.n_parts] = (
            scan,
            t0,
            dt,
            geometry,
            beam0,
            n,
            self.n_ranges,
            self.size,
            points,
            ts,
            poses,
        )
        self.ranges[self.n_ranges : self.n_ranges + n] = dense_mm
        self.n_parts += 1
        self.n_ranges += n
        self.size += points
        self.version += 1

    def compact(self) -> Chunk:
        """A copy of the filled part only (for a snapshot, or a chunk that is full)."""
        copy = Chunk.__new__(Chunk)
        copy.__dict__.update(self.__dict__)
        copy.parts = self.filled_parts.copy()
        copy.ranges = self.ranges[: self.n_ranges].copy()
        return copy

    def with_poses(self, poses: np.ndarray) -> Chunk:
        """A re-projected chunk: the parts' poses (n_parts, 2, 3) replaced, the ranges
        shared, ``version`` and ``projections`` one up."""
        copy = Chunk.__new__(Chunk)
        copy.__dict__.update(self.__dict__)
        copy.parts = self.parts.copy()
        copy.parts["poses"][: self.n_parts] = poses
        copy.version += 1
        copy.projections += 1
        return copy

    def last_time(self, q: int) -> float:
        """The time [s] of the last point of the part that holds point ``q``: at or after
        point ``q``'s own, within one scan (a part's beam span ends at a point)."""
        parts = self.filled_parts
        j = int(np.searchsorted(parts["first"], q, side="right")) - 1
        p = parts[j]
        return float(p["t0"] + (int(p["beam0"]) + int(p["beams"]) - 1) * p["dt"])

    @property
    def t_span(self) -> tuple[float, float]:
        """Beam times [s] of the first and last point ((nan, nan) when empty)."""
        if not self.size:
            return float("nan"), float("nan")
        p = self.parts[0]
        return float(p["t0"] + int(p["beam0"]) * p["dt"]), self.last_time(self.size - 1)

    def project(
        self, lo: int = 0, hi: int | None = None, poses_at: PosesAt | None = None
    ) -> Points:
        """Points ``[lo, hi)`` of the chunk, projected with the parts' poses, or with the
        poses of ``poses_at`` at their sample times (module docstring)."""
        hi = self.size if hi is None else min(hi, self.size)
        if lo >= hi:
            return Points.empty()
        parts = self.filled_parts
        p_lo = int(np.searchsorted(parts["first"], lo, side="right")) - 1
        p_hi = int(np.searchsorted(parts["first"], hi, side="left"))
        sel = parts[p_lo:p_hi]
        spans = sel["beams"].astype(np.int64)
        rep = np.repeat(np.arange(len(sel)), spans)
        within = np.arange(int(spans.sum())) - np.repeat(np.cumsum(spans) - spans, spans)
        mm = self.ranges[sel["offset"].astype(np.int64)[rep] + within]
        keep = mm != 0
        cut = slice(lo - int(sel["first"][0]), hi - int(sel["first"][0]))
        part_of = rep[keep][cut]
        beam = (sel["beam0"][part_of] + within[keep][cut]).astype(np.uint16)
        r = mm[keep][cut].astype(np.float64) * 1e-3
        t = sel["t0"][part_of] + beam * sel["dt"][part_of]
        # the pose of each beam (module docstring), per part: P_a, P_b - P_a, 1 / span
        ts = sel["ts"]
        poses = sel["poses"] if poses_at is None else poses_at(ts.reshape(-1)).reshape(-1, 2, 3)
        a = poses[:, 0]
        d = poses[:, 1] - a
        d[:, 2] = wrap_angle(d[:, 2])
        span = ts[:, 1] - ts[:, 0]
        inv = np.divide(1.0, span, out=np.zeros_like(span), where=span > 0.0)
        f = (t - ts[part_of, 0]) * inv[part_of]
        pose = a[part_of] + f[:, None] * d[part_of]
        gids = sel["geometry"]
        if (gids == gids[0]).all():
            g = self.geometries[int(gids[0])]
            p_r = r[:, None] * g.directions[beam] + g.mount[:3, 3]
        else:
            p_r = np.empty((len(r), 3))
            for gid in np.unique(gids):
                g = self.geometries[int(gid)]
                m = gids[part_of] == gid
                p_r[m] = r[m, None] * g.directions[beam[m]] + g.mount[:3, 3]
        return Points(
            robot_to_world(p_r, pose), sel["scan"][part_of], beam, t, r.astype(np.float32)
        )


def pose_change(a: np.ndarray, b: np.ndarray, lever_m: float) -> np.ndarray:
    """The bound ``|(dx, dy)| + lever_m |wrap(dtheta)|`` [m] on how far a point within
    ``lever_m`` of the robot moves when its pose goes from ``a`` to ``b`` (..., 3)."""
    d = b - a
    return np.hypot(d[..., 0], d[..., 1]) + lever_m * np.abs(wrap_angle(d[..., 2]))


@dataclass(frozen=True)
class Reprojection:
    """What :meth:`MapStore.reproject` did: the chunks it re-projected (``changed``), the
    chunks it compared (``compared``) and how far each of them was moved (``moved_m``, the
    largest :func:`pose_change` of its parts [m]; 0 for an empty chunk)."""

    changed: list[int]
    compared: np.ndarray
    moved_m: np.ndarray


class MapStore:
    """The chunked store of mapped scans (module docstring)."""

    def __init__(self, chunk_size: int = 50_000) -> None:
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0, got {chunk_size}")
        self.chunk_size = chunk_size
        self.chunks: list[Chunk] = []
        self.geometries: list[BeamGeometry] = []
        #: The same object for a store and its snapshots: "is this still the same map?"
        self.lineage = object()
        self._count = 0

    def __len__(self) -> int:
        return self._count

    @property
    def open_index(self) -> int:
        """The chunk the next append writes first (a new one when the last is full)."""
        n = len(self.chunks)
        return n - 1 if n and self.chunks[-1].size < self.chunk_size else n

    def _geometry_id(self, geometry: BeamGeometry) -> int:
        for i in range(len(self.geometries) - 1, -1, -1):
            if self.geometries[i] is geometry:
                return i
        if len(self.geometries) > np.iinfo(np.uint16).max:
            raise ValueError("too many beam geometries in one map")
        self.geometries.append(geometry)
        return len(self.geometries) - 1

    def append(
        self,
        scan: int,
        t0: float,
        dt: float,
        geometry: BeamGeometry,
        beams: np.ndarray,
        ranges: np.ndarray,
        ts: tuple[float, float],
        poses: np.ndarray,
    ) -> None:
        """Append one scan's map points: beam indices ``beams`` (strictly ascending) with ranges
        ``ranges`` [m] (in (0, :data:`MAX_RANGE_M`]), beam i at ``t0 + i dt`` [s] under
        ``geometry``, projected with ``poses`` (2, 3) at the sample times ``ts`` [s]."""
        n = len(beams)
        if n == 0:
            return
        # whole millimetres in [1, MAX_RANGE_M * 1000] (np.clip's result, without its overhead)
        mm = np.minimum(np.maximum(np.rint(np.asarray(ranges) * 1000.0), 1), MAX_RANGE_M * 1000)
        mm = mm.astype(np.uint16)
        beams = np.asarray(beams, dtype=np.int64)
        gid = self._geometry_id(geometry)
        start = 0
        while start < n:
            if not self.chunks or self.chunks[-1].size == self.chunk_size:
                self.chunks.append(Chunk(self.chunk_size, self.geometries))
            chunk = self.chunks[-1]
            k = min(n - start, chunk.capacity - chunk.size)
            b = beams[start : start + k]
            b0, b1 = int(b[0]), int(b[-1])
            if b1 - b0 + 1 == k:  # no beam missing: the ranges are the dense span
                dense = mm[start : start + k]
            else:
                dense = np.zeros(b1 - b0 + 1, dtype=np.uint16)
                dense[b - b0] = mm[start : start + k]
            chunk.add(scan, t0, dt, gid, b0, k, ts, poses, dense)
            if chunk.size == self.chunk_size:
                self.chunks[-1] = chunk.compact()  # full: drop the spare buffer
            start += k
        self._count += n

    def snapshot(self) -> MapStore:
        """The map as it is now, unaffected by later appends and re-projections (module
        docstring). Cost: one copy of at most ``chunk_size`` ranges and the open chunk's
        parts, whatever the map's size."""
        snap = MapStore.__new__(MapStore)
        snap.__dict__.update(self.__dict__)
        snap.chunks = list(self.chunks)  # the geometries are shared: they only grow
        if snap.chunks and snap.chunks[-1].size < self.chunk_size:
            snap.chunks[-1] = snap.chunks[-1].compact()
        return snap

    def reproject(
        self,
        poses_at: PosesAt,
        threshold_m: float,
        lever_m: float,
        indices: Sequence[int] | np.ndarray | None = None,
    ) -> Reprojection:
        """Compare the chunks ``indices`` (default: every chunk) with ``poses_at`` and
        re-project those it moves by more than ``threshold_m`` [m] (the bound of
        :func:`pose_change` with ``lever_m`` [m])."""
        idx = np.arange(len(self.chunks)) if indices is None else np.asarray(indices, dtype=int)
        moved_m = np.zeros(len(idx))
        parts = [self.chunks[i].filled_parts for i in idx.tolist()]
        counts = np.array([len(p) for p in parts], dtype=int)
        if not counts.sum():
            return Reprojection([], idx, moved_m)
        ts = np.concatenate([p["ts"] for p in parts])
        old = np.concatenate([p["poses"] for p in parts])
        new = poses_at(ts.reshape(-1)).reshape(-1, 2, 3)
        moved = pose_change(old, new, lever_m).max(axis=1)
        starts = np.cumsum(counts) - counts
        filled = counts > 0
        moved_m[filled] = np.maximum.reduceat(moved, starts[filled])
        changed = []
        for j in np.flatnonzero(moved_m > threshold_m).tolist():
            i, lo = int(idx[j]), starts[j]
            self.chunks[i] = self.chunks[i].with_poses(new[lo : lo + counts[j]])
            changed.append(i)
        return Reprojection(changed, idx, moved_m)

    def project(self, poses_at: PosesAt | None = None) -> Points:
        """Every point, projected with the kept poses or with ``poses_at`` (a copy: for
        metrics, tests and small maps; exports stream chunk by chunk)."""
        return Points.concatenate([c.project(poses_at=poses_at) for c in self.chunks])

    def field(self, name: str) -> np.ndarray:
        """All points' values of one field of :class:`Points` (a copy)."""
        if name not in FIELDS:
            raise KeyError(f"no map field {name!r}; one of {', '.join(FIELDS)}")
        return getattr(self.project(), name)

    def points(self) -> np.ndarray:
        """All positions (N, 3) float32 [m], world frame."""
        return self.project().xyz
