"""One transformer block, XLA against the fused Pallas kernels (models.fused): forward and forward + pullback.

    python -m benchmarks.fused_blocks --batches 1,64,1024,4096 --out benchmarks/results/fused_blocks.json

The first block of the default joint model, applied K = 10 times in a
`lax.scan` (so dispatch is paid once): `unguided` is x <- block(x), `guided`
is what a guided evaluation asks of each block, x <- x + eps (y + J^T y) with
(y, J^T) from one `jax.vjp`. Timed for XLA's block and for the fused kernels
at several Triton warp counts and row tilings (`--rows`: 0 = one program per
sample, R = row tiles of R query rows); the largest |difference| of the final x from
XLA's says the kernels compute the same thing (TF32 matmuls on the GPU).
"""

from __future__ import annotations

import argparse
import pathlib

import jax
import jax.numpy as jnp
from flax import nnx

from benchmarks.common import compile_timed, default_model, saver, timeit, write
from models import fused

K = 10


def programs(block, packed):
    def apply(x, mod):
        if packed is None:
            return block(x, None, mod)
        return fused.run_blocks(packed, x, [mod])

    def unguided(x, mod):
        return jax.lax.scan(lambda x, _: (apply(x, mod), None), x, None, length=K)[0]

    def guided(x, mod):
        def step(x, _):
            y, pull = jax.vjp(lambda x_: apply(x_, mod), x)
            return x + 1e-2 * (y + pull(y)[0]), None
        return jax.lax.scan(step, x, None, length=K)[0]

    return {"unguided": unguided, "guided": guided}


def run(task: str, batches, warps, repeats: int, row_tiles=(0,), save=None) -> dict:
    """The record; `save(record)`, if given, is called with the rows so far after each row."""
    graphdef, params, _, cfg, source = default_model(task, "joint")
    model = nnx.merge(graphdef, params)
    backbone = model.backbone
    block = backbone.blocks[0]
    n = backbone.pos.shape[0]
    rows = []
    record = {"model": source, "block": {"tokens": n, "width": cfg.width, "heads": cfg.heads,
                                         "hidden": int(cfg.width * cfg.mlp_ratio)},
              "applications": K, "rows": rows, "device": jax.devices()[0].device_kind}
    for b in batches:
        x = jax.random.normal(jax.random.PRNGKey(0), (b, n, cfg.width))
        mod = 0.1 * jax.random.normal(jax.random.PRNGKey(1), (b, 6 * cfg.width))
        ref = {}
        impls = {"xla": None}
        for r in row_tiles:
            for w in warps:
                impls[f"pallas_w{w}" + (f"_rows{r}" if r else "")] = (w, r)
        for impl, setting in impls.items():
            packed = None
            if setting is not None:
                p = fused.pack(backbone, *setting)
                packed = fused.Packed(p.geometry, p.blocks[:1])
            for name, fn in programs(block, packed).items():
                compiled, c_s = compile_timed(fn, x, mod)
                out = compiled(x, mod)
                t = timeit(compiled, x, mod, repeats=repeats)
                row = {"batch": b, "impl": impl, "program": name, "us_per_block": 1e6 * t["median_s"] / K,
                       "compile_s": c_s}
                if impl == "xla":
                    ref[name] = out
                else:
                    row["max_abs_change"] = float(jnp.max(jnp.abs(out - ref[name])))
                rows.append(row)
                print(row, flush=True)
                if save is not None:
                    save(record)
    return record


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="push")
    p.add_argument("--batches", default="1,64,1024,4096")
    p.add_argument("--warps", default="4,8", help="Triton warps per program to time (powers of two)")
    p.add_argument("--rows", default="0,16",
                   help="row tilings to time: 0 = one program per sample, "
                        "R = tiles of R query rows (models.fused.pack)")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--out", default="benchmarks/results/fused_blocks.json")
    a = p.parse_args(argv)
    if a.repeats < 1:
        p.error(f"--repeats must be >= 1, got {a.repeats}")
    out = pathlib.Path(a.out)
    write(out, run(a.task, [int(b) for b in a.batches.split(",")], [int(w) for w in a.warps.split(",")],
                   a.repeats, [int(r) for r in a.rows.split(",")], saver(out, "benchmarks.fused_blocks")),
          "benchmarks.fused_blocks")


if __name__ == "__main__":
    main()
