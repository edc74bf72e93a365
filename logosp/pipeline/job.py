"""What a job is: a dataset of the registry plus the job's options (:class:`JobSpec`), and
the plan made from it once every input is checked (:func:`plan_job`), before any work."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Optional

from logosp.config import apply_overrides, get_preset
from logosp.data.registry import Dataset, get_dataset
from logosp.distributed.nodes import absolute_path
from logosp.distributed.prepare import store_conflict
from logosp.exceptions import ConfigError, InputError
from logosp.pipeline.train import GROUPERS, choose_grouper, estimated_superpoints
from logosp.utils.device import resolve_device
from logosp.utils.fs import as_path, check_uri, is_uri

__all__ = ["ENCODERS", "JobPlan", "JobSpec", "plan_job"]

#: Pixel encoders of the features stage: DINOv2 (``--weights``), or the weight-free
#: descriptor encoder (the demo's default; a stand-in, not DINOv2).
ENCODERS = ("dinov2", "handcrafted")


@dataclass(frozen=True)
class JobSpec:
    """Every option of a job, one meaning each (``logosp run DATASET --help``).

    Parameters
    ----------
    dataset : str
        A registered dataset (:func:`logosp.data.registry.dataset_names`).
    root : str, optional
        The dataset folder as published (not for generated datasets: the demo).
    out : str
        Output folder: ``store/``, ``runs/<config-hash>/``, ``pred/``, ``views/``,
        ``metrics.json``, ``failures.json``. A rerun resumes.

        Local paths (``root``, ``out``, ``weights``) are made absolute by :func:`plan_job`;
        under ``ray job submit`` a relative one is refused (it would name Ray's temporary
        copy of the working directory, one per node), and on a cluster of several nodes
        every node must see them (:func:`logosp.distributed.nodes.check_nodes_see`).
    preset : str, optional
        Default ``<dataset>-paper``; ``overrides`` are ``section.field=value`` strings.
    format, reader_options
        The reader's layout (detected when None) and keyword options.
    splits : (str, str), optional
        (training, evaluation) splits; default the dataset's.
    weights : str, optional
        DINOv2 ViT-S/14 checkpoint; needed when training scenes have frames and
        ``encoder="dinov2"``.
    encoder : {"dinov2", "handcrafted"}, optional
        Default: DINOv2 when ``weights`` is given; without weights a dataset with frames is
        refused (the demo's command line and :func:`~logosp.pipeline.demo.run_demo` pass
        ``"handcrafted"``).
    device : str, default="auto"
        Features and prediction: ``auto`` (CUDA when present), ``cpu``, ``cuda``.
    workers : int or "auto", default="auto"
        Per-scene Ray tasks in flight: ``"auto"`` sizes them from the cluster's CPUs
        (:func:`logosp.distributed.scenes.map_scenes`), an int caps them, 0 runs every
        per-scene stage, the evaluation and the view pages in this process.
    train_workers : int, default=1
        Ray Train workers (0: train in this process).
    train_cpus : float, default=1
        CPUs each Ray Train worker reserves; it runs ``floor(train_cpus)`` torch threads,
        waiting passively (:func:`logosp.utils.threads.worker_env`). Training in this process
        uses ``LOGOSP_TORCH_THREADS`` instead.
    train_restarts : int, default=3
        Ray Train restarts of a phase whose worker died (``FailureConfig(max_failures)``;
        each resumes from the last epoch checkpoint); 0: a dead worker fails the run.
    use_gpu : bool, default=False
        Ray Train workers on GPUs.
    grouper : {"auto", "sparse", "dense", "kmeans", "distributed"}, default="auto"
        ``auto``: ``distributed`` when the run uses Ray (:attr:`uses_cluster`) and its
        largest round groups at least
        :data:`~logosp.pipeline.train.AUTO_DISTRIBUTED_ROWS` graph rows, else ``sparse``
        (:func:`~logosp.pipeline.train.choose_grouper`); :func:`plan_job` resolves it and
        the plan says what it chose and why.
    grouper_workers : int, default=2
        Ray actors of the ``distributed`` grouper.
    classes : int, optional
        Class count of a dataset without a class table (your own scans); sets
        ``grouper.n_classes``.
    seed : int, optional
        Sets ``seed`` and ``grouper.random_state`` (and a generated dataset's seed).
    max_failed : int, default=0
        Failed scenes tolerated before the exit status is 1.
    views : int, default=10
        ``views/<scene>.html`` pages of the first evaluated scenes.
    train, distill : bool
        ``train=False`` stops after the baselines; ``distill=False`` is the
        no-distillation ablation.
    baselines : bool, default=False
        Also group the projected features without training and run K-means baselines (the
        demo's table).
    showcase : bool, default=False
        Also write ``view.html`` and PLY files of the first shown scene into ``out``.
    eval_train : bool, default=False
        Also evaluate the network on the training split (``train_split`` in the metrics).
    model_planes : tuple of 4 ints, default=(32, 64, 128, 256)
    check : bool, default=False
        Check every input and print the plan; run nothing.
    checkpoint : str, optional
        A trained network (``checkpoint.pt``): segment the evaluation split with it, no
        training (prepare -> predict -> [evaluate] -> views; no 2D features are needed).
        The class count is the checkpoint's (``classes``, when given, must agree).
    matching : str, optional
        With ``checkpoint``: its ``matching.json``; ``pred/`` then holds class ids.
    """

    dataset: str
    out: str
    root: Optional[str] = None
    preset: Optional[str] = None
    overrides: tuple = ()
    format: Optional[str] = None
    reader_options: Mapping = field(default_factory=dict)
    splits: Optional[tuple] = None
    weights: Optional[str] = None
    encoder: Optional[str] = None
    device: str = "auto"
    workers: int | str = "auto"
    train_workers: int = 1
    train_cpus: float = 1.0
    train_restarts: int = 3
    use_gpu: bool = False
    grouper: str = "auto"
    grouper_workers: int = 2
    classes: Optional[int] = None
    seed: Optional[int] = None
    max_failed: int = 0
    views: int = 10
    train: bool = True
    distill: bool = True
    baselines: bool = False
    showcase: bool = False
    eval_train: bool = False
    model_planes: tuple = (32, 64, 128, 256)
    check: bool = False
    checkpoint: Optional[str] = None
    matching: Optional[str] = None

    @property
    def uses_cluster(self) -> bool:
        """Some stage runs on Ray workers (per-scene tasks, Ray Train or the distributed
        grouper), which may be on other nodes than this process."""
        return self.workers != 0 or self.train_workers >= 1 or self.grouper == "distributed"


@dataclass
class JobPlan:
    """A checked job: the spec, its dataset, config, reader and scene lists."""

    spec: JobSpec
    dataset: Dataset
    cfg: object
    reader: object
    splits: tuple
    train_ids: list
    eval_ids: list
    has_frames: bool
    encoder: Optional[str]
    notes: list
    #: With ``spec.checkpoint``: its class centroids' count and the matching (or None).
    n_clusters: Optional[int] = None
    matching: object = None
    #: With ``--grouper auto``: why it chose ``spec.grouper`` (:func:`~logosp.pipeline.train.
    #: choose_grouper`).
    grouper_reason: Optional[str] = None

    @property
    def out(self) -> Path:
        """The output folder: a ``Path``, or a :class:`~logosp.utils.fs.RemotePath` for a
        bucket URI (the same interface)."""
        return as_path(self.spec.out)

    def node_paths(self) -> Optional[dict]:
        """What every Ray node must see besides ``out`` (:func:`~logosp.distributed.nodes.
        check_nodes_see`): option name -> local path of the dataset and the checkpoint;
        None when ``out`` is a bucket URI (the same objects from every node)."""
        s = self.spec
        if is_uri(s.out):
            return None
        read = {}
        if self.dataset.needs_root and not is_uri(s.root):
            read["--root"] = Path(s.root)
        if self.encoder == "dinov2" and not is_uri(s.weights) and str(s.weights) != "hub":
            read["--weights"] = Path(s.weights)
        for name in ("checkpoint", "matching"):  # read by the predict tasks
            value = getattr(s, name)
            if value is not None and not is_uri(value):
                read[f"--{name}"] = Path(value)
        return read

    def describe(self) -> list:
        """The plan as lines a person reads (what ``--check`` prints)."""
        s, cfg, r = self.spec, self.cfg, self.reader
        opts = ", ".join(f"{k}={v}" for k, v in r.options().items())
        where = f" at {s.root}" if self.dataset.needs_root else ""
        feats = ("none (no camera frames)" if not self.has_frames else
                 f"{'DINOv2 ViT-S/14 from ' + str(s.weights) if self.encoder == 'dinov2' else 'handcrafted (weight-free stand-in)'}"
                 f", input {cfg.projection.input_size}, device {s.device}")
        lines = [
            f"dataset   {self.dataset.name} ({r.format} layout){where}",
            f"reader    {opts or '(defaults)'}",
            f"splits    train={self.splits[0]} ({len(self.train_ids)} scenes), "
            f"eval={self.splits[1]} ({len(self.eval_ids)} scenes)",
            f"preset    {cfg.preset}; distill.epochs={cfg.distill.epochs}, "
            f"segment.epochs={cfg.segment.epochs}, growing.rounds={cfg.growing.rounds}, "
            f"growing.epochs_per_round={cfg.growing.epochs_per_round}, grouper={s.grouper}"
            + (f" (auto: {self.grouper_reason})" if self.grouper_reason else ""),
            f"features  {feats}",
            f"workers   {_in_flight(s.workers)}, {s.train_workers} Ray Train "
            f"worker(s){' on GPUs' if s.use_gpu else ''}"
            + (f" of {s.train_cpus:g} CPUs" if s.train_workers and s.train_cpus != 1 else "")
            + (f", grouping on {s.grouper_workers} Ray worker(s)"
               if s.grouper == "distributed" else ""),
            f"output    {self.out} (store/, runs/<config-hash>/, pred/, views/, metrics.json, "
            "failures.json)",
            f"failures  scenes that fail are skipped; exit 1 when more than {s.max_failed} fail",
        ]
        return lines + [f"note      {n}" for n in self.notes]


def _in_flight(workers) -> str:
    if workers == "auto":
        return "per-scene tasks in flight sized from the cluster's CPUs (auto)"
    if workers == 0:
        return "per-scene stages in this process"
    return f"{workers} per-scene task(s) in flight"


def _absolute(spec: JobSpec) -> JobSpec:
    """``spec`` with its local paths absolute; under ``ray job submit`` a relative one is
    refused, as it names Ray's per-node temporary copy of the working directory."""
    paths = {}
    for name in ("root", "out", "weights", "checkpoint", "matching"):
        value = getattr(spec, name)
        if value is None or is_uri(value) or (name == "weights" and str(value) == "hub"):
            continue
        paths[name] = absolute_path(value, f"--{name}")
    return dataclasses.replace(spec, **paths)


def _check_ints(spec: JobSpec) -> None:
    if spec.workers != "auto" and (isinstance(spec.workers, bool)
                                   or not isinstance(spec.workers, int) or spec.workers < 0):
        raise ConfigError(f"workers: expected an int >= 0 or 'auto', got {spec.workers!r}")
    for name, v, lo in (("train_workers", spec.train_workers, 0),
                        ("train_restarts", spec.train_restarts, 0),
                        ("max_failed", spec.max_failed, 0), ("views", spec.views, 0),
                        ("grouper_workers", spec.grouper_workers, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ConfigError(f"{name}: expected an int >= {lo}, got {v!r}")
    if spec.grouper not in GROUPERS:
        raise ConfigError(f"grouper: expected one of {GROUPERS}, got {spec.grouper!r}")
    if spec.encoder is not None and spec.encoder not in ENCODERS:
        raise ConfigError(f"encoder: expected one of {ENCODERS}, got {spec.encoder!r}")
    if isinstance(spec.train_cpus, bool) or not isinstance(spec.train_cpus, (int, float)) \
            or not spec.train_cpus >= 1:
        raise ConfigError(f"train_cpus: expected a number >= 1 (CPUs per Ray Train worker), "
                          f"got {spec.train_cpus!r}")
    if spec.use_gpu and spec.train_workers < 1:
        raise ConfigError("gpu: Ray Train GPU workers need --train-workers >= 1")


def _config(spec: JobSpec, ds: Dataset):
    """The run's config: the preset, ``--classes``, the overrides, then ``--seed``."""
    cfg = get_preset(spec.preset or f"{ds.name}-paper")
    if cfg.dataset != ds.name:
        raise ConfigError(f"preset: {cfg.preset!r} is for {cfg.dataset!r}, not {ds.name!r}; "
                          f"use a {ds.name}-* preset")
    pre = []
    if ds.classes is None:
        c = spec.classes
        if isinstance(c, bool) or not isinstance(c, int) or c < 1:
            raise ConfigError(f"--classes: {ds.title} have no class table; give the number of "
                              f"classes as a positive int, got {c!r}")
        pre.append(f"grouper.n_classes={c}")
    elif spec.classes is not None:
        raise ConfigError(f"--classes: {ds.name} has its own {len(ds.classes)} classes")
    post = [] if spec.seed is None else [f"seed={spec.seed}", f"grouper.random_state={spec.seed}"]
    return apply_overrides(cfg, [*pre, *spec.overrides, *post])


def _reader(spec: JobSpec, ds: Dataset):
    opts = dict(spec.reader_options)
    for key in ("root", "format"):
        if key in opts:
            raise ConfigError(f"--option {key}=...: give the {key} as --{key}")
    if ds.classes is None:
        opts.setdefault("num_classes", spec.classes)
    if not ds.needs_root and spec.seed is not None:
        opts.setdefault("seed", spec.seed)
    if ds.needs_root and spec.root is None:
        raise ConfigError(f"--root: the {ds.title} folder is required")
    return ds.reader(spec.root, spec.format, **opts)


def _scene_ids(reader, ds: Dataset, splits: tuple) -> dict:
    if "all" in reader.splits and not reader.scene_ids("all"):
        looked = f" (looked for {ds.looked_for})" if ds.looked_for else ""
        raise InputError(f"{reader.root}: no {ds.title} scenes found{looked}")
    ids = {}
    for what, split in zip(("train", "eval"), splits):
        ids[what] = list(reader.scene_ids(split))
        if not ids[what]:
            raise InputError(f"{reader.root}: the {what} split {split!r} has no {ds.name} "
                             f"scenes in the {reader.format} layout; choose another with "
                             f"--{what}-split")
    return ids


def _encoder(spec: JobSpec, cfg, has_frames: bool, example, notes: list) -> Optional[str]:
    """The features stage's encoder; a DINOv2 checkpoint is loaded once here, so a mistyped
    or corrupt file fails before any work."""
    if not has_frames:
        notes.append("no camera frames in the training split: no 2D features are projected "
                     "and the network trains without distillation (round 0's pseudo-labels "
                     "group the points' colour and normal descriptors)")
        if spec.weights is not None:
            notes.append(f"--weights {spec.weights} is not used (no frames to encode)")
        return None
    encoder = spec.encoder or ("dinov2" if spec.weights is not None else None)
    if encoder is None:
        raise ConfigError(f"--weights: training scenes have camera frames (e.g. {example}); "
                          "give a DINOv2 ViT-S/14 checkpoint (e.g. --weights "
                          "dinov2_vits14_pretrain.pth; nothing is downloaded), or --encoder "
                          "handcrafted for the weight-free stand-in")
    if encoder == "dinov2":
        if spec.weights is None:
            raise ConfigError("--weights: --encoder dinov2 needs a DINOv2 ViT-S/14 checkpoint")
        from logosp.features.extract import make_encoder

        size = cfg.projection.input_size
        make_encoder(encoder="dinov2", weights=str(spec.weights), arch="vits14",
                     input_size=None if size is None else tuple(size))
    return encoder


def _trained_network(spec: JobSpec, ds: Dataset) -> tuple:
    """``--checkpoint`` (and ``--matching``) checked before any work: the file loads (never
    running code: :func:`~logosp.models.checkpoint.load_checkpoint`), has class centroids,
    agrees with ``--classes`` and the matching. Returns ``(spec, n_clusters, matching)``,
    the spec's ``classes`` set from the checkpoint for a dataset without a class table."""
    from logosp.evaluation import load_trained, matching_for

    centroids = load_trained(spec.checkpoint)[1]
    n = int(centroids.shape[0])
    if ds.classes is None:
        if spec.classes is not None and spec.classes != n:
            raise ConfigError(f"--classes {spec.classes}: the checkpoint {spec.checkpoint} "
                              f"segments into {n} clusters; drop --classes or give {n}")
        spec = dataclasses.replace(spec, classes=n)
    matching = (matching_for(spec.matching, spec.checkpoint, n)
                if spec.matching is not None else None)
    return spec, n, matching


def plan_job(spec: JobSpec) -> JobPlan:
    """Check every input of ``spec`` and return its plan; does no work, writes nothing.

    Raises
    ------
    ConfigError, InputError
        One line naming the argument or file and the fix: unknown dataset or preset, a
        preset of another dataset, a bad override or reader option, a root without the
        layout, an empty split, a missing or unreadable checkpoint, a relative ``root``,
        ``out`` or ``weights`` under ``ray job submit``.
    """
    _check_ints(spec)
    spec = _absolute(spec)
    for name in ("root", "out", "weights", "checkpoint", "matching"):
        # A bucket that is missing, refused or unreachable: one line now, not mid-job.
        check_uri(getattr(spec, name), f"--{name}", must_exist=name != "out")
    resolve_device(spec.device, cuda_available=False)  # a misspelt device fails here
    ds = get_dataset(spec.dataset)
    n_clusters, matching = None, None
    if spec.matching is not None and spec.checkpoint is None:
        raise ConfigError("--matching: only with --checkpoint (a trained job writes its own "
                          "matching)")
    if spec.checkpoint is not None:
        spec, n_clusters, matching = _trained_network(spec, ds)
    cfg = _config(spec, ds)
    if spec.train and spec.checkpoint is None:  # models.backend=spconv it cannot run: now
        from logosp.training.spec import check_backend

        check_backend(cfg, resolve_device(spec.device))
    reader = _reader(spec, ds)
    splits = tuple(spec.splits or ds.splits)
    ids = _scene_ids(reader, ds, splits)
    notes: list = []
    has_frames = ds.frames and reader.has_frames(ids["train"])
    example = None
    if has_frames and spec.weights is None and spec.encoder is None:
        # Named in the error: the first training scene with frames.
        scene = next(s for s in ids["train"] if reader.has_frames([s]))
        example = as_path(reader.root) / scene if reader.root is not None else scene
    if spec.checkpoint is not None:
        # Inference reads only the points: no 2D features, so no encoder or weights.
        encoder, has_frames = None, False
        notes.append(f"segmenting with {spec.checkpoint} ({n_clusters} clusters"
                     + (f", classes of {spec.matching}" if matching is not None else "")
                     + "); no training")
    else:
        encoder = _encoder(spec, cfg, has_frames, example, notes)
    old, _ = store_conflict(reader, as_path(spec.out) / "store")
    if old is not None:
        if ds.needs_root:
            raise ConfigError(f"{as_path(spec.out) / 'store'}: prepared with other reader "
                              f"settings ({old}); use another --out")
        notes.append(f"the scenes in {as_path(spec.out) / 'store'} were generated with other "
                     f"settings ({old}): they are generated anew")
    if spec.weights is not None:
        spec = dataclasses.replace(spec, weights=str(spec.weights))
    grouper, reason = choose_grouper(
        spec.grouper, uses_ray=spec.uses_cluster,
        n_superpoints=estimated_superpoints(cfg, len(ids["train"])),
        max_graph_size=cfg.grouper.max_graph_size)
    spec = dataclasses.replace(spec, grouper=grouper)
    return JobPlan(spec=spec, dataset=ds, cfg=cfg, reader=reader, splits=splits,
                   train_ids=ids["train"], eval_ids=ids["eval"], has_frames=has_frames,
                   encoder=encoder, notes=notes, n_clusters=n_clusters, matching=matching,
                   grouper_reason=reason or None)
