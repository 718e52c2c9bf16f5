"""What XLA compiles each scan variant into: fusions, dots and transposes in the optimised program.

    python -m benchmarks.hlo_counts --batch 1 --variants plain,_tokens,_heads,_reduce

A backend's own count of the kernels a program is made of, without a profiler:
the optimised HLO of each 10-evaluation scan of `benchmarks.latency_breakdown`
(unguided and FBFM-guided, joint model), counted by instruction kind. On a GPU
most fusions and every dot (`gemm_fusion`, cuBLAS custom calls) become one
kernel launch each; on the CPU the counts say what XLA:CPU emits, which is a
different program, so compare variants within one backend only.
"""

from __future__ import annotations

import argparse
import collections
import pathlib
import re

import jax

from benchmarks.common import default_model, write
from benchmarks.latency_breakdown import VARIANTS, scan_variant_programs

_KINDS = {  # kind -> regex over the instructions of the optimised HLO text
    "fusions": r"= \S+ fusion\(",
    "dots": r"= \S+ dot\(",
    "custom_calls": r"= \S+ custom-call\(",
    "transposes": r"= \S+ transpose\(",
}


def counts(hlo: str) -> dict:
    """Instructions of each kind in an HLO module's text (fused computations' bodies included)."""
    return {k: len(re.findall(rx, hlo)) for k, rx in _KINDS.items()}


def custom_call_targets(hlo: str) -> dict:
    """How often each custom-call target (a cuBLAS GEMM, a Triton kernel, ...) occurs in an HLO module's text.

    A GPU profile names custom-call kernels only as `custom-call`; the optimised program says what they run.
    """
    found = collections.Counter(re.findall(r"custom-call\(.*?custom_call_target=\"([^\"]+)\"", hlo))
    return dict(sorted(found.items()))


def run(task: str, batch: int, variants, dump: pathlib.Path | None = None) -> dict:
    """Counts per program; with `dump`, each program's optimised HLO is written there as NAME_bBATCH.hlo.txt."""
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    graphdef, params, _, cfg, source = default_model(task, "joint")
    rows = {}
    if dump is not None:
        dump.mkdir(parents=True, exist_ok=True)
    for name, (fn, args) in scan_variant_programs(graphdef, params, cfg, batch, variants).items():
        hlo = jax.jit(fn).lower(*args).compile().as_text()
        rows[name] = {**counts(hlo), "custom_call_targets": custom_call_targets(hlo)}
        if dump is not None:
            (dump / f"{name}_b{batch}.hlo.txt").write_text(hlo)
        print(name, rows[name], flush=True)
    return {"model": source, "batch": batch, "device": jax.devices()[0].device_kind, "programs": rows}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="push")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--variants", default="plain,_tokens,_heads,_reduce",
                   help=f"latency_breakdown VARIANTS to compile ('plain' is the unsuffixed scan); "
                        f"of {[v[0] or 'plain' for v in VARIANTS]}")
    p.add_argument("--out", default="results/benchmarks/cpu/hlo_counts.json")
    p.add_argument("--dump", type=pathlib.Path, default=None,
                   help="folder to write each program's optimised HLO text into (NAME_bBATCH.hlo.txt)")
    a = p.parse_args(argv)
    names = {"" if n == "plain" else n for n in a.variants.split(",")}
    if names - {v[0] for v in VARIANTS}:
        p.error(f"--variants must name some of {[v[0] or 'plain' for v in VARIANTS]}; got {a.variants!r}")
    write(pathlib.Path(a.out), run(a.task, a.batch, tuple(v for v in VARIANTS if v[0] in names), a.dump),
          "benchmarks.hlo_counts")


if __name__ == "__main__":
    main()
