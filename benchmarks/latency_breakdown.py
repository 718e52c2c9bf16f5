"""Where one batch-1 FBFM chunk spends its time: from a bare scan of fields to the full sampler.

    python -m benchmarks.latency_breakdown --out results/benchmarks/latency_breakdown.json

At batch 1 a chunk is latency bound: its cost is the number of kernels and
host synchronisations, not arithmetic. For the default joint model this times
four programs of K = 10 solver evaluations, each a step closer to the sampler
the evaluation uses:

1. `unguided`: a scan of the native field (the floor of any sampler);
2. `guided`: a scan of `guidance.guided_velocity` (field + endpoint VJP +
   eq. fbfm-guided-field), the floor of a guided chunk;
3. `sampler`: `samplers.sample_joint` without a world (masks, feedback
   targets, diagnostics, safeguard; no execution);
4. `sampler_world`: the same with a replayed latent stream executed inside
   the scan (the data-dependent release loop of the pseudo-asynchronous clock);
5. `sampler_world_reuse2`: that chunk with the model evaluated at every second
   solver step and its velocity and endpoint Jacobian reused in between (App. C).

The gaps between consecutive rows say what each layer costs. With
`--variant-batches` the two scans are also timed with candidate optimisations
(`VARIANTS`: the scan fully unrolled, the adaLN modulations fused into one
matmul, both, JAX's own GELU and softmax derivatives instead of the
blocks' hand-written ones, and the fixed attention layouts, which are
timed as whole chunks too). Run it under
different `XLA_FLAGS` (e.g. command buffers for loops) to compare backends'
handling of the in-scan control flow; the flags are recorded.
"""

from __future__ import annotations

import argparse
import os
import pathlib

import jax
import jax.numpy as jnp

from benchmarks.common import compile_timed, default_model, saver, timeit, write
from benchmarks.guidance import K, _inputs, feedback_weight, latency, scan_programs
from fbfm_jax.masks import JointChunk

# Candidate optimisations of the scans, timed side by side: (suffix, scan unroll, fused adaLN modulation,
# lean VJP: `models.layers.DiTBlock.lean_vjp`, None = the model's default, on; `_autodiff` turns it off:
# GELU and softmax differentiated by JAX through their primitives, as before 2026-12-14, whose records
# name the hand-written derivatives `_lean` instead; attention: one of `models.policy.LAYOUTS`, "tokens" /
# "heads" / "reduce" fix the blocks' layout, `models.layers.ATTENTION`; "auto" takes the backend's default,
# heads-first on a GPU).
VARIANTS = (("", 1, False, None, "auto"), ("_unroll", K, False, None, "auto"), ("_fused", 1, True, None, "auto"),
            ("_fused_unroll", K, True, None, "auto"), ("_autodiff", 1, False, False, "auto"),
            ("_heads", 1, False, None, "heads"), ("_reduce", 1, False, None, "reduce"),
            ("_tokens", 1, False, None, "tokens"))


def scan_variant_programs(graphdef, params, cfg, batch: int = 1, variants=VARIANTS[:1]) -> dict:
    """`{name: (fn, args)}`: the unguided and guided 10-evaluation scans of each variant, `fn(*args)` a sample."""
    x, cond, target = _inputs(cfg, batch, jax.random.PRNGKey(1))
    programs = {}
    for suffix, unroll, fused, lean, attention in variants:
        fns = scan_programs(graphdef, cfg, target, feedback_weight(cfg), JointChunk(1.0, 1.0), unroll, fused, lean,
                            attention)
        for name, fn in zip(("unguided", "guided"), fns, strict=True):
            programs[name + suffix] = (fn, (params, x, cond))
    return programs


def _scans(graphdef, params, cfg, repeats: int, batch: int = 1, variants=VARIANTS[:1], changes=None) -> dict:
    """ms per chunk of each program; `changes`, if a dict, gets each variant's largest |sample - plain sample|."""
    out, samples = {}, {}
    for name, (fn, args) in scan_variant_programs(graphdef, params, cfg, batch, variants).items():
        compiled, _ = compile_timed(fn, *args)
        out[name] = 1e3 * timeit(compiled, *args, repeats=repeats)["median_s"]
        samples[name] = compiled(*args)
    if changes is not None:
        for name, x in samples.items():
            plain = samples.get(name.split("_")[0])  # "guided_heads" -> "guided"
            if plain is not None and plain is not x:
                pairs = zip(jax.tree.leaves(x), jax.tree.leaves(plain), strict=True)
                changes[name] = max(float(jnp.max(jnp.abs(a - b))) for a, b in pairs)
    return out


def breakdown(task: str, repeats: int, variant_batches=(), variants=VARIANTS, save=None) -> dict:
    """The record; `save(record)`, if given, is called with what is measured so far after each part."""
    graphdef, params, _, cfg, source = default_model(task, "joint")
    ms, timed, changes = {}, {}, {}
    record = {"model": source, "evaluations": K, "ms_per_chunk": ms, "variants_ms_per_chunk": timed,
              "variants_max_abs_change": changes,
              "xla_flags": os.environ.get("XLA_FLAGS", ""), "device": jax.devices()[0].device_kind}
    saved = save or (lambda record: None)
    ms |= _scans(graphdef, params, cfg, repeats)
    ms["sampler"] = latency(graphdef, params, cfg, repeats, with_world=False)["ms_per_chunk"]
    ms["sampler_world"] = latency(graphdef, params, cfg, repeats, with_world=True)["ms_per_chunk"]
    # The same chunk with every second model evaluation replaced by Jacobian reuse (App. C).
    ms["sampler_world_reuse2"] = latency(graphdef, params, cfg, repeats, with_world=True,
                                         native_every=2)["ms_per_chunk"]
    saved(record)
    for suffix, *_, attention in variants:  # the whole chunk in the fixed layouts too
        if attention != "auto":
            for world in (False, True):
                ms[("sampler_world" if world else "sampler") + suffix] = latency(
                    graphdef, params, cfg, repeats, with_world=world, attention=attention)["ms_per_chunk"]
                saved(record)
    print({k: round(v, 3) for k, v in ms.items()}, flush=True)
    for b in variant_batches:
        changes[str(b)] = {}
        timed[str(b)] = _scans(graphdef, params, cfg, repeats, b, variants, changes[str(b)])
        print(b, {k: round(v, 3) for k, v in timed[str(b)].items()}, changes[str(b)], flush=True)
        saved(record)
    return record


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="push")
    p.add_argument("--repeats", type=int, default=50)
    p.add_argument("--variant-batches", default="",
                   help="comma-separated batch sizes at which to time the scans' VARIANTS too (e.g. 1,1024)")
    p.add_argument("--variants", default=",".join(v[0] or "plain" for v in VARIANTS),
                   help="which VARIANTS to time at --variant-batches ('plain' is the unsuffixed scan)")
    p.add_argument("--out", default="results/benchmarks/latency_breakdown.json")
    a = p.parse_args(argv)
    batches = [int(b) for b in a.variant_batches.split(",") if b]
    names = {"" if n == "plain" else n for n in a.variants.split(",")}
    unknown = names - {v[0] for v in VARIANTS}
    if unknown:
        p.error(f"--variants must name some of {[v[0] or 'plain' for v in VARIANTS]}; got {sorted(unknown)}")
    chosen = tuple(v for v in VARIANTS if v[0] in names)
    out = pathlib.Path(a.out)
    write(out, breakdown(a.task, a.repeats, batches, chosen, saver(out, "benchmarks.latency_breakdown")),
          "benchmarks.latency_breakdown")


if __name__ == "__main__":
    main()
