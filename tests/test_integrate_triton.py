"""The GPU kernel written in Triton (`_integrate.triton_kernel`): the same sums as the Pallas form it replaces.

On a CPU with triton installed the kernel runs under Triton's interpreter (numpy arrays in place of device
tensors) against the Pallas kernel's interpreter; on a GPU with jax-triton, through `integrate` and directly.
Asymmetric sizes throughout (images 27 x 20, views 23 x 14) so that a swapped axis or stride shows.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ON_GPU = jax.default_backend() == "gpu"
if not ON_GPU:
    # The interpreter must be chosen before triton is first imported (its own helpers are jitted on import).
    os.environ.setdefault("TRITON_INTERPRET", "1")

import peeropt as po  # noqa: E402
from peeropt._integrate import api as _integrate  # noqa: E402
from peeropt._integrate import pallas as _pallas  # noqa: E402
from peeropt._integrate import triton_kernel as _triton  # noqa: E402
from peeropt._integrate import xla as _kernels  # noqa: E402

HAS_TRITON = importlib.util.find_spec("triton") is not None
HAS_JAX_TRITON = importlib.util.find_spec("jax_triton") is not None
H, W = 20, 27
N = 5

needs_interpreter = pytest.mark.skipif(ON_GPU or not HAS_TRITON or os.environ.get("TRITON_INTERPRET") != "1",
                                       reason="Triton's interpreter runs on a CPU with triton installed")
needs_gpu = pytest.mark.skipif(not (ON_GPU and HAS_TRITON and HAS_JAX_TRITON),
                               reason="needs a GPU with triton and jax-triton")


class _HostTensor:
    """A numpy array as Triton's interpreter takes a tensor: host memory is the "device" memory, so the copies
    it makes to and from the host are the array itself."""

    def __init__(self, a):
        self.a = np.ascontiguousarray(a)
        self.dtype = self.a.dtype

    def data_ptr(self):
        return self.a.ctypes.data

    def untyped_storage(self):
        return self

    def cpu(self):
        return self

    def new_empty(self, *args, **kwargs):
        return self

    def set_(self, *args, **kwargs):
        return self

    def copy_(self, other):
        return self

    def storage_offset(self):
        return 0

    def size(self):
        return self.a.shape

    def stride(self):
        return tuple(s // self.a.itemsize for s in self.a.strides)


def _interpreted(src, maps, hit, channels, view_width, view_height, shift, tile=(8, 16), bitcast=False,
                 tile_test=False):
    """(tuple of sums, weight) as `pallas.plane_sums` returns them, from the Triton kernel under the interpreter."""
    maps4 = maps if maps.ndim == 4 else maps[None]
    hit3 = hit if hit.ndim == 3 else hit[None]
    k = maps4.shape[0]
    out = np.zeros((channels + 1, k, view_height, view_width), np.float32)
    grid = (k, -(-view_height // tile[0]), -(-view_width // tile[1]))
    _triton.kernel()[grid](_HostTensor(np.asarray(src).reshape(-1)),
                           _HostTensor(np.asarray(maps4, np.float32).reshape(-1)),
                           _HostTensor(np.asarray(hit3).reshape(-1).astype(np.int32)), int(src.shape[0]), W, H,
                           view_width, view_height, k, _HostTensor(out), CHANNELS=channels, TH=tile[0], TW=tile[1],
                           SHIFT=shift, BITCAST=bitcast, TILE_TEST=tile_test)
    if maps.ndim == 3:
        out = out[:, 0]
    return tuple(out[:channels]), out[channels]


def _recording(channels: int, parallel: bool, seed: int):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, size=(N, H, W, channels), dtype=np.uint8)
    if parallel:
        R = np.stack([np.eye(3)] * N)
    else:
        R = np.stack([np.asarray(po.rotation_xyz(*(rng.normal(size=3) * 0.03))) for _ in range(N)])
    t = np.stack([np.array([0.037 * i - 0.1, 0.011 * i - 0.02, 0.0 if parallel else 0.01 * i]) for i in range(N)])
    return po.Recording(images=images, rotation=R, translation=t, fx=30.0, fy=31.0, cx=13.0, cy=9.5)


def _maps(rec, view, planes):
    src, packed, cams = _integrate._device_arrays(rec)
    maps = [_kernels.plane_maps(cams, view, *_integrate._view_plane(p, view, jnp.float32), jnp.float32)
            for p in planes]
    hits = [_integrate._view_points(p, view, jnp.float32)[1] for p in planes]
    if len(planes) == 1:
        return src, packed, maps[0], hits[0]
    return src, packed, jnp.stack(maps), jnp.stack(hits)


def _assert_same(got, ref, samples: int):
    # Equal coverage; sums of `samples` values of 0..255 equal to float32 rounding (the interpreter's numpy
    # arithmetic need not contract the blend's multiply-adds as the compiled kernels do).
    np.testing.assert_array_equal(np.asarray(got[1]), np.asarray(ref[1]))
    assert float(np.asarray(ref[1]).sum()) > 0
    for a, b in zip(got[0], ref[0]):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=2e-4 * samples)


def _cases():
    """(label, recording, view, planes, shift) for the general form on turned cameras and both forms on
    parallel ones (single planes and 3-layer stacks)."""
    turned_view = po.view_camera(po.Pose(po.rotation_xyz(0.02, -0.03, 0.01), jnp.array([0.1, -0.05, 0.0])), 23, 14,
                                 fov_deg=55.0)
    out = []
    for channels in (1, 3, 4):
        rec = _recording(channels, parallel=False, seed=channels)
        out.append((f"general c={channels}", rec, turned_view, [po.Plane.at_distance(3.0, 0.1, -0.05)], False))
    for channels in (1, 3):
        rec = _recording(channels, parallel=True, seed=10 + channels)
        view = _integrate.resolve_view(rec, 2)
        stack = [po.Plane.at_distance(d) for d in (0.7, 2.0, 5.0)]
        out += [(f"shift c={channels}", rec, view, stack[1:2], True),
                (f"shift stack c={channels}", rec, view, stack, True),
                (f"general stack c={channels}", rec, view, stack, False)]
    return out


@needs_interpreter
@pytest.mark.parametrize("case", _cases(), ids=lambda c: c[0])
def test_interpreted_triton_kernel_equals_the_pallas_kernel(case):
    _, rec, view, planes, shift = case
    src, packed, maps, hit = _maps(rec, view, planes)
    vw, vh = view.intrinsics.width, view.intrinsics.height
    ref = _pallas.plane_sums(src, maps, hit, channels=packed, width=W, height=H, view_width=vw, view_height=vh,
                             tile=(8, 16), shift=shift, interpret=True)
    # Tiles that do not divide the view (23 x 14 or 27 x 20): the edge programs are masked. A second tile shape for
    # the general 3-channel case only (the interpreter is slow).
    tiles = ((8, 16), (4, 32)) if case[0] == "general c=3" else ((8, 16),)
    for tile in tiles:
        got = _interpreted(src, maps, hit, packed, vw, vh, shift, tile)
        _assert_same(got, ref, N)
    # Bytes to floats by their bits, and (shift form) one inside test per tile: the same sums, bit for bit.
    # (Two cases only: the interpreter is slow; the GPU test runs every variant on every case.)
    variants = {"general c=3": [dict(bitcast=True)],
                "shift stack c=3": [dict(bitcast=True, tile_test=True)]}.get(case[0], [])
    for kw in variants:
        other = _interpreted(src, maps, hit, packed, vw, vh, shift, tile, **kw)
        for a, b in zip(other[0] + (other[1],), got[0] + (got[1],)):
            np.testing.assert_array_equal(a, b, err_msg=str(kw))


def _shift_maps(offsets):
    """(N, 4, 3) plane maps of pure translations by `offsets` (N, 2) pixels (rows x, y, z, front)."""
    m = np.zeros((len(offsets), 4, 3), np.float32)
    m[:, 0, 0] = m[:, 1, 1] = m[:, 2, 2] = m[:, 3, 2] = 1.0
    m[:, 0, 2], m[:, 1, 2] = np.asarray(offsets, np.float32).T
    return jnp.asarray(m)


# Whole-pixel offsets (0 included: the last column and row are then valid with a zero-weight tap), fractional
# ones, and offsets that leave the image.
OFFSETS = [(0.0, 0.0), (2.0, -3.0), (0.25, 0.5), (-1.75, 1.0), (3.0, 0.4), (-30.0, 2.0)]


@needs_interpreter
def test_interpreted_shift_form_at_whole_and_fractional_offsets_equals_the_xla_shift_sampler():
    rng = np.random.default_rng(7)
    src = jnp.asarray(rng.integers(0, 2**31 - 1, size=(len(OFFSETS), H * W), dtype=np.int64).astype(np.int32))
    maps = _shift_maps(OFFSETS)
    hit = jnp.asarray(rng.random((H, W)) > 0.1)
    ref = _kernels.accumulate_shift(src, 3, maps, hit, W, H, None, jnp.float32)
    got = _interpreted(src, maps, hit, 3, W, H, True)
    _assert_same(got, ref, len(OFFSETS))
    # With every pixel seen, tiles wholly inside the shifted image take the whole-tile path: the same sums.
    everywhere = jnp.ones((H, W), bool)
    for tile in ((8, 16), (4, 4)):
        plain = _interpreted(src, maps, everywhere, 3, W, H, True, tile)
        tested = _interpreted(src, maps, everywhere, 3, W, H, True, tile, tile_test=True)
        for a, b in zip(tested[0] + (tested[1],), plain[0] + (plain[1],)):
            np.testing.assert_array_equal(a, b)
    # Offset 0 covers every pixel where the view hits, the last column and row included.
    one = _interpreted(src[:1], maps[:1], hit, 3, W, H, True)
    np.testing.assert_array_equal(one[1], np.asarray(hit, np.float32))


_COMPILE = """
import sys
from triton.backends.compiler import GPUTarget
from triton.compiler import ASTSource, compile
from peeropt._integrate.triton_source import SIGNATURE, plane_sums_kernel
for channels in (1, 2, 3, 4):
    for shift in (False, True):
        for bitcast in (False, True) if channels in (1, 3) else (False,):
            src = ASTSource(fn=plane_sums_kernel, signature=SIGNATURE, constexprs={
                "CHANNELS": channels, "TH": 16, "TW": 32, "SHIFT": shift, "BITCAST": bitcast, "TILE_TEST": shift})
            out = compile(src, target=GPUTarget("cuda", 90, 32), options={"num_warps": 4, "num_stages": 3})
            assert out.asm["cubin"], (channels, shift, bitcast)
            print(channels, shift, bitcast, out.asm["ptx"].count("cvt.rn.f32"), out.asm["ptx"].count("ld.global"))
"""


@pytest.mark.skipif(not HAS_TRITON or ON_GPU, reason="compiles with triton's own compiler, on a CPU")
def test_the_kernel_compiles_for_an_h100_without_a_gpu(tmp_path):
    """The interpreter runs the kernel's Python, not Triton's compiler: this compiles every form (1-4 channels,
    general and shift, bytes converted or bitcast) to an sm_90 cubin (Triton's bundled ptxas, no GPU needed), in a
    process without the interpreter, so type and lowering errors show before a GPU run."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    env.update(TRITON_CACHE_DIR=str(tmp_path), TRITON_DEFAULT_FP_FUSION="1",
               PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[1]), env.get("PYTHONPATH", "")]))
    run = subprocess.run([sys.executable, "-c", _COMPILE], env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    rows = [x.split() for x in run.stdout.split("\n") if x]
    assert len(rows) == 12
    # Each image's four taps per pixel are gathers from global memory (and the map's scalars loads too) ...
    assert all(int(r[-1]) >= 4 for r in rows)
    # ... and with bitcast bytes no tap is converted: fewer conversions to float than with them converted.
    convert = {(r[0], r[1]): int(r[3]) for r in rows if r[2] == "False"}
    assert all(int(r[3]) < convert[(r[0], r[1])] for r in rows if r[2] == "True")


@needs_gpu
@pytest.mark.parametrize("case", _cases(), ids=lambda c: c[0])
def test_triton_kernel_equals_the_pallas_kernel_on_the_gpu(case):
    _, rec, view, planes, shift = case
    src, packed, maps, hit = _maps(rec, view, planes)
    kw = dict(channels=packed, width=W, height=H, view_width=view.intrinsics.width,
              view_height=view.intrinsics.height, shift=shift)
    ref = _pallas.plane_sums(src, maps, hit, tile=(8, 16), **kw)
    for tile, warps in (((16, 32), 4), ((8, 16), 2), ((4, 32), 8)):
        got = _triton.plane_sums(src, maps, hit, tile=tile, num_warps=warps, **kw)
        _assert_same(got, ref, N)
        # The bitcast bytes and (shift form) the whole-tile test give the same sums bit for bit.
        for extra in (dict(bitcast_bytes=True), dict(tile_test=True), dict(bitcast_bytes=True, tile_test=True)):
            other = _triton.plane_sums(src, maps, hit, tile=tile, num_warps=warps, **extra, **kw)
            for a, b in zip(other[0] + (other[1],), got[0] + (got[1],)):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=str(extra))


@needs_gpu
def test_integrate_on_the_gpu_takes_the_triton_kernel_and_matches_the_xla_path(monkeypatch):
    monkeypatch.setenv(_triton.ENV, "triton")
    calls = []
    real = _triton.plane_sums
    monkeypatch.setattr(_triton, "plane_sums", lambda *a, **k: calls.append(1) or real(*a, **k))
    rec = _recording(3, parallel=False, seed=5)
    view = po.view_camera(po.Pose(po.rotation_xyz(0.01, 0.02, 0.0), jnp.array([0.05, 0.0, 0.0])), 25, 17,
                          fov_deg=50.0)
    plane = po.Plane.at_distance(2.5)
    src, packed, cams = _integrate._device_arrays(rec)
    out = _integrate._integrate_core(src, packed, W, H, cams, view, plane, None, 4, "pallas")
    assert calls, "integrate's GPU kernel path did not call the Triton kernel"
    ref = po.integrate(rec, plane, view, method="plane")
    same = np.asarray(out.weight) == np.asarray(ref.weight)
    assert same.mean() > 0.95
    assert np.abs(np.asarray(out.image) - np.asarray(ref.image))[same].max() < 2e-2


def test_kernel_choice_follows_the_environment(monkeypatch):
    monkeypatch.setenv(_triton.ENV, "pallas")
    assert not _triton.available()
    monkeypatch.setenv(_triton.ENV, "cuda")
    with pytest.raises(ValueError, match="'pallas' or 'triton'"):
        _triton.available()
    monkeypatch.setenv(_triton.ENV, "triton")
    if not ON_GPU:
        assert not _triton.available()  # the kernel runs on a GPU only
    monkeypatch.delenv(_triton.ENV)
    assert _triton.available() == (ON_GPU and _triton.DEFAULT == "triton" and _triton._modules() is not None)


@pytest.mark.skipif(HAS_TRITON, reason="triton is installed here")
def test_without_triton_the_kernel_says_what_it_needs():
    assert _triton.kernel() is None
    src = jnp.zeros((2, 6), jnp.int32)
    with pytest.raises(RuntimeError, match="jax-triton"):
        _triton.plane_sums(src, jnp.zeros((2, 4, 3)), jnp.ones((2, 3), bool), channels=1, width=3, height=2,
                           view_width=3, view_height=2)
