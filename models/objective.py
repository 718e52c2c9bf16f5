"""The flow-matching objective on the linear path (eq. flow-matching-objective).

X^tau = (1 - tau) eps + tau X (tau = 0 noise, tau = 1 data) and the target
velocity X - eps; tau is sampled uniformly or logit-normally. The stage-wise
action flow is trained on the clean future states as its context, perturbed
by a little noise so that it tolerates generated (and feedback-refreshed)
states at inference. With ``later_noise`` > 0 the slots a sampler would not
have observed (offset beyond the window's observed-window length o) get more:
each window draws u ~ U(0, 1) and adds u * later_noise * N(0, 1) there, the
conditioning augmentation of cascaded generators. At inference those slots
are the state flow's own predictions while the observed ones are refreshed
with measurements (eq. state-context-refresh), so the action flow learns to
take what an observed slot reveals over what a predicted one implies.

A model with ``state_measured`` (models.config) trains its state flow
(stage-wise) or its joint flow on the slots that a sampler would have
measured as well: per window
r = o at probability 1/2, else r ~ U{0, ..., o} (the clock releases the
observed slots one by one during the solve), and the slots at offsets <= r
enter as W Y with W = 1 (Y the clean states plus context_noise), the rest as
zeros. The flow then learns p(Z | H, measured slots) (joint: p(Z, A | H,
measured slots), the actions reading the measurements directly), where
inference-time guidance (eq. fbfm-guided-field) can only pull a prior
towards them.

With ``context_splice`` S > 0, a fraction ``splice_fraction`` (default one
half) of the windows' action contexts are spliced as FBFM's refresh splices
them (eq. state-context-refresh): the clean states up to a random offset r ~
U{0, ..., S}, and after it the state flow's own prediction from noise, eps +
v^Z(eps, 0; H) (its estimate of the chunk from the history alone, without
gradient). The others keep the clean states. Trained on clean contexts
only, the action flow meets a measured slot beside predicted ones first at
inference, and answers it with actions no chunk of the data holds.

With ``history_noise`` S > 0 (a ``state_measured`` model), the flow that
reads the measured slots (joint; stage-wise: the state flow) reads in each
window shown at least one of them a noisier history, plus u S N(0, 1) with
u ~ U(0, 1) per window (`measured_history`). In a calm training window the
measured slots hold nothing the history and the committed prefix do not
imply, so a flow is free to ignore them; in the closed loop they hold what
the model's own prediction from the history got wrong. Made the surer source
at some draws, the measured slots are what the flow learns to read.

A batch may weight each window's state loss (``Batch.state_weight``): windows
of weight 0 train the actions only, so chunks whose states the history cannot
foresee (a kick inside the chunk) teach the actions to read those states
without teaching the state flow to imagine them.

With ``revealed_only`` that weight follows the kick itself (``Batch.kick``,
recorded by sim.data): a window whose chunk holds a kick at step k trains
the state flow only if a slot it is shown as measured reveals the kick, a
slot at offset q > k (the state after q actions; `measured_slots`). What
the state flow learns is then p(Z | H, measured slots) with the kick in Z
only where the measurements carry it: it carries a measured kick into the
later slots, and never imagines one that nothing measured shows. A flow
without measured slots (no ``state_measured``) trains its states on the
calm windows only; the actions train on all.

With ``revealed_actions`` the same rule reaches the actions: an action at
chunk index j > k reacts to a kick at fork step k (the expert acted on the
kicked state), so it trains only where a slot its flow reads as data shows
the kick; the actions at j <= k were chosen before it and always train. A
joint flow trained on every reaction learns p(A | H, measured slots) as a
mixture that reacts, at some draws, to kicks nothing shows, and then acts on
them in calm episodes. The stage-wise action flow reads the chunk's states,
clean ones showing every kick; with ``context_splice`` the slots past a
spliced window's r are the state flow's prediction, which shows none, and
the option trains its reactions only where a clean slot (offset q <= r, q > k)
reveals the kick, as FBFM's refresh shows the measured slots and predicts the rest.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fbfm_jax.clock import slot_offsets
from models.dataset import Batch

TAU_SAMPLING = ("uniform", "logit_normal")


def sample_tau(key: jax.Array, shape, how: str) -> jax.Array:
    """Flow times for training: U(0, 1) or sigmoid(N(0, 1))."""
    if how == "uniform":
        return jax.random.uniform(key, shape)
    if how == "logit_normal":
        return jax.nn.sigmoid(jax.random.normal(key, shape))
    raise ValueError(f"tau_sampling must be one of {TAU_SAMPLING}; got {how!r}")


def _path(key, x1, tau):
    eps = jax.random.normal(key, x1.shape)
    t = tau.reshape(tau.shape + (1,) * (x1.ndim - tau.ndim))
    return (1.0 - t) * eps + t * x1, x1 - eps


def _mse(v, u):
    return jnp.mean(jnp.square(v.astype(jnp.float32) - u))


def _weighted_mse(v, u, weight):
    """`_mse`, or with weights over the leading axes (per window [B], or per action index [B, H]) the weighted
    mean of the squared errors averaged over the remaining axes."""
    if weight is None:
        return _mse(v, u)
    sq = jnp.square(v.astype(jnp.float32) - u)
    per = jnp.mean(sq.reshape(weight.shape + (-1,)), axis=-1)
    return jnp.sum(weight * per) / jnp.maximum(jnp.sum(weight), 1e-6)


def action_context(key: jax.Array, batch: Batch, offsets: jax.Array, context_noise: float,
                   later_noise: float = 0.0) -> jax.Array:
    """The stage-wise action flow's training context [B, n_slots, d_z]: the clean future states plus
    context_noise * N(0, 1) everywhere and, at the slots whose offset exceeds the window's o (`batch.observed`,
    0 when absent), u * later_noise * N(0, 1) more with u ~ U(0, 1) per window. `offsets` [n_slots]: each slot's
    control steps after the window's start."""
    ctx = batch.z + context_noise * jax.random.normal(key, batch.z.shape)
    if not later_noise:  # the same draw as before this option existed
        return ctx
    k_later, k_u = jax.random.split(jax.random.fold_in(key, 1))
    o = jnp.zeros(batch.z.shape[:1], jnp.int32) if batch.observed is None else batch.observed
    later = (offsets[None, :] > o[:, None])[..., None]  # [B, n_slots, 1]
    u = jax.random.uniform(k_u, batch.z.shape[:1] + (1, 1))
    return ctx + jnp.where(later, u * later_noise * jax.random.normal(k_later, batch.z.shape), 0.0)


def measured_slots(key: jax.Array, batch: Batch, offsets: jax.Array, context_noise: float):
    """What a `state_measured` state flow is shown in training: (y [B, n_slots, d_z], w [B, n_slots]), w = 1 at
    the slots of offset <= r, r = o (`batch.observed`, 0 when absent) at probability 1/2 and uniform on
    {0, ..., o} otherwise, y the clean states plus context_noise * N(0, 1)."""
    k_y, k_full, k_r = jax.random.split(key, 3)
    o = jnp.zeros(batch.z.shape[:1], jnp.int32) if batch.observed is None else batch.observed
    partial = jnp.floor(jax.random.uniform(k_r, o.shape) * (o + 1)).astype(jnp.int32)
    r = jnp.where(jax.random.bernoulli(k_full, 0.5, o.shape), o, partial)
    w = (offsets[None, :] <= r[:, None]).astype(jnp.float32)
    return batch.z + context_noise * jax.random.normal(k_y, batch.z.shape), w


def measured_history(key: jax.Array, batch: Batch, w: jax.Array, history_noise: float) -> jax.Array:
    """The history [B, n_hist, d_z] a measured-slot flow reads with `history_noise`: in each window shown at least
    one measured slot (w [B, n_slots] of `measured_slots`) the history plus u * history_noise * N(0, 1), u ~ U(0, 1)
    per window; the other windows' history unchanged."""
    k_n, k_u = jax.random.split(key)
    u = jax.random.uniform(k_u, batch.history.shape[:1] + (1, 1))
    shown = (jnp.max(w, axis=1) > 0)[:, None, None]
    return batch.history + jnp.where(shown, u * history_noise * jax.random.normal(k_n, batch.history.shape), 0.0)


def splice_mask(key: jax.Array, batch: Batch, offsets: jax.Array, splice: int, fraction: float = 0.5) -> jax.Array:
    """[B, n_slots] True at the slots `spliced_context` (same key) replaces by the state flow's prediction: in a
    `fraction` of the windows, the slots at offsets > r, r ~ U{0, ..., splice} per window."""
    _, k_r, k_spliced = jax.random.split(key, 3)
    r = jax.random.randint(k_r, batch.z.shape[:1], 0, splice + 1)
    spliced = jax.random.bernoulli(k_spliced, fraction, batch.z.shape[:1])
    return (offsets[None, :] > r[:, None]) & spliced[:, None]


def spliced_context(key: jax.Array, state_flow, batch: Batch, offsets: jax.Array, ctx: jax.Array,
                    splice: int, fraction: float = 0.5) -> jax.Array:
    """The action context `ctx` [B, n_slots, d_z] with a `fraction` of its windows spliced: slots at offsets <= r, r ~
    U{0, ..., splice} per window, keep `ctx`; the later ones (`splice_mask`) take the state flow's prediction from
    noise, eps + v^Z(eps, 0; H) (stop-gradient), plus the same noise `ctx` adds to the clean states."""
    eps = jax.random.normal(jax.random.split(key, 3)[0], batch.z.shape)
    zeros = jnp.zeros(batch.z.shape[:1])
    predicted = jax.lax.stop_gradient(eps + state_flow(eps, zeros, batch.history, batch.task))
    later = splice_mask(key, batch, offsets, splice, fraction)
    return jnp.where(later[..., None], predicted + (ctx - batch.z), ctx)


def _reach(batch: Batch, offsets: jax.Array, w: jax.Array | None, option: str) -> jax.Array:
    """[B] the largest offset of a slot the window is shown as measured (0 for none, w None): a kick at fork step
    k is revealed when reach > k. Refuses, naming `option`, a batch without the windows' kick steps."""
    if batch.kick is None:
        raise ValueError(f"{option} needs the kick step of every window (sim.data fork_kick; data generated "
                         "before it was recorded has none): regenerate the demonstrations and their latents")
    if w is None:
        return jnp.zeros(batch.kick.shape, offsets.dtype)
    return jnp.max(jnp.where(w > 0, offsets, 0), axis=1)


def revealed_weight(batch: Batch, offsets: jax.Array, w: jax.Array | None) -> jax.Array:
    """The state-loss weight [B] of `revealed_only`: `batch.state_weight` (1 when None) times 1 where the window's
    slots show no kick (`batch.kick` < 0, or at or past the last slot's offset: a fork longer than the chunk) or a
    measured slot reveals it (offset q > kick step, w [B, n_slots] the measured slots, None for none), else 0."""
    reach = _reach(batch, offsets, w, "revealed_only")
    shown = (batch.kick >= 0) & (batch.kick < jnp.max(offsets))  # a kick some slot of the chunk shows
    weight = (~shown | (reach > batch.kick)).astype(jnp.float32)
    return weight if batch.state_weight is None else weight * batch.state_weight


def revealed_action_weight(batch: Batch, offsets: jax.Array, w: jax.Array | None, horizon: int) -> jax.Array:
    """The action-loss weight [B, horizon] of `revealed_actions`: 1 at chunk index j where the window's chunk holds
    no kick (`batch.kick` < 0), j <= the kick step k (chosen before the kick), or a slot shown as data reveals the
    kick (offset q > k, w [B, n_slots] those slots: measured ones, or a spliced context's clean ones; None for
    none); else 0."""
    reach = _reach(batch, offsets, w, "revealed_actions")
    hidden = (batch.kick >= 0) & (reach <= batch.kick)  # [B]: a kick inside the chunk that nothing measured shows
    after = jnp.arange(horizon)[None, :] > batch.kick[:, None]  # [B, horizon]: the actions that react to it
    return (~(hidden[:, None] & after)).astype(jnp.float32)


def check_revealed_actions(arch: str, context_splice: int) -> None:
    """Refuses `revealed_actions` where no slot the action flow reads can hide a kick: it needs a joint flow, or a
    stage-wise one with `context_splice` > 0 (without it the action context is the clean states)."""
    if not (arch == "joint" or (arch == "stagewise" and context_splice)):
        raise ValueError(f"revealed_actions needs arch 'joint', or 'stagewise' with context_splice > 0 (without it "
                         f"the action flow reads clean states, which show every kick); got arch {arch!r}, "
                         f"context_splice {context_splice}")


def loss(model, arch: str, batch: Batch, key: jax.Array, tau_sampling: str = "uniform",
         context_noise: float = 0.05, later_noise: float = 0.0, context_splice: int = 0,
         splice_fraction: float = 0.5, revealed_only: bool = False, revealed_actions: bool = False,
         history_noise: float = 0.0) -> jax.Array:
    """Mean-squared velocity error of `model` on `batch` (scalar)."""
    if history_noise and not (arch in ("joint", "stagewise") and model.cfg.state_measured):
        raise ValueError(f"history_noise needs a state_measured model (arch 'joint' or 'stagewise'); got arch {arch!r}")
    if revealed_only and arch == "world":
        raise ValueError("revealed_only needs an arch with actions (joint or stagewise); got arch 'world'")
    if revealed_actions:
        check_revealed_actions(arch, context_splice)
    k_tau, k_z, k_a, k_ctx = jax.random.split(key, 4)
    tau = sample_tau(k_tau, batch.z.shape[:1], tau_sampling)
    z_t, u_z = _path(k_z, batch.z, tau)
    if arch == "world":
        return _mse(model(z_t, tau, batch.history, batch.task), u_z)
    if arch not in ("joint", "stagewise"):
        raise ValueError(f"arch must be one of ('joint', 'stagewise', 'world'); got {arch!r}")
    # What the flow over the states reads besides its history (joint: the one flow; stage-wise: the state flow),
    # and the state loss's window weights: the same for both architectures.
    offsets = slot_offsets(model.cfg.n_slots, model.cfg.state_stride)
    measured = (measured_slots(jax.random.fold_in(k_ctx, 2), batch, offsets, context_noise)
                if model.cfg.state_measured else None)
    shown = None if measured is None else measured[1]
    history = (measured_history(jax.random.fold_in(k_ctx, 4), batch, shown, history_noise)
               if history_noise else batch.history)
    weight = revealed_weight(batch, offsets, shown) if revealed_only else batch.state_weight
    if arch == "joint":
        a_t, u_a = _path(k_a, batch.a, tau)
        v_z, v_a = model(z_t, a_t, tau, history, batch.task, measured)
        n_z, n_a = u_z[0].size, u_a[0].size
        a_weight = revealed_action_weight(batch, offsets, shown, batch.a.shape[1]) if revealed_actions else None
        # Per-coordinate mean over the whole joint chunk.
        return (_weighted_mse(v_z, u_z, weight) * n_z + _weighted_mse(v_a, u_a, a_weight) * n_a) / (n_z + n_a)
    ctx = action_context(k_ctx, batch, offsets, context_noise, later_noise)
    a_weight = None
    if context_splice:
        k_splice = jax.random.fold_in(k_ctx, 3)
        ctx = spliced_context(k_splice, model.state, batch, offsets, ctx, context_splice, splice_fraction)
        if revealed_actions:  # the slots the action flow reads as data are the ones left clean
            clean = ~splice_mask(k_splice, batch, offsets, context_splice, splice_fraction)
            a_weight = revealed_action_weight(batch, offsets, clean.astype(jnp.float32), batch.a.shape[1])
    # Independent flow times for the two flows: they are separate models.
    tau_a = sample_tau(jax.random.fold_in(k_tau, 1), batch.z.shape[:1], tau_sampling)
    a_t, u_a = _path(k_a, batch.a, tau_a)
    v_z = model.state(z_t, tau, history, batch.task, measured)
    return _weighted_mse(v_z, u_z, weight) + _weighted_mse(
        model.action(a_t, tau_a, batch.history, batch.task, ctx), u_a, a_weight
    )
