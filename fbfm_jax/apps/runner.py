"""Running the cells of an evaluation: compiled programs per batch shape, chunks written as they finish.

Every (task, architecture) cell runs its methods in one batch from the same initial states and noise keys
(paired by construction); each chunk of episodes is one compiled call whose metrics go to the store
(`fbfm_jax.apps.store`) as soon as they exist.
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys
import time
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from fbfm_jax.apps import config as C
from fbfm_jax.apps import methods as M
from fbfm_jax.apps import sharding, store, wiring


def episode_keys(seed: int, task: str, n: int) -> jax.Array:
    """Keys shared by every method and architecture of a task: paired initial states and noise."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(task.encode()) & 0x7FFFFFFF)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))


class Runner:
    """Compiles a cell's program once per batch shape and runs batches of rows x episodes.

    `on_compile()`, if given, is called before each compile (the progress line says what compiles)."""

    def __init__(self, cell: wiring.Cell, spec=None, mesh=None, on_compile=None):
        self.cell, self.spec = cell, spec or cell.spec
        self.mesh = mesh or sharding.mesh()
        self.on_compile = on_compile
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
            if self.on_compile is not None:
                self.on_compile()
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
    return wiring.load_cell(task, arch, checkpoints=cfg.checkpoints, env_overrides=C.env_overrides(cfg.disturb),
                            num_steps=cfg.num_steps, action_steps=cfg.action_steps, solver=cfg.solver,
                            clock=cfg.clock, clock_stages=cfg.clock_stages if arch == "stagewise" else "both",
                            native_every=cfg.native_every, min_execution=cfg.s, dtype=cfg.dtype)


def load_checked_cell(cfg, task: str, arch: str, protocols, min_execution: int, encoder_strides) -> wiring.Cell:
    """The cell of `task`/`arch`, its checkpoint's chunk length checked against the (delay, execution) pairs
    (`config.check_protocol`) and the rolling target's strides (`config.check_strides`) before the spec takes
    `min_execution`, whose own check would not name the flags."""
    cell = load_eval_cell(dataclasses.replace(cfg, delay=0, execution=0), task, arch)  # min_execution 1 until then
    C.check_protocol(cell, protocols)
    C.check_strides(cell, encoder_strides)
    return wiring.with_spec(cell, min_execution=min_execution)


def load_checked_cells(cfg: C.EvalConfig) -> dict[tuple[str, str], wiring.Cell]:
    """Every (task, arch) cell of `cfg`, loaded and checked against the flags before anything is stored: a
    bad flag then leaves no store behind that would refuse the corrected rerun of the same --name."""
    protocol = [(cfg.delay, cfg.execution)]
    return {(t, a): load_checked_cell(cfg, t, a, protocol, cfg.s, [cfg.encoder_stride])
            for t in cfg.tasks for a in cfg.archs}


def _padded(runs: int, devices: int) -> int:
    return runs + (-runs) % devices


def programs_to_compile(cfg: C.EvalConfig, cell_dir: pathlib.Path, devices: int) -> int:
    """Compiled programs the job still needs: one per (cell, method group, padded batch) with a missing chunk."""
    count = 0
    for t in cfg.tasks:
        for a in cfg.archs:
            for group in store.groups(cfg.methods):
                missing = [size for start, size in store.chunks(cfg.episodes, cfg.batch)
                           if not store.chunk_path(cell_dir, t, a, group, start).is_file()]
                count += len({_padded(size * len(group), devices) for size in missing})
    return count


class Progress:
    """Progress lines on stderr: a phase line per compile, then one per finished chunk with rate and ETA."""

    def __init__(self, total: int, programs: int, enabled: bool = True, stream=None):
        self.total, self.programs, self.enabled = total, programs, enabled
        self.stream = stream or sys.stderr
        self.done = self.compiled = 0
        self.run_s = 0.0

    def _say(self, text: str) -> None:
        if self.enabled:
            print(text, file=self.stream, flush=True)

    def compiling(self, label: str) -> None:
        self.compiled += 1
        self._say(f"compiling {label}, {self.compiled} of {self.programs} programs")

    def finished(self, label: str, runs: int, seconds: float) -> None:
        self.done += runs
        self.run_s += seconds
        rate = self.done / max(self.run_s, 1e-9)
        left = self.total - self.done
        eta = _duration(left / rate) + (" + compiles" if left and self.compiled < self.programs else "")
        self._say(f"{label}: {self.done} of {self.total} episode runs ({100 * self.done / max(self.total, 1):.0f}%), "
                  f"{rate:.1f} runs/s, ETA {eta}")


def _duration(seconds: float) -> str:
    seconds = round(seconds)
    return f"{seconds // 60} min {seconds % 60:02d} s" if seconds >= 60 else f"{seconds} s"


def run_cell(cfg: C.EvalConfig, cell: wiring.Cell, cell_dir: pathlib.Path, progress: Progress | None = None,
             mesh=None) -> dict:
    """Runs (or resumes) one (task, arch) cell (from `load_checked_cells`); returns {method: {metric:
    [episodes]}}, timings."""
    task, arch, ck = cell.task, cell.arch, cell.ckpt.config
    p_z = M.resolve_p_z(cfg.p_z, cfg.delay, ck.horizon, ck.state_stride, ck.d_z, ck.d_a)
    kw = dict(delay=cfg.delay, execution=cfg.s, kp=cfg.kp, p_z=p_z, p_a=cfg.p_a, beta=cfg.beta,
              encoder_stride=cfg.encoder_stride, temperature=cfg.temperature, **cfg.guard())
    keys_all = episode_keys(cfg.seed, task, cfg.episodes)
    per_method: dict[str, dict[str, list]] = {m: {} for m in cfg.methods}
    timing = {"compile_s": 0.0, "run_s": 0.0}
    reused = 0  # episodes (x methods) read back from the store instead of computed
    for group in store.groups(cfg.methods):
        label = f"{task}/{arch} {','.join(group)}"
        spec = cell.spec if group[0] != "bid" else dataclasses.replace(cell.spec, bid_samples=cfg.bid_samples)
        on_compile = (lambda label=label: progress.compiling(label)) if progress is not None else None
        runner = Runner(cell, spec, mesh, on_compile)
        for start, size in store.chunks(cfg.episodes, cfg.batch):
            path, runs = store.chunk_path(cell_dir, task, arch, group, start), size * len(group)
            if not sharding.agree(path.is_file()):  # process 0's store decides for every process
                rows = [M.method_params(m, ck.horizon, **kw) for m in group]
                before = runner.run_s
                outs = runner(rows, keys_all[start : start + size])
                if sharding.is_main():
                    store.write_npz(path, {f"{m}/{f}": v for m, o in zip(group, outs, strict=True)
                                           for f, v in o.items()})
                if progress is not None:
                    progress.finished(label, runs, runner.run_s - before)
            else:
                reused += runs
            if sharding.is_main():
                with np.load(path) as loaded:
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
