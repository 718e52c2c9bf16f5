"""`fbfm eval`: closed-loop comparison of the methods on the shipped checkpoints.

Every (task, architecture) cell runs its methods in one batch from the same
initial states and noise keys (paired by construction); each chunk of
episodes is one compiled call whose metrics are written as soon as they
exist, so re-running with the same `--name` resumes finished chunks. The job
ends with a table, `results/<name>.json` and `.csv` (config, commit, device,
seed, wall and compile time) and a plot of success by method.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import time
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from fbfm_jax import clock, stats
from fbfm_jax.apps import methods as M
from fbfm_jax.apps import provenance, reporting, sharding, wiring

DEFAULT_TASKS = ("push", "ball_stop")


@dataclasses.dataclass(frozen=True)
class RunFlags:
    """Flags shared by `fbfm eval` and `fbfm sweep`: protocol, guidance, solver, output."""

    delay: int = 8  # committed actions executed while the next chunk is generated
    execution: int = 0  # execution horizon s (0: s = delay, as in the paper)
    disturb: str = "default"  # "default" (the task's), "off", or "key=value,..." task-config overrides
    kp: float = 1.0  # proportional state gain
    p_z: str = "1"  # state balance: "1", "rms", "l1" or a number
    p_a: float = 1.0
    beta: float = 10.0
    num_steps: int = 10  # solver steps (stage-wise: state flow)
    action_steps: int = 10  # stage-wise action-flow steps
    solver: str = "euler"  # euler | ab2
    clock: str = "lockstep"  # lockstep | uniform | block (fbfm_jax.clock.CLOCKS)
    # stage-wise cells: "both" spreads the clock over the state and action flows, "state" over the state flow
    # only (the action flow starts with every transition released, LingBot-VA's video stage); joint: one flow
    clock_stages: str = "both"
    # rolling state target (App. C): e transitions between a window's observations and between a slot's
    # refreshes; 0 installs each slot once at its time (right for the shipped one-state slots)
    encoder_stride: int = 0
    native_every: int = 1  # evaluate the model every n-th solver step (Jacobian reuse in between)
    dtype: str = "float32"  # model compute: float32 | bfloat16 (guidance scalars stay float32)
    seed: int = 0
    name: str = "eval"
    out: str = "results"
    checkpoints: str = str(wiring.DEFAULT_CHECKPOINTS)
    progress: bool = True

    def __post_init__(self):
        for name in ("num_steps", "action_steps", "native_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.delay < 0 or self.execution < 0 or self.encoder_stride < 0:
            raise ValueError(f"delay, execution and encoder_stride must be >= 0; got {self.delay}, "
                             f"{self.execution}, {self.encoder_stride}")
        if self.clock_stages not in ("both", "state"):
            raise ValueError(f"clock_stages must be both|state; got {self.clock_stages!r}")
        for name in ("kp", "p_a", "beta"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0; got {getattr(self, name)}")
        if self.solver not in ("euler", "ab2") or self.clock not in clock.CLOCKS:
            raise ValueError(f"solver must be euler|ab2 and clock {'|'.join(clock.CLOCKS)}; got {self.solver}, "
                             f"{self.clock}")
        M.parse_p_z(self.p_z)
        env_overrides(self.disturb)
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"dtype must be float32 or bfloat16; got {self.dtype!r}")

    @property
    def s(self) -> int:
        return self.execution or max(self.delay, 1)


def check_tasks(tasks) -> None:
    """Closed-loop commands run tasks with an agent; the others are prediction-only scenes."""
    from sim import registry

    bad = [t for t in tasks if t not in registry.AGENT_TASKS]
    if bad or not tasks:
        scenes = ", ".join(t for t in registry.ALL if t not in registry.AGENT_TASKS)
        raise ValueError(f"tasks must be a non-empty subset of {registry.AGENT_TASKS}, the tasks with an agent "
                         f"(scenes without one, {scenes}, are for fbfm predict); got {tuple(tasks)}")


def check_protocol(cell: wiring.Cell, protocols) -> None:
    """(delay, execution) pairs of the `--delay` (or swept delay values) and `--execution` flags against the
    cell's chunk length H; an execution of 0 stands for s = delay.

    The delay's actions execute while the next chunk is generated, so the execution
    horizon s must cover them and leave as many committed actions for the next
    chunk to inherit: delay <= s <= H - delay (RTC's protocol), hence delay <= H // 2.
    Checked before any result is stored, with the flags' names.
    """
    horizon = cell.ckpt.config.horizon
    where = f"the {horizon}-action chunks of {cell.task}/{cell.arch}"
    for delay, execution in protocols:
        if not 0 <= delay <= horizon // 2:
            raise ValueError(f"delay must lie in [0, {horizon // 2}] for {where} (s covers the delay and leaves "
                             f"as many committed actions to the next chunk); got {delay}")
        lo, hi = max(delay, 1), horizon - delay
        if execution and not lo <= execution <= hi:
            raise ValueError(f"execution must be 0 (s = delay) or lie in [max(delay, 1), H - delay] = [{lo}, {hi}] "
                             f"for {where} with delay {delay}; got {execution}")


@dataclasses.dataclass(frozen=True)
class EvalConfig(RunFlags):
    """Flags of `fbfm eval` (defaults: the CPU-sized job; see the README for the full grid)."""

    tasks: tuple[str, ...] = DEFAULT_TASKS
    archs: tuple[str, ...] = ("joint",)
    methods: tuple[str, ...] = ("sync", "none", "rtc", "fbfm")
    episodes: int = 50  # paired episodes per task, model and method
    bid_samples: int = 8
    batch: int = 0  # episodes per compiled call (0: all at once); sets the resume granularity

    def __post_init__(self):
        super().__post_init__()
        M.check_methods(self.methods)
        check_tasks(self.tasks)
        if not self.archs or any(a not in ("joint", "stagewise") for a in self.archs):
            raise ValueError(f"archs must be a non-empty subset of ('joint', 'stagewise'); got {self.archs}")
        if self.clock_stages != "both" and "stagewise" not in self.archs:
            raise ValueError(f"clock_stages {self.clock_stages!r} applies to stage-wise cells; archs {self.archs} "
                             f"has none")
        if self.episodes < 1 or self.bid_samples < 1 or self.batch < 0:
            raise ValueError(f"episodes and bid_samples must be >= 1 and batch >= 0; got "
                             f"{self.episodes}, {self.bid_samples}, {self.batch}")


def env_overrides(disturb: str) -> dict:
    """Task-config overrides of the `--disturb` flag."""
    if disturb == "default":
        return {}
    if disturb == "off":
        return {"disturb_prob": 0.0}
    out = {}
    for item in disturb.split(","):
        if "=" not in item:
            raise ValueError(f"disturb must be 'default', 'off' or 'key=value,...'; got {disturb!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise ValueError(f"disturb: the value of {k.strip()!r} must be a number; got {v!r}") from None
    return out


def episode_keys(seed: int, task: str, n: int) -> jax.Array:
    """Keys shared by every method and architecture of a task: paired initial states and noise."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(task.encode()) & 0x7FFFFFFF)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))


def groups(methods) -> list[tuple[str, ...]]:
    """Methods sharing one compiled program (BID needs its own static sample count)."""
    main = tuple(m for m in methods if not M.METHODS[m][3])
    bid = tuple(m for m in methods if M.METHODS[m][3])
    return [g for g in (main, bid) if g]


def chunks(episodes: int, batch: int) -> list[tuple[int, int]]:
    """(start, size) of the stored chunks: `batch` episodes each (0: all in one)."""
    size = batch or episodes
    return [(i, min(size, episodes - i)) for i in range(0, episodes, size)]


def config_path(cell_dir: pathlib.Path) -> pathlib.Path:
    """The store file holding the configuration its chunks were made with (`resume_key`)."""
    return pathlib.Path(cell_dir) / "config.json"


def chunk_path(cell_dir: pathlib.Path, task: str, arch: str, group, start: int) -> pathlib.Path:
    """The store file of one method group on the chunk of episodes beginning at `start`."""
    return pathlib.Path(cell_dir) / f"{task}_{arch}_{'-'.join(group)}_{start:06d}.npz"


class Runner:
    """Compiles a cell's program once per batch shape and runs batches of rows x episodes."""

    def __init__(self, cell: wiring.Cell, spec=None, mesh=None):
        self.cell, self.spec = cell, spec or cell.spec
        self.mesh = mesh or sharding.mesh()
        self._compiled: dict[int, object] = {}
        self.compile_s = self.run_s = 0.0
        self.compiles = 0
        self.last_compiled = None  # the program of the latest call (benchmarks read its memory analysis)
        self._weights = None

    def __call__(self, rows: list, keys: jax.Array) -> list[dict]:
        """Metrics of each row (a RolloutParams) on every key: a list of {metric: [episodes]}."""
        size = keys.shape[0]
        # Built on the host: `to_global` places them on the mesh once (no device round trip).
        params = jax.tree.map(lambda *x: np.repeat(np.stack([np.asarray(v) for v in x]), size, axis=0), *rows)
        (params, keys_b), n = sharding.pad((params, np.tile(np.asarray(keys), (len(rows), 1))), self.mesh.size)
        batch = sharding.to_global((params, keys_b), sharding.batch_sharding(self.mesh))
        if self._weights is None:  # the model, replicated once per runner
            self._weights = sharding.to_global(self.cell.ckpt.params, sharding.replicated(self.mesh))
        padded = keys_b.shape[0]
        if padded not in self._compiled:
            t0 = time.time()
            fn = sharding.jit_sharded(wiring.program(self.cell, self.spec), self.mesh)
            self._compiled[padded] = fn.lower(self._weights, *batch).compile()
            self.compile_s += time.time() - t0
            self.compiles += 1
        t0 = time.time()
        self.last_compiled = self._compiled[padded]
        out = sharding.gather(self.last_compiled(self._weights, *batch))
        self.run_s += time.time() - t0
        arrays = {f: np.asarray(v)[:n] for f, v in out._asdict().items()}
        return [{f: v[i * size : (i + 1) * size] for f, v in arrays.items()} for i in range(len(rows))]


def load_eval_cell(cfg, task: str, arch: str) -> wiring.Cell:
    """The cell of `task`/`arch` with the solver and clock flags of an eval-like config (`clock_stages` on
    stage-wise cells; a joint cell's one flow takes the whole clock)."""
    return wiring.load_cell(task, arch, checkpoints=cfg.checkpoints, env_overrides=env_overrides(cfg.disturb),
                            num_steps=cfg.num_steps, action_steps=cfg.action_steps, solver=cfg.solver,
                            clock=cfg.clock, clock_stages=cfg.clock_stages if arch == "stagewise" else "both",
                            native_every=cfg.native_every, min_execution=cfg.s, dtype=cfg.dtype)


def load_checked_cell(cfg, task: str, arch: str, protocols, min_execution: int, encoder_strides) -> wiring.Cell:
    """The cell of `task`/`arch`, its checkpoint's chunk length checked against the (delay, execution) pairs
    (`check_protocol`) and the rolling target's strides e (`--encoder-stride` or the swept values, in [0, H]: a
    window step past the chunk would never see a transition) before the spec takes `min_execution`, whose own
    check would not name the flags."""
    cell = load_eval_cell(dataclasses.replace(cfg, delay=0, execution=0), task, arch)  # min_execution 1 until then
    check_protocol(cell, protocols)
    horizon = cell.ckpt.config.horizon
    for e in encoder_strides:
        if not 0 <= e <= horizon:
            raise ValueError(f"encoder_stride must lie in [0, {horizon}] for the {horizon}-action chunks of "
                             f"{task}/{arch}; got {e}")
    return wiring.with_spec(cell, min_execution=min_execution)


def load_checked_cells(cfg: EvalConfig) -> dict[tuple[str, str], wiring.Cell]:
    """Every (task, arch) cell of `cfg`, loaded and checked against the flags before anything is stored: a
    bad flag then leaves no store behind that would refuse the corrected rerun of the same --name."""
    protocol = [(cfg.delay, cfg.execution)]
    return {(t, a): load_checked_cell(cfg, t, a, protocol, cfg.s, [cfg.encoder_stride])
            for t in cfg.tasks for a in cfg.archs}


def run_cell(cfg: EvalConfig, cell: wiring.Cell, cell_dir: pathlib.Path, bar=None, mesh=None) -> dict:
    """Runs (or resumes) one (task, arch) cell (from `load_checked_cells`); returns {method: {metric:
    [episodes]}}, timings."""
    task, arch, ck = cell.task, cell.arch, cell.ckpt.config
    p_z = M.resolve_p_z(cfg.p_z, cfg.delay, ck.horizon, ck.state_stride, ck.d_z, ck.d_a)
    kw = dict(delay=cfg.delay, execution=cfg.s, kp=cfg.kp, p_z=p_z, p_a=cfg.p_a, beta=cfg.beta,
              encoder_stride=cfg.encoder_stride)
    keys_all = episode_keys(cfg.seed, task, cfg.episodes)
    per_method: dict[str, dict[str, list]] = {m: {} for m in cfg.methods}
    timing = {"compile_s": 0.0, "run_s": 0.0}
    reused = 0  # episodes (x methods) read back from the store instead of computed
    for group in groups(cfg.methods):
        spec = cell.spec if group[0] != "bid" else dataclasses.replace(cell.spec, bid_samples=cfg.bid_samples)
        runner = Runner(cell, spec, mesh)
        for start, size in chunks(cfg.episodes, cfg.batch):
            path, runs = chunk_path(cell_dir, task, arch, group, start), size * len(group)
            if not sharding.agree(path.is_file()):  # process 0's store decides for every process
                label = f"{task}/{arch} {','.join(group)}"
                if bar is not None:  # the first call of a runner compiles: say so, it is most of a small run
                    bar.set_postfix_str(label + ("" if runner.compiles else " compiling"))
                rows = [M.method_params(m, ck.horizon, **kw) for m in group]
                outs = runner(rows, keys_all[start : start + size])
                if sharding.is_main():
                    reporting.write_npz(path, {f"{m}/{f}": v for m, o in zip(group, outs, strict=True)
                                               for f, v in o.items()})
                if bar is not None:
                    bar.set_postfix_str(label, refresh=False)
                    bar.update(runs)
            else:
                reused += runs
                if bar is not None:  # finished before: out of the bar, so that its rate and ETA are this run's
                    bar.total -= runs
                    bar.refresh()
            if sharding.is_main():
                loaded = np.load(path)
                for key in loaded.files:
                    m, f = key.split("/")
                    per_method[m].setdefault(f, []).append(loaded[key])
        timing["compile_s"] += runner.compile_s
        timing["run_s"] += runner.run_s
    # Only process 0 holds the store; the others took part in the computation alone.
    results = {m: {f: np.concatenate(v) for f, v in d.items()} for m, d in per_method.items()} if sharding.is_main() \
        else {}
    return {"results": results, "timing": timing, "reused_episodes": reused, "p_z": p_z,
            "spec": dataclasses.asdict(cell.spec)}


def summarize(task: str, arch: str, results: dict) -> list[dict]:
    """Rows of the results table: rate, Wilson interval and paired tests per method."""
    rows = []
    for m, r in results.items():
        rs = stats.rate_summary(r["success"])
        row = {"task": task, "arch": arch, "method": m, "successes": rs.successes, "episodes": rs.n,
               "success": rs.rate, "ci_low": rs.low, "ci_high": rs.high,
               "mean_length": float(np.mean(r["length"])),
               "max_action_norm": float(np.max(r["max_action_norm"])),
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


def run(cfg: EvalConfig) -> dict:
    """The whole evaluation; returns the record also written to results/<name>.json."""
    out = pathlib.Path(cfg.out)
    cell_dir = out / cfg.name
    t_start = time.time()
    loaded = load_checked_cells(cfg)
    cell_dir.mkdir(parents=True, exist_ok=True)
    _check_resume(cell_dir, cfg)
    total = len(cfg.tasks) * len(cfg.archs) * len(cfg.methods) * cfg.episodes
    bar = reporting.progress(total, "eval episodes", cfg.progress and sharding.is_main())
    rows, cells = [], {}
    for task in cfg.tasks:
        for arch in cfg.archs:
            cell = run_cell(cfg, loaded.pop((task, arch)), cell_dir, bar)
            rows += summarize(task, arch, cell["results"]) if cell["results"] else []
            cells[f"{task}/{arch}"] = {"timing": cell["timing"], "reused_episodes": cell["reused_episodes"],
                                       "p_z": cell["p_z"], "spec": cell["spec"]}
    if bar is not None:
        bar.close()
    from models.layers import attention_layout

    record = {"config": dataclasses.asdict(cfg), "provenance": provenance.record(),
              "attention": attention_layout("auto"), "seed": cfg.seed,  # the layout the models traced here
              "wall_s": time.time() - t_start, "cells": cells, "rows": rows,
              "methods": {m: M.DESCRIPTIONS[m] for m in cfg.methods}}
    if sharding.is_main():
        reporting.write_json(out / f"{cfg.name}.json", record)
        reporting.write_csv(out / f"{cfg.name}.csv", rows)
        reporting.plot_success(out / f"{cfg.name}.png", rows, title=f"fbfm eval ({record['provenance']['device']})")
    return record


def _file_digest(path: pathlib.Path) -> str:
    if not path.is_file():
        return "missing"
    return "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()


def resume_key(cfg) -> dict:
    """The configuration that results are reused for: everything but the progress bar and the output
    location (the store's own place), with the checkpoints named by content (so a clone elsewhere
    resumes, and a retrained model never does)."""
    key = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("progress", "out")}
    for flag, before in (("clock_stages", "both"), ("encoder_stride", 0)):  # flags added later: at their
        if key[flag] == before:  # defaults the program is the one before them, so older stores resume
            del key[flag]
    from models.layers import attention_layout

    # Keyed by the attention layout the models trace on this backend: "tokens" has no key (stores made before
    # the layout was one resume), any other layout ("heads" on a GPU) has, so a "tokens" store is not continued
    # heads-first.
    layout = attention_layout("auto")
    if layout != "tokens":
        key["attention"] = layout
    tasks = key["tasks"] if "tasks" in key else (key["task"],)
    archs = key["archs"] if "archs" in key else (key["arch"],)
    key["checkpoints"] = {f"{t}_{a}": _file_digest(wiring.checkpoint_path(cfg.checkpoints, t, a))
                          for t in tasks for a in archs}
    return json.loads(json.dumps(key))


def _check_resume(cell_dir: pathlib.Path, cfg: EvalConfig) -> None:
    """Chunks in `cell_dir` are reused only by an identical configuration (see `resume_key`)."""
    fp = config_path(cell_dir)
    key = resume_key(cfg)
    if not sharding.agree(not (fp.is_file() and json.loads(fp.read_text()) != key)):
        raise ValueError(f"{cell_dir} holds results of a different configuration; pass another --name "
                         f"or delete that directory")
    if sharding.is_main():
        fp.write_text(json.dumps(key, indent=2, sort_keys=True))


def main(cfg: EvalConfig) -> int:
    record = run(cfg)
    if not sharding.is_main():
        return 0
    print(reporting.table(record["rows"]))
    reused = sum(c["reused_episodes"] for c in record["cells"].values())
    if reused:
        total = sum(r["episodes"] for r in record["rows"])
        print(f"\nresumed: {reused} of {total} episode runs read back from {cfg.out}/{cfg.name}/ (same "
              f"configuration); the timings recorded are this run's")
    print(f"\nwrote {cfg.out}/{cfg.name}.json, .csv, .png  ({record['wall_s']:.0f} s, "
          f"{record['provenance']['device']}, commit {record['provenance']['commit']})")
    if cfg.tasks == DEFAULT_TASKS and cfg.archs == ("joint",):
        print("full grid: fbfm eval --tasks push ball_stop push_sequence --archs joint stagewise "
              "--methods sync none rtc rtc_exp bid fbfm --episodes 1000 --batch 500 --name full")
    return 0
