"""DistributedGFTGrouper (rows on Ray workers) vs the single-process sparse GFTGrouper; prints
JSON lines (each run in its own child process, so peak RSS is its own; the parent holds no
features).

Workload: ``make_unit_mixture(n, 384, 20, noise=0.15)`` as ``benchmarks/grouper.py``, written
once as 16 ``.npy`` shards that the workers read memory-mapped (the single-process run loads
them into one array). Both paths: the ``"sparse"`` preset's parameters (10-NN, IVF on PCA-32
beyond 50,000 rows, ``n_patterns="auto"``: 100 patterns for 50 groups, amplitude weighting,
tol 1e-4, n_init 10). (Until 2026-12-18 the distributed grouper's own ``"auto"`` was 50
patterns, so the runs recorded before that compared 100 patterns in one process with 50 on
the workers.)

Cases (``--case``):

``compare``  (default ``--n 1000000 --workers 2``)
    single-process vs distributed in the same run: seconds (total and per stage), time ratio,
    driver peak RSS, every worker's peak RSS, ARI of each against the mixture and between them,
    recall@10 of the distributed kNN on a sample, cut-edge share, bytes sent per stage.
``single``  (``--n 1000000 --threads 2``)
    the single-process grouper alone (``compare``'s baseline): seconds per stage, peak RSS,
    the eigensolver's counts.
``distributed``  (``--n 500000,1000000 --workers 1,2``)
    the distributed grouper alone, one line per (n, workers): the scaling table and 1 vs 2
    workers.

Every distributed run also reports each worker's peak RSS per stage (``VmHWM`` read from
``/proc`` by a driver callback after each stage, then reset; the workers run on this machine)
and the object-store pages it has mapped at each stage's end (``RssShmem``: counted in its
RSS, they stay mapped after the objects are freed), and the eigensolver's largest wanted
residual after each restart cycle and how many wanted pairs had converged
(``eigensolver_residual_per_cycle``: ``[residual, converged]`` pairs). Each worker's heap
(``RssAnon``: RSS less the store pages and mapped files, as Ray's memory documentation
counts a worker) is sampled every 50 ms by a driver thread: its peak per stage
(``worker_heap_peak_gib_per_stage``) and, as an upper bound, the stage's ``VmHWM`` less the
store pages mapped when it began (``worker_heap_bound_gib_per_stage``).
``read_mib_per_stage``: the shard bytes the workers read (the load, and the re-read after
the eigensolver).
``control``  (default here ``--n 100000 --workers 2,4,8 --d 384``; ``--d``, ``--groups``)
    the driver's control-plane cost per eigensolver product at each worker count, one whole
    fit each, each in its own child process in one invocation: the driver's CPU seconds
    (``time.process_time`` over the eigensolver stage) and the Ray objects it created
    (remote-call results and puts, ``DistributedGFTGrouper.driver_objects_``) per product,
    the bytes the workers sent in the eigensolver (per product, and per product and row),
    the stage's and the fit's wall time, Lanczos steps and restarts, halo rows, peak RSS, ARI
    to the mixture, and whether the labels equal the first worker count's (``labels_equal_to
    _first``, ``ari_to_first``). The halo rows go actor to actor (``RayExecutor.route``), so
    both driver counts stay O(W) per exchange, and a whole Lanczos restart cycle (its
    reductions an allreduce among the actors) is one call per actor (``RayExecutor.run``).
    Workers reserve no CPU: on a small machine they are oversubscribed, so wall
    times grow with W there. ``--address`` joins a running cluster instead of a local
    instance of ``max(2, W)`` CPUs.
``fault``  (default here ``--n 200000 --workers 2``)
    recovery by stage: an undisturbed fit, then one fit per stage (kNN, eigensolver,
    K-means) with worker 1 SIGKILLed in it, each in its own child process: seconds in all,
    before and after the kill, against a restart from scratch (the seconds lost before the
    kill plus an undisturbed fit), the stage resumed after, the shard bytes read per stage
    (``restore``: a restored block's own rows; ``reread``: after the eigensolver) and beyond
    the undisturbed fit's, and whether the labels equal the undisturbed fit's.
``checkpoints``  (``--n 1000000 --workers 2``)
    where the blocks' checkpoints are kept: two fits of the same shards, each in its own
    child process, with ``checkpoint_dir=None`` (whole in the object store) and ``"auto"``
    (their arrays in files of the node's temporary folder, the default): every measure of
    ``distributed`` for each, the store pages mapped at the end, the disk-to-store ratios
    of seconds, peak RSS and heap, and whether the labels are equal.
``latency``
    Ray's cost per exchange: 200 dependent calls alternating between two one-CPU actors
    (each returns a float32 payload the next one takes), per payload size; milliseconds per
    hop (what a filter product of the distributed eigensolver pays on top of its compute).

Usage (runs above ~3 GiB under the machine's lock)::

    flock /work/bigmem.lock nice python benchmarks/distributed_grouper.py --case compare --n 1000000
    flock /work/bigmem.lock nice python benchmarks/distributed_grouper.py --case distributed \\
        --n 4000000,2000000,1000000,500000 --workers 2
    flock /work/bigmem.lock nice python benchmarks/distributed_grouper.py --case distributed \\
        --n 1000000 --workers 1
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

SHARDS = 16


def _peak_gib() -> float:
    from logosp.grouping.row_block import peak_rss_gib

    return round(peak_rss_gib(), 3)


def _make_data(n: int, seed: int, root: str) -> None:
    from logosp.grouping import make_unit_mixture

    X, y = make_unit_mixture(n, 384, 20, noise=0.15, random_state=seed)
    d = Path(root)
    d.mkdir(parents=True, exist_ok=True)
    for i, part in enumerate(np.array_split(np.arange(n), SHARDS)):
        tmp = d / f".s{i:02d}.npy"
        np.save(tmp, X[part[0]:part[-1] + 1])
        os.replace(tmp, d / f"s{i:02d}.npy")
    np.save(d / "y.npy", y)


def _paths(root: str) -> list[str]:
    return [str(Path(root) / f"s{i:02d}.npy") for i in range(SHARDS)]


def _single(root: str, threads: int) -> dict:
    import torch
    from sklearn.metrics import adjusted_rand_score

    from logosp.grouping import GFTGrouper

    torch.set_num_threads(threads)
    y = np.load(Path(root) / "y.npy")
    t0 = time.perf_counter()
    X = np.concatenate([np.load(p, mmap_mode="r") for p in _paths(root)])
    load_s = time.perf_counter() - t0
    est = GFTGrouper.from_preset("sparse", n_classes=20, n_groups=50, n_jobs=threads,
                                 keep_eigenvectors=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est.fit(X)
    secs = time.perf_counter() - t0
    np.save(Path(root) / "labels_single.npy", est.labels_)
    return {"method": "single_process_sparse", "threads": threads, "seconds": round(secs, 1),
            "load_s": round(load_s, 1), "peak_rss_gib": _peak_gib(),
            "ari": round(float(adjusted_rand_score(y, est.labels_)), 4),
            "n_components": est.n_graph_components_, "solver": est.solver_,
            "solver_info": {k: v for k, v in (est.solver_info_ or {}).items()
                            if isinstance(v, (int, float, str))},
            "stages_s": {k: round(v, 1) for k, v in est.timings_.items()}}


class _HeapSampler:
    """Each worker's private memory (``RssAnon`` from ``/proc``: what Ray's memory
    documentation calls the worker heap, RSS less the shared object-store pages and the
    mapped files), sampled every 50 ms by a thread of the driver while a fit runs; its peak
    per stage (:meth:`stage`, from the fit's callback at each stage's end), in GiB.

    A sample misses allocations that live less than 50 ms; ``VmHWM`` less the store pages
    mapped when the stage began bounds it from above (``worker_heap_bound_gib_per_stage``)."""

    def __init__(self, every: float = 0.05):
        import threading

        self.every = every
        self.peak: dict = {}
        self.per_stage: dict = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    @staticmethod
    def _actors() -> list[int]:
        # the block actors' processes by their Ray process title, so the sampling starts
        # before the fit's first callback names them
        pids = []
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    with open(f"/proc/{d}/cmdline", "rb") as f:
                        if b"_BlockActor" in f.read(200):
                            pids.append(int(d))
                except OSError:
                    continue
        return pids

    def _loop(self):
        pids, last = [], 0.0
        while not self._stop.wait(self.every):
            if time.monotonic() - last > 1.0:
                pids, last = self._actors(), time.monotonic()
            for pid in pids:
                try:
                    with open(f"/proc/{pid}/status") as f:
                        kib = next(int(ln.split()[1]) for ln in f if ln.startswith("RssAnon"))
                except (OSError, StopIteration):
                    continue
                with self._lock:
                    self.peak[pid] = max(self.peak.get(pid, 0), kib)

    def stage(self, name: str, pids) -> None:
        """The peaks since the last call, as stage ``name``'s, in the order of ``pids``."""
        with self._lock:
            self.per_stage[name] = [round(self.peak.get(p, 0) / 2**20, 3) for p in pids]
            self.peak = {}

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def _local_ray(num_cpus: int | None, address: str | None = None) -> None:
    """Ray for one benchmark child: ``address``'s cluster, else a local instance of
    ``num_cpus`` CPUs (its files under ``$RAY_TMPDIR``, default /tmp/ray-distgft), retried:
    a local node can time out starting on a busy machine."""
    import ray

    from logosp.distributed import init_ray

    os.environ.setdefault("RAY_TMPDIR", "/tmp/ray-distgft")
    os.environ.pop("RAY_ADDRESS", None)
    for attempt in range(3):
        try:
            init_ray(address, num_cpus=None if address else num_cpus)
            return
        except Exception:
            if attempt == 2 or address:
                raise
            ray.shutdown()
            time.sleep(10)


def _distributed(root: str, workers: int, recall_sample: int, solver: str = "chebyshev",
                 checkpoint_dir: str | None = "auto") -> dict:
    import ray
    from sklearn.metrics import adjusted_rand_score

    from logosp.distributed import DistributedGFTGrouper

    _local_ray(max(2, workers))
    y = np.load(Path(root) / "y.npy")
    per_stage: dict = {}
    residuals: list = []
    heap = _HeapSampler()

    def memory(stage, info):
        # the workers run on this machine: each stage's peak RSS from /proc (VmHWM, then
        # reset), and the object-store pages mapped at its end (RssShmem, counted in RSS)
        if stage == "eigensolver_iteration":
            # the largest residual of the wanted Ritz pairs after each restart cycle (every
            # attempt's, in order): how far the restart cap was from being needed
            residuals.append([float(f"{info['residual']:.3g}"), info.get("converged")])
            return
        heap.stage(stage, info.get("worker_pids", ()))
        row = []
        for pid in info.get("worker_pids", ()):
            try:
                st = {ln.split(":")[0]: int(ln.split()[1]) / 2**20
                      for ln in open(f"/proc/{pid}/status") if ln.startswith(("VmHWM",
                                                                              "RssShmem"))}
                with open(f"/proc/{pid}/clear_refs", "w") as f:
                    f.write("5")
            except OSError:
                return
            row.append([round(st.get("VmHWM", 0.0), 3), round(st.get("RssShmem", 0.0), 3)])
        per_stage[stage] = row

    t0 = time.perf_counter()
    est = DistributedGFTGrouper(n_classes=20, n_groups=50, gamma="auto", tol=1e-4,
                                solver=solver, num_workers=workers, recall_sample=recall_sample,
                                checkpoint_dir=checkpoint_dir, keep_workers=False,
                                callback=memory)
    with warnings.catch_warnings(), heap:
        warnings.simplefilter("ignore")
        est.fit(_paths(root))
    secs = time.perf_counter() - t0
    np.save(Path(root) / f"labels_dist{workers}.npy", est.labels_)
    np.save(Path(root) / f"labels_dist{workers}_{checkpoint_dir}.npy", est.labels_)
    # a stage's heap is at most its peak RSS less the store pages mapped when it began
    # (pages stay mapped once touched), the bound beside the sampled peak
    starts = [[0.0] * workers] + [[r[1] for r in v] for v in per_stage.values()][:-1]
    bound = {k: [round(r[0] - s0, 3) for r, s0 in zip(v, st)]
             for (k, v), st in zip(per_stage.items(), starts) if len(v) == len(st)}
    out = {"method": "distributed", "workers": workers, "solver": est.solver_,
           "checkpoint_dir": checkpoint_dir, "seconds": round(secs, 1),
           "seconds_without_recall_check": round(secs - est.timings_.get("knn_recall", 0.0), 1),
           "driver_peak_rss_gib": _peak_gib(),
           # the per-stage resets leave each worker's own VmHWM at its last stage's peak
           "worker_peak_rss_gib": ([max(r[i][0] for r in per_stage.values())
                                    for i in range(workers)] if per_stage else
                                   [round(s["peak_rss_gib"], 3) for s in est.worker_stats_]),
           "worker_peak_rss_gib_per_stage": {k: [r[0] for r in v] for k, v in per_stage.items()},
           "worker_store_pages_gib_per_stage": {k: [r[1] for r in v]
                                                for k, v in per_stage.items()},
           "worker_heap_peak_gib": [max((r[i] for r in heap.per_stage.values()
                                         if len(r) > i), default=0.0)
                                    for i in range(workers)],
           "worker_heap_peak_gib_per_stage": heap.per_stage,
           "worker_heap_bound_gib_per_stage": bound,
           "worker_rows": [s["rows"] for s in est.worker_stats_],
           "ari": round(float(adjusted_rand_score(y, est.labels_)), 4),
           "knn_method": est.knn_method_, "knn_recall_at_10_sample": est.knn_recall_,
           "cut_edge_share": round(est.cut_edge_share_, 4), "graph_nnz": est.graph_nnz_,
           "halo_rows": est.halo_rows_, "knn_rows_asked_elsewhere":
           est.knn_stats_["rows_asked_elsewhere"], "n_components": est.n_graph_components_,
           "eigensolver": est.eigensolver_, "eigensolver_residual_per_cycle": residuals,
           "lloyd_iterations": est.lloyd_iterations_,
           "sent_mib_per_stage": {k: round(sum(s["sent_bytes"].get(k, 0)
                                               for s in est.worker_stats_) / 2**20, 1)
                                  for k in est.worker_stats_[0]["sent_bytes"]},
           # the shards' rows the workers read (checked float32), per stage: the load, and
           # the re-read after the eigensolver
           "read_mib_per_stage": {k: round(sum(s.get("read_bytes", {}).get(k, 0)
                                               for s in est.worker_stats_) / 2**20, 1)
                                  for k in est.worker_stats_[0].get("read_bytes", {})},
           "stages_s": {k: round(v, 1) for k, v in est.timings_.items()}}
    ray.shutdown()
    return out


def _control(n: int, d: int, workers: int, seed: int, groups: int, address: str | None,
             out: str) -> dict:
    import ray
    from sklearn.metrics import adjusted_rand_score

    from logosp.distributed import DistributedGFTGrouper
    from logosp.grouping import make_unit_mixture

    _local_ray(max(2, workers), address)
    X, y = make_unit_mixture(n, d, 20, noise=0.15, random_state=seed)
    shards = [ray.put(p) for p in np.array_split(X, SHARDS)]
    del X
    marks: dict = {}

    def clock(stage, info):
        # the eigensolver stage alone: from the end of the one before to its own end
        if stage in ("affinity", "eigensolver"):
            marks[stage] = (time.process_time(), time.perf_counter())
            marks[f"{stage}_objects"] = dict(info["driver_objects"])

    # workers reserve no CPU: 8 of them share this machine's cores (oversubscribed)
    est = DistributedGFTGrouper(n_classes=20, n_groups=groups, gamma="auto", tol=1e-4,
                                num_workers=workers, num_cpus_per_worker=0, recall_sample=0,
                                keep_workers=False, callback=clock)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est.fit(shards)
    secs = time.perf_counter() - t0
    np.save(Path(out) / f"labels_control{workers}.npy", est.labels_)
    cpu = marks["eigensolver"][0] - marks["affinity"][0]
    wall = marks["eigensolver"][1] - marks["affinity"][1]
    eig = est.eigensolver_
    products = int(eig["products"])
    objects = marks["eigensolver_objects"].get("eigensolver", 0)
    sent = sum(s["sent_bytes"].get("eigensolver", 0) for s in est.worker_stats_)
    ray.shutdown()
    return {"workers": workers, "products": products,
            "lanczos_steps": eig.get("lanczos_steps"), "restarts": eig["iterations"],
            "driver_cpu_ms_per_product": round(cpu / products * 1e3, 3),
            "driver_objects_per_product": round(objects / products, 3),
            "eigensolver_kib_per_product": round(sent / products / 1024, 2),
            "eigensolver_bytes_per_product_per_row": round(sent / products / n, 3),
            "eigensolver_wall_s": round(wall, 1), "driver_cpu_s": round(cpu, 2),
            "eigensolver_sent_mib": round(sent / 2**20, 1), "halo_rows": est.halo_rows_,
            "fit_s": round(secs, 1),
            "ari_to_mixture": round(float(adjusted_rand_score(y, est.labels_)), 4),
            "worker_rows": [s["rows"] for s in est.worker_stats_],
            "worker_peak_rss_gib": [round(s["peak_rss_gib"], 3) for s in est.worker_stats_],
            "driver_peak_rss_gib": _peak_gib(),
            "driver_objects_per_stage": dict(est.driver_objects_),
            "stages_s": {k: round(v, 1) for k, v in est.timings_.items()}}


#: ``--case fault``: the stage a worker is killed in, the callback that marks it (the end
#: of the stage before, or of the eigensolver's first restart cycle) and the stage the fit
#: should resume after, as ``tests/test_distributed_gft.py``'s fault tests.
_FAULTS = {"knn": ("placement", "placement"),
           "eigensolver": ("eigensolver_iteration", "affinity"),
           "kmeans": ("kmeans_patterns", "eigensolver")}


def _fault(root: str, workers: int, stage: str | None, recall_sample: int) -> dict:
    """One fit of the shards in ``root``; with ``stage``, worker 1 SIGKILLed in it (at
    :data:`_FAULTS`' marker) and the fit resumed: seconds in all and from the kill on, the
    shard bytes read per stage (the load, the restored blocks' own rows, the re-read), the
    stage resumed after."""
    import signal

    import ray

    from logosp.distributed import DistributedGFTGrouper

    _local_ray(max(2, workers))
    at = _FAULTS[stage][0] if stage else None
    killed: list = []

    def cb(name, info):
        if name == at and not killed:
            killed.append(time.perf_counter())
            os.kill(info["worker_pids"][1], signal.SIGKILL)

    est = DistributedGFTGrouper(n_classes=20, n_groups=50, gamma="auto", tol=1e-4,
                                num_workers=workers, recall_sample=recall_sample,
                                keep_workers=False, callback=cb)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est.fit(_paths(root))
    secs = time.perf_counter() - t0
    np.save(Path(root) / f"labels_fault_{stage}.npy", est.labels_)
    read: dict = {}
    for s in est.worker_stats_:
        for k, v in s.get("read_bytes", {}).items():
            read[k] = read.get(k, 0) + v
    ray.shutdown()
    return {"killed_in": stage, "seconds": round(secs, 1),
            "seconds_to_kill": round(killed[0] - t0, 1) if killed else None,
            "seconds_after_kill": round(time.perf_counter() - killed[0], 1) if killed else None,
            "attempts": est.fit_attempts_, "resumed_from": est.resumed_from_,
            "read_mib_per_stage": {k: round(v / 2**20, 1) for k, v in read.items()},
            "read_mib": round(sum(read.values()) / 2**20, 1),
            "stages_s": {k: round(v, 1) for k, v in est.timings_.items()}}


def _child(fn, *args):
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        out = pool.apply(fn, args)
    print(json.dumps({"part": fn.__name__.strip("_"), **out}), file=sys.stderr, flush=True)
    return out


def _data_dir(base: str, n: int, seed: int) -> str:
    root = str(Path(base) / f"mixture_{n}_{seed}")
    if not (Path(root) / "y.npy").exists():
        _child(_make_data_report, n, seed, root)
    return root


def _make_data_report(n, seed, root):
    t = time.perf_counter()
    _make_data(n, seed, root)
    return {"n": n, "seconds": round(time.perf_counter() - t, 1), "peak_rss_gib": _peak_gib()}


def _latency() -> dict:
    import ray

    _local_ray(2)

    @ray.remote(num_cpus=1)
    class Hop:
        def f(self, x, size):
            return np.zeros(size, dtype=np.float32)

    a, b = Hop.remote(), Hop.remote()
    ray.get([a.f.remote(None, 1), b.f.remote(None, 1)])
    out = {}
    for size in (1_000, 20_000, 50_000, 250_000):
        t = time.perf_counter()
        x = None
        for i in range(200):
            x = (a if i % 2 else b).f.remote(x, size)
        ray.get(x)
        out[f"{size * 4 // 1024}_kib_ms_per_hop"] = round(
            (time.perf_counter() - t) / 200 * 1e3, 2)
    ray.shutdown()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", default="compare",
                   choices=["compare", "single", "distributed", "control", "latency",
                            "fault", "checkpoints"])
    p.add_argument("--n", default="1000000", help="rows; a comma list for --case distributed")
    p.add_argument("--workers", default="2", help="Ray workers; a comma list for distributed")
    p.add_argument("--threads", type=int, default=2, help="single-process threads")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--recall-sample", type=int, default=500,
                   help="DistributedGFTGrouper's recall_sample (its default; 1000 before "
                        "2026-12-25's tenth session)")
    p.add_argument("--solver", default="chebyshev", choices=["chebyshev", "subspace"],
                   help="the distributed grouper's eigensolver")
    p.add_argument("--d", type=int, default=384, help="--case control: features per row")
    p.add_argument("--groups", type=int, default=50,
                   help="--case control: n_groups (2 patterns each), the same for every W")
    p.add_argument("--address", default=None,
                   help="--case control: a running Ray cluster to join (default: a local "
                   "instance of max(2, W) CPUs per run)")
    p.add_argument("--data", default=str(Path(tempfile.gettempdir()) / "distgft-bench"),
                   help="where the shards are written (kept for reruns)")
    a = p.parse_args(argv)
    if a.case == "latency":
        print(json.dumps({"case": "latency", **_child(_latency)}), flush=True)
        return 0
    if a.case == "control":
        from sklearn.metrics import adjusted_rand_score

        n = 100_000 if a.n == p.get_default("n") else int(a.n)
        ws = [2, 4, 8] if a.workers == p.get_default("workers") else [
            int(x) for x in a.workers.split(",")]
        out = Path(a.data) / f"control_{n}_{a.d}_{a.seed}"
        out.mkdir(parents=True, exist_ok=True)
        rows = [_child(_control, n, a.d, w, a.seed, a.groups, a.address, str(out)) for w in ws]
        base = rows[0]
        first = np.load(out / f"labels_control{ws[0]}.npy")
        for w, r in zip(ws, rows):
            lab = np.load(out / f"labels_control{w}.npy")
            r["ari_to_first"] = round(float(adjusted_rand_score(first, lab)), 6)
            r["labels_equal_to_first"] = bool(np.array_equal(first, lab))
        print(json.dumps({"case": "control", "n": n, "d": a.d, "n_groups": a.groups,
                          "runs": rows, "driver_cpu_per_product_ratio_to_first": [
                              round(r["driver_cpu_ms_per_product"]
                                    / base["driver_cpu_ms_per_product"], 3) for r in rows],
                          "driver_objects_per_product_ratio_to_first": [
                              round(r["driver_objects_per_product"]
                                    / base["driver_objects_per_product"], 3) for r in rows]}),
              flush=True)
        return 0
    if a.case == "fault":
        n = 200_000 if a.n == p.get_default("n") else int(a.n)
        root = _data_dir(a.data, n, a.seed)
        w = int(a.workers.split(",")[0])
        base = _child(_fault, root, w, None, a.recall_sample)
        first = np.load(Path(root) / "labels_fault_None.npy")
        runs = []
        for stage in _FAULTS:
            r = _child(_fault, root, w, stage, a.recall_sample)
            r["labels_equal_to_undisturbed"] = bool(np.array_equal(
                first, np.load(Path(root) / f"labels_fault_{stage}.npy")))
            # what starting over would have cost: the time lost before the kill, then a
            # whole fit
            r["restart_from_scratch_s"] = round(r["seconds_to_kill"] + base["seconds"], 1)
            r["ratio_to_restart_from_scratch"] = round(
                r["seconds"] / r["restart_from_scratch_s"], 3)
            r["extra_read_mib"] = round(r["read_mib"] - base["read_mib"], 1)
            runs.append(r)
        print(json.dumps({"case": "fault", "n": n, "workers": w, "undisturbed": base,
                          "runs": runs}), flush=True)
        return 0
    if a.case == "checkpoints":
        # the blocks' checkpoints in the object store, then on the node's disk (the
        # default), on the same shards: the workers' RSS, store pages, heap and time
        n = int(a.n)
        root = _data_dir(a.data, n, a.seed)
        w = int(a.workers.split(",")[0])
        runs = [_child(_distributed, root, w, a.recall_sample, a.solver, where)
                for where in (None, "auto")]
        same = np.array_equal(*(np.load(Path(root) / f"labels_dist{w}_{where}.npy")
                                for where in (None, "auto")))
        keys = ("seconds", "worker_peak_rss_gib", "worker_heap_peak_gib")
        print(json.dumps({"case": "checkpoints", "n": n, "workers": w,
                          "object_store": runs[0], "disk": runs[1],
                          "labels_equal": bool(same),
                          "store_pages_at_end_gib": [
                              list(r["worker_store_pages_gib_per_stage"].values())[-1]
                              for r in runs],
                          **{f"{k}_disk_to_store": [round(d / o, 3) for d, o in zip(
                              np.atleast_1d(runs[1][k]), np.atleast_1d(runs[0][k]))]
                             for k in keys}}), flush=True)
        return 0
    ns = [int(x) for x in a.n.split(",")]
    ws = [int(x) for x in a.workers.split(",")]
    from sklearn.metrics import adjusted_rand_score

    for n in ns:
        root = _data_dir(a.data, n, a.seed)
        if a.case == "compare":
            base = _child(_single, root, a.threads)
            cand = _child(_distributed, root, ws[0], a.recall_sample, a.solver)
            ls = np.load(Path(root) / "labels_single.npy")
            ld = np.load(Path(root) / f"labels_dist{ws[0]}.npy")
            print(json.dumps({
                "case": "compare", "n": n, "baseline": base, "candidate": cand,
                "time_ratio": round(cand["seconds"] / base["seconds"], 3),
                "time_ratio_without_recall_check": round(
                    cand["seconds_without_recall_check"] / base["seconds"], 3),
                "ari_between": round(float(adjusted_rand_score(ls, ld)), 4)}), flush=True)
        elif a.case == "single":
            print(json.dumps({"case": "single", "n": n, **_child(_single, root, a.threads)}),
                  flush=True)
        else:
            for w in ws:
                out = _child(_distributed, root, w, a.recall_sample, a.solver)
                print(json.dumps({"case": "distributed", "n": n, **out}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
