"""Opt-in slow tests: minutes-long end-to-end checks (several training processes, kill -9 and
resume with worker processes, whole-network bfloat16 gradients) stay out of the default run so
that the suite fits its budget on a 2-core CPU; ``SAND_JAX_SLOW_TESTS=1`` runs them too."""

import os

import pytest

SLOW_ENV = "SAND_JAX_SLOW_TESTS"


def pytest_configure(config):
    config.addinivalue_line("markers", f"slow: a minutes-long end-to-end check, run with {SLOW_ENV}=1")


def pytest_collection_modifyitems(config, items):
    if os.environ.get(SLOW_ENV):
        return
    skip = pytest.mark.skip(reason=f"slow end-to-end check: set {SLOW_ENV}=1 to run it")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
