"""Episode batches sharded over every visible device (one host or several).

The rollout is `vmap` over episodes with no cross-episode communication, so
splitting the batch axis over a 1-D device mesh lets XLA run each shard on its
own device. Batches are padded to a multiple of the device count (the padding
episodes are dropped from the outputs).

On several hosts (or several processes of one host) every process runs the
same command: `initialize_from_env` joins them into one JAX runtime, after
which `jax.devices()` spans all of them and one program runs across the global
mesh. Inputs are built as global arrays from host values that every process
holds identically (`to_global`), outputs are gathered to every process
(`gather`), process 0 alone reads and writes the result store, and its reading
decides for all (`agree`), so a resumed run skips the same chunks everywhere.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID = "FBFM_COORDINATOR", "FBFM_NUM_PROCESSES", "FBFM_PROCESS_ID"
ENV_AUTO = "FBFM_DISTRIBUTED"


def initialize_from_env(environ=None) -> bool:
    """Joins a multi-process run when the environment asks for one; returns whether it did.

    * `FBFM_COORDINATOR=host:port FBFM_NUM_PROCESSES=N FBFM_PROCESS_ID=i`: explicit (i in [0, N)).
    * `FBFM_DISTRIBUTED=1`: `jax.distributed.initialize()` detects the cluster itself (SLURM, Open MPI, ...).

    Must run before any JAX computation. CPU processes exchange data through gloo.
    """
    env = os.environ if environ is None else environ
    coordinator, auto = env.get(ENV_COORDINATOR, ""), env.get(ENV_AUTO, "")
    if not coordinator and auto in ("", "0"):
        return False
    if auto not in ("", "0", "1"):
        raise ValueError(f"{ENV_AUTO} must be 0 or 1; got {auto!r}")
    kwargs = {}
    if coordinator:
        try:
            n, i = int(env.get(ENV_NUM_PROCESSES, "")), int(env.get(ENV_PROCESS_ID, ""))
        except ValueError:
            raise ValueError(f"{ENV_COORDINATOR} needs {ENV_NUM_PROCESSES} (an integer >= 1) and {ENV_PROCESS_ID} "
                             f"(an integer in [0, {ENV_NUM_PROCESSES})); got {env.get(ENV_NUM_PROCESSES)!r}, "
                             f"{env.get(ENV_PROCESS_ID)!r}") from None
        if n < 1 or not 0 <= i < n:
            raise ValueError(f"{ENV_NUM_PROCESSES} must be >= 1 and {ENV_PROCESS_ID} in [0, {n}); got {n}, {i}")
        kwargs = dict(coordinator_address=coordinator, num_processes=n, process_id=i)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kwargs)
    return True


def is_main() -> bool:
    """Whether this process owns the result store (process 0; always true on one process)."""
    return jax.process_index() == 0


def agree(value):
    """Process 0's `value` (a bool or array of one shape on every process), on every process."""
    if jax.process_count() == 1:
        return value
    from jax.experimental import multihost_utils

    out = multihost_utils.broadcast_one_to_all(np.asarray(value))
    return out.item() if np.ndim(out) == 0 else np.asarray(out)


def to_global(tree, sharding: NamedSharding):
    """Global arrays laid out by `sharding` from host values that every process holds identically."""

    def one(x):
        host = np.asarray(x)
        host = host.astype(jax.dtypes.canonicalize_dtype(host.dtype), copy=False)  # no float64 without x64
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(one, tree)


def gather(tree):
    """Host (numpy) copies of a tree of global arrays, complete on every process."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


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
    """jit of `fn(params, batch_params, keys)` with the two batch arguments split over the mesh.

    `shard_map` runs `fn` on each device's own slice of episodes: the vmapped
    while-loops of the rollout (the release clock, the episode's waves) test their
    conditions on the local episodes only, so the program holds no cross-device
    collective at all (partitioning the global program instead put an all-reduce
    of every loop predicate between the devices, and the hosts, at every iteration).
    """
    spec = PartitionSpec("episodes")
    # check_vma off: the per-device function is the plain single-device program (lax.cond branches
    # mixing episode-varying and replicated values need no varying-axis annotations).
    local = jax.shard_map(fn, mesh=m, in_specs=(PartitionSpec(), spec, spec), out_specs=spec, check_vma=False)
    return jax.jit(local, in_shardings=(replicated(m), batch_sharding(m), batch_sharding(m)),
                   out_shardings=batch_sharding(m))
