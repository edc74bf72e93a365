"""Warm starts across the segmentation rounds, on the demo's rooms: each round's pseudo-labels
made cold and warm-started from the previous round's patterns (``grouper.warm_start``); prints
one JSON line with the eigensolver's seconds, sparse products and Lanczos steps per round.

The demo store is built without training (``run_demo(train=False)``: rooms, projected
features, superpoints), and every round groups the projected features pooled over that
round's grown superpoints (``distill=False``: the grouping the rounds do, without a trained
network in between, so that both runs see the same features). Rounds after the first are
where a warm start can help.

Usage::

    python benchmarks/warm_rounds.py                    # the demo-paper preset's rounds
    python benchmarks/warm_rounds.py --scenes 40 --set grouper.n_patterns=50
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=20, help="demo rooms (the demo's 20)")
    p.add_argument("--preset", default="demo-paper")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. grouper.n_patterns=50")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)

    import torch
    from sklearn.metrics import adjusted_rand_score
    from threadpoolctl import threadpool_limits

    from logosp.config import apply_overrides, get_preset
    from logosp.pipeline.demo import run_demo
    from logosp.training.pseudo_labels import load_pseudo_labels, make_pseudo_labels
    from logosp.training.schedule import round_schedule
    from logosp.training.spec import TrainSpec

    torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        run_demo(tmp / "demo", n_scenes=a.scenes, train=False, verbose=False)
        build_s = time.perf_counter() - t0
        store = tmp / "demo" / "store"
        from logosp.data.store import SceneStore

        names = tuple(n for n in SceneStore(store, create=False).names()
                      if n.startswith("room_"))[:a.scenes]
        rows, runs = [], {}
        for mode in ("cold", "warm"):
            cfg = apply_overrides(get_preset(a.preset),
                                  [*a.set, f"grouper.warm_start={'true' if mode == 'warm' else 'false'}"])
            runs[mode] = TrainSpec(cfg=cfg, store=str(store), names=names,
                                   run_dir=str(tmp / mode), grouper="sparse", distill=False)
        n_rounds = len(round_schedule(runs["cold"].cfg))
        for r in range(n_rounds):
            row = {"round": r}
            for mode, spec in runs.items():
                with warnings.catch_warnings(), threadpool_limits(a.threads):
                    warnings.simplefilter("ignore")
                    t = time.perf_counter()
                    info = make_pseudo_labels(spec, r, evaluate=False)
                    row[f"{mode}_s"] = round(time.perf_counter() - t, 3)
                g = info["grouping"]
                row["n_superpoints"] = info["n_superpoints"]
                row[f"{mode}_eigensolver_s"] = g["timings"].get("eigensolver")
                row[f"{mode}_solver"] = g.get("solver")
                row[f"{mode}_products"] = g.get("n_iter")
                row[f"{mode}_lanczos_steps"] = (g.get("solver_info") or {}).get("lanczos_steps")
                row[f"{mode}_warm"] = bool(g.get("warm_start"))
            lab = {m: np.concatenate([load_pseudo_labels(s.run_dir, r)[0][n] for n in names])
                   for m, s in runs.items()}
            keep = lab["cold"] >= 0
            row["ari_cold_vs_warm"] = round(float(adjusted_rand_score(lab["cold"][keep],
                                                                      lab["warm"][keep])), 4)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    later = rows[1:]
    out = {"case": "warm_rounds", "scenes": a.scenes, "preset": a.preset, "set": a.set,
           "store_build_s": round(build_s, 1), "rounds": rows,
           "eigensolver_s_cold_rounds_1+": round(sum(r["cold_eigensolver_s"] or 0 for r in later), 3),
           "eigensolver_s_warm_rounds_1+": round(sum(r["warm_eigensolver_s"] or 0 for r in later), 3),
           "products_cold_rounds_1+": sum(r["cold_products"] or 0 for r in later),
           "products_warm_rounds_1+": sum(r["warm_products"] or 0 for r in later)}
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
