"""Sharded rollouts over 4 forced host devices equal the unsharded ones (issue: scale past one device)."""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import json, sys, tempfile
    import jax, jax.numpy as jnp, numpy as np
    from fbfm_jax.apps import eval as ev, sharding, wiring
    from fbfm_jax.apps import methods as M
    from tests.helpers import save_random_checkpoint

    d = tempfile.mkdtemp()
    save_random_checkpoint(d, "push", "joint")
    cell = wiring.load_cell("push", "joint", checkpoints=d, num_steps=3, min_execution=8)
    rows = [M.method_params(m, 16, delay=8, execution=8, kp=1.0, p_z=1.0, p_a=1.0, beta=10.0) for m in ("rtc", "fbfm")]
    keys = ev.episode_keys(0, "push", 3)  # 2 x 3 = 6 episodes: padded to 8 over 4 devices
    four = ev.Runner(cell, mesh=sharding.mesh(jax.devices()))(rows, keys)
    one = ev.Runner(cell, mesh=sharding.mesh(jax.devices()[:1]))(rows, keys)
    diffs = {f: max(float(np.max(np.abs(np.asarray(a[f], float) - np.asarray(b[f], float))
                               / np.maximum(1.0, np.abs(np.asarray(b[f], float))))) for a, b in zip(four, one))
             for f in four[0]}
    params = jax.tree.map(lambda *x: jnp.repeat(jnp.stack(x), 4, 0), *rows)
    fn = sharding.jit_sharded(wiring.program(cell), sharding.mesh())
    out = fn(cell.ckpt.params, params, jnp.tile(ev.episode_keys(0, "push", 4), (2, 1)))
    shards = [s.data.shape[0] for s in out.success.addressable_shards]
    print(json.dumps({"devices": jax.device_count(), "diffs": diffs, "shards": shards,
                      "device_set": len(out.success.sharding.device_set)}))
    """
)


def test_sharded_equals_unsharded_and_splits_the_batch():
    root = pathlib.Path(__file__).resolve().parents[1]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu",
               PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, cwd=root, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["devices"] == 4 and result["device_set"] == 4
    assert result["shards"] == [2, 2, 2, 2]  # 8 episodes split over the 4 devices
    # Same episodes on 1 or 4 devices: identical outcomes, other metrics equal to float32 rounding
    # (a per-device batch of 2 instead of 8 vectorises differently): relative difference <= 1e-5.
    assert result["diffs"]["success"] == 0.0 and result["diffs"]["length"] == 0.0
    for field, diff in result["diffs"].items():
        assert diff <= 1e-5, (field, diff)
