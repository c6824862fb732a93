"""The growing 3D map: points in fixed-size chunks of numpy arrays.

A chunk holds up to ``chunk_size`` points: world positions (float32, m), the index of the
scan and of the beam each came from, the beam's time [s] and its range [m]. Only the last
chunk is ever written to, so a viewer re-sends only that one; a chunk's ``version`` counts
its writes. No Python object is kept per point.

A :meth:`MapStore.snapshot` is cheap enough to take under the pipeline's lock: the finished
chunks are shared (they are never written again) and only the open chunk's filled part is
copied (at most ``chunk_size`` points), so long reads can serialize it outside the lock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FIELDS = {
    "xyz": (np.float32, 3),
    "scan": (np.uint32, 1),
    "beam": (np.uint16, 1),
    "t": (np.float64, 1),
    "range": (np.float32, 1),
}


@dataclass
class Chunk:
    """One fixed-capacity block of map points; ``size`` of them are filled."""

    capacity: int
    size: int = 0
    version: int = 0
    data: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, (dtype, width) in FIELDS.items():
            shape = (self.capacity, width) if width > 1 else (self.capacity,)
            self.data[name] = np.empty(shape, dtype=dtype)

    def view(self, name: str) -> np.ndarray:
        """The filled part of one field (a view, not a copy)."""
        return self.data[name][: self.size]

    def frozen_copy(self) -> Chunk:
        """A copy of the filled part only (capacity = size: it takes no more points)."""
        copy = Chunk.__new__(Chunk)
        copy.capacity, copy.size, copy.version = self.size, self.size, self.version
        copy.data = {name: self.view(name).copy() for name in FIELDS}
        return copy


class MapStore:
    """Append-only chunked point storage."""

    def __init__(self, chunk_size: int = 50_000) -> None:
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0, got {chunk_size}")
        self.chunk_size = chunk_size
        self.chunks: list[Chunk] = []
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def append(
        self,
        xyz: np.ndarray,
        scan: int,
        beams: np.ndarray,
        t: np.ndarray,
        ranges: np.ndarray,
    ) -> None:
        """Append the points of one scan (all arrays of the same length N)."""
        n = len(xyz)
        start = 0
        while start < n:
            if not self.chunks or self.chunks[-1].size == self.chunks[-1].capacity:
                self.chunks.append(Chunk(self.chunk_size))
            chunk = self.chunks[-1]
            k = min(n - start, chunk.capacity - chunk.size)
            sl = slice(chunk.size, chunk.size + k)
            src = slice(start, start + k)
            chunk.data["xyz"][sl] = xyz[src]
            chunk.data["scan"][sl] = scan
            chunk.data["beam"][sl] = beams[src]
            chunk.data["t"][sl] = t[src]
            chunk.data["range"][sl] = ranges[src]
            chunk.size += k
            chunk.version += 1
            start += k
        self._count += n

    def snapshot(self) -> MapStore:
        """The map as it is now, unaffected by later appends (see the module docstring):
        the finished chunks shared, the open one copied. Cost: one copy of at most
        ``chunk_size`` points, whatever the map's size."""
        snap = MapStore(self.chunk_size)
        snap.chunks = list(self.chunks)
        if snap.chunks and snap.chunks[-1].size < self.chunk_size:
            snap.chunks[-1] = snap.chunks[-1].frozen_copy()
        snap._count = self._count
        return snap

    def field(self, name: str) -> np.ndarray:
        """All points' values of one field, concatenated (a copy)."""
        dtype, width = FIELDS[name]
        parts = [c.view(name) for c in self.chunks]
        if not parts:
            return np.empty((0, width) if width > 1 else (0,), dtype=dtype)
        return np.concatenate(parts)

    def points(self) -> np.ndarray:
        """All positions (N, 3) float32 [m], world frame."""
        return self.field("xyz")
