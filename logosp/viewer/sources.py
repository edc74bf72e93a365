"""Views from what runs leave on disk: a run folder, a store's scene, a prediction file.

``SOURCE`` kinds (:func:`load_view`):

- a job's output folder (``store/`` beside ``runs/<config-hash>/checkpoint.pt``, as every
  job writes; :func:`training_run`): the scene is ``scene`` or the first held-out one (a store scene not in
  the last pseudo-label round's training split);
- a scene store (``store.json``), or one scene's folder ``STORE/scenes/NAME``;
- a prediction file: ``.ply`` (``logosp predict`` and ``write_label_ply`` write x, y, z and a
  ``label`` per vertex) or ``.npy`` (one int label per point), with its cloud: a store (the
  scene named ``scene`` or after the file) or a ``.ply`` with x, y, z and optional colours.

A network is optional: ``features_fn`` (per-point features of a scene) and ``centroids``
predict the scene, grow its superpoints and give the features of the pattern graph; without
them the store's own arrays are used (``prediction``, ``superpoints_grown`` or
``superpoints``, and the projected 2D ``features``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from logosp.data.store import SceneStore
from logosp.data.io import open_binary
from logosp.exceptions import InputError, LogospError
from logosp.grouping.superpoint_table import pool_superpoint_features
from logosp.utils.fs import as_path, is_uri
from logosp.utils.random import derive_seed
from logosp.viewer.data import ViewData, make_view
from logosp.viewer.patterns import superpoint_patterns

__all__ = ["load_view", "scene_view", "write_scene_pages", "write_run_pages", "PatternGraph",
           "build_pattern_graph", "find_run", "held_out_names"]

FeaturesFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


# ------------------------------------------------------------------------------ helpers
def _pool(ids: np.ndarray, feats: np.ndarray, mask: Optional[np.ndarray] = None) -> np.ndarray:
    """Unit mean feature of each superpoint id (row = id; zero rows for empty ids), pooled as
    the pseudo-label step pools them (:func:`~logosp.grouping.superpoint_table.pool_superpoint_features`)."""
    return pool_superpoint_features(ids, feats, mask)[0]


def training_run(out) -> Optional[Path]:
    """The training run folder of a job's output ``out``: the one its ``metrics.json`` names
    (``"run": "runs/<config-hash>"``), else the newest ``runs/*/`` with a checkpoint, else a
    ``train/`` folder (runs written before the job runner); None when there is none."""
    out = as_path(out)
    try:
        named = json.loads((out / "metrics.json").read_text()).get("run")
    except (OSError, ValueError, AttributeError):
        named = None
    if named and (out / named / "checkpoint.pt").is_file():
        return out / named
    runs = sorted((p.parent for p in out.glob("runs/*/checkpoint.pt")),
                  key=lambda p: (p / "checkpoint.pt").stat().st_mtime)
    if runs:
        return runs[-1]
    return out / "train" if (out / "train" / "checkpoint.pt").is_file() else None


def _train_names(run: Path) -> list:
    """The training split of a job's output: the scenes of its run's last pseudo-label
    round."""
    folder = training_run(run)
    if folder is None:
        return []
    rounds = sorted(folder.glob("pseudo_r*.npz"),
                    key=lambda p: int(p.stem[len("pseudo_r"):]) if p.stem[8:].isdigit() else -1)
    if not rounds:
        return []
    with np.load(rounds[-1], allow_pickle=False) as z:
        return [str(x) for x in z["names"]]


def held_out_names(store: SceneStore, train_names: Sequence[str]) -> list:
    """Store scenes outside ``train_names`` (sorted)."""
    train = set(train_names)
    return [n for n in store.names() if n not in train]


def find_run(path) -> Optional[Path]:
    """``path`` when it is a run folder (``store/store.json`` inside), else None."""
    p = as_path(path)
    return p if (p / "store" / "store.json").is_file() else None


def _scene_superpoints(store: SceneStore, name: str, feats: Optional[np.ndarray], cfg,
                       seed: int, compute_missing: bool) -> tuple:
    """Superpoint ids of a scene and a note saying where they came from."""
    from logosp.superpoints import grow_superpoints

    grow_to = int(cfg.growing.m_last) if cfg is not None else None
    if feats is not None and grow_to:
        # With the network: grow the initial superpoints on its features, as the last
        # training round does (the stored grown ids were grown on other features).
        if store.has_array(name, "superpoints"):
            ids = np.asarray(store.load_array(name, "superpoints"), np.int64)
            src = "the store's initial superpoints"
        elif compute_missing:
            from logosp.superpoints import compute

            s = store.load(name, frames=False)
            method = cfg.superpoints.method
            try:
                ids = np.asarray(compute(s.xyz, s.rgb, s.normals,
                                         random_state=derive_seed(seed, name),
                                         **cfg.superpoints.params()), np.int64)
            except LogospError as exc:
                # A page without superpoints beats no page (e.g. a method that needs inputs
                # the store lacks); the page says why.
                return None, f"none ({method} failed on this scene: {exc})"
            src = f"{method} superpoints computed for this page"
        else:
            return None, "no superpoints in the store"
        if np.any(ids >= 0):
            ids = grow_superpoints(ids, feats, grow_to,
                                   random_state=derive_seed(seed, "grow", name))
            src += f", grown to {grow_to} on the network's features"
        return ids, src
    for key in ("superpoints_grown", "superpoints"):
        if store.has_array(name, key):
            return np.asarray(store.load_array(name, key), np.int64), f"store array {key!r}"
    return None, "no superpoints in the store"


# ------------------------------------------------------------------------ pattern graph
@dataclass
class PatternGraph:
    """A fitted GFT grouper over the superpoints of some scenes (the graph of the patterns).

    Attributes
    ----------
    grouper : GFTGrouper
        Fitted, with ``eigenvectors_``.
    features : ndarray of shape (n_graph, n_features), float32
    rows : dict of str to ndarray
        For each graph scene, the graph row of each of its superpoint ids (-1: not a row).
    note : str
        What the graph is (shown on the page).
    """

    grouper: object
    features: np.ndarray
    rows: dict
    note: str

    def values(self, name: str, scene_features: np.ndarray, n_show: int = 12) -> tuple:
        """``(values, info, summary)`` of scene ``name``'s superpoints
        (:func:`~logosp.viewer.superpoint_patterns`)."""
        if name in self.rows:
            return superpoint_patterns(self.grouper, self.features, scene_rows=self.rows[name],
                                       n_show=n_show)
        return superpoint_patterns(self.grouper, self.features, scene_features, n_show=n_show)


def _default_grouper(cfg, n_rows: int):
    """The exact dense path up to 4,000 superpoints (every pattern; a few seconds), else the
    sparse kNN path, with the run's grouper settings when there is a config."""
    from logosp.grouping import GFTGrouper, make_grouper

    method = "dense" if n_rows <= 4000 else "sparse"
    if cfg is not None:
        return make_grouper(method, cfg.grouper)
    if method == "dense":
        return GFTGrouper(n_classes=10, n_groups=20, affinity="dense", solver="eigh",
                          gamma="auto", n_patterns="energy")
    return GFTGrouper(n_classes=10, n_groups=20, affinity="knn", solver="arpack",
                      gamma="auto", n_patterns="auto")


def build_pattern_graph(store: SceneStore, names: Sequence[str], *, cfg=None,
                        features_fn: Optional[FeaturesFn] = None, make_grouper=None,
                        max_scenes: int = 50, seed: int = 0) -> Optional[PatternGraph]:
    """Fit the pattern graph on the superpoints of (up to ``max_scenes`` of) ``names``.

    Parameters
    ----------
    store : SceneStore
    names : sequence of str
        The training split (the scenes whose superpoints the method groups).
    cfg : Config, optional
        ``growing.m_last``, ``superpoints`` and ``grouper`` settings.
    features_fn : callable (xyz, rgb) -> (n_points, n_features), optional
        The network's per-point features; without it the store's projected ``features``.
    make_grouper : callable (n_rows) -> GFTGrouper, optional
        Default: exact dense ``eigh`` up to 4,000 superpoints, else the sparse kNN path
        (:func:`logosp.grouping.make_grouper` with ``cfg.grouper``).
    max_scenes : int, default=50
        A seeded random subset of the split above this many scenes (bounds the cost).
    seed : int, default=0

    Returns
    -------
    PatternGraph or None
        None when fewer than 3 superpoints have features.
    """
    names = [n for n in names if store.has(n)]
    if len(names) > max_scenes:
        rng = np.random.default_rng(derive_seed(seed, "view-graph"))
        names = sorted(rng.choice(names, max_scenes, replace=False).tolist())
    feats, rows, total = [], {}, 0
    for n in names:
        if features_fn is not None:
            s = store.load(n, frames=False)
            f = np.asarray(features_fn(s.xyz, s.rgb), np.float32)
            ids, _ = _scene_superpoints(store, n, f, cfg, seed, compute_missing=False)
            mask = None
        else:
            if not store.has_array(n, "features"):
                continue
            f = store.load_array(n, "features").astype(np.float32)
            mask = (store.load_array(n, "feature_mask").astype(bool)
                    if store.has_array(n, "feature_mask") else None)
            ids, _ = _scene_superpoints(store, n, None, cfg, seed, compute_missing=False)
        if ids is None:
            continue
        pooled = _pool(ids, f, mask)
        have = np.linalg.norm(pooled, axis=1) > 0
        r = np.full(pooled.shape[0], -1, np.int64)
        r[have] = total + np.arange(int(have.sum()))
        total += int(have.sum())
        rows[n] = r
        feats.append(pooled[have])
    if total < 3:
        return None
    F = np.concatenate(feats)
    est = (make_grouper or (lambda k: _default_grouper(cfg, k)))(F.shape[0])
    est.set_params(keep_eigenvectors=True)
    est.fit(F)
    src = "the network's features" if features_fn is not None else "the projected 2D features"
    note = (f"Global patterns: eigenvectors of the graph of {F.shape[0]} superpoints of "
            f"{len(rows)} training scenes ({src}; {est.n_patterns_} patterns, "
            f"{type(est).__name__} {est.affinity}/{est.solver_}).")
    return PatternGraph(grouper=est, features=F, rows=rows, note=note)


# --------------------------------------------------------------------------- one scene
def scene_view(store: SceneStore, name: str, *, cfg=None, features_fn: Optional[FeaturesFn] = None,
               centroids=None, prediction=None, prediction_note: str = "",
               graph: Optional[PatternGraph] = None, n_patterns: int = 12, seed: int = 0,
               compute_superpoints: bool = True, notes: Sequence[str] = ()) -> ViewData:
    """The view of one store scene.

    Parameters
    ----------
    store : SceneStore
    name : str
    cfg : Config, optional
        Superpoint and growing settings (needed to compute superpoints with a network).
    features_fn : callable (xyz, rgb) -> (n_points, n_features), optional
    centroids : ndarray of shape (n_classes, n_features), optional
        With ``features_fn``: the prediction is the cosine argmax of the features.
    prediction : ndarray of shape (n_points,), int, optional
        Overrides both the network's and the store's ``prediction`` array.
    prediction_note : str
    graph : PatternGraph, optional
        Patterns mode; without it the page has none.
    n_patterns : int, default=12
    seed : int, default=0
    compute_superpoints : bool, default=True
        With a network and a scene without stored superpoints: compute them (the
        ``cfg.superpoints`` method), then grow them.
    notes : sequence of str
    """
    if not store.has(name):
        have = store.names()
        raise InputError(f"{store.path}: no scene {name!r} (it has {len(have)}: "
                         f"{', '.join(have[:5])}{', ...' if len(have) > 5 else ''})")
    s = store.load(name, frames=False)
    lines = list(notes)
    feats = None
    if features_fn is not None:
        feats = np.asarray(features_fn(s.xyz, s.rgb), np.float32)
    pred = None
    if prediction is not None:
        pred = np.asarray(prediction)
        lines.append(f"Prediction: {prediction_note or 'given'}.")
    elif feats is not None and centroids is not None:
        c = np.asarray(centroids, np.float32)
        if c.ndim != 2 or c.shape[1] != feats.shape[1]:
            raise InputError(f"centroids: expected shape (n_classes, {feats.shape[1]}), got "
                             f"{c.shape}")
        pred = np.argmax(feats @ c.T, axis=1).astype(np.int64)
        lines.append(f"Prediction: the network (cosine argmax to {c.shape[0]} centroids).")
    elif store.has_array(name, "prediction"):
        pred = store.load_array(name, "prediction")
        ck = store.array_meta(name, "prediction").get("checkpoint", "")
        lines.append(f"Prediction: store array 'prediction'{f' (checkpoint {ck[:12]})' if ck else ''}.")
    ids, sp_note = _scene_superpoints(store, name, feats, cfg, seed,
                                      compute_missing=compute_superpoints)
    lines.append(f"Superpoints: {sp_note}.")
    patterns = info = None
    if ids is not None and graph is not None:
        if name in graph.rows:
            sf = None
        elif feats is not None:
            sf = _pool(ids, feats)
        elif store.has_array(name, "features"):
            mask = (store.load_array(name, "feature_mask").astype(bool)
                    if store.has_array(name, "feature_mask") else None)
            sf = _pool(ids, store.load_array(name, "features").astype(np.float32), mask)
        else:
            sf = None
            lines.append("No global patterns: this scene has no features (give the run's "
                         "checkpoint).")
        if name in graph.rows or sf is not None:
            patterns, info, summ = graph.values(name, sf, n_show=n_patterns)
            lines.append(graph.note)
            if name in graph.rows:
                lines.append("This scene's superpoints are nodes of that graph.")
            else:
                lines.append(f"This scene is not in the graph: its {summ['extended']} "
                             "superpoints take the affinity-weighted mean of their 10 "
                             "nearest graph superpoints' values.")
            if sf is not None:
                # Empty superpoint ids (no feature) get no pattern colour.
                empty = np.linalg.norm(sf, axis=1) == 0
                patterns[empty] = 0.0
    class_names = s.class_names or store.attrs.get("class_names")
    return make_view(name, s.xyz, s.rgb, prediction=pred, ground_truth=s.labels,
                     class_names=class_names, superpoints=ids, patterns=patterns,
                     pattern_info=info or (), notes=lines)


# --------------------------------------------------------------------- prediction files
def _read_ply(path: Path) -> dict:
    from plyfile import PlyData

    try:
        ply = PlyData.read(open_binary(path) if is_uri(path) else str(path))
        v = ply["vertex"].data
    except Exception as exc:  # plyfile raises several types on bad input
        raise InputError(f"{path}: not a readable PLY point cloud ({exc})") from None
    names = v.dtype.names
    if not all(k in names for k in ("x", "y", "z")):
        raise InputError(f"{path}: the vertex element has no x, y, z properties")
    out = {"xyz": np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)}
    if all(k in names for k in ("red", "green", "blue")):
        out["rgb"] = np.stack([v["red"], v["green"], v["blue"]], 1)
    for key in ("label", "pred", "prediction", "class"):
        if key in names:
            out["label"] = np.asarray(v[key]).astype(np.int64)
            break
    return out


def _read_npy(path: Path) -> np.ndarray:
    try:
        a = np.load(open_binary(path) if is_uri(path) else path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise InputError(f"{path}: not a readable .npy array ({exc})") from None
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != 1:
        raise InputError(f"{path}: expected one label per point (shape (n_points,)), got "
                         f"{a.shape}")
    return a


def _store_of(path: Path):
    """``(store, scene or None)`` when ``path`` is a store, a run or a store's scene folder."""
    if (path / "store.json").is_file():
        return SceneStore(path, create=False), None
    if find_run(path):
        return SceneStore(path / "store", create=False), None
    if path.parent.name == "scenes" and (path.parent.parent / "store.json").is_file():
        return SceneStore(path.parent.parent, create=False), path.name
    return None, None


def _prediction_file_view(path: Path, cloud, scene: Optional[str]) -> ViewData:
    pred_ply = _read_ply(path) if path.suffix.lower() == ".ply" else None
    labels = pred_ply.get("label") if pred_ply else _read_npy(path)
    if labels is None:
        raise InputError(f"{path}: the PLY has no 'label' vertex property (a prediction from "
                         "logosp predict has one)")
    if cloud is None:
        if pred_ply is None:
            raise InputError(f"{path}: a .npy prediction needs its cloud: --cloud STORE (the "
                             "scene named after the file or --scene) or --cloud CLOUD.ply")
        # A label PLY carries its points; its colours are label colours, not RGB.
        return make_view(scene or path.stem, pred_ply["xyz"], prediction=labels,
                         notes=[f"Prediction and points: {path.name} (no RGB or ground "
                                "truth; pass --cloud STORE for them)."])
    cloud = as_path(cloud)  # a local path or a bucket URI
    store, sc = _store_of(cloud)
    if store is not None:
        name = scene or sc or path.stem
        # The demo writes <scene>_pred.ply beside <scene>_gt.ply; `logosp predict` <scene>.ply.
        if not store.has(name) and not (scene or sc) and name.endswith("_pred"):
            name = name[:-len("_pred")]
        return scene_view(store, name, prediction=labels, prediction_note=path.name,
                          compute_superpoints=False)
    if cloud.suffix.lower() == ".ply" and cloud.is_file():
        c = _read_ply(cloud)
        if c["xyz"].shape[0] != labels.shape[0]:
            raise InputError(f"{path}: {labels.shape[0]} labels for {c['xyz'].shape[0]} points "
                             f"in {cloud}")
        return make_view(scene or path.stem, c["xyz"], c.get("rgb"), prediction=labels,
                         ground_truth=c.get("label") if "label" in c else None,
                         notes=[f"Prediction: {path.name}; cloud: {cloud.name}."])
    raise InputError(f"--cloud {cloud}: expected a scene store, a store's scene folder or a "
                     ".ply point cloud")


# ------------------------------------------------------------------------------ entry
def load_view(source, *, scene: Optional[str] = None, cloud=None, cfg=None,
              features_fn: Optional[FeaturesFn] = None, centroids=None, make_grouper=None,
              patterns: bool = True, n_patterns: int = 12, graph_scenes: int = 50,
              seed: int = 0) -> ViewData:
    """The view of ``source`` (see the module notes for its kinds).

    Parameters
    ----------
    source : str or PathLike
    scene : str, optional
        Scene name (default: a run's first held-out scene, a store's first scene, a
        prediction file's stem).
    cloud : str or PathLike, optional
        The points of a prediction file.
    cfg : Config, optional
        The run's settings (superpoints, growing, grouper).
    features_fn, centroids
        A network (see :func:`scene_view`).
    make_grouper : callable, optional
        See :func:`build_pattern_graph`.
    patterns : bool, default=True
        Fit the pattern graph (the split's superpoints) for the patterns mode.
    n_patterns : int, default=12
    graph_scenes : int, default=50
    seed : int, default=0

    Returns
    -------
    ViewData
    """
    path = as_path(source)  # a local path or a bucket URI
    if not path.exists():
        raise InputError(f"{path}: no such file or folder (expected a run's output folder, a "
                         "scene store, or a prediction .ply/.npy)")
    if path.is_file():
        if path.suffix.lower() not in (".ply", ".npy"):
            raise InputError(f"{path}: expected a .ply or .npy prediction file, a run folder or "
                             "a scene store")
        return _prediction_file_view(path, cloud, scene)
    store, sc = _store_of(path)
    if store is None:
        raise InputError(f"{path}: not a run folder (no store/store.json), a scene store (no "
                         "store.json) or a store's scene folder")
    run = find_run(path)
    train = _train_names(run) if run else []
    if scene is None:
        scene = sc
    if scene is None:
        held = held_out_names(store, train) if train else []
        names = store.names()
        if not names:
            raise InputError(f"{store.path}: the store has no finished scene")
        scene = held[0] if held else names[0]
    notes = []
    if run is not None:
        notes.append(f"Run {run.name}: scene {scene} is "
                     f"{'in the training split' if scene in train else 'held out'}"
                     f"{f' ({len(train)} training scenes)' if train else ''}.")
        mfile = run / "metrics.json"
        if mfile.is_file():
            try:
                m = json.loads(mfile.read_text())
                if m.get("mIoU") is not None:
                    notes.append(f"The run's evaluation: mIoU {100 * m['mIoU']:.1f} %, OA "
                                 f"{100 * m.get('OA', float('nan')):.1f} %.")
            except (json.JSONDecodeError, UnicodeDecodeError):
                pass
    graph = None
    if patterns:
        split = train or [n for n in store.names() if store.has_array(n, "features")]
        graph = build_pattern_graph(store, split, cfg=cfg, features_fn=features_fn,
                                    make_grouper=make_grouper, max_scenes=graph_scenes,
                                    seed=seed)
        if graph is None:
            notes.append("No global patterns: no scene of the split has superpoints with "
                         "features.")
    return scene_view(store, scene, cfg=cfg, features_fn=features_fn, centroids=centroids,
                      graph=graph, n_patterns=n_patterns, seed=seed, notes=notes)


# ----------------------------------------------------------------------- pages of a run
def write_scene_pages(store: SceneStore, pages: dict, *, train_names: Sequence[str], cfg=None,
                      features_fn: Optional[FeaturesFn] = None, centroids=None,
                      make_grouper=None, graph_scenes: int = 50, seed: int = 0,
                      predictions: Optional[dict] = None, notes: Sequence[str] = (),
                      **page_kwargs) -> list:
    """Write the pages of several scenes of a run, fitting the pattern graph once.

    Parameters
    ----------
    store : SceneStore
    pages : dict of str to path
        Scene name -> page file.
    train_names : sequence of str
        The training split (the pattern graph's scenes).
    cfg, features_fn, centroids, make_grouper, graph_scenes, seed
        As :func:`load_view`.
    predictions : dict of str to ndarray, optional
        Per-point predictions of some scenes (instead of the network's or the store's).
    notes : sequence of str
        Lines added to every page.
    **page_kwargs
        Passed to :func:`~logosp.viewer.write_view` (``budget``, ``max_points``, ...).

    Returns
    -------
    paths : list of Path
    """
    from logosp.viewer.page import write_view

    graph = build_pattern_graph(store, train_names, cfg=cfg, features_fn=features_fn,
                                make_grouper=make_grouper, max_scenes=graph_scenes, seed=seed)
    train = set(train_names)
    out = []
    for name, path in pages.items():
        lines = [*notes, f"Scene {name} is {'in the training split' if name in train else 'held out'}."]
        pred = (predictions or {}).get(name)
        view = scene_view(store, name, cfg=cfg, features_fn=features_fn, centroids=centroids,
                          graph=graph, seed=seed, notes=lines, prediction=pred,
                          prediction_note="the run's")
        out.append(write_view(path, view, seed=seed, **page_kwargs))
    return out


def write_run_pages(store: SceneStore, pages: dict, *, train_names: Sequence[str], cfg,
                    model=None, centroids=None, grouper: str = "sparse",
                    predictions: Optional[dict] = None, **kwargs) -> list:
    """:func:`write_scene_pages` for a run in hand: its network (or none), its grouping method.

    Parameters
    ----------
    store, pages, train_names
        As :func:`write_scene_pages`.
    cfg : Config
        The run's settings (``network`` for the features, ``grouper``, ``growing``,
        ``superpoints``).
    model : torch.nn.Module, optional
        The trained network; None shows the store's arrays (and ``predictions``).
    centroids : ndarray of shape (n_classes, n_features), optional
    grouper : {"sparse", "dense", "kmeans", "distributed"}, default="sparse"
        The run's grouping; its GFT path makes the pattern graph (``distributed`` runs the
        sparse path's, in process; K-means runs, which have no patterns, get the viewer's
        default GFT grouper).
    predictions : dict of str to ndarray, optional
    **kwargs
        Passed to :func:`write_scene_pages`.
    """
    from functools import partial

    from logosp.grouping import make_grouper

    features_fn = None
    if model is not None:
        from logosp.models.network import point_features

        features_fn = partial(point_features, model, voxel_size=cfg.network.voxel_size,
                              input_mode=cfg.network.input)
    # "distributed" is the sparse path on Ray workers: the page's (smaller) pattern graph is
    # fitted in process with the same settings.
    method = "sparse" if grouper == "distributed" else grouper
    make = (lambda n: make_grouper(method, cfg.grouper)) if method in ("sparse", "dense") \
        else None
    return write_scene_pages(store, pages, train_names=train_names, cfg=cfg,
                             features_fn=features_fn, centroids=centroids, make_grouper=make,
                             predictions=predictions, **kwargs)
