"""The flags of every `fbfm` command: their help, their choices, and the one-line refusal of bad values
before anything is written."""

import contextlib
import dataclasses
import io
import math
import os
import pathlib
import subprocess
import sys
import typing

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fbfm_jax import clock
from fbfm_jax.apps import cli, flags
from fbfm_jax.apps import config as C
from fbfm_jax.apps import methods as M

REPO = pathlib.Path(__file__).resolve().parents[1]
COMMANDS = cli._commands()


def _help(name: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exc:
        cli.parse(COMMANDS[name][0], ["--help"], f"fbfm {name}")
    assert exc.value.code == 0
    return out.getvalue()


def _entries(text: str) -> dict[str, str]:
    """{flag: its help} from tyro's help (the flag's signature, default and `(required)` left out).

    A flag's first line starts at the flags' column; its help follows on that line and on lines indented
    further (tyro wraps to the terminal's width, with or without a box around the options)."""
    rows = [ln.replace("\u2502", " ").rstrip() for ln in text.splitlines()]
    indent = lambda ln: len(ln) - len(ln.lstrip())  # noqa: E731
    column = min(indent(ln) for ln in rows if ln.lstrip().startswith("-h, --help"))
    entries, flag = {}, None
    for ln in rows:
        body = ln.strip()
        if indent(ln) == column and body.startswith("-"):
            flag = body.split()[0].rstrip(",")
            signature = body.split("  ")[0]
            entries[flag] = body[len(signature):]
        elif flag and indent(ln) > column and body:
            entries[flag] += " " + body
        elif not body or indent(ln) < column:
            flag = None
    return {f: " ".join(h.replace("(required)", "").split("(default:")[0].split()) for f, h in entries.items()}


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_flag_has_a_help_text_of_its_own(name):
    config_cls = COMMANDS[name][0]
    entries = _entries(_help(name))
    fields = [f.name for f in dataclasses.fields(config_cls)]
    missing = [f for f in fields if not entries.get(flags.flag_of(f))]
    assert not missing, f"fbfm {name}: flags without help: {missing}"
    helps = [entries[flags.flag_of(f)] for f in fields]
    repeated = {h for h in helps if helps.count(h) > 1}
    assert not repeated, f"fbfm {name}: one help text for several flags: {repeated}"


def test_named_fields_list_their_choices_in_the_help():
    """Tasks, archs, methods, solver, clock and dtype are Literal types: --help lists the choices, and the
    lists are the registries' own."""
    from sim import registry

    assert C.Task.__args__ == registry.AGENT_TASKS
    assert set(C.Method.__args__) == set(M.METHODS)
    assert C.ClockName.__args__ == tuple(clock.CLOCKS)
    # Without spaces and box borders: a long list of choices wraps onto the next line of the help's box.
    text = "".join(_help("eval").replace("\u2502", " ").split())
    for choices in ("{push,ball_stop,push_sequence}", "{joint,stagewise}",
                    "{sync,none,rtc,rtc_exp,bid,fbfm,fbfm_exp,rtc_told,fbfm_untold,fbfm_own_context}", "{euler,ab2}",
                    "{lockstep,uniform,block}", "{float32,bfloat16}", "{both,state}"):
        assert choices in text
    hints = typing.get_type_hints(C.EvalConfig)
    assert hints["tasks"] == tuple[C.Task, ...] and hints["solver"] == C.Solver and hints["dtype"] == C.DType


def test_sweep_lists_its_params_in_the_help():
    """--param is a Literal of sweep.PARAMS, num_steps (the one static axis) included; each sweep flag names
    num_steps where it treats it apart."""
    from fbfm_jax.apps import sweep

    assert typing.get_type_hints(sweep.SweepConfig)["param"].__args__ == sweep.PARAMS
    assert "num_steps" in sweep.PARAMS and set(sweep.STATIC_AXES) <= set(sweep.PARAMS)
    text = " ".join(_help("sweep").split())
    assert "{" + ",".join(sweep.PARAMS) + "}" in text.replace(", ", ",")  # the help may wrap inside the braces
    entries = _entries(_help("sweep"))
    for flag in ("--values", "--action-steps", "--bisect"):
        assert "num_steps" in entries[flag], flag


def test_number_checks_bounds_and_finiteness():
    flags.number("x", 0.5, 0, 1)
    flags.number("x", 0, 0, None, integer=True)
    for bad, kw in [(0.0, {"lo": 0, "lo_open": True}), (math.inf, {"lo": 0}), (math.nan, {}), (1.5, {"integer": True}),
                    (11, {"lo": 1, "hi": 10, "integer": True}), (True, {})]:
        with pytest.raises(flags.FlagError) as exc:
            flags.number("num_steps", bad, **kw)
        assert str(exc.value).startswith("--num-steps: ") and str(exc.value).endswith(f"; got {bad}")


@given(st.text(min_size=0, max_size=12))
def test_plain_names(name):
    ok = (bool(name) and all(c.isascii() and (c.isalnum() or c in "-_.") for c in name) and name not in (".", ".."))
    try:
        flags.plain_name("name", name)
        accepted = True
    except flags.FlagError as exc:
        accepted = False
        assert str(exc).startswith("--name: a plain name")
    assert accepted == ok


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["kp", "p_a", "beta"]), st.one_of(st.floats(max_value=0.0), st.just(math.inf),
                                                        st.just(-math.inf), st.just(math.nan)))
def test_gains_must_be_finite_and_positive(field, value):
    with pytest.raises(flags.FlagError) as exc:
        C.EvalConfig(**{field: value})
    assert str(exc.value).startswith(flags.flag_of(field) + ": a finite number")


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["episodes", "num_steps", "action_steps", "bid_samples", "native_every"]),
       st.integers(max_value=0))
def test_counts_must_be_at_least_one(field, value):
    with pytest.raises(flags.FlagError, match=f"^{flags.flag_of(field)}: an integer in \\[1, "):
        C.EvalConfig(**{field: value})


def test_tyro_parse_errors_become_one_line():
    box = (" Invalid choice \n ----- \n  invalid choice 'z' for argument '--tasks'. "
           "Expected one of ('push', 'ball_stop').  \n  -----\n  For full helptext, run fbfm eval --help \n")
    assert flags.tyro_error(box) == "--tasks: one of push, ball_stop; got z"
    box = (" Value error \n ---- \n  Error parsing --episodes: invalid literal for int() with base 10: 'abc'  "
           "\n ---- \n"
           "  Argument helptext: \n      --episodes INT \n      paired episodes (default: 30) \n")
    assert flags.tyro_error(box) == "--episodes: an integer; got abc"


BAD = [
    ["eval", "--kp", "inf"], ["eval", "--kp", "nan"], ["eval", "--episodes", "0"], ["eval", "--episodes", "abc"],
    ["eval", "--name", "../escape"], ["eval", "--name", ".."], ["eval", "--name", ""], ["eval", "--name", "a/b"],
    ["eval", "--tasks", "juggle"], ["eval", "--beta", "-1"], ["eval", "--p-z", "inf"], ["eval", "--seed", "-1"],
    ["eval", "--disturb", "disturb_prob=inf"], ["eval", "--bogus", "1"],
    ["sweep", "--lo", "nan", "--bisect", "2"], ["sweep", "--episodes", "0"], ["sweep", "--hi", "inf", "--bisect", "2"],
    ["sweep", "--name", ".."],
    ["predict", "--episodes", "0"], ["predict", "--kp", "inf"], ["predict", "--name", "../x"],
    ["mechanism", "--windows", "0"], ["mechanism", "--beta", "nan"], ["mechanism", "--name", "a/b"],
    ["compare", "--a", "x", "--b", "y", "--cell", "push"],
    ["train", "--lr", "inf"], ["train", "--steps", "0"],
    ["data", "--task", "push", "--episodes", "2", "--out", "d", "--action-noise", "nan"],
    ["render", "--task", "push", "--out", "r.gif", "--disturb-prob", "inf"],
]


def _refusal(argv, rc, stderr, tmp_path):
    """Exit 2, one line naming the flag and the value it got, no traceback, nothing written."""
    assert rc == 2, (argv, stderr)
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"fbfm {argv[0]}: error: --"), (argv, stderr)
    assert "; got " in lines[0] and "Traceback" not in stderr, (argv, stderr)
    assert not (tmp_path / "out").exists() and not (tmp_path / "escape").exists(), argv
    assert sorted(p.name for p in tmp_path.iterdir()) in ([], ["cache"]), (argv, list(tmp_path.iterdir()))


def test_bad_values_are_refused_in_one_line_and_write_nothing(tmp_path, monkeypatch):
    """Every bad value through `cli.main`, the function the `fbfm` entry point calls, in an empty folder."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("FBFM_JAX_CACHE", str(tmp_path / "cache"))
    for argv in BAD:
        out = ["--out", str(tmp_path / "out")] if argv[0] in ("eval", "sweep", "predict", "mechanism") else []
        stderr = io.StringIO()
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
            rc = cli.main([*argv, *out])
        _refusal(argv, rc, stderr.getvalue(), tmp_path)


def test_a_bad_value_is_refused_in_one_line_by_the_module_entry_point(tmp_path):
    """The same refusal as a user runs it, once: a fresh process, its exit status and its stderr."""
    env = dict(os.environ, PYTHONPATH=str(REPO), FBFM_JAX_CACHE=str(tmp_path / "cache"))
    argv = ["eval", "--kp", "inf"]
    run = subprocess.run([sys.executable, "-m", "fbfm_jax.apps.cli", *argv, "--out", str(tmp_path / "out")],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    _refusal(argv, run.returncode, run.stderr, tmp_path)
