"""Recordings: the AOS loader on real data, the manifest round trip, and every bad input's error."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import peeropt as po
from peeropt._io.files import read_image, write_image


def _rot(rx, ry, rz):
    return np.asarray(po.rotation_xyz(rx, ry, rz), np.float64)


# ------------------------------------------------------------------------------------------- real data


@pytest.mark.shared_data
def test_f0_loads_all_images_with_aos_conventions(f0_dir, f0_recording):
    rec = f0_recording
    assert len(rec) == 382 and rec.images.shape == (382, 512, 512, 1) and rec.images.dtype == np.uint8
    assert rec.names[0] == "20191004_091652.tiff"  # the name in the JSON; the file on disk is .png
    # Intrinsics from the field of view: fx = W / 0.95 for 50.815 degrees, centred.
    np.testing.assert_allclose(rec.fx, 512 / 0.95, rtol=2e-5)
    np.testing.assert_allclose(rec.cx, 255.5)
    # M3x4 is world -> camera: the camera centre is -R^T t, and R_world_camera = R^T.
    doc = json.loads((f0_dir / "poses" / "poses.json").read_text())
    M = np.array([[float(v) for v in row] for row in doc["images"][100]["M3x4"]])
    np.testing.assert_allclose(rec.rotation[100], M[:, :3].T, atol=1e-12)
    np.testing.assert_allclose(rec.translation[100], -M[:, :3].T @ M[:, 3], atol=1e-9)
    # World z is down: level flight at about z = -26 m (the first images climb), cameras looking down (+z).
    assert abs(np.median(rec.translation[20:, 2]) + 26.5) < 1.5
    assert np.all(rec.rotation[20:, 2, 2] > 0.9)
    # The pixel data is the PNG on disk.
    disk = cv2.imread(str(f0_dir / "images_ldr" / "20191004_091652.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(rec.images[0, ..., 0], disk)


@pytest.mark.shared_data
def test_f0_layout_overrides_and_reprojection(f0_dir, f0_recording):
    rec = po.load_recording(f0_dir / "poses" / "poses_first30.json", images=f0_dir / "images_ldr", fov_deg=50.815)
    assert len(rec) == 30
    np.testing.assert_array_equal(rec.images, f0_recording.images[:30])
    # Neighbouring views agree best when reprojected through a plane near the canopy/ground (z in [-15, 5]),
    # not through planes far above; a wrong pose direction would destroy the agreement.
    def agreement(z):
        a = po.pinhole_view(f0_recording, 200, 200)
        b = po.pinhole_view(f0_recording, 204, 200, po.Plane.world_z(z))
        m = np.asarray(b.weight) > 0
        x, y = np.asarray(a.image[..., 0])[m], np.asarray(b.image[..., 0])[m]
        return np.corrcoef(x, y)[0, 1]

    near, far = agreement(-8.0), agreement(-22.0)
    assert near > 0.7 and near > far + 0.2, (near, far)


# ------------------------------------------------------------------------------------- synthetic files


def _write_aos(tmp: Path, n=3, size=(40, 30), strings=False, suffix=".png", named=".tiff", **bad):
    (tmp / "images").mkdir(parents=True, exist_ok=True)
    entries = []
    rng = np.random.default_rng(0)
    for i in range(n):
        img = rng.integers(0, 255, size=(size[1], size[0]), dtype=np.uint8)
        cv2.imwrite(str(tmp / "images" / f"img{i}{suffix}"), img)
        R = _rot(0.1 * i, -0.05, 0.2)
        t = np.array([0.5 * i, -1.0, 20.0])
        M = np.concatenate([R, t[:, None]], 1)
        rows = [[str(v) if strings else float(v) for v in row] for row in M]
        entries.append({"imagefile": f"img{i}{named}", "M3x4": rows})
    doc = {"images": entries}
    (tmp / "poses.json").write_text(json.dumps(doc))
    return doc


def test_aos_directory_layout_strings_and_stem_matching(tmp_path):
    doc = _write_aos(tmp_path, strings=True, suffix=".PNG", named=".tiff")
    rec = po.load_recording(tmp_path, fov_deg=60.0)
    assert len(rec) == 3 and rec.images.shape == (3, 30, 40, 1)
    M = np.array(doc["images"][2]["M3x4"], float)
    np.testing.assert_allclose(rec.translation[2], -M[:, :3].T @ M[:, 3], atol=1e-12)
    np.testing.assert_allclose(rec.fx, 20.0 / math.tan(math.radians(30.0)))
    np.testing.assert_allclose(rec.cy, 14.5)


def test_aos_poses_under_poses_folder(tmp_path):
    _write_aos(tmp_path)
    (tmp_path / "poses").mkdir()
    (tmp_path / "poses.json").rename(tmp_path / "poses" / "flight.json")
    assert len(po.load_recording(tmp_path, fov_deg=45)) == 3
    (tmp_path / "poses" / "other.json").write_text("{}")
    with pytest.raises(po.RecordingError, match="several pose files"):
        po.load_recording(tmp_path, fov_deg=45)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d, p: d["images"][1].__setitem__("imagefile", "missing.tiff"), r"image 1 'missing.tiff' not found"),
        (lambda d, p: d["images"][0]["M3x4"][0].__setitem__(0, "nan"), r"image 0.*non-finite"),
        (lambda d, p: d["images"][2]["M3x4"][1].__setitem__(1, 1.5), r"image 2.*not a rigid transform.*orthonormal"),
        (lambda d, p: [d["images"][1]["M3x4"][r].__setitem__(0, -d["images"][1]["M3x4"][r][0]) for r in range(3)],
         r"image 1.*determinant"),
        (lambda d, p: d["images"][0]["M3x4"].pop(), r"image 0.*3 rows of 4"),
        (lambda d, p: d.__setitem__("images", []), r"empty"),
        (lambda d, p: d["images"][1]["M3x4"][0].__setitem__(2, "abc"), r"image 1.*'abc' is not a number"),
    ],
)
def test_aos_bad_poses_name_file_index_and_problem(tmp_path, mutate, match):
    doc = _write_aos(tmp_path)
    mutate(doc, tmp_path)
    (tmp_path / "poses.json").write_text(json.dumps(doc))
    with pytest.raises(po.RecordingError, match=match) as info:
        po.load_recording(tmp_path, fov_deg=50)
    assert "poses.json" in str(info.value) or "images" in str(info.value)


def test_aos_bad_images(tmp_path):
    _write_aos(tmp_path, n=3)
    with pytest.raises(po.RecordingError, match="fov_deg"):
        po.load_recording(tmp_path)
    (tmp_path / "images" / "img1.png").write_bytes(b"not a png")
    with pytest.raises(po.RecordingError, match=r"img1.png: unreadable image"):
        po.load_recording(tmp_path, fov_deg=50)
    cv2.imwrite(str(tmp_path / "images" / "img1.png"), np.zeros((31, 40), np.uint8))
    with pytest.raises(po.RecordingError, match=r"img1.png: image 1 has size 40x31"):
        po.load_recording(tmp_path, fov_deg=50)
    with pytest.raises(po.RecordingError, match="no such file"):
        po.load_recording(tmp_path / "nope", fov_deg=50)
    (tmp_path / "poses.json").write_text("{ broken")
    with pytest.raises(po.RecordingError, match="not a readable JSON"):
        po.load_recording(tmp_path, fov_deg=50)


def test_recording_validation_errors():
    n, h, w = 3, 8, 10
    ok = dict(images=np.zeros((n, h, w, 1), np.uint8), rotation=np.tile(np.eye(3), (n, 1, 1)),
              translation=np.zeros((n, 3)), fx=10.0, fy=10.0, cx=4.5, cy=3.5, names=("a", "b", "c"))
    po.Recording(**ok)
    with pytest.raises(po.RecordingError, match=r"3 images but poses"):
        po.Recording(**{**ok, "translation": np.zeros((2, 3))})
    with pytest.raises(po.RecordingError, match=r"2 names for 3 images"):
        po.Recording(**{**ok, "names": ("a", "b")})
    bad = ok["rotation"].copy()
    bad[1] *= 1.01
    with pytest.raises(po.RecordingError, match=r"pose 1 \(b\) is not a rigid"):
        po.Recording(**{**ok, "rotation": bad})
    t = np.zeros((n, 3))
    t[2, 1] = np.inf
    with pytest.raises(po.RecordingError, match=r"pose 2 \(c\) has a non-finite translation"):
        po.Recording(**{**ok, "translation": t})
    imgs = np.zeros((n, h, w, 1), np.float32)
    imgs[1, 2, 3] = np.nan
    with pytest.raises(po.RecordingError, match=r"image 1 \(b\) has non-finite"):
        po.Recording(**{**ok, "images": imgs})
    with pytest.raises(po.RecordingError, match="empty"):
        po.Recording(**{**ok, "images": np.zeros((0, h, w, 1)), "rotation": np.zeros((0, 3, 3)),
                        "translation": np.zeros((0, 3)), "names": ()})
    with pytest.raises(po.RecordingError, match=r"masks of shape"):
        po.Recording(**ok, masks=np.ones((n, h, w + 1)))
    with pytest.raises(po.RecordingError, match=r"mask 0 \(a\) has values outside"):
        po.Recording(**ok, masks=np.full((n, h, w), 1.5))
    with pytest.raises(po.RecordingError, match=r"non-positive focal length"):
        po.Recording(**{**ok, "fx": np.array([10.0, -1.0, 10.0])})


def test_with_poses_checks_the_poses_and_shares_the_rest():
    """`Recording.with_poses` gives the new poses (float64 copies of the input's values) with this recording's
    images, intrinsics, masks and names (the same arrays), leaves the original alone, and refuses bad poses as
    the constructor does, naming the image."""
    n, h, w = 3, 6, 9
    rec = po.Recording(images=np.arange(n * h * w, dtype=np.float32).reshape(n, h, w, 1),
                       rotation=np.tile(np.eye(3), (n, 1, 1)), translation=np.zeros((n, 3)), fx=10.0, fy=11.0,
                       cx=4.5, cy=2.5, masks=np.ones((n, h, w), np.float32), names=("a", "b", "c"))
    R = np.stack([_rot(0.1 * i, -0.2, 0.3) for i in range(n)]).astype(np.float32)
    t = np.arange(3 * n, dtype=np.float32).reshape(n, 3)
    out = rec.with_poses(R, t)
    assert out.rotation.dtype == out.translation.dtype == np.float64
    np.testing.assert_array_equal(out.rotation, R)
    np.testing.assert_array_equal(out.translation, t)
    assert out.images is rec.images and out.masks is rec.masks and out.fy is rec.fy and out.names == rec.names
    np.testing.assert_array_equal(rec.translation, 0.0)
    bad = R.astype(np.float64)
    bad[2] *= 1.01
    with pytest.raises(po.RecordingError, match=r"pose 2 \(c\) is not a rigid"):
        rec.with_poses(bad, t)
    t_bad = t.astype(np.float64)
    t_bad[1, 0] = np.nan
    with pytest.raises(po.RecordingError, match=r"pose 1 \(b\) has a non-finite translation"):
        rec.with_poses(R, t_bad)
    with pytest.raises(po.RecordingError, match=r"3 images but poses"):
        rec.with_poses(R[:2], t[:2])


# ------------------------------------------------------------------------------------------- manifests


def _random_recording(rng, n, h, w, c, dtype, per_image_intrinsics, with_masks):
    if dtype == np.float32:
        images = rng.uniform(-2, 3, size=(n, h, w, c)).astype(np.float32)
    else:
        images = rng.integers(0, np.iinfo(dtype).max, size=(n, h, w, c), dtype=dtype)
    rots = np.stack([_rot(*rng.uniform(-math.pi, math.pi, 3)) for _ in range(n)])
    k = n if per_image_intrinsics else 1
    return po.Recording(
        images=images, rotation=rots, translation=rng.normal(0, 10, (n, 3)),
        fx=rng.uniform(50, 500, k), fy=rng.uniform(50, 500, k), cx=rng.uniform(0, w, k), cy=rng.uniform(0, h, k),
        masks=rng.uniform(0, 1, (n, h, w)).astype(np.float32) if with_masks else None,
        names=tuple(f"frame {i}" for i in range(n)),
    )


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 4),
    c=st.sampled_from([1, 3, 4]),
    dtype=st.sampled_from([np.uint8, np.uint16, np.float32]),
    per_image=st.booleans(),
    with_masks=st.booleans(),
)
def test_manifest_round_trip_is_exact(tmp_path_factory, seed, n, c, dtype, per_image, with_masks):
    rng = np.random.default_rng(seed)
    rec = _random_recording(rng, n, 7, 9, c, dtype, per_image, with_masks)
    d = tmp_path_factory.mktemp("rt") / "rec"
    path = po.save_recording(rec, d)
    back = po.load_recording(path)
    assert back.images.dtype == rec.images.dtype
    np.testing.assert_array_equal(back.images, rec.images)
    np.testing.assert_array_equal(back.rotation, rec.rotation)
    np.testing.assert_array_equal(back.translation, rec.translation)
    for k in ("fx", "fy", "cx", "cy"):
        np.testing.assert_array_equal(getattr(back, k), getattr(rec, k))
    assert back.names == rec.names
    if with_masks:
        np.testing.assert_array_equal(back.masks, rec.masks)
    else:
        assert back.masks is None
    # Loading the directory finds the manifest too.
    assert len(po.load_recording(d)) == n


def test_manifest_refuses_overwrite_and_keeps_old(tmp_path):
    rng = np.random.default_rng(1)
    rec = _random_recording(rng, 2, 5, 6, 1, np.uint8, False, False)
    d = tmp_path / "rec"
    po.save_recording(rec, d)
    before = (d / "recording.toml").read_text()
    other = _random_recording(rng, 3, 5, 6, 1, np.uint8, False, False)
    with pytest.raises(po.OutputExistsError):
        po.save_recording(other, d)
    assert (d / "recording.toml").read_text() == before
    po.save_recording(other, d, force=True)
    assert len(po.load_recording(d)) == 3


def _manifest(tmp_path, body: str, header: str = "") -> Path:
    (tmp_path / "images").mkdir(exist_ok=True)
    cv2.imwrite(str(tmp_path / "images" / "a.png"), np.zeros((6, 8), np.uint8))
    text = f"""[recording]
format = "peeropt-recording"
version = 1
{header}
[intrinsics]
width = 8
height = 6
fx = 10.0
fy = 10.0
cx = 3.5
cy = 2.5
{body}
"""
    p = tmp_path / "recording.toml"
    p.write_text(text)
    return p


IMAGE_A = """
[[images]]
file = "images/a.png"
rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
translation = [1.0, 2.0, 3.0]
"""


def test_manifest_conventions_and_errors(tmp_path):
    p = _manifest(tmp_path, IMAGE_A, 'pose = "T_camera_world"\nunits = "mm"')
    rec = po.load_recording(p)
    np.testing.assert_allclose(rec.translation[0], [-1e-3, -2e-3, -3e-3])
    p = _manifest(tmp_path, "distortion = [0.1, 0.0]\n" + IMAGE_A)
    with pytest.raises(po.RecordingError, match="distortion"):
        po.load_recording(p)
    p = _manifest(tmp_path, IMAGE_A.replace("a.png", "b.png"))
    with pytest.raises(po.RecordingError, match=r"b.png: image 0 named in .*not found"):
        po.load_recording(p)
    p = _manifest(tmp_path, IMAGE_A.replace("[0.0, 0.0, 1.0]]", "[0.0, 0.0, 2.0]]"))
    with pytest.raises(po.RecordingError, match=r"image 0 \(images/a.png\).*not a rigid"):
        po.load_recording(p)
    p = _manifest(tmp_path, IMAGE_A.replace("width = 8", "width = 9"))
    p.write_text(p.read_text().replace("width = 8", "width = 9"))
    with pytest.raises(po.RecordingError, match="intrinsics say 9x6"):
        po.load_recording(p)
    p = _manifest(tmp_path, "")
    with pytest.raises(po.RecordingError, match="empty"):
        po.load_recording(p)
    p = _manifest(tmp_path, IMAGE_A + 'mask = "masks/a.png"\n' + IMAGE_A)
    with pytest.raises(po.RecordingError, match="1 masks for 2 images"):
        po.load_recording(p)


def test_masks_from_files_and_their_value_ranges(tmp_path):
    _write_aos(tmp_path, n=3)
    (tmp_path / "masks").mkdir()
    cv2.imwrite(str(tmp_path / "masks" / "img0.png"), np.full((30, 40), 51, np.uint8))
    cv2.imwrite(str(tmp_path / "masks" / "img1.png"), np.full((30, 40), 65535, np.uint16))
    write_image(tmp_path / "masks" / "img2.tiff", np.full((30, 40), 0.25, np.float32))
    rec = po.load_recording(tmp_path, fov_deg=50, masks=tmp_path / "masks")
    np.testing.assert_allclose(rec.masks[:, 0, 0], [0.2, 1.0, 0.25], rtol=1e-6)
    write_image(tmp_path / "masks" / "img2.tiff", np.full((30, 40), 1.5, np.float32))
    with pytest.raises(po.RecordingError, match=r"img2.tiff: float mask values must lie in \[0, 1\]"):
        po.load_recording(tmp_path, fov_deg=50, masks=tmp_path / "masks")
    (tmp_path / "masks" / "img2.tiff").unlink()
    with pytest.raises(po.RecordingError, match=r"mask for image 2 'img2.tiff' not found"):
        po.load_recording(tmp_path, fov_deg=50, masks=tmp_path / "masks")


def test_image_io_keeps_rgb_order_and_bands(tmp_path):
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 200  # red
    write_image(tmp_path / "x.png", rgb)
    back = read_image(tmp_path / "x.png")
    assert back.shape == (4, 5, 3) and back[0, 0, 0] == 200 and back[0, 0, 2] == 0
    # On disk OpenCV stores BGR: the red value is the last channel of the raw file.
    assert cv2.imread(str(tmp_path / "x.png"))[0, 0, 2] == 200
    bands = np.random.default_rng(0).uniform(size=(4, 5, 6)).astype(np.float32)
    write_image(tmp_path / "y.npy", bands)
    np.testing.assert_array_equal(read_image(tmp_path / "y.npy"), bands)
