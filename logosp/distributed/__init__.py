"""Ray glue: per-scene task maps, sharded graph construction and the GFT grouper with its rows
on Ray workers. Algorithms live elsewhere and run without a cluster; this package only
distributes them."""

from logosp.distributed.gft import DistributedGFTGrouper, WorkerLostError
from logosp.distributed.grouping import DistributedSuperpointGrouping, make_distributed_grouper
from logosp.distributed.knn import sharded_knn_search
from logosp.distributed.scenes import TaskResult, init_ray, map_scenes

__all__ = ["DistributedGFTGrouper", "DistributedSuperpointGrouping", "TaskResult",
           "WorkerLostError", "init_ray", "make_distributed_grouper", "map_scenes",
           "sharded_knn_search"]
