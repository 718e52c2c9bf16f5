"""The public API: a small top level (what a notebook calls), the rest through submodules."""

import importlib
import json
import os
import subprocess
import sys
import types

import pytest

import fbfm_jax


def test_all_is_exactly_the_public_top_level():
    # A fresh interpreter, so that no earlier test's `import fbfm_jax.apps` adds an attribute.
    code = "import json, fbfm_jax; print(json.dumps(sorted(n for n in vars(fbfm_jax) if not n.startswith('_'))))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    public = json.loads(out.stdout.strip().splitlines()[-1])
    assert public == sorted(fbfm_jax.__all__)
    assert len(set(fbfm_jax.__all__)) == len(fbfm_jax.__all__)


def test_the_top_level_stays_small():
    names = [n for n in fbfm_jax.__all__ if not isinstance(getattr(fbfm_jax, n), types.ModuleType)]
    assert 15 <= len(names) <= 20, names


@pytest.mark.parametrize("name", fbfm_jax.__all__)
def test_each_name_imports(name):
    obj = getattr(importlib.import_module("fbfm_jax"), name)
    if isinstance(obj, types.ModuleType):
        assert obj.__name__ == f"fbfm_jax.{name}"
    else:
        # a top-level name is its module's own object, listed in that module's __all__
        home = importlib.import_module(obj.__module__)
        assert getattr(home, name) is obj and name in home.__all__, obj.__module__


def test_module_all_lists_only_what_exists():
    for name in fbfm_jax.__all__:
        module = getattr(fbfm_jax, name)
        if isinstance(module, types.ModuleType) and hasattr(module, "__all__"):
            missing = [n for n in module.__all__ if not hasattr(module, n)]
            assert not missing, (name, missing)
