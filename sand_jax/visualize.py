"""Pictures of dense features and evaluation results, as uint8 RGB arrays.

No file I/O except :func:`save_png`. Plots are drawn with OpenCV (no plotting dependency).

* Features -> RGB: 3 channels map onto the RGB cube by per-channel min-max (paper figure 4);
  more channels are reduced to 3 by a PCA fitted once (:func:`fit_pca`) and reused on every
  image, so colours are comparable across images; hierarchical models get one panel per
  channel group (:func:`group_panels`).
* Plots: distance histograms (:func:`histogram_plot`), curves such as PCK
  (:func:`line_plot`), disparity and error maps (:func:`colorize`).
* Matches: two images side by side with a line per match (:func:`match_picture`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence

import cv2
import numpy as np

__all__ = [
    "PCA",
    "colorize",
    "features_to_rgb",
    "fit_pca",
    "group_panels",
    "histogram_plot",
    "labelled",
    "line_plot",
    "match_picture",
    "mosaic",
    "save_png",
    "to_uint8",
]

# Distinct colours (RGB) for plot series.
PALETTE: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Float in [0, 1] (clipped) or uint8, ``(H, W)`` or ``(H, W, 1|3)`` -> uint8 ``(H, W, 3)``."""
    image = np.asarray(image)
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3 or image.shape[-1] not in (1, 3):
        raise ValueError(f"to_uint8: image must be (H, W) or (H, W, 1|3), got {image.shape}")
    if image.dtype != np.uint8:
        image = np.clip(np.rint(np.nan_to_num(image.astype(np.float64)) * 255), 0, 255).astype(np.uint8)
    if image.shape[-1] == 1:
        image = np.repeat(image, 3, axis=-1)
    return np.ascontiguousarray(image)


def _check_dense(name: str, dense: np.ndarray) -> np.ndarray:
    dense = np.asarray(dense, np.float32)
    if dense.ndim != 3 or dense.shape[-1] < 1:
        raise ValueError(f"{name}: dense features must be (H, W, C), got shape {dense.shape}")
    return dense


def _minmax(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    scale = np.where(hi > lo, hi - lo, 1.0)
    return np.clip((x - lo) / scale, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class PCA:
    """A 3-component projection of descriptor space, with a fixed colour range.

    Attributes:
      mean: ``(C,)`` descriptor mean.
      components: ``(3, C)`` orthonormal principal axes (rows), largest variance first, each
        signed so that its largest-magnitude entry is positive (a deterministic orientation).
      lo, hi: ``(3,)`` the 1st and 99th percentiles of the fitted projections: the range mapped
        onto [0, 255].
    """

    mean: np.ndarray
    components: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def project(self, dense: np.ndarray) -> np.ndarray:
        """``(H, W, C)`` -> ``(H, W, 3)`` float32 coordinates on the principal axes."""
        dense = _check_dense("PCA.project", dense)
        if dense.shape[-1] != self.mean.shape[0]:
            raise ValueError(
                f"PCA.project: fitted on {self.mean.shape[0]} channels, got shape {dense.shape}"
            )
        return ((dense - self.mean) @ self.components.T).astype(np.float32)

    def to_rgb(self, dense: np.ndarray) -> np.ndarray:
        """``(H, W, C)`` -> uint8 ``(H, W, 3)``, the same colours for the same descriptor in any image."""
        return to_uint8(_minmax(self.project(dense), self.lo, self.hi))


def fit_pca(
    dense_list: Sequence[np.ndarray], *, max_samples: int = 50_000, seed: int = 0
) -> PCA:
    """Fits a 3-component PCA on the pixels of one or more ``(H, W, C)`` maps (C >= 1).

    Up to ``max_samples`` pixels are drawn uniformly (``np.random.default_rng(seed)``) from all
    maps together. With fewer than 3 channels the missing components are zero.
    """
    if len(dense_list) == 0:
        raise ValueError("fit_pca: needs at least one dense map")
    maps = [_check_dense("fit_pca", d) for d in dense_list]
    c = maps[0].shape[-1]
    if any(m.shape[-1] != c for m in maps):
        raise ValueError(f"fit_pca: all maps need the same channels, got {[m.shape for m in maps]}")
    pixels = np.concatenate([m.reshape(-1, c) for m in maps], axis=0).astype(np.float64)
    if pixels.shape[0] > max_samples:
        rng = np.random.default_rng(seed)
        pixels = pixels[rng.choice(pixels.shape[0], size=max_samples, replace=False)]
    mean = pixels.mean(axis=0)
    _, _, vt = np.linalg.svd(pixels - mean, full_matrices=False)
    comps = np.zeros((3, c))
    k = min(3, vt.shape[0])
    comps[:k] = vt[:k]
    for i in range(k):
        j = np.argmax(np.abs(comps[i]))
        comps[i] *= np.sign(comps[i, j]) or 1.0
    proj = (pixels - mean) @ comps.T
    lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)
    return PCA(mean.astype(np.float32), comps.astype(np.float32), lo.astype(np.float32), hi.astype(np.float32))


def features_to_rgb(dense: np.ndarray, *, pca: PCA | None = None) -> np.ndarray:
    """Dense features as a uint8 ``(H, W, 3)`` image.

    Up to 3 channels (and no ``pca``): each channel min-max normalised over this image onto one
    RGB axis (1 channel: grey; 2: red and green). More channels: the ``pca`` given (fit one with
    :func:`fit_pca` to share colours across images), or one fitted on this image.
    """
    dense = _check_dense("features_to_rgb", dense)
    if pca is not None:
        return pca.to_rgb(dense)
    c = dense.shape[-1]
    if c > 3:
        return fit_pca([dense]).to_rgb(dense)
    flat = dense.reshape(-1, c)
    x = _minmax(dense, flat.min(axis=0), flat.max(axis=0))
    if c == 1:
        return to_uint8(x)
    if c == 2:
        x = np.concatenate([x, np.zeros_like(x[..., :1])], axis=-1)
    return to_uint8(x)


def group_panels(
    dense: np.ndarray, group_sizes: Sequence[int], *, pcas: Sequence[PCA | None] | None = None
) -> list[np.ndarray]:
    """One RGB panel per channel group of a hierarchical model (groups are consecutive channels).

    Args:
      dense: ``(H, W, C)`` with ``C == sum(group_sizes)``.
      group_sizes: channels per group, e.g. ``(11, 11, 10)``.
      pcas: optional per-group PCA (as from :func:`fit_pca` on that group's channels).
    """
    dense = _check_dense("group_panels", dense)
    if sum(group_sizes) != dense.shape[-1] or min(group_sizes, default=0) < 1:
        raise ValueError(
            f"group_panels: group sizes {tuple(group_sizes)} do not split shape {dense.shape}"
        )
    if pcas is not None and len(pcas) != len(group_sizes):
        raise ValueError(f"group_panels: {len(group_sizes)} groups but {len(pcas)} PCAs")
    bounds = np.cumsum([0, *group_sizes])
    return [
        features_to_rgb(dense[..., a:b], pca=None if pcas is None else pcas[i])
        for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))
    ]


def colorize(
    values: np.ndarray,
    *,
    vmin: float = 0.0,
    vmax: float | None = None,
    valid: np.ndarray | None = None,
    colormap: int = cv2.COLORMAP_TURBO,
) -> np.ndarray:
    """A scalar map ``(H, W)`` as a uint8 RGB colour map; invalid / non-finite pixels black.

    ``vmax`` defaults to the largest valid value.
    """
    values = np.asarray(values, np.float64)
    if values.ndim != 2:
        raise ValueError(f"colorize: values must be (H, W), got shape {values.shape}")
    ok = np.isfinite(values) if valid is None else np.asarray(valid, bool) & np.isfinite(values)
    if vmax is None:
        vmax = float(values[ok].max()) if ok.any() else 1.0
    scaled = np.clip((np.where(ok, values, vmin) - vmin) / max(vmax - vmin, 1e-12), 0, 1)
    bgr = cv2.applyColorMap(np.rint(scaled * 255).astype(np.uint8), colormap)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb[~ok] = 0
    return rgb


# ----------------------------------------------------------------------------------- layout


def labelled(image: np.ndarray, label: str, *, min_width: int = 0) -> np.ndarray:
    """``image`` with a white title bar holding ``label`` on top (uint8 RGB)."""
    image = to_uint8(image)
    scale = 0.5
    (tw, th), base = cv2.getTextSize(label, _FONT, scale, 1)
    w = max(image.shape[1], tw + 8, min_width)
    bar = np.full((th + base + 10, w, 3), 255, np.uint8)
    cv2.putText(bar, label, (4, th + 5), _FONT, scale, (0, 0, 0), 1, cv2.LINE_AA)
    body = np.full((image.shape[0], w, 3), 255, np.uint8)
    body[:, : image.shape[1]] = image
    return np.concatenate([bar, body], axis=0)


def mosaic(images: Sequence[np.ndarray], *, columns: int | None = None, gap: int = 6) -> np.ndarray:
    """Tiles uint8 images on a white background, row-major, ``columns`` per row (default all)."""
    if len(images) == 0:
        raise ValueError("mosaic: needs at least one image")
    ims = [to_uint8(im) for im in images]
    columns = len(ims) if columns is None else max(1, int(columns))
    rows = [ims[i : i + columns] for i in range(0, len(ims), columns)]
    cell_h = [max(im.shape[0] for im in r) for r in rows]
    cell_w = [max(r[j].shape[1] for r in rows if j < len(r)) for j in range(columns)]
    out = np.full(
        (sum(cell_h) + gap * (len(rows) + 1), sum(cell_w) + gap * (columns + 1), 3), 255, np.uint8
    )
    y = gap
    for r, hgt in zip(rows, cell_h):
        x = gap
        for j, im in enumerate(r):
            out[y : y + im.shape[0], x : x + im.shape[1]] = im
            x += cell_w[j] + gap
        y += hgt + gap
    return out


def match_picture(
    image1: np.ndarray,
    image2: np.ndarray,
    points1: np.ndarray,
    points2: np.ndarray,
    inliers: np.ndarray,
    *,
    gap: int = 8,
    max_lines: int = 3000,
) -> np.ndarray:
    """Two images side by side (tops aligned, ``gap`` px of white between), a line per match:
    inliers green, the others red (drawn first, so inliers stay visible), a dot at each end.

    Args:
      image1, image2: ``(H, W[, 1|3])`` uint8 or float in [0, 1].
      points1, points2: ``(M, 2)`` matched points ``(x, y)`` in each image.
      inliers: ``(M,)`` bool.
      max_lines: at most this many lines, every ``ceil(M / max_lines)``-th match beyond it.

    Returns:
      uint8 ``(max(H1, H2), W1 + gap + W2, 3)``.
    """
    a, b = to_uint8(image1), to_uint8(image2)
    p1, p2 = np.asarray(points1, np.float64).reshape(-1, 2), np.asarray(points2, np.float64).reshape(-1, 2)
    inliers = np.asarray(inliers, bool).reshape(-1)
    if not (p1.shape == p2.shape and inliers.shape == (p1.shape[0],)):
        raise ValueError(f"match_picture: points1 {p1.shape}, points2 {p2.shape} and inliers "
                         f"{inliers.shape} must be (M, 2), (M, 2), (M,)")
    out = np.full((max(a.shape[0], b.shape[0]), a.shape[1] + gap + b.shape[1], 3), 255, np.uint8)
    out[: a.shape[0], : a.shape[1]] = a
    out[: b.shape[0], a.shape[1] + gap :] = b
    keep = np.arange(p1.shape[0])[:: max(1, -(-p1.shape[0] // max(1, int(max_lines))))]
    shift = np.array([a.shape[1] + gap, 0.0])
    shift_bits = 4  # sub-pixel line ends (cv2's fixed-point ``shift``)
    for good, color in ((False, (220, 30, 30)), (True, (40, 200, 40))):
        for i in keep[inliers[keep] == good]:
            q1 = tuple(int(v) for v in np.rint(p1[i] * 2**shift_bits))
            q2 = tuple(int(v) for v in np.rint((p2[i] + shift) * 2**shift_bits))
            cv2.line(out, q1, q2, color, 1, cv2.LINE_AA, shift_bits)
            cv2.circle(out, q1, 2 << shift_bits, color, -1, cv2.LINE_AA, shift_bits)
            cv2.circle(out, q2, 2 << shift_bits, color, -1, cv2.LINE_AA, shift_bits)
    return out


# ------------------------------------------------------------------------------------ plots


def _nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    span = max(hi - lo, 1e-12)
    raw = span / n
    mag = 10 ** np.floor(np.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=raw)
    return np.arange(np.ceil(lo / step) * step, hi + 1e-9 * span, step)


class _Axes:
    """A blank plot with axes, ticks and labels; maps data coordinates to pixels."""

    def __init__(self, size, xlim, ylim, *, title, xlabel, ylabel, legend_width=200):
        self.h, self.w = size
        self.left, self.right, self.top, self.bottom = 62, legend_width, 34, 46
        self.xlim, self.ylim = xlim, ylim
        self.img = np.full((self.h, self.w, 3), 255, np.uint8)
        x0, y0, x1, y1 = self.left, self.top, self.w - self.right, self.h - self.bottom
        self.box = (x0, y0, x1, y1)
        cv2.rectangle(self.img, (x0, y0), (x1, y1), (0, 0, 0), 1)
        for t in _nice_ticks(*xlim):
            px = int(round(self.px(t, ylim[0])[0]))
            cv2.line(self.img, (px, y1), (px, y1 + 4), (0, 0, 0), 1)
            cv2.line(self.img, (px, y0), (px, y1), (225, 225, 225), 1)
            self.text(f"{t:.3g}", (px - 10, y1 + 18), 0.4)
        for t in _nice_ticks(*ylim):
            py = int(round(self.px(xlim[0], t)[1]))
            cv2.line(self.img, (x0 - 4, py), (x0, py), (0, 0, 0), 1)
            cv2.line(self.img, (x0, py), (x1, py), (225, 225, 225), 1)
            self.text(f"{t:.3g}", (4, py + 4), 0.4)
        cv2.rectangle(self.img, (x0, y0), (x1, y1), (0, 0, 0), 1)
        self.text(title, (x0, 22), 0.55)
        self.text(xlabel, ((x0 + x1) // 2 - 4 * len(xlabel), self.h - 10), 0.45)
        self.text(ylabel, (4, y0 - 8), 0.4)
        self.n_legend = 0

    def text(self, s, org, scale):
        cv2.putText(self.img, s, org, _FONT, scale, (0, 0, 0), 1, cv2.LINE_AA)

    def px(self, x, y):
        x0, y0, x1, y1 = self.box
        fx = (np.asarray(x, np.float64) - self.xlim[0]) / max(self.xlim[1] - self.xlim[0], 1e-12)
        fy = (np.asarray(y, np.float64) - self.ylim[0]) / max(self.ylim[1] - self.ylim[0], 1e-12)
        return x0 + fx * (x1 - x0), y1 - fy * (y1 - y0)

    def polyline(self, x, y, color, thickness=2, markers=False):
        px, py = self.px(x, y)
        pts = np.stack([px, py], axis=1)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) == 0:
            return
        pts = np.rint(pts).astype(np.int32)
        cv2.polylines(self.img, [pts.reshape(-1, 1, 2)], False, color, thickness, cv2.LINE_AA)
        if markers:
            for p in pts:
                cv2.circle(self.img, tuple(int(v) for v in p), 3, color, -1, cv2.LINE_AA)

    def legend(self, label, color):
        x = self.w - self.right + 10
        y = self.top + 14 + 18 * self.n_legend
        cv2.line(self.img, (x, y - 4), (x + 18, y - 4), color, 3)
        self.text(label[:26], (x + 24, y), 0.42)
        self.n_legend += 1


def histogram_plot(
    samples: Mapping[str, np.ndarray],
    *,
    bins: int = 40,
    value_range: tuple[float, float] | None = None,
    title: str = "",
    xlabel: str = "distance",
    size: tuple[int, int] = (320, 560),
) -> np.ndarray:
    """Normalised histograms (fraction per bin) of several samples, as step curves.

    Args:
      samples: label -> 1-D values (non-finite values are ignored).
      bins: number of bins, shared by all samples.
      value_range: ``(lo, hi)``; default the 0.5th to 99.5th percentile of all values
        (from 0 when no value is negative).
      size: ``(H, W)`` of the plot in pixels.

    Returns:
      uint8 ``(H, W, 3)``.
    """
    if len(samples) == 0:
        raise ValueError("histogram_plot: needs at least one sample")
    clean = {}
    for k, v in samples.items():
        v = np.asarray(v, np.float64).ravel()
        clean[k] = v[np.isfinite(v)]
    allv = np.concatenate(list(clean.values()))
    if value_range is None:
        lo, hi = (np.percentile(allv, [0.5, 99.5]) if allv.size else (0.0, 1.0))
        if allv.size and allv.min() >= 0:
            lo = 0.0  # distances: start the axis at zero
        if hi <= lo:
            hi = lo + 1.0
    else:
        lo, hi = value_range
    edges = np.linspace(lo, hi, bins + 1)
    hists = {k: np.histogram(np.clip(v, lo, hi), bins=edges)[0] / max(v.size, 1) for k, v in clean.items()}
    top = max([h.max() for h in hists.values()] + [1e-3]) * 1.08
    ax = _Axes(size, (lo, hi), (0.0, top), title=title, xlabel=xlabel, ylabel="fraction")
    for i, (k, h) in enumerate(hists.items()):
        color = PALETTE[i % len(PALETTE)]
        xs = np.repeat(edges, 2)[1:-1]
        ys = np.repeat(h, 2)
        ax.polyline(xs, ys, color)
        ax.legend(f"{k} (n={clean[k].size})", color)
    return ax.img


def line_plot(
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    *,
    title: str = "",
    xlabel: str = "",
    ylabel: str = "",
    ylim: tuple[float, float] | None = None,
    size: tuple[int, int] = (320, 560),
) -> np.ndarray:
    """Curves with markers, e.g. PCK (percent) against the pixel threshold, one per method.

    Args:
      series: label -> ``(x, y)`` sequences of equal length.
      ylim: y range; default from the data.
      size: ``(H, W)`` in pixels.

    Returns:
      uint8 ``(H, W, 3)``.
    """
    if len(series) == 0:
        raise ValueError("line_plot: needs at least one series")
    xs, ys = [], []
    for k, (x, y) in series.items():
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        if x.shape != y.shape or x.ndim != 1:
            raise ValueError(f"line_plot: series {k!r} needs x and y of the same 1-D shape, got {x.shape}, {y.shape}")
        xs.append(x)
        ys.append(y)
    allx = np.concatenate(xs)
    ally = np.concatenate(ys)
    ally = ally[np.isfinite(ally)]
    xlim = (float(allx.min()), float(allx.max()) if allx.max() > allx.min() else float(allx.min()) + 1)
    if ylim is None:
        lo, hi = (float(ally.min()), float(ally.max())) if ally.size else (0.0, 1.0)
        ylim = (lo, hi if hi > lo else lo + 1.0)
    ax = _Axes(size, xlim, ylim, title=title, xlabel=xlabel, ylabel=ylabel)
    for i, (k, x, y) in enumerate(zip(series, xs, ys)):
        color = PALETTE[i % len(PALETTE)]
        ax.polyline(x, y, color, markers=True)
        ax.legend(k, color)
    return ax.img


def save_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Writes a uint8 RGB (or grey) image as PNG; raises OSError if it cannot be written."""
    image = to_uint8(image)
    ok = cv2.imwrite(os.fspath(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"cannot write PNG {os.fspath(path)!r}")
