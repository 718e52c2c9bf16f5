"""Success against the delay d: one curve per method and cell, read from `fbfm eval` records.

    python -m benchmarks.delay_curve results/flat_gpu/grid_1000_d1.json ... --out results/flat_gpu/success_vs_delay

Each record is one `fbfm eval` run at one delay (its config's `delay`); rows of
the same (task, arch, method) across the records become one curve, with the
Wilson 95% interval of each point (sync, which waits for every chunk, has no
delay and is left out). `OUT.json` holds the curves, the records it
read (path, command, commit, device, date) and its own provenance; `OUT.png`
draws one panel per cell. Points of different records are paired only where
the records share their seed and episode count, which the JSON states.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from fbfm_jax.apps import provenance
from fbfm_jax.apps.store import setting
from fbfm_jax.io import atomic_write_text

METHOD_ORDER = ("sync", "none", "rtc", "rtc_exp", "bid", "fbfm", "fbfm_exp")


# Settings that must agree across the records of one curve (only the delay and the execution horizon vary).
SHARED = ("temperature", "kp", "num_steps", "solver", "clock", "clock_stages", "disturb")


def shared_settings(records: list[dict]) -> dict:
    """The settings of SHARED the records agree on; ValueError naming the first that differs."""
    out = {}
    for key in SHARED:
        values = {setting(r["config"], key) for r in records}
        if len(values) > 1:
            raise ValueError(f"the records differ in {key} ({', '.join(map(str, sorted(values, key=str)))}): "
                             "one curve varies the delay only")
        out[key] = values.pop()
    return out


def curves(records: list[dict]) -> dict:
    """{"task/arch": {method: [{"delay", "success", "ci_low", "ci_high", "episodes", "clipped_fraction"}, ...]}}."""
    shared_settings(records)
    out: dict = {}
    for record in records:
        delay = int(record["config"]["delay"])
        for row in record["rows"]:
            if row["method"] == "sync":  # the environment waits for every chunk: sync has no delay of its own
                continue
            point = {"delay": delay, **{k: row[k] for k in ("success", "ci_low", "ci_high", "episodes")},
                     "clipped_fraction": row.get("clipped_fraction")}
            points = out.setdefault(f"{row['task']}/{row['arch']}", {}).setdefault(row["method"], [])
            if any(p["delay"] == delay for p in points):
                raise ValueError(f"two records give {row['task']}/{row['arch']}/{row['method']} at delay {delay}")
            points.append(point)
    for cell in out.values():
        for points in cell.values():
            points.sort(key=lambda p: p["delay"])
    return out


def plot(path: pathlib.Path, data: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = list(data)
    fig, axes = plt.subplots(1, len(cells), figsize=(3.2 * len(cells), 3.2), squeeze=False, sharey=True)
    for ax, cell in zip(axes[0], cells, strict=True):
        for method in sorted(data[cell], key=lambda m: METHOD_ORDER.index(m) if m in METHOD_ORDER else 99):
            pts = data[cell][method]
            d = [p["delay"] for p in pts]
            s = [100 * p["success"] for p in pts]
            err = [[100 * (p["success"] - p["ci_low"]) for p in pts],
                   [100 * (p["ci_high"] - p["success"]) for p in pts]]
            ax.errorbar(d, s, yerr=err, capsize=2, marker="o", label=method.upper())
        ax.set_xscale("log", base=2)
        ax.set_xticks(sorted({p["delay"] for pts in data[cell].values() for p in pts}))
        ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.set_title(cell, fontsize=9)
        ax.set_xlabel("delay d (execution s = d)")
    axes[0][0].set_ylabel("success % (Wilson 95% CI)")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("records", nargs="+", help="fbfm eval records (JSON), one per delay")
    p.add_argument("--out", required=True, help="output path without extension: OUT.json and OUT.png")
    args = p.parse_args(argv)
    records = [json.loads(pathlib.Path(r).read_text()) for r in args.records]
    pairing = {(r["config"]["seed"], r["config"]["episodes"]) for r in records}
    command = "python -m benchmarks.delay_curve " + " ".join(argv if argv is not None else sys.argv[1:])
    out = pathlib.Path(args.out)
    data = curves(records)
    result = {
        "provenance": provenance.record(command),
        "kind": "delay_curve",
        "paired_across_delays": len(pairing) == 1,
        "settings": shared_settings(records),
        "inputs": [{"record": path, **{k: r["provenance"].get(k) for k in ("command", "commit", "device", "date")}}
                   for path, r in zip(args.records, records, strict=True)],
        "curves": data,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out.with_suffix(".json"), json.dumps(result, indent=1))
    plot(out.with_suffix(".png"), data)
    print(f"wrote {out}.json and .png")


if __name__ == "__main__":
    main()
