"""Initial superpoints and their bottom-up growing (LogoSP steps 3-4), in numpy/scipy/sklearn.

- :func:`compute` — one scene's initial superpoints by ``"vccs_region_growing"`` (indoor,
  the authors' method), ``"felzenszwalb"`` (ScanNet's segmentator on a kNN graph) or
  ``"ransac_euclidean"`` (outdoor: ground plane + Euclidean clusters). Its defaults are
  :data:`DEFAULT_PARAMS` (purer than the authors' values on real scans); the authors' values
  are :data:`AUTHORS_PARAMS`.
- The building blocks: :func:`estimate_normals`, :func:`vccs`, :func:`region_growing`,
  :func:`merge_supervoxels_regions`, :func:`merge_adjacent` (Ward merging to a target count),
  :func:`felzenszwalb`, :func:`read_segs_json`,
  :func:`ransac_plane`, :func:`local_ground`, :func:`euclidean_clusters`,
  :func:`ground_and_clusters`, :func:`absorb_fragments`.
- Growing: :func:`grow_superpoints`, :func:`growing_schedule`, :func:`superpoint_means`.
- Quality: :func:`purity`, :func:`purity_miou`, :func:`majority_labels`,
  :func:`boundary_recall`, :func:`superpoint_stats`.
"""

from logosp.superpoints._api import AUTHORS_PARAMS, DEFAULT_PARAMS, METHODS, compute
from logosp.superpoints.felzenszwalb import (
    felzenszwalb,
    felzenszwalb_graph,
    read_segs_json,
)
from logosp.superpoints.growing import (
    grow_superpoints,
    growing_schedule,
    superpoint_means,
)
from logosp.superpoints.merging import merge_adjacent, surface_features
from logosp.superpoints.metrics import (
    boundary_recall,
    majority_labels,
    purity,
    purity_miou,
    superpoint_stats,
)
from logosp.superpoints.normals import estimate_normals
from logosp.superpoints.outdoor import (
    absorb_fragments,
    euclidean_clusters,
    ground_and_clusters,
    local_ground,
    ransac_plane,
)
from logosp.superpoints.region_growing import merge_supervoxels_regions, region_growing
from logosp.superpoints.vccs import vccs

__all__ = [
                                        "AUTHORS_PARAMS",
                                        "DEFAULT_PARAMS",
                                        "METHODS",
                                        "absorb_fragments",
                                        "boundary_recall",
                                        "compute",
                                        "estimate_normals",
                                        "euclidean_clusters",
                                        "felzenszwalb",
                                        "felzenszwalb_graph",
                                        "ground_and_clusters",
                                        "local_ground",
                                        "grow_superpoints",
                                        "growing_schedule",
                                        "majority_labels",
                                        "merge_adjacent",
                                        "merge_supervoxels_regions",
                                        "purity",
                                        "purity_miou",
                                        "ransac_plane",
                                        "read_segs_json",
                                        "region_growing",
                                        "superpoint_means",
                                        "superpoint_stats",
                                        "surface_features",
                                        "vccs",
]
