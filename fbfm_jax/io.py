"""Atomic file writes, the one helper every writer of results, stores and checkpoints uses.

A leaf module (standard library only), so that `fbfm_jax.apps`, `models` and
`sim` can all import it without importing each other.
"""

from __future__ import annotations

import os
import pathlib
import tempfile
from collections.abc import Callable
from typing import IO, Any


def atomic_write(path: str | os.PathLike, write: Callable[[IO[Any]], object], binary: bool = False) -> pathlib.Path:
    """`write(file)` into a temporary file beside `path`, then renames it onto `path`.

    Readers (and a resumed run after a crash or Ctrl-C) see the old file or the whole new one, never a
    partial one: the rename is atomic on one file system, and the temporary file is removed if `write`
    raises. Parent directories are created. Returns `path`.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"newline": ""})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())  # the data is on disk before the name points at it (a crash keeps the old file)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; results and checkpoints are shared files
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> pathlib.Path:
    return atomic_write(path, lambda f: f.write(text))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> pathlib.Path:
    return atomic_write(path, lambda f: f.write(data), binary=True)
