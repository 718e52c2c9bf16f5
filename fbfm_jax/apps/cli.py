"""Entry point of the `fbfm` console script.

Each command's flags are generated from its frozen config dataclass by tyro,
so a flag and a config field never disagree:

    fbfm eval       closed-loop comparison of sync / NONE / RTC / BID / FBFM on the shipped checkpoints
    fbfm sweep      a gain, delay or encoder stride swept in one compiled call (grid or the paper's bisection)
    fbfm predict    the world model's state prediction against feedback coverage
    fbfm mechanism  the context-switch and cross-modal correction analysis
    fbfm compare    paired test of two eval stores (e.g. two checkpoints) on the same episodes
    fbfm coupling   do a checkpoint's fresh actions read their chunk's states? (Jacobian blocks, oracle distance)
    fbfm train      flow-matching training of a world-action model on demonstrations
    fbfm data       scripted-expert demonstrations with noise injection
    fbfm render     animated rollouts of a task

A refused value prints one line, `fbfm CMD: error: --flag: <what is allowed>; got <value>`, and exits
with 2 before the command writes anything. JAX's persistent compilation cache is on (`cache_dir`), so a
second run of a command reads its compiled programs back instead of compiling them again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import pathlib
import sys

USAGE = __doc__.split("\n\n")[2]
CACHE_ENV = "FBFM_JAX_CACHE"  # the compilation cache's folder; "off" turns the cache off


def _commands():
    # Imported lazily so that `fbfm --help` and `import fbfm_jax` stay light.
    # Every command's dependencies are install requirements, so an ImportError here is a bug to see, not a
    # command to drop silently.
    from fbfm_jax.apps import compare, diagnostics_app, train_app
    from fbfm_jax.apps import eval as eval_app

    table = {"eval": (eval_app.EvalConfig, eval_app.main)}
    table.update(diagnostics_app.COMMANDS)
    table["compare"] = (compare.CompareConfig, compare.main)
    table.update(train_app.COMMANDS)
    return table


def cache_dir(environ=None) -> pathlib.Path | None:
    """The persistent compilation cache's folder: $FBFM_JAX_CACHE, else the user's cache folder
    ($XDG_CACHE_HOME or ~/.cache, then fbfm-jax/xla); None when $FBFM_JAX_CACHE is "off"."""
    env = os.environ if environ is None else environ
    chosen = env.get(CACHE_ENV, "")
    if chosen.lower() == "off":
        return None
    if chosen:
        return pathlib.Path(chosen).expanduser()
    base = env.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(base) / "fbfm-jax" / "xla"


def enable_compilation_cache() -> pathlib.Path | None:
    """Points JAX's persistent compilation cache at `cache_dir()` (unless JAX_COMPILATION_CACHE_DIR is set).

    Not by default in a run of several processes (`sharding`): there a process that reads a program from
    the cache reaches the first collective long before one that compiles it, and the runtime gives up after
    30 s; set JAX_COMPILATION_CACHE_DIR to share a cache that every process has filled."""
    import jax

    from fbfm_jax.apps import sharding

    several = os.environ.get(sharding.ENV_COORDINATOR) or os.environ.get(sharding.ENV_AUTO, "") not in ("", "0")
    path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or (None if several else cache_dir())
    if path is None:
        return None
    path = pathlib.Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: run without the cache rather than fail
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        # The evaluation's programs take tens of seconds to compile; small ones are not worth a file each.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path


@contextlib.contextmanager
def _unchecked(config_cls):
    """tyro builds the config without its checks, so that `check` can refuse a value in one line (tyro would
    box the message of a check run inside its own parse)."""
    own = config_cls.__dict__.get("__post_init__")
    config_cls.__post_init__ = lambda self: None
    try:
        yield
    finally:
        if own is None:
            del config_cls.__post_init__
        else:
            config_cls.__post_init__ = own


def parse(config_cls, args: list[str], prog: str):
    """The checked config of `args`; raises ValueError (one line) for a value tyro or the config refuses."""
    import tyro

    from fbfm_jax.apps import flags

    wants_help = any(a in ("-h", "--help") for a in args)
    buffer = io.StringIO()
    with _unchecked(config_cls):
        try:
            if wants_help:
                parsed = tyro.cli(config_cls, args=args, prog=prog)
            else:
                with contextlib.redirect_stderr(buffer), contextlib.redirect_stdout(buffer):
                    parsed = tyro.cli(config_cls, args=args, prog=prog)
        except SystemExit as exc:
            if exc.code in (0, None):
                raise
            raise ValueError(flags.tyro_error(buffer.getvalue())) from None
    flags.finite_floats(parsed)  # every command, including those whose configs live in models and sim
    try:
        return dataclasses.replace(parsed)  # runs the config's own checks
    except flags.FlagError:
        raise
    except ValueError as exc:  # a check of a config in models or sim: said the same way where it names a field
        raise ValueError(_as_flag_error(str(exc), {f.name for f in dataclasses.fields(config_cls)})) from None


def _as_flag_error(message: str, fields: set[str]) -> str:
    """`lr must be > 0; got 0` -> `--lr: must be > 0; got 0` when the message begins with a field's name."""
    from fbfm_jax.apps import flags

    head, _, rest = message.partition(" ")
    return f"{flags.flag_of(head)}: {rest}" if head in fields and rest else message


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: fbfm <command> [flags]   (fbfm <command> --help for the flags)\n" + USAGE)
        return 0 if argv else 2
    commands = _commands()
    name = argv[0]
    if name not in commands:
        print(f"fbfm: error: command: one of {', '.join(commands)}; got {name}", file=sys.stderr)
        return 2
    from fbfm_jax.apps import sharding

    config_cls, run = commands[name]
    try:
        cfg = parse(config_cls, argv[1:], f"fbfm {name}")
        enable_compilation_cache()
        # Several processes (hosts) join into one runtime here, before any JAX computation (see sharding).
        sharding.initialize_from_env()
        if getattr(run, "handles_interrupt", False):
            return int(run(cfg) or 0)
        from fbfm_jax.apps.interrupt import interruptible

        line = f"interrupted: fbfm {name} stopped; the files it finished are whole (each is written atomically)"
        return int(interruptible(lambda: run(cfg), lambda: line) or 0)
    except SystemExit as exc:
        return int(exc.code or 0) if isinstance(exc.code, int) else 2
    except ValueError as exc:
        print(f"fbfm {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # commands without their own handler (eval has one that names its store)
        print(f"\nfbfm {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
