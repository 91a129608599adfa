"""The checks every command applies to its options and outputs, before any work.

The `type=` helpers turn a bad value into argparse's own error (`peeropt CMD: error: argument --samples: ...`,
exit 2); `check_outputs` refuses outputs that exist (without `--force`), have a wrong suffix or cannot be
written, raising `PeeroptError`s that `main` reports with exit 2.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from .._errors import OptionError, OutputExistsError, OutputPathError

__all__ = [
    "positive_int",
    "nonneg_int",
    "finite_float",
    "float_list",
    "positive_float",
    "nonneg_float",
    "distance",
    "field_of_view",
    "tilt_angle",
    "fraction",
    "output_path",
    "check_outputs",
    "check_memory",
    "IMAGE_OUTPUTS",
    "FIGURE_OUTPUTS",
    "MIN_DISTANCE_M",
    "MAX_DISTANCE_M",
]

IMAGE_OUTPUTS = (".png", ".tif", ".tiff", ".npy")
FIGURE_OUTPUTS = (".png", ".pdf", ".svg", ".jpg", ".jpeg")  # formats matplotlib writes by suffix
MIN_DISTANCE_M = 1e-3  # 1 mm: nearer focal planes have no use and make sweeps of millions of planes
MAX_DISTANCE_M = 1e5  # 100 km


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer (>= 1), got {text!r}")
    return value


def nonneg_int(text: str) -> int:
    """An integer >= 0 (indices, seeds)."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer (>= 0), got {text!r}")
    return value


def finite_float(text: str) -> float:
    """Any finite number (not nan or inf)."""
    return _float(text)


def float_list(text: str) -> list[float]:
    """Comma-separated finite numbers, at least one ("-2,0,1.5")."""
    parts = [p.strip() for p in text.split(",")]
    if not text.strip() or any(not p for p in parts):
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}")
    return [_float(p) for p in parts]


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number (> 0), got {text!r}")
    return value


def nonneg_float(text: str) -> float:
    """A finite number >= 0."""
    value = _float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative number (>= 0), got {text!r}")
    return value


def fraction(text: str) -> float:
    """A finite number in [0, 1]."""
    value = _float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1], got {text!r}")
    return value


def field_of_view(text: str) -> float:
    """A field of view in degrees in (0, 180)."""
    value = _float(text)
    if not 0.0 < value < 180.0:
        raise argparse.ArgumentTypeError(f"must be a field of view in degrees in (0, 180), got {text!r}")
    return value


def tilt_angle(text: str) -> float:
    """A plane tilt in degrees in (-90, 90)."""
    value = _float(text)
    if not -90.0 < value < 90.0:
        raise argparse.ArgumentTypeError(f"must be an angle in degrees in (-90, 90), got {text!r}")
    return value


def distance(text: str) -> float:
    """A distance in metres in [MIN_DISTANCE_M, MAX_DISTANCE_M]."""
    value = _float(text)
    if not MIN_DISTANCE_M <= value <= MAX_DISTANCE_M:
        raise argparse.ArgumentTypeError(
            f"must be {'a positive' if value <= 0 else 'a'} distance in metres in "
            f"[{MIN_DISTANCE_M:g}, {MAX_DISTANCE_M:g}], got {text!r}"
        )
    return value


def output_path(*suffixes: str):
    """A `type=` helper: a path ending in one of `suffixes` (case-insensitive), or any path if none are given."""
    allowed = tuple(s.lower() for s in suffixes)

    def check(text: str) -> Path:
        path = Path(text)
        if allowed and path.suffix.lower() not in allowed:
            raise argparse.ArgumentTypeError(f"must end in {', '.join(allowed)}, got {text!r}")
        return path

    check.__name__ = "output_path"
    return check


def check_outputs(outputs: dict, force: bool, *, suffixes: dict | None = None) -> None:
    """Refuse, before any work, outputs {option: path or None} that exist (unless `force`), have a suffix not in
    `suffixes[option]`, or cannot be written (see `check_writable`)."""
    from .._io.files import check_writable

    for option, path in outputs.items():
        if path is None:
            continue
        path = Path(path)
        allowed = (suffixes or {}).get(option)
        if allowed and path.suffix.lower() not in allowed:
            raise OutputPathError(f"{option} {path}: must end in {', '.join(allowed)}")
        if path.exists() and not force:
            raise OutputExistsError(path, f"{option} {path} exists already: pass --force to overwrite it")
        check_writable(path)


def physical_memory() -> int | None:
    """Bytes of physical memory of this machine (None where unknown)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(what: str, nbytes: float, *, fraction_of_memory: float = 0.8) -> None:
    """Refuse a request estimated to need `nbytes` when that exceeds `fraction_of_memory` of physical memory."""
    total = physical_memory()
    if total is not None and nbytes > fraction_of_memory * total:
        raise OptionError(
            f"{what} needs about {nbytes / 2**30:.1f} GiB of memory, more than {fraction_of_memory:.0%} of this "
            f"machine's {total / 2**30:.1f} GiB: ask for fewer views or smaller images"
        )
