"""The embedded demo: the whole method on procedurally generated rooms, offline.

Stages (each resumable: a rerun skips scenes whose outputs exist with the same settings):

1. generate rooms with rendered RGB-D frames (:mod:`logosp.data.synthetic`) into a store;
2. encode every frame with a pixel encoder (the weight-free
   :class:`~logosp.features.encoders.HandcraftedEncoder`, or DINOv2 when weights are given)
   and project the feature maps onto the points (:mod:`logosp.features.projection`);
3. initial superpoints (VCCS + region growing, :func:`logosp.superpoints.compute`) and
   bottom-up growing on the projected features;
4. group all superpoints of the dataset into classes: the GFT grouper (``dense`` = exact
   path, ``sparse`` = kNN graph + partial eigensolver) or ``kmeans`` (GrowSP-style baseline);
5. evaluate with Hungarian matching against the rooms' labels, next to the baselines.
"""

from __future__ import annotations

import json
import time
from functools import partial
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from logosp.config import Config, apply_overrides, config_to_dict, get_preset
from logosp.data.classes import DEMO_CLASSES
from logosp.data.store import SceneStore
from logosp.distributed import map_scenes
from logosp.evaluation import format_metrics_table, segmentation_metrics, write_label_ply
from logosp.exceptions import InputError, LogospError
from logosp.pipeline.grouping import (GROUPING_METHODS, assign_points, build_superpoint_table,
                                      group_superpoints, kmeans_centroids,
                                      pool_superpoint_features)
from logosp.utils.atomic import atomic_write_text
from logosp.utils.random import derive_seed

__all__ = ["run_demo", "GROUPERS"]

GROUPERS = GROUPING_METHODS


def _check_results(results, stage: str) -> None:
    failed = [r for r in results if not r.ok]
    if failed:
        lines = "; ".join(f"{r.item}: {r.error}" for r in failed[:5])
        raise LogospError(f"{stage}: {len(failed)} scene(s) failed: {lines}")


# ----------------------------------------------------------------------------- stages
def _generate_one(name: str, *, store_path: str, seed: int, gen: dict) -> int:
    from logosp.data.synthetic import make_room

    store = SceneStore(store_path)
    index = int(name.rsplit("_", 1)[1])
    # Same seeding as make_dataset, so room i of a seed is one room whoever builds it.
    scene = make_room(derive_seed(seed, index), name=name, **gen)
    store.write(scene)
    return scene.n_points


def _encoder_from(spec: dict):
    if spec["kind"] == "dinov2":
        from logosp.features.dinov2 import DINOv2Encoder

        return DINOv2Encoder.from_weights(spec["weights"])
    from logosp.features.encoders import HandcraftedEncoder

    return HandcraftedEncoder(dim=spec["dim"], stride=spec["stride"], random_state=spec["seed"])


def _features_one(name: str, *, store_path: str, enc: dict, proj: dict, meta: dict) -> float:
    import torch

    from logosp.features.projection import project_features

    store = SceneStore(store_path)
    scene = store.load(name)
    encoder = _encoder_from(enc)
    images = np.stack([f.image for f in scene.frames])
    depths = [f.depth for f in scene.frames]
    intr = np.stack([f.intrinsics for f in scene.frames])
    with torch.no_grad():
        maps = encoder.encode(images, depths=depths, intrinsics=intr)
    res = project_features(scene.xyz, scene.frames, maps, border=proj["border"],
                           depth_ratio=proj["depth_ratio"], mode=proj["mode"])
    store.write_array(name, "features", res.features.numpy().astype(np.float16), meta=meta)
    store.write_array(name, "feature_mask", res.mask.numpy(), meta=meta)
    return float(res.mask.float().mean())


def _grow_one(name: str, *, store_path: str, n_superpoints: int, seed: int, meta: dict) -> int:
    from logosp.superpoints import grow_superpoints

    store = SceneStore(store_path)
    ids = store.load_array(name, "superpoints")
    feats = store.load_array(name, "features").astype(np.float32)
    grown = grow_superpoints(ids, feats, n_superpoints,
                             random_state=derive_seed(seed, "grow", name))
    store.write_array(name, "superpoints_grown", grown, meta=meta)
    return int(grown.max(initial=-1)) + 1


# ------------------------------------------------------------------------------- demo
def _kmeans_xyzrgb(store: SceneStore, names: Sequence[str], n_classes: int, seed: int):
    """Baseline: K-means on per-point xyz (scene-centred) + rgb, fitted on a sample of all
    points of the dataset, every point predicted; reported as ``kmeans_xyzrgb``."""
    from sklearn.cluster import KMeans

    rng = np.random.default_rng(seed)
    xs, gts = [], []
    for n in names:
        s = store.load(n, frames=False)
        xyz = s.xyz - s.xyz.min(axis=0)
        xs.append(np.concatenate([xyz, s.rgb.astype(np.float32) / 255.0], axis=1))
        gts.append(s.labels)
    x = np.concatenate(xs)
    mu, sd = x.mean(axis=0), x.std(axis=0) + 1e-6
    x = (x - mu) / sd
    sample = x[rng.choice(x.shape[0], size=min(x.shape[0], 60000), replace=False)]
    km = KMeans(n_clusters=n_classes, n_init=3, random_state=seed).fit(sample)
    return segmentation_metrics(km.predict(x), np.concatenate(gts), n_classes,
                                class_names=DEMO_CLASSES)


def run_demo(out, *, n_scenes: int = 20, seed: int = 0, grouper: str = "sparse",
             workers: int = 1, preset: str = "demo-paper", overrides: Sequence[str] = (),
             weights: Optional[str] = None, n_points: int = 20000, n_frames: int = 6,
             image_size=(120, 160), verbose: bool = True) -> dict:
    """Run the demo end to end and write ``out/metrics.json``.

    Parameters
    ----------
    out : str or PathLike
        Output folder: ``store/`` (scenes, features, superpoints), ``metrics.json``,
        ``config.yaml``, PLY files of one room.
    n_scenes : int, default=20
    seed : int, default=0
        Seeds room generation, growing, K-means and the grouper.
    grouper : {"sparse", "dense", "kmeans"}, default="sparse"
    workers : int, default=1
        Scenes processed at once; above 1 the per-scene stages run as Ray tasks.
    preset : str, default="demo-paper"
        Configuration preset; ``overrides`` are ``section.field=value`` strings.
    weights : str, optional
        DINOv2 checkpoint; without it the weight-free handcrafted encoder is used.
    n_points, n_frames, image_size
        Size of each generated room and its rendered frames.

    Returns
    -------
    metrics : dict
        The content of ``metrics.json``.
    """
    t_start = time.time()
    if grouper not in GROUPERS:
        raise InputError(f"grouper: expected one of {GROUPERS}, got {grouper!r}")
    if n_scenes < 1:
        raise InputError(f"scenes: need at least 1 scene, got {n_scenes}")
    if workers < 1:
        raise InputError(f"workers: must be >= 1, got {workers}")
    cfg = apply_overrides(get_preset(preset), overrides)
    if cfg.dataset != "demo":
        raise InputError(f"preset {preset!r} is for {cfg.dataset!r}; the demo needs a demo-* "
                         "preset")
    cfg = apply_overrides(cfg, [f"seed={seed}", f"grouper.random_state={seed}"])
    log = print if verbose else (lambda *a, **k: None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store = SceneStore(out / "store")
    store.set_attrs(dataset="demo", class_names=list(DEMO_CLASSES))
    sp_path = str(store.path)
    names = [f"room_{i:04d}" for i in range(n_scenes)]
    use_ray = workers > 1
    run = partial(map_scenes, num_workers=workers, use_ray=use_ray)
    timings = {}

    def stage(key, fn, todo, desc):
        t = time.time()
        res = run(fn, todo, desc=desc)
        _check_results(res, desc)
        timings[key] = round(time.time() - t, 2)
        return res

    # 1. rooms (a rerun with another generator setting must not reuse old rooms)
    gen = {"n_points": n_points, "n_frames": n_frames, "image_size": tuple(image_size)}
    gen_key = json.dumps({"seed": seed, **gen}, sort_keys=True)
    if store.attrs.get("generator") != gen_key:
        for n in store.names():
            store.delete(n)
        store.set_attrs(generator=gen_key)
    stage("generate", partial(_generate_one, store_path=sp_path, seed=seed, gen=gen),
          [n for n in names if not store.has(n)], "generate rooms")

    # 2. features
    p = cfg.projection
    enc = ({"kind": "dinov2", "weights": str(weights)} if weights else
           {"kind": "handcrafted", "dim": 384, "stride": 4, "seed": seed})
    fmeta = {"encoder": enc, "border": p.border, "depth_ratio": p.depth_ratio, "mode": p.mode}
    stage("features", partial(_features_one, store_path=sp_path, enc=enc,
                              proj={"border": p.border, "depth_ratio": p.depth_ratio,
                                    "mode": p.mode}, meta=fmeta),
          [n for n in names if not (store.has_array(n, "features", fmeta)
                                    and store.has_array(n, "feature_mask", fmeta))],
          "project features")

    # 3. superpoints, then growing to the last round's count
    from logosp.distributed.superpoints import build_superpoints, superpoint_meta

    sp = cfg.superpoints.params()
    sp_method, sp_voxel, sp_min = sp.pop("method"), sp.pop("voxel_size"), sp.pop("min_points")
    smeta = superpoint_meta(sp_method, sp_voxel, sp, sp_min, seed)
    t = time.time()
    _check_results(build_superpoints(store, method=sp_method, voxel_size=sp_voxel, params=sp,
                                     min_points=sp_min, seed=seed, names=names,
                                     num_workers=workers, use_ray=use_ray), "superpoints")
    timings["superpoints"] = round(time.time() - t, 2)
    m_grow = cfg.growing.m_last
    gmeta = {"superpoints": smeta, "features": fmeta, "n_superpoints": m_grow, "seed": seed}
    stage("growing", partial(_grow_one, store_path=sp_path, n_superpoints=m_grow, seed=seed,
                             meta=gmeta),
          [n for n in names if not store.has_array(n, "superpoints_grown", gmeta)], "growing")

    # 4. pool and group every superpoint of the dataset
    t = time.time()
    per_scene, point_data = [], []
    for n in names:
        ids = store.load_array(n, "superpoints_grown")
        feats = store.load_array(n, "features").astype(np.float32)
        mask = store.load_array(n, "feature_mask")
        per_scene.append(pool_superpoint_features(ids, feats, mask))
        point_data.append((ids, feats, mask))
    table = build_superpoint_table(per_scene, names)
    sp_labels, centroids, ginfo = group_superpoints(grouper, table.features, cfg.grouper)
    timings["grouping"] = round(time.time() - t, 2)

    # 5. point labels and evaluation
    preds, gts = [], []
    for i, n in enumerate(names):
        ids, feats, mask = point_data[i]
        rows = table.rows_of(i)
        lab = np.full(per_scene[i][0].shape[0], -1, np.int64)
        lab[table.local_id[rows]] = sp_labels[rows]
        scene = store.load(n, frames=False)
        preds.append(assign_points(ids, lab, feats, mask, centroids, scene.xyz))
        gts.append(scene.labels)
    C = cfg.grouper.n_classes
    pred_all, gt_all = np.concatenate(preds), np.concatenate(gts)
    method_name = {"sparse": "logosp_gft_sparse", "dense": "logosp_gft_dense",
                   "kmeans": "kmeans_superpoints"}[grouper]
    metrics = segmentation_metrics(pred_all, gt_all, C, class_names=DEMO_CLASSES)
    baselines = {"kmeans_xyzrgb": _kmeans_xyzrgb(store, names, C, seed)}
    if grouper != "kmeans":
        km_labels, km_cent = kmeans_centroids(table.features, C, random_state=seed)
        km_pred = []
        for i, n in enumerate(names):
            ids, feats, mask = point_data[i]
            rows = table.rows_of(i)
            lab = np.full(per_scene[i][0].shape[0], -1, np.int64)
            lab[table.local_id[rows]] = km_labels[rows]
            km_pred.append(assign_points(ids, lab, feats, mask, km_cent,
                                         store.load(n, frames=False).xyz))
        baselines["kmeans_superpoints"] = segmentation_metrics(
            np.concatenate(km_pred), gt_all, C, class_names=DEMO_CLASSES)
    timings["evaluate"] = round(time.time() - t - timings["grouping"], 2)

    # Outputs: coloured PLY files of the first room, matched to class colours.
    match = metrics["matching"]
    first = store.load(names[0], frames=False)
    mapped = np.array([match.get(int(c), -1) for c in range(int(preds[0].max()) + 1)])
    write_label_ply(out / f"{names[0]}_pred.ply", first.xyz, mapped[preds[0]], C)
    write_label_ply(out / f"{names[0]}_gt.ply", first.xyz, first.labels, C)
    write_label_ply(out / f"{names[0]}_superpoints.ply", first.xyz, point_data[0][0])

    def strip(m):
        return {k: m[k] for k in ("OA", "mAcc", "mIoU", "per_class_iou")}

    result = {
        "method": method_name,
        **strip(metrics),
        "per_class_acc": metrics["per_class_acc"],
        "baselines": {k: strip(v) for k, v in baselines.items()},
        "grouper": grouper,
        "encoder": "dinov2" if weights else "handcrafted",
        "preset": cfg.preset,
        "n_scenes": n_scenes,
        "n_points": int(gt_all.shape[0]),
        "n_superpoints": len(table),
        "seed": seed,
        "timings_s": timings,
        "seconds": round(time.time() - t_start, 2),
    }
    result["grouper_info"] = ginfo
    import yaml

    atomic_write_text(out / "config.yaml", yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
    atomic_write_text(out / "metrics.json", json.dumps(result, indent=2))
    log(format_metrics_table({method_name: metrics, **baselines}, DEMO_CLASSES))
    log(f"\n{n_scenes} rooms, {gt_all.shape[0]} points, {len(table)} superpoints; "
        f"{result['seconds']} s; wrote {out / 'metrics.json'}")
    return result
