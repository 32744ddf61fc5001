"""The hierarchical contrastive loss against a plain NumPy transcription of method.md."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sand_jax import losses

import numpy_reference  # tests/ is on sys.path under pytest


np_bilinear = numpy_reference.bilinear


def np_loss(f1, f2, matches, valid, negatives, margins, sizes):
    """method.md, written out term by term with Python loops."""
    bounds = np.cumsum([0] + list(sizes))
    pos, neg, count = 0.0, 0.0, 0
    n_neg = negatives.shape[2]
    for k in range(matches.shape[0]):
        if not valid[k]:
            continue
        count += 1
        a = np_bilinear(f1, matches[k, 0], matches[k, 1])
        b = np_bilinear(f2, matches[k, 2], matches[k, 3])
        for i in range(len(sizes)):
            lo, hi = bounds[i], bounds[i + 1]
            pos += 0.5 * np.sum((a[lo:hi] - b[lo:hi]) ** 2)
        for j in range(n_neg):
            for i in range(len(sizes)):
                lo, hi = bounds[i], bounds[i + 1]
                c = np_bilinear(f2, *negatives[i, k, j])
                d = np.sqrt(np.sum((a[lo:hi] - c[lo:hi]) ** 2))
                neg += 0.5 * max(0.0, margins[i] - d) ** 2
    if count == 0:
        return 0.0
    return pos / count + neg / (count * n_neg)


def random_problem(seed, c=7, n=13, n_neg=4, s=3, hw=(9, 11)):
    rng = np.random.default_rng(seed)
    h, w = hw
    # Small descriptor scale so that some hinges are active and some are not.
    f1 = rng.normal(size=(h, w, c)).astype(np.float32) * 0.3
    f2 = rng.normal(size=(h, w, c)).astype(np.float32) * 0.3
    pts = lambda *lead: np.stack(  # noqa: E731
        [rng.uniform(0, w - 1, lead), rng.uniform(0, h - 1, lead)], -1).astype(np.float32)
    matches = np.concatenate([pts(n), pts(n)], -1)
    valid = rng.uniform(size=n) < 0.7
    negatives = pts(s, n, n_neg)
    margins = rng.uniform(0.2, 1.5, size=s).astype(np.float32)
    return f1, f2, matches, valid, negatives, margins


@pytest.fixture(scope="module")
def jitted_loss():
    return jax.jit(losses.hierarchical_contrastive, static_argnames="group_sizes")


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("sizes", [None, (1, 4, 2)])
def test_matches_numpy_transcription(jitted_loss, seed, sizes):
    f1, f2, matches, valid, negatives, margins = random_problem(seed)
    loss, metrics = jitted_loss(f1, f2, matches, valid, negatives, margins=margins,
                                group_sizes=sizes)
    # The default split of 7 channels into 3 groups is (3, 2, 2).
    want = np_loss(f1, f2, matches, valid, negatives, margins, sizes or (3, 2, 2))
    np.testing.assert_allclose(float(loss), want, rtol=1e-5)
    assert int(metrics["num_valid"]) == int(valid.sum())
    chex.assert_shape(metrics["negative_distance"], (3,))


def test_positive_distance_metric_is_the_full_distance(jitted_loss):
    f1, f2, matches, valid, negatives, margins = random_problem(4)
    _, metrics = jitted_loss(f1, f2, matches, valid, negatives, margins=margins)
    d = [np.linalg.norm(np_bilinear(f1, *m[:2]) - np_bilinear(f2, *m[2:]))
         for m, v in zip(matches, valid) if v]
    np.testing.assert_allclose(float(metrics["positive_distance"]), np.mean(d), rtol=1e-5)


def test_margins_are_per_group(jitted_loss):
    f1, f2, matches, valid, negatives, _ = random_problem(5)
    valid[:] = True
    # Margin 0 in a group switches its negative hinge off entirely.
    loss_a, ma = jitted_loss(f1, f2, matches, valid, negatives, margins=np.array([0., 0., 0.]))
    assert float(ma["negative_term"]) == 0.0
    loss_b, mb = jitted_loss(f1, f2, matches, valid, negatives, margins=np.array([0., 0., 5.]))
    assert float(mb["negative_term"]) > 0.0
    np.testing.assert_allclose(float(ma["positive_term"]), float(mb["positive_term"]), rtol=1e-6)


def test_no_valid_positive_gives_zero_loss_and_gradients():
    f1, f2, matches, valid, negatives, margins = random_problem(6)
    valid[:] = False

    def f(a, b):
        return losses.hierarchical_contrastive(a, b, matches, valid, negatives, margins=margins)[0]

    loss, grads = jax.jit(jax.value_and_grad(f, argnums=(0, 1)))(f1, f2)
    assert float(loss) == 0.0
    for g in grads:
        assert np.all(np.asarray(g) == 0.0)


def test_coincident_descriptors_give_finite_gradients():
    f = np.ones((6, 6, 4), np.float32)  # every descriptor identical: all distances are 0
    matches = np.array([[1.0, 1.0, 2.0, 2.0], [3.5, 2.0, 3.5, 2.0]], np.float32)
    valid = np.array([True, True])
    negatives = np.full((2, 2, 3, 2), 4.0, np.float32)

    def loss(a, b):
        return losses.hierarchical_contrastive(a, b, matches, valid, negatives,
                                               margins=jnp.array([0.5, 0.5]))[0]

    value, grads = jax.value_and_grad(loss, argnums=(0, 1))(f, f)
    # Every hinge is at its maximum: 2 groups * 1/2 * 0.5^2.
    np.testing.assert_allclose(float(value), 2 * 0.5 * 0.25, rtol=1e-6)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))


def test_batched_form_averages_pairs_with_positives():
    problems = [random_problem(s) for s in (7, 8)]
    stacked = [np.stack(x) for x in zip(*problems)]
    stacked[3][1][:] = False  # the second pair has no valid positive and must not dilute
    f1, f2, matches, valid, negatives, margins = stacked
    loss, metrics = jax.jit(losses.batched_hierarchical_contrastive)(
        f1, f2, matches, valid, negatives, margins=margins[0])
    want = np_loss(*[x[0] for x in stacked[:5]], margins[0], (3, 2, 2))
    np.testing.assert_allclose(float(loss), want, rtol=1e-5)
    assert int(metrics["num_valid"]) == int(valid.sum())


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda p: p.__setitem__(2, p[2][:, :3]), "matches must be"),
        (lambda p: p.__setitem__(3, p[3][:-1]), "valid must be"),
        (lambda p: p.__setitem__(4, p[4][:, :-1]), "negatives must be"),
        (lambda p: p.__setitem__(5, p[5][:2]), "margins must be"),
    ],
)
def test_bad_shapes_are_named(change, message):
    p = list(random_problem(9))
    change(p)
    with pytest.raises(ValueError, match=message):
        losses.hierarchical_contrastive(*p[:5], margins=p[5])


def test_bad_group_sizes_are_named():
    p = random_problem(10)
    with pytest.raises(ValueError, match="group_sizes"):
        losses.hierarchical_contrastive(*p[:5], margins=p[5], group_sizes=(3, 3, 3))
