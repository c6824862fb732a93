"""The map at building scale: one point per occupied voxel, in tiles sent incrementally.

What a browser holds grows with the mapped surface, not with time. Each map point p
(world frame, metres) falls in voxel i = floor(p / v) (v = ``voxel_m``); a voxel is shown
as the *first* point that fell in it (with that point's time and range, for colouring),
so a voxel never changes once it exists and driving the same corridor again adds nothing.
Voxels are grouped in square tiles of ``tile_m`` (floor(i_x / T), floor(i_y / T),
T = round(tile_m / v) voxels): one scene node per tile, ``/map/voxels/tile_<x>_<y>``,
re-sent only when it gained voxels (or when the colours or the section change).

The full-resolution map stays in the pipeline's :class:`MapStore` for exports and the API;
this layer only reads a :meth:`MapStore.snapshot` of it, outside the pipeline's lock
(:meth:`VoxelLayer.update`): :meth:`VoxelLayer.take` projects the points added since the
last call, :meth:`VoxelLayer.ingest` voxelizes them. When a chunk it took from was
re-projected (the map follows the smoother), the tiles are rebuilt from the whole snapshot
in map order and only the tiles whose voxels changed are re-sent.

Voxel keys pack (i_x, i_y, i_z) + 2^20 into 21 bits each of an int64 (+-2^20 voxels:
52 km at 5 cm).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import viser

from server.core.mapping.mapstore import MapStore, Points
from server.core.mapping.trajectory import PoseStdLog
from web.colouring import MapStyle, Section

OFFSET = 1 << 20
#: At most this many new map points are copied per :meth:`VoxelLayer.take` (bounds the
#: time the pipeline is held; a large backlog, e.g. after a voxel size change, is taken
#: over several ticks).
TAKE_POINTS = 200_000


def voxel_keys(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray) -> np.ndarray:
    """Packed int64 keys of voxel indices (see the module docstring)."""
    return ((ix + OFFSET) << 42) | ((iy + OFFSET) << 21) | (iz + OFFSET)


@dataclass
class Tile:
    """The voxels of one tile, sorted by key: first point xyz (float32), its time t [s]
    and range [m]; ``dirty`` when it changed since it was last sent."""

    keys: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.float32))
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rng: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.float32))
    dirty: bool = False

    def merge(self, keys: np.ndarray, xyz: np.ndarray, t: np.ndarray, rng: np.ndarray) -> int:
        """Add the voxels whose ``keys`` (sorted, unique) are new; return how many."""
        pos = np.searchsorted(self.keys, keys)
        known = pos < len(self.keys)
        known[known] = self.keys[pos[known]] == keys[known]
        new = ~known
        count = int(new.sum())
        if count:
            keys_all = np.concatenate([self.keys, keys[new]])
            order = np.argsort(keys_all, kind="stable")
            self.keys = keys_all[order]
            self.xyz = np.concatenate([self.xyz, xyz[new]])[order]
            self.t = np.concatenate([self.t, t[new]])[order]
            self.rng = np.concatenate([self.rng, rng[new]])[order]
            self.dirty = True
        return count


@dataclass(frozen=True)
class NewPoints:
    """Map points projected by :meth:`VoxelLayer.take` (``reset``: the map was replaced)."""

    xyz: np.ndarray
    t: np.ndarray
    rng: np.ndarray
    reset: bool = False
    #: map points taken once these are voxelized (what :attr:`VoxelLayer.backlog` counts)
    upto: int = 0


class VoxelLayer:
    """The voxel tiles (see the module docstring)."""

    def __init__(
        self,
        scene: viser.SceneApi,
        voxel_m: float = 0.05,
        tile_m: float = 4.0,
        style: MapStyle | None = None,
    ) -> None:
        if not voxel_m > 0 or not tile_m >= voxel_m:
            raise ValueError(f"need 0 < voxel_m <= tile_m, got {voxel_m}, {tile_m}")
        self._scene = scene
        self.voxel_m = voxel_m
        self.tile_m = tile_m
        self.style = style or MapStyle()
        self.section = Section()
        self.walls = np.zeros((0, 2, 3), dtype=np.float32)
        #: the pose's s.d. over time, for the ``along-track σ`` colours (set by the viewer)
        self.pose_std: PoseStdLog | None = None
        self.visible = True
        self.tiles: dict[tuple[int, int], Tile] = {}
        self._handles: dict[tuple[int, int], viser.PointCloudHandle] = {}
        self._lineage: object | None = None
        self._count = 0  # points of the last store read
        self._taken = 0  # points taken (projected)
        self._voxelized = 0  # points taken whose voxels are in the tiles
        self._projections: dict[int, int] = {}  # chunk taken from -> its projections then
        #: Points sent to browsers so far (each tile send counts its points).
        self.points_sent = 0

    # -- reading the map (a snapshot, outside the pipeline's lock) --------------------------
    def update(self, store: MapStore) -> int:
        """Follow ``store`` (a :meth:`MapStore.snapshot`): rebuild the tiles if a chunk
        taken from was re-projected, else voxelize up to :data:`TAKE_POINTS` new points;
        return the number of new voxels."""
        if store.lineage is self._lineage and any(
            store.chunks[c].projections != n for c, n in self._projections.items()
        ):
            self._rebuild(store)
            return 0
        return self.ingest(self.take(store))

    def take(self, store: MapStore) -> NewPoints | None:
        """Project up to :data:`TAKE_POINTS` map points added since the last call (None if
        there are none). A new map (a restarted replay) starts over."""
        reset = store.lineage is not self._lineage
        if reset:
            self._lineage, self._taken, self._voxelized = store.lineage, 0, 0
            self._projections.clear()
        self._count = n = len(store)
        if n <= self._taken:
            return NewPoints(*_empty(), reset=True) if reset else None
        start, stop = self._taken, min(n, self._taken + TAKE_POINTS)
        parts = []
        size = store.chunk_size
        for c in range(start // size, (stop - 1) // size + 1):
            chunk = store.chunks[c]
            lo, hi = max(start - c * size, 0), min(stop - c * size, chunk.size)
            parts.append(chunk.project(lo, hi))
            self._projections[c] = chunk.projections
        self._taken = stop
        pts = Points.concatenate(parts)
        return NewPoints(pts.xyz, pts.t, pts.range, reset, upto=stop)

    def _rebuild(self, store: MapStore) -> None:
        """The tiles anew from the points taken so far, projected as ``store`` has them
        now; only the tiles whose voxels changed are marked for sending."""
        old, self.tiles = self.tiles, {}
        size = store.chunk_size
        for c in range(-(-self._taken // size)):
            chunk = store.chunks[c]
            pts = chunk.project(0, min(self._taken - c * size, chunk.size))
            self._merge(pts.xyz, pts.t, pts.range)
            self._projections[c] = chunk.projections
        for key, tile in self.tiles.items():
            before = old.pop(key, None)
            tile.dirty = before is None or not (
                np.array_equal(before.keys, tile.keys) and np.array_equal(before.xyz, tile.xyz)
            )
            if not tile.dirty and before is not None:
                tile.dirty = before.dirty
        for key in old:  # tiles left empty
            handle = self._handles.pop(key, None)
            if handle is not None:
                handle.remove()

    @property
    def backlog(self) -> int:
        """Map points (of the last store read) not yet voxelized: 0 only once the last
        points taken are in the tiles (another thread may read it during a merge)."""
        return self._count - self._voxelized

    # -- voxelizing ----------------------------------------------------------------------------
    def ingest(self, new: NewPoints | None) -> int:
        """Voxelize ``new``; return the number of new voxels."""
        if new is None:
            return 0
        if new.reset:
            self.clear()
        added = self._merge(new.xyz, new.t, new.rng)
        self._voxelized = new.upto
        return added

    def _merge(self, xyz: np.ndarray, t: np.ndarray, rng: np.ndarray) -> int:
        """Voxelize points into the tiles; the number of new voxels."""
        if len(xyz) == 0:
            return 0
        idx = np.floor(xyz / self.voxel_m).astype(np.int64)
        keys = voxel_keys(idx[:, 0], idx[:, 1], idx[:, 2])
        ukeys, first = np.unique(keys, return_index=True)  # first: the earliest point
        per_tile = max(round(self.tile_m / self.voxel_m), 1)
        tx = idx[first, 0] // per_tile
        ty = idx[first, 1] // per_tile
        tile_ids = (tx + OFFSET) << 21 | (ty + OFFSET)
        order = np.argsort(tile_ids, kind="stable")  # keeps each tile's keys sorted
        tile_ids, ukeys, first = tile_ids[order], ukeys[order], first[order]
        bounds = np.flatnonzero(np.diff(tile_ids)) + 1
        added = 0
        for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, len(ukeys)], strict=True):
            tid = int(tile_ids[lo])
            key = ((tid >> 21) - OFFSET, (tid & ((1 << 21) - 1)) - OFFSET)
            sel = first[lo:hi]
            tile = self.tiles.setdefault(key, Tile())
            added += tile.merge(ukeys[lo:hi], xyz[sel], t[sel], rng[sel])
        return added

    @property
    def voxel_count(self) -> int:
        """Voxels held (what the browser holds with no section)."""
        return sum(len(t.keys) for t in self.tiles.copy().values())

    # -- what the browser shows ---------------------------------------------------------------
    def send(self) -> int:
        """Send the dirty tiles; return the points sent."""
        sent = 0
        for key, tile in self.tiles.items():
            if not tile.dirty:
                continue
            tile.dirty = False
            keep = self.section.mask(tile.xyz)
            xyz = tile.xyz[keep]
            colors = self.style.colors(xyz, tile.t[keep], tile.rng[keep], self.walls, self.pose_std)
            handle = self._handles.get(key)
            if handle is not None:
                handle.points = xyz
                handle.colors = colors
            else:
                self._handles[key] = self._scene.add_point_cloud(
                    f"/map/voxels/tile_{key[0]}_{key[1]}",
                    xyz,
                    colors,
                    point_size=self.style.point_size,
                    point_shape="square",
                    precision="float32",
                    point_shading="flat",
                    visible=self.visible,
                )
            sent += len(xyz)
        self.points_sent += sent
        return sent

    def shown(self) -> np.ndarray:
        """The points shown now (M, 3) float32: every voxel inside the section."""
        parts = [t.xyz[self.section.mask(t.xyz)] for t in self.tiles.copy().values()]
        return np.concatenate(parts) if parts else np.zeros((0, 3), dtype=np.float32)

    def extent(self) -> tuple[float, float, float, float] | None:
        """(x_min, x_max, y_min, y_max) [m] of every voxel, None while there is none."""
        parts = [t.xyz for t in self.tiles.copy().values() if len(t.xyz)]
        if not parts:
            return None
        lo = np.min([p[:, :2].min(axis=0) for p in parts], axis=0)
        hi = np.max([p[:, :2].max(axis=0) for p in parts], axis=0)
        return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])

    def _mark_all(self) -> None:
        for tile in self.tiles.values():
            tile.dirty = True

    def restyle(self, style: MapStyle) -> None:
        """New colours or point size (a colour change re-sends every tile)."""
        if style == self.style:
            return
        recolor = style.colour_key() != self.style.colour_key()
        self.style = style
        for handle in self._handles.values():
            handle.point_size = style.point_size
        if recolor:
            self._mark_all()

    def set_walls(self, walls: np.ndarray) -> None:
        """The wall segments for the ``wall distance`` colours."""
        changed = walls.shape != self.walls.shape or not np.array_equal(walls, self.walls)
        self.walls = walls
        if changed and self.style.color_mode == "wall distance":
            self._mark_all()

    def set_section(self, section: Section) -> None:
        """Show only the points inside ``section`` (re-sends every tile)."""
        if section != self.section:
            self.section = section
            self._mark_all()

    def set_voxel_size(self, voxel_m: float) -> None:
        """Change the voxel size: the tiles are rebuilt from the whole map."""
        if not voxel_m > 0:
            raise ValueError(f"voxel size must be > 0, got {voxel_m}")
        if voxel_m != self.voxel_m:
            self.clear()
            self._taken = self._voxelized = 0
            self._projections.clear()
            self.voxel_m = voxel_m  # last: a reader seeing the new size sees it applied

    def set_visible(self, visible: bool) -> None:
        """Show or hide every tile."""
        self.visible = visible
        for handle in self._handles.values():
            handle.visible = visible

    def clear(self) -> None:
        """Drop every tile and its scene node."""
        for handle in self._handles.values():
            handle.remove()
        self._handles.clear()
        self.tiles.clear()


def _empty() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.zeros((0, 3), dtype=np.float32), np.zeros(0), np.zeros(0, dtype=np.float32)
