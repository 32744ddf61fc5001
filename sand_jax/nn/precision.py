"""Compute dtypes (mixed precision) and the XLA compiler options of fast SAND programs.

Mixed precision (``dtype=jnp.bfloat16`` in :func:`sand_jax.features` and
:func:`sand_jax.apply_train`, ``--precision bf16`` in ``train.main``) means:

- *bfloat16*: the operands of every convolution and of the decoder's fused
  upsample-convolution (the activation and the kernel are cast to bfloat16 right before
  it; the backends accumulate in float32), the upsample-convolution's per-tap products and
  their resizes, and the input gradient of every convolution;
- *float32*: every convolution's result (the float32 accumulator: unrounded on CPUs, where
  oneDNN writes it directly; rounded to bfloat16 and widened on other platforms), the
  variables themselves (master weights: the casts happen inside the
  program, so their gradient is float32 again), batch normalisation (statistics, running
  updates and the normalised output, computed from the convolution's output in float32),
  ReLU, the residual sums, pooling and the pyramid's resizes (all fed by batch norm's
  float32 output), every convolution's *weight gradient* (accumulated over all pixels in
  float32 and returned in float32, never rounded to bfloat16; the fused upsample-convolution
  ``lastconv_0`` is the exception, its kernel gradient is rounded to bfloat16 once, as
  PyTorch's autocast rounds every one), the network's output (cast
  to float32 after the last layer) and everything after it: descriptor normalisation,
  sampling, the loss, the optimiser state and update.

Keeping the activations between convolutions in float32 costs no extra pass over memory
(the casts fuse into the producers and consumers) and makes the features closer to
float32's: 8.5e-3 instead of 9.9e-3 relative (L2) error on a trained network. The figure
is set by rounding the convolutions' operands: PyTorch's ``autocast(bfloat16)`` of the same
network differs from its float32 output by 9.3e-3 (``tests/test_bf16.py`` holds the bound).

bfloat16 has float32's exponent range, so gradients do not underflow the way float16's do
and no loss scaling is applied (``tests/test_bf16.py`` checks the bfloat16 gradient against
float32's).

Speed: on GPUs bfloat16 is the normal way to train (XLA runs bfloat16 convolutions
natively there). On XLA:CPU (jaxlib 0.10.2) it would not be faster: XLA widens every
bfloat16 convolution to float32 between two converts. So on a CPU every bfloat16
convolution and both of its gradients are custom calls into oneDNN (:mod:`sand_jax.nn.onednn`,
a default dependency on x86-64 Linux), which runs them on AMX / AVX512-BF16 with float32 accumulation;
:func:`sand_jax.nn.conv.conv2d` picks it per platform (``lax.platform_dependent``), so one
traced program still lowers for a GPU. Where oneDNN cannot be built it warns once and keeps
XLA's widened path. The decoder's fused upsample-convolution is a bfloat16 x bfloat16 ->
float32 matmul, which XLA:CPU runs natively (:func:`sand_jax.nn.resample.upsample_conv3x3` with
``operand_dtype``).

Float32 needs no options either: with the library's default ``conv_impl='onednn'`` every
float32 convolution and both of its gradients are oneDNN custom calls on CPUs too (what
PyTorch runs), so a plain ``jax.jit(jax.grad(loss))`` over :func:`sand_jax.features` is as
fast under XLA's defaults as with any option (docs/performance.md). :func:`compiler_options`
returns the XLA options of the trainer's step for a crop size, which matter for
``conv_impl='custom'`` (XLA's own float32 convolutions: ``train.main``'s default, kept for
the arithmetic of recorded runs), 2x faster with them than under XLA's defaults::

    opts = sand_jax.nn.precision.compiler_options((256, 512))
    grad = jax.jit(jax.grad(loss), compiler_options=opts)   # for conv_impl="custom"
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from sand_jax.nn.network import DEFAULT_PADDING

# The compute dtypes the network accepts (float16 is not offered: its exponent range needs
# loss scaling and XLA:CPU has no fast float16 path).
COMPUTE_DTYPES = ("float32", "bfloat16")


def compute_dtype(dtype: Any) -> str:
    """The canonical name (``'float32'`` or ``'bfloat16'``) of a compute dtype, else ValueError."""
    try:
        name = jnp.dtype(dtype).name
    except TypeError as e:
        raise ValueError(f"dtype must be one of {COMPUTE_DTYPES}, got {dtype!r}") from e
    if name not in COMPUTE_DTYPES:
        raise ValueError(f"dtype must be one of {COMPUTE_DTYPES}, got {name!r}")
    return name


# On XLA:CPU, YNNPACK's backward convolutions are slow: giving it only the matmuls and the
# reductions sends the convolutions and their gradients to Eigen, a faster training step.
# Reductions stay with YNNPACK, because without it XLA rewrites each BatchNorm reduction into a
# tree of reduce-windows. Eigen's convolutions hold large transient buffers, though, which at
# big crops lift the step's peak memory above PyTorch's: crops whose padded size exceeds
# EIGEN_CONV_MAX_PIXELS keep YNNPACK's convolutions (slower, lighter). Forward-only programs
# (features) keep XLA's default, whose forward convolutions are as fast. The measurements
# behind each choice are in docs/performance.md (bench.train_step).
CPU_GRAD_COMPILER_OPTIONS = {
    "xla_cpu_experimental_ynn_fusion_type": (
        "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT,LIBRARY_FUSION_TYPE_REDUCE"
    )
}
EIGEN_CONV_MAX_PIXELS = 400_000  # 256x512 pads to 218k pixels, 376x1248 to 642k


def compiler_options(
    image_hw: tuple[int, int],
    *,
    padding: int = DEFAULT_PADDING,
    gradient: bool = True,
    backend: str | None = None,
) -> dict[str, str]:
    """XLA compiler options for a program that runs the network on ``image_hw`` images.

    Pass them to ``jax.jit(..., compiler_options=...)`` around a function that takes the
    gradient of :func:`sand_jax.features` or :func:`sand_jax.apply_train` (``gradient=True``)
    with ``conv_impl='custom'`` (with the default ``'onednn'`` they change nothing measurable):
    on XLA:CPU they are what ``train.step`` compiles its update step with (convolutions and
    their gradients on Eigen, YNNPACK for the matmuls and reductions, up to
    :data:`EIGEN_CONV_MAX_PIXELS` padded pixels). Forward-only programs (``gradient=False``)
    and other backends (``backend``, default: JAX's default backend) need none: ``{}``.
    The options are the same for float32 and bfloat16 compute.
    """
    platform = backend or jax.default_backend()
    if not gradient or platform != "cpu":
        return {}
    h, w = (int(v) for v in image_hw)
    padded = (h + 2 * padding) * (w + 2 * padding)
    return dict(CPU_GRAD_COMPILER_OPTIONS) if padded <= EIGEN_CONV_MAX_PIXELS else {}
