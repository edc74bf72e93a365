"""``logosp train CONFIG [--resume]``: distillation and segmentation rounds on a store.

CONFIG is a YAML or JSON file: the fields of :class:`logosp.config.Config` (starting from
its ``preset``) plus a ``run`` section saying what to train on::

    preset: scannet-paper
    segment: {epochs: 200}
    run:
      store: /data/store/scannet        # prepared, with features and superpoints
      out: /data/runs/scannet           # checkpoint.pt, pseudo_r*.npz, history.csv
                                        # (either may be a bucket URI: s3://b/runs/scannet)
      split: /data/scannet/train.txt    # scene names, one a line (or a list; default all)
      grouper: sparse                   # sparse | dense | kmeans | distributed
      grouper_workers: 2                # Ray actors of the distributed grouper
      workers: 2                        # Ray Train workers (0: in this process)
      cpus_per_worker: 1                # CPUs (torch threads) per Ray Train worker
      use_gpu: false
      model_planes: [32, 64, 128, 256]

``grouper: distributed`` is the sparse grouper with its rows on Ray workers
(:class:`logosp.distributed.DistributedGFTGrouper`): each scene's pooled superpoint features
go to Ray's object store as they are computed, never stacked in one process, and are grouped
by ``grouper_workers`` Ray actors (default 2; Ray is used even with ``workers: 0``;
``grouper.max_graph_size`` must be null).

Every problem with the configuration or the inputs (an unknown preset, a class count that
does not match the store, a scene without features, an empty split, a checkpoint of another
configuration) is reported before any work starts.
"""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from logosp.cli._common import add_command, location
from logosp.exceptions import ConfigError

__all__ = ["register", "run", "load_train_file"]

_RUN_KEYS = {"store", "out", "split", "grouper", "grouper_workers", "workers", "use_gpu",
             "model_planes", "distill", "cpus_per_worker"}


def load_train_file(path):
    """Read a train CONFIG file into ``(TrainSpec, run options dict)``."""
    from logosp.config import config_from_dict
    from logosp.data.store import SceneStore
    from logosp.pipeline.train import GROUPERS, with_grouping
    from logosp.training.spec import TrainSpec

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = (json.loads(path.read_text()) if path.suffix == ".json"
                else yaml.safe_load(path.read_text())) or {}
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot parse ({exc})") from None
    if not isinstance(data, dict) or "run" not in data:
        raise ConfigError(f"{path}: needs a 'run' section with at least store and out")
    runopt = dict(data.pop("run") or {})
    unknown = set(runopt) - _RUN_KEYS
    if unknown:
        raise ConfigError(f"{path}: run: unknown key(s) {sorted(unknown)}; known: "
                          f"{sorted(_RUN_KEYS)}")
    for key in ("store", "out"):
        if not runopt.get(key):
            raise ConfigError(f"{path}: run.{key} is required")
        # A bucket URI checked now; a local path absolute (relative ones: to where the
        # command runs, as before), so Ray Train's workers read the same folder.
        runopt[key] = location(runopt[key], f"{path}: run.{key}", must_exist=key == "store")
    grouper = runopt.get("grouper", "sparse")
    if grouper not in GROUPERS:
        raise ConfigError(f"{path}: run.grouper must be one of {', '.join(GROUPERS)}, got "
                          f"{grouper!r}")
    try:
        cfg = config_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    store = SceneStore(runopt["store"], create=False)
    split = runopt.get("split")
    if split is None:
        names = store.names()
    elif isinstance(split, list):
        names = [str(n) for n in split]
    else:
        split_path = Path(split)
        if not split_path.is_file():
            raise ConfigError(f"{path}: run.split: file {split_path} not found")
        names = [ln.strip() for ln in split_path.read_text().splitlines() if ln.strip()]
    planes = tuple(int(p) for p in runopt.get("model_planes", (32, 64, 128, 256)))
    if len(planes) != 4:
        raise ConfigError(f"{path}: run.model_planes needs 4 widths, got {list(planes)}")
    grouper_workers = runopt.get("grouper_workers", 2)
    if isinstance(grouper_workers, bool) or not isinstance(grouper_workers, int) \
            or grouper_workers < 1:
        raise ConfigError(f"{path}: run.grouper_workers must be an int >= 1, got "
                          f"{grouper_workers!r}")
    spec = with_grouping(TrainSpec(cfg=cfg, store=str(store.path), names=tuple(names),
                                   run_dir=str(runopt["out"]), grouper=grouper,
                                   distill=bool(runopt.get("distill", True)),
                                   model_planes=planes),
                         grouper_workers=grouper_workers)
    cpus = runopt.get("cpus_per_worker", 1)
    if isinstance(cpus, bool) or not isinstance(cpus, (int, float)) or not cpus >= 1:
        raise ConfigError(f"{path}: run.cpus_per_worker must be a number >= 1, got {cpus!r}")
    return spec, {"workers": int(runopt.get("workers", 0)),
                  "use_gpu": bool(runopt.get("use_gpu", False)), "cpus_per_worker": float(cpus)}


def register(subparsers) -> None:
    p = add_command(subparsers, "train", __doc__,
                    help="distillation and segmentation rounds (Ray Train)")
    p.add_argument("config", help="YAML/JSON file with the config and a 'run' section")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in run.out from its last checkpoint")
    p.add_argument("--workers", type=int, default=None, help="override run.workers")
    p.set_defaults(func=run)


def run(args) -> int:
    from logosp.pipeline.train import fit
    from logosp.training.spec import check_spec

    spec, opts = load_train_file(args.config)
    workers = opts["workers"] if args.workers is None else args.workers
    if workers < 0:
        raise ConfigError(f"--workers: must be >= 0, got {workers}")
    check_spec(spec)
    summary = fit(spec, num_workers=workers, resume=args.resume, use_gpu=opts["use_gpu"],
                  cpus_per_worker=opts["cpus_per_worker"])
    for info in summary["pseudo_labels"]:
        m = info.get("metrics")
        print(f"round {info['round']}: {info['n_superpoints']} superpoints"
              + (f", pseudo-label mIoU {100 * m['mIoU']:.1f}" if m else ""))
    from logosp.utils.fs import as_path

    print(f"checkpoint: {as_path(spec.run_dir) / 'checkpoint.pt'}")
    return 0
