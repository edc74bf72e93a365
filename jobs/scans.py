"""LogoSP on your own scans: a folder of point clouds (and posed RGB-D frames) in, segmented
clouds out.

    ray job submit --working-dir . -- python jobs/scans.py --root /data/my_scans \
        --out /data/runs/my_scans --classes 12 --weights /models/dinov2_vits14_pretrain.pth

``--root`` holds ``<scan>.ply|.pcd|.las|.laz|.npy`` files, optionally ``<scan>/`` folders of
posed frames (``color/``, ``depth/``, ``trajectory.log``, ``intrinsic.json``, Open3D's
conventions) and ``<scan>.labels.npy`` files (evaluation only). ``--weights`` is needed only
when scans have frames. Writes ``OUT/pred/<scan>.ply`` and ``.npy``, ``OUT/metrics.json`` and
``OUT/failures.json``; each stage skips what is done, so the same command resumes. Exit
status 1 when more scans failed than ``--max-failed`` allows, 2 on a bad argument.
"""

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout too

from logosp.exceptions import LogospError  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--root", required=True, help="folder of <scan>.ply|.pcd|.las|.laz|.npy")
    ap.add_argument("--out", required=True, help="output folder (a rerun resumes)")
    ap.add_argument("--classes", type=int, required=True, help="number of classes N")
    ap.add_argument("--weights", default=None,
                    help="DINOv2 ViT-S/14 checkpoint (.pth or Hugging Face folder); needed "
                         "only when scans have frames")
    ap.add_argument("--preset", default="scans-paper", help="scans-paper or scans-authors_code")
    ap.add_argument("--device", default=None, help="feature/prediction device, e.g. cuda")
    ap.add_argument("--workers", type=int, default=2, help="per-scan Ray tasks in flight")
    ap.add_argument("--train-workers", type=int, default=1, help="Ray Train workers")
    ap.add_argument("--gpu", action="store_true", help="train on GPUs (nccl)")
    ap.add_argument("--grouper", choices=("sparse", "dense", "kmeans"), default="sparse")
    ap.add_argument("--frame-stride", type=int, default=1, help="use every Nth frame")
    ap.add_argument("--max-failed", type=int, default=0,
                    help="scans allowed to fail before the exit status is 1 (default 0)")
    ap.add_argument("--views", type=int, default=10, metavar="N",
                    help="write OUT/views/<scan>.html (logosp view pages) for the first N "
                         "segmented scans (default 10; 0: none)")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="config override, e.g. segment.epochs=100")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from logosp.pipeline.scans import run_scans_job

    try:
        result = run_scans_job(args.root, args.out, classes=args.classes, weights=args.weights,
                               preset=args.preset, overrides=args.overrides,
                               device=args.device, workers=args.workers,
                               train_workers=args.train_workers, use_gpu=args.gpu,
                               grouper=args.grouper, frame_stride=args.frame_stride,
                               n_views=args.views)
    except LogospError as exc:
        print(f"scans: error: {exc}", file=sys.stderr)
        return 2
    n_failed = result["scans"]["n_failed"]
    if n_failed > args.max_failed:
        print(f"scans: {n_failed} scan(s) failed (--max-failed {args.max_failed}); see "
              f"{Path(args.out) / 'failures.json'}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
