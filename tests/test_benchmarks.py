"""The benchmarks' own measuring helpers (closed-form cases; the timings themselves are never asserted)."""

import jax
import jax.numpy as jnp
import pytest

from benchmarks.closed_loop import main as closed_loop_main
from benchmarks.common import program_bytes


def test_program_bytes_counts_arguments_outputs_and_temporaries_once():
    x = jnp.zeros(1000, jnp.float32)
    # x + 1: a 4000-byte argument and a 4000-byte output, nothing else.
    assert program_bytes(jax.jit(lambda x: x + 1).lower(x).compile()) == 8000
    # Donated, the output reuses the argument's buffer: counted once.
    assert program_bytes(jax.jit(lambda x: x + 1, donate_argnums=0).lower(x).compile()) == 4000
    assert program_bytes(None) is None


def test_closed_loop_rejects_unknown_sections(capsys):
    with pytest.raises(SystemExit):
        closed_loop_main(["--sections", "throughput,latency"])
    err = capsys.readouterr().err
    assert "--sections" in err and "latency" in err and "paper_sized" in err
