"""Input checks that fail at trace time with a message naming the parameter.

Every public entry point of `fbfm_jax` funnels its arguments through these
helpers. Shapes are always static, so shape errors are raised while tracing.
Values are checked only when they are concrete (a Python number or a NumPy or
committed JAX array); a traced value cannot be inspected at trace time, and the
samplers instead guard it numerically (clipping, rejection counters).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

__all__ = [
    "concrete_value",
    "check_in_range",
    "check_positive",
    "check_unit_interval",
    "check_choice",
    "check_broadcastable",
    "check_same_shape",
    "check_delay_and_execution",
]


def concrete_value(x: Any) -> np.ndarray | None:
    """Returns `x` as a NumPy array when its value is known at trace time, else None."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x)
    except Exception:  # pragma: no cover - exotic array types
        return None


def check_in_range(name: str, x: Any, low: float, high: float) -> None:
    """Raises ValueError unless every concrete value of `x` lies in [low, high]."""
    v = concrete_value(x)
    if v is None:
        return
    if v.size and (np.any(~np.isfinite(v)) or np.any(v < low) or np.any(v > high)):
        raise ValueError(f"{name} must lie in [{low}, {high}]; got {_show(v)}")


def check_positive(name: str, x: Any) -> None:
    """Raises ValueError unless every concrete value of `x` is finite and > 0."""
    v = concrete_value(x)
    if v is None:
        return
    if v.size and (np.any(~np.isfinite(v)) or np.any(v <= 0)):
        raise ValueError(f"{name} must be > 0 (allowed range (0, inf)); got {_show(v)}")


def check_unit_interval(name: str, x: Any) -> None:
    """Raises ValueError unless every concrete value of `x` lies in [0, 1]."""
    check_in_range(name, x, 0.0, 1.0)


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    """Raises ValueError unless `value` is one of `choices`."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}; got {value!r}")


def check_broadcastable(name: str, shape: tuple[int, ...], to: tuple[int, ...], to_name: str) -> None:
    """Raises ValueError unless an array of `shape` broadcasts to `to` without growing it."""
    try:
        out = np.broadcast_shapes(tuple(shape), tuple(to))
    except ValueError:
        out = None
    if out != tuple(to):
        raise ValueError(
            f"{name} has shape {tuple(shape)}, which does not broadcast to the shape "
            f"{tuple(to)} of {to_name}"
        )


def check_same_shape(name: str, shape: tuple[int, ...], expected: tuple[int, ...], what: str) -> None:
    """Raises ValueError unless `shape == expected`."""
    if tuple(shape) != tuple(expected):
        raise ValueError(f"{name} must have shape {tuple(expected)} ({what}); got {tuple(shape)}")


def check_delay_and_execution(delay: Any, execution: Any, horizon: int) -> None:
    """Checks 0 <= delay <= horizon and delay <= execution <= horizon - delay.

    The execution horizon `s` must cover the `delay` actions executed while the
    next chunk is generated, and leave an overlap of `horizon - s >= delay`
    committed actions for the next chunk to inherit (RTC's protocol).
    """
    check_in_range("delay", delay, 0, horizon)
    d = concrete_value(delay)
    s = concrete_value(execution)
    if s is None:
        return
    lo = 1 if d is None else max(1, int(np.max(d)))
    hi = horizon if d is None else horizon - int(np.max(d))
    if s.size and (np.any(s < lo) or np.any(s > hi)):
        raise ValueError(
            f"execution horizon must lie in [delay, horizon - delay] = [{lo}, {hi}] "
            f"(delay={None if d is None else d.tolist()}, horizon={horizon}); got {_show(s)}"
        )


def _show(v: np.ndarray) -> str:
    flat = np.ravel(v)
    if flat.size <= 8:
        return str(flat.tolist() if flat.size > 1 else flat.item())
    bad = flat[~np.isfinite(flat)] if np.any(~np.isfinite(flat)) else flat[[flat.argmin(), flat.argmax()]]
    return f"array of shape {v.shape} with values such as {bad[:4].tolist()}"
