"""Lens distortion removed on load: a distorted simulated recording (rendered exactly along each distorted pixel's
ray) loads to pinhole images that match the pinhole rendering and integrates as sharp as it; ignoring the
distortion does not. Zero distortion leaves the pixels untouched."""

from __future__ import annotations

import json

import numpy as np
import pytest
from own_recording_helpers import (
    CX,
    CY,
    FX,
    FY,
    HEIGHT,
    WIDTH,
    integral,
    simulated,
    transforms_doc,
    write_colmap,
    write_images,
)

import peeropt as po
from peeropt._io.distortion import Distortion, undistort_images

N = 5


@pytest.fixture(scope="module")
def pinhole():
    rec = simulated(N)
    return rec, integral(rec)


def distorted_recording(dist: Distortion) -> po.Recording:
    """The simulated cameras with lens `dist`: each pixel renders the scene along its undistorted ray."""
    uu, vv = np.meshgrid(np.arange(WIDTH, dtype=np.float64), np.arange(HEIGHT, dtype=np.float64))
    xy = dist.undistort_points(np.stack([(uu - CX) / FX, (vv - CY) / FY], -1))
    np.testing.assert_allclose(dist.distort(xy), np.stack([(uu - CX) / FX, (vv - CY) / FY], -1), atol=1e-12)
    return simulated(N, rays=np.concatenate([xy, np.ones((HEIGHT, WIDTH, 1))], -1))


CASES = {
    "colmap OPENCV barrel": ("OPENCV", Distortion("radtan", (-0.12, 0.02, 0.002, -0.003))),
    "colmap FULL_OPENCV pincushion": ("FULL_OPENCV", Distortion("radtan", (0.15, 0.01, 0.0, 0.001, 0.0, 0.02,
                                                                             0.0, 0.0))),
    "nerfstudio OPENCV_FISHEYE": ("OPENCV_FISHEYE", Distortion("fisheye", (0.05, -0.01, 0.003, 0.0))),
}


def _write(case: str, rec: po.Recording, root) -> po.Recording:
    model, dist = CASES[case]
    write_images(rec, root / "images")
    if case.startswith("colmap"):
        pytest.importorskip("pycolmap", reason="pycolmap (the colmap extra) is not installed")
        write_colmap(rec, root / "sparse" / "0", model=model, extra=dist.coeffs)
    else:
        k1, k2, k3, k4 = dist.coeffs
        doc = transforms_doc(rec, camera_model=model, k1=k1, k2=k2, k3=k3, k4=k4)
        (root / "transforms.json").write_text(json.dumps(doc))
    return po.load_recording(root)


@pytest.mark.parametrize("case", list(CASES))
def test_distorted_recording_integrates_as_sharp_as_the_pinhole_one(case, pinhole, tmp_path):
    truth, (truth_image, truth_weight) = pinhole
    distorted = distorted_recording(CASES[case][1])
    rec = _write(case, distorted, tmp_path)
    assert any("undistorted on load" in note for note in rec.notes), rec.notes
    np.testing.assert_array_equal(rec.fx, truth.fx)
    # The resampled images match the pinhole rendering wherever they have data.
    keep = np.ones(rec.images.shape[:3], bool) if rec.masks is None else rec.masks > 0
    if case.endswith("pincushion"):
        assert rec.masks is not None and rec.masks[:, 0, 0].max() == 0 and keep.mean() > 0.8
    err = np.abs(rec.images[..., 0] - truth.images[..., 0])[keep]
    assert err.max() < 2e-3, err.max()
    # Integrals: where every view covers all three, the undistorted recording's is the pinhole one's to within
    # 2e-3 (mean 2-3e-4: bilinear resampling); the distorted images taken as pinhole images are 10x further off
    # (mean 6e-3 to 2e-2).
    image, weight = integral(rec)
    ignored = po.Recording(images=distorted.images, rotation=rec.rotation, translation=rec.translation,
                           fx=rec.fx, fy=rec.fy, cx=rec.cx, cy=rec.cy)
    image_ignored, weight_ignored = integral(ignored)
    full = (weight > N - 1e-3) & (truth_weight > N - 1e-3) & (weight_ignored > N - 1e-3)
    assert full.mean() > 0.5
    good = np.abs(image - truth_image)[full]
    bad = np.abs(image_ignored - truth_image)[full]
    assert good.max() < 2e-3, good.max()
    assert bad.mean() > 10 * good.mean() and bad.max() > 10 * good.max(), (good.mean(), bad.mean())
    # A manifest of it keeps the undistorted pixels and the note.
    again = po.load_recording(po.save_recording(rec, tmp_path / "manifest"))
    assert again.notes == rec.notes
    np.testing.assert_array_equal(again.images, rec.images)


def test_zero_distortion_is_not_resampled(tmp_path):
    pytest.importorskip("pycolmap", reason="pycolmap (the colmap extra) is not installed")
    rec = simulated(2)
    write_images(rec, tmp_path / "images")
    write_colmap(rec, tmp_path / "sparse" / "0", model="OPENCV", extra=(0.0, 0.0, 0.0, 0.0))
    loaded = po.load_recording(tmp_path)
    np.testing.assert_array_equal(loaded.images, rec.images)
    assert loaded.masks is None and loaded.notes == ()


def test_undistort_keeps_types_and_masks_use_nearest():
    dist = Distortion("radtan", (0.2, 0.0, 0.0, 0.0))
    images = np.random.default_rng(0).integers(0, 65535, (2, HEIGHT, WIDTH, 6), dtype=np.uint16)
    masks = np.zeros((2, HEIGHT, WIDTH), np.float32)
    masks[:, :, WIDTH // 2:] = 1.0
    K = np.tile([FX, FY, CX, CY], (2, 1))
    out, alpha = undistort_images(images, masks, K, [dist, Distortion()])
    assert out.dtype == np.uint16 and out.shape == images.shape
    np.testing.assert_array_equal(out[1], images[1])  # zero distortion: untouched
    assert set(np.unique(alpha[0])) <= {0.0, 1.0}  # nearest: no blended mask values
    assert alpha[0, 0, 0] == 0.0 and alpha[0, HEIGHT // 2, WIDTH - 1] == 0.0  # pincushion corners have no data
    with pytest.raises(po.RecordingError, match="fisheye distortion takes 4 coefficients"):
        Distortion("fisheye", (0.1, 0.2))
