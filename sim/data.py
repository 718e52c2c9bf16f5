"""Demonstration datasets: expert rollouts with action-noise injection, written as resumable shards.

Each episode runs the task's scripted expert closed-loop; the EXECUTED action
is the expert's clean action plus AR(1) Gaussian noise (clipped to [-1, 1]),
while the clean action at the visited state is stored as the ``label``, so
learned policies see (and are taught) recoveries. Disturbances are on by
default with the task's default settings.

Two recipes cut the training chunks (``DataConfig.recipe``):

* ``"chunks"`` (default): self-consistent chunks. Every ``fork_every`` steps
  the simulator is forked at the visited (noisy) state and run ``fork_horizon``
  steps further, so a chunk's states are the consequences of the chunk's own
  actions. The fork inherits the episode's disturbance schedule (a kick due
  inside the fork fires there, at the task's rate), so the expert's reaction
  to a kick and the states that reveal it sit in the same chunk: the coupling
  that FBFM's state feedback needs the model to have learned (eq.
  direct-state-to-action-correction). A fraction ``stale_fraction`` of the forks begins
  with a committed prefix of d ~ U{1..stale_max} actions taken from the
  previous fork's plan at the same env steps (what RTC commits, App. C) plus
  Gaussian noise, then the expert's correction: the model sees what a stale
  prefix implies. Noise injection stays in the history (the main trajectory).
  With ``fork_disturb="off"`` the forks run without the episode's future
  kick: a history-conditioned model cannot foresee that kick, so in the
  inherited schedule it is variance the model learns to sample (on ball_stop
  about half the windows of the catch carry a random future kick); "off"
  leaves the chunk a deterministic function of the fork's start, but for its
  stale prefix and the fork's own kick below.
  A fraction ``fork_kick_prob`` of the forks (default 0) gets a kick of its
  own at fork step k ~ U{0..fork_kick_within-1}, of the task's magnitude in a
  uniform direction, in place of the episode's schedule: at the task's rate a
  kick lands in the first d steps of a chunk (the states FBFM observes while
  the next chunk is generated) in a few percent of windows, too few for the
  fresh actions to learn to read those states; the evaluation's disturbances
  stay the task's.
  A fraction ``observe_fraction`` of the forks (default 0) are *observed
  windows*, the situation of a chunk generated under delay d with state
  feedback: they begin with a committed prefix of o ~ U{1..stale_max} actions
  from the previous fork's plan (the plan made before anything in this fork
  happened, as RTC commits it), and at probability ``observe_kick_prob`` a
  kick of the task's magnitude fires at fork step k ~ U{0..m - 1}, m =
  ``observe_stride`` * floor(o / ``observe_stride``), so an observed state
  slot reveals it; the expert reacts from step o on. The window records o in
  ``fork_observed`` (0 for every other fork), and a model trained with
  ``observe_max`` > 0 reads it (models.condition_map.with_observed): told
  that the sampler will observe the first o states, the model may learn
  kicks there and the fresh actions' reaction to them, while a chunk told o =
  0 (synchronous, or a method without state feedback) stays calm. With
  ``observe_prefix="calm"`` the committed prefix is instead the plan that
  the expert makes at the fork's start from the true state without the kick
  (a kick-free copy of the fork run o steps): what a synchronous plan would
  have committed, so an observed window holds no staleness beyond the kick
  it has not yet seen, and one without a kick is a calm chunk told o.
  Every fork records the fork step of the kick that fires inside it in
  ``fork_kick`` (-1 for none): a slot at offset q (the state after q
  actions) reveals a kick at step k iff q > k (models.objective uses it to
  train the state flow only on kicks its measured slots reveal).
* ``"trajectory"``: windows of the noisy main trajectory, labelled with the
  clean expert actions at its states (the states of a window are then not the
  consequences of its labels); kept for the A/B.

Layout of ``out/``:
    shard_00000.npz ...  obs [E, T+1, d_obs] float32 (obs[0] = reset, obs[t+1] after action[t]),
                         action [E, T, d_a] float32 (executed), label [E, T, d_a] float32,
                         condition [E, d_c] float32, success bool [E], disturb_time int32 [E],
                         noise_std float32 [E], shard_index, key_data (the shard's PRNG key);
                         recipe "chunks" adds fork_obs [E, F, H+1, d_obs] (fork_obs[:, f, 0] =
                         obs[:, fork_every * f]), fork_action [E, F, H, d_a] (executed in the fork),
                         fork_prefix int32 [E, F] (stale prefix length, 0 for none),
                         fork_observed int32 [E, F] (observed window's o, 0 for none),
                         fork_kick int32 [E, F] (fork step of the kick inside the fork, -1 for none)
    meta.json            task, task config, data config, per-shard counts and keys,
                         format version, total episodes, success rate

Shard ``i`` uses the key ``fold_in(PRNGKey(seed), i)`` and always simulates
``shard_size`` episodes (a smaller last shard keeps the first ones), so every
episode is the same whichever shards were skipped or how many exist.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import pathlib
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from fbfm_jax.io import atomic_write, atomic_write_bytes
from sim import disturbance, registry, validation
from sim.env import MjxTask
from sim.rollout import ActionNoise, Forks, rollout

FORMAT_VERSION = 1
ARRAY_KEYS = ("obs", "action", "label", "condition", "success", "disturb_time", "noise_std")
FORK_KEYS = ("fork_obs", "fork_action", "fork_prefix", "fork_observed", "fork_kick")
RECIPES = ("chunks", "trajectory")
FORK_DISTURB = ("inherit", "off")
OBSERVE_PREFIX = ("stale", "calm")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """What to generate (the whole config is stored in meta.json and checked on resume)."""

    task: str  # a sim.registry task
    episodes: int  # demonstrations to generate
    out: str  # output directory (meta.json and the episode shards)
    seed: int = 0  # seed of the initial states, disturbances and noise
    shard_size: int = 256  # episodes per stored shard (the resume granularity)
    action_noise: float = 0.1  # std of executed-action noise, in action units ([-1, 1])
    noise_correlation: float = 0.8  # AR(1) coefficient per control step (0: white)
    noisy_fraction: float = 1.0  # fraction of episodes with noise (the rest are clean)
    disturb: bool = True  # False sets the task's disturb_prob to 0
    task_overrides: dict = dataclasses.field(default_factory=dict)  # task-config fields to override: KEY VALUE ...
    recipe: str = "chunks"  # chunks (self-consistent forks) | trajectory (the main trajectory's windows)
    fork_every: int = 4  # control steps between forks (recipe "chunks")
    fork_horizon: int = 24  # steps simulated per fork: at least the model's chunk length H
    stale_fraction: float = 0.3  # forks that begin with a stale committed prefix
    stale_max: int = 8  # longest stale prefix d (at most fork_horizon - fork_every)
    stale_noise: float = 0.1  # std of the Gaussian perturbation added to the stale prefix
    fork_disturb: str = "inherit"  # inherit (the episode's future kick fires in the fork) | off (it does not)
    fork_kick_prob: float = 0.0  # forks given a kick of their own (replacing the episode's schedule)
    fork_kick_within: int = 8  # the fork's kick fires at fork step k ~ U{0..fork_kick_within - 1}
    observe_fraction: float = 0.0  # forks that are observed windows (committed prefix o, maybe a kick in it)
    observe_kick_prob: float = 0.5  # observed windows with a kick that an observed state slot reveals
    observe_stride: int = 4  # steps per state slot of the model to be trained: where the observed slots lie
    # an observed window's committed prefix: stale (the previous fork's plan plus stale_noise) | calm (the expert's
    # plan from the fork's start, made without the kick)
    observe_prefix: str = "stale"

    def __post_init__(self):
        if self.task not in registry.ALL:
            raise ValueError(f"unknown task {self.task!r}; valid tasks: {list(registry.ALL)}")
        validation.check_int("episodes", self.episodes, 1)
        validation.check_int("shard_size", self.shard_size, 1)
        validation.check_nonnegative("action_noise", self.action_noise)
        validation.check_range("noise_correlation", self.noise_correlation, 0.0, 0.999)
        validation.check_range("noisy_fraction", self.noisy_fraction, 0.0, 1.0)
        if self.recipe not in RECIPES:
            raise ValueError(f"recipe must be one of {RECIPES}; got {self.recipe!r}")
        validation.check_int("fork_every", self.fork_every, 1)
        validation.check_int("fork_horizon", self.fork_horizon, 1)
        validation.check_range("stale_fraction", self.stale_fraction, 0.0, 1.0)
        validation.check_int("stale_max", self.stale_max, 1)
        if self.stale_max > self.fork_horizon - self.fork_every:
            raise ValueError(f"stale_max must lie in [1, fork_horizon - fork_every] = "
                             f"[1, {self.fork_horizon - self.fork_every}] (the previous fork's plan covers "
                             f"that much of this one); got {self.stale_max}")
        validation.check_nonnegative("stale_noise", self.stale_noise)
        if self.fork_disturb not in FORK_DISTURB:
            raise ValueError(f"fork_disturb must be one of {FORK_DISTURB}; got {self.fork_disturb!r}")
        validation.check_range("fork_kick_prob", self.fork_kick_prob, 0.0, 1.0)
        validation.check_int("fork_kick_within", self.fork_kick_within, 1)
        validation.check_range("observe_fraction", self.observe_fraction, 0.0, 1.0)
        if self.stale_fraction + self.observe_fraction > 1.0:
            raise ValueError(f"stale_fraction + observe_fraction must be at most 1 (a fork is one or the other); "
                             f"got {self.stale_fraction} + {self.observe_fraction}")
        validation.check_range("observe_kick_prob", self.observe_kick_prob, 0.0, 1.0)
        validation.check_int("observe_stride", self.observe_stride, 1)
        if self.observe_prefix not in OBSERVE_PREFIX or (self.observe_prefix != "stale" and not self.observe_fraction):
            raise ValueError(f"observe_prefix must be one of {OBSERVE_PREFIX}, and 'stale' unless observe_fraction "
                             f"> 0 (it sets the observed windows' prefix); got {self.observe_prefix!r} with "
                             f"observe_fraction {self.observe_fraction}")
        if self.fork_kick_within > self.fork_horizon:
            raise ValueError(f"fork_kick_within must lie in [1, fork_horizon] = [1, {self.fork_horizon}]; "
                             f"got {self.fork_kick_within}")


def make_env(cfg: DataConfig) -> MjxTask:
    """The task with ``cfg.task_overrides`` applied (disturbances off unless ``cfg.disturb``)."""
    overrides = dict(cfg.task_overrides)
    if not cfg.disturb:
        overrides["disturb_prob"] = 0.0
    return registry.load(cfg.task, overrides)


def shard_counts(cfg: DataConfig) -> list[int]:
    """Episodes in each shard: full shards and a smaller last one."""
    full, rest = divmod(cfg.episodes, cfg.shard_size)
    return [cfg.shard_size] * full + ([rest] if rest else [])


def shard_key(seed: int, index: int) -> jax.Array:
    """PRNG key of shard ``index``: depends only on (seed, index)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), index)


def _identity(cfg: DataConfig, env: MjxTask) -> dict[str, Any]:
    """Everything that determines the dataset's content (compared on resume)."""
    data_config = dataclasses.asdict(cfg)
    data_config.pop("out")  # a moved dataset is still the same dataset
    # The default: a dataset from before the option keeps its identity (its shards, lacking fork_kick, are
    # simulated again on resume, the same episodes with the kick steps recorded).
    if data_config["observe_prefix"] == "stale":
        data_config.pop("observe_prefix")
    return json.loads(
        json.dumps(
            {
                "format_version": FORMAT_VERSION,
                "task": cfg.task,
                "task_config": dataclasses.asdict(env.config),
                "data_config": data_config,
                "seed": cfg.seed,
                "shards": [
                    {
                        "index": i,
                        "episodes": n,
                        "key_data": np.asarray(
                            jax.random.key_data(shard_key(cfg.seed, i))
                        ).tolist(),
                    }
                    for i, n in enumerate(shard_counts(cfg))
                ],
                "total_episodes": cfg.episodes,
            }
        )
    )


def make_forks(env: MjxTask, expert, cfg: DataConfig) -> Forks:
    """The self-consistent chunk forks of recipe "chunks" (see the module docstring).

    The carry is the previous fork's executed actions [H, d_a] (its plan); the
    record holds the fork's observations [H+1, d_obs], executed actions
    [H, d_a], stale prefix length [], observed-window length [] and the fork
    step of its kick [] (-1 for none).
    """
    horizon, every = cfg.fork_horizon, cfg.fork_every
    if cfg.fork_kick_prob > 0 and not hasattr(env.config, "disturb_magnitude"):
        raise ValueError(f"fork_kick_prob > 0 needs a task with disturbances; {cfg.task} has none")
    if cfg.observe_fraction > 0 and cfg.observe_kick_prob > 0 and not hasattr(env.config, "disturb_magnitude"):
        raise ValueError(f"observe_kick_prob > 0 needs a task with disturbances; {cfg.task} has none "
                         f"(set observe_kick_prob 0 for observed windows without kicks)")

    def own_kick(state, key):
        """The fork's state: without the episode's future kick if fork_disturb is "off"; then, at probability
        fork_kick_prob, with a kick of its own in its first steps."""
        if cfg.fork_disturb == "off":
            state = state.replace(info=disturbance.without_future_kick(state.info))
        if cfg.fork_kick_prob == 0:
            return state
        return state.replace(info=disturbance.rescheduled(state.info, key, cfg.fork_kick_within,
                                                          env.config.disturb_magnitude, cfg.fork_kick_prob))

    def run(state, plan, key):
        kind_key, length_key, noise_key = jax.random.split(key, 3)
        kick_key = jax.random.fold_in(key, 11)
        state = own_kick(state, jax.random.fold_in(key, 7))
        calm_start = state  # before the observed window's kick below
        # One uniform draw picks the fork's kind: stale prefix, observed window or neither (`bernoulli` is
        # this comparison, so datasets without observed windows are the ones generated before they existed).
        # The first fork has no earlier plan to be stale against.
        u = jax.random.uniform(kind_key)
        first = state.info["step"] == 0
        stale = (u < cfg.stale_fraction) & ~first
        observed = (u >= cfg.stale_fraction) & (u < cfg.stale_fraction + cfg.observe_fraction) & ~first
        prefix_length = jnp.where(stale | observed, jax.random.randint(length_key, (), 1, cfg.stale_max + 1), 0)
        if cfg.observe_fraction > 0 and cfg.observe_kick_prob > 0:
            # The kick lands before the last observed slot, so the states FBFM observes reveal it.
            # Forks that are not observed windows, or have no observed slot, get probability 0: unchanged.
            revealed = cfg.observe_stride * (prefix_length // cfg.observe_stride)
            prob = jnp.where(observed & (revealed > 0), cfg.observe_kick_prob, 0.0)
            state = state.replace(info=disturbance.rescheduled(state.info, kick_key, jnp.maximum(revealed, 1),
                                                               env.config.disturb_magnitude, prob))
        # The earlier plan's actions at this fork's env steps: the previous fork began `every` steps ago.
        earlier = jnp.roll(plan, -every, axis=0)
        prefix = earlier + cfg.stale_noise * jax.random.normal(noise_key, plan.shape)
        if cfg.observe_prefix == "calm" and cfg.observe_fraction > 0:
            # The synchronous plan at the fork's start: the expert run on a copy without the kick to come.
            def calm_step(current, _):
                action = jnp.clip(expert(current), -1.0, 1.0)
                return env.step(current, action), action

            calm_start = calm_start.replace(info=disturbance.without_future_kick(calm_start.info))
            _, calm = jax.lax.scan(calm_step, calm_start, None, length=cfg.stale_max)
            calm = jnp.concatenate([calm, jnp.zeros((horizon - cfg.stale_max, calm.shape[-1]), calm.dtype)])
            prefix = jnp.where(observed, calm, prefix)

        def step(current, k):
            action = jnp.clip(jnp.where(k < prefix_length, prefix[k], expert(current)), -1.0, 1.0)
            following = env.step(current, action)
            return following, (following.obs, action)

        _, (obs, actions) = jax.lax.scan(step, state, jnp.arange(horizon))
        # A kick fires at the start of step disturb_time (sim.disturbance.apply): fork step k = that - start.
        k = state.info["disturb_time"] - state.info["step"]
        record = {"fork_obs": jnp.concatenate([state.obs[None], obs]), "fork_action": actions,
                  "fork_prefix": prefix_length.astype(jnp.int32),
                  "fork_observed": jnp.where(observed, prefix_length, 0).astype(jnp.int32),
                  "fork_kick": jnp.where((k >= 0) & (k < horizon), k, -1).astype(jnp.int32)}  # none: k < 0
        return actions, record

    return Forks(every=every, run=run, init=jnp.zeros((horizon, env.action_size), jnp.float32))


def make_shard_fn(env: MjxTask, cfg: DataConfig):
    """Jitted ``shard key -> dict of [shard_size, ...] arrays``: scan over time, vmap over episodes.

    One compiled program per (task, config), reused for every shard.
    """
    expert = registry.get_expert(env)
    forks = make_forks(env, expert, cfg) if cfg.recipe == "chunks" else None

    def episode(key):
        reset_key, noise_key, choose_key = jax.random.split(key, 3)
        state = env.reset(reset_key)
        noise_std = cfg.action_noise * jax.random.bernoulli(choose_key, cfg.noisy_fraction)
        noise = ActionNoise(std=noise_std, correlation=cfg.noise_correlation)
        records = rollout(env, expert, state, noise_key, noise, forks=forks)
        return records.get("fork", {}) | {
            "obs": records["obs"],
            "action": records["action"],
            "label": records["label"],
            "condition": env.condition(state),
            "success": records["success"][-1] > 0.5,
            "disturb_time": state.info["disturb_time"],
            "noise_std": jnp.asarray(noise_std, jnp.float32),
        }

    def shard(key):
        return jax.vmap(episode)(jax.random.split(key, cfg.shard_size))

    return jax.jit(shard)


def shard_path(out: str | os.PathLike, index: int) -> pathlib.Path:
    return pathlib.Path(out) / f"shard_{index:05d}.npz"


def _write_json(path: pathlib.Path, content: dict) -> None:
    atomic_write_bytes(path, json.dumps(content, indent=2).encode())


def _fork_count(cfg: DataConfig, env: MjxTask) -> int:
    """Forks per episode: one every ``fork_every`` steps from t = 0 (``ceil(T / fork_every)``)."""
    return -(-env.episode_length // cfg.fork_every)


def _shard_is_complete(path: pathlib.Path, index: int, episodes: int, env: MjxTask, cfg: DataConfig) -> bool:
    """A shard counts as done if it loads and has every array with the expected shape."""
    if not path.exists():
        return False
    try:
        with np.load(path) as shard:
            expected = {
                "obs": (episodes, env.episode_length + 1, env.observation_size),
                "action": (episodes, env.episode_length, env.action_size),
                "label": (episodes, env.episode_length, env.action_size),
                "condition": (episodes, env.condition_size),
                "success": (episodes,),
                "disturb_time": (episodes,),
                "noise_std": (episodes,),
            }
            if cfg.recipe == "chunks":
                forks, horizon = _fork_count(cfg, env), cfg.fork_horizon
                expected |= {
                    "fork_obs": (episodes, forks, horizon + 1, env.observation_size),
                    "fork_action": (episodes, forks, horizon, env.action_size),
                    "fork_prefix": (episodes, forks),
                    "fork_observed": (episodes, forks),
                    "fork_kick": (episodes, forks),
                }
            shapes_ok = all(shard[k].shape == shape for k, shape in expected.items())
            return shapes_ok and int(shard["shard_index"]) == index
    except Exception:  # noqa: BLE001 - any unreadable file is simply regenerated
        return False


def _check_out_dir(out: pathlib.Path, identity: dict) -> None:
    """Refuse to mix datasets: an existing meta.json must describe the same dataset."""
    meta_path = out / "meta.json"
    if meta_path.exists():
        existing = json.loads(meta_path.read_text())
        stored = {k: existing.get(k) for k in identity}
        if stored != identity:
            differing = sorted(k for k in identity if stored[k] != identity[k])
            raise ValueError(
                f"{out} holds a dataset generated with a different config "
                f"(differs in {differing}); "
                "use another `out` or delete the directory"
            )
    elif any(out.glob("shard_*.npz")):
        raise ValueError(
            f"{out} has shards but no meta.json; refusing to resume an unknown dataset"
        )


def generate(cfg: DataConfig, progress: bool = True) -> dict[str, Any]:
    """Generate (or finish generating) the dataset described by ``cfg``.

    Args:
      cfg: the data config.
      progress: show a tqdm bar (episodes, rate, ETA).
    Returns:
      Summary: out, task, total episodes, shards generated / skipped, success
      rate, seconds spent.
    """
    env = make_env(cfg)
    out = pathlib.Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    identity = _identity(cfg, env)
    _check_out_dir(out, identity)
    _write_json(out / "meta.json", {**identity, "complete": False})
    counts = shard_counts(cfg)
    todo = [
        i for i, n in enumerate(counts) if not _shard_is_complete(shard_path(out, i), i, n, env, cfg)
    ]
    started = time.time()
    if todo:
        _write_shards(env, cfg, todo, progress)
    success_rate = _finish_meta(out, identity, len(counts))
    return {
        "out": str(out),
        "task": cfg.task,
        "episodes": cfg.episodes,
        "shards": len(counts),
        "generated_shards": len(todo),
        "skipped_shards": len(counts) - len(todo),
        "success_rate": success_rate,
        "seconds": time.time() - started,
    }


def _write_shards(env: MjxTask, cfg: DataConfig, todo: list[int], progress: bool) -> None:
    """Simulate and atomically write the shards ``todo`` (one compiled program for all)."""
    counts = shard_counts(cfg)
    shard_fn = make_shard_fn(env, cfg)
    total = sum(counts[i] for i in todo)
    with tqdm(total=total, unit="ep", desc=f"{cfg.task} data", disable=not progress) as bar:
        for index in todo:
            key = shard_key(cfg.seed, index)
            arrays = {k: np.asarray(v)[: counts[index]] for k, v in shard_fn(key).items()}
            arrays["shard_index"] = np.int64(index)
            arrays["key_data"] = np.asarray(jax.random.key_data(key))
            atomic_write(shard_path(cfg.out, index), lambda f, a=arrays: np.savez(f, **a), binary=True)
            bar.update(counts[index])


def _finish_meta(out: pathlib.Path, identity: dict, num_shards: int) -> float:
    """Mark the dataset complete in meta.json, with its success rate (returned)."""
    successes = []
    for index in range(num_shards):
        with np.load(shard_path(out, index)) as shard:
            successes.append(shard["success"])
    success_rate = float(np.concatenate(successes).mean())
    meta = {
        **identity,
        "complete": True,
        "success_rate": success_rate,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "device": jax.devices()[0].device_kind,
    }
    _write_json(out / "meta.json", meta)
    return success_rate


def load(out: str | os.PathLike) -> dict[str, Any]:
    """Load a complete dataset: every array concatenated over shards, plus ``meta``.

    Args:
      out: dataset directory written by ``generate``.
    Returns:
      dict with ``obs`` [N, T+1, d_obs], ``action`` [N, T, d_a], ``label``,
      ``condition`` [N, d_c], ``success`` [N], ``disturb_time`` [N],
      ``noise_std`` [N] and ``meta`` (the parsed meta.json); recipe "chunks"
      adds ``fork_obs`` [N, F, H+1, d_obs], ``fork_action`` [N, F, H, d_a],
      ``fork_prefix`` [N, F], ``fork_observed`` [N, F], ``fork_kick`` [N, F] (absent
      from datasets written before it was recorded) and ``fork_every``.
    """
    out = pathlib.Path(out)
    meta_path = out / "meta.json"
    if not meta_path.exists():
        raise FileNotFoundError(f"{meta_path} not found; generate the dataset first")
    meta = json.loads(meta_path.read_text())
    if not meta.get("complete"):
        raise ValueError(f"dataset in {out} is incomplete; rerun generate with the same config")
    chunks = meta["data_config"].get("recipe", "trajectory") == "chunks"
    keys = ARRAY_KEYS + (FORK_KEYS if chunks else ())
    if chunks:
        with np.load(shard_path(out, meta["shards"][0]["index"])) as first:
            if "fork_kick" not in first.files:  # written before kicks were recorded: unknown, not "none"
                keys = tuple(k for k in keys if k != "fork_kick")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for shard in meta["shards"]:
        with np.load(shard_path(out, shard["index"])) as arrays:
            for k in keys:
                if k == "fork_observed" and k not in arrays.files:  # written before observed windows existed
                    parts[k].append(np.zeros_like(arrays["fork_prefix"]))
                else:
                    parts[k].append(arrays[k])
    loaded: dict[str, Any] = {k: np.concatenate(v, axis=0) for k, v in parts.items()}
    if chunks:
        loaded["fork_every"] = int(meta["data_config"]["fork_every"])
    loaded["meta"] = meta
    return loaded


def main() -> None:
    """CLI: ``python -m sim.data --task push --episodes 1024 --out data/push``."""
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True, choices=registry.ALL)
    parser.add_argument("--episodes", type=int, required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--shard-size", type=int, default=256)
    parser.add_argument("--action-noise", type=float, default=DataConfig.action_noise)
    parser.add_argument("--no-disturb", action="store_true")
    parser.add_argument("--recipe", choices=RECIPES, default=DataConfig.recipe)
    args = parser.parse_args()
    cfg = DataConfig(
        task=args.task,
        episodes=args.episodes,
        out=args.out,
        seed=args.seed,
        shard_size=args.shard_size,
        action_noise=args.action_noise,
        disturb=not args.no_disturb,
        recipe=args.recipe,
    )
    print(json.dumps(generate(cfg), indent=2))


if __name__ == "__main__":
    main()
