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

import numpy as np

__all__ = ["register", "main", "write_simulation"]


def register(subparsers) -> argparse.ArgumentParser:
    """Add the `simulate` command to an argparse subparsers object."""
    from .options import field_of_view, nonneg_int, positive_float, positive_int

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
    p.add_argument("--aperture", type=positive_float, default=0.15,
                   help="aperture of a named motion, metres (0.15); the outer views must still see the target "
                        "centre")
    p.add_argument("--samples", type=positive_int, default=30, help="number of views of a named motion (30)")
    p.add_argument("--size", type=_size, default=None, help="image size WxH (default: the scene's camera)")
    p.add_argument("--fov", type=field_of_view, default=None, help="horizontal field of view, degrees")
    p.add_argument("--seed", type=nonneg_int, default=None, help="override the scene's seed")
    p.add_argument("--with-masks", action="store_true", help="also store the true alpha as the recording's masks")
    p.add_argument("--out", type=Path, required=True, help="output directory (must not exist unless --force)")
    p.add_argument("--force", action="store_true", help="replace an existing output directory")
    p.set_defaults(func=run)
    return p


MAX_PIXELS = 1 << 26  # 64 megapixels a view


def _size(text: str | None):
    """--size WxH: two integers >= 2 (argparse `type=`)."""
    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must look like 640x480 (W x H in pixels), got {text!r}") from None
    if w < 2 or h < 2:
        raise argparse.ArgumentTypeError(f"must be at least 2x2 pixels, got {text!r}")
    if w * h > MAX_PIXELS:
        raise argparse.ArgumentTypeError(f"must have at most {MAX_PIXELS} pixels a view, got {text!r}")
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


def _scene_and_motion(args):
    """The scene (with --size / --fov / --seed applied) and the motion, checked against each other."""
    import dataclasses

    from .._errors import OptionError, PeeroptError
    from .._geometry.motions import MOTION_NAMES, motion_by_name
    from .._scenes.model import load_scene
    from .._scenes.render import load_motion_file

    scene = load_scene(args.scene)
    cam = scene.camera
    try:
        if args.size is not None:
            cam = dataclasses.replace(cam, width=args.size[0], height=args.size[1])
        if args.fov is not None:
            cam = dataclasses.replace(cam, fov_deg=args.fov)
    except PeeroptError as exc:
        raise OptionError(f"--size {args.size} / --fov {args.fov}: {exc}") from None
    scene = scene.replace(camera=cam, **({} if args.seed is None else {"seed": args.seed}))
    motion = str(args.motion)
    if Path(motion).is_file() or Path(motion).suffix:
        mot = load_motion_file(motion)
    elif motion not in MOTION_NAMES:
        raise OptionError(f"--motion {motion!r}: not a file and not one of {', '.join(MOTION_NAMES)}")
    else:
        _check_aperture(args.aperture, scene)
        _check_memory(scene, args.samples, args.with_masks)  # before the motion's poses are made
        try:
            mot = motion_by_name(motion, args.aperture, args.samples)
        except ValueError as exc:
            if isinstance(exc, PeeroptError):
                raise
            raise OptionError(f"--aperture {args.aperture} / --samples {args.samples}: {exc}") from None
    d = scene.target_distance_m
    z = np.asarray(mot.T_start_camera.translation)[:, 2]
    if z.max() >= d:
        raise OptionError(f"--motion {motion}: a camera {z.max():g} m forward is at or past the target at {d:g} m")
    return scene, mot


def _check_aperture(aperture: float, scene) -> None:
    """Refuse a named motion's aperture whose outer views would not see the target centre (the views look along
    +z; half the aperture off the centre against half the narrower field of view at the target distance)."""
    import math

    from .._errors import OptionError

    cam = scene.camera
    d = scene.target_distance_m
    half_h = math.tan(math.radians(cam.fov_deg) / 2)
    half = half_h * min(cam.width, cam.height) / cam.width
    limit = 2 * d * half
    if aperture >= limit:
        raise OptionError(
            f"--aperture {aperture:g}: the outer views ({aperture / 2:g} m off the centre) would not see the target "
            f"centre at {d:g} m with a {cam.fov_deg:g} degree field of view; expected an aperture in (0, {limit:.3g}) m"
        )


def _check_memory(scene, samples: int, with_masks: bool) -> None:
    from .options import check_memory

    cam = scene.camera
    bands = len(scene.channels)
    # images and clean views (float32 while rendered), masks, depth, labels, clean labels, alpha
    per_pixel = 2 * 4 * bands + 1 + 4 + 1 + 1 + (4 if with_masks else 0)
    nbytes = float(samples) * cam.width * cam.height * per_pixel
    check_memory(f"--samples {samples} of {cam.width}x{cam.height} pixels x {bands} bands", nbytes)


def run(args) -> int:
    from .._scenes.render import simulate
    from .options import check_outputs

    check_outputs({"--out": args.out}, args.force)
    scene, mot = _scene_and_motion(args)
    _check_memory(scene, mot.samples, args.with_masks)  # motion files too
    rec, truth = simulate(scene, mot, with_masks=args.with_masks, progress=True)
    sim = {"motion": str(args.motion), "aperture_m": args.aperture, "samples": len(rec),
           "seed": truth.scene.seed, "leaf_probability": truth.calibration.probability,
           "density_measured": truth.calibration.density}
    write_simulation(rec, truth, args.out, force=args.force, extra={"simulation": sim})
    cal = truth.calibration
    print(f"wrote {len(rec)} views of {rec.width}x{rec.height} to {args.out} (target at "
          f"{truth.target_distance:g} m, hidden fraction {cal.density:.3f} in the centre view)")
    return 0


def main(argv=None) -> int:
    """Run `simulate` on its own: `python -m peeropt._cli.simulate SCENE.toml --out DIR ...`."""
    from .main import main as peeropt_main

    return peeropt_main(["simulate", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
