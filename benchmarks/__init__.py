"""Benchmarks of fbfm-jax (run one command each; numbers go to docs/performance.md)."""
