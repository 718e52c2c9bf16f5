"""The compared methods as rows of traced rollout parameters.

Within an architecture every method shares the checkpoint, noise, solver
budget and pseudo-clock; they differ only in masks (App. C), in the delay
(the native synchronous reference waits for each chunk) or, for BID, in
sampling N native chunks and keeping the one most coherent with the
committed prefix.
"""

from __future__ import annotations

from fbfm_jax import masks, precondition, rollout

# name -> (mode, prefix schedule, synchronous, BID)
METHODS = {
    "sync": (masks.Mode.NONE, "zeros", True, False),  # the environment waits: no delay (upper reference)
    "none": (masks.Mode.NONE, "zeros", False, False),  # delayed, unguided
    "rtc": (masks.Mode.RTC, "zeros", False, False),  # hard committed prefix
    "rtc_exp": (masks.Mode.RTC, "exp", False, False),  # RTC's soft "exp" prefix over the overlap
    "bid": (masks.Mode.NONE, "zeros", False, True),  # best of N native samples by backward loss
    "fbfm": (masks.Mode.FBFM, "zeros", False, False),  # action prefix + dynamic state feedback
    "fbfm_exp": (masks.Mode.FBFM, "exp", False, False),
}

DESCRIPTIONS = {
    "sync": "native synchronous (no delay; the environment waits)",
    "none": "delayed, no guidance",
    "rtc": "RTC, hard prefix",
    "rtc_exp": "RTC, soft exp prefix",
    "bid": "BID, best of N by backward loss",
    "fbfm": "FBFM (actions + state feedback)",
    "fbfm_exp": "FBFM with the soft exp prefix",
}


def check_methods(names) -> None:
    unknown = [m for m in names if m not in METHODS]
    if unknown or not names:
        raise ValueError(f"methods must be a non-empty subset of {tuple(METHODS)}; got {tuple(names)}")


def parse_p_z(p_z: str) -> str | float:
    """The `--p-z` flag as a rule name ("one", "rms", "l1"; "1" is "one") or a positive number."""
    rule = {"1": "one"}.get(p_z, p_z)
    if rule in precondition.P_Z_RULES:
        return rule
    try:
        value = float(p_z)
    except ValueError:
        raise ValueError(f"p_z must be one of ('1', 'rms', 'l1') or a positive number; got {p_z!r}") from None
    if not value > 0:
        raise ValueError(f"p_z must be one of ('1', 'rms', 'l1') or a number > 0; got {value}")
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
                  p_a: float, beta: float, encoder_stride: int = 0) -> rollout.RolloutParams:
    """RolloutParams of one method (`encoder_stride`: the rolling state target's e, fbfm_jax.feedback)."""
    mode, schedule, synchronous, _ = METHODS[name]
    return rollout.rollout_params(horizon, mode=mode, delay=0 if synchronous else delay, execution=execution,
                                  schedule=schedule, kp=kp, p_z=p_z, p_a=p_a, beta=beta,
                                  encoder_stride=encoder_stride)
