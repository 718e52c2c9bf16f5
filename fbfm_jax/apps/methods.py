"""The compared methods as rows of traced rollout parameters.

Within an architecture every method shares the checkpoint, noise, solver
budget and pseudo-clock; they differ only in masks (App. C), in the delay
(the native synchronous reference waits for each chunk) or, for BID, in
sampling N native chunks and keeping the one most coherent with the
committed prefix.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from fbfm_jax import masks, precondition, rollout


class Method(NamedTuple):
    """One compared method: how its rows of rollout parameters are built."""

    mode: masks.Mode  # which residuals guide the flow (App. C)
    schedule: str  # prefix weights over the committed actions: "zeros" (hard) or "exp" (RTC's soft prefix)
    synchronous: bool  # the environment waits for each chunk (delay 0)
    bid: bool  # best of N native samples by backward loss (its own program: a static sample count)
    description: str  # the method in words, for tables and records
    # whether an observation-conditioned model is told the delay's states are observed (None: exactly under state
    # feedback; models.condition_map.with_observed); other models ignore it
    told: bool | None = None
    # weight of the stage-wise action context's refresh from the feedback (eq. state-context-refresh); 1 but in
    # the ablation that runs the action flow on the state flow's own endpoint
    refresh: float = 1.0


METHODS = {
    "sync": Method(masks.Mode.NONE, "zeros", True, False, "no delay: the environment waits for each chunk (the "
                   "upper reference)"),
    "none": Method(masks.Mode.NONE, "zeros", False, False, "NONE, naive asynchronous: delayed, no guidance"),
    "rtc": Method(masks.Mode.RTC, "zeros", False, False, "RTC, real-time chunking: the committed prefix guides the "
                  "chunk"),
    "rtc_exp": Method(masks.Mode.RTC, "exp", False, False, "RTC with its soft exp prefix over the overlap"),
    "bid": Method(masks.Mode.NONE, "zeros", False, True, "BID, bidirectional decoding: the best of N native samples "
                  "by backward loss"),
    "fbfm": Method(masks.Mode.FBFM, "zeros", False, False, "FBFM, feedback flow matching: the committed prefix and "
                   "dynamic state feedback"),
    "fbfm_exp": Method(masks.Mode.FBFM, "exp", False, False, "FBFM with the soft exp prefix"),
    # The ablations of an observation-conditioned model (WAMConfig.observe_max > 0): the prior told without the
    # feedback that pins it, and the feedback on the prior told nothing.
    "rtc_told": Method(masks.Mode.RTC, "zeros", False, False, "RTC with the model told that the delay's states "
                       "are observed (no state feedback)", told=True),
    "fbfm_untold": Method(masks.Mode.FBFM, "zeros", False, False, "FBFM with the model told that nothing is "
                          "observed", told=False),
    # Stage-wise: the state flow guided as in FBFM, the action flow on its endpoint as generated (no refresh of
    # the observed slots by their measurements), so a context never splices measured and predicted slots.
    "fbfm_own_context": Method(masks.Mode.FBFM, "zeros", False, False, "FBFM with the action flow on the state "
                               "flow's own endpoint (stage-wise: no state-context refresh)", refresh=0.0),
}

DESCRIPTIONS = {name: m.description for name, m in METHODS.items()}


def check_methods(names, field: str = "methods") -> None:
    from fbfm_jax.apps import flags

    flags.choice(field, tuple(names), tuple(METHODS))


def parse_p_z(p_z: str) -> str | float:
    """The `--p-z` flag as a rule name ("one", "rms", "l1"; "1" is "one") or a positive number."""
    from fbfm_jax.apps import flags

    rule = {"1": "one"}.get(p_z, p_z)
    if rule in precondition.P_Z_RULES:
        return rule
    try:
        value = float(p_z)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise flags.FlagError("p_z", "1, rms, l1 or a finite number > 0", p_z)
    return value


def resolve_p_z(p_z: str, delay: int, horizon: int, stride: int, d_z: int, d_a: int) -> float:
    """p_z from a rule name ("1", "one", "rms", "l1") or a number.

    The counts are those active once the wave's feedback has arrived: n_A =
    delay * d_a committed action coordinates and n_Z = (slots realized within
    the delay) * d_z state coordinates (the paper's 56 and 9600).
    """
    rule = parse_p_z(p_z)
    if isinstance(rule, float):
        return rule
    n_z = min(delay // stride, horizon // stride) * d_z
    return float(precondition.p_z_balance(rule, delay * d_a, n_z))


def method_params(name: str, horizon: int, *, delay: int, execution: int, kp: float, p_z: float,
                  p_a: float, beta: float, encoder_stride: int = 0, temperature: float = 1.0,
                  **guard) -> rollout.RolloutParams:
    """RolloutParams of one method (`encoder_stride`: the rolling state target's e, fbfm_jax.feedback;
    `temperature`: the initial noise's scale; `guard`: safeguard, rho, clip, ki, kd of `rollout.rollout_params`,
    absent: compiled out)."""
    m = METHODS[name]
    return rollout.rollout_params(horizon, mode=m.mode, delay=0 if m.synchronous else delay, execution=execution,
                                  schedule=m.schedule, kp=kp, p_z=p_z, p_a=p_a, beta=beta,
                                  encoder_stride=encoder_stride, told=m.told, temperature=temperature,
                                  refresh=m.refresh, **guard)
