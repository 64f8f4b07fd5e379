"""``lsq-calib convert``: write a dataset out in the generic folder format, to look at what was read.

Today it converts ROS bags (:mod:`lsq_calib.datasets.rosbag`)::

    lsq-calib convert --dataset rosbag --path run.bag --out run_folder [--image-topic T ...] [--force]

The ROS bag options of the calibration command (:func:`add_bag_options`) live here too.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from .app import ArgumentParser, command_logging
from .errors import LsqCalibError

PAIR_TOLERANCE_HELP = (
    "an image and a scan further apart in stamp than this are not paired, and dropped (the count is "
    "logged). 20 ms: a 30 Hz camera always has an image within 17 ms of a scan, and a hardware-synced rig "
    "within 1-2 ms; at 10 m/s, 20 ms is already 0.2 m of motion between the two, which the extrinsic would absorb"
)


def add_bag_options(parser: argparse.ArgumentParser) -> None:
    """The options of ``--dataset rosbag`` (``lsq-calib`` and ``lsq-calib convert``)."""
    group = parser.add_argument_group("ROS bags (--dataset rosbag --path BAG: a ROS 1 .bag or a ROS 2 bag folder)")
    group.add_argument("--image-topic", default=None, metavar="TOPIC",
                       help="sensor_msgs/Image or CompressedImage topic (default: the bag's only one); to calibrate "
                       "several cameras, comma-separated (each into OUT/<topic>/, compared in OUT/rig.json)")
    group.add_argument("--points-topic", default=None, metavar="TOPIC", help="sensor_msgs/PointCloud2 topic (default: the bag's only one)")
    group.add_argument("--info-topic", default=None, metavar="TOPIC",
                       help="sensor_msgs/CameraInfo topic (default: the bag's only one, or the one beside the image topic); "
                       "with several image topics, one per topic, comma-separated")
    group.add_argument("--intrinsics", type=Path, default=None, metavar="FILE",
                       help="intrinsics file (as the folder format's intrinsics.yaml) instead of CameraInfo")
    group.add_argument("--poses-topic", default=None, metavar="TOPIC",
                       help="nav_msgs/Odometry topic, or /tf, with the poses of the LiDAR (or of a frame tied to it "
                       "by /tf_static), "
                       "interpolated to the scan stamps (default: none, LiDAR odometry runs)")
    group.add_argument("--pair-tolerance-ms", type=float, default=20.0, metavar="MS", help=PAIR_TOLERANCE_HELP)


def bag_options_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The keyword options of the ``rosbag`` opener from parsed arguments (plain values)."""
    return {
        "image_topic": args.image_topic,
        "points_topic": args.points_topic,
        "info_topic": args.info_topic,
        "poses_topic": args.poses_topic,
        "intrinsics": None if args.intrinsics is None else str(args.intrinsics),
        "pair_tolerance_ms": args.pair_tolerance_ms,
    }


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="lsq-calib convert",
        description="Write a dataset out in the generic folder format (images/, scans/, intrinsics.yaml, "
        "timestamps.txt, poses.txt and extrinsic_init.yaml when known, bag.json), readable with "
        "--dataset folder --path OUT.",
    )
    p.add_argument("--dataset", required=True, choices=["rosbag"], help="kind of data to convert")
    p.add_argument("--path", type=Path, required=True, help="the bag: a ROS 1 .bag file or a ROS 2 bag folder")
    p.add_argument("--out", type=Path, required=True, help="the folder to write")
    p.add_argument("--force", action="store_true", help="allow writing into an existing, non-empty folder")
    p.add_argument("-v", "--verbose", action="count", default=0, help="show the log (-vv for debug)")
    add_bag_options(p)
    return p


def main(argv: list[str]) -> int:
    """``lsq-calib convert ...``; returns the exit code."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    with command_logging(args.verbose):
        try:
            from .datasets.rosbag import BagOptions, describe_dropped, extract_bag

            opts = bag_options_from_args(args)
            options = BagOptions(**{**opts, "intrinsics": args.intrinsics})
            manifest = extract_bag(args.path, args.out, options, force=args.force)
        except LsqCalibError as exc:
            print(f"lsq-calib: error: {exc}", file=sys.stderr)
            return exc.exit_code
    dropped = describe_dropped(manifest)
    print(f"{args.out}: {manifest['frames']} frames from {manifest['image_topic']} and {manifest['points_topic']} "
          f"(dropped: {dropped}; poses: {manifest['pose_source']}; initial extrinsic: "
          f"{manifest['extrinsic_init'] or 'none'})")
    return 0
