"""Image-fixed content (stamps, dead pixels) found and left out of autofocus; one static mask for every image."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import peeropt as po
from peeropt._io.masks import apply_static_mask, image_fixed_mask

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.autofocus_scenes import SceneSpec, render  # noqa: E402

STAMP_ORG = (4, 58)  # text baseline (column, row) of the burnt-in stamp in a 96 x 64 image


def _stamp(shape) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.putText(m, "2026-12-16 10:42:07", STAMP_ORG, cv2.FONT_HERSHEY_SIMPLEX, 0.28, 255, 1)
    return m > 0


@pytest.fixture(scope="module")
def stamped():
    """A target at 4 m behind sparse foliage, with a white date stamp burnt into every view and two dead
    pixels; also the clean recording."""
    rec, truth = render(SceneSpec(kind="plane", distance=4.0, density=0.2, aperture=0.3, images=9, seed=4))
    stamp = _stamp((rec.height, rec.width))
    images = np.array(rec.images, copy=True)
    top = images.max()
    images[:, stamp] = top
    images[:, 10, 20] = 0
    images[:, 30, 70] = top
    return rec, rec.__class__(**{**rec.__dict__, "images": images}), stamp, truth


def test_fixed_mask_finds_the_stamp_and_dead_pixels_not_the_scene(stamped):
    clean, rec, stamp, _ = stamped
    fixed = image_fixed_mask(rec.images)
    assert fixed[stamp].mean() > 0.95  # the stamp's pixels
    assert fixed[10, 20] and fixed[30, 70]  # the dead and hot pixels
    far_from_stamp = cv2.dilate(stamp.astype(np.uint8), np.ones((7, 7), np.uint8)) == 0
    far_from_stamp[5:15, 15:25] = False
    far_from_stamp[25:35, 65:75] = False
    assert fixed[far_from_stamp].mean() < 0.01  # the moving scene is not image-fixed
    assert image_fixed_mask(clean.images).mean() < 0.01


def test_autofocus_ignores_the_stamp_and_reports_it(stamped):
    clean, rec, stamp, truth = stamped
    dof = lambda d: abs(1 / d - 1 / 4.0) * truth["focal_px"] * truth["aperture"]  # noqa: E731
    kept = po.autofocus(rec, search="sharpness")  # off by default
    found = po.autofocus(rec, fixed_content=True, search="sharpness")
    assert dof(found.distance) <= 1.0
    assert 0.01 < found.fixed_fraction < 0.2
    assert kept.fixed_fraction == 0.0
    # The stamp is sharp at infinity (it does not move): scored, it pulls the sweep's far end up.
    assert kept.sweep_scores[-1] > found.sweep_scores[-1]
    assert po.AutofocusResult.from_dict(found.to_dict()).fixed_fraction == found.fixed_fraction


def test_static_mask_applies_to_every_image_and_bad_masks_are_refused(stamped):
    _, rec, stamp, _ = stamped
    keep = (~stamp).astype(np.float32)
    masked = rec.with_static_mask(keep)
    assert masked.masks.shape == (len(rec), rec.height, rec.width)
    assert np.all(masked.masks[:, stamp] == 0) and np.all(masked.masks[:, ~stamp] == 1)
    twice = masked.with_static_mask(np.full((rec.height, rec.width), 0.5, np.float32))
    assert np.allclose(twice.masks[:, ~stamp], 0.5)  # multiplied into the existing masks
    with pytest.raises(po.MaskError, match="does not match"):
        rec.with_static_mask(keep[:, :-1])
    with pytest.raises(po.MaskError, match="drops every pixel"):
        rec.with_static_mask(np.zeros_like(keep))
    with pytest.raises(po.MaskError, match="non-finite"):
        apply_static_mask(None, np.full_like(keep, np.nan), 2, keep.shape)
    with pytest.raises(po.MaskError, match="at least 3 images"):
        image_fixed_mask(rec.images[:2])


def test_cli_mask_option(stamped, tmp_path, capsys):
    from peeropt._cli.main import main

    _, rec, stamp, _ = stamped
    rec_dir = tmp_path / "rec"
    po.save_recording(rec, rec_dir)
    mask = tmp_path / "mask.png"
    cv2.imwrite(str(mask), np.where(stamp, 0, 255).astype(np.uint8))
    out = tmp_path / "i.png"
    assert main(["integrate", str(rec_dir), "--distance", "4", "--mask", str(mask), "--out", str(out)]) == 0
    wrong = tmp_path / "wrong.png"
    cv2.imwrite(str(wrong), np.full((10, 12), 255, np.uint8))
    assert main(["integrate", str(rec_dir), "--distance", "4", "--mask", str(wrong), "--out",
                 str(tmp_path / "j.png")]) == 2
    assert "--mask" in capsys.readouterr().err and not (tmp_path / "j.png").exists()
    js = tmp_path / "af.json"
    assert main(["autofocus", str(rec_dir), "--fixed-content", "--json", str(js)]) == 0
    assert json.loads(js.read_text())["fixed_fraction"] > 0.01
    assert "image-fixed" in capsys.readouterr().out
