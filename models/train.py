"""Flow-matching training with optax: AdamW, warm-up + cosine decay, clipping, EMA.

`train(TrainConfig(...))` cuts windows from demonstrations, fits the quantile
normalisation on the training episodes, and runs a jitted `lax.scan` of
`steps_per_call` optimiser steps per host call (batches are gathered on the
device). It shows a progress bar (loss, steps/s, ETA), evaluates a fixed
validation batch of held-out episodes, writes the loss curve as CSV and PNG,
saves a resumable training state as it goes, and finally the EMA weights as a
checkpoint.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, serialization

from fbfm_jax.io import atomic_write_bytes, atomic_write_text
from models import checkpoint, condition_map, dataset, objective, wam
from models.config import ARCHS, GPU_SCALE, TOKEN_LAYOUTS, WAMConfig
from models.normalize import fit


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training run (also the `fbfm train` flags)."""

    task: str = "push"  # a sim.registry task (scenes without an agent take --arch world)
    arch: str = "joint"  # joint | stagewise | world
    steps: int = 20000  # optimiser steps, >= 1
    out: str = "runs/push_joint"  # run directory: model.ckpt, loss.csv, loss.png, train.json
    # demonstrations: directory or .npz, several comma-separated ("" = data/<task>, generated if missing)
    data: str = ""
    # demonstrations (.npz, comma-separated) whose windows train the actions only: their state loss is masked,
    # so kicked forks teach the actions to read in-chunk states without the state flow learning to imagine kicks
    action_only_data: str = ""
    episodes: int = 2000  # demonstrations to generate when `data` has none
    batch_size: int = 256  # training windows per optimiser step, >= 1
    lr: float = 3e-4  # peak learning rate (AdamW, cosine schedule), > 0
    warmup: int = 500  # linear warm-up steps of the learning rate
    weight_decay: float = 1e-4  # AdamW weight decay
    grad_clip: float = 1.0  # global gradient-norm clip, > 0
    ema_decay: float = 0.999  # decay of the parameters' moving average (the saved model), in [0, 1)
    tau_sampling: str = "uniform"  # uniform | logit_normal
    context_noise: float = 0.05  # stage-wise action-context noise (normalised units)
    # stage-wise: extra noise u * later_noise * N(0, 1), u ~ U(0, 1) per window, on the action context's slots past
    # the window's observed-window length o (models.objective.action_context): >= 0, 0 = off
    later_noise: float = 0.0
    # stage-wise: a fraction of the windows' action context clean up to a random offset r in [0, S] and the state
    # flow's own prediction from noise after it, as FBFM's refresh splices them (models.objective.spliced_context):
    # >= 0, 0 = off
    context_splice: int = 0
    splice_fraction: float = 0.5  # the fraction of windows that context_splice splices, in (0, 1]
    # flat layout: the state flow (stage-wise) or the joint flow also reads the slots a sampler measured
    # (models.config WAMConfig.state_measured); needs data with observed windows
    state_measured: bool = False
    # the state loss of a window whose chunk holds a kick counts only where a measured slot reveals the kick
    # (models.objective.revealed_weight; without state_measured: only the calm windows train the states); needs
    # data that records each fork's kick (sim.data fork_kick)
    revealed_only: bool = False
    # an action that reacts to a kick in its chunk (index past the kick step) trains only where a slot its flow
    # reads as data reveals the kick: a measured slot (joint), a spliced context's clean slot (stage-wise, with
    # context_splice; models.objective.revealed_action_weight); needs data that records each fork's kick
    revealed_actions: bool = False
    # with state_measured: the flow that reads the measured slots (joint; stage-wise: the state flow) reads a
    # history plus u * history_noise * N(0, 1), u ~ U(0, 1), in the windows shown a measured slot
    # (models.objective.measured_history): >= 0, 0 = off
    history_noise: float = 0.0
    exclude_kick_futures: bool = True  # leave out windows whose future holds the episode's kick
    init: str = ""  # warm start from this checkpoint (same task, arch and config)
    val_fraction: float = 0.1  # fraction of episodes held out for the validation loss
    val_every: int = 1000  # steps between validation losses, >= 1
    steps_per_call: int = 50  # optimiser steps per compiled call (one lax.scan), >= 1
    time_budget_s: float = 0.0  # > 0: shorten the schedule to finish within this wall time
    seed: int = 0  # seed of the initialisation, batches and validation split
    scale: str = "cpu"  # cpu (default sizes) | gpu (models.config.GPU_SCALE)
    horizon: int = 0  # 0: the architecture's default (24 actions; world model 120)
    width: int = 0  # 0: the scale's default
    depth: int = 0  # transformer (or MLP) blocks (0: the scale's default)
    mlp_ratio: float = 0.0  # hidden width / width of each block's MLP (0: the model's default, 4)
    token_layout: str = "slot"  # slot (one token per state slot and its actions) | step | flat (models.config)
    condition_map: str = ""  # "" = the init checkpoint's (identity from scratch) | identity | goal_queue
    # > 0: the model reads o / observe_max, o the window's observed-window length (the data's observed windows,
    # sim.data `observe_fraction`; models.condition_map.with_observed); 0: it does not
    observe_max: int = 0
    progress: bool = True  # show a progress bar

    def __post_init__(self):
        # Checked here, before any demonstrations are generated for the run; the task name is checked against
        # the simulator's registry where the simulator is wired in (fbfm_jax.apps.train_app.TrainFlags).
        if self.arch not in ARCHS:
            raise ValueError(f"arch must be one of {ARCHS}; got {self.arch!r}")
        if self.observe_max < 0 or (self.observe_max and self.arch == "world"):
            raise ValueError(f"observe_max must be >= 0 (0 for arch 'world'); got {self.observe_max}")
        for name in ("steps", "batch_size", "val_every", "steps_per_call", "episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.later_noise < 0 or (self.later_noise and self.arch != "stagewise"):
            raise ValueError(f"later_noise must be >= 0, and 0 unless arch is 'stagewise'; got {self.later_noise} "
                             f"for arch {self.arch!r}")
        if self.state_measured and (self.arch not in ("joint", "stagewise") or self.token_layout != "flat"):
            raise ValueError(f"state_measured needs arch 'joint' or 'stagewise' and token_layout 'flat'; got arch "
                             f"{self.arch!r}, token_layout {self.token_layout!r}")
        if self.history_noise < 0 or (self.history_noise and not self.state_measured):
            raise ValueError(f"history_noise must be >= 0, and 0 unless state_measured is set; got "
                             f"{self.history_noise} with state_measured {self.state_measured}")
        if self.context_splice < 0 or (self.context_splice and self.arch != "stagewise"):
            raise ValueError(f"context_splice must be >= 0, and 0 unless arch is 'stagewise'; got "
                             f"{self.context_splice} for arch {self.arch!r}")
        if not 0 < self.splice_fraction <= 1 or (self.splice_fraction != 0.5 and not self.context_splice):
            raise ValueError(f"splice_fraction must be in (0, 1], and is read only with context_splice > 0; got "
                             f"{self.splice_fraction} with context_splice {self.context_splice}")
        for name in ("revealed_only", "action_only_data"):  # both shape the action and state losses together
            if getattr(self, name) and self.arch == "world":
                raise ValueError(f"{name} needs an arch with actions (joint or stagewise); got arch 'world'")
        if self.revealed_actions:
            objective.check_revealed_actions(self.arch, self.context_splice)
        if self.action_only_data and not self.data:
            raise ValueError("action_only_data needs data named explicitly (the windows that train the states)")
        if self.mlp_ratio < 0:
            raise ValueError(f"mlp_ratio must be 0 (the model's default) or > 0; got {self.mlp_ratio}")
        if self.scale not in ("cpu", "gpu"):
            raise ValueError(f"scale must be 'cpu' or 'gpu'; got {self.scale!r}")
        if not (self.lr > 0 and 0 <= self.ema_decay < 1 and self.grad_clip > 0):
            raise ValueError("lr and grad_clip must be > 0 and ema_decay in [0, 1)")
        objective.sample_tau(jax.random.PRNGKey(0), (1,), self.tau_sampling)  # validates the name
        if self.token_layout not in TOKEN_LAYOUTS:
            raise ValueError(f"token_layout must be one of {TOKEN_LAYOUTS}; got {self.token_layout!r}")
        if self.condition_map and self.condition_map not in condition_map.CONDITION_MAPS:
            raise ValueError(f"condition_map must be '' (the init checkpoint's) or one of "
                             f"{condition_map.CONDITION_MAPS}; got {self.condition_map!r}")


def model_config(cfg: TrainConfig, d_z: int, d_a: int, d_c: int) -> WAMConfig:
    """The model config a training run builds (world models: 30 slots at stride 4)."""
    size = dict(GPU_SCALE) if cfg.scale == "gpu" else {}
    if cfg.width:
        size["width"] = cfg.width
    if cfg.depth:
        size["depth"] = cfg.depth
    if cfg.mlp_ratio:
        size["mlp_ratio"] = cfg.mlp_ratio
    horizon = cfg.horizon or (120 if cfg.arch == "world" else 24)
    return WAMConfig(arch=cfg.arch, d_z=d_z, d_a=0 if cfg.arch == "world" else d_a, d_c=d_c, horizon=horizon,
                     condition_map=cfg.condition_map or "identity", token_layout=cfg.token_layout,
                     observe_max=cfg.observe_max, state_measured=cfg.state_measured, **size)


def optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """Clipping and AdamW with decoupled weight decay, at unit learning rate.

    The learning rate `learning_rate(cfg, step, total)` multiplies the update in
    the step function instead, with the total step count a traced value: a time
    budget can then shorten the schedule without recompiling.
    """
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.scale_by_adam(),
                       optax.add_decayed_weights(cfg.weight_decay), optax.scale(-1.0))


def learning_rate(cfg: TrainConfig, step, total) -> jax.Array:
    """Linear warm-up to `lr`, then cosine decay to 5% of it at step `total` (both traced)."""
    step = jnp.asarray(step, jnp.float32)
    total = jnp.maximum(jnp.asarray(total, jnp.float32), 2.0)
    warm = jnp.minimum(float(cfg.warmup), total - 1.0)
    frac = jnp.clip((step - warm) / jnp.maximum(total - warm, 1.0), 0.0, 1.0)
    cosine = 0.05 + 0.95 * 0.5 * (1.0 + jnp.cos(jnp.pi * frac))
    return cfg.lr * jnp.where(step < warm, (step + 1.0) / jnp.maximum(warm, 1.0), cosine)


def _fit_budget(cfg: TrainConfig, step: int, timed_steps: int, timed_s: float, elapsed_s: float) -> int:
    """The schedule's length that ends training within `cfg.time_budget_s`: at most `cfg.steps`, at least `step`.

    Re-fitted after every call from the mean rate since the first (compiled) call, and free to grow back: a
    slow early call (the first validation batch compiles its loss) must not shorten the whole run, as it did
    when the fit could only shrink (a run then stopped after about half of its budget). The
    cosine schedule takes the total as a traced value, so a new length costs no recompilation.
    """
    if timed_steps <= 0 or timed_s <= 0:
        return cfg.steps
    rate = timed_steps / timed_s
    reachable = step + int(rate * max(0.0, 0.95 * cfg.time_budget_s - elapsed_s))
    reachable -= reachable % cfg.steps_per_call
    # `step` itself when the budget is spent: the loop then ends after this call.
    return max(step, min(cfg.steps, reachable))


def _save_state(path: pathlib.Path, state, step: int, fingerprint: str, history: list, total: int) -> None:
    leaves = [np.asarray(x) for x in jax.tree.leaves(state)]
    blob = serialization.msgpack_serialize({"leaves": leaves, "step": step, "fingerprint": fingerprint,
                                            "history": json.dumps(history), "total": total})
    atomic_write_bytes(path, blob)


def _load_state(path: pathlib.Path, template, fingerprint: str):
    if not path.is_file():
        return None
    payload = serialization.msgpack_restore(path.read_bytes())
    if payload["fingerprint"] != fingerprint:
        raise ValueError(f"{path} belongs to a different training config; use another --out or delete it")
    treedef = jax.tree.structure(template)
    leaves = [jnp.asarray(x) for x in payload["leaves"]]
    if len(leaves) != treedef.num_leaves:
        raise ValueError(f"{path} does not match the model; delete it to restart")
    return (jax.tree.unflatten(treedef, leaves), int(payload["step"]), json.loads(payload["history"]),
            int(payload["total"]))


def make_step_fn(cfg: TrainConfig, mcfg: WAMConfig, graphdef, tx, demos: dataset.Demos):
    """`steps_per_call` optimiser steps in one jitted scan: (state, key, step, total) -> (state, losses)."""

    def loss_fn(params, batch, key):
        return objective.loss(nnx.merge(graphdef, params), mcfg.arch, batch, key, cfg.tau_sampling, cfg.context_noise,
                              cfg.later_noise, cfg.context_splice, cfg.splice_fraction, cfg.revealed_only,
                              cfg.revealed_actions, cfg.history_noise)

    def one(carry, key):
        (params, ema, opt_state), step, total = carry
        kb, kl = jax.random.split(key)
        batch = dataset.sample(demos, mcfg, kb, cfg.batch_size)
        loss, grads = jax.value_and_grad(loss_fn)(params, batch, kl)
        updates, opt_state = tx.update(grads, opt_state, params)
        lr = learning_rate(cfg, step, total)
        params = optax.apply_updates(params, jax.tree.map(lambda u: lr * u, updates))
        ema = optax.incremental_update(params, ema, 1.0 - cfg.ema_decay)
        return ((params, ema, opt_state), step + 1, total), loss

    @jax.jit
    def run(state, key, step, total):
        (state, _, _), losses = jax.lax.scan(one, (state, jnp.asarray(step, jnp.int32), jnp.asarray(total, jnp.int32)),
                                             jax.random.split(key, cfg.steps_per_call))
        return state, losses

    return run, jax.jit(loss_fn)


def latent_source(cfg: TrainConfig, source: str):
    """One latent-demonstration `.npz` source: (z, labels, conditions, kick times, forks, meta).

    Simulator datasets (directories) are encoded where the simulator is wired in:
    `fbfm_jax.apps.demos.load_source`, which `fbfm train` passes to `train`.
    """
    if not source.endswith(".npz"):
        raise ValueError(f"data source {source!r} is not a latent-demonstration .npz; simulator datasets are "
                         f"encoded by `fbfm train` (fbfm_jax.apps.demos) or `python -m fbfm_jax.apps.demos`")
    lat = dataset.load_latents(source)
    if lat["meta"].get("task") != cfg.task:
        raise ValueError(f"{source} holds task {lat['meta'].get('task')!r}, not {cfg.task!r}")
    return lat["z"], lat["label"], lat["condition"], lat["disturb_time"], lat["forks"], lat["meta"]


def _load_all(cfg: TrainConfig, load_source=latent_source):
    """`_load_demos` of `cfg.data` followed by `cfg.action_only_data`: (..., state_weight [E] or None).

    Both lists are one concatenation (`_load_demos` checks that the sources agree); state_weight is 1 for the
    episodes of `data` and 0 for those of `action_only_data` (None without any).
    """
    if not cfg.action_only_data:
        return (*_load_demos(cfg, load_source), None)
    n_data = len([s for s in cfg.data.split(",") if s])
    *loaded, meta = _load_demos(dataclasses.replace(cfg, data=f"{cfg.data},{cfg.action_only_data}"), load_source)
    counts = [source["episodes"] for source in meta["sources"]]
    weight = np.repeat(np.array([1.0] * n_data + [0.0] * (len(counts) - n_data), np.float32), counts)
    return (*loaded, meta, weight)


def _load_demos(cfg: TrainConfig, load_source=latent_source):
    """Latents z [E, T+1, d_z], labels [E, T, d_a], conditions [E, d_c], kick times [E], forks and the data's meta.

    `cfg.data` is one source or several separated by commas, concatenated in
    order (e.g. noisy and clean demonstrations of the same task), each read by
    `load_source(cfg, source)`: here latent-demonstration `.npz` files (no
    simulator needed); `fbfm train` adds `sim.data` directories. `forks` is a
    `dataset.Forked` when every source holds self-consistent chunks, else None.
    """
    sources = [s for s in cfg.data.split(",") if s] if cfg.data else [""]
    if len(sources) == 1:
        return load_source(cfg, sources[0])
    parts = [load_source(cfg, s) for s in sources]
    shapes = {(p[0].shape[1:], p[1].shape[1:], p[2].shape[1:]) for p in parts}
    if len(shapes) != 1:
        raise ValueError(f"data sources {sources} differ in episode length or sizes: {sorted(shapes)}")
    forked = [p[4] is not None for p in parts]
    if any(forked) and not all(forked):
        raise ValueError(f"data sources {sources} mix self-consistent chunks (recipe 'chunks') with plain "
                         f"trajectories (recipe 'trajectory'): {forked}; train on one recipe at a time")
    arrays = [np.concatenate([np.asarray(p[i]) for p in parts]) for i in range(4)]
    forks = None
    if all(forked):
        if len({(p[4].z.shape[1:], p[4].every) for p in parts}) != 1:
            raise ValueError(f"data sources {sources} differ in their forks' count, horizon or spacing")
        kicks = [p[4].kick for p in parts]  # known for all sources, or unknown
        forks = dataset.Forked(np.concatenate([p[4].z for p in parts]), np.concatenate([p[4].a for p in parts]),
                               parts[0][4].every, np.concatenate([p[4].lengths for p in parts]),
                               None if any(k is None for k in kicks) else np.concatenate(kicks))
    return (*arrays, forks, {"task": cfg.task, "sources": [{"source": s, "episodes": int(len(p[0])), "meta": p[5]}
                                                           for s, p in zip(sources, parts, strict=True)]})


def _check_observed(cfg: TrainConfig, forks) -> None:
    """An observation-conditioned model needs observed windows, each no longer than `observe_max`; a state flow
    that reads measured slots needs observed windows too (they are what it is shown as measured)."""
    largest = 0 if forks is None else int(np.max(forks.lengths))
    if cfg.state_measured and largest == 0:
        raise ValueError(f"state_measured needs data with observed windows (sim.data observe_fraction > 0); the "
                         f"data {cfg.data!r} has none")
    if not cfg.observe_max:
        return
    if largest == 0:
        raise ValueError(f"observe_max={cfg.observe_max} needs data with observed windows (sim.data "
                         f"observe_fraction > 0); the data {cfg.data!r} has none")
    if largest > cfg.observe_max:
        raise ValueError(f"observe_max must be at least the data's longest observed window, {largest}; "
                         f"got {cfg.observe_max}")


def train(cfg: TrainConfig, load_source=latent_source, provenance: dict | None = None) -> dict:
    """Runs (or resumes) a training run; returns its record (also in out/train.json).

    `load_source(cfg, source)` reads one data source (default: latent `.npz` files only); `provenance`
    (command, commit, date, versions: `fbfm_jax.apps.provenance.record`, which models cannot import) is
    stored in the record as given.
    """
    out = pathlib.Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    z, a, c, kick, forks, data_meta, state_weight = _load_all(cfg, load_source)
    _check_observed(cfg, forks)
    if (cfg.revealed_only or cfg.revealed_actions) and (forks is None or forks.kick is None):
        sources = cfg.data + (f",{cfg.action_only_data}" if cfg.action_only_data else "")
        name = "revealed_only" if cfg.revealed_only else "revealed_actions"
        raise ValueError(f"{name} needs self-consistent chunks that record each fork's kick (sim.data "
                         f"fork_kick, recipe 'chunks') in every source; some of {sources!r} do not: regenerate "
                         f"them and re-export their latents")
    train_idx, val_idx = dataset.split_episodes(len(z), cfg.val_fraction, cfg.seed)
    mcfg = model_config(cfg, z.shape[-1], a.shape[-1], c.shape[-1])
    start = None
    if cfg.init:  # warm start from a checkpoint of the same architecture (its normalisation is kept)
        start = checkpoint.load(cfg.init, task=cfg.task, arch=cfg.arch)
        # A warm start may change how the condition is read (the weights have the same shapes); nothing else.
        # So may reading o: a model without it is widened (wam.widen_for_observed), the same function at start.
        mcfg = dataclasses.replace(mcfg, condition_map=cfg.condition_map or start.config.condition_map)
        # (wam.widen_for_observed refuses any other change of observe_max).
        same = dataclasses.replace(mcfg, condition_map=start.config.condition_map, observe_max=start.config.observe_max)
        if start.config != same:
            raise ValueError(f"init checkpoint {cfg.init} has config {start.config}, the run needs {mcfg}")
    graphdef, params = nnx.split(wam.build(mcfg, cfg.seed), nnx.Param)
    params = nnx.to_pure_dict(params)
    if start is not None:
        params, norm = wam.widen_for_observed(start.params, start.config, mcfg), start.normalizer
    else:
        # With forks, the chunks' actions are the forks' (stale prefixes included), not the labels.
        norm = fit(z[train_idx], a[train_idx] if forks is None else forks.a[train_idx], c[train_idx])
    kick = kick if cfg.exclude_kick_futures else np.full(len(z), -1)

    def demos_of(idx):
        part = None if forks is None else forks.take(idx)
        demos = dataset.to_demos(z[idx], a[idx], c[idx], norm, mcfg.horizon, kick[idx], mcfg.condition_map, part)
        return demos if state_weight is None else demos._replace(state_weight=jnp.asarray(state_weight[idx]))

    demos, val = demos_of(train_idx), demos_of(val_idx)
    tx = optimizer(cfg)
    state = (params, params, tx.init(params))
    fingerprint = json.dumps([dataclasses.asdict(cfg) | {"progress": None, "time_budget_s": None}, mcfg.to_dict()],
                             sort_keys=True)
    resumed = _load_state(out / "train_state.msgpack", state, fingerprint)
    step, history = (0, []) if resumed is None else resumed[1:3]
    if resumed is not None:
        state = resumed[0]
    run, eval_loss = make_step_fn(cfg, mcfg, graphdef, tx, demos)
    val_batch = dataset.sample(val, mcfg, jax.random.PRNGKey(10_000 + cfg.seed), 1024)
    val_key = jax.random.PRNGKey(20_000 + cfg.seed)
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), step)
    total = cfg.steps if resumed is None else resumed[3]
    bar = _bar(cfg, step)
    t_start, steps_done, recent, t_warm, warm_steps = time.time(), 0, [], None, 0
    while step < total:
        key, sub = jax.random.split(key)
        state, losses = run(state, sub, step, total)
        recent.append(float(jnp.mean(losses)))
        step += cfg.steps_per_call
        steps_done += cfg.steps_per_call
        if t_warm is None:  # the first call includes compilation
            t_warm, warm_steps = time.time(), steps_done
        elif cfg.time_budget_s:
            total = _fit_budget(cfg, step, steps_done - warm_steps, time.time() - t_warm, time.time() - t_start)
        if bar is not None:
            bar.total = total
            bar.update(cfg.steps_per_call)
            bar.set_postfix(loss=f"{recent[-1]:.4f}")
        if step % cfg.val_every < cfg.steps_per_call or step >= total:
            v = float(eval_loss(state[1], val_batch, val_key))
            history.append({"step": step, "train_loss": float(np.mean(recent)), "val_loss": v,
                            "wall_s": time.time() - t_start})
            recent = []
            _save_state(out / "train_state.msgpack", state, step, fingerprint, history, total)
            _write_curve(out, history)
    if bar is not None:
        bar.close()
    wall = time.time() - t_start
    record = {
        "task": cfg.task, "arch": cfg.arch, "steps": step, "steps_planned": cfg.steps,
        "train_config": dataclasses.asdict(cfg),
        "model_config": mcfg.to_dict(), "params": wam.param_count(nnx.merge(graphdef, state[1])),
        "episodes_train": int(len(train_idx)), "episodes_val": int(len(val_idx)),
        "data": {"source": str(cfg.data or f"data/{cfg.task}"), "episodes": int(len(z)),
                 **({"action_only_source": cfg.action_only_data,
                     "action_only_episodes": int(np.sum(state_weight == 0))} if state_weight is not None else {}),
                 "steps_per_episode": int(z.shape[1] - 1), "meta": data_meta,
                 "windows": "self-consistent forks" if forks is not None else "main trajectory",
                 "windows_train": int(demos.index.shape[0]),
                 **({"observed_windows": float(np.mean(forks.lengths > 0))} if forks is not None else {}),
                 **({"kicked_windows": float(np.mean(forks.kick >= 0))}
                    if forks is not None and forks.kick is not None else {})},
        "final_train_loss": history[-1]["train_loss"] if history else None,
        "final_val_loss": history[-1]["val_loss"] if history else None,
        "wall_s_this_session": wall, "compile_and_first_call_s": (t_warm or t_start) - t_start,
        "steps_per_s": (steps_done - warm_steps) / (time.time() - t_warm) if t_warm and steps_done > warm_steps
        else None,
        "device": jax.devices()[0].device_kind, "jax": jax.__version__,
    } | ({"provenance": provenance} if provenance else {})
    checkpoint.save(out / "model.ckpt", mcfg, state[1], norm, record)
    atomic_write_text(out / "train.json", json.dumps(record, indent=2, default=str))
    return record


def _bar(cfg: TrainConfig, start: int):
    if not cfg.progress:
        return None
    from tqdm import tqdm

    return tqdm(total=cfg.steps, initial=start, desc=f"train {cfg.task}/{cfg.arch}", unit="step", dynamic_ncols=True)


def _write_curve(out: pathlib.Path, history: list) -> None:
    with open(out / "loss.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["step", "train_loss", "val_loss", "wall_s"])
        w.writeheader()
        w.writerows(history)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    steps = [h["step"] for h in history]
    ax.plot(steps, [h["train_loss"] for h in history], label="train")
    ax.plot(steps, [h["val_loss"] for h in history], label="validation (held-out demos)")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("flow-matching loss")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=120)
    plt.close(fig)
