"""Fused DiT blocks for inference: one Pallas kernel per block and one for its input pullback.

At batch 1 a solver evaluation is latency bound. XLA runs the default joint
model's unguided evaluation as about 86 kernels and a guided one (forward
plus the endpoint VJP of eq. fbfm-guided-field) as about 155, most of them a
microsecond or two long, so a 10-step chunk costs more in launches than in
arithmetic (benchmarks/RESULTS.md sections 8 and 9). Here each `DiTBlock`
becomes one kernel (layer norms, adaLN modulation, attention over all
tokens, MLP, gated residuals) and its pullback with respect to the token
stream one more, which recomputes the forward pass in registers instead of
saving activations.

One program per sample leaves most of the GPU idle at batch 1. Row tiles
(`pack(..., rows=R)`, `kernels="pallas_rows16"` in `models.policy`) split a
sample into ceil(n / R) programs of R query rows each; every program
recomputes the keys and values of all tokens, and the pullback writes each
tile's share of their cotangent for XLA to sum (one small fusion per block).

The kernels are written for Pallas' Triton backend (GPU); on other backends
they run in Pallas' interpreter, which is how the tests check them on the
CPU. Triton wants power-of-two tiles, so `pack` pads once, outside any solver
scan: width W to Wp, the head size d to dp, the tokens n to Tp (padded keys
are masked out of every softmax) and the MLP into chunks of C columns. The
padding is exact: padded weight rows and columns are zero, the layer norms'
statistics count the W real columns only, so the real outputs equal the
unfused block's up to float rounding (matmuls use TF32 on the GPU, as XLA's
default precision does).

Measured on one H200 (benchmarks/RESULTS.md section 10) both layouts are
slower than XLA at every batch from 1 to 4096: they cut the launches (35
instead of 86 kernels per unguided evaluation) but each kernel computes far
longer than the launches saved. They stay opt-in; XLA is the default.

Inference only: the pullback is with respect to the tokens. Differentiating
with respect to weights or the modulation (training) raises at trace time.

    model = nnx.merge(graphdef, params)
    fused.enable(model)   # before any scan: packs each backbone's weights
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

_NEG = -1e30  # logit of a padded key: exp underflows to exactly 0
_GELU_C = math.sqrt(2.0 / math.pi)


def _pow2(n: int, floor: int = 16) -> int:
    """The smallest power of two >= max(n, floor) (Triton's dot needs every tile side >= 16)."""
    return max(floor, 1 << (int(n) - 1).bit_length())


@dataclasses.dataclass(frozen=True)
class Geometry:
    """Static shape of one fused block: real sizes and their padded tiles."""

    n: int  # tokens
    width: int  # W
    heads: int
    hidden: int  # MLP width F
    eps: float  # layer-norm epsilon
    num_warps: int = 4  # Triton warps per program
    rows: int = 0  # query rows per program: 0 = a whole sample per program, else a power of two < tp

    def __post_init__(self):
        if self.rows and not (self.rows >= 16 and self.rows < self.tp and self.rows & (self.rows - 1) == 0):
            raise ValueError(f"rows must be 0 (a whole sample per program) or a power of two in [16, {self.tp // 2}] "
                             f"for {self.n} tokens (padded to {self.tp}); got {self.rows}")

    @property
    def split(self) -> bool:
        """Several programs per sample, each owning `r` query rows (the keys and values of all tokens)."""
        return self.rows != 0

    @property
    def r(self) -> int:
        return self.rows if self.split else self.tp

    @property
    def tiles(self) -> int:
        """Programs per sample: row tiles that hold a real token (rows past the last such tile are never written)."""
        return -(-self.n // self.r)

    @property
    def tp(self) -> int:
        return _pow2(self.n)

    @property
    def wp(self) -> int:
        return _pow2(self.width)

    @property
    def d(self) -> int:
        return self.width // self.heads

    @property
    def dp(self) -> int:
        return _pow2(self.d)

    @property
    def chunk(self) -> int:
        return min(128, _pow2(self.hidden))

    @property
    def n_chunks(self) -> int:
        return -(-self.hidden // self.chunk)


class BlockWeights(NamedTuple):
    """One block's weights, padded (zeros) and split per head / MLP chunk; leading dims padded to powers of 2."""

    wq: jax.Array  # [heads', Wp, dp]
    wk: jax.Array  # [heads', Wp, dp]
    wv: jax.Array  # [heads', Wp, dp]
    bq: jax.Array  # [heads', dp]
    bk: jax.Array  # [heads', dp]
    bv: jax.Array  # [heads', dp]
    wo: jax.Array  # [heads', dp, Wp]  output projection rows of head h
    bo: jax.Array  # [Wp]
    w1: jax.Array  # [chunks', Wp, C]
    b1: jax.Array  # [chunks', C]
    w2: jax.Array  # [chunks', C, Wp]
    b2: jax.Array  # [Wp]


def _pad_to(a: jax.Array, shape) -> jax.Array:
    return jnp.pad(a, [(0, s - d) for s, d in zip(shape, a.shape, strict=True)])


def pack_block(block, g: Geometry) -> BlockWeights:
    """A `models.layers.DiTBlock`'s weights in the kernels' padded layout."""
    if block.dtype != jnp.float32:
        raise ValueError(f"fused kernels compute in float32; this block's dtype is {jnp.dtype(block.dtype).name}")
    w, d, h, c = g.width, g.d, g.heads, g.chunk
    hp, cp = _pow2(h, 1), _pow2(g.n_chunks, 1)
    kqkv, bqkv = block.qkv.kernel[...], block.qkv.bias[...]

    def heads_of(s):  # qkv(x).reshape(n, 3, heads, d): column s W + h d + j
        k = kqkv[:, s * w:(s + 1) * w].reshape(w, h, d).transpose(1, 0, 2)
        b = bqkv[s * w:(s + 1) * w].reshape(h, d)
        return _pad_to(k, (hp, g.wp, g.dp)), _pad_to(b, (hp, g.dp))

    (wq, bq), (wk, bk), (wv, bv) = heads_of(0), heads_of(1), heads_of(2)
    wo = _pad_to(block.proj.kernel[...].reshape(h, d, w), (hp, g.dp, g.wp))
    f = g.n_chunks * c
    w1 = _pad_to(block.fc1.kernel[...], (g.wp, f)).reshape(g.wp, g.n_chunks, c).transpose(1, 0, 2)
    b1 = _pad_to(block.fc1.bias[...], (f,)).reshape(g.n_chunks, c)
    w2 = _pad_to(block.fc2.kernel[...], (f, g.wp)).reshape(g.n_chunks, c, g.wp)
    return BlockWeights(wq, wk, wv, bq, bk, bv, wo, _pad_to(block.proj.bias[...], (g.wp,)),
                        _pad_to(w1, (cp, g.wp, c)), _pad_to(b1, (cp, c)), _pad_to(w2, (cp, c, g.wp)),
                        _pad_to(block.fc2.bias[...], (g.wp,)))


# ----------------------------------------------------------------------------------------------------------
# Kernel bodies. Triton cannot slice register tensors, so every row of a weight or modulation is loaded
# from its ref; the loops over heads and MLP chunks are unrolled Python loops.

def _dot(a, b, trans_a=False, trans_b=False):
    return plt.dot(a, b, trans_a=trans_a, trans_b=trans_b, allow_tf32=True)


def _masks(g: Geometry):
    cols = (jax.lax.broadcasted_iota(jnp.int32, (1, g.wp), 1) < g.width).astype(jnp.float32)  # [1, Wp]
    keys = jax.lax.broadcasted_iota(jnp.int32, (1, g.tp), 1) < g.n  # [1, Tp]
    return cols, keys


def _real_rows(x, first: int | jax.Array, g: Geometry):
    """x [..., R, Wp] holding token rows first.. first+R-1, its padded rows (>= n) set to 0: whatever a padded
    row holds (a row tile past the last real token is never written, so it may hold anything, NaN included)
    then reaches no real output, not even as 0 * NaN through the attention matmuls."""
    row = first + jax.lax.broadcasted_iota(jnp.int32, (x.shape[-2], 1), 0)
    return jnp.where(row < g.n, x, 0.0)


def _norm(x, cols, g: Geometry):
    """Layer norm over the W real columns: (x_hat [..., Wp], 1 / sigma [..., 1]); padded columns of x_hat are 0."""
    ax = x.ndim - 1
    mean = jnp.sum(x, axis=ax)[..., None] / g.width
    xc = (x - mean) * cols
    rstd = jax.lax.rsqrt(jnp.sum(xc * xc, axis=ax)[..., None] / g.width + g.eps)
    return xc * rstd, rstd


def _norm_pullback(gn, x_hat, rstd, cols, g: Geometry):
    """d/dx of layer norm applied to the cotangent gn of x_hat: rstd (gn - <gn> - x_hat <gn x_hat>)."""
    ax = gn.ndim - 1
    m1 = jnp.sum(gn, axis=ax)[..., None] / g.width
    m2 = jnp.sum(gn * x_hat, axis=ax)[..., None] / g.width
    return (gn - m1 - x_hat * m2) * rstd * cols


def _row(ref, i):
    return ref[i, :][None, :]


def _gelu(u):
    return 0.5 * u * (1.0 + jnp.tanh(_GELU_C * (u + 0.044715 * u * u * u)))


def _gelu_prime(u):
    th = jnp.tanh(_GELU_C * (u + 0.044715 * u * u * u))
    return 0.5 * (1.0 + th) + 0.5 * u * (1.0 - th * th) * _GELU_C * (1.0 + 3 * 0.044715 * u * u)


def _head(hq, hkv, w, h, keys, g: Geometry):
    """Head h: q [R, dp] of the query rows hq [R, Wp], k, v [Tp, dp] of every token's hkv [Tp, Wp], and the
    attention probabilities p [R, Tp] (padded keys get p = 0)."""
    q = _dot(hq, w.wq[h, :, :]) + _row(w.bq, h)
    k = _dot(hkv, w.wk[h, :, :]) + _row(w.bk, h)
    v = _dot(hkv, w.wv[h, :, :]) + _row(w.bv, h)
    s = jnp.where(keys, _dot(q, k, trans_b=True) * (1.0 / math.sqrt(g.d)), _NEG)
    e = jnp.exp(s - jnp.max(s, axis=1)[:, None])
    return q, k, v, e / jnp.sum(e, axis=1)[:, None]


def _modulated_norm(x, mod, shift: int, cols, g: Geometry):
    """adaLN: (x_hat, rstd, x_hat (1 + mod[shift + 1]) + mod[shift])."""
    x_hat, rstd = _norm(x, cols, g)
    return x_hat, rstd, x_hat * (1.0 + _row(mod, shift + 1)) + _row(mod, shift)


def _attention_half(x, xr, mod, w, cols, keys, g: Geometry):
    """The first residual branch for this program's query rows xr [R, Wp] (x [Tp, Wp] is every token, for the
    keys and values; xr is x when the program holds the whole sample):
    (x_hat1, rstd1, h1 of the rows, hkv = h1 of every token, x2 = xr + g1 * attn(h1))."""
    x_hat1, rstd1, h1 = _modulated_norm(xr, mod, 0, cols, g)
    hkv = h1 if xr is x else _modulated_norm(x, mod, 0, cols, g)[2]
    a = jnp.zeros((g.r, g.wp), jnp.float32)
    for h in range(g.heads):
        _, _, v, p = _head(h1, hkv, w, h, keys, g)
        a += _dot(_dot(p, v), w.wo[h, :, :])
    a += w.bo[...][None, :]
    return x_hat1, rstd1, h1, hkv, xr + _row(mod, 2) * a


def _streams(x_ref, xr_ref, g: Geometry):
    """(every token [Tp, Wp], this program's query rows [R, Wp]), padded rows zeroed."""
    x = _real_rows(x_ref[...], 0, g)
    if xr_ref is None:
        return x, x
    return x, _real_rows(xr_ref[...], pl.program_id(1) * g.r, g)


def _forward_kernel(*refs, g: Geometry):
    if g.split:
        x_ref, xr_ref, mod_ref, *refs = refs
    else:
        (x_ref, mod_ref, *refs), xr_ref = refs, None
    *wrefs, y_ref = refs
    w = BlockWeights(*wrefs)
    cols, keys = _masks(g)
    x, xr = _streams(x_ref, xr_ref, g)
    *_, x2 = _attention_half(x, xr, mod_ref, w, cols, keys, g)
    _, _, h2 = _modulated_norm(x2, mod_ref, 3, cols, g)
    m = jnp.zeros((g.r, g.wp), jnp.float32)
    for j in range(g.n_chunks):
        m += _dot(_gelu(_dot(h2, w.w1[j, :, :]) + _row(w.b1, j)), w.w2[j, :, :])
    y_ref[...] = x2 + _row(mod_ref, 5) * (m + w.b2[...][None, :])


def _pullback_kernel(*refs, g: Geometry):
    """gx = (dy/dx)^T gy for this program's rows, the forward pass recomputed on the way.

    A whole sample per program: writes gx. Row tiles (g.split): the keys and values of every token depend on
    every row tile's queries, so the program writes its rows' gx2 (the cotangent of x2 pulled through the MLP
    branch plus gy), gh1 (of h1 through the queries) and its share of every token's gh1 through the keys and
    values [Tp, Wp]; `_rows_epilogue` sums the shares and pulls gh1 through the first layer norm.
    """
    if g.split:
        x_ref, xr_ref, gy_ref, mod_ref, *refs = refs
        *wrefs, gx2_ref, gh1_ref, gkv_ref = refs
        first = pl.program_id(1) * g.r
    else:
        (x_ref, gy_ref, mod_ref, *refs), xr_ref, first = refs, None, 0
        *wrefs, gx_ref = refs
    w = BlockWeights(*wrefs)
    cols, keys = _masks(g)
    x, xr = _streams(x_ref, xr_ref, g)
    x_hat1, rstd1, h1, hkv, x2 = _attention_half(x, xr, mod_ref, w, cols, keys, g)
    x_hat2, rstd2, h2 = _modulated_norm(x2, mod_ref, 3, cols, g)
    gy = _real_rows(gy_ref[...], first, g)  # a padded row's output is discarded: its cotangent is 0
    # y = x2 + g2 * mlp(h2): through the MLP, chunk by chunk.
    gm = gy * _row(mod_ref, 5)
    gh2 = jnp.zeros((g.r, g.wp), jnp.float32)
    for j in range(g.n_chunks):
        u = _dot(h2, w.w1[j, :, :]) + _row(w.b1, j)
        gu = _dot(gm, w.w2[j, :, :], trans_b=True) * _gelu_prime(u)
        gh2 += _dot(gu, w.w1[j, :, :], trans_b=True)
    gx2 = gy + _norm_pullback(gh2 * (1.0 + _row(mod_ref, 4)), x_hat2, rstd2, cols, g)
    # x2 = x + g1 * attn(h1): through the attention, head by head.
    ga = gx2 * _row(mod_ref, 2)
    gh1 = jnp.zeros((g.r, g.wp), jnp.float32)
    gkv = jnp.zeros((g.tp, g.wp), jnp.float32)  # every token's gh1 through keys and values (row tiles only)
    for h in range(g.heads):
        q, k, v, p = _head(h1, hkv, w, h, keys, g)
        go = _dot(ga, w.wo[h, :, :], trans_b=True)  # [R, dp]
        gp = _dot(go, v, trans_b=True)  # [R, Tp]
        gv = _dot(p, go, trans_a=True)  # [Tp, dp]
        gs = p * (gp - jnp.sum(gp * p, axis=1)[:, None]) * (1.0 / math.sqrt(g.d))  # softmax pullback
        gq = _dot(gs, k)
        gk = _dot(gs, q, trans_a=True)
        through_kv = _dot(gk, w.wk[h, :, :], trans_b=True) + _dot(gv, w.wv[h, :, :], trans_b=True)
        gh1 += _dot(gq, w.wq[h, :, :], trans_b=True)
        if g.split:
            gkv += through_kv
        else:
            gh1 += through_kv
    if g.split:
        gx2_ref[...], gh1_ref[...], gkv_ref[...] = gx2, gh1, gkv
    else:
        gx_ref[...] = gx2 + _norm_pullback(gh1 * (1.0 + _row(mod_ref, 1)), x_hat1, rstd1, cols, g)


def _rows_epilogue(g: Geometry, x, mod, gx2, gh1, gkv):
    """Row tiles: gx = gx2 + (first layer norm)^T ((gh1 + sum of the tiles' gkv) (1 + scale1)), in XLA (one
    fusion). x, gx2, gh1 [B, Tp, Wp] (rows past the last tile unwritten), gkv [B, tiles, Tp, Wp]."""
    cols, _ = _masks(g)
    x_hat1, rstd1 = _norm(_real_rows(x, 0, g), cols, g)
    gh = (gh1 + jnp.sum(gkv, axis=1)) * (1.0 + mod[:, 1:2, :])
    return _real_rows(gx2 + _norm_pullback(gh, x_hat1, rstd1, cols, g), 0, g)


# ----------------------------------------------------------------------------------------------------------

def _on_gpu() -> bool:
    """Compile for Triton (else interpret); read when a kernel is traced."""
    return jax.default_backend() == "gpu"


def _call(kernel, g: Geometry, x, rows, mod, w: BlockWeights, outs):
    """Run `kernel` over a grid of (sample, row tile): x [B, Tp, Wp] whole per program (when row tiles
    split the sample it also comes first as the rows of the program's tile), then the row-tiled `rows`
    arrays; `outs` names each output "rows" ([B, Tp, Wp] by row tile) or "tiles" ([B, tiles, Tp, Wp])."""
    b = x.shape[0]
    whole_x = pl.BlockSpec((None, g.tp, g.wp), lambda i, t: (i, 0, 0))
    tile = pl.BlockSpec((None, g.r, g.wp), lambda i, t: (i, t, 0))
    per_tile = pl.BlockSpec((None, None, g.tp, g.wp), lambda i, t: (i, t, 0, 0))
    whole = [pl.BlockSpec(a.shape, lambda i, t, nd=a.ndim: (0,) * nd) for a in w]
    streams = (x, x, *rows) if g.split else (x, *rows)
    specs = [whole_x] + [tile] * (len(streams) - 1)
    shapes = {"rows": (b, g.tp, g.wp), "tiles": (b, g.tiles, g.tp, g.wp)}
    on_gpu = _on_gpu()
    out = pl.pallas_call(
        functools.partial(kernel, g=g),
        out_shape=tuple(jax.ShapeDtypeStruct(shapes[o], jnp.float32) for o in outs),
        grid=(b, g.tiles),
        in_specs=specs + [pl.BlockSpec((None, 8, g.wp), lambda i, t: (i, 0, 0))] + whole,
        out_specs=tuple(tile if o == "rows" else per_tile for o in outs),
        interpret=not on_gpu,
        compiler_params=plt.CompilerParams(num_warps=g.num_warps, num_stages=1) if on_gpu else None,
        name=kernel.__name__.strip("_"),
    )(*streams, mod, *w)
    return out if len(outs) > 1 else out[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def block(g: Geometry, x: jax.Array, mod: jax.Array, w: BlockWeights) -> jax.Array:
    """One fused DiT block: x [B, Tp, Wp] (padded columns zero; padded rows are read as zeros, so any value
    there is ignored), mod [B, 8, Wp] -> [B, Tp, Wp].

    `mod` rows 0-5 are the block's adaLN (shift1, scale1, gate1, shift2, scale2, gate2), padded with zeros.
    With row tiles (`g.rows`) the output's rows past the last tile that holds a real token are not written.
    """
    return _call(_forward_kernel, g, x, (), mod, w, ("rows",))


def _block_fwd(g, x, mod, w):
    if mod.perturbed or any(leaf.perturbed for leaf in w):
        raise ValueError("models.fused.block: only the tokens x may be differentiated (the fused kernels are "
                         "for inference); got a derivative with respect to the modulation or the weights. "
                         "Train with the unfused model.")
    w = BlockWeights(*(leaf.value for leaf in w))
    return _call(_forward_kernel, g, x.value, (), mod.value, w, ("rows",)), (x.value, mod.value, w)


def _block_bwd(g, res, gy):
    x, mod, w = res
    if isinstance(gy, jax.custom_derivatives.SymbolicZero):
        return jnp.zeros_like(x), None, None
    if not g.split:
        return _call(_pullback_kernel, g, x, (gy,), mod, w, ("rows",)), None, None
    parts = _call(_pullback_kernel, g, x, (gy,), mod, w, ("rows", "rows", "tiles"))
    return _rows_epilogue(g, x, mod, *parts), None, None


block.defvjp(_block_fwd, _block_bwd, symbolic_zeros=True)


# ----------------------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Packed:
    """A backbone's fused form: the geometry and each block's packed weights (set by `enable`)."""

    geometry: Geometry
    blocks: tuple  # of BlockWeights


def pack(backbone, num_warps: int = 4, rows: int = 0) -> Packed:
    """A `models.layers.Backbone`'s blocks in the kernels' layout.

    `num_warps`: Triton warps per program. `rows`: 0 runs one program per sample; a power of two R >= 16
    splits each sample into row tiles of R query rows, one program each (every program recomputes the keys
    and values of all tokens): more programs to spread a small batch over the GPU's multiprocessors, and
    ceil(n / R) R rows of queries and MLP instead of the power of two above n. R is an upper bound: a
    backbone whose padded tokens fit in one tile (the stage-wise models' 10-token state backbone at R = 16)
    runs one program per sample.
    """
    if rows and (rows < 16 or rows & (rows - 1)):
        raise ValueError(f"rows must be 0 (a whole sample per program) or a power of two >= 16; got {rows}")
    if num_warps not in (1, 2, 4, 8, 16):
        raise ValueError(f"num_warps must be a power of two in [1, 16]; got {num_warps}")
    blk = backbone.blocks[0]
    width = blk.qkv.kernel.shape[0]
    n = backbone.pos.shape[0]
    g = Geometry(n=n, width=width, heads=blk.heads, hidden=blk.fc1.kernel.shape[1], eps=float(blk.norm1.epsilon),
                 num_warps=num_warps, rows=rows if rows < _pow2(n) else 0)
    return Packed(g, tuple(pack_block(b, g) for b in backbone.blocks))


def run_blocks(packed: Packed, x: jax.Array, mods) -> jax.Array:
    """x [..., n, W] through every block with its modulation [..., 6 W]: what the unfused loop of blocks computes."""
    g = packed.geometry
    lead = x.shape[:-2]
    b = math.prod(lead)
    xp = _pad_to(x.reshape(b, g.n, g.width), (b, g.tp, g.wp))
    for w, m in zip(packed.blocks, mods, strict=True):
        mp = _pad_to(jnp.broadcast_to(m, lead + m.shape[-1:]).reshape(b, 6, g.width), (b, 8, g.wp))
        xp = block(g, xp, mp, w)
    return xp[:, :g.n, :g.width].reshape(*lead, g.n, g.width)


def enable(model, num_warps: int = 4, rows: int = 0) -> None:
    """Switch every backbone of a merged model to the fused kernels (call outside the solver scan).

    The padded weights are computed here, once; a later `nnx.split` of the model is not supported.
    """
    from models import wam

    for bb in wam.backbones(model):
        bb.fused = pack(bb, num_warps, rows)
