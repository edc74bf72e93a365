"""Top-down grouping of superpoints in the graph-frequency domain (LogoSP's GFT grouper).

The estimator is :class:`GFTGrouper` (scikit-learn contract); the building blocks are plain
functions on arrays: kNN search and graphs (:mod:`~logosp.grouping.knn_graph`), Laplacians
(:mod:`~logosp.grouping.laplacian`), eigensolvers (:mod:`~logosp.grouping.eigensolvers`) and
seeded K-means (:mod:`~logosp.grouping.kmeans`), and the grouper's steps that do not depend on
where the rows live (:mod:`~logosp.grouping.steps`, shared with the row-block path of
:mod:`~logosp.grouping.block_gft`); :mod:`~logosp.grouping.superpoint_table`
pools per-scene superpoints into one table and groups it (the pipeline's step 5);
:class:`SuperpointGrouping` is the hook the pseudo-label step hands its per-scene blocks to.
"""

from logosp.grouping.eigensolvers import canonical_sign, dense_eigh, laplacian_eigenpairs
from logosp.grouping.gft import GROUPER_PRESETS, GFTGrouper, GrouperParameterError, auto_n_patterns
from logosp.grouping.kmeans import kmeans
from logosp.grouping.knn_graph import (
    KnnIndex,
    build_knn_graph,
    build_knn_index,
    knn_graph,
    knn_recall,
    knn_search,
)
from logosp.grouping.laplacian import dense_affinity, normalized_adjacency, normalized_laplacian
from logosp.grouping.superpoint_table import (
    GROUPING_METHODS,
    SuperpointGrouping,
    SuperpointTable,
    assign_points,
    build_superpoint_table,
    group_superpoints,
    kmeans_centroids,
    make_grouper,
    normalize_rows,
    pool_superpoint_features,
    stack_superpoint_features,
)
from logosp.grouping.synthetic import make_unit_mixture
from logosp.grouping.warm_start import transfer_eigenvectors

__all__ = [
    "GROUPING_METHODS",
    "SuperpointGrouping",
    "SuperpointTable",
    "assign_points",
    "auto_n_patterns",
    "build_superpoint_table",
    "group_superpoints",
    "kmeans_centroids",
    "make_grouper",
    "normalize_rows",
    "pool_superpoint_features",
    "stack_superpoint_features",
    "GROUPER_PRESETS",
    "GFTGrouper",
    "GrouperParameterError",
    "KnnIndex",
    "build_knn_graph",
    "build_knn_index",
    "canonical_sign",
    "dense_affinity",
    "dense_eigh",
    "kmeans",
    "knn_graph",
    "knn_recall",
    "knn_search",
    "laplacian_eigenpairs",
    "make_unit_mixture",
    "normalized_adjacency",
    "normalized_laplacian",
    "transfer_eigenvectors",
]
