"""The embedded demo, end to end and offline: procedural rooms -> projected 2D features ->
superpoints -> distillation -> segmentation rounds (growing + grouping in the
graph-frequency domain) -> evaluation.

    python jobs/demo.py --out out/demo [--scenes 20] [--seed 0] [--grouper sparse]
    ray job submit --working-dir . -- python jobs/demo.py --out /tmp/demo --workers 2
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout too

from logosp.exceptions import LogospError  # noqa: E402
from logosp.pipeline.demo import GROUPERS, run_demo  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output folder (created; reruns resume)")
    ap.add_argument("--scenes", type=int, default=20, help="number of rooms (default 20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--points", type=int, default=20000, help="points per room (default 20000)")
    ap.add_argument("--frames", type=int, default=6, help="RGB-D frames per room (default 6)")
    ap.add_argument("--image-size", default="120x160", metavar="HxW",
                    help="rendered frame size (default 120x160)")
    ap.add_argument("--grouper", choices=GROUPERS, default="sparse",
                    help="GFT sparse (kNN + ARPACK), GFT dense (exact eigh), or K-means")
    ap.add_argument("--val-scenes", type=int, default=None,
                    help="held-out rooms for the trained network (default scenes // 4)")
    ap.add_argument("--workers", type=int, default=0,
                    help="0: all in this process; N >= 1: N Ray tasks per stage and a Ray "
                         "Train group of N workers")
    ap.add_argument("--resume", action="store_true",
                    help="continue the training run in OUT/train after an interruption")
    ap.add_argument("--no-train", dest="train", action="store_false",
                    help="stop after grouping the projected features (no network)")
    ap.add_argument("--preset", default="demo-paper", help="demo-paper or demo-authors_code")
    ap.add_argument("--weights", default=None,
                    help="DINOv2 checkpoint (.pth or Hugging Face folder); default: the "
                         "weight-free handcrafted encoder")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="config override, e.g. grouper.n_groups=40")
    args = ap.parse_args(argv)
    try:
        h, w = (int(v) for v in args.image_size.lower().split("x"))
    except ValueError:
        ap.error(f"--image-size: expected HxW such as 120x160, got {args.image_size!r}")
    try:
        run_demo(args.out, n_scenes=args.scenes, n_val=args.val_scenes, seed=args.seed,
                 grouper=args.grouper, workers=args.workers, preset=args.preset,
                 overrides=args.overrides, weights=args.weights, train=args.train,
                 resume=args.resume, n_points=args.points, n_frames=args.frames,
                 image_size=(h, w))
    except LogospError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
