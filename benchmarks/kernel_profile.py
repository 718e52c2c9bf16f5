"""Where the batch-1 chunk's milliseconds go on the device: kernels, their count, and the gaps between them.

    python -m benchmarks.kernel_profile --out results/benchmarks/kernel_profile.json

`benchmarks.latency_breakdown` says which layer of the sampler costs what; this
says why the floor is where it is. Each program (a scan of K unguided
evaluations, a scan of K FBFM-guided evaluations, the whole FBFM chunk with the
world inside the scan, optionally the scans fully unrolled) is compiled,
warmed, then run `--runs` times under `jax.profiler.trace`; the trace's
device events give, per run of the program:

- `kernels`: kernel launches (and `memcpy`: copies, e.g. a while loop's
  predicate sent to the host every iteration);
- `busy_ms`: the union of the kernel intervals (time the device computes);
- `kernel_ms`: the kernels' durations summed, copies apart (what `top` and
  `kinds` give shares of);
- `span_ms`: the device's time for the run (its "XLA Modules" event);
- `gap_ms = span_ms - busy_ms`: device idle inside the run (launch latency,
  host round trips);
- the kernels that take the most time, with their HLO op names.

`wall_ms` is measured without the profiler, as everywhere in `benchmarks/`.
`--batch N` profiles the two scans at N episodes instead (no chunk program):
with command buffers off, the per-kind kernel times of the guided and the
unguided scan say which ops make the guided / unguided ratio exceed 2.

On a backend whose trace has no device streams (the CPU) the record says so
and carries only the wall times. Run it under different `XLA_FLAGS` to see
what command buffers or GEMM back-ends change; the flags are recorded.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import os
import pathlib
import re
import tempfile

import jax

from benchmarks.common import compile_timed, default_model, saver, timeit, write
from benchmarks.guidance import K, chunk_program
from benchmarks.latency_breakdown import VARIANTS, scan_variant_programs


def _is_copy(name: str) -> bool:
    return "memcpy" in name.lower() or "memset" in name.lower()


def device_events(trace: dict) -> tuple[list[dict], list[dict]]:
    """Complete ('X') events of the device in a Chrome-format trace: `(stream events, module events)`.

    Device processes are those named `/device:GPU:*` (or TPU). Their threads
    named `Stream ...` carry the kernels and copies; the thread "XLA Modules"
    one event per execution of a compiled program (its device span). The
    thread "XLA Ops" summarises the stream work per HLO op and is skipped, so
    nothing counts twice.
    """
    pids, threads = set(), {}
    for e in trace["traceEvents"]:
        name = e.get("args", {}).get("name", "")
        if e.get("ph") == "M" and e.get("name") == "process_name" and name.startswith(("/device:GPU", "/device:TPU")):
            pids.add(e["pid"])
    for e in trace["traceEvents"]:
        if e.get("ph") == "M" and e.get("name") == "thread_name" and e["pid"] in pids:
            threads[(e["pid"], e["tid"])] = e.get("args", {}).get("name", "")
    streams, modules = [], []
    for e in trace["traceEvents"]:
        if e.get("ph") != "X":
            continue
        thread = threads.get((e.get("pid"), e.get("tid")))
        if thread is None:
            continue
        if thread.startswith("Stream"):
            streams.append(e)
        elif thread == "XLA Modules":
            modules.append(e)
    return streams, modules


def _union_us(intervals) -> float:
    """Length of the union of `(start, end)` intervals (overlapping kernels of several streams count once)."""
    total, end = 0.0, float("-inf")
    for s, e in sorted(intervals):
        if e > end:
            total += e - max(s, end)
            end = e
    return total


def summarise(streams: list[dict], modules: list[dict], runs: int, top: int = 12) -> dict:
    """Per-run statistics of the device events of `runs` runs of one program (trace times in microseconds).

    `span_ms`: the mean device span of one run (its "XLA Modules" event);
    where the trace has no module events, the stretch from the first to the
    last stream event divided by `runs`, an upper bound that includes the
    host's time between runs (`span_kind` says which).
    """
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    kernels = [e for e in streams if not _is_copy(e["name"])]
    copies = [e for e in streams if _is_copy(e["name"])]
    if not kernels:
        return {"device_trace": False}
    iv = [(e["ts"], e["ts"] + e["dur"]) for e in streams]
    busy = _union_us(iv) / runs
    if modules:
        span, span_kind = sum(e["dur"] for e in modules) / len(modules), "module"
    else:
        span, span_kind = (max(e for _, e in iv) - min(s for s, _ in iv)) / runs, "upper_bound"
    kernel_us = sum(e["dur"] for e in kernels)
    by_op = collections.defaultdict(lambda: [0, 0.0])
    for e in kernels:
        key = e.get("args", {}).get("hlo_op") or e["name"]
        by_op[key][0] += 1
        by_op[key][1] += e["dur"]
    ranked = sorted(by_op.items(), key=lambda kv: -kv[1][1])[:top]
    # Kinds: the op name without XLA's numeric suffix (gemm_fusion_dot.17 -> gemm_fusion_dot), so that a
    # program of many small distinct fusions still shows which kind of kernel holds the time.
    by_kind = collections.defaultdict(lambda: [0, 0.0])
    for k, (n, t) in by_op.items():
        kind = re.sub(r"[._]\d+$", "", k)
        by_kind[kind][0] += n
        by_kind[kind][1] += t
    kinds = sorted(by_kind.items(), key=lambda kv: -kv[1][1])[:top]
    durs = sorted(e["dur"] for e in kernels)
    return {
        "device_trace": True,
        "kernels": len(kernels) / runs,
        "memcpy": len(copies) / runs,
        "busy_ms": busy / 1e3,
        "kernel_ms": kernel_us / runs / 1e3,  # the kernels' durations summed (copies apart): what shares divide
        "span_ms": span / 1e3,
        "span_kind": span_kind,
        "gap_ms": max(span - busy, 0.0) / 1e3,
        "median_kernel_us": durs[len(durs) // 2],
        "top": [{"op": k, "per_run": n / runs, "mean_us": t / n, "share": t / kernel_us} for k, (n, t) in ranked],
        "kinds": [{"kind": k, "per_run": n / runs, "share": t / kernel_us} for k, (n, t) in kinds],
    }


def profile(fn, args, runs: int) -> dict:
    """Traces `runs` runs of the compiled `fn(*args)` and summarises its device events."""
    jax.block_until_ready(fn(*args))
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            for _ in range(runs):
                jax.block_until_ready(fn(*args))
        traces = sorted(pathlib.Path(d).glob("plugins/profile/*/*.trace.json.gz"))
        if not traces:
            return {"device_trace": False}
        with gzip.open(traces[-1], "rb") as f:
            trace = json.load(f)
    return summarise(*device_events(trace), runs)


def run(task: str, runs: int, repeats: int, unroll: bool, batch: int = 1, autodiff: bool = False,
        attention=(), save=None) -> dict:
    """The record; `save(record)`, if given, is called with the programs so far after each program.

    `attention`: fixed layouts (`models.policy.LAYOUTS`) to profile beside the backend's default (their scans
    and, at batch 1, their chunk)."""
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    known = {v[4] for v in VARIANTS} - {"auto"}
    if set(attention) - known:
        raise ValueError(f"attention must be some of {sorted(known)}; got {sorted(set(attention) - known)}")
    graphdef, params, _, cfg, source = default_model(task, "joint")
    # The rolled scans and, with `unroll`, the fully unrolled ones of benchmarks.latency_breakdown.
    wanted = ({""} | ({"_unroll"} if unroll else set()) | ({"_autodiff"} if autodiff else set())
              | {v[0] for v in VARIANTS if v[4] in attention})
    variants = [v for v in VARIANTS if v[0] in wanted]
    programs = scan_variant_programs(graphdef, params, cfg, batch, variants)
    if batch == 1:  # the chunk program (world in the scan) exists at batch 1 only: the latency target's setting
        programs["chunk"] = chunk_program(graphdef, params, cfg, with_world=True)
        for suffix, *_, layout in variants:
            if layout != "auto":
                programs["chunk" + suffix] = chunk_program(graphdef, params, cfg, with_world=True, attention=layout)
    out = {}
    record = {"model": source, "evaluations": K, "runs": runs, "batch": batch, "programs": out,
              "xla_flags": os.environ.get("XLA_FLAGS", ""), "device": jax.devices()[0].device_kind}
    for name, (fn, a) in programs.items():
        compiled, c_s = compile_timed(fn, *a)
        rec = {"wall_ms": 1e3 * timeit(compiled, *a, repeats=repeats)["median_s"], "compile_s": c_s,
               **profile(compiled, a, runs)}
        if rec.get("device_trace"):
            rec["evaluations"] = K
            rec["kernels_per_evaluation"] = rec["kernels"] / K
        out[name] = rec
        print(name, {k: (round(v, 3) if isinstance(v, float) else v) for k, v in rec.items() if k != "top"},
              flush=True)
        if save is not None:
            save(record)
    return record


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="push")
    p.add_argument("--runs", type=int, default=20, help="traced runs per program (>= 1)")
    p.add_argument("--repeats", type=int, default=100, help="untraced timed runs per program (>= 1)")
    p.add_argument("--no-unroll", action="store_true", help="skip the fully unrolled scans")
    p.add_argument("--autodiff", action="store_true",
                   help="also the scans with JAX's own GELU / softmax derivatives (DiTBlock.lean_vjp off)")
    p.add_argument("--attention", default="",
                   help="comma-separated fixed attention layouts to profile too, e.g. tokens,reduce")
    p.add_argument("--batch", type=int, default=1,
                   help="episodes per program (>= 1); above 1 the scans only: where the guided / unguided excess goes")
    p.add_argument("--out", default="results/benchmarks/kernel_profile.json")
    a = p.parse_args(argv)
    for name in ("runs", "repeats", "batch"):
        if getattr(a, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(a, name)}")
    out = pathlib.Path(a.out)
    layouts = [k for k in a.attention.split(",") if k]
    write(out, run(a.task, a.runs, a.repeats, not a.no_unroll, a.batch, a.autodiff, layouts,
                   saver(out, "benchmarks.kernel_profile")),
          "benchmarks.kernel_profile")


if __name__ == "__main__":
    main()
