"""Checks of command-line values, and the one error style of every `fbfm` command.

Every refusal is one line, `fbfm CMD: error: --flag: <what is allowed>; got <value>`, exit status 2, raised
before a command writes anything (a refused command leaves no store that would refuse its corrected rerun).
Configs raise `FlagError` from their `__post_init__`; `cli` also turns tyro's own parse errors (a word for
an integer, a name outside a flag's choices) into that line (`tyro_error`).
"""

from __future__ import annotations

import dataclasses
import math
import re

_NAME = re.compile(r"[A-Za-z0-9._-]+")


def flag_of(field: str) -> str:
    """The command-line spelling of a config field: `num_steps` -> `--num-steps`."""
    return "--" + field.replace("_", "-")


class FlagError(ValueError):
    """A refused flag value: `--flag: <allowed>; got <value>`."""

    def __init__(self, field: str, allowed: str, got):
        self.field, self.allowed, self.got = field, allowed, got
        shown = " ".join(map(str, got)) if isinstance(got, tuple) else got
        super().__init__(f"{flag_of(field)}: {allowed}; got {shown if shown != '' else repr('')}")


def _interval(lo, hi, lo_open: bool, hi_open: bool) -> str:
    if hi is None:
        return f"> {lo}" if lo_open else f">= {lo}"
    if lo is None:
        return f"< {hi}" if hi_open else f"<= {hi}"
    return f"in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"


def number(field: str, value, lo=None, hi=None, *, lo_open: bool = False, hi_open: bool = False,
           integer: bool = False, what: str = "") -> None:
    """`value` is finite (an integer if `integer`) and lies between `lo` and `hi` (None: unbounded)."""
    kind = "an integer" if integer else "a finite number"
    allowed = f"{kind} {_interval(lo, hi, lo_open, hi_open)}" + (f" ({what})" if what else "")
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise FlagError(field, allowed, value)
    ok = math.isfinite(value) and (not integer or float(value).is_integer())
    ok = ok and (lo is None or (value > lo if lo_open else value >= lo))
    ok = ok and (hi is None or (value < hi if hi_open else value <= hi))
    if not ok:
        raise FlagError(field, allowed, value)


def numbers(cfg, spec: dict) -> None:
    """`number` for each field of `cfg` named in `spec` ({field: (lo, hi, kwargs)}), in `spec`'s order."""
    for field, (lo, hi, kw) in spec.items():
        values = getattr(cfg, field)
        for v in values if isinstance(values, tuple) else (values,):
            number(field, v, lo, hi, **kw)


def plain_name(field: str, value: str) -> None:
    """A file name of its own under `--out`: letters, digits, `-`, `_`, `.`, not `.` or `..`, no `/`."""
    if not _NAME.fullmatch(value or "") or value in (".", ".."):
        raise FlagError(field, "a plain name (letters, digits, '-', '_' and '.'; not '.' or '..'; no '/')",
                        value if value else "''")


def choice(field: str, value, choices) -> None:
    """`value` (or each value of a tuple, which must not be empty) is one of `choices`."""
    values = value if isinstance(value, tuple) else (value,)
    if not values or any(v not in choices for v in values):
        several = "one or more of " if isinstance(value, tuple) else "one of "
        raise FlagError(field, several + ", ".join(map(str, choices)), value if values else "nothing")


def finite_floats(cfg) -> None:
    """Every float field of a config dataclass (and every float in a tuple field) is finite.

    tyro parses `inf` and `nan` as floats; no flag of any command means either."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        for v in value if isinstance(value, tuple) else (value,):
            if isinstance(v, float) and not math.isfinite(v):
                raise FlagError(f.name, "a finite number", v)


def tyro_error(text: str) -> str:
    """One line from tyro's boxed parse error (as printed to a non-terminal): `--flag: <allowed>; got <value>`."""
    lines = [ln.strip(" \u2502\u2500\u256d\u256e\u256f\u2570|") for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and not set(ln) <= set("-\u2500 ")]
    body = " ".join(lines)
    m = re.search(r"invalid choice '([^']*)' for argument '([^']+)'\. Expected one of \(([^)]*)\)", body)
    if m:
        return f"{m[2]}: one of {m[3].replace(chr(39), '')}; got {m[1]}"
    m = re.search(r"Error parsing (--[\w-]+): (.*?)(?: Argument helptext: .*|$)", body)
    if m:
        kind = re.search(re.escape(m[1]) + r" ([A-Z]+)", body)
        allowed = {"INT": "an integer", "FLOAT": "a number"}.get(kind[1] if kind else "", "a valid value")
        got = re.search(r"'([^']*)'\s*$", m[2])
        return f"{m[1]}: {allowed}; got {got[1] if got else m[2]}"
    m = re.search(r"Unrecognized options?: (.*?)(?: For full helptext.*|$)", body)
    if m:
        first = m[1].split(",")[0].strip()
        return f"{first}: not a flag of this command (its --help lists them); got {m[1].strip()}"
    m = re.search(r"Missing value for argument '([^']+)'\. Expected (\d+) values?", body)
    if m:
        return f"{m[1]}: {'a value' if m[2] == '1' else m[2] + ' values'}; got none"
    m = re.search(r"Required options? Missing from [^:]*: (.*?)(?: For full helptext.*|$)", body)
    if m:
        missing = re.findall(r"--[\w-]+", m[1])
        if missing:
            also = f" (and {', '.join(missing[1:])})" if len(missing) > 1 else ""
            return f"{missing[0]}: required{also}; got nothing"
    m = re.search(r"(--[\w-]+)", body)
    message = re.sub(r"\s*For full helptext,.*$", "", body)
    return f"{m[1] if m else 'flags'}: {message}" if message else "could not parse the flags"
