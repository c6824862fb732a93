"""A 2D occupancy grid for Nav2 from a height band of the 3D map (map_server format).

Cells (``resolution`` [m] squares of the world's x-y plane):

- **occupied**: at least one map point with ``z_min <= z <= z_max`` [m] falls in it;
- **free**: not occupied, and a laser ray crosses it inside the band: the ray from the
  laser (the robot pose at the beam's time, interpolated from the trajectory, composed with
  the mount's translation) to the map point, clipped to the part with z in
  [z_min, z_max], is sampled every ``resolution / 2`` and each sample's cell is free;
- **unknown**: everything else (no beam that returned a range ever crossed it).

A push-broom laser's rays fan out in a vertical plane, so free space comes from the beams
that cross the band on their way to the floor, the walls or the ceiling.

Files (map_server / Nav2 ``map_saver`` conventions): ``map.pgm`` (binary P5, 8 bit; the first
row is the top of the map, i.e. the largest y; occupied 0, free 254, unknown 205) and
``map.yaml`` with ``image``, ``mode: trinary``, ``resolution``, ``origin`` [x, y, yaw] (the
lower-left corner of the lower-left pixel, world frame), ``negate: 0``,
``occupied_thresh: 0.65`` and ``free_thresh: 0.196``: map_server reads a pixel value v as
occupancy p = (255 - v) / 255, occupied where p > 0.65, free where p < 0.196, unknown
between. So occupied 0 -> p = 1, free 254 -> p = 0.004, unknown 205 -> p = 50/255 = 0.19608:
unknown only because 0.196 is below it (ROS 1 map_saver's threshold; Nav2's default 0.25
would load every unknown cell as free).
"""

from __future__ import annotations

import io
import math
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from server.core.mapping.trajectory import TrajectoryLog

#: Default height band [m]: above the floor's noise, up to the robot's top with its laser.
Z_MIN_M = 0.10
Z_MAX_M = 0.50
#: Default cell size [m] (Nav2's usual 5 cm).
RESOLUTION_M = 0.05
#: The largest grid accepted, in cells per side.
MAX_CELLS = 20_000
#: ``OccupancyGrid.cells`` values (nav_msgs/OccupancyGrid convention).
UNKNOWN, FREE, OCCUPIED = -1, 0, 100
#: PGM pixel values written for them.
PGM_VALUES = {OCCUPIED: 0, FREE: 254, UNKNOWN: 205}
OCCUPIED_THRESH = 0.65
#: Just below the unknown pixel's occupancy 50/255 (see the module docstring).
FREE_THRESH = 0.196

#: (world points (N, 3) [m], their beam times (N,) [s]) blocks, in any order.
Blocks = Iterable[tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class OccupancyGrid:
    """``cells`` (rows, cols) int8: row 0 is the lowest y (nav_msgs order), UNKNOWN, FREE or
    OCCUPIED; cell (i, j) covers x in origin_x + [j, j + 1) res, y in origin_y + [i, i + 1) res."""

    cells: np.ndarray
    resolution: float
    origin_x: float
    origin_y: float
    z_min: float
    z_max: float

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """(row, col) of the cell holding world point (x, y) [m]."""
        return (
            math.floor((y - self.origin_y) / self.resolution),
            math.floor((x - self.origin_x) / self.resolution),
        )


def check_band(z_min: float, z_max: float, resolution: float) -> None:
    """Raise ValueError for a band or resolution that cannot make a grid."""
    if not (math.isfinite(z_min) and math.isfinite(z_max) and z_min < z_max):
        raise ValueError(f"the height band needs z_min < z_max [m], got {z_min}, {z_max}")
    if not (math.isfinite(resolution) and 0.005 <= resolution <= 5.0):
        raise ValueError(f"the grid resolution must be 0.005-5 m, got {resolution}")


def _in_band_segments(
    xyz: np.ndarray, origins: np.ndarray, z_min: float, z_max: float
) -> tuple[np.ndarray, np.ndarray]:
    """The 2D end points (a, b) (M, 2) of each ray's part with z in [z_min, z_max]."""
    o = origins
    d = xyz.astype(np.float64) - o
    dz = d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s1 = (z_min - o[:, 2]) / dz
        s2 = (z_max - o[:, 2]) / dz
    flat = np.abs(dz) < 1e-12
    inside = (o[:, 2] >= z_min) & (o[:, 2] <= z_max)
    lo = np.where(flat, np.where(inside, 0.0, 1.0), np.clip(np.minimum(s1, s2), 0.0, 1.0))
    hi = np.where(flat, np.where(inside, 1.0, 0.0), np.clip(np.maximum(s1, s2), 0.0, 1.0))
    keep = hi > lo
    a = o[keep, :2] + lo[keep, None] * d[keep, :2]
    b = o[keep, :2] + hi[keep, None] * d[keep, :2]
    return a, b


def _origins(times: np.ndarray, trajectory: TrajectoryLog, mount_xyz: np.ndarray) -> np.ndarray:
    """The laser's position (N, 3) in the world at ``times``: pose composed with the mount."""
    poses = trajectory.interpolate(times)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    out = np.empty((len(times), 3))
    out[:, 0] = poses[:, 0] + c * mount_xyz[0] - s * mount_xyz[1]
    out[:, 1] = poses[:, 1] + s * mount_xyz[0] + c * mount_xyz[1]
    out[:, 2] = mount_xyz[2]
    return out


def occupancy_grid(
    blocks: Callable[[], Blocks],
    trajectory: TrajectoryLog,
    mount_xyz: np.ndarray,
    z_min: float = Z_MIN_M,
    z_max: float = Z_MAX_M,
    resolution: float = RESOLUTION_M,
) -> OccupancyGrid:
    """The grid of the map (see the module docstring). ``blocks()`` yields the map's
    (points, times) blocks and is called twice (extent, then cells): memory is one block's
    rays plus the grid."""
    check_band(z_min, z_max, resolution)
    mount_xyz = np.asarray(mount_xyz, dtype=float)
    lo = np.full(2, np.inf)
    hi = np.full(2, -np.inf)
    empty = len(trajectory) == 0
    for xyz, t in [] if empty else blocks():
        band = (xyz[:, 2] >= z_min) & (xyz[:, 2] <= z_max)
        a, b = _in_band_segments(xyz, _origins(t, trajectory, mount_xyz), z_min, z_max)
        for pts in (xyz[band, :2].astype(np.float64), a, b):
            if len(pts):
                lo = np.minimum(lo, pts.min(axis=0))
                hi = np.maximum(hi, pts.max(axis=0))
    if not np.isfinite(lo).all():  # nothing in the band: one unknown cell at the origin
        return OccupancyGrid(np.full((1, 1), UNKNOWN, np.int8), resolution, 0.0, 0.0, z_min, z_max)
    ox, oy = (np.floor(lo / resolution) * resolution).tolist()
    cols, rows = (np.floor((hi - (ox, oy)) / resolution).astype(int) + 1).tolist()
    if max(rows, cols) > MAX_CELLS:
        raise ValueError(
            f"a {resolution} m grid of this map would be {cols} x {rows} cells "
            f"(at most {MAX_CELLS} per side): choose a coarser resolution"
        )
    occupied = np.zeros((rows, cols), dtype=bool)
    free = np.zeros((rows, cols), dtype=bool)
    step = resolution / 2
    for xyz, t in blocks():
        band = (xyz[:, 2] >= z_min) & (xyz[:, 2] <= z_max)
        hits = xyz[band, :2].astype(np.float64)
        i, j = _cells(hits, ox, oy, resolution, rows, cols)
        occupied[i, j] = True
        a, b = _in_band_segments(xyz, _origins(t, trajectory, mount_xyz), z_min, z_max)
        if not len(a):
            continue
        n = np.ceil(np.hypot(*(b - a).T) / step).astype(np.int64) + 1
        ray = np.repeat(np.arange(len(a)), n)
        first = np.cumsum(n) - n
        k = np.arange(int(n.sum())) - np.repeat(first, n)
        f = (k / np.maximum(n - 1, 1)[ray])[:, None]
        samples = a[ray] + f * (b[ray] - a[ray])
        i, j = _cells(samples, ox, oy, resolution, rows, cols)
        free[i, j] = True
    cells = np.full((rows, cols), UNKNOWN, dtype=np.int8)
    cells[free] = FREE
    cells[occupied] = OCCUPIED
    return OccupancyGrid(cells, resolution, ox, oy, z_min, z_max)


def _cells(
    pts: np.ndarray, ox: float, oy: float, res: float, rows: int, cols: int
) -> tuple[np.ndarray, np.ndarray]:
    j = np.clip(np.floor((pts[:, 0] - ox) / res).astype(np.int64), 0, cols - 1)
    i = np.clip(np.floor((pts[:, 1] - oy) / res).astype(np.int64), 0, rows - 1)
    return i, j


def pgm_bytes(grid: OccupancyGrid) -> bytes:
    """The grid as a binary PGM (P5), top row = largest y (see the module docstring)."""
    pixels = np.full(grid.cells.shape, PGM_VALUES[UNKNOWN], dtype=np.uint8)
    pixels[grid.cells == FREE] = PGM_VALUES[FREE]
    pixels[grid.cells == OCCUPIED] = PGM_VALUES[OCCUPIED]
    rows, cols = pixels.shape
    return f"P5\n{cols} {rows}\n255\n".encode("ascii") + pixels[::-1].tobytes()


def map_yaml(grid: OccupancyGrid, image: str = "map.pgm") -> str:
    """The map_server YAML for ``image`` (see the module docstring)."""
    return (
        f"image: {image}\n"
        "mode: trinary\n"
        f"resolution: {grid.resolution!r}\n"
        f"origin: [{grid.origin_x!r}, {grid.origin_y!r}, 0.0]\n"
        "negate: 0\n"
        f"occupied_thresh: {OCCUPIED_THRESH}\n"
        f"free_thresh: {FREE_THRESH}\n"
        f"# height band of the 3D map: z from {grid.z_min!r} to {grid.z_max!r} m\n"
    )


def write_grid_files(grid: OccupancyGrid, directory: str | Path, stem: str = "map") -> list[Path]:
    """Write ``stem.pgm`` and ``stem.yaml`` into ``directory`` (created); the paths written."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    pgm, yml = directory / f"{stem}.pgm", directory / f"{stem}.yaml"
    pgm.write_bytes(pgm_bytes(grid))
    yml.write_text(map_yaml(grid, pgm.name))
    return [pgm, yml]


def grid_zip(grid: OccupancyGrid) -> bytes:
    """``map.pgm`` and ``map.yaml`` in one zip archive (the REST download)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("map.pgm", pgm_bytes(grid))
        z.writestr("map.yaml", map_yaml(grid))
    return buf.getvalue()
