"""Checkpoints: one msgpack file with config, normalisation, parameters and a checksum.

Why flax's msgpack serialisation rather than orbax here: the shipped models
are a few MB, a single self-describing file is what a user copies around, and
the write is trivially atomic (temporary name in the same directory, fsync,
`os.replace`). Loading validates the format version, the config, the task and
architecture asked for, every parameter path and shape, and a SHA-256 of the
parameter bytes, so a truncated or mismatched file fails with a clear message.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
from typing import Any, NamedTuple

import jax
import numpy as np
from flax import nnx, serialization

from fbfm_jax.io import atomic_write_bytes
from models import wam
from models.config import WAMConfig
from models.normalize import Normalizer

FORMAT = "fbfm-jax-checkpoint"
FORMAT_VERSION = 1


class Checkpoint(NamedTuple):
    """A loaded model: rebuild it inside `jit` with `nnx.merge(graphdef, params)`."""

    config: WAMConfig
    graphdef: Any  # nnx.GraphDef of the model
    params: dict  # trained (EMA) parameters as a pure dict (nnx.merge accepts it)
    normalizer: Normalizer
    meta: dict  # task, arch, training record


def pure(params) -> dict:
    """Parameters as a plain nested dict (accepts an nnx.State or a dict)."""
    return nnx.to_pure_dict(params) if isinstance(params, nnx.State) else params


def _flat(params) -> dict[str, np.ndarray]:
    leaves = jax.tree_util.tree_flatten_with_path(pure(params))[0]
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in leaves}


def _checksum(flat: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(flat):
        h.update(k.encode())
        h.update(np.ascontiguousarray(flat[k]).tobytes())
    return h.hexdigest()


def save(path: str | os.PathLike, config: WAMConfig, params, normalizer: Normalizer, meta: dict) -> None:
    """Writes a checkpoint atomically (a reader never sees a partial file)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flat = _flat(params)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": config.to_dict(),
        "meta": json.dumps(meta, sort_keys=True),
        "normalizer": normalizer.to_numpy(),
        "params": flat,
        "checksum": _checksum(flat),
    }
    atomic_write_bytes(path, serialization.msgpack_serialize(payload))


def load(path: str | os.PathLike, *, task: str | None = None, arch: str | None = None) -> Checkpoint:
    """Reads and validates a checkpoint.

    Args:
      path: checkpoint file.
      task: if given, the task the checkpoint must have been trained on.
      arch: if given, the architecture it must have ("joint", "stagewise", "world").
    Raises:
      ValueError naming what is wrong: missing, truncated or corrupt file, another
      format version, wrong task or architecture, or a parameter of the wrong shape.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist")
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
    except Exception as exc:  # msgpack raises several types on truncation
        raise ValueError(f"checkpoint {path} is truncated or corrupt ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not an fbfm-jax checkpoint")
    if payload.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"checkpoint {path} has format version {payload.get('format_version')}; "
                         f"this fbfm-jax reads version {FORMAT_VERSION}")
    config = WAMConfig.from_dict(dict(payload["config"]))
    meta = json.loads(payload["meta"])
    if task is not None and meta.get("task") != task:
        raise ValueError(f"checkpoint {path} was trained on task {meta.get('task')!r}, not {task!r}")
    if arch is not None and config.arch != arch:
        raise ValueError(f"checkpoint {path} has architecture {config.arch!r}, not {arch!r}")
    flat = {k: np.asarray(v) for k, v in payload["params"].items()}
    if _checksum(flat) != payload.get("checksum"):
        raise ValueError(f"checkpoint {path} is corrupt: parameter checksum mismatch")
    graphdef, template = nnx.split(wam.build(config), nnx.Param)
    expected = _flat(template)
    if set(flat) != set(expected):
        raise ValueError(f"checkpoint {path} parameters do not match its config: missing "
                         f"{sorted(set(expected) - set(flat))[:5]}, unexpected {sorted(set(flat) - set(expected))[:5]}")
    for k, v in expected.items():
        if flat[k].shape != v.shape or flat[k].dtype != v.dtype:
            raise ValueError(f"checkpoint {path} parameter {k} has shape {flat[k].shape} {flat[k].dtype}; "
                             f"the config needs {v.shape} {v.dtype}")
    leaves, treedef = jax.tree_util.tree_flatten_with_path(pure(template))
    params = jax.tree_util.tree_unflatten(treedef, [flat[jax.tree_util.keystr(p)] for p, _ in leaves])
    return Checkpoint(config, graphdef, params, Normalizer.from_numpy(payload["normalizer"]), meta)
