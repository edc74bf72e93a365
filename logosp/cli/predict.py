"""``logosp predict``: segment every scene of a store with a trained network, no training.

Example::

    logosp predict runs/scannet/checkpoint.pt --store stores/scannet --split val.txt --out pred/
    logosp predict runs/demo/checkpoint.pt --store stores/new --out pred/ \\
        --matching runs/demo/matching.json --workers auto
    ray job submit -- logosp predict /data/run/checkpoint.pt --store /data/stores/new \\
        --out /data/pred

One Ray task per scene (``--workers N``: tasks in flight; ``auto``: sized from the cluster,
the default when ``$RAY_ADDRESS`` names one; 0: in this process, the default otherwise).
Writes ``DIR/<scene>.npy`` (int64, one label per point: the cluster id, or with
``--matching`` the class id an evaluation matched the cluster to), ``DIR/<scene>.ply``
(points coloured by label), the store array ``prediction`` (cluster ids, keyed by the
checkpoint), ``DIR/predict.json`` (what made the folder) and ``DIR/failures.json`` (scenes
that failed, skipped and reported; exit status 1 when more than ``--max-failed``). A rerun
skips the scenes already written; other settings into the same folder redo them. No ground
truth is needed. ``--centroids-from`` classifies with K-means centroids of another store's
features, as in ``logosp evaluate``.
"""

from __future__ import annotations

import os
import sys
import time

from logosp.cli._common import add_command, locate
from logosp.cli.evaluate import (add_common_arguments, locate_common, resolve_centroids,
                                 selected_names)

__all__ = ["register", "run"]


def _workers(text: str):
    """``auto`` or a count >= 0 (an argparse ``type``)."""
    import argparse

    if text.strip().lower() == "auto":
        return "auto"
    if not text.strip().isdigit():
        raise argparse.ArgumentTypeError(f"expected 'auto' or a count >= 0, got {text!r}")
    return int(text)


def register(subparsers) -> None:
    p = add_command(subparsers, "predict", __doc__,
                    help="segment a store with a trained checkpoint (no training)")
    add_common_arguments(p)
    p.add_argument("--out", required=True, metavar="DIR", help="folder for <scene>.npy/.ply")
    p.add_argument("--matching", default=None, metavar="MATCHING_JSON",
                   help="matching.json of an evaluation of this checkpoint: write class ids "
                        "instead of cluster ids")
    p.add_argument("--workers", type=_workers,
                   default="auto" if os.environ.get("RAY_ADDRESS") else 0, metavar="N|auto",
                   help="per-scene Ray tasks in flight (0: in this process; default: auto "
                        "when $RAY_ADDRESS is set, else 0)")
    p.add_argument("--max-failed", type=int, default=0, metavar="K",
                   help="exit 0 although up to K scenes failed (default 0)")
    p.add_argument("--n-classes", type=int, default=None,
                   help="centroids to make with --centroids-from (default: the store's class "
                        "count)")
    p.add_argument("--no-ply", action="store_true", help="do not write coloured PLYs")
    p.add_argument("--no-store", action="store_true",
                   help="do not write the 'prediction' array into the store")
    p.add_argument("--overwrite", action="store_true", help="recompute finished scenes")
    p.add_argument("--format", default=None, dest="export_format",
                   choices=("nuscenes", "semantickitti", "scannet", "parquet"),
                   help="also write the predictions in this benchmark format into "
                        "DIR/submission/ (needs --matching; see `logosp export`)")
    p.set_defaults(func=run)


def run(args) -> int:
    from logosp.cli.evaluate import _class_names
    from logosp.data.store import SceneStore
    from logosp.distributed.scenes import task_device
    from logosp.evaluation import load_trained, matching_for, scene_names
    from logosp.exceptions import ConfigError
    from logosp.pipeline.stages import predict_store
    from logosp.utils.device import resolve_device

    t0 = time.perf_counter()
    locate_common(args)
    locate(args, "out", "matching", must_exist=("matching",))
    if args.export_format and not args.matching:
        raise ConfigError("--format: the classes of the clusters come from --matching "
                          "MATCHING_JSON (an evaluation's matching.json)")
    # Every input is checked before any work: the checkpoint (missing, corrupt, or one that
    # could run code when unpickled: refused), the store and its scenes, the matching.
    model, centroids, cfg, _ = load_trained(args.checkpoint,
                                            require_centroids=not args.centroids_from,
                                            device=resolve_device(args.device))
    store = SceneStore(args.store, create=False)
    names = scene_names(store, selected_names(args))
    n_classes = args.n_classes
    if n_classes is not None and not args.centroids_from:
        raise ConfigError("--n-classes: only meaningful with --centroids-from")
    if args.matching and args.centroids_from:
        raise ConfigError("--matching: maps the checkpoint's own clusters; it does not apply "
                          "to --centroids-from centroids")
    if isinstance(args.max_failed, int) and args.max_failed < 0:
        raise ConfigError(f"--max-failed: expected a count >= 0, got {args.max_failed}")
    matching = (matching_for(args.matching, args.checkpoint, centroids.shape[0])
                if args.matching else None)
    if args.centroids_from and n_classes is None:
        cn = _class_names(store, None)
        n_classes = len(cn) if cn else None
    centroids, source = resolve_centroids(args, model, centroids, cfg, n_classes)
    del model  # the tasks load their own
    workers = args.workers
    device = task_device(args.device, use_ray=workers != 0)
    run, failures = predict_store(store, names, checkpoint=args.checkpoint, out=args.out,
                                  centroids=centroids, matching=matching, workers=workers,
                                  device=device, write_ply=not args.no_ply,
                                  to_store=not args.no_store, overwrite=args.overwrite,
                                  log=lambda line: print(f"  {line}", file=sys.stdout))
    print(f"logosp predict {args.checkpoint} -> {args.out}", file=sys.stdout)
    print(f"  scenes: {len(names)} ({len(run.computed)} predicted, {len(run.skipped)} "
          f"already done, {len(run.failed)} failed) in {time.perf_counter() - t0:.1f} s; "
          f"{run.n_points} points; centroids: {source['source']} ({source['n_centroids']}); "
          f"labels: {'class ids (' + str(args.matching) + ')' if matching else 'cluster ids'}",
          file=sys.stdout)
    counts = run.label_counts(int(centroids.shape[0]))
    if sum(counts):
        total = sum(counts)
        shares = sorted(enumerate(counts), key=lambda t: -t[1])[:5]
        # Cluster ids, not class names: unsupervised clusters are matched to classes only
        # by an evaluation against ground truth (--matching).
        top = ", ".join(f"{k}: {100 * v / total:.1f} %" for k, v in shares if v)
        print(f"  largest clusters: {top}", file=sys.stdout)
    if args.export_format:
        from pathlib import Path

        from logosp.evaluation.matching import load_matching
        from logosp.evaluation.submission import export_split
        from logosp.utils.fs import as_path

        done = [n for n in names if n not in {scene for scene, _ in run.failed}]
        sub = export_split(args.out, load_matching(args.matching), args.export_format,
                           as_path(args.out) / "submission", store=store, names=done,
                           split=Path(args.split).stem if args.split else "all",
                           matching_path=args.matching)
        print(f"  {args.export_format}: {sub['n_points']} points of {sub['n_scenes']} scenes "
              f"in {sub['folder']}", file=sys.stdout)
    if len(failures) > args.max_failed:
        print(f"logosp predict: {len(failures)} scene(s) failed (allowed: {args.max_failed}); "
              f"see {os.path.join(args.out, 'failures.json')}", file=sys.stderr)
        return 1
    return 0
