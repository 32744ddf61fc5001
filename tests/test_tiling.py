"""Tiled dense features (``sand_jax.tiling``) against the untiled network.

The reference is :func:`sand_jax.features` on the whole image. The image (400 x 260) and the
tiles (136 x 128, tiles under ``tiling.MIN_TILE`` = 128 px are refused) are sized so that every
encoder stage cuts it into three crops or more along one axis (the first and last clamped to
the border, the middle ones not) and the decoder into three tiles along both axes, at a
fraction of the cost of a large square image; ``bench/export.py`` compares the two
at 1000 x 1500 and measures their peak memory.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sand_jax
from sand_jax import tiling
from sand_jax.nn.network import INPUT_MEAN, INPUT_STD


def _randomised(n_dims: int, seed: int):
    """Random weights (He-normal, fan-out, as init) with random BN affine parameters and
    running statistics (init's are 1 / 0 / 0 / 1, which would hide a misplaced
    normalisation), drawn in NumPy on init's shapes (no initialiser to compile)."""
    shapes = jax.eval_shape(lambda: sand_jax.init(jax.random.key(0), n_dims))
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = path[-1].key
        if name == "kernel":
            kh, kw, _, co = leaf.shape
            value = rng.normal(0.0, np.sqrt(2.0 / (kh * kw * co)), leaf.shape)
        elif name in ("var", "scale"):
            value = rng.uniform(0.5, 1.5, leaf.shape)
        else:  # bias, mean
            value = rng.normal(0.0, 0.2, leaf.shape)
        return jnp.asarray(value, jnp.float32)

    return jax.tree_util.tree_map_with_path(draw, shapes)


def _rel(got, ref):
    return float(np.max(np.abs(np.asarray(got) - np.asarray(ref))) / np.max(np.abs(np.asarray(ref))))


@pytest.mark.parametrize("hw, tile", [((600, 300), (240, 128)), ((300, 610), (128, 240)), ((345, 1001), (128, 333))])
def test_the_plan_covers_every_cell_once_from_crops_that_reach_far_enough(hw, tile):
    plan = tiling.tile_plan(hw, tile)
    sizes = (hw[0] + 100, hw[1] + 100)
    for k, stage in enumerate(plan["stages"]):
        stride, reach = tiling.ENCODER_STAGES[k][2], tiling.stage_reach(k)
        assert stage["input_hw"] == sizes
        for axis, n_in in enumerate(sizes):
            n_out = -(-n_in // stride)
            crops, length = stage["crops"][axis], stage["crop_hw"][axis]
            owned = np.concatenate([np.arange(u0, u1) for _, u0, u1 in crops])
            np.testing.assert_array_equal(owned, np.arange(n_out))  # a partition, in order
            for start, u0, u1 in crops:
                assert start % stride == 0 and 0 <= start and start + length <= n_in
                # every owned cell's reach lies inside the crop, or the crop ends at the map's
                # border (where its convolutions' zero padding is the network's own)
                assert start == 0 or stride * u0 - reach >= start
                assert start + length == n_in or stride * (u1 - 1) + reach < start + length
        sizes = tuple(-(-n // stride) for n in sizes)
    for axis, n in enumerate(hw):
        t, starts = plan["tile_hw"][axis], plan["decoder_tiles"][axis]
        covered = np.zeros(n, bool)
        for s in starts:
            covered[s : s + t] = True
        assert covered.all() and starts[-1] + t == n


@pytest.mark.parametrize("stage, channels", [(0, 3), (1, 32), (2, 64)])
def test_each_stage_reach_is_its_measured_receptive_field(stage, channels):
    """An input pixel changes exactly the output cells within stage_reach() of it (every
    phase of the stride tried); the whole encoder's reach is 215 px, the 431-px window (2 x 215 + 1) docs/export.md quotes."""
    assert tiling.encoder_reach() == 215
    reach, stride = tiling.stage_reach(stage), tiling.ENCODER_STAGES[stage][2]
    variables = _randomised(32, seed=1)
    x = np.random.default_rng(0).random((1, 4 * reach + 16, 6, channels), dtype=np.float32)

    def out(a):
        got = tiling._run_stage(variables, jnp.asarray(a), stage)
        return np.asarray(got[1] if stage == 0 else got)[0]

    base = out(x)
    furthest = []
    for r in range(2 * reach, 2 * reach + stride):
        y = x.copy()
        y[0, r, 3] += 5.0
        rows = np.nonzero(np.abs(out(y) - base).max(axis=(1, 2)) > 0)[0]
        assert rows.size and np.all(np.diff(rows) == 1)
        furthest.append(max(r - stride * rows.min(), stride * rows.max() - r))
    assert max(furthest) == reach


def test_tiled_equals_untiled():
    """Unbatched uint8 input, n_dims 32 (the final 1x1 conv after the last upsample); the
    describe tests cover a batch and n_dims 8 (the conv before it) against features too."""
    hw, tile = (400, 260), (136, 128)
    variables = _randomised(32, seed=32)
    image = (np.random.default_rng(32).random((*hw, 3)) * 255).astype(np.uint8)
    plan = tiling.tile_plan(hw, tile)
    for stage in plan["stages"]:  # every stage is cut, one axis into three crops at least
        assert max(len(c) for c in stage["crops"]) >= 3
    assert min(len(t) for t in plan["decoder_tiles"]) == 3
    got = sand_jax.features(variables, image, tile=tile)  # the public entry: features_tiled
    ref = sand_jax.features(variables, image)
    assert got.shape == ref.shape == (*hw, 32) and got.dtype == jnp.float32
    assert _rel(got, ref) < 1e-5
    # A standardising branch (params['input_norm']) standardises with the whole image's
    # statistics, not a tile's (half the image darker makes the two differ): the same tiles
    # as the published network on the image standardised in NumPy (no new compilation).
    image[:, :130] //= 3
    x = image / 255.0
    x = (x - x.mean((0, 1))) / np.sqrt(x.var((0, 1)) + 1e-5) * INPUT_STD + INPUT_MEAN
    assert 0 <= x.min() and x.max() <= 1
    got = sand_jax.features(sand_jax.with_input_standardization(variables), image, tile=tile)
    assert _rel(got, sand_jax.features(variables, x.astype(np.float32), tile=tile)) < 1e-5
    with pytest.raises(ValueError, match="float32 only"):
        sand_jax.features(variables, image, tile=tile, dtype=jnp.bfloat16)


def test_a_tile_as_large_as_the_image_is_one_crop_and_one_tile():
    plan = tiling.tile_plan((40, 50), (128, 128))
    assert [s["crops"] for s in plan["stages"]] == [
        ([(0, 0, 70)], [(0, 0, 75)]), ([(0, 0, 35)], [(0, 0, 38)]), ([(0, 0, 35)], [(0, 0, 38)])]
    assert plan["decoder_tiles"] == ([0], [0]) and plan["tile_hw"] == (40, 50)


@pytest.mark.parametrize("tile", [(0, 8), (8,), "ab", None, "88", "128128", (2.5, 128), (128.0, 128),
                                  (float("inf"), 128), (float("nan"), 128), (True, 128), (1, 1), (127, 128)])
def test_bad_tiles_are_refused(tile):
    """Never truncated ("88" was (8, 8), 2.5 was 2), never an OverflowError (inf), never
    below MIN_TILE (1 x 1 tiles took 90 s for a 64 x 64 image)."""
    variables = {"params": {"final": {"kernel": jnp.zeros((1, 1, 32, 4))}}}
    with pytest.raises(ValueError, match=f"tile must be two integers \\(th, tw\\) of at least {tiling.MIN_TILE} px"):
        tiling.features_tiled(variables, np.zeros((8, 8, 3), np.float32), tile)
    if tile is not None:  # features' tile=None is the untiled map
        with pytest.raises(ValueError, match="tile must be two integers"):
            sand_jax.features(variables, np.zeros((8, 8, 3), np.float32), tile=tile)
    with pytest.raises(ValueError, match="tile must be two integers"):
        tiling.tile_plan((8, 8), tile)
    assert tiling.check_tile((np.int64(128), 300)) == (128, 300)


def test_bad_images_get_the_features_messages():
    variables = {"params": {"final": {"kernel": jnp.zeros((1, 1, 32, 4))}}}
    with pytest.raises(ValueError, match="float values must lie in"):
        tiling.features_tiled(variables, np.full((8, 8, 3), 255.0, np.float32), (128, 128))
    with pytest.raises(ValueError, match="channels"):
        tiling.features_tiled(variables, np.zeros((8, 8, 2), np.float32), (128, 128))


@pytest.mark.skipif(not os.environ.get("SAND_JAX_LARGE_TESTS"),
                    reason="about a minute on an idle 2-core CPU; set SAND_JAX_LARGE_TESTS=1 "
                           "(bench/export.py makes the same comparison with peak memory)")
def test_tiled_equals_untiled_at_1000x1500():
    variables = _randomised(32, seed=3)
    image = np.random.default_rng(3).random((1000, 1500, 3), dtype=np.float32)
    ref = np.asarray(sand_jax.features(variables, image))
    got = np.asarray(tiling.features_tiled(variables, image, (512, 512)))
    assert got.shape == ref.shape == (1000, 1500, 32)
    assert _rel(got, ref) < 1e-5
