"""The banded resizes and the fused upsample + 3x3 conv against PyTorch's interpolate/conv2d.

The resizes are checked under ``chex.variants`` with and without ``jax.jit``; their sizes and
axes are static (the taps are NumPy constants of the program), bound with ``static_argnums``.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl.testing import parameterized

from sand_jax.nn import resample
torch = pytest.importorskip("torch")
F = torch.nn.functional


def _torch_resize_conv(x, w, hw):
    """NHWC x, HWIO w -> conv3x3(interpolate(x, hw, bilinear, align_corners)) in NHWC, torch."""
    xt = torch.tensor(np.moveaxis(x, -1, 1), dtype=torch.float64, requires_grad=True)
    wt = torch.tensor(np.transpose(w, (3, 2, 0, 1)), dtype=torch.float64, requires_grad=True)
    up = F.interpolate(xt, size=tuple(hw), mode="bilinear", align_corners=True)
    out = F.conv2d(up, wt, padding=1) if w is not None else up
    return xt, wt, out


# (h, w) -> (H, W): the network's 2x-ish upsample, identity, a single row, a single column.
SIZES = [((5, 7), (9, 13)), ((4, 4), (4, 4)), ((1, 3), (2, 5)), ((3, 1), (7, 2))]
SIZE_NAMES = ["upsample", "identity", "one_row", "one_column"]
NAMED_SIZES = [(name, *size) for name, size in zip(SIZE_NAMES, SIZES)]


class ResampleVariantsTest(chex.TestCase):
    """The resizes with and without ``jax.jit``, values and gradients against PyTorch."""

    @chex.variants(with_jit=True, without_jit=True)
    @parameterized.named_parameters(*NAMED_SIZES)
    def test_resize_and_its_gradient_match_torch_interpolate(self, hw_in, hw_out):
        resize = self.variant(resample.resize_align_corners, static_argnums=1)
        rng = np.random.default_rng(SIZES.index((hw_in, hw_out)))
        x = rng.normal(size=(2, *hw_in, 3)).astype(np.float32)
        g = rng.normal(size=(2, *hw_out, 3)).astype(np.float32)
        xt = torch.tensor(np.moveaxis(x, -1, 1), dtype=torch.float64, requires_grad=True)
        up = F.interpolate(xt, size=hw_out, mode="bilinear", align_corners=True)
        (up * torch.tensor(np.moveaxis(g, -1, 1), dtype=torch.float64)).sum().backward()

        out, vjp = jax.vjp(lambda a: resize(a, hw_out), jnp.asarray(x))
        (dx,) = vjp(jnp.asarray(g))
        chex.assert_shape(out, (2, *hw_out, 3))
        chex.assert_type([out, dx], jnp.float32)
        chex.assert_trees_all_close(out, np.moveaxis(up.detach().numpy(), 1, -1), rtol=1e-5, atol=1e-6)
        chex.assert_trees_all_close(dx, np.moveaxis(xt.grad.numpy(), 1, -1), rtol=1e-5, atol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_resize_window_is_the_cropped_full_resize(self):
        # axis, n_out, start and stop pick the taps: static.
        resize = self.variant(resample.resize_axis_align_corners, static_argnums=(1, 2, 3, 4))
        x = jnp.asarray(np.random.default_rng(1).normal(size=(1, 6, 5, 2)).astype(np.float32))
        full = resize(x, 1, 17, 0, None)
        window = resize(x, 1, 17, 4, 11)
        chex.assert_shape([full, window], [(1, 17, 5, 2), (1, 7, 5, 2)])
        chex.assert_trees_all_close(window, full[:, 4:11], rtol=1e-6, atol=1e-7)

    @chex.variants(with_jit=True, without_jit=True)
    @parameterized.named_parameters(*NAMED_SIZES)
    def test_upsample_conv3x3_and_its_gradients_match_torch(self, hw_in, hw_out):
        upsample_conv = self.variant(resample.upsample_conv3x3, static_argnums=2)
        rng = np.random.default_rng(10 + SIZES.index((hw_in, hw_out)))
        x = rng.normal(size=(2, *hw_in, 5)).astype(np.float32)
        w = rng.normal(size=(3, 3, 5, 4)).astype(np.float32)
        g = rng.normal(size=(2, *hw_out, 4)).astype(np.float32)
        xt, wt, out_t = _torch_resize_conv(x, w, hw_out)
        (out_t * torch.tensor(np.moveaxis(g, -1, 1), dtype=torch.float64)).sum().backward()

        out, vjp = jax.vjp(lambda a, b: upsample_conv(a, b, hw_out), jnp.asarray(x), jnp.asarray(w))
        dx, dw = vjp(jnp.asarray(g))
        chex.assert_shape(out, (2, *hw_out, 4))
        chex.assert_trees_all_equal_shapes_and_dtypes((dx, dw), (x, w))
        scale = np.abs(out_t.detach().numpy()).max()
        chex.assert_trees_all_close(out, np.moveaxis(out_t.detach().numpy(), 1, -1), rtol=1e-5,
                                    atol=1e-5 * scale)
        chex.assert_trees_all_close(dx, np.moveaxis(xt.grad.numpy(), 1, -1), rtol=1e-5, atol=1e-4)
        chex.assert_trees_all_close(dw, np.transpose(wt.grad.numpy(), (2, 3, 1, 0)), rtol=1e-5, atol=1e-4)

    @chex.variants(with_jit=True, without_jit=True)
    def test_bad_shapes_name_the_problem(self):
        # Shape checks at trace time: raised under jit too.
        upsample_conv = self.variant(resample.upsample_conv3x3, static_argnums=2)
        with pytest.raises(ValueError, match=r"kernel \(3, 3, 4, 2\) does not fit input \(1, 4, 4, 5\)"):
            upsample_conv(jnp.zeros((1, 4, 4, 5)), jnp.zeros((3, 3, 4, 2)), (8, 8))
        op = resample.resize_operator(4, 8)
        with pytest.raises(ValueError, match=r"expected 4 samples on axis 1, got shape \(1, 5, 4, 1\)"):
            self.variant(op, static_argnums=1)(jnp.zeros((1, 5, 4, 1)), 1)


def test_shifted_taps_are_zero_outside_and_sum_to_one_inside():
    index, weights = resample.align_corners_taps(5, 9, shift=-1)
    chex.assert_shape([index, weights], (9, 2))
    assert np.all(weights[0] == 0)  # row 0 samples output -1: the conv's zero padding
    chex.assert_trees_all_close(weights[1:].sum(1), np.ones(8), rtol=1e-6)
    index, weights = resample.align_corners_taps(5, 9, shift=1)
    assert np.all(weights[-1] == 0)
    # Row r samples output r + 1, i.e. input coordinate (r + 1) * 4 / 8.
    chex.assert_trees_all_equal(index[2], np.array([1, 2]))
    chex.assert_trees_all_close(weights[2], np.array([0.5, 0.5]))


def test_upsample_is_fused_only_into_3x3_stride_1_convolutions():
    from sand_jax.nn import network
    with pytest.raises(ValueError, match=r"upsample_to is only fused into 3x3, stride-1"):
        network._conv(8, 1, upsample_to=(4, 4))
    with pytest.raises(ValueError, match=r"upsample_to is only fused into 3x3, stride-1"):
        network._conv(8, 3, stride=2, upsample_to=(4, 4))
