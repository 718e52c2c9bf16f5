"""The generated pages of docs/ (findings, training, results index) and the README's headline table.

Each page is a pure function of the JSON records under results/ and of
checkpoints/manifest.json: no JAX, no timing, the same bytes on every run, so
`python -m benchmarks.report --check` can compare them with what is committed.
A campaign is a folder `results/<campaign>/`; its runs are the `<run>.json`
records directly inside it (with `<run>.csv`, `<run>.png` and the episode
store `<run>/` beside them), or the folder's own `<campaign>.json` when the
campaign is one run whose store is the folder itself.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import pathlib

# The campaign whose evaluations fill the README's headline table; point it at a new one by name.
HEADLINE_CAMPAIGN = "grid"

# Methods in full, in the order the tables show them (fbfm_jax.apps.methods names).
METHOD_NAMES = {
    "sync": "sync", "none": "NONE", "rtc": "RTC", "rtc_exp": "RTC (exp prefix)", "bid": "BID",
    "fbfm": "FBFM", "fbfm_exp": "FBFM (exp prefix)",
}
TASK_ORDER = ("push", "ball_stop", "push_sequence", "ball_collision")
# What a headline campaign's records cannot say themselves (its runs kept no stores, whose configurations
# would name the checkpoints by hash); shown under its table.
HEADLINE_NOTES = {
    "grid": "The grid ran before the last training stages of ball_stop stage-wise and of both push_sequence "
            "models: those three rows are of their earlier checkpoints (docs/training.md has the shipped ones' "
            "competence).",
}


class Campaign:
    """The records of one results/<campaign>/ folder, by run name."""

    def __init__(self, root: pathlib.Path, name: str):
        self.name, self.dir = name, root / name
        self.runs = {}
        for path in sorted(self.dir.glob("*.json")):
            if path.name == "config.json":  # a store's own configuration, not a record
                continue
            self.runs[path.stem] = json.loads(path.read_text())

    def csv_rows(self, run: str) -> list[dict] | None:
        path = self.dir / f"{run}.csv"
        if not path.is_file():
            return None
        with path.open() as f:
            return list(csv.DictReader(f))

    def rel(self, run: str, suffix: str = ".json") -> str:
        return f"results/{self.name}/{run}{suffix}"

    def store_dir(self, run: str) -> pathlib.Path | None:
        """The episode store of a run: its own folder, or the campaign folder when the campaign is the run."""
        for d in (self.dir / run, self.dir if run == self.name else None):
            if d is not None and (d / "config.json").is_file():
                return d
        return None

    def store(self, run: str) -> str | None:
        d = self.store_dir(run)
        return None if d is None else f"results/{self.name}" + ("" if d == self.dir else f"/{run}")

    def checkpoints(self, run: str) -> dict[str, str]:
        """The checkpoint hashes a run's store names (cell -> sha256:...), empty without a store."""
        d = self.store_dir(run)
        used = json.loads((d / "config.json").read_text()).get("checkpoints") if d else None
        return used if isinstance(used, dict) else {}


def shipped(root: pathlib.Path) -> dict[str, str]:
    """sha256 of each shipped checkpoint (cell name -> hash), as `fbfm eval` keys its stores."""
    return {p.stem: "sha256:" + hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted((root.parent / "checkpoints").glob("*.ckpt"))}


def checkpoint_note(camp: Campaign, run: str, ship: dict[str, str]) -> str:
    used = camp.checkpoints(run)
    if not used:
        return ""
    other = sorted(cell for cell, h in used.items() if ship.get(cell) != h)
    return "shipped" if not other else "not the shipped: " + ", ".join(other)


def campaigns(root: pathlib.Path) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.is_dir())


def kind(record: dict) -> str:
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


def _num(x, digits=3) -> str:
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


def _pct(row: dict) -> str:
    return (f"{100 * float(row['success']):.1f} [{100 * float(row['ci_low']):.1f}, "
            f"{100 * float(row['ci_high']):.1f}]")


def _paired(row: dict, ref: str) -> str:
    if row.get(f"vs_{ref}_wins") in (None, ""):
        return ""
    return (f"+{int(float(row[f'vs_{ref}_wins']))}/-{int(float(row[f'vs_{ref}_losses']))} "
            f"(p = {_p(row[f'vs_{ref}_p'])})")


def _p(p) -> str:
    """An exact test's p with two significant digits (1e-13 stays readable)."""
    return f"{float(p):.2g}"


def _cells(record: dict, rows: list[dict]) -> dict[tuple[str, str], dict[str, dict]]:
    cells = {}
    for row in rows:
        cells.setdefault((row["task"], row["arch"]), {})[row["method"]] = row
    return dict(sorted(cells.items(), key=lambda kv: (TASK_ORDER.index(kv[0][0]) if kv[0][0] in TASK_ORDER
                                                       else len(TASK_ORDER), kv[0][1])))


def headline_table(root: pathlib.Path, depth: int = 0) -> list[str]:
    """Success per (task, model) and method over the headline campaign's evaluations, one row per cell."""
    camp = Campaign(root, HEADLINE_CAMPAIGN)
    cells, runs, sizes = {}, [], set()
    for run, record in camp.runs.items():
        if kind(record) != "eval":
            continue
        runs.append(run)
        for key, methods in _cells(record, camp.csv_rows(run) or record["rows"]).items():
            for m in methods:
                if m in cells.get(key, {}):  # two settings of one cell: the table would have to pick one
                    raise ValueError(f"headline campaign {HEADLINE_CAMPAIGN!r}: runs {cells[key][m]['_run']!r} and "
                                     f"{run!r} both evaluate {m} on {key[0]}/{key[1]}; a headline campaign holds "
                                     "each (task, model, method) once")
            cells.setdefault(key, {}).update({m: dict(r, _run=run) for m, r in methods.items()})
            sizes |= {int(float(r["episodes"])) for r in methods.values()}
    methods = [m for m in METHOD_NAMES if any(m in c for c in cells.values())]
    head = ["task", "model"] + [METHOD_NAMES[m] for m in methods] + ["FBFM vs RTC: only FBFM / only RTC (p)"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (task, arch), c in sorted(cells.items(), key=lambda kv: (TASK_ORDER.index(kv[0][0]), kv[0][1])):
        out.append(f"| {task} | {arch} | " + " | ".join(_pct(c[m]) if m in c else "" for m in methods)
                   + f" | {_paired(c['fbfm'], 'rtc') if 'fbfm' in c else ''} |")
    size = ", ".join(str(s) for s in sorted(sizes))
    note = HEADLINE_NOTES.get(HEADLINE_CAMPAIGN)
    out += ["", f"Success in % of {size} paired episodes with Wilson 95% intervals; records: "
            + ", ".join(link(camp.rel(r), f"{r}.json", depth) for r in runs)
            + f" (provenance in each; all campaigns in "
            f"{link('docs/results_index.md', 'docs/results_index.md', depth)})." + (f" {note}" if note else "")]
    return out


def eval_table(camp: Campaign, run: str) -> list[str]:
    record = camp.runs[run]
    rows = camp.csv_rows(run) or record["rows"]
    out = ["| task | model | method | success % [95% CI] | vs RTC | vs NONE | state error | prefix error | "
           "max action norm |", "|---|---|---|---|---|---|---|---|---|"]
    for (task, arch), methods in _cells(record, rows).items():
        for m, row in methods.items():
            out.append(f"| {task} | {arch} | {METHOD_NAMES.get(m, m)} | {_pct(row)} | {_paired(row, 'rtc')} | "
                       f"{_paired(row, 'none')} | {_num(row['state_error'])} | {_num(row['prefix_error'])} | "
                       f"{_num(row['max_action_norm'], 2)} |")
    cfg = record.get("config", {})
    settings = ", ".join(f"{k} {cfg[k]}" for k in ("delay", "execution", "disturb", "kp", "p_z", "num_steps",
                                                    "solver", "clock", "native_every", "seed") if k in cfg)
    store = camp.store(run)
    files = f"{link(camp.rel(run))}" + (f", store {link(store)}" if store else "")
    ckpt = checkpoint_note(camp, run, shipped(camp.dir.parent))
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
        vs = (f"+{r['vs_best_losses']}/-{r['vs_best_wins']} (p = {_p(r['vs_best_p'])})"
              if r is not best else "(best)")
        out.append(f"| {r['label']} | {_pct(r)} | {vs} | {_num(r['max_action_norm'], 2)} | "
                   f"{_num(r['state_error'])} |")
    c = record["config"]
    return out + ["", f"{c['task']}, {c['arch']}, {c['method']}, {c['episodes']} paired episodes per value, "
                  f"{record['compiles']} compiles. Record {link(camp.rel(run))}; {provenance(record)}.", ""]


def predict_table(camp: Campaign, run: str) -> list[str]:
    record = camp.runs[run]
    out = ["| observed slots | mode | mean error cm | within coverage cm | after coverage cm |",
           "|---|---|---|---|---|"]
    out += [f"| {r['coverage_slots']} | {r['mode']} | {_num(r['mean_error_cm'], 2)} | "
            f"{_num(r['error_within_coverage_cm'], 2)} | {_num(r['error_after_coverage_cm'], 2)} |"
            for r in record["rows"]]
    return out + ["", f"{record['config']['episodes']} episodes. Record {link(camp.rel(run))}; plots "
                  f"{link(camp.rel(run, '.png'))}, {link(camp.rel(run, '_strip.png'))}; {provenance(record)}.", ""]


def scalar_table(record: dict, keys=None) -> list[str]:
    keys = keys or [k for k, v in record.items() if isinstance(v, (int, float, str)) and k != "provenance"]
    return ["| quantity | value |", "|---|---|"] + [f"| {k} | {_num(record[k], 4)} |" for k in keys
                                                   if not isinstance(record[k], (dict, list))] + [""]


def mechanism_table(camp: Campaign, run: str) -> list[str]:
    record = camp.runs[run]
    out = ["Stage-wise model, the context switch:", ""] + scalar_table(record["stagewise"])
    out += ["Joint model, the direct correction:", ""] + scalar_table(record["joint"])
    return out + [f"Record {link(camp.rel(run))}; plot {link(camp.rel(run, '.png'))}; {provenance(record)}.", ""]


def run_section(camp: Campaign, run: str) -> list[str]:
    record = camp.runs[run]
    render = {"eval": eval_table, "sweep": sweep_table, "predict": predict_table, "mechanism": mechanism_table}
    k = kind(record)
    if k in render:
        return [f"### {camp.name}/{run}", ""] + render[k](camp, run)
    return [f"### {camp.name}/{run}", ""] + scalar_table(record) + [
        f"Record {link(camp.rel(run))}; {provenance(record)}.", ""]


def _rows_of(camp: Campaign) -> dict[tuple[str, str], dict[str, dict]]:
    """(task, arch) -> method -> row over every evaluation of a campaign (later runs override earlier)."""
    cells = {}
    for run, record in sorted(camp.runs.items(), key=lambda kv: kv[1].get("provenance", {}).get("date", "")):
        if kind(record) == "eval":
            for key, methods in _cells(record, camp.csv_rows(run) or record["rows"]).items():
                cells.setdefault(key, {}).update({m: dict(r, _run=run) for m, r in methods.items()})
    return cells


def _span(values: list[float]) -> str:
    lo, hi = min(values), max(values)
    return f"{100 * lo:.1f}%" if lo == hi else f"{100 * lo:.1f}-{100 * hi:.1f}%"


def _kp(root: pathlib.Path) -> str:
    """The state gain(s) the headline campaign's evaluations ran at."""
    records = Campaign(root, HEADLINE_CAMPAIGN).runs.values()
    return ", ".join(sorted({_num(r["config"]["kp"]) for r in records if kind(r) == "eval"}))


def grid_reading(root: pathlib.Path) -> list[str]:
    """The grid's reading, every number read from the campaign's records."""
    cells = _rows_of(Campaign(root, HEADLINE_CAMPAIGN))
    agents = {k: c for k, c in cells.items() if k[0] != "push_sequence"}
    sync = [float(c["sync"]["success"]) for c in agents.values() if "sync" in c]
    delayed = [float(c[m]["success"]) for c in agents.values() for m in ("none",) if m in c]
    out = []
    if sync and delayed:
        out.append(f"* **The delay is the whole problem.** On push and ball_stop the models succeed in {_span(sync)} "
                   f"of episodes synchronously; with the inference delay and no guidance (NONE) in {_span(delayed)}.")
    pj = cells.get(("push", "joint"), {})
    if all(m in pj for m in ("none", "rtc", "fbfm")) and \
            float(pj["fbfm"]["state_error"]) < float(pj["rtc"]["state_error"]):
        e = {m: _num(pj[m]["state_error"]) for m in ("none", "rtc", "fbfm")}
        out.append(f"* **FBFM does its job inside the chunk.** On push (joint) the first generated state slot's "
                   f"mean squared error against the latent then observed is {e['fbfm']} under FBFM against "
                   f"{e['rtc']} under RTC and {e['none']} under NONE, and the committed prefix is kept as RTC "
                   f"keeps it (prefix error "
                   f"{_num(pj['fbfm']['prefix_error'])} against {_num(pj['rtc']['prefix_error'])}).")
    tests = {k: c["fbfm"] for k, c in cells.items() if c.get("fbfm", {}).get("vs_rtc_p") not in (None, "")}
    if tests:
        sig = [f"{t}/{a}" for (t, a), r in tests.items() if float(r["vs_rtc_p"]) < 0.05]
        least = min(float(r["vs_rtc_p"]) for r in tests.values())
        out.append("* **FBFM against RTC on outcomes:** " + (
            f"no cell differs at the 5% level (smallest exact McNemar p = {_p(least)})" if not sig else
            f"the cells that differ at the 5% level: {', '.join(sig)}") + f" (kp = {_kp(root)}).")
    return out + [""]


def gain_reading(root: pathlib.Path) -> list[str]:
    """Per task, the gain the kp search selected and whether it works by saturating the actions."""
    out = []
    for r in Campaign(root, "gain_search").runs.values():
        if r["config"]["param"] != "kp":
            continue
        rows = sorted(r["rows"], key=lambda row: row["value"])
        best, low = max(rows, key=lambda row: row["success"]), rows[0]
        task = r["config"]["task"]
        if best["max_action_norm"] > 2 * low["max_action_norm"]:
            out.append(f"* {task}: the best gain kp = {best['label']} ({100 * best['success']:.1f}%) executes actions "
                       f"of norm up to {_num(best['max_action_norm'], 1)} (at kp = {low['label']}: "
                       f"{_num(low['max_action_norm'], 2)}), which the environment clips, and its predicted states "
                       f"diverge (state error {_num(best['state_error'])}): the gain works as a bang-bang "
                       "correction toward the observed state, the regime the paper's App. E warns about, not as the "
                       "guided field tracking it. The gain was selected on these episodes; the next section "
                       "re-runs it on fresh ones.")
        else:
            calm = [row for row in rows if row["value"] <= 1]
            top = rows[-1]
            out.append(f"* {task}: the search prefers no gain: {_span([row['success'] for row in calm])} for "
                       f"kp <= 1, {100 * top['success']:.1f}% at kp = {top['label']}.")
    return out + ["", "The p_z screen: with as many observed state coordinates as committed action coordinates "
                  "(n_A = n_Z) the paper's three rules (one, rms, l1) give the same p_z = 1.", ""]


def paper_table(root: pathlib.Path) -> list[str]:
    """Our figures beside the paper's (the paper's column is quoted from the paper, ours from the records)."""
    kp = Campaign(root, "gain_search").runs.get("kp_push")
    pred = Campaign(root, "prediction").runs.get("ball_collision")
    mech = Campaign(root, "mechanism").runs.get("push")
    out = ["| | paper | here |", "|---|---|---|"]
    if kp:
        top = max(kp["rows"], key=lambda r: r["value"])
        best = max(kp["rows"], key=lambda r: r["success"])
        out += [f"| P_Z screen | P_Z = 1: 0/100, action norms 2.55e7; L1 mass: 73/100 | rules coincide (n_A = n_Z); "
                f"kp = {top['label']} plays the unattenuated role: {top['successes']}/{top['episodes']} on push, max "
                f"action norm {_num(top['max_action_norm'], 0)}, state error {_num(top['state_error'])} |",
                f"| kp search | best 0.0487, 80% (16/20, screening) | push: best {best['label']}, "
                f"{100 * best['success']:.1f}% ({best['successes']}/{best['episodes']}) |"]
    if pred:
        rows = {r["coverage_slots"]: r for r in pred["rows"]}
        last = max(rows)
        out += [f"| prediction (ball centre) | 173.84 px -> 3.05 px with 30 slots | "
                f"{_num(rows[0]['mean_error_cm'], 2)} cm open loop -> {_num(rows[last]['mean_error_cm'], 2)} cm with "
                f"{last} slots ({pred['config']['episodes']} episodes); "
                + ", ".join(f"{k} slots {_num(v['mean_error_cm'], 2)} cm" for k, v in rows.items() if 0 < k < last)
                + " |"]
    if mech:
        s, j = mech["stagewise"], mech["joint"]
        out += [f"| stage-wise context switch | 7.39x the repeat floor, above it at all 51 steps, AUC ratio 2.52 | "
                f"{_num(s['switch_over_bf16_floor'], 1)}x the bf16 repeat floor (an f32 repeat gives "
                f"{_num(s['fresh_action_rms_repeat'])}), above it at {s['steps_switch_above_floor']} of "
                f"{len(s['velocity_rms_switch_per_step'])} steps, AUC ratio {_num(s['auc_ratio'], 1)} "
                f"({mech['config']['windows']} windows) |",
                f"| next-state latent MSE, RTC -> FBFM | 0.6828 -> 0.6751 | {_num(s['next_state_mse_rtc'], 4)} -> "
                f"{_num(s['next_state_mse_fbfm'], 4)} (stage-wise) |",
                f"| joint direct correction | nonzero action correction from a state residual | "
                f"the norm of lam J_ZA^T e_Z is {_num(j['action_correction_from_state_residual'], 2)} against "
                f"{_num(j['state_correction'], 2)} on the states; zero at "
                f"{j['evaluations_with_zero_action_correction']} of {j['evaluations_with_state_feedback']} "
                "evaluations with feedback |"]
    return out + [""]


_FINDINGS = [  # (campaign, heading, narrative before the tables)
    ("grid", "The grid: every method on every agent model",
     "Every method on every agent checkpoint, delay 8, execution horizon 8, chunks of 24 actions, 10 Euler steps, "
     "DreamZero's lockstep clock, task-default disturbances. Paired comparisons count the episodes only one of two "
     "methods solved, with the exact McNemar p (`fbfm compare` on two stores, or the columns of one eval)."),
    ("gain_search", "Gain search (kp bisection and the p_z screen)",
     "`fbfm sweep --param kp --bisect N` is the paper's log bisection, all values of a round in one compile; "
     "`--param p_z` screens the paper's rules and explicit values."),
    ("gain_confirm", "The selected gain on fresh episodes",
     "The gain the search selected on push, re-run on episodes it was not selected on (another seed)."),
    ("grid_cpu", "The grid on the CPU", "The same comparison with fewer episodes on a CPU."),
    ("grid_push_sequence", "push_sequence on the shipped checkpoints",
     "The shipped push_sequence models, at the default gain and at push's selected gain."),
    ("prediction", "Prediction: the ball_collision coverage ablation",
     "`fbfm predict`: the world model predicts both balls' paths while FBFM feeds it the first N observed "
     "state slots; the error of the predicted ball centres per slot, inside and after the covered prefix."),
    ("mechanism", "Mechanism (`fbfm mechanism`, Section 5.2)",
     "On held-out demonstration windows: how far the stage-wise model's fresh actions move when its state context "
     "switches, against the rounding floor of repeating the same context; and the joint model's action correction "
     "that comes from a state residual alone."),
    ("jacobian_reuse", "Jacobian reuse in the closed loop",
     "`--native-every 2`: the model at every second solver step, its velocity and endpoint Jacobian reused in "
     "between (App. C); to be read against the same episodes in `grid_cpu` with `fbfm compare`."),
    ("attention_layouts", "Attention layouts decide the same episodes",
     "The same evaluation with attention tokens-first and heads-first; pair them with `fbfm compare`."),
]


def findings_page(root: pathlib.Path) -> str:
    out = ["# Findings", "", "Generated by `python -m benchmarks.report` from the records under `results/`; every "
           "number below is read from the record linked next to it.", ""]
    number = {}
    for name, heading, text in _FINDINGS:
        camp = Campaign(root, name)
        if not camp.runs:
            continue
        number[name] = len(number) + 1
        out += [f"## {number[name]}. {heading}", "", text, ""]
        if name == HEADLINE_CAMPAIGN:
            out += headline_table(root, depth=1) + ["", "How to read it:", ""] + grid_reading(root)
        if name == "gain_search":
            out += gain_reading(root)
        for run in camp.runs:
            out += run_section(camp, run)
    out += [f"## {len(number) + 1}. Paired checks across stores", "",
            "Jacobian reuse and the attention layouts against the default program, on the same episodes:", ""]
    out += paired_rows(root / "..", [(f"results/{a}", f"results/{b}", *rest) for a, b, *rest in FINDINGS_PAIRS])
    sources = ", ".join(str(number[n]) for n in ("gain_search", "prediction", "mechanism") if n in number)
    out += [f"## {len(number) + 2}. Beside the paper's figures", "",
            f"The paper's column quotes the paper; ours reads the records of sections {sources}.", ""]
    return "\n".join(out + paper_table(root))


def _stages(entry: dict) -> list[dict]:
    return entry.get("stages") or [dict(entry, stage=1)]


def training_page(root: pathlib.Path, manifest_path: pathlib.Path) -> str:
    manifest = json.loads(manifest_path.read_text())
    out = ["# Training record", "", "Generated by `python -m benchmarks.report` from "
           f"{link('checkpoints/manifest.json')} (per checkpoint and stage: data, steps, losses, device, wall time, "
           "command) and the evaluations under `results/`. Each stage's loss curve is in "
           f"{link('checkpoints/train_logs', 'checkpoints/train_logs/')}.", "",
           "## Shipped checkpoints", "",
           "| checkpoint | task | model | parameters | stages | steps | final validation loss | condition map |",
           "|---|---|---|---|---|---|---|---|"]
    for name, e in manifest["checkpoints"].items():
        out.append(f"| {name} | {e['task']} | {e['arch']} | {e['params']:,} | {len(_stages(e))} | {e['steps']:,} | "
                   f"{_num(e['final_val_loss'], 4)} | {e['model_config'].get('condition_map', 'identity')} |")
    out.append("")
    for name, e in manifest["checkpoints"].items():
        out += [f"### {name}", "", "| stage | steps | batch | device | JAX | wall s | steps / s | validation loss | "
                "date |", "|---|---|---|---|---|---|---|---|---|"]
        stages = _stages(e)
        out += [f"| {s['stage']} | {s['steps']:,} | {s.get('batch_size', '')} | {s['device']} | {s.get('jax', '')} | "
                f"{_num(s['wall_s'], 0)} | {_num(s.get('steps_per_s', ''), 1)} | {_num(s['final_val_loss'], 4)} | "
                f"{s['date']} |" for s in stages]
        out += [""] + [f"- stage {s['stage']}: `{s['command']}`" + (f"; {s['note']}" if s.get("note") else "")
                       + (f" (code: {s['code']})" if s.get("code") else "") for s in stages] + [""]
    out += competence_section(root)
    out += ["## Each stage against the one before", "", "A stage was shipped only where it beat the one before on "
            "the same undisturbed paired episodes:", ""]
    out += paired_rows(root / "..", [(f"results/{a}", f"results/{b}", *rest) for a, b, *rest in TRAINING_PAIRS])
    for name, heading in (("stage_checks", "Evaluations of intermediate and candidate checkpoints"),
                          ("competence_stage1", "The stage-1 checkpoints")):
        camp = Campaign(root, name)
        if camp.runs:
            out += [f"## {heading}", ""]
            for run in camp.runs:
                out += run_section(camp, run)
    diag = Campaign(root, "diagnose_push_sequence")
    if diag.runs:
        keys = [k for k, v in next(iter(diag.runs.values())).items() if isinstance(v, (int, float))]
        out += ["## Where push_sequence failed (`python -m benchmarks.diagnose_push_sequence`)", "",
                "| quantity | " + " | ".join(diag.runs) + " |", "|---|" + "---|" * len(diag.runs)]
        out += [f"| {k} | " + " | ".join(_num(r.get(k, ""), 3) for r in diag.runs.values()) + " |" for k in keys]
        out += [""] + [f"- {link(diag.rel(run), run)}: {provenance(r)}" for run, r in diag.runs.items()] + [""]
    cost = Campaign(root, "training_cost")
    for run, r in cost.runs.items():
        out += [f"## Training cost: {run}", ""] + scalar_table(r, ["task", "arch", "steps", "params",
                                                                    "compile_and_first_call_s", "steps_per_s"])
        out += [f"Record {link(cost.rel(run))}; {provenance(r)}.", ""]
    return "\n".join(out)


def competence_section(root: pathlib.Path) -> list[str]:
    """Synchronous and NONE success without disturbances per cell, from the record of the shipped checkpoint."""
    camp, ship = Campaign(root, "competence"), shipped(root)
    cells = {}
    for run, record in camp.runs.items():
        used = camp.checkpoints(run)
        for key, methods in _cells(record, camp.csv_rows(run) or record["rows"]).items():
            if used.get(f"{key[0]}_{key[1]}") == ship.get(f"{key[0]}_{key[1]}"):
                cells[key] = dict(methods, _run=run)
    if not cells:
        return []
    out = ["## Competence", "", "The bar: 80% of undisturbed episodes solved synchronously with the execution "
           "horizon of the delayed methods. Each cell from the record whose store names the shipped checkpoint "
           "by its hash.", "",
           "| task | model | sync % [95% CI] | NONE % | episodes | record |", "|---|---|---|---|---|---|"]
    for (task, arch), c in sorted(cells.items(), key=lambda kv: (TASK_ORDER.index(kv[0][0]), kv[0][1])):
        none = f"{100 * float(c['none']['success']):.1f}" if "none" in c else ""
        out.append(f"| {task} | {arch} | {_pct(c['sync'])} | {none} | {int(float(c['sync']['episodes']))} | "
                   f"{link(camp.rel(c['_run']), c['_run'])} |")
    missing = sorted(set(ship) - {f"{t}_{a}" for t, a in cells} - {"ball_collision_world"})
    out += [f"| {name} | | no competence record names the shipped checkpoint | | | |" for name in missing]
    return out + [""] + [f"- {link(camp.rel(run), run)}: {provenance(r)}" for run, r in camp.runs.items()] + [""]


def index_page(root: pathlib.Path, pages: dict[str, str]) -> str:
    """Every campaign under results/, its runs and the pages that link them."""
    out = ["# Results index", "", "Generated by `python -m benchmarks.report`. A campaign is a folder "
           "`results/<campaign>/`; each run has its record `<run>.json` (configuration and provenance), usually "
           "`<run>.csv` and `<run>.png`, and for evaluations its episode store `<run>/`, which "
           "`fbfm compare --a STORE --b STORE` pairs episode by episode.", ""]
    ship = shipped(root)
    out += ["The checkpoints column compares the hashes an evaluation store recorded with the shipped files "
            "in `checkpoints/` (runs without a store cannot say).", ""]
    for name in campaigns(root):
        camp = Campaign(root, name)
        if not camp.runs:
            continue
        out += [f"## {name}", "", "| run | kind | device | date | checkpoints | files | linked from |",
                "|---|---|---|---|---|---|---|"]
        for run, r in camp.runs.items():
            p = r.get("provenance", {})
            files = [link(camp.rel(run), "json")]
            files += [link(camp.rel(run, s), s[1:]) for s in (".csv", ".png")
                      if (camp.dir / f"{run}{s}").is_file()]
            store = camp.store(run)
            files += [link(store, "store")] if store else []
            cited = [page for page, text in pages.items() if camp.rel(run) in text]
            out.append(f"| {run} | {kind(r)} | {p.get('device', r.get('device', ''))} | {p.get('date', '')} | "
                       f"{checkpoint_note(camp, run, ship)} | {', '.join(files)} | {', '.join(cited)} |")
        out.append("")
    loose = sorted(p.name for p in root.iterdir() if p.is_file())
    return "\n".join(out + ([f"Files outside any campaign: {', '.join(loose)}", ""] if loose else []))


HEADLINE_START, HEADLINE_END = "<!-- headline:start -->", "<!-- headline:end -->"


def with_headline(readme: str, root: pathlib.Path) -> str:
    """The README with its headline block replaced by the generated table."""
    start, end = readme.find(HEADLINE_START), readme.find(HEADLINE_END)
    if start < 0 or end < start:
        raise ValueError(f"README.md must hold the markers {HEADLINE_START} and {HEADLINE_END} in that order")
    block = "\n".join([HEADLINE_START] + headline_table(root, depth=0) + [""])
    return readme[:start] + block + readme[end:]


# Paired comparisons of two stores on the same episodes, as `fbfm compare --a A --b B --cell C --method M`
# computes them: (A, B, cell, method, what B changes against A); A and B are campaign/run.
FINDINGS_PAIRS = [
    ("grid_cpu/push_ball_stop", "jacobian_reuse/push", "push/joint", "rtc", "Jacobian reuse, RTC"),
    ("grid_cpu/push_ball_stop", "jacobian_reuse/push", "push/joint", "fbfm", "Jacobian reuse, FBFM"),
    ("grid_cpu/push_kp31.6", "jacobian_reuse/push_kp31.6", "push/joint", "fbfm", "Jacobian reuse, FBFM at kp 31.6"),
    ("attention_layouts/joint_tokens", "attention_layouts/joint_heads", "push/joint", "none", "heads-first, NONE"),
    ("attention_layouts/joint_tokens", "attention_layouts/joint_heads", "push/joint", "fbfm", "heads-first, FBFM"),
    ("attention_layouts/stagewise_tokens", "attention_layouts/stagewise_heads", "push/stagewise", "none",
     "heads-first, NONE"),
    ("attention_layouts/stagewise_tokens", "attention_layouts/stagewise_heads", "push/stagewise", "fbfm",
     "heads-first, FBFM"),
]
TRAINING_PAIRS = [
    ("competence_stage1/push_ball_stop", "competence/push_ball_stop", "push/joint", "sync", "stage 1 -> shipped"),
    ("competence_stage1/push_ball_stop", "competence/push_ball_stop", "push/stagewise", "sync", "stage 1 -> shipped"),
    ("competence_stage1/push_ball_stop", "competence/push_ball_stop", "ball_stop/joint", "sync",
     "stage 1 -> shipped"),
    ("competence_stage1/push_ball_stop", "competence/push_ball_stop", "ball_stop/stagewise", "sync",
     "stage 1 -> stage 3"),
    ("competence/push_ball_stop", "competence/ball_stop_stagewise", "ball_stop/stagewise", "sync",
     "stage 3 -> stage 4 (shipped)"),
    ("competence/push_ball_stop", "stage_checks/ball_stop_stagewise_cpu_finetune", "ball_stop/stagewise", "sync",
     "stage 3 -> a CPU fine-tune (not shipped)"),
    ("competence_stage1/push_ball_stop", "stage_checks/push_joint_cpu_finetune", "push/joint", "sync",
     "stage 1 -> a CPU fine-tune (not shipped)"),
    ("competence_stage1/push_ball_stop", "stage_checks/push_stagewise_cpu_finetune", "push/stagewise", "sync",
     "stage 1 -> a CPU fine-tune (not shipped)"),
    ("competence_stage1/push_ball_stop", "stage_checks/push_sequence_joint_cpu_finetune", "push_sequence/joint",
     "sync", "stage 1 -> stage 2"),
    ("stage_checks/push_sequence_joint_cpu_finetune", "stage_checks/push_sequence_stage3", "push_sequence/joint",
     "sync", "stage 2 -> stage 3"),
    ("stage_checks/push_sequence_stage3", "stage_checks/push_sequence_joint_stage4", "push_sequence/joint", "sync",
     "stage 3 -> stage 4"),
    ("stage_checks/push_sequence_joint_stage4", "competence/push_sequence_goal_queue", "push_sequence/joint", "sync",
     "stage 4 -> goal-queue stages (shipped)"),
    ("competence_stage1/push_ball_stop", "stage_checks/push_sequence_stagewise_cpu_finetune",
     "push_sequence/stagewise", "sync", "stage 1 -> stage 2"),
    ("stage_checks/push_sequence_stagewise_cpu_finetune", "stage_checks/push_sequence_stage3",
     "push_sequence/stagewise", "sync", "stage 2 -> stage 3"),
    ("stage_checks/push_sequence_stage3", "competence/push_sequence_goal_queue", "push_sequence/stagewise", "sync",
     "stage 3 -> goal-queue stages"),
    ("competence/push_sequence_goal_queue", "competence/push_sequence_stagewise", "push_sequence/stagewise", "sync",
     "goal-queue stages -> four more GPU stages (shipped)"),
    ("competence/push_sequence_goal_queue", "stage_checks/push_sequence_stagewise_goal_queue_cpu_finetune",
     "push_sequence/stagewise", "sync", "goal-queue stages -> a CPU fine-tune (not shipped)"),
    ("stage_checks/push_sequence_stage3", "stage_checks/push_sequence_stagewise_stage4_recipe",
     "push_sequence/stagewise", "sync", "stage 3 -> the joint model's stage-4 recipe (not shipped)"),
    ("competence/push_sequence_goal_queue", "stage_checks/push_sequence_stagewise_steps20",
     "push_sequence/stagewise", "sync", "10 -> 20 solver steps per flow"),
]
PAIRING_KEYS = ("seed", "episodes", "disturb")  # fbfm_jax.apps.compare's: they fix which episodes a store holds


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


def paired_rows(root: pathlib.Path, pairs, depth: int = 1) -> list[str]:
    from fbfm_jax import stats  # numpy only; the same test `fbfm compare` runs

    out = ["| B against A | A | B | cell, method | episodes | A % | B % | only B / only A | exact McNemar p |",
           "|---|---|---|---|---|---|---|---|---|"]
    for a, b, cell, method, what in pairs:
        ca, cb = (json.loads((root / s / "config.json").read_text()) for s in (a, b))
        for k in PAIRING_KEYS:
            if ca.get(k) != cb.get(k):
                raise ValueError(f"paired comparison {a} vs {b}: {k} is {ca.get(k)!r} and {cb.get(k)!r}")
        xa, xb = store_outcomes(root / a, cell, method), store_outcomes(root / b, cell, method)
        ps = stats.paired_summary(xa, xb)
        name_a, name_b = a.removeprefix("results/"), b.removeprefix("results/")
        out.append(f"| {what} | {link(a, name_a, depth)} | {link(b, name_b, depth)} | "
                   f"{cell}, {METHOD_NAMES.get(method, method)} | {xa.size} | {100 * ps.rate_a:.1f} | "
                   f"{100 * ps.rate_b:.1f} | "
                   f"+{ps.b_only}/-{ps.a_only} | {_p(ps.p_value)} |")
    return out + ["", "Each row is `fbfm compare --a A --b B --cell CELL --method M` on the two stores, which pair "
                  "by seed, episode count and disturbances.", ""]
