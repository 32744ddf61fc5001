"""Dense features of large images tile by tile, equal to the untiled map within float rounding.

Plain overlapping tiles of the image cannot reproduce :func:`sand_jax.features`: two parts of
the network are global. The spatial pyramid average-pools ``layer4``'s whole 1/4-scale map
with windows of 64, 32, 16 and 8 cells anchored at its origin and resizes the pooled maps back
to the whole map's size, and every resize (pyramid, 1/4 -> 1/2 scale, 1/2 scale -> full size)
is ``align_corners`` bilinear, whose sample positions ``i (n_in - 1) / (n_out - 1)`` depend on
the whole map's size. :func:`features_tiled` therefore runs the network in three stages:

1. **Encoder, in overlapping crops, in three stages** (:data:`ENCODER_STAGES`:
   ``firstconv`` + ``layer1``, ``layer2``, ``layer3`` + ``layer4``; pure convolution stacks),
   each stage's output stitched on the host before the next stage reads it, so that a crop
   overlaps its neighbours by its own stage's reach only (:func:`stage_reach`: 17 px of the
   padded image, 63 px at 1/2 scale, 18 px at 1/4 scale; 215 padded pixels for the encoder
   as a whole, whose ``layer4`` cells see 431 px). Crops start at multiples of the stage's
   stride (so that its stride-2 convolution samples the whole map's grid), and a crop that
   reaches the map's border ends exactly there, so its convolutions' zero padding is the
   network's own. The stitched maps are small: the skip and ``layer1`` maps (32 channels at
   1/2 scale), ``layer2`` (64) and ``layer4`` (128) at 1/4 scale.
2. **The pyramid, globally**: pooling and the 1x1 conv-BN-ReLU of the whole ``layer4`` map
   (a few cells).
3. **The decoder, per output tile**: :meth:`SandBranch.decode` on the tile's windows of the
   stitched maps, its resizes (:class:`sand_jax.nn.network.WholeMap`'s three) given the exact
   global ``align_corners`` taps (:func:`sand_jax.nn.resample.align_corners_taps`, as the network
   uses) restricted to the rows and columns the tile needs: the pyramid maps resized to the
   tile's 1/4-scale window, that window upsampled to the tile's 1/2-scale window (plus a 1-px
   border) for ``lastconv_0``, and the final resize to the tile's pixels. Nothing here depends
   on a receptive field: each tile's output is computed from exactly the inputs and weights
   the whole-image network uses for those pixels.

Every stage is the network's own code: :class:`sand_jax.nn.network.SandBranch`'s methods
(:meth:`~SandBranch.stem`, :meth:`~SandBranch.residual_stage`, :meth:`~SandBranch.pyramid`,
:meth:`~SandBranch.decode`) applied with ``module.apply(variables, ..., method=...)``; this
module only plans crops and tiles, slices and stitches.

Where the result differs from the untiled map, it does so by float rounding only: the
network fuses the upsample to 1/2 scale into ``lastconv_0`` (:func:`sand_jax.nn.resample.upsample_conv3x3`,
whose taps are static, one compiled program per tile), a tile upsamples and then convolves,
and XLA may block a convolution of another shape differently (measured: about 1e-6 of the
map's largest value).

Memory: besides the input and the ``(B, H, W, n_dims)`` output, the stitched maps above (at
most about 20 floats per padded pixel: 8 + 8 for the skip and ``layer1``, 4 + 8 for
``layer2`` and ``layer4``, with ``layer1`` freed before ``layer4`` exists) and one
crop's or one tile's activations; the decoder's largest activation, its 320-channel input at
1/2 scale (which the untiled network never forms, and whose ``(Hp/4 * Wp/4, 1152)`` fused
product it forms whole), exists for one tile at a time.
"""

from __future__ import annotations

import functools
import math
import operator
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from sand_jax.nn.conv import DEFAULT_CONV_IMPL, check_impl
from sand_jax.nn.inputs import check_values, n_dims_of, prepare_images, standardizes_input
from sand_jax.nn.network import DEFAULT_PADDING, STAGES, SandBranch
# The gather-sum every resize of the network runs (resample.Banded); called here with traced
# taps, so that one compiled decoder serves every tile of a size.
from sand_jax.nn.resample import _gather_sum, align_corners_taps

__all__ = ["ENCODER_STAGES", "MIN_TILE", "check_tile", "encoder_reach", "features_tiled", "stage_reach", "tile_plan"]

# The smallest tile side, px. A stage's crops overlap by its reach on either side, and layer2's
# is 63 px at 1/2 scale (126 image px): below 128 px a crop recomputes more overlap than it owns
# (measured: 64x64 px at 1 x 1 tiles, 90 s for the 0.3 s untiled map; at 1000 x 1500, layer2
# does 9.6x its untiled work with 128-px tiles, 26x with 64, 82x with 32). A side at least the
# image's is not cut, whatever its length.
MIN_TILE = 128

# The encoder runs in three stages, each stitched before the next reads it, so that each
# stage's crops overlap by that stage's own reach only: (name, layers of STAGES, stride).
ENCODER_STAGES: tuple[tuple[str, tuple[int, ...], int], ...] = (
    ("firstconv+layer1", (0,), 2),
    ("layer2", (1,), 2),
    ("layer3+layer4", (2, 3), 1),
)


def stage_reach(stage: int) -> int:
    """How far (in the stage's input pixels, on either side of ``stride * u``) output cell
    ``u`` of encoder stage ``stage`` (:data:`ENCODER_STAGES`) depends on its input.

    Walks the stage's 3x3 convolutions (``firstconv_0..2`` in stage 0, then two per residual
    block of :data:`sand_jax.nn.network.STAGES`; a shortcut never reaches further than its
    block's convolutions): a 3x3 convolution with dilation ``d`` on a map of stride ``s``
    (relative to the stage's input) adds ``d * s`` on each side.
    """
    reach, stride = 0, 1
    if stage == 0:
        for conv_stride in (2, 1, 1):  # firstconv_0 .. 2
            reach += stride
            stride *= conv_stride
    for layer in ENCODER_STAGES[stage][1]:
        _, blocks, _, first_stride, dilation = STAGES[layer]
        for b in range(blocks):
            reach += dilation * stride  # conv1 (its stride applies to its output)
            stride *= first_stride if b == 0 else 1
            reach += dilation * stride  # conv2
    assert stride == ENCODER_STAGES[stage][2]
    return reach


def encoder_reach() -> int:
    """The reach of the whole encoder in padded-image pixels: a ``layer4`` cell ``u`` depends
    on padded rows ``4u - 215 .. 4u + 215`` (a 431-px receptive field)."""
    reach, stride = 0, 1
    for k, (_, _, s) in enumerate(ENCODER_STAGES):
        reach += stride * stage_reach(k)
        stride *= s
    return reach


# ------------------------------------------------------------------------------- the plan


def _out_len(n_in: int, stride: int) -> int:
    return -(-n_in // stride)


def _axis_crops(n_in: int, stride: int, core: int, reach: int) -> tuple[list[tuple[int, int, int]], int]:
    """``([(crop start, owned output start, owned output stop), ...], crop length)`` along one
    axis of a stage's input of length ``n_in``: crops of one length, starting at multiples of
    the stride (so that strided convolutions sample the whole map's grid), each owning
    ``core`` output cells whose ``reach`` lies inside it or that end at the map's border."""
    n_out = _out_len(n_in, stride)
    margin = stride * math.ceil(reach / stride)
    core = -(-n_out // -(-n_out // core))  # as many crops as `core` needs, evenly filled
    length = stride * core + 2 * margin
    if length >= n_in:
        return [(0, 0, n_out)], n_in
    # The last crop ends at the border (its zero padding is the network's own) and starts at
    # a multiple of the stride: every crop gets a length congruent to n_in mod stride.
    length += (n_in - length) % stride
    crops = []
    for k in range(-(-n_out // core)):
        start = min(max(stride * core * k - margin, 0), n_in - length)
        crops.append((start, core * k, min(core * (k + 1), n_out)))
    return crops, length


def tile_plan(hw: tuple[int, int], tile: tuple[int, int], *, padding: int = DEFAULT_PADDING) -> dict[str, Any]:
    """The crops and tiles :func:`features_tiled` uses for an ``hw`` image (for inspection and
    the tests).

    Returns ``{'stages': [{'input_hw', 'crops': (rows, cols), 'crop_hw'}, ...] (one per
    :data:`ENCODER_STAGES`, each axis a list of (crop start, owned output start, owned output
    stop) in the stage's input / output pixels), 'decoder_tiles': (row starts, column starts),
    'tile_hw'}``.
    """
    th, tw = check_tile(tile)
    h, w = int(hw[0]), int(hw[1])
    p = int(padding)
    sizes = (h + 2 * p, w + 2 * p)
    stages, scale = [], 1
    for k, (_, _, stride) in enumerate(ENCODER_STAGES):
        scale *= stride
        reach = stage_reach(k)
        # An axis the tile spans whole is not cut (its memory is bounded by the image's).
        axes = [_axis_crops(n, stride, n if t >= n_image else -(-t // scale), reach)
                for n, t, n_image in zip(sizes, (th, tw), (h, w))]
        stages.append({"input_hw": sizes, "crops": tuple(a[0] for a in axes),
                       "crop_hw": tuple(a[1] for a in axes)})
        sizes = tuple(_out_len(n, stride) for n in sizes)
    tile_hw = (min(th, h), min(tw, w))
    starts = tuple(sorted({min(k * t, n - t) for k in range(-(-n // t))}) for n, t in zip((h, w), tile_hw))
    return {"stages": stages, "decoder_tiles": starts, "tile_hw": tile_hw}


def check_tile(tile: Any) -> tuple[int, int]:
    """``tile`` as two ints ``(th, tw)``, each at least :data:`MIN_TILE`.

    Raises:
      ValueError: (naming ``tile``) a string, a length other than 2, a value that is not an
        integer (no silent truncation of 2.5, no OverflowError for inf; bools refused), or a
        side below :data:`MIN_TILE`.
    """
    if isinstance(tile, (str, bytes)) or not hasattr(tile, "__len__") or len(tile) != 2:
        raise ValueError(f"tile must be two integers (th, tw) of at least {MIN_TILE} px, got {tile!r}")
    sides = []
    for v in tile:
        if isinstance(v, (bool, np.bool_)):
            raise ValueError(f"tile must be two integers (th, tw) of at least {MIN_TILE} px, got {tile!r}")
        try:
            sides.append(operator.index(v))
        except TypeError:
            raise ValueError(f"tile must be two integers (th, tw) of at least {MIN_TILE} px, got {tile!r} "
                             f"({v!r} is not an integer)") from None
    if min(sides) < MIN_TILE:
        raise ValueError(
            f"tile must be two integers (th, tw) of at least {MIN_TILE} px, got {tile!r}: smaller tiles "
            "recompute the encoder's overlap (its layer2 reaches 126 px) many times over")
    return sides[0], sides[1]



# ---------------------------------------------------------------------------- the encoder


def _branch(variables) -> SandBranch:
    """The network whose methods every stage below runs. Forward only, so XLA's own
    convolutions (the gradient is what the other implementations change; no variable depends
    on the choice). ``padding`` is unused: the image is padded on the host and the final
    resize's window is a tile's (:class:`_TileResize`)."""
    return SandBranch(n_dims=n_dims_of(variables), conv_impl="xla")


@jax.jit
def _standardize(variables, images):
    return SandBranch(n_dims=n_dims_of(variables), standardize_input=True).apply(
        variables, images, method=SandBranch.standardize)


def _stage(module: SandBranch, x: jax.Array, index: int):
    """Encoder stage ``index`` (:data:`ENCODER_STAGES`) of ``module``: stage 0 returns
    ``(skip, layer1)``, the others their output."""
    skip = None
    if index == 0:
        x = skip = module.stem(x)
    for layer in ENCODER_STAGES[index][1]:
        x = module.residual_stage(x, layer)
    return (skip, x) if index == 0 else x


@functools.partial(jax.jit, static_argnames=("index",))
def _run_stage(variables, x, index):
    return _branch(variables).apply(variables, x, index, method=_stage)


def _stage_tiled(variables, x: np.ndarray, index: int, stage_plan: dict[str, Any]) -> tuple[np.ndarray, ...]:
    """One encoder stage over the whole map ``x`` (host array), crop by crop; its outputs
    (two for stage 0) stitched on the host."""
    (rows, cols), (ch, cw) = stage_plan["crops"], stage_plan["crop_hw"]
    stride = ENCODER_STAGES[index][2]
    b = x.shape[0]
    outs: list[np.ndarray] | None = None
    n_out = (_out_len(x.shape[1], stride), _out_len(x.shape[2], stride))
    for sr, u0, u1 in rows:
        for sc, v0, v1 in cols:
            got = _run_stage(variables, jnp.asarray(x[:, sr : sr + ch, sc : sc + cw]), index)
            got = got if isinstance(got, tuple) else (got,)
            if outs is None:
                outs = [np.empty((b, *n_out, g.shape[-1]), np.float32) for g in got]
            r, c = sr // stride, sc // stride
            for o, g in zip(outs, got):
                o[:, u0:u1, v0:v1] = np.asarray(g[:, u0 - r : u1 - r, v0 - c : v1 - c])
            del got
    return tuple(outs)


# ---------------------------------------------------------------------------- the decoder


@jax.jit
def _pyramid(variables, deep):
    """:meth:`SandBranch.pyramid` of the whole ``layer4`` map (a few cells)."""
    return _branch(variables).apply(variables, deep, method=SandBranch.pyramid)


class _TileResize:
    """:class:`sand_jax.nn.network.WholeMap`'s three resizes for one output tile: the whole
    map's align-corners taps (:func:`_axis_taps`), restricted to the rows and columns the
    tile needs and indexed relative to its windows (traced arrays: one compiled decoder per
    window size). ``taps``: ``pyr_h, pyr_w`` (per pyramid branch: its resize to the 1/4
    window), ``up_h, up_w`` (1/4 -> 1/2 scale, into the 1/2 window and a 1-px border) and
    ``out_h, out_w`` (the final resize, into the tile's pixels)."""

    def __init__(self, taps: dict[str, Any]):
        self.taps = taps

    def pooled(self, y: jax.Array, branch: int, deep: jax.Array) -> jax.Array:
        return _resize2(y, self.taps["pyr_h"][branch], self.taps["pyr_w"][branch])

    def upsample_conv(self, conv, x: jax.Array, skip: jax.Array, train: bool) -> jax.Array:
        # Not fused as WholeMap's: upsample_conv3x3's taps are static, one program per tile.
        # The 1-px border is the conv's own zero padding inside the map (taps there are 0
        # outside it) and is cropped after.
        return conv(_resize2(x, self.taps["up_h"], self.taps["up_w"]), train)[:, 1:-1, 1:-1]

    def output(self, x: jax.Array) -> jax.Array:
        return _resize2(x, self.taps["out_h"], self.taps["out_w"])


def _resize2(x: jax.Array, rows, cols) -> jax.Array:
    """Rows, then columns (the network's order): ``rows``/``cols`` are ``(index, weights)``."""
    return _gather_sum(_gather_sum(x, 1, *rows), 2, *cols)


@functools.partial(jax.jit, static_argnames=("window4", "window2"))
def _decode_tile(variables, raw, deep, skip, pyramid, starts, taps, window4, window2):
    """One output tile (module docstring, stage 3): :meth:`SandBranch.decode` on the tile's
    windows of the stitched maps. ``starts = (a4h, a4w, a2h, a2w)``: the 1/4- and 1/2-scale
    windows' origins; ``taps``: as :class:`_TileResize`."""
    a4h, a4w, a2h, a2w = starts
    b = raw.shape[0]

    def crop(m, origin, hw):
        return jax.lax.dynamic_slice(m, (0, *origin, 0), (b, *hw, m.shape[-1]))

    raw, deep = crop(raw, (a4h, a4w), window4), crop(deep, (a4h, a4w), window4)
    skip = crop(skip, (a2h, a2w), window2)
    return _branch(variables).apply(
        variables, raw, deep, pyramid, skip, _TileResize(taps), method=SandBranch.decode
    )


@functools.partial(jax.jit, donate_argnums=0)
def _put(out, tile, r0, c0):
    """``out`` with ``tile`` at rows ``r0``, columns ``c0`` (``(B,) H, W, C`` maps)."""
    start = (r0, c0, 0) if out.ndim == 3 else (0, r0, c0, 0)
    return jax.lax.dynamic_update_slice(out, tile, start)


def _windowed(index: np.ndarray, n_total: int, n_window: int) -> int:
    """The origin of a ``n_window`` window of ``[0, n_total)`` that holds every index."""
    lo, hi = int(index.min()), int(index.max()) + 1
    assert hi - lo <= n_window
    return min(lo, n_total - n_window)


def _axis_taps(n_out: int, p: int, n2: int, n4: int, starts: list[int], tile: int, pyramid_sizes):
    """Per output tile along one axis: the window origins and the taps of
    :class:`_TileResize` (indices relative to the windows), with the windows' (common)
    lengths."""
    n_padded = n_out + 2 * p
    finals = [align_corners_taps(n2, n_padded, p + s, p + s + tile) for s in starts]
    window2 = min(n2, max(int(i.max()) - int(i.min()) + 1 for i, _ in finals))
    a2s = [_windowed(i, n2, window2) for i, _ in finals]
    # the 1/2 window and a 1-px border for lastconv_0's 3x3 (zero weights outside the map)
    ups = [align_corners_taps(n4, n2, a2 - 1, a2 + window2 + 1) for a2 in a2s]
    window4 = min(n4, max(int(i.max()) - int(i.min()) + 1 for i, _ in ups))
    a4s = [_windowed(i, n4, window4) for i, _ in ups]
    per_tile = []
    for (fi, fw), a2, (ui, uw), a4 in zip(finals, a2s, ups, a4s):
        per_tile.append({
            "a4": a4, "a2": a2,
            "out": (fi - a2, fw),
            "up": (ui - a4, uw),
            "pyr": [align_corners_taps(n_pool, n4, a4, a4 + window4) for n_pool in pyramid_sizes],
        })
    return per_tile, window4, window2


# ------------------------------------------------------------------------------ the function


def features_tiled(
    variables: dict[str, Any],
    images: Any,
    tile: tuple[int, int],
    *,
    padding: int = DEFAULT_PADDING,
    conv_impl: str = DEFAULT_CONV_IMPL,
) -> jax.Array:
    """:func:`sand_jax.features`, computed tile by tile in bounded memory (module docstring).

    Args:
      variables, images, padding, conv_impl: as :func:`sand_jax.features` (``conv_impl`` only
        matters for gradients, which this function does not offer: it is checked and unused;
        the forward convolutions are XLA's).
      tile: ``(th, tw)``, the output tile in pixels, each at least :data:`MIN_TILE`; larger
        tiles use more memory and repeat less of the encoder's overlap (a stage's crops overlap by its reach: at 1000 x 1500
        the encoder does 1.22x the untiled multiply-adds with 1024-px tiles, 2.16x with 512,
        3.29x with 256). A tile at least the image's size computes the whole image at once.

    Returns:
      float32 ``(H, W, n_dims)`` or ``(B, H, W, n_dims)``, equal to ``features`` within float
      rounding.

    Raises:
      ValueError: as :func:`sand_jax.features`, or for a tile that is not two integers of at
        least :data:`MIN_TILE` (:func:`check_tile`).
    """
    th, tw = check_tile(tile)
    batch, batched = prepare_images(images)
    check_impl(conv_impl)
    check_values(variables, batch)
    if isinstance(batch, jax.core.Tracer):
        raise ValueError("features_tiled cannot run under a transformation (it stitches on the host)")
    n_dims = n_dims_of(variables)
    b, h, w, _ = batch.shape
    p = int(padding)
    if p < 0:
        raise ValueError(f"padding must be >= 0, got {padding}")
    plan = tile_plan((h, w), (th, tw), padding=p)
    hp, wp = h + 2 * p, w + 2 * p
    h2, w2 = (hp + 1) // 2, (wp + 1) // 2
    h4, w4 = (h2 + 1) // 2, (w2 + 1) // 2

    # 0. input standardisation over each whole image (a tile's own statistics would differ)
    if standardizes_input(variables):
        batch = _standardize(variables, batch)
        # the stages below never read the layer: the published tree shares their compilations
        variables = {**variables, "params": {k: v for k, v in variables["params"].items() if k != "input_norm"}}
    # 1. the encoder, stage by stage, crop by crop, stitched on the host
    padded = np.pad(np.asarray(batch), ((0, 0), (p, p), (p, p), (0, 0)))
    del batch
    skip_g, layer1 = _stage_tiled(variables, padded, 0, plan["stages"][0])
    del padded
    (raw_g,) = _stage_tiled(variables, layer1, 1, plan["stages"][1])
    del layer1
    (deep_g,) = _stage_tiled(variables, raw_g, 2, plan["stages"][2])
    # device_put makes one copy where jnp.asarray of a host array makes two at once
    raw_g, deep_g, skip_g = (jax.device_put(a) for a in (raw_g, deep_g, skip_g))

    # 2. the pyramid, globally
    pyramid = _pyramid(variables, deep_g)
    sizes_h = [m.shape[1] for m in pyramid]
    sizes_w = [m.shape[2] for m in pyramid]

    # 3. the decoder, tile by tile
    th, tw = plan["tile_hw"]
    rows, wh4, wh2 = _axis_taps(h, p, h2, h4, list(plan["decoder_tiles"][0]), th, sizes_h)
    cols, ww4, ww2 = _axis_taps(w, p, w2, w4, list(plan["decoder_tiles"][1]), tw, sizes_w)
    # updated in place (donated), never copied; unbatched from the start (out[0] would copy)
    out = jnp.zeros((b, h, w, n_dims) if batched else (h, w, n_dims), jnp.float32)
    as_taps = lambda iw: (jnp.asarray(iw[0], jnp.int32), jnp.asarray(iw[1]))  # noqa: E731
    for r0, rt in zip(plan["decoder_tiles"][0], rows):
        for c0, ct in zip(plan["decoder_tiles"][1], cols):
            taps = {
                "pyr_h": [as_taps(t) for t in rt["pyr"]], "pyr_w": [as_taps(t) for t in ct["pyr"]],
                "up_h": as_taps(rt["up"]), "up_w": as_taps(ct["up"]),
                "out_h": as_taps(rt["out"]), "out_w": as_taps(ct["out"]),
            }
            starts = tuple(jnp.int32(v) for v in (rt["a4"], ct["a4"], rt["a2"], ct["a2"]))
            tile_out = _decode_tile(
                variables, raw_g, deep_g, skip_g, pyramid, starts, taps,
                window4=(wh4, ww4), window2=(wh2, ww2),
            )
            out = _put(out, tile_out if batched else tile_out[0], jnp.int32(r0), jnp.int32(c0))
    return out
