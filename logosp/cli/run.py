"""``logosp run DATASET``: the whole method on a dataset, the demo or your own scans.

One runner for every job (:mod:`logosp.pipeline.runner`): prepare -> features ->
superpoints -> [baselines] -> train -> evaluate -> predict -> views. The scripts
``jobs/<name>.py`` are this command, for ``ray job submit`` from a checkout.

Examples::

    logosp run demo --out out/demo
    logosp run nuscenes --root /data/nuscenes --out /data/runs/nuscenes \\
        --weights /models/dinov2_vits14_pretrain.pth --device cuda --check
    logosp run scans --root my_scans --out runs/mine --classes 12 --weights vits14.pth
    ray job submit -- logosp run semantickitti --root /data/kitti --out /data/runs/kitti

``logosp run DATASET --help`` lists the options; every job takes the same ones (plus the
dataset's own, such as nuScenes' ``--version``). Exit status 0, 1 when more scenes failed
than ``--max-failed`` allows, 2 on a bad input (one line naming the argument or file).
"""

from __future__ import annotations

import argparse
import sys
from typing import Optional

from logosp.cli._common import help_text
from logosp.exceptions import ConfigError, LogospError

__all__ = ["build_parser", "job_main", "job_spec", "register", "run"]


class _JobParser(argparse.ArgumentParser):
    """A job's parser: a bad argument is one line (the cause, and where the options are
    listed), exit status 2, as every other bad input of a job."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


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


def _workers(text: str):
    """``auto`` or a count >= 0."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a count >= 0, got {text!r}")
    return n


def _job_defaults(dataset: str) -> dict:
    """The job's defaults where they differ from :class:`~logosp.pipeline.job.JobSpec`'s."""
    if dataset == "demo":
        from logosp.pipeline.demo import DEMO_DEFAULTS

        return dict(DEMO_DEFAULTS)
    return {}


def _add_data(ap, ds, d: dict) -> None:
    if ds.needs_root:
        ap.add_argument("--root", required=True, help=f"the {ds.title} folder, as published")
    ap.add_argument("--out", required=True,
                    help="output folder (store/, runs/<config-hash>/, pred/, views/, "
                         "metrics.json, failures.json); a rerun resumes. On a cluster: an "
                         "absolute path every node mounts, or a bucket URI (a relative one "
                         "is refused under `ray job submit`)")
    if ds.classes is None:
        ap.add_argument("--classes", type=int, default=None, metavar="N",
                        help="number of classes to segment into (required, except with "
                             "--checkpoint: the checkpoint's)")
    ap.add_argument("--format", default=None, help=f"reader layout ({', '.join(ds.formats)}; "
                                                   "detected by default)")
    ap.add_argument("--train-split", default=ds.splits[0],
                    help=f"reader split to train on (default {ds.splits[0]})")
    ap.add_argument("--eval-split", default=ds.splits[1],
                    help=f"reader split to evaluate on (default {ds.splits[1]})")
    ap.add_argument("--option", dest="reader_options", action="append", default=[],
                    type=_option, metavar="KEY=VALUE",
                    help="reader option, e.g. frame_stride=10 or image_size=[798,448]")
    for flag in ds.flags:
        flag.add_to(ap)


def _add_method(ap, ds, d: dict) -> None:
    from logosp.pipeline.job import ENCODERS
    from logosp.pipeline.train import AUTO_DISTRIBUTED_ROWS, GROUPERS

    ap.add_argument("--preset", default=None,
                    help=f"{ds.name}-paper (default) or {ds.name}-authors_code")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="config override, e.g. segment.epochs=100")
    ap.add_argument("--checkpoint", default=None, metavar="CKPT",
                    help="segment with this trained network (checkpoint.pt), no training: "
                         "prepare -> predict -> [evaluate] -> views")
    ap.add_argument("--matching", default=None, metavar="MATCHING_JSON",
                    help="with --checkpoint: its matching.json; OUT/pred/ holds class ids")
    ap.add_argument("--seed", type=int, default=d.get("seed"),
                    help="sets seed and grouper.random_state" + (
                        f" (default {d['seed']})" if "seed" in d else " (default: the preset's)"))
    ap.add_argument("--weights", default=None,
                    help="DINOv2 ViT-S/14 checkpoint (.pth, .safetensors or Hugging Face "
                         "folder; never downloaded); needed when scenes have frames")
    ap.add_argument("--encoder", choices=ENCODERS, default=None,
                    help="dinov2 (with --weights) or handcrafted (the weight-free stand-in)"
                         + ("; default: handcrafted without --weights" if ds.name == "demo"
                            else ""))
    ap.add_argument("--grouper", choices=GROUPERS, default="auto",
                    help="grouping of the segmentation rounds: sparse (kNN graph, in "
                         "process), dense (the authors' exact path), kmeans (GrowSP-style "
                         "baseline), distributed (the sparse path on Ray actors) or auto "
                         "(default: distributed when the run uses Ray and groups at least "
                         f"{AUTO_DISTRIBUTED_ROWS:,} superpoints, else sparse; the plan says "
                         "which and why)")
    ap.add_argument("--grouper-workers", type=int, default=2, metavar="N",
                    help="Ray actors with --grouper distributed (default 2)")
    ap.add_argument("--no-train", dest="train", action="store_false",
                    help="stop after grouping the projected features (the baselines)")
    ap.add_argument("--no-distill", dest="distill", action="store_false",
                    help="the no-distillation ablation: train from scratch on pseudo-labels")
    ap.add_argument("--baselines", action=argparse.BooleanOptionalAction,
                    default=d.get("baselines", False),
                    help="also group the projected features without training, and K-means")
    ap.add_argument("--eval-train", action=argparse.BooleanOptionalAction,
                    default=d.get("eval_train", False),
                    help="also evaluate the network on the training split")


def _add_run(ap, ds, d: dict) -> None:
    from logosp.cli import add_log_level_argument
    from logosp.cli._common import add_device_argument

    add_device_argument(ap, "feature extraction and prediction")
    ap.add_argument("--workers", type=_workers, default=d.get("workers", "auto"),
                    metavar="N|auto",
                    help="per-scene Ray tasks in flight (auto: sized from the cluster's "
                         "CPUs, so an autoscaler sees the demand; 0: no Ray, every stage in "
                         f"this process; default {d.get('workers', 'auto')})")
    ap.add_argument("--train-workers", type=int, default=d.get("train_workers", 1),
                    help=f"Ray Train workers (0: train in this process; default "
                         f"{d.get('train_workers', 1)})")
    ap.add_argument("--train-cpus", type=float, default=1.0, metavar="N",
                    help="CPUs each Ray Train worker reserves and runs torch threads on "
                         "(default 1; training in this process uses LOGOSP_TORCH_THREADS)")
    ap.add_argument("--train-restarts", type=int, default=3, metavar="N",
                    help="Ray Train restarts of a phase whose worker died, each resuming "
                         "from the last epoch checkpoint (0: a dead worker fails the run; "
                         "default 3)")
    ap.add_argument("--gpu", action="store_true", help="Ray Train workers on GPUs (nccl)")
    ap.add_argument("--views", type=int, default=d.get("views", 10), metavar="N",
                    help="write OUT/views/<scene>.html for the first N evaluated scenes "
                         f"(logosp view pages; 0: none; default {d.get('views', 10)})")
    ap.add_argument("--max-failed", type=int, default=0, metavar="K",
                    help="exit 0 although up to K scenes failed (default 0)")
    ap.add_argument("--check", action="store_true",
                    help="validate arguments, dataset layout, weights and config, print the "
                         "plan and stop (writes nothing)")
    # None: the level given to `logosp` before `run`, else INFO (job_main decides).
    add_log_level_argument(ap, default=None)


def build_parser(dataset: str, doc: str = "", prog: Optional[str] = None
                 ) -> argparse.ArgumentParser:
    """The parser of one job (``jobs/<dataset>.py`` and ``logosp run DATASET``): the
    options every job shares, plus the dataset's own flags (:mod:`logosp.data.registry`)."""
    from logosp.data.registry import get_dataset

    ds, d = get_dataset(dataset), _job_defaults(dataset)
    head, _, rest = (doc or __doc__).strip().partition("\n\n")
    ap = _JobParser(prog=prog or f"logosp run {ds.name}",
                    description=help_text(head) if doc else
                    f"LogoSP on {ds.title}: prepare -> features -> superpoints "
                    "-> train -> evaluate -> predict -> views.",
                    epilog=help_text(rest.strip()) or None,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    for add in (_add_data, _add_method, _add_run):
        add(ap, ds, d)
    return ap


def job_spec(dataset: str, args: argparse.Namespace):
    """The :class:`~logosp.pipeline.job.JobSpec` of parsed job arguments."""
    from logosp.data.registry import get_dataset
    from logosp.pipeline.job import JobSpec

    ds, d = get_dataset(dataset), _job_defaults(dataset)
    opts = {**dict(args.reader_options), **ds.reader_flags(args)}
    encoder = args.encoder
    if encoder is None and args.weights is None and d.get("encoder_without_weights"):
        encoder = d["encoder_without_weights"]
    keep = {k: d[k] for k in ("showcase", "model_planes") if k in d}
    return JobSpec(dataset=ds.name, root=getattr(args, "root", None), out=args.out,
                   preset=args.preset, overrides=tuple(args.overrides), format=args.format,
                   reader_options=opts, splits=(args.train_split, args.eval_split),
                   weights=args.weights, encoder=encoder, device=args.device,
                   workers=args.workers, train_workers=args.train_workers,
                   train_cpus=args.train_cpus, train_restarts=args.train_restarts, use_gpu=args.gpu,
                   grouper=args.grouper, grouper_workers=args.grouper_workers,
                   classes=getattr(args, "classes", None), seed=args.seed,
                   max_failed=args.max_failed, views=args.views, train=args.train,
                   distill=args.distill, baselines=args.baselines, eval_train=args.eval_train,
                   check=args.check, checkpoint=args.checkpoint, matching=args.matching,
                   **keep)


def _log(line: str) -> None:
    print(line, flush=True)


def job_main(dataset: str, argv=None, *, doc: str = "", prog: Optional[str] = None,
             log_level: Optional[str] = None) -> int:
    """Parse a job's command line and run it; returns the exit status (0, 1 when more
    scenes failed than ``--max-failed``, 2 on a bad input). ``log_level`` is the level
    when the job's own ``--log-level`` is not given (default INFO)."""
    from logosp.utils.log import configure_logging

    try:
        ap = build_parser(dataset, doc, prog)
    except ConfigError as exc:
        print(f"{dataset}: error: {exc}", file=sys.stderr, flush=True)
        return 2
    args = ap.parse_args(argv)
    configure_logging(args.log_level or log_level or "INFO")
    from logosp.distributed.logging import quiet_ray
    from logosp.pipeline.runner import run_job

    quiet_ray()
    try:
        res = run_job(job_spec(dataset, args), log=_log)
    except LogospError as exc:
        print(f"{dataset}: error: {' '.join(str(exc).split())}", file=sys.stderr, flush=True)
        return 2
    return 0 if args.check else res.exit_code


def register(subparsers) -> None:
    from logosp.cli._common import add_command
    from logosp.data.registry import dataset_names

    p = add_command(subparsers, "run", __doc__,
                    help="the whole method on a dataset, the demo or your own scans")
    p.add_argument("dataset", choices=dataset_names(),
                   help="a registered dataset (logosp run DATASET --help: its options)")
    p.add_argument("job_args", nargs=argparse.REMAINDER, metavar="...",
                   help="the job's options")
    p.set_defaults(func=run)


def run(args) -> int:
    return job_main(args.dataset, args.job_args, log_level=getattr(args, "log_level", None))
