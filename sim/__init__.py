"""Planar MJX tasks for fbfm-jax: environments, scripted experts, demonstrations and rendering.

Modules (imported on demand, so ``import sim`` stays light):
    registry         load(name, config_overrides) / ALL / get_expert(name)
    env              State (Playground fields) and the MjxTask base class
    push, ball_stop, push_sequence, ball_collision   the tasks
    experts          jittable scripted experts (make_expert(env) -> state -> action)
    rollout          closed-loop lax.scan rollouts with action-noise injection
    data             DataConfig / generate / load: resumable demonstration shards
    render           RenderConfig / render / render_episodes: annotated GIFs

Expert success rates and simulator throughput are measured by
``python -m benchmarks.measure_experts`` and ``python -m benchmarks.sim_throughput``.
"""
