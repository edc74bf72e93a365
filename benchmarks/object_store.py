"""Benchmark a job on local disk vs on an S3-compatible server on loopback (moto's server
mode, the ``[test]`` extra): the demo job on 12 rooms (its prepare stage writes the 12
scenes), one in ``--out DIR`` and one in ``--out s3://bucket/...``.

Usage::

    python benchmarks/object_store.py [--scenes 12] [--points 4000]

Both runs are in this process (``workers=0``: the stages, not Ray's scheduling, are
measured), one after the other with the same seed. Prints one JSON line:
``{"case", "local": {stage: seconds}, "s3": {stage: seconds}, "ratio" (s3 / local total),
"bytes": {"local_written", "s3_uploaded", "s3_downloaded", "s3_requests"}, "same_metrics"}``.
Bytes on S3 are counted at the object layer (:class:`logosp.utils.fs.RemotePath`'s uploads
and reads); locally, the bytes of the files the job left.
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
os.environ.setdefault("LOGOSP_NO_PROGRESS", "1")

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
    return counts


def _stages(m: dict) -> dict:
    return {k: v["seconds"] for k, v in m["stages"].items() if "seconds" in v}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--points", type=int, default=4000)
    args = ap.parse_args(argv)
    from logosp.pipeline.demo import run_demo

    tmp = Path(tempfile.mkdtemp(prefix="logosp_bench_s3_"))
    proc, log = _moto(tmp)
    try:
        kw = dict(n_scenes=args.scenes, n_val=2, n_points=args.points, n_frames=3,
                  image_size=(60, 80), overrides=TINY, model_planes=(8, 16, 16, 16),
                  verbose=False)
        t = time.perf_counter()
        local = run_demo(tmp / "local", **kw)
        local_s = time.perf_counter() - t
        counts = _count_objects()
        t = time.perf_counter()
        remote = run_demo("s3://bench/demo", **kw)
        s3_s = time.perf_counter() - t
        written = sum(p.stat().st_size for p in (tmp / "local").rglob("*") if p.is_file())
        keys = ("OA", "mAcc", "mIoU", "per_class_iou")
        print(json.dumps({
            "case": f"demo_job_{args.scenes}_rooms_local_vs_loopback_s3",
            "n_scenes": args.scenes, "n_points": args.points,
            "local": {"total_s": round(local_s, 2), **_stages(local)},
            "s3": {"total_s": round(s3_s, 2), **_stages(remote)},
            "ratio": round(s3_s / local_s, 3),
            "bytes": {"local_written": written, **counts},
            "same_metrics": {k: local[k] for k in keys} == {k: remote[k] for k in keys},
        }))
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        log.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
