"""The results of `fbfm eval` as rows, a table people can read, its legend and the paired tests in words."""

from __future__ import annotations

import numpy as np

from fbfm_jax import stats
from fbfm_jax.apps import methods as M

# (column, header, legend) of the printed table, in order.
COLUMNS = (
    ("task", "task", None),
    ("arch", "arch", "joint: one flow over states and actions; stagewise: a state flow, then an action flow"),
    ("method", "method", None),
    ("success", "success %", "episodes that reached the goal, with the Wilson 95% interval, over n paired episodes"),
    ("episodes", "n", None),
    ("mean_length", "steps", "mean episode length in control steps (an episode ends early at success)"),
    ("max_action_norm", "max |a|", "largest executed action norm in any episode (a guidance blow-up shows here)"),
    ("clipped_fraction", "clipped", "fraction of executed action coordinates outside [-1, 1], which the "
                                    "environment clipped (guidance past the action range)"),
    ("state_error", "state err", "mean squared error of the first predicted state slot against the realized "
                                 "state (model units)"),
    ("prefix_error", "prefix err", "RMS gap between the generated and the committed actions over the delay "
                                   "(0: the chunk continues what is already executing)"),
    ("correction_z", "corr z", "mean size of the guidance correction on the state coordinates (0: unguided)"),
    ("correction_a", "corr a", "mean size of the guidance correction on the action coordinates"),
    ("rejected_updates", "rejected", "non-finite guided updates replaced by native ones (should be 0)"),
)


def summarize(task: str, arch: str, results: dict) -> list[dict]:
    """Rows of the results table: rate, Wilson interval and paired tests per method."""
    rows = []
    for m, r in results.items():
        rs = stats.rate_summary(r["success"])
        row = {"task": task, "arch": arch, "method": m, "successes": rs.successes, "episodes": rs.n,
               "success": rs.rate, "ci_low": rs.low, "ci_high": rs.high,
               "mean_length": float(np.mean(r["length"])),
               "max_action_norm": float(np.max(r["max_action_norm"])),
               # stores written before the metric existed lack it
               "clipped_fraction": float(np.mean(r["clipped_fraction"])) if "clipped_fraction" in r else float("nan"),
               "state_error": float(np.mean(r["state_error"])),
               "prefix_error": float(np.mean(r["prefix_error"])),
               "correction_z": float(np.mean(r["correction_z"])),
               "correction_a": float(np.mean(r["correction_a"])),
               "rejected_updates": int(np.sum(r["rejected_updates"])),
               "feedback_rejected": int(np.sum(r["feedback_rejected"])),
               "promotion_mismatches": int(np.sum(r["promotion_mismatches"]))}
        for ref in ("rtc", "none"):
            if m.startswith("fbfm") and ref in results:
                ps = stats.paired_summary(results[ref]["success"], r["success"])
                row[f"vs_{ref}_p"] = ps.p_value
                row[f"vs_{ref}_wins"] = ps.b_only
                row[f"vs_{ref}_losses"] = ps.a_only
        rows.append(row)
    return rows


def _cell(row: dict, column: str) -> str:
    x = row.get(column, "")
    if column == "success":
        return f"{100 * x:.0f} [{100 * row['ci_low']:.0f}, {100 * row['ci_high']:.0f}]"
    if isinstance(x, float):
        return f"{x:.3g}" if x and (abs(x) < 1e-2 or abs(x) >= 1e4) else f"{x:.3f}"
    return str(x)


def table(rows: list[dict]) -> str:
    """The results as a plain-text table (success in %, its interval in brackets)."""
    cols = [(c, h) for c, h, _ in COLUMNS if any(c in r for r in rows)]
    cells = [[_cell(r, c) for c, _ in cols] for r in rows]
    widths = [max(len(h), *(len(row[i]) for row in cells)) for i, (_, h) in enumerate(cols)]

    def line(vals):
        return "  ".join(v.rjust(w) if i > 2 else v.ljust(w) for i, (v, w) in enumerate(zip(vals, widths, strict=True)))

    return "\n".join([line([h for _, h in cols]), line(["-" * w for w in widths])] + [line(r) for r in cells])


def legend(methods) -> str:
    """What each column and each method of the table means."""
    width = max(len(m) for m in methods)
    out = [f"{m.ljust(width)}  {M.METHODS[m].description}" for m in methods] + [""]
    out += [f"{header}: {text}" for _, header, text in COLUMNS if text]
    return "\n".join(out)


def comparisons(rows: list[dict]) -> list[str]:
    """The paired tests in words: FBFM against RTC and NONE on the same episodes, per cell."""
    out = []
    by_cell: dict[tuple, dict] = {}
    for r in rows:
        by_cell.setdefault((r["task"], r["arch"]), {})[r["method"]] = r
    for (task, arch), cell in by_cell.items():
        for m, r in cell.items():
            for ref in ("rtc", "none"):
                if f"vs_{ref}_p" not in r:
                    continue
                points = 100 * (r["success"] - cell[ref]["success"])
                out.append(f"{task}/{arch}: {m.upper()} vs {ref.upper()}: {points:+.1f} points; {r[f'vs_{ref}_wins']} "
                           f"episodes only {m.upper()} solved, {r[f'vs_{ref}_losses']} only {ref.upper()}; exact "
                           f"McNemar p = {r[f'vs_{ref}_p']:.3g} ({r['episodes']} paired episodes)")
    return out
