"""VDVI, the threshold ramp and depth masks on known values."""

from __future__ import annotations

import numpy as np
import pytest

import peeropt as po
from peeropt._io.masks import depth_alpha, depth_score, parse_ramp, ramp, vdvi, vdvi_alpha


def test_vdvi_known_values():
    rgb = np.array([[0.2, 0.6, 0.2], [0.5, 0.5, 0.5], [0.9, 0.1, 0.3], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    expected = [(1.2 - 0.4) / (1.2 + 0.4), 0.0, (0.2 - 1.2) / (0.2 + 1.2), 0.0, 1.0]
    np.testing.assert_allclose(np.asarray(vdvi(rgb)), expected, rtol=1e-6)
    # Exposure does not change it; 8-bit input works.
    np.testing.assert_allclose(np.asarray(vdvi(rgb * 3)), expected, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(vdvi((rgb * 250).astype(np.uint8))), expected, atol=1e-2)
    with pytest.raises(po.MaskError, match="RGB"):
        vdvi(np.zeros((2, 2, 1)))


def test_ramp_known_values():
    s = np.array([-1.0, -0.2, -0.1, 0.0, 0.1, 0.25, 0.4, 1.0])
    a = np.asarray(ramp(s, T=0.1, LB=-0.1, UB=0.4))
    np.testing.assert_allclose(a, [1.0, 1.0, 1.0, 0.75, 0.5, 0.25, 0.0, 0.0], atol=1e-6)
    hard = np.asarray(ramp(s, T=0.1, LB=0.1, UB=0.1))
    np.testing.assert_allclose(hard, [1, 1, 1, 1, 0.5, 0, 0, 0])
    with pytest.raises(po.MaskError):
        ramp(s, T=0.5, LB=0.0, UB=0.2)
    assert parse_ramp("0.1,-0.1,0.4") == (0.1, -0.1, 0.4)
    for bad in ("0.1,0.2", "0.1,0.3,0.2", "2,0,3", "a,b,c"):
        with pytest.raises(po.MaskError):
            parse_ramp(bad)


def test_vdvi_alpha_drops_green_keeps_grey():
    img = np.zeros((1, 2, 2, 3), np.float32)
    img[0, 0, 0] = [0.1, 0.7, 0.1]  # leaf
    img[0, 1, 1] = [0.5, 0.5, 0.5]  # grey target
    img[0, 0, 1] = [0.6, 0.3, 0.2]  # brownish
    img[0, 1, 0] = [0.5, 0.5, 0.5]
    a = np.asarray(vdvi_alpha(img, 0.1, 0.05, 0.15))
    assert a[0, 0, 0] == 0.0 and a[0, 1, 1] == 1.0 and a[0, 0, 1] == 1.0


def test_depth_masks_mark_near_pixels():
    d = np.array([[[2.0, 2.0, 10.0], [10.0, np.inf, 6.0]]])
    s = np.asarray(depth_score(d))
    np.testing.assert_allclose(s[0, 0], [1.0, 1.0, -1.0])
    np.testing.assert_allclose(s[0, 1], [-1.0, -1.0, 0.0])
    a = np.asarray(depth_alpha(d, 0.5, 0.4, 0.6))
    np.testing.assert_allclose(a[0], [[0, 0, 1], [1, 1, 1]])
