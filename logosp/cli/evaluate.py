"""``logosp evaluate``: Hungarian OA / mAcc / mIoU of a trained checkpoint on a scene store.

Example::

    logosp evaluate runs/scannet/checkpoint.pt --store stores/scannet --split val.txt
    logosp evaluate runs/scannet/checkpoint.pt --store stores/s3dis --scenes Area_5_office_1 \\
        --centroids-from stores/scannet --centroids-split train.txt --out eval/scannet_to_s3dis

Every point takes the class of the nearest centroid in cosine (no superpoints at test time);
clusters are matched to the true classes by the Hungarian method over the whole split.
Prints a table and writes ``metrics.json``, ``matching.json`` (each cluster's class, the
split and scenes it was matched on, the checkpoint's digest: what ``logosp predict
--matching`` and ``logosp export`` apply; not written for ``--centroids-from``, whose
clusters are not the checkpoint's) and ``confusion.png`` into ``--out`` (default: a
new folder ``eval-YYYYMMDD-HHMMSS`` beside the checkpoint, so no evaluation, and no run's own
``metrics.json``, is ever overwritten). ``--centroids-from`` is the paper's cross-dataset
protocol: the model's superpoint features of another store (its training dataset) are
clustered by K-means into as many centroids as the evaluated dataset has classes, and these
classify the points.
``--patterns`` also groups the split's superpoint features in the graph-frequency domain and
draws ``patterns.png``: each global pattern's energy and each true class's frequency
signature.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from logosp.cli._common import add_command, add_device_argument, comma_list, locate, location
from logosp.exceptions import ConfigError, InputError, WriteError

__all__ = [
    "add_common_arguments",
    "new_eval_dir",
    "read_names_file",
    "register",
    "resolve_centroids",
    "run",
    "selected_names",
]


def read_names_file(path) -> list:
    """Scene names of a split file: one per line; blank lines and ``#`` comments skipped."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: split file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read split file ({exc})") from None
    names = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            names.append(line)
    if not names:
        raise InputError(f"{path}: split file names no scenes")
    return names


def selected_names(args):
    """The scenes chosen by ``--split`` / ``--scenes`` (None: all of the store)."""
    if getattr(args, "split", None):
        return read_names_file(args.split)
    if getattr(args, "scenes", None):
        return list(args.scenes)  # parsed by comma_list: non-empty, no repeats
    return None


def new_eval_dir(checkpoint, now=None) -> Path:
    """Create and return a folder that did not exist, beside ``checkpoint``:
    ``eval-YYYYMMDD-HHMMSS``, or ``eval-YYYYMMDD-HHMMSS-N`` (N = 2, 3, ...) when an
    evaluation started in the same second.

    ``mkdir`` without ``exist_ok`` claims the name, so two evaluations started at once never
    share (and overwrite) a folder.
    """
    parent = Path(checkpoint).resolve().parent
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    for n in range(1, 10_000):
        path = parent / (f"eval-{stamp}" if n == 1 else f"eval-{stamp}-{n}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        except OSError as exc:
            raise WriteError(f"{path}: cannot create the evaluation folder ({exc}); pass "
                             "--out DIR") from None
        return path
    raise WriteError(f"{parent}: no free eval-{stamp}-N folder name; pass --out DIR")


def _grow_to(text: str):
    if text == "auto":
        return "auto"
    try:
        value = int(text)
    except ValueError:
        raise ConfigError(f"--grow-to: expected 'auto' or an int, got {text!r}") from None
    if value < 0:
        raise ConfigError(f"--grow-to: must be >= 0 (0 = the stored superpoints), got {value}")
    return None if value == 0 else value


def locate_common(args) -> None:
    """The path arguments of :func:`add_common_arguments` as :func:`locate` makes them:
    bucket URIs checked, local paths absolute (the names files stay local files)."""
    args.checkpoint = location(args.checkpoint, "checkpoint", must_exist=True)
    locate(args, "store", "centroids_from", must_exist=("store", "centroids_from"))


def add_common_arguments(p) -> None:
    """Arguments shared by ``evaluate`` and ``predict``."""
    p.add_argument("checkpoint", help="checkpoint.pt of a training run (a file or an object "
                   "in a bucket)")
    p.add_argument("--store", required=True, help="scene store to process (a folder or a "
                   "bucket prefix)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--split", default=None, metavar="NAMES_FILE",
                       help="file of scene names, one per line (default: every scene)")
    which.add_argument("--scenes", type=comma_list, default=None, metavar="A,B,...",
                       help="only these scenes, comma-separated")
    p.add_argument("--centroids-from", default=None, metavar="OTHER_STORE",
                   help="cross-dataset: K-means centroids of the model's superpoint features "
                        "of this store instead of the checkpoint's centroids")
    p.add_argument("--centroids-split", default=None, metavar="NAMES_FILE",
                   help="scenes of OTHER_STORE to cluster (default: all of it)")
    p.add_argument("--centroids-seed", type=int, default=0,
                   help="K-means seed for --centroids-from (default 0, as the authors)")
    p.add_argument("--grow-to", type=_grow_to, default="auto", metavar="M",
                   help="grow the stored superpoints (of OTHER_STORE, and of STORE for "
                        "--patterns) to M per scene before pooling ('auto': the config's "
                        "last round; 0: as stored)")
    add_device_argument(p)


def _class_names(store, fallback):
    names = store.attrs.get("class_names")
    if names:
        return list(names)
    first = store.names()[:1]
    if first:
        s = store.load(first[0], frames=False)
        if s.class_names:
            return list(s.class_names)
    return list(fallback) if fallback else None


def resolve_centroids(args, model, centroids, cfg, n_classes):
    """The checkpoint's centroids, or with ``--centroids-from`` K-means centroids of the
    model's features of that store; returns ``(centroids, description dict)``."""
    if not args.centroids_from:
        if args.centroids_split:
            raise ConfigError("--centroids-split: only meaningful with --centroids-from")
        return centroids, {"source": "checkpoint", "n_centroids": int(centroids.shape[0])}
    from logosp.data.store import SceneStore
    from logosp.evaluation import centroids_from_features

    if n_classes is None:
        raise ConfigError(f"{args.store}: the store has no class_names, so the number of "
                          "centroids to make with --centroids-from is unknown")
    other = SceneStore(args.centroids_from, create=False)
    names = read_names_file(args.centroids_split) if args.centroids_split else None
    c = centroids_from_features(model, other, names, n_classes, args.centroids_seed, cfg=cfg,
                                grow_to=args.grow_to)
    return c, {"source": "kmeans", "store": str(other.path),
               "split": args.centroids_split, "n_scenes": len(names or other.names()),
               "n_centroids": int(n_classes), "seed": args.centroids_seed,
               "grow_to": args.grow_to}


def _write_matching(out: Path, m: dict, store, names, args, class_names) -> None:
    """``out/matching.json``: the split's matching of the checkpoint's clusters, with what it
    was computed on (:mod:`logosp.evaluation.matching`)."""
    from logosp.evaluation import checkpoint_digest
    from logosp.evaluation.matching import MATCHING_FILE, Matching

    attrs = store.attrs
    n_classes = len(m["cluster_confusion"][0])
    source = {**{k: attrs.get(k) for k in ("dataset", "format", "reader_options")},
              "root": None, "store": str(store.path)}
    Matching.from_evaluation(
        m, n_clusters=int(m["n_clusters"]),
        class_names=class_names or [f"class {i}" for i in range(n_classes)],
        split=args.split or ("scenes" if names else "all"),
        scenes=[n for n in (names or store.names()) if n not in set(m["skipped"])],
        checkpoint=checkpoint_digest(args.checkpoint), source=source).save(out / MATCHING_FILE)


def register(subparsers) -> None:
    p = add_command(subparsers, "evaluate", __doc__,
                    help="OA / mAcc / mIoU of a trained checkpoint on a store")
    add_common_arguments(p)
    p.add_argument("--out", default=None, metavar="DIR",
                   help="folder for metrics.json and confusion.png (default: a new folder "
                        "eval-YYYYMMDD-HHMMSS beside the checkpoint)")
    p.add_argument("--patterns", action="store_true",
                   help="also group the split's superpoint features and plot the global "
                        "patterns (patterns.png): their energies and each class's "
                        "frequency signature")
    p.add_argument("--patterns-grouper", choices=("sparse", "dense"), default=None,
                   help="grouper path for --patterns (default: the training run's, sparse "
                        "for a K-means run)")
    p.set_defaults(func=run)


def run(args) -> int:
    from logosp.data.store import SceneStore
    from logosp.evaluation.export import format_metrics_table
    from logosp.evaluation import (
        checkpoint_digest,
        evaluate_store,
        load_trained,
    )
    from logosp.evaluation.plots import plot_confusion
    from logosp.utils.atomic import atomic_write_text
    from logosp.utils.device import resolve_device
    from logosp.utils.fs import as_path, is_uri

    t0 = time.perf_counter()
    locate_common(args)
    locate(args, "out")
    if args.out is None and is_uri(args.checkpoint):
        raise ConfigError(f"checkpoint {args.checkpoint}: in a bucket, so no eval folder can "
                          "be made beside it; pass --out DIR (a folder or a bucket prefix)")
    model, centroids, cfg, ck_names, info = load_trained(
        args.checkpoint, require_centroids=not args.centroids_from,
        device=resolve_device(args.device), return_info=True)
    store = SceneStore(args.store, create=False)
    names = selected_names(args)
    cross = bool(args.centroids_from)
    class_names = _class_names(store, None if cross else ck_names)
    n_classes = len(class_names) if class_names else None
    out = as_path(args.out) if args.out else None
    if out is not None and out.exists() and not out.is_dir():
        raise InputError(f"--out: {out} exists and is not a directory")
    centroids, source = resolve_centroids(args, model, centroids, cfg, n_classes)
    m = evaluate_store(model, centroids, store, names, cfg=cfg, class_names=class_names)
    if out is None:
        # Made only now: a failed evaluation leaves no empty folder behind.
        out = new_eval_dir(args.checkpoint)
    report = {
        "checkpoint": str(args.checkpoint), "checkpoint_sha256": checkpoint_digest(args.checkpoint),
        "phase": info["phase"], "round": info["round"], "epoch": info["epoch"],
        "preset": cfg.preset, "store": str(store.path),
        "split": args.split or (names if names else "all"),
        "centroids": source, "class_names": class_names,
        **{k: m[k] for k in ("OA", "mAcc", "mIoU", "per_class_iou", "per_class_acc",
                             "n_points", "n_scenes", "n_skipped", "skipped", "n_clusters")},
        "matching": {str(k): v for k, v in m["matching"].items()},
        "confusion": m["confusion"], "per_scene": m["per_scene"],
        "seconds": time.perf_counter() - t0,
    }
    atomic_write_text(out / "metrics.json", json.dumps(report, indent=1))
    if not cross:
        _write_matching(out, m, store, names, args, class_names)
    title = f"{as_path(args.checkpoint).name} on {store.path.name}"
    plot_confusion(m["confusion"], class_names, out / "confusion.png", title=title)
    if args.patterns:
        from logosp.evaluation import plot_store_patterns

        method = args.patterns_grouper or (info["grouper"] if info["grouper"] in
                                           ("sparse", "dense") else "sparse")
        pinfo = plot_store_patterns(model, store, names, out / "patterns.png", cfg=cfg,
                                    method=method, class_names=class_names,
                                    grow_to=args.grow_to)
        report["patterns"] = {**pinfo, "grouper": method}
        atomic_write_text(out / "metrics.json", json.dumps(report, indent=1))
    label = "logosp" if not cross else f"logosp ({as_path(args.centroids_from).name} centroids)"
    print(format_metrics_table({label: m}, class_names or ()), file=sys.stdout)
    print(f"\n{m['n_scenes']} scenes, {m['n_points']} points evaluated"
          + (f"; {m['n_skipped']} scenes without labels skipped" if m["n_skipped"] else "")
          + f"; wrote {out / 'metrics.json'}, {out / 'confusion.png'}"
          + ("" if cross else f", {out / 'matching.json'}")
          + (f" and {out / 'patterns.png'}" if args.patterns else ""), file=sys.stdout)
    return 0
