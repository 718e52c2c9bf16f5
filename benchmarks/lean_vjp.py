"""Does the blocks' hand-written GELU / softmax derivative change what FBFM does in the closed loop?

    python -m benchmarks.lean_vjp --episodes 100 --out results/benchmarks/cpu/lean_vjp.json

`models.layers.DiTBlock.lean_vjp` (on by default) keeps the forward pass
bitwise and changes the guidance VJP only by float32 rounding (tests). This
runs the same `fbfm eval` twice on the same paired episodes, once with the
default and once with JAX's own derivatives (`lean_vjp` off), each in its own
process (so that no compiled program is shared), and reports the paired
comparison of the two stores (`fbfm compare`). The stores go to `--store-dir`
and resume like any `fbfm eval` run.
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys

from benchmarks.common import write
from fbfm_jax.apps import compare

_RUN = ("import models.layers as L; L.DiTBlock.lean_vjp = {lean}; "
        "from fbfm_jax.apps import cli; raise SystemExit(cli.main({argv}))")


def run(task: str, arch: str, method: str, episodes: int, kp: float, store_dir: pathlib.Path) -> dict:
    stores = {}
    for name, lean in (("autodiff", False), ("lean", True)):
        argv = ["eval", "--tasks", task, "--archs", arch, "--methods", method, "--episodes", str(episodes),
                "--kp", str(kp), "--no-progress", "--name", name, "--out", str(store_dir)]
        subprocess.run([sys.executable, "-c", _RUN.format(lean=lean, argv=argv)], check=True)
        stores[name] = str(store_dir / name)
    r = compare.compare(compare.CompareConfig(a=stores["autodiff"], b=stores["lean"], cell=f"{task}/{arch}",
                                              method=method))
    print(f"autodiff {r['a']['successes']}/{episodes}, lean {r['b']['successes']}/{episodes}; only lean solved "
          f"{r['b_only']}, only autodiff solved {r['a_only']}; exact McNemar p = {r['p_value']:.3g}", flush=True)
    return {"task": task, "arch": arch, "method": method, "kp": kp, "comparison": r}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="push")
    p.add_argument("--arch", default="joint")
    p.add_argument("--method", default="fbfm")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--kp", type=float, default=1.0)
    p.add_argument("--store-dir", default="results/lean_vjp")
    p.add_argument("--out", default="results/benchmarks/cpu/lean_vjp.json")
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error(f"--episodes must be >= 1, got {a.episodes}")
    record = run(a.task, a.arch, a.method, a.episodes, a.kp, pathlib.Path(a.store_dir))
    write(pathlib.Path(a.out), record, "benchmarks.lean_vjp")


if __name__ == "__main__":
    main()
