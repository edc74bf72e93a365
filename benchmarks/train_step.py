"""Where a training step of Res16FPN18 spends its time, and today's code against a baseline.

On the real ScanNet sample (``../shared/data/scannet/scene0000_00``, 81,369 points, 5 cm
voxels, the authors' distillation augmentation), one JSON line per case:

``--profile`` (default)
    One distillation step and one segmentation step (cosine logits to 20 trained centroids,
    the class-balanced loss, as the demo) at the demo's widths (16, 32, 64, 128) and the
    paper's (32, 64, 128, 256), broken into: voxelisation (augment, voxelise, per-voxel
    inputs and targets), kernel maps (every map the network uses and the upsampling matrix,
    on a fresh coordinate manager), each convolution's and batch norm's forward and backward
    (timed on its own, on the inputs it sees in the network), the loss with the head (forward
    and backward), the optimiser step, and the whole step. Each convolution's achieved
    GFLOP/s (``2 * pairs * C_in * C_out`` a pass, the backward counts its two products) is
    printed beside this machine's dense float32 GEMM rate (2048 x 2048 ``torch.mm``)
    measured in the same run: the physical limit of this arithmetic.
``--compare REF``
    Whole steps of the package at git ``REF`` (exported with ``git archive`` into a
    temporary folder, nothing in the checkout changes) against the working tree, in
    alternating subprocesses (``--rounds`` each), both through their own entry-point policy
    (``logosp.utils.threads.limit_torch_threads``), and the working tree on one thread:
    ratios of the best CPU seconds and of the best wall seconds.
``--parts``
    The changes of the third pass and after, each in this process, alternating, at the entry
    points' thread count: the 5x5x5 stem (its kernel map built, forward and backward) by the
    pairs and by the gather algorithm (``"auto"``'s choice on CPU), the pairs' sums of the
    3x3x3 stages by ``index_add_`` and by the 0/1 CSR product (with its one-off build), the
    FPN upsampling's backward by the transposed COO product and by a CSR transpose (built
    per batch; not taken), and the segmentation loss's forward and backward with the head's ``h R^T``
    as its own product and folded into the laterals.
``--demo REF``
    The default demo end to end (``python jobs/demo.py``, no ScanNet needed), git ``REF``'s
    ``logosp`` and ``jobs`` against the working tree, alternating (``--rounds`` pairs, each
    in a fresh output folder): the seconds of its distillation epochs and of its
    segmentation epochs (the job's epoch lines), their sum, the whole run's wall time and
    the held-out metrics, each on its own policy's thread count, and the ratios of the
    sums: the issue's "distillation plus segmentation on the demo's schedule".
``--ops``
    torch's profiler over ``--reps`` whole steps of each phase at the demo's widths, on one
    thread, on the ScanNet sample and on a demo batch (two generated 20,000-point rooms,
    stand-in targets and pseudo-labels as for ScanNet; no ScanNet needed for it): each
    phase's 12 operators by self CPU time, per step, with their calls per step.
``--threads``
    Distillation and segmentation steps (demo and paper widths) at 1 thread and at all the cores this
    process may use (OpenMP threads waiting passively, logosp's policy; spinning; and
    spinning ``GOMP_SPINCOUNT=10000`` times, ~0.1 ms, before they sleep), with the machine
    as it is ("idle") and beside a busy process (a 2-thread GEMM loop), each in a fresh
    subprocess configured by ``LOGOSP_TORCH_THREADS``, ``OMP_WAIT_POLICY`` and
    ``GOMP_SPINCOUNT``: wall-time speedups over one thread.

Times are the best of ``--reps`` after one warm-up. The profile's parts (``*_s``), its
GFLOP/s and the GEMM rate are this process's CPU seconds on one thread (much less inflated
than wall time on a shared machine; ``step_wall_s`` is the wall time beside ``step_s``); the
comparisons give both (CPU seconds sum the threads).

Usage: python benchmarks/train_step.py [--profile] [--compare REF] [--demo REF] [--ops] [--threads] [--parts] [--reps 3]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _timing import best  # this folder

ROOT = Path(__file__).resolve().parents[1]
SCANNET = ROOT.parent / "shared" / "data" / "scannet" / "scene0000_00"
DEMO_PLANES = (16, 32, 64, 128)
PAPER_PLANES = (32, 64, 128, 256)


def _scene():
    import numpy as np

    vert = np.load(SCANNET / "vert.npy")
    labels = np.load(SCANNET / "sem_label_nyu40.npy").astype(np.int64)
    xyz, rgb = vert[:, :3].astype(np.float32), vert[:, 3:6].astype(np.uint8)
    # Stand-ins of the right shapes: projected 384-d float16 targets (a third of the points
    # unseen) and pseudo-labels in 0..19 (-1 = unannotated).
    rng = np.random.default_rng(1)
    target = rng.standard_normal((len(xyz), 384)).astype(np.float16)
    has_view = rng.random(len(xyz)) > 0.3
    pseudo = np.where(labels > 0, labels % 20, -1)
    return xyz, rgb, target, has_view, pseudo


def _demo_scenes():
    """Two generated rooms of the demo's size (20,000 points each, the demo's batch of two),
    with stand-in targets and pseudo-labels as :func:`_scene`'s."""
    import numpy as np

    from logosp.data.synthetic import make_room

    rng = np.random.default_rng(1)
    out = []
    for seed in (0, 1):
        room = make_room(seed, n_points=20000, n_frames=0)
        target = rng.standard_normal((len(room.xyz), 384)).astype(np.float16)
        has_view = rng.random(len(room.xyz)) > 0.3
        out.append((room.xyz, room.rgb, target, has_view, np.where(room.labels >= 0, room.labels % 20, -1),
                    room.name))
    return out


class _Steps:
    """A distillation and a segmentation step of one network on the ScanNet sample (or, with
    ``demo``, on a batch of two generated demo rooms), written against the API that the
    baseline and today's package share."""

    def __init__(self, planes, seed: int = 0, demo: bool = False):
        import numpy as np
        import torch

        from logosp.models import Res16FPN18
        from logosp.training import (DistillItem, SegmentItem, balanced_class_weights, make_adam)

        scenes = _demo_scenes() if demo else [_scene() + ("scene0000_00",)]
        self.distill_items = [DistillItem(xyz=xyz, rgb=rgb, target=t, has_view=v, name=name)
                              for xyz, rgb, t, v, _, name in scenes]
        self.segment_items = [SegmentItem(xyz=xyz, rgb=rgb, labels=y, name=name)
                              for xyz, rgb, _, _, y, name in scenes]
        pseudo = np.concatenate([sc[4] for sc in scenes])
        torch.manual_seed(seed)
        self.net = Res16FPN18(planes=tuple(planes))
        g = torch.Generator().manual_seed(2)
        self.centroids = torch.nn.Parameter(torch.nn.functional.normalize(torch.randn(20, 384, generator=g), dim=1))
        counts = np.bincount(pseudo[pseudo >= 0], minlength=20)
        self.class_weights = torch.from_numpy(balanced_class_weights(counts, 0.5))
        self.opt = make_adam(list(self.net.parameters()) + [self.centroids], 1e-3)
        self.rng = np.random.default_rng(seed)

    def distill_batch(self):
        from logosp.training import prepare_distill_batch

        return prepare_distill_batch(self.distill_items, random_state=self.rng)

    def segment_batch(self):
        from logosp.training import prepare_segment_batch

        return prepare_segment_batch(self.segment_items, 20, random_state=self.rng)

    def distill_loss(self, batch):
        # The path distill() takes: the fused loss where the package has it.
        import logosp.training as T

        if hasattr(T, "cosine_loss"):
            return T.cosine_loss(self.net(batch.inputs, dot_with=batch.target_sum), batch)
        return T.distillation_loss(self.net(batch.inputs), batch)

    def segment_loss(self, batch):
        from logosp.training import logit_loss

        return logit_loss(self.net(batch.inputs, cosine_to=self.centroids, scale=5.0), batch, self.class_weights)

    def step(self, phase: str) -> None:
        batch = self.distill_batch() if phase == "distill" else self.segment_batch()
        loss = self.distill_loss(batch) if phase == "distill" else self.segment_loss(batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()


def _gemm_rate(reps: int) -> float:
    """Dense float32 GEMM GFLOP/s (2048 x 2048 x 2048) per CPU second, at torch's current
    thread count."""
    import torch

    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    _, cpu = best(lambda: a @ b, reps)
    return 2 * 2048**3 / cpu / 1e9


def _layer_inputs(net, batch):
    """Each SparseConv3d / SparseBatchNorm of ``net`` with the input it sees in the network."""
    from logosp.models import SparseBatchNorm, SparseConv3d

    seen = []
    hooks = [m.register_forward_hook(lambda mod, args, out, name=name: seen.append((name, mod, args[0])))
             for name, m in net.named_modules() if isinstance(m, (SparseConv3d, SparseBatchNorm))]
    try:
        net(batch.inputs)
    finally:
        for h in hooks:
            h.remove()
    return seen


def _profile(planes, reps: int, gemm: float) -> list[dict]:
    import torch

    from logosp.models import SparseConv3d, SparseTensor

    s = _Steps(planes)
    recs = []
    for phase in ("distill", "segment"):
        prep = s.distill_batch if phase == "distill" else s.segment_batch
        batch = prep()
        n_vox = batch.voxels.n_voxels
        rec = {"case": f"profile/{phase}", "planes": list(planes), "n_points": batch.voxels.n_points,
               "n_voxels": n_vox, "gemm_gflops": round(gemm, 1)}
        rec["voxelisation_s"] = best(prep, reps)[1]
        layers = _layer_inputs(s.net, batch)
        coords = batch.inputs.manager.coords(1)
        keys = sorted({(x.stride, x.stride * m.stride, m.kernel_size, m.dilation)
                       for _, m, x in layers if isinstance(m, SparseConv3d)})

        def maps():
            m = SparseTensor(batch.inputs.feats, coords).manager
            for k in keys:
                m.kernel_map(*k)
            m.upsampling_matrix(tuple(s.net.STRIDES))

        rec["kernel_maps_s"] = best(maps, reps)[1]
        per_layer, conv_f, conv_b, conv_flop_f, conv_flop_b, bn_f, bn_b = [], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        g = torch.Generator().manual_seed(3)
        for name, mod, x in layers:
            xin = SparseTensor(x.feats.detach().clone().requires_grad_(x.feats.requires_grad), stride=x.stride,
                               manager=x.manager)
            out = mod(xin)
            grad = torch.randn(out.feats.shape, generator=g)
            fwd = best(lambda: mod(xin), reps)[1]

            def fb():
                mod.zero_grad(set_to_none=True)
                if xin.feats.grad is not None:
                    xin.feats.grad = None
                mod(xin).feats.backward(grad)

            bwd = max(best(fb, reps)[1] - fwd, 0.0)
            r = {"layer": name, "stride": x.stride, "n_in": int(x.feats.shape[0]), "fwd_s": round(fwd, 5),
                 "bwd_s": round(bwd, 5)}
            if isinstance(mod, SparseConv3d):
                key = (x.stride, x.stride * mod.stride, mod.kernel_size, mod.dilation)
                if mod.transposed:
                    key = (x.stride // mod.stride, x.stride, mod.kernel_size, mod.dilation)
                km = x.manager.kernel_map(*key)
                flop = 2.0 * km.n_pairs * mod.in_channels * mod.out_channels
                n_prod = 2 if x.feats.requires_grad else 1
                r.update(kind=f"conv k{mod.kernel_size} s{mod.stride} {mod.in_channels}->{mod.out_channels}",
                         pairs=km.n_pairs, fwd_gflops=round(flop / fwd / 1e9, 2),
                         bwd_gflops=round(n_prod * flop / max(bwd, 1e-9) / 1e9, 2))
                conv_f, conv_b = conv_f + fwd, conv_b + bwd
                conv_flop_f, conv_flop_b = conv_flop_f + flop, conv_flop_b + n_prod * flop
            else:
                r["kind"] = "batch norm"
                bn_f, bn_b = bn_f + fwd, bn_b + bwd
            per_layer.append(r)
        hidden = s.net.forward_hidden(batch.inputs).detach().requires_grad_(True)

        def head_loss():
            if phase == "distill":
                from logosp.training import cosine_loss

                loss = cosine_loss(_fused_dots(s.net, hidden, batch.target_sum), batch)
            else:
                from logosp.training import logit_loss

                loss = logit_loss(_fused_logits(s.net, hidden, s.centroids), batch, s.class_weights)
            loss.backward()

        rec["head_and_loss_s"] = best(head_loss, reps)[1]
        loss = s.distill_loss(batch) if phase == "distill" else s.segment_loss(batch)
        s.opt.zero_grad(set_to_none=True)
        loss.backward()
        rec["optimizer_s"] = best(s.opt.step, reps)[1]
        rec["step_wall_s"], rec["step_s"] = best(lambda: s.step(phase), reps)
        rec.update(conv_fwd_s=round(conv_f, 4), conv_bwd_s=round(conv_b, 4), batch_norm_fwd_s=round(bn_f, 4),
                   batch_norm_bwd_s=round(bn_b, 4),
                   conv_fwd_gflops=round(conv_flop_f / max(conv_f, 1e-9) / 1e9, 2),
                   conv_bwd_gflops=round(conv_flop_b / max(conv_b, 1e-9) / 1e9, 2),
                   conv_share_of_gemm=round(((conv_flop_f + conv_flop_b) / max(conv_f + conv_b, 1e-9) / 1e9) / gemm, 3),
                   layers=per_layer)
        recs.append(rec)
    return recs


def _head_factors(net, hidden):
    """``Q, b_perp, u, |f|`` of :meth:`Res16FPN18.forward`'s fused heads, from hidden features."""
    import torch

    W, b = net.head.weight, net.head.bias
    Q, R = torch.linalg.qr(W)
    qb = Q.t() @ b
    b_perp = b - Q @ qb
    u = torch.addmm(qb, hidden, R.t())
    return Q, b_perp, u, torch.sqrt((u * u).sum(1, keepdim=True) + b_perp.dot(b_perp)).clamp_min(1e-12)


def _fused_logits(net, hidden, centroids):
    """The cosine logits of ``Res16FPN18(x, cosine_to=centroids, scale=5)`` from hidden features."""
    import torch

    c = torch.nn.functional.normalize(centroids, dim=1)
    Q, b_perp, u, norm = _head_factors(net, hidden)
    return (5.0 * torch.addmm(c @ b_perp, u, (c @ Q).t())) / norm


def _fused_dots(net, hidden, targets):
    """``Res16FPN18(x, dot_with=targets)`` from hidden features."""
    Q, b_perp, u, norm = _head_factors(net, hidden)
    return ((u * (targets @ Q)).sum(1) + targets @ b_perp) / norm[:, 0]


def _worker(args) -> None:
    """``--worker``: whole steps of the importable logosp, one JSON line."""
    from logosp.utils.threads import limit_torch_threads

    threads = limit_torch_threads()
    out = {"threads": threads}
    for planes in ((DEMO_PLANES, PAPER_PLANES) if args.planes == "both" else (DEMO_PLANES,)):
        s = _Steps(planes)
        for phase in args.phases.split(","):
            wall, cpu = best(lambda: s.step(phase), args.reps)
            out[f"{phase}_{planes[0]}"] = {"wall_s": wall, "cpu_s": cpu}
    print(json.dumps(out), flush=True)


def _run_worker(python_path: str | None, extra_env: dict, reps: int, phases: str, planes: str) -> dict:
    env = {**os.environ, **extra_env}
    if python_path is not None:
        env["PYTHONPATH"] = python_path
    cmd = [sys.executable, __file__, "--worker", "--reps", str(reps), "--phases", phases, "--planes", planes]
    # From the temporary folder the baseline's package shadows the editable install.
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=python_path or ROOT, timeout=1800)
    if res.returncode != 0:
        raise RuntimeError(f"worker failed: {res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _export(ref: str, into: str, *paths: str) -> None:
    """``paths`` of git ``ref`` written under ``into`` (``git archive``; the checkout is not
    touched)."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref, *paths], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", into], input=archive.stdout, check=True)


def _compare(ref: str, rounds: int, reps: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        _export(ref, tmp, "logosp")
        # The baseline and the working tree each through their own default policy, and the
        # working tree on one thread (the arithmetic alone; CPU seconds sum the threads).
        runs = (("baseline", tmp, {}), ("candidate", None, {}), ("candidate_1thread", None, {"LOGOSP_TORCH_THREADS": "1"}))
        best: dict = {who: {} for who, _, _ in runs}
        threads: dict = {}
        for _ in range(rounds):
            for who, path, env in runs:
                rec = _run_worker(path, env, reps, "distill,segment", "both")
                threads[who] = rec["threads"]
                for k, v in rec.items():
                    if isinstance(v, dict):
                        b = best[who].setdefault(k, dict(v))
                        b["wall_s"], b["cpu_s"] = min(b["wall_s"], v["wall_s"]), min(b["cpu_s"], v["cpu_s"])
        for k in best["candidate"]:
            b = best["baseline"][k]
            rec = {"case": f"compare/{k}", "baseline": ref, "baseline_threads": threads["baseline"],
                   "baseline_cpu_s": round(b["cpu_s"], 3), "baseline_wall_s": round(b["wall_s"], 3)}
            for who in ("candidate", "candidate_1thread"):
                c = best[who][k]
                rec.update({f"{who}_threads": threads[who], f"{who}_cpu_s": round(c["cpu_s"], 3),
                            f"{who}_wall_s": round(c["wall_s"], 3),
                            f"{who}_cpu_ratio": round(b["cpu_s"] / c["cpu_s"], 2),
                            f"{who}_wall_ratio": round(b["wall_s"] / c["wall_s"], 2)})
            print(json.dumps(rec), flush=True)


def _ops(steps: int, top: int) -> None:
    """torch's profile of whole steps at the demo's widths, on the ScanNet sample and on a
    demo batch: each phase's ``top`` operators by self CPU time, per step."""
    import torch
    from torch.profiler import ProfilerActivity, profile

    for where in ("scannet", "demo"):
        if where == "scannet" and not (SCANNET / "vert.npy").is_file():
            continue
        s = _Steps(DEMO_PLANES, demo=where == "demo")
        for phase in ("distill", "segment"):
            for _ in range(2):  # warm-up: allocator, lazy tables
                s.step(phase)
            t0 = time.perf_counter()
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                for _ in range(steps):
                    s.step(phase)
            wall = (time.perf_counter() - t0) / steps
            ev = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
            total = sum(e.self_cpu_time_total for e in ev)
            voxels = (s.distill_batch() if phase == "distill" else s.segment_batch()).voxels.n_voxels
            print(json.dumps({"case": f"ops/{where}/{phase}", "threads": torch.get_num_threads(), "voxels": voxels,
                              "step_wall_s_profiled": round(wall, 3),
                              "ops": [{"op": e.key, "self_cpu_s_per_step": round(e.self_cpu_time_total / 1e6 / steps, 4),
                                       "share": round(e.self_cpu_time_total / total, 3),
                                       "calls_per_step": round(e.count / steps, 1)} for e in ev[:top]]}),
                  flush=True)


_EPOCH = re.compile(r"^(distill|segment round \d+): epoch \d+/\d+ loss \S+ \(([\d.]+) s\)$", re.M)


def _demo_run(code: str | None, out: str) -> dict:
    """One default demo (``code``: an exported tree, None for the working tree) into
    ``out``: its epochs' seconds from the log, the wall time and the held-out metrics."""
    root = Path(code) if code else ROOT
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "LOGOSP_TORCH_THREADS")}
    if code:
        env["PYTHONPATH"] = code
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, str(root / "jobs" / "demo.py"), "--out", out], cwd=ROOT,
                         env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"demo failed ({code or 'working tree'}): {res.stderr[-2000:]}")
    log = res.stdout + res.stderr
    epochs = _EPOCH.findall(log)
    if not epochs:
        raise RuntimeError(f"no epoch lines in the demo's log ({code or 'working tree'})")
    distill = sum(float(t) for phase, t in epochs if phase == "distill")
    segment = sum(float(t) for phase, t in epochs if phase != "distill")
    m = json.loads((Path(out) / "metrics.json").read_text())
    return {"wall_s": round(wall, 1), "distill_epochs_s": round(distill, 1), "segment_epochs_s": round(segment, 1),
            "training_epochs_s": round(distill + segment, 1), "epochs": len(epochs),
            "torch_threads": m.get("torch_threads"),
            **{k: round(100 * float(m[k]), 1) for k in ("OA", "mAcc", "mIoU")}}


def _demo(ref: str, rounds: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        code = os.path.join(tmp, "code")
        os.mkdir(code)
        _export(ref, code, "logosp", "jobs")
        for r in range(rounds):
            pair = {}
            for who, path in (("baseline", code), ("candidate", None)):
                pair[who] = _demo_run(path, os.path.join(tmp, f"out-{who}-{r}"))
            b, c = pair["baseline"], pair["candidate"]
            print(json.dumps({"case": "demo", "round": r, "baseline": ref, **{f"baseline_{k}": v for k, v in b.items()},
                              **{f"candidate_{k}": v for k, v in c.items()},
                              **{f"{k}_ratio": round(b[k] / c[k], 2) for k in
                                 ("distill_epochs_s", "segment_epochs_s", "training_epochs_s", "wall_s")}}),
                  flush=True)


def _busy() -> subprocess.Popen:
    """A process keeping two threads busy with GEMMs until killed."""
    code = ("import torch; torch.set_num_threads(2); a = torch.randn(1024, 1024)\n"
            "while True: a @ a")
    return subprocess.Popen([sys.executable, "-c", code], env={**os.environ, "OMP_NUM_THREADS": "2"})


def _threads(reps: int) -> None:
    from logosp.utils.threads import available_cpus

    n = available_cpus()
    configs = {"1_thread": {"LOGOSP_TORCH_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"},
               f"{n}_threads_passive": {"LOGOSP_TORCH_THREADS": str(n), "OMP_WAIT_POLICY": "PASSIVE"},
               f"{n}_threads_spinning": {"LOGOSP_TORCH_THREADS": str(n), "OMP_WAIT_POLICY": "ACTIVE"},
               # libgomp spins GOMP_SPINCOUNT times (~100 per microsecond) before it sleeps
               f"{n}_threads_bounded_spin": {"LOGOSP_TORCH_THREADS": str(n), "OMP_WAIT_POLICY": "ACTIVE",
                                             "GOMP_SPINCOUNT": "10000"}}
    for load in ("idle", "busy"):
        busy = _busy() if load == "busy" else None
        try:
            if busy is not None:
                time.sleep(1.0)
            res = {k: _run_worker(None, env, reps, "distill,segment", "both") for k, env in configs.items()}
        finally:
            if busy is not None:
                busy.kill()
                busy.wait()
        for phase in (f"{ph}_{planes[0]}" for planes in (DEMO_PLANES, PAPER_PLANES)
                      for ph in ("distill", "segment")):
            rec = {"case": f"threads/{load}/{phase}", "cpus": n}
            one = res["1_thread"][phase]["wall_s"]
            for k in configs:
                rec[f"{k}_wall_s"] = round(res[k][phase]["wall_s"], 3)
                rec[f"{k}_speedup"] = round(one / res[k][phase]["wall_s"], 2)
            print(json.dumps(rec), flush=True)


def _parts(reps: int) -> None:
    """The stem by pairs (with its kernel map) against the gather algorithm, and the pairs'
    sums by ``index_add_`` against the 0/1 CSR product, in this process, alternating, at the
    entry points' thread count: CPU and wall seconds of the best of ``reps``."""
    import torch

    from logosp.models.conv import SparseConv3d
    from logosp.models.sparse import SparseTensor
    from logosp.utils.threads import limit_torch_threads

    limit_torch_threads()
    steps = _Steps(DEMO_PLANES)
    batch = steps.segment_batch()
    feats, coords = batch.inputs.feats, batch.inputs.coords
    stem = SparseConv3d(3, 32, 5)
    grad = torch.randn(coords.shape[0], 32)

    def stem_pass(algorithm):
        stem.algorithm = algorithm
        stem.zero_grad(set_to_none=True)
        stem(SparseTensor(feats, coords)).feats.backward(grad)  # a fresh map each pass

    times = {a: [] for a in ("pairs", "gather")}
    for _ in range(reps + 1):
        for a in times:
            times[a].append(_timed(lambda: stem_pass(a)))
    rec = {"case": "parts/stem_5x5x5_3to32", "threads": torch.get_num_threads(), "voxels": int(coords.shape[0])}
    for a, t in times.items():
        rec[f"{a}_cpu_s"], rec[f"{a}_wall_s"] = (round(min(x[i] for x in t[1:]), 4) for i in (0, 1))
    rec["wall_ratio"] = round(rec["pairs_wall_s"] / rec["gather_wall_s"], 2)
    print(json.dumps(rec), flush=True)

    manager = SparseTensor(feats, coords).manager
    for key, width in (((2, 2, 3, 1), 16), ((4, 4, 3, 1), 32), ((8, 8, 3, 1), 64)):
        km = manager.kernel_map(*key)
        _, pair_out, _ = km.batched
        rows = torch.randn(pair_out.numel(), width)
        target = torch.zeros(km.n_out, width)
        build = _timed(lambda: _csr_of(pair_out, km.n_out))
        A = _csr_of(pair_out, km.n_out)
        t_add, t_csr = [], []
        for _ in range(reps + 1):
            t_add.append(_timed(lambda: target.clone().index_add_(0, pair_out, rows)))
            t_csr.append(_timed(lambda: target.clone().addmm_(A, rows)))
        add, csr = min(t_add[1:], key=lambda x: x[1]), min(t_csr[1:], key=lambda x: x[1])
        print(json.dumps({"case": f"parts/scatter_stride{key[0]}_{width}ch", "threads": torch.get_num_threads(),
                          "pairs": int(pair_out.numel()), "index_add_wall_s": round(add[1], 4),
                          "csr_wall_s": round(csr[1], 4), "csr_build_wall_s": round(build[1], 4),
                          "wall_ratio": round(add[1] / csr[1], 2)}), flush=True)
    _upsampling_parts(steps, batch, reps)


def _upsampling_parts(steps, batch, reps: int) -> None:
    """The FPN's upsampling backward by the transposed COO product (logosp's) and by a CSR
    transpose (built once per batch, then its product: measured, not taken), and the
    segmentation loss's forward
    and backward with the head's ``h R^T`` as an n x hidden x hidden product (before) and
    folded into the laterals (``Res16FPN18(x, cosine_to=...)``): best of ``reps``, this
    process, alternating."""
    import torch

    from logosp.models.sparse import SparseTensor
    from logosp.training import logit_loss

    x = batch.inputs
    manager = SparseTensor(x.feats, x.coords).manager
    S, S_coo = manager.upsampling_matrix((2, 4, 8, 16))
    grad = torch.randn(S.shape[0], 128)

    def csr_pass():
        # the transpose built as a CSR matrix (a stable sort of the entries by column, as a
        # batch would build it once for its backward pass), then its row-parallel product
        import warnings

        crow, cols, vals = S.crow_indices(), S.col_indices(), S.values()
        rows = torch.repeat_interleave(torch.arange(S.shape[0]), crow.diff())
        order = torch.argsort(cols, stable=True)
        crow_t = torch.zeros(S.shape[1] + 1, dtype=torch.int64)
        crow_t[1:] = torch.bincount(cols, minlength=S.shape[1]).cumsum(0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            St = torch.sparse_csr_tensor(crow_t, rows[order], vals[order], (S.shape[1], S.shape[0]))
        return St @ grad

    t_coo, t_csr = [], []
    for _ in range(reps + 1):
        t_coo.append(_timed(lambda: torch.sparse.mm(S_coo.t(), grad)))
        t_csr.append(_timed(csr_pass))
    coo, csr = min(t_coo[1:], key=lambda v: v[1]), min(t_csr[1:], key=lambda v: v[1])
    diff = float((torch.sparse.mm(S_coo.t(), grad) - csr_pass()).abs().max())
    print(json.dumps({"case": "parts/upsampling_backward", "threads": torch.get_num_threads(),
                      "voxels": int(S.shape[0]), "nonzeros": int(S.values().numel()),
                      "coo_transpose_wall_s": round(coo[1], 4),
                      "csr_transpose_build_and_product_wall_s": round(csr[1], 4),
                      "wall_ratio": round(coo[1] / csr[1], 2), "max_abs_diff": diff}), flush=True)

    net = steps.net

    def unfolded():
        h = net.forward_hidden(batch.inputs)
        W, b = net.head.weight, net.head.bias
        Q, R = torch.linalg.qr(W)
        qb = Q.t() @ b
        b_perp = b - Q @ qb
        u = torch.addmm(qb, h, R.t())
        norm = torch.sqrt((u * u).sum(1, keepdim=True) + b_perp.dot(b_perp)).clamp_min(1e-12)
        c = torch.nn.functional.normalize(steps.centroids, dim=1)
        return (5.0 * torch.addmm(c @ b_perp, u, (c @ Q).t())) / norm

    def folded():
        return net(batch.inputs, cosine_to=steps.centroids, scale=5.0)

    def step(fn):
        net.zero_grad(set_to_none=True)
        logit_loss(fn(), batch, steps.class_weights).backward()

    times = {"unfolded": [], "folded": []}
    for _ in range(reps + 1):
        for name, fn in (("unfolded", unfolded), ("folded", folded)):
            times[name].append(_timed(lambda: step(fn)))
    with torch.no_grad():
        logit_diff = float((unfolded() - folded()).abs().max())
    rec = {"case": "parts/segment_head_fold", "threads": torch.get_num_threads(), "voxels": int(S.shape[0])}
    for name, tt in times.items():
        best_ = min(tt[1:], key=lambda v: v[1])
        rec[f"{name}_cpu_s"], rec[f"{name}_wall_s"] = round(best_[0], 4), round(best_[1], 4)
    rec["wall_ratio"] = round(rec["unfolded_wall_s"] / rec["folded_wall_s"], 3)
    rec["max_abs_logit_diff"] = logit_diff
    print(json.dumps(rec), flush=True)


def _csr_of(index, n: int):
    """The (n, len(index)) 0/1 CSR matrix the convolutions sum their pairs with (as
    ``logosp.models.conv`` builds it): row ``index[j]`` holds column ``j``, in ``j`` order."""
    import warnings

    import torch

    crow = index.new_zeros(n + 1)
    crow[1:] = torch.bincount(index, minlength=n).cumsum(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, torch.argsort(index, stable=True),
                                       torch.ones(index.numel()), (n, index.numel()))


def _timed(fn) -> tuple:
    """(CPU seconds, wall seconds) of one call."""
    c, w = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - c, time.perf_counter() - w


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", action="store_true", help="the per-part breakdown (default without --compare/--threads)")
    p.add_argument("--compare", metavar="REF", help="whole steps of git REF's package against the working tree")
    p.add_argument("--demo", metavar="REF",
                   help="the default demo end to end, git REF's code against the working tree")
    p.add_argument("--ops", action="store_true",
                   help="torch's operator profile of whole steps, the ScanNet sample and a demo batch")
    p.add_argument("--threads", action="store_true", help="1 thread against all, idle and beside a busy process")
    p.add_argument("--parts", action="store_true",
                   help="the stem by pairs vs gather, the pairs' sums by index_add_ vs a CSR product")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--rounds", type=int, default=2, help="alternating subprocess pairs of --compare")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--phases", default="distill,segment", help=argparse.SUPPRESS)
    p.add_argument("--planes", default="both", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.demo:  # the demo's own rooms: no ScanNet needed
        _demo(args.demo, args.rounds)
    if args.ops:
        from logosp.utils.threads import limit_torch_threads

        limit_torch_threads(default=1)
        _ops(args.reps, 12)
    if (args.demo or args.ops) and not (args.compare or args.threads or args.parts or args.profile):
        return
    if not (SCANNET / "vert.npy").is_file():
        print(json.dumps({"case": "train_step", "skipped": "ScanNet sample not present"}), flush=True)
        return
    if args.worker:
        _worker(args)
        return
    if args.compare:
        _compare(args.compare, args.rounds, args.reps)
    if args.threads:
        _threads(args.reps)
    if args.parts:
        _parts(args.reps)
    if args.profile or not (args.compare or args.threads or args.parts):
        from logosp.utils.threads import limit_torch_threads

        limit_torch_threads(default=1)  # parts in CPU seconds: one thread
        gemm = _gemm_rate(args.reps)
        for planes in (DEMO_PLANES, PAPER_PLANES):
            for rec in _profile(planes, args.reps, gemm):
                print(json.dumps(rec), flush=True)


if __name__ == "__main__":
    main()
