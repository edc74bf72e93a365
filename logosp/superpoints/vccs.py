"""Voxel Cloud Connectivity Segmentation (VCCS) supervoxels, after Papon et al. (CVPR 2013)
and PCL's ``SupervoxelClustering``, in vectorised numpy.

The cloud is cut into voxels of ``voxel_resolution`` linked by 26-adjacency. Seeds are the
voxels nearest the centres of the occupied cells of a ``seed_resolution`` grid, kept when
enough voxels lie within half a seed resolution (PCL's density filter: more than 1/20 of the
voxels a planar disc of that radius would hold). Supervoxels then grow outwards one voxel ring
per iteration, for ``int(1.8 * seed_resolution / voxel_resolution) - 1`` iterations: a voxel
adjacent to a supervoxel is taken by it when its distance to the supervoxel's centre (position,
colour, normal) is below the distance of its current owner, and the centres are recomputed
after every iteration. Growth only follows adjacency, so supervoxels cannot cross gaps
("flow-constrained"). Voxels no seed reaches stay unassigned (-1), as in PCL.

Differences from PCL, all deliberate: every supervoxel expands at once in each iteration
(Jacobi rather than PCL's supervoxel-by-supervoxel order, so the result does not depend on
the order of seeds); the seed voxel's own distance starts at 0 (PCL leaves it at +inf, so
another supervoxel may steal a seed); when no seed passes the density filter the unfiltered
seeds are used, so a small or sparse cloud still gets supervoxels instead of none.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from logosp.exceptions import InputError
from logosp.superpoints._common import (check_int, check_normals, check_positive, check_rgb,
                                        check_xyz, relabel, voxelize)
from logosp.superpoints.normals import estimate_normals

__all__ = ["vccs", "voxel_adjacency"]

_DISTANCES = ("pcl", "paper")


def voxel_adjacency(cells: np.ndarray):
    """Directed 26-neighbourhood edges between integer voxel cells.

    Parameters
    ----------
    cells : ndarray of shape (n_voxels, 3), dtype int64
        Distinct integer cell coordinates.

    Returns
    -------
    u, v : ndarray of shape (n_edges,), dtype int64
        Both directions of every adjacent pair.
    """
    n = cells.shape[0]
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    c = cells - cells.min(axis=0) + 1
    dims = c.max(axis=0) + 2
    key = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
    order = np.argsort(key, kind="stable")
    skey = key[order]
    src, dst = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                # Half of the 26 offsets; the other half is the reverse direction.
                if (dx, dy, dz) <= (0, 0, 0):
                    continue
                nk = key + (dx * dims[1] + dy) * dims[2] + dz
                pos = np.minimum(np.searchsorted(skey, nk), n - 1)
                hit = skey[pos] == nk
                src.append(np.nonzero(hit)[0])
                dst.append(order[pos[hit]])
    u = np.concatenate(src)
    v = np.concatenate(dst)
    return np.concatenate([u, v]), np.concatenate([v, u])


def _select_seeds(vxyz: np.ndarray, tree: cKDTree, voxel_resolution: float,
                  seed_resolution: float) -> np.ndarray:
    origin = vxyz.min(axis=0)
    cells = np.unique(np.floor((vxyz - origin) / seed_resolution).astype(np.int64), axis=0)
    centres = origin + (cells + 0.5) * seed_resolution
    _, nearest = tree.query(centres)
    nearest = np.unique(nearest)
    radius = 0.5 * seed_resolution
    min_voxels = 0.05 * np.pi * radius * radius / (voxel_resolution * voxel_resolution)
    counts = tree.query_ball_point(vxyz[nearest], radius, return_length=True)
    kept = nearest[np.asarray(counts) > min_voxels]
    return kept if kept.size else nearest


def _seed_components(seeds, u, v, vxyz):
    n_vox = vxyz.shape[0]
    graph = coo_matrix((np.ones(u.size, np.int8), (u, v)), shape=(n_vox, n_vox))
    n_comp, comp = connected_components(graph, directed=False)
    seeded = np.zeros(n_comp, dtype=bool)
    seeded[comp[seeds]] = True
    todo = ~seeded[comp]
    if not todo.any():
        return seeds
    idx = np.nonzero(todo)[0]
    c = comp[idx]
    cnt = np.bincount(c, minlength=n_comp).astype(np.float64)
    cen = np.stack([np.bincount(c, weights=vxyz[idx, d], minlength=n_comp)
                    for d in range(3)], axis=1) / np.maximum(cnt, 1.0)[:, None]
    d2 = np.einsum("ij,ij->i", vxyz[idx] - cen[c], vxyz[idx] - cen[c])
    order = np.lexsort((idx, d2, c))  # per component: nearest its centroid, ties by index
    first = np.ones(order.size, dtype=bool)
    first[1:] = c[order][1:] != c[order][:-1]
    return np.unique(np.r_[seeds, idx[order[first]]])


class _VoxelData:
    """Per-voxel position, colour (0..1) and unit normal (0 = unknown)."""

    def __init__(self, xyz, rgb, normals):
        self.xyz = xyz
        self.rgb = rgb
        self.normals = normals


def _distance(c_xyz, c_rgb, c_nrm, v_xyz, v_rgb, v_nrm, *, seed_resolution, w_s, w_c, w_n,
              mode):
    ds2 = np.einsum("ij,ij->i", c_xyz - v_xyz, c_xyz - v_xyz)
    dn = 1.0 - np.abs(np.einsum("ij,ij->i", c_nrm, v_nrm))
    if c_rgb is not None:
        dc2 = np.einsum("ij,ij->i", c_rgb - v_rgb, c_rgb - v_rgb)
    else:
        dc2 = 0.0
    if mode == "pcl":
        return w_n * dn + w_c * np.sqrt(dc2) + w_s * np.sqrt(ds2) / seed_resolution
    # Papon et al.: D = sqrt(w_c Dc^2 / m^2 + w_s Ds^2 / (3 R^2) + w_n Dn^2), colour in [0, 1]
    # so m = 1, and sqrt(3) R the largest distance between neighbouring seed centres.
    return np.sqrt(w_c * dc2 + w_s * ds2 / (3.0 * seed_resolution ** 2) + w_n * dn * dn)


def _centres(owner, n_sv, data: _VoxelData):
    valid = owner >= 0
    o = owner[valid]
    cnt = np.bincount(o, minlength=n_sv).astype(np.float64)
    safe = np.maximum(cnt, 1.0)[:, None]

    def mean(a):
        return np.stack([np.bincount(o, weights=a[valid, d], minlength=n_sv)
                         for d in range(a.shape[1])], axis=1) / safe

    xyz = mean(data.xyz)
    rgb = mean(data.rgb) if data.rgb is not None else None
    nrm = mean(data.normals)
    norm = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.where(norm > 1e-12, nrm / np.maximum(norm, 1e-12), 0.0)
    return cnt, xyz, rgb, nrm


def _expand(seeds, u, v, data: _VoxelData, n_iter, dist_kw):
    n_vox = data.xyz.shape[0]
    n_sv = seeds.size
    owner = np.full(n_vox, -1, dtype=np.int64)
    dist = np.full(n_vox, np.inf)
    owner[seeds] = np.arange(n_sv)
    dist[seeds] = 0.0
    c_xyz = data.xyz[seeds].copy()
    c_rgb = data.rgb[seeds].copy() if data.rgb is not None else None
    c_nrm = data.normals[seeds].copy()
    for _ in range(n_iter):
        ou = owner[u]
        m = (ou >= 0) & (owner[v] != ou)
        if not m.any():
            break
        cand = ou[m]
        target = v[m]
        d = _distance(c_xyz[cand], None if c_rgb is None else c_rgb[cand], c_nrm[cand],
                      data.xyz[target], None if data.rgb is None else data.rgb[target],
                      data.normals[target], **dist_kw)
        # Best candidate per target voxel (ties: the earlier edge, a fixed order). One float
        # key sorts by target, then distance (faster than a three-key lexsort).
        order = np.argsort(target * (float(d.max()) + 1.0) + d, kind="stable")
        t_sorted = target[order]
        first = np.ones(order.size, dtype=bool)
        first[1:] = t_sorted[1:] != t_sorted[:-1]
        best = order[first]
        tb, cb, db = target[best], cand[best], d[best]
        take = db < dist[tb]
        if not take.any():
            break
        owner[tb[take]] = cb[take]
        dist[tb[take]] = db[take]
        cnt, xyz, rgb, nrm = _centres(owner, n_sv, data)
        alive = cnt > 0
        c_xyz[alive] = xyz[alive]
        if c_rgb is not None:
            c_rgb[alive] = rgb[alive]
        c_nrm[alive] = nrm[alive]
    return owner, c_xyz


def vccs(xyz, rgb=None, normals=None, *, voxel_resolution: float = 1.0,
         seed_resolution: float = 10.0, spatial_importance: float = 0.4,
         normal_importance: float = 1.0, color_importance: float = 0.2,
         normal_radius: float = 3.0, distance: str = "pcl", n_refine_iterations: int = 0,
         seed_components: bool = False, return_voxels: bool = False):
    """VCCS supervoxels of a point cloud.

    Parameters
    ----------
    xyz : array-like of shape (n_points, 3)
        Coordinates. All lengths below are in the same unit; the authors (GrowSP/LogoSP)
        run on coordinates in 5 cm voxel units, hence the defaults.
    rgb : array-like of shape (n_points, 3), optional
        Colours 0..255 (floats in [0, 1] are accepted). Without colour the colour term is 0.
    normals : array-like of shape (n_points, 3), optional
        Point normals; a voxel's normal is the normalised sum of its points' normals.
        Non-finite rows count as unknown. When omitted, normals are estimated on the voxel
        centroids with ``normal_radius``.
    voxel_resolution : float, default=1.0
        Voxel edge length (authors: 1 voxel unit).
    seed_resolution : float, default=10.0
        Seed grid spacing (authors: 10 for ScanNet, 5 for S3DIS).
    spatial_importance, normal_importance, color_importance : float, default=0.4, 1.0, 0.2
        Weights of the position, normal and colour terms (authors: 0.4 / 1 / 0.2).
    normal_radius : float, default=3.0
        Radius of the normal estimation when ``normals`` is None (authors: 3).
    distance : {"pcl", "paper"}, default="pcl"
        ``"pcl"`` is the linear sum PCL (and so the authors' code) uses:
        ``w_n (1 - |n.n'|) + w_c |c - c'| / 255 + w_s |x - x'| / R_seed``. ``"paper"`` is
        Papon et al.'s ``sqrt(w_c Dc^2 + w_s Ds^2 / (3 R_seed^2) + w_n Dn^2)``.
    n_refine_iterations : int, default=0
        Rounds of PCL's ``refineSupervoxels``: reseed every supervoxel at the voxel nearest
        its centre and expand again (the authors use 0). Voxel normals are kept.
    seed_components : bool, default=False
        Also seed every connected piece of the voxel adjacency graph that got no seed (at its
        voxel nearest the piece's centroid). Growth cannot cross gaps, so without this, pieces
        the seed grid missed stay unassigned, as in PCL (and the authors); sparse clouds
        lose many points that way.
    return_voxels : bool, default=False
        Also return the voxel of every point and the supervoxel of every voxel.

    Returns
    -------
    ids : ndarray of shape (n_points,), dtype int64
        Supervoxel of every point, contiguous from 0; -1 where no supervoxel reached.
    point_voxel, voxel_ids : ndarray
        Only with ``return_voxels``.

    Examples
    --------
    >>> import numpy as np
    >>> g = np.stack(np.meshgrid(np.arange(40.), np.arange(40.)), -1).reshape(-1, 2)
    >>> ids = vccs(np.c_[g, np.zeros(1600)], seed_resolution=10)
    >>> int(ids.max()) + 1, bool((ids >= 0).all())
    (16, True)
    """
    xyz = check_xyz(xyz)
    n = xyz.shape[0]
    rgb = check_rgb(rgb, n)
    normals = check_normals(normals, n)
    voxel_resolution = check_positive("voxel_resolution", voxel_resolution)
    seed_resolution = check_positive("seed_resolution", seed_resolution)
    if seed_resolution < voxel_resolution:
        raise InputError(f"seed_resolution: must be >= voxel_resolution ({voxel_resolution}), "
                         f"got {seed_resolution}")
    w_s = check_positive("spatial_importance", spatial_importance, allow_zero=True)
    w_n = check_positive("normal_importance", normal_importance, allow_zero=True)
    w_c = check_positive("color_importance", color_importance, allow_zero=True)
    normal_radius = check_positive("normal_radius", normal_radius)
    if distance not in _DISTANCES:
        raise InputError(f"distance: expected one of {_DISTANCES}, got {distance!r}")
    n_refine_iterations = check_int("n_refine_iterations", n_refine_iterations)
    if n == 0:
        empty = np.zeros(0, np.int64)
        return (empty, empty, empty) if return_voxels else empty

    cells, inverse, counts = voxelize(xyz, voxel_resolution)
    n_vox = cells.shape[0]

    def vmean(a):
        return np.stack([np.bincount(inverse, weights=a[:, d], minlength=n_vox)
                         for d in range(a.shape[1])], axis=1) / counts[:, None]

    vxyz = vmean(xyz)
    vrgb = vmean(rgb) / 255.0 if rgb is not None else None
    if normals is not None:
        vn = vmean(normals)
    else:
        vn, _ = estimate_normals(vxyz, radius=normal_radius)
        vn = np.nan_to_num(vn.astype(np.float64), nan=0.0)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    vn = np.where(norm > 1e-12, vn / np.maximum(norm, 1e-12), 0.0)
    data = _VoxelData(vxyz, vrgb, vn)

    u, v = voxel_adjacency(cells)
    tree = cKDTree(vxyz)
    seeds = _select_seeds(vxyz, tree, voxel_resolution, seed_resolution)
    if seed_components:
        seeds = _seed_components(seeds, u, v, vxyz)
    n_iter = max(int(1.8 * seed_resolution / voxel_resolution) - 1, 1)
    dist_kw = {"seed_resolution": seed_resolution, "w_s": w_s, "w_c": w_c, "w_n": w_n,
               "mode": distance}
    owner, centres = _expand(seeds, u, v, data, n_iter, dist_kw)
    for _ in range(n_refine_iterations):
        alive = np.unique(owner[owner >= 0])
        if alive.size == 0:
            break
        _, reseeded = tree.query(centres[alive])
        owner, centres = _expand(np.unique(reseeded), u, v, data, n_iter, dist_kw)
    voxel_ids = relabel(owner)
    ids = voxel_ids[inverse]
    if return_voxels:
        return ids, inverse, voxel_ids
    return ids
