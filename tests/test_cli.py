"""The command line: integrate, focal-stack and view on a small recording; outputs are never overwritten."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import peeropt as po
from peeropt._cli.main import main, to_png8
from peeropt._scenes.synthetic import plane_recording


@pytest.fixture(scope="module")
def rec_dir(tmp_path_factory):
    rec, _ = plane_recording(width=48, height=32, samples=5, aperture=0.2, dtype=np.uint8)
    d = tmp_path_factory.mktemp("cli") / "rec"
    po.save_recording(rec, d)
    return d, rec


def test_integrate_writes_png_and_float_and_refuses_overwrite(rec_dir, tmp_path, capsys):
    d, rec = rec_dir
    out = tmp_path / "i.png"
    assert main(["integrate", str(d), "--distance", "4", "--out", str(out), "--weight-out",
                 str(tmp_path / "w.npy")]) == 0
    png = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    ref = po.integrate(rec, po.Plane.at_distance(4.0))
    expected = np.clip(np.round(np.asarray(ref.image[..., 0])), 0, 255)
    assert png.shape == (32, 48) and np.abs(png.astype(float) - expected).max() <= 1
    np.testing.assert_array_equal(np.load(tmp_path / "w.npy"), np.asarray(ref.weight))
    assert main(["integrate", str(d), "--distance", "4", "--out", str(tmp_path / "i.tiff")]) == 0
    raw = cv2.imread(str(tmp_path / "i.tiff"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.float32
    np.testing.assert_allclose(raw, np.asarray(ref.image[..., 0]), atol=1e-4)
    before = out.read_bytes()
    assert main(["integrate", str(d), "--distance", "2", "--out", str(out)]) == 2
    assert "exists already" in capsys.readouterr().err and out.read_bytes() == before
    assert main(["integrate", str(d), "--distance", "2", "--out", str(out), "--force"]) == 0
    assert out.read_bytes() != before


def test_integrate_bad_arguments(rec_dir, tmp_path, capsys):
    d, _ = rec_dir
    assert main(["integrate", str(d), "--distance", "-1", "--out", str(tmp_path / "x.png")]) == 2
    assert "positive" in capsys.readouterr().err
    assert main(["integrate", str(d), "--distance", "4", "--view", "9", "--out", str(tmp_path / "x.png")]) == 2
    assert "out of range" in capsys.readouterr().err
    assert main(["integrate", str(tmp_path / "none"), "--distance", "4", "--out", str(tmp_path / "x.png")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["integrate", str(d), "--distance", "4", "--vdvi", "0.1,0,0.2", "--out",
                 str(tmp_path / "x.png")]) == 2
    assert "RGB" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_surface_file_and_world_plane(rec_dir, tmp_path):
    d, rec = rec_dir
    (tmp_path / "s.toml").write_text('[surface]\nkind = "plane"\ndistance = 4.0\n')
    assert main(["integrate", str(d), "--surface", str(tmp_path / "s.toml"), "--out", str(tmp_path / "a.npy")]) == 0
    assert main(["integrate", str(d), "--world-z", "4", "--out", str(tmp_path / "b.npy")]) == 0
    np.testing.assert_allclose(np.load(tmp_path / "a.npy"), np.load(tmp_path / "b.npy"), atol=1e-3)


def test_focal_stack_and_view(rec_dir, tmp_path):
    d, rec = rec_dir
    out = tmp_path / "stack"
    assert main(["focal-stack", str(d), "--near", "2", "--far", "8", "--layers", "3", "--format", "npy",
                 "--out", str(out)]) == 0
    meta = json.loads((out / "stack.json").read_text())
    dists = [layer["distance_m"] for layer in meta["layers"]]
    np.testing.assert_allclose(1 / np.array(dists), [0.5, 0.3125, 0.125])
    mid = np.load(out / meta["layers"][1]["file"])
    ref = po.integrate(rec, po.Plane.at_distance(dists[1]))
    np.testing.assert_allclose(mid, np.asarray(ref.image), atol=1e-3)
    assert main(["focal-stack", str(d), "--near", "2", "--far", "8", "--layers", "3", "--out", str(out)]) == 2
    assert main(["view", str(d), "--index", "1", "--out", str(tmp_path / "v.png")]) == 0
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "v.png"), cv2.IMREAD_UNCHANGED), rec.images[1, ..., 0])


def test_png_normalisation_modes():
    img = np.array([[[0.0], [0.5]], [[1.0], [2.0]]], np.float32)
    w = np.array([[1, 1], [1, 0]])
    assert to_png8(img, w, 255.0)[1, 0, 0] == 1  # grey levels kept
    mm = to_png8(img, w, 1.0, "minmax")
    assert mm[0, 0, 0] == 0 and mm[1, 0, 0] == 255 and mm[1, 1, 0] == 0  # uncovered -> 0
    assert to_png8(img[:1], None, 1.0)[0, 1, 0] == 128  # float in [0, 1] scaled by 255


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    for cmd in ("integrate", "focal-stack", "view", "demo", "convert"):
        assert cmd in text
