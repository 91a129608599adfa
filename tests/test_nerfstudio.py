"""nerfstudio / instant-ngp transforms.json: a file written from a simulated recording loads to the same cameras and
integrates to the same image; the OpenGL -> OpenCV camera axes checked on an asymmetric scene; path forms,
per-frame overrides, the field-of-view form and masks; bad files get clear errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from own_recording_helpers import (
    CX,
    CY,
    FX,
    HEIGHT,
    WIDTH,
    assert_same_cameras,
    integral,
    simulated,
    transforms_doc,
    write_images,
    write_transforms,
)

import peeropt as po
from peeropt._cli.main import main


@pytest.fixture(scope="module")
def truth():
    return simulated()


def test_transforms_json_loads_the_simulated_cameras_and_integrates_the_same(truth, tmp_path):
    path = write_transforms(truth, tmp_path)
    rec = po.load_recording(path)
    assert_same_cameras(rec, truth)
    np.testing.assert_array_equal(rec.images, truth.images)
    assert rec.masks is None and rec.notes == ()
    manifest = po.load_recording(po.save_recording(truth, tmp_path / "manifest"))
    image, weight = integral(rec)
    np.testing.assert_array_equal(weight, integral(manifest)[1])
    np.testing.assert_allclose(image, integral(manifest)[0], atol=1e-6)
    # The folder holding transforms.json loads the same.
    assert_same_cameras(po.load_recording(tmp_path), truth)


def test_opengl_axes_become_opencv_axes(tmp_path):
    """An identity camera -> world matrix in OpenGL axes looks down world -z with world +y up in the image:
    a point above the axis images above the principal point, one to the right images right of it. A missing or
    partial flip moves the points behind the camera or mirrors them."""
    write_images(simulated(1), tmp_path / "images")
    doc = transforms_doc(simulated(1))
    doc["frames"][0]["transform_matrix"] = np.eye(4).tolist()
    (tmp_path / "transforms.json").write_text(json.dumps(doc))
    cam = po.load_recording(tmp_path).camera(0)
    uv, z = cam.project_world(np.array([[0.0, 0.5, -4.0], [0.8, 0.0, -4.0], [0.0, 0.0, -4.0]]))
    uv, z = np.asarray(uv), np.asarray(z)
    assert np.all(z > 0)  # in front
    np.testing.assert_allclose(uv[2], [CX, CY], atol=1e-4)  # on the axis: the principal point
    assert uv[0, 1] < CY - 5 and abs(uv[0, 0] - CX) < 1e-4  # world up -> image up (smaller v)
    assert uv[1, 0] > CX + 5 and abs(uv[1, 1] - CY) < 1e-4  # world right -> image right (larger u)


def test_paths_overrides_field_of_view_and_masks(truth, tmp_path):
    # "./images/im00" without extension; frame 1 with its own focal length and principal point.
    path = write_transforms(truth, tmp_path, drop_suffix=True)
    doc = json.loads(path.read_text())
    doc["frames"][1].update({"fl_x": 70.0, "cy": 20.5})
    (tmp_path / "masks").mkdir()
    for i, name in enumerate(truth.names):
        po.write_image(tmp_path / "masks" / f"m{i}.png", np.full((HEIGHT, WIDTH), 51 * (i % 5), np.uint8))
        doc["frames"][i]["mask_path"] = f"masks/m{i}.png"
    path.write_text(json.dumps(doc))
    rec = po.load_recording(path)
    assert rec.names == truth.names
    assert rec.fx[1] == 70.0 and rec.cy[1] == 20.0 and rec.fx[0] == FX and rec.cy[0] == CY
    np.testing.assert_allclose(rec.masks[:, 0, 0], [0.0, 0.2, 0.4, 0.6, 0.8], rtol=1e-6)
    # instant-ngp's form: a field of view, no size, no principal point (the image centre).
    ngp = {"camera_angle_x": 2 * math.atan(WIDTH / 2 / FX), "frames": doc["frames"]}
    (tmp_path / "ngp.json").write_text(json.dumps(ngp))
    rec = po.load_recording(tmp_path / "ngp.json")
    np.testing.assert_allclose(rec.fx[0], FX, rtol=1e-12)
    assert rec.fy[0] == rec.fx[0] and rec.cx[0] == (WIDTH - 1) / 2 and rec.cy[0] == (HEIGHT - 1) / 2
    with pytest.raises(po.RecordingError, match="nerfstudio recordings take no option topic"):
        po.load_recording(path, topic="/camera")
    # --images: the file names looked up in another folder.
    (tmp_path / "images").rename(tmp_path / "moved")
    rec = po.load_recording(path, images=tmp_path / "moved")
    np.testing.assert_array_equal(rec.images, truth.images)
    (tmp_path / "moved").rename(tmp_path / "images")
    # CLI: convert, then the manifest holds the same cameras.
    assert main(["convert", str(path), "--out", str(tmp_path / "m")]) == 0
    again = po.load_recording(tmp_path / "m")
    np.testing.assert_array_equal(again.fx, po.load_recording(path).fx)
    np.testing.assert_array_equal(again.masks, po.load_recording(path).masks)


@pytest.mark.parametrize(("mutate", "match"), [
    (lambda d: d["frames"][2]["transform_matrix"][0].__setitem__(0, 2.0),
     r"frame 2 \(./images/im02.tiff\): transform_matrix is not a rigid transform"),
    (lambda d: d["frames"][1].__setitem__("file_path", "./images/gone.png"),
     r"gone.png: the image of .*frame 1 \(./images/gone.png\) not found"),
    (lambda d: d.__setitem__("w", 80), r"image 0 \(frame 0\) is 72x48 pixels but the shared camera .* is 80x48"),
    (lambda d: d.__setitem__("camera_model", "EQUIRECTANGULAR"), r"camera_model 'EQUIRECTANGULAR' is not supported"),
    (lambda d: d["frames"][0]["transform_matrix"][1].pop(), r"frame 0 .*transform_matrix must be 4 rows"),
    (lambda d: d.pop("fl_x"), r"frame 0 .*no focal length \(fl_x or camera_angle_x\)"),
    (lambda d: d.__setitem__("frames", []), r"empty \(no frames\)"),
])
def test_bad_files_name_the_frame_and_problem(truth, tmp_path, mutate, match):
    path = write_transforms(truth, tmp_path)
    doc = json.loads(path.read_text())
    mutate(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(po.RecordingError, match=match):
        po.load_recording(path)
