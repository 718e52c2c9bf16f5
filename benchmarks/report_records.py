"""Reading the JSON records of results/<campaign>/ and rendering them as markdown tables.

A campaign is a folder `results/<campaign>/`; its runs are the `<run>.json`
records directly inside it (with `<run>.csv`, `<run>.png` and the episode
store `<run>/` beside them), or the folder's own `<campaign>.json` when the
campaign is one run whose store is the folder itself. Everything here reads
files and formats numbers: no JAX, so the pages built on it are deterministic
and quick to check.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import pathlib

# Methods in full, in the order the tables show them (fbfm_jax.apps.methods names).
METHOD_NAMES = {
    "sync": "sync", "none": "NONE", "rtc": "RTC", "rtc_exp": "RTC (exp prefix)", "bid": "BID",
    "fbfm": "FBFM", "fbfm_exp": "FBFM (exp prefix)",
}
TASK_ORDER = ("push", "ball_stop", "push_sequence", "ball_collision")

PAIRING_KEYS = ("seed", "episodes", "disturb")  # fbfm_jax.apps.compare's: they fix which episodes a store holds


def _is_run_folder(d: pathlib.Path, root: pathlib.Path) -> bool:
    """A run's own folder inside a campaign (`<campaign>/<run>/<run>.json`, the store's files beside it)."""
    return d.parent != root and (d / f"{d.name}.json").is_file()


class Campaign:
    """The records of one results/<campaign>/ folder, by run name, in either layout: `<campaign>/<run>.json`
    beside the store `<campaign>/<run>/`, or everything of a run in `<campaign>/<run>/` (`<run>.json` among the
    store's files); a campaign that is one run may be `<name>/<name>.json` itself."""

    def __init__(self, root: pathlib.Path, name: str):
        self.root, self.name, self.dir = root, name, root / name
        self.home = {}  # run -> the folder holding its record, CSV and plot
        for path in sorted(self.dir.glob("*.json")):
            if path.name != "config.json":  # a store's own configuration is no record
                self.home[path.stem] = self.dir
        for d in sorted(p for p in self.dir.glob("*/") if _is_run_folder(p, root)):
            self.home.setdefault(d.name, d)
        self.runs = {run: json.loads((d / f"{run}.json").read_text()) for run, d in sorted(self.home.items())}

    def csv_rows(self, run: str) -> list[dict] | None:
        path = self.home[run] / f"{run}.csv"
        if not path.is_file():
            return None
        with path.open() as f:
            return list(csv.DictReader(f))

    def has(self, run: str, suffix: str) -> bool:
        return (self.home[run] / f"{run}{suffix}").is_file()

    def rel(self, run: str, suffix: str = ".json") -> str:
        """The repository path of one of a run's files (`results/...`)."""
        return "results/" + (self.home[run] / f"{run}{suffix}").relative_to(self.root).as_posix()

    def store_dir(self, run: str) -> pathlib.Path | None:
        """The episode store of a run: beside its record, or the folder that holds its record."""
        home = self.home.get(run)
        for d in (None if home is None else home / run, home if home is not None and home.name == run else None):
            if d is not None and (d / "config.json").is_file():
                return d
        return None

    def store(self, run: str) -> str | None:
        d = self.store_dir(run)
        return None if d is None else "results/" + d.relative_to(self.root).as_posix()

    def checkpoints(self, run: str) -> dict[str, str]:
        """The checkpoint hashes a run's store names (cell -> sha256:...), empty without a store."""
        d = self.store_dir(run)
        used = json.loads((d / "config.json").read_text()).get("checkpoints") if d else None
        return used if isinstance(used, dict) else {}


_HASHES: dict[tuple, str] = {}


def _sha256(path: pathlib.Path) -> str:
    """"sha256:<hex>" of the file, computed once per (path, size, mtime): one generation of the docs asks for the
    shipped hashes once per record, and rehashing every checkpoint each time was most of its run time."""
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _HASHES:
        _HASHES[key] = "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()
    return _HASHES[key]


def shipped(root: pathlib.Path) -> dict[str, str]:
    """sha256 of each shipped checkpoint (cell name -> hash), as `fbfm eval` keys its stores."""
    return {p.stem: _sha256(p) for p in sorted((root.parent / "checkpoints").glob("*.ckpt"))}


def checkpoint_note(camp: Campaign, run: str, ship: dict[str, str]) -> str:
    used = camp.checkpoints(run)
    if not used:
        return ""
    other = sorted(cell for cell, h in used.items() if ship.get(cell) != h)
    return "shipped" if not other else "not the shipped: " + ", ".join(other)


def campaigns(root: pathlib.Path) -> list[str]:
    """Campaign names under `root`: every folder holding records or run folders, nested ones as `parent/child`
    (results/benchmarks/gpu). An episode store alone (config.json and chunks) and a run's own folder are parts
    of a campaign, not campaigns."""
    found = []
    for d in sorted(p for p in root.rglob("*") if p.is_dir()):
        if _is_run_folder(d, root):
            continue
        records = [f for f in d.glob("*.json") if f.name != "config.json"]
        if records or any(_is_run_folder(c, root) for c in d.glob("*/")):
            found.append(d.relative_to(root).as_posix())
    return found


def kind(record: dict) -> str:
    cells = record.get("cells")
    if isinstance(cells, list) and cells and "oracle_distance" in cells[0]:
        return "coupling"
    if record.get("kind") in ("delay_curve", "outcome_split"):
        return record["kind"]
    if "methods" in record and "rows" in record:
        return "eval"
    if "order" in record and "rows" in record:
        return "sweep"
    if "per_slot_error_cm" in record:
        return "predict"
    if "stagewise" in record and "joint" in record:
        return "mechanism"
    if "comparison" in record:
        return "paired comparison"
    if "final_val_loss" in record:
        return "training"
    if "reached_goal_a" in record:
        return "diagnosis"
    return "benchmark" if "provenance" in record else "record"


def link(path: str, text: str | None = None, depth: int = 1) -> str:
    """A markdown link to a repository path from a page `depth` folders below the root."""
    return f"[{text or path}]({'../' * depth}{path})"


def provenance(r: dict) -> str:
    p = r.get("provenance")
    if not p:
        return f"device {r.get('device', '?')}, JAX {r.get('jax', '?')}"
    return (f"{p.get('device', '?')}, JAX {p.get('jax', '?')}, commit {p.get('commit', '?')}, {p.get('date', '?')}; "
            f"command: `{p.get('command', '?')}`")


def num(x, digits=3) -> str:
    """A measured value for a table: `digits` decimals below 10, fewer above, two significant digits at extremes."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    if math.isnan(x):
        return ""
    if x == 0:
        return "0"
    if abs(x) < 10 ** -digits or abs(x) >= 1e5:
        return f"{x:.2g}"
    text = f"{x:.0f}" if abs(x) >= 100 else f"{x:.1f}" if abs(x) >= 10 else f"{x:.{digits}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def clipped(row: dict) -> str:
    """The executed action coordinates the environment clipped, in %; blank for records from before the column."""
    try:
        return f"{100 * float(row['clipped_fraction']):.1f}"
    except (KeyError, TypeError, ValueError):
        return ""


def pct(row: dict) -> str:
    return (f"{100 * float(row['success']):.1f} [{100 * float(row['ci_low']):.1f}, "
            f"{100 * float(row['ci_high']):.1f}]")


def paired(row: dict, ref: str) -> str:
    if row.get(f"vs_{ref}_wins") in (None, ""):
        return ""
    return (f"+{int(float(row[f'vs_{ref}_wins']))}/-{int(float(row[f'vs_{ref}_losses']))} "
            f"(p = {p_value(row[f'vs_{ref}_p'])})")


def p_value(p) -> str:
    """An exact test's p with two significant digits (1e-13 stays readable)."""
    return f"{float(p):.2g}"


def cells_of(record: dict, rows: list[dict]) -> dict[tuple[str, str], dict[str, dict]]:
    cells = {}
    for row in rows:
        cells.setdefault((row["task"], row["arch"]), {})[row["method"]] = row
    return dict(sorted(cells.items(), key=lambda kv: (TASK_ORDER.index(kv[0][0]) if kv[0][0] in TASK_ORDER
                                                       else len(TASK_ORDER), kv[0][1])))


def eval_table(camp: Campaign, run: str) -> list[str]:
    from fbfm_jax.apps.store import ADDED_LATER, setting  # jax; the table module itself is numpy only

    record = camp.runs[run]
    rows = camp.csv_rows(run) or record["rows"]
    out = ["| task | model | method | success % [95% CI] | vs RTC | vs NONE | state error | prefix error | "
           "max action norm | clipped % |", "|---|---|---|---|---|---|---|---|---|---|"]
    for (task, arch), methods in cells_of(record, rows).items():
        for m, row in methods.items():
            out.append(f"| {task} | {arch} | {METHOD_NAMES.get(m, m)} | {pct(row)} | {paired(row, 'rtc')} | "
                       f"{paired(row, 'none')} | {num(row['state_error'])} | {num(row['prefix_error'])} | "
                       f"{num(row['max_action_norm'], 2)} | {clipped(row)} |")
    cfg = record.get("config", {})
    shown = {k: cfg[k] for k in ("delay", "execution", "disturb", "kp", "p_z", "num_steps", "solver", "clock",
                                 "native_every", "seed") if k in cfg}
    if setting(cfg, "temperature") != ADDED_LATER["temperature"]:  # shown only off the model's own distribution
        shown["temperature"] = cfg["temperature"]
    if shown.get("execution") == 0:  # 0 means s = delay (the paper's protocol)
        shown["execution"] = f"0 (= delay {cfg.get('delay')})"
    settings = ", ".join(f"{k} {v}" for k, v in shown.items())
    store = camp.store(run)
    files = f"{link(camp.rel(run))}" + (f", store {link(store)}" if store else "")
    ckpt = checkpoint_note(camp, run, shipped(camp.root))
    ckpt = f" Checkpoints (by the store's hashes): {ckpt}." if ckpt else ""
    return out + ["", f"Settings: {settings}.{ckpt} Record {files}; {provenance(record)}.", ""]


def sweep_table(camp: Campaign, run: str) -> list[str]:
    record = camp.runs[run]
    rows = record["rows"]
    if all(isinstance(r["value"], (int, float)) for r in rows):
        rows = sorted(rows, key=lambda r: r["value"])
    best = max(rows, key=lambda r: r["success"])
    param = record["config"]["param"]
    out = [f"| {param} | success % [95% CI] | vs best: only best / only this (p) | max action norm | "
           "state error |", "|---|---|---|---|---|"]
    for r in rows:
        vs = (f"+{r['vs_best_losses']}/-{r['vs_best_wins']} (p = {p_value(r['vs_best_p'])})"
              if r is not best else "(best)")
        out.append(f"| {r['label']} | {pct(r)} | {vs} | {num(r['max_action_norm'], 2)} | "
                   f"{num(r['state_error'])} |")
    c, n = record["config"], record["compiles"]
    return out + ["", f"{c['task']}, {c['arch']}, {c['method']}, {c['episodes']} paired episodes per value, "
                  f"{n} compile{'s' if n != 1 else ''}. Record {link(camp.rel(run))}; {provenance(record)}.", ""]


def predict_table(camp: Campaign, run: str) -> list[str]:
    record = camp.runs[run]
    out = ["| observed slots | mode | mean error cm | within coverage cm | after coverage cm |",
           "|---|---|---|---|---|"]
    out += [f"| {r['coverage_slots']} | {r['mode']} | {num(r['mean_error_cm'], 2)} | "
            f"{num(r['error_within_coverage_cm'], 2)} | {num(r['error_after_coverage_cm'], 2)} |"
            for r in record["rows"]]
    return out + ["", f"{record['config']['episodes']} episodes. Record {link(camp.rel(run))}; plots "
                  f"{link(camp.rel(run, '.png'))}, {link(camp.rel(run, '_strip.png'))}; {provenance(record)}.", ""]


def scalar_table(record: dict, keys=None) -> list[str]:
    keys = keys or [k for k, v in record.items() if isinstance(v, (int, float, str)) and k != "provenance"]
    return ["| quantity | value |", "|---|---|"] + [f"| {k} | {num(record[k], 4)} |" for k in keys
                                                   if not isinstance(record[k], (dict, list))] + [""]


def mechanism_table(camp: Campaign, run: str) -> list[str]:
    record = camp.runs[run]
    out = ["Stage-wise model, the context switch:", ""] + scalar_table(record["stagewise"])
    out += ["Joint model, the direct correction:", ""] + scalar_table(record["joint"])
    return out + [f"Record {link(camp.rel(run))}; plot {link(camp.rel(run, '.png'))}; {provenance(record)}.", ""]


def coupling_table(camp: Campaign, run: str) -> list[str]:
    """`fbfm coupling`: the oracle distance per method, its floor, and the Jacobian blocks at tau = 0.5."""
    record = camp.runs[run]
    # Records before the clock's ceiling (fbfm_instant) was measured show a dash in its columns.
    instant = any("oracle_distance_instant" in c for c in record["cells"])
    head = "| cell | launches | NONE | RTC | FBFM | FBFM / RTC |"
    head += " FBFM instant | instant / RTC | exact context | inpaint |" if instant else ""
    # Only joint flows that read the measured slots have the block fresh <- measured input (fbfm coupling).
    measured = any("fresh_from_measured_slots_at_tau_0.5" in c for c in record["cells"])
    out = [head + " seed spread | J fresh<-slots | J fresh<-prefix |" + (" J fresh<-measured input |" if measured
                                                                          else "") + " FBFM max abs a |",
           "|---" * (10 + 4 * instant + measured) + "|"]
    for c in record["cells"]:
        o = c["oracle_distance"]
        ceiling = (f" {num(c.get('oracle_distance_instant', '-'))} | {num(c.get('fbfm_instant_over_rtc', '-'))} | "
                   f"{num(c.get('oracle_distance_exact_context', '-'))} | "
                   f"{num(c.get('oracle_distance_inpaint', '-'))} |" if instant else "")
        out.append(f"| {c['task']}/{c['arch']} | {c['launches']} | {num(o['none'])} | {num(o['rtc'])} | "
                   f"{num(o['fbfm'])} | {num(c['fbfm_over_rtc'])} |{ceiling} {num(c['oracle_seed_spread'])} | "
                   f"{num(c['fresh_from_observed_slots_at_tau_0.5'])} | {num(c['fresh_from_prefix_at_tau_0.5'])} | "
                   + (f"{num(c.get('fresh_from_measured_slots_at_tau_0.5', '-'))} | " if measured else "")
                   + f"{num(c['fbfm_max_abs_action'])} |")
    cfg = record["config"]
    kicked = ", every launch with a kick of its own inside the delay" if cfg.get("kick_in_delay") else ""
    if cfg.get("safeguard", "none") != "none":
        kicked = f", safeguard {cfg['safeguard']} (rho {cfg['rho']})" + kicked
    ceiling = ("; FBFM instant: FBFM with every observation released before the first evaluation (the clock's "
               "ceiling); exact context: the native action flow with a state context right in every slot (the "
               "realised latents, then the replan's predicted states; stage-wise); inpaint: the observed slots "
               "inpainted into the state flow instead of guided, then the native action flow (stage-wise)"
               if instant else "")
    return out + ["", f"Oracle distance: RMS of each method's fresh actions from the delay-free replan, action units, "
                  f"delay {cfg['delay']}, kp {cfg['kp']}{kicked}{ceiling}; J: endpoint-Jacobian spectral norms at "
                  f"tau = 0.5" + (" (fresh <- measured input: d A_hat[fresh] / d Y, W = 1 on the observed slots)"
                                  if measured else "") + " "
                  f"(model units). Record {link(camp.rel(run))}; plot {link(camp.rel(run, '.png'))}; "
                  f"{provenance(record)}.", ""]


def delay_table(camp: Campaign, run: str) -> list[str]:
    """`benchmarks.delay_curve`: success % per delay, one row per cell and method."""
    record = camp.runs[run]
    delays = sorted({p["delay"] for cell in record["curves"].values() for pts in cell.values() for p in pts})
    out = ["| cell | method | " + " | ".join(f"d = {d}" for d in delays) + " |", "|---" * (2 + len(delays)) + "|"]
    for cell, methods in record["curves"].items():
        for method, pts in methods.items():
            at = {p["delay"]: p for p in pts}
            out.append(f"| {cell} | {METHOD_NAMES.get(method, method)} | "
                       + " | ".join(pct(at[d]) if d in at else "" for d in delays) + " |")
    inputs = ", ".join(link(i["record"]) for i in record["inputs"])
    paired = "the same seed and episodes at every delay" if record["paired_across_delays"] else "different seeds"
    return out + ["", f"Success % [Wilson 95% CI], execution s = d; {paired}. Records {inputs}; plot "
                  f"{link(camp.rel(run, '.png'))}; {provenance(record)}.", ""]


def split_table(camp: Campaign, run: str) -> list[str]:
    """`benchmarks.outcome_split`: success % per method over the episodes without a kick and per kick-step bin."""
    record, out = camp.runs[run], []
    for cell in record["cells"]:
        methods = [m for m in cell["rows"][0] if m not in ("kick", "episodes")]
        out += [f"{cell['task']} / {cell['arch']}:", "",
                "| kick step | episodes | " + " | ".join(METHOD_NAMES.get(m, m) for m in methods) + " |",
                "|---" * (2 + len(methods)) + "|"]
        out += [f"| {r['kick']} | {r['episodes']} | " + " | ".join(f"{100 * r[m]['success']:.1f}" for m in methods)
                + " |" for r in cell["rows"]] + [""]
        if "state_error_slots" in cell:  # records written before the per-slot split have none
            offsets = cell["slot_offsets"]
            out += [f"{cell['task']} / {cell['arch']}, predicted-state MSE per slot offset (steps after launch):", "",
                    "| episodes | method | " + " | ".join(str(o) for o in offsets) + " |",
                    "|---" * (2 + len(offsets)) + "|"]
            out += [f"| {group} | {METHOD_NAMES.get(m, m)} | " + " | ".join(f"{e:.3f}" for e in errors) + " |"
                    for group, per_method in cell["state_error_slots"].items() for m, errors in per_method.items()]
            out += [""]
    slots = any("state_error_slots" in c for c in record["cells"])
    slot_plot = f" and per-slot error plot {link(camp.rel(run, '_slots.png'))}" if slots else ""
    return out + [f"Success % of the store {link(record['store'])}'s episodes, split by the step of each episode's "
                  f"kick (bins of {record['bin']}). Record {link(camp.rel(run))}; plot {link(camp.rel(run, '.png'))}"
                  f"{slot_plot}; {provenance(record)}.", ""]


def run_section(camp: Campaign, run: str) -> list[str]:
    record = camp.runs[run]
    render = {"eval": eval_table, "sweep": sweep_table, "predict": predict_table, "mechanism": mechanism_table,
              "coupling": coupling_table, "delay_curve": delay_table, "outcome_split": split_table}
    k = kind(record)
    if k in render:
        return [f"### {camp.name}/{run}", ""] + render[k](camp, run)
    # A training record `<name>_train.json` keeps its loss curve as `<name>_loss.png` beside it.
    loss = run.removesuffix("_train") + "_loss"
    curve = f"; loss curve {link(camp.rel(run, '.png').replace(run + '.png', loss + '.png'))}" \
        if (camp.home[run] / f"{loss}.png").is_file() else ""
    return [f"### {camp.name}/{run}", ""] + scalar_table(record) + [
        f"Record {link(camp.rel(run))}{curve}; {provenance(record)}.", ""]


def rows_of(camp: Campaign) -> dict[tuple[str, str], dict[str, dict]]:
    """(task, arch) -> method -> row over every evaluation of a campaign (later runs override earlier)."""
    cells = {}
    for run, record in sorted(camp.runs.items(), key=lambda kv: kv[1].get("provenance", {}).get("date", "")):
        if kind(record) == "eval":
            for key, methods in cells_of(record, camp.csv_rows(run) or record["rows"]).items():
                cells.setdefault(key, {}).update({m: dict(r, _run=run) for m, r in methods.items()})
    return cells


def span(values: list[float]) -> str:
    lo, hi = min(values), max(values)
    return f"{100 * lo:.1f}%" if lo == hi else f"{100 * lo:.1f}-{100 * hi:.1f}%"


def store_outcomes(store: pathlib.Path, cell: str, method: str):
    """Per-episode successes of `method` in `cell` of an eval store, in episode order (numpy only)."""
    import numpy as np

    task, arch = cell.split("/")
    chunks = []
    for path in sorted(store.glob(f"{task}_{arch}_*.npz")):
        group, start = path.stem[len(f"{task}_{arch}_"):].rsplit("_", 1)
        if method in group.split("-"):
            chunks.append((int(start), path))
    if not chunks:
        raise ValueError(f"{store} holds no episodes of {method!r} in {cell!r}")
    parts = []
    for _, path in sorted(chunks):
        with np.load(path) as z:
            parts.append(z[f"{method}/success"])
    return np.concatenate(parts)


def paired_outcomes(root: pathlib.Path, a: str, method_a: str, b: str, method_b: str, cell: str):
    """Per-episode successes (A, B) of `method_a` in store `a` and `method_b` in store `b` (`campaign/run` under
    `root`) in `cell`; refuses stores that do not pair (fbfm_jax.apps.compare's PAIRING_KEYS)."""
    ca, cb = (json.loads((root / s / "config.json").read_text()) for s in (a, b))
    for k in PAIRING_KEYS:
        if ca.get(k) != cb.get(k):
            raise ValueError(f"paired comparison {a} vs {b}: {k} is {ca.get(k)!r} and {cb.get(k)!r}")
    return store_outcomes(root / a, cell, method_a), store_outcomes(root / b, cell, method_b)


def paired_rows(root: pathlib.Path, pairs, depth: int = 1) -> list[str]:
    """A table of paired comparisons, each `(A, B, cell, method, what B changes)` with A and B stores named
    `campaign/run` under `root` (results/); refuses stores that do not pair."""
    from fbfm_jax import stats  # numpy only; the test `fbfm compare` runs

    out = ["| B against A | A | B | cell, method | episodes | A % | B % | only B / only A | exact McNemar p |",
           "|---|---|---|---|---|---|---|---|---|"]
    for a, b, cell, method, what in pairs:
        xa, xb = paired_outcomes(root, a, method, b, method, cell)
        ps = stats.paired_summary(xa, xb)
        out.append(f"| {what} | {link(f'results/{a}', a, depth)} | {link(f'results/{b}', b, depth)} | "
                   f"{cell}, {METHOD_NAMES.get(method, method)} | {xa.size} | {100 * ps.rate_a:.1f} | "
                   f"{100 * ps.rate_b:.1f} | +{ps.b_only}/-{ps.a_only} | {p_value(ps.p_value)} |")
    return out + ["", "Each row is `fbfm compare --a A --b B --cell CELL --method M` on the two stores, which pair "
                  "by seed, episode count and disturbances.", ""]
