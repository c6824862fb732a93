"""``robotino-slam export FILE.mcap --format F --out PATH [--voxel M]``: replay fast, write the
map."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from server.app.cli.replay import params_override
from server.io.export import MAP_FORMATS
from server.io.recording import RecordingError
from server.io.replay import export_recording


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``export``."""
    p = sub.add_parser(
        "export",
        help="replay a recording fast and write its map (PLY, PCD, LAS or CSV)",
    )
    p.add_argument("file", type=Path, help="the .mcap recording")
    p.add_argument("--format", required=True, choices=MAP_FORMATS)
    p.add_argument("--out", type=Path, required=True, help="the map file to write")
    p.add_argument("--voxel", type=float, metavar="M", help="voxel down-sampling size [m]")
    p.add_argument("--params", type=Path, help="TOML/JSON file of parameters to change")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """``robotino-slam export FILE.mcap --format ply|pcd|las|csv --out PATH [--voxel M]``."""
    try:
        result = export_recording(
            args.file, args.format, args.out, args.voxel, params_override(args), progress=True
        )
    except (ValueError, RecordingError) as exc:
        print(f"robotino-slam export: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"robotino-slam export: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
        return 1
    print(
        f"{args.out}: {result.exported} of {len(result.pipeline.map)} map points "
        f"({args.format}); {result.stats.summary()}"
    )
    return 0
