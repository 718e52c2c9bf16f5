"""Paired readings of sweep campaigns: the solver-steps study and the safeguarded gain grids.

    python -m benchmarks.sweep_study steps --campaign results/steps
    python -m benchmarks.sweep_study safeguards --campaign results/gains

Both read the sweep records (`fbfm sweep`) and their stores, whose points pair episode by episode (one seed, one
episode count, one disturbance setting per store), and write `<study>_study.json` with a plot beside it in
the campaign.

* `steps`: every `--param num_steps` sweep's points against its K = 10 point, with the exact McNemar p. A K
  *qualifies* in a sweep when its success is at most 1 point below K = 10's, and, if below at all, not
  significantly (p > 0.05). The chosen K is the smallest one that qualifies in every sweep of the default solver
  (Euler, the model at every step): for RTC and FBFM in every cell studied.
* `safeguards`: per cell, the kp grids under each safeguard (`kp_<safeguard>_<task>_<arch>`): whether a gain
  collapses (success below the smallest kp's minus 3 points), the largest p95 action norm, the best gain, and
  the best guarded gain against the best unguarded one on the same episodes (exact McNemar p), and with
  `--baseline CAMPAIGN ...` each best gain against RTC and NONE of the first eval store of the same checkpoint
  (by digest) in those campaigns (its first episodes, which are the sweep's: episode i is drawn from (seed,
  task, i)). A sweep on a checkpoint other than the shipped one is its own cell, named with its directory.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib

import numpy as np

from benchmarks.common import write
from fbfm_jax import stats

REFERENCE_K = 10
WITHIN = 0.01  # success may be this much below the reference (1 point)
ALPHA = 0.05
COLLAPSE = 0.03  # a gain collapses when its success is this much below the smallest gain's (3 points)
SAFEGUARDS = ("none", "trust_region", "clip")


def _records(campaign: pathlib.Path, prefix: str) -> dict[str, dict]:
    out = {}
    for path in sorted(campaign.glob(f"{prefix}*.json")):
        r = json.loads(path.read_text())
        if "rows" in r and "config" in r and (campaign / path.stem).is_dir():
            out[path.stem] = r
    return out


def _success(campaign: pathlib.Path, run: str, label: str) -> np.ndarray:
    with np.load(campaign / run / f"v_{label.replace('/', '_')}.npz") as z:
        return np.asarray(z["success"])


def qualifies(ref: np.ndarray, x: np.ndarray) -> tuple[bool, float]:
    """(whether `x` is within WITHIN of `ref` and, if below it, not significantly below; the exact McNemar p)."""
    ps = stats.paired_summary(ref, x)
    gap = ps.rate_b - ps.rate_a
    return bool(gap >= -WITHIN - 1e-12 and (gap >= 0 or ps.p_value > ALPHA)), float(ps.p_value)


def steps_study(campaign: pathlib.Path) -> dict:
    sweeps = {}
    for run, r in _records(campaign, "steps_").items():
        c = r["config"]
        labels = {int(row["value"]): row["label"] for row in r["rows"]}
        if REFERENCE_K not in labels:
            continue
        ref = _success(campaign, run, labels[REFERENCE_K])
        points = []
        for k in sorted(labels):
            ok, p = qualifies(ref, _success(campaign, run, labels[k]))
            points.append({"K": k, "success": float(np.mean(_success(campaign, run, labels[k]))),
                           "vs_K10_p": p, "qualifies": ok})
        sweeps[run] = {"task": c["task"], "arch": c["arch"], "method": c["method"], "solver": c["solver"],
                       "native_every": c["native_every"], "episodes": c["episodes"], "points": points,
                       "smallest_qualifying_K": min(pt["K"] for pt in points if pt["qualifies"])}
    default = [s for s in sweeps.values() if s["solver"] == "euler" and s["native_every"] == 1]
    common = sorted(set.intersection(*({pt["K"] for pt in s["points"] if pt["qualifies"]} for s in default))) \
        if default else []
    return {"reference_K": REFERENCE_K, "within": WITHIN, "alpha": ALPHA, "sweeps": sweeps,
            "default_solver_sweeps": len(default), "chosen_K": common[0] if common else None,
            "cells": sorted({f"{s['task']}/{s['arch']}" for s in default})}


def _digest(store: pathlib.Path, task: str, arch: str) -> str | None:
    """The checkpoint digest a store was made with (its config.json's resume key)."""
    conf = store / "config.json"
    return json.loads(conf.read_text()).get("checkpoints", {}).get(f"{task}_{arch}") if conf.is_file() else None


def _baseline(baselines, task: str, arch: str, cfg: dict, method: str, digest: str | None) -> np.ndarray | None:
    """Per-episode successes of `method` in the first eval store of (task, arch) under the `baselines` campaigns
    that pairs with a sweep of config `cfg` (same checkpoint by digest, seed, disturbances, delay, temperature; at
    least as many episodes), truncated to the sweep's."""
    from benchmarks.report_records import store_outcomes
    from fbfm_jax.apps.store import setting

    for conf in sorted(c for baseline in baselines for c in baseline.glob("*/config.json")):
        c = json.loads(conf.read_text())
        if task in c.get("tasks", ()) and arch in c.get("archs", ()) and method in c.get("methods", ()) and all(
                c.get(k) == cfg.get(k) for k in ("seed", "disturb", "delay", "execution")) \
                and setting(c, "temperature") == setting(cfg, "temperature") \
                and c["checkpoints"].get(f"{task}_{arch}") == digest and c["episodes"] >= cfg["episodes"]:
            return store_outcomes(conf.parent, f"{task}/{arch}", method)[: cfg["episodes"]]
    return None


def cell_name(cfg: dict) -> str:
    """task/arch, and the checkpoint directory when it is not the shipped one (one cell per model)."""
    from fbfm_jax.apps import wiring

    shipped = pathlib.Path(cfg.get("checkpoints", wiring.DEFAULT_CHECKPOINTS)).resolve() == \
        pathlib.Path(wiring.DEFAULT_CHECKPOINTS).resolve()
    return f"{cfg['task']}/{cfg['arch']}" + ("" if shipped else f" ({cfg['checkpoints']})")


def safeguard_study(campaign: pathlib.Path, baselines=()) -> dict:
    cells = {}
    recs = _records(campaign, "kp_")
    for run, r in recs.items():
        c = r["config"]
        if run.startswith("kp_bisect") or c.get("safeguard") not in SAFEGUARDS:
            continue
        rows = sorted(r["rows"], key=lambda row: row["value"])
        # Ties go to the gain nearest 1 on a log axis, as the bisection (fbfm_jax.apps.sweep) breaks them.
        best = max(rows, key=lambda row: (row["success"], -abs(math.log(row["value"]))))
        entry = {"run": run, "rho": c.get("rho"), "clip": c.get("clip"), "episodes": c["episodes"],
                 "kp": [row["value"] for row in rows], "success": [row["success"] for row in rows],
                 "p95_action_norm": [row["p95_action_norm"] for row in rows],
                 "clipped_fraction": [row["clipped_fraction"] for row in rows],
                 "smallest_kp_success": rows[0]["success"],
                 "collapses": [row["value"] for row in rows if row["success"] < rows[0]["success"] - COLLAPSE - 1e-12],
                 "max_p95_action_norm": max(row["p95_action_norm"] for row in rows),
                 "best_kp": best["value"], "best_label": best["label"], "best_success": best["success"],
                 "best_clipped_fraction": best["clipped_fraction"], "best_p95_action_norm": best["p95_action_norm"]}
        for m in ("rtc", "none") if baselines else ():
            ref = _baseline(baselines, c["task"], c["arch"], c, m, _digest(campaign / run, c["task"], c["arch"]))
            if ref is not None:
                ps = stats.paired_summary(ref, _success(campaign, run, best["label"]))
                entry[f"best_vs_{m}"] = {"baseline": ps.rate_a, "gap": ps.rate_b - ps.rate_a, "p": ps.p_value,
                                         "only_best": ps.b_only, "only_baseline": ps.a_only}
        cells.setdefault(cell_name(c), {})[c["safeguard"]] = entry
    for cell in cells.values():
        if "none" not in cell:
            continue
        ref = _success(campaign, cell["none"]["run"], cell["none"]["best_label"])
        for g, e in cell.items():
            if g == "none":
                continue
            ps = stats.paired_summary(ref, _success(campaign, e["run"], e["best_label"]))
            e["best_vs_unguarded_best"] = {"gap": ps.rate_b - ps.rate_a, "p": ps.p_value, "only_guarded": ps.b_only,
                                           "only_unguarded": ps.a_only}
    return {"collapse_points": COLLAPSE, "baseline": " ".join(map(str, baselines)) or None, "cells": cells}


def _pyplot():
    """matplotlib.pyplot on the file-only backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: pathlib.Path) -> None:
    from fbfm_jax.apps import reporting

    fig.tight_layout()
    reporting.save_figure(fig, path)
    plt.close(fig)


def plot_steps(study: dict, path: pathlib.Path) -> None:
    plt = _pyplot()
    cells = sorted({(s["task"], s["arch"]) for s in study["sweeps"].values()})
    fig, axes = plt.subplots(1, len(cells), figsize=(3.6 * len(cells), 3.2), squeeze=False)
    for ax, (task, arch) in zip(axes[0], cells, strict=True):
        for _, s in sorted(study["sweeps"].items()):
            if (s["task"], s["arch"]) != (task, arch):
                continue
            label = f"{s['method'].upper()} {s['solver']}" + (f" reuse {s['native_every']}" if s["native_every"] > 1
                                                              else "")
            ax.plot([p["K"] for p in s["points"]], [100 * p["success"] for p in s["points"]], marker="o",
                    label=label, ls="-" if s["method"] == "fbfm" else "--")
        ax.set_title(f"{task}/{arch}", fontsize=9)
        ax.set_xlabel("model evaluations per chunk K")
        ax.set_ylabel("success %")
        ax.legend(fontsize=6)
    _save(plt, fig, path)


def plot_safeguards(study: dict, path: pathlib.Path) -> None:
    plt = _pyplot()
    cells = sorted(study["cells"])
    fig, axes = plt.subplots(2, len(cells), figsize=(3.4 * len(cells), 5.6), squeeze=False)
    for j, cell in enumerate(cells):
        for g, e in sorted(study["cells"][cell].items()):
            axes[0, j].plot(e["kp"], [100 * s for s in e["success"]], marker="o", label=g)
            axes[1, j].plot(e["kp"], e["p95_action_norm"], marker="o", label=g)
        axes[0, j].set_title(cell, fontsize=9)
        axes[0, j].set_ylabel("success %")
        axes[1, j].set_ylabel("p95 executed action norm")
        axes[1, j].set_yscale("log")
        for ax in axes[:, j]:
            ax.set_xscale("log")
            ax.set_xlabel("kp")
            ax.legend(fontsize=7)
    _save(plt, fig, path)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("study", choices=("steps", "safeguards"))
    p.add_argument("--campaign", required=True, help="a results/ campaign holding the sweeps and their stores")
    p.add_argument("--baseline", nargs="*", default=[],
                   help="safeguards: campaigns of eval stores holding RTC and NONE (paired by checkpoint digest)")
    a = p.parse_args(argv)
    camp = pathlib.Path(a.campaign)
    study = steps_study(camp) if a.study == "steps" else safeguard_study(camp, [pathlib.Path(b) for b in a.baseline])
    name = f"{a.study}_study"
    write(camp / f"{name}.json", {"study": a.study, **study}, "benchmarks.sweep_study")
    (plot_steps if a.study == "steps" else plot_safeguards)(study, camp / f"{name}.png")


if __name__ == "__main__":
    main()
