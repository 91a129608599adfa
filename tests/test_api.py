"""The public API's habits: options are keyword-only, angles are radians unless named `_deg`, and every name
in `peeropt.__all__`-style exports resolves."""

from __future__ import annotations

import inspect
import re

import numpy as np

import peeropt as po

# Parameters with defaults that may be passed by position: the data a call is about, not its options.
POSITIONAL_DATA = {
    "random_texture": {"seed"},
    "autofocus": {"view"},
    "build_scene_model": {"T_world_camera"},
    "effective_views": {"aperture_y"},
    "focal_stack": {"view"},
    "integrate": {"view"},
    "integrate_arrays": {"alpha"},
    "look_at": {"up"},
    "ordered_points": {"order"},
    "pinhole_view": {"view", "surface"},
    "recording_visibility": {"view"},
    "refine_poses": {"surface"},
    "simulate": {"motion"},
    "view_camera": {"fov_deg", "intrinsics"},
    "visibility_matrix": {"intrinsics"},
    "visibility_stats": {"weight"},
    "visibility_variance": {"aperture_y"},
}
ANGLE_WORDS = {"angle", "angles", "tilt", "fov", "rpy", "yaw", "pitch", "roll", "pan"}
RADIANS = {"tilt_x", "tilt_y", "max_pan", "rx", "ry", "rz"}  # documented radians (docs/conventions.md)


def _public_functions():
    for name in sorted(dir(po)):
        obj = getattr(po, name)
        if name.startswith("_") or inspect.isclass(obj) or not callable(obj):
            continue
        yield name, inspect.signature(obj)


def _public_signatures():
    yield from _public_functions()
    for name in sorted(dir(po)):
        cls = getattr(po, name)
        if name.startswith("_") or not inspect.isclass(cls):
            continue
        for attr, member in vars(cls).items():
            fn = member.__func__ if isinstance(member, classmethod | staticmethod) else member
            if (attr == "__init__" or not attr.startswith("_")) and inspect.isfunction(fn):
                yield f"{name}.{attr}", inspect.signature(fn)


def test_options_are_keyword_only():
    offenders = []
    for name, sig in _public_functions():
        allowed = POSITIONAL_DATA.get(name, set())
        for p in sig.parameters.values():
            positional = p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)
            if positional and p.default is not p.empty and p.name not in allowed:
                offenders.append(f"{name}({p.name}=...)")
    assert not offenders, "options must be keyword-only (after *): " + ", ".join(offenders)


def test_positional_data_list_is_current():
    """The allow-list above names only parameters that exist, so it cannot silently hide a new option."""
    sigs = dict(_public_functions())
    for name, allowed in POSITIONAL_DATA.items():
        assert name in sigs, name
        assert allowed <= set(sigs[name].parameters), (name, allowed - set(sigs[name].parameters))


def test_angles_are_radians_unless_named_deg():
    unclear = []
    for name, sig in _public_signatures():
        for p in sig.parameters:
            if ANGLE_WORDS & set(p.split("_")) and not p.endswith("_deg") and p not in RADIANS:
                unclear.append(f"{name}({p})")
    assert not unclear, "angle parameters must end in _deg (degrees) or be documented radians: " + ", ".join(
        unclear)


def test_fov_deg_is_degrees():
    cam = po.pinhole_from_fov(90.0, 101, 51)  # 90 degrees: f = (W / 2) / tan(45 deg) = W / 2
    assert abs(float(cam.fx) - 50.5) < 1e-4


def test_one_serialisation_style_round_trips():
    """Result and description types share to_dict / from_dict."""
    import json

    surfaces = [po.Plane.at_distance(4.0, tilt_x=0.1), po.Plane.world_z(-2.0),
                po.Sphere(np.array([0.0, 0.0, 8.0]), np.float32(6.0)),
                po.HalfSphere.create(5.0, sx=20.0, sy=10.0, sz=2.0, rz=0.3)]
    for s in surfaces:
        back = po.Surface.from_dict(json.loads(json.dumps(s.to_dict())))
        assert type(back) is type(s) and back.frame == s.frame
        for k, v in s.parameters().items():
            np.testing.assert_allclose(back.parameters()[k], v, rtol=1e-6)
    scene = po.load_scene("fence_foliage")
    assert po.Scene.from_dict(scene.to_dict()) == scene
    for cls in (po.AutofocusResult, po.Plan, po.PlanarReach, po.Scene, po.Surface):
        assert callable(getattr(cls, "to_dict")) and callable(getattr(cls, "from_dict")), cls


def test_types_in_public_signatures_are_exported():
    """Every peeropt type a public function or method takes or returns can be imported from peeropt."""
    import sys

    missing = set()
    for name, sig in _public_signatures():
        owner = getattr(po, name.split(".")[0])
        module = sys.modules[(owner if inspect.isfunction(owner) else owner).__module__]
        notes = [p.annotation for p in sig.parameters.values()] + [sig.return_annotation]
        for note in notes:
            for token in re.findall(r"\b[A-Z][A-Za-z0-9_]+\b", note if isinstance(note, str) else ""):
                obj = getattr(module, token, None)
                if inspect.isclass(obj) and obj.__module__.startswith("peeropt") and not hasattr(po, token):
                    missing.add(f"{token} (in {name})")
    assert not missing, "export these from peeropt: " + ", ".join(sorted(missing))


def test_the_suite_runs_with_strict_rank_promotion():
    """tests/conftest.py makes implicit rank promotion an error for the whole suite."""
    import jax
    import jax.numpy as jnp
    import pytest

    assert jax.config.jax_numpy_rank_promotion == "raise"
    with pytest.raises(ValueError, match="rank_promotion"):
        jnp.ones((4, 3)) + jnp.ones(3)


def test_the_suite_checks_jaxtyping_annotations():
    """tests/conftest.py installs jaxtyping's import hook over peeropt (beartype as the checker): a public
    function called with an array of the wrong shape raises a TypeCheckError, an eqx.Module built with one too,
    and PeeroptWarning is still the class pytest's `error::peeropt.PeeroptWarning` filter turns into an error."""
    import warnings

    import jax.numpy as jnp
    import jaxtyping
    import pytest

    with pytest.raises(jaxtyping.TypeCheckError, match="depth"):
        po.depth_alpha(jnp.ones((4, 5)), 0.5, 0.5, 0.5)  # depth_score is annotated (n, h, w)
    with pytest.raises(jaxtyping.TypeCheckError):
        po.Pose(jnp.eye(3), jnp.zeros(4))  # translation (*batch, 3)
    with pytest.raises(po.PeeroptWarning):
        warnings.warn("strict", po.PeeroptWarning, stacklevel=1)
