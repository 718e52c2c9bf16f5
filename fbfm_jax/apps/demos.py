"""Demonstrations from `sim` for `models`: encoding simulator datasets into latent files and training sources.

`models` trains on arrays and latent-demonstration files and never imports
`sim`; this module is where the two meet (with `wiring` for evaluation):

    python -m fbfm_jax.apps.demos --task push --data data/push --out data/push.latents.npz
    python -m fbfm_jax.apps.demos --task push --data data/push.latents.npz --max-steps 120 --out short.npz
"""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from models import dataset


def encode(task: str, demo: dict):
    """Latents of a loaded `sim.data` dataset: (z [E, T+1, d_z], forks as a `dataset.Forked` or None)."""
    from sim import registry

    env = registry.load(task)
    enc = jax.jit(env.encode)
    z = np.asarray(enc(jnp.asarray(demo["obs"])))
    forks = None
    if "fork_obs" in demo:  # recipe "chunks": the forks' states are encoded the same way
        forks = dataset.Forked(np.asarray(enc(jnp.asarray(demo["fork_obs"]))), demo["fork_action"],
                               demo["fork_every"], demo.get("fork_observed"), demo.get("fork_kick"))
    return z, forks


def export_latents(task: str, data_dir: str, out: str) -> dict:
    """Encodes a `sim.data` dataset with the task's encoder into a latent-demonstration file."""
    from sim import data as sim_data

    demo = sim_data.load(data_dir)
    if demo["meta"].get("task") != task:
        raise ValueError(f"{data_dir} holds task {demo['meta'].get('task')!r}, not {task!r}")
    z, forks = encode(task, demo)
    dataset.save_latents(out, z, demo["label"], demo["condition"],
                         {"task": task, "source": str(data_dir), **demo["meta"]},
                         disturb_time=demo["disturb_time"], forks=forks)
    return {"task": task, "episodes": int(z.shape[0]), "steps": int(z.shape[1] - 1), "out": out}


def load_source(cfg, source: str):
    """A training source for `models.train.train`: a latent `.npz`, or a `sim.data` directory (encoded here,
    generated with the default recipe on first use; "" is data/<task>)."""
    from models import train
    from sim import data as sim_data

    if source.endswith(".npz"):
        return train.latent_source(cfg, source)
    root = pathlib.Path(source or f"data/{cfg.task}")
    if not (root / "meta.json").is_file():
        sim_data.generate(sim_data.DataConfig(task=cfg.task, episodes=cfg.episodes, out=str(root), seed=cfg.seed),
                          progress=cfg.progress)
    demo = sim_data.load(str(root))
    if demo["meta"].get("task") != cfg.task:
        raise ValueError(f"{root} holds task {demo['meta'].get('task')!r}, not {cfg.task!r}")
    z, forks = encode(cfg.task, demo)
    return (z, np.asarray(demo["label"]), np.asarray(demo["condition"]), np.asarray(demo["disturb_time"]), forks,
            demo["meta"])


def main(argv=None) -> None:
    """Export a dataset's latents, or (`--max-steps N` on a latent file) keep its first N steps per episode."""
    import argparse

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--task", required=True, help="the task the data belongs to")
    p.add_argument("--data", required=True, help="a sim.data directory, or a latent .npz with --max-steps")
    p.add_argument("--out", required=True, help="the latent-demonstration .npz to write")
    p.add_argument("--max-steps", type=int, default=None, help="keep the first N control steps (>= 1)")
    a = p.parse_args(argv)
    if a.max_steps is not None:
        if not a.data.endswith(".npz"):
            p.error("--max-steps: needs a latent-demonstration .npz as --data")
        task = dataset.load_latents(a.data)["meta"].get("task")
        if task != a.task:
            p.error(f"--data: holds task {task!r}, not {a.task!r}")
        print(dataset.truncate_latents(a.data, a.out, a.max_steps))
    else:
        print(export_latents(a.task, a.data, a.out))


if __name__ == "__main__":
    main()
