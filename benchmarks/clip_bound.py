"""The clip safeguard's bound read off the training data: the largest token norm of the normalised chunks.

    fbfm data --task push --episodes 64 --seed 5 --out DIR
    python -m benchmarks.clip_bound --task push --data DIR --out results/gains/clip_bound.json

`fbfm_jax.safeguard.clip_endpoint` scales each token of the guided endpoint (one state slot [d_z], one action
[d_a], in model units) onto the ball of radius max(clip, native token norm). "The range seen in training" is
the largest norm a token of a training chunk has once the checkpoint's normaliser has mapped it to model
units: states and actions of the self-consistent forks (the chunks the model is trained on) and of the main
trajectory. The record keeps the maxima and upper quantiles per modality; `clip` is the larger maximum,
rounded up to a tenth.
"""

from __future__ import annotations

import argparse
import math
import pathlib

import numpy as np

from benchmarks.common import write


def token_norms(z: list, a: list, normalizer) -> dict[str, np.ndarray]:
    """Norms of every state token (latents `z`, arrays [..., d_z]) and every action token (`a`, [..., d_a]),
    in model units."""
    zn = np.concatenate([np.linalg.norm(np.asarray(normalizer.z(x)), axis=-1).ravel() for x in z])
    an = np.concatenate([np.linalg.norm(np.asarray(normalizer.a(x)), axis=-1).ravel() for x in a])
    return {"state": zn, "action": an}


def bound(norms: dict[str, np.ndarray]) -> float:
    """The clip bound: the largest token norm of any modality, rounded up to a tenth."""
    return math.ceil(10 * max(float(v.max()) for v in norms.values())) / 10


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="push")
    p.add_argument("--arch", default="joint", help="whose checkpoint's normaliser maps the data to model units")
    p.add_argument("--data", required=True, help="a `fbfm data` directory of the task (recipe chunks: its forks)")
    p.add_argument("--out", default="results/gains/clip_bound.json")
    args = p.parse_args(argv)
    from fbfm_jax.apps import demos
    from models import checkpoint
    from sim import data as sim_data

    ckpt = pathlib.Path("checkpoints") / f"{args.task}_{args.arch}.ckpt"
    demo = sim_data.load(args.data)
    z, forks = demos.encode(args.task, demo)
    zs, acts = [z] + ([forks.z] if forks is not None else []), [demo["label"]] + (
        [forks.a] if forks is not None else [])
    norms = token_norms(zs, acts, checkpoint.load(ckpt).normalizer)
    meta = demo["meta"]
    data = {"dir": args.data, "episodes": meta.get("total_episodes"), "seed": meta.get("seed"),
            "data_config": meta.get("data_config")}
    record = {"task": args.task, "checkpoint": str(ckpt), "data": data, "clip": bound(norms)}
    for k, v in norms.items():
        record[k] = {"tokens": int(v.size), "max": float(v.max()),
                     **{f"q{q}": float(np.quantile(v, q / 100)) for q in (99, 99.9)}}
    write(pathlib.Path(args.out), record, "benchmarks.clip_bound")
    print(record)


if __name__ == "__main__":
    main()
