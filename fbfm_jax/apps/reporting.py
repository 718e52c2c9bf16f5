"""Tables, files and plots of the applications (host side)."""

from __future__ import annotations

import csv
import json
import math
import pathlib

import numpy as np

from fbfm_jax.io import atomic_write


def write_npz(path: pathlib.Path, arrays: dict) -> None:
    atomic_write(path, lambda f: np.savez(f, **arrays), binary=True)


def save_figure(fig, path: pathlib.Path) -> None:
    """A matplotlib figure as a PNG, written atomically like every other result file."""
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120), binary=True)


def write_json(path: pathlib.Path, record: dict) -> None:
    text = json.dumps(record, indent=2, default=_jsonable) + "\n"
    atomic_write(path, lambda f: f.write(text))


def _jsonable(x):
    try:
        return x.tolist()
    except AttributeError:
        return str(x)


def write_csv(path: pathlib.Path, rows: list[dict]) -> None:
    fields = []
    for r in rows:
        fields += [k for k in r if k not in fields]

    def write(f):
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)

    atomic_write(path, write)


def _fmt(x) -> str:
    if isinstance(x, float):
        if math.isnan(x):
            return "nan"
        return f"{x:.3g}" if (abs(x) < 1e-2 or abs(x) >= 1e4) and x != 0 else f"{x:.3f}"
    return str(x)


def table(rows: list[dict], columns=None) -> str:
    """A plain-text table of the main columns."""
    columns = columns or ["task", "arch", "method", "successes", "episodes", "success", "ci_low", "ci_high",
                          "vs_rtc_p", "vs_none_p", "mean_length", "max_action_norm", "state_error", "prefix_error",
                          "correction_z", "correction_a", "rejected_updates"]
    columns = [c for c in columns if any(c in r for r in rows)]
    cells = [[_fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    line = lambda vals: "  ".join(v.rjust(w) for v, w in zip(vals, widths, strict=True))  # noqa: E731
    return "\n".join([line(columns), line(["-" * w for w in widths])] + [line(r) for r in cells])


def plot_success(path: pathlib.Path, rows: list[dict], title: str = "") -> None:
    """Success rate by method with Wilson 95% intervals, one panel per task, bars per architecture."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    archs = list(dict.fromkeys(r["arch"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.2 + 1.1 * len(methods) * len(tasks), 3.4), squeeze=False)
    width = 0.8 / len(archs)
    for ax, task in zip(axes[0], tasks, strict=True):
        for j, arch in enumerate(archs):
            sel = {r["method"]: r for r in rows if r["task"] == task and r["arch"] == arch}
            xs = [i + (j - (len(archs) - 1) / 2) * width for i, m in enumerate(methods) if m in sel]
            ys = [sel[m]["success"] for m in methods if m in sel]
            # Clipped at 0: at a rate of 0 or 1 the Wilson bound equals the rate up to rounding.
            lo = [max(0.0, sel[m]["success"] - sel[m]["ci_low"]) for m in methods if m in sel]
            hi = [max(0.0, sel[m]["ci_high"] - sel[m]["success"]) for m in methods if m in sel]
            ax.bar(xs, ys, width=width * 0.9, yerr=[lo, hi], capsize=3, label=arch)
        n = max((r["episodes"] for r in rows if r["task"] == task), default=0)
        ax.set_title(f"{task} (n = {n} per bar)")
        ax.set_xticks(range(len(methods)))
        ax.set_xticklabels(methods, rotation=30)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("success rate (Wilson 95%)")
        if len(archs) > 1:
            ax.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
