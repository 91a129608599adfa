"""`peeropt convert-bag`: a ROS 1 / ROS 2 bag or MCAP file to a peeropt manifest directory."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register", "run_convert_bag"]


def _numbers(count: int, what: str):
    """A `type=` helper: `count` comma-separated finite numbers."""
    from .options import finite_float

    def parse(text: str) -> tuple[float, ...]:
        parts = text.split(",")
        if len(parts) != count:
            raise argparse.ArgumentTypeError(f"expected {count} comma-separated numbers ({what}), got {text!r}")
        return tuple(finite_float(p) for p in parts)

    parse.__name__ = what
    return parse


def register(subparsers) -> argparse.ArgumentParser:
    """Add the `convert-bag` command; it sets `func` to `run_convert_bag`."""
    from .options import field_of_view, nonneg_float, positive_float, positive_int

    p = subparsers.add_parser(
        "convert-bag",
        help="convert a ROS bag (ROS 1, ROS 2, MCAP) to a peeropt recording (needs peeropt[ros])",
        description="Read an image topic, the camera poses (a pose topic, or TF from --world-frame to the "
        "camera's optical frame) interpolated to each image's header stamp, and the intrinsics (CameraInfo, "
        "undistorting when it declares distortion) from a bag, and write a peeropt manifest directory. The "
        "camera frame is ROS's optical frame (x right, y down, z forward: *_optical_frame). See "
        "docs/ros_bags.md.",
    )
    p.add_argument("bag", type=Path, help="a ROS 1 .bag, a ROS 2 bag directory (sqlite3 or MCAP), or an .mcap")
    p.add_argument("--out", required=True, type=Path, help="the output recording directory (written atomically)")
    p.add_argument("--image-topic", required=True, help="sensor_msgs/Image or CompressedImage topic")
    p.add_argument("--pose-topic", help="PoseStamped / PoseWithCovarianceStamped / TransformStamped / Odometry "
                   "topic with the camera's (or, with --camera-frame or --T-body-camera, the body's) poses")
    p.add_argument("--world-frame", "--tf-world", dest="world_frame",
                   help="without --pose-topic: the TF frame that is the world; the poses are TF from it to "
                   "--camera-frame")
    p.add_argument("--camera-frame", help="the camera's optical frame in TF (default with TF: the images' "
                   "header.frame_id); with --pose-topic: the extrinsic body -> camera is looked up in TF")
    p.add_argument("--body-frame", help="with --pose-topic and --camera-frame: the body frame of the poses "
                   "(default: the messages' child_frame_id)")
    p.add_argument("--T-body-camera", dest="T_body_camera", type=_numbers(7, "x,y,z,qx,qy,qz,qw"),
                   metavar="X,Y,Z,QX,QY,QZ,QW",
                   help="with --pose-topic: the fixed body -> camera optical frame transform, metres and a "
                   "quaternion in ROS order, as x,y,z,qx,qy,qz,qw")
    p.add_argument("--camera-info-topic", help="sensor_msgs/CameraInfo topic (default: camera_info beside the "
                   "image topic)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--intrinsics", type=_numbers(4, "fx,fy,cx,cy"), metavar="FX,FY,CX,CY",
                   help="pinhole intrinsics fx,fy,cx,cy in pixels instead of CameraInfo")
    g.add_argument("--fov", type=field_of_view, metavar="DEG",
                   help="horizontal field of view in degrees instead of CameraInfo")
    p.add_argument("--every", type=positive_int, metavar="N", default=1, help="keep every N-th image of the window")
    p.add_argument("--start", type=nonneg_float, metavar="S", help="window start, seconds from the bag's first message")
    p.add_argument("--end", type=nonneg_float, metavar="S",
                   help="window end (inclusive), seconds from the bag's first message")
    p.add_argument("--max-gap", type=positive_float, default=None, metavar="S",
                   help="longest gap between the poses bracketing an image, seconds (default 0.1)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output directory")
    p.set_defaults(func=run_convert_bag)
    return p


def _check_args(args) -> None:
    from .._errors import OptionError

    if args.pose_topic is None and args.world_frame is None:
        raise OptionError("give the poses: --pose-topic TOPIC, or TF with --world-frame FRAME "
                          "(and --camera-frame FRAME unless the images name it)")
    if args.T_body_camera is not None and (args.pose_topic is None or args.camera_frame is not None):
        raise OptionError("--T-body-camera needs --pose-topic and replaces --camera-frame")
    if args.body_frame is not None and (args.pose_topic is None or args.camera_frame is None):
        raise OptionError("--body-frame needs --pose-topic and --camera-frame")
    if args.start is not None and args.end is not None and not args.start < args.end:
        raise OptionError(f"--start {args.start} must be less than --end {args.end}")
    if not args.bag.exists():
        raise OptionError(f"{args.bag}: no such file or directory")


def run_convert_bag(args) -> int:
    from .._io.recordings import save_recording
    from .._io.rosbag import DEFAULT_MAX_GAP_S, read_rosbag
    from .options import check_outputs

    _check_args(args)
    check_outputs({"--out": args.out}, args.force)
    max_gap = DEFAULT_MAX_GAP_S if args.max_gap is None else args.max_gap
    out = read_rosbag(args.bag, image_topic=args.image_topic, pose_topic=args.pose_topic,
                      world_frame=args.world_frame, camera_frame=args.camera_frame, body_frame=args.body_frame,
                      T_body_camera=args.T_body_camera, camera_info_topic=args.camera_info_topic,
                      intrinsics=args.intrinsics, fov_deg=args.fov, every=args.every, start=args.start,
                      end=args.end, max_gap=max_gap, progress=True)
    rec = out.recording
    table = {
        "bag": str(args.bag),
        "image_topic": args.image_topic,
        "poses": args.pose_topic or "tf",
        "world_frame": out.world_frame,
        "camera_frame": out.camera_frame,
        "stamps_ns": [int(t) for t in out.stamps_ns],
        "distortion_model": out.distortion_model,
        "distortion": list(out.distortion),
        "undistorted": any(d != 0.0 for d in out.distortion),
        "every": args.every,
        "max_gap_s": max_gap,
    }
    for key in ("camera_info_topic", "start", "end"):
        if getattr(args, key) is not None:
            table[key] = getattr(args, key)
    manifest = save_recording(rec, args.out, force=args.force, extra={"rosbag": table})
    span = (out.stamps_ns[-1] - out.stamps_ns[0]) / 1e9
    print(f"{len(rec)} images of {rec.width}x{rec.height} over {span:.3f} s from {args.bag} {args.image_topic}"
          f"{' (undistorted)' if table['undistorted'] else ''}; wrote {manifest}")
    return 0
