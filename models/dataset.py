"""Training windows cut from demonstrations, sampled on the device.

A window at time t of an episode holds the history latents z_{t - j hs}
(left-padded with z_0, as the rollout pads), the task condition, the future
state slots z_{t + (i + 1) stride} and the chunk's actions a_t .. a_{t + H - 1}.

With forked chunks (the self-consistent recipe of ``sim.data``), the window
at fork f takes its history and condition from the episode's (noisy) main
trajectory up to t = fork_every * f and its future states and actions from
the fork launched there: one trajectory, the states the consequences of the
chunk's own actions. Without forks, the future comes from the main trajectory
and the actions are the expert's labels at its states.

All episodes stay on the device in normalised units and a batch is a gather
inside the jitted training step: no host round trip per step.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fbfm_jax.clock import slot_offsets
from fbfm_jax.io import atomic_write
from models import condition_map as cmap
from models.config import WAMConfig
from models.normalize import Normalizer


class Demos(NamedTuple):
    """Normalised episodes on the device, and the windows training may use."""

    z: jax.Array  # [E, T + 1, d_z]
    a: jax.Array  # [E, T, d_a]
    c: jax.Array  # [E, T + 1, d_c] the condition the model sees at each step (models.condition_map)
    index: jax.Array  # [N, 2] int32: (episode, start) of every usable window; with forks (episode, fork)
    fork_z: jax.Array | None = None  # [E, F, H_f + 1, d_z] forked chunks' latents (fork_z[:, f, 0] = z_t)
    fork_a: jax.Array | None = None  # [E, F, H_f, d_a] the actions executed in the forks
    fork_every: int = 0  # control steps between forks (static)
    state_weight: jax.Array | None = None  # [E] 1: the window trains states and actions; 0: actions only
    fork_o: jax.Array | None = None  # [E, F] int32: the fork's observed-window length o (0: none; sim.data)
    fork_kick: jax.Array | None = None  # [E, F] int32: fork step of the kick inside the fork (-1: none; sim.data)


class Forked(NamedTuple):
    """Self-consistent chunks in environment units, as ``sim.data`` records them (latents, not observations)."""

    z: np.ndarray  # [E, F, H_f + 1, d_z]
    a: np.ndarray  # [E, F, H_f, d_a]
    every: int  # control steps between forks
    observed: np.ndarray | None = None  # [E, F] int: observed-window length o of each fork (None: 0 everywhere)
    kick: np.ndarray | None = None  # [E, F] int: fork step of the kick inside each fork, -1 none (None: unrecorded)

    @property
    def lengths(self) -> np.ndarray:
        """The observed-window length o of each fork, [E, F] int32 (zeros where none were recorded)."""
        return np.zeros(self.a.shape[:2], np.int32) if self.observed is None else np.asarray(self.observed, np.int32)

    def take(self, episodes) -> Forked:
        """The forks of the episodes `episodes` (an index array)."""
        return Forked(self.z[episodes], self.a[episodes], self.every,
                      None if self.observed is None else self.observed[episodes],
                      None if self.kick is None else self.kick[episodes])


class Batch(NamedTuple):
    """A batch of training windows (normalised)."""

    history: jax.Array  # [B, n_hist, d_z]
    task: jax.Array  # [B, d_task]: the condition, then o / observe_max if the model reads o (WAMConfig.d_task)
    z: jax.Array  # [B, n_slots, d_z]
    a: jax.Array  # [B, H, d_a]
    state_weight: jax.Array | None = None  # [B] weight of the window's state loss (None: 1 for every window)
    observed: jax.Array | None = None  # [B] int32: the window's observed-window length o (0: none; sim.data)
    kick: jax.Array | None = None  # [B] int32: the step of the kick inside the window's chunk (-1: none; forks only)


def window_index(n_episodes: int, n_steps: int, horizon: int, disturb_time: np.ndarray | None = None) -> np.ndarray:
    """(episode, start) of every window of `horizon` steps, [N, 2] int32.

    With `disturb_time` ([E], -1 for none), windows whose future contains the
    episode's external kick (start <= kick time < start + horizon) are left out:
    the kick cannot be predicted from the history, and a model trained to
    imagine one would sometimes act on kicks that never come. Windows that start
    after the kick stay in, so the model still learns to recover from one.
    """
    if n_steps < horizon:
        raise ValueError(f"episodes of {n_steps} steps are shorter than the model horizon {horizon}")
    e, t = np.meshgrid(np.arange(n_episodes), np.arange(n_steps - horizon + 1), indexing="ij")
    keep = np.ones_like(e, bool)
    if disturb_time is not None:
        kick = np.asarray(disturb_time)[:, None]
        keep = ~((kick >= 0) & (t <= kick) & (kick < t + horizon))
    return np.stack([e[keep], t[keep]], axis=-1).astype(np.int32)


def to_demos(z: np.ndarray, a: np.ndarray, c: np.ndarray, norm: Normalizer, horizon: int,
             disturb_time: np.ndarray | None = None, condition_map: str = "identity",
             forks: Forked | None = None) -> Demos:
    """Normalises raw latents z [E, T+1, d_z], labels a [E, T, d_a], conditions c [E, d_c].

    The condition of a window at time t is `condition_map` applied to c and
    z_t in environment units, exactly as the policy applies it to the
    rollout's condition and current latent (models.policy). With `forks`,
    every fork is a window (kicks included: a fork's states are its own
    consequences, so a kick inside it is seen by the states it explains) and
    `disturb_time` is not used.
    """
    if z.ndim != 3 or a.ndim != 3 or c.ndim != 2 or z.shape[1] != a.shape[1] + 1 or len({len(z), len(a), len(c)}) != 1:
        raise ValueError(
            f"demonstrations must be z [E, T+1, d_z], a [E, T, d_a], c [E, d_c]; got {z.shape}, {a.shape}, {c.shape}"
        )
    if forks is None:
        index = window_index(z.shape[0], z.shape[1] - 1, horizon, disturb_time)
    else:
        n_forks, fork_horizon = forks.a.shape[1:3]
        if forks.z.shape[:3] != (len(z), n_forks, fork_horizon + 1) or fork_horizon < horizon:
            raise ValueError(f"forks must be z [E, F, H_f + 1, d_z], a [E, F, H_f, d_a] with E = {len(z)} and "
                             f"H_f >= the model horizon {horizon}; got {forks.z.shape}, {forks.a.shape}")
        e, f = np.meshgrid(np.arange(len(z)), np.arange(n_forks), indexing="ij")
        index = np.stack([e.ravel(), f.ravel()], axis=-1).astype(np.int32)
    z, c = jnp.asarray(z, jnp.float32), jnp.asarray(c, jnp.float32)
    c_t = cmap.apply(condition_map, jnp.broadcast_to(c[:, None], (*z.shape[:2], c.shape[-1])), z)
    demos = Demos(norm.z(z), norm.a(jnp.asarray(a, jnp.float32)), norm.c(c_t), jnp.asarray(index))
    if forks is None:
        return demos
    return demos._replace(fork_z=norm.z(jnp.asarray(forks.z, jnp.float32)),
                          fork_a=norm.a(jnp.asarray(forks.a, jnp.float32)), fork_every=int(forks.every),
                          fork_o=jnp.asarray(forks.lengths),
                          fork_kick=None if forks.kick is None else jnp.asarray(forks.kick, jnp.int32))


def window(demos: Demos, cfg: WAMConfig, e, t) -> Batch:
    """The (unbatched) window of episode e at time t (with forks: at fork t, time fork_every * t)."""
    offsets = slot_offsets(cfg.n_slots, cfg.state_stride)
    ze = demos.z[e]
    observed, kick = jnp.zeros((), jnp.int32), None
    if demos.fork_z is not None:
        f, t = t, t * demos.fork_every
        future, a = demos.fork_z[e, f, offsets], demos.fork_a[e, f, : cfg.horizon]
        if demos.fork_o is not None:
            observed = demos.fork_o[e, f]
        if demos.fork_kick is not None:
            kick = demos.fork_kick[e, f]
    else:
        future = ze[t + offsets]
        a = jax.lax.dynamic_slice_in_dim(demos.a[e], t, cfg.horizon, axis=0) if cfg.d_a else demos.a[e, : cfg.horizon]
    hist_t = jnp.maximum(t - cfg.hist_stride * (cfg.n_hist - 1 - jnp.arange(cfg.n_hist)), 0)
    weight = None if demos.state_weight is None else demos.state_weight[e]
    task = cmap.with_observed(demos.c[e, t], observed, cfg.observe_max)
    return Batch(history=ze[hist_t], task=task, z=future, a=a, state_weight=weight, observed=observed, kick=kick)


def sample(demos: Demos, cfg: WAMConfig, key: jax.Array, batch_size: int) -> Batch:
    """A uniformly random batch of the usable windows (jittable)."""
    i = jax.random.randint(key, (batch_size,), 0, demos.index.shape[0])
    return jax.vmap(lambda et: window(demos, cfg, et[0], et[1]))(demos.index[i])


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Disjoint train / validation episode indices (validation = held-out demos)."""
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction must lie in (0, 1); got {val_fraction}")
    perm = np.random.default_rng(seed).permutation(n)
    n_val = max(1, int(round(n * val_fraction)))
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


LATENTS_FORMAT = "fbfm-jax-latent-demos-v1"


def save_latents(path, z: np.ndarray, label: np.ndarray, condition: np.ndarray, meta: dict,
                 disturb_time: np.ndarray | None = None, forks: Forked | None = None) -> None:
    """Demonstrations already encoded (z = task encoder of the observations), one .npz file.

    Training from this file needs neither the simulator nor its encoder, so it
    runs on machines without mujoco (and would take a learned encoder's latents).
    With `forks` (the self-consistent recipe) the forked chunks travel with it.
    """
    import json

    kick = np.full(len(z), -1, np.int32) if disturb_time is None else np.asarray(disturb_time, np.int32)
    extra = {} if forks is None else {"fork_z": np.asarray(forks.z, np.float32),
                                      "fork_a": np.asarray(forks.a, np.float32), "fork_every": int(forks.every)}
    if forks is not None and forks.observed is not None:
        extra["fork_observed"] = np.asarray(forks.observed, np.int32)
    if forks is not None and forks.kick is not None:
        extra["fork_kick"] = np.asarray(forks.kick, np.int32)
    atomic_write(path, lambda f: np.savez_compressed(
        f, z=np.asarray(z, np.float32), label=np.asarray(label, np.float32),
        condition=np.asarray(condition, np.float32), disturb_time=kick, format=LATENTS_FORMAT,
        meta=json.dumps(meta, default=str), **extra), binary=True)


def load_latents(path) -> dict:
    """Reads `save_latents` output: z, label, condition arrays, meta and `forks` (a Forked, or None)."""
    import json

    with np.load(path, allow_pickle=False) as f:
        if str(f["format"]) != LATENTS_FORMAT:
            raise ValueError(f"{path} is not a latent-demonstration file ({LATENTS_FORMAT})")
        forks = None
        if "fork_z" in f.files:
            observed = f["fork_observed"] if "fork_observed" in f.files else None
            kick = f["fork_kick"] if "fork_kick" in f.files else None
            forks = Forked(f["fork_z"], f["fork_a"], int(f["fork_every"]), observed, kick)
        return {"z": f["z"], "label": f["label"], "condition": f["condition"], "disturb_time": f["disturb_time"],
                "meta": json.loads(str(f["meta"])), "forks": forks}


def truncate_latents(src: str, out: str, max_steps: int) -> dict:
    """Keeps the first `max_steps` control steps of every episode of a latent-demonstration file.

    For long episodes whose expert is done early (push_sequence: 400 steps, the
    expert reaches goal B by step ~120 at the 99th percentile) the tail is the
    puck held in the goal; dropping it halves the file, which matters where the
    file must travel to another machine. The meta records the truncation.
    """
    lat = load_latents(src)
    steps = lat["label"].shape[1]
    if not 1 <= max_steps <= steps:
        raise ValueError(f"max_steps must be in [1, {steps}] (the file's steps per episode), got {max_steps}")
    meta = {**lat["meta"], "truncated": {"from": src, "steps_kept": int(max_steps), "steps_before": int(steps)}}
    forks = lat["forks"]
    if forks is not None:  # the forks launched within the kept steps
        kept = -(-max_steps // forks.every)
        forks = Forked(forks.z[:, :kept], forks.a[:, :kept], forks.every,
                       None if forks.observed is None else forks.observed[:, :kept],
                       None if forks.kick is None else forks.kick[:, :kept])
    save_latents(out, lat["z"][:, : max_steps + 1], lat["label"][:, :max_steps], lat["condition"], meta,
                 disturb_time=lat["disturb_time"], forks=forks)
    return {"episodes": int(len(lat["z"])), "steps": int(max_steps), "out": out}
