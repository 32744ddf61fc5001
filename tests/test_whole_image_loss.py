"""The whole-image objective (``sand_jax.losses.whole_image_nce``) against a NumPy float64
transcription of its definition with explicit loops over positives, groups and candidates."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sand_jax import losses

import numpy_reference  # tests/ is on sys.path under pytest


def np_whole_image(f1, f2, matches, valid, annuli, temps, stride, min_radius, sizes):
    """Per group: mean over valid positives of -log softmax of the true match among itself and
    every stride-th pixel of image 2 inside the group's annulus; summed over groups. Top-1: the
    fraction of the positives with a candidate whose true match is nearer than all (0 if none)."""
    f1, f2 = f1.astype(np.float64), f2.astype(np.float64)
    bounds = np.cumsum([0] + list(sizes))
    h, w = f2.shape[:2]
    total, top1 = [], []
    for i, (alpha, beta) in enumerate(annuli):
        lo, hi = bounds[i], bounds[i + 1]
        nlls, hits = [], []
        for k in range(matches.shape[0]):
            if not valid[k]:
                continue
            x1, y1, x2, y2 = matches[k].astype(np.float64)
            a = numpy_reference.bilinear(f1, x1, y1)[lo:hi]
            p = numpy_reference.bilinear(f2, x2, y2)[lo:hi]
            d_pos = math.sqrt(np.sum((a - p) ** 2))
            logits = [-d_pos / temps[i]]
            d_negs = []
            for y in range(0, h, stride):
                for x in range(0, w, stride):
                    r = math.hypot(x - x2, y - y2)
                    if max(alpha, min_radius) <= r <= beta:
                        d = math.sqrt(np.sum((a - f2[y, x, lo:hi]) ** 2))
                        d_negs.append(d)
                        logits.append(-d / temps[i])
            logits = np.array(logits)
            m = logits.max()
            nlls.append(m + math.log(np.sum(np.exp(logits - m))) - logits[0])
            if d_negs:  # a positive without any candidate has no nearest neighbour to beat
                hits.append(float(all(d_pos < d for d in d_negs)))
        total.append(np.mean(nlls) if nlls else 0.0)
        top1.append(np.mean(hits) if hits else 0.0)
    return float(np.sum(total)), np.array(total), np.array(top1)


def problem(seed, hw=(13, 17), c=6, n=9):
    rng = np.random.default_rng(seed)
    h, w = hw
    f1 = (rng.normal(size=(h, w, c)) * 0.4).astype(np.float32)
    f2 = (rng.normal(size=(h, w, c)) * 0.4).astype(np.float32)
    pts = lambda: np.stack([rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)], -1)  # noqa: E731
    matches = np.concatenate([pts(), pts()], -1).astype(np.float32)
    valid = rng.uniform(size=n) > 0.25
    valid[0] = True
    matches[~valid] = np.nan  # padding rows may hold anything
    return f1, f2, matches, valid


ANNULI = ((0.0, math.inf), (0.0, 6.0))
SIZES = (4, 2)

_jitted = jax.jit(
    lambda f1, f2, m, v, t: losses.whole_image_nce(
        f1, f2, m, v, annuli=ANNULI, temperatures=t, stride=2, min_radius=1.5, group_sizes=SIZES
    )
)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_whole_image_nce_against_numpy(seed):
    f1, f2, matches, valid = problem(seed)
    temps = np.array([0.1, 0.3], np.float32)
    loss, metrics = _jitted(f1, f2, matches, valid, temps)
    want, want_groups, want_top1 = np_whole_image(f1, f2, matches, valid, ANNULI, temps, 2, 1.5, SIZES)
    chex.assert_shape(metrics["whole_image_group_loss"], (2,))
    np.testing.assert_allclose(float(loss), want, rtol=2e-4)
    np.testing.assert_allclose(np.asarray(metrics["whole_image_group_loss"]), want_groups, rtol=2e-4)
    np.testing.assert_allclose(np.asarray(metrics["whole_image_top1"]), want_top1)


def test_eager_equals_jit_and_no_retrace():
    f1, f2, matches, valid = problem(3)
    temps = jnp.array([0.1, 0.2])
    eager, _ = losses.whole_image_nce(
        f1, f2, matches, valid, annuli=ANNULI, temperatures=temps, stride=2, min_radius=1.5, group_sizes=SIZES
    )
    traced = []

    @jax.jit
    def f(t):
        traced.append(1)
        return losses.whole_image_nce(
            f1, f2, matches, valid, annuli=ANNULI, temperatures=t, stride=2, min_radius=1.5, group_sizes=SIZES
        )[0]

    np.testing.assert_allclose(float(f(temps)), float(eager), rtol=1e-5)
    f(temps * 2)  # temperatures are traced: no second trace
    assert len(traced) == 1


def test_gradient_finite_with_duplicates_and_empty_annuli():
    # f2 constant: every candidate equals the positive (distance 0 everywhere), and the local
    # annulus (0, 0.5) with min_radius 1 holds no candidate: the gradient must still be finite.
    f1, _, matches, valid = problem(4)
    f2 = np.ones_like(f1)
    def loss(f1, f2):
        return losses.whole_image_nce(
            f1, f2, matches, valid, annuli=((0.0, math.inf), (0.0, 0.5)), temperatures=[0.1, 0.1],
            stride=3, min_radius=1.0, group_sizes=SIZES,
        )[0]
    g1, g2 = jax.grad(loss, argnums=(0, 1))(jnp.asarray(f1), jnp.asarray(f2))
    assert np.all(np.isfinite(g1)) and np.all(np.isfinite(g2))


def test_hand_computed_one_candidate():
    # A 1x2 map, one channel, stride 1: the true match at x = 0, one candidate at x = 1
    # (radius 1 >= min_radius 0.5). Anchor 0, positive 0.2, candidate 1.0, temperature 0.5:
    # loss = -log(e^{-0.4} / (e^{-0.4} + e^{-2})).
    f1 = np.zeros((1, 2, 1), np.float32)
    f2 = np.array([[[0.2], [1.0]]], np.float32)
    matches = np.array([[0.0, 0.0, 0.0, 0.0]], np.float32)
    loss, m = losses.whole_image_nce(
        f1, f2, matches, np.array([True]), annuli=((0.0, math.inf),), temperatures=[0.5],
        stride=1, min_radius=0.5,
    )
    want = -math.log(math.exp(-0.4) / (math.exp(-0.4) + math.exp(-2.0)))
    np.testing.assert_allclose(float(loss), want, rtol=1e-6)
    assert float(m["whole_image_top1"][0]) == 1.0


def test_an_annulus_without_candidates_never_reports_a_perfect_top1():
    """C8: a min_radius beyond every pixel leaves no candidate: the loss is exactly 0 and the
    top-1 accuracy 0 (it was 1.0: 'nearer than every candidate' holds for no candidate). In a
    group where only some positives have candidates, only those count (the NumPy reference)."""
    f1, f2, matches, valid = problem(7)
    temps = np.array([0.1, 0.3], np.float32)
    loss, m = losses.whole_image_nce(f1, f2, matches, valid, annuli=ANNULI, temperatures=temps,
                                     stride=2, min_radius=1e6, group_sizes=SIZES)
    assert float(loss) == 0.0
    np.testing.assert_array_equal(np.asarray(m["whole_image_top1"]), [0.0, 0.0])
    # Local annulus 0..2 px at stride 4 (candidates on a 4 px grid): 6 of the 8 valid positives
    # of problem(8) have a candidate, 2 none. Those 2 do not count: 4 hits of 6 (the old rule
    # counted them as hits, (4 + 2) / 8).
    f1, f2, matches, valid = problem(8)
    annuli = ((0.0, math.inf), (0.0, 2.0))
    grid_x, grid_y = np.meshgrid(np.arange(0, 17, 4), np.arange(0, 13, 4))
    has = [bool(np.any(np.hypot(grid_x - x2, grid_y - y2) <= 2.0)) for (_, _, x2, y2) in matches[valid]]
    assert (sum(has), len(has)) == (6, 8)
    loss, m = losses.whole_image_nce(f1, f2, matches, valid, annuli=annuli, temperatures=temps,
                                     stride=4, min_radius=0.0, group_sizes=SIZES)
    want, _, want_top1 = np_whole_image(f1, f2, matches, valid, annuli, temps, 4, 0.0, SIZES)
    np.testing.assert_allclose(float(loss), want, rtol=2e-4)
    np.testing.assert_allclose(np.asarray(m["whole_image_top1"]), want_top1)
    np.testing.assert_allclose(float(m["whole_image_top1"][1]), 4 / 6, rtol=1e-6)


def test_batched_means_over_pairs_with_positives():
    a = problem(5)
    b = problem(6)
    empty_valid = np.zeros_like(b[3])
    stack = lambda i, vb: np.stack([a[i], vb])  # noqa: E731
    temps = np.array([0.1, 0.3], np.float32)
    loss, _ = losses.batched_whole_image_nce(
        stack(0, b[0]), stack(1, b[1]), stack(2, b[2]), np.stack([a[3], empty_valid]),
        annuli=ANNULI, temperatures=temps, stride=2, min_radius=1.5, group_sizes=SIZES,
    )
    single, _ = _jitted(*a, temps)
    np.testing.assert_allclose(float(loss), float(single), rtol=1e-5)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(temperatures=[0.1]), "temperatures"),
        (dict(temperatures=[0.1, -1.0]), "temperatures"),
        (dict(stride=0), "stride"),
        (dict(annuli=((5.0, 1.0), (0.0, 6.0))), "annuli"),
        (dict(min_radius=float("nan")), "min_radius"),
    ],
)
def test_bad_arguments_are_one_line_errors(kwargs, match):
    f1, f2, matches, valid = problem(7)
    args = dict(annuli=ANNULI, temperatures=[0.1, 0.2], stride=2, min_radius=1.5, group_sizes=SIZES)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        losses.whole_image_nce(f1, f2, matches, valid, **args)
