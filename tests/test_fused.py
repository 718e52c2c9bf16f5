"""The fused Pallas blocks (models.fused) against the unfused model: values, pullbacks, guidance, guards.

On the CPU the kernels run in Pallas' interpreter, so these check the kernels'
arithmetic, padding and custom VJP; `test_kernels_lower_to_triton` checks that
both kernels lower to Triton IR for CUDA (what runs on the GPU), without one.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from fbfm_jax import guidance, masks
from fbfm_jax.masks import JointChunk
from fbfm_jax.rollout import Condition
from models import fused, layers, wam
from models.config import WAMConfig
from models.normalize import Normalizer
from models.policy import policy

# Every axis padded: n 10 -> 16 tokens, width 40 -> 64, head size 10 -> 16, MLP 160 = 2 chunks of 128.
N, WIDTH, HEADS = 10, 40, 4


def _random(tree, seed, scale):
    leaves, treedef = jax.tree.flatten(tree)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(leaves))
    return treedef.unflatten([scale * jax.random.normal(k, l.shape, jnp.float32)
                              for k, l in zip(keys, leaves, strict=True)])


@pytest.fixture(scope="module")
def block_case():
    blk = layers.DiTBlock(WIDTH, HEADS, 4.0, rngs=nnx.Rngs(0))
    graphdef, params = nnx.split(blk, nnx.Param)
    params = _random(params, 1, 0.15)
    k = jax.random.split(jax.random.PRNGKey(2), 3)
    x = jax.random.normal(k[0], (2, N, WIDTH))
    mod = 0.5 * jax.random.normal(k[1], (2, 6 * WIDTH))
    gy = jax.random.normal(k[2], (2, N, WIDTH))
    return graphdef, params, x, mod, gy


def _fused_fn(graphdef, params, mod):
    blk = nnx.merge(graphdef, params)
    g = fused.Geometry(N, WIDTH, HEADS, blk.fc1.kernel.shape[1], float(blk.norm1.epsilon))
    packed = fused.Packed(g, (fused.pack_block(blk, g),))
    return lambda x: fused.run_blocks(packed, x, [mod])


def test_geometry_pads_every_axis_to_triton_tiles():
    g = fused.Geometry(N, WIDTH, HEADS, 160, 1e-6)
    assert (g.tp, g.wp, g.d, g.dp, g.chunk, g.n_chunks) == (16, 64, 10, 16, 128, 2)
    assert fused.Geometry(34, 96, 4, 384, 1e-6).tp == 64  # the shipped joint models: 34 tokens


def test_block_forward_and_pullback_match_the_unfused_block(block_case):
    graphdef, params, x, mod, gy = block_case
    blk = nnx.merge(graphdef, params)
    y_ref, vjp_ref = jax.vjp(lambda x: blk(x, None, mod), x)
    y, vjp = jax.vjp(_fused_fn(graphdef, params, mod), x)
    (gx_ref,), (gx,) = vjp_ref(gy), vjp(gy)
    scale_y, scale_g = float(jnp.max(jnp.abs(y_ref))), float(jnp.max(jnp.abs(gx_ref)))
    assert scale_g > 1.0  # the case is not degenerate: the pullback is far from zero
    np.testing.assert_allclose(y, y_ref, atol=2e-6 * scale_y, rtol=0)
    np.testing.assert_allclose(gx, gx_ref, atol=2e-6 * scale_g, rtol=0)
    # Not the identity: the block changes its input and the pullback is not gy itself.
    assert float(jnp.max(jnp.abs(y - x))) > 0.1 and float(jnp.max(jnp.abs(gx - gy))) > 0.1


def test_pullback_matches_jacrev_of_the_unfused_block(block_case):
    graphdef, params, x, mod, _ = block_case
    blk = nnx.merge(graphdef, params)
    x1, mod1 = x[:1], mod[:1]
    jac = jax.jacrev(lambda x: blk(x, None, mod1))(x1)  # [1, N, W, 1, N, W]
    f = _fused_fn(graphdef, params, mod1)
    _, vjp = jax.vjp(f, x1)
    basis = jnp.zeros((1, N, WIDTH)).at[0, 3, 7].set(1.0)  # one output coordinate's row of the Jacobian
    np.testing.assert_allclose(vjp(basis)[0], jac[0, 3, 7], atol=2e-6 * float(jnp.max(jnp.abs(jac))), rtol=0)


def test_padded_rows_and_columns_do_not_leak(block_case):
    """Attention spans exactly the real tokens; padded columns stay zero through the kernels."""
    graphdef, params, x, mod, gy = block_case
    f = _fused_fn(graphdef, params, mod)
    y = f(x)
    y2 = f(x.at[:, -1].add(jnp.linspace(-1.0, 1.0, WIDTH)))  # the last real token (not a constant shift:
    assert float(jnp.min(jnp.max(jnp.abs(y2 - y)[:, :-1], axis=-1))) > 1e-3  # layer norm would remove that)
    # The kernel's own padded output: padded columns stay exactly zero, block after block.
    blk = nnx.merge(graphdef, params)
    g = fused.Geometry(N, WIDTH, HEADS, blk.fc1.kernel.shape[1], float(blk.norm1.epsilon))
    w = fused.pack_block(blk, g)
    xp = jnp.pad(x, ((0, 0), (0, g.tp - N), (0, g.wp - WIDTH)))
    mp = jnp.pad(mod.reshape(2, 6, WIDTH), ((0, 0), (0, 2), (0, g.wp - WIDTH)))
    yp = fused.block(g, fused.block(g, xp, mp, w), mp, w)
    assert float(jnp.max(jnp.abs(yp[:, :, WIDTH:]))) == 0.0


def _tiny_joint(horizon=8):
    cfg = WAMConfig(arch="joint", d_z=4, d_a=2, d_c=2, horizon=horizon, state_stride=4, n_hist=2, width=WIDTH,
                    depth=2, heads=HEADS)
    graphdef, params = nnx.split(wam.build(cfg), nnx.Param)
    return cfg, graphdef, _random(params, 3, 0.15)


@pytest.mark.parametrize("kernels, horizon", [("pallas", 8), ("pallas_rows16", 16)])  # 13 / 23 tokens
def test_guided_velocity_of_the_fused_policy_matches_the_unfused_one(kernels, horizon):
    """eq. fbfm-guided-field through the joint model: fused and XLA blocks give the same v and X_hat^1."""
    cfg, graphdef, params = _tiny_joint(horizon)
    k = jax.random.split(jax.random.PRNGKey(4), 4)
    x = JointChunk(jax.random.normal(k[0], (3, cfg.n_slots, cfg.d_z)),
                   jax.random.normal(k[1], (3, cfg.horizon, cfg.d_a)))
    cond = Condition(jax.random.normal(k[2], (3, cfg.n_hist, cfg.d_z)), jax.random.normal(k[3], (3, cfg.d_c)))
    z, a, c = jnp.zeros(cfg.d_z), jnp.zeros(cfg.d_a), jnp.zeros(cfg.d_c)
    norm = Normalizer(z - 1, z + 1, a - 1, a + 1, c - 1, c + 1)
    target = JointChunk(jnp.ones_like(x.z), jnp.zeros_like(x.a))
    state_mask = jnp.array([1.0] + [0.0] * (cfg.n_slots - 1))  # the first slot observed
    weight = masks.joint_weights(state_mask, masks.prefix_weights(3, 3, cfg.horizon, "exp"), cfg.d_z, cfg.d_a)

    @jax.jit
    def guided(params, kernels):
        p = policy(graphdef, params, norm, kernels)
        return guidance.guided_velocity(lambda x_, t_: p.field(x_, t_, cond), x, 0.5,
                                        target, weight, precond=JointChunk(0.5, 1.0), beta=10.0)

    ref = jax.jit(lambda p: guided.__wrapped__(p, "xla"))(params)
    out = jax.jit(lambda p: guided.__wrapped__(p, kernels))(params)
    for r, o in zip(jax.tree.leaves(ref), jax.tree.leaves(out), strict=True):
        scale = float(jnp.max(jnp.abs(r)))
        np.testing.assert_allclose(o, r, atol=1e-5 * max(scale, 1.0), rtol=0)
    # The guidance term is active: guided and native velocities differ by far more than the tolerance.
    v_native = policy(graphdef, params, norm).field(x, 0.5, cond)
    assert float(jnp.max(jnp.abs(ref[0].a - v_native.a))) > 1e-2


def test_vmap_over_the_fused_field_equals_the_batched_call():
    cfg, graphdef, params = _tiny_joint()
    model = nnx.merge(graphdef, params)
    fused.enable(model)
    k = jax.random.split(jax.random.PRNGKey(5), 4)
    z, a = jax.random.normal(k[0], (2, cfg.n_slots, cfg.d_z)), jax.random.normal(k[1], (2, cfg.horizon, cfg.d_a))
    h, c = jax.random.normal(k[2], (2, cfg.n_hist, cfg.d_z)), jax.random.normal(k[3], (2, cfg.d_c))
    tau = jnp.array([0.1, 0.6])
    batched = model(z, a, tau, h, c)
    mapped = jax.vmap(model)(z, a, tau, h, c)
    for b, m in zip(batched, mapped, strict=True):
        np.testing.assert_allclose(m, b, atol=1e-6, rtol=0)


def test_differentiating_the_weights_raises_at_trace_time(block_case):
    graphdef, params, x, mod, _ = block_case

    def loss(params):
        return _fused_fn(graphdef, params, mod)(x).sum()

    with pytest.raises(ValueError, match="only the tokens x may be differentiated"):
        jax.grad(loss)(params)
    with pytest.raises(ValueError, match="only the tokens x may be differentiated"):
        jax.grad(lambda m: _fused_fn(graphdef, params, m)(x).sum())(mod)


def test_bad_kernels_and_dtype_are_rejected():
    cfg, graphdef, params = _tiny_joint()
    z = jnp.zeros(cfg.d_z)
    norm = Normalizer(z - 1, z + 1, jnp.zeros(2) - 1, jnp.ones(2), jnp.zeros(2) - 1, jnp.ones(2))
    with pytest.raises(ValueError, match="kernels must be one of"):
        policy(graphdef, params, norm, "triton")
    bf16 = wam.build(WAMConfig(**{**cfg.to_dict(), "dtype": "bfloat16"}))
    with pytest.raises(ValueError, match="fused kernels compute in float32"):
        fused.enable(bf16)


def _cuda_module(blocks_fn, x, gy, monkeypatch) -> str:
    """The StableHLO module of forward + pullback through `blocks_fn` as exported for CUDA (kernels for Triton)."""
    from jax import export

    monkeypatch.setattr(fused, "_on_gpu", lambda: True)

    def f(x, gy):
        y, vjp = jax.vjp(blocks_fn, x)
        return y, vjp(gy)[0]

    exp = export.export(jax.jit(f), platforms=["cuda"],
                        disabled_checks=[export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")])(x, gy)
    return exp.mlir_module()


def test_kernels_lower_to_triton(block_case, monkeypatch):
    """Both kernels (forward and pullback) lower to Triton IR for CUDA: tile shapes, dots, loads are legal."""
    graphdef, params, x, mod, gy = block_case
    text = _cuda_module(_fused_fn(graphdef, params, mod), x, gy, monkeypatch)
    assert text.count("__gpu$xla.gpu.triton") == 2
    assert 'name = "forward_kernel"' in text and 'name = "pullback_kernel"' in text


def test_guided_field_runs_two_kernels_per_block():
    """One forward and one pullback kernel per block in the guided field's program; no other Pallas calls."""
    cfg, graphdef, params = _tiny_joint()
    x = JointChunk(jnp.zeros((1, cfg.n_slots, cfg.d_z)), jnp.zeros((1, cfg.horizon, cfg.d_a)))
    cond = Condition(jnp.zeros((1, cfg.n_hist, cfg.d_z)), jnp.zeros((1, cfg.d_c)))
    z, a, c = jnp.zeros(cfg.d_z), jnp.zeros(cfg.d_a), jnp.zeros(cfg.d_c)
    norm = Normalizer(z - 1, z + 1, a - 1, a + 1, c - 1, c + 1)
    weight = masks.joint_weights(jnp.ones(cfg.n_slots), jnp.ones(cfg.horizon), cfg.d_z, cfg.d_a)

    def guided(params):
        p = policy(graphdef, params, norm, "pallas")
        return guidance.guided_velocity(lambda x_, t_: p.field(x_, t_, cond), x, 0.5, x, weight)

    names = []

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "pallas_call":
                names.append(str(eqn.params.get("name") or eqn.params.get("name_and_src_info")).split()[0])
            for v in eqn.params.values():
                for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                    inner = getattr(sub, "jaxpr", sub)  # ClosedJaxpr -> Jaxpr
                    if hasattr(inner, "eqns"):
                        walk(inner)

    walk(jax.make_jaxpr(guided)(params).jaxpr)
    assert sorted(names) == sorted(["forward_kernel"] * cfg.depth + ["pullback_kernel"] * cfg.depth), names


# Row tiles (Geometry.rows): 34 tokens as the shipped joint models have, padded to 64; tiles of 16 rows make
# 3 programs per sample, so rows 48-63 of every output are never written.
N_SPLIT = 34


@pytest.fixture(scope="module")
def split_case():
    blk = layers.DiTBlock(WIDTH, HEADS, 4.0, rngs=nnx.Rngs(6))
    graphdef, params = nnx.split(blk, nnx.Param)
    blk = nnx.merge(graphdef, _random(params, 7, 0.15))
    k = jax.random.split(jax.random.PRNGKey(8), 3)
    x = jax.random.normal(k[0], (2, N_SPLIT, WIDTH))
    mod = 0.5 * jax.random.normal(k[1], (2, 6 * WIDTH))
    gy = jax.random.normal(k[2], (2, N_SPLIT, WIDTH))
    return blk, x, mod, gy


def _split_geometry(blk, rows):
    return fused.Geometry(N_SPLIT, WIDTH, HEADS, blk.fc1.kernel.shape[1], float(blk.norm1.epsilon), rows=rows)


def test_row_tiles_are_validated_and_cover_the_real_tokens():
    for rows, tiles in ((0, 1), (16, 3), (32, 2)):
        g = fused.Geometry(N_SPLIT, WIDTH, HEADS, 160, 1e-6, rows=rows)
        assert (g.r, g.tiles) == ((64 if rows == 0 else rows), tiles)
    for bad in (8, 24, 64, 128):
        with pytest.raises(ValueError, match=r"rows must be 0 .* power of two in \[16, 32\] for 34 tokens"):
            fused.Geometry(N_SPLIT, WIDTH, HEADS, 160, 1e-6, rows=bad)
    with pytest.raises(ValueError, match=r"rows must be 0"):  # 10 tokens pad to 16: no tile smaller than that
        fused.Geometry(N, WIDTH, HEADS, 160, 1e-6, rows=16)
    # pack() reads rows as an upper bound: a backbone whose tokens fit one tile (13 -> 16 here, as the
    # stage-wise models' 10-token state backbone) runs a whole sample per program; 23 -> 32 splits in two.
    for horizon, rows in ((8, 0), (16, 16)):
        _, graphdef, params = _tiny_joint(horizon)
        assert fused.pack(nnx.merge(graphdef, params).backbone, rows=16).geometry.rows == rows
    with pytest.raises(ValueError, match=r"rows must be 0 \(a whole sample per program\) or a power of two >= 16"):
        fused.pack(nnx.merge(graphdef, params).backbone, rows=24)


@pytest.mark.parametrize("rows", [16, 32])
def test_row_tiles_match_the_unfused_block(split_case, rows):
    """Forward and pullback of the row-tiled kernels (the keys' cotangent summed over tiles) equal XLA's block."""
    blk, x, mod, gy = split_case
    y_ref, vjp_ref = jax.vjp(lambda x: blk(x, None, mod), x)
    gx_ref = vjp_ref(gy)[0]
    g = _split_geometry(blk, rows)
    packed = fused.Packed(g, (fused.pack_block(blk, g),))
    y, vjp = jax.vjp(lambda x: fused.run_blocks(packed, x, [mod]), x)
    gx = vjp(gy)[0]
    scale_y, scale_g = float(jnp.max(jnp.abs(y_ref))), float(jnp.max(jnp.abs(gx_ref)))
    assert scale_g > 1.0
    np.testing.assert_allclose(y, y_ref, atol=2e-6 * scale_y, rtol=0)
    np.testing.assert_allclose(gx, gx_ref, atol=2e-6 * scale_g, rtol=0)
    # Every tile's keys reach every query: the cotangent of the first token moves when only the last
    # token's output is pulled back (they sit in different tiles).
    last = jnp.zeros_like(gy).at[:, -1].set(gy[:, -1])
    assert float(jnp.min(jnp.max(jnp.abs(vjp(last)[0][:, 0]), axis=-1))) > 1e-3


@pytest.mark.parametrize("rows", [0, 16])
def test_padded_rows_may_hold_anything(split_case, rows):
    """NaN in every padded row of the input and of the cotangent changes no real row: the kernels read padded
    rows as zeros (with row tiles, rows past the last tile are never written, so they can hold anything)."""
    blk, x, mod, gy = split_case
    g = _split_geometry(blk, rows)
    w = fused.pack_block(blk, g)
    pad = ((0, 0), (0, g.tp - N_SPLIT), (0, g.wp - WIDTH))
    xp, gp = jnp.pad(x, pad), jnp.pad(gy, pad)
    mp = jnp.pad(mod.reshape(2, 6, WIDTH), ((0, 0), (0, 2), (0, g.wp - WIDTH)))
    nan = lambda a: a.at[:, N_SPLIT:, :WIDTH].set(jnp.nan)  # noqa: E731
    f = lambda z: fused.block(g, z, mp, w)  # noqa: E731
    (y0, v0), (y1, v1) = jax.vjp(f, xp), jax.vjp(f, nan(xp))
    assert bool(jnp.array_equal(y0[:, :N_SPLIT], y1[:, :N_SPLIT]))
    g0, g1 = v0(gp)[0], v1(nan(gp))[0]
    assert bool(jnp.array_equal(g0[:, :N_SPLIT], g1[:, :N_SPLIT])) and bool(jnp.all(jnp.isfinite(g1[:, :N_SPLIT])))
    assert float(jnp.max(jnp.abs(g1[:, N_SPLIT:]))) == 0.0  # the cotangent of a discarded row is 0


def test_row_tiled_kernels_lower_to_triton(split_case, monkeypatch):
    """The row-tiled forward and pullback lower to Triton IR for CUDA; the pullback has three outputs (gx2 and
    gh1 by row tile, every tile's key/value share [B, tiles, Tp, Wp]), and the tiles' sum stays in XLA."""
    blk, x, mod, gy = split_case
    g = _split_geometry(blk, 16)
    packed = fused.Packed(g, (fused.pack_block(blk, g),))
    text = _cuda_module(lambda x: fused.run_blocks(packed, x, [mod]), x, gy, monkeypatch)
    assert text.count("__gpu$xla.gpu.triton") == 2
    assert 'name = "forward_kernel"' in text and 'name = "pullback_kernel"' in text
    calls = {("forward" if 'name = "forward_kernel"' in line else "pullback"): line
             for line in text.splitlines() if "stablehlo.custom_call @__gpu$xla.gpu.triton" in line}
    assert len(calls) == 2
    rows, tiles = f"tensor<2x{g.tp}x{g.wp}xf32>", f"tensor<2x{g.tiles}x{g.tp}x{g.wp}xf32>"
    assert (g.tp, g.wp, g.tiles) == (64, 64, 3)
    assert re.search(rf"-> {rows} loc", calls["forward"])  # one output: y
    assert re.search(rf"-> \({rows}, {rows}, {tiles}\) loc", calls["pullback"])
    out = re.match(r"\s*%(\w+):3 = ", calls["pullback"]).group(1)
    # The shares of the third output are summed over the tile axis by an XLA reduction, outside any kernel.
    assert re.search(rf"stablehlo\.reduce\(%{out}#2 init: %\w+\) applies stablehlo\.add across dimensions = \[1\] : "
                     rf"\({re.escape(tiles)}, tensor<f32>\) -> {re.escape(rows)}", text)
