"""`peeropt autofocus`: find the sharpest focal surface of a recording and write it as JSON."""

from __future__ import annotations

import json
import math
import sys

from .._errors import OptionError, PeeroptError


def _parse_roi(text: str):
    try:
        vals = [int(v) for v in text.split(",")]
    except ValueError:
        raise OptionError(f"--roi must be X,Y,W,H in integer pixels, got {text!r}") from None
    if len(vals) != 4:
        raise OptionError(f"--roi must be X,Y,W,H (four integers), got {text!r}")
    return tuple(vals)


def _check_roi(roi, width: int, height: int) -> None:
    """The ROI check of the library, reported against the option."""
    from .._autofocus.errors import AutofocusError
    from .._autofocus.roi import check_roi

    try:
        check_roi(roi, width, height, what="view")
    except AutofocusError as exc:
        raise OptionError(f"--roi {','.join(map(str, roi))}: {exc}") from None


def _finite(x):
    """JSON-safe: non-finite floats (a missed surface's distance) become null."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def cmd_autofocus(args) -> int:
    import numpy as np

    from .._autofocus.search import autofocus
    from .._integrate.api import integrate
    from .._io.files import atomic_path
    from .._io.masks import check_masks
    from .main import dem_from_args, load_from_args, view_from_args, write_output
    from .options import check_outputs

    check_outputs({"--json": args.json, "--image": args.image}, args.force)
    if (args.near is None) != (args.far is None):
        raise OptionError("give both --near and --far, or neither")
    if args.near is not None and not args.near < args.far:
        raise OptionError(f"--near {args.near} must be less than --far {args.far}")
    if (args.surface == "dem") != (args.dem is not None):
        raise OptionError("--surface dem needs --dem FILE, and --dem needs --surface dem")
    roi = None if args.roi is None else _parse_roi(args.roi)
    rec = load_from_args(args)
    if rec.masks is not None:
        try:
            check_masks(rec.masks, rec.names)
        except PeeroptError as exc:
            where = f"--vdvi {args.vdvi}" if args.vdvi else f"--masks {args.masks}" if args.masks else "the masks"
            raise type(exc)(f"{args.recording}: {where}: {exc}") from None
    if roi is not None:
        _check_roi(roi, rec.width, rec.height)
    view = view_from_args(rec, args)
    dem = {} if args.dem is None else {"dem": dem_from_args(args)}
    # Bad options raise AutofocusError / SurfaceError (PeeroptErrors): anything else is a bug.
    result = autofocus(rec, view, surface=args.surface, roi=roi, search=args.search, measure=args.measure,
                       near=args.near,
                       far=args.far, peaks=args.peaks, rule=args.rule, ratio=args.ratio,
                       detrend_px=args.detrend_px, relative=args.relative, fixed_content=args.fixed_content,
                       split=args.split, progress=True, **dem)
    doc = result.to_dict()
    doc["recording"] = str(args.recording)
    doc["view"] = view
    doc["roi"] = None if roi is None else list(roi)
    text = json.dumps(_finite(doc), indent=2, allow_nan=False)
    if args.image:
        out = integrate(rec, result.surface, view)
        write_output(args.image, np.asarray(out.image), np.asarray(out.weight), rec.value_max,
                     normalize=args.normalize, force=args.force)
    with atomic_path(args.json, force=args.force) as tmp:
        tmp.write_text(text)
    peaks = ", ".join(f"{p.distance:.3f} m ({p.score:.3g})" for p in result.peaks)
    if result.fixed_fraction > 0:
        print(f"left {result.fixed_fraction:.2%} of the pixels out as image-fixed content")
    for lay in result.layers:
        print(f"  layer {lay.distance:.3f} m ({lay.disparity_px:.2f} px of disparity, {lay.significance:.1f} sd, "
              f"{lay.method}): {lay.role}")
    print(f"autofocus ({result.kind}): {result.distance:.3f} m, score {result.score:.4g}, "
          f"{result.evaluations} integrals in {result.timings['total']:.2f} s; peaks: {peaks}; "
          f"chose {result.chosen_peak}: {result.reason}; wrote {args.json}")
    for warning in result.warnings:
        print(f"peeropt autofocus: warning: {warning}", file=sys.stderr)
    return 0


def register(subparsers) -> None:
    from .._autofocus.measures import MEASURES
    from .._autofocus.options import SEARCHES
    from .._autofocus.search import KINDS, RULES
    from .main import PNG_HELP, add_dem_args, add_normalize_arg, add_recording_args, add_view_arg
    from .options import IMAGE_OUTPUTS, distance, fraction, nonneg_float, output_path, positive_int

    p = subparsers.add_parser(
        "autofocus", help="find the sharpest focal surface (plane, tilted plane, world plane, cylinder, dome)",
        description="--search layers: sweep fronto-parallel planes (or world planes) a quarter pixel of "
        "disparity apart, ask per pixel where the views agree best (the tightest range of a quarter of the views' "
        "samples, so a target half hidden by leaves still counts), vote, and take the scene's depth layers from "
        "the vote curve: the farthest layer is the target, the nearer ones are occluders; the target is then "
        "located at full resolution (shape kinds are fitted from it on the sharpness score). --search sharpness: "
        "score each plane by its detrended sharpness s(u) - (s(u + d) + s(u - d)) / 2, refine the best peaks with "
        "optimistix and pick the farthest peak that scores within --ratio of the best. The default, --search "
        "combined, runs both and returns the farther result. Writes the surface, the "
        "sweep curve, the peaks and the layers as JSON. " + PNG_HELP)
    add_recording_args(p)
    add_view_arg(p, "index of the image whose camera is the view (default: the middle one)")
    p.add_argument("--surface", default="plane", choices=KINDS, help="surface kind to fit (default: plane)")
    p.add_argument("--dem", metavar="FILE", help="--surface dem: the digital elevation model whose vertical offset "
                   "is fitted (a GeoTIFF, or a PNG with a JSON sidecar: docs/dem.md)")
    add_dem_args(p, offset=False)
    p.add_argument("--roi", metavar="X,Y,W,H", help="score only this view region (pixels; X = column)")
    p.add_argument("--search", default="layers", choices=SEARCHES,
                   help="layers (default: the farthest consistency layer; the sharpness search when none stands "
                   "out), combined (the farther of the layers and the sharpness results) or sharpness (the "
                   "sharpness sweep's peaks); shape kinds use sharpness")
    p.add_argument("--measure", default=None, choices=sorted([*MEASURES, "tenengrad"]),
                   help="focus measure (default: tenv for plane and world-plane, tenengrad for the shape fits)")
    p.add_argument("--near", type=distance, help="nearest sweep distance along the view axis (m)")
    p.add_argument("--far", type=distance, help="farthest sweep distance along the view axis (m)")
    p.add_argument("--peaks", type=positive_int, default=3, help="peaks to refine (default: 3)")
    p.add_argument("--rule", default="farthest", choices=RULES,
                   help="which layer (or, --search sharpness, refined peak) to return (default: farthest)")
    p.add_argument("--ratio", type=fraction, default=0.3, help="score ratio to the best peak for --rule farthest")
    p.add_argument("--detrend-px", type=nonneg_float, default=2.0,
                   help="detrending offset d of the plane score (pixels of disparity across the aperture; 0 = plain "
                   "score; default: 2)")
    p.add_argument("--relative", action="store_true",
                   help="planes: divide the detrended score by the plain one (how much sharper a plane is than its "
                   "neighbours; lets a weak target behind a strong occluder layer win, e.g. a forest floor under "
                   "a canopy); use with a measure whose score stays positive, e.g. --measure teng")
    p.add_argument("--split", action="store_true",
                   help="the layers search with a second detector, the split-aperture agreement (the views' two "
                   "halves integrated and their fine detail correlated): finds faint targets behind dense "
                   "occluders that the consistency vote misses, but also false far layers on some scenes "
                   "(docs/autofocus_eval.md)")
    p.add_argument("--fixed-content", action="store_true",
                   help="leave image-fixed content out of the scores (a stamp, dead pixels, lens dirt: pixels sharp in "
                   "the mean image and constant across the views; edges parallel to a line of cameras are taken "
                   "for it too)")
    p.add_argument("--json", required=True, type=output_path(".json"), help="output JSON file")
    p.add_argument("--image", type=output_path(*IMAGE_OUTPUTS),
                   help="also write the focused integral here (.png, .tiff, .npy)")
    add_normalize_arg(p)
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.set_defaults(func=cmd_autofocus)
