"""Shared benchmark helpers: timing, the machine's matmul rate, the PyTorch twin."""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

_TESTS = Path(__file__).resolve().parents[1] / "tests"


def twin_module():
    """``tests/torch_twin.py`` (the independent PyTorch transcription of network.md)."""
    if str(_TESTS) not in sys.path:
        sys.path.insert(0, str(_TESTS))
    import torch_twin

    return torch_twin


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """``'256x512,376x1248'`` -> ``[(256, 512), (376, 1248)]`` (H x W)."""
    sizes = []
    for part in text.split(","):
        h, w = part.lower().strip().split("x")
        sizes.append((int(h), int(w)))
    return sizes


def time_it(fn: Callable[[], object], *, warmup: int, runs: int) -> tuple[float, list[float]]:
    """Median wall time of ``fn()`` over ``runs`` calls after ``warmup`` calls (``fn`` must block)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def time_interleaved(
    fns: dict[str, Callable[[], object]], *, warmup: int, runs: int
) -> dict[str, list[float]]:
    """Wall times of each ``fn()`` (which must block), the functions taking turns run by run,
    so that load from other processes falls on all of them alike. ``warmup`` calls each first."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(runs):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return times


def torch_matmul_gflops(n: int = 4096, runs: int = 5) -> float:
    """The same float32 product through PyTorch (its BLAS), best of ``runs``, for reference."""
    import torch

    g = torch.Generator().manual_seed(0)
    a = torch.randn(n, n, generator=g)
    b = torch.randn(n, n, generator=g)
    _, times = time_it(lambda: a @ b, warmup=1, runs=runs)
    return 2 * n**3 / min(times) / 1e9


def jax_matmul_gflops(n: int = 4096, runs: int = 5) -> float:
    """float32 ``n x n @ n x n`` rate through JAX (2 n^3 FLOP per product): the best of ``runs``
    after a warm-up (a peak reference; other processes only ever slow a run down)."""
    import jax
    import jax.numpy as jnp

    ka, kb = jax.random.split(jax.random.key(0))
    a = jax.random.normal(ka, (n, n), jnp.float32)
    b = jax.random.normal(kb, (n, n), jnp.float32)
    mm = jax.jit(lambda x, y: x @ y)
    _, times = time_it(lambda: mm(a, b).block_until_ready(), warmup=1, runs=runs)
    return 2 * n**3 / min(times) / 1e9


def machine_line() -> str:
    import jax

    parts = [
        f"{platform.processor() or platform.machine()}",
        f"{os.cpu_count()} logical CPUs",
        f"jax {jax.__version__} on {jax.devices()[0].platform}",
    ]
    try:
        import torch

        parts.append(f"torch {torch.__version__} ({torch.get_num_threads()} threads)")
    except ImportError:
        parts.append("torch not installed")
    return ", ".join(parts)


def print_table(header: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = lambda cells: "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    print(line(header))
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for r in rows:
        print(line(r))
