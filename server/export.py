"""Map and trajectory export: PLY and CSV for the map, CSV and TUM for trajectories.

Map PLY (binary little-endian, written with plyfile): one ``vertex`` element with
``x y z`` (float32, world frame [m]), ``scan`` (uint32, scan index), ``t`` (float64, the
beam's time [s]) and ``range`` (float32 [m]). Map CSV: the same columns with a header.
Trajectory CSV: ``t,x,y,theta``; TUM: ``t x y z qx qy qz qw`` (z = 0, the heading as a
unit quaternion about z).
"""

from __future__ import annotations

import io
from typing import BinaryIO

import numpy as np
from plyfile import PlyData, PlyElement

from server.mapstore import MapStore

MAP_FORMATS = ("ply", "csv")
TRAJECTORY_FORMATS = ("csv", "tum")


def map_vertices(store: MapStore) -> np.ndarray:
    """The map as one structured array (x, y, z, scan, t, range)."""
    xyz = store.points()
    out = np.empty(
        len(xyz),
        dtype=[
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("scan", "<u4"),
            ("t", "<f8"),
            ("range", "<f4"),
        ],
    )
    out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    out["scan"] = store.field("scan")
    out["t"] = store.field("t")
    out["range"] = store.field("range")
    return out


def write_map_ply(store: MapStore, out: BinaryIO) -> None:
    """Write the map as binary PLY."""
    PlyData([PlyElement.describe(map_vertices(store), "vertex")], text=False).write(out)


def write_map_csv(store: MapStore, out: BinaryIO) -> None:
    """Write the map as CSV: x,y,z,scan,t,range."""
    out.write(b"x,y,z,scan,t,range\n")
    for chunk in store.chunks:
        xyz = chunk.view("xyz")
        rows = np.column_stack(
            [xyz.astype(np.float64), chunk.view("scan"), chunk.view("t"), chunk.view("range")]
        )
        np.savetxt(out, rows, fmt=["%.4f", "%.4f", "%.4f", "%d", "%.4f", "%.4f"], delimiter=",")


def write_map(store: MapStore, fmt: str, out: BinaryIO) -> None:
    """Write the map in ``fmt`` (one of :data:`MAP_FORMATS`)."""
    if fmt == "ply":
        write_map_ply(store, out)
    elif fmt == "csv":
        write_map_csv(store, out)
    else:
        raise ValueError(f"unknown map format {fmt!r}; choose one of {', '.join(MAP_FORMATS)}")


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
