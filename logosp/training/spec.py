"""What a training run is (:class:`TrainSpec`), its hash, its network and its input checks."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import torch

from logosp.config import Config, config_to_dict
from logosp.data.store import SceneStore
from logosp.exceptions import ConfigError, InputError
from logosp.grouping.superpoint_table import SuperpointGrouping
from logosp.models.backend import resolve_backend
from logosp.models.checkpoint import config_hash, latest_checkpoint, load_checkpoint
from logosp.models.network import make_network

__all__ = ["TrainSpec", "training_hash", "build_model", "check_backend", "check_spec", "superpoint_grouping"]


@dataclass(frozen=True)
class TrainSpec:
    """What a training run is: its config, store, split and grouping method.

    Parameters
    ----------
    cfg : Config
    store : str
        Scene store path (must hold ``features``, ``feature_mask`` and ``superpoints``).
    names : tuple of str
        Training scenes.
    run_dir : str
        Checkpoints, pseudo-labels and logs.
    grouper : {"sparse", "dense", "kmeans", "distributed"}
        ``kmeans`` is the GrowSP-style ablation (no frequency-domain grouping);
        ``distributed`` the sparse path on Ray workers, which needs its ``grouping``
        (:func:`logosp.pipeline.train.fit` supplies it).
    distill : bool
        False is the "no distillation" ablation: the network is trained from scratch on
        pseudo-labels made from the projected 2D features.
    model_planes : tuple of 4 ints
        Widths of the four stages (the authors: 32, 64, 128, 256).
    init_features : {"projected", "network"}
        What round 0's pseudo-labels group when there is no distillation: the projected 2D
        features of the store, or (a dataset without camera images) the randomly
        initialised network's features, GrowSP-style.
    grouping : callable, optional
        ``grouping(grouper, grouper_config)``: the round's superpoint grouping
        (:func:`superpoint_grouping`); None: :class:`~logosp.grouping.SuperpointGrouping`.
    scene_map : callable, optional
        Where the pseudo-label step's per-scene work (network, growing, pooling) runs:
        ``scene_map(fn, names, desc=...)`` returns ``[fn(n) for n in names]``, in that order,
        computed wherever it likes (:func:`logosp.pipeline.train.with_grouping` gives Ray
        tasks with the distributed grouping); ``fn`` is picklable and loads the store and
        the network itself. None: one scene after another in the calling process.
    """

    cfg: Config
    store: str
    names: tuple
    run_dir: str
    grouper: str = "sparse"
    distill: bool = True
    model_planes: tuple = (32, 64, 128, 256)
    init_features: str = "projected"
    grouping: Optional[Callable] = None
    scene_map: Optional[Callable] = None


def superpoint_grouping(spec: TrainSpec):
    """The superpoint grouping of one round: ``spec.grouping`` (default
    :class:`~logosp.grouping.SuperpointGrouping`) for ``spec.grouper``."""
    return (spec.grouping or SuperpointGrouping)(spec.grouper, spec.cfg.grouper)


def training_hash(spec: TrainSpec) -> str:
    """Hash of everything that changes what training computes (a checkpoint from another
    spec is refused)."""
    cfg = config_to_dict(spec.cfg)
    # Which code runs the network is not what it computes: a run moves between backends.
    cfg.pop("models", None)
    if not cfg["grouper"].get("warm_start", False):  # keeps the hashes of earlier runs
        cfg["grouper"].pop("warm_start", None)
    sp = cfg["superpoints"]
    if sp["method"] != "felzenszwalb":
        # Felzenszwalb's own fields came later and no other method reads them: runs of the
        # other methods keep their hashes (and resume).
        for name in [k for k in sp if k.startswith("felzenszwalb_")]:
            del sp[name]
    key = {"cfg": cfg, "names": list(spec.names),
           "grouper": spec.grouper, "distill": spec.distill, "planes": list(spec.model_planes)}
    if spec.init_features != "projected":  # keeps the hashes of earlier runs
        key["init_features"] = spec.init_features
    return config_hash(key)


def build_model(spec: TrainSpec, seed: Optional[int] = None) -> torch.nn.Module:
    """Res16FPN18 with the spec's widths, initialised from ``seed`` (default the config's)."""
    return make_network(spec.model_planes, spec.cfg.seed if seed is None else seed)


def check_backend(cfg: Config, device) -> str:
    """The backend training on ``device`` runs (``models.backend`` resolved); raises
    :class:`ConfigError` in one line for ``spconv`` without spconv (naming the extra) or
    off CUDA (naming the device), before any work."""
    return resolve_backend(cfg.models.backend, device)


def check_spec(spec: TrainSpec) -> None:
    """Fail before any work on a bad configuration or missing inputs."""
    spec.cfg.validate()
    check_backend(spec.cfg, "cuda" if torch.cuda.is_available() else "cpu")
    if spec.init_features not in ("projected", "network"):
        raise ConfigError(f"init_features: expected 'projected' or 'network', got "
                          f"{spec.init_features!r}")
    if spec.distill and spec.init_features != "projected":
        raise ConfigError("init_features='network' is for training without distillation "
                          "(distill=False)")
    superpoint_grouping(spec)  # a grouper it cannot run fails here, before any work
    if not spec.names:
        raise ConfigError("training split: empty; nothing to train on")
    store = SceneStore(spec.store, create=False)
    attrs = store.attrs
    if attrs.get("class_names") and len(attrs["class_names"]) != spec.cfg.grouper.n_classes:
        raise ConfigError(f"{spec.cfg.preset}: grouper.n_classes={spec.cfg.grouper.n_classes} "
                          f"but the store's dataset has {len(attrs['class_names'])} classes")
    for n in spec.names:
        if not store.has(n):
            raise InputError(f"{store.path}: scene {n!r} of the training split is not in the store")
        needed = ("features", "feature_mask") if spec.init_features == "projected" else ()
        for key in needed + ("superpoints",):
            if not store.has_array(n, key):
                raise InputError(f"{store.path}: scene {n!r} has no {key!r}; run the "
                                 f"{'features' if 'feature' in key else 'superpoints'} stage first")
    ck = latest_checkpoint(spec.run_dir)
    if ck is not None:
        load_checkpoint(ck, expected_hash=training_hash(spec))
