"""Every output of the eval program on fixed settings, to check that a refactor changes none of them.

    python -m benchmarks.program_outputs --out before.npz      # on the old tree
    python -m benchmarks.program_outputs --out after.npz       # on the new one
    python -m benchmarks.program_outputs --compare before.npz after.npz

The program is `fbfm_jax.apps.wiring.program(cell, keep=True)` of tiny random
checkpoints (`tests.helpers.save_random_checkpoint`) for push: joint,
stage-wise and BID (3 samples), each over NONE, RTC and FBFM at three
(delay, execution) pairs and 3 episodes: metrics, the whole episode logs and
every wave's record. `--compare` reports the arrays that are not bitwise equal
(NaNs equal) and exits 1 if there are any.
"""

from __future__ import annotations

import argparse
import sys
import tempfile

import numpy as np

CELLS = (("joint", {}), ("stagewise", {}), ("joint", {"bid_samples": 3}))
SETTINGS = ((8, 8), (4, 8), (6, 10))  # (delay, execution) on horizon 16


def outputs() -> dict[str, np.ndarray]:
    import jax
    import jax.numpy as jnp

    from fbfm_jax.apps import eval as ev
    from fbfm_jax.apps import methods as M
    from fbfm_jax.apps import wiring
    from tests.helpers import save_random_checkpoint

    arrays = {}
    for arch, extra in CELLS:
        d = tempfile.mkdtemp()
        save_random_checkpoint(d, "push", arch)
        cell = wiring.load_cell("push", arch, checkpoints=d, num_steps=3, min_execution=8, **extra)
        rows = [M.method_params(m, 16, delay=dl, execution=ex, kp=1.0, p_z=1.0, p_a=1.0, beta=10.0)
                for m in ("none", "rtc", "fbfm") for dl, ex in SETTINGS]
        params = jax.tree.map(lambda *x: jnp.repeat(jnp.stack(x), 3, 0), *rows)  # 3 episodes of each row
        keys = jnp.tile(ev.episode_keys(0, "push", 3), (len(rows), 1))  # the same 3 for every row
        out = jax.jit(wiring.program(cell, keep=True))(cell.ckpt.params, params, keys)
        name = arch + "".join(f"_{k}{v}" for k, v in extra.items())
        for path, leaf in jax.tree_util.tree_flatten_with_path(out)[0]:
            arrays[name + jax.tree_util.keystr(path)] = np.asarray(leaf)
    return arrays


def differing(a: dict, b: dict) -> list[str]:
    """Names present in only one of `a`, `b`, or whose arrays differ in shape, dtype or any bit (NaN == NaN)."""
    names = sorted(set(a) | set(b))
    return [k for k in names if k not in a or k not in b or a[k].shape != b[k].shape or a[k].dtype != b[k].dtype
            or not np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind in "fc")]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--out", help="write the outputs of this tree to OUT (.npz)")
    g.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two files written by --out")
    a = p.parse_args(argv)
    if a.out:
        arrays = outputs()
        np.savez(a.out, **arrays)
        print(f"wrote {len(arrays)} arrays to {a.out}")
        return 0
    first, second = (dict(np.load(f)) for f in a.compare)
    bad = differing(first, second)
    print(f"{len(set(first) | set(second))} arrays; {len(bad)} differ" + "".join(f"\n  {k}" for k in bad))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
