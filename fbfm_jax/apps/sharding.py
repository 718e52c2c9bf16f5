"""Episode batches sharded over every visible device (one host or several).

The rollout is `vmap` over episodes with no cross-episode communication, so
splitting the batch axis over a 1-D device mesh lets XLA run each shard on its
own device. Batches are padded to a multiple of the device count (the padding
episodes are dropped from the outputs). On several hosts, call
`jax.distributed.initialize()` first (see the README); `jax.devices()` then
lists every host's devices and the same code runs one program across them.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def mesh(devices=None) -> Mesh:
    """A 1-D mesh named "episodes" over `devices` (default: all)."""
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("episodes",))


def batch_sharding(m: Mesh) -> NamedSharding:
    return NamedSharding(m, PartitionSpec("episodes"))


def replicated(m: Mesh) -> NamedSharding:
    return NamedSharding(m, PartitionSpec())


def pad(tree, multiple: int):
    """Pads the leading axis of every leaf to a multiple of `multiple` (repeating the last row)."""
    n = jax.tree.leaves(tree)[0].shape[0]
    extra = (-n) % multiple
    if not extra:
        return tree, n
    return jax.tree.map(lambda x: np.concatenate([np.asarray(x), np.repeat(np.asarray(x)[-1:], extra, 0)]), tree), n


def jit_sharded(fn, m: Mesh):
    """jit of `fn(params, batch_params, keys)` with the two batch arguments split over the mesh."""
    b, r = batch_sharding(m), replicated(m)
    return jax.jit(fn, in_shardings=(r, b, b), out_shardings=b)
