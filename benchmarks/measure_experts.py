"""Measure the scripted experts' success rates, undisturbed and disturbed, with Wilson intervals.

``python -m benchmarks.measure_experts --episodes 256`` runs every task on the same
seeded initial states: the expert without disturbance, the expert with a
disturbance in every episode (``disturb_prob = 1`` with the task's default
magnitude and window), a do-nothing baseline (zero actions, no disturbance)
that shows the task is not solved by the dynamics alone, and the expert with
its actions executed 8 steps late (undisturbed and disturbed), which shows how
much an 8-action inference delay costs without state feedback; and the
*chunked planner*: the expert run on a kick-blind copy of the simulator (a
perfect world model that cannot foresee a kick) plans each chunk, of which 8
actions are executed open loop, with no delay or with an 8-action delay
covered by the previous chunk's committed actions (the setting of every
delayed method): the success a perfect world-action model would reach, so
what the learned models lose to it is theirs, not the delay's. It
writes ``results/sim/experts.json`` and ``results/sim/experts.md``.
For ball_collision (no agent) "success" is "the balls collided".
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import pathlib
import platform
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fbfm_jax.apps import provenance
from fbfm_jax.stats import wilson_interval
from sim import registry
from sim.disturbance import NO_DISTURBANCE, without_future_kick
from sim.env import MjxTask
from sim.rollout import rollout

DELAY = 8  # the WAMs' default inference delay, in actions


def _rate(flags: np.ndarray) -> dict[str, Any]:
    k, n = int(flags.sum()), int(flags.size)
    low, high = wilson_interval(k, n)
    return {"success": k / n, "successes": k, "episodes": n, "wilson95": [low, high]}


def make_evaluator(env: MjxTask, action_delay: int = 0):
    """Jitted ``(keys, disturbed, passive) -> (success [N, T+1], disturb_time [N])``.

    ``keys`` [N] PRNG keys, ``disturbed`` and ``passive`` [N] bool.

    ``env`` must have ``disturb_prob = 1``; undisturbed episodes have their
    disturbance removed (same initial state, ``disturb_time = -1``); passive
    episodes execute zero actions instead of the expert's; with ``action_delay``
    the expert's actions are executed that many steps late.
    """
    expert = registry.get_expert(env)

    def episode(key, disturbed, passive):
        state = env.reset(key)
        info = {
            **state.info,
            "disturb_time": jnp.where(disturbed, state.info["disturb_time"], NO_DISTURBANCE),
        }
        state = state.replace(info=info)
        policy = lambda s: jnp.where(passive, 0.0, expert(s))  # noqa: E731
        records = rollout(env, policy, state, action_delay=action_delay)
        return records["success"], info["disturb_time"]

    return jax.jit(jax.vmap(episode))


def make_chunked_evaluator(env: MjxTask, execution: int, delay: int):
    """Jitted ``(keys, disturbed) -> success [N, T+1]`` of the kick-blind chunked planner.

    Every ``execution`` steps a chunk is planned from the current state on a
    copy of the simulator without the episode's future kick: the ``delay``
    actions already committed are simulated first, then the expert for
    ``execution`` steps; those are executed from ``delay`` steps on. The first
    chunk is awaited (as the evaluations' first chunk is) and covers its own
    delay with the expert's plan.
    """
    expert = registry.get_expert(env)

    def plan(state, committed, length):
        """The committed actions [n, d_a], then the expert's, simulated kick-blind: [length, d_a] actions."""
        n = committed.shape[0]

        def step(current, k):
            action = expert(current) if n == 0 else jnp.where(k < n, committed[jnp.minimum(k, n - 1)], expert(current))
            action = jnp.clip(action, -1.0, 1.0)
            return env.step(current, action), action

        calm = state.replace(info=without_future_kick(state.info))
        return jax.lax.scan(step, calm, jnp.arange(length))[1]

    def episode(key, disturbed):
        state = env.reset(key)
        info = {**state.info, "disturb_time": jnp.where(disturbed, state.info["disturb_time"], NO_DISTURBANCE)}
        state = state.replace(info=info)
        queue = plan(state, jnp.zeros((0, env.action_size)), delay + execution)  # actions from step t on

        def body(carry, t):
            current, queue = carry
            replan = (t % execution == 0) & (t > 0)
            queue = jax.lax.cond(replan, lambda q: plan(current, q[:delay], delay + execution), lambda q: q, queue)
            following = env.step(current, queue[0])
            return (following, jnp.concatenate([queue[1:], queue[-1:]])), following.metrics["success"]

        _, success = jax.lax.scan(body, (state, queue), jnp.arange(env.episode_length))
        return jnp.concatenate([state.metrics["success"][None], success])

    return jax.jit(jax.vmap(episode))


def _chunked(env: MjxTask, keys: jax.Array, disturbed: jax.Array, execution: int) -> dict[str, Any]:
    """Success of the kick-blind chunked planner, undisturbed and disturbed, without and with the delay."""
    half = keys.shape[0] // 2
    rows = {}
    for delay in (0, DELAY):
        final = np.asarray(make_chunked_evaluator(env, execution, delay)(keys, disturbed))[:, -1] > 0.5
        rows[f"delay_{delay}"] = {"undisturbed": _rate(final[:half]), "disturbed": _rate(final[half:])}
    return {"execution": execution, **rows}


def measure_task(name: str, episodes: int, seed: int, delay: int = DELAY) -> dict[str, Any]:
    """Success statistics of one task's expert (see module docstring)."""
    env = registry.load(name, {"disturb_prob": 1.0})
    keys = jnp.tile(jax.random.split(jax.random.PRNGKey(seed), episodes), (3, 1))
    disturbed = jnp.repeat(jnp.array([False, True, False]), episodes)
    passive = jnp.repeat(jnp.array([False, False, True]), episodes)
    started = time.time()
    success, disturb_time = map(np.asarray, make_evaluator(env)(keys, disturbed, passive))
    final = success[:, -1] > 0.5
    first = np.argmax(success > 0.5, axis=1)  # obs index of the first success
    clean, kicked, idle = (slice(i * episodes, (i + 1) * episodes) for i in range(3))
    # A kick at step t first shows in obs[t + 1]; success latched at obs index <= t came before it.
    before_kick = final[kicked] & (first[kicked] <= disturb_time[kicked])
    row = {
        "task": name,
        "control_hz": 1.0 / env.dt,
        "dt": env.dt,
        "episode_length": env.episode_length,
        "obs_size": env.observation_size,
        "action_size": env.action_size,
        "condition_size": env.condition_size,
        "episodes": episodes,
        "seed": seed,
        "undisturbed": _rate(final[clean]),
        "disturbed": _rate(final[kicked]),
        "zero_action_baseline": _rate(final[idle]),
        "disturbed_success_before_kick": float(before_kick.mean()),
        "median_first_success_step": {
            "undisturbed": _median(first[clean][final[clean]]),
            "disturbed": _median(first[kicked][final[kicked]]),
        },
    }
    if env.action_size > 0:
        row["action_delay"] = delay
        row.update(_delayed(env, keys[: 2 * episodes], disturbed[: 2 * episodes], delay))
        row["chunked_planner"] = _chunked(env, keys[: 2 * episodes], disturbed[: 2 * episodes], DELAY)
    default = registry.default_config(name)
    row["disturbance"] = {
        "default_prob": default.disturb_prob,
        "magnitude": default.disturb_magnitude,
        "window": list(default.disturb_window),
    }
    row["task_config"] = dataclasses.asdict(default)
    row["seconds_with_compile"] = time.time() - started
    return row


def _delayed(env: MjxTask, keys: jax.Array, disturbed: jax.Array, delay: int) -> dict[str, Any]:
    """Success of the expert whose actions are executed ``delay`` steps late."""
    passive = jnp.zeros_like(disturbed)
    success, _ = make_evaluator(env, delay)(keys, disturbed, passive)
    final = np.asarray(success)[:, -1] > 0.5
    half = final.shape[0] // 2
    return {"delayed_undisturbed": _rate(final[:half]), "delayed_disturbed": _rate(final[half:])}


def _fmt_chunked(row: dict[str, Any]) -> str:
    if "chunked_planner" not in row:
        return "n/a (no agent)"
    plan = row["chunked_planner"]
    return " / ".join(_fmt(plan[f"delay_{d}"][kind]) for d in (0, DELAY) for kind in ("undisturbed", "disturbed"))


def _median(values: np.ndarray) -> float | None:
    return float(np.median(values)) if values.size else None


def _fmt(rate: dict[str, Any]) -> str:
    low, high = rate["wilson95"]
    return f"{100 * rate['success']:.1f}% [{100 * low:.1f}, {100 * high:.1f}]"


def _fmt_delayed(row: dict[str, Any]) -> str:
    if "delayed_undisturbed" not in row:
        return "n/a (no agent)"
    return f"{_fmt(row['delayed_undisturbed'])} / {_fmt(row['delayed_disturbed'])}"


def to_markdown(report: dict[str, Any]) -> str:
    """The report as a markdown table (one row per task, provenance in every row)."""
    columns = [
        "task",
        "control rate",
        "episode length",
        "obs / action dims",
        "undisturbed success",
        "disturbed success",
        "zero-action baseline",
        "kicks after success",
        "8-step-delayed expert (undisturbed / disturbed)",
        "chunked planner, 8 actions per chunk (no delay: undisturbed / disturbed; delay 8: the same)",
        "episodes",
        "seed",
        "commit",
        "date",
        "device",
    ]
    lines = [
        "# Scripted expert success rates",
        "",
        "Success = the task's latched success metric at the end of the episode; brackets are "
        "Wilson 95 % intervals. *Disturbed*: one velocity kick in every episode (task default "
        "magnitude and window). *Zero-action baseline*: no action, no disturbance. *Kicks after "
        "success*: fraction of disturbed episodes already successful when the kick hit. "
        "*8-step-delayed expert*: the same (high-gain feedback) expert with every action "
        "executed 8 control steps (0.4 s) after the state it was computed from: how much the "
        "world moves during an 8-action inference delay (a chunking policy plans ahead instead, "
        "so this is not a bound on its success). *Chunked planner*: the expert on a kick-blind copy of the "
        "simulator (a perfect world model that cannot foresee a kick) plans each chunk, 8 actions of which are "
        "executed open loop, without a delay or with 8 actions of delay covered by the previous chunk (the "
        "setting of every delayed method): what a perfect world-action model would reach. "
        "ball_collision has no agent: its success is 'the balls collided'.",
        "",
        "| " + " | ".join(columns) + " |",
        "|" + "---|" * len(columns),
    ]
    for row in report["tasks"]:
        cells = [
            row["task"],
            f"{row['control_hz']:.0f} Hz",
            str(row["episode_length"]),
            f"{row['obs_size']} / {row['action_size']}",
            _fmt(row["undisturbed"]),
            _fmt(row["disturbed"]),
            _fmt(row["zero_action_baseline"]),
            f"{100 * row['disturbed_success_before_kick']:.1f}%",
            _fmt_delayed(row),
            _fmt_chunked(row),
            str(row["episodes"]),
            str(row["seed"]),
            report["commit"],
            report["date"],
            report["device"],
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", f"jax {report['jax_version']}, python {report['python_version']}", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tasks", nargs="*", default=list(registry.ALL))
    parser.add_argument("--out", default="results/sim")
    args = parser.parse_args()
    rows = []
    for name in args.tasks:
        row = measure_task(name, args.episodes, args.seed)
        print(
            f"{name}: undisturbed {_fmt(row['undisturbed'])}, "
            f"disturbed {_fmt(row['disturbed'])}, zero-action {_fmt(row['zero_action_baseline'])} "
            f"({row['seconds_with_compile']:.1f} s)",
            flush=True,
        )
        rows.append(row)
    report = {
        "tasks": rows,
        "commit": provenance.commit(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "device": jax.devices()[0].device_kind,
        "jax_version": jax.__version__,
        "python_version": platform.python_version(),
    }
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "experts.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "experts.md").write_text(to_markdown(report))
    print(f"wrote {out / 'experts.json'} and {out / 'experts.md'}")


if __name__ == "__main__":
    main()
