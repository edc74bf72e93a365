"""Projection speed: the authors' paths against logosp's, measured in one run.

Cases (one JSON line each: case, n, baseline_s, candidate_s, ratio = baseline / candidate):

* ``bicubic_upsample_vs_bilinear_lookup``: ``mode="bicubic"`` (each (D, h, w) map upsampled
  to the frame size, then the pixel read, as the authors do) against ``mode="bilinear"``
  (direct lookup in the small map). Also reports the bytes of one upsampled map.
* ``numpy_loop_vs_batched``: a per-frame numpy loop in the style of OpenScene's
  ``PointCloudToImageMapper`` (nearest pixel, depth test) against ``project_features``
  batched over frames.

Usage: ``python benchmarks/bench_projection.py [n_points] [n_frames] [dim]``
(defaults 50000 20 384; ScanNet-like 320x240 frames, 91x68 patch maps, synthetic depth).
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import torch

from logosp.data import Frame
from logosp.features import project_features


def _scene(n_points, n_frames, dim, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-3, -3, 0], [3, 3, 3], (n_points, 3)).astype(np.float32)
    k = np.array([[288.9, 0, 159.5], [0, 288.9, 119.5], [0, 0, 1]])
    frames, maps = [], []
    for _ in range(n_frames):
        yaw = rng.uniform(-np.pi, np.pi)
        # camera at the room centre, level, looking horizontally (camera y = world -z)
        fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        right = np.cross(down, fwd)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([right, down, fwd], axis=1)
        pose[:3, 3] = (rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.5)
        depth = rng.uniform(0.5, 5.0, (240, 320)).astype(np.float32)
        frames.append(Frame(np.zeros((240, 320, 3), np.uint8), k, pose, depth=depth))
        maps.append(torch.from_numpy(rng.standard_normal((dim, 68, 91)).astype(np.float32)))
    return xyz, frames, maps


def _numpy_loop(xyz, frames, maps, border=10, ratio=0.25):
    n, d = len(xyz), maps[0].shape[0]
    acc, cnt = np.zeros((n, d), np.float32), np.zeros(n, np.int32)
    for f, m in zip(frames, maps):
        up = torch.nn.functional.interpolate(m[None], size=(f.height, f.width), mode="nearest-exact")[0]
        up = up.numpy()
        w2c = np.linalg.inv(f.cam_to_world)
        cam = xyz @ w2c[:3, :3].T + w2c[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            p = cam @ f.intrinsics.T
            u, v = np.round(p[:, 0] / p[:, 2]), np.round(p[:, 1] / p[:, 2])
        ok = (cam[:, 2] > 0) & (u >= border) & (u < f.width - border) & (v >= border) \
            & (v < f.height - border)
        ui, vi = u[ok].astype(int), v[ok].astype(int)
        dd = f.depth[vi, ui]
        keep = np.abs(dd - cam[ok, 2]) <= ratio * dd
        idx = np.flatnonzero(ok)[keep]
        acc[idx] += up[:, vi[keep], ui[keep]].T
        cnt[idx] += 1
    return acc, cnt


def _time(fn, repeat=2):
    fn()   # warm-up
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv):
    n_points = int(argv[1]) if len(argv) > 1 else 50000
    n_frames = int(argv[2]) if len(argv) > 2 else 20
    dim = int(argv[3]) if len(argv) > 3 else 384
    xyz, frames, maps = _scene(n_points, n_frames, dim)
    base = _time(lambda: project_features(xyz, frames, maps, mode="bicubic"))
    cand = _time(lambda: project_features(xyz, frames, maps, mode="bilinear"))
    print(json.dumps({"case": "bicubic_upsample_vs_bilinear_lookup", "n": n_points,
                      "frames": n_frames, "dim": dim, "baseline_s": round(base, 4),
                      "candidate_s": round(cand, 4), "ratio": round(base / cand, 2),
                      "upsampled_map_bytes": dim * 240 * 320 * 4,
                      "lookup_map_bytes": dim * 68 * 91 * 4}))
    base = _time(lambda: _numpy_loop(xyz, frames, maps))
    cand = _time(lambda: project_features(xyz, frames, maps, mode="nearest"))
    _, ref_n = _numpy_loop(xyz, frames, maps)
    res = project_features(xyz, frames, maps, mode="nearest")
    mismatch = float(np.mean(res.n_views.numpy() != ref_n))  # float32 vs float64 rounding
    print(json.dumps({"case": "numpy_loop_vs_batched", "n": n_points, "frames": n_frames,
                      "dim": dim, "baseline_s": round(base, 4), "candidate_s": round(cand, 4),
                      "ratio": round(base / cand, 2), "n_views_mismatch_fraction": mismatch}))


if __name__ == "__main__":
    main(sys.argv)
