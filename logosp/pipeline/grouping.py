"""Former home of the superpoint-table grouping; it lives in
:mod:`logosp.grouping.superpoint_table` (old imports keep working)."""

from logosp.grouping.superpoint_table import (
    GROUPING_METHODS,
    SuperpointTable,
    assign_points,
    build_superpoint_table,
    group_superpoints,
    kmeans_centroids,
    make_grouper,
    normalize_rows,
    pool_superpoint_features,
)

__all__ = [
    "SuperpointTable",
    "pool_superpoint_features",
    "build_superpoint_table",
    "kmeans_centroids",
    "assign_points",
    "normalize_rows",
    "GROUPING_METHODS",
    "make_grouper",
    "group_superpoints",
]
