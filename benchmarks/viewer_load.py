"""How long a viewer page takes to open and move: the point renderer beside the plotly page.

For each size N (default 100,000 and 1,000,000) a generated room with every colouring
(prediction, ground truth, superpoints, 12 patterns) is written twice from the same payload:
as ``logosp view`` writes it (:mod:`logosp.viewer.page`, its own WebGL 2 point renderer,
every point drawn) and as the former plotly ``scatter3d`` page
(:mod:`logosp.viewer.plotly_legacy`) drawing the same N points. Both are opened in one
headless Chromium (Debian's, SwiftShader software WebGL: no GPU) through Selenium, one
after the other in the same run, and timed the same way:

- ``first_frame_s``: navigation to the first drawn frame, as the page reports it;
- ``mode_switch_s``: RGB -> prediction (the first use of that colouring) and back, wall
  clock from the call to the frame after it;
- ``orbit_frame_ms``: one camera step and its finished frame (the point page: at full
  detail, and at the level of detail a drag settles on after 12 adaptive steps, with its
  point count; the plotly page: one ``relayout`` of the camera, every point);
- ``size_mib`` and ``mib_per_million_points``.

Prints one JSON line per page and N, then one ``viewer_speedup`` line per N with the ratios
(plotly / point renderer) measured in this run.

    python benchmarks/viewer_load.py [--points 100000,1000000] [--no-plotly]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

import _browser  # noqa: E402  (tests/_browser.py)

from logosp.data.classes import DEMO_CLASSES  # noqa: E402
from logosp.data.synthetic import make_room  # noqa: E402
from logosp.utils.atomic import atomic_write_text  # noqa: E402
from logosp.viewer import make_view, write_view  # noqa: E402
from logosp.viewer.plotly_legacy import render_plotly_view  # noqa: E402


def _view(n: int, seed: int = 0):
    s = make_room(seed, n_points=n, n_frames=0, name=f"room_{n}")
    rng = np.random.default_rng(seed)
    pred = s.labels.copy()
    noise = rng.random(n) < 0.2
    pred[noise] = rng.integers(0, len(DEMO_CLASSES), int(noise.sum()))
    # Superpoints: 25 cm cells (about the size of grown superpoints in a room).
    cell = np.floor((s.xyz - s.xyz.min(0)) / 0.25).astype(np.int64)
    _, sp = np.unique(cell, axis=0, return_inverse=True)
    sp = sp.reshape(-1)
    patterns = rng.standard_normal((int(sp.max()) + 1, 12)).astype(np.float32)
    return make_view(s.name, s.xyz, s.rgb, prediction=pred, ground_truth=s.labels,
                     class_names=DEMO_CLASSES, superpoints=sp, patterns=patterns)


def _load() -> str | None:
    p = Path("/proc/loadavg")
    return p.read_text().split()[0] if p.is_file() else None


def _switch(b, mode: str) -> float:
    t = time.perf_counter()
    b.call("setMode", mode, timeout=900)
    return round(time.perf_counter() - t, 3)


def _record(case: str, n: int, drawn: int, page: Path, write_s: float, wall: float,
            timings: dict, switches: tuple, orbit_ms: dict) -> dict:
    """One page's JSON line: the same keys for the point renderer and the plotly page."""
    size = page.stat().st_size / 2 ** 20
    return {"case": case, "n_points": n, "drawn": drawn,
            "write_s": round(write_s, 2), "size_mib": round(size, 1),
            "mib_per_million_points": round(size * 1e6 / n, 1),
            "first_frame_s": round(timings["first_frame_since_navigation_ms"] / 1000, 2),
            "open_wall_s": round(wall, 2),
            "mode_switch_s": {"rgb_to_prediction": switches[0],
                              "prediction_to_rgb": switches[1]},
            "orbit_frame_ms": orbit_ms, "load_average": _load(),
            "page_timings_ms": {k: round(v) for k, v in timings.items()}}


def _points_page(b, view, n: int, tmp: Path) -> dict:
    t = time.perf_counter()
    page = write_view(tmp / f"points_{n}.html", view, budget=n, max_points=n)
    write_s = time.perf_counter() - t
    wall = b.open(page, timeout=900)
    timings = b.js("return window.logospViewer.timings")
    drawn = b.js("return window.logospViewer.frame.count")
    to_pred, back = _switch(b, "prediction"), _switch(b, "rgb")
    full = b.js("return window.logospViewer.orbit(4, 0, 3, false)")
    lod = b.js("return window.logospViewer.orbit(4, 0, 12, true)")
    return _record("viewer_points", n, drawn, page, write_s, wall, timings, (to_pred, back),
                   {"full_detail": round(full["ms_per_frame"], 1),
                    "lod": round(lod["ms_per_frame"], 1), "lod_points": lod["points"]})


# Started, then polled (a plotly step of a million points outlasts Selenium's HTTP timeout).
_PLOTLY_ORBIT = """
var steps = arguments[0], gd = document.getElementById('plot');
var t = performance.now(), k = 0;
window.__orbit_ms = null;
function step() {
  if (k === steps) { window.__orbit_ms = (performance.now() - t) / steps; return; }
  k++;
  var a = 0.3 * k;
  Plotly.relayout(gd, {'scene.camera.eye': {x: 2 * Math.cos(a), y: 2 * Math.sin(a), z: 1}})
    .then(function () { requestAnimationFrame(function () { requestAnimationFrame(step); }); });
}
step();
"""


def _plotly_page(b, view, n: int, tmp: Path) -> dict:
    t = time.perf_counter()
    page = tmp / f"plotly_{n}.html"
    atomic_write_text(page, render_plotly_view(view, budget=n, max_points=n))
    write_s = time.perf_counter() - t
    wall = b.open(page, timeout=900)
    timings = b.js("return window.logospViewer.timings")
    drawn = b.js("return document.getElementById('plot').data[0].x.length")
    to_pred, back = _switch(b, "prediction"), _switch(b, "rgb")
    # One step at scan size (each redraws every point on the CPU: tens of seconds).
    b.js(_PLOTLY_ORBIT, 3 if n <= 200_000 else 1)
    b.wait("return window.__orbit_ms !== null", timeout=900)
    orbit = b.js("return window.__orbit_ms")
    return _record("viewer_plotly", n, drawn, page, write_s, wall, timings, (to_pred, back),
                   {"full_detail": round(orbit, 1)})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", default="100000,1000000",
                    help="scene sizes, a comma list (every point embedded and drawn)")
    ap.add_argument("--no-plotly", action="store_true",
                    help="only the point renderer (no side-by-side ratios)")
    args = ap.parse_args()
    why = _browser.missing()
    if why:
        sys.exit(f"viewer_load: {why}")
    sizes = [int(s) for s in args.points.split(",")]
    with tempfile.TemporaryDirectory() as tmpdir, _browser.Browser() as b:
        tmp = Path(tmpdir)
        # Warm-up: the first page load of a fresh browser pays for starting its GPU process.
        warm = make_view("warm", np.random.default_rng(0).random((1000, 3)))
        b.open(write_view(tmp / "warm.html", warm))
        atomic_write_text(tmp / "warm_plotly.html", render_plotly_view(warm, budget=1000))
        b.open(tmp / "warm_plotly.html")
        for n in sizes:
            t = time.perf_counter()
            view = _view(n)
            make_s = round(time.perf_counter() - t, 2)
            pts = _points_page(b, view, n, tmp)
            pts["make_view_s"] = make_s
            print(json.dumps(pts), flush=True)
            if args.no_plotly:
                continue
            old = _plotly_page(b, view, n, tmp)
            old["make_view_s"] = make_s
            print(json.dumps(old), flush=True)
            print(json.dumps({
                "case": "viewer_speedup", "n_points": n, "measured": "plotly / points, this run",
                "first_frame": round(old["first_frame_s"] / pts["first_frame_s"], 1),
                "mode_switch": round(old["mode_switch_s"]["rgb_to_prediction"]
                                     / pts["mode_switch_s"]["rgb_to_prediction"], 1),
                "orbit_frame_full_detail": round(old["orbit_frame_ms"]["full_detail"]
                                                 / pts["orbit_frame_ms"]["full_detail"], 1),
                "page_size": round(old["size_mib"] / pts["size_mib"], 2)}), flush=True)


if __name__ == "__main__":
    main()
