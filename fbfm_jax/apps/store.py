"""The result store of `fbfm eval` and `fbfm sweep`: where each chunk lives, and when it is reused.

`OUT/NAME/config.json` holds the configuration the store's chunks were made with (`resume_key`); each
method group's chunk of episodes is one `.npz`, written atomically as soon as it exists, so a rerun of
the same command (after a crash or Ctrl-C) reads finished chunks back instead of computing them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib

from fbfm_jax.apps import config, sharding, wiring
from fbfm_jax.apps import methods as M
from fbfm_jax.apps.reporting import write_npz  # noqa: F401  (the store's chunk writer)
from fbfm_jax.io import atomic_write


def groups(methods) -> list[tuple[str, ...]]:
    """Methods sharing one compiled program (BID needs its own static sample count)."""
    main = tuple(m for m in methods if not M.METHODS[m].bid)
    bid = tuple(m for m in methods if M.METHODS[m].bid)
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


def saved_runs(cfg, cell_dir: pathlib.Path) -> int:
    """Episode runs (episodes x methods) of an eval config already in its store."""
    return sum(size * len(group) for t in cfg.tasks for a in cfg.archs for group in groups(cfg.methods)
               for start, size in chunks(cfg.episodes, cfg.batch)
               if chunk_path(cell_dir, t, a, group, start).is_file())


def _file_digest(path: pathlib.Path) -> str:
    if not path.is_file():
        return "missing"
    return "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()


# Flags added after the first stores and records, at the value that runs the program from before them.
ADDED_LATER = {"clock_stages": "both", "encoder_stride": 0, "safeguard": "none", "rho": 1.0, "clip": 0.0,
               "ki": 0.0, "kd": 0.0, "temperature": 1.0}


def setting(config: dict, name: str):
    """A recorded config's `name`; a flag added later reads as its earlier default in records made before it."""
    return config.get(name, ADDED_LATER.get(name))


def resume_key(cfg) -> dict:
    """The configuration that results are reused for: everything but the progress lines and the output
    location (the store's own place), with the checkpoints named by content (so a clone elsewhere
    resumes, and a retrained model never does)."""
    key = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("progress", "out")}
    for flag, before in ADDED_LATER.items():  # at these the program is the one before them: older stores resume
        if key.get(flag, before) == before:
            key.pop(flag, None)
    if key.get("action_steps") == 0 and key.get("param") != "num_steps":
        # A sweep's --action-steps 0 off num_steps runs fbfm eval's 10 (`sweep.steps`): keyed as the 10 it runs,
        # so stores made before 0 was its default resume.
        key["action_steps"] = config.RunFlags.action_steps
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


def check_resume(cell_dir: pathlib.Path, cfg) -> None:
    """Creates the store, or checks that it holds chunks of this configuration (see `resume_key`)."""
    fp = config_path(cell_dir)
    key = resume_key(cfg)
    if not sharding.agree(not (fp.is_file() and json.loads(fp.read_text()) != key)):
        raise ValueError(f"{cell_dir} holds results of a different configuration; pass another --name "
                         f"or delete that directory")
    if sharding.is_main():
        atomic_write(fp, lambda f: f.write(json.dumps(key, indent=2, sort_keys=True)))
