"""Retrain the shipped agent checkpoints on self-consistent chunks: data, latents, one training process per model.

    python -m benchmarks.retrain --out runs/retrain --tasks push ball_stop --archs joint stagewise

For each task it generates demonstrations with `sim.data`'s "chunks" recipe
(forks of the noisy rollout, stale-prefix forks; `--recipe trajectory` gives
the old windows for the A/B), encodes them into a latent file, then trains
every (task, arch) as its own process, concurrently (one GPU, or the CPU's
cores), each a `models.train` run with the same schedule wherever it runs.
Every stage resumes: complete datasets, latent files and finished runs are
kept. `OUT/retrain.json` records the commands, data sizes and wall times;
`--install` copies the checkpoints into checkpoints/ and their records into
checkpoints/manifest.json.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

from benchmarks.common import ROOT
from fbfm_jax.io import atomic_write_bytes, atomic_write_text

TRAIN_FLAGS = ("steps", "batch_size", "lr", "warmup", "width", "depth", "mlp_ratio", "token_layout", "time_budget_s",
               "seed", "observe_max")


def make_data(task: str, out: pathlib.Path, episodes: int, seed: int, recipe: str, shard_size: int,
              fork_kick_prob: float = 0.0, fork_disturb: str = "inherit", stale_fraction: float = 0.3,
              observe_fraction: float = 0.0, observe_kick_prob: float = 0.5, observe_prefix: str = "stale") -> dict:
    """The task's demonstrations (resumed if present) and their latent file; returns a record.

    The file name carries every recipe option that differs from the default (`_calm`: fork_disturb "off",
    `_stale0.1`: stale_fraction 0.1, `_kick0.25`: fork_kick_prob 0.25, `_obs0.5`: observe_fraction 0.5,
    `_okick0.25`: observe_kick_prob 0.25, `_ocalm`: observe_prefix "calm")."""
    from fbfm_jax.apps import demos
    from sim import data as sim_data

    name = (f"{task}_{recipe}" + ("_calm" if fork_disturb == "off" else "")
            + (f"_stale{stale_fraction:g}" if stale_fraction != 0.3 else "")
            + (f"_kick{fork_kick_prob:g}" if fork_kick_prob else "")
            + (f"_obs{observe_fraction:g}" if observe_fraction else "")
            + (f"_okick{observe_kick_prob:g}" if observe_fraction and observe_kick_prob != 0.5 else "")
            + ("_ocalm" if observe_fraction and observe_prefix == "calm" else ""))
    root = out / "data" / name
    t0 = time.time()
    summary = sim_data.generate(sim_data.DataConfig(task=task, episodes=episodes, out=str(root), seed=seed,
                                                    recipe=recipe, shard_size=shard_size,
                                                    fork_kick_prob=fork_kick_prob, fork_disturb=fork_disturb,
                                                    stale_fraction=stale_fraction,
                                                    observe_fraction=observe_fraction,
                                                    observe_kick_prob=observe_kick_prob,
                                                    observe_prefix=observe_prefix), progress=False)
    latents = out / f"{name}.latents.npz"
    kick_flag = ((f" --fork-kick-prob {fork_kick_prob:g}" if fork_kick_prob else "")
                 + (f" --fork-disturb {fork_disturb}" if fork_disturb != "inherit" else "")
                 + (f" --stale-fraction {stale_fraction:g}" if stale_fraction != 0.3 else "")
                 + (f" --observe-fraction {observe_fraction:g}" if observe_fraction else "")
                 + (f" --observe-kick-prob {observe_kick_prob:g}" if observe_fraction else "")
                 + (f" --observe-prefix {observe_prefix}" if observe_fraction and observe_prefix != "stale" else ""))
    if not latents.is_file():
        demos.export_latents(task, str(root), str(latents))
    return {"task": task, "recipe": recipe, "episodes": episodes, "seed": seed, "data": str(root),
            "latents": str(latents), "latents_bytes": latents.stat().st_size, "data_s": time.time() - t0,
            "expert_success": summary["success_rate"],
            "fork_kick_prob": fork_kick_prob, "fork_disturb": fork_disturb, "stale_fraction": stale_fraction,
            "observe_fraction": observe_fraction, "observe_kick_prob": observe_kick_prob,
            "observe_prefix": observe_prefix,
            "command": f"fbfm data --task {task} --episodes {episodes} --seed {seed} --recipe {recipe} "
                       f"--shard-size {shard_size}" + kick_flag + f" --out {root}"}


def train_command(task: str, arch: str, latents: str, run: pathlib.Path, args) -> list[str]:
    """One `models.train` process (the same run as `fbfm train` with these flags)."""
    flags = {name: getattr(args, name) for name in TRAIN_FLAGS}
    code = ("import sys, json; from models import train; from fbfm_jax.apps import provenance; "
            "cfg = train.TrainConfig(**json.loads(sys.argv[1])); "
            "train.train(cfg, provenance=provenance.record(sys.argv[2]))")
    cfg = dict(task=task, arch=arch, data=latents, out=str(run), steps_per_call=args.steps_per_call,
               val_every=args.val_every, progress=False, **flags)
    if args.init:  # warm start: the checkpoint's own normalisation and config are kept (models.train)
        cfg["init"] = str(pathlib.Path(args.init) / f"{task}_{arch}.ckpt")
    return [sys.executable, "-c", code, json.dumps(cfg), "models.train.train(TrainConfig(**" + json.dumps(cfg) + "))"]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/retrain")
    p.add_argument("--tasks", nargs="+", default=["push", "ball_stop"])
    p.add_argument("--archs", nargs="+", default=["joint", "stagewise"], choices=["joint", "stagewise"])
    p.add_argument("--episodes", type=int, default=2000)
    p.add_argument("--recipe", default="chunks", choices=["chunks", "trajectory"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fork-kick-prob", type=float, default=0.0,
                   help="forks given a kick of their own in their first steps (sim.data.DataConfig)")
    p.add_argument("--fork-disturb", default="inherit", choices=["inherit", "off"],
                   help="whether the episode's future kick fires inside the forks (sim.data.DataConfig)")
    p.add_argument("--stale-fraction", type=float, default=0.3, help="forks with a stale prefix (sim.data)")
    p.add_argument("--observe-fraction", type=float, default=0.0,
                   help="observed windows: a committed prefix whose states the model is told it observes (sim.data)")
    p.add_argument("--observe-kick-prob", type=float, default=0.5, help="observed windows with a kick (sim.data)")
    p.add_argument("--shard-size", type=int, default=256, help="episodes simulated per compiled call")
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--warmup", type=int, default=500)
    p.add_argument("--width", type=int, default=0)
    p.add_argument("--depth", type=int, default=0)
    p.add_argument("--mlp-ratio", type=float, default=0.0, help="0: the model's default")
    p.add_argument("--token-layout", default="slot", choices=["slot", "step", "flat"])
    p.add_argument("--time-budget-s", type=float, default=0.0)
    p.add_argument("--observe-max", type=int, default=0,
                   help="> 0: the model reads the observed-window length o / observe_max (models.condition_map)")
    p.add_argument("--init", default="", help="warm start from DIR/<task>_<arch>.ckpt (same architecture)")
    p.add_argument("--steps-per-call", type=int, default=100)
    p.add_argument("--val-every", type=int, default=1000)
    p.add_argument("--install", action="store_true", help="copy the checkpoints into checkpoints/ and the manifest")
    args = p.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from fbfm_jax.apps import provenance

    command = "python -m benchmarks.retrain " + " ".join(argv if argv is not None else sys.argv[1:])
    record = {"provenance": provenance.record(command), "data": [], "runs": []}
    for task in args.tasks:
        record["data"].append(make_data(task, out, args.episodes, args.seed, args.recipe, args.shard_size,
                                        args.fork_kick_prob, args.fork_disturb, args.stale_fraction,
                                        args.observe_fraction, args.observe_kick_prob))
        print(json.dumps(record["data"][-1]), flush=True)
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false", PYTHONUNBUFFERED="1")
    procs = []
    for task, made in zip(args.tasks, record["data"], strict=True):
        for arch in args.archs:
            run = out / f"{task}_{arch}"
            run.mkdir(parents=True, exist_ok=True)
            if (run / "model.ckpt").is_file():
                continue
            log = open(run / "log.txt", "w")  # noqa: SIM115 - closed after the process ends
            procs.append((task, arch, run, log, time.time(),
                          subprocess.Popen(train_command(task, arch, made["latents"], run, args), cwd=ROOT,
                                           stdout=log, stderr=subprocess.STDOUT, env=env)))
    for task, arch, _run, log, t0, proc in procs:
        rc = proc.wait()
        log.close()
        print(f"{task}/{arch}: exit {rc} after {time.time() - t0:.0f} s", flush=True)
    for task in args.tasks:
        for arch in args.archs:
            run = out / f"{task}_{arch}"
            if not (run / "train.json").is_file():
                raise SystemExit(f"training {task}/{arch} failed: see {run / 'log.txt'}")
            train = json.loads((run / "train.json").read_text())
            record["runs"].append({k: train[k] for k in ("task", "arch", "steps", "params", "final_train_loss",
                                                         "final_val_loss", "wall_s_this_session", "steps_per_s",
                                                         "device", "jax")} | {"run": str(run)})
    (out / "retrain.json").write_text(json.dumps(record, indent=2))
    if args.install:
        install(out, args.tasks, args.archs)


def install(out: pathlib.Path, tasks, archs) -> None:
    """Copies each run's checkpoint to checkpoints/<task>_<arch>.ckpt and its record into the manifest."""
    manifest_path = ROOT / "checkpoints" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    for task in tasks:
        for arch in archs:
            run = out / f"{task}_{arch}"
            name = f"{task}_{arch}.ckpt"
            atomic_write_bytes(ROOT / "checkpoints" / name, (run / "model.ckpt").read_bytes())
            manifest["checkpoints"][name] = json.loads((run / "train.json").read_text())
    atomic_write_text(manifest_path, json.dumps(manifest, indent=1))


if __name__ == "__main__":
    main()
