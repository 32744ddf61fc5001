"""Input standardisation (sand_jax.nn.network.InputStandardization, beyond the paper): the
layer against PyTorch's InstanceNorm2d, the branch's invariance to a gain and offset of the
image, its parity with the published network on a NumPy-standardised image, tiling, and the
trainer's --standardize-input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sand_jax
from sand_jax.nn.network import INPUT_MEAN, INPUT_STD, InputStandardization

N_DIMS = 8
HW = (41, 47)  # odd: every resize of the network is exercised


@pytest.fixture(scope="module")
def standardizing():
    """The shipped weights (a random network's activations reach 1e6, where float32 rounding
    alone would set the tolerances) with the layer."""
    variables, _ = sand_jax.pretrained.load("32D-GL")
    return sand_jax.with_input_standardization(variables)


def _image(seed, hw=HW):
    return np.random.default_rng(seed).random((*hw, 3), dtype=np.float32)


def test_the_layer_is_instance_norm_with_an_affine_map():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    x = (rng.random((2, 9, 11, 3)) * [1.0, 0.2, 0.01]).astype(np.float32)  # a near-flat channel
    scale, bias = rng.normal(size=3).astype(np.float32), rng.normal(size=3).astype(np.float32)
    got = InputStandardization().apply({"params": {"scale": scale, "bias": bias}}, jnp.asarray(x))
    norm = torch.nn.InstanceNorm2d(3, eps=1e-5, affine=True)
    with torch.no_grad():
        norm.weight.copy_(torch.from_numpy(scale))
        norm.bias.copy_(torch.from_numpy(bias))
        ref = norm(torch.from_numpy(x).permute(0, 3, 1, 2)).permute(0, 2, 3, 1).numpy()
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-4, atol=1e-4)


def test_init_and_with_input_standardization_add_only_the_layer_at_its_initial_values():
    shapes = jax.eval_shape(lambda: sand_jax.init(jax.random.key(3), N_DIMS, standardize_input=True))
    plain_shapes = jax.eval_shape(lambda: sand_jax.init(jax.random.key(3), N_DIMS))
    assert shapes["params"]["input_norm"]["scale"].shape == shapes["params"]["input_norm"]["bias"].shape == (3,)
    assert {k: v for k, v in shapes["params"].items() if k != "input_norm"} == plain_shapes["params"]
    plain = {"params": {"final": {"kernel": jnp.ones((1, 1, 32, N_DIMS))}}, "batch_stats": {}}
    assert not sand_jax.standardizes_input(plain)
    standardizing = sand_jax.with_input_standardization(plain)
    assert sand_jax.standardizes_input(standardizing) and standardizing["params"]["final"] is plain["params"]["final"]
    layer = standardizing["params"]["input_norm"]
    np.testing.assert_array_equal(np.asarray(layer["scale"]), np.float32(INPUT_STD))
    np.testing.assert_array_equal(np.asarray(layer["bias"]), np.float32(INPUT_MEAN))
    assert sand_jax.with_input_standardization(standardizing) is standardizing


def _rel_l2(got, ref):
    return float(np.linalg.norm(np.asarray(got) - ref) / np.linalg.norm(ref))


def test_features_ignore_gain_and_offset_and_match_the_published_network(standardizing):
    image = _image(1)
    dense = np.asarray(sand_jax.features(standardizing, image))
    # Exact but for INPUT_EPSILON beside the variance (1e-5 against 0.083 and 0.021 here).
    assert _rel_l2(sand_jax.features(standardizing, image * 0.5 + 0.2), dense) < 1e-3  # in [0, 1]
    assert _rel_l2(sand_jax.features(standardizing, image * 0.5), dense) < 1e-3
    # The published network on the image standardised in NumPy (float64; within [0, 1] here)
    # with the variables' own (trained, for the shipped model) scale and bias.
    layer = {k: np.asarray(v, np.float64) for k, v in standardizing["params"]["input_norm"].items()}
    x = image.astype(np.float64)
    x = (x - x.mean((0, 1))) / np.sqrt(x.var((0, 1)) + 1e-5) * layer["scale"] + layer["bias"]
    assert 0 <= x.min() and x.max() <= 1
    plain = {**standardizing, "params": {k: v for k, v in standardizing["params"].items() if k != "input_norm"}}
    assert _rel_l2(sand_jax.features(plain, x.astype(np.float32)), dense) < 1e-4


def test_the_trainer_flag_adds_the_layer_to_a_random_or_loaded_start():
    from train import step
    from train.config import TrainConfig

    def has_layer(**fields):  # shapes only: nothing is compiled
        return sand_jax.standardizes_input(jax.eval_shape(lambda: step.initial_variables(TrainConfig(n_dims=N_DIMS, **fields))))

    assert has_layer(standardize_input=True)
    assert has_layer(init_from=f"random:{N_DIMS}", standardize_input=True)
    assert not has_layer(init_from=f"random:{N_DIMS}") and not has_layer()
