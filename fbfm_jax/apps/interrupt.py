"""Ctrl-C that is honoured at once, even while XLA compiles, and never ends in a crash.

A signal reaches Python code only between bytecodes of the main thread, and an XLA compile can keep the
thread that started it in C++ for a minute. So the command runs in a worker thread while the main thread
waits in short joins: Ctrl-C is seen within 0.2 s, one line is printed, and the process leaves with exit
status 130 at once (`os._exit`), without the interpreter's teardown, which could crash inside a compile
still running in the worker. Whatever the command writes goes through atomic writes, so nothing it leaves
is half-written.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports a process stopped by Ctrl-C


def interruptible(work: Callable[[], T], message: Callable[[], str]) -> T:
    """`work()` in a worker thread; on Ctrl-C prints `message()` to stderr and exits with 130.

    Must be called from the main thread (the one signals reach). Exceptions of `work` are re-raised here.
    A run of several processes (`sharding`) calls `work` directly: its collectives stay on the thread that
    joined the runtime, and Ctrl-C stops it as before (a traceback, no line of ours)."""
    from fbfm_jax.apps import sharding

    if os.environ.get(sharding.ENV_COORDINATOR) or os.environ.get(sharding.ENV_AUTO, "") not in ("", "0"):
        return work()
    box: dict = {}

    def target():
        try:
            box["result"] = work()
        except BaseException as exc:  # re-raised in the main thread
            box["error"] = exc

    worker = threading.Thread(target=target, name="fbfm-command", daemon=True)
    worker.start()
    try:
        while worker.is_alive():
            worker.join(0.2)
    except KeyboardInterrupt:
        try:
            line = message()
        except Exception as exc:  # the line must come out even if counting what is saved fails
            line = f"interrupted ({exc})"
        sys.stdout.flush()
        print("\n" + line, file=sys.stderr, flush=True)
        os._exit(EXIT_INTERRUPTED)
    if "error" in box:
        raise box["error"]
    return box["result"]
