"""`fbfm train`, `fbfm data` and `fbfm render`: thin wrappers over `models` and `sim`."""

from __future__ import annotations

import json


def train_main(cfg) -> int:
    from fbfm_jax.apps import demos
    from models import train

    record = train.train(cfg, load_source=demos.load_source)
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
    from models.train import TrainConfig

    table = {"train": (TrainConfig, train_main)}
    try:  # data and render need mujoco; training from latent files does not
        from sim.data import DataConfig
        from sim.render import RenderConfig
    except ImportError:  # pragma: no cover - machines without mujoco
        return table
    return table | {"data": (DataConfig, data_main), "render": (RenderConfig, render_main)}


COMMANDS = _table()
