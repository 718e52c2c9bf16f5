"""The spliced-context arms side by side: FBFM's and its no-refresh ablation's paired gap to RTC, and the
synchronous chunk's success, by recipe and splice fraction (campaign results/splice).

    python -m benchmarks.splice_summary [--root results/splice]

Reads the evaluation records `<family><suffix>.json` (suffix "", "_f25", "_f50": splice fraction 0, 1/4, 1/2)
and writes `splice_gap.json` (the table, with each gap's 95% interval from the paired outcomes) and
`splice_gap.png` beside them.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib

# run-name prefix -> (recipe, the control's run name); the spliced arms are PREFIX_f25 and PREFIX_f50
FAMILIES = {"c0": ("ball_stop calm0", "c0"), "sm": ("ball_stop observed, measured input", "sm"),
            "L": ("ball_stop listen", "L0"), "p": ("push", "p0")}
FRACTIONS = {"": 0.0, "_f25": 0.25, "_f50": 0.5}


def paired_gap(wins: int, losses: int, n: int) -> tuple[float, float]:
    """The paired difference of success rates (B - A) from the discordant counts and its normal-approximation
    95% half-width: var = ((wins + losses) / n - d^2) / n."""
    d = (wins - losses) / n
    return d, 1.96 * math.sqrt(max((wins + losses) / n - d * d, 0.0) / n)


def summarise(root: pathlib.Path) -> list[dict]:
    table = []
    for prefix, (label, control) in FAMILIES.items():
        for suffix, fraction in FRACTIONS.items():
            path = root / f"{prefix + suffix if suffix else control}.json"
            if not path.is_file():
                continue
            rows = {r["method"]: r for r in json.loads(path.read_text())["rows"]}
            entry = {"run": path.stem, "recipe": label, "splice_fraction": fraction,
                     **{f"{m}_success": rows[m]["success"] for m in rows},
                     **{f"{m}_clipped_fraction": rows[m]["clipped_fraction"] for m in rows}}
            for m in ("fbfm", "fbfm_own_context"):
                gap, half = paired_gap(rows[m]["vs_rtc_wins"], rows[m]["vs_rtc_losses"], rows[m]["episodes"])
                entry |= {f"{m}_minus_rtc": gap, f"{m}_minus_rtc_ci95": half, f"{m}_vs_rtc_p": rows[m]["vs_rtc_p"]}
            table.append(entry)
    return table


def plot(table: list[dict], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_gap, ax_sync) = plt.subplots(1, 2, figsize=(11, 4))
    for i, (label, _) in enumerate(FAMILIES.values()):
        rows = [r for r in table if r["recipe"] == label]
        if not rows:
            continue
        x = [r["splice_fraction"] + 0.012 * (i - 1.5) for r in rows]
        ax_gap.errorbar(x, [100 * r["fbfm_minus_rtc"] for r in rows],
                        yerr=[100 * r["fbfm_minus_rtc_ci95"] for r in rows], marker="o", capsize=3, label=label)
        ax_sync.plot([r["splice_fraction"] for r in rows], [100 * r["sync_success"] for r in rows], marker="o",
                     label=label)
    ax_gap.axhline(0, color="grey", lw=0.8)
    ax_gap.set(xlabel="splice fraction (fbfm train --splice-fraction)", ylabel="FBFM - RTC, points (95% interval)",
               title="FBFM against RTC, 1000 paired episodes, delay 8")
    ax_sync.set(xlabel="splice fraction", ylabel="synchronous success, %", title="The model itself (sync)")
    for ax in (ax_gap, ax_sync):
        ax.set_xticks(list(FRACTIONS.values()))
        ax.grid(alpha=0.3)
    ax_gap.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_summary(root: pathlib.Path, stem: str, doc: str, module: str, table: list[dict], plot_fn) -> None:
    """`<root>/<stem>.json` (the module docstring's first paragraph as purpose, the table, provenance) and
    `<stem>.png` from `plot_fn(table, path)`."""
    from fbfm_jax.apps import provenance

    record = {"purpose": doc.split("\n\n")[0].replace("\n", " "), "table": table,
              "provenance": provenance.record(f"python -m {module} --root {root}")}
    root.mkdir(parents=True, exist_ok=True)
    (root / f"{stem}.json").write_text(json.dumps(record, indent=1) + "\n")
    plot_fn(table, root / f"{stem}.png")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", default="results/splice")
    args = parser.parse_args(argv)
    root = pathlib.Path(args.root)
    table = summarise(root)
    if not table:
        raise SystemExit(f"no evaluation records of the splice arms under {root}")
    write_summary(root, "splice_gap", __doc__, "benchmarks.splice_summary", table, plot)
    for r in table:
        print(f"{r['run']:8s} sync {100 * r['sync_success']:5.1f}  FBFM-RTC {100 * r['fbfm_minus_rtc']:+5.1f} "
              f"+-{100 * r['fbfm_minus_rtc_ci95']:.1f}  own-RTC {100 * r['fbfm_own_context_minus_rtc']:+5.1f}")
    print(f"wrote {root / 'splice_gap.json'}, .png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
