"""Per-scene feature extraction: frames through a pixel encoder, features onto the points.

For one :class:`~logosp.data.Scene` (points plus posed frames) the frames are batched
through a :class:`~logosp.features.encoders.PixelEncoder` on its device, and each batch's
feature maps are projected onto the points at once with
:func:`~logosp.features.projection.project_features`; the per-batch sums are accumulated so
that memory holds one batch of maps, not a scene's worth (a ScanNet scene has hundreds of
frames of 384 x 68 x 91 floats).

Dataset settings (paper Sec. 4 and the authors' ``project_*.py``) are the ``projection``
section of each dataset's ``-paper`` preset (:mod:`logosp.config`, the one source);
:func:`dataset_settings` reads them:

========  ==================  ======  ==========  ==========================================
dataset   network input       border  depth test  frames
========  ==================  ======  ==========  ==========================================
scannet   952 x 1274 (68x91)  10 px   0.25        posed RGB-D (authors: 320x240, every frame)
s3dis     1078 x 1078 (77x77) 10 px   0.25        2D-3D-S 1080x1080 frames
nuscenes  448 x 798 (32x57)   5 px    none        6 cameras of the keyframe
========  ==================  ======  ==========  ==========================================

Reading a map at a pixel: the authors upsample every map bicubically to the frame size and
read the rounded pixel (``mode="bicubic"``); ``mode="bilinear"`` (the default) reads the
small map directly, bilinearly, at the same pixel. Bilinear is the default because it never
builds the ``D x H x W`` upsampled map (memory and time: ``benchmarks/README.md``, "Feature
lookup"); ``mode="bicubic"`` reproduces the authors' features.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import numpy as np
import torch

from logosp.config import get_preset
from logosp.data.scene import Scene
from logosp.exceptions import InputError
from logosp.features.encoders import PixelEncoder
from logosp.features.projection import project_features
from logosp.utils.fs import is_uri, local_copy
from logosp.utils.validation import check_int

_MODES = ("bilinear", "nearest", "bicubic")

__all__ = ["ENCODERS", "SceneFeatures", "check_settings", "dataset_settings",
           "encoder_settings", "extract_scene_features", "make_encoder", "projection_settings"]


def projection_settings(cfg) -> dict:
    """The features stage's keyword arguments from a config's ``projection`` section
    (``input_size``, ``border``, ``depth_ratio``, ``mode``, ``frame_stride``): what the
    demo and the dataset jobs hand to :func:`logosp.distributed.extract_store_features`."""
    p = cfg.projection
    return {"input_size": None if p.input_size is None else tuple(p.input_size),
            "border": p.border, "depth_ratio": p.depth_ratio, "mode": p.mode,
            "frame_stride": p.frame_stride}


def dataset_settings(dataset: str) -> dict:
    """The projection settings of a registered dataset's ``<dataset>-paper`` preset:
    ``input_size`` (height, width) for the encoder (None: each frame's own size; the image
    size the dataset declares in :mod:`logosp.data.registry`), ``border`` and
    ``depth_ratio`` (keyword arguments of :func:`extract_scene_features`).

    Raises
    ------
    InputError
        For an unknown dataset; the message lists the known ones.
    """
    from logosp.data.registry import dataset_names

    key = str(dataset).lower()
    if key not in dataset_names():
        raise InputError(f"dataset: no feature settings for {dataset!r}; expected one of "
                         f"{dataset_names()}")
    p = get_preset(f"{key}-paper").projection
    return {"input_size": p.input_size, "border": p.border, "depth_ratio": p.depth_ratio}


@dataclass(eq=False)
class SceneFeatures:
    """Projected features of one scene.

    Attributes
    ----------
    features : ndarray of shape (n_points, D), dtype float32
        Mean feature over the views that see each point; zero where ``mask`` is False.
    n_views : ndarray of shape (n_points,), dtype int32
        Frames in which the point passed the visibility tests.
    mask : ndarray of shape (n_points,), dtype bool
        True where the point has at least one view (and so a distillation target).
    n_frames : int
        Frames used.
    """

    features: np.ndarray
    n_views: np.ndarray
    mask: np.ndarray
    n_frames: int

    @property
    def coverage(self) -> float:
        """Share of points with at least one view."""
        return float(self.mask.mean()) if self.mask.size else 0.0


def check_settings(border, depth_ratio, mode, frame_stride, batch_size) -> None:
    """Check the projection settings of :func:`extract_scene_features` (before any work)."""
    check_int("border", border, 0)
    if depth_ratio is not None and (isinstance(depth_ratio, bool)
                                    or not isinstance(depth_ratio, numbers.Real)
                                    or not np.isfinite(depth_ratio) or depth_ratio <= 0):
        raise InputError(f"depth_ratio: expected a positive float or None (no depth test), "
                         f"got {depth_ratio!r}")
    if mode not in _MODES:
        raise InputError(f"mode: expected one of {_MODES}, got {mode!r}")
    check_int("frame_stride", frame_stride, 1)
    check_int("batch_size", batch_size, 1)


def extract_scene_features(scene: Scene, encoder: PixelEncoder, *, border: int = 10,
                           depth_ratio: float | None = 0.25, mode: str = "bilinear",
                           frame_stride: int = 1, batch_size: int = 8,
                           chunk_size: int = 65536, device=None) -> SceneFeatures:
    """Encode a scene's frames and average their features onto its points.

    Parameters
    ----------
    scene : Scene
        Points in the world frame of the frames' poses, and at least one frame.
    encoder : PixelEncoder
        E.g. :class:`~logosp.features.dinov2.DINOv2Encoder` (its ``input_size`` carries the
        dataset's network input) or :class:`~logosp.features.encoders.HandcraftedEncoder`.
    border : int, default=10
        Pixels ignored at each image edge: 10 indoors, 5 for nuScenes (paper and code).
    depth_ratio : float or None, default=0.25
        Depth test ``|d - z| <= depth_ratio * d`` on frames with depth; None for nuScenes.
    mode : {"bilinear", "nearest", "bicubic"}, default="bilinear"
        How a pixel reads a map (module docstring); the authors' code is ``"bicubic"``.
    frame_stride : int, default=1
        Use every ``frame_stride``-th frame (the authors used every exported frame).
    batch_size : int, default=8
        Frames encoded (and projected) together.
    chunk_size : int, default=65536
        Points projected at once.
    device : str or torch.device, optional
        Where the projection runs; default: where the encoder puts its maps.

    Returns
    -------
    SceneFeatures

    Raises
    ------
    InputError
        A scene without frames, an encoder that does not follow the protocol, a map of the
        wrong shape, or bad parameters.

    Examples
    --------
    >>> import numpy as np
    >>> from logosp.data import Frame, Scene
    >>> from logosp.features import HandcraftedEncoder
    >>> k = np.array([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]])
    >>> frame = Frame(np.full((48, 64, 3), 128, np.uint8), k, np.eye(4))
    >>> scene = Scene("s", np.array([[0, 0, 2.0], [0, 0, -2.0]]), np.zeros((2, 3), np.uint8),
    ...               frames=[frame])
    >>> res = extract_scene_features(scene, HandcraftedEncoder(dim=8), depth_ratio=None)
    >>> res.features.shape, res.mask.tolist()
    ((2, 8), [True, False])
    """
    if not isinstance(scene, Scene):
        raise InputError(f"scene: expected a logosp.data.Scene, got {type(scene).__name__}")
    if not isinstance(encoder, PixelEncoder) and not all(
            hasattr(encoder, a) for a in ("encode", "dim", "name")):
        raise InputError(f"encoder: expected a PixelEncoder (encode, dim, name), got "
                         f"{type(encoder).__name__}")
    check_settings(border, depth_ratio, mode, frame_stride, batch_size)
    frames = scene.frames[::frame_stride]
    if not frames:
        raise InputError(f"scene {scene.name!r}: has no frames to take features from; store "
                         "the scene with its posed images")
    dim = int(encoder.dim)
    n = scene.n_points
    total = None
    counts = None
    xyz = None
    # Batches of consecutive frames of one image size (encoders take stacked images).
    batches, cur = [], []
    for f in frames:
        if cur and (len(cur) == batch_size or cur[0].image.shape != f.image.shape):
            batches.append(cur)
            cur = []
        cur.append(f)
    batches.append(cur)
    for batch in batches:
        images = np.stack([f.image for f in batch])
        depths = ([f.depth for f in batch] if any(f.depth is not None for f in batch)
                  else None)
        intr = np.stack([f.intrinsics for f in batch])
        maps = encoder.encode(images, depths=depths, intrinsics=intr)
        if not isinstance(maps, torch.Tensor) or maps.ndim != 4 or maps.shape[:2] != (len(batch), dim):
            got = tuple(maps.shape) if hasattr(maps, "shape") else type(maps).__name__
            raise InputError(f"encoder {encoder.name!r}: encode() returned {got}, expected "
                             f"({len(batch)}, {dim}, h, w)")
        dev = torch.device(device) if device is not None else maps.device
        if total is None:
            total = torch.zeros((n, dim), dtype=torch.float64, device=dev)
            counts = torch.zeros(n, dtype=torch.int32, device=dev)
            xyz = torch.from_numpy(scene.xyz).to(dev)
        res = project_features(xyz, batch, maps, border=border, depth_ratio=depth_ratio,
                               mode=mode, chunk_size=chunk_size, frame_batch=batch_size,
                               device=dev)
        # Sums in float64 so that the batching does not change the mean beyond rounding.
        total += res.features.double() * res.n_views[:, None].double()
        counts += res.n_views
    mask = counts > 0
    feats = torch.zeros((n, dim), dtype=torch.float32, device=total.device)
    feats[mask] = (total[mask] / counts[mask, None].double()).float()
    return SceneFeatures(features=feats.cpu().numpy(), n_views=counts.cpu().numpy(),
                         mask=mask.cpu().numpy(), n_frames=len(frames))


#: Encoders :func:`make_encoder` can build.
ENCODERS = ("dinov2", "handcrafted")


def make_encoder(encoder: str = "dinov2", *, weights=None, arch="vits14", input_size=None,
                 device=None, half: bool = False, interpolation: str | None = None,
                 dim: int = 384, stride: int = 4, random_state: int = 0) -> PixelEncoder:
    """Build a pixel encoder by name (what the CLI, jobs and Ray tasks call).

    Parameters
    ----------
    encoder : {"dinov2", "handcrafted"}, default="dinov2"
        ``"dinov2"`` needs ``weights`` (a file, a Hugging Face folder, or ``"hub"`` for the
        torch hub cache); ``"handcrafted"`` is the weight-free stand-in (not DINOv2).
    weights : str or PathLike, optional
        DINOv2 checkpoint (see :func:`~logosp.features.dinov2.load_dinov2`), or its
        ``s3://``/``gs://`` URI (:func:`~logosp.utils.fs.local_copy`). Required for
        ``"dinov2"``: a run never silently falls back to other features.
    arch : str or None, default="vits14"
        DINOv2 architecture; None reads it from the checkpoint.
    input_size : tuple of int (height, width), optional
        DINOv2 network input (:func:`dataset_settings`).
    device : str or torch.device, optional
    half : bool, default=False
        DINOv2 in float16 autocast on CUDA.
    interpolation : str, optional
        Position-embedding resampling override for DINOv2.
    dim, stride, random_state
        Handcrafted encoder parameters.

    Raises
    ------
    InputError
        An unknown encoder, or ``"dinov2"`` without weights.
    """
    if encoder == "dinov2":
        from logosp.features.dinov2 import DINOv2Encoder

        if weights is None:
            raise InputError("weights: the DINOv2 encoder needs a checkpoint (a .pth file, a "
                             "Hugging Face folder, or 'hub' for the torch hub cache); for "
                             "the weight-free stand-in ask for encoder='handcrafted'")
        if is_uri(weights):  # fetched once per node into its cache, then read locally
            weights = local_copy(weights)
        return DINOv2Encoder.from_weights(None if str(weights) == "hub" else weights,
                                          arch=arch, input_size=input_size, device=device,
                                          half=half, interpolation=interpolation)
    if encoder == "handcrafted":
        from logosp.features.encoders import HandcraftedEncoder

        return HandcraftedEncoder(dim=dim, stride=stride, random_state=random_state,
                                  device=device)
    raise InputError(f"encoder: expected one of {ENCODERS}, got {encoder!r}")


def encoder_settings(encoder: PixelEncoder) -> dict:
    """The settings that determine an encoder's features (name, weights hash, input size,
    ...), for the store's asset meta."""
    if hasattr(encoder, "settings"):
        return dict(encoder.settings())
    out = {"encoder": str(encoder.name), "dim": int(encoder.dim)}
    for attr in ("stride", "scales", "block_weights", "random_state"):
        if hasattr(encoder, attr):
            val = getattr(encoder, attr)
            out[attr] = list(val) if isinstance(val, tuple) else val
    return out
