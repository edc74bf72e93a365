"""Feature projection on the real ScanNet sample: the authors' per-frame loop vs logosp.

Baseline: a faithful re-implementation of ``project_ScanNet.py`` + ``projector.py`` of
vLAR-group/LogoSP: for each frame, upsample the (384, 68, 91) map bicubically to the frame
(``F.interpolate(..., mode="bicubic", align_corners=False)``), compute the point-to-pixel
mapping in numpy (inverse pose, pinhole, ``np.round``, 10 px border, depth test
``|d - z| <= 0.25 d``), gather the upsampled map at *every* point's pixel, and add the valid
ones into running sums; divide by the counts at the end.

Candidates (``logosp.features.projection.project_features``, batched over frames):

* ``bilinear`` (logosp's default): direct bilinear lookup in the small map, valid pairs only;
* ``bicubic``: the authors' semantics (upsample, then read the rounded pixel), batched.

Scene: ``scene0000_00`` (81,369 points), its 3 real frames at the authors' 320x240 (or
``--frame-size``), repeated ``--repeat`` times; depth maps rendered from the points
(z-buffer, 5x5 min filter) so that the depth test is exercised; feature maps either random
normal (``--maps random``) or smooth image-derived ones (``--maps image``: each patch's mean
colour mapped to 384-d by a fixed random matrix, plus a little noise), which are closer to
real DINOv2 maps for the bicubic-vs-bilinear comparison.

Usage::

    python benchmarks/projection.py [--repeat 8] [--frame-size 320x240] [--maps image]

Prints one JSON line per case: ``case, n (points x frames), baseline_s, candidate_s, ratio``
(baseline / candidate), throughput in point-frames per second, the peak extra resident
memory of each (VmHWM after ``clear_refs``, MiB), and the agreement of the features
(max abs difference; mean and 1st-percentile cosine similarity over points seen).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from logosp.data import Frame
from logosp.data.scannet import ScanNetToolkitReader
from logosp.features.projection import project_features

DATA = REPO.parent / "shared" / "data" / "scannet"


# ------------------------------------------------------------------- authors' loop
def _authors_mapping(camera_to_world, coords, depth, intrinsic, image_dim, cut_bound=10,
                     vis_thres=0.25):
    """``PointCloudToImageMapper.compute_mapping`` of the authors' projector.py, restated."""
    mapping = np.zeros((3, coords.shape[0]), dtype=int)
    coords_new = np.concatenate([coords, np.ones([coords.shape[0], 1])], axis=1).T
    world_to_camera = np.linalg.inv(camera_to_world)
    p = np.matmul(world_to_camera, coords_new)
    p[0] = (p[0] * intrinsic[0][0]) / p[2] + intrinsic[0][2]
    p[1] = (p[1] * intrinsic[1][1]) / p[2] + intrinsic[1][2]
    pi = np.round(p).astype(int)
    inside = ((pi[0] >= cut_bound) * (pi[1] >= cut_bound)
              * (pi[0] < image_dim[0] - cut_bound) * (pi[1] < image_dim[1] - cut_bound))
    depth_cur = depth[pi[1][inside], pi[0][inside]]
    occlusion = np.abs(depth_cur - p[2][inside]) <= vis_thres * depth_cur
    inside[inside == True] = occlusion
    mapping[0][inside] = pi[1][inside]
    mapping[1][inside] = pi[0][inside]
    mapping[2][inside] = 1
    return mapping.T


def authors_loop(xyz, frames, maps):
    n_points, dim = xyz.shape[0], maps[0].shape[0]
    counter = torch.zeros((n_points, 1))
    sum_features = torch.zeros((n_points, dim))
    for f, feat in zip(frames, maps):
        h, w = f.height, f.width
        feat_2d = F.interpolate(feat[None, ...], (h, w), mode="bicubic",
                                align_corners=False).squeeze(0)
        mapping = np.ones([n_points, 4], dtype=int)
        mapping[:, 1:4] = _authors_mapping(f.cam_to_world, xyz, f.depth, f.intrinsics, (w, h))
        if mapping[:, 3].sum() == 0:
            continue
        mapping = torch.from_numpy(mapping)
        mask = mapping[:, 3]
        feat_2d_3d = feat_2d[:, mapping[:, 1], mapping[:, 2]].permute(1, 0)
        counter[mask != 0] += 1
        sum_features[mask != 0] += feat_2d_3d[mask != 0]
    counter[counter == 0] = 1e-5
    return sum_features / counter, (counter[:, 0] >= 1)


# ------------------------------------------------------------------------ measuring
def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def measure(fn, repeats: int):
    """Best-of wall time and the peak extra resident memory (MiB) of ``fn()``."""
    fn()  # warm-up (allocator, thread pools)
    times = []
    peak = 0.0
    for _ in range(repeats):
        base = _rss_kib("VmRSS")
        try:
            Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
            can_peak = True
        except OSError:
            can_peak = False
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
        if can_peak:
            peak = max(peak, (_rss_kib("VmHWM") - base) / 1024)
        del out
    return min(times), (round(peak, 1) if peak else None), fn()


def _depth_from_points(xyz, frame: Frame) -> np.ndarray:
    """A depth map rendered from the points (nearest point per pixel, 5x5 min filter)."""
    from scipy.ndimage import minimum_filter

    pose = frame.cam_to_world
    cam = (xyz.astype(np.float64) - pose[:3, 3]) @ pose[:3, :3]
    z = cam[:, 2]
    k = frame.intrinsics
    ok = z > 0.1
    u = np.round(cam[ok, 0] / z[ok] * k[0, 0] + k[0, 2]).astype(int)
    v = np.round(cam[ok, 1] / z[ok] * k[1, 1] + k[1, 2]).astype(int)
    inb = (u >= 0) & (u < frame.width) & (v >= 0) & (v < frame.height)
    buf = np.full((frame.height, frame.width), np.inf)
    np.minimum.at(buf, (v[inb], u[inb]), z[ok][inb])
    buf = minimum_filter(buf, size=5)
    buf[~np.isfinite(buf)] = 0
    return buf.astype(np.float32)


def _maps(frames, kind, dim, rng):
    maps = []
    proj = rng.standard_normal((3, dim)).astype(np.float32)
    for f in frames:
        if kind == "random":
            maps.append(torch.from_numpy(rng.standard_normal((dim, 68, 91)).astype(np.float32)))
            continue
        img = torch.from_numpy(f.image).permute(2, 0, 1).float()[None] / 255.0
        patch = F.adaptive_avg_pool2d(img, (68, 91))[0]            # (3, 68, 91)
        feat = torch.einsum("chw,cd->dhw", patch - 0.5, torch.from_numpy(proj))
        feat += 0.05 * torch.from_numpy(rng.standard_normal(feat.shape).astype(np.float32))
        maps.append(feat.contiguous())
    return maps


def _agreement(a, b, mask):
    a, b = a[mask].double(), b[mask].double()
    cos = F.cosine_similarity(a - a.mean(0), b - b.mean(0), dim=1)
    return {"max_abs_diff": float((a - b).abs().max()), "cos_mean": round(float(cos.mean()), 4),
            "cos_p01": round(float(torch.quantile(cos.float(), 0.01)), 4)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=8, help="times the 3 frames are used")
    ap.add_argument("--frame-size", default="320x240", help="WIDTHxHEIGHT (authors: 320x240)")
    ap.add_argument("--maps", choices=("image", "random"), default="image")
    ap.add_argument("--dim", type=int, default=384)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs (best of)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if not (DATA / "scene0000_00").is_dir():
        print(json.dumps({"error": f"ScanNet sample not found at {DATA}"}))
        return 1
    w, h = (int(s) for s in args.frame_size.lower().split("x"))
    scene = ScanNetToolkitReader(DATA, image_size=(w, h)).read("scene0000_00")
    xyz = scene.xyz
    base = [Frame(f.image, f.intrinsics, f.cam_to_world, depth=_depth_from_points(xyz, f),
                  name=f.name) for f in scene.frames]
    frames = base * args.repeat
    rng = np.random.default_rng(0)
    maps = _maps(frames, args.maps, args.dim, rng)
    n_pf = len(xyz) * len(frames)
    common = {"n_points": len(xyz), "n_frames": len(frames), "frame_size": [w, h],
              "dim": args.dim, "maps": args.maps, "threads": torch.get_num_threads()}

    t_base, m_base, (f_base, mask_base) = measure(lambda: authors_loop(xyz, frames, maps),
                                                  args.repeats)
    for mode in ("bilinear", "bicubic"):
        def run(mode=mode):
            return project_features(xyz, frames, maps, border=10, depth_ratio=0.25, mode=mode)

        t_c, m_c, res = measure(run, args.repeats)
        assert torch.equal(res.mask, mask_base), "visibility differs from the authors' loop"
        print(json.dumps({
            "case": f"authors_loop_vs_{mode}", "n": n_pf, "baseline_s": round(t_base, 4),
            "candidate_s": round(t_c, 4), "ratio": round(t_base / t_c, 2),
            "baseline_point_frames_per_s": round(n_pf / t_base),
            "candidate_point_frames_per_s": round(n_pf / t_c),
            "baseline_peak_mib": m_base, "candidate_peak_mib": m_c,
            "points_with_view": int(mask_base.sum()),
            "upsampled_map_mib_per_frame": round(args.dim * h * w * 4 / 2 ** 20, 1),
            **_agreement(f_base, res.features, mask_base), **common}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
