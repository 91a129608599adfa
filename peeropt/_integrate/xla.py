"""The integrator's inner loop: per-image projections and bilinear taps, fused into one pass per image.

Two ways to find where an output pixel lands in image i, both exact for their surfaces:

- planar surfaces: a homography per image, `(x, y, z) = H_i (u, v, 1)`, computed once per image on the
  host-independent side (traced, so it stays differentiable); no per-pixel 3D points are read;
- any surface: the view-frame points `X` where the view's rays meet it, and a 3 x 4 projection per image,
  `(x, y, z) = A_i (X, 1)` with z the depth in camera i (the intrinsics' last row is (0, 0, 1)).

Pixels of uint8 images with at most 4 channels are packed into one int32, so one gather fetches a whole pixel
(4 gathers per output pixel and image instead of 4 C); they stay integers until the bilinear blend. The loop
over images is a `lax.fori_loop` whose body handles `chunk` images and adds them to the (Hv, Wv) accumulators,
so XLA fuses projection, taps, blend and accumulation into one kernel and never materialises per-image
intermediates (memory stays at the images plus a few output-sized arrays).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from .._geometry.cameras import MIN_DEPTH, Camera, matmul

__all__ = ["packable", "pack_pixels", "plane_maps", "point_maps", "accumulate"]


def packable(images) -> bool:
    """Whether `images` (N, H, W, C) can be packed one pixel per int32 (uint8 with at most 4 channels)."""
    return images.dtype == jnp.uint8 and images.shape[-1] <= 4


def pack_pixels(images):
    """(N, H, W, C) uint8 -> (N, H * W) int32 with channel c in bits 8c .. 8c + 7."""
    n, h, w, c = images.shape
    x = images.astype(jnp.uint32)
    packed = x[..., 0]
    for k in range(1, c):
        packed = packed | (x[..., k] << (8 * k))
    return lax.bitcast_convert_type(packed, jnp.int32).reshape(n, h * w)


_mm = matmul  # full float32 products on every backend (see `cameras.HIGHEST`)


def _camera_matrices(cameras: Camera, dtype):
    intr = cameras.intrinsics
    n = cameras.T_world_camera.translation.shape[0]
    fx, fy, cx, cy = (jnp.broadcast_to(jnp.asarray(a, dtype), (n,)) for a in (intr.fx, intr.fy, intr.cx, intr.cy))
    z, o = jnp.zeros_like(fx), jnp.ones_like(fx)
    K = jnp.stack([jnp.stack([fx, z, cx], -1), jnp.stack([z, fy, cy], -1), jnp.stack([z, z, o], -1)], -2)
    return K, cameras.T_world_camera.rotation.astype(dtype), cameras.T_world_camera.translation.astype(dtype)


def point_maps(cameras: Camera, view: Camera, dtype):
    """(N, 3, 4) maps from view-frame points (X, 1) to image i's homogeneous pixels (x, y, depth)."""
    K, R, t = _camera_matrices(cameras, dtype)
    Rv = view.T_world_camera.rotation.astype(dtype)
    cv = view.T_world_camera.translation.astype(dtype)
    # X_i = R_i^T (R_v X_view + c_v - c_i)
    Rt = jnp.swapaxes(R, -1, -2)
    M = jnp.concatenate([_mm(Rt, Rv), _mm(Rt, (jnp.broadcast_to(cv, t.shape) - t)[..., None])], axis=-1)
    return _mm(K, M)


def plane_maps(cameras: Camera, view: Camera, normal_view, offset_view, dtype):
    """(N, 4, 3) rows (x, y, z, front) acting on view pixels (u, v, 1) for the view-frame plane n . X = d.

    (x / z, y / z) is the pixel of image i; `front . (u, v, 1) > 0` says the point lies more than MIN_DEPTH in
    front of camera i, for pixels whose ray meets the plane in front of the view (t = d / (n . r) > 0).
    """
    Kv = view.intrinsics.matrix().astype(dtype)
    Kv_inv = jnp.linalg.inv(Kv)
    A = point_maps(cameras, view, dtype)  # (N, 3, 4)
    n = normal_view.astype(dtype)
    d = jnp.asarray(offset_view, dtype)
    # On the plane X = t r with n . X = d, so (X, 1) = [I; n^T / d] X and X = t K_v^-1 (u, v, 1).
    lift = jnp.concatenate([jnp.eye(3, dtype=dtype), (n / d)[None, :]], axis=0)  # (4, 3)
    H = _mm(_mm(A, lift), Kv_inv)  # (N, 3, 3); depth_i = t * (H[2] . p)
    # depth_i > MIN_DEPTH  <=>  H[2] . p > MIN_DEPTH / t = MIN_DEPTH (n . K_v^-1 p) / d, linear in p.
    front = H[:, 2, :] - MIN_DEPTH * _mm((n / d)[None, :], Kv_inv)  # (N, 3) - (1, 3)
    return jnp.concatenate([H, front[:, None, :]], axis=1)


def _blend(a, b, c, d, fu, fv):
    top = a + fu * (b - a)
    bottom = c + fu * (d - c)
    return top + fv * (bottom - top)


def _pairs(flat, start):
    """flat[start], flat[start + 1] for every element of `start`: shape start.shape + (2,)."""
    dims = lax.GatherDimensionNumbers(offset_dims=(start.ndim,), collapsed_slice_dims=(), start_index_map=(0,))
    return lax.gather(flat, start[..., None], dims, slice_sizes=(2,), mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS)


def _taps(src, packed_channels, u, v, inside, width, height, alpha, dtype):
    """Bilinear taps of one image at (u, v) (arrays of one shape); zero where not `inside`.

    src: (H * W,) int32 packed pixels (`packed_channels` = C) or (H * W, C) values (`packed_channels` = 0).
    Returns (tuple of C value arrays, weight array).
    """
    # Double where: keep the taps (and gradients) finite for pixels that sample nothing.
    u = jnp.where(inside, u, 0.0)
    v = jnp.where(inside, v, 0.0)
    u0 = jnp.clip(jnp.floor(u), 0, width - 2)
    v0 = jnp.clip(jnp.floor(v), 0, height - 2)
    fu = u - u0
    fv = v - v0
    i00 = v0.astype(jnp.int32) * width + u0.astype(jnp.int32)
    idx = (i00, i00 + 1, i00 + width, i00 + width + 1)
    if packed_channels:
        # Two gathers of horizontal pixel pairs (in bounds: u0 <= W - 2, v0 <= H - 2), not four of pixels.
        top, bottom = (_pairs(src, i) for i in (i00, i00 + width))
        g = [top[..., 0], top[..., 1], bottom[..., 0], bottom[..., 1]]
        chans = [[(lax.shift_right_logical(t, jnp.int32(8 * k)) & 255).astype(dtype) for t in g]
                 for k in range(packed_channels)]
    else:
        g = [src[i].astype(dtype) for i in idx]
        chans = [[t[..., k] for t in g] for k in range(src.shape[-1])]
    m = inside.astype(dtype)
    if alpha is None:
        values = tuple(_blend(*c, fu, fv) * m for c in chans)
        return values, m
    a = [alpha[i].astype(dtype) for i in idx]
    values = tuple(_blend(*[t * s for t, s in zip(c, a)], fu, fv) * m for c in chans)
    return values, _blend(*a, fu, fv) * m


def _project(row, coords):
    """row . (coords, 1) for a row of len(coords) + 1 coefficients."""
    out = row[-1]
    for k, q in enumerate(coords):
        out = out + row[k] * q
    return out


def sample_image(src_i, packed_channels, M, coords, hit, width, height, alpha_i, dtype, planar):
    """Bilinear samples of one image through its map `M` at the output pixels' `coords` where `hit` holds:
    (tuple of C alpha-weighted values, weight, inside), each shaped like `hit`; `inside` says where the point
    lies in front of the camera and inside its pixel hull.

    M: a (4, 3) plane map acting on (u, v) pixel grids (`planar`) or a (3, 4) point map on (X, Y, Z) points.
    """
    x, y, z = (_project(M[r], coords) for r in range(3))
    front = _project(M[3], coords) > 0 if planar else z > MIN_DEPTH
    ok = hit & front
    # Double where: finite division (and gradient) where the point is behind the camera.
    rz = 1.0 / jnp.where(ok, z, 1.0)
    u, v = x * rz, y * rz
    inside = ok & (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
    values, weight = _taps(src_i, packed_channels, u, v, inside, width, height, alpha_i, dtype)
    return values, weight, inside


def accumulate(src, packed_channels, maps, coords, hit, width, height, alpha, chunk, dtype, planar):
    """Sum over images of (alpha-weighted) bilinear samples: (tuple of C sums, weight sum), shaped like `hit`.

    Args:
        src: (N, H * W) packed pixels or (N, H * W, C) values.
        maps: (N, 4, 3) plane maps (`planar`) or (N, 3, 4) point maps.
        coords: per-output-pixel coordinates: (u, v) pixel grids (planar) or the view-frame (X, Y, Z) points.
        hit: bool mask of output pixels whose ray meets the surface in front of the view.
        alpha: (N, H * W) or None.
        chunk: images per loop step (static); their samples are fused into one pass.
    """
    n = src.shape[0]
    channels = packed_channels or src.shape[-1]
    steps = -(-n // chunk)

    def one(i):
        ic = jnp.minimum(i, n - 1)  # padding steps re-read the last image and count for nothing
        values, weight, _ = sample_image(src[ic], packed_channels, maps[ic], coords, hit & (i < n), width, height,
                                         None if alpha is None else alpha[ic], dtype, planar)
        return values, weight

    init = tuple(jnp.zeros(hit.shape, dtype) for _ in range(channels + 1))
    if chunk >= n:
        # All images in one step: a single reduction over the image axis, which XLA can fuse on a GPU.
        vals, wt = jax.vmap(one)(jnp.arange(n))
        return tuple(jnp.sum(v, axis=0) for v in vals), jnp.sum(wt, axis=0)

    @jax.checkpoint
    def body(s, carry):
        total = None
        for k in range(chunk):
            vals, wt = one(s * chunk + k)
            cur = vals + (wt,)
            total = cur if total is None else tuple(a + b for a, b in zip(total, cur))
        return tuple(a + b for a, b in zip(carry, total))

    out = lax.fori_loop(0, steps, body, init)
    return out[:-1], out[-1]


def plane_maps_np(K, R, t, Kv, Rv, cv, n, d):
    """`plane_maps` in float64 numpy: K, R (N, 3, 3), t (N, 3) of the images; Kv, Rv, cv of the view; the
    view-frame plane n . X = d."""
    import numpy as np

    A, Kv_inv = plane_map_parts(K, R, t, Kv, Rv, cv)
    lift = np.concatenate([np.eye(3), (n / d)[None, :]], axis=0)
    H = A @ lift @ Kv_inv
    front = H[:, 2, :] - MIN_DEPTH * (n / d) @ Kv_inv
    return np.concatenate([H, front[:, None, :]], axis=1)


def pinhole_np(fx, fy, cx, cy):
    """(N, 3, 3) float64 pinhole matrices of per-image intrinsics (each (N,)), for the host-side maps."""
    import numpy as np

    fx = np.asarray(fx, np.float64)
    K = np.zeros(fx.shape + (3, 3))
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = fx, fy, cx, cy, 1.0
    return K


def plane_map_parts(K, R, t, Kv, Rv, cv):
    """(A (N, 3, 4), Kv^-1) in float64: the part of `plane_maps_np` that does not depend on the plane
    (`plane_maps_np` = A @ lift @ Kv^-1), which `is_shift` reuses to test any number of planes with a few array
    operations."""
    import numpy as np

    Rt = np.swapaxes(R, -1, -2)
    A = K @ np.concatenate([Rt @ Rv, Rt @ (cv - t)[..., None]], axis=-1)
    return A, np.linalg.inv(Kv)


def is_shift(setup, normals, offsets, view_width: int, view_height: int, tol_px: float = 1e-4) -> bool:
    """Whether the plane maps of view-frame planes n . X = d (`normals` (L, 3), `offsets` (L,), float64) are
    pure translations of the view's pixel grid for every image of `setup` (`plane_map_parts`): every image pixel is
    (u + tx, v + ty) to within `tol_px` at the view's corners, edge midpoints and centre, and those view pixels
    are in front of every camera. The maps' rows applied to the test pixels are those of `plane_maps_np`."""
    import numpy as np

    A, Kv_inv = setup
    us, vs = np.meshgrid([0.0, (view_width - 1) / 2, view_width - 1.0], [0.0, (view_height - 1) / 2,
                                                                           view_height - 1.0])
    p = np.stack([us.ravel(), vs.ravel(), np.ones(us.size)], 0)  # (3, 9)
    nd = np.asarray(normals, np.float64) / np.asarray(offsets, np.float64)[:, None]  # (L, 3)
    rays = Kv_inv @ p  # (3, 9)
    lifted = np.concatenate([np.broadcast_to(rays, (len(nd),) + rays.shape), (nd @ rays)[:, None]], axis=1)
    last = np.concatenate([np.broadcast_to(Kv_inv[:, 2], nd.shape), nd @ Kv_inv[:, 2:]], axis=1)  # (L, 4)
    # One product for every image, plane and test pixel: (N * 3, 4) @ (4, L * 10), the tenth column being the
    # maps' last column (their translation).
    cols = np.concatenate([lifted, last[:, :, None]], axis=2)  # (L, 4, 10)
    q = (A.reshape(-1, 4) @ cols.transpose(1, 0, 2).reshape(4, -1)).reshape(len(A), 3, len(nd), 10)
    x, y, z = q[:, 0, :, :9], q[:, 1, :, :9], q[:, 2, :, :9]  # (N, L, 9)
    front = z - MIN_DEPTH * (nd @ rays)[None]
    if not np.all(front > 0) or not np.all(z > 0):
        return False
    tx, ty = q[:, 0, :, 9:] / q[:, 2, :, 9:], q[:, 1, :, 9:] / q[:, 2, :, 9:]
    err = max(np.abs(x / z - p[0] - tx).max(), np.abs(y / z - p[1] - ty).max())
    return bool(np.isfinite(err) and err <= tol_px)


def _unpack(t, packed_channels, dtype):
    if packed_channels:
        return [(lax.shift_right_logical(t, jnp.int32(8 * k)) & 255).astype(dtype) for k in range(packed_channels)]
    return [t[..., k].astype(dtype) for k in range(t.shape[-1])]


def accumulate_shift(src, packed_channels, maps, hit, width, height, alpha, dtype):
    """`accumulate` for maps that are pure translations (see `is_shift`): no gathers.

    Each image is blended once at its constant sub-pixel offset with static slices (vectorised), and added into
    a padded accumulator at its integer offset, so the work per image is a few passes over its pixels.
    """
    n = src.shape[0]
    hv, wv = hit.shape
    channels = packed_channels or src.shape[-1]
    pad_r, pad_c = height, width
    size = (2 * height + hv, 2 * width + wv)

    def one(i, carry):
        M = maps[i]
        tx, ty = M[0, 2] / M[2, 2], M[1, 2] / M[2, 2]
        fx, fy = jnp.floor(tx), jnp.floor(ty)
        fu, fv = tx - fx, ty - fy
        ox = jnp.clip(fx, -wv, width).astype(jnp.int32)
        oy = jnp.clip(fy, -hv, height).astype(jnp.int32)
        overlap = (fx > -wv) & (fx < width) & (fy > -hv) & (fy < height)
        img = src[i].reshape((height, width) + src.shape[2:])
        # Valid image samples x + fu in [0, W - 1]: columns 0 .. W - 2, and W - 1 only when fu == 0 (that tap
        # then has weight 1; its right neighbour, outside the image, weight 0), likewise for rows.
        col = jnp.arange(width)
        row = jnp.arange(height)
        col_ok = (col < width - 1) | (fu == 0)
        row_ok = (row < height - 1) | (fv == 0)
        m = (row_ok[:, None] & col_ok[None, :] & overlap).astype(dtype)

        def taps(x):
            # (H, W) neighbours right, below and below-right; zero beyond the last row and column.
            right = jnp.concatenate([x[:, 1:], jnp.zeros_like(x[:, :1])], axis=1)
            below = jnp.concatenate([x[1:], jnp.zeros_like(x[:1])], axis=0)
            below_right = jnp.concatenate([right[1:], jnp.zeros_like(right[:1])], axis=0)
            return x, right, below, below_right

        g = [_unpack(t, packed_channels, dtype) for t in taps(img)]  # 4 taps x C channels
        if alpha is None:
            vals = [_blend(*[g[k][c] for k in range(4)], fu, fv) * m for c in range(channels)]
            wt = m
        else:
            a = [t.astype(dtype) for t in taps(alpha[i].reshape(height, width))]
            vals = [_blend(*[g[k][c] * a[k] for k in range(4)], fu, fv) * m for c in range(channels)]
            wt = _blend(*a, fu, fv) * m
        start_r, start_c = pad_r - oy, pad_c - ox
        out = []
        for acc, x in zip(carry, vals + [wt]):
            cur = lax.dynamic_slice(acc, (start_r, start_c), (height, width))
            out.append(lax.dynamic_update_slice(acc, cur + x, (start_r, start_c)))
        return tuple(out)

    init = tuple(jnp.zeros(size, dtype) for _ in range(channels + 1))
    out = lax.fori_loop(0, n, jax.checkpoint(one), init)
    hm = hit.astype(dtype)
    crop = [o[pad_r:pad_r + hv, pad_c:pad_c + wv] * hm for o in out]
    return tuple(crop[:-1]), crop[-1]
