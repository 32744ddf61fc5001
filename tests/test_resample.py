"""The banded resizes and the fused upsample + 3x3 conv against PyTorch's interpolate/conv2d."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sand_jax import resample

torch = pytest.importorskip("torch")
F = torch.nn.functional

RNG = np.random.default_rng(0)


def _torch_resize_conv(x, w, hw):
    """NHWC x, HWIO w -> conv3x3(interpolate(x, hw, bilinear, align_corners)) in NHWC, torch."""
    xt = torch.tensor(np.moveaxis(x, -1, 1), dtype=torch.float64, requires_grad=True)
    wt = torch.tensor(np.transpose(w, (3, 2, 0, 1)), dtype=torch.float64, requires_grad=True)
    up = F.interpolate(xt, size=tuple(hw), mode="bilinear", align_corners=True)
    out = F.conv2d(up, wt, padding=1) if w is not None else up
    return xt, wt, out


# (h, w) -> (H, W): the network's 2x-ish upsample, identity, a single row, a single column.
SIZES = [((5, 7), (9, 13)), ((4, 4), (4, 4)), ((1, 3), (2, 5)), ((3, 1), (7, 2))]


@pytest.mark.parametrize("hw_in, hw_out", SIZES)
def test_resize_and_its_gradient_match_torch_interpolate(hw_in, hw_out):
    x = RNG.normal(size=(2, *hw_in, 3)).astype(np.float32)
    g = RNG.normal(size=(2, *hw_out, 3)).astype(np.float32)
    xt = torch.tensor(np.moveaxis(x, -1, 1), dtype=torch.float64, requires_grad=True)
    up = F.interpolate(xt, size=hw_out, mode="bilinear", align_corners=True)
    (up * torch.tensor(np.moveaxis(g, -1, 1), dtype=torch.float64)).sum().backward()

    out, vjp = jax.vjp(lambda a: resample.resize_align_corners(a, hw_out), jnp.asarray(x))
    (dx,) = vjp(jnp.asarray(g))
    chex.assert_shape(out, (2, *hw_out, 3))
    np.testing.assert_allclose(out, np.moveaxis(up.detach().numpy(), 1, -1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(dx, np.moveaxis(xt.grad.numpy(), 1, -1), rtol=1e-5, atol=1e-5)


def test_resize_window_is_the_cropped_full_resize():
    x = jnp.asarray(RNG.normal(size=(1, 6, 5, 2)).astype(np.float32))
    full = resample.resize_axis_align_corners(x, 1, 17)
    window = resample.resize_axis_align_corners(x, 1, 17, 4, 11)
    np.testing.assert_allclose(window, full[:, 4:11], rtol=1e-6, atol=1e-7)


def test_shifted_taps_are_zero_outside_and_sum_to_one_inside():
    index, weights = resample.align_corners_taps(5, 9, shift=-1)
    assert index.shape == weights.shape == (9, 2)
    assert np.all(weights[0] == 0)  # row 0 samples output -1: the conv's zero padding
    np.testing.assert_allclose(weights[1:].sum(1), 1.0, rtol=1e-6)
    index, weights = resample.align_corners_taps(5, 9, shift=1)
    assert np.all(weights[-1] == 0)
    # Row r samples output r + 1, i.e. input coordinate (r + 1) * 4 / 8.
    np.testing.assert_array_equal(index[2], [1, 2])
    np.testing.assert_allclose(weights[2], [0.5, 0.5])


@pytest.mark.parametrize("hw_in, hw_out", SIZES)
def test_upsample_conv3x3_and_its_gradients_match_torch(hw_in, hw_out):
    x = RNG.normal(size=(2, *hw_in, 5)).astype(np.float32)
    w = RNG.normal(size=(3, 3, 5, 4)).astype(np.float32)
    g = RNG.normal(size=(2, *hw_out, 4)).astype(np.float32)
    xt, wt, out_t = _torch_resize_conv(x, w, hw_out)
    (out_t * torch.tensor(np.moveaxis(g, -1, 1), dtype=torch.float64)).sum().backward()

    fn = lambda a, b: resample.upsample_conv3x3(a, b, hw_out)  # noqa: E731
    out, vjp = jax.vjp(fn, jnp.asarray(x), jnp.asarray(w))
    dx, dw = vjp(jnp.asarray(g))
    chex.assert_shape(out, (2, *hw_out, 4))
    scale = np.abs(out_t.detach().numpy()).max()
    np.testing.assert_allclose(out, np.moveaxis(out_t.detach().numpy(), 1, -1), rtol=1e-5, atol=1e-5 * scale)
    np.testing.assert_allclose(dx, np.moveaxis(xt.grad.numpy(), 1, -1), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(dw, np.transpose(wt.grad.numpy(), (2, 3, 1, 0)), rtol=1e-5, atol=1e-4)


def test_bad_shapes_name_the_problem():
    with pytest.raises(ValueError, match=r"kernel \(3, 3, 4, 2\) does not fit input \(1, 4, 4, 5\)"):
        resample.upsample_conv3x3(jnp.zeros((1, 4, 4, 5)), jnp.zeros((3, 3, 4, 2)), (8, 8))
    op = resample.resize_operator(4, 8)
    with pytest.raises(ValueError, match=r"expected 4 samples on axis 1, got shape \(1, 5, 4, 1\)"):
        op(jnp.zeros((1, 5, 4, 1)), 1)


def test_upsample_is_fused_only_into_3x3_stride_1_convolutions():
    from sand_jax import network

    with pytest.raises(ValueError, match=r"upsample_to is only fused into 3x3, stride-1"):
        network._conv(8, 1, upsample_to=(4, 4))
    with pytest.raises(ValueError, match=r"upsample_to is only fused into 3x3, stride-1"):
        network._conv(8, 3, stride=2, upsample_to=(4, 4))
