"""Stage orchestration over the scene store: the demo and the dataset jobs call these."""

from logosp.pipeline.demo import run_demo
from logosp.pipeline.grouping import (SuperpointTable, assign_points, build_superpoint_table,
                                      kmeans_centroids, pool_superpoint_features)

__all__ = [
    "run_demo",
    "SuperpointTable",
    "assign_points",
    "build_superpoint_table",
    "kmeans_centroids",
    "pool_superpoint_features",
]
