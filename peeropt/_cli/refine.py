"""`peeropt refine-poses`: correct a recording's poses by focusing and write them in the format they came in."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def _levels(text: str) -> tuple[int, ...]:
    """--levels: comma-separated downsampling factors, coarse to fine (integers >= 1)."""
    try:
        vals = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected factors like 8,4,2 (integers >= 1), got {text!r}") from None
    if not vals or any(v < 1 for v in vals):
        raise argparse.ArgumentTypeError(f"expected factors like 8,4,2 (integers >= 1), got {text!r}")
    return vals


def _expected_format(args) -> str:
    """The pose format the recording will be read as, decided from the paths alone (before loading)."""
    from .._io.recordings import MANIFEST_NAME

    if args.poses:
        return "aos"
    path = Path(args.recording)
    if path.suffix.lower() == ".toml" or (path.is_dir() and (path / MANIFEST_NAME).is_file()):
        return "manifest"
    return "aos"


def _options(args):
    from .._refine.options import RefinePosesOptions

    return RefinePosesOptions(dof=args.dof, objective=args.objective, gauge=args.gauge, levels=args.levels,
                              max_translation=args.max_translation, max_rotation=math.radians(args.max_rotation_deg),
                              view=args.view, refine_surface=args.refine_surface, depth=args.depth,
                              exposure=args.exposure, loss=args.loss, template=args.template)


def cmd_refine_poses(args) -> int:
    import numpy as np

    from .._io.pose_files import POSE_FORMATS, save_poses
    from .._refine.refine import refine_poses
    from .main import load_from_args, surface_from_args, view_from_args
    from .options import check_outputs

    fmt = _expected_format(args)
    check_outputs({"--out": args.out, "--report": args.report}, args.force,
                  suffixes={"--out": (POSE_FORMATS[fmt],), "--report": (".json",)})
    opts = _options(args)  # bad values raise OptionError before any work
    surface = None if args.distance is None and args.world_z is None and args.surface is None \
        else surface_from_args(args)
    rec = load_from_args(args)
    view_from_args(rec, args)
    refined, report = refine_poses(rec, surface, options=opts, progress=True)
    if args.report:
        from .._io.files import atomic_path

        doc = report.to_dict()
        doc["recording"] = str(args.recording)
        doc["out"] = str(args.out)
        with atomic_path(args.report, force=args.force) as tmp:
            tmp.write_text(json.dumps(doc, indent=2))
    save_poses(refined, args.out, force=args.force)
    moved = np.linalg.norm(report.translation_m, axis=1)
    print(f"refined {len(rec)} poses ({report.objective}, dof {report.dof}, gauge {report.gauge}, depth "
          f"{report.depth}, loss {report.loss}) in "
          f"{report.seconds:.1f} s: objective {report.objective_before[-1]:.4g} -> {report.objective_after[-1]:.4g}"
          f" at the finest level; moves up to {moved.max() * 100:.2f} cm and "
          f"{math.degrees(float(report.rotation.max())):.3f} deg; {len(report.at_bound)} at a bound, "
          f"{len(report.not_converged)} not converged; wrote {args.out}")
    if rec.masks is None:
        print("note: no occluder masks (--masks, --vdvi): occluders the views also agree on can pull the poses; "
              "without masks the refinement made the alignment worse on some scenes (docs/refine_poses.md): "
              "check the integral before using these poses")
    return 0


def register(subparsers) -> None:
    from .._refine.options import DEPTHS, DOFS, EXPOSURES, GAUGES, LOSSES, OBJECTIVES, TEMPLATES
    from .main import add_recording_args, add_surface_args, add_view_arg
    from .options import positive_float

    p = subparsers.add_parser(
        "refine-poses", help="correct the camera poses by focusing (the views agree on the focal surface)",
        description="Refine each image's pose (translation and small rotation) so that the views agree on the "
        "focal surface (cross-view photo-consistency, or the sharpness of the integral), coarse to fine, with "
        "occluder masks respected. Without a surface option, autofocus finds a plane first. Writes the poses "
        "in the format they were read (AOS JSON: --out .json; manifest: --out .toml).")
    add_recording_args(p)
    add_view_arg(p, "index of the image whose camera is the view (default: the middle one)")
    add_surface_args(p, required=False)
    p.add_argument("--out", required=True, type=Path, help="the corrected poses (.json for AOS, .toml for manifests)")
    p.add_argument("--dof", default="all", choices=DOFS,
                   help="components refined: all (translation and rotation), translation, or in-plane (the "
                        "translation along the camera's x and y) (default: all)")
    p.add_argument("--objective", default="consistency", choices=OBJECTIVES,
                   help="consistency (the views' disagreement on the surface; default) or sharpness (Tenengrad)")
    p.add_argument("--gauge", default="view", choices=GAUGES,
                   help="view: the view image's pose is kept; mean: the mean correction is zero (default: view)")
    p.add_argument("--levels", type=_levels, default=(8, 4, 2),
                   help="downsampling factors, coarse to fine (default: 8,4,2)")
    p.add_argument("--max-translation", type=positive_float, default=0.1,
                   help="bound on each translation component of a correction (m; default 0.1)")
    p.add_argument("--max-rotation-deg", type=positive_float, default=math.degrees(0.02),
                   help="bound on each rotation component of a correction (degrees, below 90; default 1.146)")
    p.add_argument("--refine-surface", action="store_true", help="also refine the plane's offset")
    p.add_argument("--depth", default="auto", choices=DEPTHS,
                   help="where the view's pixels lie: surface (on the focal surface), sweep (each at its own depth "
                        "from a plane sweep where that fits clearly better: occluders agree at their own depths) or "
                        "auto (sweep for 20 or more images without masks, else surface; default)")
    p.add_argument("--exposure", default="match", choices=EXPOSURES,
                   help="match: bring every image to the recording's typical median and spread first and fit each "
                   "image's brightness offset (auto exposure, a thermal camera's drifting offset); none: compare the "
                   "values as recorded (default: match)")
    p.add_argument("--loss", default="auto", choices=LOSSES,
                   help="the robust residual: charbonnier (a far outlier still pulls), geman-mcclure (bounded: "
                        "better with occluders and no masks, worse on clean high-contrast texture) or auto "
                        "(default: geman-mcclure where the depth sweep finds occluders in front of the surface, "
                        "else charbonnier; docs/refine_poses.md)")
    p.add_argument("--template", default="mean", choices=TEMPLATES,
                   help="what each view is compared with: mean (of the other views; default) or median (robust "
                        "to occluders left in a minority of the views: it helped on simulated foliage without masks, "
                        "not on independent scenes; docs/refine_poses.md)")
    p.add_argument("--report", type=Path, help="also write the report (per level and image) as JSON")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.set_defaults(func=cmd_refine_poses)


__all__ = ["register", "cmd_refine_poses"]
