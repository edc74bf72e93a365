"""Benchmarks of the GFT grouper; prints one JSON line per case (baseline and candidate of a
comparison measured in the same run, each in its own child process so that peak RSS is its own).

Workload: ``make_unit_mixture(n, 384, 20, noise=0.15)`` (20 random unit centres plus Gaussian
noise 0.15 per dimension, renormalised), quality = ARI against the mixture labels.

Cases (``--case``):

``dense_vs_sparse``  (default ``--n 10000``)
    dense exact path (float64 eigh) vs the ``"sparse"`` preset: seconds, peak RSS, ARI, ratio.
``vs_sklearn``  (default ``--n 100000``)
    the ``"sparse"`` preset vs ``sklearn.cluster.SpectralClustering(affinity=
    "nearest_neighbors", n_neighbors=10, eigen_solver="amg")``.
``knn``  (default ``--n 100000``)
    exact (torch matmul) vs the automatic approximate search (IVF on PCA-32, re-ranked):
    seconds, recall@10, and ARI of the grouper run on each graph.
``compare``  (default ``--n 10000``)
    the ``"sparse"`` preset with the ``--base`` overrides (baseline) vs with the ``--set``
    overrides (candidate), e.g. ``--base pattern_weighting=mean --set
    pattern_weighting=amplitude``: seconds, per-stage seconds, ARI, ratio.
``knn_backends``  (default ``--n 50000``)
    exact searches (torch matmul + topk vs faiss ``IndexFlatL2``) and IVF on PCA-32 vs PCA-64
    copies (re-ranked in full dimension): seconds, recall@10 against the exact lists, and the
    share of neighbours in the row's own mixture component.
``accuracy``  (default ``--n 10000``)
    the accuracy contract of a candidate (the ``"sparse"`` preset with the ``--set``
    overrides: by default the preset itself, the Chebyshev-filtered solver) against the
    path before issue 19 (float64 ARPACK, tol 1e-4) and against float64 ARPACK at tol 1e-6: largest principal angle between the pattern subspaces (all patterns, and the
    between-class ones: the first ``n_classes - 1``), ARI of the labels against the current
    path's, relative change of ``captured_energy_``, seconds of each.
``warm_start``  (default ``--n 20000``, ``--rounds 4``)
    successive rounds' features (the mixture drifting: each round adds Gaussian noise of
    ``--drift`` per dimension and renormalises): round 0 fitted cold, every later round
    cold and warm-started from the previous round's ``eigenvectors_`` (the preset's solver,
    chebyshev, or the ``--set`` one, e.g. ``--set solver=block_lanczos``). Per round and
    mode: fit and eigensolver seconds, solver, products (``n_iter_``), the filter's cutoff,
    degree, attempts and Lanczos steps, ARI against the mixture; ARI cold vs warm; totals
    over the warm rounds and ``warm_over_cold`` (eigensolver seconds, warm / cold).
``scale``  (default ``--n 1000000``)
    the ``"sparse"`` preset: seconds per stage, peak RSS, ARI, recall@10 of its kNN on 2,000
    sampled rows against exact search.

Usage::

    nice python benchmarks/grouper.py --case dense_vs_sparse --n 10000
    nice python benchmarks/grouper.py --case scale --n 1000000 --threads 2
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import sys
import time
import warnings

import numpy as np


def _rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB (Linux)


def _data(n, seed):
    from logosp.grouping import make_unit_mixture

    return make_unit_mixture(n, 384, 20, noise=0.15, random_state=seed)


def _grouper(method, n, seed, threads, overrides):
    import torch
    from sklearn.metrics import adjusted_rand_score

    from logosp.grouping import GFTGrouper

    torch.set_num_threads(threads)
    X, y = _data(n, seed)
    t0 = time.perf_counter()
    overrides = {"n_jobs": threads, **overrides}
    if method == "dense":
        est = GFTGrouper(n_classes=20, n_groups=50, gamma="auto", dtype="float64",
                         n_jobs=threads)
    elif method == "dense_authors_code":
        est = GFTGrouper.from_preset("authors_code", n_classes=20, n_groups=50, n_jobs=threads)
    else:
        if overrides.get("verbose"):
            import logging

            logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                                format="%(asctime)s %(message)s")
        est = GFTGrouper.from_preset("sparse", n_classes=20, n_groups=50, **overrides)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est.fit(X)
    secs = time.perf_counter() - t0
    overrides = dict(overrides)
    out = {"method": method, "seconds": round(secs, 2), "peak_rss_gib": round(_rss_gib(), 3),
           "ari": round(float(adjusted_rand_score(y, est.labels_)), 4),
           "n_patterns": est.n_patterns_, "captured_energy": round(est.captured_energy_, 4),
           "solver": est.solver_, "n_iter": int(est.n_iter_),
           "solver_info": est.solver_info_,
           "stages_s": {k: round(v, 2) for k, v in est.timings_.items()}}
    return out


def _sklearn_spectral(n, seed, threads, solver):
    import torch
    from sklearn.cluster import SpectralClustering
    from sklearn.metrics import adjusted_rand_score
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(threads)
    X, y = _data(n, seed)
    t0 = time.perf_counter()
    with warnings.catch_warnings(), threadpool_limits(threads):
        warnings.simplefilter("ignore")
        lab = SpectralClustering(n_clusters=20, affinity="nearest_neighbors", n_neighbors=10,
                                 eigen_solver=solver, random_state=0, n_jobs=threads,
                                 assign_labels="kmeans").fit_predict(X)
    return {"method": f"sklearn_spectral_{solver}", "seconds": round(time.perf_counter() - t0, 2),
            "peak_rss_gib": round(_rss_gib(), 3),
            "ari": round(float(adjusted_rand_score(y, lab)), 4)}


def _knn_case(n, seed, threads):
    import torch
    from sklearn.metrics import adjusted_rand_score

    from logosp.grouping import GFTGrouper, knn_recall, knn_search

    torch.set_num_threads(threads)
    X, y = _data(n, seed)
    res = {}
    lists, labels = {}, {}
    for name, kw in (("exact", dict(index="exact", reduce_dim=None)),
                     ("approx", dict(index="ivf", reduce_dim="auto"))):
        t0 = time.perf_counter()
        lists[name] = knn_search(X, 10, **kw)[0]
        res[f"{name}_knn_s"] = round(time.perf_counter() - t0, 2)
        res[f"{name}_same_cluster"] = round(float((y[lists[name]] == y[:, None]).mean()), 4)

        def fixed(_X, k, _l=lists[name], **_):
            return _l, np.linalg.norm(_X[_l] - _X[:, None, :], axis=2).astype(np.float32)

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            est = GFTGrouper.from_preset("sparse", knn_search=fixed).fit(X)
        labels[name] = est.labels_
        res[f"{name}_ari"] = round(float(adjusted_rand_score(y, est.labels_)), 4)
    res["recall_at_10"] = round(knn_recall(lists["approx"], lists["exact"]), 4)
    res["ari_exact_vs_approx_labels"] = round(
        float(adjusted_rand_score(labels["exact"], labels["approx"])), 4)
    return res


def _knn_backends(n, seed, threads):
    import torch

    from logosp.grouping import knn_recall, knn_search

    torch.set_num_threads(threads)
    X, y = _data(n, seed)
    res, lists = {}, {}
    for name, kw in (("exact_torch", dict(index="exact", reduce_dim=None)),
                     ("exact_faiss_flat", dict(index="flat", reduce_dim=None)),
                     ("ivf_pca32", dict(index="ivf", reduce_dim=32)),
                     ("ivf_pca64", dict(index="ivf", reduce_dim=64))):
        t0 = time.perf_counter()
        lists[name] = knn_search(X, 10, **kw)[0]
        res[f"{name}_s"] = round(time.perf_counter() - t0, 2)
        res[f"{name}_same_cluster"] = round(float((y[lists[name]] == y[:, None]).mean()), 5)
        res[f"{name}_recall_at_10"] = round(knn_recall(lists[name], lists["exact_torch"]), 4)
    res["ratio_flat_over_torch"] = round(res["exact_faiss_flat_s"] / res["exact_torch_s"], 2)
    res["ratio_pca64_over_pca32"] = round(res["ivf_pca64_s"] / res["ivf_pca32_s"], 2)
    return res


def _angle_deg(U, W) -> float:
    """Largest principal angle (degrees) between the column spans of U and W."""
    s = np.linalg.svd(U.T.astype(np.float64) @ W.astype(np.float64), compute_uv=False)
    return float(np.degrees(np.arccos(np.clip(s.min(), -1.0, 1.0))))


def _accuracy(n, seed, threads, overrides):
    import torch
    from sklearn.metrics import adjusted_rand_score

    from logosp.grouping import GFTGrouper

    torch.set_num_threads(threads)
    X, y = _data(n, seed)
    fits, secs = {}, {}
    # "current": the preset as it was before issue 19 (float64 ARPACK, tol 1e-4);
    # "candidate": the preset as it is (the Chebyshev filter) with the --set overrides.
    for name, kw in (("reference_arpack_tol1e-6",
                      dict(solver="arpack", tol=1e-6, matvec_dtype="float64")),
                     ("current", dict(solver="arpack", matvec_dtype="float64")),
                     ("candidate", overrides)):
        est = GFTGrouper.from_preset("sparse", n_classes=20, n_groups=50, n_jobs=threads, **kw)
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fits[name] = est.fit(X)
        secs[name] = round(time.perf_counter() - t0, 2)
    ref, cur, cand = fits["reference_arpack_tol1e-6"], fits["current"], fits["candidate"]
    k = 19  # between-class patterns of the 20-class mixture
    out = {"seconds": secs, "candidate_set": overrides, "solver": cand.solver_,
           "solver_info": cand.solver_info_,
           "eigensolver_s": {k_: round(f.timings_["eigensolver"], 2) for k_, f in fits.items()},
           "n_iter": {k_: int(f.n_iter_) for k_, f in fits.items()}}
    for name, f in (("current", cur), ("candidate", cand)):
        out[f"{name}_angle_deg_all"] = round(_angle_deg(ref.eigenvectors_, f.eigenvectors_), 4)
        out[f"{name}_angle_deg_first{k}"] = round(
            _angle_deg(ref.eigenvectors_[:, :k], f.eigenvectors_[:, :k]), 6)
        out[f"{name}_max_eigenvalue_diff"] = float(
            np.abs(ref.eigenvalues_ - f.eigenvalues_).max())
        out[f"{name}_ari_truth"] = round(float(adjusted_rand_score(y, f.labels_)), 4)
    out["ari_candidate_vs_current"] = round(float(adjusted_rand_score(cur.labels_, cand.labels_)), 4)
    out["captured_energy"] = {k_: round(f.captured_energy_, 5) for k_, f in fits.items()}
    out["captured_energy_rel_change"] = round(
        abs(cand.captured_energy_ - cur.captured_energy_) / cur.captured_energy_, 5)
    return out


def _warm_start(n, seed, threads, overrides, rounds, drift):
    import torch
    from sklearn.metrics import adjusted_rand_score

    from logosp.grouping import GFTGrouper

    torch.set_num_threads(threads)
    X, y = _data(n, seed)
    rng = np.random.default_rng(seed + 1)
    kw = {"n_jobs": threads, **overrides}
    prev, per_round = None, []
    for r in range(rounds):
        if r:
            X = X + drift * rng.standard_normal(X.shape).astype(X.dtype)
            X /= np.linalg.norm(X, axis=1, keepdims=True)
        row = {"round": r}
        for mode in ("cold", "warm") if r else ("cold",):
            est = GFTGrouper.from_preset("sparse", n_classes=20, n_groups=50, **kw)
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                est.fit(X, init_eigenvectors=prev if mode == "warm" else None)
            row[f"{mode}_fit_s"] = round(time.perf_counter() - t0, 2)
            row[f"{mode}_eigensolver_s"] = round(est.timings_["eigensolver"], 2)
            row[f"{mode}_solver"] = est.solver_
            row[f"{mode}_n_iter"] = int(est.n_iter_)
            for key in ("cutoff", "degree", "attempts", "lanczos_steps"):
                if est.solver_info_ and key in est.solver_info_:
                    v = est.solver_info_[key]
                    row[f"{mode}_{key}"] = round(float(v), 5) if key == "cutoff" else int(v)
            row[f"{mode}_ari_truth"] = round(float(adjusted_rand_score(y, est.labels_)), 4)
            if mode == "cold":
                cold = est
            else:
                row["ari_cold_vs_warm"] = round(float(adjusted_rand_score(cold.labels_,
                                                                          est.labels_)), 4)
                row["captured_energy_rel_change"] = round(
                    abs(est.captured_energy_ - cold.captured_energy_) / cold.captured_energy_, 5)
        # the next round starts from this round's patterns (those of the cold fit in round
        # 0, then the warm fit's, as grouper.warm_start carries them)
        prev = est.eigenvectors_
        per_round.append(row)
    warm = per_round[1:]
    out = {"rounds": per_round, "drift": drift, "set": kw}
    for mode in ("cold", "warm"):
        out[f"mean_iter_{mode}"] = round(float(np.mean([r_[f"{mode}_n_iter"] for r_ in warm])), 2)
        out[f"eigensolver_s_{mode}"] = round(sum(r_[f"{mode}_eigensolver_s"] for r_ in warm), 2)
        out[f"fit_s_{mode}"] = round(sum(r_[f"{mode}_fit_s"] for r_ in warm), 2)
        if all(f"{mode}_lanczos_steps" in r_ for r_ in warm):
            out[f"lanczos_steps_{mode}"] = sum(r_[f"{mode}_lanczos_steps"] for r_ in warm)
    out["warm_over_cold"] = round(out["eigensolver_s_warm"]
                                  / max(out["eigensolver_s_cold"], 1e-9), 3)
    out["min_ari_cold_vs_warm"] = min(r_["ari_cold_vs_warm"] for r_ in warm)
    return out


def _scale(n, seed, threads, overrides):
    import torch

    from logosp.grouping import build_knn_index, knn_recall, knn_search

    rows = np.sort(np.random.default_rng(0).choice(n, 2000, replace=False))
    seen = {}

    def recording_search(F, k, **kw):
        # the preset's own search; keeps the sample rows' lists (not the index, which the fit
        # itself does not keep) to measure recall afterwards
        kw.pop("verbose", None)
        idx = build_knn_index(F, k, **kw)
        ind, dist = knn_search(idx, verbose=bool(overrides.get("verbose")))
        seen["approx"], seen["F"] = ind[rows], F
        seen["method"], seen["reduce_dim"] = idx.method, idx.reduce_dim
        return ind, dist

    out = _grouper("sparse", n, seed, threads, {**overrides, "knn_search": recording_search})
    # Peak RSS of data + fit, apart from the recall check's own exact scores.
    out["fit_peak_rss_gib"] = out.pop("peak_rss_gib")
    F, approx = seen["F"], seen["approx"]
    exact = []
    with torch.no_grad():
        Ft = torch.from_numpy(F)
        for s in range(0, rows.size, 25):  # 25 x n float32 scores at a time
            r = torch.from_numpy(rows[s:s + 25])
            sims = Ft[r] @ Ft.T
            sims[torch.arange(r.numel()), r] = -np.inf
            exact.append(torch.topk(sims, 10, dim=1).indices.numpy())
    out["recall_at_10_sample"] = round(knn_recall(approx, np.concatenate(exact)), 4)
    out["knn_method"] = seen["method"]
    out["reduce_dim"] = seen["reduce_dim"]
    out["process_peak_rss_gib"] = round(_rss_gib(), 3)
    return out


def _child(fn, *args):
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        out = pool.apply(fn, args)
    # each finished run is printed at once, so a long comparison cut short still reports
    print(json.dumps({"part": fn.__name__.strip("_"), **out}), file=sys.stderr, flush=True)
    return out


def _parse_sets(pairs):
    out = {}
    for kv in pairs:
        k, v = kv.split("=", 1)
        out[k] = json.loads(v) if v[:1] in "0123456789[{-tfn\"" else v
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--case", default="dense_vs_sparse",
                   choices=["dense_vs_sparse", "vs_sklearn", "compare", "accuracy", "warm_start",
                            "knn", "knn_backends", "scale"])
    p.add_argument("--rounds", type=int, default=4, help="--case warm_start: rounds")
    p.add_argument("--drift", type=float, default=0.002,
                   help="--case warm_start: noise per dimension added each round")
    p.add_argument("--n", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--sklearn-solver", default="amg", choices=["amg", "arpack"])
    p.add_argument("--dense", default="dense", choices=["dense", "dense_authors_code"],
                   help="--case dense_vs_sparse: float64 exact eigh, or the authors' code "
                        "(float32 eigh, 30,000-row subsample)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a 'sparse' preset parameter, e.g. --set n_patterns=100; "
                        "--set verbose=true logs each stage to stderr as it ends")
    p.add_argument("--base", action="append", default=[], metavar="KEY=VALUE",
                   help="--case compare: the baseline's 'sparse' preset overrides")
    a = p.parse_args(argv)
    if a.case == "warm_start" and a.rounds < 2:
        p.error("--rounds: at least 2 (round 0 is cold only)")
    overrides, base_overrides = _parse_sets(a.set), _parse_sets(a.base)
    defaults = {"dense_vs_sparse": 10_000, "vs_sklearn": 100_000, "compare": 10_000,
                "accuracy": 10_000, "warm_start": 20_000,
                "knn": 100_000, "knn_backends": 50_000, "scale": 1_000_000}
    n = a.n or defaults[a.case]
    line = {"case": a.case, "n": n, "threads": a.threads}
    if a.case == "dense_vs_sparse":
        base = _child(_grouper, a.dense, n, a.seed, a.threads, {})
        cand = _child(_grouper, "sparse", n, a.seed, a.threads, overrides)
        line.update(baseline=base, candidate=cand, baseline_s=base["seconds"],
                    candidate_s=cand["seconds"],
                    ratio=round(base["seconds"] / max(cand["seconds"], 1e-9), 2),
                    ari_gap=round(base["ari"] - cand["ari"], 4))
    elif a.case == "vs_sklearn":
        base = _child(_sklearn_spectral, n, a.seed, a.threads, a.sklearn_solver)
        cand = _child(_grouper, "sparse", n, a.seed, a.threads, overrides)
        line.update(baseline=base, candidate=cand, baseline_s=base["seconds"],
                    candidate_s=cand["seconds"],
                    ratio=round(base["seconds"] / max(cand["seconds"], 1e-9), 2))
    elif a.case == "compare":
        base = _child(_grouper, "sparse", n, a.seed, a.threads, base_overrides)
        cand = _child(_grouper, "sparse", n, a.seed, a.threads, overrides)
        line.update(base_set=base_overrides, candidate_set=overrides, baseline=base,
                    candidate=cand, baseline_s=base["seconds"], candidate_s=cand["seconds"],
                    ratio=round(base["seconds"] / max(cand["seconds"], 1e-9), 2))
    elif a.case == "accuracy":
        line.update(_child(_accuracy, n, a.seed, a.threads, overrides))
    elif a.case == "warm_start":
        line.update(_child(_warm_start, n, a.seed, a.threads, overrides, a.rounds, a.drift))
    elif a.case == "knn":
        line.update(_child(_knn_case, n, a.seed, a.threads))
    elif a.case == "knn_backends":
        line.update(_child(_knn_backends, n, a.seed, a.threads))
    else:
        line.update(candidate=_child(_scale, n, a.seed, a.threads, overrides))
    print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
