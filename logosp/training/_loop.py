"""The single-process training loop shared by distillation and segmentation.

Kept free of Ray: the distributed layer wraps these functions (one call per worker on its
shard) and adds checkpoints; here an epoch is a seeded shuffle of the scenes, batches of
``batch_size`` scenes, one optimiser step per batch and one scheduler step per iteration
(the authors' PolyLR is stepped per iteration).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

from logosp.exceptions import InputError
from logosp.models.network import INPUT_MODES
from logosp.utils import derive_seed, int_seed, progress

__all__ = ["base_seed", "check_training_args", "epoch_rng", "make_adam", "poly_lambda",
           "poly_scheduler", "run_epochs"]


def make_adam(params, lr: float) -> torch.optim.Adam:
    """Adam, fused where this torch build supports it (much faster steps on CPU)."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr)


def poly_lambda(max_iter: int, power: float = 0.9) -> Callable[[int], float]:
    """The authors' PolyLR factor ``(1 - step / (max_iter + 1)) ** power`` (never negative)."""
    if not isinstance(max_iter, int) or max_iter < 1:
        raise InputError(f"max_iter: expected a positive int, got {max_iter!r}")
    return lambda step: max(0.0, 1.0 - step / (max_iter + 1)) ** power


def poly_scheduler(optimizer: torch.optim.Optimizer, *, epochs: int, n_scenes: int,
                   batch_size: int, power: float = 0.9) -> torch.optim.lr_scheduler.LambdaLR:
    """The authors' PolyLR over a whole phase: ``epochs`` of ``ceil(n_scenes / batch_size)``
    steps (stepped per iteration, as :func:`run_epochs` does)."""
    max_iter = epochs * -(-n_scenes // batch_size)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, poly_lambda(max_iter, power))


#: One int seed from ``random_state`` (int kept as is; a generator draws one).
base_seed = int_seed


def epoch_rng(seed: int, tag: str, epoch: int) -> np.random.Generator:
    """The generator of one epoch: a resumed run at ``epoch`` draws what the full run drew."""
    return np.random.default_rng(derive_seed(seed, tag, epoch))


def check_training_args(scenes, *, epochs, batch_size, lr, start_epoch, end_epoch, input_mode,
                        augmentation) -> None:
    """The checks every training function makes before its first step (distillation and
    segmentation take the same loop arguments and network inputs)."""
    if not isinstance(scenes, Sequence) or isinstance(scenes, (str, bytes)):
        raise InputError(
            f"scenes: expected a sequence of items (len() and indexing; it may load lazily), got {type(scenes).__name__}"
        )
    if len(scenes) == 0:
        raise InputError("scenes: the training split is empty; nothing to train on")
    for name, v in (("epochs", epochs), ("batch_size", batch_size)):
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise InputError(f"{name}: expected a positive int, got {v!r}")
    if not isinstance(start_epoch, int) or not 0 <= start_epoch <= epochs:
        raise InputError(f"start_epoch: expected an int in [0, epochs={epochs}], got {start_epoch!r}")
    if end_epoch is not None and (not isinstance(end_epoch, int) or not start_epoch <= end_epoch <= epochs):
        raise InputError(f"end_epoch: expected None or an int in [start_epoch={start_epoch}, epochs={epochs}], got {end_epoch!r}")
    if not (isinstance(lr, (int, float)) and lr > 0):
        raise InputError(f"lr: expected a positive float, got {lr!r}")
    if input_mode not in INPUT_MODES:
        raise InputError(f"input_mode: expected one of {INPUT_MODES}, got {input_mode!r}")
    if augmentation is not None:
        augmentation.validate()


def run_epochs(
    model: torch.nn.Module,
    scenes: Sequence,
    step_fn: Callable[[list, np.random.Generator], torch.Tensor],
    optimizer: torch.optim.Optimizer,
    scheduler,
    *,
    epochs: int,
    batch_size: int,
    seed: int,
    tag: str,
    start_epoch: int,
    end_epoch: int | None,
    callback: Callable[[dict], None] | None,
    show_progress: bool,
    after_backward: Callable[[], None] | None = None,
) -> list[dict]:
    """Run epochs ``start_epoch .. end_epoch-1`` (``end_epoch=None``: to ``epochs``);
    ``step_fn(items, rng)`` returns the batch loss.

    ``after_backward``, when given, runs between the backward pass and the optimiser step
    (e.g. to average across ranks the gradient of a parameter that DDP does not own).
    """
    history = []
    n = len(scenes)
    n_batches = math.ceil(n / batch_size)
    for epoch in range(start_epoch, epochs if end_epoch is None else end_epoch):
        rng = epoch_rng(seed, tag, epoch)
        order = rng.permutation(n)
        model.train()
        t0 = time.perf_counter()
        total, count = 0.0, 0
        batches = range(n_batches)
        if show_progress:
            batches = progress(batches, desc=f"{tag} epoch {epoch + 1}/{epochs}", total=n_batches)
        for b in batches:
            items = [scenes[int(i)] for i in order[b * batch_size : (b + 1) * batch_size]]
            loss = step_fn(items, rng)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if after_backward is not None:
                after_backward()
            optimizer.step()
            if scheduler is not None:
                scheduler.step()
            value = float(loss.detach())
            if not math.isfinite(value):
                raise FloatingPointError(f"{tag}: loss became {value} at epoch {epoch + 1}, batch {b + 1}")
            total += value
            count += 1
        record = {
            "epoch": epoch + 1,
            "loss": total / count,
            "lr": float(optimizer.param_groups[0]["lr"]),
            "seconds": time.perf_counter() - t0,
        }
        history.append(record)
        if callback is not None:
            callback(record)
    return history
