"""Your own scans end to end: a folder of clouds (and posed frames) in, segmented clouds out.

``jobs/scans.py`` calls :func:`run_scans_job`. Stages, each a set of per-scan Ray tasks that
skips what is already on disk with the same settings (so the same command resumes):

1. **prepare** every ``DIR/<scan>.<ply|pcd|las|laz|npy>`` (and its ``DIR/<scan>/`` frames)
   into ``OUT/store`` (:class:`logosp.data.scans.ScansReader`);
2. **features**: DINOv2 features projected from the frames of the scans that have them; a
   scan without frames gets no distillation target, and when no scan has frames the first
   pseudo-labels come from the points' colour and normals
   (:mod:`logosp.distributed.frameless`) and the network trains without distillation;
3. **superpoints** (VCCS + region growing);
4. **training** on a Ray Train worker group: distillation (when there are frames), then the
   segmentation rounds (growing, GFT grouping, pseudo-labels), in
   ``OUT/runs/<training hash>/`` (a changed setting trains a new run, reusing 1-3);
5. **prediction**: ``OUT/pred/<scan>.npy`` (int64, one label in ``[0, N)`` per point of the
   input file, in file order; ``-1`` only for points with NaN/inf coordinates) and
   ``OUT/pred/<scan>.ply`` (every input point, its colour and an int ``label``).

A scan that fails a stage (unreadable cloud, frames that disagree with their trajectory,
intrinsics in another format, fewer points than a superpoint needs, ...) is skipped with a
one-line reason in the log and in ``OUT/failures.json`` (``{"scene", "stage", "file",
"error"}``); the others finish. ``OUT/metrics.json`` holds per-stage summaries, whether
distillation ran and on which scans, and, where ``DIR/<scan>.labels.npy`` exist, OA / mAcc /
mIoU of the predictions (Hungarian-matched).
"""

from __future__ import annotations

import dataclasses
import json
import re
import time
from functools import partial
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from logosp.config import apply_overrides, config_to_dict, get_preset
from logosp.data.store import SceneStore
from logosp.exceptions import ConfigError, InputError, LogospError
from logosp.utils.atomic import atomic_write_text
from logosp.utils.threads import limit_torch_threads

__all__ = ["run_scans_job", "predict_scan"]

_PRED_KEY = "prediction"
_PATH_RE = re.compile(r"^(?:\w+Error: )?(/[^:]+?):")


def _failure(scan: str, stage: str, error: str, default_file) -> dict:
    """One failures.json record; ``file`` is the path the error names, else the scan's."""
    m = _PATH_RE.match(error)
    file = m.group(1) if m and Path(m.group(1)).exists() else (
        str(default_file) if default_file is not None else None)
    return {"scene": scan, "stage": stage, "file": file, "error": error}


# --------------------------------------------------------------------------- prediction
_MODELS: dict = {}


def _model(checkpoint: str, device):
    from logosp.evaluation import load_trained

    if checkpoint not in _MODELS:
        _MODELS.clear()
        _MODELS[checkpoint] = load_trained(checkpoint, device=device or "cpu")
    return _MODELS[checkpoint]


def predict_scan(scan: str, *, store_path: str, reader, checkpoint: str, digest: str,
                 out_dir: str, device=None, overwrite: bool = False) -> dict:
    """Predict one scan and write ``<scan>.npy`` and ``<scan>.ply`` for its input points.

    The store array ``prediction`` (the scene's points, with the checkpoint's digest as
    meta) marks the scan done; a rerun with the same checkpoint skips it when the two files
    exist too.

    Returns
    -------
    dict
        ``status`` ("computed" or "skipped"), ``n_points`` (of the input file),
        ``n_unlabelled`` (points with NaN/inf coordinates: label -1).
    """
    from logosp.data.clouds import write_labelled_ply
    from logosp.evaluation import predict_labels

    store = SceneStore(store_path, create=False)
    out = Path(out_dir)
    npy, ply = out / f"{scan}.npy", out / f"{scan}.ply"
    meta = {"checkpoint": digest}
    if (not overwrite and store.has_array(scan, _PRED_KEY, meta) and npy.is_file()
            and ply.is_file()):
        n = int(np.load(npy, mmap_mode="r").shape[0])
        return {"status": "skipped", "n_points": n, "n_unlabelled": None}
    model, centroids, cfg, _ = _model(checkpoint, device)
    s = store.load(scan, frames=False)
    labels = predict_labels(model, s.xyz, s.rgb, centroids, voxel_size=cfg.network.voxel_size,
                            input_mode=cfg.network.input)
    cloud, rgb, kept = reader.source_points(scan)
    if int(kept.sum()) != s.n_points:
        raise InputError(f"{cloud.path}: the cloud has {int(kept.sum())} points now, the stored "
                         f"scan {s.n_points}; the file changed since it was prepared (rerun "
                         "into a new --out)")
    full = np.full(cloud.n_points, -1, np.int64)
    full[kept] = labels
    from logosp.utils.atomic import atomic_path

    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(npy) as tmp, open(tmp, "wb") as fh:
        np.save(fh, full)
    write_labelled_ply(ply, cloud.xyz, rgb, full)
    # Last: its presence with this meta marks the scan done.
    store.write_array(scan, _PRED_KEY, labels, meta=meta)
    return {"status": "computed", "n_points": int(cloud.n_points),
            "n_unlabelled": int((~kept).sum())}


# ---------------------------------------------------------------------------------- job
def run_scans_job(root, out, *, classes: int, weights=None, preset: str = "scans-paper",
                  overrides: Sequence[str] = (), device: Optional[str] = None,
                  workers: int = 2, train_workers: int = 1, use_gpu: bool = False,
                  grouper: str = "sparse", frame_stride: int = 1, n_views: int = 10,
                  log: Callable = print) -> dict:
    """Segment a folder of your own scans into ``classes`` classes (module docstring).

    Parameters
    ----------
    root : str or PathLike
        ``DIR`` of the layout in :mod:`logosp.data.scans`.
    out : str or PathLike
        Output folder: ``store/``, ``runs/<hash>/``, ``pred/``, ``metrics.json``,
        ``failures.json``, ``config.yaml``. A rerun resumes.
    classes : int
        Number of classes N (sets ``grouper.n_classes``).
    weights : str or PathLike, optional
        DINOv2 ViT-S/14 checkpoint; required when any scan has frames.
    preset : str, default="scans-paper"
        ``overrides`` are ``section.field=value`` strings applied after ``classes``.
    device : str, optional
        Feature extraction and prediction device (e.g. ``"cuda"``).
    workers : int, default=2
        Per-scan Ray tasks in flight; 0 runs the per-scan stages in this process.
    train_workers : int, default=1
        Ray Train workers (0 trains in this process).
    use_gpu : bool, default=False
    grouper : {"sparse", "dense", "kmeans"}
    frame_stride : int, default=1
        Keep every n-th frame of each scan.
    n_views : int, default=10
        Write ``OUT/views/<scan>.html`` (:mod:`logosp.viewer` pages of the predictions) for
        the first ``n_views`` segmented scans; 0 writes none.
    log : callable

    Returns
    -------
    dict
        The content of ``metrics.json``.

    Raises
    ------
    ConfigError, InputError
        Bad settings or an unusable ``root`` (before any work); a scan's own bad input is
        not raised but recorded in ``failures``. :class:`LogospError` when no scan is left
        to train on.
    """
    from logosp.data.readers import get_reader
    from logosp.distributed.features import extract_store_features
    from logosp.distributed.frameless import store_frameless_features
    from logosp.distributed.prepare import prepare_dataset
    from logosp.distributed.scenes import map_scenes
    from logosp.distributed.superpoints import build_superpoints
    from logosp.evaluation import checkpoint_digest, format_metrics_table, segmentation_metrics
    from logosp.features.extract import projection_settings
    from logosp.pipeline.train import fit
    from logosp.training.spec import TrainSpec, check_spec, training_hash

    t0 = time.time()
    limit_torch_threads()
    if isinstance(classes, bool) or not isinstance(classes, (int, np.integer)) or classes < 1:
        raise ConfigError(f"--classes: expected a positive int, got {classes!r}")
    if workers < 0 or train_workers < 0:
        raise ConfigError(f"workers: must be >= 0, got {workers} / {train_workers}")
    C = int(classes)
    cfg = apply_overrides(get_preset(preset), [f"grouper.n_classes={C}", *overrides])
    if cfg.dataset != "scans":
        raise ConfigError(f"preset {cfg.preset!r} is for {cfg.dataset!r}; your own scans need "
                          "scans-paper or scans-authors_code")
    reader = get_reader("scans", root, num_classes=int(classes), frame_stride=frame_stride)
    ids = reader.scene_ids("all")
    if not ids:
        raise InputError(f"{reader.root}: no point clouds (expected <scan>.ply|.pcd|.las|.laz|"
                         ".npy files)")
    with_frames = [s for s in ids if reader.frames_dir(s) is not None]
    proj = projection_settings(cfg)  # input_size None: each frame's own size
    if with_frames:
        if weights is None:
            raise ConfigError(f"--weights: {len(with_frames)} scan(s) have frames (e.g. "
                              f"{reader.root / with_frames[0]}/); give a DINOv2 ViT-S/14 "
                              "checkpoint (nothing is downloaded), or move the frame folders "
                              "away to train without distillation")
        from logosp.features.extract import make_encoder

        # Fails now, not after every scan is prepared, on a wrong or missing checkpoint.
        make_encoder("dinov2", weights=str(weights), input_size=proj["input_size"])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store_path = out / "store"
    use_ray = workers >= 1
    nw = max(workers, 1)
    failures, stages, timings = [], {}, {}

    def fail(scan, stage, error, file=None):
        rec = _failure(scan, stage, error, file)
        failures.append(rec)
        log(f"{stage}: {scan} skipped: {error}")

    def cloud_of(scan):
        try:
            return reader.cloud_path(scan)
        except LogospError:
            return reader.root / scan

    # 1. prepare
    t = time.time()
    summary = prepare_dataset(reader, store_path, split="all", num_workers=nw, use_ray=use_ray)
    for f in summary["failed"]:
        fail(f["scene"], "prepare", f["error"], cloud_of(f["scene"]))
    timings["prepare"] = round(time.time() - t, 2)
    stages["prepare"] = {k: summary[k] for k in ("n_scenes", "n_written", "n_skipped",
                                                 "n_failed", "n_points", "n_frames")}
    log(f"prepare: {summary['n_scenes']} scans ({summary['n_written']} read, "
        f"{summary['n_skipped']} already there, {summary['n_failed']} failed), "
        f"{summary['n_points']} points, {summary['n_frames']} frames in {timings['prepare']} s")
    store = SceneStore(store_path)
    failed = {f["scene"] for f in failures}
    names = [s for s in ids if s not in failed and store.has(s)]
    min_pts = cfg.superpoints.min_points
    for s in list(names):
        n = int(store.info(s)["n_points"])
        if n < min_pts:
            fail(s, "superpoints", f"{cloud_of(s)}: {n} points, fewer than a superpoint needs "
                 f"(superpoints.min_points={min_pts})", cloud_of(s))
            names.remove(s)

    # 2. features
    t = time.time()
    framed = [s for s in names if int(store.info(s)["n_frames"]) > 0]
    fstage = {"with_frames": [], "without_frames": []}
    if framed:
        fsum = extract_store_features(
            store, encoder="dinov2", weights=weights, dataset="scans", **proj, device=device,
            names=framed, num_workers=nw, use_ray=use_ray)
        for scan, err in fsum.failed:
            fail(scan, "features", err, reader.frames_dir(scan) or cloud_of(scan))
        bad = {s for s, _ in fsum.failed}
        framed = [s for s in framed if s not in bad]
        names = [s for s in names if s not in bad]
        fstage.update(n_points=fsum.n_points, n_with_view=fsum.n_with_view,
                      computed=len(fsum.computed), skipped=len(fsum.skipped))
    frameless = [s for s in names if s not in framed]
    distill = bool(framed)
    if frameless:
        mode = "no_target" if distill else "points"
        res = store_frameless_features(store, frameless, mode=mode,
                                       voxel_size=cfg.superpoints.voxel_size,
                                       normal_radius=cfg.superpoints.normal_radius,
                                       num_workers=nw, use_ray=use_ray)
        for r in res:
            if not r.ok:
                fail(r.item, "features", r.error, cloud_of(r.item))
        names = [s for s in names if s not in {r.item for r in res if not r.ok}]
        frameless = [s for s in frameless if s in names]
    fstage.update(with_frames=framed, without_frames=frameless)
    timings["features"] = round(time.time() - t, 2)
    stages["features"] = fstage
    if distill:
        note = (f"distillation on the {len(framed)} scan(s) with frames"
                + (f"; {len(frameless)} scan(s) without frames have no distillation target "
                   "and are labelled from the distilled network" if frameless else ""))
    else:
        note = ("no scan has frames: training without distillation (first pseudo-labels "
                "from point colour and normals, then from the network's own features)")
    log(f"features: {note} ({timings['features']} s)")

    # 3. superpoints
    t = time.time()
    sp = cfg.superpoints.params()
    method, voxel = sp.pop("method"), sp.pop("voxel_size")
    sp.pop("min_points")
    results = build_superpoints(store, method=method, voxel_size=voxel, params=sp,
                                min_points=min_pts, seed=cfg.seed, names=names,
                                num_workers=nw, use_ray=use_ray)
    n_sp = {}
    for r in results:
        if not r.ok:
            fail(r.item, "superpoints", r.error, cloud_of(r.item))
            continue
        ids_sp = store.load_array(r.item, "superpoints")
        k = int(ids_sp.max(initial=-1)) + 1
        if k == 0:
            fail(r.item, "superpoints", f"{cloud_of(r.item)}: no superpoint of at least "
                 f"{min_pts} points (superpoints.min_points) in its "
                 f"{ids_sp.shape[0]} points; the scan is too small or too sparse for voxels "
                 f"of {voxel} m", cloud_of(r.item))
            continue
        n_sp[r.item] = k
    names = [s for s in names if s in n_sp]
    timings["superpoints"] = round(time.time() - t, 2)
    stages["superpoints"] = {"n_scans": len(n_sp), "n_superpoints": int(sum(n_sp.values())),
                             "per_scan": n_sp}
    log(f"superpoints: {sum(n_sp.values())} in {len(n_sp)} scans ({timings['superpoints']} s)")
    if not names:
        _write_failures(out, failures)
        raise LogospError(f"{reader.root}: no scan left to train on ({len(failures)} failed; "
                          f"see {out / 'failures.json'})")

    # Every round groups all superpoints into the classes: too few is a setting problem.
    fewest = sum(min(n_sp[s], cfg.growing.m_last) for s in names) if cfg.growing.grow else \
        sum(n_sp.values())
    if fewest < C:
        _write_failures(out, failures)
        raise ConfigError(f"--classes {C}: the {len(names)} scan(s) give only {fewest} "
                          f"superpoints at growing.m_last={cfg.growing.m_last} per scan, fewer "
                          "than the classes; lower --classes or raise growing.m_last")

    # 4. training
    framed = [s for s in framed if s in names]
    frameless = [s for s in frameless if s in names]
    distill = bool(framed)
    spec = TrainSpec(cfg=cfg, store=str(store.path), names=tuple(names), run_dir="",
                     grouper=grouper, distill=distill)
    run_dir = out / "runs" / training_hash(spec)[:12]
    spec = dataclasses.replace(spec, run_dir=str(run_dir))
    check_spec(spec)
    log(f"training: {len(names)} scans, " + ("with distillation" if distill else
                                               "without distillation") + f"; run {run_dir}")
    t = time.time()
    tsum = fit(spec, num_workers=train_workers, resume=True, use_gpu=use_gpu, log=log,
               show_progress=True)
    timings["training"] = round(time.time() - t, 2)
    stages["training"] = {"run": str(run_dir), "distillation": distill, "n_scans": len(names),
                          "seconds": tsum["seconds"],
                          "rounds": [{"round": i["round"], "n_superpoints": i["n_superpoints"],
                                      "mIoU": (i.get("metrics") or {}).get("mIoU")}
                                     for i in tsum["pseudo_labels"]]}

    # 5. prediction
    t = time.time()
    ck = run_dir / "checkpoint.pt"
    digest = checkpoint_digest(ck)
    pred_dir = out / "pred"
    fn = partial(predict_scan, store_path=str(store.path), reader=reader, checkpoint=str(ck),
                 digest=digest, out_dir=str(pred_dir), device=device)
    presults = map_scenes(fn, names, num_workers=nw, desc="predict", use_ray=use_ray)
    _MODELS.clear()
    predicted = []
    for r in presults:
        if not r.ok:
            fail(r.item, "predict", r.error, cloud_of(r.item))
        else:
            predicted.append(r.item)
    timings["predict"] = round(time.time() - t, 2)
    stages["predict"] = {"out": str(pred_dir), "n_scans": len(predicted),
                         "computed": sum(r.ok and r.value["status"] == "computed" for r in presults),
                         "n_points": int(sum(r.value["n_points"] for r in presults if r.ok))}
    log(f"predict: {len(predicted)} scans -> {pred_dir} ({timings['predict']} s)")
    if n_views > 0 and predicted:
        from logosp.evaluation import load_trained
        from logosp.viewer.sources import write_run_pages

        t = time.time()
        shown = predicted[:n_views]
        model, cent, _, _ = load_trained(ck)
        pages = {s: out / "views" / f"{s}.html" for s in shown}
        write_run_pages(store, pages, train_names=names, cfg=cfg, model=model, centroids=cent,
                        grouper=grouper,
                        predictions={s: store.load_array(s, _PRED_KEY) for s in shown})
        timings["views"] = round(time.time() - t, 2)
        stages["views"] = {"out": str(out / "views"), "pages": len(pages)}
        log(f"views: {len(pages)} page(s) in {out / 'views'} ({timings['views']} s)")

    # 6. metrics where labels were given
    labelled, preds, gts, per_scan = [], [], [], {}
    for s in predicted:
        gt = store.load(s, frames=False).labels
        if gt is not None:
            labelled.append(s)
            preds.append(store.load_array(s, _PRED_KEY))
            gts.append(gt)
    metrics = None
    class_names = reader.class_names
    if preds:
        m = segmentation_metrics(np.concatenate(preds), np.concatenate(gts), C,
                                 class_names=class_names)
        for s, pr, gt in zip(labelled, preds, gts):
            if np.any(gt >= 0):
                ms = segmentation_metrics(pr, gt, C, matching=m["matching"])
                per_scan[s] = {"OA": ms["OA"], "mIoU": ms["mIoU"], "n_points": ms["n_points"]}
        metrics = {k: m[k] for k in ("OA", "mAcc", "mIoU", "per_class_iou")}
        metrics.update(n_scans=len(preds), per_scan=per_scan)
        log(format_metrics_table({"logosp (labelled scans)": m}, class_names))
    last = tsum["pseudo_labels"][-1] if tsum["pseudo_labels"] else {}
    result = {
        "dataset": "scans", "root": str(reader.root), "preset": cfg.preset, "classes": C,
        "grouper": grouper, "encoder": "dinov2" if distill else None,
        "distillation": {"used": distill, "scans_with_frames": framed,
                         "scans_without_frames": frameless, "note": note},
        "run": str(run_dir), "predictions": str(pred_dir),
        "scans": {"n_found": len(ids), "n_finished": len(predicted), "n_failed":
                  len({f["scene"] for f in failures}), "finished": predicted},
        "metrics": metrics, "pseudo_labels": last.get("metrics"),
        "stages": stages, "failures": failures, "timings_s": timings,
        "seconds": round(time.time() - t0, 2),
    }
    import yaml

    atomic_write_text(out / "config.yaml", yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
    _write_failures(out, failures)
    atomic_write_text(out / "metrics.json", json.dumps(result, indent=2))
    log(f"{len(predicted)} of {len(ids)} scans segmented into {C} classes"
        + (f", {result['scans']['n_failed']} skipped (see {out / 'failures.json'})"
           if failures else "") + f"; {result['seconds']} s; wrote {out / 'metrics.json'}")
    return result


def _write_failures(out: Path, failures: list) -> None:
    atomic_write_text(out / "failures.json", json.dumps(failures, indent=2))
