"""`peeropt simulate`: render a procedural scene along a peering motion into a recording plus ground truth.

Output directory layout:
    recording.toml, images/, [masks/]   the recording (peeropt manifest; the scene config in [scene])
    truth.json                          target distance, densities, occluder layers, sensor, labels
    truth/masks/    8-bit PNG, 255 = occluder seen (leaf or fence); per-view files are named after the images
                    (the recording's names, e.g. fence_foliage_0007.png)
    truth/alpha/    8-bit PNG alpha (255 = keep): `load_recording(DIR, masks=DIR/truth/alpha)`
    truth/depth/    float32 TIFF, camera-frame depth in metres (0 = nothing hit)
    truth/clean/    the views without occluders or noise (same type as images/)
    truth/labels/   8-bit PNG labels (truth.json "labels")
    truth/reference.png (+ .npy, _depth.tiff, _labels.png)   the clean centre view, reference for SSIM/PSNR
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["register", "main", "write_simulation"]


def register(subparsers) -> argparse.ArgumentParser:
    """Add the `simulate` command to an argparse subparsers object."""
    p = subparsers.add_parser(
        "simulate",
        help="render a procedural occluded scene into a recording with ground truth",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scene", type=Path,
                   help="scene TOML file, or the name of a scene peeropt carries (e.g. fence_foliage; see "
                        "configs/scenes/)")
    p.add_argument("--motion", default="horizontal",
                   help="horizontal | vertical | diagonal | rotation, or a JSON/TOML file of camera offsets or "
                        "poses relative to the centre camera (default: horizontal)")
    p.add_argument("--aperture", type=float, default=0.15, help="aperture of a named motion, metres (0.15)")
    p.add_argument("--samples", type=int, default=30, help="number of views of a named motion (30)")
    p.add_argument("--size", default=None, help="image size WxH (default: the scene's camera)")
    p.add_argument("--fov", type=float, default=None, help="horizontal field of view, degrees")
    p.add_argument("--seed", type=int, default=None, help="override the scene's seed")
    p.add_argument("--with-masks", action="store_true", help="also store the true alpha as the recording's masks")
    p.add_argument("--out", type=Path, required=True, help="output directory (must not exist unless --force)")
    p.add_argument("--force", action="store_true", help="replace an existing output directory")
    p.set_defaults(func=run)
    return p


def _size(text: str | None):
    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"--size must look like 640x480, got {text!r}") from None
    if w < 2 or h < 2:
        raise SystemExit(f"--size must be at least 2x2, got {text!r}")
    return w, h


def write_simulation(recording, truth, out: Path, *, force: bool = False, extra: dict | None = None) -> Path:
    """Write a simulated recording and its ground truth to `out` atomically (refuses an existing `out`)."""
    from .._io.files import atomic_dir
    from .._io.recordings import save_recording
    from .._scenes.model import scene_to_dict
    from .._scenes.render import save_truth

    tables = {"scene": scene_to_dict(truth.scene)}
    if extra:
        tables.update(extra)
    with atomic_dir(out, force=force) as tmp:
        # save_recording writes (atomically) into the fresh temporary folder; the truth goes beside it.
        save_recording(recording, tmp, force=True, extra=tables)
        save_truth(truth, tmp / "truth", recording.names)
        (tmp / "truth.json").write_text(json.dumps(truth.summary(), indent=2) + "\n")
    return out


def run(args) -> int:
    from .._errors import PeeroptError
    from .._scenes.render import simulate

    if args.out.exists() and not args.force:
        print(f"error: {args.out} exists already: pass --force to overwrite it", file=sys.stderr)
        return 2
    try:
        rec, truth = simulate(args.scene, args.motion, samples=args.samples, aperture=args.aperture,
                              size=_size(args.size), fov_deg=args.fov, seed=args.seed,
                              with_masks=args.with_masks, progress=True)
        sim = {"motion": str(args.motion), "aperture_m": args.aperture, "samples": len(rec),
               "seed": truth.scene.seed, "leaf_probability": truth.calibration.probability,
               "density_measured": truth.calibration.density}
        write_simulation(rec, truth, args.out, force=args.force, extra={"simulation": sim})
    except PeeroptError:
        raise  # the command line reports these with exit 2
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    cal = truth.calibration
    print(f"wrote {len(rec)} views of {rec.width}x{rec.height} to {args.out} (target at "
          f"{truth.target_distance:g} m, hidden fraction {cal.density:.3f} in the centre view)")
    return 0


def main(argv=None) -> int:
    """Run `simulate` on its own: `python -m peeropt._cli.simulate SCENE.toml --out DIR ...`."""
    parser = argparse.ArgumentParser(prog="peeropt")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(["simulate", *(sys.argv[1:] if argv is None else argv)])
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
