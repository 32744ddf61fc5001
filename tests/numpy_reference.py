"""Plain NumPy references shared by the tests (written out by hand, not with the library)."""

import numpy as np


def bilinear(dense, x, y):
    """Bilinear sample of ``dense (H, W, C)`` at ``(x, y)``, clamped to the border."""
    h, w, _ = dense.shape
    x = min(max(x, 0.0), w - 1.0)
    y = min(max(y, 0.0), h - 1.0)
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    return (
        dense[y0, x0] * (1 - fx) * (1 - fy)
        + dense[y0, x1] * fx * (1 - fy)
        + dense[y1, x0] * (1 - fx) * fy
        + dense[y1, x1] * fx * fy
    )
