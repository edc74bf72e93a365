"""Typed configuration with named presets: the paper's values and the authors' code's.

A configuration is a frozen tree of dataclasses. Presets are named ``<dataset>-<variant>``
(``scannet-paper``, ``scannet-authors_code``, ``s3dis-paper``, ..., ``semantickitti-paper``,
``demo-paper``); values
come from DESIGN.md §2 (the paper's text and the published scripts, where they differ).
Configs serialise to and from YAML/JSON, and dotted overrides such as
``grouper.gamma=1.0`` or ``segment.epochs=50`` replace single fields.

Examples
--------
>>> cfg = get_preset("scannet-paper")
>>> cfg.grouper.gamma, get_preset("scannet-authors_code").grouper.gamma == 1 / 384
(1.0, True)
>>> apply_overrides(cfg, ["grouper.n_groups=30"]).grouper.n_groups
30
"""

from __future__ import annotations

import dataclasses
import json
import numbers
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Tuple

import yaml

from logosp.data.registry import get_dataset
from logosp.exceptions import ConfigError

#: Eigensolvers of the sparse grouper (``grouper.solver``).
_SPARSE_SOLVERS = ("chebyshev", "arpack", "lobpcg", "block_lanczos", "eigh")

__all__ = [
    "ProjectionConfig",
    "SuperpointConfig",
    "GrowingConfig",
    "GrouperConfig",
    "NetworkConfig",
    "ModelsConfig",
    "DistillConfig",
    "SegmentConfig",
    "Config",
    "PRESETS",
    "get_preset",
    "apply_overrides",
    "load_config",
    "save_config",
    "config_to_dict",
    "config_from_dict",
]


@dataclass(frozen=True)
class ProjectionConfig:
    """2D -> 3D feature projection (method step 1): the features stage reads every field."""

    #: DINOv2 input size (height, width), multiples of 14; None = each frame's own size
    #: rounded to 14 (the weight-free encoder always works at the frame's size).
    input_size: Optional[Tuple[int, int]] = (952, 1274)
    #: Pixels discarded at the image border.
    border: int = 10
    #: Depth test |d(pixel) - z| <= ratio * d(pixel); None disables it (nuScenes).
    depth_ratio: Optional[float] = 0.25
    #: Use every n-th frame the store holds (the readers' own ``frame_stride`` chooses which
    #: frames are stored: the ScanNet raw reader keeps every 20th, as the authors).
    frame_stride: int = 1
    #: Feature lookup: "bicubic" upsampling as the authors, or direct "bilinear"/"nearest".
    mode: str = "bilinear"


@dataclass(frozen=True)
class SuperpointConfig:
    """Initial superpoints (method step 3). Indoor lengths are in voxel units at
    ``voxel_size`` (as the authors' scripts), outdoor ones in metres. The defaults are
    :data:`logosp.superpoints.DEFAULT_PARAMS` (a finer cut merged back to 1000 per scene;
    the refined outdoor ground and clusters); the ``*-authors_code`` presets pin
    :data:`logosp.superpoints.AUTHORS_PARAMS`.

    Field names are the parameters of :func:`logosp.superpoints.compute`; :meth:`params`
    selects those the ``method`` takes. A parameter that is one method's own is the field
    ``<method>_<name>``, which :meth:`params` passes as ``<name>`` to that method only (over
    a shared field of that name). These are Felzenszwalb's: their bare names are another
    method's with another default (``n_neighbors``: region growing's 15, Felzenszwalb's 10)
    or read like other methods' fields (``threshold``, ``min_size``, ``color_weight`` next
    to ``color_threshold``, ``min_points``, ``merge_color_weight``); so the config field
    ``felzenszwalb_n_neighbors`` is :func:`~logosp.superpoints.felzenszwalb`'s
    ``n_neighbors``. Felzenszwalb shares ``normal_radius`` (the normals' PCA radius) with
    VCCS + region growing."""

    method: str = "vccs_region_growing"
    voxel_size: float = 0.05
    voxel_resolution: float = 1.0
    seed_resolution: float = 5.0
    spatial_importance: float = 0.4
    normal_importance: float = 1.0
    color_importance: float = 0.2
    normal_radius: float = 3.0
    n_refine_iterations: int = 1
    n_neighbors: int = 15
    smoothness_threshold: float = 5.0
    curvature_threshold: float = 1.0
    #: Region-growing colour test (PCL's RegionGrowingRGB); None = off (the authors).
    color_threshold: Optional[float] = 15.0
    #: Also seed cloud pieces the seed grid misses (PCL leaves them unassigned).
    seed_components: bool = False
    #: Merge neighbouring superpoints (size-weighted Ward on colour and normal) down to this
    #: many per scene; None = off (the authors). Pairs with the finer cut above.
    n_superpoints: Optional[int] = 1000
    merge_color_weight: float = 1.0
    merge_normal_weight: float = 0.5
    merge_planarity_weight: float = 0.5
    #: Link voxels within this many voxel units for the merge (sparse clouds); None = touching.
    merge_radius: Optional[float] = None
    distance_threshold: float = 0.2
    cluster_radius: float = 0.2
    #: Outdoor ground widened to the local ground level (metres) and cleared of points
    #: steeper than ``ground_slope`` degrees; clusters cut between surfaces more than
    #: ``normal_angle`` degrees apart. None = off (the authors).
    ground_band: Optional[float] = 0.15
    ground_slope: Optional[float] = 40.0
    normal_angle: Optional[float] = 20.0
    #: Outdoor fragments below ``min_points`` join the nearest superpoint this close (metres).
    absorb_radius: Optional[float] = 0.5
    #: Superpoints with fewer points are dropped (-1).
    min_points: int = 10
    #: Felzenszwalb's kNN graph: neighbours per voxel.
    felzenszwalb_n_neighbors: int = 10
    #: Felzenszwalb's scale ``k`` (ScanNet's segmentator: ``kThresh = 0.01``).
    felzenszwalb_threshold: float = 0.01
    #: Felzenszwalb's smallest segment, in voxels (ScanNet: ``segMinVerts = 20``).
    felzenszwalb_min_size: int = 20
    #: Felzenszwalb's colour term in the edge weight; 0 = normals only.
    felzenszwalb_color_weight: float = 0.0

    def params(self) -> dict:
        """Keyword arguments of :func:`logosp.superpoints.compute` for ``method``."""
        from logosp.superpoints import DEFAULT_PARAMS

        if self.method not in DEFAULT_PARAMS:
            raise ConfigError(f"superpoints.method: expected one of {sorted(DEFAULT_PARAMS)}, "
                              f"got {self.method!r}")
        values = dataclasses.asdict(self)
        # A method's own field (``<method>_<name>``) wins over a shared one of that name.
        own = f"{self.method}_"
        values.update({k[len(own):]: v for k, v in values.items() if k.startswith(own)})
        # None is a value here (a step switched off), not "use compute's default".
        out = {k: values[k] for k in DEFAULT_PARAMS[self.method] if k in values}
        return {"method": self.method, "voxel_size": self.voxel_size,
                "min_points": self.min_points, **out}


@dataclass(frozen=True)
class GrowingConfig:
    """Bottom-up growing and the round schedule (method step 4)."""

    #: Superpoints per scene in the first round (M^1).
    m_first: int = 80
    #: Superpoints per scene in the last round (M^T).
    m_last: int = 40
    #: Number of rounds T.
    rounds: int = 5
    #: Epochs between pseudo-label refreshes.
    epochs_per_round: int = 10
    #: False: cluster once before training at ``m_last`` (the authors' ScanNet/nuScenes scripts).
    regrow: bool = True
    #: False is the "no superpoint growing" ablation: pseudo-labels group the initial
    #: superpoints as they are.
    grow: bool = True
    #: True: the ``rounds``-th refresh (at ``m_last``) is the last one and its round trains
    #: for all remaining epochs; False (paper): refresh every ``epochs_per_round`` epochs
    #: until ``segment.epochs``.
    hold_last_round: bool = False

    def schedule(self) -> list:
        """Superpoints per scene in each round: linear from ``m_first`` to ``m_last``."""
        if not self.regrow or self.rounds <= 1:
            return [self.m_last] * max(self.rounds, 1) if self.regrow else [self.m_last]
        step = (self.m_first - self.m_last) / (self.rounds - 1)
        return [int(round(self.m_first - i * step)) for i in range(self.rounds)]


@dataclass(frozen=True)
class GrouperConfig:
    """Top-down grouping in the graph-frequency domain (method step 5).

    Field names are :class:`~logosp.grouping.GFTGrouper` parameters. The grouping method
    (``--grouper auto|sparse|dense|kmeans|distributed``, :class:`~logosp.training.TrainSpec`
    ``grouper``) picks the affinity: ``dense`` is the authors' exact path (``eigh``, energy
    rule), ``sparse`` a kNN graph with a partial eigensolver
    (:func:`~logosp.grouping.make_grouper`), ``distributed`` the same kNN path on Ray workers
    (:func:`~logosp.distributed.make_distributed_grouper`: ``solver`` is not read there;
    ``max_graph_size`` subsamples as the single process does, the workers fit on the sample
    and every row is labelled by the fit), ``auto`` (the jobs' default) ``distributed`` when
    the job uses Ray and the graph is large, else ``sparse``
    (:func:`~logosp.pipeline.train.choose_grouper`).
    """

    n_classes: int = 20
    n_groups: int = 50
    #: Eigensolver of the sparse path: "chebyshev" (thick-restart Lanczos on a Chebyshev
    #: filter, the fastest measured; the distributed grouper's method on one block),
    #: "arpack", "lobpcg", "block_lanczos" or "eigh" (dense solve of the kNN Laplacian);
    #: the dense path always solves exactly.
    solver: str = "chebyshev"
    gamma: float = 1.0
    #: kNN graph neighbours (sparse path).
    n_neighbors: int = 10
    #: Energy share of the pattern rule (dense path).
    energy: float = 0.99
    #: Patterns kept; None = the estimator's rule (dense: energy; sparse:
    #: :func:`~logosp.grouping.auto_n_patterns`).
    n_patterns: Optional[int] = None
    dtype: str = "float64"
    #: Random subsample of graph nodes when there are more (authors: 30,000); None = all.
    max_graph_size: Optional[int] = None
    #: K-means restarts (pattern groups, and the K-means grouping).
    n_init: int = 10
    random_state: int = 0
    #: Segmentation rounds after the first start the sparse path's eigensolver (and the
    #: distributed one's, on its workers) from the previous round's patterns, carried over
    #: to the grown superpoints
    #: (:func:`~logosp.grouping.transfer_eigenvectors`; the filter's cutoff then comes from
    #: them; each round's patterns are kept as ``patterns_r{r}.npz`` in the run folder). The
    #: labels agree with a cold start to the solver's tolerance. Off by default: measured no
    #: faster than a cold start, on the demo's rounds or on a drifting 100,000-row mixture
    #: (benchmarks/README.md, "Warm starts across rounds").
    warm_start: bool = False


@dataclass(frozen=True)
class NetworkConfig:
    """The 3D network's settings that distillation, segmentation and evaluation share."""

    #: Voxel edge of the sparse network (5 cm indoor, 15 cm nuScenes).
    voxel_size: float = 0.05
    #: Network input: "rgb" (rgb/255 - 0.5, indoor) or "xyz" (nuScenes).
    input: str = "rgb"
    #: Power of the poly learning-rate decay (distillation, and segmentation with
    #: ``segment.schedule="poly"``).
    poly_power: float = 0.9


@dataclass(frozen=True)
class ModelsConfig:
    """Which code runs the network (not what it computes: runs and checkpoints move between
    backends, and the training hash leaves this section out)."""

    #: Sparse convolutions: "torch" (pure torch, any device), "spconv" (spconv's kernels; the
    #: ``spconv`` extra and a CUDA device for training) or "auto" (spconv where it imports and
    #: the network runs on CUDA, torch otherwise). See :mod:`logosp.models.backend`.
    backend: str = "auto"


@dataclass(frozen=True)
class DistillConfig:
    """Distillation of 2D features into the 3D network (method step 2)."""

    epochs: int = 200
    batch_size: int = 8
    lr: float = 1e-3


@dataclass(frozen=True)
class SegmentConfig:
    """Segmentation training on pseudo-labels (method step 6)."""

    epochs: int = 200
    batch_size: int = 8
    lr: float = 1e-4
    #: Scale of the cosine logits (5 ScanNet, 3 S3DIS and nuScenes).
    logit_scale: float = 5.0
    #: Learning-rate schedule: "constant" (paper) or "poly" (authors' code, power 0.9); with
    #: rounds, the poly decay spans each round (every round starts a fresh optimiser).
    schedule: str = "constant"
    #: The authors' ScanNet elastic distortion during segmentation (the paper names none).
    elastic: bool = False
    #: Probability of mirroring x, and independently y, during segmentation (authors: 0).
    flip_p: float = 0.0
    #: Train the classifier (initialised from the round's unit centroids) with the network,
    #: as the authors' ``train_Seg_ScanNet.py``; False keeps the centroids fixed (paper).
    train_centroids: bool = False
    #: Class-balanced loss: each pseudo-class weighs (its point count) ** -class_balance,
    #: counted over the round's training split; 0 = every point the same (paper and code).
    class_balance: float = 0.0


@dataclass(frozen=True)
class Config:
    """A whole run: dataset, stage settings and the seed."""

    dataset: str = "scannet"
    preset: str = "scannet-paper"
    seed: int = 0
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    superpoints: SuperpointConfig = field(default_factory=SuperpointConfig)
    growing: GrowingConfig = field(default_factory=GrowingConfig)
    grouper: GrouperConfig = field(default_factory=GrouperConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    models: ModelsConfig = field(default_factory=ModelsConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    segment: SegmentConfig = field(default_factory=SegmentConfig)

    def validate(self) -> "Config":
        """Cross-field checks; raises :class:`ConfigError` naming preset and field."""
        classes = get_dataset(self.dataset).classes  # None: the user's class count
        n = self.grouper.n_classes if classes is None else len(classes)
        if self.grouper.n_classes != n or n < 1:
            raise ConfigError(f"{self.preset}: grouper.n_classes={self.grouper.n_classes} but "
                              f"dataset {self.dataset!r} has {n} evaluated classes")
        if self.grouper.n_groups < 1:
            raise ConfigError(f"{self.preset}: grouper.n_groups must be >= 1, got "
                              f"{self.grouper.n_groups}")
        if self.growing.m_last > self.growing.m_first:
            raise ConfigError(f"{self.preset}: growing.m_last={self.growing.m_last} must be <= "
                              f"growing.m_first={self.growing.m_first}")
        for name, value in (("grouper.gamma", self.grouper.gamma), ("distill.lr", self.distill.lr),
                            ("network.voxel_size", self.network.voxel_size),
                            ("segment.lr", self.segment.lr),
                            ("superpoints.voxel_size", self.superpoints.voxel_size)):
            if not value > 0:
                raise ConfigError(f"{self.preset}: {name} must be > 0, got {value}")
        if not (self.segment.class_balance >= 0):
            raise ConfigError(f"{self.preset}: segment.class_balance must be >= 0 (0 = plain "
                              f"cross-entropy), got {self.segment.class_balance!r}")
        if not (0 <= self.segment.flip_p <= 1):
            raise ConfigError(f"{self.preset}: segment.flip_p must be a probability in [0, 1], "
                              f"got {self.segment.flip_p!r}")
        if self.segment.schedule not in ("constant", "poly"):
            raise ConfigError(f"{self.preset}: segment.schedule must be 'constant' or 'poly', "
                              f"got {self.segment.schedule!r}")
        if self.grouper.solver not in _SPARSE_SOLVERS:
            raise ConfigError(f"{self.preset}: grouper.solver (the sparse path's eigensolver) "
                              f"must be one of {', '.join(_SPARSE_SOLVERS)}; got "
                              f"{self.grouper.solver!r}")
        if self.network.input not in ("rgb", "xyz"):
            raise ConfigError(f"{self.preset}: network.input must be 'rgb' or 'xyz', got "
                              f"{self.network.input!r}")
        if self.models.backend not in ("torch", "spconv", "auto"):
            raise ConfigError(f"{self.preset}: models.backend must be 'torch', 'spconv' or 'auto', "
                              f"got {self.models.backend!r}")
        return self


R = dataclasses.replace


def _paper(name: str, *, border: int = 10, depth_ratio: Optional[float] = 0.25,
           **sections) -> Config:
    """The ``<name>-paper`` preset: the image size and superpoints the dataset declares in the
    registry (:mod:`logosp.data.registry`), the projection's border and depth test, and
    ``sections`` (growing, grouper, network, distill, segment)."""
    ds = get_dataset(name)
    return Config(dataset=name, preset=f"{name}-paper",
                  projection=ProjectionConfig(input_size=ds.image_size, border=border,
                                              depth_ratio=depth_ratio),
                  superpoints=SuperpointConfig(**ds.superpoints), **sections)


_ROUNDS = GrowingConfig(m_first=80, m_last=40, rounds=5, epochs_per_round=10, regrow=True)
# ScanNet's schedule; your own scans (``--classes N`` sets grouper.n_classes) take it too.
_INDOOR = dict(growing=_ROUNDS, grouper=GrouperConfig(n_classes=20, n_groups=50, gamma=1.0),
               network=NetworkConfig(voxel_size=0.05, input="rgb"),
               distill=DistillConfig(epochs=200, batch_size=8, lr=1e-3),
               segment=SegmentConfig(epochs=200, batch_size=8, lr=1e-4, logit_scale=5.0))
_SCANNET = _paper("scannet", **_INDOOR)
_SCANS = _paper("scans", **_INDOOR)
_S3DIS = _paper("s3dis", growing=_ROUNDS,
                grouper=GrouperConfig(n_classes=12, n_groups=10, gamma=1.0),
                network=NetworkConfig(voxel_size=0.05, input="rgb"),
                segment=SegmentConfig(logit_scale=3.0))
_NUSCENES = _paper("nuscenes", border=5, depth_ratio=None, growing=_ROUNDS,
                   grouper=GrouperConfig(n_classes=16, n_groups=50, gamma=1.0),
                   network=NetworkConfig(voxel_size=0.15, input="xyz"),
                   segment=SegmentConfig(logit_scale=3.0))
# Not in the paper (it has no SemanticKITTI experiment): nuScenes' outdoor schedule.
_SEMANTICKITTI = _paper("semantickitti", border=5, depth_ratio=None, growing=_ROUNDS,
                        grouper=R(_NUSCENES.grouper, n_classes=19), network=_NUSCENES.network,
                        segment=_NUSCENES.segment)
# The embedded demo: small rooms, few epochs, the same method.
_DEMO = _paper(
    "demo", border=4,
    # Three rounds, superpoints 40 -> 30 -> 20, of 10, 10 and 19 epochs: the last refresh's
    # labels are trained on longest; batch 2 gives more steps per CPU second than batch 8.
    growing=GrowingConfig(m_first=40, m_last=20, rounds=3, epochs_per_round=10, regrow=True,
                          hold_last_round=True),
    grouper=GrouperConfig(n_classes=12, n_groups=30, gamma=1.0),
    network=NetworkConfig(voxel_size=0.05, input="rgb"),
    distill=DistillConfig(epochs=10, batch_size=2, lr=1e-3),
    # The authors' code's trained classifier and per-round PolyLR matter most on the few
    # steps the demo affords; the class-balanced loss keeps the small classes the labels have.
    segment=SegmentConfig(epochs=39, batch_size=2, lr=1e-3, logit_scale=5.0, schedule="poly",
                          train_centroids=True, class_balance=0.5),
)


def _authors_superpoints(sp: SuperpointConfig, **dataset) -> SuperpointConfig:
    """``sp`` with the authors' superpoint values (logosp.superpoints.AUTHORS_PARAMS) and the
    dataset's own (``dataset``)."""
    from logosp.superpoints import AUTHORS_PARAMS

    names = {f.name for f in dataclasses.fields(SuperpointConfig)}
    authors = {k: v for k, v in AUTHORS_PARAMS[sp.method].items() if k in names}
    return R(sp, **{**authors, **dataset})


def _authors(cfg: Config, **growing) -> Config:
    """The published scripts' deviations from the paper (DESIGN.md §2)."""
    if cfg.dataset == "demo":  # the demo's rendered rooms keep their own superpoints
        superpoints = cfg.superpoints
    elif cfg.dataset == "s3dis":
        superpoints = _authors_superpoints(cfg.superpoints, seed_resolution=5.0,
                                           smoothness_threshold=3.0)
    else:
        superpoints = _authors_superpoints(cfg.superpoints)
    return R(cfg, preset=cfg.preset.replace("-paper", "-authors_code"),
             projection=R(cfg.projection, mode="bicubic"),
             superpoints=superpoints,
             grouper=R(cfg.grouper, gamma=1 / 384, dtype="float32", max_graph_size=30000,
                       n_init=10),
             growing=R(cfg.growing, **growing))


PRESETS = {
    "scannet-paper": _SCANNET,
    # ScanNet script: cluster once at 40 superpoints; segmentation batch 10, seed 2022.
    "scannet-authors_code": R(_authors(_SCANNET, regrow=False, m_first=40, m_last=40),
                              seed=2022, segment=R(_SCANNET.segment, batch_size=10,
                                                   schedule="poly", elastic=True,
                                                   train_centroids=True)),
    "s3dis-paper": _S3DIS,
    # S3DIS script re-clusters every 10 epochs: 80 -> 70 -> ... -> 40.
    "s3dis-authors_code": _authors(_S3DIS, regrow=True, m_first=80, m_last=40, rounds=5),
    "nuscenes-paper": _NUSCENES,
    # nuScenes script: cluster once at 20 superpoints per scan.
    "nuscenes-authors_code": _authors(_NUSCENES, regrow=False, m_first=20, m_last=20),
    "semantickitti-paper": _SEMANTICKITTI,
    "scans-paper": _SCANS,
    "scans-authors_code": _authors(_SCANS, regrow=False, m_first=40, m_last=40),
    # As the authors' nuScenes script: cluster once at 20 superpoints per scan.
    "semantickitti-authors_code": _authors(_SEMANTICKITTI, regrow=False, m_first=20,
                                           m_last=20),
    "demo-paper": _DEMO,
    # The authors' loss too: plain cross-entropy.
    "demo-authors_code": R(_authors(_DEMO, regrow=False, m_first=20, m_last=20),
                           segment=R(_DEMO.segment, class_balance=0.0)),
}


def _registered_preset(dataset: str, kind: str) -> Config:
    """The presets of a dataset added to the registry outside logosp: ScanNet's indoor
    schedule at the dataset's class count, image size and superpoints, then the dataset's
    own ``preset`` overrides; ``authors_code`` as for the built-in datasets."""
    ds = get_dataset(dataset)
    base = _paper(ds.name, **_INDOOR)
    base = R(base, grouper=R(base.grouper, n_classes=len(ds.classes) if ds.classes else 20))
    base = apply_overrides(base, [f"{k}={json.dumps(v)}" for k, v in ds.preset.items()])
    return base if kind == "paper" else _authors(base, regrow=False, m_first=40, m_last=40)


def get_preset(name: str) -> Config:
    """The preset ``name`` (``<dataset>-paper`` or ``<dataset>-authors_code``; a bare dataset
    name means its ``-paper`` preset). A dataset registered outside logosp
    (:func:`logosp.data.registry.register`) has both, made from its declaration."""
    key = name if "-" in name else f"{name}-paper"
    if key in PRESETS:
        return PRESETS[key]
    dataset, _, kind = key.partition("-")
    if kind in ("paper", "authors_code"):
        try:
            return _registered_preset(dataset, kind)
        except ConfigError as exc:
            if not str(exc).startswith("dataset: unknown dataset"):
                raise
    raise ConfigError(f"preset: unknown preset {name!r}; known: {', '.join(sorted(PRESETS))} "
                      "and <dataset>-paper / -authors_code of a registered dataset")


def config_to_dict(cfg) -> dict:
    """Plain nested dict (tuples become lists) for YAML/JSON."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


#: Spellings of a bool field's values in overrides and config files (YAML reads most itself).
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def _type_name(tp) -> str:
    """A field type as error messages spell it: ``int``, ``float or None``, ``(int, int)``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Union:
        return " or ".join("None" if a is type(None) else _type_name(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"({_type_name(args[0])}, ...)"
        return "(" + ", ".join(_type_name(a) for a in args) + ")"
    return getattr(tp, "__name__", str(tp))


class _Unreadable(ValueError):
    """A value that is not of the field's type; the message says why (may be empty)."""


def _read_scalar(tp, value):
    """``value`` as ``tp`` (bool, int, float or str) without rounding or truthiness casts:
    ``1.7`` or ``True`` is no int, ``5`` no bool, ``[1]`` no str."""
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, (str, numbers.Integral)):
            text = str(value).strip().lower()
            if text in _TRUE or text in _FALSE:
                return text in _TRUE
        raise _Unreadable("expected true/false, yes/no, on/off or 1/0")
    if isinstance(value, bool) and tp in (int, float):
        # bool is an int subclass: int(True) would silently give 1.
        raise _Unreadable("a bool is not a number")
    if tp is int:
        if isinstance(value, numbers.Integral):
            return int(value)
        if isinstance(value, numbers.Real) and float(value).is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value.strip())
            except ValueError:
                pass
        raise _Unreadable("not a whole number" if isinstance(value, (numbers.Real, str)) else "")
    if tp is float:
        if isinstance(value, numbers.Real):
            return float(value)
        if isinstance(value, str):
            text = value.strip()
            try:
                if text.count("/") == 1:  # a fraction, as the authors' gamma: 1/384
                    num, den = text.split("/")
                    return float(num) / float(den)
                return float(text)
            except ZeroDivisionError:
                raise _Unreadable("division by zero") from None
            except ValueError:
                pass
        raise _Unreadable("")
    if tp is str:
        if isinstance(value, str):
            return value
        raise _Unreadable(f"a {type(value).__name__} is not a string")
    raise TypeError(f"config field type {tp!r} has no reader")  # a new field type needs one


def _read(tp, value):
    """``value`` as the field type ``tp`` (scalars, ``Optional[X]``, fixed-length tuples)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Union:  # Optional[X]
        if value is None or (isinstance(value, str) and value.strip().lower() in ("none", "null")):
            return None
        return _read(next(a for a in args if a is not type(None)), value)
    if origin is tuple:
        if isinstance(value, str):  # "448x602" or "448,602"
            value = [v for v in value.replace("x", ",").split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise _Unreadable("expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            types = [args[0]] * len(value)
        elif len(value) != len(args):
            raise _Unreadable(f"expected {len(args)} values, got {len(value)}")
        else:
            types = args
        return tuple(_read(t, v) for t, v in zip(types, value))
    return _read_scalar(tp, value)


def _coerce(tp, value, where: str):
    """``value`` read as the type ``tp`` of the field ``where``, or :class:`ConfigError`
    naming the field, its type and the value."""
    try:
        return _read(tp, value)
    except _Unreadable as exc:
        why = f" ({exc})" if str(exc) else ""
        raise ConfigError(f"{where}: cannot read {value!r} as {_type_name(tp)}{why}") from None


def _from_dict(cls, data: dict, where: str):
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)}; known: {sorted(names)}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            kwargs[f.name] = _from_dict(tp, data[f.name], f"{where}.{f.name}")
        else:
            kwargs[f.name] = _coerce(tp, data[f.name], f"{where}.{f.name}")
    return cls(**kwargs)


def config_from_dict(data: dict) -> Config:
    """Build a :class:`Config` from a dict. When ``preset`` is given, the dict's fields
    override that preset; unknown fields raise :class:`ConfigError`."""
    data = dict(data)
    base = get_preset(data["preset"]) if "preset" in data else Config()
    merged = config_to_dict(base)
    for key, value in data.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key].update(value)
        else:
            merged[key] = value
    return _from_dict(Config, merged, "config").validate()


def apply_overrides(cfg: Config, overrides) -> Config:
    """Apply ``["section.field=value", ...]`` overrides, e.g. ``grouper.gamma=1/384``."""
    data = config_to_dict(cfg)
    for item in overrides or ():
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE, e.g. grouper.gamma=1.0")
        key, value = item.split("=", 1)
        key = key.strip()
        node = data
        parts = key.split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                raise ConfigError(f"override {item!r}: no section {p!r}")
            node = node[p]
        if parts[-1] not in node:
            raise ConfigError(f"override {item!r}: unknown field {key!r}; known: "
                              f"{', '.join(node)}")
        # Every value is YAML (numbers, true/false, null, lists); a fraction such as 1/384
        # stays the string YAML reads it as, and the field's reader divides it out.
        try:
            node[parts[-1]] = yaml.safe_load(value) if value.strip() else value
        except yaml.YAMLError as exc:
            raise ConfigError(f"override {item!r}: cannot parse the value as YAML ({exc})"
                              ) from None
    return _from_dict(Config, data, f"config ({cfg.preset})").validate()


def load_config(path) -> Config:
    """Read a YAML or JSON config file (fields override its ``preset``, if any)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    text = path.read_text()
    try:
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot parse config ({exc})") from None
    try:
        return config_from_dict(data or {})
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def save_config(cfg: Config, path) -> None:
    """Write ``cfg`` as YAML (or JSON for a ``.json`` path) atomically."""
    from logosp.utils.atomic import atomic_write_text

    data = config_to_dict(cfg)
    path = Path(path)
    text = (json.dumps(data, indent=2) if path.suffix == ".json"
            else yaml.safe_dump(data, sort_keys=False))
    atomic_write_text(path, text)
