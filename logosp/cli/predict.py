"""``logosp predict``: per-point labels of a trained checkpoint for every scene of a store.

Example::

    logosp predict runs/scannet/checkpoint.pt --store stores/scannet --split val.txt --out pred/
    logosp predict runs/demo/checkpoint.pt --store stores/demo --out pred/ --no-ply

Writes ``DIR/<scene>.npy`` (int64 labels, one per point), ``DIR/<scene>.ply`` (points
coloured by label) and the store array ``prediction`` with the checkpoint's hash as meta, so
a rerun with the same checkpoint skips finished scenes. No ground truth is needed.
``--centroids-from`` classifies with K-means centroids of another store's features, as in
``logosp evaluate``.
"""

from __future__ import annotations

import sys
import time

from logosp.cli._common import add_command
from logosp.cli.evaluate import add_common_arguments, resolve_centroids, selected_names

__all__ = ["register", "run"]


def register(subparsers) -> None:
    p = add_command(subparsers, "predict", __doc__,
                    help="per-point labels and coloured PLYs of a trained checkpoint")
    add_common_arguments(p)
    p.add_argument("--out", required=True, metavar="DIR", help="folder for <scene>.npy/.ply")
    p.add_argument("--n-classes", type=int, default=None,
                   help="centroids to make with --centroids-from (default: the store's class "
                        "count)")
    p.add_argument("--no-ply", action="store_true", help="do not write coloured PLYs")
    p.add_argument("--no-store", action="store_true",
                   help="do not write the 'prediction' array into the store")
    p.add_argument("--overwrite", action="store_true", help="recompute finished scenes")
    p.set_defaults(func=run)


def run(args) -> int:
    from logosp.cli.evaluate import _class_names
    from logosp.data.store import SceneStore
    from logosp.evaluation import (
        checkpoint_digest,
        load_trained,
        predict_store,
    )
    from logosp.exceptions import ConfigError
    from logosp.utils.device import resolve_device

    t0 = time.perf_counter()
    model, centroids, cfg, _ = load_trained(
        args.checkpoint, require_centroids=not args.centroids_from,
        device=resolve_device(args.device))
    store = SceneStore(args.store, create=False)
    names = selected_names(args)
    n_classes = args.n_classes
    if n_classes is not None and not args.centroids_from:
        raise ConfigError("--n-classes: only meaningful with --centroids-from")
    if args.centroids_from and n_classes is None:
        cn = _class_names(store, None)
        n_classes = len(cn) if cn else None
    centroids, source = resolve_centroids(args, model, centroids, cfg, n_classes)
    summary = predict_store(model, centroids, store, names, cfg=cfg, out_dir=args.out,
                            checkpoint_hash=checkpoint_digest(args.checkpoint),
                            to_store=not args.no_store, write_ply=not args.no_ply,
                            overwrite=args.overwrite)
    print(f"logosp predict {args.checkpoint} -> {args.out}", file=sys.stdout)
    print(f"  scenes: {summary['n_scenes']} ({summary['n_computed']} predicted, "
          f"{summary['n_skipped']} already done) in {time.perf_counter() - t0:.1f} s; "
          f"{summary['n_points']} points; centroids: {source['source']} "
          f"({source['n_centroids']})", file=sys.stdout)
    if summary["n_computed"]:
        total = max(sum(summary["label_counts"]), 1)
        shares = sorted(enumerate(summary["label_counts"]), key=lambda t: -t[1])[:5]
        # Cluster ids, not class names: unsupervised clusters are matched to classes only
        # by an evaluation against ground truth.
        top = ", ".join(f"{k}: {100 * v / total:.1f} %" for k, v in shares if v)
        print(f"  largest clusters: {top}", file=sys.stdout)
    return 0
