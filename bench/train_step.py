"""Training-step benchmark: the JAX step against the same step in PyTorch, same weights.

    python -m bench.train_step [--sizes 160x160,256x512] [--steps 3] [--warmup 1]
                               [--jax-variants custom:dot,xla:default]

One step = one image pair (a batch of 2 images through the branch in training mode: batch
statistics, running-stat updates), the hierarchical contrastive loss of the 32D-GL preset
(1024 positives, 10 negatives per positive and strategy, G = (0, inf) on channels 0-15 and
L = (0, 25) on channels 16-31, margins 0.5), backward, Adam (lr 1e-4).

- JAX: ``sand_jax.apply_train`` + ``sand_jax.mining.mine`` (inside the step) +
  ``sand_jax.losses.batched_hierarchical_contrastive`` + ``optax.adam``, one ``jax.jit``.
- PyTorch: the twin (``tests/torch_twin.py``) in train mode, the same loss written in torch
  (bilinear sampling by ``grid_sample(align_corners=True, padding_mode='border')`` on pixel
  coordinates), ``torch.optim.Adam``. Negatives are drawn in torch too, inside the step
  (uniform over the image for G, polar over the disc and clamped to the image for L: the same
  cost as JAX's rejection sampler, not bit-identical draws).

Each implementation runs in a fresh subprocess, so its peak RSS (``ru_maxrss``, which includes
JAX's compilation) is its own; the JAX process never imports torch. The parent first checks
that the two losses agree on the same descriptors and negatives.

JAX variants (``--jax-variants``, one row each) are ``CONV:LIBS``: CONV is the convolution's
weight gradient (``custom``: ``sand_jax.conv``'s reformulation, the default; ``xla``: XLA's
own autodiff of ``lax.conv_general_dilated``); LIBS is what XLA:CPU hands to YNNPACK, passed
to this step's compile only (``compiler_options``, nothing process-wide): ``default`` (dots
and convolutions), ``dot`` (dots only: convolutions and their gradients go to Eigen, much
faster for the backward convolutions), ``train`` (what ``train.main`` uses:
``train.step.cpu_compiler_options``, i.e. ``dot`` up to ``EIGEN_CONV_MAX_PIXELS`` padded
pixels and ``default`` above, where Eigen's convolution buffers cost more memory) or ``none``.

The JAX child also times the miner + loss (+ its gradient w.r.t. the dense maps) alone, as
one jitted function on the same matches, and reports it as a percentage of its step.

GFLOP/s uses the usual estimate: a training step costs 3x the forward pass (backward ~ 2x
forward), with the forward counted exactly from the convolution shapes for both images.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from bench._common import machine_line, parse_sizes, print_table, twin_module

DEFAULT_SIZES = "160x160,256x512"
N_POS = 1024
N_NEG = 10
N_DIMS = 32
STRATEGIES = ((0.0, float("inf")), (0.0, 25.0))  # 32D-GL: G then L
GROUPS = (16, 16)
MARGINS = (0.5, 0.5)
LR = 1e-4


def _data(h: int, w: int, seed: int = 0):
    """A pair of images (2, H, W, 3) and N_POS matches (x1, y1, x2, y2), as numpy."""
    rng = np.random.default_rng(seed)
    images = rng.random((2, h, w, 3), dtype=np.float32)
    p1 = rng.uniform([0, 0], [w - 1, h - 1], (N_POS, 2))
    p2 = np.clip(p1 + rng.normal(0, 3, (N_POS, 2)), 0, [w - 1, h - 1])
    matches = np.concatenate([p1, p2], axis=1).astype(np.float32)
    return images, matches


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


# ---------------------------------------------------------------------------------------------
# JAX


def _jax_parts():
    import jax
    import jax.numpy as jnp
    import optax

    import sand_jax
    from sand_jax.losses import batched_hierarchical_contrastive
    from sand_jax.mining import mine

    opt = optax.adam(LR)

    def dense_loss(dense, matches, negatives):
        """The 32D-GL loss of the pair ``dense (2, H, W, 32)``."""
        loss, _ = batched_hierarchical_contrastive(
            dense[0:1], dense[1:2], matches[None], jnp.ones((1, N_POS), bool), negatives[None],
            margins=MARGINS, group_sizes=GROUPS,
        )
        return loss

    def loss_fn(params, batch_stats, images, matches, negatives):
        dense, new_stats = sand_jax.apply_train({"params": params, "batch_stats": batch_stats}, images)
        return dense_loss(dense, matches, negatives), new_stats

    def make_step(hw, libs="default"):
        @jax.jit
        def step(params, batch_stats, opt_state, images, matches, key):
            negatives = mine(key, matches[:, 2:], hw, STRATEGIES, n=N_NEG)
            (loss, new_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                params, batch_stats, images, matches, negatives
            )
            updates, opt_state = opt.update(grads, opt_state, params)
            return optax.apply_updates(params, updates), new_stats, opt_state, loss

        return _with_compiler_options(step, ynn_options(libs, hw))

    def make_miner_loss(hw):
        """Only the step's miner + loss + the loss gradient w.r.t. the dense maps."""

        @jax.jit
        def miner_loss(dense, matches, key):
            negatives = mine(key, matches[:, 2:], hw, STRATEGIES, n=N_NEG)
            return jax.value_and_grad(dense_loss)(dense, matches, negatives)

        return miner_loss

    return jax, opt, make_step, make_miner_loss


# What XLA:CPU gives to YNNPACK (``xla_cpu_experimental_ynn_fusion_type``), per compile.
YNN_LIBS = ("default", "dot", "train", "none")


def ynn_options(libs: str, hw: tuple[int, int]) -> dict:
    """The compiler options of a LIBS name (module doc) for a step on ``hw`` images."""
    if libs == "default":
        return {}
    if libs == "none":
        return {"xla_cpu_experimental_ynn_fusion_type": ""}
    # What train.main compiles its CPU step with. Imported here, in the JAX child process only,
    # so the torch process never loads JAX.
    from train.step import CPU_TRAIN_COMPILER_OPTIONS, cpu_compiler_options

    return CPU_TRAIN_COMPILER_OPTIONS if libs == "dot" else cpu_compiler_options(hw)


def _with_compiler_options(jitted, options):
    """``jitted(*args)`` compiled once per argument shapes with XLA ``options``."""
    if not options:
        return jitted
    cache = {}

    def call(*args):
        import jax

        key = tuple((getattr(a, "shape", None), str(getattr(a, "dtype", type(a))))
                    for a in jax.tree_util.tree_leaves(args))
        if key not in cache:
            cache[key] = jitted.lower(*args).compile(compiler_options=options)
        return cache[key](*args)

    return call


def _child_jax(weights: str, h: int, w: int, steps: int, warmup: int, variant: str = "custom:train") -> dict:
    conv_impl, libs = variant.split(":")
    import sand_jax.conv

    sand_jax.conv.set_default_impl(conv_impl)
    jax, opt, make_step, make_miner_loss = _jax_parts()
    flat = dict(np.load(weights))
    variables = jax.tree_util.tree_map(jax.numpy.asarray, _unflatten(flat))
    params, batch_stats = variables["params"], variables["batch_stats"]
    opt_state = opt.init(params)
    images, matches = _data(h, w)
    images, matches = jax.numpy.asarray(images), jax.numpy.asarray(matches)
    step = make_step((h, w), libs)
    key = jax.random.key(0)
    rss_ready = _rss_mib()
    times, losses = [], []
    t_compile = None
    for i in range(warmup + steps):
        key, sub = jax.random.split(key)
        t0 = time.perf_counter()
        params, batch_stats, opt_state, loss = step(params, batch_stats, opt_state, images, matches, sub)
        loss = float(loss)  # blocks
        dt = time.perf_counter() - t0
        if i == 0:
            t_compile = dt
        if i >= warmup:
            times.append(dt)
        losses.append(loss)
    peak = _rss_mib()
    # The miner + loss part of the step on its own (after the peak RSS was read).
    miner_loss = make_miner_loss((h, w))
    dense = jax.numpy.asarray(np.random.default_rng(1).random((2, h, w, N_DIMS), dtype=np.float32))
    ml_times = []
    for i in range(1 + max(steps, 3)):
        key, sub = jax.random.split(key)
        t0 = time.perf_counter()
        jax.block_until_ready(miner_loss(dense, matches, sub))
        if i > 0:
            ml_times.append(time.perf_counter() - t0)
    return {"times": times, "first_call_s": t_compile, "losses": losses,
            "rss_ready_mib": rss_ready, "peak_rss_mib": peak, "miner_loss_times": ml_times}


def _flatten(tree, prefix=""):
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}/"))
        else:
            out[f"{prefix}{k}"] = np.asarray(v)
    return out


def _unflatten(flat):
    tree: dict = {}
    for key, v in flat.items():
        node = tree
        *parents, leaf = key.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return tree


# ---------------------------------------------------------------------------------------------
# PyTorch


def _torch_sample(dense, points):
    """Bilinear samples of ``dense (C, H, W)`` at pixel points ``(..., 2)`` (x, y), clamped to
    the border: ``grid_sample(align_corners=True)``. Returns ``(..., C)``."""
    import torch.nn.functional as F

    c, h, w = dense.shape
    lead = points.shape[:-1]
    pts = points.reshape(1, 1, -1, 2)
    scale = pts.new_tensor([2.0 / max(w - 1, 1), 2.0 / max(h - 1, 1)])
    grid = pts * scale - 1.0
    out = F.grid_sample(dense[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out[0, :, 0].T.reshape(*lead, c)


def torch_loss(f1, f2, matches, negatives):
    """The hierarchical contrastive loss of one pair in torch (all positives valid).

    ``f1, f2 (C, H, W)``; ``matches (N, 4)``; ``negatives (S, N, n, 2)`` in image 2.
    """
    import torch

    d1 = _torch_sample(f1, matches[:, :2])
    d2 = _torch_sample(f2, matches[:, 2:])
    pos_sq = torch.zeros((), dtype=f1.dtype)
    hinge_sq = torch.zeros((), dtype=f1.dtype)
    lo = 0
    for i, size in enumerate(GROUPS):
        hi = lo + size
        a = d1[:, lo:hi]
        pos_sq = pos_sq + ((a - d2[:, lo:hi]) ** 2).sum()
        neg = _torch_sample(f2[lo:hi], negatives[i])  # (N, n, Ci)
        d_neg = torch.linalg.vector_norm(a[:, None, :] - neg, dim=-1)
        hinge_sq = hinge_sq + (torch.clamp(MARGINS[i] - d_neg, min=0.0) ** 2).sum()
        lo = hi
    n, k = negatives.shape[1], negatives.shape[2]
    return 0.5 * pos_sq / n + 0.5 * hinge_sq / (n * k)


def _torch_mine(points, h, w, generator):
    """Negatives (S, N, n, 2): G uniform over the image; L polar in 1 < r < 25, clamped."""
    import math

    import torch

    n_pos = points.shape[0]
    out = []
    for alpha, beta in STRATEGIES:
        if math.isinf(beta):
            u = torch.rand(n_pos, N_NEG, 2, generator=generator)
            out.append(u * points.new_tensor([w - 1, h - 1]))
        else:
            r_lo = max(alpha, 1.0)
            u = torch.rand(2, n_pos, N_NEG, generator=generator)
            r = torch.sqrt(r_lo**2 + u[0] * (beta**2 - r_lo**2))
            t = 2 * math.pi * u[1]
            p = points[:, None, :] + torch.stack([r * torch.cos(t), r * torch.sin(t)], -1)
            out.append(torch.stack([p[..., 0].clamp(0, w - 1), p[..., 1].clamp(0, h - 1)], -1))
    return torch.stack(out)


def _child_torch(weights: str, h: int, w: int, steps: int, warmup: int) -> dict:
    import torch

    tt = twin_module()
    model = tt.make(N_DIMS, seed=None, pool_fallback=True)
    model.load_state_dict(torch.load(weights, weights_only=True)["model"])
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=LR)
    images, matches = _data(h, w)
    x = tt.to_nchw(images)
    m = torch.from_numpy(matches)
    g = torch.Generator().manual_seed(0)
    rss_ready = _rss_mib()
    times, losses = [], []
    first = None
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        negatives = _torch_mine(m[:, 2:], h, w, g)
        opt.zero_grad(set_to_none=True)
        dense = model(x)
        loss = torch_loss(dense[0], dense[1], m, negatives)
        loss.backward()
        opt.step()
        loss = float(loss.detach())
        dt = time.perf_counter() - t0
        if i == 0:
            first = dt
        if i >= warmup:
            times.append(dt)
        losses.append(loss)
    return {"times": times, "first_call_s": first, "losses": losses,
            "rss_ready_mib": rss_ready, "peak_rss_mib": _rss_mib()}


# ---------------------------------------------------------------------------------------------
# Parent


def _check_losses_agree() -> float:
    """The torch loss equals sand_jax's on the same descriptors and negatives (relative error)."""
    import jax.numpy as jnp
    import torch

    from sand_jax.losses import hierarchical_contrastive

    rng = np.random.default_rng(1)
    h, w = 23, 31
    f1 = rng.standard_normal((h, w, N_DIMS)).astype(np.float32) * 0.1
    f2 = rng.standard_normal((h, w, N_DIMS)).astype(np.float32) * 0.1
    p1 = rng.uniform([-2, -2], [w + 1, h + 1], (200, 2))  # some outside: border clamping
    p2 = rng.uniform([0, 0], [w - 1, h - 1], (200, 2))
    matches = np.concatenate([p1, p2], 1).astype(np.float32)
    negatives = rng.uniform([0, 0], [w - 1, h - 1], (2, 200, N_NEG, 2)).astype(np.float32)
    ref, _ = hierarchical_contrastive(
        jnp.asarray(f1), jnp.asarray(f2), jnp.asarray(matches), jnp.ones(200, bool),
        jnp.asarray(negatives), margins=MARGINS, group_sizes=GROUPS,
    )
    got = torch_loss(
        torch.from_numpy(f1).permute(2, 0, 1), torch.from_numpy(f2).permute(2, 0, 1),
        torch.from_numpy(matches), torch.from_numpy(negatives),
    )
    return abs(float(got) - float(ref)) / abs(float(ref))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default=DEFAULT_SIZES, help="comma-separated HxW (default %(default)s)")
    ap.add_argument("--steps", type=int, default=3, help="timed steps after the warm-up")
    ap.add_argument("--warmup", type=int, default=1, help="untimed first steps (JAX compiles)")
    ap.add_argument("--impls", default="jax,torch")
    ap.add_argument(
        "--jax-variants",
        default="xla:default,custom:train",
        help="JAX rows as CONV:LIBS, CONV in {custom, xla}, LIBS in {default, dot, train, none} "
        "(default %(default)s; see the module doc)",
    )
    ap.add_argument("--child", choices=["jax", "torch"], help=argparse.SUPPRESS)
    ap.add_argument("--variant", default="custom:train", help=argparse.SUPPRESS)
    ap.add_argument("--weights", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    sizes = parse_sizes(args.sizes)

    if args.child:
        (h, w), = sizes
        if args.child == "jax":
            r = _child_jax(args.weights, h, w, args.steps, max(args.warmup, 1), args.variant)
        else:
            r = _child_torch(args.weights, h, w, args.steps, max(args.warmup, 1))
        print("RESULT " + json.dumps(r))
        return
    for v in args.jax_variants.split(","):
        conv_impl, _, libs = v.partition(":")
        if conv_impl not in ("custom", "xla") or libs not in YNN_LIBS:
            ap.error(f"--jax-variants: {v!r} is not CONV:LIBS with CONV in custom/xla, LIBS in "
                     f"{'/'.join(YNN_LIBS)}")

    from sand_jax.checkpoint import load_torch

    tt = twin_module()
    print(machine_line())
    rel = _check_losses_agree()
    print(f"torch loss vs sand_jax loss on the same descriptors and negatives: rel. diff {rel:.1e}")
    assert rel < 1e-5, "the torch loss is not the sand_jax loss"
    print(
        "(the CPU may be shared with other processes: figures are noisy; median of "
        f"{args.steps} steps after {max(args.warmup, 1)} warm-up, one fresh process per row)\n"
    )
    t_all = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        model = tt.make(N_DIMS, seed=0, pool_fallback=True)
        pt = os.path.join(tmp, "sand.pt")
        tt.save_published(model, pt, prefix="")
        npz = os.path.join(tmp, "sand.npz")
        np.savez(npz, **_flatten(jax_tree_to_numpy(load_torch(pt))))
        del model
        for h, w in sizes:
            fwd = 2 * tt.conv_flops(h, w, N_DIMS) / 1e9  # both images of the pair
            runs = []
            for impl in args.impls.split(","):
                for v in args.jax_variants.split(",") if impl == "jax" else [None]:
                    runs.append((impl, v))
            t_ref = {}
            for impl, v in runs:
                cmd = [sys.executable, "-m", "bench.train_step", "--child", impl, "--sizes", f"{h}x{w}",
                       "--steps", str(args.steps), "--warmup", str(args.warmup),
                       "--weights", npz if impl == "jax" else pt]
                if v:
                    cmd += ["--variant", v]
                label = f"jax {v}" if v else impl
                proc = subprocess.run(cmd, capture_output=True, text=True, cwd=_repo_root())
                line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
                if proc.returncode != 0 or not line:
                    print(f"{label} {h}x{w} failed:\n{proc.stderr[-3000:]}")
                    continue
                r = json.loads(line[-1][len("RESULT "):])
                t = statistics.median(r["times"])
                t_ref.setdefault((h, w), {})[label] = t
                rows.append([
                    f"{h}x{w}", label, f"{t:.2f}", f"{1 / t:.3f}", f"{3 * fwd:.0f}",
                    f"{3 * fwd / t:.1f}", f"{r['peak_rss_mib']:.0f}",
                    f"{r['peak_rss_mib'] - r['rss_ready_mib']:.0f}", f"{r['first_call_s']:.1f}",
                    (f"{100 * statistics.median(r['miner_loss_times']) / t:.2f}"
                     if "miner_loss_times" in r else "-"),
                    " ".join(f"{x:.4f}" for x in r["losses"]),
                ])
            if "torch" in t_ref.get((h, w), {}):
                t_t = t_ref[(h, w)]["torch"]
                print(f"{h}x{w} step time / torch's: " + ", ".join(
                    f"{k} {t / t_t:.2f}" for k, t in t_ref[(h, w)].items() if k != "torch"))
    print_table(
        ["size", "impl", "s/step", "steps/s", "GFLOP/step (3x fwd)", "GFLOP/s", "peak RSS MiB",
         "RSS growth in steps MiB", "first step s", "miner+loss % of step", "losses"],
        rows,
    )
    print(f"\n(total {time.perf_counter() - t_all:.0f} s; 'first step' includes JAX's compilation)")


def jax_tree_to_numpy(tree):
    return {k: jax_tree_to_numpy(v) if isinstance(v, dict) else np.asarray(v) for k, v in tree.items()}


def _repo_root() -> str:
    return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


if __name__ == "__main__":
    main()
