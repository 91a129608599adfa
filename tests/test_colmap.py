"""COLMAP sparse models: a model written with pycolmap from a simulated recording loads to the same cameras and
integrates to the same image; camera models match pycolmap's own projection; bad models get clear errors;
`peeropt convert` and `peeropt integrate` take a model directly."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from own_recording_helpers import (
    CX,
    CY,
    FX,
    FY,
    assert_same_cameras,
    integral,
    simulated,
    write_colmap,
    write_images,
)

import peeropt as po
from peeropt._cli.main import main
from peeropt._io.colmap import COLMAP_MODELS, _lens

# The COLMAP reader's optional extra (`pip install peeropt[colmap]`; `make test` installs it from the lock): a
# machine without it (a GPU image, say) skips these tests.
pycolmap = pytest.importorskip("pycolmap", reason="pycolmap (the colmap extra) is not installed")


@pytest.fixture(scope="module")
def truth():
    return simulated()


@pytest.fixture(scope="module")
def truth_integral(truth):
    return integral(truth)


@pytest.fixture(scope="module")
def project(truth, tmp_path_factory):
    """project/images + project/sparse/0 (binary), the COLMAP layout."""
    root = tmp_path_factory.mktemp("colmap") / "project"
    write_images(truth, root / "images")
    write_colmap(truth, root / "sparse" / "0")
    return root


@pytest.mark.parametrize("text", [False, True], ids=["binary", "text"])
def test_model_loads_the_simulated_cameras_and_integrates_the_same(text, truth, truth_integral, tmp_path):
    write_images(truth, tmp_path / "images")
    model = write_colmap(truth, tmp_path / "sparse" / "0", text=text)
    rec = po.load_recording(model)
    assert_same_cameras(rec, truth)  # names sorted although the image ids run backwards
    np.testing.assert_array_equal(rec.images, truth.images)
    assert rec.masks is None and rec.notes == () and rec.source == str(model)
    # The same integral as the manifest of the simulated recording.
    manifest = po.load_recording(po.save_recording(truth, tmp_path / "manifest"))
    image, weight = integral(rec)
    np.testing.assert_array_equal(weight, integral(manifest)[1])
    np.testing.assert_allclose(image, integral(manifest)[0], atol=1e-6)
    np.testing.assert_allclose(image, truth_integral[0], atol=1e-6)


def test_layouts_project_folder_model_file_and_images_option(project, truth, tmp_path):
    for path in (project, project / "sparse" / "0", project / "sparse" / "0" / "images.bin"):
        assert_same_cameras(po.load_recording(path), truth)
    moved = tmp_path / "elsewhere"
    shutil.copytree(project / "images", moved)
    (tmp_path / "masks").mkdir()
    for i, name in enumerate(truth.names):  # masks matched by stem: im00.png for im00.tiff
        po.write_image(tmp_path / "masks" / name.replace(".tiff", ".png"), np.full((48, 72), 51 * i, np.uint8))
    rec = po.load_recording(project / "sparse" / "0", images=moved, masks=tmp_path / "masks")
    assert rec.names == truth.names and np.array_equal(rec.images, truth.images)
    np.testing.assert_allclose(rec.masks[:, 0, 0], [0.0, 0.2, 0.4, 0.6, 0.8], rtol=1e-6)
    alone = tmp_path / "model"
    shutil.copytree(project / "sparse" / "0", alone)
    with pytest.raises(po.RecordingError, match=r"no images/ folder.*--images"):
        po.load_recording(alone)


def _random_params(model: str, rng) -> list[float]:
    n = len(pycolmap.Camera.create_from_model_name(1, model, 1.0, 10, 10).params)
    base = [FX, FY, CX + 0.5, CY + 0.5] if n >= 4 and model in ("PINHOLE", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE") \
        else [FX, CX + 0.5, CY + 0.5]
    return base + list(rng.uniform(-0.05, 0.05, n - len(base)))


@pytest.mark.parametrize("model", list(COLMAP_MODELS))
def test_camera_models_match_pycolmaps_projection(model):
    """Each supported model's intrinsics and distortion project like pycolmap's own camera (with the half-pixel
    shift between COLMAP's pixel convention and peeropt's)."""
    rng = np.random.default_rng(len(model))
    camera = pycolmap.Camera(model=model, width=72, height=48, params=_random_params(model, rng), camera_id=3)
    lens = _lens(Path("model"), 3, camera)
    X = np.stack([rng.uniform(-0.4, 0.4, 50), rng.uniform(-0.3, 0.3, 50), np.ones(50)], -1)
    uv_colmap = np.asarray(camera.img_from_cam(X))
    xy_d = lens.distortion.distort(X[:, :2])
    uv = np.stack([lens.fx * xy_d[:, 0] + lens.cx, lens.fy * xy_d[:, 1] + lens.cy], -1)
    np.testing.assert_allclose(uv + 0.5, uv_colmap, atol=1e-9)


def _error(path, match, **kwargs):
    with pytest.raises(po.RecordingError, match=match):
        po.load_recording(path, **kwargs)


def test_bad_models_name_the_file_index_and_problem(project, truth, tmp_path):
    bad = tmp_path / "p"
    shutil.copytree(project, bad)
    model = bad / "sparse" / "0"
    (bad / "images" / truth.names[2]).unlink()
    _error(model, rf"{truth.names[2]}: image 2 \(COLMAP image id 3, '{truth.names[2]}'\) not found")
    (model / "points3D.bin").unlink()
    _error(model, r"incomplete COLMAP model, missing points3D.bin/.txt")
    # An unsupported camera model names the camera id and the model.
    unsupported = simulated(2)
    write_colmap(unsupported, tmp_path / "fov" / "sparse", model="FOV", extra=(0.1,))
    write_images(unsupported, tmp_path / "fov" / "images")
    _error(tmp_path / "fov", r"camera 1 \(FOV\): camera model FOV is not supported \(supported: SIMPLE_PINHOLE")
    # Images whose size differs from the camera's.
    small = simulated(2)
    write_colmap(small, tmp_path / "size" / "sparse" / "0")
    (tmp_path / "size" / "images").mkdir()
    for name in small.names:
        po.write_image(tmp_path / "size" / "images" / name, np.zeros((48, 70, 1), np.float32))
    _error(tmp_path / "size", r"im00.tiff: image 0 \(COLMAP image id 2, 'im00.tiff'\) is 70x48 pixels but camera 1 "
           r"\(PINHOLE\) is 72x48")
    # An empty model, and a project with two models.
    empty = tmp_path / "empty"
    empty.mkdir()
    pycolmap.Reconstruction().write_binary(str(empty))
    _error(empty, "no registered images")
    shutil.copytree(project / "sparse" / "0", tmp_path / "two" / "sparse" / "0")
    shutil.copytree(project / "sparse" / "0", tmp_path / "two" / "sparse" / "1")
    _error(tmp_path / "two", r"several COLMAP models \(sparse/0, sparse/1\)")


def test_missing_pycolmap_names_the_extra(project, monkeypatch):
    monkeypatch.setitem(sys.modules, "pycolmap", None)
    _error(project, r"pip install peeropt\[colmap\]")


def test_cli_convert_round_trip_and_integrate_directly(project, truth, truth_integral, tmp_path, capsys):
    out = tmp_path / "converted"
    assert main(["convert", str(project / "sparse" / "0"), "--images", str(project / "images"),
                 "--out", str(out)]) == 0
    assert "converted 5 images of 72x48" in capsys.readouterr().out
    rec = po.load_recording(out)
    assert_same_cameras(rec, truth)
    np.testing.assert_array_equal(rec.images, truth.images)
    # An existing output is refused (kept) unless --force; the source may not be replaced by its own output.
    assert main(["convert", str(project), "--out", str(out)]) == 2
    assert "exists already" in capsys.readouterr().err and (out / "recording.toml").is_file()
    assert main(["convert", str(project), "--out", str(out), "--force"]) == 0
    assert main(["convert", str(out), "--out", str(out), "--force"]) == 2
    assert "must not be or hold the input RECORDING" in capsys.readouterr().err
    # Bad input: a folder that is no recording, an image folder that does not exist.
    assert main(["convert", str(tmp_path / "none"), "--out", str(tmp_path / "x")]) == 2
    assert "no such file or directory" in capsys.readouterr().err
    assert main(["convert", str(project), "--images", str(tmp_path / "nope"), "--out", str(tmp_path / "y")]) == 2
    assert "image folder not found" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    # integrate takes the model directly.
    png = tmp_path / "i.tiff"
    assert main(["integrate", str(project / "sparse" / "0"), "--images", str(project / "images"),
                 "--distance", "4", "--out", str(png)]) == 0
    np.testing.assert_allclose(po.read_image(png)[..., 0], truth_integral[0], atol=1e-6)
