"""Transformer building blocks (flax.nnx): flow-time embedding and adaLN-Zero blocks.

Attention is bidirectional over all tokens of a chunk (history, task, state
slots, actions). Flow time conditions every block through adaptive layer norm
with zero-initialised gates (DiT's adaLN-Zero), so a freshly initialised
network is the identity on its token stream.
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
from flax import nnx


def time_features(tau: jax.Array, dim: int) -> jax.Array:
    """Sinusoidal features of flow time tau in [0, 1] ([..., dim])."""
    half = dim // 2
    # tau is scaled to [0, 1000] as in DiT; periods span 2 pi to 2 pi 10^4.
    freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half) / half)
    angles = (1000.0 * jnp.asarray(tau, jnp.float32))[..., None] * freqs
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


class TimeEmbedding(nnx.Module):
    """tau -> conditioning vector c (MLP over sinusoidal features)."""

    def __init__(self, width: int, *, rngs: nnx.Rngs):
        self.width = width
        self.fc1 = nnx.Linear(width, width, rngs=rngs)
        self.fc2 = nnx.Linear(width, width, rngs=rngs)

    def __call__(self, tau: jax.Array) -> jax.Array:
        return self.fc2(jax.nn.silu(self.fc1(time_features(tau, self.width))))


_GELU_C = math.sqrt(2.0 / math.pi)


@jax.custom_jvp
def gelu(x: jax.Array) -> jax.Array:
    """tanh-approximate GELU (bitwise `jax.nn.gelu(x, approximate=True)`) with a derivative from x alone.

    Differentiating `jax.nn.gelu` through its primitives keeps five
    hidden-width intermediates per block alive for the pullback (x^3, tanh,
    products); this rule keeps only x, the fc1 output, which exists anyway,
    and recomputes gelu'(x) where the pullback needs it. The guided field's
    VJP (eq. fbfm-guided-field) then moves fewer bytes; values agree with
    autodiff to float rounding (tests/test_models.py).
    """
    return jax.nn.gelu(x, approximate=True)


@gelu.defjvp
def _gelu_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    th = jnp.tanh(_GELU_C * (x + 0.044715 * x**3))
    d = 0.5 * (1.0 + th) + 0.5 * x * (1.0 - th * th) * _GELU_C * (1.0 + 3 * 0.044715 * x * x)
    return gelu(x), t * d.astype(t.dtype)


@jax.custom_jvp
def softmax(x: jax.Array) -> jax.Array:
    """Softmax over the last axis (bitwise `jax.nn.softmax(x, axis=-1)`) with the derivative from its output.

    JAX's default softmax is differentiated through exp, sum and divide
    (`jax_softmax_custom_jvp` is off by default), which keeps several
    [.., heads, n, n] intermediates; y (dx - <y, dx>) needs y alone.
    """
    return jax.nn.softmax(x, axis=-1)


@softmax.defjvp
def _softmax_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    y = softmax(x)
    return y, y * (t - jnp.sum(y * t, axis=-1, keepdims=True))


# DiTBlock.attention: "tokens" writes the two attention contractions as einsums over [..., n, heads, d]
# (XLA transposes their operands to put the batch and head dimensions first); "heads" transposes q, k, v
# once to [heads, ..., n, d] and contracts there; "reduce" writes them as broadcast products summed over
# d and over the keys, which XLA fuses without GEMMs (for few tokens, where attention is latency bound).
ATTENTION = ("tokens", "heads", "reduce")
# "auto", the default: the layout measured fastest on JAX's default backend when the block is traced (not
# the device a program is placed on). On an H100 heads-first made the guided evaluation 5-10% faster at batch
# 1 to 4096 with the unguided one unchanged (guided / unguided at batch 4096 2.29 -> 2.10 joint, 2.25 -> 2.11
# stage-wise); on the CPU it was not faster (slower guided at batch 64; docs/performance.md section 11).
AUTO_ATTENTION = {"gpu": "heads"}  # backend -> layout; any other backend: "tokens"


def attention_layout(attention: str, backend: str | None = None) -> str:
    """The layout `attention` (one of ATTENTION or "auto") means on `backend` (default: JAX's default backend)."""
    if attention == "auto":
        return AUTO_ATTENTION.get(backend or jax.default_backend(), "tokens")
    if attention not in ATTENTION:
        raise ValueError(f"DiTBlock.attention must be one of {ATTENTION} or 'auto'; got {attention!r}")
    return attention


def _modulate(x, shift, scale):
    return x * (1.0 + scale[..., None, :]) + shift[..., None, :]


class DiTBlock(nnx.Module):
    """Pre-norm transformer block with adaLN-Zero conditioning on c.

    `lean_vjp` (a Python attribute, not a parameter; on by default): GELU and
    softmax with the hand-written derivatives above instead of autodiff
    through their primitives. The forward pass is bitwise the same either way;
    only what a VJP (guidance's, or training's gradient) keeps and recomputes
    changes, and its values agree to float32 rounding. On this project's CPU
    it cut a batch-1 guided chunk from 15.2 to 11.6 ms and one at batch 256
    from 2618 to 2464 ms (docs/performance.md section 8). Set it False on a
    merged model to get JAX's own derivatives (`_autodiff` in benchmarks).

    `attention` (a Python attribute too): one of ATTENTION, how the attention
    contractions are written for XLA, or "auto" (the default), the one
    `attention_layout` picks for the backend at trace time; the field and its
    pullback agree across layouts to float32 rounding (tests/test_models.py).
    `models.policy.set_attention` fixes one (benchmarks compare them).
    """

    lean_vjp: bool = True
    # How attention is written for XLA (a Python attribute; see ATTENTION). The arithmetic is the same in
    # every layout; only the order of float additions and which kernels XLA emits differ.
    attention: str = "auto"

    def __init__(self, width: int, heads: int, mlp_ratio: float, *, rngs: nnx.Rngs, dtype=jnp.float32):
        self.heads, self.dtype = heads, dtype
        self.norm1 = nnx.LayerNorm(width, use_bias=False, use_scale=False, rngs=rngs)
        self.norm2 = nnx.LayerNorm(width, use_bias=False, use_scale=False, rngs=rngs)
        self.qkv = nnx.Linear(width, 3 * width, rngs=rngs, dtype=dtype)
        self.proj = nnx.Linear(width, width, rngs=rngs, dtype=dtype)
        hidden = int(width * mlp_ratio)
        self.fc1 = nnx.Linear(width, hidden, rngs=rngs, dtype=dtype)
        self.fc2 = nnx.Linear(hidden, width, rngs=rngs, dtype=dtype)
        self.ada = nnx.Linear(width, 6 * width, rngs=rngs, kernel_init=nnx.initializers.zeros_init())

    def _attention(self, x):
        layout = attention_layout(self.attention)
        *lead, n, w = x.shape
        h, d = self.heads, w // self.heads
        qkv = self.qkv(x).reshape(*lead, n, 3, h, d)  # column s W + h d + j of the projection
        sm = softmax if self.lean_vjp else (lambda u: jax.nn.softmax(u, axis=-1))
        scale = 1.0 / math.sqrt(d)
        if layout == "heads":
            # One explicit transpose puts (q|k|v, head) in front of the batch, so that both attention
            # matmuls are batched GEMMs over leading dimensions and XLA inserts no operand transposes.
            q, k, v = jnp.moveaxis(qkv, (-3, -2), (0, 1))  # each [heads, ..., n, d]
            logits = jnp.einsum("h...qd,h...kd->h...qk", q, k) * scale
            attn = sm(logits.astype(jnp.float32)).astype(v.dtype)
            out = jnp.moveaxis(jnp.einsum("h...qk,h...kd->h...qd", attn, v), 0, -2).reshape(*lead, n, w)
        elif layout == "reduce":
            # Few tokens: both contractions as broadcast products reduced in one fusion each (no GEMM,
            # no materialised transpose); the products [..., n, heads, n, d] exist only inside them.
            q, k, v = qkv[..., 0, :, :], qkv[..., 1, :, :], qkv[..., 2, :, :]
            k_h, v_h = jnp.swapaxes(k, -3, -2), jnp.swapaxes(v, -3, -2)  # [..., heads, n, d]
            logits = jnp.sum(q[..., :, :, None, :] * k_h[..., None, :, :, :], axis=-1) * scale  # [.., q, h, k]
            attn = sm(logits.astype(jnp.float32)).astype(v.dtype)
            out = jnp.sum(attn[..., None] * v_h[..., None, :, :, :], axis=-2).reshape(*lead, n, w)
        else:
            q, k, v = qkv[..., 0, :, :], qkv[..., 1, :, :], qkv[..., 2, :, :]
            logits = jnp.einsum("...qhd,...khd->...hqk", q, k) / math.sqrt(d)
            attn = sm(logits.astype(jnp.float32)).astype(v.dtype)
            out = jnp.einsum("...hqk,...khd->...qhd", attn, v).reshape(*lead, n, w)
        return self.proj(out)

    def __call__(self, x: jax.Array, c: jax.Array, modulation: jax.Array | None = None) -> jax.Array:
        """x [..., n, width], c [..., width]; `modulation` [..., 6 width] = ada(silu(c)) if precomputed."""
        modulation = self.ada(jax.nn.silu(c)) if modulation is None else modulation
        s1, b1, g1, s2, b2, g2 = jnp.split(modulation, 6, axis=-1)
        h = _modulate(self.norm1(x), s1, b1).astype(self.dtype)
        x = x + g1[..., None, :] * self._attention(h).astype(x.dtype)
        h = _modulate(self.norm2(x), s2, b2).astype(self.dtype)
        act = gelu if self.lean_vjp else jax.nn.gelu
        x = x + g2[..., None, :] * self.fc2(act(self.fc1(h))).astype(x.dtype)
        return x


class Backbone(nnx.Module):
    """Positional embedding, `depth` DiT blocks and a modulated final norm.

    `fused_modulation` (a Python attribute, not a parameter: set it on a merged
    model) computes every block's and the final norm's adaLN modulation with one
    matmul of silu(c) against their concatenated kernels instead of depth + 1
    small ones: the same arithmetic per output column, fewer kernels at batch 1.
    """

    fused_modulation: bool = False

    def __init__(self, width: int, depth: int, heads: int, mlp_ratio: float, n_tokens: int, *,
                 rngs: nnx.Rngs, dtype=jnp.float32):
        self.pos = nnx.Param(0.02 * jax.random.normal(rngs.params(), (n_tokens, width)))
        self.time = TimeEmbedding(width, rngs=rngs)
        self.blocks = nnx.List([DiTBlock(width, heads, mlp_ratio, rngs=rngs, dtype=dtype) for _ in range(depth)])
        self.norm = nnx.LayerNorm(width, use_bias=False, use_scale=False, rngs=rngs)
        self.final = nnx.Linear(width, 2 * width, rngs=rngs, kernel_init=nnx.initializers.zeros_init())

    def __call__(self, tokens: jax.Array, tau: jax.Array) -> jax.Array:
        """tokens [..., n, width], tau [...] -> [..., n, width]."""
        c = self.time(jnp.broadcast_to(tau, tokens.shape[:-2]))
        x = tokens + self.pos[...]
        *mods, final = self._modulations(c)
        for block, m in zip(self.blocks, mods, strict=True):
            x = block(x, c, m)
        shift, scale = jnp.split(final, 2, axis=-1)
        return _modulate(self.norm(x), shift, scale)

    def _modulations(self, c: jax.Array) -> list[jax.Array]:
        """[ada_1(silu c), ..., ada_depth(silu c), final(silu c)]: one matmul if `fused_modulation`."""
        layers = [b.ada for b in self.blocks] + [self.final]
        if not self.fused_modulation:
            s = jax.nn.silu(c)
            return [layer(s) for layer in layers]
        kernel = jnp.concatenate([l.kernel[...] for l in layers], axis=-1)
        bias = jnp.concatenate([l.bias[...] for l in layers], axis=-1)
        out = jax.nn.silu(c) @ kernel + bias
        sizes = [l.kernel.shape[-1] for l in layers]
        return jnp.split(out, list(itertools.accumulate(sizes))[:-1], axis=-1)


class MLPBlock(nnx.Module):
    """Pre-norm residual MLP block with adaLN-Zero conditioning: the DiT block without attention.

    Conditioning reads a narrow time vector (`cond_width`), so that the modulation costs
    `cond_width x 3 width` per block instead of the transformer's `width x 6 width`; with one vector per
    sample (the "flat" layout) the block is two GEMMs, the shape a 2-core CPU runs fastest.
    """

    def __init__(self, width: int, mlp_ratio: float, cond_width: int, *, rngs: nnx.Rngs, dtype=jnp.float32):
        self.dtype = dtype
        self.norm = nnx.LayerNorm(width, use_bias=False, use_scale=False, rngs=rngs)
        hidden = int(width * mlp_ratio)
        self.fc1 = nnx.Linear(width, hidden, rngs=rngs, dtype=dtype)
        self.fc2 = nnx.Linear(hidden, width, rngs=rngs, dtype=dtype)
        self.ada = nnx.Linear(cond_width, 3 * width, rngs=rngs, kernel_init=nnx.initializers.zeros_init())

    def __call__(self, x: jax.Array, c: jax.Array) -> jax.Array:
        """x [..., width], c [..., cond_width]."""
        shift, scale, gate = jnp.split(self.ada(jax.nn.silu(c)), 3, axis=-1)
        h = (self.norm(x) * (1.0 + scale) + shift).astype(self.dtype)
        return x + gate * self.fc2(gelu(self.fc1(h))).astype(x.dtype)


class MLPBackbone(nnx.Module):
    """`depth` adaLN-Zero MLP blocks over one vector per sample and a modulated final norm.

    The backbone of the "flat" token layout (models.config): the whole chunk, its history and its task
    in one vector, so every output reads every input through dense layers; a freshly initialised
    backbone is the identity followed by a norm, as the transformer's.
    """

    def __init__(self, width: int, depth: int, mlp_ratio: float, cond_width: int, *, rngs: nnx.Rngs,
                 dtype=jnp.float32):
        self.time = TimeEmbedding(cond_width, rngs=rngs)
        self.blocks = nnx.List([MLPBlock(width, mlp_ratio, cond_width, rngs=rngs, dtype=dtype)
                                for _ in range(depth)])
        self.norm = nnx.LayerNorm(width, use_bias=False, use_scale=False, rngs=rngs)
        self.final = nnx.Linear(cond_width, 2 * width, rngs=rngs, kernel_init=nnx.initializers.zeros_init())

    def __call__(self, x: jax.Array, tau: jax.Array) -> jax.Array:
        """x [..., width], tau [...] -> [..., width]."""
        c = self.time(jnp.broadcast_to(tau, x.shape[:-1]))
        for block in self.blocks:
            x = block(x, c)
        shift, scale = jnp.split(self.final(jax.nn.silu(c)), 2, axis=-1)
        return self.norm(x) * (1.0 + scale) + shift
