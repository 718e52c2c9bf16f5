"""Where a number came from: commit, device, versions, date, command."""

from __future__ import annotations

import datetime
import os
import pathlib
import platform
import subprocess
import sys

import jax

ROOT = pathlib.Path(__file__).resolve().parents[2]


def commit() -> str:
    """`git rev-parse --short HEAD` (+ "-dirty" for a changed tree); `FBFM_COMMIT` where there is no git.

    A copy of the tree without its .git (a remote GPU machine) names its commit
    through the environment variable `FBFM_COMMIT`.
    """
    if os.environ.get("FBFM_COMMIT"):
        return os.environ["FBFM_COMMIT"]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head + ("-dirty" if dirty else "")
    except Exception:
        return "unknown"


def record(command: str | None = None) -> dict:
    """Provenance fields to store beside every result."""
    dev = jax.devices()[0]
    return {
        "commit": commit(),
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '?')} x{jax.device_count()}",
        "processes": jax.process_count(),  # > 1: one evaluation over several hosts' devices
        "jax": jax.__version__,
        "python": platform.python_version(),
        "command": command or " ".join(["fbfm"] + sys.argv[1:]),
        # the attention layout the models trace on this backend ("auto", models.layers.attention_layout);
        # records without the key meant "tokens" everywhere
        "default_attention": _default_attention(),
    }


def _default_attention() -> str:
    from models.layers import attention_layout  # here, not at import: the core library needs no flax

    return attention_layout("auto")
