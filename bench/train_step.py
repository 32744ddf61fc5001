"""Training-step benchmark: the trainer's own JAX step against the same step in PyTorch, same weights.

    python -m bench.train_step [--sizes 160x160,256x512] [--steps 3] [--warmup 1]
                               [--impls jax,torch] [--jax-variants train,default]
                               [--precisions fp32,bf16] [--conv-impls custom,onednn]

One step is what ``train.main`` runs for one image pair of the 32D-GL preset: the
``train.config.TrainConfig`` of ``--preset 32D-GL --crop-hw H,W --positives 1024 --negatives 10``
(G = (0, inf) on channels 0-15 and L = (0, 25) on channels 16-31, margins 0.5), otherwise the
trainer's defaults: both images through the branch in training mode (batch statistics,
running-stat updates), negatives mined inside the step, the hierarchical contrastive loss,
backward, global-norm clipping, Adam on the warm-up + cosine schedule.

- JAX: ``train.step.jitted_train_step(config, mesh)`` itself, on a one-device mesh
  (``train.step.make_mesh(1)``), the state from ``train.step.initial_state`` with the twin's
  weights loaded into its variables, the batch placed with ``train.step.batch_sharding`` and
  the run's step key (``train.step.seed_keys``): the compiled program of the trainer, compiler
  options, shardings and state donation included.
- PyTorch: the twin (``tests/torch_twin.py``) in train mode, the same loss written in torch
  (bilinear sampling by ``grid_sample(align_corners=True, padding_mode='border')`` on pixel
  coordinates), ``clip_grad_norm_`` and ``torch.optim.Adam`` at the learning rate the JAX
  schedule gives each step. Negatives are drawn in torch too, inside the step (uniform over
  the image for G, polar over the disc and clamped to the image for L: the same work as JAX's
  rejection sampler, not bit-identical draws).

Precisions (``--precisions``, one row each per implementation, fp32 and bf16 rows adjacent):
``bf16`` is ``train.main --precision bf16`` for JAX (the same compiled step with the config's
``precision='bf16'``: bfloat16 compute, float32 master weights, optimiser, statistics and
loss) and ``torch.autocast("cpu", dtype=torch.bfloat16)`` around the twin's forward pass for
PyTorch (the loss in float32, float32 parameters and Adam), PyTorch's own mixed precision.
Every row's time is divided by each torch row's (float32 and autocast).

Each implementation runs in a fresh subprocess, so its peak RSS (``ru_maxrss``, which includes
JAX's compilation) is its own; the JAX process never imports torch, the torch process never
imports JAX. The parent first checks that the two losses agree on the same descriptors and
negatives.

JAX variants (``--jax-variants``, one row each) name what XLA:CPU hands to YNNPACK: ``train``
is the trainer's step as it is (``train.step.cpu_compiler_options``: ``dot`` up to
``sand_jax.nn.precision.EIGEN_CONV_MAX_PIXELS`` padded pixels and ``default`` above, where Eigen's
convolution buffers cost more memory); the others compile the same step function
(``train.step._step_fn``, with the trainer's shardings and donation) with other
``compiler_options``: ``default`` (XLA's defaults: dots and convolutions), ``dot``
(``sand_jax.nn.precision.CPU_GRAD_COMPILER_OPTIONS``: dots and reductions only; convolutions and their
gradients go to Eigen) or ``none`` (nothing). ``--conv-impls`` gives each variant one row per
``train.main --conv-impl`` (``custom``, the trainer's default: XLA's convolutions with the
reformulated weight gradient; ``onednn``: the float32 convolutions and both gradients in
oneDNN; ``xla``).

The JAX child also times the step's miner + loss (+ the loss gradient w.r.t. the dense maps)
alone, as one jitted function on the same batch with the same compiler options, and reports it
as a percentage of its step.

GFLOP/s uses the usual estimate: a training step costs 3x the forward pass (backward ~ 2x
forward), with the forward counted exactly from the convolution shapes for both images.
"""

from __future__ import annotations

import argparse
import json
import math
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
PRESET = "32D-GL"
N_POS = 1024
N_NEG = 10

# What XLA:CPU gives to YNNPACK, per compile (module doc).
VARIANTS = ("train", "default", "dot", "none")


PRECISIONS = ("fp32", "bf16")  # --precisions: train.main's --precision / torch autocast


def train_config(h: int, w: int, precision: str = "fp32", conv_impl: str = "custom"):
    """The trainer's resolved config of one benchmarked step (imports JAX: not in the torch child)."""
    from train.config import TrainConfig, resolve  # deferred: JAX, never in the torch child

    return resolve(TrainConfig(preset=PRESET, crop_hw=(h, w), positives=N_POS, negatives=N_NEG,
                               precision=precision, conv_impl=conv_impl))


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


def compiler_options(variant: str, crop_hw: tuple[int, int]) -> dict:
    """The XLA options a variant (module doc) compiles a step on ``crop_hw`` images with."""
    import jax

    from sand_jax.nn import precision  # deferred: JAX, never in the torch child
    from train import step as step_lib

    if jax.devices()[0].platform != "cpu":  # the variants are XLA:CPU options
        if variant != "train":
            raise ValueError(f"variant {variant!r} names XLA:CPU options; only 'train' runs here")
        return {}  # as train.step compiles for other platforms
    return {
        "train": step_lib.cpu_compiler_options(crop_hw),
        "default": {},
        "dot": precision.CPU_GRAD_COMPILER_OPTIONS,
        "none": {"xla_cpu_experimental_ynn_fusion_type": ""},
    }[variant]


def _jax_step(config, mesh, variant: str):
    """The trainer's compiled step (``train``), or the same step function compiled with the
    options of another variant, with the trainer's shardings and donation."""
    import jax

    from train import step as step_lib  # deferred: JAX, never in the torch child

    if variant == "train":
        return step_lib.jitted_train_step(config, mesh)
    replicated = step_lib.state_sharding(mesh)
    return jax.jit(
        step_lib._step_fn(config),
        in_shardings=(replicated, step_lib.batch_sharding(mesh), replicated),
        out_shardings=(replicated, replicated),
        donate_argnums=0,
        compiler_options=compiler_options(variant, config.crop_hw),
    )


def _miner_loss(config, options: dict):
    """The step's miner and loss, and the loss gradient w.r.t. the dense maps, as one jitted
    ``(dense (2B, H, W, C), batch, key) -> (loss, d loss / d dense)``: the same calls with the
    same config values as ``train.step``'s update step, without the network and the optimiser."""
    import jax

    from train import step as step_lib  # deferred: JAX, never in the torch child

    def miner_loss(dense, batch, key):
        h, w = dense.shape[1], dense.shape[2]
        negatives = step_lib.draw_negatives(config, key, batch["matches"], (h, w))
        return jax.value_and_grad(lambda d: step_lib.pair_loss(config, d, batch, negatives)[0])(dense)

    return jax.jit(miner_loss, compiler_options=options or None)


def _child_jax(weights: str, h: int, w: int, steps: int, warmup: int, variant: str,
               precision: str = "fp32", conv_impl: str = "custom") -> dict:
    import jax
    import jax.numpy as jnp
    from flax import traverse_util

    from train import step as step_lib  # deferred: JAX, never in the torch child

    config = train_config(h, w, precision, conv_impl)
    mesh = step_lib.make_mesh(1)
    init_key, step_key = step_lib.seed_keys(config)
    state = step_lib.initial_state(config, init_key)
    twin = traverse_util.unflatten_dict(dict(np.load(weights)), sep="/")
    if jax.tree.structure(twin) != jax.tree.structure(state["variables"]):
        raise ValueError("the twin's weights do not have the structure of the step's variables")
    state = jax.device_put({**state, "variables": twin}, step_lib.state_sharding(mesh))
    images, matches = _data(h, w)
    batch = jax.device_put(
        {"image1": images[0:1], "image2": images[1:2], "matches": matches[None],
         "valid": np.ones((1, N_POS), bool)},
        step_lib.batch_sharding(mesh),
    )
    step = _jax_step(config, mesh, variant)
    rss_ready = _rss_mib()
    times, losses = [], []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        state, metrics = step(state, batch, step_key)
        loss = float(metrics["loss"])  # blocks
        dt = time.perf_counter() - t0
        if i == 0:
            t_compile = dt
        if i >= warmup:
            times.append(dt)
        losses.append(loss)
    peak = _rss_mib()
    # The miner + loss part of the step on its own (after the peak RSS was read).
    options = compiler_options(variant, (h, w))
    miner_loss = _miner_loss(config, options)
    dense = jnp.asarray(np.random.default_rng(1).random((2, h, w, config.n_dims), dtype=np.float32))
    ml_times = []
    for i in range(1 + max(steps, 3)):
        t0 = time.perf_counter()
        jax.block_until_ready(miner_loss(dense, batch, jax.random.fold_in(step_key, i)))
        if i > 0:
            ml_times.append(time.perf_counter() - t0)
    same_as = [v for v in VARIANTS[1:] if compiler_options(v, (h, w)) == options]
    return {"times": times, "first_call_s": t_compile, "losses": losses,
            "rss_ready_mib": rss_ready, "peak_rss_mib": peak, "miner_loss_times": ml_times,
            "options_as": same_as[0] if same_as else "?"}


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


def torch_loss(f1, f2, matches, negatives, group_sizes, margins):
    """The hierarchical contrastive loss of one pair in torch (all positives valid).

    ``f1, f2 (C, H, W)``; ``matches (N, 4)``; ``negatives (S, N, n, 2)`` in image 2.
    """
    import torch

    d1 = _torch_sample(f1, matches[:, :2])
    d2 = _torch_sample(f2, matches[:, 2:])
    pos_sq = torch.zeros((), dtype=f1.dtype)
    hinge_sq = torch.zeros((), dtype=f1.dtype)
    lo = 0
    for i, size in enumerate(group_sizes):
        hi = lo + size
        a = d1[:, lo:hi]
        pos_sq = pos_sq + ((a - d2[:, lo:hi]) ** 2).sum()
        neg = _torch_sample(f2[lo:hi], negatives[i])  # (N, n, Ci)
        d_neg = torch.linalg.vector_norm(a[:, None, :] - neg, dim=-1)
        hinge_sq = hinge_sq + (torch.clamp(margins[i] - d_neg, min=0.0) ** 2).sum()
        lo = hi
    n, k = negatives.shape[1], negatives.shape[2]
    return 0.5 * pos_sq / n + 0.5 * hinge_sq / (n * k)


def _torch_mine(points, h, w, generator, strategies, n_neg):
    """Negatives (S, N, n, 2): unbounded strategies uniform over the image; the others polar in
    max(alpha, 1) < r < beta, clamped to the image."""
    import torch

    n_pos = points.shape[0]
    out = []
    for alpha, beta in strategies:
        if math.isinf(beta):
            u = torch.rand(n_pos, n_neg, 2, generator=generator)
            out.append(u * points.new_tensor([w - 1, h - 1]))
        else:
            r_lo = max(alpha, 1.0)
            u = torch.rand(2, n_pos, n_neg, generator=generator)
            r = torch.sqrt(r_lo**2 + u[0] * (beta**2 - r_lo**2))
            t = 2 * math.pi * u[1]
            p = points[:, None, :] + torch.stack([r * torch.cos(t), r * torch.sin(t)], -1)
            out.append(torch.stack([p[..., 0].clamp(0, w - 1), p[..., 1].clamp(0, h - 1)], -1))
    return torch.stack(out)


def torch_recipe(config, n_calls: int) -> dict:
    """What the torch step needs of ``config`` (plain values, so the torch child never imports
    JAX): the loss's groups, margins and strategies, the clipping norm and the learning rate of
    each of the first ``n_calls`` steps from the trainer's schedule."""
    from train.step import learning_rate_schedule  # deferred: JAX, never in the torch child

    # The torch step reproduces the default recipe only; refuse a config it would not match.
    if config.l2_normalize or config.weight_decay or config.hard_negatives or config.bn_momentum != 0.9:
        raise ValueError(
            "the torch step has no l2_normalize, weight_decay, hard_negatives or bn_momentum != 0.9")
    schedule = learning_rate_schedule(config)
    return {
        "n_dims": config.n_dims, "group_sizes": list(config.group_sizes),
        "margins": list(config.margins), "negatives": config.negatives,
        "strategies": [[s.alpha, s.beta] for s in config.strategy_list],
        "grad_clip": config.grad_clip,
        "learning_rates": [float(schedule(i)) for i in range(n_calls)],
    }


def _child_torch(weights: str, h: int, w: int, steps: int, warmup: int, recipe: dict) -> dict:
    import torch

    tt = twin_module()
    model = tt.make(recipe["n_dims"], seed=None, pool_fallback=True)
    model.load_state_dict(torch.load(weights, weights_only=True)["model"])
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=recipe["learning_rates"][0])
    images, matches = _data(h, w)
    x = tt.to_nchw(images)
    m = torch.from_numpy(matches)
    g = torch.Generator().manual_seed(0)
    strategies = [tuple(s) for s in recipe["strategies"]]
    rss_ready = _rss_mib()
    times, losses = [], []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        negatives = _torch_mine(m[:, 2:], h, w, g, strategies, recipe["negatives"])
        opt.zero_grad(set_to_none=True)
        # bf16: the network under autocast (PyTorch's mixed precision), the loss in float32.
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=recipe.get("autocast", False)):
            dense = model(x)
        dense = dense.float()
        loss = torch_loss(dense[0], dense[1], m, negatives, recipe["group_sizes"], recipe["margins"])
        loss.backward()
        if recipe["grad_clip"] > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), recipe["grad_clip"])
        for group in opt.param_groups:
            group["lr"] = recipe["learning_rates"][i]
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


def _check_losses_agree(config) -> float:
    """The torch loss equals sand_jax's on the same descriptors and negatives (relative error)."""
    import jax.numpy as jnp
    import torch

    from sand_jax.losses import hierarchical_contrastive  # deferred: JAX, never in the torch child

    rng = np.random.default_rng(1)
    h, w, c, n = 23, 31, config.n_dims, 200
    s = len(config.strategies)
    f1 = rng.standard_normal((h, w, c)).astype(np.float32) * 0.1
    f2 = rng.standard_normal((h, w, c)).astype(np.float32) * 0.1
    p1 = rng.uniform([-2, -2], [w + 1, h + 1], (n, 2))  # some outside: border clamping
    p2 = rng.uniform([0, 0], [w - 1, h - 1], (n, 2))
    matches = np.concatenate([p1, p2], 1).astype(np.float32)
    negatives = rng.uniform([0, 0], [w - 1, h - 1], (s, n, config.negatives, 2)).astype(np.float32)
    ref, _ = hierarchical_contrastive(
        jnp.asarray(f1), jnp.asarray(f2), jnp.asarray(matches), jnp.ones(n, bool),
        jnp.asarray(negatives), margins=config.margins, group_sizes=config.group_sizes,
    )
    got = torch_loss(
        torch.from_numpy(f1).permute(2, 0, 1), torch.from_numpy(f2).permute(2, 0, 1),
        torch.from_numpy(matches), torch.from_numpy(negatives), config.group_sizes, config.margins,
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
        default="train",
        help=f"JAX rows, each one of {', '.join(VARIANTS)} (default %(default)s; see the module doc)",
    )
    ap.add_argument(
        "--precisions", default="fp32,bf16",
        help="rows per implementation: fp32, and bf16 (JAX: train.main's --precision bf16; "
             "torch: autocast(bfloat16) around the network) (default %(default)s)",
    )
    ap.add_argument(
        "--conv-impls", default="custom",
        help="JAX rows per train.main --conv-impl: custom (the trainer's default), onednn, xla "
             "(default %(default)s)",
    )
    ap.add_argument("--child", choices=["jax", "torch"], help=argparse.SUPPRESS)
    ap.add_argument("--conv-impl", default="custom", help=argparse.SUPPRESS)
    ap.add_argument("--precision", default="fp32", help=argparse.SUPPRESS)
    ap.add_argument("--variant", default="train", help=argparse.SUPPRESS)
    ap.add_argument("--weights", help=argparse.SUPPRESS)
    ap.add_argument("--recipe", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    sizes = parse_sizes(args.sizes)
    warmup = max(args.warmup, 1)

    if args.child:
        (h, w), = sizes
        if args.child == "jax":
            r = _child_jax(args.weights, h, w, args.steps, warmup, args.variant, args.precision, args.conv_impl)
        else:
            r = _child_torch(args.weights, h, w, args.steps, warmup, json.loads(args.recipe))
        print("RESULT " + json.dumps(r))
        return
    precisions = args.precisions.split(",")
    for p in precisions:
        if p not in PRECISIONS:
            ap.error(f"--precisions: {p!r} is not one of {', '.join(PRECISIONS)}")
    from sand_jax.nn.conv import CONV_IMPLS  # deferred: JAX, never in the torch child

    conv_impls = args.conv_impls.split(",")
    for c in conv_impls:
        if c not in CONV_IMPLS:
            ap.error(f"--conv-impls: {c!r} is not one of {', '.join(CONV_IMPLS)}")
    variants = args.jax_variants.split(",")
    for v in variants:
        if v not in VARIANTS:
            ap.error(f"--jax-variants: {v!r} is not one of {', '.join(VARIANTS)}")

    from flax import traverse_util

    from sand_jax.checkpoint import load_torch  # deferred: JAX, never in the torch child

    tt = twin_module()
    print(machine_line())
    config = train_config(*sizes[0])
    rel = _check_losses_agree(config)
    print(f"torch loss vs sand_jax loss on the same descriptors and negatives: rel. diff {rel:.1e}")
    assert rel < 1e-5, "the torch loss is not the sand_jax loss"
    print(
        f"{PRESET}, {N_POS} positives, {N_NEG} negatives, lr {config.learning_rate:g} "
        f"(warm-up {config.warmup_steps}, {config.schedule}), grad clip {config.grad_clip:g}\n"
        "(the CPU may be shared with other processes: figures are noisy; median of "
        f"{args.steps} steps after {warmup} warm-up, one fresh process per row)\n"
    )
    t_all = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        model = tt.make(config.n_dims, seed=0, pool_fallback=True)
        pt = os.path.join(tmp, "sand.pt")
        tt.save_published(model, pt, prefix="")
        npz = os.path.join(tmp, "sand.npz")
        np.savez(npz, **traverse_util.flatten_dict(load_torch(pt), sep="/"))
        del model
        for h, w in sizes:
            config = train_config(h, w)
            recipe = torch_recipe(config, warmup + args.steps)
            fwd = 2 * tt.conv_flops(h, w, config.n_dims) / 1e9  # both images of the pair
            # Per implementation, one row per precision: fp32 and bf16 rows alternate, so that
            # each bf16 row is measured next to its float32 one.
            runs = [(impl, v, c, p) for impl in args.impls.split(",")
                    for v in (variants if impl == "jax" else [None])
                    for c in (conv_impls if impl == "jax" else [None]) for p in precisions]
            t_ref = {}
            for impl, v, conv_impl, prec in runs:
                cmd = [sys.executable, "-m", "bench.train_step", "--child", impl, "--sizes", f"{h}x{w}",
                       "--steps", str(args.steps), "--warmup", str(args.warmup)]
                if impl == "jax":
                    cmd += ["--weights", npz, "--variant", v, "--precision", prec, "--conv-impl", conv_impl]
                else:
                    cmd += ["--weights", pt, "--recipe", json.dumps(dict(recipe, autocast=prec == "bf16"))]
                label = f"jax {v}" if v else impl
                if conv_impl and conv_impl != "custom":
                    label += f" {conv_impl}"
                if prec == "bf16":
                    label = f"{label} bf16" if impl == "jax" else "torch autocast bf16"
                proc = subprocess.run(cmd, capture_output=True, text=True, cwd=_repo_root())
                line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
                if proc.returncode != 0 or not line:
                    print(f"{label} {h}x{w} failed:\n{proc.stderr[-3000:]}")
                    continue
                r = json.loads(line[-1][len("RESULT "):])
                if v == "train":
                    label += f" (= {r['options_as']})"
                t = statistics.median(r["times"])
                t_ref.setdefault(label, []).append(t)
                rows.append([
                    f"{h}x{w}", label, f"{t:.2f}", f"{1 / t:.3f}", f"{3 * fwd:.0f}",
                    f"{3 * fwd / t:.1f}", f"{r['peak_rss_mib']:.0f}",
                    f"{r['peak_rss_mib'] - r['rss_ready_mib']:.0f}", f"{r['first_call_s']:.1f}",
                    (f"{100 * statistics.median(r['miner_loss_times']) / t:.2f}"
                     if "miner_loss_times" in r else "-"),
                    " ".join(f"{x:.4f}" for x in r["losses"]),
                ])
            for ref in ("torch", "torch autocast bf16"):  # against each torch row, in order
                if ref in t_ref:
                    print(f"{h}x{w} step time / {ref}'s: " + ", ".join(
                        f"{k} " + " / ".join(f"{statistics.median(t) / tt:.2f}" for tt in t_ref[ref])
                        for k, t in t_ref.items() if k != ref))
    print_table(
        ["size", "impl", "s/step", "steps/s", "GFLOP/step (3x fwd)", "GFLOP/s", "peak RSS MiB",
         "RSS growth in steps MiB", "first step s", "miner+loss % of step", "losses"],
        rows,
    )
    print(f"\n(total {time.perf_counter() - t_all:.0f} s; 'first step' includes JAX's compilation; "
          f"load average at the end: {os.getloadavg()[0]:.1f})")


def _repo_root() -> str:
    return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


if __name__ == "__main__":
    main()
