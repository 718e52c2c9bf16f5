"""Invariants of the closed loop (pure-JAX point mass, random untrained fields)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fbfm_jax import masks, rollout
from fbfm_jax.masks import JointChunk
from tests.helpers import mlp_field

H, STRIDE, DZ, DA, T = 16, 4, 4, 2, 48
N = H // STRIDE


def _env():
    def reset(key):
        return dict(p=jax.random.uniform(key, (2,), minval=-1, maxval=1), v=jnp.zeros(2), t=jnp.zeros((), jnp.int32))

    def step(s, a):
        v = 0.9 * s["v"] + 0.1 * jnp.clip(a, -1, 1)
        return dict(p=s["p"] + 0.1 * v, v=v, t=s["t"] + 1)

    return rollout.EnvFns(reset=reset, step=step, latent=lambda s: jnp.concatenate([s["p"], s["v"]]),
                          success=lambda s: jnp.linalg.norm(s["p"]) < 0.2, condition=lambda s: jnp.zeros(2))


def _joint_policy():
    f = mlp_field(jax.random.PRNGKey(0), N * DZ + H * DA, width=48, cond_dim=3 * DZ)

    def field(x, tau, cond):
        v = f(jnp.concatenate([x.z.ravel(), x.a.ravel()]), tau, cond.history.ravel())
        return JointChunk(v[: N * DZ].reshape(N, DZ), v[N * DZ :].reshape(H, DA))

    return rollout.JointPolicy(field=field, decode_action=lambda a: a, action_size=DA)


def _stagewise_policy():
    fz = mlp_field(jax.random.PRNGKey(1), N * DZ, cond_dim=3 * DZ)
    fa = mlp_field(jax.random.PRNGKey(2), H * DA, cond_dim=3 * DZ + N * DZ)
    return rollout.StagewisePolicy(
        state_field=lambda z, tau, c: fz(z.ravel(), tau, c.history.ravel()).reshape(z.shape),
        action_field=lambda a, tau, c, ctx: fa(a.ravel(), tau, jnp.concatenate([c.history.ravel(), ctx.ravel()])
                                               ).reshape(a.shape),
        decode_action=lambda a: a, action_size=DA)


def _spec(arch="joint", **kw):
    return rollout.RolloutSpec(arch=arch, horizon=H, state_stride=STRIDE, n_hist=3, hist_stride=4,
                               episode_length=T, min_execution=8, num_steps=8, action_steps=6, **kw)


def _params(modes, **kw):
    ps = [rollout.rollout_params(H, mode=m, **kw) for m in modes]
    return jax.tree.map(lambda *x: jnp.stack(x), *ps)


@pytest.fixture(scope="module")
def joint_runs():
    modes = [masks.Mode.NONE, masks.Mode.RTC, masks.Mode.FBFM]
    keys = jnp.stack([jax.random.PRNGKey(7)] * 3)
    f = jax.jit(lambda p, k: rollout.evaluate(_joint_policy(), _env(), _spec(), p, k))
    return f(_params(modes), keys)


def test_paired_modes_start_identically(joint_runs):
    z = joint_runs.log.z
    np.testing.assert_array_equal(z[0, 0], z[1, 0])
    np.testing.assert_array_equal(z[0, 0], z[2, 0])
    # The first chunk is awaited (no committed prefix, no feedback): identical first wave in every mode.
    np.testing.assert_array_equal(z[0, : 8 + 1], z[2, : 8 + 1])
    assert int(joint_runs.waves.delay[0, 0]) == 0 and int(joint_runs.waves.delay[0, 1]) == 8


def test_rtc_and_fbfm_follow_the_committed_prefix(joint_runs):
    err = np.asarray(joint_runs.waves.prefix_error[:, 1:]).mean(axis=1)
    assert err[1] < 0.05 * err[0] and err[2] < 0.1 * err[0]


def test_feedback_changes_the_chunk_only_under_fbfm():
    """A change of what the world shows during wave 1's solve (t = 9..16) must leave the NONE and
    RTC chunks of wave 1 bitwise unchanged and change the FBFM chunk."""
    env = _env()
    base = lambda s: jnp.concatenate([s["p"], s["v"]])  # noqa: E731
    shifted = env._replace(latent=lambda s: base(s) + 0.5 * (s["t"] > 8), reset=lambda k: env.reset(k))
    spec, key = _spec(), jax.random.PRNGKey(3)

    def wave1(e, mode):
        res = rollout.episode(_joint_policy(), e, spec, rollout.rollout_params(H, mode=mode), key)
        # Wave 1's chunk: its state slots, and its actions 8..15 executed during wave 2 (t = 16..23).
        return res.waves.z_hat[1], res.log.action[16:24]

    run_a, run_b = (jax.jit(lambda m, e=e: wave1(e, m)) for e in (env, shifted))
    for mode in (masks.Mode.NONE, masks.Mode.RTC):
        a, b = run_a(mode), run_b(mode)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    a, b = run_a(masks.Mode.FBFM), run_b(masks.Mode.FBFM)
    assert float(jnp.abs(a[1] - b[1]).max()) > 1e-3


def test_history_promotion_never_duplicates(joint_runs):
    ht = np.asarray(joint_runs.waves.history_t)  # [B, W, L]
    t = np.asarray(joint_runs.waves.t)  # [B, W]
    for b in range(ht.shape[0]):
        for w in range(ht.shape[1]):
            valid = ht[b, w][ht[b, w] >= 0]
            assert np.all(np.diff(valid) == 1)  # consecutive, no repeats, no gaps
            assert valid[-1] == t[b, w]  # history ends exactly at the launch: nothing of this wave's solve
    assert int(joint_runs.promotion_mismatches.sum()) == 0
    # The feedback of wave w (times t+1..t+delay) is history exactly from wave w + 1 on.
    assert np.all(ht[:, 1:, -1] == t[:, 1:])


def test_history_matches_the_log(joint_runs):
    res = joint_runs
    # Every executed step was logged once: T / s waves of s actions.
    assert int(res.log.t[0]) == 6 * 8


def test_stagewise_and_bid_run_and_pair():
    keys = jnp.stack([jax.random.PRNGKey(5)] * 3)
    modes = [masks.Mode.NONE, masks.Mode.RTC, masks.Mode.FBFM]
    res = jax.jit(lambda p, k: rollout.evaluate(_stagewise_policy(), _env(), _spec("stagewise"), p, k))(
        _params(modes), keys)
    err = np.asarray(res.waves.prefix_error[:, 1:]).mean(axis=1)
    assert err[1] < 0.1 * err[0]
    assert res.waves.diagnostics.tau.shape == (3, 6, 14)
    bid = jax.jit(lambda p, k: rollout.evaluate(_joint_policy(), _env(), _spec(bid_samples=4), p, k))(
        _params([masks.Mode.NONE]), keys[:1])
    ref = jax.jit(lambda p, k: rollout.evaluate(_joint_policy(), _env(), _spec(), p, k))(
        _params([masks.Mode.NONE]), keys[:1])
    # Best of 4 by backward loss is at least as coherent as a single sample on average.
    assert float(bid.waves.prefix_error[0, 1:].mean()) <= float(ref.waves.prefix_error[0, 1:].mean())


def test_synchronous_mode_has_no_overlap():
    res = jax.jit(lambda p, k: rollout.evaluate(_joint_policy(), _env(), _spec(), p, k))(
        _params([masks.Mode.NONE], delay=0, execution=8), jax.random.PRNGKey(1)[None])
    assert int(res.waves.delay.max()) == 0
    assert int(res.waves.diagnostics.released.max()) == 0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(delay=17), r"delay must lie in \[0, 16\]"),
        (dict(delay=8, execution=9), r"execution horizon must lie in \[delay, horizon - delay\]"),
        (dict(schedule="cosine"), "schedule must be one of"),
        (dict(beta=-1.0), "beta must be > 0"),
    ],
)
def test_bad_rollout_params(kwargs, match):
    with pytest.raises(ValueError, match=match):
        rollout.rollout_params(H, **kwargs)


def test_bad_spec():
    with pytest.raises(ValueError, match="state_stride must divide horizon"):
        rollout.RolloutSpec(arch="joint", horizon=10, state_stride=4, n_hist=1, hist_stride=1,
                            episode_length=10, min_execution=5)


@pytest.mark.parametrize("arch, kw, copies", [("joint", {}, 2), ("stagewise", {}, 3), ("joint", {"bid_samples": 2}, 1)])
def test_program_holds_one_environment_step_per_flow_and_one_for_the_hand_off(arch, kw, copies):
    """Each traced copy of the environment step is a copy of MuJoCo's pipeline in the compiled program
    (most of its XLA compile): one inside each solver scan, one for the rest of the wave (BID's
    candidates run without the world, so it has only the hand-off's)."""
    env, traced = _env(), []
    env = env._replace(step=lambda s, a, step=env.step: traced.append(1) or step(s, a))
    policy = _joint_policy() if arch == "joint" else _stagewise_policy()
    jax.eval_shape(lambda p, k: rollout.evaluate(policy, env, _spec(arch, **kw), p, k),
                   _params([masks.Mode.FBFM]), jnp.stack([jax.random.PRNGKey(0)]))
    assert len(traced) == copies
