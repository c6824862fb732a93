"""``robotino-slam export FILE.mcap --format F --out PATH``: replay fast, write the map, an
occupancy grid, a floor plan or a ROS 2 bag."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from server.app.cli.replay import params_override
from server.io.export import EXPORT_FORMATS, GRID_FORMAT, MAP_FORMATS, ROS2BAG_FORMAT
from server.io.occupancy_grid import RESOLUTION_M, Z_MAX_M, Z_MIN_M
from server.io.recording import RecordingError
from server.io.replay import export_recording
from server.io.rosbag_export import export_ros2bag


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``export``."""
    p = sub.add_parser(
        "export",
        help="replay a recording fast and write its map (PLY, PCD, LAS, CSV), a Nav2 "
        "occupancy grid, a floor plan (SVG, DXF) or a ROS 2 bag",
        description="ply|pcd|las|csv: the point cloud (--out FILE). grid: map.pgm + map.yaml "
        "for Nav2's map_server (--out DIR). svg|dxf: walls, corners and trajectory (--out "
        "FILE). ros2bag: a ROS 2 bag, MCAP storage (--out DIR, must not exist).",
    )
    p.add_argument("file", type=Path, help="the .mcap recording")
    p.add_argument("--format", required=True, choices=EXPORT_FORMATS)
    p.add_argument("--out", type=Path, required=True, help="the file (or directory) to write")
    p.add_argument("--voxel", type=float, metavar="M", help="voxel down-sampling size [m]")
    p.add_argument(
        "--band",
        type=float,
        nargs=2,
        metavar=("ZMIN", "ZMAX"),
        default=(Z_MIN_M, Z_MAX_M),
        help=f"grid: the height band [m] that makes obstacles (default {Z_MIN_M} {Z_MAX_M})",
    )
    p.add_argument(
        "--resolution",
        type=float,
        metavar="M",
        default=RESOLUTION_M,
        help=f"grid: cell size [m] (default {RESOLUTION_M})",
    )
    p.add_argument("--params", type=Path, help="TOML/JSON file of parameters to change")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """``robotino-slam export FILE.mcap --format F --out PATH``."""
    if args.voxel is not None and args.format not in MAP_FORMATS:
        print(f"robotino-slam export: --voxel applies to {', '.join(MAP_FORMATS)}", file=sys.stderr)
        return 2
    try:
        if args.format == ROS2BAG_FORMAT:
            result, counts = export_ros2bag(
                args.file, args.out, params_override(args), progress=True
            )
            what = ", ".join(f"{n} {t}" for t, n in counts.by_topic.items() if n)
        else:
            result = export_recording(
                args.file,
                args.format,
                args.out,
                args.voxel,
                params_override(args),
                progress=True,
                band=tuple(getattr(args, "band", (Z_MIN_M, Z_MAX_M))),
                resolution=getattr(args, "resolution", RESOLUTION_M),
            )
            what = {
                GRID_FORMAT: f"{result.exported} known cells (map.pgm, map.yaml)",
                "svg": f"{result.exported} walls",
                "dxf": f"{result.exported} walls",
            }.get(args.format, f"{result.exported} of {len(result.pipeline.map)} map points")
    except (ValueError, RecordingError) as exc:
        print(f"robotino-slam export: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"robotino-slam export: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
        return 1
    print(f"{args.out}: {what} ({args.format}); {result.stats.summary()}")
    return 0
