"""One self-contained HTML page per scene: the points drawn as WebGL 2 points.

The page carries the scene's arrays as base64 typed arrays in a ``<script
type="application/json">`` block (parsed, never executed) and its own point renderer
(:mod:`logosp.viewer._assets`, no library): positions and one colour buffer per mode live on
the GPU, so a mode switch binds another buffer. It opens from disk and fetches nothing.

Level of detail: the embedded points are stored in a seeded random order, so the first ``n``
of them are a uniform sample of the scene; the page draws ``budget`` of them (by default
every embedded point), a slider raises or lowers that count, and while the camera moves a
smaller prefix is drawn. At most ``max_points`` are embedded.
"""

from __future__ import annotations

import base64
import json
import os
import re
from pathlib import Path

import numpy as np

from logosp.exceptions import InputError
from logosp.utils.atomic import atomic_write_text
from logosp.utils.fs import as_path, is_uri
from logosp.viewer._assets import PAGE_CSS, PAGE_JS, PAGE_TEMPLATE
from logosp.viewer.data import ViewData

__all__ = ["render_view", "write_view", "DEFAULT_BUDGET", "DEFAULT_MAX_POINTS"]

#: Points drawn when the page opens: every embedded point (the GPU holds them; the camera
#: draws a sample only while it moves), measured in benchmarks/viewer_load.py.
DEFAULT_BUDGET = 1_000_000
#: Points embedded in the file (about 36 bytes each in base64 with every colouring); a larger
#: scene is embedded as a uniform random sample of this many, and the page says so.
DEFAULT_MAX_POINTS = 1_000_000

_MODE_LABELS = {"rgb": "RGB", "prediction": "prediction", "ground_truth": "ground truth",
                "superpoints": "superpoints", "patterns": "global patterns",
                "height": "height"}


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def _int_dtype(a: np.ndarray):
    hi = int(a.max(initial=0))
    return np.int16 if hi < 2 ** 15 else np.int32


def _payload(view: ViewData, budget: int, max_points: int, seed: int,
             point_size: float) -> dict:
    from logosp.utils.palette import label_palette

    n = view.n_points
    order = np.random.default_rng(seed).permutation(n)[:max_points]
    lo, hi = view.xyz.min(axis=0), view.xyz.max(axis=0)
    centre = (lo + hi) / 2.0
    # Centred float32: metres to well under a millimetre for any scene below ~10 km.
    xyz = (view.xyz[order] - centre).astype(np.float32)
    d = {"name": view.name, "n_points": n, "n_embedded": int(order.size),
         "budget": int(min(budget, order.size)), "max_points": int(max_points), "seed": int(seed),
         "centre": centre.tolist(), "extent": (hi - lo).tolist(), "point_size": float(point_size),
         "order": _b64(order.astype(np.int32)), "xyz": _b64(xyz),
         "modes": [[m, _MODE_LABELS[m]] for m in view.modes], "notes": list(view.notes),
         "class_names": list(view.class_names), "prediction_names": list(view.prediction_names),
         "class_iou": _finite(view.class_iou), "metrics": _finite(view.metrics)}
    n_lab = max(len(view.prediction_names), len(view.class_names), 1)
    d["palette"] = label_palette(n_lab).tolist()
    if view.rgb is not None:
        d["rgb"] = _b64(view.rgb[order])
    for key in ("prediction", "ground_truth"):
        a = getattr(view, key)
        if a is not None:
            d[key] = _b64(a[order].astype(_int_dtype(a)))
            d[key + "_dtype"] = "int16" if _int_dtype(a) is np.int16 else "int32"
    if view.superpoints is not None:
        sp = view.superpoints[order]
        n_sp = int(view.superpoints.max(initial=-1)) + 1
        d["superpoints"] = _b64(sp.astype(np.int32))
        d["n_superpoints"] = int(np.unique(view.superpoints[view.superpoints >= 0]).size)
        d["sp_palette"] = _b64(label_palette(max(n_sp, 1)))
        if view.patterns is not None and view.patterns.shape[1] > 0:
            d["patterns"] = _b64(view.patterns[:max(n_sp, 1)].astype(np.float32))
            d["n_patterns"] = int(view.patterns.shape[1])
            d["pattern_info"] = [dict(p) for p in view.pattern_info]
    return d


def _finite(d):
    """``d`` with NaN / inf values as None (JSON has no NaN)."""
    if d is None:
        return None
    return {k: (float(v) if v is not None and np.isfinite(v) else None) for k, v in d.items()}


def _json_for_html(obj) -> str:
    # "</" would end the <script> element early; "\u2028/9" are line breaks to old parsers.
    text = json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_json_default)
    return (text.replace("</", "<\\/").replace("\u2028", "\\u2028")
            .replace("\u2029", "\\u2029"))


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _escape(text: str) -> str:
    return (text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            .replace('"', "&quot;"))


def _check_counts(budget, max_points, point_size) -> None:
    for name, v in (("budget", budget), ("max_points", max_points)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise InputError(f"{name}: expected an int >= 1, got {v!r}")
    if not (isinstance(point_size, (int, float)) and 0.5 <= point_size <= 20):
        raise InputError(f"point_size: expected a number in [0.5, 20] (pixels), got "
                         f"{point_size!r}")


def render_view(view: ViewData, *, budget: int = DEFAULT_BUDGET,
                max_points: int = DEFAULT_MAX_POINTS, seed: int = 0,
                point_size: float = 2.0) -> str:
    """The page of ``view`` as one HTML string (renderer inlined; no external resource).

    Parameters
    ----------
    view : ViewData
    budget : int, default=1_000_000
        Points drawn when the page opens, at most the embedded count (a slider on the page
        changes it).
    max_points : int, default=1_000_000
        Points embedded; larger scenes are embedded as a uniform random sample.
    seed : int, default=0
        Seeds the point order (and so the sample).
    point_size : float, default=2.0
        Initial point size in pixels.

    Returns
    -------
    html : str
    """
    if not isinstance(view, ViewData):
        raise InputError(f"view: expected a ViewData (see logosp.viewer.make_view), got "
                         f"{type(view).__name__}")
    _check_counts(budget, max_points, point_size)
    data = _payload(view, int(budget), int(max_points), int(seed), float(point_size))
    parts = {"TITLE": _escape(f"{view.name} - logosp view"), "CSS": PAGE_CSS,
             "DATA": _json_for_html(data), "APPJS": PAGE_JS}
    # One pass, so that text put in (a scene name, the data) is never searched again.
    return re.sub(r"@@([A-Z]+)@@", lambda m: parts[m.group(1)], PAGE_TEMPLATE)


def write_view(path, view: ViewData, **kwargs) -> Path:
    """Write the page of ``view`` to ``path`` atomically (keywords as :func:`render_view`).

    Returns
    -------
    path : Path
    """
    path = as_path(path) if is_uri(path) else Path(os.fspath(path))
    if path.is_dir():
        raise InputError(f"{path}: is a directory; give the page's file name (e.g. view.html)")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, render_view(view, **kwargs))
    return path
