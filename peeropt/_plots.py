"""Figures of plans and reaches, drawn with matplotlib (imported inside the functions, so that `import peeropt`
does not import it). Lengths are drawn in centimetres; frames as in `peeropt._robot.reach` and
`peeropt._planning.plan`."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ._geometry.motions import motion_by_name
from ._io.files import atomic_path
from ._robot.reach import motion_offsets

__all__ = ["plan_figure", "reach_figure", "refine_figure"]


def _pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path, *, force: bool, **savefig) -> Path:
    """Save a figure atomically (`atomic_path`: refuses to overwrite without `force`) and close it; the format
    from the suffix (default PNG)."""
    path = Path(path)
    try:
        with atomic_path(path, force=force) as tmp:
            fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", **savefig)
    finally:
        _pyplot().close(fig)
    return path


# ------------------------------------------------------------------------------------------ plans


def _plan_path_panel(ax, p) -> None:
    """The plan's path in the motion plane (camera x, y) over the reference motions."""
    xy = np.asarray(p.motion.T_start_camera.translation)[:, :2] * 100
    ax.plot(xy[:, 0], xy[:, 1], "-o", ms=3, color="C3", label=f"plan ({p.samples} poses)")
    ax.plot(xy[:1, 0], xy[:1, 1], "s", color="k", ms=6, label="start")
    for i, name in enumerate(p.references):
        a = p.references[name]["aperture_m"] * 100
        if name == "horizontal":
            ax.plot([-a / 2, a / 2], [0, 0], "--", color=f"C{i}", label=f"{name} ({a:.1f} cm)")
        elif name == "diagonal":
            d = a / 2 / math.sqrt(2)
            ax.plot([-d, d], [-d, d], "--", color=f"C{i}", label=f"{name} ({a:.1f} cm)")
        else:
            ax.plot([-a / 2, a / 2], [0, 0], ":", color=f"C{i}", lw=3, alpha=0.5, label=f"{name} chord ({a:.1f} cm)")
    ax.set_xlabel("camera x (cm)")
    ax.set_ylabel("camera y (cm, down)")
    ax.invert_yaxis()
    ax.set_aspect("equal")
    ax.legend(fontsize=7)
    ax.set_title(f"{p.source}: {p.objective} plan, {p.duration:.1f} s")


def _plan_measures_panel(bx, p) -> None:
    """Unseen fraction and mean visibility of the plan and of each reference motion."""
    names = ["plan", *p.references]
    seen = [p.predicted["seen_fraction"]] + [p.references[k]["seen_fraction"] for k in p.references]
    mean = [p.predicted["mean_visibility"]] + [p.references[k]["mean_visibility"] for k in p.references]
    x = np.arange(len(names))
    bx.bar(x - 0.2, [1 - s for s in seen], 0.4, label="unseen fraction")
    bx.bar(x + 0.2, mean, 0.4, label="mean visibility")
    bx.set_xticks(x, names)
    bx.legend(fontsize=8)
    bx.set_title("exact visibility of the target points")


def plan_figure(p, path, *, force: bool = False) -> Path:
    """Draw a Plan: the path in the motion plane (camera x, y) over the reference motions, and the measures."""
    fig, (ax, bx) = _pyplot().subplots(1, 2, figsize=(10, 4.2))
    _plan_path_panel(ax, p)
    _plan_measures_panel(bx, p)
    return _save(fig, path, force=force, dpi=110, bbox_inches="tight")


# ------------------------------------------------------------------------------------------ reaches


_REACH_COLOURS = {"horizontal": "C0", "vertical": "C1", "diagonal": "C2", "rotation": "C3"}


def _closed(boundary) -> np.ndarray:
    b = 100 * np.asarray(boundary)
    return np.concatenate([b, b[:1]])


def _motion_plane_panel(ax, robot, description: dict, plan_xyz, plan_label: str) -> None:
    """Camera x-y: boundary, feasible random samples, the three shifts at 90 % of their apertures, the plan."""
    mp, refs = description["motion_plane"], description["reference_motions"]
    pivot = robot.config.reach.pivot_distance
    feas = np.asarray(description["samples"]["feasible_camera_offsets"]).reshape(-1, 6)
    if len(feas):
        ax.scatter(100 * feas[:, 0], -100 * feas[:, 1], s=2, c="0.75", label="feasible 6-D samples (projected)")
    b = _closed(mp["boundary"])
    ax.plot(b[:, 0], -b[:, 1], "k-", lw=1.5, label="boundary (orientation, depth fixed)")
    for name in ("horizontal", "vertical", "diagonal"):
        a = 0.9 * refs[name]["max_aperture"]
        off = motion_offsets(name, a, 15, pivot)
        ax.plot(100 * off[:, 0], -100 * off[:, 1], "o-", ms=3, color=_REACH_COLOURS[name],
                label=f"{name} shift, {100 * a:.1f} cm")
    if plan_xyz is not None:
        ax.plot(plan_xyz[:, 0], -plan_xyz[:, 1], "s-", ms=3, lw=0.8, color="C4",
                label=f"{plan_label} ({len(plan_xyz)} poses)")
    ax.set_xlabel("camera x (right) [cm]")
    ax.set_ylabel("camera -y (up) [cm]")
    ax.set_title(f"{robot.config.name}: motion plane  ({100 * mp['extent_x']:.1f} x {100 * mp['extent_y']:.1f} cm)")
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="lower left")
    ax.grid(alpha=0.3)


def _top_view_panel(ax, robot, description: dict, plan_xyz, plan_label: str) -> None:
    """Camera x-z: boundary, the axial-rotation arc at 90 % of its aperture (arrows: view direction), the plan."""
    t = _closed(description["top_view"]["boundary"])
    ax.plot(t[:, 0], t[:, 1], "k-", lw=1.5, label="boundary (orientation, height fixed; the arc also turns)")
    a = 0.9 * description["reference_motions"]["rotation"]["max_aperture"]
    m = motion_by_name("rotation", a, 15, pivot_distance=robot.config.reach.pivot_distance)
    c = 100 * np.asarray(m.T_start_camera.translation)
    fwd = np.asarray(m.T_start_camera.rotation)[:, :, 2]
    colour = _REACH_COLOURS["rotation"]
    ax.plot(c[:, 0], c[:, 2], "o-", ms=3, color=colour, label=f"axial rotation, chord {100 * a:.1f} cm")
    ax.quiver(c[:, 0], c[:, 2], fwd[:, 0], fwd[:, 2], color=colour, scale=12, width=0.004)
    if plan_xyz is not None:
        ax.plot(plan_xyz[:, 0], plan_xyz[:, 2], "s-", ms=3, lw=0.8, color="C4", label=plan_label)
    ax.set_xlabel("camera x (right) [cm]")
    ax.set_ylabel("camera z (forward) [cm]")
    ax.set_title("top view: reach and the rotation arc (arrows: view direction)")
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="lower left")
    ax.grid(alpha=0.3)


def reach_figure(robot, description: dict, path, *, force: bool = False, plan_offsets=None,
                 plan_label: str = "optimised plan") -> Path:
    """Two panels of a reach description (`describe_reach`): the motion plane (boundary, feasible random samples,
    the horizontal, vertical and diagonal shifts) and the top view (boundary in camera x-z with the
    axial-rotation arc), in centimetres.

    `plan_offsets` (N, 3): camera centres of a plan relative to the nominal camera (camera frame, metres), drawn in
    both panels in visiting order."""
    fig, (ax1, ax2) = _pyplot().subplots(1, 2, figsize=(11, 5))
    plan_xyz = None if plan_offsets is None else 100 * np.asarray(plan_offsets, np.float64).reshape(-1, 3)
    _motion_plane_panel(ax1, robot, description, plan_xyz, plan_label)
    _top_view_panel(ax2, robot, description, plan_xyz, plan_label)
    fig.tight_layout()
    return _save(fig, path, force=force, dpi=120)


def _grey_panel(ax, image, title: str, value_max: float) -> None:
    img = np.asarray(image, np.float64)
    img = img.mean(axis=-1) if img.ndim == 3 else img
    ax.imshow(np.clip(img / value_max, 0, 1), cmap="gray", vmin=0, vmax=1)
    ax.set_title(title, fontsize=9)
    ax.axis("off")


def refine_figure(integrals: dict, errors: dict, path, *, value_max: float = 1.0, force: bool = False,
                  title: str | None = None) -> Path:
    """Pose refinement: integrals (label -> (H, W[, C]) image, e.g. "before", "after", "true poses") side by
    side, and per-image pose errors (label -> (N,) translation errors in metres, e.g. "before", "after") as bars
    in centimetres. Images are divided by `value_max` for display."""
    plt = _pyplot()
    k = len(integrals)
    fig, axes = plt.subplots(1, k + 1, figsize=(3.2 * (k + 1.4), 3.2), gridspec_kw={"width_ratios": [1] * k + [1.4]})
    for ax, (label, image) in zip(axes[:k], integrals.items(), strict=True):
        _grey_panel(ax, image, label, value_max)
    bx = axes[k]
    width = 0.8 / max(len(errors), 1)
    for j, (label, err) in enumerate(errors.items()):
        e = np.asarray(err, np.float64) * 100.0
        bx.bar(np.arange(len(e)) + (j - (len(errors) - 1) / 2) * width, e, width, label=label)
    bx.set_xlabel("image")
    bx.set_ylabel("translation error (cm)")
    bx.legend(fontsize=8)
    bx.set_title("pose error per image", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path, force=force, dpi=110)
