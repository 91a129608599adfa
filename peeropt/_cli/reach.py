"""`peeropt reach`: the reachable camera region of a robot config, as JSON and an optional figure."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register", "run_reach"]


def register(subparsers) -> argparse.ArgumentParser:
    """Add the `reach` command to an argparse subparsers object; it sets `func` to `run_reach`."""
    from .options import FIGURE_OUTPUTS, nonneg_int, output_path, positive_int

    p = subparsers.add_parser(
        "reach",
        help="reachable camera poses of a robot standing still (needs mujoco-mjx)",
        description="Solve batched inverse kinematics (MJX) for candidate base poses with the feet fixed and "
        "write the reachable camera region: a boundary in the camera's motion plane, limits on the other "
        "axes and the largest aperture of each reference motion (metres and radians, camera frame OpenCV).",
    )
    p.add_argument(
        "--robot", required=True, type=Path,
        help="robot config TOML (e.g. configs/robots/anymal_like.toml) or a robot's name (anymal_like)"
    )
    p.add_argument("--out", required=True, type=output_path(".json"), help="output JSON (written atomically)")
    p.add_argument("--figure", type=output_path(*FIGURE_OUTPUTS), default=None,
                   help=f"also draw the reach figure ({', '.join(FIGURE_OUTPUTS)})")
    p.add_argument("--samples", type=positive_int, default=None, help="random base poses (default: the config's)")
    p.add_argument("--seed", type=nonneg_int, default=None, help="sampling seed (default: the config's)")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.set_defaults(func=run_reach)
    return p


def run_reach(args) -> int:
    from .._plots import reach_figure
    from .._robot.model import load_robot, load_robot_config
    from .._robot.reach import describe_reach, write_json
    from .options import check_memory, check_outputs

    check_outputs({"--out": args.out, "--figure": args.figure}, args.force)
    config = load_robot_config(args.robot)  # the file, keys and values, before the model is compiled
    samples = args.samples or config.reach.samples
    check_memory(f"--samples {samples} base poses", 4096.0 * samples)
    robot = load_robot(args.robot)
    description = describe_reach(robot, samples=args.samples, seed=args.seed, progress=True)
    write_json(args.out, description, force=args.force)
    if args.figure:
        reach_figure(robot, description, args.figure, force=args.force)
    mp, refs = description["motion_plane"], description["reference_motions"]
    print(
        f"{robot.config.name}: motion plane {100 * mp['extent_x']:.1f} cm x {100 * mp['extent_y']:.1f} cm; "
        + ", ".join(f"{k} aperture {100 * v['max_aperture']:.1f} cm" for k, v in refs.items())
    )
    print(f"wrote {args.out}" + (f" and {args.figure}" if args.figure else ""))
    return 0
