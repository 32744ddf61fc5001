"""Training programs on top of the sand_jax library (``python -m train.main``)."""
