"""Shared command line of the dataset jobs (``jobs/<dataset>.py``).

A dataset job is three lines calling :func:`main` with the dataset's name; what differs per
dataset is in :data:`EXTRA_ARGS` (shortcuts for reader options, e.g. nuScenes' ``--version``)
and in the library (reader, presets, default splits). :func:`build_parser` is public so that
tests parse the cluster manifests' entrypoints with the job's own parser.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout too

from logosp.exceptions import LogospError  # noqa: E402

#: Per-dataset flags that set one reader option: (flag, option name, help).
EXTRA_ARGS = {
    "nuscenes": [("--version", "version",
                  "v1.0-mini, v1.0-trainval or v1.0-test (default: the one under --root)")],
}


def _option(text: str):
    """``KEY=VALUE`` with VALUE read as YAML (numbers, true/false, null, [a, b])."""
    import yaml

    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, e.g. frame_stride=10, got {text!r}")
    try:
        parsed = yaml.safe_load(value) if value.strip() else value
    except yaml.YAMLError:
        parsed = value
    return key.strip(), parsed


def build_parser(dataset: str, doc: str = "") -> argparse.ArgumentParser:
    """The argument parser of ``jobs/<dataset>.py``."""
    from logosp.pipeline.dataset import DEFAULT_SPLITS, GROUPERS

    train_split, eval_split = DEFAULT_SPLITS[dataset]
    ap = argparse.ArgumentParser(
        prog=f"jobs/{dataset}.py",
        description=(doc.strip().splitlines() or [f"LogoSP on {dataset}"])[0])
    ap.add_argument("--root", required=True, help=f"the {dataset} dataset folder, as published")
    ap.add_argument("--out", required=True,
                    help="output folder on a file system every Ray node sees (a rerun reuses "
                         "its store, features and superpoints)")
    ap.add_argument("--weights", default=None,
                    help="DINOv2 ViT-S/14 checkpoint (.pth or Hugging Face folder); required "
                         "when the dataset has camera images")
    ap.add_argument("--preset", default=f"{dataset}-paper",
                    help=f"{dataset}-paper or {dataset}-authors_code")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="config override, e.g. segment.epochs=100")
    ap.add_argument("--format", default=None, help="reader format (detected by default)")
    ap.add_argument("--train-split", default=train_split,
                    help=f"reader split to train on (default {train_split})")
    ap.add_argument("--eval-split", default=eval_split,
                    help=f"reader split to evaluate on (default {eval_split})")
    ap.add_argument("--option", dest="reader_options", action="append", default=[],
                    type=_option, metavar="KEY=VALUE",
                    help="reader option, e.g. frame_stride=10 or image_size=[798,448]")
    for flag, _, text in EXTRA_ARGS.get(dataset, ()):
        ap.add_argument(flag, default=None, help=text)
    ap.add_argument("--device", default=None,
                    help="feature extraction device, e.g. cuda (default: cpu)")
    ap.add_argument("--workers", type=int, default=2,
                    help="per-scene Ray tasks in flight (0: no Ray, all in this process)")
    ap.add_argument("--train-workers", type=int, default=1,
                    help="Ray Train workers (0: train in this process)")
    ap.add_argument("--gpu", action="store_true", help="Ray Train workers on GPUs (nccl)")
    ap.add_argument("--grouper", choices=GROUPERS, default="sparse",
                    help="grouping of the segmentation rounds: sparse (kNN graph, in "
                         "process), dense (the authors' exact path), kmeans (GrowSP-style "
                         "baseline) or distributed (the sparse path with its rows on Ray "
                         "workers: each scene's superpoint features go to Ray's object store "
                         "as they are pooled; uses Ray even with --workers 0)")
    ap.add_argument("--grouper-workers", type=int, default=2, metavar="N",
                    help="Ray actors holding the superpoint rows with --grouper distributed "
                         "(default 2)")
    ap.add_argument("--views", type=int, default=10, metavar="N",
                    help="write OUT/views/<scene>.html for the first N evaluated scenes "
                         "(logosp view pages; 0: none)")
    ap.add_argument("--max-failed", type=int, default=0, metavar="K",
                    help="exit 0 although up to K scenes failed (default 0)")
    ap.add_argument("--check", action="store_true",
                    help="validate arguments, dataset layout, weights and config, print the "
                         "plan and stop")
    return ap


def reader_options(dataset: str, args: argparse.Namespace) -> dict:
    """Reader options from ``--option`` and the dataset's own flags (flags win)."""
    opts = dict(args.reader_options)
    for flag, name, _ in EXTRA_ARGS.get(dataset, ()):
        value = getattr(args, flag.lstrip("-").replace("-", "_"))
        if value is not None:
            opts[name] = value
    return opts


def _log(line: str) -> None:
    print(line, flush=True)


def main(dataset: str, doc: str, argv=None) -> int:
    from logosp.distributed.logging import quiet_ray

    args = build_parser(dataset, doc).parse_args(argv)
    quiet_ray()
    from logosp.pipeline.dataset import run_dataset_job

    try:
        res = run_dataset_job(
            dataset, args.root, args.out, preset=args.preset, overrides=args.overrides,
            fmt=args.format, weights=args.weights, device=args.device, workers=args.workers,
            train_workers=args.train_workers, use_gpu=args.gpu, grouper=args.grouper,
            splits=(args.train_split, args.eval_split),
            reader_options=reader_options(dataset, args), max_failed=args.max_failed,
            check=args.check, n_views=args.views, grouper_workers=args.grouper_workers,
            log=_log)
    except LogospError as exc:
        print(f"{dataset}: error: {' '.join(str(exc).split())}", file=sys.stderr, flush=True)
        return 2
    return 0 if args.check else res.exit_code

