"""Where the guided evaluation's time goes: XLA's cost model of one unguided and one FBFM-guided evaluation.

    python -m benchmarks.profile_guidance --out results/benchmarks/cpu/profile.json [--trace DIR]

For the default joint and stage-wise models at several batch sizes this
compiles one solver evaluation unguided (the field) and guided (the field, its
endpoint VJP with respect to the input only, and the guidance arithmetic of
eq. fbfm-guided-field) and reads the compiled program's cost analysis: the
floating-point operations and the bytes it moves. Their guided / unguided
ratios are the floor a timing can approach: about 2 (plus the attention
backward's extra matmuls) in flops, and in bytes the residuals the VJP keeps.
A measured time ratio far above both says the overhead is elsewhere (launches,
layout, fusion); one near the bytes ratio says the step is memory bound.
Beside the plain guided program it measures one candidate optimisation, a
`jax.checkpoint` of the field with the `dots_saveable` policy (the VJP keeps
only matmul outputs and recomputes the elementwise ops), which trades a few
flops for bytes. `--trace DIR` also writes a `jax.profiler` trace of both programs (open it in
TensorBoard or Perfetto) for the per-op view.

The cost model is the compiling backend's: run it on the device you care about.
"""

from __future__ import annotations

import argparse
import pathlib

import jax
import jax.numpy as jnp

from benchmarks.common import default_model, timeit, write
from benchmarks.guidance import _fields, _inputs, feedback_weight
from fbfm_jax import guidance
from fbfm_jax.masks import JointChunk


def _cost(compiled) -> dict:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older JAX returns one dict per computation
        cost = cost[0] if cost else {}
    cost = cost or {}
    return {"flops": float(cost.get("flops", float("nan"))),
            "bytes_accessed": float(cost.get("bytes accessed", float("nan")))}


def profile(task: str, arch: str, batches: list[int], repeats: int, trace: str | None) -> list[dict]:
    graphdef, params, _, cfg, source = default_model(task, arch)
    rows = []
    for b in batches:
        x, cond, target = _inputs(cfg, b, jax.random.PRNGKey(b))
        weight = feedback_weight(cfg)
        tau = jnp.float32(0.3)

        def unguided(params, x, cond):
            return _fields(graphdef, params, cfg)(x, tau, cond)

        def guided_with(policy):
            def guided(params, x, cond):
                field = _fields(graphdef, params, cfg)
                f = lambda x_, t_: field(x_, t_, cond)  # noqa: E731
                if policy is not None:  # keep only what `policy` saves; recompute the rest in the VJP
                    f = jax.checkpoint(f, policy=policy)
                return guidance.guided_velocity(f, x, tau, target, weight, precond=JointChunk(0.5, 1.0), beta=10.0)[0]
            return guided

        fu = jax.jit(unguided).lower(params, x, cond).compile()
        fg = jax.jit(guided_with(None)).lower(params, x, cond).compile()
        # The candidate optimisation: save only matmul outputs for the VJP (elementwise ops recomputed).
        fr = jax.jit(guided_with(jax.checkpoint_policies.dots_saveable)).lower(params, x, cond).compile()
        cu, cg, cr = _cost(fu), _cost(fg), _cost(fr)
        tu, tg = timeit(fu, params, x, cond, repeats=repeats), timeit(fg, params, x, cond, repeats=repeats)
        tr = timeit(fr, params, x, cond, repeats=repeats)
        if trace:
            path = pathlib.Path(trace) / f"{arch}_b{b}"
            with jax.profiler.trace(str(path)):
                for _ in range(3):
                    jax.block_until_ready(fu(params, x, cond))
                    jax.block_until_ready(fg(params, x, cond))
        rows.append({"arch": arch, "model": source, "batch": b,
                     "unguided_flops": cu["flops"], "guided_flops": cg["flops"],
                     "flops_ratio": cg["flops"] / cu["flops"],
                     "unguided_bytes": cu["bytes_accessed"], "guided_bytes": cg["bytes_accessed"],
                     "bytes_ratio": cg["bytes_accessed"] / cu["bytes_accessed"],
                     "unguided_ms": 1e3 * tu["median_s"], "guided_ms": 1e3 * tg["median_s"],
                     "time_ratio": tg["median_s"] / tu["median_s"],
                     "remat_dots_flops_ratio": cr["flops"] / cu["flops"],
                     "remat_dots_bytes_ratio": cr["bytes_accessed"] / cu["bytes_accessed"],
                     "remat_dots_time_ratio": tr["median_s"] / tu["median_s"]})
        print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in rows[-1].items()}, flush=True)
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="push")
    p.add_argument("--batches", default="1,64,256")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--trace", default=None, help="directory for a jax.profiler trace (optional)")
    p.add_argument("--out", default="results/benchmarks/cpu/profile.json")
    a = p.parse_args(argv)
    batches = [int(b) for b in a.batches.split(",")]
    rows = [r for arch in ("joint", "stagewise") for r in profile(a.task, arch, batches, a.repeats, a.trace)]
    write(pathlib.Path(a.out), {"task": a.task, "backend": jax.default_backend(), "profile": rows},
          "benchmarks.profile_guidance")


if __name__ == "__main__":
    main()
