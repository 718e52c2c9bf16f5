"""The model's real interaction history and its one-chunk promotion rule (App. C).

The solver-start history H_t holds only observation-action pairs available when
the active solver was launched. Observations collected while a solver runs
enter the feedback stream first; at chunk hand-off they are promoted, together
with the executed overlap actions, into the history before the next launch,
never earlier, so a transition is never both history and feedback. Promotion
checks that the observation and action counts agree.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from fbfm_jax import feedback as fb

__all__ = ["History", "history_init", "append", "promote", "history_tokens", "history_length"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class History:
    """A rolling window of real latents and actions, oldest first."""

    z: jax.Array  # [L, d_z]: real latents; left padding repeats the launch latent z_0
    a: jax.Array  # [L, d_a]: executed action that led to each latent (zeros for padding)
    t: jax.Array  # [L] int32: control time of each latent; -1 marks padding
    mismatches: jax.Array  # [] int32: promotions whose observation and action counts differed


def history_length(n_hist: int, hist_stride: int) -> int:
    """Window length L that holds `n_hist` tokens spaced `hist_stride` steps apart."""
    if n_hist < 1 or hist_stride < 1:
        raise ValueError(f"n_hist and hist_stride must be >= 1; got {n_hist}, {hist_stride}")
    return (n_hist - 1) * hist_stride + 1


def history_init(z0: jax.Array, d_a: int, length: int) -> History:
    """History at the episode start: z_0 at time 0, left-padded with z_0."""
    t = jnp.full((length,), -1, jnp.int32).at[-1].set(0)
    return History(
        z=jnp.broadcast_to(z0, (length,) + z0.shape),
        a=jnp.zeros((length, d_a), z0.dtype),
        t=t,
        mismatches=jnp.zeros((), jnp.int32),
    )


def append(hist: History, z: jax.Array, a: jax.Array, t) -> History:
    """Appends one real transition (action `a` led to latent `z` at time `t`)."""
    roll = lambda x, v: jnp.concatenate([x[1:], jnp.asarray(v, x.dtype)[None]], axis=0)  # noqa: E731
    return dataclasses.replace(hist, z=roll(hist.z, z), a=roll(hist.a, a), t=roll(hist.t, t))


def promote(hist: History, stream: fb.FeedbackState, actions: jax.Array, executed, t_launch) -> History:
    """Moves a wave's observed transitions from the feedback stream into the history.

    Args:
      hist: history at the wave's launch.
      stream: the wave's feedback; entries 1..n_stream of `stream.stream` are the
        latents observed during the solve, in causal order.
      actions: [H, d_a] the committed actions; the first `executed` were executed.
      executed: number of actions executed during the solve (traced).
      t_launch: control time of the launch (traced).
    Returns:
      History with the transitions appended; `mismatches` counts a promotion
      whose observation count differs from its action count (nothing is then
      promoted, so no transition enters the history twice or without its action).
    """
    ok = stream.n_stream == executed

    def body(j, h):
        return append(h, stream.stream[j + 1], actions[j], t_launch + j + 1)

    promoted = jax.lax.fori_loop(0, jnp.where(ok, executed, 0), body, hist)
    return dataclasses.replace(promoted, mismatches=hist.mismatches + (~ok).astype(jnp.int32))


def history_tokens(hist: History, hist_stride: int) -> jax.Array:
    """The model's history tokens: every `hist_stride`-th latent ending at the newest ([n_hist, d_z])."""
    return hist.z[::hist_stride]
