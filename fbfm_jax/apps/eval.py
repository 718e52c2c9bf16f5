"""`fbfm eval`: closed-loop comparison of the methods on the shipped checkpoints.

Every (task, architecture) cell runs its methods in one batch from the same
initial states and noise keys (paired by construction); each chunk of
episodes is one compiled call whose metrics are written as soon as they
exist, so re-running with the same `--name` resumes finished chunks. The job
ends with a table and its legend, `results/<name>.json` and `.csv` (config,
commit, device, seed, and the wall and compile time of every run that made
the store) and a plot of success by method.

The parts: `config` (flags and their checks), `store` (paths, resume),
`runner` (compiled programs, chunks, progress) and `summary` (rows, table,
legend). Ctrl-C stops the job within a fraction of a second, even during an
XLA compile, and leaves a valid store that the same command resumes.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

from fbfm_jax.apps import config, provenance, reporting, sharding, store, summary, wiring  # noqa: F401
from fbfm_jax.apps.config import (  # noqa: F401  (the names `fbfm_jax.apps.eval` has always offered)
    DEFAULT_TASKS,
    FULL_GRID,
    EvalConfig,
    RunFlags,
    check_protocol,
    check_strides,
    check_tasks,
    env_overrides,
)
from fbfm_jax.apps.interrupt import interruptible
from fbfm_jax.apps.runner import (  # noqa: F401
    Progress,
    Runner,
    episode_keys,
    load_checked_cell,
    load_checked_cells,
    load_eval_cell,
    programs_to_compile,
    run_cell,
)
from fbfm_jax.apps.store import chunk_path, chunks, config_path, groups, resume_key  # noqa: F401
from fbfm_jax.apps.summary import summarize  # noqa: F401

_check_resume = store.check_resume


def _previous_runs(path: pathlib.Path, cfg: EvalConfig) -> list[dict]:
    """The timings of the earlier runs of the same configuration that made this store (from its record)."""
    if not path.is_file():
        return []
    try:
        before = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    def key(fields: dict) -> dict:
        return {k: v for k, v in fields.items() if k not in ("progress", "out")}

    if key(before.get("config", {})) != key(json.loads(json.dumps(dataclasses.asdict(cfg)))):
        return []
    if "runs" in before:
        return before["runs"]
    cells = before.get("cells", {}).values()  # a record of one run
    return [{"date": before.get("provenance", {}).get("date"), "wall_s": before.get("wall_s"),
             "compile_s": sum(c["timing"]["compile_s"] for c in cells),
             "run_s": sum(c["timing"]["run_s"] for c in cells), "device": before.get("provenance", {}).get("device")}]


def run(cfg: EvalConfig) -> dict:
    """The whole evaluation; returns the record also written to results/<name>.json."""
    out = pathlib.Path(cfg.out)
    cell_dir = out / cfg.name
    t_start = time.time()
    loaded = load_checked_cells(cfg)
    cell_dir.mkdir(parents=True, exist_ok=True)
    store.check_resume(cell_dir, cfg)
    mesh = sharding.mesh()
    total, saved = cfg.episode_runs(), store.saved_runs(cfg, cell_dir)
    programs = programs_to_compile(cfg, cell_dir, mesh.size)
    progress = Progress(total - saved, programs, cfg.progress and sharding.is_main())
    if saved:
        progress._say(f"resuming: {saved} of {total} episode runs read back from {cell_dir}")
    rows, cells = [], {}
    for task in cfg.tasks:
        for arch in cfg.archs:
            cell = run_cell(cfg, loaded.pop((task, arch)), cell_dir, progress, mesh)
            rows += summarize(task, arch, cell["results"]) if cell["results"] else []
            cells[f"{task}/{arch}"] = {"timing": cell["timing"], "reused_episodes": cell["reused_episodes"],
                                       "p_z": cell["p_z"], "spec": cell["spec"]}
    from models.layers import attention_layout

    prov = provenance.record()
    this_run = {"date": prov["date"], "wall_s": time.time() - t_start,
                "compile_s": sum(c["timing"]["compile_s"] for c in cells.values()),
                "run_s": sum(c["timing"]["run_s"] for c in cells.values()), "device": prov["device"],
                "computed_episode_runs": total - saved, "reused_episode_runs": saved}
    record = {"config": dataclasses.asdict(cfg), "provenance": prov,
              "attention": attention_layout("auto"), "seed": cfg.seed,  # the layout the models traced here
              "wall_s": this_run["wall_s"], "cells": cells, "rows": rows,
              # every run that made the store, the first one's timings kept beside a resume's
              "runs": _previous_runs(out / f"{cfg.name}.json", cfg) + [this_run],
              "methods": {m: summary.M.DESCRIPTIONS[m] for m in cfg.methods}}
    if sharding.is_main():
        reporting.write_json(out / f"{cfg.name}.json", record)
        reporting.write_csv(out / f"{cfg.name}.csv", rows)
        reporting.plot_success(out / f"{cfg.name}.png", rows, title=f"fbfm eval ({prov['device']})")
    return record


def interrupted_line(cfg: EvalConfig) -> str:
    """What a Ctrl-C leaves: every stored chunk is whole (atomic writes), and the same command resumes."""
    cell_dir = pathlib.Path(cfg.out) / cfg.name
    saved = store.saved_runs(cfg, cell_dir) if cell_dir.is_dir() else 0
    return (f"interrupted: {saved} of {cfg.episode_runs()} episode runs saved under {cell_dir}; run the same "
            "command to resume")


def run_interruptible(cfg: EvalConfig) -> dict:
    """`run`, stopped within a fraction of a second by Ctrl-C (`interruptible`)."""
    return interruptible(lambda: run(cfg), lambda: interrupted_line(cfg))


def main(cfg: EvalConfig) -> int:
    record = run_interruptible(cfg)
    if not sharding.is_main():
        return 0
    print(summary.table(record["rows"]))
    print("\n" + summary.legend(cfg.methods))
    said = summary.comparisons(record["rows"])
    if said:
        print("\n" + "\n".join(said))
    reused = sum(c["reused_episodes"] for c in record["cells"].values())
    if reused:
        print(f"\nresumed: {reused} of {cfg.episode_runs()} episode runs read back from {cfg.out}/{cfg.name}/ "
              f"(same configuration); {cfg.name}.json keeps the timings of every run")
    print(f"\nwrote {cfg.out}/{cfg.name}.json, .csv, .png  ({record['wall_s']:.0f} s, "
          f"{record['provenance']['device']}, commit {record['provenance']['commit']})")
    if cfg.tasks == DEFAULT_TASKS and cfg.archs == ("joint",):
        print(f"full grid: {FULL_GRID}")
    return 0


main.handles_interrupt = True  # its Ctrl-C line counts the episode runs saved
