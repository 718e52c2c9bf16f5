"""`fbfm compare`: two evaluation stores on the same paired episodes (e.g. two checkpoints).

    fbfm compare --a results/run_a --b results/run_b --cell push/joint --method sync

`fbfm eval` draws episode `i` of a task from `(seed, task, i)`, so two stores
made with the same seed, episode count and disturbance setting hold the same
initial states and disturbances: their outcomes pair episode by episode. This
reads the per-episode successes of one method in one cell of each store and
prints both rates with Wilson intervals and the exact McNemar test of B vs A
(`fbfm_jax.stats`). Stores that do not pair are refused with the reason.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Literal

import numpy as np

from fbfm_jax import stats
from fbfm_jax.apps import eval as ev
from fbfm_jax.apps import flags
from fbfm_jax.apps import methods as M
from fbfm_jax.apps.config import Method

# Settings that fix which episodes a store holds; everything else may differ.
PAIRING_KEYS = ("seed", "episodes", "disturb")


@dataclasses.dataclass(frozen=True)
class CompareConfig:
    """Paired comparison of one method's success in one cell of two `fbfm eval` stores."""

    a: str
    """store directory of the reference run (results/NAME of an `fbfm eval`)"""
    b: str
    """store directory of the run compared with it"""
    cell: str = "push/joint"
    """the compared cell, TASK/ARCH (e.g. push/joint)"""
    method: Method = "sync"
    """a method both stores evaluated (of A, and of B unless --method-b)"""
    method_b: Literal[Method, ""] = ""
    """the method of B ('' : the same as --method)"""

    def __post_init__(self):
        if self.cell.count("/") != 1 or not all(self.cell.split("/")):
            raise flags.FlagError("cell", "TASK/ARCH, e.g. push/joint", self.cell)
        flags.choice("method", self.method, tuple(M.METHODS))
        if self.method_b:
            flags.choice("method_b", self.method_b, tuple(M.METHODS))


def _config(store: pathlib.Path) -> dict:
    path = ev.config_path(store)
    if not path.is_file():
        raise ValueError(f"{store} is not an `fbfm eval` store (no {path.name})")
    return json.loads(path.read_text())


def load_outcomes(store: str | pathlib.Path, cell: str, method: str, field: str = "success") -> np.ndarray:
    """Per-episode `field` of `method` in `cell` of an eval store, in episode order."""
    store = pathlib.Path(store)
    task, arch = cell.split("/")
    cfg = _config(store)
    if task not in cfg.get("tasks", ()) or arch not in cfg.get("archs", ()):
        raise ValueError(f"{store} holds tasks {cfg.get('tasks')} x archs {cfg.get('archs')}; no cell {cell!r}")
    group = next((g for g in ev.groups(cfg.get("methods", ())) if method in g), None)
    if group is None:
        raise ValueError(f"{store} has no results of method {method!r} in {cell} (methods: {cfg.get('methods')})")
    parts = []
    for start, _ in ev.chunks(cfg["episodes"], cfg.get("batch", 0)):
        path = ev.chunk_path(store, task, arch, group, start)
        if not path.is_file():
            raise ValueError(f"{store} lacks {path.name}: the run is incomplete (resume it with the same "
                             f"`fbfm eval` command)")
        with np.load(path) as z:
            parts.append(z[f"{method}/{field}"])
    return np.concatenate(parts)


def compare(cfg: CompareConfig) -> dict:
    """Rates, intervals and the exact McNemar test of B against A."""
    ca, cb = _config(pathlib.Path(cfg.a)), _config(pathlib.Path(cfg.b))
    for k in PAIRING_KEYS:
        if ca.get(k) != cb.get(k):
            raise ValueError(f"the stores do not pair: {k} is {ca.get(k)!r} in A and {cb.get(k)!r} in B")
    method_b = cfg.method_b or cfg.method
    a = load_outcomes(cfg.a, cfg.cell, cfg.method)
    b = load_outcomes(cfg.b, cfg.cell, method_b)
    ra, rb, ps = stats.rate_summary(a), stats.rate_summary(b), stats.paired_summary(a, b)
    return {"cell": cfg.cell, "episodes": int(a.size),
            "a": {"store": cfg.a, "method": cfg.method, "successes": ra.successes, "rate": ra.rate,
                  "ci": [ra.low, ra.high], "checkpoints": ca.get("checkpoints")},
            "b": {"store": cfg.b, "method": method_b, "successes": rb.successes, "rate": rb.rate,
                  "ci": [rb.low, rb.high], "checkpoints": cb.get("checkpoints")},
            "difference": ps.difference, "b_only": ps.b_only, "a_only": ps.a_only, "p_value": ps.p_value}


def main(cfg: CompareConfig) -> int:
    r = compare(cfg)
    for side in ("a", "b"):
        s = r[side]
        print(f"{side.upper()}: {s['store']} [{s['method']}]  {s['successes']}/{r['episodes']} = {s['rate']:.3f} "
              f"[{s['ci'][0]:.3f}, {s['ci'][1]:.3f}]")
    print(f"B - A = {r['difference']:+.3f}; only B solved {r['b_only']}, only A solved {r['a_only']}; "
          f"exact McNemar p = {r['p_value']:.3g} ({cfg.cell}, {r['episodes']} paired episodes)")
    return 0
