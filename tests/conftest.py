"""Test-session set-up: persistent compilation cache and strict numerics.

The cache lets repeated CI runs and the notebook kernels reuse XLA programs
compiled by earlier tests, which keeps the suite within its CPU budget.
"""

import os
import pathlib

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# Notebooks executed by nbmake inherit this environment: small sizes, the shared cache.
os.environ.setdefault("FBFM_NOTEBOOK_SIZE", "small")

import jax  # noqa: E402

_CACHE = pathlib.Path(os.environ.get("FBFM_JAX_CACHE", pathlib.Path(__file__).parents[1] / ".jax_cache"))
_CACHE.mkdir(parents=True, exist_ok=True)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
# NaNs must surface as failures of the assertions that look for them, not as
# silent propagation; debug_nans stays off because several tests feed NaNs on
# purpose to check that they are rejected.
jax.config.update("jax_numpy_rank_promotion", "allow")
