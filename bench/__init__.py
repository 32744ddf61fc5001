"""Benchmarks of sand-jax against the PyTorch twin of the published network (scripts, not tests).

Run from the repository root: ``python -m bench.features`` and ``python -m bench.train_step``.
"""
