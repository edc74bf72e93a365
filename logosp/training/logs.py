"""Per-epoch training logs: ``history.csv`` and TensorBoard event files in the run folder.

One :class:`TensorBoardLog` (one event file) serves a whole training run in one process:
the in-process driver opens it for the run and closes it at the end or on an error; a Ray
Train phase, which runs in its own worker processes, has its own on rank 0.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

from logosp.utils.atomic import atomic_write_bytes, atomic_write_text
from logosp.utils.fs import as_path, is_uri

__all__ = ["TensorBoardLog", "epoch_line", "history_length", "write_history"]


def epoch_line(rec: dict, epochs: int) -> str:
    """One log line for an epoch record: ``distill: epoch 3/10 loss 0.8123 (4.2 s)``."""
    name = "distill" if rec["phase"] == "distill" else f"segment round {rec['round']}"
    return (f"{name}: epoch {rec['epoch']}/{epochs} loss {rec['loss']:.4f} "
            f"({rec['seconds']:.1f} s)")


class TensorBoardLog:
    """The epochs' scalars in TensorBoard event files under ``run_dir/tensorboard``
    (``tensorboard --logdir RUN_DIR/tensorboard``), through one writer kept open.

    The writer (and its event file) is made at the first :meth:`add`, so a process that
    logs nothing (a rank other than 0, a resumed run already finished) leaves no empty
    file. Use it as a context manager, or call :meth:`close`, so the last scalars are
    flushed and the writer's thread ends.

    Parameters
    ----------
    run_dir : str or PathLike
    """

    def __init__(self, run_dir):
        self.path = as_path(run_dir) / "tensorboard"
        self._writer = None
        # TensorBoard writes event files by appending: for a bucket run folder they are
        # written to a local folder and uploaded whole when the log closes.
        self._local = None

    def add(self, rec: dict, step: int) -> None:
        """Append one epoch record's scalars; ``step`` counts epochs over all phases."""
        if self._writer is None:
            from tensorboardX import SummaryWriter

            # flush_secs=1: a run is watched while it trains; an epoch takes longer.
            where = self.path
            if is_uri(self.path):
                import tempfile

                self._local = tempfile.TemporaryDirectory(prefix="logosp-tensorboard-")
                where = self._local.name
            self._writer = SummaryWriter(str(where), flush_secs=1)
        w = self._writer
        tag = "distill" if rec["phase"] == "distill" else "segment"
        w.add_scalar(f"{tag}/loss", rec["loss"], step)
        w.add_scalar(f"{tag}/lr", rec["lr"], step)
        w.add_scalar(f"{tag}/epoch_seconds", rec["seconds"], step)
        if rec["phase"] == "segment":
            w.add_scalar("segment/round", rec["round"], step)

    def close(self) -> None:
        """Flush and close the writer (a no-op when nothing was added or already closed)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._local is not None:
            for f in sorted(Path(self._local.name).rglob("*")):
                if f.is_file():
                    atomic_write_bytes(self.path.joinpath(*f.relative_to(self._local.name).parts),
                                       f.read_bytes())
            self._local.cleanup()
            self._local = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_history(run_dir: Path, history: list) -> None:
    """Rewrite ``run_dir/history.csv`` (one row per epoch so far) atomically."""
    keys = ["phase", "round", "epoch", "loss", "lr", "seconds"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
    w.writeheader()
    w.writerows(history)
    atomic_write_text(as_path(run_dir) / "history.csv", buf.getvalue())


def history_length(run_dir) -> int:
    """Epochs recorded in ``run_dir/history.csv`` so far (0 before the first)."""
    try:
        text = (as_path(run_dir) / "history.csv").read_text()
    except FileNotFoundError:
        return 0
    return max(len(text.splitlines()) - 1, 0)
