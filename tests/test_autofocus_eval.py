"""The autofocus evaluation's scene generator (experiments/autofocus_eval) and its harness.

The generator is independent of peeropt's renderer, so these tests check its geometry against peeropt's own
cameras: a point rendered on the target in one view must appear where `Camera.project_world` puts it in another.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from experiments.autofocus_eval.generator import make_scene  # noqa: E402
from experiments.autofocus_eval.metrics import dof_error_px, within_dof  # noqa: E402

SMALL = {"width": 96, "height": 64, "views": 10}


def test_scenes_are_deterministic_and_overrides_change_only_their_knob():
    a, ta = make_scene(3, 7, **SMALL)
    b, tb = make_scene(3, 7, **SMALL)
    assert np.array_equal(a.images, b.images) and np.array_equal(a.translation, b.translation)
    assert np.array_equal(ta.pop("alpha"), tb.pop("alpha"))
    assert json.dumps(ta, sort_keys=True) == json.dumps(tb, sort_keys=True)
    c, tc = make_scene(3, 8, **SMALL)
    assert not np.array_equal(a.images, c.images)
    _, td = make_scene(3, 7, **{**SMALL, "views": 20})
    assert td["distance"] == ta["distance"] and td["params"]["band"] == ta["params"]["band"]
    with pytest.raises(TypeError, match="unknown override"):
        make_scene(3, 7, no_such_knob=1)


@pytest.mark.parametrize("kind", ["leaves", "branches", "fence", "blobs", "mixed"])
def test_realised_density_is_near_the_requested(kind):
    for density, layers in ((0.25, 1), (0.6, 2)):
        _, t = make_scene(11, 2, width=128, height=96, views=10, n_layers=layers, density=density,
                          layer_kinds=(kind,) * 3, layer_size_px=((3.0, 8.0),) * 3, layer_planes=(1, 2, 1))
        assert abs(t["density"] - density) < 0.04, (kind, density, t["density"])
        # The ground-truth visibility of the reference view is what the density was measured on.
        assert t["alpha"].shape == (10, 96, 128)
        assert 1.0 - t["alpha"][t["view_index"]].mean() == pytest.approx(t["density"], abs=1e-5)
        assert all(0.0 < lay["density"] < density + 0.04 for lay in t["layers"])


def _blob_centres(img: np.ndarray) -> np.ndarray:
    """Intensity centroids (u, v) of the bright blobs that do not touch the image border."""
    g = img[..., 0].astype(np.float64)
    n, lab, stats, _ = cv2.connectedComponentsWithStats((g > 0.4 * g.max()).astype(np.uint8))
    h, w = g.shape
    out = []
    vv, uu = np.mgrid[0:h, 0:w]
    for k in range(1, n):
        x, y, bw, bh, _ = stats[k]
        if x == 0 or y == 0 or x + bw >= w or y + bh >= h:
            continue
        wk = g * (lab == k)
        out.append(((wk * uu).sum() / wk.sum(), (wk * vv).sum() / wk.sum()))
    return np.array(out)


def test_a_target_point_reprojects_through_peeropts_cameras():
    # Isolated dots on a tilted target, no occluders, no noise, a 2-D grid of views in a rotated world frame.
    rec, t = make_scene(3, 5, n_layers=0, texture="dots", tilt_x=0.15, tilt_y=-0.1, band="grey", noise=0.0,
                        image_fixed=(), width=160, height=120, views=12, layout="grid", exposure_jitter=0.0,
                        shading=0.0)
    assert t["target_disparity_px"] > 4.0
    normal, offset = np.array(t["target_plane_world"]["normal"]), t["target_plane_world"]["offset"]
    # The truth distance is along the default view's axis (image N // 2).
    assert t["view_index"] == len(rec) // 2
    R, C = rec.rotation[0], rec.translation[0]
    uv0 = _blob_centres(rec.images[0])
    rays = np.concatenate([(uv0 - [rec.cx[0], rec.cy[0]]) / rec.fx[0], np.ones((len(uv0), 1))], 1) @ R.T
    X = C + ((offset - normal @ C) / (rays @ normal))[:, None] * rays  # the dots on the world target plane
    errors = []
    for k in (4, 11):
        uv, front = rec.camera(k).project_world(jnp.asarray(X, jnp.float32))
        uv, front = np.asarray(uv, np.float64), np.asarray(front)
        inside = front & np.all((uv >= 4) & (uv <= [rec.width - 5, rec.height - 5]), axis=1)
        centres = _blob_centres(rec.images[k])
        errors += [np.min(np.linalg.norm(centres - p, axis=1)) for p in uv[inside]]
    errors = np.array(errors)
    assert len(errors) >= 20
    # Sub-pixel agreement; a wrong sign or frame in the ray / plane math moves points by the disparity (> 4 px).
    assert np.median(errors) < 0.2 and np.quantile(errors, 0.9) < 0.4, np.round(errors, 2)
    # The view axis meets the target at the truth distance.
    view = rec.camera(len(rec) // 2)
    Rv, Cv = rec.rotation[len(rec) // 2], rec.translation[len(rec) // 2]
    z_axis = Rv[:, 2]
    hit = Cv + (offset - normal @ Cv) / (normal @ z_axis) * z_axis
    assert float(np.asarray(view.T_world_camera.inverse().apply(jnp.asarray(hit, jnp.float32)))[2]) == \
        pytest.approx(t["distance"], rel=1e-5)


def test_the_stamp_is_at_the_same_pixels_in_every_view():
    rec, t = make_scene(4, 1, width=320, height=240, views=10, band="grey", image_fixed=("stamp",), n_layers=1,
                        density=0.3)
    assert t["stamp"] and t["stamp_text"]
    fill = np.zeros((rec.height, rec.width), np.uint8)
    cv2.putText(fill, t["stamp_text"], tuple(t["stamp_org"]), cv2.FONT_HERSHEY_SIMPLEX, t["stamp_scale"], 255, 1,
                cv2.LINE_AA)
    core = fill == 255
    assert core.sum() > 10
    assert np.all(rec.images[:, core, 0] == 255)
    # Elsewhere the scene moves between views.
    assert np.abs(rec.images[0, ~core].astype(int) - rec.images[-1, ~core].astype(int)).mean() > 1.0


def test_the_depth_of_field_criterion():
    assert dof_error_px(4.0, 4.0, 100.0, 0.2) == 0.0
    assert dof_error_px(5.0, 4.0, 100.0, 0.2) == pytest.approx((1 / 4 - 1 / 5) * 100 * 0.2)
    assert within_dof(1.0) and not within_dof(1.01)
    assert dof_error_px(float("nan"), 4.0, 100.0, 0.2) == float("inf")


def test_the_tiny_config_runs_end_to_end_through_peeropt_figures(tmp_path):
    import shutil

    from experiments.common import CONFIGS, load_config
    from peeropt._cli.main import main

    # `peeropt figures --only autofocus_eval` with the tiny config in place of the real one.
    configs = tmp_path / "configs"
    configs.mkdir()
    shutil.copy(CONFIGS / "autofocus_eval_tiny.toml", configs / "autofocus_eval.toml")
    config = load_config(configs / "autofocus_eval.toml")
    assert main(["figures", "--only", "autofocus_eval", "--configs", str(configs), "--out", str(tmp_path)]) == 0
    out = json.loads((tmp_path / "autofocus_eval.meta.json").read_text())
    stem = config["output"]
    for suffix in (".png", ".json", ".csv"):
        assert (tmp_path / f"{stem}{suffix}").is_file()
    data = json.loads((tmp_path / f"{stem}.json").read_text())
    assert len(data["scenes"]) == config["scenes"]
    names = [v["name"] for v in config["variants"]]
    for row in data["scenes"]:
        for name in names:
            r = row["results"][name]
            assert r["error"] is None and r["distance"] > 0 and r["peaks"]
            expected = dof_error_px(r["distance"], row["distance_true"], row["focal_px"], row["aperture"])
            assert r["error_px"] == pytest.approx(expected)
            assert r["within_dof"] == (r["error_px"] <= 1.0)
    for name in names:
        s = data["summary"][name]
        assert 0.0 <= s["within_dof"] <= 1.0
        assert sum(b["n"] for b in s["by"]["density"]) == config["scenes"]
        flagged = [row["results"][name] for row in data["scenes"] if row["results"][name]["warnings"]]
        assert s["warned"] == {"n": len(flagged), "within_dof": sum(r["within_dof"] for r in flagged)}
        assert s["warned"]["n"] + s["unwarned"]["n"] == config["scenes"]
        assert out["key_numbers"][f"{name}: within the 1-px depth of field"] == s["within_dof"]
    assert out["key_numbers"]["scenes"] == config["scenes"]
    assert "## autofocus_eval" in (tmp_path / "README.md").read_text()
