"""How long a viewer page takes to open: writing it, and headless Chromium's first frame.

A generated room of N points (default 1,000,000) with every colouring (prediction, ground
truth, superpoints, 12 patterns) is written with the default point budget and with
``--full`` (every embedded point drawn), then opened in Debian's Chromium (SwiftShader
WebGL: no GPU) through Selenium. Prints one JSON line per case: ``write_s`` (Python),
``size_mib``, ``first_frame_s`` (navigation to the first drawn frame, as the page reports
it), ``mode_switch_s`` (RGB -> prediction) and the page's own timings.

    python benchmarks/viewer_load.py [--points 1000000] [--budget 150000[,50000,...]] [--full]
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
from logosp.viewer import DEFAULT_BUDGET, make_view, write_view  # noqa: E402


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--budget", default=str(DEFAULT_BUDGET),
                    help="points drawn at first; a comma list measures several")
    ap.add_argument("--full", action="store_true", help="also draw every embedded point")
    args = ap.parse_args()
    why = _browser.missing()
    if why:
        sys.exit(f"viewer_load: {why}")
    t = time.perf_counter()
    view = _view(args.points)
    make_s = time.perf_counter() - t
    budgets = [int(b) for b in args.budget.split(",")] + ([args.points] if args.full else [])
    with tempfile.TemporaryDirectory() as tmp, _browser.Browser() as b:
        # Warm-up: the first page load of a fresh browser pays for starting its GPU process.
        small = write_view(Path(tmp) / "warm.html", make_view("warm", np.random.rand(1000, 3)))
        b.open(small)
        for budget in budgets:
            t = time.perf_counter()
            page = write_view(Path(tmp) / f"p{budget}.html", view, budget=budget)
            write_s = time.perf_counter() - t
            wall = b.open(page, timeout=600)
            timings = b.js("return window.logospViewer.timings")
            t = time.perf_counter()
            b.call("setMode", "prediction", timeout=600)
            switch = time.perf_counter() - t
            load = Path("/proc/loadavg").read_text().split()[0] \
                if Path("/proc/loadavg").is_file() else None
            print(json.dumps({
                "case": "viewer_first_frame", "n_points": args.points, "budget": budget,
                "drawn": b.js("return document.getElementById('plot').data[0].x.length"),
                "make_view_s": round(make_s, 2), "write_s": round(write_s, 2),
                "size_mib": round(page.stat().st_size / 2 ** 20, 1),
                "first_frame_s": round(timings["first_frame_since_navigation_ms"] / 1000, 2),
                "open_wall_s": round(wall, 2), "mode_switch_s": round(switch, 2),
                "load_average": load,
                "page_timings_ms": {k: round(v) for k, v in timings.items()}}), flush=True)


if __name__ == "__main__":
    main()
