"""Spatial negative mining (paper section 3.2, eq. 7): negatives from an annulus around the match.

For a positive match ``c2`` and a strategy ``(alpha, beta)``, negatives ``c2'`` are drawn
uniformly over the *area* of ``{alpha < ||c2' - c2|| < beta}`` intersected with the image
rectangle ``[0, W - 1] x [0, H - 1]`` (pixel centres at integers). The inner radius is at least
1 px, so a negative is never the positive itself, even for ``alpha = 0``.

Sampling is exact rejection sampling with a static budget of proposals, drawn in rounds until
every negative has one, so the output shape is static and the function is jit-safe. Each point
proposes from whichever of two uniform envelopes of its clipped annulus has less area: the
annulus itself (polar sampling) or the annulus' bounding box clipped to the image. Either way an
accepted proposal is uniform over the clipped annulus; the smaller envelope keeps the acceptance
rate high for both a global strategy (the box is the image) and a local one (the disc).
"""

from __future__ import annotations

import math
from typing import Sequence

import jax
import jax.numpy as jnp

MIN_RADIUS = 1.0
DEFAULT_PROPOSALS = 64
PROPOSALS_PER_ROUND = 8


def annulus(
    key: jax.Array,
    points: jax.Array,
    image_hw: Sequence[int],
    *,
    alpha: float,
    beta: float,
    n: int,
    proposals: int = DEFAULT_PROPOSALS,
) -> jax.Array:
    """Draws ``n`` negatives per point, uniformly over the annulus clipped to the image.

    Args:
      key: PRNG key; the same key gives the same negatives.
      points: ``(N, 2)`` positive matches ``(x, y)`` in the image.
      image_hw: ``(H, W)`` of the image the negatives live in (static).
      alpha: inner radius in pixels (raised to 1 px when smaller).
      beta: outer radius in pixels; ``math.inf`` draws from the whole image.
      n: negatives per point (static).
      proposals: rejection-sampling proposals per negative at most (static), drawn in rounds
        of ``PROPOSALS_PER_ROUND`` until every negative has one accepted. With the paper's
        strategies (alpha = 0) at least about 3/4 of the proposals are accepted anywhere in
        an image, so a draw fails with probability far below 1e-30. For thin annuli near
        corners acceptance can fall to a few percent; a negative whose proposals are all
        rejected is placed at the image corner farthest from its match (inside the image, as
        far as possible from the positive) rather than left undefined.

    Returns:
      ``(N, n, 2)`` float32 negatives ``(x, y)`` with ``0 <= x <= W - 1``, ``0 <= y <= H - 1``;
      all NaN when a traced ``alpha``, ``beta`` break ``0 <= alpha < beta`` (concrete ones
      raise ``ValueError``).
    """
    points = jnp.asarray(points, jnp.float32)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"points must be (N, 2) (x, y); got shape {points.shape}")
    if len(image_hw) != 2 or min(int(image_hw[0]), int(image_hw[1])) < 1:
        raise ValueError(f"image_hw must be a positive (H, W); got {tuple(image_hw)}")
    if int(n) < 1 or int(proposals) < 1:
        raise ValueError(f"n and proposals must be positive; got n={n}, proposals={proposals}")
    if not isinstance(alpha, jax.core.Tracer) and not isinstance(beta, jax.core.Tracer):
        if not (float(alpha) >= 0 and float(beta) > float(alpha)):
            raise ValueError(f"the annulus needs 0 <= alpha < beta; got alpha={alpha}, beta={beta}")
    h, w = int(image_hw[0]), int(image_hw[1])
    x_max, y_max = float(w - 1), float(h - 1)

    c = points[:, None, None, :]  # (N, 1, 1, 2)
    cx, cy = c[..., 0], c[..., 1]
    r_lo = jnp.maximum(jnp.asarray(alpha, jnp.float32), MIN_RADIUS)
    corner_dx = jnp.maximum(cx, x_max - cx)
    corner_dy = jnp.maximum(cy, y_max - cy)
    r_far = jnp.sqrt(corner_dx**2 + corner_dy**2)  # farthest point of the image
    r_hi = jnp.minimum(jnp.asarray(beta, jnp.float32), r_far)

    bx0 = jnp.maximum(cx - r_hi, 0.0)
    by0 = jnp.maximum(cy - r_hi, 0.0)
    bw = jnp.minimum(cx + r_hi, x_max) - bx0
    bh = jnp.minimum(cy + r_hi, y_max) - by0
    box_area = bw * bh
    ring_area = math.pi * jnp.maximum(r_hi**2 - r_lo**2, 0.0)
    use_ring = ring_area < box_area

    # Proposals come in rounds of `block`; a round runs only while some negative has no
    # accepted proposal yet, so the usual cost is one round instead of the whole budget (the
    # random bits of the proposals are most of the miner's time). The first accepted proposal
    # in proposal order is kept: the same exact rejection sampler as drawing all at once.
    total = int(proposals)
    block = math.gcd(total, PROPOSALS_PER_ROUND)
    rounds = total // block
    shape = (points.shape[0], int(n), block)
    beta2 = jnp.asarray(beta, jnp.float32) ** 2

    def propose(round_key):
        u1, u2 = jax.random.uniform(round_key, (2, *shape), jnp.float32)
        radius = jnp.sqrt(r_lo**2 + u1 * jnp.maximum(r_hi**2 - r_lo**2, 0.0))
        theta = (2.0 * math.pi) * u2
        px = jnp.where(use_ring, cx + radius * jnp.cos(theta), bx0 + u1 * bw)
        py = jnp.where(use_ring, cy + radius * jnp.sin(theta), by0 + u2 * bh)
        dist2 = (px - cx) ** 2 + (py - cy) ** 2
        accepted = (
            (px >= 0.0) & (px <= x_max) & (py >= 0.0) & (py <= y_max)
            & (dist2 > r_lo**2) & (dist2 < beta2)
        )
        first = jnp.argmax(accepted, axis=-1)  # the first accepted proposal (0 if none)
        take = lambda a: jnp.take_along_axis(a, first[..., None], axis=-1)[..., 0]  # noqa: E731
        return take(px), take(py), jnp.any(accepted, axis=-1)

    def body(carry):
        i, nx, ny, done = carry
        px, py, ok = propose(jax.random.fold_in(key, i))
        new = ok & ~done
        return i + 1, jnp.where(new, px, nx), jnp.where(new, py, ny), done | ok

    def more(carry):
        i, _, _, done = carry
        return (i < rounds) & ~jnp.all(done)

    # Fallback where every proposal was rejected: the image corner farthest from the match.
    fx = jnp.broadcast_to(jnp.where(cx > x_max - cx, 0.0, x_max)[..., 0], shape[:2])
    fy = jnp.broadcast_to(jnp.where(cy > y_max - cy, 0.0, y_max)[..., 0], shape[:2])
    start = (jnp.int32(0), fx, fy, jnp.zeros(shape[:2], bool))
    _, nx, ny, _ = jax.lax.while_loop(more, body, start)
    # A traced (alpha, beta) cannot be refused here: an impossible annulus gives NaN negatives,
    # which make the loss NaN (training stops on it) instead of plausible corner points.
    a, b = jnp.asarray(alpha, jnp.float32), jnp.asarray(beta, jnp.float32)
    possible = (a >= 0) & (b > a)
    return jnp.where(possible, jnp.stack([nx, ny], axis=-1), jnp.nan)


def mine(
    key: jax.Array,
    points: jax.Array,
    image_hw: Sequence[int],
    strategies: Sequence[tuple[float, float]],
    *,
    n: int,
    proposals: int = DEFAULT_PROPOSALS,
) -> jax.Array:
    """Negatives for every strategy: ``(S, N, n, 2)``, one independent key per strategy.

    Args:
      key: PRNG key.
      points: ``(N, 2)`` positive matches in the image the negatives live in.
      image_hw: ``(H, W)`` (static).
      strategies: ``S`` pairs ``(alpha, beta)`` (e.g. ``[(s.alpha, s.beta) for s in preset.strategies]``).
      n: negatives per point and strategy.
    """
    if len(strategies) == 0:
        raise ValueError("strategies: at least one (alpha, beta) pair is needed")
    keys = jax.random.split(key, len(strategies))
    return jnp.stack(
        [
            annulus(k, points, image_hw, alpha=a, beta=b, n=n, proposals=proposals)
            for k, (a, b) in zip(keys, strategies)
        ]
    )
