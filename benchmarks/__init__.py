"""Benchmarks of fbfm-jax (run one command each; numbers go to benchmarks/RESULTS.md)."""
