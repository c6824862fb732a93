"""Map and trajectory export: PLY, PCD, LAS and CSV for the map, CSV and TUM for trajectories.

Every map format carries the same per-point values: ``x y z`` (world frame [m]),
``scan`` (scan index), ``t`` (the beam's time [s]) and ``range`` [m].

- PLY (binary little-endian, read by plyfile): one ``vertex`` element with x, y, z
  (float32), scan (uint32), t (float64), range (float32).
- PCD (binary, read by pypcd4): fields x y z (F4), scan (U4), t (F8), range (F4).
- LAS 1.4, point format 6 (read by laspy): x, y, z scaled integers with 0.1 mm
  resolution (:data:`LAS_SCALE_M`), ``gps_time`` = t, extra bytes ``scan`` (uint32) and
  ``range`` (float32).
- CSV: ``x,y,z,scan,t,range`` with a header (x, y, z, range to 0.1 mm, t to 1 us).

Exports stream chunk by chunk from the :class:`MapStore`, each chunk projected from its
kept scans with the poses the map follows (the best trajectory: the smoother's when it
runs, within ``smoother.reproject_m``; :mod:`server.core.mapping.mapstore`): the memory
they add is one chunk's worth of output rows (plus, with voxel down-sampling, one byte per
point and a sorted array of the occupied voxels' 8-byte keys), never a second copy of the
map.

Voxel down-sampling (``voxel_m``): the world is cut into cubes of ``voxel_m`` [m]
(voxel index floor(p / voxel_m) per axis) and the first point to land in each cube, in
map order, is kept with its own values.

Trajectory CSV: ``t,x,y,theta``; TUM: ``t x y z qx qy qz qw`` (z = 0, the heading as a
unit quaternion about z).

Beyond the point cloud (:data:`EXPORT_FORMATS`): ``grid``, the Nav2 occupancy grid of a
height band (:mod:`server.io.occupancy_grid`; a directory with map.pgm and map.yaml, or
one zip of both over REST); ``svg`` and ``dxf``, the floor plan of walls and corners
(:mod:`server.io.floorplan`); ``ros2bag`` (:mod:`server.io.rosbag_export`, files only).
"""

from __future__ import annotations

import io
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, BinaryIO

import laspy
import numpy as np
from pypcd4.pypcd4 import Encoding, MetaData

from server.core.mapping.mapstore import Chunk, MapStore
from server.core.mapping.trajectory import TrajectoryLog
from server.core.params import LaserMount
from server.io import floorplan
from server.io.occupancy_grid import RESOLUTION_M, Z_MAX_M, Z_MIN_M, OccupancyGrid, occupancy_grid

MAP_FORMATS = ("ply", "pcd", "las", "csv")
#: Drawn from the pipeline's products (trajectory, landmarks), not from the points alone.
PLAN_FORMATS = ("svg", "dxf")
GRID_FORMAT = "grid"
ROS2BAG_FORMAT = "ros2bag"
EXPORT_FORMATS = (*MAP_FORMATS, GRID_FORMAT, *PLAN_FORMATS, ROS2BAG_FORMAT)
#: The media type of each format downloaded over REST (grid: a zip of map.pgm and map.yaml).
MEDIA_TYPES = {
    "ply": "application/octet-stream",
    "pcd": "application/octet-stream",
    "las": "application/vnd.las",
    "csv": "text/csv",
    GRID_FORMAT: "application/zip",
    "svg": "image/svg+xml",
    "dxf": "image/vnd.dxf",
}
#: The file name a REST download suggests.
DOWNLOAD_NAMES = {**{f: f"map.{f}" for f in MAP_FORMATS}, GRID_FORMAT: "map_grid.zip"}
DOWNLOAD_NAMES.update({f: f"floorplan.{f}" for f in PLAN_FORMATS})
TRAJECTORY_FORMATS = ("csv", "tum")
#: LAS coordinate resolution [m].
LAS_SCALE_M = 1e-4
#: Voxel indices must fit 21 bits (signed) per axis to pack into one int64 key.
_VOXEL_BITS = 21

VERTEX_DTYPE = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("scan", "<u4"),
        ("t", "<f8"),
        ("range", "<f4"),
    ]
)
_PLY_TYPES = {"<f4": "float", "<u4": "uint", "<f8": "double"}

Progress = Callable[[int], object]


def chunk_vertices(chunk: Chunk, mask: np.ndarray | None = None) -> np.ndarray:
    """One chunk's points as a structured array (:data:`VERTEX_DTYPE`), ``mask`` applied."""
    pts = chunk.project()
    sel = slice(None) if mask is None else mask
    xyz = pts.xyz[sel]
    out = np.empty(len(xyz), dtype=VERTEX_DTYPE)
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    out["scan"], out["t"], out["range"] = pts.scan[sel], pts.t[sel], pts.range[sel]
    return out


def map_vertices(store: MapStore) -> np.ndarray:
    """The whole map as one structured array (a copy: for small maps and tests)."""
    parts = [chunk_vertices(c) for c in store.chunks]
    return np.concatenate(parts) if parts else np.empty(0, dtype=VERTEX_DTYPE)


def voxel_masks(store: MapStore, voxel_m: float) -> list[np.ndarray]:
    """Per chunk, which points voxel down-sampling keeps (see the module docstring)."""
    if not voxel_m > 0:
        raise ValueError(f"voxel size must be > 0 m, got {voxel_m}")
    half = 1 << (_VOXEL_BITS - 1)
    seen = np.empty(0, dtype=np.int64)
    masks = []
    for chunk in store.chunks:
        idx = np.floor(chunk.project().xyz / voxel_m).astype(np.int64)
        if idx.size and (idx.min() < -half or idx.max() >= half):
            raise ValueError(
                f"voxel size {voxel_m} m is too small for a map this large "
                f"(at most {half} voxels from the origin per axis)"
            )
        idx += half
        keys = idx[:, 0] | (idx[:, 1] << _VOXEL_BITS) | (idx[:, 2] << (2 * _VOXEL_BITS))
        uniq, first = np.unique(keys, return_index=True)
        # ``seen`` stays sorted: a merge by insertion is linear, no re-sort per chunk
        pos = np.searchsorted(seen, uniq)
        new = np.ones(len(uniq), dtype=bool)
        if len(seen):
            new = seen[np.minimum(pos, len(seen) - 1)] != uniq
        mask = np.zeros(len(keys), dtype=bool)
        mask[first[new]] = True
        seen = np.insert(seen, pos[new], uniq[new])
        masks.append(mask)
    return masks


def _blocks(
    store: MapStore, voxel_m: float | None
) -> tuple[int, Callable[[], Iterator[tuple[np.ndarray, int]]]]:
    """The number of points to write, and a generator of (chunk array, map points it
    stands for)."""
    masks = voxel_masks(store, voxel_m) if voxel_m is not None else None
    count = int(sum(m.sum() for m in masks)) if masks is not None else len(store)

    def blocks() -> Iterator[tuple[np.ndarray, int]]:
        for i, chunk in enumerate(store.chunks):
            yield chunk_vertices(chunk, masks[i] if masks is not None else None), chunk.size

    return count, blocks


Parts = Iterator[tuple[bytes, int]]


def _ply_parts(store: MapStore, voxel_m: float | None) -> tuple[int, Parts]:
    count, blocks = _blocks(store, voxel_m)
    props = "".join(f"property {_PLY_TYPES[VERTEX_DTYPE[n].str]} {n}\n" for n in VERTEX_DTYPE.names)
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {count}\n{props}end_header\n"

    def parts() -> Parts:
        yield header.encode("ascii"), 0
        for block, done in blocks():
            yield block.tobytes(), done

    return count, parts()


def _pcd_parts(store: MapStore, voxel_m: float | None) -> tuple[int, Parts]:
    count, blocks = _blocks(store, voxel_m)
    meta = MetaData(
        fields=VERTEX_DTYPE.names,
        size=tuple(VERTEX_DTYPE[n].itemsize for n in VERTEX_DTYPE.names),
        type=tuple(VERTEX_DTYPE[n].kind.upper() for n in VERTEX_DTYPE.names),
        count=(1,) * len(VERTEX_DTYPE.names),
        points=count,
        width=count,
        data=Encoding.BINARY,
    )

    def parts() -> Parts:
        yield meta.compose_header().encode("ascii"), 0
        for block, done in blocks():
            yield block.tobytes(), done

    return count, parts()


def _csv_parts(store: MapStore, voxel_m: float | None) -> tuple[int, Parts]:
    count, blocks = _blocks(store, voxel_m)

    def parts() -> Parts:
        yield b"x,y,z,scan,t,range\n", 0
        for block, done in blocks():
            rows = np.column_stack(
                [block[n].astype(np.float64) for n in ("x", "y", "z", "scan", "t", "range")]
            )
            buf = io.BytesIO()
            np.savetxt(buf, rows, fmt=["%.4f", "%.4f", "%.4f", "%d", "%.6f", "%.4f"], delimiter=",")
            yield buf.getvalue(), done

    return count, parts()


def las_header() -> laspy.LasHeader:
    """The LAS 1.4 header used for maps (see the module docstring)."""
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams(name="scan", type=np.uint32),
            laspy.ExtraBytesParams(name="range", type=np.float32),
        ]
    )
    header.scales = np.array([LAS_SCALE_M] * 3)
    header.offsets = np.zeros(3)
    return header


def _las_write(
    count: int,
    blocks: Callable[[], Iterator[tuple[np.ndarray, int]]],
    out: BinaryIO,
    progress: Progress | None,
) -> int:
    header = las_header()
    with laspy.open(out, mode="w", header=header, closefd=False) as writer:
        for block, done in blocks():
            rec = laspy.ScaleAwarePointRecord.zeros(len(block), header=header)
            rec.x, rec.y, rec.z = block["x"], block["y"], block["z"]
            rec.gps_time = block["t"]
            rec["scan"] = block["scan"]
            rec["range"] = block["range"]
            writer.write_points(rec)
            if progress:
                progress(done)
    return count


def write_map_las(
    store: MapStore, out: BinaryIO, voxel_m: float | None = None, progress: Progress | None = None
) -> int:
    """Write the map as LAS with laspy's chunked writer (``out`` must be seekable: the
    header's bounds are written last); the points written."""
    return _las_write(*_blocks(store, voxel_m), out, progress)


def _write_parts(
    make: Callable[[MapStore, float | None], tuple[int, Parts]],
) -> Callable[[MapStore, BinaryIO, float | None, Progress | None], int]:
    def write(
        store: MapStore,
        out: BinaryIO,
        voxel_m: float | None = None,
        progress: Progress | None = None,
    ) -> int:
        count, parts = make(store, voxel_m)
        for data, done in parts:
            out.write(data)
            if progress and done:
                progress(done)
        return count

    return write


#: Binary little-endian PLY, one chunk at a time; returns the points written.
write_map_ply = _write_parts(_ply_parts)
#: Binary PCD (header composed by pypcd4), one chunk at a time; returns the points written.
write_map_pcd = _write_parts(_pcd_parts)
#: CSV ``x,y,z,scan,t,range``, one chunk at a time; returns the points written.
write_map_csv = _write_parts(_csv_parts)

_WRITERS = {"ply": write_map_ply, "pcd": write_map_pcd, "las": write_map_las, "csv": write_map_csv}
_PARTS = {"ply": _ply_parts, "pcd": _pcd_parts, "csv": _csv_parts}
#: Pieces of at most this many bytes when streaming a LAS file from its spool.
STREAM_PIECE = 1 << 20
#: A LAS file for streaming is spooled in memory up to this size [bytes], then on disk.
LAS_SPOOL_BYTES = 16 << 20


def write_map(
    store: MapStore,
    fmt: str,
    out: BinaryIO,
    voxel_m: float | None = None,
    progress: Progress | None = None,
) -> int:
    """Write the map in ``fmt`` (one of :data:`MAP_FORMATS`); return the points written.
    ``progress(n)`` is called after each chunk with the ``n`` map points it covered."""
    writer = _WRITERS.get(fmt)
    if writer is None:
        raise ValueError(f"unknown map format {fmt!r}; choose one of {', '.join(MAP_FORMATS)}")
    return writer(store, out, voxel_m, progress)


@dataclass(frozen=True)
class MapSnapshot:
    """What the grid and floor-plan exports read, taken from a pipeline in one short moment.

    ``store`` a :meth:`MapStore.snapshot`, read by :meth:`blocks`; ``trajectory`` a copy
    of the best trajectory (:meth:`server.core.pipeline.Pipeline.best_trajectory`);
    ``mount`` the laser mount; ``landmarks`` the detected walls, corners and ceiling (None
    when not asked for: detection is the slow part).
    """

    store: MapStore
    trajectory: TrajectoryLog
    mount: LaserMount
    landmarks: Any

    @classmethod
    def of(cls, pipeline: Any, with_landmarks: bool = True) -> MapSnapshot:
        """The snapshot of a :class:`server.core.pipeline.Pipeline` (hold it still meanwhile)."""
        return cls(
            pipeline.map.snapshot(),
            pipeline.best_trajectory(),
            pipeline.params.laser.mount,
            pipeline.landmarks() if with_landmarks else None,
        )

    def blocks(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(world points (k, 3) [m], beam times (k,) [s]) per map chunk, projected as read."""
        for chunk in self.store.chunks:
            pts = chunk.project()
            yield pts.xyz, pts.t

    def grid(
        self, z_min: float = Z_MIN_M, z_max: float = Z_MAX_M, resolution: float = RESOLUTION_M
    ) -> OccupancyGrid:
        """The occupancy grid of the band [z_min, z_max] [m] (see occupancy_grid.py)."""
        mount_xyz = np.array([self.mount.x, self.mount.y, self.mount.z])
        return occupancy_grid(self.blocks, self.trajectory, mount_xyz, z_min, z_max, resolution)

    def write_plan(self, fmt: str, out: BinaryIO) -> None:
        """Write the floor plan as ``svg`` or ``dxf`` (see floorplan.py)."""
        writers = {"svg": floorplan.write_svg, "dxf": floorplan.write_dxf}
        if self.landmarks is None:
            raise ValueError("this snapshot was taken without landmarks")
        if fmt not in writers:
            raise ValueError(
                f"unknown floor-plan format {fmt!r}; choose one of {', '.join(PLAN_FORMATS)}"
            )
        writers[fmt](self.landmarks, self.trajectory.array, out)


def iter_map(
    store: MapStore, fmt: str, voxel_m: float | None = None
) -> tuple[int, Iterator[bytes]]:
    """The map in ``fmt`` as an iterator of byte pieces (for a streamed download), and the
    number of points it holds. Bad arguments (format, voxel size) raise ValueError here,
    before any byte is produced. PLY, PCD and CSV are produced a chunk at a time as the
    iterator is read; LAS is written to a spool (memory, then disk) first, since its header
    holds the bounds, then read back in :data:`STREAM_PIECE` pieces. ``store`` must not
    change while the iterator is read: pass a :meth:`MapStore.snapshot`."""
    if fmt not in _WRITERS:
        raise ValueError(f"unknown map format {fmt!r}; choose one of {', '.join(MAP_FORMATS)}")
    if fmt != "las":
        count, parts = _PARTS[fmt](store, voxel_m)
        return count, (data for data, _ in parts)
    count, blocks = _blocks(store, voxel_m)

    def las() -> Iterator[bytes]:
        with tempfile.SpooledTemporaryFile(max_size=LAS_SPOOL_BYTES) as spool:
            _las_write(count, blocks, spool, None)
            spool.seek(0)
            while piece := spool.read(STREAM_PIECE):
                yield piece

    return count, las()


def trajectory_text(traj: np.ndarray, fmt: str) -> str:
    """A trajectory (N, 4: t, x, y, theta) as CSV or TUM text."""
    buf = io.StringIO()
    if fmt == "csv":
        buf.write("t,x,y,theta\n")
        np.savetxt(buf, traj, fmt="%.6f", delimiter=",")
    elif fmt == "tum":
        half = traj[:, 3] / 2.0
        zeros = np.zeros(len(traj))
        rows = np.column_stack([traj[:, :3], zeros, zeros, zeros, np.sin(half), np.cos(half)])
        np.savetxt(buf, rows, fmt="%.6f", delimiter=" ")
    else:
        raise ValueError(
            f"unknown trajectory format {fmt!r}; choose one of {', '.join(TRAJECTORY_FORMATS)}"
        )
    return buf.getvalue()
