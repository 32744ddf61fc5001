"""The SAND network and how it computes: the Flax Linen branch (:mod:`sand_jax.nn.network`), its
convolutions (:mod:`sand_jax.nn.conv`, the oneDNN custom calls of :mod:`sand_jax.nn.onednn`),
align-corners resizes (:mod:`sand_jax.nn.resample`), compute dtypes and compiler options
(:mod:`sand_jax.nn.precision`) and the checks and conversion of input images
(:mod:`sand_jax.nn.inputs`).

Nothing is imported here, so importing one of these modules costs that module and its own
imports. The public entry points are re-exported by :mod:`sand_jax` (``features``, ``init``,
``SandBranch``, ...); each module has one import path, ``sand_jax.nn.<module>``.
"""
