"""Parameter sweeps spread over every available JAX device.

A sweep is a function of one parameter set applied to a batch of them (scenes, densities, candidates). The
batch is padded to a multiple of the device count, split along its leading axis over a 1-D device mesh with
`jax.shard_map`, and each device maps the function over its share with `lax.map` (one item at a time, so
memory stays that of one item per device). On a machine with one device this is a plain `lax.map`.
Results are identical whatever the number of devices: each item is computed by the same program.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

__all__ = ["sharded_map", "sweep_devices"]

_AXIS = "sweep"


def sweep_devices(devices: Sequence[jax.Device] | None = None) -> list[jax.Device]:
    """The devices a sweep uses: the given ones, or all devices of the default backend."""
    return list(devices) if devices is not None else list(jax.devices())


def sharded_map(
    fn: Callable,
    inputs,
    *,
    devices: Sequence[jax.Device] | None = None,
    batch_size: int | None = None,
):
    """Apply `fn` to every item of `inputs` (a pytree whose leaves share a leading axis B), over all devices.

    Args:
        fn: a jit-able function of one item (the pytree with the leading axis removed).
        inputs: the batch.
        devices: the devices to spread over (default: all of the default backend).
        batch_size: items each device evaluates at once with `vmap` inside its `lax.map` (default 1).

    Returns:
        `fn`'s outputs stacked along a leading axis of length B, as numpy-convertible jax arrays.
    """
    leaves = jax.tree_util.tree_leaves(inputs)
    if not leaves:
        raise ValueError("sharded_map needs at least one input array")
    b = int(np.shape(leaves[0])[0])
    if any(int(np.shape(x)[0]) != b for x in leaves):
        raise ValueError(f"all inputs need the same leading (batch) size, got {[np.shape(x)[0] for x in leaves]}")
    if b == 0:
        raise ValueError("sharded_map got an empty batch")
    devs = sweep_devices(devices)
    n = len(devs)
    per = batch_size or 1
    pad = (-b) % (n * per)
    padded = jax.tree.map(lambda x: jnp.concatenate([jnp.asarray(x), jnp.repeat(jnp.asarray(x)[-1:], pad, 0)])
                          if pad else jnp.asarray(x), inputs)

    def local(chunk):
        if per == 1:
            return jax.lax.map(fn, chunk)
        grouped = jax.tree.map(lambda x: x.reshape((-1, per) + x.shape[1:]), chunk)
        out = jax.lax.map(jax.vmap(fn), grouped)
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), out)

    if n == 1:
        out = jax.jit(local)(padded)
    else:
        mesh = jax.sharding.Mesh(np.array(devs), (_AXIS,))
        spec = PartitionSpec(_AXIS)
        padded = jax.device_put(padded, NamedSharding(mesh, spec))
        # Items are independent: no collective runs, so the varying-axes check (which rejects scans whose carry
        # starts replicated) is not needed.
        out = jax.jit(jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False))(padded)
    return jax.tree.map(lambda x: x[:b], out)
