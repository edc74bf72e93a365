"""What a job can measure without training (``--baselines``, on by default in the demo):
the projected 2D features pooled on grown superpoints and grouped by the run's grouper, and
K-means baselines (on the superpoints, and on per-point xyz + rgb); and the demo's showcase
files (``view.html`` and PLY files of the room it shows)."""

from __future__ import annotations

import time
from functools import partial
from pathlib import Path
from typing import Sequence

import numpy as np

from logosp.data.store import SceneStore
from logosp.evaluation import segmentation_metrics, write_label_ply
from logosp.grouping.superpoint_table import (assign_points, build_superpoint_table,
                                              group_superpoints, kmeans_centroids,
                                              pool_superpoint_features)
from logosp.utils.random import derive_seed

__all__ = ["baselines", "showcase", "NO_TRAIN_NAMES"]

#: The metrics' name of the projected features' grouping by each grouper.
NO_TRAIN_NAMES = {"sparse": "gft_sparse_projected", "dense": "gft_dense_projected",
                  "kmeans": "kmeans_superpoints_projected",
                  "distributed": "gft_sparse_projected"}


def _grow_one(name: str, *, store_path: str, n_superpoints: int, seed: int,
              metas: dict) -> int:
    from logosp.superpoints import grow_superpoints

    store = SceneStore(store_path)
    grown = grow_superpoints(store.load_array(name, "superpoints"),
                             store.load_array(name, "features").astype(np.float32),
                             n_superpoints, random_state=derive_seed(seed, "grow", name))
    store.write_array(name, "superpoints_grown", grown, meta=metas[name])
    return int(grown.max(initial=-1)) + 1


def _grow(ctx, names: list) -> list:
    """Superpoints grown on the projected features to the last round's count; returns the
    scenes grown (a failing scene is recorded and left out, as in every stage)."""
    from logosp.distributed import map_scenes
    from logosp.distributed.superpoints import settings_meta
    from logosp.pipeline.stages import Outcome

    t, store, cfg = time.time(), ctx.store, ctx.cfg
    sp = settings_meta(cfg.superpoints, cfg.seed)
    metas = {n: {"superpoints": sp, "features": store.array_meta(n, "features"),
                 "n_superpoints": cfg.growing.m_last, "seed": cfg.seed} for n in names}
    todo = [n for n in names if not store.has_array(n, "superpoints_grown", metas[n])]
    res = map_scenes(partial(_grow_one, store_path=str(store.path),
                             n_superpoints=cfg.growing.m_last, seed=cfg.seed, metas=metas),
                     todo, desc="growing", **ctx.tasks)
    out = Outcome.of_results(res, skipped=lambda v: False)
    out.skipped = len(names) - len(todo)
    return ctx.record("growing", names, out, time.time() - t)


def _kmeans_xyzrgb(store: SceneStore, names: Sequence[str], n_classes: int, seed: int,
                   class_names) -> dict:
    """K-means on per-point xyz (scene-centred) + rgb, fitted on a sample of all points of
    the split, every point predicted."""
    from sklearn.cluster import KMeans

    rng = np.random.default_rng(seed)
    xs, gts = [], []
    for n in names:
        s = store.load(n, frames=False)
        xs.append(np.concatenate([s.xyz - s.xyz.min(axis=0), s.rgb.astype(np.float32) / 255.0],
                                 axis=1))
        gts.append(s.labels)
    x = np.concatenate(xs)
    x = (x - x.mean(axis=0)) / (x.std(axis=0) + 1e-6)
    sample = x[rng.choice(x.shape[0], size=min(x.shape[0], 60000), replace=False)]
    km = KMeans(n_clusters=n_classes, n_init=3, random_state=seed).fit(sample)
    return segmentation_metrics(km.predict(x), np.concatenate(gts), n_classes,
                                class_names=class_names)


def _point_labels(store, names, table, per_scene, point_data, sp_labels, centroids) -> list:
    """Point labels of every scene from the grouping of their pooled superpoints."""
    preds = []
    for i, n in enumerate(names):
        ids, feats, mask = point_data[i]
        rows = table.rows_of(i)
        lab = np.full(per_scene[i][0].shape[0], -1, np.int64)
        lab[table.local_id[rows]] = sp_labels[rows]
        preds.append(assign_points(ids, lab, feats, mask, centroids,
                                   store.load(n, frames=False).xyz))
    return preds


def baselines(ctx, names: list) -> dict:
    """Group the projected features of the training scenes without any training, and the
    K-means baselines, on the labelled ones; returns ``grouped`` (the projected grouping's
    metrics), ``preds`` (its point labels per scene), ``baselines`` (name -> metrics),
    ``info`` (the grouper's) and ``n_superpoints``, or None when no scene has labels."""
    t, store, cfg = time.time(), ctx.store, ctx.cfg
    labelled = [n for n in names if store.load(n, frames=False).labels is not None]
    if not labelled:
        ctx.log("baselines: no training scene has labels; nothing to measure them on")
        return None
    names = _grow(ctx, labelled)
    per_scene, point_data = [], []
    for n in names:
        ids = store.load_array(n, "superpoints_grown")
        feats = store.load_array(n, "features").astype(np.float32)
        mask = store.load_array(n, "feature_mask")
        per_scene.append(pool_superpoint_features(ids, feats, mask))
        point_data.append((ids, feats, mask))
    table = build_superpoint_table(per_scene, names)
    method = "sparse" if ctx.spec.grouper == "distributed" else ctx.spec.grouper
    sp_labels, centroids, info = group_superpoints(method, table.features, cfg.grouper)
    C, classes = cfg.grouper.n_classes, ctx.plan.dataset.classes
    gt = np.concatenate([store.load(n, frames=False).labels for n in names])
    preds = _point_labels(store, names, table, per_scene, point_data, sp_labels, centroids)
    grouped = segmentation_metrics(np.concatenate(preds), gt, C, class_names=classes)
    out = {"kmeans_xyzrgb": _kmeans_xyzrgb(store, names, C, cfg.seed, classes),
           NO_TRAIN_NAMES[ctx.spec.grouper]: grouped}
    if method != "kmeans":
        km_labels, km_cent = kmeans_centroids(table.features, C, random_state=cfg.seed)
        out["kmeans_superpoints_projected"] = segmentation_metrics(
            np.concatenate(_point_labels(store, names, table, per_scene, point_data,
                                         km_labels, km_cent)), gt, C, class_names=classes)
    seconds = time.time() - t
    ctx.stages["baselines"] = {"seconds": round(seconds, 2), "n_superpoints": len(table)}
    ctx.log(f"baselines: {len(table)} grown superpoints of {len(names)} scenes grouped "
            f"without training ({method}), mIoU {100 * grouped['mIoU']:.1f}; K-means on "
            f"xyz+rgb {100 * out['kmeans_xyzrgb']['mIoU']:.1f} ({seconds:.1f} s)")
    return {"grouped": grouped, "preds": dict(zip(names, preds)), "baselines": out,
            "info": info, "n_superpoints": len(table)}


def showcase(ctx, name: str, pred: np.ndarray, matching: dict, page) -> None:
    """``OUT/view.html`` (a copy of the scene's page) and coloured PLY files of the scene:
    the prediction matched to the classes, the ground truth and the grown superpoints."""
    out: Path = ctx.plan.out
    room = ctx.store.load(name, frames=False)
    n_classes = ctx.cfg.grouper.n_classes
    mapped = np.array([matching.get(int(c), -1) for c in range(int(pred.max()) + 1)])
    write_label_ply(out / f"{name}_pred.ply", room.xyz, mapped[pred], n_classes)
    if room.labels is not None:
        write_label_ply(out / f"{name}_gt.ply", room.xyz, room.labels, n_classes)
    if ctx.store.has_array(name, "superpoints_grown"):
        write_label_ply(out / f"{name}_superpoints.ply", room.xyz,
                        ctx.store.load_array(name, "superpoints_grown"))
    if page is not None:
        from logosp.utils.atomic import atomic_write_bytes
        from logosp.utils.fs import as_path

        atomic_write_bytes(out / "view.html", as_path(page).read_bytes())  # local or bucket
