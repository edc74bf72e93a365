"""kNN search sharded over Ray tasks: the index goes in the object store once, query blocks
run as tasks.

:func:`sharded_knn_search` builds the same :class:`~logosp.grouping.knn_graph.KnnIndex` as the
in-process :func:`~logosp.grouping.knn_graph.knn_search`, ``ray.put``\\ s it once, and answers
the same row blocks (``KnnIndex.query_blocks``) with the same ``KnnIndex.search_rows`` in
tasks (at most ``num_workers`` in flight); the exact backend's tasks compute the same tiles
of the distance matrix (``KnnIndex.exact_tiles``), merged by the same ``ExactMerge``. So the
neighbour lists are those of the single-process search. It has ``knn_search``'s signature
and can be handed to ``GFTGrouper(knn_search=...)``.
"""

from __future__ import annotations

import numpy as np

from logosp.utils.progress import progress

__all__ = ["sharded_knn_search"]


def _search_block(index, rows):
    return rows, index.search_rows(rows)


def _exact_tiles(index, i, block_size):
    return index.exact_tiles(i, block_size)


def sharded_knn_search(X, n_neighbors: int = 10, *, num_workers: int | None = None,
                       block_size: int | None = None, num_cpus_per_task: float = 1.0,
                       verbose: bool = False, **index_params) -> tuple[np.ndarray, np.ndarray]:
    """k nearest neighbours of every row of ``X`` (itself excluded), query blocks as Ray tasks.

    Parameters
    ----------
    X : array-like of shape (n_samples, n_features) or KnnIndex
        Rows to search, or a prebuilt index.
    n_neighbors : int, default=10
    num_workers : int, optional
        Most tasks in flight (default: the cluster's CPU count).
    block_size : int, optional
        Rows per task (default: the index's block size).
    num_cpus_per_task : float, default=1.0
    verbose : bool, default=False
        Progress bar over blocks.
    **index_params
        Passed to :func:`~logosp.grouping.knn_graph.build_knn_index`; ``n_jobs`` is dropped
        (each task runs single-threaded).

    Returns
    -------
    indices : ndarray of shape (n_samples, n_neighbors), dtype int64
    distances : ndarray of shape (n_samples, n_neighbors), dtype float32

    Notes
    -----
    Ray must be initialised (:func:`logosp.distributed.init_ray`); otherwise ``ray.put``
    starts a local instance, as Ray does.
    """
    import ray

    from logosp.grouping.knn_graph import ExactMerge, KnnIndex, build_knn_index

    index_params.pop("n_jobs", None)
    if isinstance(X, KnnIndex):
        idx = X
    else:
        if block_size is not None:
            index_params["block_size"] = block_size
        idx = build_knn_index(X, n_neighbors, **index_params)
    exact = idx.method == "exact"
    merge = ExactMerge(idx, block_size) if exact else None
    # exact: task i computes the tiles (i, j >= i), the first the most
    tasks = range(len(merge.bounds)) if exact else idx.query_blocks(block_size)
    if num_workers is None:
        num_workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
    ref = ray.put(idx)  # once; every task reads the same object
    remote = ray.remote(num_cpus=num_cpus_per_task)(_exact_tiles if exact else _search_block)
    ind = np.empty((idx.n_samples, idx.n_neighbors), dtype=np.int64)
    dist = np.empty((idx.n_samples, idx.n_neighbors), dtype=np.float32)
    pending = []
    bar = progress(total=len(tasks), desc="knn (ray)", disable=None if verbose else True)

    def collect(done):
        for answer in ray.get(done):
            for rows, i, d in (merge.add(answer) if exact else [(answer[0], *answer[1])]):
                ind[rows] = i
                dist[rows] = d
            bar.update(1)

    for task in tasks:
        if len(pending) >= num_workers:
            done, pending = ray.wait(pending, num_returns=1)
            collect(done)
        pending.append(remote.remote(ref, task, block_size) if exact
                       else remote.remote(ref, task))
    if pending:
        collect(pending)
    bar.close()
    return ind, dist
