"""Which episodes each method solves: an evaluation store's outcomes split by the episode's kick.

    python -m benchmarks.outcome_split results/revealed/cpu_ocr [--bin 5]

`fbfm eval` pairs its episodes by key (`fbfm_jax.apps.runner.episode_keys`) and each episode draws its
disturbance at reset, so the kick step of every stored episode follows from the store's `config.json` without a
model. For each cell (task x arch) of the store this writes, beside it or under --out, `<store>_by_kick.json`: per
method the success, mean clipped fraction and largest action norm over the episodes without a kick and over each bin of
kick steps, with the bin's episode count; and `<store>_by_kick.png`, success per bin and method.

The record also holds, per cell, each method's predicted-state error per slot (`state_error_slots`: the MSE of
the chunk's i-th state slot against the latent realized `state_stride * (i + 1)` steps after the chunk's launch,
`fbfm_jax.apps.wiring.episode_metrics`) over the episodes without a kick and over the kicked ones, and
`<store>_by_kick_slots.png` plots it against the slot's offset: where guidance on the observed slots pulls the
rest of the chunk's states, which its success split alone cannot show.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

FIELDS = ("success", "clipped_fraction", "max_action_norm", "state_error_slots")


def kick_steps(task: str, seed: int, episodes: int, disturb: str) -> np.ndarray:
    """int [episodes]: the control step of each evaluation episode's kick, -1 where it has none."""
    import jax

    from fbfm_jax.apps import config as C
    from fbfm_jax.apps.runner import episode_keys
    from fbfm_jax.rollout import split_episode_key
    from sim import registry

    env = registry.load(task, C.env_overrides(disturb) or None)
    reset = jax.jit(jax.vmap(lambda k: env.reset(split_episode_key(k)[0]).info["disturb_time"]))
    return np.asarray(reset(episode_keys(seed, task, episodes)))


def outcomes(store: pathlib.Path, task: str, arch: str, methods, episodes: int, batch: int) -> dict:
    """{method: {field: [episodes]}} of one cell, its chunks concatenated in episode order."""
    from fbfm_jax.apps import store as S

    out = {m: {f: [] for f in FIELDS} for m in methods}
    for group in S.groups(methods):
        for start, _ in S.chunks(episodes, batch):
            path = S.chunk_path(store, task, arch, group, start)
            if not path.is_file():
                raise FileNotFoundError(f"{path}: the store lacks this chunk; rerun its `fbfm eval` command")
            with np.load(path) as z:
                for m in group:
                    for f in FIELDS:
                        out[m][f].append(z[f"{m}/{f}"])
    return {m: {f: np.concatenate(v) for f, v in fields.items()} for m, fields in out.items()}


def split(kick: np.ndarray, results: dict, width: int) -> list[dict]:
    """Rows: the episodes without a kick, then each bin [lo, lo + width) of kick steps that holds episodes."""
    if width < 1:
        raise ValueError(f"--bin must be an integer >= 1; got {width}")
    groups = [("no kick", kick < 0)]
    kicked = kick[kick >= 0]
    if kicked.size:
        for lo in range(int(kicked.min()) // width * width, int(kicked.max()) + 1, width):
            groups.append((f"{lo}-{lo + width - 1}", (kick >= lo) & (kick < lo + width)))
    rows = []
    for label, sel in groups:
        if not sel.any():
            continue
        rows.append({"kick": label, "episodes": int(sel.sum()), **{
            m: {"success": float(r["success"][sel].mean()),
                "clipped_fraction": float(r["clipped_fraction"][sel].mean()),
                "max_action_norm": float(r["max_action_norm"][sel].max())} for m, r in results.items()}})
    return rows


def slot_errors(kick: np.ndarray, results: dict) -> dict:
    """{"no kick" | "kicked": {method: [n_slots] mean state MSE}} over the groups that hold episodes.

    Each episode's entry is already its mean over chunks (waves >= 1); an episode counts once here.
    """
    out = {}
    for label, sel in (("no kick", kick < 0), ("kicked", kick >= 0)):
        if sel.any():
            out[label] = {m: [float(x) for x in r["state_error_slots"][sel].mean(0)] for m, r in results.items()}
    return out


def plot_slots(slots: dict, offsets: list[int], delay: int, methods, title: str, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(slots), figsize=(5 * len(slots), 3.8), sharey=True, squeeze=False)
    for ax, (label, per_method) in zip(axes[0], slots.items(), strict=True):
        for m in methods:
            ax.plot(offsets, per_method[m], marker="o", label=m)
        ax.axvspan(offsets[0] - 1, delay + 0.5, color="0.9", zorder=0)  # slots realized while the chunk is generated
        ax.set(xlabel="slot offset from the chunk's launch (steps)", title=label, xticks=offsets)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("predicted-state MSE")
    axes[0][-1].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot(rows: list[dict], methods, title: str, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(rows)), 4))
    width = 0.8 / len(methods)
    for i, m in enumerate(methods):
        ax.bar([j + (i - (len(methods) - 1) / 2) * width for j in range(len(rows))],
               [100 * r[m]["success"] for r in rows], width, label=m)
    ax.set_xticks(range(len(rows)), [f"{r['kick']}\n(n={r['episodes']})" for r in rows], fontsize=8)
    ax.set(xlabel="kick step of the episode", ylabel="success, %", title=title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    from fbfm_jax.apps import provenance
    from fbfm_jax.io import atomic_write_text

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("store", help="an `fbfm eval` store: OUT/NAME, holding config.json and the chunks")
    parser.add_argument("--bin", type=int, default=5, help="width of the kick-step bins (control steps)")
    parser.add_argument("--state-stride", type=int, default=4,
                        help="steps between the checkpoints' state slots (their ModelConfig.state_stride)")
    parser.add_argument("--out", default="", help="folder for the record and plots (default: beside the store)")
    args = parser.parse_args(argv)
    if args.state_stride < 1:
        raise SystemExit(f"--state-stride must be an integer >= 1; got {args.state_stride}")
    store = pathlib.Path(args.store)
    if not (store / "config.json").is_file():
        raise SystemExit(f"{store}: not an `fbfm eval` store (no config.json)")
    cfg = json.loads((store / "config.json").read_text())
    cells = []
    for task in cfg["tasks"]:
        kick = kick_steps(task, cfg["seed"], cfg["episodes"], cfg["disturb"])
        for arch in cfg["archs"]:
            results = outcomes(store, task, arch, cfg["methods"], cfg["episodes"], cfg["batch"])
            rows = split(kick, results, args.bin)
            slots = slot_errors(kick, results)
            n_slots = next(iter(results.values()))["state_error_slots"].shape[1]
            offsets = [args.state_stride * (i + 1) for i in range(n_slots)]
            cells.append({"task": task, "arch": arch, "rows": rows, "slot_offsets": offsets,
                          "state_error_slots": slots})
            print(f"{task}/{arch}: {'kick':>8s} {'n':>4s} " + " ".join(f"{m[:12]:>12s}" for m in cfg["methods"]))
            for r in rows:
                print(f"{'':{len(task) + len(arch) + 2}s}{r['kick']:>8s} {r['episodes']:4d} "
                      + " ".join(f"{100 * r[m]['success']:12.1f}" for m in cfg["methods"]))
    name = store.name + "_by_kick"
    out = pathlib.Path(args.out) if args.out else store.parent
    out.mkdir(parents=True, exist_ok=True)
    command = f"python -m benchmarks.outcome_split {store} --bin {args.bin} --state-stride {args.state_stride}"
    command += f" --out {args.out}" if args.out else ""
    record = {"kind": "outcome_split", "store": str(store), "bin": args.bin, "delay": cfg["delay"], "cells": cells,
              "provenance": provenance.record(command)}
    atomic_write_text(out / f"{name}.json", json.dumps(record, indent=1) + "\n")
    for c in cells:
        suffix = "" if len(cells) == 1 else f"_{c['task']}_{c['arch']}"
        plot(c["rows"], cfg["methods"], f"{c['task']} / {c['arch']}: {store.name}, success by kick step",
             out / f"{name}{suffix}.png")
        plot_slots(c["state_error_slots"], c["slot_offsets"], cfg["delay"], cfg["methods"],
                   f"{c['task']} / {c['arch']}: {store.name}, predicted-state error per slot "
                   f"(shaded: realized within the delay {cfg['delay']})", out / f"{name}{suffix}_slots.png")
    print(f"wrote {out / name}.json, .png, _slots.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
