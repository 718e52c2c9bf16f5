"""`fbfm train`, `fbfm data` and `fbfm render`: thin wrappers over `models` and `sim`."""

from __future__ import annotations

import dataclasses
import json

from models.train import TrainConfig


@dataclasses.dataclass(frozen=True)
class TrainFlags(TrainConfig):
    """Flags of `fbfm train`: flow-matching training of a world-action model on demonstrations."""

    def __post_init__(self):
        super().__post_init__()
        from sim import registry

        tasks = registry.ALL if self.arch == "world" else registry.AGENT_TASKS
        if self.task not in tasks:
            scenes = ", ".join(t for t in registry.ALL if t not in registry.AGENT_TASKS)
            raise ValueError(f"task must be one of {tasks} for arch {self.arch!r} (scenes without an agent, "
                             f"{scenes}, take --arch world); got {self.task!r}")


def train_main(cfg) -> int:
    from fbfm_jax.apps import demos, provenance
    from models import train

    record = train.train(cfg, load_source=demos.load_source, provenance=provenance.record())
    print(json.dumps({k: record[k] for k in ("task", "arch", "steps", "params", "final_train_loss",
                                             "final_val_loss", "steps_per_s", "device")}, indent=2))
    print(f"wrote {cfg.out}/model.ckpt, loss.csv, loss.png, train.json")
    return 0


def data_main(cfg) -> int:
    from sim import data

    summary = data.generate(cfg, progress=True)
    print(json.dumps(summary, indent=2, default=str))
    return 0


def render_main(cfg) -> int:
    from sim import render

    path = render.render(cfg)
    print(f"wrote {path}")
    return 0


def _table():
    table = {"train": (TrainFlags, train_main)}
    try:  # data and render need mujoco; training from latent files does not
        from sim.data import DataConfig
        from sim.render import RenderConfig
    except ImportError:  # pragma: no cover - machines without mujoco
        return table
    return table | {"data": (DataConfig, data_main), "render": (RenderConfig, render_main)}


COMMANDS = _table()
