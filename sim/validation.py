"""Config validation helpers: each raises ValueError naming the parameter and its allowed range."""

from __future__ import annotations

import ast
import dataclasses
import numbers
from collections.abc import Mapping
from typing import Any


def _check_number(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a number; got {value!r}")


def check_positive(name: str, value: float) -> None:
    """Require ``value > 0``."""
    _check_number(name, value)
    if not value > 0:
        raise ValueError(f"{name} must be > 0; got {value!r}")


def check_nonnegative(name: str, value: float) -> None:
    """Require ``value >= 0``."""
    _check_number(name, value)
    if not value >= 0:
        raise ValueError(f"{name} must be >= 0; got {value!r}")


def check_int(name: str, value: Any, minimum: int) -> None:
    """Require an integer ``value >= minimum`` (bools are rejected)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}; got {value!r}")


def check_range(name: str, value: float, low: float, high: float) -> None:
    """Require ``low <= value <= high``."""
    _check_number(name, value)
    if not low <= value <= high:
        raise ValueError(f"{name} must be in [{low}, {high}]; got {value!r}")


def check_window(name: str, window: Any, episode_length: int) -> None:
    """Require a half-open step window ``(start, end)`` with ``0 <= start < end <= episode_length``.

    Disturbance steps are drawn from ``[start, end)``, so every drawn step lies
    inside the episode ``[0, episode_length)``.
    """
    ok = (
        isinstance(window, tuple | list)
        and len(window) == 2
        and all(isinstance(w, int) and not isinstance(w, bool) for w in window)
        and 0 <= window[0] < window[1] <= episode_length
    )
    if not ok:
        raise ValueError(
            f"{name} must be a pair of ints (start, end) with 0 <= start < end <= "
            f"episode_length={episode_length} (steps are drawn from [start, end)); got {window!r}"
        )


def replace_config(config: Any, overrides: Mapping[str, Any] | None) -> Any:
    """Return ``config`` with ``overrides`` applied, rejecting unknown field names.

    Args:
      config: a frozen dataclass instance.
      overrides: field name -> new value (lists are turned into tuples so the
        config stays hashable).
    Returns:
      A new frozen dataclass of the same type.
    """
    if not overrides:
        return config
    valid = [f.name for f in dataclasses.fields(config)]
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise ValueError(
            f"unknown config override(s) {unknown} for {type(config).__name__}; valid keys: {valid}"
        )
    cleaned = {k: coerce(v, getattr(config, k)) for k, v in overrides.items()}
    return dataclasses.replace(config, **cleaned)


def coerce(value: Any, default: Any) -> Any:
    """Convert an override to the type of the field's default where that is lossless.

    Command lines deliver strings ("0.5", "(10, 40)") and generic parsers
    floats ("episode_length=200" -> 200.0); lists become tuples so configs
    stay hashable. Anything else is passed through for the task to validate.
    """
    if isinstance(value, str) and not isinstance(default, str):
        try:
            value = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            return value
    if isinstance(value, list):
        value = tuple(value)
    if isinstance(default, tuple) and isinstance(value, tuple):
        return (
            tuple(coerce(v, d) for v, d in zip(value, default, strict=True))
            if len(value) == len(default)
            else value
        )
    if (
        isinstance(default, int)
        and not isinstance(default, bool)
        and isinstance(value, float)
        and value.is_integer()
    ):
        return int(value)
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value
