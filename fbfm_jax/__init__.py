"""fbfm_jax: Feedback Flow Matching as pure JAX functions.

Training-free inference-time guidance that re-grounds a flow-matching
world-action model in the states it observes while it generates the next
chunk. Models and environments enter as plain callables and pytrees; this
package imports neither flax nor mujoco (the `fbfm_jax.apps` command line is
the one place that wires the `models` and `sim` packages in).
"""

from fbfm_jax import clock, feedback, guidance, history, masks, precondition, rollout, samplers, solvers, stats
from fbfm_jax.clock import (
    CLOCKS,
    block_clock,
    custom_clock,
    lockstep_clock,
    slot_offsets,
    slot_release_steps,
    uniform_clock,
)
from fbfm_jax.feedback import FeedbackState, feedback_init, install, observe, slot_weights
from fbfm_jax.guidance import (
    GuidanceAux,
    constant_weight,
    guidance_weight,
    guide_from_linearization,
    guided_velocity,
    guided_velocity_sigma,
    linearize_endpoint,
    masked_residual,
)
from fbfm_jax.masks import (
    MODES,
    PREFIX_SCHEDULES,
    JointChunk,
    Mode,
    action_weights,
    joint_weights,
    mode_gates,
    prefix_weights,
    schedule_code,
    state_weights,
)
from fbfm_jax.precondition import P_Z_RULES, p_z_balance, preconditioner
from fbfm_jax.rollout import (
    Condition,
    EnvFns,
    EpisodeResult,
    JointPolicy,
    RolloutParams,
    RolloutSpec,
    StagewisePolicy,
    evaluate,
    rollout_params,
)
from fbfm_jax.samplers import (
    Constraints,
    GuidanceParams,
    SampleResult,
    Schedule,
    StepDiagnostics,
    World,
    guidance_params,
    make_schedule,
    refreshed_context,
    replay_world,
    sample_joint,
    sample_stagewise,
    sample_states,
    sample_unguided,
    split_clock,
)
from fbfm_jax.solvers import AdamsBashforth2, Euler, flow_times, make_solver, native_schedule
from fbfm_jax.stats import mcnemar_exact, paired_summary, rate_summary, wilson_interval

__version__ = "0.1.0"

__all__ = [
    # modules
    "clock", "feedback", "guidance", "history", "masks", "precondition", "rollout", "samplers", "solvers",
    "stats",
    # guided field (eq. fbfm-guided-field)
    "guided_velocity", "guided_velocity_sigma", "guidance_weight", "constant_weight", "linearize_endpoint",
    "guide_from_linearization", "masked_residual", "GuidanceAux",
    # masks and preconditioner
    "Mode", "MODES", "PREFIX_SCHEDULES", "JointChunk", "prefix_weights", "action_weights", "state_weights",
    "joint_weights", "mode_gates", "schedule_code", "P_Z_RULES", "p_z_balance", "preconditioner",
    # feedback and clock
    "FeedbackState", "feedback_init", "install", "observe", "slot_weights", "CLOCKS", "lockstep_clock",
    "uniform_clock", "block_clock", "custom_clock", "slot_offsets", "slot_release_steps",
    # solvers and samplers
    "Euler", "AdamsBashforth2", "make_solver", "flow_times", "native_schedule", "Schedule", "make_schedule",
    "Constraints", "GuidanceParams", "guidance_params", "World", "replay_world", "StepDiagnostics",
    "SampleResult", "sample_joint", "sample_stagewise", "sample_states", "sample_unguided", "split_clock",
    "refreshed_context",
    # closed loop
    "Condition", "EnvFns", "JointPolicy", "StagewisePolicy", "RolloutSpec", "RolloutParams", "rollout_params",
    "EpisodeResult", "evaluate",
    # statistics
    "wilson_interval", "mcnemar_exact", "rate_summary", "paired_summary",
]
