"""Procedural scenes and the renderer: geometry, densities, ground truth, recordings, integration, determinism.

Images are small (W = 128, H = 96: H != W so a swapped axis fails) and the scenes are built once per module so
that each compiled renderer serves several tests.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from skimage.metrics import structural_similarity

from peeropt._geometry.cameras import Camera, Pose, pinhole_from_fov
from peeropt._geometry.motions import axial_rotation, diagonal_shift, horizontal_shift
from peeropt._geometry.surfaces import Plane
from peeropt._integrate.api import integrate
from peeropt._io.motion_files import load_motion_file
from peeropt._io.recordings import load_recording, save_recording
from peeropt._scenes.bake import build_scene_model
from peeropt._scenes.baked import LABELS
from peeropt._scenes.model import (
    Backdrop,
    Fence,
    Foliage,
    SceneError,
    SceneObject,
    Target,
    Texture,
    load_scene,
    scene_from_dict,
    scene_to_dict,
    vdvi,
)
from peeropt._scenes.render import render_views
from peeropt._scenes.simulate import resolve_motion, simulate

ROOT = Path(__file__).resolve().parents[1]
W, H = 128, 96
FOV = 50.0

# Tolerances in one place.
PIXEL_TOL = 0.3  # px: centroid of a rendered disc vs the pinhole projection of its centre
DENSITY_TOL = 0.02  # hidden fraction vs requested density (the requirement)
VDVI_SPLIT = 0.3  # leaves lie above, everything else below
# Poses shared by the density tests: equal texture extents, so one compiled renderer serves them all.
SWEEP_POSES = horizontal_shift(0.15, 5).T_start_camera


def base_scene(**changes):
    """A fence (thin vertical bars) + foliage scene in front of a car on a checker board, with a ground plane."""
    doc = {
        "name": "test_fence_foliage",
        "seed": 11,
        "camera": {"fov_deg": FOV, "width": W, "height": H},
        "target": {"distance_m": 4.0, "texture": {"pattern": "checker", "scale_m": 0.3},
                   "objects": [{"kind": "car", "center_m": [0.0, 0.3], "size_m": 2.6, "material": "paint_red"},
                               {"kind": "text", "center_m": [-0.9, -0.6], "size_m": 0.8, "material": "black"}]},
        "ground": {"height_m": 1.2},
        "fence": {"distance_m": 1.6, "orientation": "vertical", "bar_width_m": 0.004, "spacing_m": 0.08},
        "foliage": {"density": 0.5, "near_m": 1.0, "far_m": 2.4, "layers": 3, "leaf_length_m": 0.08},
    }
    scene = scene_from_dict(doc)
    return dataclasses.replace(scene, **changes) if changes else scene


@pytest.fixture(scope="module")
def fence_foliage():
    """A simulated 15-view horizontal peering recording of `base_scene` and its truth."""
    return simulate(base_scene(), "horizontal", samples=15, aperture=0.15)


# ------------------------------------------------------------------------------------------------ configs


@pytest.mark.parametrize("path", sorted((ROOT / "configs" / "scenes").glob("*.toml")), ids=lambda p: p.stem)
def test_scene_configs_load_and_round_trip(path):
    scene = load_scene(path)
    assert scene.name == path.stem
    assert scene_from_dict(scene_to_dict(scene)) == scene


def test_required_scene_configs_exist():
    names = {p.stem for p in (ROOT / "configs" / "scenes").glob("*.toml")}
    assert {"sparse_foliage", "dense_foliage", "fence_foliage", "car_behind_plants", "ducts_behind_plants",
            "camouflage"} <= names


@pytest.mark.parametrize(
    "doc, words",
    [
        ({"target": {"distanc_m": 3.0}}, ["target", "distanc_m"]),
        ({"target": {"distance_m": -1.0}}, ["distance_m"]),
        ({"foliage": {"density": 1.5}}, ["density"]),
        ({"target": {"distance_m": 2.0}, "fence": {"distance_m": 3.0}}, ["fence", "nearer"]),
        ({"target": {"texture": {"colors": ["unobtainium"]}}}, ["unobtainium"]),
        ({"bands": "xray"}, ["bands"]),
        ({"fence": {"bar_width_m": 0.2, "spacing_m": 0.1}}, ["spacing_m"]),
    ],
)
def test_bad_scene_configs_name_the_problem(doc, words):
    with pytest.raises(SceneError) as info:
        scene_from_dict(doc)
    for w in words:
        assert w in str(info.value)


# ----------------------------------------------------------------------------------------------- geometry


def test_known_points_appear_where_the_pinhole_model_puts_them():
    """White discs on a grey plane: their centroids in every view are the projections of their centres."""
    centres = [(0.0, 0.0), (0.9, -0.5), (-1.1, 0.45)]
    target = Target(distance_m=3.0, texture=Texture("plain", 1.0, ("grey",), grain=0.0),
                    objects=tuple(SceneObject("disc", c, 0.2, "white") for c in centres))
    scene = base_scene(target=target, fence=None, foliage=None, ground=None)
    intr = pinhole_from_fov(FOV, W, H)
    poses = []
    for motion in (diagonal_shift(0.3, 3, angle_deg=30.0), axial_rotation(0.2, 3, pivot_distance=0.4)):
        poses.append(motion.T_start_camera)
    T = Pose(jnp.concatenate([p.rotation for p in poses]), jnp.concatenate([p.translation for p in poses]))
    model, _ = build_scene_model(scene, intr, T)
    views = render_views(model, T, intr, jnp.arange(T.batch_shape[0]))
    images = np.asarray(views.image, np.float64)[..., 0]
    grey = round(0.35 * 255)
    uu, vv = np.meshgrid(np.arange(W), np.arange(H))
    for i in range(T.batch_shape[0]):
        cam = Camera(intr, T[i])
        for c in centres:
            X = jnp.array([c[0], c[1], 3.0])
            uv, front = cam.project_world(X)
            u, v = (float(a) for a in uv)
            assert bool(front)
            if not (8 <= u <= W - 9 and 8 <= v <= H - 9):
                continue  # this view does not see the whole disc
            near = (np.abs(uu - u) < 12) & (np.abs(vv - v) < 12)
            wgt = np.clip(images[i] - grey, 0, None) * near
            got = (float((wgt * uu).sum() / wgt.sum()), float((wgt * vv).sum() / wgt.sum()))
            assert abs(got[0] - u) < PIXEL_TOL and abs(got[1] - v) < PIXEL_TOL, (i, c, got, (u, v))
            # The depth map holds the camera-frame depth of the surface point.
            z = float((T[i].inverse().apply(X))[2])
            assert abs(float(views.depth[i, round(v), round(u)]) - z) < 0.02 * z


def test_duct_fronts_are_at_the_target_distance():
    target = Target(kind="ducts", distance_m=3.0, duct_radius_m=0.2, duct_spacing_m=0.5, duct_count=5,
                    texture=Texture("panels", 0.3, ("galvanised", "grey")))
    scene = base_scene(target=target, fence=None, foliage=None, ground=None, backdrop=Backdrop(4.0))
    intr = pinhole_from_fov(FOV, W, H)
    model, _ = build_scene_model(scene, intr)
    views = render_views(model, Pose(jnp.eye(3)[None], jnp.zeros((1, 3))), intr, jnp.arange(1))
    depth, labels = np.asarray(views.depth[0]), np.asarray(views.labels[0])
    f, cx = float(intr.fx), float(intr.cx)
    row = H // 2
    x = (np.arange(W) - cx) / f  # ray slope across the image; the central duct's axis is at x = 0, z = 3.2
    # Exact ray-circle depth for rays through the central duct: (x t)^2 + (t - 3.2)^2 = 0.2^2, nearest root.
    a, b, c = x**2 + 1, -2 * 3.2, 3.2**2 - 0.2**2
    disc = b**2 - 4 * a * c
    hit = disc > 0
    t = (-b - np.sqrt(np.where(hit, disc, 0))) / (2 * a)
    on = hit & (labels[row] == LABELS["target"]) & (np.abs(x * t) < 0.15)
    assert on.sum() > 5
    np.testing.assert_allclose(depth[row][on], t[on], rtol=2e-3)
    assert (labels == LABELS["backdrop"]).any() and (labels == LABELS["target"]).any()


# ----------------------------------------------------------------------------------------------- density


def _centre_fraction(model, intr):
    views = render_views(model, Pose(jnp.eye(3)[None], jnp.zeros((1, 3))), intr, jnp.arange(1))
    target = np.asarray(views.clean_labels[0]) == LABELS["target"]
    return float(np.asarray(views.mask[0])[target].mean())


@pytest.mark.parametrize("with_fence", [False, True], ids=["foliage", "fence+foliage"])
def test_requested_density_is_met_in_the_centre_view(with_fence):
    intr = pinhole_from_fov(FOV, W, H)
    poses = SWEEP_POSES
    errors = []
    for d in (0.1, 0.3, 0.5, 0.7, 0.9):
        scene = base_scene(foliage=dataclasses.replace(base_scene().foliage, density=d))
        if not with_fence:
            scene = scene.replace(fence=None)
        model, cal = build_scene_model(scene, intr, poses)
        got = _centre_fraction(model, intr)
        errors.append(abs(got - d))
        assert abs(cal.density - got) < 1e-9
        assert 0.0 < cal.probability < 1.0
    assert max(errors) <= DENSITY_TOL, errors


def test_density_holds_at_another_resolution():
    """Calibrated at 128 x 96, the same leaves hide the same fraction of the target at 256 x 192."""
    intr = pinhole_from_fov(FOV, W, H)
    model, cal = build_scene_model(base_scene(), intr, SWEEP_POSES)
    assert abs(_centre_fraction(model, pinhole_from_fov(FOV, 2 * W, 2 * H)) - 0.5) <= DENSITY_TOL


def test_denser_scenes_keep_the_leaves_of_sparser_ones():
    intr = pinhole_from_fov(FOV, W, H)
    masks = []
    for d in (0.3, 0.6):
        scene = base_scene(fence=None, foliage=dataclasses.replace(base_scene().foliage, density=d))
        model, _ = build_scene_model(scene, intr, SWEEP_POSES)
        masks.append(np.asarray(render_views(model, Pose(jnp.eye(3)[None], jnp.zeros((1, 3))), intr,
                                             jnp.arange(1)).mask[0]))
    assert np.all(masks[1][masks[0]])


def test_unreachable_density_is_an_error():
    scene = base_scene(fence=Fence(1.6, "grid", 0.03, 0.06), foliage=dataclasses.replace(base_scene().foliage,
                                                                                          density=0.2))
    with pytest.raises(SceneError, match="fence"):
        build_scene_model(scene, pinhole_from_fov(FOV, W, H))


# ------------------------------------------------------------------------------------------- ground truth


def test_masks_match_the_rendering(fence_foliage):
    rec, truth = fence_foliage
    img, clean = rec.images.astype(np.int32), truth.clean.astype(np.int32)
    mask, labels = truth.masks, truth.labels
    assert mask.dtype == bool and mask.shape == (len(rec), H, W)
    np.testing.assert_array_equal(mask, (labels == LABELS["leaf"]) | (labels == LABELS["fence"]))
    # Where nothing occludes, the image is the occluder-free image (no noise in this scene).
    np.testing.assert_array_equal(img[~mask], clean[~mask])
    # Where a leaf is seen the pixel has leaf material (green, VDVI high); where the fence is, grey metal.
    leaf = labels == LABELS["leaf"]
    fence = labels == LABELS["fence"]
    assert leaf.any() and fence.any()
    assert vdvi(img[leaf]).min() > VDVI_SPLIT
    metal = img[fence]
    assert np.abs(metal[:, 0] - metal[:, 1]).max() <= 2 and np.abs(metal[:, 2] - metal[:, 1]).max() <= 8
    # Depth is that of the occluder layer (1.0 .. 2.4 m) where masked and of the background elsewhere.
    dm = truth.depth[mask]
    assert dm.min() >= 1.0 - 1e-3 and dm.max() <= 2.4 + 0.05
    assert truth.depth[~mask].min() > 2.5


def test_vdvi_separates_vegetation_from_target_and_fence(fence_foliage):
    rec, truth = fence_foliage
    index = vdvi(rec.images.astype(np.float64))
    leaf = truth.labels == LABELS["leaf"]
    assert index[leaf].min() > VDVI_SPLIT > index[~leaf].max()


def test_occluded_agrees_with_the_masks(fence_foliage):
    """Visibility of the centre-view target points from every camera centre = the rendered masks."""
    rec, truth = fence_foliage
    i = len(rec) // 2 + 3
    intr = pinhole_from_fov(FOV, W, H)
    rays = np.asarray(intr.rays())
    T = rec.poses()[i]
    depth_clean = 4.0  # target plane; skip pixels that see the ground
    pts_cam = rays * depth_clean
    pts_world = np.asarray(T.apply(jnp.asarray(pts_cam))).reshape(-1, 3)
    sees_target = (truth.clean_labels[i] == LABELS["target"]).reshape(-1)
    blocked = truth.occluded(pts_world[sees_target], rec.translation[i : i + 1])[0]
    got = truth.masks[i].reshape(-1)[sees_target]
    assert np.mean(blocked != got) < 0.002


# ------------------------------------------------------------------------------------- recordings and I/O


def test_simulate_save_load_round_trip(tmp_path, fence_foliage):
    rec, truth = fence_foliage
    save_recording(rec, tmp_path / "rec", extra={"scene": scene_to_dict(truth.scene)})
    back = load_recording(tmp_path / "rec")
    np.testing.assert_array_equal(back.images, rec.images)
    np.testing.assert_array_equal(back.rotation, rec.rotation)
    np.testing.assert_array_equal(back.translation, rec.translation)
    for k in ("fx", "fy", "cx", "cy"):
        np.testing.assert_array_equal(getattr(back, k), getattr(rec, k))
    # The recording's camera is the one the renderer used: the middle image (at the origin) is the centre view.
    assert np.allclose(rec.translation[len(rec) // 2], 0.0)


def test_cli_writes_recording_and_truth_and_refuses_to_overwrite(tmp_path, capsys):
    from peeropt._cli.simulate import main

    scene_file = tmp_path / "scene.toml"
    import tomli_w

    scene_file.write_text(tomli_w.dumps(scene_to_dict(base_scene())))
    out = tmp_path / "sim"
    # The fixture's motion and size: the compiled renderer is reused.
    args = [str(scene_file), "--motion", "horizontal", "--samples", "15", "--aperture", "0.15", "--size",
            f"{W}x{H}", "--out", str(out)]
    assert main(args) == 0
    rec = load_recording(out, masks=out / "truth" / "alpha")
    assert len(rec) == 15 and rec.images.shape == (15, H, W, 3)
    np.testing.assert_allclose(rec.translation[-1], [0.075, 0.0, 0.0], atol=1e-7)
    summary = json.loads((out / "truth.json").read_text())
    assert summary["target_distance_m"] == 4.0
    assert abs(summary["density_measured"] - 0.5) <= DENSITY_TOL
    for sub in ("masks", "alpha", "depth", "clean", "labels"):
        assert len(list((out / "truth" / sub).iterdir())) == 15
    assert (out / "truth" / "reference.png").is_file()
    alpha_truth = 1.0 - (np.asarray(rec.masks) < 0.5)
    assert 0.3 < alpha_truth.mean() < 0.7
    before = (out / "recording.toml").read_text()
    assert main(args) == 2
    assert "exists" in capsys.readouterr().err
    assert (out / "recording.toml").read_text() == before
    assert main(args + ["--force", "--seed", "5"]) == 0


def test_motion_files(tmp_path):
    offsets = tmp_path / "offsets.json"
    offsets.write_text(json.dumps([[-0.05, 0.0], [0.0, 0.0], [0.05, 0.01]]))
    m = resolve_motion(str(offsets), 0.15, 30)
    assert m.samples == 3
    np.testing.assert_allclose(np.asarray(m.T_start_camera.translation[2]), [0.05, 0.01, 0.0], atol=1e-7)
    assert resolve_motion("vertical", 0.2, 5).samples == 5
    p = tmp_path / "m.toml"
    p.write_text('[[poses]]\ntranslation_m = [0.0, 0.0, 0.0]\n[[poses]]\ntranslation_m = [0.1, 0.0, 0.0]\n'
                 'rotation_deg = [0.0, 5.0, 0.0]\n')
    m = load_motion_file(p)
    assert m.samples == 2
    np.testing.assert_allclose(np.asarray(m.T_start_camera.translation[1]), [0.1, 0.0, 0.0])
    assert abs(float(m.T_start_camera.rotation[1][0, 2]) - np.sin(np.radians(5.0))) < 1e-6
    bad = tmp_path / "bad.json"
    bad.write_text('{"poses": [{"translation_m": [0, 0]}]}')
    with pytest.raises(SceneError, match="translation_m"):
        load_motion_file(bad)


# ------------------------------------------------------------------------------------------- integration


def _ssim(a, b):
    return structural_similarity(np.asarray(a, np.float64), np.asarray(b, np.float64), channel_axis=-1,
                                 data_range=255.0)


def test_focusing_on_the_target_beats_the_centre_image_and_the_occluder_depth(fence_foliage):
    rec, truth = fence_foliage
    view = truth.reference_camera
    ref = truth.reference
    centre = rec.images[len(rec) // 2]
    on_target = integrate(rec, Plane.at_distance(truth.target_distance), view)
    on_leaves = integrate(rec, Plane.at_distance(1.7), view)
    s_centre, s_target, s_leaves = _ssim(centre, ref), _ssim(on_target.image, ref), _ssim(on_leaves.image, ref)
    assert s_target > s_centre + 0.05, (s_centre, s_target)
    assert s_leaves < s_target - 0.05, (s_leaves, s_target)


# ------------------------------------------------------------------------------------ determinism, bands


def test_simulation_is_deterministic_for_a_seed(fence_foliage):
    rec, truth = fence_foliage
    again, truth2 = simulate(base_scene(), "horizontal", samples=15, aperture=0.15)
    np.testing.assert_array_equal(again.images, rec.images)
    np.testing.assert_array_equal(truth2.masks, truth.masks)
    other, _ = simulate(base_scene(), "horizontal", samples=15, aperture=0.15, seed=12)
    assert np.mean(other.images != rec.images) > 0.1


def test_thermal_target_is_warm_and_rgbn_leaves_are_bright_in_nir():
    thermal = base_scene(bands="thermal", fence=None,
                         sensor=dataclasses.replace(base_scene().sensor, dtype="uint16", noise_std=0.01))
    rec, truth = simulate(thermal, "horizontal", samples=3, aperture=0.1)
    img = rec.images[1, ..., 0].astype(np.float64)
    assert rec.images.dtype == np.uint16 and rec.images.shape[-1] == 1
    lab = truth.labels[1]
    car_like = (truth.clean_labels[1] == LABELS["target"]) & (truth.reference[..., 0] > 0.6 * 65535)
    assert car_like.any()
    assert img[car_like & ~truth.masks[1]].mean() > img[lab == LABELS["leaf"]].mean() + 0.3 * 65535
    assert np.std(img - truth.clean[1, ..., 0]) > 0.005 * 65535  # sensor noise only on the images
    rgbn = base_scene(bands="rgbn", fence=None, ground=None, foliage=Foliage(density=0.4, near_m=1.0, far_m=2.0,
                                                                            layers=2))
    rec, truth = simulate(rgbn, "horizontal", samples=1, aperture=0.0)
    img = rec.images[0].astype(np.float64)
    leaf = truth.labels[0] == LABELS["leaf"]
    assert rec.images.shape[-1] == 4
    assert img[leaf, 3].mean() > 2 * img[leaf, 1].mean()  # NIR >> green for vegetation


def test_vmapped_batches_render_the_same_views(fence_foliage):
    rec, truth = fence_foliage
    intr = pinhole_from_fov(FOV, W, H)
    poses = rec.poses()[:4]
    views = render_views(truth.model, poses, intr, jnp.arange(4), batch=2)
    np.testing.assert_array_equal(np.asarray(views.image), rec.images[:4])
    np.testing.assert_array_equal(np.asarray(views.mask), truth.masks[:4])
    np.testing.assert_array_equal(np.asarray(views.clean), truth.clean[:4])


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-0.2, 0.2)), min_size=1, max_size=12),
       st.sampled_from([".json", ".toml"]))
def test_motion_file_offsets_round_trip(tmp_path_factory, offsets, suffix):
    import tomli_w

    path = tmp_path_factory.mktemp("motion") / f"m{suffix}"
    doc = {"offsets_m": [list(o) for o in offsets]}
    path.write_text(json.dumps(doc) if suffix == ".json" else tomli_w.dumps(doc))
    m = load_motion_file(path)
    assert m.samples == len(offsets)
    np.testing.assert_allclose(np.asarray(m.T_start_camera.translation), np.array(offsets), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(m.T_start_camera.rotation), np.broadcast_to(np.eye(3), (len(offsets),
                                                                                                      3, 3)))
