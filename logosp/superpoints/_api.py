"""``compute``: initial superpoints of one scene by any of the three methods, the way the
authors prepare them (voxelise, segment the voxels, map back, drop small superpoints)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from logosp.exceptions import InputError
from logosp.superpoints._common import (
    check_int,
    check_normals,
    check_positive,
    check_rgb,
    check_xyz,
    drop_small,
    voxelize,
)
from logosp.superpoints.felzenszwalb import felzenszwalb
from logosp.superpoints.merging import merge_adjacent, surface_features
from logosp.superpoints.normals import estimate_normals
from logosp.superpoints.outdoor import absorb_fragments, ground_and_clusters
from logosp.superpoints.region_growing import merge_supervoxels_regions, region_growing
from logosp.superpoints.vccs import vccs, voxel_adjacency

__all__ = ["AUTHORS_PARAMS", "DEFAULT_PARAMS", "METHODS", "compute"]

#: The authors' published values (their ScanNet script for ``vccs_region_growing``, their
#: nuScenes script for ``ransac_euclidean``; S3DIS: ``seed_resolution=5,
#: smoothness_threshold=3``). Pass them to reproduce the authors' superpoints,
#: ``compute(xyz, rgb, **AUTHORS_PARAMS["vccs_region_growing"])``; the ``*-authors_code``
#: presets pin them. The authors do not use ``felzenszwalb``.
AUTHORS_PARAMS = {
    "vccs_region_growing": {
        "voxel_resolution": 1.0, "seed_resolution": 10.0, "spatial_importance": 0.4,
        "normal_importance": 1.0, "color_importance": 0.2, "normal_radius": 3.0,
        "distance": "pcl", "n_refine_iterations": 0, "seed_components": False,
        "n_neighbors": 15, "smoothness_threshold": 5.0, "curvature_threshold": 1.0,
        "color_threshold": None, "min_share": 0.5,
        "n_superpoints": None, "merge_color_weight": 1.0, "merge_normal_weight": 0.5,
        "merge_planarity_weight": 0.5, "merge_radius": None,
    },
    "ransac_euclidean": {
        "distance_threshold": 0.1, "cluster_radius": 0.2, "n_iterations": 1000,
        "max_tilt": None, "ground_band": None, "ground_radius": 2.0, "ground_slope": None,
        "normal_angle": None, "scatter_curvature": 0.05, "n_normal_neighbors": 16,
        "absorb_radius": None,
    },
}

#: Every method's parameters and their defaults. Lengths of the indoor methods are in voxel
#: units (multiples of ``voxel_size``), as in the authors' scripts; those of
#: ``ransac_euclidean`` are in metres. They differ from :data:`AUTHORS_PARAMS` where the
#: real samples measured purer superpoints (benchmarks/README.md, "Superpoints"):
#:
#: - ``vccs_region_growing``: cut finer (``seed_resolution=5``, ``n_refine_iterations=1``, a
#:   region-growing colour test ``color_threshold=15``), then merge neighbours back to
#:   ``n_superpoints=1000`` per scene (:func:`~logosp.superpoints.merge_adjacent`);
#: - ``felzenszwalb`` (not the authors'): ScanNet's mesh segmentator's values
#:   (``kThresh = 0.01``, ``segMinVerts = 20``) on a 10-neighbour voxel graph; the config
#:   fields are ``superpoints.felzenszwalb_<name>`` (:class:`logosp.config.SuperpointConfig`);
#: - ``ransac_euclidean``: the paper's 0.2 m ground threshold, the ground widened to the
#:   local ground level (``ground_band=0.15``) and cleared of steep points
#:   (``ground_slope=40``), clusters cut between surfaces more than ``normal_angle=20``
#:   degrees apart, and fragments too small to keep joined to the nearest superpoint within
#:   ``absorb_radius=0.5`` m.
DEFAULT_PARAMS = {
    "vccs_region_growing": {
        **AUTHORS_PARAMS["vccs_region_growing"],
        "seed_resolution": 5.0, "n_refine_iterations": 1, "color_threshold": 15.0,
        "n_superpoints": 1000,
    },
    "felzenszwalb": {
        "normal_radius": 3.0, "n_neighbors": 10, "threshold": 0.01, "min_size": 20,
        "color_weight": 0.0,
    },
    "ransac_euclidean": {
        **AUTHORS_PARAMS["ransac_euclidean"],
        "distance_threshold": 0.2, "ground_band": 0.15, "ground_slope": 40.0,
        "normal_angle": 20.0, "absorb_radius": 0.5,
    },
}
METHODS = tuple(DEFAULT_PARAMS)


def _voxel_normals(normals, inverse, n_vox):
    summed = np.stack([np.bincount(inverse, weights=normals[:, d], minlength=n_vox)
                       for d in range(3)], axis=1)
    norm = np.linalg.norm(summed, axis=1, keepdims=True)
    return np.where(norm > 1e-12, summed / np.maximum(norm, 1e-12), 0.0)


def compute(xyz, rgb=None, normals=None, method: str = "vccs_region_growing",
            voxel_size: float = 0.05, *, min_points: int = 10, random_state=0,
            **params) -> np.ndarray:
    """Initial superpoints of one scene.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
        Coordinates in metres.
    rgb : array-like of shape (n_points, 3), optional
        Colours 0..255 (used by VCCS, and by Felzenszwalb when ``color_weight > 0``).
    normals : array-like of shape (n_points, 3), optional
        Point normals; non-finite rows are unknown. When omitted, normals are estimated on the
        voxels by PCA within ``normal_radius`` voxels, facing the scene's centroid (the
        authors centre each scene, and PCL faces normals to the origin).
    method : {"vccs_region_growing", "felzenszwalb", "ransac_euclidean"}
        ``vccs_region_growing``: VCCS supervoxels merged with region-growing regions (a
        supervoxel takes its dominant region when it covers > ``min_share`` of it), indoor.
        With ``n_superpoints`` set (the default, 1000), neighbouring superpoints are then
        merged (size-weighted Ward on colour and normal plus a plane-fit term,
        :func:`~logosp.superpoints.merge_adjacent`) down to that count: the defaults cut
        finer than the authors (``seed_resolution=5``, refinement, a ``color_threshold``) and
        merge back up (``color_threshold`` applies only when ``rgb`` is given). Merges
        follow the voxels' 26-adjacency, or links within ``merge_radius`` voxels when set
        (sparse clouds).
        ``felzenszwalb``: graph segmentation on the voxels' kNN graph (ScanNet's
        segmentator, without the mesh). ``ransac_euclidean``: a RANSAC ground superpoint
        (widened to the local ground level, steep points removed) plus Euclidean clusters cut
        between differently oriented surfaces, outdoor (:func:`ground_and_clusters`); then
        fragments lighter than ``min_points`` join the nearest superpoint within
        ``absorb_radius`` metres (:func:`absorb_fragments`). The ground (when kept) is the
        last id.
    voxel_size : float, default=0.05
        Voxel edge in metres; the methods run on voxels (one per occupied cell) and every point
        inherits its voxel's superpoint. Authors: 0.05 indoor; use 0.05-0.15 outdoor.
    min_points : int, default=10
        Superpoints with fewer input points are dropped (-1), as the authors.
    random_state : None, int or Generator, default=0
        Seeds RANSAC (the other methods are deterministic).
    **params
        Method parameters, see ``DEFAULT_PARAMS[method]`` and :func:`vccs`,
        :func:`region_growing`, :func:`merge_adjacent`, :func:`felzenszwalb`,
        :func:`ground_and_clusters`. ``AUTHORS_PARAMS[method]`` holds the authors' values
        (their ScanNet and nuScenes scripts); on S3DIS they use ``seed_resolution=5,
        smoothness_threshold=3``.

    Returns
    -------
    ids : ndarray of shape (n_points,), dtype int64
        Superpoint of every point, contiguous from 0; -1 for dropped points.

    Raises
    ------
    InputError
        Bad shapes, NaN coordinates, an unknown method or parameter.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> floor = np.c_[rng.uniform(0, 4, (4000, 2)), np.zeros(4000)]
    >>> wall = np.c_[rng.uniform(0, 4, 2000), np.zeros(2000), rng.uniform(0, 2, 2000)]
    >>> ids = compute(np.r_[floor, wall], method="vccs_region_growing")
    >>> ids.dtype, ids.shape, int(ids.min()) >= -1
    (dtype('int64'), (6000,), True)
    """
    if method not in DEFAULT_PARAMS:
        raise InputError(f"method: expected one of {METHODS}, got {method!r}")
    unknown = sorted(set(params) - set(DEFAULT_PARAMS[method]))
    if unknown:
        raise InputError(f"compute(method={method!r}): unknown parameter(s) {unknown}; "
                         f"accepted: {sorted(DEFAULT_PARAMS[method])}")
    p = {**DEFAULT_PARAMS[method], **params}
    xyz = check_xyz(xyz)
    n = xyz.shape[0]
    rgb = check_rgb(rgb, n)
    normals = check_normals(normals, n)
    voxel_size = check_positive("voxel_size", voxel_size)
    min_points = check_int("min_points", min_points, minimum=1)
    merge = None
    if method == "vccs_region_growing" and p["n_superpoints"] is not None:
        # Checked here, before the segmentation runs, not after it.
        merge = {
            "target": check_int("n_superpoints", p["n_superpoints"], minimum=1),
            "radius": (None if p["merge_radius"] is None
                       else check_positive("merge_radius", p["merge_radius"])),
            "w_c": check_positive("merge_color_weight", p["merge_color_weight"],
                                  allow_zero=True),
            "w_n": check_positive("merge_normal_weight", p["merge_normal_weight"],
                                  allow_zero=True),
            "w_p": check_positive("merge_planarity_weight", p["merge_planarity_weight"],
                                  allow_zero=True),
        }
    if method == "ransac_euclidean" and p["absorb_radius"] is not None:
        p["absorb_radius"] = check_positive("absorb_radius", p["absorb_radius"])
    if n == 0:
        return np.zeros(0, np.int64)

    cells, inverse, counts = voxelize(xyz, voxel_size)
    n_vox = cells.shape[0]

    if method == "ransac_euclidean":
        vxyz = np.stack([np.bincount(inverse, weights=xyz[:, d], minlength=n_vox)
                         for d in range(3)], axis=1) / counts[:, None]
        vids, _, _ = ground_and_clusters(
            vxyz, **{k: p[k] for k in DEFAULT_PARAMS[method] if k != "absorb_radius"},
            random_state=random_state)
        if p["absorb_radius"] is not None:
            vids = absorb_fragments(vxyz, vids, radius=p["absorb_radius"],
                                    min_weight=min_points, weights=counts)
        return drop_small(vids[inverse], min_points)

    pos = cells.astype(np.float64)  # integer voxel coordinates, as the authors' scripts
    vrgb = None
    if rgb is not None:
        vrgb = np.stack([np.bincount(inverse, weights=rgb[:, d], minlength=n_vox)
                         for d in range(3)], axis=1) / counts[:, None]
    normal_radius = check_positive("normal_radius", p["normal_radius"])
    vn, curv = estimate_normals(pos, radius=normal_radius, viewpoint=pos.mean(axis=0))
    if normals is not None:
        vn = _voxel_normals(normals, inverse, n_vox)

    if method == "felzenszwalb":
        vids = felzenszwalb(pos, vn, vrgb, n_neighbors=p["n_neighbors"],
                            threshold=p["threshold"], min_size=p["min_size"],
                            color_weight=p["color_weight"])
        return drop_small(vids[inverse], min_points)

    sv = vccs(pos, vrgb, vn, voxel_resolution=p["voxel_resolution"],
              seed_resolution=p["seed_resolution"], spatial_importance=p["spatial_importance"],
              normal_importance=p["normal_importance"], color_importance=p["color_importance"],
              normal_radius=normal_radius, distance=p["distance"],
              n_refine_iterations=p["n_refine_iterations"],
              seed_components=p["seed_components"])
    rg = region_growing(pos, vn, curv, n_neighbors=p["n_neighbors"],
                        smoothness_threshold=p["smoothness_threshold"],
                        curvature_threshold=p["curvature_threshold"],
                        rgb=vrgb,
                        # Clouds without colours skip the colour test.
                        color_threshold=None if vrgb is None else p["color_threshold"])
    vids = merge_supervoxels_regions(sv, rg, min_share=p["min_share"])
    if merge is not None:
        if merge["radius"] is None:
            u, v = voxel_adjacency(cells)
        else:
            # Sparse clouds: voxels of one surface need not touch, so link those within a radius.
            pairs = cKDTree(pos).query_pairs(merge["radius"], output_type="ndarray")
            u, v = pairs[:, 0], pairs[:, 1]
        # Voxels whose neighbourhood gave no normal (NaN) count as unknown (a zero code).
        feats = surface_features(vrgb, np.nan_to_num(vn, nan=0.0), color_weight=merge["w_c"],
                                 normal_weight=merge["w_n"])
        vids = merge_adjacent(vids, u, v, feats, merge["target"], weights=counts, positions=pos,
                              planarity_weight=merge["w_p"], min_weight=min_points)
    return drop_small(vids[inverse], min_points)
