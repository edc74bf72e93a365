"""``logosp export``: a run's predictions in a benchmark's format, every point of every file.

Example::

    logosp export out/nuscenes --split val --format nuscenes --out submit/nuscenes
    logosp export out/scannet --split test --format scannet --out submit/scannet \\
        --store stores/scannet_test --predictions pred/scannet_test
    logosp export out/my_scans --split all --format parquet --out tables/

RUN is a job's output folder (``matching.json``, ``store/``, ``pred/``). Formats:
``nuscenes`` (``lidarseg/<eval_set>/<lidar_token>_lidarseg.bin`` and
``<eval_set>/submission.json``), ``semantickitti`` (``sequences/NN/predictions/*.label``),
``scannet`` (``<scene>.txt``, NYU40 ids per vertex) and ``parquet`` (``<split>.parquet``, one
row per point). Clusters become classes by ``matching.json`` (``--matching``: the one of any
evaluation of the same checkpoint); a split without labels, such as a test split, uses the
matching of the labelled evaluation split, and ``export.json`` names it. Points the reader
dropped take the label of their nearest kept point. When the split has labels, the
benchmark's own mIoU on the exported files is printed and kept in ``export.json``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from logosp.cli._common import add_command, locate, location

__all__ = ["register", "run"]


def register(subparsers) -> None:
    from logosp.evaluation.submission import FORMATS

    p = add_command(subparsers, "export", __doc__,
                    help="a run's predictions in a benchmark's format (nuScenes, "
                         "SemanticKITTI, ScanNet) or one parquet table")
    p.add_argument("run", metavar="RUN", help="a job's output folder")
    p.add_argument("--split", default=None,
                   help="split to export: a split of the dataset's reader, 'all', or a file "
                        "of scene names (default: the matching's split)")
    p.add_argument("--format", required=True, choices=sorted(FORMATS), dest="export_format",
                   help="the benchmark's file format, or one parquet table (below)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write")
    p.add_argument("--matching", default=None, metavar="FILE",
                   help="matching.json to apply (default RUN/matching.json)")
    p.add_argument("--store", default=None, help="scene store of the split (default RUN/store)")
    p.add_argument("--predictions", default=None, metavar="DIR",
                   help="<scene>.npy predictions of the split (default RUN/pred)")
    p.add_argument("--root", default=None,
                   help="the dataset folder (default: the one the matching names)")
    p.set_defaults(func=run)


def _scenes(split, reader, store) -> list:
    """The scenes of ``split``: the reader's split, all of the store, or a names file."""
    from logosp.cli.evaluate import read_names_file
    from logosp.exceptions import InputError

    if split == "all" and reader is None:
        return store.names()
    if reader is not None and split in reader.splits:
        names = list(reader.scene_ids(split))
    elif Path(split).is_file():
        names = read_names_file(split)
    else:
        where = f"the {reader.dataset} reader's {list(reader.splits)}" if reader else "'all'"
        raise InputError(f"--split {split}: not one of {where} nor a file of scene names")
    missing = [n for n in names if n not in store]
    if missing:
        raise InputError(f"{store.path}: {len(missing)} of the {len(names)} scenes of split "
                         f"{split!r} are not in the store (first: {missing[0]}); prepare and "
                         "predict them (`logosp prepare`, `logosp predict`) and pass --store "
                         "and --predictions")
    return names


def run(args) -> int:
    from logosp.data.store import SceneStore
    from logosp.evaluation.matching import MATCHING_FILE, load_matching
    from logosp.evaluation.submission import (
        EXPORT_FILE,
        benchmark_split,
        export_split,
        match_split,
        reader_from_source,
    )
    from logosp.exceptions import InputError
    from logosp.utils.atomic import atomic_write_text
    from logosp.utils.fs import as_path

    args.run = location(args.run, "RUN", must_exist=True)
    locate(args, "out", "store", "predictions", "matching", "root",
           must_exist=("store", "predictions", "matching", "root"))
    run_dir = as_path(args.run)
    if not run_dir.is_dir():
        raise InputError(f"RUN: {run_dir} is not a folder (a job's --out)")
    store = SceneStore(args.store or run_dir / "store", create=False)
    pred_dir = as_path(args.predictions or run_dir / "pred")
    if not pred_dir.is_dir():
        raise InputError(f"{pred_dir}: no predictions (the run predicted nothing); predict "
                         "the split with `logosp predict CKPT --store STORE --out DIR` and "
                         "pass --predictions DIR")
    mpath = as_path(args.matching) if args.matching else run_dir / MATCHING_FILE
    matching = load_matching(mpath) if (args.matching or mpath.is_file()) else None
    attrs = store.attrs
    source = dict(matching.source) if matching is not None else {
        k: attrs.get(k) for k in ("dataset", "format", "reader_options")}
    if args.root:
        source["root"] = args.root  # absolute, or a URI (located above)
    reader = None
    if source.get("dataset"):
        from logosp.data.registry import get_dataset

        if source.get("root") or not get_dataset(source["dataset"]).needs_root:
            reader = reader_from_source(source)
    if reader is None and args.export_format == "nuscenes":
        raise InputError("--format nuscenes: the LiDAR tokens come from the dataset's tables; "
                         "pass --root NUSCENES_FOLDER")
    split = args.split or (matching.split if matching is not None else None)
    if not split:
        raise InputError("--split: give the split to export (the run has no matching.json "
                         "naming one)")
    names = _scenes(split, reader, store)
    if matching is None:
        from logosp.cli.evaluate import _class_names

        class_names = _class_names(store, None)
        if not class_names:
            raise InputError(f"{store.path}: the store has no class names and there is no "
                             "matching.json; pass --matching")
        matching = match_split(pred_dir, store, names, class_names=class_names, split=split,
                               reader=reader, source=source)
        mpath = as_path(args.out) / MATCHING_FILE
        as_path(args.out).mkdir(parents=True, exist_ok=True)
        matching.save(mpath)
    summary = export_split(pred_dir, matching, args.export_format, args.out, store=store,
                           names=names, split=Path(split).stem if Path(split).is_file()
                           else split, reader=reader, matching_path=mpath)
    bench = None
    if args.export_format != "parquet" and reader is not None:
        bench = benchmark_split(summary, reader_from_source(source, benchmark=True))
    if bench is not None:
        summary["benchmark"] = bench
        atomic_write_text(as_path(args.out) / EXPORT_FILE, json.dumps(summary, indent=1))
    print(f"logosp export: {summary['n_scenes']} scenes, {summary['n_points']} points "
          f"({summary['n_filled']} dropped by the reader, labelled from their neighbours) as "
          f"{args.export_format} in {args.out}; classes by {mpath} (split "
          f"{matching.split!r}, {len(matching.scenes)} scenes)", file=sys.stdout)
    if bench is not None:
        print(f"  {args.export_format} benchmark mIoU {100 * bench['mIoU']:.2f} on "
              f"{bench['n_scenes']} labelled scenes", file=sys.stdout)
    return 0
