"""The hierarchical pixel-wise contrastive loss of SAND (Spencer, Bowden and Hadfield,
*Scale-Adaptive Neural Dense Features*, CVPR 2019, section 3: eq. 2, 6 and 8).

The contrastive loss of a pair of descriptors is ``1/2 d^2`` for a match and
``1/2 max(0, m - d)^2`` for a non-match, ``d`` their Euclidean distance and ``m`` the margin.
Here it is taken over sparse correspondences ``(c1, c2)`` between two images, with negatives
``c2'`` mined around ``c2`` in image 2 (:mod:`sand_jax.mining`, section 3.2), and in its
hierarchical form (section 3.3): the channels are split into one group per mining strategy;
group ``i`` has margin ``m_i`` and its own negatives. Descriptors are read at sub-pixel points
by bilinear interpolation. With ``d_i`` the Euclidean distance over group ``i``'s channels:

- positive term: mean over valid positives of ``1/2 sum_i d_i(c1, c2)^2``;
- negative term: mean over valid positives and their ``n`` negatives of
  ``1/2 sum_i max(0, m_i - d_i(c1, c2'_i))^2``, with ``c2'_i`` drawn by strategy ``i``;
- loss = positive term + negative term.

Both terms are means (over the valid positives, and over their negatives), so the loss does
not grow with the number of correspondences; a pair without any valid positive has loss 0 (and
zero gradients).
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sand_jax._api import normalize_groups, sample
from sand_jax.strategies import split_channels


def safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm whose gradient is 0 (not NaN) where the vector is exactly zero."""
    sq = jnp.sum(jnp.square(x), axis=axis)
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def _check_pair(f1: jax.Array, f2: jax.Array, matches: jax.Array, valid: jax.Array) -> None:
    """The shapes every pair objective takes: two ``(H, W, C)`` maps, ``(N, 4)`` matches and
    ``(N,)`` validity."""
    if f1.ndim != 3 or f2.ndim != 3 or f1.shape[-1] != f2.shape[-1]:
        raise ValueError(
            f"f1 and f2 must be (H, W, C) with the same C; got {f1.shape} and {f2.shape}"
        )
    if matches.ndim != 2 or matches.shape[1] != 4:
        raise ValueError(f"matches must be (N, 4) (x1, y1, x2, y2); got shape {matches.shape}")
    if valid.shape != matches.shape[:1]:
        raise ValueError(f"valid must be ({matches.shape[0]},) to match matches; got shape {valid.shape}")


def _group_bounds(n_channels: int, n_groups: int, group_sizes: Sequence[int] | None):
    sizes = split_channels(n_channels, n_groups) if group_sizes is None else tuple(group_sizes)
    if len(sizes) != n_groups or sum(sizes) != n_channels or min(sizes) < 1:
        raise ValueError(
            f"group_sizes {sizes} must be {n_groups} positive sizes adding up to the "
            f"{n_channels} descriptor channels"
        )
    starts = [sum(sizes[:i]) for i in range(n_groups)]
    return [(s, s + k) for s, k in zip(starts, sizes)]


def hierarchical_contrastive(
    f1: jax.Array,
    f2: jax.Array,
    matches: jax.Array,
    valid: jax.Array,
    negatives: jax.Array,
    *,
    margins: jax.Array | Sequence[float],
    group_sizes: Sequence[int] | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The loss of one image pair.

    Args:
      f1: ``(H1, W1, C)`` dense descriptors of image 1.
      f2: ``(H2, W2, C)`` dense descriptors of image 2.
      matches: ``(N, 4)`` rows ``(x1, y1, x2, y2)``.
      valid: ``(N,)`` bool; invalid rows (padding) contribute nothing.
      negatives: ``(S, N, n, 2)`` points ``(x, y)`` in image 2; ``negatives[i]`` was drawn by
        strategy ``i`` and is used only with channel group ``i``.
      margins: ``(S,)`` per-group margins (traced: changing them does not recompile).
      group_sizes: ``S`` channel counts (static); default: as even as possible, larger first.

    Returns:
      ``(loss, metrics)``: a scalar, and a dict with ``positive_term``, ``negative_term``,
      ``num_valid``, ``positive_distance`` (mean full-descriptor distance of valid positives),
      ``negative_distance`` ``(S,)`` (mean group distance to each group's negatives) and
      ``positive_group_distance`` ``(S,)``. With no valid positive everything is 0 (loss and
      gradients included).
    """
    if f1.ndim != 3 or f2.ndim != 3 or f1.shape[-1] != f2.shape[-1]:
        raise ValueError(
            f"f1 and f2 must be (H, W, C) with the same C; got {f1.shape} and {f2.shape}"
        )
    n_pos = matches.shape[0] if matches.ndim == 2 else -1
    if matches.ndim != 2 or matches.shape[1] != 4:
        raise ValueError(f"matches must be (N, 4) (x1, y1, x2, y2); got shape {matches.shape}")
    if valid.shape != (n_pos,):
        raise ValueError(f"valid must be ({n_pos},) to match matches; got shape {valid.shape}")
    if negatives.ndim != 4 or negatives.shape[1] != n_pos or negatives.shape[3] != 2:
        raise ValueError(
            f"negatives must be (S, {n_pos}, n, 2); got shape {negatives.shape}"
        )
    n_groups = negatives.shape[0]
    margins = jnp.asarray(margins, jnp.float32)
    if margins.shape != (n_groups,):
        raise ValueError(
            f"margins must be ({n_groups},), one per negative strategy; got shape {margins.shape}"
        )
    if not isinstance(margins, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(margins) & (margins >= 0))):
        raise ValueError(f"margins must be finite and non-negative; got {np.asarray(margins).tolist()}")
    bounds = _group_bounds(f1.shape[-1], n_groups, group_sizes)

    # Padding rows may hold anything (NaN included): they are replaced before any arithmetic,
    # since a NaN multiplied by a zero weight is still NaN, in the loss and in its gradient.
    matches = jnp.where(valid[:, None], matches, 0.0)
    negatives = jnp.where(valid[None, :, None, None], negatives, 0.0)
    d1 = sample(f1, matches[:, :2])  # (N, C)
    d2 = sample(f2, matches[:, 2:])  # (N, C)
    w = valid.astype(jnp.float32)
    count = jnp.sum(w)
    denom = jnp.maximum(count, 1.0)
    n_neg = negatives.shape[2]

    pos_sq = jnp.zeros_like(w)
    hinge_sq = jnp.zeros(negatives.shape[1:3], jnp.float32)  # (N, n), summed over groups
    neg_dists, pos_group_dists = [], []
    for i, (lo, hi) in enumerate(bounds):
        a = d1[:, lo:hi]
        diff_pos = a - d2[:, lo:hi]
        pos_sq = pos_sq + jnp.sum(jnp.square(diff_pos), axis=-1)
        pos_group_dists.append(jnp.sum(safe_norm(diff_pos) * w) / denom)
        neg = sample(f2[..., lo:hi], negatives[i])  # (N, n, Ci)
        d_neg = safe_norm(a[:, None, :] - neg)  # (N, n)
        hinge_sq = hinge_sq + jnp.square(jnp.maximum(0.0, margins[i] - d_neg))
        neg_dists.append(jnp.sum(d_neg * w[:, None]) / (denom * n_neg))

    positive_term = 0.5 * jnp.sum(pos_sq * w) / denom
    negative_term = 0.5 * jnp.sum(hinge_sq * w[:, None]) / (denom * n_neg)
    loss = positive_term + negative_term
    metrics = {
        "loss": loss,
        "positive_term": positive_term,
        "negative_term": negative_term,
        "num_valid": count,
        "positive_distance": jnp.sum(safe_norm(d1 - d2) * w) / denom,
        "positive_group_distance": jnp.stack(pos_group_dists),
        "negative_distance": jnp.stack(neg_dists),
    }
    return loss, metrics


def batched_hierarchical_contrastive(
    f1: jax.Array,
    f2: jax.Array,
    matches: jax.Array,
    valid: jax.Array,
    negatives: jax.Array,
    *,
    margins: jax.Array | Sequence[float],
    group_sizes: Sequence[int] | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """:func:`hierarchical_contrastive` vmapped over a batch of pairs.

    Shapes gain a leading ``B``: ``f1 (B, H, W, C)``, ``matches (B, N, 4)``, ``valid (B, N)``,
    ``negatives (B, S, N, n, 2)``. The loss and metrics are averaged over the pairs that have at
    least one valid positive (a pair without any would otherwise dilute the batch), and
    ``num_valid`` is summed.
    """
    if f1.ndim != 4:
        raise ValueError(f"batched f1 must be (B, H, W, C); got shape {f1.shape}")
    per_pair = jax.vmap(
        lambda a, b, m, v, n: hierarchical_contrastive(
            a, b, m, v, n, margins=margins, group_sizes=group_sizes
        )
    )
    losses, metrics = per_pair(f1, f2, matches, valid, negatives)
    has_pos = (metrics["num_valid"] > 0).astype(jnp.float32)
    pairs = jnp.maximum(jnp.sum(has_pos), 1.0)

    def mean_over_pairs(x):
        weights = has_pos.reshape((-1,) + (1,) * (x.ndim - 1))
        return jnp.sum(x * weights, axis=0) / pairs

    out = {k: mean_over_pairs(v) for k, v in metrics.items() if k != "num_valid"}
    out["num_valid"] = jnp.sum(metrics["num_valid"])
    return mean_over_pairs(losses), out


def whole_image_nce(
    f1: jax.Array,
    f2: jax.Array,
    matches: jax.Array,
    valid: jax.Array,
    *,
    annuli: Sequence[tuple[float, float]],
    temperatures: jax.Array | Sequence[float],
    stride: int = 4,
    min_radius: float = 3.0,
    group_sizes: Sequence[int] | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """A whole-image objective for one pair: per positive and channel group, a softmax over the
    true match and every candidate pixel of image 2 in the group's annulus (InfoNCE, as dense
    descriptors such as CAPS and LoFTR train; hierarchical as SAND is). Beyond the paper.

    The paper's loss (:func:`hierarchical_contrastive`) sees ``n`` random negatives per positive;
    the evaluation that separates dense descriptors most (the nearest neighbour over the whole
    second image, PCK) asks *every* pixel to be farther than the true match. Here, with
    ``a = f1_i(c1)`` and ``p = f2_i(c2)`` (bilinear) over group ``i``'s channels, ``d`` the
    Euclidean distance and ``t_i`` the group's temperature, the term of one positive and group is

        ``-log( exp(-d(a, p) / t_i) / (exp(-d(a, p) / t_i) + sum_q exp(-d(a, f2_i(q)) / t_i)) )``

    over the candidates ``q``: the pixels ``(x, y) = (stride * u, stride * v)`` of image 2's map
    with ``max(alpha_i, min_radius) <= ||q - c2|| <= beta_i``. ``min_radius`` keeps pixels
    within the matching tolerance of the true match (default 3 px, PCK's) out of the
    negatives: they are not wrong matches, and as negatives they would cap the softmax of the
    true match near 1/2. Positives without any candidate contribute ``-log 1 = 0``.

    The loss is the sum over groups of the mean over valid positives (padding rows may hold
    anything, NaN included).

    Args:
      f1: ``(H1, W1, C)``; f2: ``(H2, W2, C)``.
      matches: ``(N, 4)`` rows ``(x1, y1, x2, y2)``; valid: ``(N,)`` bool.
      annuli: ``S`` static ``(alpha, beta)`` pairs in pixels (``beta`` may be ``inf``), one per
        channel group, e.g. the run's mining strategies.
      temperatures: ``(S,)`` positive temperatures (traced).
      stride: candidate spacing in pixels (static, >= 1).
      min_radius: candidates nearer than this to the true match are not negatives (static).
      group_sizes: ``S`` channel counts (static); default as :func:`hierarchical_contrastive`.

    Returns:
      ``(loss, metrics)``: ``whole_image_loss`` (the scalar), ``whole_image_group_loss``
      ``(S,)`` and ``whole_image_top1`` ``(S,)`` (the fraction of the valid positives with at
      least one candidate whose true match is nearer than every candidate: nearest-neighbour
      accuracy inside the annulus; 0 where no positive has a candidate, never 1 from an empty
      annulus).
    """
    _check_pair(f1, f2, matches, valid)
    annuli = tuple((float(a), float(b)) for a, b in annuli)
    n_groups = len(annuli)
    if n_groups < 1 or not all(0 <= a < b for a, b in annuli):
        raise ValueError(f"annuli must be one or more (alpha, beta) with 0 <= alpha < beta; got {annuli}")
    if int(stride) != stride or stride < 1:
        raise ValueError(f"stride must be a positive integer; got {stride!r}")
    if not (min_radius >= 0 and np.isfinite(min_radius)):
        raise ValueError(f"min_radius must be finite and non-negative; got {min_radius!r}")
    temperatures = jnp.asarray(temperatures, jnp.float32)
    if temperatures.shape != (n_groups,):
        raise ValueError(f"temperatures must be ({n_groups},), one per group; got shape {temperatures.shape}")
    if not isinstance(temperatures, jax.core.Tracer) and not bool(
        jnp.all(jnp.isfinite(temperatures) & (temperatures > 0))
    ):
        raise ValueError(f"temperatures must be finite and positive; got {np.asarray(temperatures).tolist()}")
    bounds = _group_bounds(f1.shape[-1], n_groups, group_sizes)
    stride = int(stride)

    matches = jnp.where(valid[:, None], matches, 0.0)
    w = valid.astype(jnp.float32)
    denom = jnp.maximum(jnp.sum(w), 1.0)
    d1 = sample(f1, matches[:, :2])  # (N, C)
    d2 = sample(f2, matches[:, 2:])  # (N, C)
    grid = f2[::stride, ::stride]  # (Hc, Wc, C): the candidates, at integer pixel centres
    gy, gx = np.meshgrid(
        np.arange(0, f2.shape[0], stride, dtype=np.float32),
        np.arange(0, f2.shape[1], stride, dtype=np.float32),
        indexing="ij",
    )
    cand = grid.reshape(-1, grid.shape[-1])  # (M, C)
    radius = jnp.sqrt(
        jnp.square(gx.reshape(1, -1) - matches[:, 2:3]) + jnp.square(gy.reshape(1, -1) - matches[:, 3:4])
    )  # (N, M): each candidate's distance in pixels from the true match

    group_losses, top1 = [], []
    for i, ((alpha, beta), (lo, hi)) in enumerate(zip(annuli, bounds)):
        a, c = d1[:, lo:hi], cand[:, lo:hi]
        d_pos = safe_norm(a - d2[:, lo:hi])  # (N,)
        # ||a - c||^2 as a matmul: the (N, M, C) difference is never formed.
        sq = (
            jnp.sum(jnp.square(a), axis=-1)[:, None]
            + jnp.sum(jnp.square(c), axis=-1)[None, :]
            - 2.0 * a @ c.T
        )
        # The clamp's gradient is 0 where it binds, so exact duplicates give no NaN.
        d_neg = jnp.sqrt(jnp.maximum(sq, 1e-12))  # (N, M)
        inside = (radius >= max(alpha, min_radius)) & (radius <= beta)
        t = temperatures[i]
        logit_pos = -d_pos / t
        logits_neg = jnp.where(inside, -d_neg / t, -jnp.inf)
        # The true match joins its candidates, so no softmax is empty (an empty logsumexp
        # would have a NaN gradient); excluded candidates have exp(-inf) = 0 and no gradient.
        lse = jax.nn.logsumexp(jnp.concatenate([logit_pos[:, None], logits_neg], axis=-1), axis=-1)
        nll = lse - logit_pos  # (N,), >= 0
        group_losses.append(jnp.sum(nll * w) / denom)
        nearest_neg = jnp.min(jnp.where(inside, d_neg, jnp.inf), axis=-1)
        # Only positives that have a candidate compete: without one, d_pos < inf would count
        # as a hit, and an empty annulus would report a perfect 1.0.
        competes = w * jnp.any(inside, axis=-1).astype(jnp.float32)
        top1.append(jnp.sum((d_pos < nearest_neg).astype(jnp.float32) * competes) / jnp.maximum(jnp.sum(competes), 1.0))

    group_loss = jnp.stack(group_losses)
    loss = jnp.sum(group_loss)
    return loss, {
        "whole_image_loss": loss,
        "whole_image_group_loss": group_loss,
        "whole_image_top1": jnp.stack(top1),
    }


def batched_whole_image_nce(
    f1: jax.Array,
    f2: jax.Array,
    matches: jax.Array,
    valid: jax.Array,
    *,
    annuli: Sequence[tuple[float, float]],
    temperatures: jax.Array | Sequence[float],
    stride: int = 4,
    min_radius: float = 3.0,
    group_sizes: Sequence[int] | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """:func:`whole_image_nce` vmapped over a batch of pairs (shapes gain a leading ``B``);
    averaged over the pairs with at least one valid positive, as
    :func:`batched_hierarchical_contrastive`."""
    if f1.ndim != 4:
        raise ValueError(f"batched f1 must be (B, H, W, C); got shape {f1.shape}")
    per_pair = jax.vmap(
        lambda a, b, m, v: whole_image_nce(
            a, b, m, v, annuli=annuli, temperatures=temperatures, stride=stride,
            min_radius=min_radius, group_sizes=group_sizes,
        )
    )
    losses, metrics = per_pair(f1, f2, matches, valid)
    has_pos = jnp.any(valid, axis=-1).astype(jnp.float32)
    pairs = jnp.maximum(jnp.sum(has_pos), 1.0)

    def mean_over_pairs(x):
        return jnp.sum(x * has_pos.reshape((-1,) + (1,) * (x.ndim - 1)), axis=0) / pairs

    return mean_over_pairs(losses), {k: mean_over_pairs(v) for k, v in metrics.items()}


def row_disparity_nce(
    f1: jax.Array,
    f2: jax.Array,
    matches: jax.Array,
    valid: jax.Array,
    *,
    max_disparity: int,
    temperature: jax.Array | float,
    min_offset: float = 1.0,
    group_sizes: Sequence[int] | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The objective semi-global matching consumes, for one rectified pair: per positive, a
    softmax over the disparities of its row (the 1-D form of :func:`whole_image_nce`, MC-CNN's
    and stereo networks' objective). Beyond the paper.

    With ``a = f1(c1)`` and ``p = f2(c2)`` (bilinear), ``s(u, v) = (1/G) sum_g cos_g(u, v)`` the
    similarity :func:`sand_jax.sgm.sand_cost` negates (the mean over the ``G`` channel groups of
    their cosines) and ``t`` the temperature, the term of one positive is

        ``-log( exp(s(a, p) / t) / (exp(s(a, p) / t) + sum_k exp(s(a, f2(x1 - k, y2)) / t)) )``

    over the integer disparities ``k = 0 .. max_disparity - 1`` whose pixel ``x1 - k`` lies in
    image 2 and at least ``min_offset`` from the true match ``x2`` (those within it are not
    wrong disparities). Positives without any candidate contribute 0. The loss is the mean over
    valid positives (padding rows may hold anything, NaN included).

    Args:
      f1: ``(H1, W1, C)``; f2: ``(H2, W2, C)``.
      matches: ``(N, 4)`` rows ``(x1, y1, x2, y2)`` of a rectified pair (``y2`` is the row
        searched); valid: ``(N,)`` bool.
      max_disparity: ``D`` (static, >= 2).
      temperature: positive (traced).
      min_offset: px (static, >= 0).
      group_sizes: channel counts of the groups (static); default one group.

    Returns:
      ``(loss, metrics)``: ``row_loss`` (the scalar) and ``row_top1`` (the fraction of the
      valid positives with a candidate whose true match is more similar than every candidate).
    """
    _check_pair(f1, f2, matches, valid)
    if int(max_disparity) != max_disparity or max_disparity < 2:
        raise ValueError(f"max_disparity must be an integer >= 2; got {max_disparity!r}")
    if not (min_offset >= 0 and np.isfinite(min_offset)):
        raise ValueError(f"min_offset must be finite and non-negative; got {min_offset!r}")
    sizes = tuple(int(s) for s in (group_sizes or (f1.shape[-1],)))
    if sum(sizes) != f1.shape[-1] or min(sizes) < 1:
        raise ValueError(f"group_sizes {sizes} must be positive and add up to the {f1.shape[-1]} channels")
    t = jnp.asarray(temperature, jnp.float32)
    n_disp = int(max_disparity)

    matches = jnp.where(valid[:, None], matches, 0.0)
    w = valid.astype(jnp.float32)
    k = jnp.arange(n_disp, dtype=jnp.float32)
    cx = matches[:, 0:1] - k[None, :]  # (N, D): the candidates' columns in image 2
    cy = jnp.broadcast_to(matches[:, 3:4], cx.shape)
    inside = (cx >= 0) & (cx <= f2.shape[1] - 1) & (jnp.abs(cx - matches[:, 2:3]) >= min_offset)
    n = matches.shape[0]
    a = sample(f1, matches[:, :2])  # (N, C)
    p = sample(f2, matches[:, 2:])  # (N, C)
    c = sample(f2, jnp.stack([jnp.clip(cx, 0, f2.shape[1] - 1), cy], -1).reshape(-1, 2)).reshape(n, n_disp, -1)

    # Every group at unit length, as sgm.sand_cost reads the features.
    a, p, c = (normalize_groups(x, sizes) for x in (a, p, c))
    s_pos = jnp.sum(a * p, axis=-1) / len(sizes)  # (N,)
    s_neg = jnp.einsum("nc,ndc->nd", a, c) / len(sizes)  # (N, D)
    logit_pos = s_pos / t
    logits = jnp.where(inside, s_neg / t, -jnp.inf)
    lse = jax.nn.logsumexp(jnp.concatenate([logit_pos[:, None], logits], axis=-1), axis=-1)
    nll = lse - logit_pos
    denom = jnp.maximum(jnp.sum(w), 1.0)
    loss = jnp.sum(nll * w) / denom
    competes = w * jnp.any(inside, axis=-1).astype(jnp.float32)
    best = jnp.max(jnp.where(inside, s_neg, -jnp.inf), axis=-1)
    top1 = jnp.sum((s_pos > best).astype(jnp.float32) * competes) / jnp.maximum(jnp.sum(competes), 1.0)
    return loss, {"row_loss": loss, "row_top1": top1}


def batched_row_disparity_nce(
    f1: jax.Array,
    f2: jax.Array,
    matches: jax.Array,
    valid: jax.Array,
    *,
    max_disparity: int,
    temperature: jax.Array | float,
    min_offset: float = 1.0,
    group_sizes: Sequence[int] | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """:func:`row_disparity_nce` vmapped over a batch of pairs, averaged over the pairs with at
    least one valid positive."""
    if f1.ndim != 4:
        raise ValueError(f"batched f1 must be (B, H, W, C); got shape {f1.shape}")
    per_pair = jax.vmap(lambda a, b, m, v: row_disparity_nce(
        a, b, m, v, max_disparity=max_disparity, temperature=temperature, min_offset=min_offset,
        group_sizes=group_sizes))
    losses, metrics = per_pair(f1, f2, matches, valid)
    has_pos = jnp.any(valid, axis=-1).astype(jnp.float32)
    pairs = jnp.maximum(jnp.sum(has_pos), 1.0)
    return jnp.sum(losses * has_pos) / pairs, {k: jnp.sum(v * has_pos) / pairs for k, v in metrics.items()}


GRAY_WEIGHTS = (0.299, 0.587, 0.114)  # R, G, B -> grey (ITU-R 601), here and in sand_jax.sgm.standardized_gray


def census_transform(images: jax.Array, *, radius: int = 2) -> jax.Array:
    """The census transform as ``+-1`` channels, the JAX twin of
    :func:`sand_jax.sgm.census_features` (which SGM's ``sand+census`` cost adds as one more
    group): for each of the ``(2r + 1)^2 - 1`` neighbours ``q`` of a pixel ``p`` (row-major
    window order), ``+1`` where ``I(q) < I(p)``, else ``-1``, on the grey image
    (``0.299 R + 0.587 G + 0.114 B``) with the border replicated. Standardising the grey image,
    as the NumPy function does first, keeps every comparison, so it is left out.

    It lets the row objective train descriptors for the fused cost: concatenated to the
    features as a fixed (gradient-free) group, the objective's similarity is then exactly the
    mean of the groups' and the census' cosines that ``sand+census`` negates.

    Args:
      images: ``(..., H, W, 3)`` colour or ``(..., H, W, 1)`` grey images.
      radius: ``r >= 1`` (static).

    Returns:
      ``(..., H, W, (2r + 1)^2 - 1)`` float32 of ``+-1``, without gradient.
    """
    if isinstance(radius, bool) or int(radius) != radius or radius < 1:
        raise ValueError(f"census_transform: radius must be an integer >= 1, got {radius!r}")
    if images.ndim < 3 or images.shape[-1] not in (1, 3):
        raise ValueError(f"census_transform: images must be (..., H, W, 1|3), got shape {images.shape}")
    x = jax.lax.stop_gradient(jnp.asarray(images, jnp.float32))
    gray = x[..., 0] if x.shape[-1] == 1 else x @ jnp.asarray(GRAY_WEIGHTS, jnp.float32)
    r = int(radius)
    h, w = gray.shape[-2:]
    pad = [(0, 0)] * (gray.ndim - 2) + [(r, r), (r, r)]
    padded = jnp.pad(gray, pad, mode="edge")
    bits = [
        jnp.where(padded[..., r + dy: r + dy + h, r + dx: r + dx + w] < gray, 1.0, -1.0)
        for dy in range(-r, r + 1) for dx in range(-r, r + 1) if dy or dx
    ]
    return jnp.stack(bits, axis=-1).astype(jnp.float32)
