"""Observation encoders: the map between observations and the latent z that models generate.

A world-action model generates latent states ``z = encoder.encode(obs)``. The
default encoder is a fixed, documented affine normalisation chosen per task so
that every coordinate of ``z`` is O(1) over the task's workspace; ``decode`` is
its exact inverse. Anything with the same three members (``latent_size``,
``encode``, ``decode``) can replace it, e.g. a learned autoencoder whose
parameters are closed over.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np


class Encoder(Protocol):
    """What a task needs from an encoder (duck-typed; a learned one can be dropped in)."""

    @property
    def latent_size(self) -> int: ...

    def encode(self, obs: jax.Array) -> jax.Array: ...

    def decode(self, z: jax.Array) -> jax.Array: ...


class AffineEncoder:
    """Per-coordinate affine normalisation ``z = (obs - offset) / scale``.

    Works on any leading batch shape. With power-of-two scales and zero
    offsets (what the tasks use) the round trip is bit-exact in float32.
    """

    def __init__(self, offset: Sequence[float], scale: Sequence[float], names: Sequence[str] = ()):
        """Build the encoder.

        Args:
          offset: [d_obs] value subtracted from each observation coordinate.
          scale: [d_obs] positive divisor per coordinate (a typical range, e.g.
            the workspace half-width for positions, a top speed for velocities).
          names: optional [d_obs] coordinate names, for documentation and plots.
        """
        offset_np = np.asarray(offset, dtype=np.float32)
        scale_np = np.asarray(scale, dtype=np.float32)
        if offset_np.shape != scale_np.shape or offset_np.ndim != 1:
            raise ValueError(
                "offset and scale must be 1-D of equal length; "
                f"got {offset_np.shape}, {scale_np.shape}"
            )
        if np.any(scale_np <= 0):
            raise ValueError(f"scale must be positive everywhere; got {scale_np.tolist()}")
        if names and len(names) != offset_np.shape[0]:
            raise ValueError(f"names must have {offset_np.shape[0]} entries; got {len(names)}")
        self.offset = offset_np
        self.scale = scale_np
        self.names = tuple(names)

    @property
    def latent_size(self) -> int:
        """Size of z (equal to the observation size for an affine map)."""
        return int(self.offset.shape[0])

    def encode(self, obs: jax.Array) -> jax.Array:
        """Map observations to latents.

        Args:
          obs: [..., d_obs] observations.
        Returns:
          [..., d_obs] latents, O(1) over the workspace.
        """
        return (jnp.asarray(obs, jnp.float32) - self.offset) / self.scale

    def decode(self, z: jax.Array) -> jax.Array:
        """Exact inverse of ``encode``.

        Args:
          z: [..., d_obs] latents.
        Returns:
          [..., d_obs] observations.
        """
        return jnp.asarray(z, jnp.float32) * self.scale + self.offset

    def __repr__(self) -> str:
        pairs = ", ".join(
            f"{name or i}: (x-{o:g})/{s:g}"
            for i, (name, o, s) in enumerate(
                zip(self.names or [""] * self.latent_size, self.offset, self.scale, strict=True)
            )
        )
        return f"AffineEncoder({pairs})"
