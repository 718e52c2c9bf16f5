"""Entry point of the `fbfm` console script.

Each command's flags are generated from its frozen config dataclass by tyro,
so a flag and a config field never disagree:

    fbfm eval     closed-loop comparison of NONE / RTC / BID / FBFM on shipped checkpoints
    fbfm train    flow-matching training of a WAM on demonstrations
    fbfm data     scripted-expert demonstrations with noise injection
    fbfm render   animated rollouts of a task
    fbfm sweep    vmapped gain sweeps in one compile
    fbfm predict  state-prediction coverage ablation of the world model
    fbfm mechanism  the context-switch and cross-modal correction analysis
    fbfm compare  paired test of two eval stores (e.g. two checkpoints) on the same episodes
"""

from __future__ import annotations

import os
import sys

USAGE = __doc__.split("\n\n")[2]


def _commands():
    # Imported lazily so that `fbfm --help` and `import fbfm_jax` stay light.
    # Every command's dependencies are install requirements, so an ImportError here is a bug to see, not a
    # command to drop silently.
    from fbfm_jax.apps import compare, diagnostics_app, train_app
    from fbfm_jax.apps import eval as eval_app

    table = {"eval": (eval_app.EvalConfig, eval_app.main), "compare": (compare.CompareConfig, compare.main)}
    table.update(train_app.COMMANDS)
    table.update(diagnostics_app.COMMANDS)
    return table


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: fbfm <command> [flags]   (fbfm <command> --help for the flags)\n" + USAGE)
        return 0 if argv else 2
    commands = _commands()
    name = argv[0]
    if name not in commands:
        print(f"fbfm: error: unknown command {name!r}; choose from {', '.join(commands)}", file=sys.stderr)
        return 2
    import tyro

    from fbfm_jax.apps import sharding

    config_cls, run = commands[name]
    try:
        # tyro reports a config's own ValueError (its __post_init__ checks) and exits with 2.
        cfg = tyro.cli(config_cls, args=argv[1:], prog=f"fbfm {name}")
        # Several processes (hosts) join into one runtime here, before any JAX computation (see sharding).
        sharding.initialize_from_env()
        return int(run(cfg) or 0)
    except SystemExit as exc:
        return int(exc.code or 0) if isinstance(exc.code, int) else 2
    except ValueError as exc:
        print(f"fbfm {name}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
