"""Where ``--grouper auto`` switches to the distributed grouper: the pipeline's in-process
sparse grouping vs its distributed grouping on 2 Ray workers, at a few sizes, in one run;
prints one JSON line per size and a summary line with the fitted costs and the crossover.

Both sides are what a segmentation round runs, with the ``scannet-paper`` preset's grouper
settings (20 classes, 50 pattern groups, 10-NN, ``n_patterns`` by the sparse rule):
``group_superpoints("sparse", X, g)`` (``--grouper sparse``, this process's threads) and
``make_distributed_grouper(g, n, num_workers=2, keep_workers=False)`` (``--grouper
distributed``: the actors are started and ended in the timed call, as each round does), the
rows given as 16 blocks. Workload: ``make_unit_mixture(n, 384, 20, noise=0.15)`` (the
grouper benchmarks' mixture). Each fit runs in its own child process; the distributed one
on a private local Ray instance (``RAY_TMPDIR``, not the machine's shared head) with 2 CPUs.

The crossover (``summary``): the distributed time fitted as ``a + b n`` (a: actor start,
Ray round trips, the driver's reductions; b: per-row work on 2 workers sharing this machine's
cores), the single process's as ``c n^p``. On this machine both run on the same cores, so
``crossover_one_machine`` is where ``a + b n <= c n^p``; ``crossover_two_nodes`` is where
``a + b n / 2 <= c n^p``, the same 2 workers each on a node with this machine's cores (their
per-row work halved, the fixed costs not). ``logosp.pipeline.train.AUTO_DISTRIBUTED_ROWS``
is set from the latter (``benchmarks/README.md``, "--grouper auto").

Usage::

    nice python benchmarks/grouper_auto.py --n 10000,30000,100000,200000
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
import warnings

import numpy as np

BLOCKS = 16


def _data(n: int, seed: int):
    from logosp.grouping import make_unit_mixture

    return make_unit_mixture(n, 384, 20, noise=0.15, random_state=seed)


def _grouper_settings():
    from logosp.config import get_preset

    return get_preset("scannet-paper").grouper


def _single(n: int, seed: int) -> dict:
    from logosp.grouping import group_superpoints

    X, _ = _data(n, seed)
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        labels, _, info = group_superpoints("sparse", X, _grouper_settings())
    return {"seconds": round(time.perf_counter() - t, 2), "labels": labels.tolist(),
            "n_patterns": info["n_patterns"]}


def _distributed(n: int, seed: int, workers: int) -> dict:
    import ray

    from logosp.distributed import init_ray, make_distributed_grouper

    os.environ.setdefault("RAY_TMPDIR", "/tmp/ray-grouper-auto")
    os.environ.pop("RAY_ADDRESS", None)
    init_ray(num_cpus=2)
    X, _ = _data(n, seed)
    blocks = np.array_split(X, BLOCKS)
    del X
    t = time.perf_counter()
    est = make_distributed_grouper(_grouper_settings(), n, num_workers=workers,
                                   keep_workers=False, recall_sample=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        labels = est.fit_predict(blocks)
    secs = time.perf_counter() - t
    ray.shutdown()
    return {"seconds": round(secs, 2), "labels": np.asarray(labels).tolist(),
            "n_patterns": int(est.n_patterns_),
            "start_workers_s": round(est.timings_["start_workers"], 2),
            "worker_peak_rss_gib": [round(s["peak_rss_gib"], 3) for s in est.worker_stats_]}


def _child(fn, *args) -> dict:
    with mp.get_context("spawn").Pool(1) as pool:
        return pool.apply(fn, args)


def _crossover(f, hi: float = 1e9):
    """Smallest n (on a log grid from 1,000 to ``hi``) where ``f(n) <= 0``, or None."""
    for n in np.geomspace(1e3, hi, 2000):
        if f(n) <= 0:
            return int(round(n, -3))
    return None


def main(argv=None) -> int:
    from sklearn.metrics import adjusted_rand_score

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", default="10000,30000,100000,200000", help="rows, a comma list")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    ns = [int(x) for x in a.n.split(",")]
    rows = []
    for n in ns:
        single = _child(_single, n, a.seed)
        dist = _child(_distributed, n, a.seed, a.workers)
        ari = adjusted_rand_score(single.pop("labels"), dist.pop("labels"))
        row = {"n": n, "single_s": single["seconds"], "distributed_s": dist["seconds"],
               "ratio_distributed_to_single": round(dist["seconds"] / single["seconds"], 3),
               "ari_between": round(float(ari), 4), "n_patterns": single["n_patterns"],
               "distributed": dist}
        rows.append(row)
        print(json.dumps(row), flush=True)
    n_arr = np.array([r["n"] for r in rows], float)
    td = np.array([r["distributed_s"] for r in rows])
    ts = np.array([r["single_s"] for r in rows])
    b, a0 = np.polyfit(n_arr, td, 1)
    p_exp, log_c = np.polyfit(np.log(n_arr), np.log(ts), 1)
    c = float(np.exp(log_c))
    summary = {
        "summary": True, "sizes": ns,
        "ratios": [r["ratio_distributed_to_single"] for r in rows],
        "distributed_fit_s": {"a": round(float(a0), 3), "b_per_1e6_rows": round(b * 1e6, 2)},
        "single_fit_s": {"c": c, "p": round(float(p_exp), 3)},
        "crossover_one_machine": _crossover(lambda n: a0 + b * n - c * n ** p_exp),
        "crossover_two_nodes": _crossover(lambda n: a0 + b * n / 2 - c * n ** p_exp)}
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
