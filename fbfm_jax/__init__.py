"""fbfm_jax: Feedback Flow Matching as pure JAX functions.

Training-free inference-time guidance that re-grounds a flow-matching
world-action model in the states it observes while it generates the next
chunk. Models and environments enter as plain callables and pytrees; this
package imports neither flax nor mujoco (the `fbfm_jax.apps` command line is
the one place that wires the `models` and `sim` packages in).

The top level holds what a notebook calls: the guided field and its weight
(eq. fbfm-guided-field, App. B), the mask constructors, a solver, the
samplers and the closed-loop `evaluate`, and two statistics. Everything else
lives in its module: `fbfm_jax.clock` (release clocks), `fbfm_jax.feedback`
(the versioned feedback state), `fbfm_jax.world` (the environment inside the
solver scan), `fbfm_jax.precondition`, `fbfm_jax.history`, `fbfm_jax.safeguard`
(trust region and endpoint clip against large gains), `fbfm_jax.pid` (integral
and derivative terms of the feedback inside the flow), and the rest of each
module named here.
"""

from fbfm_jax import (
    clock,
    feedback,
    guidance,
    history,
    masks,
    pid,
    precondition,
    rollout,
    safeguard,
    samplers,
    solvers,
    stats,
    validation,
    world,
)
from fbfm_jax.guidance import guidance_weight, guided_velocity
from fbfm_jax.masks import JointChunk, Mode, action_weights, joint_weights, prefix_weights, state_weights
from fbfm_jax.rollout import RolloutSpec, evaluate, rollout_params
from fbfm_jax.samplers import Constraints, guidance_params, make_schedule, sample_joint, sample_stagewise
from fbfm_jax.solvers import Euler, flow_times
from fbfm_jax.stats import paired_summary, wilson_interval

__version__ = "0.1.0"

__all__ = [
    # modules: the rest of the API
    "clock", "feedback", "guidance", "history", "masks", "pid", "precondition", "rollout", "safeguard",
    "samplers", "solvers", "stats", "validation", "world",
    # the guided field and its weight lam(tau) (eq. fbfm-guided-field, App. B)
    "guided_velocity", "guidance_weight",
    # the joint chunk, modes and masks (eq. joint-feedback-target)
    "JointChunk", "Mode", "prefix_weights", "action_weights", "state_weights", "joint_weights",
    # solver and samplers (Sections 3.3, 3.4)
    "Euler", "flow_times", "Constraints", "guidance_params", "make_schedule", "sample_joint", "sample_stagewise",
    # the closed loop (Section 4.2)
    "RolloutSpec", "rollout_params", "evaluate",
    # statistics
    "wilson_interval", "paired_summary",
]
