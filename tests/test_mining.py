"""Property tests of the annulus miner: bounds, area-uniformity, determinism.

``annulus`` and ``mine`` are also checked under ``chex.variants`` with and without ``jax.jit``;
without jit every call of the miner's ``while_loop`` compiles it again (about 2 s), so the
variant tests are the few cheap ones and the statistical tests run jitted only.
"""

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sand_jax import mining, strategies

# The arguments that shape the program: static under jit (the strategies are Python floats).
ANNULUS_STATIC = ("image_hw", "alpha", "beta", "n", "proposals")

# One compiled miner per static configuration, shared by all examples.
_annulus = jax.jit(mining.annulus, static_argnames=ANNULUS_STATIC)


# The image sizes come from a few values (each is one compile); alpha and beta are traced.
_annulus_dynamic_radii = jax.jit(mining.annulus, static_argnames=("image_hw", "n", "proposals"))


@settings(max_examples=25, deadline=None)
@given(
    h=st.sampled_from([2, 3, 31, 120]),
    w=st.sampled_from([2, 5, 64, 119]),
    fx=st.floats(0, 1),
    fy=st.floats(0, 1),
    strategy=st.sampled_from([(0.0, math.inf), (0.0, 25.0), (0.0, 75.0), (3.0, 9.0)]),
    seed=st.integers(0, 2**31 - 1),
)
def test_negatives_stay_in_the_clipped_annulus(h, w, fx, fy, strategy, seed):
    alpha, beta = strategy
    point = np.array([[fx * (w - 1), fy * (h - 1)]], np.float32)
    neg = _annulus_dynamic_radii(jax.random.key(seed), point, (h, w), alpha=alpha, beta=beta, n=16)
    chex.assert_shape(neg, (1, 16, 2))
    chex.assert_type(neg, jnp.float32)
    neg = np.asarray(neg)
    assert np.all((neg[..., 0] >= 0) & (neg[..., 0] <= w - 1))
    assert np.all((neg[..., 1] >= 0) & (neg[..., 1] <= h - 1))
    r = np.linalg.norm(neg[0] - point[0], axis=-1)
    # Whenever the clipped annulus has room, every negative lies in it; a tiny float slack.
    far = math.hypot(max(point[0, 0], w - 1 - point[0, 0]), max(point[0, 1], h - 1 - point[0, 1]))
    if far > max(alpha, 1.0) + 1.0:
        assert np.all(r > max(alpha, 1.0) - 1e-4)
        assert np.all(r < beta + 1e-4)


def test_determinism_and_independence():
    pts = np.array([[10.0, 12.0], [40.0, 3.0]], np.float32)
    a = _annulus(jax.random.key(1), pts, (50, 60), alpha=0.0, beta=25.0, n=8)
    b = _annulus(jax.random.key(1), pts, (50, 60), alpha=0.0, beta=25.0, n=8)
    c = _annulus(jax.random.key(2), pts, (50, 60), alpha=0.0, beta=25.0, n=8)
    chex.assert_trees_all_equal(a, b)
    assert not np.any(np.all(np.asarray(a) == np.asarray(c), axis=-1))


def test_uniform_over_an_interior_annulus():
    # Unclipped annulus: r^2 is uniform on [lo^2, hi^2] and the angle is uniform.
    pt = np.array([[100.0, 100.0]], np.float32)
    neg = np.asarray(_annulus(jax.random.key(3), pt, (201, 201), alpha=5.0, beta=25.0, n=20000))[0]
    d = neg - pt[0]
    r2 = np.sum(d**2, -1)
    u = (r2 - 25.0) / (625.0 - 25.0)
    counts, _ = np.histogram(u, bins=10, range=(0, 1))
    chi2_r = np.sum((counts - 2000) ** 2 / 2000)
    counts, _ = np.histogram(np.arctan2(d[:, 1], d[:, 0]), bins=12, range=(-np.pi, np.pi))
    expect = 20000 / 12
    chi2_t = np.sum((counts - expect) ** 2 / expect)
    # 99.9 % quantiles of chi2 with 9 and 11 degrees of freedom.
    assert chi2_r < 27.9 and chi2_t < 31.3


@pytest.mark.parametrize("strategy", [(0.0, 25.0), (0.0, math.inf)])
def test_area_uniform_when_clipped_by_the_image(strategy):
    # Near a corner the annulus is clipped; cells of the grid must be hit in proportion to the
    # area of the clipped annulus they contain (computed here by dense numerical integration).
    alpha, beta = strategy
    h, w = 40, 60
    pt = np.array([[4.0, 6.0]], np.float32)
    n = 30000
    neg = np.asarray(_annulus(jax.random.key(4), pt, (h, w), alpha=alpha, beta=beta, n=n))[0]
    edges_x = np.linspace(0, w - 1, 7)
    edges_y = np.linspace(0, h - 1, 5)
    counts, _, _ = np.histogram2d(neg[:, 0], neg[:, 1], bins=[edges_x, edges_y])
    gx, gy = np.meshgrid(np.linspace(0, w - 1, 1200), np.linspace(0, h - 1, 800), indexing="ij")
    r = np.hypot(gx - pt[0, 0], gy - pt[0, 1])
    inside = (r > max(alpha, 1.0)) & (r < beta)
    area, _, _ = np.histogram2d(gx[inside], gy[inside], bins=[edges_x, edges_y])
    expect = area / area.sum() * n
    keep = expect > 20
    chi2 = np.sum((counts[keep] - expect[keep]) ** 2 / expect[keep])
    dof = keep.sum() - 1
    assert np.all(counts[expect == 0] == 0)
    assert chi2 < dof + 5 * np.sqrt(2 * dof) + 10  # generous: grid integration error included


class MinerVariantsTest(chex.TestCase):
    """``annulus`` and ``mine`` with and without ``jax.jit``."""

    @chex.variants(with_jit=True, without_jit=True)
    def test_never_the_positive_itself(self):
        # with_jit: the same function and static names as `_annulus`, so one compiled program.
        annulus = self.variant(mining.annulus, static_argnames=ANNULUS_STATIC)
        pts = np.array([[0.0, 0.0], [2.0, 1.0]], np.float32)
        neg = annulus(jax.random.key(5), pts, (3, 3), alpha=0.0, beta=25.0, n=500)
        chex.assert_shape(neg, (2, 500, 2))
        chex.assert_type(neg, jnp.float32)
        neg = np.asarray(neg)
        assert np.all(np.linalg.norm(neg - pts[:, None], axis=-1) > 1.0)
        assert np.all((neg >= 0) & (neg <= 2))

    @chex.variants(with_jit=True, without_jit=True)
    def test_mine_stacks_strategies_with_independent_keys(self):
        preset = strategies.preset("32D-GIL")
        # image_hw, the strategies (a list: not hashable, so not a static argument) and n
        # shape the program: bound with functools.partial.
        mine = self.variant(functools.partial(
            mining.mine, image_hw=(64, 64), strategies=[(s.alpha, s.beta) for s in preset.strategies],
            n=5))
        pts = np.array([[30.0, 30.0]], np.float32)
        neg = mine(jax.random.key(6), pts)
        chex.assert_shape(neg, (3, 1, 5, 2))
        chex.assert_type(neg, jnp.float32)
        r = np.linalg.norm(np.asarray(neg) - pts[0], axis=-1)
        assert np.all(r[2] < 25.0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(points=np.zeros((3, 3)), image_hw=(8, 8), alpha=0, beta=5, n=2), "points must be"),
        (dict(points=np.zeros((3, 2)), image_hw=(0, 8), alpha=0, beta=5, n=2), "image_hw"),
        (dict(points=np.zeros((3, 2)), image_hw=(8, 8), alpha=5, beta=5, n=2), "alpha < beta"),
        (dict(points=np.zeros((3, 2)), image_hw=(8, 8), alpha=0, beta=5, n=0), "n and proposals"),
    ],
)
def test_bad_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        mining.annulus(jax.random.key(0), **kwargs)


@pytest.mark.parametrize("proposals", [8, 16, 64])
def test_later_rounds_fill_only_the_rejected_and_the_rest_falls_back(proposals):
    # A ring (10, 12) around the image corner: a quarter of it lies inside, so each polar
    # proposal is accepted with probability 1/4 and a negative is still unplaced after k
    # proposals with probability 0.75**k (8: 0.100, 16: 0.010, 64: 1e-8).
    n = 4000
    neg = mining.annulus(jax.random.key(3), np.zeros((1, 2), np.float32), (50, 50), alpha=10.0, beta=12.0,
                         n=n, proposals=proposals)
    chex.assert_shape(neg, (1, n, 2))
    neg = neg[0]
    at_corner = np.all(np.asarray(neg) == 49.0, axis=1)  # the fallback: the farthest corner
    expected = 0.75**proposals
    assert abs(at_corner.mean() - expected) <= 4 * np.sqrt(expected * (1 - expected) / n) + 1e-4
    placed = np.asarray(neg)[~at_corner]
    r2 = (placed**2).sum(1)
    assert np.all((r2 > 100) & (r2 < 144)) and np.all(placed >= 0)
    # Uniform over the quarter ring's area: E[r^2] = (10^2 + 12^2) / 2, mean angle pi/4.
    assert abs(r2.mean() - 122.0) < 0.5
    assert abs(np.arctan2(placed[:, 1], placed[:, 0]).mean() - np.pi / 4) < 0.03
