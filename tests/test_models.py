"""Tests of the WAMs, the flow-matching training step and checkpoints (synthetic data, CPU-sized)."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from fbfm_jax.masks import JointChunk
from fbfm_jax.rollout import Condition
from models import checkpoint, dataset, normalize, policy, train, wam
from models.config import WAMConfig
from tests.helpers import randomize_heads

TINY = dict(d_z=4, d_a=2, d_c=2, horizon=8, state_stride=4, n_hist=2, hist_stride=2, width=32, depth=1, heads=2,
            action_depth=1)


def _synthetic(n_ep=64, steps=40, seed=0):
    """A damped linear system driven by a noisy linear feedback law towards a goal."""
    rng = np.random.default_rng(seed)
    goal = rng.uniform(-1, 1, (n_ep, 2))
    z = np.zeros((n_ep, steps + 1, 4), np.float32)
    a = np.zeros((n_ep, steps, 2), np.float32)
    z[:, 0, :2] = rng.uniform(-1, 1, (n_ep, 2))
    for t in range(steps):
        pos, vel = z[:, t, :2], z[:, t, 2:]
        a[:, t] = np.clip(2.0 * (goal - pos) - 1.0 * vel, -1, 1)
        vel = 0.8 * vel + 0.2 * (a[:, t] + 0.1 * rng.normal(size=(n_ep, 2)))
        z[:, t + 1] = np.concatenate([pos + 0.1 * vel, vel], -1)
    return z, a, goal.astype(np.float32)


def _randomize_heads(model, seed=0):
    graphdef, params = nnx.split(model, nnx.Param)
    return nnx.merge(graphdef, randomize_heads(nnx.to_pure_dict(params), seed, scale=0.3))


def _train_joint(**layout):
    """300 steps of the joint model on the synthetic system: (cfg, graphdef, EMA params, normalizer, losses)."""
    z, a, c = _synthetic()
    norm = normalize.fit(z, a, c)
    cfg = WAMConfig(arch="joint", **TINY | layout)
    tcfg = train.TrainConfig(steps=300, batch_size=64, lr=2e-3, warmup=20, steps_per_call=50, ema_decay=0.9,
                             progress=False)
    graphdef, params = nnx.split(wam.build(cfg), nnx.Param)
    params = nnx.to_pure_dict(params)
    tx = train.optimizer(tcfg)
    run, eval_loss = train.make_step_fn(tcfg, cfg, graphdef, tx, dataset.to_demos(z, a, c, norm, cfg.horizon))
    state = (params, params, tx.init(params))
    losses = []
    for i in range(tcfg.steps // tcfg.steps_per_call):
        state, l = run(state, jax.random.PRNGKey(i), i * tcfg.steps_per_call, tcfg.steps)
        losses.append(np.asarray(l))
    return cfg, graphdef, state[1], norm, np.concatenate(losses)


@pytest.fixture(scope="module")
def trained_joint():
    return _train_joint()


def test_loss_decreases_within_a_few_hundred_steps(trained_joint):
    losses = trained_joint[-1]
    assert losses.shape == (300,)
    assert losses[-50:].mean() < 0.5 * losses[:50].mean()


def test_checkpoint_round_trip_is_bitwise(trained_joint, tmp_path):
    cfg, graphdef, params, norm, _ = trained_joint
    path = tmp_path / "m.ckpt"
    checkpoint.save(path, cfg, params, norm, {"task": "synthetic", "arch": "joint"})
    ck = checkpoint.load(path, task="synthetic", arch="joint")
    assert ck.config == cfg
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(ck.params), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(norm, ck.normalizer, strict=True):
        np.testing.assert_array_equal(a, b)
    p1, p2 = policy.policy(graphdef, params, norm), policy.policy(ck.graphdef, ck.params, ck.normalizer)
    x = JointChunk(jnp.ones((2, 4)), -jnp.ones((8, 2)))
    cond = Condition(history=jnp.zeros((2, 4)), task=jnp.array([0.3, -0.2]))
    for a, b in zip(jax.tree.leaves(p1.field(x, 0.4, cond)), jax.tree.leaves(p2.field(x, 0.4, cond)), strict=True):
        np.testing.assert_array_equal(a, b)


def test_bad_checkpoints_raise_clear_errors(trained_joint, tmp_path):
    cfg, _, params, norm, _ = trained_joint
    path = tmp_path / "m.ckpt"
    checkpoint.save(path, cfg, params, norm, {"task": "push", "arch": "joint"})
    with pytest.raises(ValueError, match="trained on task 'push', not 'ball_stop'"):
        checkpoint.load(path, task="ball_stop")
    with pytest.raises(ValueError, match="architecture 'joint', not 'stagewise'"):
        checkpoint.load(path, arch="stagewise")
    blob = path.read_bytes()
    (tmp_path / "cut.ckpt").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        checkpoint.load(tmp_path / "cut.ckpt")
    flipped = bytearray(blob)
    flipped[-200] ^= 0xFF  # inside the parameter bytes
    (tmp_path / "flip.ckpt").write_bytes(bytes(flipped))
    with pytest.raises(ValueError, match="corrupt"):
        checkpoint.load(tmp_path / "flip.ckpt")
    # A config that does not match the stored shapes.
    wider = dataclasses.replace(cfg, width=48, heads=2)
    other = nnx.split(wam.build(wider), nnx.Param)[1]
    checkpoint.save(tmp_path / "w.ckpt", cfg, other, norm, {"task": "push"})
    with pytest.raises(ValueError, match="parameter .* has shape"):
        checkpoint.load(tmp_path / "w.ckpt")
    with pytest.raises(ValueError, match="does not exist"):
        checkpoint.load(tmp_path / "missing.ckpt")


def test_atomic_save_leaves_no_partial_file(trained_joint, tmp_path, monkeypatch):
    cfg, _, params, norm, _ = trained_joint
    path = tmp_path / "m.ckpt"
    checkpoint.save(path, cfg, params, norm, {"task": "t"})
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint.os, "replace", boom)
    with pytest.raises(OSError):
        checkpoint.save(path, cfg, params, norm, {"task": "other"})
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.ckpt"]


def test_stagewise_action_field_depends_on_state_context():
    model = _randomize_heads(wam.build(WAMConfig(arch="stagewise", **TINY)))
    a = jnp.ones((8, 2))
    hist, task = jnp.zeros((2, 4)), jnp.zeros(2)
    ctx = jax.random.normal(jax.random.PRNGKey(1), (2, 4))
    v1 = model.action(a, 0.5, hist, task, ctx)
    v2 = model.action(a, 0.5, hist, task, ctx.at[1].add(1.0))
    assert float(jnp.abs(v1 - v2).max()) > 1e-3


def test_joint_jacobian_has_state_to_action_block(trained_joint):
    cfg, graphdef, params, norm, _ = trained_joint
    model = nnx.merge(graphdef, params)
    hist, task = jnp.zeros((2, 4)), jnp.zeros(2)
    z, a = jax.random.normal(jax.random.PRNGKey(2), (2, 4)), jax.random.normal(jax.random.PRNGKey(3), (8, 2))
    # d v_A / d Z: how a state-slot change moves the action velocity (J_ZA^T's transpose).
    j_za = jax.jacrev(lambda z_: model(z_, a, 0.5, hist, task)[1])(z)
    assert float(jnp.abs(j_za).max()) > 1e-4


@pytest.mark.parametrize("layout", ["step", "flat"])
def test_models_accept_batches_and_single_samples(layout):
    """Every row of a batched call equals the single-sample call on that row: distinct random inputs and
    flow times per row, every output of every flow. Batched and unbatched float32 matmuls may sum in another
    order: outputs are O(1), so rtol = atol = 1e-5 (~100 ulp) is far below a mix-up of rows (they differ by
    > 1e-2, checked)."""
    b, n_slots, h = 3, TINY["horizon"] // TINY["state_stride"], TINY["horizon"]
    ks = jax.random.split(jax.random.PRNGKey(4), 5)
    z, hist = jax.random.normal(ks[0], (b, n_slots, 4)), jax.random.normal(ks[1], (b, TINY["n_hist"], 4))
    a, task = jax.random.normal(ks[2], (b, h, 2)), jax.random.normal(ks[3], (b, 2))
    ctx, tau = jax.random.normal(ks[4], (b, n_slots, 4)), jnp.array([0.1, 0.5, 0.9])
    for arch in ("joint", "stagewise", "world"):
        kw = dict(TINY, token_layout=layout) | ({"d_a": 0} if arch == "world" else {})
        model = _randomize_heads(wam.build(WAMConfig(arch=arch, **kw)))
        if arch == "joint":
            calls = {"joint": (model, (z, a, tau, hist, task))}
        elif arch == "stagewise":
            calls = {"state": (model.state, (z, tau, hist, task)), "action": (model.action, (a, tau, hist, task, ctx))}
        else:
            calls = {"world": (model, (z, tau, hist, task))}
        for name, (fn, args) in calls.items():
            fn = jax.jit(fn)  # closes over the weights; one compile per batch shape
            out = jax.tree.leaves(fn(*args))  # joint: (v_z, v_a)
            for i in range(b):
                single = jax.tree.leaves(fn(*(x[i] for x in args)))
                for o, one in zip(out, single, strict=True):
                    assert o.shape == (b,) + one.shape
                    np.testing.assert_allclose(o[i], one, rtol=1e-5, atol=1e-5, err_msg=f"{arch}/{name} row {i}")
            for o in out:
                assert float(jnp.abs(o[0] - o[1]).max()) > 1e-2 and float(jnp.abs(o[1] - o[2]).max()) > 1e-2


def test_config_validation():
    with pytest.raises(ValueError, match="arch must be one of"):
        WAMConfig(arch="diffusion", d_z=2, d_a=1, d_c=0)
    with pytest.raises(ValueError, match="state_stride must divide horizon"):
        WAMConfig(arch="joint", d_z=2, d_a=1, d_c=0, horizon=10, state_stride=4)
    with pytest.raises(ValueError, match="d_a must be 0"):
        WAMConfig(arch="world", d_z=2, d_a=1, d_c=0)
    with pytest.raises(ValueError, match="tau_sampling must be one of"):
        train.TrainConfig(tau_sampling="beta")


def test_time_budget_fit_recovers_from_a_slow_early_call():
    cfg = train.TrainConfig(steps=10_000, time_budget_s=100.0, steps_per_call=100, progress=False)
    fit = train._fit_budget
    # A slow second call (10 steps/s: the first validation's compile), then the true rate.
    # 200 + 10 steps/s x (0.95 x 100 s - 20 s) = 950, down to a multiple of steps_per_call.
    assert fit(cfg, step=200, timed_steps=100, timed_s=10.0, elapsed_s=20.0) == 900
    # 1000 + the mean rate (50 steps/s) x the 67 s left = 4350, down to 4300: it grows back.
    assert fit(cfg, step=1000, timed_steps=900, timed_s=18.0, elapsed_s=28.0) == 4300
    assert fit(cfg, step=1000, timed_steps=900, timed_s=0.9, elapsed_s=28.0) == cfg.steps  # capped
    assert fit(cfg, step=3000, timed_steps=2900, timed_s=90.0, elapsed_s=99.0) == 3000  # spent
    assert fit(cfg, step=100, timed_steps=0, timed_s=0.0, elapsed_s=5.0) == cfg.steps  # untimed


def test_windows_skip_futures_holding_a_kick():
    idx = dataset.window_index(2, 20, 8, np.array([10, -1]))
    starts0 = set(idx[idx[:, 0] == 0, 1].tolist())
    assert starts0 == set(range(0, 3)) | set(range(11, 13))  # starts 3..10 see the kick at step 10
    assert set(idx[idx[:, 0] == 1, 1].tolist()) == set(range(13))


def test_normalizer_handles_empty_modalities():
    n = normalize.fit(np.ones((5, 3, 2)), np.zeros((5, 3, 0)), np.zeros((5, 0)))
    assert n.a_lo.shape == (0,) and n.c_hi.shape == (0,)


def test_normalizer_round_trip_and_quantiles():
    x = np.random.default_rng(0).normal(size=(10000, 3)).astype(np.float32)
    x[:, 2] = 0.0  # a constant coordinate keeps a unit span
    n = normalize.fit(x, x[:, :2], x[:, :1])
    xn = np.asarray(n.z(x))
    np.testing.assert_allclose(np.percentile(xn[:, :2], [1, 99], axis=0), [[-1, -1], [1, 1]], atol=1e-3)
    np.testing.assert_allclose(n.z_inv(n.z(x)), x, atol=1e-5)
    assert np.all(np.isfinite(xn))


def test_several_data_sources_concatenate_in_order(tmp_path):
    z1, a1, c1 = _synthetic(n_ep=3, steps=10, seed=1)
    z2, a2, c2 = _synthetic(n_ep=2, steps=10, seed=2)
    p1, p2, p3 = tmp_path / "noisy.npz", tmp_path / "clean.npz", tmp_path / "short.npz"
    dataset.save_latents(p1, z1, a1, c1, {"task": "push"}, disturb_time=np.array([4, -1, 7]))
    dataset.save_latents(p2, z2, a2, c2, {"task": "push"})
    z, a, c, kick, forks, meta = train._load_demos(train.TrainConfig(data=f"{p1},{p2}", progress=False))
    assert forks is None  # plain trajectories: windows of the main trajectory
    np.testing.assert_array_equal(z, np.concatenate([z1, z2]))
    np.testing.assert_array_equal(a, np.concatenate([a1, a2]))
    np.testing.assert_array_equal(c, np.concatenate([c1, c2]))
    np.testing.assert_array_equal(kick, [4, -1, 7, -1, -1])
    assert [s["episodes"] for s in meta["sources"]] == [3, 2] and meta["task"] == "push"
    z3, a3, c3 = _synthetic(n_ep=2, steps=6, seed=3)
    dataset.save_latents(p3, z3, a3, c3, {"task": "push"})
    with pytest.raises(ValueError, match="differ in episode length"):
        train._load_demos(train.TrainConfig(data=f"{p1},{p3}", progress=False))
    with pytest.raises(ValueError, match="holds task 'push', not 'ball_stop'"):
        train._load_demos(train.TrainConfig(task="ball_stop", data=f"{p1},{p2}", progress=False))


def test_truncated_latents_keep_the_first_steps_bit_for_bit(tmp_path):
    z, a, c = _synthetic(n_ep=3, steps=10, seed=4)
    src, out = tmp_path / "long.npz", tmp_path / "short.npz"
    dataset.save_latents(src, z, a, c, {"task": "push"}, disturb_time=np.array([2, -1, 9]))
    dataset.truncate_latents(str(src), str(out), 6)
    short = dataset.load_latents(out)
    np.testing.assert_array_equal(short["z"], z[:, :7])
    np.testing.assert_array_equal(short["label"], a[:, :6])
    np.testing.assert_array_equal(short["condition"], c)
    np.testing.assert_array_equal(short["disturb_time"], [2, -1, 9])
    assert short["meta"]["task"] == "push" and short["meta"]["truncated"]["steps_kept"] == 6
    for bad in (0, 11):
        with pytest.raises(ValueError, match=r"max_steps must be in \[1, 10\]"):
            dataset.truncate_latents(str(src), str(tmp_path / "bad.npz"), bad)


def _random_field(arch: str, model_seed: int, key_seed: int):
    """A 2-block tiny model with non-zero output heads, random inputs (3 samples) and its field over (z, a):
    `(model, field, (z, a), pullback)` where `pullback()` is `(field(x), its VJP of a random cotangent)`."""
    cfg = WAMConfig(arch=arch, **{**TINY, "depth": 2, "action_depth": 2})
    model = _randomize_heads(wam.build(cfg), seed=model_seed)
    k = jax.random.split(jax.random.PRNGKey(key_seed), 6)
    z, a = jax.random.normal(k[0], (3, cfg.n_slots, cfg.d_z)), jax.random.normal(k[1], (3, cfg.horizon, cfg.d_a))
    hist, task = jax.random.normal(k[2], (3, cfg.n_hist, cfg.d_z)), jax.random.normal(k[3], (3, cfg.d_c))
    tau = jax.random.uniform(k[4], (3,))

    def field(x):
        if arch == "joint":
            return model(x[0], x[1], tau, hist, task)
        return model.state(x[0], tau, hist, task), model.action(x[1], tau, hist, task, x[0])

    def pullback():
        v, pull = jax.vjp(field, (z, a))
        ct = jax.tree.map(lambda u: jax.random.normal(k[5], u.shape), v)
        return v, pull(ct)[0]

    return model, field, (z, a), pullback


@pytest.mark.parametrize("arch", ["joint", "stagewise"])
def test_fused_modulation_computes_the_same_field(arch):
    # One matmul for all adaLN modulations (Backbone.fused_modulation) is the same arithmetic
    # per output column: equal to float32 rounding, with random (non-zero) modulations.
    model, field, x, _ = _random_field(arch, model_seed=3, key_seed=5)
    plain = field(x)
    for b in wam.backbones(model):
        b.fused_modulation = True
    fused = field(x)
    for p, f in zip(plain, fused, strict=True):
        assert float(jnp.abs(p).max()) > 0.1  # a non-trivial field
        np.testing.assert_allclose(f, p, rtol=1e-5, atol=1e-5)


def test_lean_gelu_and_softmax_match_autodiff_and_are_bitwise_forward():
    from models import layers
    x = 3.0 * jax.random.normal(jax.random.PRNGKey(0), (4, 5, 9))
    assert jnp.array_equal(layers.gelu(x), jax.nn.gelu(x, approximate=True))
    assert jnp.array_equal(layers.softmax(x), jax.nn.softmax(x, axis=-1))
    for lean, ref in ((layers.gelu, lambda u: jax.nn.gelu(u, approximate=True)),
                      (layers.softmax, lambda u: jax.nn.softmax(u, axis=-1))):
        row = x[0, 0]
        np.testing.assert_allclose(jax.jacrev(lean)(row), jax.jacrev(ref)(row), rtol=1e-5, atol=1e-6)
        ct = jax.random.normal(jax.random.PRNGKey(1), x.shape)
        np.testing.assert_allclose(jax.vjp(lean, x)[1](ct)[0], jax.vjp(ref, x)[1](ct)[0], rtol=1e-5, atol=1e-5)
    # gelu'(0) = 1/2 and softmax's Jacobian at equal logits is (I - 1/n)/n, in closed form.
    assert float(jax.grad(layers.gelu)(0.0)) == 0.5
    n = 4
    np.testing.assert_allclose(jax.jacrev(layers.softmax)(jnp.zeros(n)), (np.eye(n) - 1.0 / n) / n, atol=1e-7)


@pytest.mark.parametrize("arch", ["joint", "stagewise"])
def test_lean_vjp_blocks_keep_the_field_and_its_pullback(arch):
    # DiTBlock.lean_vjp changes only the derivative rules: the field is bitwise the same and
    # the VJP that FBFM guidance takes (eq. fbfm-guided-field) agrees to float32 rounding.
    model, _, _, pullback = _random_field(arch, model_seed=4, key_seed=6)
    assert all(blk.lean_vjp for b in wam.backbones(model) for blk in b.blocks)  # the default

    def pulled(lean):
        for b in wam.backbones(model):
            for blk in b.blocks:
                blk.lean_vjp = lean
        return pullback()

    (v0, g0), (v1, g1) = pulled(False), pulled(True)
    for p, q in zip(v0, v1, strict=True):
        assert jnp.array_equal(p, q)
    for p, q in zip(g0, g1, strict=True):
        assert float(jnp.abs(p).max()) > 0.01
        np.testing.assert_allclose(q, p, rtol=1e-4, atol=1e-5)


def test_attention_layouts_keep_the_field_and_its_pullback(arch="joint"):  # stage-wise runs the same DiTBlock
    # DiTBlock.attention changes how XLA is asked for the same contractions: the field and the
    # VJP that FBFM guidance takes (a random cotangent) agree with the "tokens" layout to float32 rounding.
    from models import layers
    from models.policy import set_attention
    model, field, x, pullback = _random_field(arch, model_seed=7, key_seed=8)

    def pulled(layout):
        set_attention(model, layout)
        return pullback()

    ref_v, ref_g = pulled("tokens")
    assert {blk.attention for b in wam.backbones(model) for blk in b.blocks} == {"tokens"}
    for layout in ("heads", "reduce"):
        v, g = pulled(layout)
        assert {blk.attention for b in wam.backbones(model) for blk in b.blocks} == {layout}
        for p, q in zip(ref_v, v, strict=True):
            assert float(jnp.abs(p).max()) > 0.1
            np.testing.assert_allclose(q, p, rtol=1e-5, atol=1e-5)
        for p, q in zip(ref_g, g, strict=True):
            assert float(jnp.abs(p).max()) > 0.01
            np.testing.assert_allclose(q, p, rtol=1e-4, atol=1e-5)
    set_attention(model, "auto")
    blk = wam.backbones(model)[0].blocks[0]
    blk.attention = "flash"
    with pytest.raises(ValueError, match=r"attention must be one of \('tokens', 'heads', 'reduce'\) or 'auto'"):
        field(x)
    assert layers.ATTENTION == ("tokens", "heads", "reduce")


def test_default_attention_is_the_backends_fastest_layout(monkeypatch, arch="stagewise"):
    # The default leaves the blocks at "auto": heads-first where JAX's default backend is
    # a GPU, "tokens" elsewhere, decided when the field is traced; the sample is bitwise the fixed layout's.
    from models import layers
    from models.policy import set_attention
    assert layers.attention_layout("auto", "gpu") == "heads"
    assert layers.attention_layout("auto", "cpu") == layers.attention_layout("auto", "tpu") == "tokens"
    assert layers.attention_layout("reduce", "gpu") == "reduce"  # a fixed layout is kept on every backend
    model, field, x, pullback = _random_field(arch, model_seed=3, key_seed=4)
    set_attention(model, "auto")
    assert {blk.attention for b in wam.backbones(model) for blk in b.blocks} == {"auto"}
    outputs = {}
    for backend in ("cpu", "gpu"):
        monkeypatch.setattr(layers.jax, "default_backend", lambda b=backend: b)
        set_attention(model, "auto")
        outputs["auto", backend] = pullback()
        set_attention(model, {"cpu": "tokens", "gpu": "heads"}[backend])
        outputs["fixed", backend] = pullback()
    for backend in ("cpu", "gpu"):
        for p, q in zip(jax.tree.leaves(outputs["auto", backend]), jax.tree.leaves(outputs["fixed", backend]),
                        strict=True):
            assert jnp.array_equal(p, q)
    # and the two backends' programs do differ (the layouts round differently), so the check can fail
    assert any(not jnp.array_equal(p, q) for p, q in zip(jax.tree.leaves(outputs["auto", "cpu"]),
                                                       jax.tree.leaves(outputs["auto", "gpu"]), strict=True))


def _forked(n_ep: int, n_forks: int, horizon: int, every: int, seed: int):
    rng = np.random.default_rng(seed)
    return dataset.Forked(rng.normal(size=(n_ep, n_forks, horizon + 1, 4)).astype(np.float32),
                          rng.uniform(-1, 1, size=(n_ep, n_forks, horizon, 2)).astype(np.float32), every)


def test_forked_windows_take_the_future_from_the_fork_and_the_history_from_the_episode():
    z, a, c = _synthetic(n_ep=3, steps=40, seed=5)
    forks = _forked(3, 10, 24, 4, seed=6)
    cfg = WAMConfig(arch="joint", d_z=4, d_a=2, d_c=2, horizon=24, width=32, depth=1, heads=2)
    norm = normalize.fit(z, forks.a, c)
    demos = dataset.to_demos(z, a, c, norm, cfg.horizon, np.array([5, -1, 30]), forks=forks)
    # Every fork is a window, kicks included (a fork's states are its own consequences).
    assert demos.index.shape == (30, 2)
    for e, f in ((0, 0), (1, 3), (2, 9)):
        w = dataset.window(demos, cfg, e, f)
        t = 4 * f
        hist_t = np.maximum(t - 4 * np.array([2, 1, 0]), 0)
        np.testing.assert_allclose(w.history, norm.z(z[e, hist_t]), atol=1e-6)
        np.testing.assert_allclose(w.z, norm.z(forks.z[e, f, [4, 8, 12, 16, 20, 24]]), atol=1e-6)
        np.testing.assert_allclose(w.a, norm.a(forks.a[e, f]), atol=1e-6)
        np.testing.assert_allclose(w.task, norm.c(c[e]), atol=1e-6)
    with pytest.raises(ValueError, match="H_f >= the model horizon 24"):
        dataset.to_demos(z, a, c, norm, 24, forks=_forked(3, 10, 16, 4, seed=7))


def test_forks_travel_with_latent_files_and_truncate_with_them(tmp_path):
    z, a, c = _synthetic(n_ep=2, steps=40, seed=8)
    forks = _forked(2, 10, 24, 4, seed=9)
    src, out = tmp_path / "f.npz", tmp_path / "short.npz"
    dataset.save_latents(src, z, a, c, {"task": "push"}, forks=forks)
    back = dataset.load_latents(src)["forks"]
    np.testing.assert_array_equal(back.z, forks.z)
    np.testing.assert_array_equal(back.a, forks.a)
    assert back.every == 4
    dataset.truncate_latents(str(src), str(out), 13)  # forks at t = 0, 4, 8, 12 start within 13 steps
    short = dataset.load_latents(out)["forks"]
    np.testing.assert_array_equal(short.z, forks.z[:, :4])
    plain = tmp_path / "plain.npz"
    dataset.save_latents(plain, z, a, c, {"task": "push"})
    with pytest.raises(ValueError, match="mix self-consistent chunks"):
        train._load_demos(train.TrainConfig(data=f"{src},{plain}", progress=False))


@pytest.mark.parametrize("arch", ["joint", "stagewise"])
def test_slot_tokens_hold_a_slot_and_the_actions_that_lead_to_it(arch):
    """With token_layout='slot', a state slot and its stride actions share one token: the field of a chunk
    whose slot i and actions [i s, (i + 1) s) are permuted together to slot j is the permuted field (learned
    positions aside, which the test zeroes), and the chunk has n_prefix + n_slots tokens."""
    cfg = WAMConfig(arch=arch, d_z=8, d_a=2, d_c=2, horizon=8, state_stride=4, width=32, depth=1, heads=2,
                    action_depth=1, token_layout="slot")
    model = wam.build(cfg, seed=0)
    backbone = wam.backbones(model)[-1]
    assert backbone.pos[...].shape[-2] == 3 + 1 + 2  # history, task, two slot tokens
    rng = np.random.default_rng(0)
    z, a = rng.normal(size=(2, 8)).astype(np.float32), rng.normal(size=(8, 2)).astype(np.float32)
    hist, task, tau = rng.normal(size=(3, 8)).astype(np.float32), rng.normal(size=(2,)).astype(np.float32), 0.3
    for b in wam.backbones(model):
        b.pos[...] = jnp.zeros_like(b.pos[...])
    heads = [m for m in ("slot_out", "a_out") if hasattr(model if arch == "joint" else model.action, m)]
    for name in heads:
        head = getattr(model if arch == "joint" else model.action, name)
        head.kernel[...] = jnp.asarray(rng.normal(size=head.kernel[...].shape) * 0.1, jnp.float32)
    swap_z, swap_a = z[::-1], np.concatenate([a[4:], a[:4]])
    if arch == "joint":
        v_z, v_a = model(z, a, tau, hist, task)
        w_z, w_a = model(swap_z, swap_a, tau, hist, task)
        np.testing.assert_allclose(w_z, np.asarray(v_z)[::-1], atol=1e-5)
    else:
        v_a, w_a = model.action(a, tau, hist, task, z), model.action(swap_a, tau, hist, task, swap_z)
    np.testing.assert_allclose(w_a, np.concatenate([np.asarray(v_a)[4:], np.asarray(v_a)[:4]]), atol=1e-5)
    assert v_a.shape == (8, 2)


def _np_flat_net(net, x, tau):
    """The flat layout's network written out in numpy from its parameters (models.layers.MLPBackbone)."""
    p = lambda layer: (np.asarray(layer.kernel[...], np.float64), np.asarray(layer.bias[...], np.float64))  # noqa: E731
    silu = lambda u: u / (1.0 + np.exp(-u))  # noqa: E731
    gelu = lambda u: 0.5 * u * (1.0 + np.tanh(np.sqrt(2.0 / np.pi) * (u + 0.044715 * u**3)))  # noqa: E731
    norm = lambda u: (u - u.mean(-1, keepdims=True)) / np.sqrt(u.var(-1, keepdims=True) + 1e-6)  # noqa: E731
    lin = lambda layer, u: u @ p(layer)[0] + p(layer)[1]  # noqa: E731
    bb = net.backbone
    half = bb.time.width // 2
    angles = 1000.0 * tau * np.exp(-np.log(10000.0) * np.arange(half) / half)
    c = lin(bb.time.fc2, silu(lin(bb.time.fc1, np.concatenate([np.sin(angles), np.cos(angles)]))))
    h = lin(net.flat_in, x)
    for blk in bb.blocks:
        shift, scale, gate = np.split(lin(blk.ada, silu(c)), 3)
        h = h + gate * lin(blk.fc2, gelu(lin(blk.fc1, norm(h) * (1.0 + scale) + shift)))
    shift, scale = np.split(lin(bb.final, silu(c)), 2)
    return lin(net.flat_out, norm(h) * (1.0 + scale) + shift)


def test_flat_layout_is_one_vector_through_adaln_mlp_blocks():
    """token_layout='flat': the joint field is [v_Z; v_A] = head(MLP blocks([history; task; Z; A])) with
    adaLN-Zero modulation from the flow time, as written out in numpy (float64) from the parameters, to
    float32 rounding; it has no attention (no backbones to lay out), and untrained it is v = 0."""
    cfg = WAMConfig(arch="joint", **TINY | {"token_layout": "flat", "depth": 2, "mlp_ratio": 2.0})
    assert wam.backbones(wam.build(cfg)) == []
    z0, a0 = jnp.ones((2, 4)), jnp.ones((8, 2))
    assert all(float(jnp.abs(v).max()) == 0.0 for v in wam.build(cfg)(z0, a0, 0.3, jnp.ones((2, 4)), jnp.ones(2)))
    model = _randomize_heads(wam.build(cfg, seed=1))
    rng = np.random.default_rng(0)
    z, a = rng.normal(size=(2, 4)).astype(np.float32), rng.normal(size=(8, 2)).astype(np.float32)
    hist, task, tau = rng.normal(size=(2, 4)).astype(np.float32), rng.normal(size=(2,)).astype(np.float32), 0.3
    v_z, v_a = model(z, a, tau, hist, task)
    y = _np_flat_net(model.net, np.concatenate([hist.ravel(), task, z.ravel(), a.ravel()]).astype(np.float64), tau)
    np.testing.assert_allclose(np.asarray(v_z).ravel(), y[:8], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(v_a).ravel(), y[8:], rtol=1e-4, atol=1e-5)
    # Stage-wise: the action flow reads [history; task; context; A], the state flow [history; task; Z].
    sw = _randomize_heads(wam.build(WAMConfig(arch="stagewise", **TINY | {"token_layout": "flat"}), seed=2))
    ctx = rng.normal(size=(2, 4)).astype(np.float32)
    np.testing.assert_allclose(
        np.asarray(sw.action(a, tau, hist, task, ctx)).ravel(),
        _np_flat_net(sw.action.net, np.concatenate([hist.ravel(), task, ctx.ravel(), a.ravel()]), tau),
        rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(sw.state(z, tau, hist, task)).ravel(),
                               _np_flat_net(sw.state.net, np.concatenate([hist.ravel(), task, z.ravel()]), tau),
                               rtol=1e-4, atol=1e-5)


def test_flat_joint_model_learns_and_its_actions_read_its_states():
    """The flat model trains on the synthetic system as the transformer does (loss halves in 300 steps) and
    its action velocity depends on the state slots (a nonzero d v_A / d Z block)."""
    cfg, graphdef, params, _, losses = _train_joint(token_layout="flat", width=64, mlp_ratio=2.0)
    assert losses[-50:].mean() < 0.5 * losses[:50].mean()
    model = nnx.merge(graphdef, params)
    z, a = jax.random.normal(jax.random.PRNGKey(2), (2, 4)), jax.random.normal(jax.random.PRNGKey(3), (8, 2))
    j_za = jax.jacrev(lambda z_: model(z_, a, 0.5, jnp.zeros((2, 4)), jnp.zeros(2))[1])(z)
    assert float(jnp.abs(j_za).max()) > 1e-4


def _window_batch(seed: int, n: int = 6) -> dataset.Batch:
    rng = np.random.default_rng(seed)
    f = lambda *shape: jnp.asarray(rng.normal(size=shape), jnp.float32)  # noqa: E731
    return dataset.Batch(history=f(n, 2, 4), task=f(n, 2), z=f(n, 2, 4), a=f(n, 8, 2))


@pytest.mark.parametrize("arch", ["joint", "stagewise"])
def test_action_only_windows_train_no_state_loss(arch):
    """Batch.state_weight (models.objective): all ones is the unweighted loss to float rounding; the state loss is
    the weighted mean of the windows' own, so the loss at weights w is the w-weighted mean of the losses at the
    one-hot weights (the action term is the same in all); and with every weight 0 the stage-wise state flow gets
    an exactly zero gradient while the action flow's is the unweighted one."""
    from models import objective

    model = _randomize_heads(wam.build(WAMConfig(arch=arch, **TINY | {"token_layout": "flat"})), seed=3)
    graphdef, params = nnx.split(model, nnx.Param)
    batch, key = _window_batch(5), jax.random.PRNGKey(2)

    def loss(p, w):
        return objective.loss(nnx.merge(graphdef, p), arch, batch._replace(state_weight=w), key)

    np.testing.assert_allclose(loss(params, jnp.ones(6)), loss(params, None), rtol=1e-6)
    one_hot = np.array([float(loss(params, jnp.eye(6)[b])) for b in range(6)])
    assert one_hot.std() > 1e-3 * one_hot.mean()  # the windows' state errors differ
    w = jnp.array([0.0, 1.0, 0.0, 1.0, 1.0, 0.0])
    np.testing.assert_allclose(float(loss(params, w)), np.sum(np.asarray(w) * one_hot) / 3.0, rtol=1e-5)
    if arch == "stagewise":
        g_plain = nnx.to_pure_dict(jax.grad(loss)(params, None))
        g_zero = nnx.to_pure_dict(jax.grad(loss)(params, jnp.zeros(6)))
        assert all(np.all(np.asarray(x) == 0) for x in jax.tree.leaves(g_zero["state"]))
        assert any(np.any(np.asarray(x) != 0) for x in jax.tree.leaves(g_plain["state"]))
        for x, y in zip(jax.tree.leaves(g_zero["action"]), jax.tree.leaves(g_plain["action"]), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)


def test_action_only_data_appends_episodes_with_state_weight_zero(tmp_path):
    z1, a1, c1 = _synthetic(n_ep=3, steps=10, seed=1)
    z2, a2, c2 = _synthetic(n_ep=2, steps=10, seed=2)
    p1, p2 = tmp_path / "calm.npz", tmp_path / "kicked.npz"
    dataset.save_latents(p1, z1, a1, c1, {"task": "push"})
    dataset.save_latents(p2, z2, a2, c2, {"task": "push"})
    cfg = train.TrainConfig(data=str(p1), action_only_data=str(p2), progress=False)
    z, a, c, kick, forks, meta, weight = train._load_all(cfg)
    np.testing.assert_array_equal(z, np.concatenate([z1, z2]))
    np.testing.assert_array_equal(weight, [1, 1, 1, 0, 0])
    assert train._load_all(train.TrainConfig(data=str(p1), progress=False))[-1] is None
    with pytest.raises(ValueError, match="action_only_data needs an arch with actions"):
        train.TrainConfig(arch="world", action_only_data=str(p2))


def test_observed_windows_tell_the_model_o_and_the_policy_tells_it_the_same_way():
    """observe_max > 0: a fork window's task input is [norm.c(c); o / observe_max], o its observed-window length
    (0 for windows without one); the policy appends cond.observed the same way (None counts as 0), so the
    field is bitwise the model on that input; and a model that reads o answers to it."""
    from models import condition_map

    z, a, c = _synthetic(n_ep=3, steps=40, seed=5)
    forks = _forked(3, 10, 24, 4, seed=6)
    observed = np.random.default_rng(7).integers(0, 9, size=(3, 10)).astype(np.int32)
    cfg = WAMConfig(arch="joint", d_z=4, d_a=2, d_c=2, horizon=24, width=32, depth=1, heads=2, token_layout="flat",
                    observe_max=8)
    assert cfg.d_task == 3 and dataclasses.replace(cfg, observe_max=0).d_task == 2
    norm = normalize.fit(z, forks.a, c)
    demos = dataset.to_demos(z, a, c, norm, cfg.horizon, forks=forks._replace(observed=observed))
    for e, f in ((0, 0), (1, 3), (2, 9)):
        w = dataset.window(demos, cfg, e, f)
        np.testing.assert_allclose(w.task[:2], norm.c(c[e]), atol=1e-6)
        assert float(w.task[2]) == observed[e, f] / 8
        assert int(w.observed) == observed[e, f]  # the objective's later_noise reads o from here
        plain = dataset.window(demos, dataclasses.replace(cfg, observe_max=0), e, f)
        np.testing.assert_array_equal(plain.task, w.task[:2])
    without = dataset.to_demos(z, a, c, norm, cfg.horizon, forks=forks)  # no record of o: every window has o = 0
    assert float(dataset.window(without, cfg, 1, 3).task[2]) == 0.0
    model = wam.build(cfg, 0)
    graphdef, params = nnx.split(model, nnx.Param)
    params = randomize_heads(nnx.to_pure_dict(params), seed=1)
    pol = policy.policy(graphdef, params, norm)
    merged = nnx.merge(graphdef, params)
    x = JointChunk(jnp.ones((cfg.n_slots, 4)), 0.5 * jnp.ones((24, 2)))
    history, task = jnp.asarray(z[0, :3]), jnp.asarray(c[0])
    for o, expect in ((4, 0.5), (None, 0.0), (0, 0.0)):
        v = pol.field(x, 0.3, Condition(norm.z(history), task, None if o is None else jnp.asarray(o)))
        ref = merged(x.z, x.a, 0.3, norm.z(history), jnp.concatenate([norm.c(task), jnp.array([expect])]))
        np.testing.assert_array_equal(v.a, ref[1])
        np.testing.assert_array_equal(v.z, ref[0])
    told = pol.field(x, 0.3, Condition(norm.z(history), task, jnp.asarray(8)))
    assert float(jnp.abs(told.a - pol.field(x, 0.3, Condition(norm.z(history), task)).a).max()) > 1e-4
    np.testing.assert_array_equal(condition_map.with_observed(task, 8, 0), task)


def test_observe_max_needs_observed_windows(tmp_path):
    z, a, c = _synthetic(n_ep=8, steps=40, seed=1)
    forks = _forked(8, 10, 24, 4, seed=2)
    path = str(tmp_path / "demos.npz")
    dataset.save_latents(path, z, a, c, {"task": "push"}, forks=forks)
    base = dict(task="push", arch="joint", data=path, out=str(tmp_path / "run"), steps=1, progress=False,
                observe_max=8)
    with pytest.raises(ValueError, match="observe_max=8 needs data with observed windows"):
        train.train(train.TrainConfig(**base))
    dataset.save_latents(path, z, a, c, {"task": "push"},
                         forks=forks._replace(observed=np.full((8, 10), 9, np.int32)))
    assert int(dataset.load_latents(path)["forks"].observed.max()) == 9  # o travels with the latent file
    with pytest.raises(ValueError, match="observe_max must be at least the data's longest observed window, 9"):
        train.train(train.TrainConfig(**base))
    with pytest.raises(ValueError, match="observe_max must be >= 0"):
        train.TrainConfig(observe_max=-1)
    with pytest.raises(ValueError, match="observe_max must be >= 0"):
        WAMConfig(arch="world", d_z=4, d_a=0, d_c=0, observe_max=8)


def _observed_batch(n: int, n_slots: int, seed: int) -> dataset.Batch:
    """n windows of random states [n, n_slots, 3] with observed-window lengths o uniform on {0, ..., 8}."""
    rng = np.random.default_rng(seed)
    z = jnp.asarray(rng.normal(size=(n, n_slots, 3)), jnp.float32)
    o = jnp.asarray(rng.integers(0, 9, size=n), jnp.int32)
    return dataset.Batch(history=z[:, :1], task=z[:, 0, :1], z=z, a=z[:, :, :2], observed=o)


def test_later_noise_augments_only_the_context_slots_past_o():
    """models.objective.action_context: later_noise 0 is the old draw bitwise; with context_noise 0 the slots at
    offsets <= o are the clean states exactly and those past o move; u ~ U(0, 1) per window makes the added noise's
    RMS later_noise / sqrt(3) (E[u^2] = 1/3) over many windows; a batch without o (None) counts as o = 0; and the
    option is refused for architectures without an action context."""
    from models import objective

    batch = _observed_batch(4000, 4, seed=0)
    z, o = batch.z, batch.observed
    offsets, key = 2 * (1 + jnp.arange(4)), jax.random.PRNGKey(3)
    old = batch.z + 0.05 * jax.random.normal(key, batch.z.shape)
    np.testing.assert_array_equal(objective.action_context(key, batch, offsets, 0.05), old)
    ctx = objective.action_context(key, batch, offsets, 0.0, later_noise=0.6)
    later = np.asarray(offsets)[None, :] > np.asarray(o)[:, None]  # [n, n_slots]
    assert 0.2 < later.mean() < 0.8
    np.testing.assert_array_equal(np.asarray(ctx)[~later], np.asarray(z)[~later])
    added = (np.asarray(ctx) - np.asarray(z))[later]
    assert np.all(np.any(added != 0, axis=-1))
    np.testing.assert_allclose(np.sqrt(np.mean(added**2)), 0.6 / np.sqrt(3), rtol=0.03)
    untold = objective.action_context(key, batch._replace(observed=None), offsets, 0.0, later_noise=0.6)
    assert np.all(np.any(np.asarray(untold) != np.asarray(z), axis=-1))
    with pytest.raises(ValueError, match="later_noise must be >= 0, and 0 unless arch is 'stagewise'"):
        train.TrainConfig(arch="joint", later_noise=0.5)
    with pytest.raises(ValueError, match="later_noise must be >= 0"):
        train.TrainConfig(arch="stagewise", later_noise=-1.0)


@pytest.mark.parametrize("arch,layout", [("joint", "flat"), ("stagewise", "flat"), ("joint", "slot"),
                                         ("stagewise", "step")])
def test_a_widened_model_is_the_old_one_for_every_o(arch, layout):
    """wam.widen_for_observed: the widened parameters have the shapes of a fresh observe_max model, and the
    widened model answers as the old one whatever o it is told (zero weights on the new input row)."""
    old_cfg = WAMConfig(arch=arch, token_layout=layout, **TINY)
    new_cfg = dataclasses.replace(old_cfg, observe_max=8)
    graphdef, params = nnx.split(wam.build(old_cfg, 0), nnx.Param)
    params = randomize_heads(nnx.to_pure_dict(params), seed=3)
    widened = wam.widen_for_observed(params, old_cfg, new_cfg)
    new_graphdef, fresh = nnx.split(wam.build(new_cfg, 0), nnx.Param)
    fresh = nnx.to_pure_dict(fresh)
    assert jax.tree.map(jnp.shape, widened) == jax.tree.map(jnp.shape, fresh)
    norm = normalize.Normalizer(-jnp.ones(4), jnp.ones(4), -jnp.ones(2), jnp.ones(2), -jnp.ones(2), jnp.ones(2))
    old_pol, new_pol = policy.policy(graphdef, params, norm), policy.policy(new_graphdef, widened, norm)
    key = jax.random.PRNGKey(4)
    z, a = jax.random.normal(key, (2, 2, 4)), jax.random.normal(key, (2, 8, 2))
    cond = Condition(jax.random.normal(key, (2, 2, 4)), jnp.ones((2, 2)))
    for o in (0, 3, 8):
        told = cond._replace(observed=jnp.full((2,), o))
        if arch == "joint":
            ref, out = old_pol.field(JointChunk(z, a), 0.4, cond), new_pol.field(JointChunk(z, a), 0.4, told)
            np.testing.assert_allclose(out.z, ref.z, atol=1e-6)
            np.testing.assert_allclose(out.a, ref.a, atol=1e-6)
        else:
            np.testing.assert_allclose(new_pol.state_field(z, 0.4, told), old_pol.state_field(z, 0.4, cond), atol=1e-6)
            np.testing.assert_allclose(new_pol.action_field(a, 0.4, told, z), old_pol.action_field(a, 0.4, cond, z),
                                       atol=1e-6)
    with pytest.raises(ValueError, match="widen_for_observed widens a model with observe_max 0"):
        wam.widen_for_observed(params, dataclasses.replace(old_cfg, width=64), new_cfg)


def _measured_model(arch: str, seed: int, key: int):
    """A TINY flat `arch` model with state_measured and randomised heads, and inputs z, history, task and measured
    values y for three windows."""
    cfg = WAMConfig(arch=arch, token_layout="flat", state_measured=True, **TINY)
    graphdef, params = nnx.split(wam.build(cfg, 0), nnx.Param)
    params = randomize_heads(nnx.to_pure_dict(params), seed=seed)
    k = jax.random.split(jax.random.PRNGKey(key), 4)
    inputs = (jax.random.normal(k[0], (3, 2, 4)), jax.random.normal(k[1], (3, 2, 4)), jax.random.normal(k[2], (3, 2)),
              jax.random.normal(k[3], (3, 2, 4)))
    return cfg, graphdef, params, nnx.merge(graphdef, params), inputs


def test_a_state_flow_that_reads_measurements_reads_them_only_where_weighted():
    """WAMConfig.state_measured (stage-wise, flat): no measurement is the measurement of weight 0 (bitwise);
    the measured values at weight-0 slots change nothing, those at weighted slots change the field; the policy
    passes them on and says it reads them; and the option is refused where it has no input to go to."""
    cfg, graphdef, params, model, (z, hist, task, y) = _measured_model("stagewise", 5, 6)
    none = model.state(z, 0.3, hist, task)
    np.testing.assert_array_equal(model.state(z, 0.3, hist, task, (y, jnp.zeros((3, 2)))), none)
    w = jnp.array([1.0, 0.0])
    one = model.state(z, 0.3, hist, task, (y, w))
    np.testing.assert_array_equal(model.state(z, 0.3, hist, task, (y.at[:, 1].set(9.0), w)), one)
    assert float(jnp.abs(model.state(z, 0.3, hist, task, (y.at[:, 0].add(1.0), w)) - one).max()) > 1e-3
    norm = normalize.Normalizer(-jnp.ones(4), jnp.ones(4), -jnp.ones(2), jnp.ones(2), -jnp.ones(2), jnp.ones(2))
    pol = policy.policy(graphdef, params, norm)
    assert pol.reads_measured
    cond = Condition(hist, task)
    np.testing.assert_array_equal(pol.state_field(z, 0.3, cond, (norm.z(y), w)),
                                  model.state(z, 0.3, hist, norm.c(task), (norm.z(y), w)))
    plain_cfg = dataclasses.replace(cfg, state_measured=False)
    plain = nnx.merge(*nnx.split(wam.build(plain_cfg, 0), nnx.Param))
    assert not policy.policy(*nnx.split(plain, nnx.Param), norm).reads_measured
    with pytest.raises(ValueError, match="does not read measured slots"):
        plain.state(z, 0.3, hist, task, (y, w))
    for bad in (dict(arch="joint", token_layout="slot"), dict(arch="stagewise", token_layout="slot")):
        with pytest.raises(ValueError, match="state_measured needs arch 'joint' or 'stagewise' and token_layout"):
            WAMConfig(state_measured=True, **(TINY | bad))
        with pytest.raises(ValueError, match="state_measured needs arch 'joint' or 'stagewise' and token_layout"):
            train.TrainConfig(state_measured=True, **bad)
    with pytest.raises(ValueError, match="state_measured needs arch 'joint' or 'stagewise'"):
        train.TrainConfig(state_measured=True, arch="world", token_layout="flat")
    with pytest.raises(ValueError, match="state_measured needs data with observed windows"):
        train._check_observed(train.TrainConfig(arch="stagewise", token_layout="flat", state_measured=True), None)


def test_a_joint_flow_that_reads_measurements_reads_them_only_where_weighted():
    """WAMConfig.state_measured (joint, flat): as the stage-wise state flow, no measurement is weight 0 (bitwise)
    and weight-0 values change nothing, while weighted ones change both the state and the action velocity (the
    actions read the measurements directly); the policy passes them on and says it reads them; the loss draws
    them as the stage-wise one does."""
    from models import objective

    cfg, graphdef, params, model, (z, hist, task, y) = _measured_model("joint", 7, 8)
    a = jax.random.normal(jax.random.PRNGKey(9), (3, cfg.horizon, cfg.d_a))
    none = model(z, a, 0.3, hist, task)
    chex.assert_trees_all_equal(model(z, a, 0.3, hist, task, (y, jnp.zeros((3, 2)))), none)
    w = jnp.array([1.0, 0.0])
    one = model(z, a, 0.3, hist, task, (y, w))
    chex.assert_trees_all_equal(model(z, a, 0.3, hist, task, (y.at[:, 1].set(9.0), w)), one)
    moved = model(z, a, 0.3, hist, task, (y.at[:, 0].add(1.0), w))
    assert float(jnp.abs(moved[0] - one[0]).max()) > 1e-3 and float(jnp.abs(moved[1] - one[1]).max()) > 1e-3
    norm = normalize.Normalizer(-jnp.ones(4), jnp.ones(4), -jnp.ones(2), jnp.ones(2), -jnp.ones(2), jnp.ones(2))
    pol = policy.policy(graphdef, params, norm)
    assert pol.reads_measured
    x, cond = JointChunk(z, a), Condition(hist, task)
    chex.assert_trees_all_equal(tuple(pol.field(x, 0.3, cond, (norm.z(y), w))),
                                model(z, a, 0.3, hist, norm.c(task), (norm.z(y), w)))
    plain = wam.build(dataclasses.replace(cfg, state_measured=False), 0)
    with pytest.raises(ValueError, match="does not read measured slots"):
        plain(z, a, 0.3, hist, task, (y, w))
    window = _window_batch(5)._replace(observed=jnp.full(6, 8, jnp.int32))
    k = jax.random.PRNGKey(4)
    k_ctx = jax.random.split(k, 4)[3]
    drawn = objective.measured_slots(jax.random.fold_in(k_ctx, 2), window, 4 * (1 + jnp.arange(cfg.n_slots)), 0.05)
    assert float(drawn[1].sum()) > 0
    tau = objective.sample_tau(jax.random.split(k, 4)[0], window.z.shape[:1], "uniform")
    _, k_z, k_a, _ = jax.random.split(k, 4)
    z_t, u_z = objective._path(k_z, window.z, tau)
    a_t, u_a = objective._path(k_a, window.a, tau)
    v_z, v_a = model(z_t, a_t, tau, window.history, window.task, drawn)
    n_z, n_a = u_z[0].size, u_a[0].size
    expected = (jnp.mean(jnp.square(v_z - u_z)) * n_z + jnp.mean(jnp.square(v_a - u_a)) * n_a) / (n_z + n_a)
    np.testing.assert_allclose(objective.loss(model, "joint", window, k), expected, rtol=1e-6)


def test_measured_slots_in_training_are_the_revealed_ones():
    """models.objective.measured_slots: only slots at offsets <= o are ever measured, none where o = 0 or o is
    absent; r = o at probability 1/2 and uniform on {0..o} otherwise, so with o = 8 and stride 4 both slots are
    measured at probability 1/2 + 1/18 and the first at 1/2 + 5/18; with context_noise 0 the values are the
    clean states."""
    from models import objective

    batch = _observed_batch(20000, 4, seed=1)
    z, o = batch.z, batch.observed
    offsets, key = 4 * (1 + jnp.arange(4)), jax.random.PRNGKey(2)
    y, w = objective.measured_slots(key, batch, offsets, 0.0)
    np.testing.assert_array_equal(y, z)
    w, o = np.asarray(w), np.asarray(o)
    assert set(np.unique(w)) <= {0.0, 1.0}
    assert not np.any(w[np.asarray(offsets)[None, :] > o[:, None]])
    eight = o == 8
    np.testing.assert_allclose(w[eight, 1].mean(), 0.5 + 1 / 18, atol=0.03)
    np.testing.assert_allclose(w[eight, 0].mean(), 0.5 + 5 / 18, atol=0.03)
    _, w_none = objective.measured_slots(key, batch._replace(observed=None), offsets, 0.0)
    assert not np.any(np.asarray(w_none))
    y_noisy, _ = objective.measured_slots(key, batch, offsets, 0.1)
    np.testing.assert_allclose(np.std(np.asarray(y_noisy - z)), 0.1, rtol=0.02)


def _stagewise_batch(cfg, n, rng):
    """n random windows for a TINY stage-wise model: states z [n, n_slots, 4], history, task, zero actions."""
    z = jnp.asarray(rng.normal(size=(n, cfg.n_slots, 4)), jnp.float32)
    return dataset.Batch(history=jnp.asarray(rng.normal(size=(n, 2, 4)), jnp.float32),
                         task=jnp.asarray(rng.normal(size=(n, 2)), jnp.float32), z=z, a=jnp.zeros((n, 8, 2)))


@pytest.mark.parametrize("arch", ["joint", "stagewise"])
def test_history_noise_reaches_only_the_windows_shown_a_measured_slot(arch):
    """models.objective.measured_history: windows shown no measured slot keep their history bitwise, the others
    get noise of RMS S / sqrt(3) (u ~ U(0, 1) per window); so on windows with o = 0 (no slot can be measured)
    the loss with history_noise is the loss without it, bitwise, and with o = 8 it differs; a model without
    the measured input, or a TrainConfig without state_measured, refuses the option."""
    from models import objective

    rng = np.random.default_rng(4)
    batch = _observed_batch(4000, 4, seed=1)
    w = ((4 * (1 + jnp.arange(4)))[None, :] <= batch.observed[:, None]).astype(jnp.float32)  # up to offset o
    noisy = objective.measured_history(jax.random.PRNGKey(0), batch, w, 0.9)
    shown = np.asarray(w.max(1) > 0)
    assert 0.3 < shown.mean() < 0.7
    np.testing.assert_array_equal(np.asarray(noisy)[~shown], np.asarray(batch.history)[~shown])
    added = (np.asarray(noisy) - np.asarray(batch.history))[shown]
    np.testing.assert_allclose(np.sqrt(np.mean(added**2)), 0.9 / np.sqrt(3), rtol=0.05)

    cfg = WAMConfig(arch=arch, token_layout="flat", state_measured=True, **TINY)
    model = _randomize_heads(wam.build(cfg, 0), seed=7)
    calm = _stagewise_batch(cfg, 64, rng)._replace(observed=jnp.zeros(64, jnp.int32))
    key = jax.random.PRNGKey(5)
    base = objective.loss(model, arch, calm, key)
    assert objective.loss(model, arch, calm, key, history_noise=2.0) == base
    told = calm._replace(observed=jnp.full(64, 8, jnp.int32))
    assert objective.loss(model, arch, told, key, history_noise=2.0) != objective.loss(model, arch, told, key)
    plain = _randomize_heads(wam.build(WAMConfig(arch=arch, token_layout="flat", **TINY), 0), seed=7)
    with pytest.raises(ValueError, match="history_noise needs a state_measured model"):
        objective.loss(plain, arch, calm, key, history_noise=1.0)
    with pytest.raises(ValueError, match="history_noise must be >= 0, and 0 unless state_measured"):
        train.TrainConfig(arch=arch, token_layout="flat", history_noise=1.0)
    with pytest.raises(ValueError, match="history_noise must be >= 0"):
        train.TrainConfig(arch=arch, token_layout="flat", state_measured=True, history_noise=-0.1)


def test_spliced_context_keeps_the_clean_slots_up_to_r_and_predicts_the_rest():
    """models.objective.spliced_context: about half the windows are spliced (a quarter at fraction 0.25); in a
    spliced window a prefix of the slots is the given context exactly and the rest is the state flow's prediction
    from noise plus the same noise (so with no context noise, the prediction itself); the state flow gets no
    gradient through it; and context_splice 0 leaves the training loss what it was, bitwise."""
    from models import objective

    cfg = WAMConfig(arch="stagewise", token_layout="flat", **TINY)
    model = _randomize_heads(wam.build(cfg, 0), seed=7)
    n = 4000
    rng = np.random.default_rng(2)
    batch = _stagewise_batch(cfg, n, rng)
    z = batch.z
    offsets = 4 * (1 + jnp.arange(cfg.n_slots))  # 4, 8
    key = jax.random.PRNGKey(9)
    ctx = objective.spliced_context(key, model.state, batch, offsets, z, splice=8)
    same = np.all(np.asarray(ctx == z), axis=-1)  # [n, n_slots]: slot kept
    # Kept slots form a prefix; a spliced window changes every slot after it.
    assert np.all(same[:, 1] <= same[:, 0])
    np.testing.assert_allclose(1 - same[:, 1].mean(), 0.5 * 8 / 9, atol=0.03)  # slot 1 (offset 8) predicted iff r < 8
    np.testing.assert_allclose(1 - same[:, 0].mean(), 0.5 * 4 / 9, atol=0.03)  # slot 0 (offset 4) iff r < 4
    quarter = np.all(np.asarray(objective.spliced_context(key, model.state, batch, offsets, z, 8, 0.25) == z), -1)
    np.testing.assert_allclose(1 - quarter[:, 1].mean(), 0.25 * 8 / 9, atol=0.03)
    eps = jax.random.normal(jax.random.split(key, 3)[0], z.shape)
    predicted = eps + model.state(eps, jnp.zeros(n), batch.history, batch.task)
    np.testing.assert_allclose(np.asarray(ctx)[~same], np.asarray(predicted)[~same], atol=1e-6)
    graphdef, params = nnx.split(model, nnx.Param)

    def through(p):
        m = nnx.merge(graphdef, p)
        return jnp.sum(objective.spliced_context(key, m.state, batch, offsets, z, splice=8))

    grads = jax.grad(through)(params)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads))
    full = batch._replace(a=jnp.asarray(rng.normal(size=(n, 8, 2)), jnp.float32))
    np.testing.assert_array_equal(objective.loss(model, "stagewise", full, key),
                                  objective.loss(model, "stagewise", full, key, context_splice=0))
    assert float(objective.loss(model, "stagewise", full, key, context_splice=8)) != float(
        objective.loss(model, "stagewise", full, key))
    with pytest.raises(ValueError, match="context_splice must be >= 0, and 0 unless arch is 'stagewise'"):
        train.TrainConfig(arch="joint", context_splice=8)
    for bad in ({"context_splice": 8, "splice_fraction": 0.0}, {"context_splice": 8, "splice_fraction": 1.5},
                {"splice_fraction": 0.25}):
        with pytest.raises(ValueError, match=r"splice_fraction must be in \(0, 1\], and is read only with"):
            train.TrainConfig(arch="stagewise", **bad)


def test_revealed_actions_train_the_reactions_to_the_kicks_that_measured_slots_reveal():
    """models.objective.revealed_action_weight: 1 at chunk index j where the chunk holds no kick, j <= the kick step
    (chosen before it) or a measured slot at offset q > the kick step shows it, else 0 (closed form); the
    weighted action loss is the mean over the weighted indices; with no hidden kick in the batch the joint loss is
    the plain one; with hidden kicks it differs; stage-wise models and unrecorded kicks are refused."""
    from models import objective

    offsets = jnp.array([4, 8])
    kick = jnp.array([-1, 3, 3, 7, 10], jnp.int32)
    w = jnp.array([[0, 0], [1, 0], [0, 0], [1, 0], [1, 1]], jnp.float32)
    batch = dataset.Batch(history=None, task=None, z=None, a=None, kick=kick)
    j = np.arange(12)
    expected = np.stack([np.ones(12), np.ones(12), j <= 3, j <= 7, j <= 10]).astype(np.float32)
    np.testing.assert_array_equal(objective.revealed_action_weight(batch, offsets, w, 12), expected)
    unmeasured = np.stack([np.ones(12), j <= 3, j <= 3, j <= 7, j <= 10]).astype(np.float32)
    np.testing.assert_array_equal(objective.revealed_action_weight(batch, offsets, None, 12), unmeasured)

    rng = np.random.default_rng(5)
    v, u = rng.normal(size=(2, 5, 12, 3)).astype(np.float32)
    per_index = np.mean((v - u) ** 2, axis=-1)
    np.testing.assert_allclose(objective._weighted_mse(jnp.asarray(v), jnp.asarray(u), jnp.asarray(expected)),
                               per_index[expected > 0].mean(), rtol=1e-6)

    key = jax.random.PRNGKey(6)
    window = _window_batch(5)._replace(kick=jnp.full(6, -1, jnp.int32), observed=jnp.full(6, 8, jnp.int32))
    joint = _randomize_heads(wam.build(WAMConfig(arch="joint", **TINY | {"token_layout": "flat"})), seed=4)
    plain = objective.loss(joint, "joint", window, key)
    np.testing.assert_allclose(objective.loss(joint, "joint", window, key, revealed_actions=True), plain, rtol=1e-6)
    hidden = window._replace(kick=jnp.array([0, 1, 2, 3, 5, 6], jnp.int32), observed=jnp.zeros(6, jnp.int32))
    assert abs(float(objective.loss(joint, "joint", hidden, key, revealed_actions=True))
               - float(objective.loss(joint, "joint", hidden, key))) > 1e-4
    with pytest.raises(ValueError, match="revealed_actions needs the kick step of every window"):
        objective.loss(joint, "joint", window._replace(kick=None), key, revealed_actions=True)
    with pytest.raises(ValueError, match="revealed_actions needs arch 'joint', or 'stagewise' with context_splice"):
        train.TrainConfig(arch="stagewise", revealed_actions=True)
    train.TrainConfig(arch="stagewise", revealed_actions=True, context_splice=8)


def test_stagewise_revealed_actions_train_the_reactions_that_a_clean_slot_of_the_spliced_context_reveals():
    """Stage-wise with context_splice: splice_mask marks exactly the slots spliced_context replaced (same key); the
    action weight is revealed_action_weight with the clean slots as the shown ones (a closed form per window: a
    kick at step k hides the actions past k where no clean slot has offset > k); the loss with revealed_actions
    is the plain one (to float rounding: a mean of unit weights) when no window holds a kick, and differs when
    spliced windows hide kicks; without context_splice the option is refused (clean contexts show every kick)."""
    from models import objective

    cfg = WAMConfig(arch="stagewise", token_layout="flat", **TINY)
    model = _randomize_heads(wam.build(cfg, 0), seed=3)
    n = 64
    rng = np.random.default_rng(8)
    batch = _stagewise_batch(cfg, n, rng)
    batch = batch._replace(a=jnp.asarray(rng.normal(size=(n, 8, 2)), jnp.float32),
                           kick=jnp.asarray(rng.integers(-1, 8, size=n), jnp.int32))
    z = batch.z
    offsets = 4 * (1 + jnp.arange(cfg.n_slots))  # 4, 8
    key = jax.random.PRNGKey(11)
    later = np.asarray(objective.splice_mask(key, batch, offsets, 8))
    kept = np.all(np.asarray(objective.spliced_context(key, model.state, batch, offsets, z, 8) == z), axis=-1)
    np.testing.assert_array_equal(later, ~kept)
    assert 0 < later.any(-1).mean() < 1
    clean = ~later
    reach = np.max(np.where(clean, np.asarray(offsets), 0), axis=1)  # the largest offset of a clean slot
    k = np.asarray(batch.kick)
    hidden = (k >= 0) & (reach <= k)
    expected = ~(hidden[:, None] & (np.arange(8)[None, :] > k[:, None]))
    weight = objective.revealed_action_weight(batch, offsets, jnp.asarray(clean, jnp.float32), 8)
    np.testing.assert_array_equal(np.asarray(weight), expected.astype(np.float32))
    assert hidden.any() and (~hidden & (k >= 0)).any()  # both cases occur in this batch

    spliced = {"context_splice": 8}
    calm = batch._replace(kick=jnp.full(n, -1, jnp.int32))
    np.testing.assert_allclose(objective.loss(model, "stagewise", calm, key, revealed_actions=True, **spliced),
                               objective.loss(model, "stagewise", calm, key, **spliced), rtol=1e-6)
    assert abs(float(objective.loss(model, "stagewise", batch, key, revealed_actions=True, **spliced))
               - float(objective.loss(model, "stagewise", batch, key, **spliced))) > 1e-5
    with pytest.raises(ValueError, match="revealed_actions needs arch 'joint', or 'stagewise' with context_splice"):
        objective.loss(model, "stagewise", batch, key, revealed_actions=True)


def test_revealed_only_trains_the_states_on_the_kicks_that_measured_slots_reveal(tmp_path):
    """models.objective.revealed_weight: a window's state weight is 1 where its chunk holds no kick or a measured
    slot at offset q > the kick step shows it, else 0, times Batch.state_weight; the loss with revealed_only is
    the loss at that weight, bitwise (joint: nothing is measured, so the calm windows; stage-wise with measured
    slots: the weight of the slots the loss itself draws); and data without recorded kicks is refused."""
    from models import objective

    offsets = jnp.array([4, 8])
    kick = jnp.array([-1, 3, 3, 7, 7, 4, 8], jnp.int32)  # 8: at the last slot's offset, which shows nothing of it
    w = jnp.array([[0, 0], [1, 0], [0, 0], [1, 0], [1, 1], [1, 0], [0, 0]], jnp.float32)
    batch = dataset.Batch(history=None, task=None, z=None, a=None, kick=kick)
    np.testing.assert_array_equal(objective.revealed_weight(batch, offsets, w), [1, 1, 0, 0, 1, 0, 1])
    np.testing.assert_array_equal(objective.revealed_weight(batch, offsets, None), [1, 0, 0, 0, 0, 0, 1])
    weighted = batch._replace(state_weight=jnp.array([1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0]))
    np.testing.assert_array_equal(objective.revealed_weight(weighted, offsets, w), [1, 1, 0, 0, 0, 0, 1])

    key = jax.random.PRNGKey(4)
    rng = np.random.default_rng(3)
    window = _window_batch(5)._replace(kick=jnp.asarray(rng.integers(-1, 8, size=6), jnp.int32),
                                       observed=jnp.full(6, 8, jnp.int32))
    joint = _randomize_heads(wam.build(WAMConfig(arch="joint", **TINY | {"token_layout": "flat"})), seed=3)
    np.testing.assert_array_equal(
        objective.loss(joint, "joint", window, key, revealed_only=True),
        objective.loss(joint, "joint", window._replace(state_weight=(window.kick < 0).astype(jnp.float32)), key))
    cfg = WAMConfig(arch="stagewise", token_layout="flat", state_measured=True, **TINY)
    stagewise = _randomize_heads(wam.build(cfg, 0), seed=2)
    k_ctx = jax.random.split(key, 4)[3]
    _, drawn = objective.measured_slots(jax.random.fold_in(k_ctx, 2), window, 4 * (1 + jnp.arange(cfg.n_slots)),
                                        0.05)
    weight = objective.revealed_weight(window, 4 * (1 + jnp.arange(cfg.n_slots)), drawn)
    unmeasured = objective.revealed_weight(window, 4 * (1 + jnp.arange(cfg.n_slots)), None)
    assert float(unmeasured.sum()) < float(weight.sum()) < 6  # the measured slots reveal some kicks, not all
    np.testing.assert_array_equal(objective.loss(stagewise, "stagewise", window, key, revealed_only=True),
                                  objective.loss(stagewise, "stagewise", window._replace(state_weight=weight), key))
    with pytest.raises(ValueError, match="revealed_only needs the kick step of every window"):
        objective.loss(joint, "joint", window._replace(kick=None), key, revealed_only=True)
    with pytest.raises(ValueError, match="revealed_only needs an arch with actions"):
        train.TrainConfig(arch="world", revealed_only=True)
    z, a, c = _synthetic(n_ep=2, steps=40, seed=8)
    src = tmp_path / "unrecorded.npz"
    dataset.save_latents(src, z, a, c, {"task": "push"}, forks=_forked(2, 10, 24, 4, seed=9))
    with pytest.raises(ValueError, match="revealed_only needs self-consistent chunks that record each fork's kick"):
        train.train(train.TrainConfig(data=str(src), revealed_only=True, steps=1, progress=False,
                                      out=str(tmp_path / "run")))
    kicks = np.full((2, 10), -1, np.int32)
    kicks[1, 3] = 5
    recorded = tmp_path / "recorded.npz"
    dataset.save_latents(recorded, z, a, c, {"task": "push"},
                         forks=_forked(2, 10, 24, 4, seed=9)._replace(kick=kicks))
    back = dataset.load_latents(recorded)["forks"]
    np.testing.assert_array_equal(back.kick, kicks)
    np.testing.assert_array_equal(back.take(np.array([1])).kick, kicks[1:])
    norm = normalize.fit(z, back.a, c)
    demos = dataset.to_demos(z, a, c, norm, 24, forks=back)
    assert int(dataset.window(demos, WAMConfig(arch="joint", d_z=4, d_a=2, d_c=2, horizon=24), 1, 3).kick) == 5
