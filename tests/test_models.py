"""sand_jax.models.Model: the one record of a loaded network and its dense function."""

import jax
import numpy as np
import pytest

import sand_jax
from sand_jax import models
from train import finetune

N_DIMS = 8  # random:8, as test_eval_scripts: its initialiser is compiled once for the suite


@pytest.fixture(scope="module")
def images():
    return np.random.default_rng(0).uniform(size=(2, 16, 16, 3)).astype(np.float32)


def _unit_groups(dense: np.ndarray, sizes) -> np.ndarray:
    """NumPy reference: each group divided by its Euclidean length."""
    out, start = [], 0
    for n in sizes:
        g = dense[..., start:start + n].astype(np.float64)
        out.append(g / np.linalg.norm(g, axis=-1, keepdims=True))
        start += n
    return np.concatenate(out, -1)


def test_dense_is_the_features_with_each_group_at_unit_length(images):
    variables = models.random_variables(N_DIMS)
    model = models.Model.from_variables(variables, group_sizes=(3, 5), l2_normalize=True)
    raw = np.asarray(sand_jax.features(variables, images), np.float64)
    want = _unit_groups(raw, (3, 5))
    np.testing.assert_allclose(model.dense(images), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(model.dense(images[0]), want[0], rtol=1e-5, atol=1e-6)  # one image
    np.testing.assert_allclose(np.asarray(model.jitted()(variables, images)), want, rtol=1e-5, atol=1e-6)
    assert model.jitted() is models.jitted_dense((3, 5), True)  # one compiled function per form
    # Without l2_normalize (the default): the features unchanged.
    plain = models.Model.from_variables(variables)
    np.testing.assert_array_equal(plain.dense(images), raw.astype(np.float32))
    assert plain.group_sizes == (N_DIMS,) and plain.mining == "-" and not plain.l2_normalize


@pytest.mark.parametrize("sizes", [(3, 4), (8, 0), (9,)])
def test_from_variables_refuses_groups_that_are_not_the_channels(sizes):
    with pytest.raises(ValueError, match=r"group_sizes .* sum to the network's 8 channels"):
        models.Model.from_variables(models.random_variables(N_DIMS), group_sizes=sizes)


def test_a_random_key_draws_random_n_but_not_a_seeded_spec():
    key = jax.random.key(11)
    drawn = models.load_model_spec(f"random:{N_DIMS}", random_key=key)
    want = sand_jax.init(key, N_DIMS)
    for a, b in zip(jax.tree.leaves(drawn.variables), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    seeded = models.load_model_spec(f"random:{N_DIMS}:0", random_key=key)  # its own seed wins
    assert seeded.variables is models.random_variables(N_DIMS, 0)
    assert drawn.kind == seeded.kind == "random" and drawn.description == f"random {N_DIMS}D SAND network"


def test_a_label_is_a_new_record_of_the_same_network():
    model = models.load_model_spec(f"random:{N_DIMS}")
    named = model.with_label("baseline")
    assert named.label == "baseline" and model.label == f"random-init {N_DIMS}D"
    assert named.variables is model.variables and named.spec == model.spec


def test_the_fine_tuning_loop_reads_its_branch_as_a_model():
    assert finetune.load_branch("none", jax.random.key(0), allow_none=True) is None
    assert finetune.describe_branch(None) == "raw images" and finetune.branch_groups(None) == ((), False)
    with pytest.raises(finetune.ConfigError, match="features: 'none'"):
        finetune.load_branch("none", jax.random.key(0))
    branch = finetune.load_branch(f"random:{N_DIMS}", jax.random.key(0))
    assert isinstance(branch, models.Model) and finetune.branch_groups(branch) == ((N_DIMS,), False)
    with pytest.raises(finetune.ConfigError, match="features: 'random:0'"):
        finetune.load_branch("random:0", jax.random.key(0))
