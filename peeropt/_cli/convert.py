"""`peeropt convert`: any recording peeropt reads (COLMAP, transforms.json, AOS, a manifest) to a manifest folder.

The manifest (`recording.toml`, `images/`, `masks/`) loads fast, with the undistorted pixels, the poses as
`T_world_camera` in OpenCV camera axes and what loading did (`notes`); see docs/own_recording.md.
"""

from __future__ import annotations

from pathlib import Path

from .._errors import OptionError

__all__ = ["register", "cmd_convert"]


def _inside(a: Path, b: Path) -> bool:
    """Whether `a` is `b` or lies under it (after resolving links): replacing `b` would remove `a`."""
    a, b = a.resolve(), b.resolve()
    return a == b or b in a.parents


def cmd_convert(args) -> int:
    from .._io.recordings import save_recording
    from .main import load_from_args
    from .options import check_outputs

    out = Path(args.out)
    check_outputs({"--out": out}, args.force)
    src = Path(args.recording)
    for option, given in (("RECORDING", src), ("--images", args.images), ("--masks", getattr(args, "masks", None)),
                          ("--poses", args.poses)):
        if given is not None and Path(given).exists() and _inside(Path(given), out):
            raise OptionError(f"--out {out}: must not be or hold the input {option} {given}")
    rec = load_from_args(args)
    manifest = save_recording(rec, out, force=args.force)
    print(f"converted {len(rec)} images of {rec.width}x{rec.height} from {rec.source}; wrote {manifest}")
    for note in rec.notes:
        print(f"  note: {note}")
    return 0


def register(sub) -> None:
    from .main import add_recording_args

    p = sub.add_parser(
        "convert",
        help="write a recording (COLMAP model, transforms.json, AOS, manifest) as a peeropt manifest",
        description="Read a recording in any format peeropt knows (a COLMAP sparse model, a nerfstudio "
        "transforms.json, AOS poses, a manifest) and write it as a peeropt manifest folder (recording.toml, "
        "images/, masks/), losslessly, with distorted images undistorted to pinhole ones. Later commands load "
        "the manifest fast. The output folder is written atomically and never overwritten without --force.",
    )
    add_recording_args(p)
    p.add_argument("--out", required=True, type=Path, help="the new manifest folder")
    p.add_argument("--force", action="store_true", help="overwrite an existing output folder")
    p.set_defaults(func=cmd_convert)
