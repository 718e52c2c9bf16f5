"""Closed-loop throughput of the whole `fbfm eval` program (model, guidance and MJX together).

    python -m benchmarks.closed_loop --out results/benchmarks/closed_loop_<device>.json

* Environment steps per second against the episode batch (FBFM, joint model).
* A paper-sized evaluation: 3 methods x 800 episodes x 480 steps (push_sequence
  stretched to 480 steps), run time excluding compile.
* Compile time of the evaluation program and its memory: the device's peak
  (where the backend reports one; the CPU does not) and XLA's own memory
  analysis of the compiled program (arguments + outputs + temporaries), which
  every backend gives.
* bf16 model compute against float32 on the same episodes: speed and the
  change in success.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np

from benchmarks.common import peak_memory, program_bytes, write
from fbfm_jax.apps import eval as ev
from fbfm_jax.apps import methods as M


def _runner(task: str, arch: str, dtype: str = "float32", **env):
    cfg = ev.EvalConfig(tasks=(task,), archs=(arch,), progress=False, dtype=dtype)
    cell = ev.load_eval_cell(cfg, task, arch) if not env else ev.wiring.load_cell(
        task, arch, env_overrides=env, num_steps=cfg.num_steps, min_execution=cfg.s, dtype=dtype)
    return ev.Runner(cell), cell


def throughput(task: str, arch: str, batches) -> list[dict]:
    runner, cell = _runner(task, arch)
    row = M.method_params("fbfm", cell.ckpt.config.horizon, delay=8, execution=8, kp=1.0, p_z=1.0, p_a=1.0, beta=10.0)
    out = []
    for b in batches:
        keys = ev.episode_keys(0, task, b)
        c0 = runner.compile_s
        runner([row], keys)  # compile + first run
        t0 = time.perf_counter()
        runner([row], keys)
        wall = time.perf_counter() - t0
        steps = b * cell.spec.episode_length
        out.append({"task": task, "arch": arch, "episodes": b, "run_s": wall, "compile_s": runner.compile_s - c0,
                    "env_steps_per_s": steps / wall, "program_bytes": program_bytes(runner.last_compiled)})
        print(out[-1], flush=True)
    return out


def paper_sized(arch: str, episodes: int = 800, steps: int = 480) -> dict:
    runner, cell = _runner("push_sequence", arch, episode_length=steps)
    horizon = cell.ckpt.config.horizon
    rows = [M.method_params(m, horizon, delay=8, execution=8, kp=1.0, p_z=1.0, p_a=1.0, beta=10.0)
            for m in ("none", "rtc", "fbfm")]
    keys = ev.episode_keys(0, "push_sequence", episodes)
    runner(rows, keys)
    t0 = time.perf_counter()
    res = runner(rows, keys)
    wall = time.perf_counter() - t0
    return {"arch": arch, "methods": 3, "episodes_per_method": episodes, "steps": steps, "run_s": wall,
            "compile_s": runner.compile_s, "env_steps_per_s": 3 * episodes * steps / wall,
            "success": [float(np.mean(r["success"])) for r in res], "peak_memory_bytes": peak_memory(),
            "program_bytes": program_bytes(runner.last_compiled)}


def precision(task: str, arch: str, episodes: int) -> dict:
    out = {}
    for dtype in ("float32", "bfloat16"):
        runner, cell = _runner(task, arch, dtype)
        row = M.method_params("fbfm", cell.ckpt.config.horizon, delay=8, execution=8, kp=1.0, p_z=1.0, p_a=1.0,
                              beta=10.0)
        keys = ev.episode_keys(0, task, episodes)
        runner([row], keys)
        t0 = time.perf_counter()
        (res,) = runner([row], keys)
        out[dtype] = {"run_s": time.perf_counter() - t0, "success": res["success"]}
    a, b = out["float32"]["success"], out["bfloat16"]["success"]
    from fbfm_jax import stats

    ps = stats.paired_summary(a, b)
    return {"task": task, "arch": arch, "episodes": episodes, "float32_run_s": out["float32"]["run_s"],
            "bfloat16_run_s": out["bfloat16"]["run_s"], "float32_success": ps.rate_a, "bfloat16_success": ps.rate_b,
            "mcnemar_p": ps.p_value, "discordant": ps.a_only + ps.b_only}


SECTIONS = ("throughput", "paper_sized", "precision")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="push")
    p.add_argument("--batches", default="64,256,1024,4096")
    p.add_argument("--paper-episodes", type=int, default=800)
    p.add_argument("--precision-episodes", type=int, default=1024)
    p.add_argument("--sections", default=",".join(SECTIONS),
                   help=f"comma-separated subset of {','.join(SECTIONS)} (e.g. throughput alone on the CPU)")
    p.add_argument("--out", default="results/benchmarks/closed_loop.json")
    a = p.parse_args(argv)
    sections = a.sections.split(",")
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        p.error(f"--sections: unknown {unknown}; allowed: {', '.join(SECTIONS)}")
    record = {}
    if "throughput" in sections:
        record["throughput"] = throughput(a.task, "joint", [int(b) for b in a.batches.split(",")])
    if "paper_sized" in sections:
        record["paper_sized"] = paper_sized("joint", a.paper_episodes)
        print(record["paper_sized"], flush=True)
    if "precision" in sections:
        record["precision"] = precision(a.task, "joint", a.precision_episodes)
        print(record["precision"], flush=True)
    record["peak_memory_bytes"] = peak_memory()
    write(pathlib.Path(a.out), record, "benchmarks.closed_loop")


if __name__ == "__main__":
    main()
