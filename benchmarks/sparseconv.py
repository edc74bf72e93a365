"""Forward+backward throughput of the sparse convolution backends, one JSON line per case.

Baseline and candidate are measured in the same run on the same voxels:

- per layer of Res16FPN18 (stem k5, a stride-2 k2, submanifold k3 at strides 2-16):
  baseline ``algorithm="gather"`` (im2col + one GEMM), candidate ``"pairs"`` (per-tap GEMMs
  over existing pairs, the default);
- one distillation step of the whole network on one scene (voxelisation and kernel maps, forward,
  loss, backward, Adam), both algorithms;
- ``spconv`` (if importable): SubMConv3d forward + backward on the same sites, or the error it
  raises (its CPU wheel's backward calls CUDA-only code with a CPU build of torch).

Scene: the real ScanNet scan from ``../shared/data`` when present, else a synthetic room.
Times are the best of ``--reps`` after one warm-up; ``cpu_s`` is this process's CPU time, less
inflated than wall time on a shared machine.

Usage: python benchmarks/sparseconv.py [--scene scannet|synthetic] [--points N] [--reps 3] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from logosp.models import Res16FPN18, SparseConv3d, SparseTensor, voxelize
from logosp.training import DistillItem, distillation_loss, prepare_distill_batch
from logosp.training import make_adam

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _timing import best  # this folder

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _scene(kind: str, n_points: int | None, seed: int = 0):
    path = DATA / "scannet" / "scene0000_00" / "vert.npy"
    if kind == "scannet" and path.exists():
        v = np.load(path)
        xyz, rgb = v[:, :3].astype(np.float32), v[:, 3:6].astype(np.uint8)
        name = "scannet/scene0000_00"
    else:
        rng = np.random.default_rng(seed)
        n = n_points or 80_000
        # Floor, four walls and a few boxes of a 6 x 5 x 2.8 m room, densely sampled.
        u = rng.random((n, 2))
        k = rng.integers(0, 6, n)
        L, W, H = 6.0, 5.0, 2.8
        xyz = np.empty((n, 3), np.float32)
        xyz[k == 0] = np.c_[u[k == 0, 0] * L, u[k == 0, 1] * W, np.zeros((k == 0).sum())]
        xyz[k == 1] = np.c_[u[k == 1, 0] * L, np.zeros((k == 1).sum()), u[k == 1, 1] * H]
        xyz[k == 2] = np.c_[u[k == 2, 0] * L, np.full((k == 2).sum(), W), u[k == 2, 1] * H]
        xyz[k == 3] = np.c_[np.zeros((k == 3).sum()), u[k == 3, 0] * W, u[k == 3, 1] * H]
        xyz[k == 4] = np.c_[np.full((k == 4).sum(), L), u[k == 4, 0] * W, u[k == 4, 1] * H]
        xyz[k == 5] = np.c_[1 + u[k == 5, 0] * 2, 1 + u[k == 5, 1], np.full((k == 5).sum(), 0.75)]
        rgb = rng.integers(0, 255, (n, 3)).astype(np.uint8)
        name = "synthetic-room"
    if n_points is not None and n_points < len(xyz):
        idx = np.random.default_rng(seed).choice(len(xyz), n_points, replace=False)
        xyz, rgb = xyz[idx], rgb[idx]
    return name, xyz - xyz.mean(0), rgb


def _layer_cases(x1: SparseTensor, reps: int):
    m = x1.manager
    cases = [
        ("stem_k5_s1_3to32", 1, 3, 32, 5, 1),
        ("down_k2_s2_32_at1", 1, 32, 32, 2, 2),
        ("subm_k3_32_at2", 2, 32, 32, 3, 1),
        ("subm_k3_64_at4", 4, 64, 64, 3, 1),
        ("subm_k3_128_at8", 8, 128, 128, 3, 1),
        ("subm_k3_256_at16", 16, 256, 256, 3, 1),
    ]
    g = torch.Generator().manual_seed(0)
    for name, s, ci, co, k, st in cases:
        feats = torch.randn(m.coords(s).shape[0], ci, generator=g)
        res = {}
        for algo in ("gather", "pairs"):
            torch.manual_seed(0)
            conv = SparseConv3d(ci, co, k, stride=st, algorithm=algo)
            f = feats.clone().requires_grad_(s != 1 or ci != 3)
            x = SparseTensor(f, stride=s, manager=m)

            def run(conv=conv, x=x):
                conv.zero_grad(set_to_none=True)
                conv(x).feats.sum().backward()

            res[algo] = best(run, reps)
        km = m.kernel_map(s, s * st, k, 1)
        yield {
            "case": f"layer/{name}", "n": int(feats.shape[0]), "fill": round(km.n_pairs / (km.n_out * k**3), 3),
            "baseline": "gather", "candidate": "pairs",
            "baseline_s": res["gather"][0], "candidate_s": res["pairs"][0],
            "baseline_cpu_s": res["gather"][1], "candidate_cpu_s": res["pairs"][1],
            "ratio": res["gather"][0] / res["pairs"][0],
        }


def _network_case(xyz, rgb, reps: int):
    """One distillation step: voxelise (kernel maps are rebuilt every step, as augmentation
    moves the points), forward, loss, backward, Adam."""
    item = DistillItem(
        xyz=xyz, rgb=rgb, has_view=np.ones(len(xyz), bool),
        target=np.random.default_rng(1).standard_normal((len(xyz), 384)).astype(np.float16),
    )
    res = {}
    n_vox = None
    for algo in ("gather", "pairs"):
        torch.manual_seed(0)
        net = Res16FPN18(algorithm=algo)
        opt = make_adam(net.parameters(), 1e-3)

        def run(net=net, opt=opt):
            batch = prepare_distill_batch([item], augmentation=None)
            loss = distillation_loss(net(batch.inputs), batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        n_vox = prepare_distill_batch([item], augmentation=None).voxels.n_voxels
        res[algo] = best(run, reps)
    return {
        "case": "network/res16fpn18_distill_step", "n": int(n_vox), "n_points": len(xyz),
        "baseline": "gather", "candidate": "pairs",
        "baseline_s": res["gather"][0], "candidate_s": res["pairs"][0],
        "baseline_cpu_s": res["gather"][1], "candidate_cpu_s": res["pairs"][1],
        "ratio": res["gather"][0] / res["pairs"][0],
        "candidate_voxels_per_s": n_vox / res["pairs"][0],
    }


def _spconv_case(x1: SparseTensor, reps: int):
    try:
        import spconv.pytorch as spconv  # optional
    except Exception as e:  # noqa: BLE001 - report whatever stops the import
        return {"case": "backend/spconv_subm_k3_32", "available": False, "error": f"{type(e).__name__}: {e}"[:300]}
    m = x1.manager
    c = m.coords(1)
    lo = c[:, 1:].min(0).values
    idx = torch.cat([c[:, :1], c[:, 1:] - lo], 1).int()
    shape = (c[:, 1:].max(0).values - lo + 1).tolist()
    feats = torch.randn(len(c), 32)
    conv = spconv.SubMConv3d(32, 32, 3, indice_key="subm1")
    ours = SparseConv3d(32, 32, 3)

    def run_spconv():
        f = feats.clone().requires_grad_(True)
        y = conv(spconv.SparseConvTensor(f, idx, shape, int(c[:, 0].max()) + 1))
        y.features.sum().backward()

    def run_ours():
        f = feats.clone().requires_grad_(True)
        ours(SparseTensor(f, stride=1, manager=m)).feats.sum().backward()

    try:
        sp = best(run_spconv, reps)
    except Exception as e:  # noqa: BLE001
        return {"case": "backend/spconv_subm_k3_32", "available": False,
                "error": f"forward+backward failed: {type(e).__name__}: {e}"[:300]}
    me = best(run_ours, reps)
    return {"case": "backend/spconv_subm_k3_32", "available": True, "n": len(c), "baseline": "spconv",
            "candidate": "pairs", "baseline_s": sp[0], "candidate_s": me[0], "ratio": sp[0] / me[0]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", choices=("scannet", "synthetic"), default="scannet")
    p.add_argument("--points", type=int, default=None, help="subsample the scene to this many points")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--skip-layers", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    name, xyz, rgb = _scene(args.scene, args.points)
    v = voxelize(xyz, 0.05)
    x1 = v.sparse_tensor(torch.zeros(v.n_voxels, 3))
    header = {"case": "scene", "scene": name, "n_points": len(xyz), "n_voxels": v.n_voxels,
              "voxels_per_stride": {s: int(x1.manager.coords(s).shape[0]) for s in (1, 2, 4, 8, 16)},
              "threads": args.threads, "torch": torch.__version__}
    print(json.dumps(header), flush=True)
    if not args.skip_layers:
        for rec in _layer_cases(x1, args.reps):
            print(json.dumps(rec), flush=True)
    print(json.dumps(_network_case(xyz, rgb, args.reps)), flush=True)
    print(json.dumps(_spconv_case(x1, args.reps)), flush=True)


if __name__ == "__main__":
    main()
