"""The pseudo-label step's driver with its per-scene work in process vs on Ray tasks
(``grouper="distributed"``, ``TrainSpec.scene_map``), in one run; prints one JSON line.

Both sides make round 0's pseudo-labels of the same demo store from the same checkpoint
(Res16FPN18 at the default widths, random weights) with the distributed grouping writing to
the store: ``scene_map=None`` (each scene's network, growing and pooling in this process, as
before) and ``with_grouping``'s Ray tasks. Reported per side: this process's CPU seconds
(``time.process_time``, all its threads) and wall seconds for the whole step and for its
per-scene stage, and whether the labels are equal. On a private local Ray instance of 2
CPUs (``RAY_TMPDIR``; ``$RAY_ADDRESS`` is ignored), so the tasks share this machine's cores with the driver:
the driver's CPU is the measure, not the wall time.

Usage::

    nice python benchmarks/pseudo_label_tasks.py --scenes 4 --points 20000
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import tempfile
import time
import warnings
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--points", type=int, default=20000)
    args = ap.parse_args()
    os.environ.pop("RAY_ADDRESS", None)
    os.environ.setdefault("RAY_TMPDIR", "/tmp/ray-pseudo-label-tasks")  # not the shared head

    import numpy as np

    from logosp.config import apply_overrides, get_preset
    from logosp.data.store import SceneStore
    from logosp.distributed import init_ray
    from logosp.models.checkpoint import save_checkpoint
    from logosp.pipeline.demo import run_demo
    from logosp.pipeline.train import with_grouping
    from logosp.training import pseudo_labels as pl
    from logosp.training.spec import TrainSpec, build_model, training_hash
    from logosp.utils.threads import limit_torch_threads

    warnings.simplefilter("ignore")
    limit_torch_threads(1)  # the tasks' thread count (one CPU each): the same rows
    init_ray(num_cpus=2)
    out = Path(tempfile.mkdtemp(prefix="pl_tasks_"))
    run_demo(out, train=False, n_scenes=args.scenes, n_val=1, n_points=args.points,
             n_frames=4, image_size=(60, 80), verbose=False)
    store = out / "store"
    names = tuple(SceneStore(store).names())[:args.scenes]
    cfg = apply_overrides(get_preset("demo"), ["grouper.n_groups=12"])

    stage = {}
    grown = pl._grown_superpoints

    def timed(*a, **k):
        c, t = time.process_time(), time.perf_counter()
        try:
            return grown(*a, **k)
        finally:
            stage["cpu_s"] = round(time.process_time() - c, 2)
            stage["wall_s"] = round(time.perf_counter() - t, 2)

    pl._grown_superpoints = timed
    rows, labels = {}, {}
    for side in ("in_process", "ray_tasks"):
        run_dir = out / side
        spec = TrainSpec(cfg=cfg, store=str(store), names=names, run_dir=str(run_dir),
                         grouper="distributed")
        run_dir.mkdir()
        save_checkpoint(run_dir, {"phase": "distill", "round": -1, "epoch": 1,
                                  "config_hash": training_hash(spec),
                                  "model": build_model(spec, seed=5).state_dict()})
        spec = with_grouping(spec)
        spec = dataclasses.replace(spec, grouping=functools.partial(
            spec.grouping, num_cpus_per_worker=0, keep_workers=True),
            scene_map=None if side == "in_process" else functools.partial(
                spec.scene_map, log=lambda line: None))
        c, t = time.process_time(), time.perf_counter()
        info = pl.make_pseudo_labels(spec, 0, evaluate=False)
        rows[side] = {"step_cpu_s": round(time.process_time() - c, 2),
                      "step_wall_s": round(time.perf_counter() - t, 2),
                      "scenes_cpu_s": stage["cpu_s"], "scenes_wall_s": stage["wall_s"],
                      "n_superpoints": info["n_superpoints"]}
        lab = pl.load_pseudo_labels(run_dir, 0)[0]
        labels[side] = np.concatenate([lab[n] for n in names])
    a, b = rows["in_process"], rows["ray_tasks"]
    print(json.dumps({"scenes": len(names), "points_per_scene": args.points, **rows,
                      "labels_equal": bool(np.array_equal(labels["in_process"],
                                                          labels["ray_tasks"])),
                      "driver_scene_cpu_ratio": round(b["scenes_cpu_s"]
                                                      / max(a["scenes_cpu_s"], 1e-9), 3),
                      "driver_step_cpu_ratio": round(b["step_cpu_s"]
                                                     / max(a["step_cpu_s"], 1e-9), 3)}))


if __name__ == "__main__":
    main()
