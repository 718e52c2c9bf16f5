"""Test-session set-up: environment defaults and the persistent compilation cache.

Sets MUJOCO_GL=egl, no GPU memory preallocation and small notebook sizes (unless
already set), XLA's fast-compile flags (XLA_FLAGS, appended), and points
JAX's persistent compilation cache at `.jax_cache` (or $FBFM_JAX_CACHE), so
that repeated CI runs and the notebook kernels reuse XLA programs compiled by
earlier tests, which keeps the suite within its CPU budget.
No numerics checks are switched on: NaN and Inf propagate as JAX does by
default, and tests that care about them assert on them explicitly.

Tiers: `pytest -m "not slow"` is the fast loop; the `slow` marker sits on the
end-to-end, sharding, expert and notebook tests (the notebooks, collected by
nbmake, are marked here).
"""

import os
import pathlib
import subprocess
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# Notebooks executed by nbmake inherit this environment: small sizes, the shared cache.
os.environ.setdefault("FBFM_NOTEBOOK_SIZE", "small")
# The suite's time is mostly XLA compiles of programs that then run for milliseconds, so it compiles them with
# LLVM's cheap pipeline and XLA's older elementwise emitters: less than half the compile time of an evaluation
# program, which then runs about twice as slowly. FBFM_TEST_FULL_OPT=1 keeps XLA's defaults.
FAST_COMPILE_FLAGS = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true",
                      "--xla_cpu_use_fusion_emitters=false")


def _xla_accepts(flags: str) -> bool:
    """Whether this jaxlib's XLA knows every flag in `flags`: an unknown one aborts the process that reads it, and
    XLA drops flags between releases (the emitter switch is gone from newer ones)."""
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    probe = [sys.executable, "-c", "import jax.numpy as jnp; jnp.ones(1).block_until_ready()"]
    return subprocess.run(probe, env=env, capture_output=True, timeout=300).returncode == 0


def _fast_compile_flags() -> None:
    """Appends the accepted fast-compile flags to XLA_FLAGS once, before any backend starts: in pytest's main process,
    whose environment the xdist workers, subprocesses and notebook kernels inherit."""
    if os.environ.get("FBFM_TEST_FULL_OPT") == "1" or os.environ.get("FBFM_TEST_XLA_FLAGS_SET") == "1":
        return
    base = os.environ.get("XLA_FLAGS", "")
    for n in range(len(FAST_COMPILE_FLAGS), 0, -1):  # the newest flag may be the one a release dropped
        flags = f"{base} {' '.join(FAST_COMPILE_FLAGS[:n])}".strip()
        if _xla_accepts(flags):
            os.environ["XLA_FLAGS"] = flags
            break
    os.environ["FBFM_TEST_XLA_FLAGS_SET"] = "1"


_fast_compile_flags()

import jax  # noqa: E402
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

_ROOT = pathlib.Path(__file__).resolve().parents[1]
_CACHE = pathlib.Path(os.environ.get("FBFM_JAX_CACHE", _ROOT / ".jax_cache"))
_CACHE.mkdir(parents=True, exist_ok=True)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
# jax_debug_nans stays off (JAX's default): several tests feed NaNs or produce
# non-finite updates on purpose to check that the library rejects them, so a
# non-finite value is caught only by the assertions that look for it. Implicit
# rank promotion is allowed, as by default; stated here so that it is explicit.
jax.config.update("jax_numpy_rank_promotion", "allow")

# Property tests: few examples (each may compile a small program), no deadline (a first call
# compiles), derandomized so that CI sees the same examples on every run, no example database
# written into the repository.
settings.register_profile("fbfm", max_examples=25, deadline=None, derandomize=True, database=None)
settings.load_profile("fbfm")

_NOTEBOOKS = _ROOT / "notebooks"


# The files that take longest cold, longest first. The two workers take whole files in collection order
# (`--dist loadfile --no-loadscope-reorder`, pyproject.toml), so starting these first leaves the many short files
# to even out the end, where xdist's default order (by number of tests) left the notebooks for last.
LONGEST_FIRST = ("tests/test_apps_sweep.py", "tests/test_sharding.py", "tests/test_apps.py", "tests/test_sim_data.py",
                 "notebooks/01_quickstart.ipynb", "tests/test_models.py", "notebooks/03_gain_sweep.ipynb",
                 "tests/test_cli_interrupt.py", "tests/test_rollout.py", "tests/test_samplers.py",
                 "notebooks/02_anatomy_of_the_guided_field.ipynb", "tests/test_coupling.py", "tests/test_sim_envs.py")


def pytest_collection_modifyitems(config, items):
    """Marks every notebook item (nbmake runs each notebook end to end) as slow; puts the longest files first."""
    for item in items:
        if _NOTEBOOKS in pathlib.Path(str(item.path)).resolve().parents:
            item.add_marker(pytest.mark.slow)

    def rank(item):
        path = pathlib.Path(str(item.path)).resolve()
        rel = path.relative_to(_ROOT).as_posix() if path.is_relative_to(_ROOT) else ""
        return LONGEST_FIRST.index(rel) if rel in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)  # stable: each file's own order is kept
