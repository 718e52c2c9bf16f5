"""Timing helpers and the default models of the benchmarks."""

from __future__ import annotations

import dataclasses
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp

ROOT = pathlib.Path(__file__).resolve().parents[1]


def timeit(fn, *args, repeats: int = 20, warmup: int = 2) -> dict:
    """Median wall time of `fn(*args)` (blocked until ready), after warm-up calls."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "repeats": repeats}


def compile_timed(fn, *args):
    """AOT-compiles `fn` for `args`; returns (compiled, seconds)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def default_model(task: str, arch: str, dtype: str = "float32"):
    """The shipped checkpoint of (task, arch) if present, else a fresh model of the default config.

    Returns (graphdef, params, normalizer, config, source).
    """
    from flax import nnx

    from models import checkpoint, wam
    from models.normalize import Normalizer

    path = ROOT / "checkpoints" / f"{task}_{arch}.ckpt"
    if path.is_file():
        ck = checkpoint.load(path)
        cfg = dataclasses.replace(ck.config, dtype=dtype)
        graphdef = nnx.split(wam.build(cfg), nnx.Param)[0]
        return graphdef, ck.params, ck.normalizer, cfg, str(path.relative_to(ROOT))
    from models.config import WAMConfig
    from sim import registry

    env = registry.load(task)
    cfg = WAMConfig(arch=arch, d_z=env.latent_size, d_a=env.action_size, d_c=env.condition_size, horizon=24,
                    dtype=dtype)
    graphdef, params = nnx.split(wam.build(cfg), nnx.Param)
    z, a, c = jnp.zeros(cfg.d_z), jnp.zeros(cfg.d_a), jnp.zeros(cfg.d_c)
    return graphdef, nnx.to_pure_dict(params), Normalizer(z - 1, z + 1, a - 1, a + 1, c - 1, c + 1), cfg, "fresh init"


def peak_memory() -> int | None:
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def program_bytes(compiled) -> int | None:
    """XLA's memory analysis of a compiled program: arguments + outputs + temporaries (aliased bytes once).

    Available on every backend (the CPU reports no device peak), it is what the
    program itself needs, without the allocator's fragmentation or other live buffers.
    """
    m = compiled.memory_analysis() if compiled is not None else None
    if m is None:
        return None
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes - m.alias_size_in_bytes)


def write(path: pathlib.Path, record: dict, module: str | None = None) -> None:
    import sys

    from fbfm_jax.apps import provenance, reporting

    command = " ".join(["python -m " + (module or pathlib.Path(sys.argv[0]).stem)] + sys.argv[1:])
    reporting.write_json(path, {"provenance": provenance.record(command), **record})
    print(f"wrote {path}", flush=True)


def saver(path: pathlib.Path, module: str):
    """`save(record)` for a benchmark's rows as they are measured: the record is rewritten (atomically) with
    `"partial": true` after each row, so a run stopped by its time limit keeps what it measured; the
    benchmark's last `write` drops the flag."""
    return lambda record: write(path, {**record, "partial": True}, module)
