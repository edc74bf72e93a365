"""CPU thread policy for torch.

Measured on the 2-core machines this project runs on: with any other process busy, torch's
default of one OpenMP thread per core made a training step 20-100x slower than one thread
(the threads spin waiting for each other), while on an idle machine two threads gain under
2x. So logosp's entry points run torch on one thread unless ``LOGOSP_TORCH_THREADS`` says
otherwise; Ray workers get ``OMP_NUM_THREADS=1`` from Ray already.
"""

from __future__ import annotations

import os

__all__ = ["limit_torch_threads"]


def limit_torch_threads(default: int = 1) -> int:
    """Set torch's intra-op threads from ``$LOGOSP_TORCH_THREADS`` (default ``default``);
    returns the number set. ``LOGOSP_TORCH_THREADS=0`` leaves torch's own choice."""
    import torch

    raw = os.environ.get("LOGOSP_TORCH_THREADS", str(default))
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(f"LOGOSP_TORCH_THREADS: expected an integer, got {raw!r}") from None
    if n > 0:
        torch.set_num_threads(n)
    return torch.get_num_threads()
