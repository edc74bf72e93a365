"""Benchmark the jobs on local disk vs on an S3-compatible server on loopback (moto's server
mode, the ``[test]`` extra): the demo job on 12 rooms (its prepare stage writes the 12
scenes), one in ``--out DIR`` and one in ``--out s3://bucket/...``; and the nuScenes job on
v1.0-mini in its release layout (four keyframes of 3,000 points made from the real sample in
``../shared/data/nuscenes_demo``, with its six camera JPEGs at 1/8 size and lidarseg; a
random ViT-S/14), once with ``--root``/``--out``/``--weights`` local and once all three in
the bucket.

Usage::

    python benchmarks/object_store.py [--job both|demo|nuscenes] [--scenes 12] [--points 4000]

Both runs of a job are in this process (``workers=0``: the stages, not Ray's scheduling,
are measured; one torch thread, so the two runs compute the same sums), one after the other
with the same seed. Prints one JSON line per job:
``{"case", "local": {stage: seconds}, "s3": {stage: seconds}, "ratio" (s3 / local total),
"bytes": {"local_written", "s3_uploaded", "s3_downloaded", "s3_requests"}, "same_metrics"}``.
Bytes on S3 are counted at the object layer (:class:`logosp.utils.fs.RemotePath`'s uploads
and reads; the nuScenes dataset's and weights' own upload before the run is not counted);
locally, the bytes of the files the job left.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))  # _layouts: the datasets' published layouts
os.environ.setdefault("LOGOSP_NO_PROGRESS", "1")
os.environ.setdefault("LOGOSP_TORCH_THREADS", "1")
SHARED = REPO.parent / "shared" / "data"
#: The nuScenes job's training settings: as the object-store test's (tiny, one CPU).
NUSCENES_SETS = ["distill.epochs=1", "segment.epochs=2", "growing.rounds=2",
                 "growing.epochs_per_round=1", "growing.m_first=16", "growing.m_last=12",
                 "grouper.n_groups=10", "projection.input_size=112x154",
                 "distill.batch_size=2", "segment.batch_size=2",
                 "superpoints.cluster_radius=1.0", "superpoints.min_points=3"]

TINY = ["distill.epochs=1", "segment.epochs=1", "growing.rounds=1",
        "growing.epochs_per_round=1", "growing.m_first=16", "growing.m_last=12",
        "grouper.n_groups=12", "distill.batch_size=2", "segment.batch_size=2"]


def _moto(tmp: Path):
    """A moto server on a free loopback port and the environment that points at it."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = open(tmp / "moto.log", "w")  # noqa: SIM115 - closed with the process
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p",
                             str(port)], stdout=log, stderr=subprocess.STDOUT)
    endpoint = f"http://127.0.0.1:{port}"
    for _ in range(200):
        try:
            urllib.request.urlopen(endpoint + "/moto-api/", timeout=2)
            break
        except OSError:
            time.sleep(0.3)
    env = {"AWS_ENDPOINT_URL": endpoint, "AWS_ACCESS_KEY_ID": "bench",
           "AWS_SECRET_ACCESS_KEY": "bench", "AWS_REGION": "us-east-1",
           "AWS_EC2_METADATA_DISABLED": "true"}
    os.environ.update(env)
    import pyarrow.fs as pafs

    pafs.S3FileSystem(endpoint_override=f"127.0.0.1:{port}", scheme="http",
                      region="us-east-1", allow_bucket_creation=True).create_dir("bench")
    return proc, log


def _count_objects():
    """Wrap RemotePath's upload and read so every byte through the object layer counts."""
    from logosp.utils import fs

    counts = {"s3_uploaded": 0, "s3_downloaded": 0, "s3_requests": 0}
    write, open_ = fs.RemotePath.write_bytes, fs.RemotePath.open

    def counted_write(self, data):
        counts["s3_uploaded"] += len(data)
        counts["s3_requests"] += 1
        return write(self, data)

    class Counted:
        def __init__(self, fh):
            self._fh = fh

        def read(self, *a):
            b = self._fh.read(*a)
            counts["s3_downloaded"] += len(b)
            return b

        def __getattr__(self, name):
            return getattr(self._fh, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._fh.close()

    def counted_open(self, mode="rb", **kw):
        counts["s3_requests"] += 1
        return Counted(open_(self, mode, **kw)) if mode == "rb" else open_(self, mode, **kw)

    fs.RemotePath.write_bytes, fs.RemotePath.open = counted_write, counted_open

    def restore():
        fs.RemotePath.write_bytes, fs.RemotePath.open = write, open_

    return counts, restore


def _stages(m: dict) -> dict:
    return {k: v["seconds"] for k, v in m["stages"].items() if "seconds" in v}


_KEYS = ("OA", "mAcc", "mIoU", "per_class_iou")


def _record(case: str, local: dict, local_s: float, remote: dict, s3_s: float,
            local_dir: Path, counts: dict, **extra) -> dict:
    written = sum(p.stat().st_size for p in local_dir.rglob("*") if p.is_file())
    return {"case": case, **extra,
            "local": {"total_s": round(local_s, 2), **_stages(local)},
            "s3": {"total_s": round(s3_s, 2), **_stages(remote)},
            "ratio": round(s3_s / local_s, 3),
            "bytes": {"local_written": written, **counts},
            "same_metrics": {k: local[k] for k in _KEYS} == {k: remote[k] for k in _KEYS}}


def _demo(tmp: Path, args) -> dict:
    from logosp.pipeline.demo import run_demo

    kw = dict(n_scenes=args.scenes, n_val=2, n_points=args.points, n_frames=3,
              image_size=(60, 80), overrides=TINY, model_planes=(8, 16, 16, 16),
              verbose=False)
    t = time.perf_counter()
    local = run_demo(tmp / "local", **kw)
    local_s = time.perf_counter() - t
    counts, restore = _count_objects()
    try:
        t = time.perf_counter()
        remote = run_demo("s3://bench/demo", **kw)
        s3_s = time.perf_counter() - t
    finally:
        restore()
    return _record(f"demo_job_{args.scenes}_rooms_local_vs_loopback_s3", local, local_s,
                   remote, s3_s, tmp / "local", counts, n_scenes=args.scenes,
                   n_points=args.points)


def _nuscenes_job(args) -> tuple:
    """``jobs/nuscenes.py ARGS`` in this process: ``(exit status, seconds)``."""
    import contextlib
    import io

    from logosp.cli.run import job_main

    t = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        rc = job_main("nuscenes", [str(a) for a in args])
    return rc, time.perf_counter() - t


def _nuscenes(tmp: Path) -> dict:
    import _layouts as layouts

    from logosp.utils import fs

    root = layouts.nuscenes_raw(SHARED, tmp / "nuscenes")
    weights = layouts.random_vits14(tmp / "dinov2_vits14.pth")
    for p in sorted(root.rglob("*")):
        if p.is_file():
            fs.write_bytes(f"s3://bench/nuscenes/{p.relative_to(root).as_posix()}",
                           p.read_bytes())
    fs.write_bytes(f"s3://bench/w/{weights.name}", weights.read_bytes())
    common = ["--seed", 0, "--workers", 0, "--train-workers", 0,
              *[a for o in NUSCENES_SETS for a in ("--set", o)]]
    rc, local_s = _nuscenes_job(["--root", root, "--out", tmp / "nus_local", "--weights",
                                 weights, *common])
    if rc != 0:
        raise SystemExit(f"the local nuScenes job failed (exit {rc})")
    counts, restore = _count_objects()
    try:
        rc, s3_s = _nuscenes_job(["--root", "s3://bench/nuscenes", "--out",
                                  "s3://bench/nus_out", "--weights",
                                  f"s3://bench/w/{weights.name}", *common])
    finally:
        restore()
    if rc != 0:
        raise SystemExit(f"the nuScenes job on S3 failed (exit {rc})")
    local = json.loads((tmp / "nus_local" / "metrics.json").read_text())
    remote = json.loads(fs.as_path("s3://bench/nus_out/metrics.json").read_text())
    dataset = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    return _record("nuscenes_mini_job_local_vs_loopback_s3", local, local_s, remote, s3_s,
                   tmp / "nus_local", counts, n_keyframes=local["n_train_scenes"]
                   + local["n_eval_scenes"], dataset_bytes=dataset,
                   weights_bytes=weights.stat().st_size)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--job", choices=("both", "demo", "nuscenes"), default="both")
    ap.add_argument("--scenes", type=int, default=12, help="demo rooms")
    ap.add_argument("--points", type=int, default=4000, help="points per demo room")
    args = ap.parse_args(argv)
    from logosp.utils.threads import limit_torch_threads

    limit_torch_threads()
    if args.job != "demo" and not (SHARED / "nuscenes_demo").is_dir():
        print(json.dumps({"case": "nuscenes_mini_job_local_vs_loopback_s3",
                          "skipped": f"no {SHARED / 'nuscenes_demo'}"}))
        if args.job == "nuscenes":
            return 0
        args.job = "demo"
    tmp = Path(tempfile.mkdtemp(prefix="logosp_bench_s3_"))
    proc, log = _moto(tmp)
    try:
        if args.job in ("both", "demo"):
            print(json.dumps(_demo(tmp, args)), flush=True)
        if args.job in ("both", "nuscenes"):
            print(json.dumps(_nuscenes(tmp)), flush=True)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        log.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
