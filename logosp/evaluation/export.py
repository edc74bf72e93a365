"""Human-readable outputs: coloured PLY files of labels and a metrics table."""

from __future__ import annotations

from typing import Mapping, Optional, Sequence

import numpy as np

from logosp.exceptions import InputError
from logosp.utils.atomic import atomic_path
from logosp.utils.palette import label_palette

__all__ = ["label_palette", "write_label_ply", "format_metrics_table"]


def write_label_ply(path, xyz, labels, n_labels: Optional[int] = None,
                    ignore_color=(40, 40, 40)) -> None:
    """Write points coloured by label as a binary PLY (atomic).

    Parameters
    ----------
    path : str or PathLike
    xyz : ndarray of shape (N, 3), float
    labels : ndarray of shape (N,), int
        ``-1`` (ignored / no prediction) is drawn in ``ignore_color``.
    n_labels : int, optional
        Size of the palette (default ``labels.max() + 1``): pass the class count so that
        prediction and ground-truth files use the same colours.
    """
    from plyfile import PlyData, PlyElement

    xyz = np.asarray(xyz, dtype=np.float32)
    labels = np.asarray(labels, dtype=np.int64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or labels.shape != (xyz.shape[0],):
        raise InputError(f"write_label_ply: xyz must be (N, 3) and labels (N,), got "
                         f"{xyz.shape} and {labels.shape}")
    n = int(n_labels if n_labels is not None else max(int(labels.max(initial=-1)) + 1, 1))
    colors = np.tile(np.asarray(ignore_color, np.uint8), (xyz.shape[0], 1))
    ok = labels >= 0
    colors[ok] = label_palette(max(n, int(labels.max(initial=0)) + 1))[labels[ok]]
    vertex = np.empty(xyz.shape[0], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"),
                                           ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                                           ("label", "i4")])
    vertex["x"], vertex["y"], vertex["z"] = xyz.T
    vertex["red"], vertex["green"], vertex["blue"] = colors.T
    vertex["label"] = labels
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(vertex, "vertex")], text=False).write(str(tmp))


def format_metrics_table(rows: Mapping[str, Mapping], class_names: Sequence[str] = ()) -> str:
    """A plain-text table: one row per method (OA, mAcc, mIoU in %), then per-class IoU of
    each method when ``class_names`` is given."""
    names = list(rows)
    width = max([len(n) for n in names] + [6])
    lines = [f"{'method':<{width}}  {'OA':>6}  {'mAcc':>6}  {'mIoU':>6}"]
    for n in names:
        m = rows[n]
        lines.append(f"{n:<{width}}  {100 * m['OA']:6.1f}  {100 * m['mAcc']:6.1f}  "
                     f"{100 * m['mIoU']:6.1f}")
    if class_names:
        cw = max(len(c) for c in class_names)
        lines.append("")
        lines.append(f"{'IoU %':<{cw}}  " + "  ".join(f"{n[:10]:>10}" for n in names))
        for c in class_names:
            vals = []
            for n in names:
                v = rows[n].get("per_class_iou", {}).get(c)
                vals.append(f"{'-':>10}" if v is None else f"{100 * v:10.1f}")
            lines.append(f"{c:<{cw}}  " + "  ".join(vals))
    return "\n".join(lines)
