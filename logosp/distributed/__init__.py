"""Ray glue: per-scene task maps and sharded graph construction. Algorithms live elsewhere
and run without a cluster; this package only distributes them."""

from logosp.distributed.knn import sharded_knn_search
from logosp.distributed.scenes import TaskResult, init_ray, map_scenes

__all__ = ["TaskResult", "init_ray", "map_scenes", "sharded_knn_search"]
