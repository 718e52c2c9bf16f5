"""Invariants of the closed loop (pure-JAX point mass, random untrained fields)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fbfm_jax import clock, masks, rollout, samplers
from fbfm_jax import feedback as fb
from fbfm_jax.masks import JointChunk
from tests.helpers import count_traces, mlp_field, tree_equal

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


def _simulate(z0, actions):
    """The point mass of `_env` in closed form, in float32 as the library runs it: latents after each action."""
    p, v, out = z0[:2], z0[2:], [z0]
    for a in actions:
        v = np.float32(0.9) * v + np.float32(0.1) * np.clip(a, -1, 1)
        p = p + np.float32(0.1) * v
        out.append(np.concatenate([p, v]))
    return np.stack(out)


def _check_log(res, steps):
    """The log is the environment's trajectory under the executed chunks, each step logged once."""
    z, act, waves = (np.asarray(x) for x in (res.log.z, res.log.action, res.waves.a_hat))
    for b, n in enumerate(steps):
        assert int(res.log.t[b]) == n
        # Re-simulated from z[0] and the logged actions. Same float32 operations in the same order: only
        # XLA's evaluation of them may differ (observed: 1 ulp, 1.2e-7 at |z| <= 2); atol 1e-6 is 8 ulp, far
        # below the effect of any slip: the same actions applied one step late differ by > 1e-3.
        np.testing.assert_allclose(z[b, : n + 1], _simulate(z[b, 0], act[b, :n]), rtol=0, atol=1e-6)
        assert np.abs(z[b, 1 : n + 1] - _simulate(z[b, 0], np.concatenate([act[b, :1] * 0, act[b, : n - 1]]))[1:]
                      ).max() > 1e-3
        assert not np.any(z[b, n + 1 :]) and not np.any(act[b, n:])  # nothing beyond the executed steps
        # Wave w executes its committed overlap (the previous chunk aligned to this one), then its own actions
        # delay .. s - 1: bitwise the chunks' values (decode_action is the identity).
        s = int(res.waves.t[b, 1] - res.waves.t[b, 0])
        for w in range(waves.shape[1]):
            t0, d = int(res.waves.t[b, w]), int(res.waves.delay[b, w])
            assert t0 == w * s and d == (0 if w == 0 else int(res.waves.delay[b, 1]))
            ran = np.concatenate([np.asarray(res.waves.committed[b, w, :d]), waves[b, w, d:s]])
            np.testing.assert_array_equal(act[b, t0 : t0 + s], ran)
            if w:  # the committed overlap is the previous chunk from its execution horizon on
                np.testing.assert_array_equal(res.waves.committed[b, w, : H - s], waves[b, w - 1, s:])


def test_log_is_the_closed_form_trajectory_of_the_executed_chunks(joint_runs):
    # Every executed step was logged once: T / s waves of s actions.
    _check_log(joint_runs, [6 * 8] * 3)


def _history_copying_policy():
    """A joint policy whose state slots land exactly on its history tokens (slot i on token min(i, n_hist - 1)).

    v_z = (target - x_z) / (1 - tau) makes x_z - target shrink by (1 - h / (1 - tau)) per Euler step, 0 at the
    last one; its actions come from a random field conditioned on the history, so that the world moves.
    """
    f = mlp_field(jax.random.PRNGKey(0), H * DA, width=48, cond_dim=3 * DZ)

    def field(x, tau, cond):
        target = jnp.concatenate([cond.history, cond.history[-1:]])
        return JointChunk((target - x.z) / (1.0 - tau), f(x.a.ravel(), tau, cond.history.ravel()).reshape(H, DA))

    return rollout.JointPolicy(field=field, decode_action=lambda a: a, action_size=DA)


def test_history_matches_the_log():
    """The history the model is conditioned on at each launch is the logged trajectory at the times the wave
    records (padding: the reset latent), read out through a policy that copies its history into its slots.
    Mode NONE (no guidance: the slots are the native flow's), several (delay, execution) pairs."""
    pairs = ((8, 8), (3, 8), (5, 11))
    ps = [rollout.rollout_params(H, mode=masks.Mode.NONE, delay=d, execution=s) for d, s in pairs]
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(len(pairs))])
    res = jax.jit(lambda p, k: rollout.evaluate(_history_copying_policy(), _env(), _spec(), p, k))(
        jax.tree.map(lambda *x: jnp.stack(x), *ps), keys)
    _check_log(res, [6 * s for _, s in pairs])
    assert int(res.promotion_mismatches.sum()) == 0
    z, ht, z_hat = np.asarray(res.log.z), np.asarray(res.waves.history_t), np.asarray(res.waves.z_hat)
    slots = [0, 1, 2, 2]  # slot i copies token min(i, 2)
    for b, (_, s) in enumerate(pairs):
        for w in range(ht.shape[1]):
            times = ht[b, w, ::4]  # the tokens: every hist_stride-th entry, newest = the launch
            assert times[-1] == w * s
            tokens = z[b, np.maximum(times, 0)]  # padding (-1) repeats z[0]
            # The last Euler step computes x + h (y - x) / h with h = 1/8 (exact): y up to the rounding of
            # y - x and of the sum, |x - y| / 8 + |y| ulps (|.| <= 3 here): < 1e-6.
            np.testing.assert_allclose(z_hat[b, w], tokens[slots], rtol=0, atol=1e-6, err_msg=f"row {b}, wave {w}")
            # One step off in time would be seen (the point moves by > 1e-3 per step).
            later = z[b, np.where(times >= 0, times + 1, 0)]
            assert np.abs(z_hat[b, w] - later[slots]).max() > 1e-3


def _bid_candidates(policy, spec, key, res, w):
    """BID's candidates of wave w, rebuilt from the wave's record: launch conditioning from the logged history,
    the committed prefix, the wave's noise keys, sampled natively (mode NONE) without the world."""
    t0, delay = res.waves.t[0, w], res.waves.delay[0, w]
    hist_z = res.log.z[0][jnp.maximum(res.waves.history_t[0, w], 0)]  # shown equal in test_history_matches_the_log
    cond = rollout.Condition(history=hist_z[::4], task=jnp.zeros(2))
    committed = res.waves.committed[0, w]
    constraints = samplers.Constraints(
        action_target=committed, action_weight=(jnp.arange(H) < delay).astype(jnp.float32),
        feedback=fb.feedback_init(res.log.z[0, t0], N, DZ, H), offsets=clock.slot_offsets(N, STRIDE))
    none = samplers.guidance_params(mode=masks.Mode.NONE)
    keys = jax.random.split(jax.random.fold_in(rollout.split_episode_key(key)[1], w), spec.bid_samples)

    def one(k):
        x0 = rollout.initial_noise(k, (N, DZ), (H, DA))
        return rollout._sample(policy, spec, none, cond, constraints, delay, x0, None, None, committed).x

    return jax.vmap(one)(keys)


@pytest.mark.slow
def test_stagewise_modes_pair_and_bid_picks_the_most_coherent_candidate():
    keys = jnp.stack([jax.random.PRNGKey(5)] * 3)
    modes = [masks.Mode.NONE, masks.Mode.RTC, masks.Mode.FBFM]
    res = jax.jit(lambda p, k: rollout.evaluate(_stagewise_policy(), _env(), _spec("stagewise"), p, k))(
        _params(modes), keys)
    # Paired: the first chunk is awaited (delay 0: no prefix, no feedback), so the first wave is bitwise the
    # same in every mode, and so is what it executes.
    assert [int(d) for d in res.waves.delay[0]] == [0] + [8] * 5
    for m in (1, 2):
        np.testing.assert_array_equal(res.waves.z_hat[0, 0], res.waves.z_hat[m, 0])
        np.testing.assert_array_equal(res.waves.a_hat[0, 0], res.waves.a_hat[m, 0])
        np.testing.assert_array_equal(res.log.z[0, : 8 + 1], res.log.z[m, : 8 + 1])
    # Stage-wise RTC guides only the action flow: wave 1 launches on the same history (t <= 8) and noise, so
    # its state flow is NONE's bitwise; its actions are not.
    np.testing.assert_array_equal(res.waves.z_hat[0, 1], res.waves.z_hat[1, 1])
    assert float(jnp.abs(res.waves.a_hat[0, 1] - res.waves.a_hat[1, 1]).max()) > 1e-2
    err = np.asarray(res.waves.prefix_error[:, 1:]).mean(axis=1)
    assert err[1] < 0.1 * err[0]  # RTC follows the committed prefix
    # The flow times of every evaluation: 8 state steps k / 8, then 6 action steps k / 6.
    taus = np.concatenate([np.arange(8) / 8, np.arange(6) / 6])
    np.testing.assert_allclose(res.waves.diagnostics.tau, np.broadcast_to(taus, (3, 6, 14)), rtol=0, atol=1e-7)

    # BID: each wave's chunk is, of its candidates, the one of least backward loss sum_i w_i |a_i - Y_i|^2.
    spec, key, policy = _spec(bid_samples=4), jax.random.PRNGKey(5), _joint_policy()
    bid = jax.jit(lambda p, k: rollout.evaluate(policy, _env(), spec, p, k))(_params([masks.Mode.NONE]), key[None])
    rebuild = jax.jit(lambda w: _bid_candidates(policy, spec, key, bid, w))
    picks = []
    for w in range(spec.num_waves):
        cands = rebuild(w)
        a, committed = np.asarray(cands.a, np.float64), np.asarray(bid.waves.committed[0, w], np.float64)
        d = int(bid.waves.delay[0, w])
        weight = (np.arange(H) < d)[:, None]  # the "zeros" schedule: 1 on the committed prefix, 0 elsewhere
        loss = np.sum(weight * (a - committed) ** 2, axis=(1, 2))
        best = int(np.argmin(loss))  # wave 0 (no prefix): all losses 0, the first candidate
        if w:  # a clear winner: no tie that rounding could break either way
            assert np.sort(loss)[1] - loss[best] > 1e-3 * loss[best]
            np.testing.assert_allclose(bid.waves.prefix_error[0, w], np.sqrt(loss[best] / (d * DA)), rtol=1e-5)
        # The record is that candidate (up to float32 rounding of a batched vs a rebuilt solve: chunk values
        # <= 5, observed <= 5e-7), and no other candidate (each lies > 0.1 away).
        for field in ("a", "z"):
            rec, c = np.asarray(getattr(bid.waves, field + "_hat")[0, w]), np.asarray(getattr(cands, field))
            dist = np.abs(c - rec).max(axis=(1, 2))
            assert dist[best] < 1e-5 and np.delete(dist, best).min() > 0.1, (w, field, dist)
        picks.append(best)
    assert len(set(picks[1:])) > 1  # the selection is no fixed index (not "always the first candidate")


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


def test_encoder_stride_refreshes_slots_at_aligned_offsets():
    """The rolling causal target in the closed loop, its stride a traced knob (one program for all three):
    with stride 2 each 4-transition slot is refreshed twice while its span executes and the state mask opens
    at the second transition; with stride 3, off the slots' grid, at transitions 3 (slot 0) and 6 (slot 1)."""
    strides = (0, 2, 3)
    ps = [rollout.rollout_params(H, mode=masks.Mode.FBFM, encoder_stride=e) for e in strides]
    res = jax.jit(lambda p, k: rollout.evaluate(_joint_policy(), _env(), _spec(), p, k))(
        jax.tree.map(lambda *x: jnp.stack(x), *ps), jnp.stack([jax.random.PRNGKey(7)] * 3))
    # Wave 1: 8 evaluations over the 8 committed transitions, lockstep: evaluation k sees k + 1 of them.
    d = res.waves.diagnostics
    np.testing.assert_array_equal(d.released[:, 1], np.broadcast_to(np.arange(1, 9), (3, 8)))
    np.testing.assert_array_equal(d.version[:, 1], [[0, 0, 0, 1, 1, 1, 1, 2], [0, 1, 1, 2, 2, 3, 3, 4],
                                                    [0, 0, 1, 1, 1, 2, 2, 2]])
    np.testing.assert_array_equal(d.active_z[:, 1], [[0, 0, 0, 4, 4, 4, 4, 8], [0, 4, 4, 4, 4, 8, 8, 8],
                                                     [0, 0, 4, 4, 4, 8, 8, 8]])
    with pytest.raises(ValueError, match=r"encoder_stride must lie in \[0, 16\]"):
        rollout.rollout_params(H, encoder_stride=17)


def test_stagewise_clock_over_the_state_flow_only():
    """clock_stages="state" (LingBot-VA): all 8 committed transitions are released during the 8 state
    evaluations, so every action evaluation sees all of them; "both" spreads them over the 8 + 6."""
    state = jax.jit(lambda p, k: rollout.evaluate(_stagewise_policy(), _env(), _spec("stagewise", clock_stages="state"),
                                                  p, k))(_params([masks.Mode.FBFM]), jax.random.PRNGKey(5)[None])
    np.testing.assert_array_equal(state.waves.diagnostics.released[0, 1], list(range(1, 9)) + [8] * 6)
    # Both slots are installed before the action flow starts: it reads the refreshed context of both.
    assert int(state.waves.diagnostics.version[0, 1, 8]) == 2
    # "both", by its schedules (test_stagewise_modes_pair_and_bid... runs that rollout): one lockstep clock over
    # the 14 evaluations, so the last state evaluation (7) has seen 5 transitions and slot 2 (8) comes later.
    rz, ra = rollout._schedules(_spec("stagewise"), 8)
    both = np.concatenate([rz.released[:-1], ra.released[:-1]])
    np.testing.assert_array_equal(both, clock.lockstep_clock(14, 8)[:14])
    assert int(rz.released[7]) == 5 and int(rz.released[8]) == int(ra.released[0])
    with pytest.raises(ValueError, match="clock_stages"):
        _spec("stagewise", clock_stages="action")
    with pytest.raises(ValueError, match="clock_stages='state' needs arch='stagewise'"):
        _spec("joint", clock_stages="state")


def test_zero_gains_and_safeguard_none_are_the_proportional_loop():
    """Rows that carry the PID law at ki = kd = 0 and the safeguard "none" are the default rows: bitwise
    under op-by-op execution (their arithmetic is a selection of the proportional values); two waves,
    so that the second solves under committed actions and arriving feedback."""
    spec = rollout.RolloutSpec(arch="joint", horizon=H, state_stride=STRIDE, n_hist=3, hist_stride=4,
                               episode_length=16, min_execution=8, num_steps=4)
    default = rollout.rollout_params(H, kp=2.0)
    zero = rollout.rollout_params(H, kp=2.0, ki=0.0, kd=0.0, safeguard="none", rho=0.5, clip=0.1)
    with jax.disable_jit():
        a, b = (rollout.episode(_joint_policy(), _env(), spec, p, jax.random.PRNGKey(3)) for p in (default, zero))
    assert float(jnp.abs(a.waves.diagnostics.correction_z[1]).max()) > 0  # the second wave is guided by states
    assert tree_equal(a, b)


def test_a_sweep_over_gains_and_safeguards_is_one_program():
    """ki, kd, rho, clip and the safeguard selection are rows of one batch: one trace for two sweeps."""
    f = jax.jit(lambda p, k: rollout.evaluate(_joint_policy(), _env(), _spec(), p, k))

    def sweep(rows):
        ps = [rollout.rollout_params(H, kp=50.0, **r) for r in rows]
        return jax.tree.map(lambda *x: jnp.stack(x), *ps)

    first = [dict(safeguard="none", clip=4.0, ki=0.0, kd=0.0), dict(safeguard="trust_region", rho=0.5, clip=4.0,
             ki=0.0, kd=0.0), dict(safeguard="clip", clip=4.0, ki=0.0, kd=0.0), dict(safeguard="clip", clip=4.0,
             ki=1.0, kd=0.02)]
    second = [dict(r, rho=2.0, ki=0.5) for r in first]
    keys = jnp.stack([jax.random.PRNGKey(7)] * 4)
    inputs = [sweep(rows) for rows in (first, second)]  # built first: only the program's traces are counted
    with count_traces() as traces:
        res = [f(p, keys) for p in inputs]
        jax.block_until_ready(res)
    assert traces["n"] == 1
    for r in res:
        d = r.waves.diagnostics
        assert not bool(d.guarded[0].any()) and bool(d.guarded[1:].any(axis=(1, 2)).all())
        # The clip bounds each generated token by max(clip, its native norm; below 4 for this field): Euler
        # lands on the last clipped endpoint. Unguarded, the gain drives the actions far beyond.
        norm = lambda x: float(jnp.linalg.norm(x, axis=-1).max())  # noqa: E731
        assert norm(r.waves.a_hat[2:]) <= 4.0 * (1 + 1e-6) and norm(r.waves.z_hat[2:]) <= 4.0 * (1 + 1e-6)
        assert norm(r.waves.z_hat[0]) > 100.0
    assert not tree_equal(res[0].waves.a_hat[3], res[1].waves.a_hat[3])  # ki reached the sampler


def test_the_model_is_told_the_delay_only_under_state_feedback():
    """Condition.observed is the wave's delay in FBFM and 0 in NONE and RTC and in the awaited first wave. A
    field whose action velocity is `observed` has the identity as its endpoint Jacobian, so the guidance (hard
    prefix, schedule "zeros") leaves the actions after the delay alone and they move by exactly `observed` from
    the episode's paired noise: a_hat(mode) - a_hat(NONE) = observed(mode) there, in every wave. `told`
    overrides the default both ways."""

    def field(x, tau, cond):
        o = jnp.zeros(()) if cond.observed is None else cond.observed.astype(jnp.float32)
        return JointChunk(jnp.zeros_like(x.z), jnp.full_like(x.a, o))

    policy = rollout.JointPolicy(field=field, decode_action=lambda a: a, action_size=DA)
    modes = [masks.Mode.NONE, masks.Mode.RTC, masks.Mode.FBFM, masks.Mode.FBFM, masks.Mode.RTC, masks.Mode.FBFM]
    delays = [8, 8, 8, 4, 8, 8]
    told = [None, None, None, None, True, False]  # the last two: the ablations rtc_told and fbfm_untold
    ps = [rollout.rollout_params(H, mode=m, delay=d, told=o) for m, d, o in zip(modes, delays, told, strict=True)]
    params = jax.tree.map(lambda *x: jnp.stack(x), *ps)
    keys = jnp.stack([jax.random.PRNGKey(5)] * len(modes))
    res = jax.jit(lambda p, k: rollout.evaluate(policy, _env(), _spec(), p, k))(params, keys)
    shift = (res.waves.a_hat - res.waves.a_hat[:1])[:, :, 8:]  # [modes, W, H - 8, d_a]: after every delay
    expect = np.array([0, 0, 8, 4, 8, 0], np.float32)[:, None] * (np.arange(shift.shape[1]) > 0)[None]
    np.testing.assert_allclose(shift, np.broadcast_to(expect[..., None, None], shift.shape), atol=1e-5)
    assert res.waves.a_hat.shape[1] >= 3  # several guided waves are checked


def test_temperature_scales_the_initial_noise_of_every_chunk_in_one_compile():
    """A field with zero velocity leaves every chunk at its initial noise x0 = temperature * N(0, I) (mode NONE),
    and the chunk keys depend on the episode and the wave only, not on the states: a_hat(T) = T * a_hat(1) in
    every wave. T = 1 is the default, bitwise; T = 0 makes every chunk exactly zero; changing T does not
    retrace; a negative T is refused by name and range."""

    def field(x, tau, cond):
        return jax.tree.map(jnp.zeros_like, x)

    policy = rollout.JointPolicy(field=field, decode_action=lambda a: a, action_size=DA)
    temps = [1.0, 0.5, 0.0, 2.0]
    f = jax.jit(lambda p, k: rollout.evaluate(policy, _env(), _spec(), p, k))
    keys = jnp.stack([jax.random.PRNGKey(11)] * len(temps))
    default = _params([masks.Mode.NONE] * len(temps))
    scaled = jax.tree.map(lambda *x: jnp.stack(x), *[
        rollout.rollout_params(H, mode=masks.Mode.NONE, temperature=t) for t in temps])
    with count_traces() as traces:
        res = f(scaled, keys)
        ref = f(default, keys)
        jax.block_until_ready((res, ref))
    assert traces["n"] == 1
    a = np.asarray(res.waves.a_hat)  # [T, W, H, d_a]
    np.testing.assert_array_equal(a[0], np.asarray(ref.waves.a_hat[0]))
    assert np.abs(a[0]).max() > 0.5  # the noise is there to be scaled
    np.testing.assert_array_equal(a[2], np.zeros_like(a[2]))
    for i, t in enumerate(temps):
        np.testing.assert_allclose(a[i], np.float32(t) * a[0], rtol=1e-6, atol=0)
    # T = 1 draws bitwise the noise drawn before the temperature existed (1.0 * x is x in IEEE arithmetic).
    key = jax.random.PRNGKey(3)
    kz, ka = jax.random.split(key)
    x0 = rollout.initial_noise(key, (N, DZ), (H, DA), jnp.float32(1.0))
    assert tree_equal(x0, JointChunk(jax.random.normal(kz, (N, DZ)), jax.random.normal(ka, (H, DA))))
    with pytest.raises(ValueError, match=r"temperature must lie in \[0.0, 10.0\]"):
        rollout.rollout_params(H, temperature=-0.1)
