"""Label colours shared by every output that draws labels (PLY files, viewer pages)."""

from __future__ import annotations

import numpy as np

from logosp.exceptions import InputError

__all__ = ["label_palette"]


def label_palette(n: int, seed: int = 7) -> np.ndarray:
    """``n`` distinct colours, dtype uint8 (n, 3): evenly spaced hues, alternating
    brightness so neighbouring ids differ; deterministic."""
    if n < 1:
        raise InputError(f"label_palette: n must be >= 1, got {n}")
    h = (np.arange(n) * 0.618033988749895) % 1.0  # golden-ratio hue steps
    s = np.where(np.arange(n) % 2 == 0, 0.75, 0.55)
    v = np.where(np.arange(n) % 3 == 0, 0.95, 0.8)
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = np.select([(i == k)[:, None] for k in range(6)],
                    [np.stack(c, 1) for c in ((v, t, p), (q, v, p), (p, v, t), (p, q, v),
                                              (t, p, v), (v, p, q))])
    return (rgb * 255).round().astype(np.uint8)
