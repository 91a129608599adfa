"""Sweeps spread over several devices give the single-device results (run with 4 host CPU devices)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

from peeropt._sweeps import sharded_map

SCRIPT = textwrap.dedent(
    """
    import os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    os.environ["JAX_PLATFORMS"] = "cpu"
    import jax, jax.numpy as jnp, numpy as np
    import peeropt as po
    from peeropt._sweeps import sharded_map
    from peeropt._scenes.synthetic import plane_recording

    assert len(jax.devices()) == 4, jax.devices()
    rec, _ = plane_recording(width=40, height=24, samples=4, aperture=0.2)
    images, cams, view = jnp.asarray(rec.images), rec.cameras(), rec.camera(2)

    def focus_score(d):
        out = po.integrate_arrays(images, cams, view, po.Plane.at_distance(d))
        g = out.image[..., 0]
        return jnp.stack([jnp.mean(g), jnp.mean(jnp.abs(jnp.diff(g, axis=1)))])

    dists = jnp.linspace(2.0, 8.0, 7)  # not a multiple of 4: padding must not leak into the result
    many = np.asarray(sharded_map(focus_score, dists))
    one = np.asarray(sharded_map(focus_score, dists, devices=jax.devices()[:1]))
    loop = np.stack([np.asarray(focus_score(d)) for d in dists])
    assert many.shape == (7, 2)
    np.testing.assert_array_equal(many, one)
    np.testing.assert_allclose(many, loop, rtol=1e-6, atol=1e-7)
    print("OK", many[:, 1].argmax())
    """
)


def test_sweep_over_four_host_devices_equals_one_device():
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("OK")


def test_sharded_map_single_device_batches_and_errors():
    f = lambda x: {"sq": x["a"] ** 2, "sum": x["a"] + x["b"]}
    inputs = {"a": jnp.arange(5.0), "b": jnp.ones(5)}
    out = sharded_map(f, inputs, batch_size=2)
    np.testing.assert_allclose(np.asarray(out["sq"]), np.arange(5.0) ** 2)
    np.testing.assert_allclose(np.asarray(out["sum"]), np.arange(5.0) + 1)
    with pytest.raises(ValueError, match="same leading"):
        sharded_map(f, {"a": jnp.arange(5.0), "b": jnp.ones(4)})
    with pytest.raises(ValueError, match="empty"):
        sharded_map(f, {"a": jnp.zeros(0), "b": jnp.zeros(0)})
