"""Which backend of the integrator runs a call: the method names, and the one set of rules that maps a method and
the facts of a call to a backend.

`integrate`, `focal_stack` and `integrate_arrays` all choose through `pick`; they differ only in the facts they
give it (a recording's pixels are on the host, `integrate_arrays`'s arrays may be traced).
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from typing import NamedTuple

from .._errors import SurfaceError

__all__ = ["Method", "Backend", "Facts", "METHODS", "parse_method", "pick"]


class Method(enum.StrEnum):
    """What a caller asks for; each name has one meaning, the same in every function that takes a method.

    AUTO: the fastest backend that applies to the call (rules in `pick`).
    XLA: the differentiable XLA sampler of the surface's kind, decided without looking at values: "plane" for
        a Plane, "points" otherwise.
    PLANE: the planar XLA samplers (Plane only): "shift" where concrete inputs make every image a pure
        translation of the view (the same integral without gathers), else one homography per image.
    SHIFT: the gather-free sampler (Plane only; valid only when every image is a pure translation of the view).
    POINTS: per-pixel surface points projected into every image (any surface).
    REFERENCE: the original formulation, kept as the oracle for the others (any surface).
    PALLAS: the Triton kernel for planes on a GPU (packed uint8 pixels, no masks; forward only).
    CPU: the numba kernel on the host's cores (any surface, concrete float32 inputs, needs numba; forward only).
    """

    AUTO = "auto"
    XLA = "xla"
    PLANE = "plane"
    SHIFT = "shift"
    POINTS = "points"
    REFERENCE = "reference"
    PALLAS = "pallas"
    CPU = "cpu"


METHODS: tuple[str, ...] = tuple(m.value for m in Method)


class Backend(enum.StrEnum):
    """The code that runs: the XLA samplers (`SHIFT`, `PLANE`, `POINTS`, `REFERENCE`), the Pallas kernel
    (`PALLAS`: homographies, `PALLAS_SHIFT`: pure translations), or the numba kernels (`CPU`: homographies or
    surface points, `CPU_SHIFT`: pure translations)."""

    SHIFT = "shift"
    PLANE = "plane"
    POINTS = "points"
    REFERENCE = "reference"
    PALLAS = "pallas"
    PALLAS_SHIFT = "pallas-shift"
    CPU = "cpu"
    CPU_SHIFT = "cpu-shift"


class Facts(NamedTuple):
    """What the choice depends on, for one call; the callables are asked only when a rule needs them.

    Attributes:
        plane: the surface (or every layer of a stack) is a Plane.
        pallas_applies: () -> bool, the Pallas kernel applies (a GPU, packed uint8 pixels, no masks, concrete
            surface, view and alpha).
        cpu_applies: () -> bool, `AUTO` may take the CPU kernel (the CPU backend, numba installed, concrete
            float32 inputs, images of at least 2 x 2 pixels).
        check_cpu: () -> None, raises ValueError naming what keeps an explicit `CPU` from running.
        is_shift: () -> bool, every image is a pure translation of the view on this plane, checked on the host
            for concrete inputs (False for traced ones).
        pallas_shift: () -> bool, `is_shift` for the Pallas kernel's choice, asked only where the kernel
            applies; it may answer False without the full test where translations are out of the question
            (cameras turned against each other), since the general kernel gives the same sums.
    """

    plane: bool
    pallas_applies: Callable[[], bool]
    cpu_applies: Callable[[], bool]
    check_cpu: Callable[[], None]
    is_shift: Callable[[], bool]
    pallas_shift: Callable[[], bool] = lambda: False


def parse_method(method: str | Method) -> Method:
    """The `Method` of a name; a ValueError naming the accepted ones for any other."""
    try:
        return Method(method)
    except ValueError:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}") from None


def needs_plane(method: Method, surface_kind: str, plane: bool) -> None:
    """Refuse a planar-only method for another surface (a SurfaceError naming both)."""
    if method in (Method.PLANE, Method.SHIFT, Method.PALLAS) and not plane:
        raise SurfaceError(f"method '{method.value}' needs a Plane, got {surface_kind}")


def pick(method: str | Method, facts: Facts, surface_kind: str = "the surface") -> Backend:
    """The backend that runs a call. The rules, in order:

    1. `method` must name a `Method` (else ValueError naming the accepted ones); "plane", "shift" and "pallas"
       need a Plane (else SurfaceError).
    2. "shift", "points", "reference", "pallas" run their backend as asked.
    3. "cpu" runs the numba kernel if it can (else ValueError: traced inputs, no numba, images under 2 x 2):
       its gather-free variant when the surface is a Plane and every image is a pure translation of the view.
    4. "plane" runs "shift" when the inputs are concrete and every image is a pure translation, else "plane".
    5. "xla" runs "plane" for a Plane, "points" otherwise.
    6. "auto" runs, for a Plane, "pallas" where it applies (a GPU, packed uint8 pixels, no masks, concrete),
       in its gather-free form where every image is a pure translation (`pallas_shift`); else, for any
       surface, the numba kernel where it applies (the CPU backend, numba, concrete float32 inputs), as in
       rule 3; else rule 4 for a Plane and "points" for other surfaces. A traced (jit, vmap, grad) call thus
       always runs a differentiable XLA sampler.

    All backends give the same integral up to float32 rounding; "pallas" and "cpu" are forward only.
    """
    m = parse_method(method)
    needs_plane(m, surface_kind, facts.plane)
    if m in (Method.SHIFT, Method.POINTS, Method.REFERENCE, Method.PALLAS):
        return Backend(m.value)
    if m is Method.CPU:
        facts.check_cpu()
        return _cpu(facts)
    if m is Method.PLANE:
        return _planar(facts)
    if m is Method.XLA:
        return Backend.PLANE if facts.plane else Backend.POINTS
    if facts.plane and facts.pallas_applies():
        return Backend.PALLAS_SHIFT if facts.pallas_shift() else Backend.PALLAS
    if facts.cpu_applies():
        facts.check_cpu()
        return _cpu(facts)
    return _planar(facts) if facts.plane else Backend.POINTS


def _cpu(facts: Facts) -> Backend:
    return Backend.CPU_SHIFT if facts.plane and facts.is_shift() else Backend.CPU


def _planar(facts: Facts) -> Backend:
    return Backend.SHIFT if facts.is_shift() else Backend.PLANE
