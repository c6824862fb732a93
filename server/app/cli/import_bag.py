"""``robotino-slam import BAG --out FILE.mcap``: a ROS 1 or ROS 2 bag as a recording."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from server.core.params import Params
from server.io.recording import RecordingError
from server.io.replay import load_params_file, progress_bar
from server.io.rosbag_import import BagImportError, import_bag


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``import``."""
    p = sub.add_parser(
        "import",
        help="read a ROS 1 or ROS 2 bag (LaserScan, Odometry) into a recording",
        description="Read sensor_msgs/LaserScan and nav_msgs/Odometry (and, when asked, the "
        "laser mount from tf) from a ROS 1 bag (*.bag) or a ROS 2 bag directory (sqlite3 or "
        "MCAP) and write a recording that replay and export read. A topic left out is the "
        "bag's one topic of that type. Exit status 2, nothing written, when a topic is "
        "missing or ambiguous (the message lists the bag's topics).",
    )
    p.add_argument("bag", type=Path, help="a ROS 1 .bag file or a ROS 2 bag directory")
    p.add_argument("--out", type=Path, required=True, help="the .mcap recording to write")
    p.add_argument("--scan-topic", help="the sensor_msgs/LaserScan topic")
    p.add_argument("--odom-topic", help="the nav_msgs/Odometry topic")
    p.add_argument("--heading-topic", help="a geometry_msgs/PoseStamped topic of absolute headings")
    p.add_argument("--command-topic", help="a geometry_msgs/TwistStamped topic of drive commands")
    p.add_argument(
        "--mount-from-tf",
        action="store_true",
        help="take the laser mount from tf/tf_static (odometry child frame -> scan frame)",
    )
    p.add_argument("--params", type=Path, help="TOML/JSON file of parameters to record")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """``robotino-slam import BAG --out FILE.mcap [--scan-topic T] [--odom-topic T] …``."""
    bars = []

    def progress(total: int):
        bar = progress_bar(total, f"import {args.bag.name}", True, "msg")
        bars.append(bar)
        return lambda n: bar.update(n - bar.n)

    try:
        params = Params().updated(load_params_file(args.params)) if args.params else None
        result = import_bag(
            args.bag,
            args.out,
            scan_topic=args.scan_topic,
            odom_topic=args.odom_topic,
            heading_topic=args.heading_topic,
            command_topic=args.command_topic,
            mount_from_tf=args.mount_from_tf,
            params=params,
            progress=progress,
        )
    except (BagImportError, ValueError, RecordingError) as exc:
        print(f"robotino-slam import: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"robotino-slam import: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
        return 1
    finally:
        for bar in bars:
            bar.close()
    print(result.summary())
    return 0
