"""Guidance cost: overhead over the unguided field, the RTC-reference structure, chunk latency, bf16.

    python -m benchmarks.guidance --out results/benchmarks/guidance_<device>.json

1. Time per solver evaluation of the default joint and stage-wise models,
   unguided vs FBFM-guided (one `jax.vjp` of the endpoint over the batched
   field), at several batch sizes; the floor of guided / unguided is about 2.
2. The same guided step written as RTC's reference code writes it: a
   per-sample `jax.vmap` around `jax.vjp`, delay, schedule and mode as static
   Python values (one compile per setting). Speed at a fixed batch and the
   compile count and wall time of a sweep over 5 delays x 3 modes, against our
   traced version (one compile).
3. Latency of one whole FBFM chunk at batch 1 (all solver evaluations,
   feedback installation included).
4. bf16 model compute with float32 guidance scalars: speed and the change of
   the guided sample against float32.
"""

from __future__ import annotations

import argparse
import math
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from benchmarks.common import compile_timed, default_model, peak_memory, saver, timeit, write
from fbfm_jax import clock, feedback, guidance, masks, rollout, samplers, solvers
from fbfm_jax.masks import JointChunk
from fbfm_jax.world import replay_world
from models import wam
from models.policy import LAYOUTS, set_attention

K = 10  # solver evaluations per chunk


def _inputs(cfg, batch: int, key):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    x = JointChunk(jax.random.normal(k1, (batch, cfg.n_slots, cfg.d_z)),
                   jax.random.normal(k2, (batch, cfg.horizon, cfg.d_a)))
    cond = rollout.Condition(jax.random.normal(k3, (batch, cfg.n_hist, cfg.d_z)),
                             jax.random.normal(k4, (batch, cfg.d_c)))
    target = JointChunk(jnp.ones_like(x.z), jnp.zeros_like(x.a))
    return x, cond, target


def feedback_weight(cfg):
    """W of a mid-solve FBFM chunk: two observed state slots and an 8-action hard prefix."""
    return masks.joint_weights(jnp.array([1.0] * 2 + [0.0] * (cfg.n_slots - 2)),
                               masks.prefix_weights(8, 8, cfg.horizon, "zeros"), cfg.d_z, cfg.d_a)


def _fields(graphdef, params, cfg, fused: bool = False, lean: bool | None = None, attention: str = "auto"):
    """Batched native fields of the model: the joint field or the stage-wise action field.

    `fused`: the backbones' one-matmul adaLN modulation (`Backbone.fused_modulation`);
    `lean`: the blocks' hand-written GELU and softmax derivatives (`DiTBlock.lean_vjp`; None: the
    model's default, which is on); `attention`: the blocks' layout, one of `models.policy.LAYOUTS`.
    """
    model = nnx.merge(graphdef, params)
    set_attention(model, attention)
    for backbone in wam.backbones(model):
        backbone.fused_modulation = fused
        if lean is not None:
            for block in backbone.blocks:
                block.lean_vjp = lean
    if cfg.arch == "joint":
        def field(x, tau, cond):
            return JointChunk(*model(x.z, x.a, tau, cond.history, cond.task))
        return field
    # Stage-wise: time the action flow (the state flow has the joint field's token count minus the actions).
    def action_field(x, tau, cond):
        return JointChunk(jnp.zeros_like(x.z), model.action(x.a, tau, cond.history, cond.task, x.z))
    return action_field


def scan_programs(graphdef, cfg, target, weight, precond, unroll: int = 1, fused: bool = False,
                  lean: bool | None = None, attention: str = "auto"):
    """K Euler steps of the native field and of the FBFM-guided field: `(params, x, cond) -> x`.

    `unroll` is `lax.scan`'s (K: straight-line code, no loop); `fused`, `lean` and `attention` as in `_fields`.
    """
    taus = solvers.flow_times(K)

    def unguided(params, x, cond):
        field = _fields(graphdef, params, cfg, fused, lean, attention)

        def step(x, k):
            v = field(x, taus[k], cond)
            return jax.tree.map(lambda a, u: a + (taus[k + 1] - taus[k]) * u, x, v), None
        return jax.lax.scan(step, x, jnp.arange(K), unroll=unroll)[0]

    def guided(params, x, cond):
        field = _fields(graphdef, params, cfg, fused, lean, attention)

        def step(x, k):
            v, _ = guidance.guided_velocity(lambda x_, t_: field(x_, t_, cond), x, taus[k], target, weight,
                                            precond=precond, beta=10.0)
            return jax.tree.map(lambda a, u: a + (taus[k + 1] - taus[k]) * u, x, v), None
        return jax.lax.scan(step, x, jnp.arange(K), unroll=unroll)[0]

    return unguided, guided


def overhead(graphdef, params, cfg, batches, repeats, attention: str = "auto", rows=None, save=None) -> list[dict]:
    """Guided / unguided per batch, appended to `rows` (a new list if None); `save()` after each batch."""
    rows = [] if rows is None else rows
    for b in batches:
        x, cond, target = _inputs(cfg, b, jax.random.PRNGKey(b))
        unguided, guided = scan_programs(graphdef, cfg, target, feedback_weight(cfg), JointChunk(0.5, 1.0),
                                         attention=attention)
        fu, cu = compile_timed(unguided, params, x, cond)
        fg, cg = compile_timed(guided, params, x, cond)
        tu, tg = timeit(fu, params, x, cond, repeats=repeats), timeit(fg, params, x, cond, repeats=repeats)
        rows.append({"arch": cfg.arch, "batch": b, "attention": attention,
                     "unguided_ms_per_eval": 1e3 * tu["median_s"] / K,
                     "guided_ms_per_eval": 1e3 * tg["median_s"] / K, "ratio": tg["median_s"] / tu["median_s"],
                     "compile_s": cu + cg})
        print(rows[-1], flush=True)
        if save is not None:
            save()
    return rows


def _reference_program(graphdef, params, cfg, delay: int, schedule: str, mode: str):
    """RTC's reference structure: vmap(vjp) per sample; delay, schedule, mode static (Python)."""
    taus = solvers.flow_times(K)
    w_np = np.asarray(masks.prefix_weights(delay, delay, cfg.horizon, schedule))  # computed at trace time
    w_a = jnp.asarray(w_np if mode != "none" else np.zeros_like(w_np))[:, None]
    observed = min(delay // cfg.state_stride, cfg.n_slots)  # state slots observed within the delay
    w_z = (1.0 if mode == "fbfm" else 0.0) * jnp.array([1.0] * observed + [0.0] * (cfg.n_slots - observed))[:, None]

    def run(params, x, cond, target):
        model = nnx.merge(graphdef, params)

        def single(x1, c1, y1):
            def step(x, k):
                tau = taus[k]

                def denoiser(x_):
                    v = JointChunk(*model(x_.z, x_.a, tau, c1.history, c1.task))
                    return jax.tree.map(lambda a, u: a + (1 - tau) * u, x_, v), v
                if mode == "none":
                    v = JointChunk(*model(x.z, x.a, tau, c1.history, c1.task))
                else:
                    x1_hat, vjp_fn, v = jax.vjp(denoiser, x, has_aux=True)
                    err = JointChunk((y1.z - x1_hat.z) * w_z, (y1.a - x1_hat.a) * w_a)
                    g = vjp_fn(err)[0]
                    lam = guidance.guidance_weight(tau, 10.0)
                    v = jax.tree.map(lambda u, gi: u + lam * gi, v, g)
                return jax.tree.map(lambda a, u: a + (taus[k + 1] - taus[k]) * u, x, v), None
            return jax.lax.scan(step, x1, jnp.arange(K))[0]
        return jax.vmap(single)(x, cond, target)

    return run


def reference_vs_ours(graphdef, params, cfg, batch: int, repeats: int) -> dict:
    x, cond, target = _inputs(cfg, batch, jax.random.PRNGKey(0))
    delays, modes = (2, 4, 6, 8, 10), ("none", "rtc", "fbfm")
    t0 = time.perf_counter()
    ref_compiles, ref_out = 0, []
    for d in delays:
        for m in modes:
            fn, _ = compile_timed(_reference_program(graphdef, params, cfg, d, "zeros", m), params, x, cond, target)
            ref_compiles += 1
            ref_out.append(jax.block_until_ready(fn(params, x, cond, target)))
    ref_wall = time.perf_counter() - t0
    ref_step = timeit(fn, params, x, cond, target, repeats=repeats)  # the last setting (fbfm, delay 10)

    offsets = clock.slot_offsets(cfg.n_slots, cfg.state_stride)

    def ours(params, x, cond, target, mode, delay):
        model = nnx.merge(graphdef, params)

        def single(x1, c1, y1, m, d):
            field = lambda x_, t_: JointChunk(*model(x_.z, x_.a, t_, c1.history, c1.task))  # noqa: E731
            fb0 = feedback.feedback_init(jnp.zeros(cfg.d_z), cfg.n_slots, cfg.d_z, cfg.horizon)
            fb0 = jax.lax.fori_loop(0, cfg.n_slots, lambda i, f: jax.lax.cond(
                offsets[i] <= d, lambda f: feedback.install(f, i, y1.z[i]), lambda f: f, f), fb0)
            cons = samplers.Constraints(y1.a, masks.action_weights(d, d, cfg.horizon, "zeros"), fb0, offsets)
            return samplers.sample_joint(field, x1, cons, samplers.guidance_params(mode=m), samplers.make_schedule(
                solvers.flow_times(K))).x
        return jax.vmap(single, in_axes=(0, 0, 0, None, None))(x, cond, target, mode, delay)

    t0 = time.perf_counter()
    fn, _ = compile_timed(ours, params, x, cond, target, jnp.int32(0), jnp.int32(2))
    for d in delays:
        for mi in range(3):
            jax.block_until_ready(fn(params, x, cond, target, jnp.int32(mi), jnp.int32(d)))
    ours_wall = time.perf_counter() - t0
    ours_step = timeit(fn, params, x, cond, target, jnp.int32(2), jnp.int32(10), repeats=repeats)
    return {"batch": batch, "settings": len(delays) * len(modes), "reference_compiles": ref_compiles,
            "ours_compiles": 1, "reference_sweep_wall_s": ref_wall, "ours_sweep_wall_s": ours_wall,
            "reference_ms_per_chunk": 1e3 * ref_step["median_s"], "ours_ms_per_chunk": 1e3 * ours_step["median_s"],
            "sweep_speedup": ref_wall / ours_wall, "per_chunk_speedup": ref_step["median_s"] / ours_step["median_s"]}


def chunk_program(graphdef, params, cfg, with_world: bool = True, native_every: int = 1, attention: str = "auto",
                  num_steps: int = K):
    """One FBFM chunk at batch 1 with the world (a replayed latent stream) inside the scan.

    Returns `(chunk, args)`: `chunk(*args)` is the chunk's final sample.
    `with_world=False` runs the same sampler without executing anything (no
    release loop), which isolates the cost of the in-scan execution.
    `native_every = n > 1` evaluates the model at every n-th solver step and
    reuses the native velocity and endpoint Jacobian in between (App. C; `fbfm
    eval --native-every n`): K solver steps for ceil(K / n) model evaluations.
    `attention` as in `models.policy.policy`; `num_steps` is the solver's K (per flow of a stage-wise model).
    """
    x, cond, target = _inputs(cfg, 1, jax.random.PRNGKey(1))
    x, cond = jax.tree.map(lambda a: a[0], (x, cond))
    offsets = clock.slot_offsets(cfg.n_slots, cfg.state_stride)
    stream = jax.random.normal(jax.random.PRNGKey(2), (cfg.horizon, cfg.d_z))

    def chunk(params, x, cond, stream):
        from models.normalize import Normalizer
        from models.policy import policy as make_policy

        z, a, c = jnp.zeros(cfg.d_z), jnp.zeros(cfg.d_a), jnp.zeros(cfg.d_c)
        p = make_policy(graphdef, params, Normalizer(z - 1, z + 1, a - 1, a + 1, c - 1, c + 1), attention)
        fb0 = feedback.feedback_init(jnp.zeros(cfg.d_z), cfg.n_slots, cfg.d_z, cfg.horizon)
        cons = samplers.Constraints(jnp.zeros((cfg.horizon, cfg.d_a)), masks.action_weights(8, 8, cfg.horizon), fb0,
                                    offsets)
        gp = samplers.guidance_params(mode=masks.Mode.FBFM)
        common = dict(world=replay_world(), world_state=(stream, jnp.zeros((), jnp.int32)),
                      overlap_actions=cons.action_target) if with_world else {}
        k = num_steps
        native = solvers.native_schedule(k, math.ceil(k / native_every))
        common["reuse"] = native_every > 1
        if cfg.arch == "joint":
            sched = samplers.make_schedule(solvers.flow_times(k), clock.lockstep_clock(k, 8), native)
            return samplers.sample_joint(rollout.joint_field(p, cond), x, cons, gp, sched, measured=p.reads_measured,
                                         **common).x
        rz, ra = samplers.split_clock(clock.lockstep_clock(2 * k, 8), k)
        sz = samplers.make_schedule(solvers.flow_times(k), rz, native)
        sa = samplers.make_schedule(solvers.flow_times(k), ra, native)
        return samplers.sample_stagewise(rollout.stagewise_state_field(p, cond), lambda a, t, ctx: p.action_field(
            a, t, cond, ctx), x.z, x.a, cons, gp, sz, sa, measured=p.reads_measured, **common).x

    return chunk, (params, x, cond, stream)


def latency(graphdef, params, cfg, repeats: int, with_world: bool = True, native_every: int = 1,
            attention: str = "auto", num_steps: int = K) -> dict:
    """Wall time of `chunk_program` (compiled once, then timed `5 * repeats` times)."""
    chunk, args = chunk_program(graphdef, params, cfg, with_world, native_every, attention, num_steps)
    fn, c_s = compile_timed(chunk, *args)
    t = timeit(fn, *args, repeats=repeats * 5)
    evals = (1 if cfg.arch == "joint" else 2) * math.ceil(num_steps / native_every)
    return {"arch": cfg.arch, "with_world": with_world, "native_every": native_every, "attention": attention,
            "evaluations": evals,
            "solver_steps": num_steps if cfg.arch == "joint" else 2 * num_steps, "ms_per_chunk": 1e3 * t["median_s"],
            "ms_per_guided_eval": 1e3 * t["median_s"] / evals, "compile_s": c_s}


def precision(task: str, arch: str, batch: int, repeats: int) -> dict:
    """bf16 model compute (float32 params, guidance scalars and sample) against float32."""
    out = {}
    samples = {}
    for dtype in ("float32", "bfloat16"):
        graphdef, params, _, cfg, _ = default_model(task, arch, dtype)
        x, cond, target = _inputs(cfg, batch, jax.random.PRNGKey(3))
        weight = feedback_weight(cfg)
        taus = solvers.flow_times(K)

        def guided(params, x, cond):
            field = _fields(graphdef, params, cfg)

            def step(x, k):
                v, _ = guidance.guided_velocity(lambda x_, t_: field(x_, t_, cond), x, taus[k], target, weight)
                return jax.tree.map(lambda a, u: a + (taus[k + 1] - taus[k]) * u.astype(a.dtype), x, v), None
            return jax.lax.scan(step, x, jnp.arange(K))[0]

        fn, _ = compile_timed(guided, params, x, cond)
        out[f"{dtype}_ms_per_eval"] = 1e3 * timeit(fn, params, x, cond, repeats=repeats)["median_s"] / K
        samples[dtype] = fn(params, x, cond)
    diff = jax.tree.map(lambda a, b: float(jnp.sqrt(jnp.mean(jnp.square(a - b.astype(a.dtype))))),
                        samples["float32"], samples["bfloat16"])
    scale = jax.tree.map(lambda a: float(jnp.sqrt(jnp.mean(jnp.square(a)))), samples["float32"])
    out.update({"arch": arch, "batch": batch, "speedup": out["float32_ms_per_eval"] / out["bfloat16_ms_per_eval"],
                "rms_change_states": diff.z, "rms_change_actions": diff.a, "rms_states": scale.z,
                "rms_actions": scale.a})
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="push")
    p.add_argument("--batches", default="1,64,256,1024,4096")
    p.add_argument("--reference-batch", type=int, default=256)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--sections", default="overhead,latency,reference,precision")
    p.add_argument("--archs", default="joint,stagewise")
    p.add_argument("--attention", default="auto", choices=LAYOUTS,
                   help="the blocks' attention layout (auto: the backend's fastest); "
                        "applies to the overhead and latency sections")
    p.add_argument("--latency-steps", default=str(K),
                   help="comma-separated solver steps K at which the latency section times the batch-1 chunk")
    p.add_argument("--out", default="results/benchmarks/guidance.json")
    a = p.parse_args(argv)
    sections = set(a.sections.split(","))
    batches = [int(b) for b in a.batches.split(",")]
    record = {"task": a.task, "K": K, "attention": a.attention, "overhead": [], "latency": [], "precision": []}
    out = pathlib.Path(a.out)
    save = saver(out, "benchmarks.guidance")  # after every section and batch: a time limit keeps what was measured
    for arch in a.archs.split(","):
        graphdef, params, _, cfg, source = default_model(a.task, arch)
        record[f"{arch}_model"] = {"source": source, "config": cfg.to_dict()}
        if "latency" in sections:
            for k in (int(v) for v in a.latency_steps.split(",")):
                for n in (1, 2):  # every solver step evaluates the model / every second one (Jacobian reuse)
                    record["latency"].append(latency(graphdef, params, cfg, a.repeats, native_every=n,
                                                     attention=a.attention, num_steps=k))
            save(record)
        if "overhead" in sections:
            overhead(graphdef, params, cfg, batches, a.repeats, a.attention, record["overhead"], lambda: save(record))
        if arch == "joint" and "reference" in sections:
            record["reference"] = reference_vs_ours(graphdef, params, cfg, a.reference_batch, a.repeats)
            save(record)
        if "precision" in sections:
            record["precision"].append(precision(a.task, arch, max(batches), a.repeats))
            save(record)
    record["peak_memory_bytes"] = peak_memory()
    write(out, record, "benchmarks.guidance")


if __name__ == "__main__":
    main()
