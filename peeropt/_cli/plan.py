"""`peeropt plan`: choose a peering path inside a robot's reach that sees the most of an occluded target."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from .._errors import OptionError

__all__ = ["register", "run_plan"]


def register(subparsers) -> argparse.ArgumentParser:
    """Add the `plan` command to an argparse subparsers object; it sets `func` to `run_plan`."""
    from .options import distance, field_of_view, output_path, positive_float, positive_int

    p = subparsers.add_parser(
        "plan",
        help="plan camera poses inside a robot's reach that reveal the most of an occluded target",
        description="Greedy next-best-view over reachable camera poses, continuous refinement (optimistix) "
        "through a smooth visibility surrogate, and path ordering under the speed limits. The JSON holds the "
        "poses (it is a motion file for `peeropt simulate --motion`), joint trajectories, the predicted "
        "seen_fraction / mean_visibility and the same numbers for the reference motions (rotation, horizontal, "
        "diagonal) at the same sample count and their largest reachable aperture. Metres, seconds. Compiled "
        "programs are kept in ~/.cache/peeropt/jax (PEEROPT_COMPILE_CACHE: another directory, or off).",
    )
    p.add_argument("source", type=Path, help="a scene TOML (known occluders), or a recording with masks (a first "
                   "scan: adaptive mode adds samples where it left the target unseen)")
    p.add_argument("--robot", required=True, type=Path,
                   help="robot config TOML or name (anymal_like; needs mujoco-mjx), or a reach description JSON from "
                        "`peeropt reach`")
    p.add_argument("--samples", type=positive_int, required=True, help="number of camera poses N (>= 1)")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="seconds the path may take (default: its minimum)")
    p.add_argument("--objective", default="coverage", choices=["coverage", "contrast"],
                   help="coverage (with masking: target points seen by >= 1 view) or contrast (without: mean "
                   "visibility minus its spread)")
    p.add_argument("--focus", type=distance, default=None,
                   help="target distance (m); required for a recording, default the scene's target")
    p.add_argument("--occluder-distance", type=distance, default=None,
                   help="recordings: occluder depth (m), default estimated from the masks")
    p.add_argument("--fov", type=field_of_view, default=None,
                   help="recordings without intrinsics: field of view (deg)")
    p.add_argument("--mean-floor", type=_mean_floor, default="start", metavar="{start,references,none,VALUE}",
                   help="coverage: mean visibility the plan must not fall below (some coverage is traded to meet "
                   "it): start (default: the starting pattern's, the reference motion that sees most), references "
                   "(the highest of the three reference motions'), none, or a number in [0, 1]")
    p.add_argument("--no-refine", action="store_true", help="skip the continuous refinement")
    p.add_argument("--grid", type=positive_int, nargs=2, default=(64, 48), metavar=("W", "H"),
                   help="target point grid (64 48)")
    p.add_argument("--width", type=positive_int, default=160,
                   help="scenes: image width (px) the occluders are baked at")
    p.add_argument("--out", required=True, type=output_path(".json"), help="output plan JSON (written atomically)")
    p.add_argument("--figure", type=output_path(".png"), default=None, help="also draw the plan (PNG)")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.set_defaults(func=run_plan)
    return p


def run_plan(args) -> int:
    from .._planning.plan import plan, write_plan
    from .._plots import plan_figure
    from .options import check_memory, check_outputs

    check_outputs({"--out": args.out, "--figure": args.figure}, args.force)
    if args.out.resolve() == (args.figure.resolve() if args.figure else None):
        raise OptionError(f"--out and --figure name the same file {args.out}")
    check_robot_option(args.robot)
    w, h = args.grid
    check_memory(f"--samples {args.samples} over a --grid of {w} x {h} points", 64.0 * args.samples * w * h)
    src = args.source
    if src.suffix.lower() == ".toml" and _is_scene(src):
        target = src
    else:
        from .._io.recordings import load_recording

        target = load_recording(src, fov_deg=args.fov)
    p = plan(target, args.robot, samples=args.samples, duration=args.duration, objective=args.objective,
             focal_distance=args.focus, occluder_distance=args.occluder_distance, refine=not args.no_refine,
             grid=tuple(args.grid), width=args.width, mean_floor=args.mean_floor, progress=True)
    write_plan(p, args.out, force=args.force)
    if args.figure:
        plan_figure(p, args.figure, force=args.force)
    ref = ", ".join(f"{k} {v['seen_fraction']:.3f} / {v['mean_visibility']:.3f}" for k, v in p.references.items())
    print(f"plan of {p.samples} poses in {p.duration:.2f} s: seen fraction {p.predicted['seen_fraction']:.3f}, "
          f"mean visibility {p.predicted['mean_visibility']:.3f} (references: {ref})")
    print(f"wrote {args.out}" + (f" and {args.figure}" if args.figure else ""))
    return 0


def check_robot_option(robot: Path) -> None:
    """--robot, before any work: a reach JSON must exist; a robot config (a path or a name) must load (its file,
    keys and values: `load_robot_config`; its model and the names it uses: `check_robot_model`)."""
    from .._io.resources import resolve_config

    if robot.suffix.lower() == ".json":
        if not robot.is_file():
            raise OptionError(f"--robot {robot}: reach description not found")
        return
    from .._robot.model import check_robot_model, load_robot_config

    check_robot_model(load_robot_config(resolve_config("robots", robot)))


def _mean_floor(text: str):
    """--mean-floor: "references", "start", "none" (None) or a number in [0, 1]."""
    if text.lower() in ("references", "start", "none"):
        return None if text.lower() == "none" else text.lower()
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected references, start, none or a number in [0, 1], got {text!r}")
    return value


def _is_scene(path: Path) -> bool:
    """A scene TOML has a [target] or [foliage] table; a recording manifest does not."""
    import tomllib

    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return any(k in doc for k in ("target", "foliage", "fence"))
