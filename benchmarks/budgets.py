"""Time budgets that used to be asserted in tests, measured and reported here instead.

A wall-clock bound inside a test fails on a loaded machine and passes on a fast one for the
wrong reason, so the tests keep the behaviour and this script keeps the budget. Each case
prints one JSON line: what was timed, the measured seconds (or ratio), the budget the test
used to assert and whether this run was within it. Nothing here fails on a missed budget.

Cases (``--case``, all by default):

- ``encoder_small_frame``: ``HandcraftedEncoder`` on one 180x240 frame with depth, on one
  torch thread (as in a Ray worker, ``OMP_NUM_THREADS=1``), mean of ``--repeats`` frames
  after one warm-up; budget 0.5 s per frame (was ``tests/test_encoders.py``; ~15-35 ms on
  one quiet core of the 2-core machine).
- ``synthetic_rooms``: ``make_dataset(3, seed=9)`` at the default sizes (30k points, 8
  frames of 180x240), seconds per room after a warm-up room; budget 5 s per room (was
  ``tests/test_synthetic.py``; about 0.3-0.5 s per room).
- ``superpoints_default_vs_authors``: CPU seconds (process time) of
  ``vccs_region_growing`` with the defaults over the authors' values on the real ScanNet
  scene0000_00, interleaved, best of ``--repeats`` each after a warm-up; budget a ratio of
  2.5 (was ``tests/test_superpoints_real.py``; measured 1.5-1.6x, benchmarks/README.md).
- ``superpoints_felzenszwalb_2cm``: CPU seconds of ``felzenszwalb`` at 2 cm voxels on the
  same scene, best of ``--repeats``; budget 30 s (was ``tests/test_superpoints_real.py``).

The two superpoint cases need ``../shared/data`` and print ``{"case": ..., "skipped": ...}``
without it.

Usage::

    python benchmarks/budgets.py [--case encoder_small_frame] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("LOGOSP_NO_PROGRESS", "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SCANNET = REPO.parent / "shared" / "data" / "scannet" / "scene0000_00"


def _report(case: str, measured: float, budget: float, unit: str, **extra) -> None:
    print(json.dumps({"case": case, unit: round(measured, 4), "budget": budget,
                      "within_budget": bool(measured < budget), **extra}), flush=True)


def encoder_small_frame(repeats: int) -> None:
    """Seconds per 180x240 frame of the handcrafted encoder on one torch thread."""
    import torch

    from logosp.features import HandcraftedEncoder

    enc = HandcraftedEncoder()
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (1, 180, 240, 3), dtype=np.uint8)
    depth = np.full((1, 180, 240), 2.0, np.float32)
    threads = torch.get_num_threads()
    # One thread, as in a per-scene Ray worker: on a loaded 2-core machine torch's
    # intra-op threads spin against each other and run ~10x slower.
    torch.set_num_threads(1)
    try:
        enc.encode(img, depth)  # warm-up
        t0 = time.perf_counter()
        for _ in range(repeats):
            enc.encode(img, depth)
        per_frame = (time.perf_counter() - t0) / repeats
    finally:
        torch.set_num_threads(threads)
    _report("encoder_small_frame", per_frame, 0.5, "seconds_per_frame", frames=repeats,
            torch_threads=1)


def synthetic_rooms(repeats: int) -> None:
    """Seconds per default-size demo room (``make_dataset``)."""
    from logosp.data.synthetic import make_dataset, make_room

    make_room(0, n_points=1000, n_frames=1, image_size=(24, 32))  # warm up imports
    t0 = time.perf_counter()
    make_dataset(3, seed=9, show_progress=False)
    _report("synthetic_rooms", (time.perf_counter() - t0) / 3, 5.0, "seconds_per_room",
            rooms=3)


def _scannet(case: str):
    """``(xyz, rgb)`` of the ScanNet sample, or None after printing ``case``'s skip line."""
    if not (SCANNET / "vert.npy").is_file():
        print(json.dumps({"case": case, "skipped": "ScanNet sample not present"}), flush=True)
        return None
    vert = np.load(SCANNET / "vert.npy")
    return vert[:, :3], vert[:, 3:]


def _cpu(fn) -> float:
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def superpoints_default_vs_authors(repeats: int) -> None:
    """CPU time of the default vccs_region_growing over the authors' values, interleaved."""
    import logosp.superpoints as S

    scan = _scannet("superpoints_default_vs_authors")
    if scan is None:
        return
    xyz, rgb = scan
    default = lambda: S.compute(xyz, rgb, method="vccs_region_growing", voxel_size=0.05)  # noqa: E731
    authors = lambda: S.compute(xyz, rgb, **S.AUTHORS_PARAMS["vccs_region_growing"])  # noqa: E731
    default()  # warm-up
    # Interleaved, so that a change in the machine's load reaches both the same way.
    t = {"default": [], "authors": []}
    for _ in range(repeats):
        t["authors"].append(_cpu(authors))
        t["default"].append(_cpu(default))
    d, a = min(t["default"]), min(t["authors"])
    _report("superpoints_default_vs_authors", d / a, 2.5, "ratio",
            sample="scannet/scene0000_00", default_cpu_s=round(d, 3), authors_cpu_s=round(a, 3))


def superpoints_felzenszwalb_2cm(repeats: int) -> None:
    """CPU seconds of felzenszwalb at 2 cm voxels on the ScanNet sample."""
    import logosp.superpoints as S

    scan = _scannet("superpoints_felzenszwalb_2cm")
    if scan is None:
        return
    xyz, rgb = scan
    run = lambda: S.compute(xyz, rgb, method="felzenszwalb", voxel_size=0.02,  # noqa: E731
                            normal_radius=4.0, min_size=30)
    best = min(_cpu(run) for _ in range(repeats))
    _report("superpoints_felzenszwalb_2cm", best, 30.0, "cpu_s", sample="scannet/scene0000_00")


CASES = {f.__name__: f for f in (encoder_small_frame, synthetic_rooms,
                                 superpoints_default_vs_authors, superpoints_felzenszwalb_2cm)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", action="append", choices=sorted(CASES),
                   help="a case to run (repeatable; default: all)")
    p.add_argument("--repeats", type=int, default=5,
                   help="frames timed / runs per setting (best of, for the superpoints)")
    args = p.parse_args(argv)
    for name in args.case or CASES:
        CASES[name](max(args.repeats, 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
