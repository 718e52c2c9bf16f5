"""`fbfm coupling`: the Jacobian blocks against a full Jacobian, and the oracle distance's limits."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fbfm_jax import rollout
from fbfm_jax.apps import coupling, wiring
from fbfm_jax.masks import JointChunk
from tests.helpers import save_random_checkpoint


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("coupling_ckpts")
    save_random_checkpoint(d, "push", "joint", seed=2)
    save_random_checkpoint(d, "push", "stagewise", seed=3)
    return d


@pytest.mark.parametrize("arch", ["joint", "stagewise"])
def test_jacobian_blocks_are_the_spectral_norms_of_the_full_jacobian(ckpts, arch):
    """Each reported norm is the largest singular value of the named block of d X_hat^1 / d X^tau, cut from the
    Jacobian of the whole flattened chunk (jacfwd) by the test's own indices."""
    from models import checkpoint

    cfg = coupling.CouplingConfig(tasks=("push",), archs=(arch,), delay=4, execution=6, checkpoints=str(ckpts))
    ckpt = checkpoint.load(wiring.checkpoint_path(ckpts, "push", arch))
    model = coupling._Model(cfg, ckpt)
    mc = ckpt.config  # horizon 16, stride 4: slot 0 (offset 4) is realised within d = 4
    k = jax.random.split(jax.random.PRNGKey(0), 5)
    cond = rollout.Condition(jax.random.normal(k[0], (mc.n_hist, mc.d_z)), jax.random.normal(k[1], (mc.d_c,)))
    noise = model.noise(k[2])
    x1 = JointChunk(jax.random.normal(k[3], (mc.n_slots, mc.d_z)), jax.random.normal(k[4], (mc.horizon, mc.d_a)))
    taus = np.array([0.0, 0.5, 0.9])
    # jitted, as the screen's program calls it (op by op, its vmap of jacrev dispatched hundreds of small programs)
    norms = jax.device_get(jax.jit(model.jacobian_norms)(cond, x1, x1.z, noise, taus))
    n_z = mc.n_slots * mc.d_z

    # The endpoint's full Jacobian at flow time tau, one compiled program for every tau (op by op, jacfwd dispatched
    # hundreds of small programs).
    if arch == "joint":
        def endpoint(flat, tau):
            z, a = flat[:n_z].reshape(mc.n_slots, mc.d_z), flat[n_z:].reshape(mc.horizon, mc.d_a)
            v = model.pol.field(JointChunk(z, a), tau, cond)
            return jnp.concatenate([(z + (1 - tau) * v.z).ravel(), (a + (1 - tau) * v.a).ravel()])
    else:
        def endpoint(flat, tau):
            c, a = flat[:n_z].reshape(mc.n_slots, mc.d_z), flat[n_z:].reshape(mc.horizon, mc.d_a)
            return (a + (1 - tau) * model.pol.action_field(a, tau, cond, c)).ravel()

    jacobian = jax.jit(jax.jacfwd(endpoint))
    for i, tau in enumerate(taus):
        if arch == "joint":
            x = np.concatenate([((1 - tau) * noise[0] + tau * x1.z).ravel(),
                                ((1 - tau) * noise[1] + tau * x1.a).ravel()])
            full = np.asarray(jacobian(jnp.asarray(x, jnp.float32), jnp.float32(tau)))
            act = lambda j: n_z + j * mc.d_a  # noqa: E731 - flat index of action j's first coordinate
            rows = slice(act(4), act(10))
            slots, prefix = full[rows, : mc.d_z], full[rows, act(0) : act(4)]
            pre_rows = full[act(0) : act(4), act(0) : act(4)]
        else:
            a = ((1 - tau) * noise[1] + tau * x1.a).ravel()
            ctx = np.asarray(x1.z).ravel()
            full = np.asarray(jacobian(jnp.asarray(np.concatenate([ctx, a]), jnp.float32), jnp.float32(tau)))
            rows = slice(4 * mc.d_a, 10 * mc.d_a)
            slots, prefix = full[rows, : mc.d_z], full[rows, n_z : n_z + 4 * mc.d_a]
            pre_rows = full[: 4 * mc.d_a, n_z : n_z + 4 * mc.d_a]
        np.testing.assert_allclose(norms["fresh_from_observed_slots"][i], np.linalg.norm(slots, 2), rtol=1e-4)
        np.testing.assert_allclose(norms["fresh_from_prefix"][i], np.linalg.norm(prefix, 2), rtol=1e-4)
        np.testing.assert_allclose(norms["prefix_from_prefix"][i], np.linalg.norm(pre_rows, 2), rtol=1e-4)
    assert norms["fresh_from_observed_slots"].min() > 0  # the random field is coupled


def test_measured_input_block_is_the_spectral_norm_of_its_jacobian(tmp_path, ckpts):
    """A joint flow reading the measured slots (state_measured) gets the block fresh <- measured input: the largest
    singular value of d A_hat^1[fresh] / d Y[observed] with W = 1 on the observed slots, cut from the jacfwd of the
    whole endpoint by the test's own indices; a model without the input has no such block."""
    from models import checkpoint

    save_random_checkpoint(tmp_path, "push", "joint", seed=5, token_layout="flat", state_measured=True)
    cfg = coupling.CouplingConfig(tasks=("push",), archs=("joint",), delay=4, execution=6,
                                  checkpoints=str(tmp_path))
    ckpt = checkpoint.load(wiring.checkpoint_path(tmp_path, "push", "joint"))
    model, mc = coupling._Model(cfg, ckpt), ckpt.config
    k = jax.random.split(jax.random.PRNGKey(2), 5)
    cond = rollout.Condition(jax.random.normal(k[0], (mc.n_hist, mc.d_z)), jax.random.normal(k[1], (mc.d_c,)))
    noise = model.noise(k[2])
    x1 = JointChunk(jax.random.normal(k[3], (mc.n_slots, mc.d_z)), jax.random.normal(k[4], (mc.horizon, mc.d_a)))
    taus = np.array([0.0, 0.5])
    norms = jax.device_get(jax.jit(model.jacobian_norms)(cond, x1, None, noise, taus))  # as the screen calls it
    w = jnp.zeros(mc.n_slots).at[0].set(1.0)  # slot 0 (offset 4) is realised within d = 4

    def endpoint(flat, x, tau):
        v = model.pol.field(x, tau, cond, (flat.reshape(mc.n_slots, mc.d_z), w))
        return (x.a + (1 - tau) * v.a).ravel()

    jacobian = jax.jit(jax.jacfwd(endpoint))  # one program for every tau (op by op: hundreds of small ones)
    for i, tau in enumerate(taus):
        x = JointChunk((1 - tau) * noise[0] + tau * x1.z, (1 - tau) * noise[1] + tau * x1.a)
        full = np.asarray(jacobian(x1.z.ravel(), x, jnp.float32(tau)))
        block = full[4 * mc.d_a : 10 * mc.d_a, : mc.d_z]
        np.testing.assert_allclose(norms["fresh_from_measured_slots"][i], np.linalg.norm(block, 2), rtol=1e-4)
    assert norms["fresh_from_measured_slots"].min() > 0
    plain = coupling._Model(cfg, checkpoint.load(wiring.checkpoint_path(ckpts, "push", "joint")))
    # the blocks it returns (their names are its output's structure: traced, not run)
    assert "fresh_from_measured_slots" not in jax.eval_shape(plain.jacobian_norms, cond, x1, None, noise, taus)


@pytest.mark.parametrize("arch", ["joint", "stagewise"])
def test_instant_arm_is_fbfm_with_every_observation_before_the_first_evaluation(ckpts, arch):
    """The clock's ceiling (fbfm_instant) releases all d transitions before evaluation 0. At d = 1 the lockstep
    clock already does (released = [1, ..., 1]), so the two arms are the same computation: equal chunks. At d = 4
    the lockstep clock shows slot 0 (offset 4) only to the last evaluations, the instant one to all of them: the
    chunks differ, and the instant chunk's observed slot lies nearer the observed latent (more guided steps)."""
    from models import checkpoint

    ckpt = checkpoint.load(wiring.checkpoint_path(ckpts, "push", arch))
    k = jax.random.split(jax.random.PRNGKey(1), 5)
    for d in (1, 4):
        cfg = coupling.CouplingConfig(tasks=("push",), archs=(arch,), delay=d, kp=3.0, checkpoints=str(ckpts))
        model = coupling._Model(cfg, ckpt)
        mc = ckpt.config
        released = [np.asarray(r.released) for r in jax.tree.leaves(
            model.schedules["instant"], is_leaf=lambda x: hasattr(x, "released"))]
        assert all((r == d).all() for r in released)
        cond = rollout.Condition(jax.random.normal(k[0], (mc.n_hist, mc.d_z)), jax.random.normal(k[1], (mc.d_c,)))
        noise = model.noise(k[2])
        target = jax.random.normal(k[3], (mc.horizon, mc.d_a))
        future = 3.0 + jax.random.normal(k[4], (d, mc.d_z))  # far from the prediction: the feedback must act
        lock, inst = (jax.device_get(model.sample(m, cond, noise, target, cond.history[-1], future).x)
                      for m in ("fbfm", "fbfm_instant"))
        if d == 1:
            np.testing.assert_array_equal(inst.a, lock.a)
            np.testing.assert_array_equal(inst.z, lock.z)
        else:
            assert np.abs(inst.a - lock.a).max() > 1e-3
            seen = np.asarray(future[3])  # slot 0 is realised by transition 4
            assert np.abs(inst.z[0] - seen).mean() < np.abs(lock.z[0] - seen).mean()


def test_safeguard_reaches_the_screens_guided_field(ckpts):
    """--safeguard trust_region bounds every method's correction by rho times the native velocity's norm, as in
    `fbfm eval`: at rho 1e-9 the FBFM and RTC chunks are the unguided (NONE) chunk to 1e-5; at rho 1e9 the bound
    never binds and FBFM's chunk is the unguarded one to 1e-5; and a clip without its bound is refused."""
    from models import checkpoint

    ckpt = checkpoint.load(wiring.checkpoint_path(ckpts, "push", "joint"))
    mc = ckpt.config
    k = jax.random.split(jax.random.PRNGKey(3), 5)
    cond = rollout.Condition(jax.random.normal(k[0], (mc.n_hist, mc.d_z)), jax.random.normal(k[1], (mc.d_c,)))
    target = jax.random.normal(k[3], (mc.horizon, mc.d_a))
    future = 3.0 + jax.random.normal(k[4], (4, mc.d_z))

    def chunk(method, **guard):
        cfg = coupling.CouplingConfig(tasks=("push",), archs=("joint",), delay=4, kp=30.0, checkpoints=str(ckpts),
                                      **guard)
        model = coupling._Model(cfg, ckpt)
        return jax.device_get(model.sample(method, cond, model.noise(k[2]), target, cond.history[-1], future).x)

    free, none = chunk("fbfm"), chunk("none")
    assert np.abs(free.a - none.a).max() > 1e-2  # the feedback acts at this gain
    for method in ("fbfm", "rtc"):
        tight = chunk(method, safeguard="trust_region", rho=1e-9)
        np.testing.assert_allclose(tight.a, none.a, atol=1e-5)
        np.testing.assert_allclose(tight.z, none.z, atol=1e-5)
    loose = chunk("fbfm", safeguard="trust_region", rho=1e9)
    np.testing.assert_allclose(loose.a, free.a, atol=1e-5)
    with pytest.raises(ValueError, match="--clip: a finite number > 0 with --safeguard clip"):
        coupling.CouplingConfig(safeguard="clip")


def test_exact_context_aligns_the_replans_slots():
    """Arm (d)'s context: slots realised within the delay take the realised latent of their transition, later
    slots the delay-free replan's slot at the same env step (offset o from t0 is the replan's o - d)."""
    offsets = np.array([4, 8, 12, 16, 20, 24])
    realised = jnp.arange(8.0)[:, None] * jnp.ones((1, 2))  # realised[j]: the latent after transition j + 1
    replan = 100.0 + jnp.arange(6.0)[:, None] * jnp.ones((1, 2))
    ctx = np.asarray(coupling.exact_context(offsets, 8, 4, realised, replan))
    np.testing.assert_array_equal(ctx[:, 0], [3.0, 7.0, 100.0, 101.0, 102.0, 103.0])
    ctx = np.asarray(coupling.exact_context(offsets, 4, 4, realised[:4], replan))
    np.testing.assert_array_equal(ctx[:, 0], [3.0, 100.0, 101.0, 102.0, 103.0, 104.0])
    with pytest.raises(ValueError, match="multiple of the state stride 4"):
        coupling.exact_context(offsets, 6, 4, realised[:6], replan)


def test_inpainted_state_flow_keeps_the_observed_slots_and_is_euler_elsewhere():
    """Arm `inpaint`: no slot observed gives plain Euler (sample_unguided, bitwise); every slot observed gives y
    exactly; a field that ignores the other slots leaves the unobserved ones as plain Euler."""
    from fbfm_jax import samplers, solvers

    taus = solvers.flow_times(6)
    k = jax.random.split(jax.random.PRNGKey(3), 3)
    z0, y = jax.random.normal(k[0], (4, 3)), jax.random.normal(k[1], (4, 3))
    w = jax.random.normal(k[2], (3, 3))
    coupled = lambda z, t: jnp.tanh(z @ w) + jnp.mean(z, axis=0) * t  # noqa: E731 - reads every slot
    none, every = jnp.zeros(4, bool), jnp.ones(4, bool)
    np.testing.assert_array_equal(np.asarray(coupling.inpaint_state_flow(coupled, z0, y, none, taus)),
                                  np.asarray(samplers.sample_unguided(coupled, z0, taus)))
    np.testing.assert_array_equal(np.asarray(coupling.inpaint_state_flow(coupled, z0, y, every, taus)), np.asarray(y))
    local = lambda z, t: jnp.tanh(z @ w) * (1 + t)  # noqa: E731 - slot i's velocity reads slot i only
    some = jnp.array([True, False, True, False])
    out = np.asarray(coupling.inpaint_state_flow(local, z0, y, some, taus))
    free = np.asarray(samplers.sample_unguided(local, z0, taus))
    np.testing.assert_allclose(out[~np.asarray(some)], free[~np.asarray(some)], rtol=1e-6)
    np.testing.assert_array_equal(out[np.asarray(some)], np.asarray(y)[np.asarray(some)])


@pytest.mark.slow
def test_oracle_distance_of_fbfm_tends_to_rtc_as_the_gain_vanishes(ckpts):
    """FBFM is RTC plus a state term scaled by kp (eq. fbfm-guided-field): at kp = 1e-7 its fresh actions, hence
    its oracle distance, are RTC's; every distance and the seed spread are finite and positive. Run with a kick
    inside every launch's delay (--kick-in-delay), where the observed states differ most from the prediction."""
    cfg = coupling.CouplingConfig(tasks=("push",), archs=("joint",), episodes=2, delay=4, kp=1e-7, num_steps=4,
                                  checkpoints=str(ckpts), kick_in_delay=True)
    cell = coupling.analyse_cell(cfg, "push", "joint")
    assert cell["kick_in_delay"] is True
    dist = cell["oracle_distance"]
    assert cell["launches"] == 2 * 9  # (150 - 4 - 4 - 4) // 16 + 1 launches per 150-step episode
    np.testing.assert_allclose(dist["fbfm"], dist["rtc"], rtol=1e-4)
    np.testing.assert_allclose(cell["oracle_distance_instant"], dist["rtc"], rtol=1e-4)
    assert all(np.isfinite(v) and v > 0 for v in dist.values()) and cell["oracle_seed_spread"] > 0
    assert len(cell["jacobian"]["tau"]) == len(cell["jacobian"]["fresh_from_prefix"]) == 10


def test_temperature_scales_the_launch_noise_and_zero_makes_the_replans_one_chunk(ckpts):
    """The screen's chunk noise is the closed loop's: scaled by --temperature (bitwise the unscaled draw at 1);
    at 0 the two delay-free replans from the same state are one chunk, so the seed spread is exactly 0."""
    from models import checkpoint

    ck = checkpoint.load(ckpts / "push_joint.ckpt", task="push", arch="joint")
    key = jax.random.PRNGKey(4)
    one = coupling._Model(coupling.CouplingConfig(tasks=("push",), archs=("joint",)), ck).noise(key)
    half = coupling._Model(coupling.CouplingConfig(tasks=("push",), archs=("joint",), temperature=0.5), ck).noise(key)
    kz, ka = jax.random.split(key)
    assert np.array_equal(one[0], jax.random.normal(kz, one[0].shape)) and np.array_equal(
        one[1], jax.random.normal(ka, one[1].shape))
    np.testing.assert_array_equal(half[1], np.float32(0.5) * one[1])
    cfg = coupling.CouplingConfig(tasks=("push",), archs=("joint",), episodes=1, delay=4, num_steps=4,
                                  checkpoints=str(ckpts), temperature=0.0)
    cell = coupling.analyse_cell(cfg, "push", "joint")
    assert cell["temperature"] == 0.0 and cell["oracle_seed_spread"] == 0.0
    with pytest.raises(ValueError, match=r"--temperature: a finite number in \[0, 10.0\]; got -1.0"):
        coupling.CouplingConfig(temperature=-1.0)


def test_state_clock_schedules_are_the_closed_loops(ckpts):
    """--clock-stages state gives the stage-wise lockstep arm the schedules `fbfm eval --clock-stages state` runs
    (rollout._schedules): the clock over the state flow's evaluations, every transition before the action flow's;
    'both' keeps the split clock, and a run without a stage-wise cell refuses 'state'."""
    from models import checkpoint

    ckpt = checkpoint.load(wiring.checkpoint_path(ckpts, "push", "stagewise"))
    for stages in ("both", "state"):
        cfg = coupling.CouplingConfig(tasks=("push",), archs=("stagewise",), delay=8, clock_stages=stages,
                                      checkpoints=str(ckpts))
        mc = ckpt.config
        spec = rollout.RolloutSpec(arch="stagewise", horizon=mc.horizon, state_stride=mc.state_stride,
                                   n_hist=mc.n_hist, hist_stride=mc.hist_stride, episode_length=64, min_execution=8,
                                   num_steps=cfg.num_steps, action_steps=cfg.action_steps, clock_stages=stages)
        ours, loop = coupling._Model(cfg, ckpt).schedules["lockstep"], rollout._schedules(spec, 8)
        for a, b in zip(ours, loop, strict=True):
            np.testing.assert_array_equal(a.released, b.released)
            np.testing.assert_array_equal(a.taus, b.taus)
    assert int(ours[0].released[4]) == 4 and int(ours[1].released[0]) == 8
    with pytest.raises(ValueError, match="--clock-stages"):
        coupling.CouplingConfig(archs=("joint",), clock_stages="state")


def test_config_refuses_bad_values():
    with pytest.raises(ValueError, match="--kp: a finite number; got inf"):
        coupling.CouplingConfig(kp=float("inf"))
    with pytest.raises(ValueError, match="--tasks: one or more of push, ball_stop, push_sequence; got ball_collision"):
        coupling.CouplingConfig(tasks=("ball_collision",))
    with pytest.raises(ValueError, match=r"--episodes: an integer in \[1, 100000\]; got 0"):
        coupling.CouplingConfig(episodes=0)


def test_recorded_command_parses_back_to_the_config():
    """The command a record stores is one `fbfm coupling` accepts, and it rebuilds the same config (booleans as
    tyro's --flag / --no-flag)."""
    from fbfm_jax.apps import cli

    cfg = coupling.CouplingConfig(tasks=("push",), kp=10.0, kick_in_delay=True, name="k")
    line = coupling.command(cfg)
    assert "--kick-in-delay" in line.split() and "True" not in line.split()
    assert cli.parse(coupling.CouplingConfig, line.split()[2:], "fbfm coupling") == cfg
