"""Per-epoch training logs: ``history.csv`` and TensorBoard event files in the run folder."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from logosp.utils.atomic import atomic_write_text

__all__ = ["write_history", "write_tensorboard", "epoch_line"]


def epoch_line(rec: dict, epochs: int) -> str:
    """One log line for an epoch record: ``distill: epoch 3/10 loss 0.8123 (4.2 s)``."""
    name = "distill" if rec["phase"] == "distill" else f"segment round {rec['round']}"
    return (f"{name}: epoch {rec['epoch']}/{epochs} loss {rec['loss']:.4f} "
            f"({rec['seconds']:.1f} s)")


def write_tensorboard(run_dir: Path, rec: dict, step: int) -> None:
    """Append the epoch's scalars to TensorBoard event files in ``run_dir/tensorboard``
    (``tensorboard --logdir RUN_DIR/tensorboard``); ``step`` counts epochs over all phases."""
    from tensorboardX import SummaryWriter

    with SummaryWriter(str(Path(run_dir) / "tensorboard"), flush_secs=1) as w:
        tag = "distill" if rec["phase"] == "distill" else "segment"
        w.add_scalar(f"{tag}/loss", rec["loss"], step)
        w.add_scalar(f"{tag}/lr", rec["lr"], step)
        w.add_scalar(f"{tag}/epoch_seconds", rec["seconds"], step)
        if rec["phase"] == "segment":
            w.add_scalar("segment/round", rec["round"], step)


def write_history(run_dir: Path, history: list) -> None:
    """Rewrite ``run_dir/history.csv`` (one row per epoch so far) atomically."""
    keys = ["phase", "round", "epoch", "loss", "lr", "seconds"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
    w.writeheader()
    w.writerows(history)
    atomic_write_text(Path(run_dir) / "history.csv", buf.getvalue())
