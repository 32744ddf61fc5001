"""Reliability cases of issue 29 whose module's own test file belongs to another part of the
project (``sand_jax.heads.cost_volume``, tested in ``tests/test_heads.py``): each bad argument
is a ValueError of one line naming it, never a silent truncation."""

from __future__ import annotations

import numpy as np
import pytest

from sand_jax import heads
from sand_jax.heads.cost_volume import downsample_features


@pytest.mark.parametrize("kwargs, name", [
    (dict(max_disparity=4.7), "max_disparity"),  # was silently 4
    (dict(max_disparity=8.0), "max_disparity"),
    (dict(max_disparity=float("inf")), "max_disparity"),  # was an OverflowError
    (dict(max_disparity=float("nan")), "max_disparity"),
    (dict(max_disparity=True), "max_disparity"),
    (dict(max_disparity=8, downsample=2.5), "downsample"),
])
def test_cost_volume_refuses_non_integer_sizes(kwargs, name):
    f = np.zeros((8, 8, 2), np.float32)
    kwargs = dict(downsample=4) | kwargs
    with pytest.raises(ValueError, match=f"cost_volume: {name} must be an integer") as e:
        heads.cost_volume(f, f, **kwargs)
    assert "\n" not in str(e.value)
    assert heads.cost_volume(f, f, np.int64(8), downsample=4).shape == (2, 2, 2, 4)


def test_downsample_features_refuses_a_non_integer_factor():
    with pytest.raises(ValueError, match="factor must be an integer, got 2.5"):
        downsample_features(np.zeros((1, 8, 8, 2), np.float32), 2.5)
