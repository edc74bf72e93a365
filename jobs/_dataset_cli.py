"""Shared command line of the dataset jobs (scannet, s3dis, nuscenes)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout too

from logosp.exceptions import LogospError  # noqa: E402


def main(dataset: str, doc: str, argv=None) -> int:
    from logosp.pipeline.dataset import run_dataset_job

    ap = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    ap.add_argument("--root", required=True, help=f"the {dataset} dataset folder")
    ap.add_argument("--out", required=True, help="output folder (a rerun resumes)")
    ap.add_argument("--weights", required=True,
                    help="DINOv2 ViT-S/14 checkpoint (.pth or Hugging Face folder)")
    ap.add_argument("--preset", default=f"{dataset}-paper",
                    help=f"{dataset}-paper or {dataset}-authors_code")
    ap.add_argument("--format", default=None, help="reader format (detected by default)")
    ap.add_argument("--device", default=None, help="feature extraction device, e.g. cuda")
    ap.add_argument("--workers", type=int, default=2, help="per-scene Ray tasks in flight")
    ap.add_argument("--train-workers", type=int, default=1, help="Ray Train workers")
    ap.add_argument("--gpu", action="store_true", help="train on GPUs (nccl)")
    ap.add_argument("--grouper", choices=("sparse", "dense", "kmeans"), default="sparse")
    ap.add_argument("--views", type=int, default=10, metavar="N",
                    help="write OUT/views/<scene>.html for the first N evaluated scenes "
                         "(logosp view pages; 0: none)")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="config override, e.g. segment.epochs=100")
    args = ap.parse_args(argv)
    try:
        run_dataset_job(dataset, args.root, args.out, preset=args.preset,
                        overrides=args.overrides, fmt=args.format, weights=args.weights,
                        device=args.device, workers=args.workers,
                        train_workers=args.train_workers, use_gpu=args.gpu,
                        grouper=args.grouper, n_views=args.views)
    except LogospError as exc:
        print(f"{dataset}: error: {exc}", file=sys.stderr)
        return 2
    return 0
