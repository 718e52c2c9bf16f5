"""Compile times and throughput of the batched tasks: ``python -m benchmarks.sim_throughput [--batch 64]``.

For every task it times (wall clock, after ``block_until_ready``) the first
call (compile + run) and a second call of: ``jit(vmap(reset))``,
``jit(vmap(step))`` and a ``lax.scan`` of ``vmap(step)`` over ``--steps``
random actions, and reports environment steps per second of the scan. It
writes ``results/sim/timings.json``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import time
from collections.abc import Callable
from typing import Any

import jax

from sim import registry


def _timed(fn: Callable, *args) -> tuple[float, float]:
    """(first call seconds incl. compile, second call seconds)."""
    started = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - started
    started = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return first, time.perf_counter() - started


def benchmark_task(name: str, batch: int, steps: int) -> dict[str, Any]:
    """Timings of one task (see module docstring)."""
    env = registry.load(name)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    batched_step = jax.vmap(env.step)

    @jax.jit
    def scan(states, actions):
        return jax.lax.scan(lambda s, a: (batched_step(s, a), None), states, actions)[0].obs

    reset_first, reset_again = _timed(reset, keys)
    states = reset(keys)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, batch, env.action_size), minval=-1)
    step_first, step_again = _timed(step, states, actions[0])
    scan_first, scan_again = _timed(scan, states, actions)
    return {
        "task": name,
        "batch": batch,
        "reset_compile_s": reset_first - reset_again,
        "step_compile_s": step_first - step_again,
        "scan_compile_s": scan_first - scan_again,
        "scan_steps": steps,
        "scan_run_s": scan_again,
        "env_steps_per_s": batch * steps / scan_again,
        "control_steps_per_s_per_env": steps / scan_again,
        "physics_steps_per_s": batch * steps * env.n_substeps / scan_again,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--out", default="results/sim/timings.json")
    args = parser.parse_args()
    rows = []
    for name in registry.ALL:
        row = benchmark_task(name, args.batch, args.steps)
        print(
            f"{name}: compile reset {row['reset_compile_s']:.1f} s, "
            f"step {row['step_compile_s']:.1f} s, scan {row['scan_compile_s']:.1f} s; "
            f"{row['env_steps_per_s']:.0f} env-steps/s",
            flush=True,
        )
        rows.append(row)
    report = {
        "tasks": rows,
        "device": jax.devices()[0].device_kind,
        "jax_version": jax.__version__,
        "python_version": platform.python_version(),
        "note": "wall-clock on a shared machine; compile = first call minus second call",
    }
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
