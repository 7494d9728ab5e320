"""Benchmarks of mqes-jax (not part of the installed package): ``mqes-jax bench`` or
``python -m benchmarks.bench`` from the repository root. See ``benchmarks/README.md``."""
