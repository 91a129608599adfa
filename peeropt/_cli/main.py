"""The `peeropt` command line: integrate, focal-stack, view, demo, and the commands of the other modules."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import math
import signal
import sys
import threading
import time
import tomllib
import traceback
from pathlib import Path

import numpy as np

from .._errors import OptionError, PeeroptError
from .compile_cache import enable_compile_cache
from .options import (
    IMAGE_OUTPUTS,
    check_memory,
    check_outputs,
    distance,
    field_of_view,
    finite_float,
    float_list,
    fraction,
    nonneg_int,
    output_path,
    positive_int,
    tilt_angle,
)

# Modules that add their own subcommands with `register(subparsers)`; imported lazily by name so that a heavy
# dependency (mujoco) is loaded only when its command runs.
_COMMAND_MODULES = (
    "peeropt._cli.simulate",
    "peeropt._cli.autofocus",
    "peeropt._cli.refine",
    "peeropt._cli.reach",
    "peeropt._cli.plan",
    "peeropt._cli.figures",
    "peeropt._cli.convert",
    "peeropt._cli.rosbag",
)

PNG_HELP = (
    "PNG output is 8-bit: with --normalize auto (default) 8-bit recordings keep their grey levels, 16-bit ones "
    "are divided by 257, float ones in [0, 1] are scaled by 255 (others min-max); 'minmax' maps the covered "
    "pixels' range to 0-255, 'percentile' their 1st-99th percentiles. Uncovered pixels are 0. "
    ".tiff/.tif/.npy output is float32 raw values."
)


# -------------------------------------------------------------------------------------------- arguments


def add_recording_args(p: argparse.ArgumentParser, masks: bool = True) -> None:
    p.add_argument("recording", help="a recording.toml, an AOS poses .json, a COLMAP sparse model folder (or its "
                   "project folder), a nerfstudio transforms.json, or a directory holding one "
                   "(docs/own_recording.md)")
    p.add_argument("--poses", help="AOS poses JSON overriding the one found in RECORDING")
    p.add_argument("--images", help="image folder overriding the one found in RECORDING (for COLMAP: where the "
                   "model's image names are found; default images/ beside the model)")
    p.add_argument("--fov", type=field_of_view,
                   help="horizontal field of view in degrees, in (0, 180) (AOS recordings have none)")
    if masks:
        g = p.add_mutually_exclusive_group()
        g.add_argument("--vdvi", metavar="T,LB,UB",
                       help="drop vegetation: VDVI masks with the ramp T,LB,UB in [-1, 1] (RGB recordings)")
        g.add_argument("--masks", metavar="DIR", help="mask files matched by image stem (alpha: 1 keep, 0 drop)")
        p.add_argument("--mask", metavar="FILE", dest="static_mask",
                       help="one mask image applied to every image (alpha: 1 keep, 0 drop; the size of the images), "
                       "with --vdvi / --masks multiplied in")


def add_normalize_arg(p: argparse.ArgumentParser) -> None:
    """The PNG normalisation option shared by every command that writes images (see PNG_HELP)."""
    p.add_argument("--normalize", default="auto", choices=["auto", "none", "minmax", "percentile"],
                   help="PNG normalisation (see above)")


def add_surface_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    g = p.add_mutually_exclusive_group(required=required)
    g.add_argument("--distance", type=distance,
                   help="fronto-parallel plane at this distance along the view axis (m)")
    g.add_argument("--world-z", type=finite_float,
                   help="the world plane Z = this value (m), e.g. the ground in AOS data")
    g.add_argument("--surface", metavar="FILE", help="a TOML/JSON surface (see docs/conventions.md)")
    g.add_argument("--dem", metavar="FILE",
                   help="a digital elevation model as the surface: a GeoTIFF, or a PNG with a JSON sidecar "
                        "(docs/dem.md); its values are world z (m)")
    add_dem_args(p)
    p.add_argument("--tilt-x", type=tilt_angle, default=0.0, help="with --distance: tilt about the view x axis (deg)")
    p.add_argument("--tilt-y", type=tilt_angle, default=0.0, help="with --distance: tilt about the view y axis (deg)")


def add_dem_args(p: argparse.ArgumentParser, offset: bool = True) -> None:
    """--dem-offset (with `offset`) and --dem-negate, the options of a --dem surface."""
    if offset:
        p.add_argument("--dem-offset", type=finite_float, default=0.0,
                       help="with --dem: metres added to every height (default: 0)")
    p.add_argument("--dem-negate", action="store_true",
                   help="with --dem: the file holds elevations (up) and the world z points down (AOS recordings): "
                        "use minus them")


def dem_from_args(args, offset: float | None = None):
    """The HeightField of --dem (with --dem-offset, or `offset`, and --dem-negate)."""
    from .._io.dem import load_dem

    offset = getattr(args, "dem_offset", 0.0) if offset is None else offset
    return load_dem(args.dem, offset=offset, negate=args.dem_negate)


def add_view_arg(p: argparse.ArgumentParser, help: str) -> None:
    """--view: the index of a recorded image (0 to N - 1)."""
    p.add_argument("--view", type=nonneg_int, help=help)


def ramp_from_args(args):
    """The --vdvi ramp (T, LB, UB), parsed before any work; None without --vdvi."""
    from .._io.masks import parse_ramp

    text = getattr(args, "vdvi", None)
    if not text:
        return None
    try:
        return parse_ramp(text)
    except PeeroptError as exc:
        raise type(exc)(f"--vdvi {text}: {exc}") from None


def load_from_args(args):
    from .._io.masks import vdvi_alpha
    from .._io.recordings import load_recording

    ramp = ramp_from_args(args)
    rec = load_recording(args.recording, fov_deg=args.fov, poses=args.poses, images=args.images,
                         masks=getattr(args, "masks", None), progress=True)
    if ramp is not None:
        alpha = np.asarray(vdvi_alpha(rec.images, *ramp), np.float32)
        rec = rec.with_masks(alpha)
    static = getattr(args, "static_mask", None)
    if static:
        from .._io.recordings import read_mask

        rec = rec.with_static_mask(read_mask(Path(static)), what=f"--mask {static}")
    return rec


def surface_from_args(args):
    from .._geometry.surfaces import Plane, surface_from_dict

    if args.distance is not None:
        if args.distance <= 0:
            raise PeeroptError(f"--distance must be positive (in front of the view), got {args.distance}")
        return Plane.at_distance(args.distance, math.radians(args.tilt_x), math.radians(args.tilt_y))
    if args.world_z is not None:
        return Plane.world_z(args.world_z)
    if getattr(args, "dem", None) is not None:
        return dem_from_args(args)
    from .._errors import SurfaceError

    path = Path(args.surface)
    if not path.is_file():
        raise SurfaceError(f"--surface {path}: file not found")
    try:
        text = path.read_text()
        d = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SurfaceError(f"--surface {path}: not a readable surface file ({exc})") from exc
    if not isinstance(d, dict):
        raise SurfaceError(f"--surface {path}: expected a table of surface parameters")
    try:
        return surface_from_dict(d.get("surface", d))
    except (ValueError, KeyError, TypeError) as exc:
        raise SurfaceError(f"--surface {path}: {exc}") from None


def view_from_args(rec, args):
    return None if getattr(args, "view", None) is None else _index_option(rec, args.view, "--view")


def _index_option(rec, index: int, option: str) -> int:
    from .._errors import IndexOutOfRangeError

    n = len(rec)
    if not 0 <= index < n:
        where = rec.source or "the recording"
        raise IndexOutOfRangeError(f"{option} {index}: out of range for the {n} images of {where} "
                                   f"(expected 0 to {n - 1})")
    return index


# ---------------------------------------------------------------------------------------------- outputs


def to_png8(image: np.ndarray, weight: np.ndarray | None, value_max: float, mode: str = "auto") -> np.ndarray:
    """8-bit pixels for PNG output (see PNG_HELP)."""
    img = np.asarray(image, np.float32)
    covered = np.ones(img.shape[:2], bool) if weight is None else np.asarray(weight) > 0
    vals = img[covered]
    if mode == "auto":
        if value_max == 255.0:
            out = img
        elif value_max == 65535.0:
            out = img / 257.0
        elif vals.size and vals.min() >= 0 and vals.max() <= 1.0:
            out = img * 255.0
        else:
            mode = "minmax"
    if mode in ("minmax", "percentile"):
        if vals.size == 0:
            lo, hi = 0.0, 1.0
        elif mode == "minmax":
            lo, hi = float(vals.min()), float(vals.max())
        else:
            lo, hi = (float(x) for x in np.percentile(vals, [1, 99]))
        out = (img - lo) / max(hi - lo, 1e-12) * 255.0
    elif mode == "none":
        out = img
    elif mode != "auto":
        raise PeeroptError(f"unknown normalisation '{mode}'")
    out = np.where(covered[..., None] if out.ndim == 3 else covered, out, 0.0)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def write_output(path, image, weight, value_max, *, normalize="auto", force=False) -> None:
    """Write an integral to PNG (8-bit, normalised) or TIFF/NPY (float32 raw), atomically."""
    from .._io.files import atomic_path, write_image

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".png":
        data = to_png8(image, weight, value_max, normalize)
    elif suffix in (".tif", ".tiff", ".npy"):
        data = np.asarray(image, np.float32)
    else:
        raise PeeroptError(f"{path}: output must end in .png, .tif, .tiff or .npy")
    with atomic_path(path, force=force) as tmp:
        write_image(tmp, data)


# --------------------------------------------------------------------------------------------- commands


def cmd_integrate(args) -> int:
    from .._integrate.api import integrate

    check_outputs({"--out": args.out, "--weight-out": args.weight_out}, args.force)
    surface = surface_from_args(args)
    rec = load_from_args(args)
    t0 = time.perf_counter()
    out = integrate(rec, surface, view_from_args(rec, args), reduce=args.reduce, trim=args.trim)
    image = np.asarray(out.image)
    weight = np.asarray(out.weight)
    dt = time.perf_counter() - t0
    write_output(args.out, image, weight, rec.value_max, normalize=args.normalize, force=args.force)
    if args.weight_out:
        write_output(args.weight_out, weight, None, 1.0, normalize="none" if args.weight_out.suffix.lower() != ".png"
                     else "minmax", force=args.force)
    covered = weight > 0
    print(f"integrated {len(rec)} images of {rec.width}x{rec.height} in {dt:.2f} s (including compilation); "
          f"{covered.mean() * 100:.1f}% of pixels covered, up to {weight.max():.0f} views; wrote {args.out}")
    return 0


def cmd_focal_stack(args) -> int:
    from .._integrate.api import focal_stack
    from .._io.files import atomic_dir

    _check_stack_options(args)
    out_dir = Path(args.out)
    check_outputs({"--out": out_dir}, args.force)
    rec = load_from_args(args)
    k_layers = len(args.offsets) if args.dem else args.layers
    what = f"--offsets of {k_layers} layers" if args.dem else f"--layers {k_layers}"
    check_memory(f"{what} of {rec.width}x{rec.height} pixels x {rec.channels} bands",
                 8.0 * k_layers * rec.width * rec.height * (rec.channels + 1))
    if args.dem:  # the DEM at each offset
        values = np.asarray(args.offsets, np.float64)
        field = dem_from_args(args)
        layers_in = [field.with_offset(o) for o in values]
        key, label = "offset_m", lambda o: f"offset{o:+.3f}m"  # noqa: E731
    else:
        if args.spacing == "inverse":
            values = 1.0 / np.linspace(1.0 / args.near, 1.0 / args.far, args.layers)
        else:
            values = np.linspace(args.near, args.far, args.layers)
        layers_in = values.tolist()
        key, label = "distance_m", lambda d: f"{d:.3f}m"  # noqa: E731
    t0 = time.perf_counter()
    out = focal_stack(rec, layers_in, view_from_args(rec, args))
    images = np.asarray(out.image)
    weights = np.asarray(out.weight)
    dt = time.perf_counter() - t0
    layers = []
    with atomic_dir(out_dir, force=args.force) as tmp:
        for k, v in enumerate(values):
            name = f"layer_{k:02d}_{label(v)}.{args.format}"
            write_output(tmp / name, images[k], weights[k], rec.value_max, normalize=args.normalize)
            layers.append({"index": k, key: float(v), "file": name,
                           "covered_fraction": float((weights[k] > 0).mean())})
        doc = {"recording": str(args.recording), "layers": layers, "seconds": dt}
        doc.update({"dem": str(args.dem)} if args.dem else {"spacing": args.spacing})
        (tmp / "stack.json").write_text(json.dumps(doc, indent=2))
    what = f"the DEM {args.dem} at {len(values)} offsets" if args.dem else f"{args.near} m to {args.far} m"
    print(f"{len(values)} layers: {what} in {dt:.2f} s; wrote {out_dir}")
    return 0


def _check_stack_options(args) -> None:
    """--near, --far and --layers for planes, or --dem with --offsets."""
    if args.dem is not None:
        given = [o for o in ("near", "far", "layers") if getattr(args, o) is not None]
        if given or args.offsets is None:
            raise OptionError("--dem takes the layers' offsets from --offsets (not --near, --far, --layers)")
        return
    if args.offsets is not None:
        raise OptionError("--offsets are the offsets of a --dem")
    missing = [f"--{o}" for o in ("near", "far", "layers") if getattr(args, o) is None]
    if missing:
        raise OptionError(f"a stack of planes needs {', '.join(missing)} (or --dem with --offsets)")
    if not args.near < args.far:
        raise OptionError(f"--near {args.near} must be less than --far {args.far}")


def cmd_view(args) -> int:
    from .._integrate.api import pinhole_view

    check_outputs({"--out": args.out}, args.force)
    surface = None
    if any(x is not None for x in (args.distance, args.world_z, args.surface, args.dem)):
        surface = surface_from_args(args)
    rec = load_from_args(args)
    index = _index_option(rec, args.index, "--index")
    out = pinhole_view(rec, index, view_from_args(rec, args), surface)
    write_output(args.out, np.asarray(out.image), np.asarray(out.weight), rec.value_max,
                 normalize=args.normalize, force=args.force)
    print(f"wrote image {index} ({rec.names[index]}) to {args.out}")
    return 0


QUICK_DEMO = {"samples": 10, "size": (128, 96)}


def cmd_demo(args) -> int:
    from .._demo import run_demo

    check_outputs({"--out": args.out}, args.force)
    if args.quick:
        return run_demo(Path(args.out), force=args.force, **QUICK_DEMO)
    return run_demo(Path(args.out), force=args.force)


def _register_integrate(sub) -> None:
    p = sub.add_parser("integrate", help="integrate a recording on a focal surface",
                       description="Integrate a recording on a focal surface seen from a virtual view. " + PNG_HELP)
    add_recording_args(p)
    add_view_arg(p, "index of the image whose camera is the view (default: the middle one)")
    add_surface_args(p)
    p.add_argument("--out", required=True, type=output_path(*IMAGE_OUTPUTS), help="output image (.png, .tiff, .npy)")
    p.add_argument("--weight-out", type=output_path(*IMAGE_OUTPUTS),
                   help="also write the weight image (views per pixel) here (.png, .tiff, .npy)")
    p.add_argument("--reduce", default="mean", choices=["mean", "median", "trimmed"],
                   help="how each pixel's samples are combined: the (alpha-weighted) mean, or the median or "
                        "trimmed mean, robust to occluders left in a minority of the views (default: mean)")
    p.add_argument("--trim", type=fraction, default=0.2,
                   help="--reduce trimmed: the fraction of the samples dropped at each end, below 0.5 (0.2)")
    add_normalize_arg(p)
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.set_defaults(func=cmd_integrate)


def _register_focal_stack(sub) -> None:
    p = sub.add_parser("focal-stack", help="integrals on K planes from near to far, or on a DEM at K offsets",
                       description="A focal stack: K fronto-parallel planes from --near to --far (metres), "
                       "spaced uniformly in inverse distance by default; or, with --dem, a digital elevation "
                       "model at each of the --offsets. " + PNG_HELP)
    add_recording_args(p)
    add_view_arg(p, "index of the image whose camera is the view")
    p.add_argument("--near", type=distance, help="nearest layer distance (m)")
    p.add_argument("--far", type=distance, help="farthest layer distance (m)")
    p.add_argument("--layers", type=positive_int, help="number of layers K")
    p.add_argument("--dem", metavar="FILE", help="layers on this digital elevation model (docs/dem.md) instead "
                   "of planes, one at each of --offsets")
    p.add_argument("--offsets", type=float_list, metavar="M,M,...",
                   help="with --dem: the layers' vertical offsets (m, comma-separated), added to every height")
    add_dem_args(p, offset=False)
    p.add_argument("--spacing", default="inverse", choices=["inverse", "linear"],
                   help="layer spacing: uniform in 1/distance (even disparity steps) or in distance")
    p.add_argument("--format", default="png", choices=["png", "tiff", "npy"], help="layer file format")
    add_normalize_arg(p)
    p.add_argument("--out", required=True, help="output directory (layers + stack.json)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output directory")
    p.set_defaults(func=cmd_focal_stack)


def _register_view(sub) -> None:
    p = sub.add_parser("view", help="write one recorded image (optionally reprojected to another view)",
                       description="The reference tool's pinhole mode: one image alone. With --view and a "
                       "surface, it is reprojected to that view through the surface. " + PNG_HELP)
    add_recording_args(p)
    p.add_argument("--index", type=nonneg_int, required=True, help="the image to show (0 to N - 1)")
    add_view_arg(p, "reproject to this image's camera (needs a surface)")
    add_surface_args(p, required=False)
    add_normalize_arg(p)
    p.add_argument("--out", required=True, type=output_path(*IMAGE_OUTPUTS), help="output image (.png, .tiff, .npy)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.set_defaults(func=cmd_view)


def _register_demo(sub) -> None:
    p = sub.add_parser("demo", help="run the end-to-end demo on an embedded default scene",
                       description="Generate a small occluded scene, integrate it, and write a report.")
    p.add_argument("--out", required=True, type=Path, help="a new output directory")
    p.add_argument("--force", action="store_true", help="overwrite an existing output directory")
    p.add_argument("--quick", action="store_true",
                   help=f"a small run to check an install: {QUICK_DEMO['samples']} views of "
                        f"{QUICK_DEMO['size'][0]} x {QUICK_DEMO['size'][1]} pixels instead of the defaults")
    p.set_defaults(func=cmd_demo)


def build_parser() -> argparse.ArgumentParser:
    """The `peeropt` parser: the commands defined here, then one per module of `_COMMAND_MODULES`."""
    parser = argparse.ArgumentParser(
        prog="peeropt",
        description="Synthetic-aperture peering: integrate posed images on focal surfaces to see through "
        "occlusion. Lengths in metres, angles in degrees on the command line.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for register in (_register_integrate, _register_focal_stack, _register_view, _register_demo):
        register(sub)
    for name in _COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        mod.register(sub)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C so that every cleanup runs (temporaries removed)."""


@contextlib.contextmanager
def sigterm_as_interrupt():
    """While inside, SIGTERM raises `Terminated` (a KeyboardInterrupt) in the main thread, once (later SIGTERMs are
    ignored while the cleanups run); the previous handler is restored on leaving. Outside the main thread (where
    handlers cannot be set) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the cleanup short
        raise Terminated(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv=None) -> int:
    """Run the command line; returns the exit status: 0 done, 2 a user error (any `PeeroptError`, reported as
    `peeropt CMD: error: ...`), 1 a bug (any other exception, with its traceback), 130 Ctrl-C, 143 SIGTERM.
    An option argparse rejects is reported by argparse (`peeropt CMD: error: argument --OPTION: ...`) and gives 2
    too; --help still exits through SystemExit(0)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        if exc.code in (0, None):
            raise
        return exc.code if isinstance(exc.code, int) else 2
    with sigterm_as_interrupt():
        try:
            enable_compile_cache(args.command)  # compiled programs kept on disk for later runs (compile_cache)
            return int(args.func(args) or 0)
        except PeeroptError as exc:
            print(f"peeropt {args.command}: error: {exc}", file=sys.stderr)
            return 2
        except Terminated:
            print(f"peeropt {args.command}: terminated; nothing was overwritten", file=sys.stderr)
            return 143
        except KeyboardInterrupt:
            print(f"peeropt {args.command}: interrupted; nothing was overwritten", file=sys.stderr)
            return 130
        except Exception:  # noqa: BLE001 - anything that is not a user error is a bug: show where it happened
            traceback.print_exc()
            print(f"peeropt {args.command}: internal error (a bug in peeropt, not in the input); please report "
                  "it with the traceback above", file=sys.stderr)
            return 1


if __name__ == "__main__":
    sys.exit(main())
