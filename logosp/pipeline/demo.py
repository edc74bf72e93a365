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
5. train the sparse network (:mod:`logosp.training`): distillation of the projected
   features, then segmentation rounds, each regrowing superpoints on the network's features
   and regrouping them (``--no-train`` stops after step 4);
6. evaluate with Hungarian matching against the rooms' labels: the trained network on
   held-out rooms (no superpoints at test time), the last round's pseudo-labels on the
   training rooms, and the baselines (K-means on xyz+rgb; K-means and GFT grouping of the
   projected 2D features without any training).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from logosp.config import apply_overrides, config_to_dict, get_preset
from logosp.data.classes import DEMO_CLASSES
from logosp.data.store import SceneStore
from logosp.distributed import map_scenes
from logosp.evaluation import format_metrics_table, segmentation_metrics, write_label_ply
from logosp.exceptions import InputError
from logosp.grouping.superpoint_table import (GROUPING_METHODS, assign_points,
                                              build_superpoint_table, group_superpoints,
                                              kmeans_centroids, pool_superpoint_features)
from logosp.pipeline._failures import raise_on_failures
from logosp.utils.atomic import atomic_write_text
from logosp.utils.random import derive_seed
from logosp.utils.threads import limit_torch_threads

__all__ = ["run_demo", "GROUPERS"]

GROUPERS = GROUPING_METHODS


def _check_results(results, stage: str) -> None:
    raise_on_failures(stage, [(r.item, r.error) for r in results if not r.ok])


# ----------------------------------------------------------------------------- stages
def _generate_one(name: str, *, store_path: str, seed: int, gen: dict) -> int:
    from logosp.data.synthetic import make_room

    store = SceneStore(store_path)
    index = int(name.rsplit("_", 1)[1])
    # Same seeding as make_dataset, so room i of a seed is one room whoever builds it.
    scene = make_room(derive_seed(seed, index), name=name, **gen)
    store.write(scene)
    return scene.n_points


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


def _scene_predictions(store, names, table, per_scene, point_data, sp_labels, centroids):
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


def _strip(m: dict) -> dict:
    return {k: m[k] for k in ("OA", "mAcc", "mIoU", "per_class_iou")}


def _demo_config(*, n_scenes, n_val, seed, grouper, workers, preset, overrides):
    """Check the demo's arguments; the run's config (the preset, overrides, the seed) and
    the held-out room count."""
    if grouper not in GROUPERS:
        raise InputError(f"grouper: expected one of {GROUPERS}, got {grouper!r}")
    if n_scenes < 2:
        raise InputError(f"scenes: need at least 2 rooms, got {n_scenes}")
    n_val = max(2, n_scenes // 4) if n_val is None else int(n_val)
    if n_val < 1:
        raise InputError(f"n_val: need at least 1 held-out room, got {n_val}")
    if workers < 0:
        raise InputError(f"workers: must be >= 0, got {workers}")
    cfg = apply_overrides(get_preset(preset), overrides)
    if cfg.dataset != "demo":
        raise InputError(f"preset {preset!r} is for {cfg.dataset!r}; the demo needs a demo-* "
                         "preset")
    return apply_overrides(cfg, [f"seed={seed}", f"grouper.random_state={seed}"]), n_val


@dataclass
class _Stages:
    """What every demo stage shares: the store, the seed, how scenes are mapped (in this
    process, or as Ray tasks) and the timings so far."""

    store: SceneStore
    seed: int
    workers: int
    timings: dict = field(default_factory=dict)

    @property
    def use_ray(self) -> bool:
        return self.workers >= 1

    @property
    def n_tasks(self) -> int:
        return max(self.workers, 1)

    def map(self, key, fn, todo, desc):
        t = time.time()
        res = map_scenes(fn, todo, num_workers=self.n_tasks, use_ray=self.use_ray, desc=desc)
        _check_results(res, desc)
        self.timings[key] = round(time.time() - t, 2)
        return res


def _generate_rooms(ctx: _Stages, all_names, gen: dict) -> None:
    """Step 1: the rooms (a rerun with another generator setting must not reuse old rooms)."""
    store = ctx.store
    gen_key = json.dumps({"seed": ctx.seed, **gen}, sort_keys=True)
    if store.attrs.get("generator") != gen_key:
        for n in store.names():
            store.delete(n)
        store.set_attrs(generator=gen_key)
    ctx.map("generate", partial(_generate_one, store_path=str(store.path), seed=ctx.seed, gen=gen),
            [n for n in all_names if not store.has(n)], "generate rooms")


def _project_features(ctx: _Stages, cfg, weights, names) -> dict:
    """Step 2: features of the training rooms (the distillation targets and the
    no-training baseline), with the preset's projection settings; returns their meta."""
    from logosp.distributed.features import extract_store_features

    from logosp.features.extract import projection_settings

    t = time.time()
    fsum = extract_store_features(ctx.store, encoder="dinov2" if weights else "handcrafted",
                                  weights=weights, dataset="demo", names=names,
                                  num_workers=ctx.n_tasks, use_ray=ctx.use_ray,
                                  **projection_settings(cfg))
    raise_on_failures("features", fsum.failed)
    ctx.timings["features"] = round(time.time() - t, 2)
    return fsum.meta


def _build_superpoints(ctx: _Stages, cfg, names, fmeta: dict) -> None:
    """Step 3: initial superpoints, then growing to the last round's count."""
    from logosp.distributed.superpoints import build_superpoints, superpoint_meta

    store, seed = ctx.store, ctx.seed
    sp = cfg.superpoints.params()
    sp_method, sp_voxel, sp_min = sp.pop("method"), sp.pop("voxel_size"), sp.pop("min_points")
    smeta = superpoint_meta(sp_method, sp_voxel, sp, sp_min, seed)
    t = time.time()
    _check_results(build_superpoints(store, method=sp_method, voxel_size=sp_voxel, params=sp,
                                     min_points=sp_min, seed=seed, names=names,
                                     num_workers=ctx.n_tasks, use_ray=ctx.use_ray),
                   "superpoints")
    ctx.timings["superpoints"] = round(time.time() - t, 2)
    m_grow = cfg.growing.m_last
    gmeta = {"superpoints": smeta, "features": fmeta, "n_superpoints": m_grow, "seed": seed}
    ctx.map("growing", partial(_grow_one, store_path=str(store.path), n_superpoints=m_grow,
                               seed=seed, meta=gmeta),
            [n for n in names if not store.has_array(n, "superpoints_grown", gmeta)], "growing")


def _group_projected(ctx: _Stages, cfg, names, grouper: str) -> dict:
    """Step 4, without training: pool the projected features per grown superpoint, group
    every superpoint, label the points; and the K-means baseline on the same table."""
    store, seed = ctx.store, ctx.seed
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
    ctx.timings["grouping"] = round(time.time() - t, 2)
    C = cfg.grouper.n_classes
    gt_train = np.concatenate([store.load(n, frames=False).labels for n in names])
    preds = _scene_predictions(store, names, table, per_scene, point_data, sp_labels,
                               centroids)
    grouped = segmentation_metrics(np.concatenate(preds), gt_train, C, class_names=DEMO_CLASSES)
    no_train_name = {"sparse": "gft_sparse_projected", "dense": "gft_dense_projected",
                     "kmeans": "kmeans_superpoints_projected"}[grouper]
    baselines = {no_train_name: grouped}
    if grouper != "kmeans":
        km_labels, km_cent = kmeans_centroids(table.features, C, random_state=seed)
        baselines["kmeans_superpoints_projected"] = segmentation_metrics(
            np.concatenate(_scene_predictions(store, names, table, per_scene, point_data,
                                              km_labels, km_cent)),
            gt_train, C, class_names=DEMO_CLASSES)
    return {"grouped": grouped, "preds": preds, "baselines": baselines, "info": ginfo,
            "n_superpoints": len(table)}


def _train_and_evaluate(ctx: _Stages, cfg, names, val_names, run_dir: Path, *, grouper,
                        distill, model_planes, resume, log, verbose) -> dict:
    """Steps 5 and 6: train the network (distillation, rounds), evaluate it on the held-out
    and the training rooms; the metrics entries, table rows and the room shown as PLY."""
    from logosp.evaluation import evaluate_store, predict_labels
    from logosp.models.checkpoint import load_checkpoint
    from logosp.models.network import make_network
    from logosp.pipeline.train import fit
    from logosp.training.spec import TrainSpec

    store = ctx.store
    spec = TrainSpec(cfg=cfg, store=str(store.path), names=tuple(names), run_dir=str(run_dir),
                     grouper=grouper, distill=distill, model_planes=tuple(model_planes))
    if not resume and run_dir.exists():
        log(f"starting a new training run in {run_dir} (pass --resume to continue one)")
        import shutil

        shutil.rmtree(run_dir)
    t = time.time()
    summary = fit(spec, num_workers=ctx.workers, resume=resume, log=log, show_progress=verbose)
    ctx.timings["training"] = round(time.time() - t, 2)
    state = load_checkpoint(run_dir / "checkpoint.pt")
    model = make_network(model_planes, ctx.seed)
    model.load_state_dict(state["model"])
    cent = state["centroids"]
    t = time.time()
    ev = partial(evaluate_store, model, cent, store, cfg=cfg, class_names=DEMO_CLASSES,
                 show_progress=False)
    net = ev(val_names)
    # The same network on the training rooms, to compare with the pseudo-labels it
    # learnt from on the same points.
    net_train = ev(names)
    ctx.timings["evaluate"] = round(time.time() - t, 2)
    last = summary["pseudo_labels"][-1]
    method_name = f"logosp_{grouper}"
    result = {"method": method_name, **_strip(net),
              "per_class_acc": net["per_class_acc"],
              "train_split": _strip(net_train),
              "pseudo_labels": {**last.get("metrics", {}),
                                "round": last["round"],
                                "labelled_share": last.get("labelled_share")},
              "rounds": [{"round": i["round"], "n_superpoints": i["n_superpoints"],
                          "mIoU": i.get("metrics", {}).get("mIoU")}
                         for i in summary["pseudo_labels"]],
              "training_seconds": summary["seconds"]}
    table_rows = {f"{method_name} (val)": net, f"{method_name} (train)": net_train,
                  "pseudo_labels (train)": last.get("metrics", {})}
    s0 = store.load(val_names[0], frames=False)
    pred = predict_labels(model, s0.xyz, s0.rgb, cent, voxel_size=cfg.network.voxel_size,
                          input_mode=cfg.network.input)
    return {"result": result, "table_rows": table_rows,
            "shown": (val_names[0], pred, net["matching"])}


def _write_room_plys(store, out: Path, name, pred, matching, n_classes) -> None:
    """Coloured PLY files of one room (held-out when trained): the prediction matched to
    classes, the truth and the grown superpoints."""
    room = store.load(name, frames=False)
    mapped = np.array([matching.get(int(c), -1) for c in range(int(pred.max()) + 1)])
    write_label_ply(out / f"{name}_pred.ply", room.xyz, mapped[pred], n_classes)
    write_label_ply(out / f"{name}_gt.ply", room.xyz, room.labels, n_classes)
    if store.has_array(name, "superpoints_grown"):
        write_label_ply(out / f"{name}_superpoints.ply", room.xyz,
                        store.load_array(name, "superpoints_grown"))


def run_demo(out, *, n_scenes: int = 20, n_val: Optional[int] = None, seed: int = 0,
             grouper: str = "sparse", workers: int = 0, preset: str = "demo-paper",
             overrides: Sequence[str] = (), weights: Optional[str] = None,
             n_points: int = 20000, n_frames: int = 6, image_size=(120, 160),
             train: bool = True, resume: bool = False, distill: bool = True,
             model_planes=(16, 32, 64, 128), verbose: bool = True) -> dict:
    """Run the demo end to end and write ``out/metrics.json``.

    Parameters
    ----------
    out : str or PathLike
        Output folder: ``store/`` (rooms, features, superpoints), ``train/`` (checkpoint,
        pseudo-labels, history), ``metrics.json``, ``config.yaml``, PLY files of one room.
    n_scenes : int, default=20
        Training rooms.
    n_val : int, optional
        Held-out rooms the trained network is evaluated on (default ``max(2, n_scenes // 4)``).
    seed : int, default=0
        Seeds the rooms, growing, K-means, the grouper and training.
    grouper : {"sparse", "dense", "kmeans"}, default="sparse"
        Grouping of the pseudo-label rounds: GFT kNN + partial eigensolver, GFT exact dense,
        or K-means (the GrowSP-style ablation).
    workers : int, default=0
        0 runs everything in this process. N >= 1: per-scene stages as N concurrent Ray tasks
        and training on a Ray Train group of N workers.
    preset : str, default="demo-paper"
        ``demo-paper`` (rounds of regrowing) or ``demo-authors_code``; ``overrides`` are
        ``section.field=value`` strings.
    weights : str, optional
        DINOv2 checkpoint; without it the weight-free handcrafted encoder is used.
    n_points, n_frames, image_size
        Size of each generated room and its rendered frames.
    train : bool, default=True
        False stops after grouping the projected features (no network).
    resume : bool, default=False
        Continue the training run in ``out/train``; without it a previous run there is
        replaced. Per-scene stages always skip finished scenes.
    distill : bool, default=True
        False is the "no distillation" ablation: the first pseudo-labels come from the
        projected 2D features and the network is trained from scratch on them.
    model_planes : tuple of 4 ints, default=(16, 32, 64, 128)
        Stage widths of Res16FPN18: half the authors' (32, 64, 128, 256), faster per step on
        a CPU core (``benchmarks/README.md``), so that the demo trains for more steps.

    Returns
    -------
    metrics : dict
        The content of ``metrics.json``.
    """
    t_start = time.time()
    limit_torch_threads()
    cfg, n_val = _demo_config(n_scenes=n_scenes, n_val=n_val, seed=seed, grouper=grouper,
                              workers=workers, preset=preset, overrides=overrides)
    log = print if verbose else (lambda *a, **k: None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store = SceneStore(out / "store")
    store.set_attrs(dataset="demo", class_names=list(DEMO_CLASSES))
    names = [f"room_{i:04d}" for i in range(n_scenes)]
    val_names = [f"room_{i:04d}" for i in range(n_scenes, n_scenes + n_val)]
    ctx = _Stages(store=store, seed=seed, workers=workers)
    gen = {"n_points": n_points, "n_frames": n_frames, "image_size": tuple(image_size)}
    _generate_rooms(ctx, names + val_names, gen)
    fmeta = _project_features(ctx, cfg, weights, names)
    _build_superpoints(ctx, cfg, names, fmeta)
    projected = _group_projected(ctx, cfg, names, grouper)
    grouped = projected["grouped"]
    no_train_name = {"sparse": "gft_sparse_projected", "dense": "gft_dense_projected",
                     "kmeans": "kmeans_superpoints_projected"}[grouper]
    baselines = {"kmeans_xyzrgb": _kmeans_xyzrgb(store, names, cfg.grouper.n_classes, seed),
                 **projected["baselines"]}
    result = {"dataset": "demo", "grouper": grouper,
              "encoder": "dinov2" if weights else "handcrafted", "preset": cfg.preset,
              "schedule": cfg.preset.split("-", 1)[1], "n_scenes": n_scenes,
              "n_val_scenes": n_val if train else 0, "seed": seed}
    shown = (names[0], projected["preds"][0], grouped["matching"])
    table_rows = {}
    if train:
        trained = _train_and_evaluate(ctx, cfg, names, val_names, out / "train", grouper=grouper,
                                      distill=distill, model_planes=model_planes,
                                      resume=resume, log=log, verbose=verbose)
        result.update(trained["result"])
        table_rows, shown = trained["table_rows"], trained["shown"]
    else:
        result.update({"method": no_train_name, **_strip(grouped),
                       "per_class_acc": grouped["per_class_acc"]})
    result["grouper_info"] = projected["info"]
    result["baselines"] = {k: _strip(v) for k, v in baselines.items()}
    result["timings_s"] = ctx.timings
    _write_room_plys(store, out, *shown, cfg.grouper.n_classes)
    result["seconds"] = round(time.time() - t_start, 2)
    import yaml

    atomic_write_text(out / "config.yaml", yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
    atomic_write_text(out / "metrics.json", json.dumps(result, indent=2))
    rows = {**table_rows, **baselines} if train else {no_train_name: grouped, **{
        k: v for k, v in baselines.items() if k != no_train_name}}
    log(format_metrics_table(rows, DEMO_CLASSES))
    log(f"\n{n_scenes} training rooms, {n_val if train else 0} held-out, "
        f"{projected['n_superpoints']} superpoints; {result['seconds']} s; wrote "
        f"{out / 'metrics.json'}")
    return result
