"""The `fbfm` command line: the one place that wires `models` and `sim` into `fbfm_jax`."""
