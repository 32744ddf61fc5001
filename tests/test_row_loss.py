"""The row (disparity) objective ``sand_jax.losses.row_disparity_nce`` against a NumPy float64
transcription of its definition with explicit loops over positives and disparities."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sand_jax import losses

import numpy_reference  # tests/ is on sys.path under pytest


def np_row_loss(f1, f2, matches, valid, n_disp, t, min_offset, sizes):
    def sim(u, v):
        total, start = 0.0, 0
        for s in sizes:
            a, b = u[start:start + s], v[start:start + s]
            total += np.dot(a, b) / math.sqrt(np.dot(a, a) + 1e-12) / math.sqrt(np.dot(b, b) + 1e-12)
            start += s
        return total / len(sizes)

    nll, hits, competing = [], 0, 0
    for (x1, y1, x2, y2), ok in zip(matches.astype(np.float64), valid):
        if not ok:
            continue
        a = numpy_reference.bilinear(f1, x1, y1)
        s_pos = sim(a, numpy_reference.bilinear(f2, x2, y2))
        negs = [sim(a, numpy_reference.bilinear(f2, x1 - k, y2)) for k in range(n_disp)
                if 0 <= x1 - k <= f2.shape[1] - 1 and abs(x1 - k - x2) >= min_offset]
        logits = np.array([s_pos] + negs) / t
        m = logits.max()
        nll.append(m + math.log(np.exp(logits - m).sum()) - s_pos / t)
        if negs:
            competing += 1
            hits += s_pos > max(negs)
    return float(np.mean(nll)) if nll else 0.0, hits / max(competing, 1)


@pytest.mark.parametrize("seed", [0, 1])
def test_row_loss_against_numpy(seed):
    rng = np.random.default_rng(seed)
    f1, f2 = rng.normal(size=(2, 6, 20, 5)).astype(np.float32)
    x1 = rng.uniform(0, 19, 12)
    y = rng.uniform(0, 5, 12)
    x2 = np.clip(x1 - rng.uniform(0, 6, 12), 0, 19)
    matches = np.stack([x1, y, x2, y], -1).astype(np.float32)
    valid = rng.uniform(size=12) > 0.25
    matches[~valid] = np.nan  # padding may hold anything
    got, metrics = jax.jit(lambda a, b, m, v, t: losses.row_disparity_nce(
        a, b, m, v, max_disparity=8, temperature=t, min_offset=1.0, group_sizes=(2, 3)))(
        f1, f2, matches, valid, jnp.float32(0.2))
    want, top1 = np_row_loss(f1, f2, matches, valid, 8, 0.2, 1.0, (2, 3))
    assert float(got) == pytest.approx(want, rel=1e-4)
    assert float(metrics["row_top1"]) == pytest.approx(top1)
    grads = jax.grad(lambda a: losses.row_disparity_nce(a, f2, matches, valid, max_disparity=8, temperature=0.2,
                                                        group_sizes=(2, 3))[0])(jnp.asarray(f1))
    assert np.all(np.isfinite(grads)) and np.any(grads != 0)


def test_identical_rows_give_the_uniform_softmax_and_a_batch_averages_its_pairs():
    """Features constant along the row: every candidate ties with the true match, so the loss
    is log(1 + number of candidates); a pair without valid positives is left out of the mean."""
    f = np.ones((4, 16, 3), np.float32)
    matches = np.array([[10.0, 1.0, 7.0, 1.0]], np.float32)
    loss, metrics = losses.row_disparity_nce(f, f, matches, np.array([True]), max_disparity=6, temperature=0.5)
    # k = 0..5 -> columns 10..5, all inside; |x - 7| >= 1 leaves 5 of them (7 is the match).
    assert float(loss) == pytest.approx(math.log(6), rel=1e-5) and float(metrics["row_top1"]) == 0.0
    batch_loss, _ = losses.batched_row_disparity_nce(
        np.stack([f, f]), np.stack([f, f]), np.stack([matches, matches]), np.array([[True], [False]]),
        max_disparity=6, temperature=0.5)
    assert float(batch_loss) == pytest.approx(float(loss))
    with pytest.raises(ValueError, match="max_disparity must be an integer >= 2"):
        losses.row_disparity_nce(f, f, matches, np.array([True]), max_disparity=1, temperature=0.5)
    with pytest.raises(ValueError, match="min_offset must be finite and non-negative"):
        losses.row_disparity_nce(f, f, matches, np.array([True]), max_disparity=6, temperature=0.5, min_offset=-1)
    with pytest.raises(ValueError, match=r"group_sizes \(1, 1\) must be positive and add up to the 3 channels"):
        losses.row_disparity_nce(f, f, matches, np.array([True]), max_disparity=6, temperature=0.5,
                                 group_sizes=(1, 1))
    with pytest.raises(ValueError, match=r"matches must be \(N, 4\)"):
        losses.row_disparity_nce(f, f, matches[:, :3], np.array([True]), max_disparity=6, temperature=0.5)


def test_census_transform_equals_sgms_numpy_census():
    """The JAX census (the row objective's fused group) against the NumPy one SGM's
    ``sand+census`` cost uses, colour and grey, batched, radius 1 and 2; no gradient flows."""
    from sand_jax import sgm

    rng = np.random.default_rng(3)
    images = rng.uniform(size=(2, 7, 9, 3)).astype(np.float32)
    for r in (1, 2):
        got = np.asarray(losses.census_transform(images, radius=r))
        for i in range(2):
            np.testing.assert_array_equal(got[i], sgm.census_features(images[i], radius=r))
    grey = images[0, ..., :1]
    np.testing.assert_array_equal(np.asarray(losses.census_transform(grey)), sgm.census_features(grey))
    grads = jax.grad(lambda x: jnp.sum(losses.census_transform(x) * x[..., :1]))(jnp.asarray(images[0]))
    assert np.all(np.asarray(grads)[..., 1:] == 0)
    with pytest.raises(ValueError, match="radius must be an integer >= 1"):
        losses.census_transform(images, radius=0)
    with pytest.raises(ValueError, match=r"images must be \(..., H, W, 1\|3\)"):
        losses.census_transform(images[..., :2])
