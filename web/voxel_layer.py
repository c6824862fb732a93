"""The map at building scale: one point per occupied voxel, in tiles sent incrementally.

What a browser holds grows with the mapped surface, not with time. Each map point p
(world frame, metres) falls in voxel i = floor(p / v) (v = ``voxel_m``); a voxel is shown
as the *first* point that fell in it (with that point's time and range, for colouring),
so a voxel never changes once it exists and driving the same corridor again adds nothing.
Voxels are grouped in square tiles of ``tile_m`` (floor(i_x / T), floor(i_y / T),
T = round(tile_m / v) voxels): one scene node per tile, ``/map/voxels/tile_<x>_<y>``,
re-sent only when it gained voxels (or when the colours or the section change).

The full-resolution map stays in the pipeline's :class:`MapStore` for exports and the API;
this layer only reads it: :meth:`VoxelLayer.take` copies the points added since the last
call (under the pipeline's lock), :meth:`VoxelLayer.ingest` voxelizes them outside it.

Voxel keys pack (i_x, i_y, i_z) + 2^20 into 21 bits each of an int64 (+-2^20 voxels:
52 km at 5 cm).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import viser

from server.core.mapping.mapstore import MapStore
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
    """Map points copied by :meth:`VoxelLayer.take` (``reset``: the map was replaced)."""

    xyz: np.ndarray
    t: np.ndarray
    rng: np.ndarray
    reset: bool = False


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
        self._store: MapStore | None = None
        self._taken = 0
        #: Points sent to browsers so far (each tile send counts its points).
        self.points_sent = 0

    # -- reading the map (under the pipeline's lock) ----------------------------------------
    def take(self, store: MapStore) -> NewPoints | None:
        """Copy up to :data:`TAKE_POINTS` map points added since the last call (None if
        there are none). A new store object (a restarted replay) starts over."""
        reset = store is not self._store
        if reset:
            self._store, self._taken = store, 0
        n = len(store)
        if n <= self._taken:
            return NewPoints(*_empty(), reset=True) if reset else None
        start, stop = self._taken, min(n, self._taken + TAKE_POINTS)
        parts: dict[str, list[np.ndarray]] = {"xyz": [], "t": [], "range": []}
        size = store.chunk_size
        for c in range(start // size, (stop - 1) // size + 1):
            chunk = store.chunks[c]
            lo, hi = max(start - c * size, 0), min(stop - c * size, chunk.size)
            for name, arrays in parts.items():
                arrays.append(chunk.data[name][lo:hi].copy())
        self._taken = stop
        return NewPoints(
            np.concatenate(parts["xyz"]),
            np.concatenate(parts["t"]),
            np.concatenate(parts["range"]),
            reset,
        )

    @property
    def backlog(self) -> int:
        """Map points not yet voxelized."""
        return len(self._store) - self._taken if self._store is not None else 0

    # -- voxelizing (outside the lock) -------------------------------------------------------
    def ingest(self, new: NewPoints | None) -> int:
        """Voxelize ``new``; return the number of new voxels."""
        if new is None:
            return 0
        if new.reset:
            self.clear()
        if len(new.xyz) == 0:
            return 0
        idx = np.floor(new.xyz / self.voxel_m).astype(np.int64)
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
            added += tile.merge(ukeys[lo:hi], new.xyz[sel], new.t[sel], new.rng[sel])
        return added

    @property
    def voxel_count(self) -> int:
        """Voxels held (what the browser holds with no section)."""
        return sum(len(t.keys) for t in self.tiles.values())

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
            self.voxel_m = voxel_m
            self.clear()
            self._taken = 0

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
