"""Why the shipped WAMs fall short: a per-step behaviour-cloning reference and the WAM's prediction error.

    python -m benchmarks.diagnose_models --task push --out results/diagnose_models/push.json

On the same kind of demonstrations the WAMs are trained on, this fits a plain
MLP from (z_t, goal) to the expert's action and runs it closed loop (one
action per observation), then measures the shipped joint WAM on held-out
demonstration windows: the error of its first predicted state slot (4 steps
ahead, in cm for the object) and of its first action. A competent per-step
policy next to an imprecise chunk predictor says the chunked WAM, not the
task or the data, limits success.
"""

from __future__ import annotations

import argparse
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import optax

from benchmarks.common import ROOT, write
from fbfm_jax import rollout, samplers, solvers
from fbfm_jax.masks import JointChunk


def _demos(task: str, episodes: int, seed: int):
    from sim import data as sim_data

    out = ROOT / "data" / f"{task}_diagnose_{episodes}_{seed}"
    sim_data.generate(sim_data.DataConfig(task=task, episodes=episodes, out=str(out), seed=seed), progress=False)
    return sim_data.load(str(out))


def _mlp(key, sizes):
    params = []
    for m, o in zip(sizes[:-1], sizes[1:], strict=True):
        key, sub = jax.random.split(key)
        params.append((jax.random.normal(sub, (m, o)) / np.sqrt(m), jnp.zeros(o)))
    return params


def _apply(params, x):
    for w, b in params[:-1]:
        x = jax.nn.gelu(x @ w + b)
    w, b = params[-1]
    return x @ w + b


def behaviour_cloning(env, demo, norm, steps: int, eval_episodes: int, seed: int) -> dict:
    """Fits the MLP on (z_t, goal) -> label and runs it closed loop, undisturbed and disturbed."""
    from sim import registry
    from sim import rollout as sim_rollout

    z = np.asarray(norm.z(env.encode(jnp.asarray(demo["obs"][:, :-1]))))
    c = np.asarray(norm.c(jnp.asarray(demo["condition"])))
    x = np.concatenate([z, np.repeat(c[:, None], z.shape[1], 1)], -1).reshape(-1, z.shape[-1] + c.shape[-1])
    y = np.asarray(norm.a(jnp.asarray(demo["label"]))).reshape(-1, env.action_size)
    x, y = jnp.asarray(x), jnp.asarray(y)
    params = _mlp(jax.random.PRNGKey(seed), [x.shape[1], 256, 256, 256, env.action_size])
    tx = optax.adam(1e-3)
    opt = tx.init(params)

    @jax.jit
    def step(params, opt, key):
        i = jax.random.randint(key, (1024,), 0, x.shape[0])
        loss, grads = jax.value_and_grad(lambda p: jnp.mean((_apply(p, x[i]) - y[i]) ** 2))(params)
        updates, opt = tx.update(grads, opt)
        return optax.apply_updates(params, updates), opt, loss

    for s in range(steps):
        params, opt, loss = step(params, opt, jax.random.PRNGKey(10_000 + s))

    def policy(state):
        feats = jnp.concatenate([norm.z(env.encode(state.obs)), norm.c(env.condition(state))])
        return norm.a_inv(_apply(params, feats))

    out = {"train_mse": float(loss), "steps": steps}
    keys = jax.random.split(jax.random.PRNGKey(seed + 1), eval_episodes)
    for name, prob in (("undisturbed", 0.0), ("default_disturbance", None)):
        e = registry.load(env.name, {} if prob is None else {"disturb_prob": prob})
        res = jax.jit(jax.vmap(lambda k: sim_rollout.rollout(e, policy, e.reset(k))))(keys)
        out[f"closed_loop_success_{name}"] = float(np.mean(np.asarray(res["final_state"].metrics["success"])))
    return out


def wam_prediction(task: str, demo, env, windows: int, seed: int) -> dict:
    """The shipped joint WAM on demonstration windows: first slot and first action errors."""
    from models import checkpoint, dataset
    from models.policy import policy

    ck = checkpoint.load(ROOT / "checkpoints" / f"{task}_joint.ckpt")
    cfg, norm = ck.config, ck.normalizer
    z = np.asarray(env.encode(jnp.asarray(demo["obs"])))
    demos = dataset.to_demos(z, demo["label"], demo["condition"], norm, cfg.horizon, demo["disturb_time"],
                             cfg.condition_map)
    idx = demos.index[jax.random.randint(jax.random.PRNGKey(seed), (windows,), 0, demos.index.shape[0])]
    batch = jax.vmap(lambda et: dataset.window(demos, cfg, et[0], et[1]))(idx)
    raw_task = jnp.asarray(demo["condition"])[idx[:, 0]]
    pol = policy(ck.graphdef, ck.params, norm)

    def sample(h, c, key):
        k1, k2 = jax.random.split(key)
        x0 = JointChunk(jax.random.normal(k1, (cfg.n_slots, cfg.d_z)), jax.random.normal(k2, (cfg.horizon, cfg.d_a)))
        cond = rollout.Condition(h, c)
        return samplers.sample_unguided(lambda x, t: pol.field(x, t, cond), x0, solvers.flow_times(10))

    xs = jax.jit(jax.vmap(sample))(batch.history, raw_task, jax.random.split(jax.random.PRNGKey(seed + 2), windows))
    pred, real = env.decode(norm.z_inv(xs.z[:, 0])), env.decode(norm.z_inv(batch.z[:, 0]))
    err_cm = 100.0 * np.sqrt(np.mean(np.sum(np.square(np.asarray(pred - real)[:, 2:4]), -1)))
    return {"windows": windows, "object_coordinates": list(env.observation_names[2:4]),
            "slot0_object_position_rmse_cm": float(err_cm),
            "first_action_rmse": float(jnp.sqrt(jnp.mean(jnp.square(norm.a_inv(xs.a[:, 0]) -
                                                                    norm.a_inv(batch.a[:, 0]))))),
            "action_rms": float(jnp.sqrt(jnp.mean(jnp.square(norm.a_inv(batch.a[:, 0])))))}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="push")
    p.add_argument("--episodes", type=int, default=1024)
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--eval-episodes", type=int, default=256)
    p.add_argument("--windows", type=int, default=1024)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/diagnose_models/push.json")
    a = p.parse_args(argv)
    from models import checkpoint
    from sim import registry

    env = registry.load(a.task)
    norm = checkpoint.load(ROOT / "checkpoints" / f"{a.task}_joint.ckpt").normalizer
    demo = _demos(a.task, a.episodes, a.seed + 100)  # a seed the shipped models never trained on
    record = {"task": a.task, "demonstrations": a.episodes,
              "behaviour_cloning_mlp": behaviour_cloning(env, demo, norm, a.steps, a.eval_episodes, a.seed),
              "joint_wam_on_heldout_windows": wam_prediction(a.task, demo, env, a.windows, a.seed)}
    print(record)
    write(pathlib.Path(a.out), record, "benchmarks.diagnose_models")


if __name__ == "__main__":
    main()
