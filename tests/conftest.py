"""Opt-in slow tests: minutes-long end-to-end checks (several training processes, kill -9 and
resume with worker processes, whole-network bfloat16 gradients) stay out of the default run so
that the suite fits its budget on a 2-core CPU; ``SAND_JAX_SLOW_TESTS=1`` runs them too. The
suite compiles with XLA's cheaper backend passes (``CHEAP_XLA_FLAGS``) unless ``XLA_FLAGS``
already sets them."""

import os

import pytest

SLOW_ENV = "SAND_JAX_SLOW_TESTS"

# Most of the suite's time is XLA:CPU compiling small programs that then run for milliseconds:
# the cheaper backend passes take about a third off the compile-bound tests (measured on three
# of the longest, 112 -> 75 CPU-s), and the programs compute the same things (every comparison
# in the suite is against an independent reference or between two runs under these flags).
# Set before any JAX backend starts; flags a user already set win, and subprocesses inherit them.
CHEAP_XLA_FLAGS = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true")
_flags = os.environ.get("XLA_FLAGS", "")
os.environ["XLA_FLAGS"] = " ".join(
    [_flags] + [f for f in CHEAP_XLA_FLAGS if f.split("=")[0] not in _flags]).strip()


def pytest_configure(config):
    config.addinivalue_line("markers", f"slow: a minutes-long end-to-end check, run with {SLOW_ENV}=1")


def pytest_collection_modifyitems(config, items):
    if os.environ.get(SLOW_ENV):
        return
    skip = pytest.mark.skip(reason=f"slow end-to-end check: set {SLOW_ENV}=1 to run it")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
