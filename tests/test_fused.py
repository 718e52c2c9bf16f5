"""The fused Pallas blocks (models.fused) against the unfused model: values, pullbacks, guidance, guards.

On the CPU the kernels run in Pallas' interpreter, so these check the kernels'
arithmetic, padding and custom VJP; `test_kernels_lower_to_triton` checks that
both kernels lower to Triton IR for CUDA (what runs on the GPU), without one.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from fbfm_jax import guidance, masks
from fbfm_jax.masks import JointChunk
from models import fused, layers, wam
from models.config import WAMConfig
from models.normalize import Normalizer
from models.policy import policy
from fbfm_jax.rollout import Condition

# Every axis padded: n 10 -> 16 tokens, width 40 -> 64, head size 10 -> 16, MLP 160 = 2 chunks of 128.
N, WIDTH, HEADS = 10, 40, 4


def _random(tree, seed, scale):
    leaves, treedef = jax.tree.flatten(tree)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(leaves))
    return treedef.unflatten([scale * jax.random.normal(k, l.shape, jnp.float32) for k, l in zip(keys, leaves)])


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


def _tiny_joint():
    cfg = WAMConfig(arch="joint", d_z=4, d_a=2, d_c=2, horizon=8, state_stride=4, n_hist=2, width=WIDTH,
                    depth=2, heads=HEADS)
    graphdef, params = nnx.split(wam.build(cfg), nnx.Param)
    return cfg, graphdef, _random(params, 3, 0.15)


def test_guided_velocity_of_the_fused_policy_matches_the_unfused_one():
    """eq. fbfm-guided-field through the joint model: fused and XLA blocks give the same v and X_hat^1."""
    cfg, graphdef, params = _tiny_joint()
    k = jax.random.split(jax.random.PRNGKey(4), 4)
    x = JointChunk(jax.random.normal(k[0], (3, cfg.n_slots, cfg.d_z)), jax.random.normal(k[1], (3, cfg.horizon, cfg.d_a)))
    cond = Condition(jax.random.normal(k[2], (3, cfg.n_hist, cfg.d_z)), jax.random.normal(k[3], (3, cfg.d_c)))
    z, a, c = jnp.zeros(cfg.d_z), jnp.zeros(cfg.d_a), jnp.zeros(cfg.d_c)
    norm = Normalizer(z - 1, z + 1, a - 1, a + 1, c - 1, c + 1)
    target = JointChunk(jnp.ones_like(x.z), jnp.zeros_like(x.a))
    weight = masks.joint_weights(jnp.array([1.0, 0.0]), masks.prefix_weights(3, 3, cfg.horizon, "exp"),
                                 cfg.d_z, cfg.d_a)

    @jax.jit
    def guided(params, kernels):
        p = policy(graphdef, params, norm, kernels)
        return guidance.guided_velocity(lambda x_, t_: p.field(x_, t_, cond), x, 0.5,
                                        target, weight, precond=JointChunk(0.5, 1.0), beta=10.0)

    ref = jax.jit(lambda p: guided.__wrapped__(p, "xla"))(params)
    out = jax.jit(lambda p: guided.__wrapped__(p, "pallas"))(params)
    for r, o in zip(jax.tree.leaves(ref), jax.tree.leaves(out)):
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
    for b, m in zip(batched, mapped):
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


def test_kernels_lower_to_triton(block_case, monkeypatch):
    """Both kernels (forward and pullback) lower to Triton IR for CUDA: tile shapes, dots, loads are legal."""
    from jax import export

    graphdef, params, x, mod, gy = block_case
    monkeypatch.setattr(fused, "_on_gpu", lambda: True)

    def f(params, x, gy):
        y, vjp = jax.vjp(_fused_fn(graphdef, params, mod), x)
        return y, vjp(gy)[0]

    exp = export.export(jax.jit(f), platforms=["cuda"],
                        disabled_checks=[export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")])(
        params, x, gy)
    text = exp.mlir_module()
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
