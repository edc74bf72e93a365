"""Project per-frame 2D feature maps onto a 3D point cloud (paper Sec. 3.1, step 1).

Every point is projected into every posed frame at once (torch, batched over frames and
chunked over points, so memory stays bounded whatever the scene size), a view is kept when
the point lies in front of the camera, inside the image minus a border, and, when the frame
has depth, passes the depth test ``|d(pixel) - z| <= depth_ratio * d(pixel)``; the feature
read at the point's pixel is averaged over the kept views.

Geometry conventions (they match the authors' code, which follows OpenScene's
``PointCloudToImageMapper``):

* camera coordinates: x right, y down, z forward; ``cam_to_world`` maps camera to world;
* a pixel's centre sits at integer coordinates; a point projects to the continuous
  ``(u, v) = (K @ p)[:2] / z`` and is read at the rounded pixel ``(round(u), round(v))``
  (round half to even, as ``np.round``);
* the border keeps ``border <= round(u) < W - border`` (same for ``v``);
* depth maps of another resolution than the image are sampled proportionally: depth cell
  ``floor((round(u) + 0.5) * W_depth / W)`` (nearest-neighbour resize geometry).

Feature maps of any spatial size ``(D, h, w)`` (ViT patch grids are much smaller than the
frame) are read with the geometry of ``F.interpolate(..., size=(H, W), align_corners=False)``:
feature cell ``j`` is centred on pixel ``(j + 0.5) * W / w - 0.5``. ``mode="bilinear"`` and
``mode="nearest"`` look the pixel up in the small map directly, giving exactly what upsampling
with ``F.interpolate(mode="bilinear", align_corners=False)`` or
``F.interpolate(mode="nearest-exact")`` and then reading the pixel would give, without ever
materialising the ``(D, H, W)`` map. ``mode="bicubic"`` is the authors' path: each map is
upsampled bicubically (``align_corners=False``) to the frame size and the pixel read; it needs
``D * H * W * 4`` bytes per frame (1.9 GB at 1296x968 with D=384, 118 MB at 320x240).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from logosp.data.scene import Frame
from logosp.exceptions import InputError

__all__ = ["ProjectionResult", "project_colors", "project_features", "visibility"]

_MODES = ("bilinear", "nearest", "bicubic")
# Points closer than this to the camera plane are treated as behind it: their projection
# would be numerically meaningless (u, v -> inf).
_MIN_Z = 1e-6


@dataclass(eq=False)
class ProjectionResult:
    """Features of the points averaged over the frames that see them.

    Attributes
    ----------
    features : Tensor of shape (n_points, D), dtype float32
        Mean feature over the kept views; zero where ``mask`` is False.
    n_views : Tensor of shape (n_points,), dtype int32
        Number of frames in which the point passed the visibility tests.
    mask : Tensor of shape (n_points,), dtype bool
        True where the point got at least one view (it has a target); ``~mask`` are the
        points with no view, which get no target.
    """

    features: torch.Tensor
    n_views: torch.Tensor
    mask: torch.Tensor

    def numpy(self) -> ProjectionResult:
        """The same result with numpy arrays (copied to host memory)."""
        return ProjectionResult(
            features=self.features.detach().cpu().numpy(),
            n_views=self.n_views.detach().cpu().numpy(),
            mask=self.mask.detach().cpu().numpy(),
        )


# --------------------------------------------------------------------------------------
# input validation (public boundary)
# --------------------------------------------------------------------------------------

def _resolve_device(device, *candidates) -> torch.device:
    if device is not None:
        try:
            return torch.device(device)
        except (RuntimeError, TypeError) as exc:
            raise InputError(f"device: not a torch device: {device!r} ({exc})") from None
    for c in candidates:
        if isinstance(c, torch.Tensor):
            return c.device
        if isinstance(c, (list, tuple)) and c and isinstance(c[0], torch.Tensor):
            return c[0].device
    return torch.device("cpu")


def _check_xyz(xyz, device: torch.device) -> torch.Tensor:
    if isinstance(xyz, torch.Tensor):
        t = xyz.detach()
    else:
        try:
            t = torch.as_tensor(np.asarray(xyz, dtype=np.float32))
        except (TypeError, ValueError) as exc:
            raise InputError(f"xyz: expected an array of shape (n_points, 3), got {exc}") from None
    if t.ndim != 2 or t.shape[1] != 3:
        raise InputError(f"xyz: expected shape (n_points, 3), got {tuple(t.shape)}; "
                         "reshape a flat array with xyz.reshape(-1, 3)")
    if not t.is_floating_point():
        t = t.float()
    t = t.to(device=device, dtype=torch.float32)
    if t.shape[0] and not bool(torch.isfinite(t).all()):
        bad = int((~torch.isfinite(t)).any(dim=1).sum())
        raise InputError(f"xyz: {bad} of {t.shape[0]} points have NaN/inf coordinates")
    return t


def _check_frames(frames) -> list:
    if isinstance(frames, Frame):
        frames = [frames]
    try:
        frames = list(frames)
    except TypeError:
        raise InputError(f"frames: expected a list of Frame, got {type(frames).__name__}") from None
    if not frames:
        raise InputError("frames: empty; projecting needs at least one posed frame")
    for i, f in enumerate(frames):
        if not isinstance(f, Frame):
            raise InputError(f"frames[{i}]: expected a logosp.data.Frame, got {type(f).__name__}")
    return frames


def _check_common(border, depth_ratio, chunk_size, frame_batch, mode):
    if isinstance(border, bool) or not isinstance(border, (int, np.integer)) or border < 0:
        raise InputError(f"border: expected a non-negative int (pixels), got {border!r}")
    if depth_ratio is not None and (
            isinstance(depth_ratio, bool) or not isinstance(depth_ratio, (int, float, np.floating))
            or not np.isfinite(depth_ratio) or depth_ratio <= 0):
        raise InputError(f"depth_ratio: expected a positive float or None (no depth test), "
                             f"got {depth_ratio!r}")
    for name, val in (("chunk_size", chunk_size), ("frame_batch", frame_batch)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < 1:
            raise InputError(f"{name}: expected a positive int, got {val!r}")
    if mode not in _MODES:
        raise InputError(f"mode: expected one of {_MODES}, got {mode!r}")


def _check_feature_maps(feature_maps, n_frames: int) -> tuple[list, int]:
    """Return the maps as a list of (D, h, w) arrays/tensors (not yet moved) and D."""
    if isinstance(feature_maps, (torch.Tensor, np.ndarray)):
        if feature_maps.ndim != 4:
            raise InputError(f"feature_maps: expected a (n_frames, D, h, w) array or a list of "
                             f"(D, h, w) maps, got shape {tuple(feature_maps.shape)}")
        maps = list(feature_maps)
    else:
        try:
            maps = list(feature_maps)
        except TypeError:
            raise InputError("feature_maps: expected a (n_frames, D, h, w) tensor or a list of "
                             f"(D, h, w) tensors, got {type(feature_maps).__name__}") from None
    if len(maps) != n_frames:
        raise InputError(f"feature_maps: {len(maps)} feature maps for {n_frames} frames; "
                         "pass one (D, h, w) map per frame, in the same order")
    dim = None
    for i, m in enumerate(maps):
        if not isinstance(m, (torch.Tensor, np.ndarray)):
            raise InputError(f"feature_maps[{i}]: expected a tensor or ndarray, "
                             f"got {type(m).__name__}")
        if m.ndim != 3:
            hint = " (drop the leading batch axis)" if m.ndim == 4 and m.shape[0] == 1 else ""
            raise InputError(f"feature_maps[{i}]: expected shape (D, h, w), got "
                             f"{tuple(m.shape)}{hint}")
        if min(m.shape) == 0:
            raise InputError(f"feature_maps[{i}]: empty map of shape {tuple(m.shape)}")
        if isinstance(m, np.ndarray) and m.dtype.kind not in "fiu":
            raise InputError(f"feature_maps[{i}]: expected a numeric array, got dtype {m.dtype}")
        if dim is None:
            dim = int(m.shape[0])
        elif int(m.shape[0]) != dim:
            raise InputError(f"feature_maps[{i}]: feature dimension {m.shape[0]} differs from "
                             f"feature_maps[0]'s {dim}; all maps need the same D")
    return maps, int(dim)


# --------------------------------------------------------------------------------------
# core
# --------------------------------------------------------------------------------------

@dataclass(eq=False)
class _FrameBatch:
    """Camera parameters of a batch of frames, stacked on the compute device."""

    rot: torch.Tensor        # (B, 3, 3) world-to-camera rotation
    trans: torch.Tensor      # (B, 3) world-to-camera translation
    kmat: torch.Tensor       # (B, 3, 3) intrinsics
    size: torch.Tensor       # (B, 2) float (H, W)
    depth: torch.Tensor | None   # (sum Hd*Wd,) flattened depth maps, or None
    depth_size: torch.Tensor | None    # (B, 2) float (Hd, Wd); 1 where no depth
    depth_offset: torch.Tensor | None  # (B,) long
    has_depth: torch.Tensor | None     # (B,) bool


def _frame_batch(frames: Sequence[Frame], device: torch.device, use_depth: bool) -> _FrameBatch:
    rots, trans, ks, sizes = [], [], [], []
    for f in frames:
        pose = f.cam_to_world
        r = pose[:3, :3].T                       # rigid: inverse rotation is the transpose
        rots.append(r)
        trans.append(-r @ pose[:3, 3])
        ks.append(f.intrinsics)
        sizes.append((f.height, f.width))
    as_t = lambda a, dt=torch.float32: torch.as_tensor(np.asarray(a), dtype=dt, device=device)
    batch = _FrameBatch(rot=as_t(rots), trans=as_t(trans), kmat=as_t(ks),
                        size=as_t(sizes), depth=None, depth_size=None,
                        depth_offset=None, has_depth=None)
    if use_depth and any(f.depth is not None for f in frames):
        flat, dsz, offs, has = [], [], [], []
        off = 0
        for f in frames:
            if f.depth is None or f.depth.size == 0:
                dsz.append((1, 1))
                has.append(False)
                offs.append(0)
                continue
            flat.append(np.ascontiguousarray(f.depth, dtype=np.float32).ravel())
            dsz.append(f.depth.shape)
            has.append(True)
            offs.append(off)
            off += f.depth.size
        batch.depth = torch.as_tensor(np.concatenate(flat), device=device)
        batch.depth_size = as_t(dsz)
        batch.depth_offset = as_t(offs, torch.long)
        batch.has_depth = as_t(has, torch.bool)
    return batch


def _project(xyz: torch.Tensor, fb: _FrameBatch, border: int, depth_ratio: float | None):
    """Project points (P, 3) into a frame batch.

    Returns the continuous ``uv`` (B, P, 2), the rounded pixel ``(ui, vi)`` as float (B, P)
    each, and the mask ``valid`` (B, P) of kept views.
    """
    cam = torch.einsum("bij,pj->bpi", fb.rot, xyz) + fb.trans[:, None, :]
    z = cam[..., 2]
    front = z > _MIN_Z
    zs = torch.where(front, z, torch.ones_like(z))
    k = fb.kmat
    x, y = cam[..., 0] / zs, cam[..., 1] / zs
    u = k[:, 0, 0, None] * x + k[:, 0, 1, None] * y + k[:, 0, 2, None]
    v = k[:, 1, 1, None] * y + k[:, 1, 2, None]
    ui, vi = torch.round(u), torch.round(v)
    h, w = fb.size[:, 0, None], fb.size[:, 1, None]
    valid = (front & (ui >= border) & (ui <= w - 1 - border)
             & (vi >= border) & (vi <= h - 1 - border))
    if depth_ratio is not None and fb.depth is not None:
        # Sample depth at the rounded pixel, proportionally when its resolution differs.
        hd, wd = fb.depth_size[:, 0, None], fb.depth_size[:, 1, None]
        uc = torch.where(valid, ui, torch.zeros_like(ui))
        vc = torch.where(valid, vi, torch.zeros_like(vi))
        di = torch.minimum(torch.floor((uc + 0.5) * wd / w), wd - 1).long()
        dj = torch.minimum(torch.floor((vc + 0.5) * hd / h), hd - 1).long()
        idx = fb.depth_offset[:, None] + dj * wd.long() + di
        d = fb.depth[idx]
        # 0 or non-finite depth is "no measurement": the view cannot be confirmed, reject it.
        passes = torch.isfinite(d) & (d > 0) & ((d - z).abs() <= depth_ratio * d)
        valid = valid & (passes | ~fb.has_depth[:, None])
    uv = torch.stack([torch.where(front, u, torch.full_like(u, float("nan"))),
                      torch.where(front, v, torch.full_like(v, float("nan")))], dim=-1)
    return uv, ui, vi, valid


def _lookup_weights(pix: torch.Tensor, img: torch.Tensor, cells: torch.Tensor, mode: str):
    """Cell indices and weights along one axis for pixels ``pix`` (float, integer-valued).

    ``img`` and ``cells`` are the image and feature-map sizes (float) per pair. Returns a
    list of ``(index long, weight float or None)`` taps.
    """
    if mode == "nearest":
        # F.interpolate(mode="nearest-exact"): the cell whose footprint holds the pixel centre.
        return [(torch.minimum(torch.floor((pix + 0.5) * cells / img), cells - 1).long(), None)]
    # bilinear, align_corners=False: source coordinate clamped into [0, cells - 1] (PyTorch
    # clamps negative sources to 0 and repeats the last cell past the end).
    src = ((pix + 0.5) * cells / img - 0.5).clamp_min(0)
    src = torch.minimum(src, cells - 1)
    i0 = torch.floor(src)
    lam = src - i0
    i1 = torch.minimum(i0 + 1, cells - 1)
    return [(i0.long(), 1 - lam), (i1.long(), lam)]


def _chunk_features(n_pts: int, counts: torch.Tensor,
                    flat_maps: torch.Tensor, map_offset: torch.Tensor, map_size: torch.Tensor,
                    img_size: torch.Tensor, ui: torch.Tensor, vi: torch.Tensor,
                    mode: str) -> torch.Tensor:
    """Sum over each point's valid views of the feature read at its pixel: (n_pts, D).

    The pairs must be ordered by point (``counts`` holds the views of each point). ``flat_maps`` is (sum h*w, D); ``map_offset`` (V,), ``map_size`` (V, 2) (h, w)
    and ``img_size`` (V, 2) (H, W) are per pair. One fused ``embedding_bag`` gathers and
    weights the taps, so no (pairs, D) intermediate is ever materialised.
    """
    h, w = map_size[:, 0], map_size[:, 1]
    rows = _lookup_weights(vi, img_size[:, 0], h, mode)
    cols = _lookup_weights(ui, img_size[:, 1], w, mode)
    wl = w.long()
    index = torch.stack([map_offset + ri * wl + ci for ri, _ in rows for ci, _ in cols], dim=1)
    weight = None
    if mode != "nearest":
        weight = torch.stack([rw * cw for _, rw in rows for _, cw in cols], dim=1).reshape(-1)
    taps = index.shape[1]
    offsets = torch.zeros(n_pts, dtype=torch.long, device=index.device)
    offsets[1:] = torch.cumsum(counts[:-1].long() * taps, dim=0)
    return F.embedding_bag(index.reshape(-1), flat_maps, offsets, mode="sum",
                           per_sample_weights=weight)


def _prepare_maps(maps: list, frame_ids: Sequence[int], frames: Sequence[Frame], mode: str,
                  device: torch.device):
    """Flatten the batch's feature maps to (sum h*w, D) float32 on ``device``."""
    views, sizes, offsets = [], [], []
    off = 0
    for fi in frame_ids:
        m = maps[fi]
        t = m.detach() if isinstance(m, torch.Tensor) else torch.as_tensor(np.asarray(m))
        t = t.to(device=device, dtype=torch.float32)
        # A sum is non-finite when any entry is (cheaper than an elementwise test); only a
        # sum that overflowed from huge finite values needs the exact test.
        if not bool(torch.isfinite(t.sum())) and not bool(torch.isfinite(t).all()):
            raise InputError(f"feature_maps[{fi}]: contains NaN/inf values")
        if mode == "bicubic":
            f = frames[fi]
            t = F.interpolate(t[None], size=(f.height, f.width), mode="bicubic",
                              align_corners=False)[0]
        d, h, w = t.shape
        # (h*w, D) view: free when the map is a permuted channels-last tensor (ViT tokens)
        views.append(t.reshape(d, h * w).T)
        sizes.append((h, w))
        offsets.append(off)
        off += h * w
    if len(views) == 1:
        flat = views[0].contiguous()
    else:
        flat = torch.empty((off, views[0].shape[1]), dtype=torch.float32, device=device)
        for v, o in zip(views, offsets):
            flat[o:o + v.shape[0]].copy_(v)
    return (flat, torch.as_tensor(sizes, dtype=torch.float32, device=device),
            torch.as_tensor(offsets, dtype=torch.long, device=device))


def project_features(xyz, frames: Sequence[Frame],
                     feature_maps: torch.Tensor | np.ndarray | Sequence | None, *,
                     border: int = 10, depth_ratio: float | None = 0.25,
                     mode: str = "bilinear", chunk_size: int = 65536, frame_batch: int = 8,
                     device=None) -> ProjectionResult:
    """Average per-frame feature maps over the views in which each point is visible.

    Parameters
    ----------
    xyz : array-like or Tensor of shape (n_points, 3), dtype float32
        Point coordinates in the world frame of the poses (metres).
    frames : list of Frame
        Posed frames; ``intrinsics`` at the image resolution, ``cam_to_world`` rigid, and
        optional ``depth`` (metres, any resolution; 0 or non-finite = no measurement).
    feature_maps : Tensor of shape (n_frames, D, h, w), list of (D, h, w) maps, or None
        One map per frame, in frame order; ``(h, w)`` may differ from the image size and
        between frames (e.g. ViT patch grids). Any float dtype; computed in float32.
        ``None`` computes only ``n_views`` and ``mask`` (``features`` is (n_points, 0)).
    border : int, default=10
        Pixels discarded at each image edge: 10 indoors (paper and authors' code), 5 for
        nuScenes.
    depth_ratio : float or None, default=0.25
        A view is kept only if ``|d(pixel) - z| <= depth_ratio * d(pixel)`` on frames with
        depth (paper and authors' code: 0.25). ``None`` disables the depth test. Frames
        without depth are never depth-tested.
    mode : {"bilinear", "nearest", "bicubic"}, default="bilinear"
        How a pixel reads a feature map of another size: ``"bilinear"``/``"nearest"`` look
        up the small map directly, equal to upsampling with ``F.interpolate`` (bilinear,
        ``align_corners=False`` / ``"nearest-exact"``) and reading the pixel;
        ``"bicubic"`` upsamples each map bicubically to the frame size first, as the
        authors do (``D*H*W`` floats per frame in memory; frames are then processed one at
        a time).
    chunk_size : int, default=65536
        Points projected at once; a step holds about ``chunk_size * (64 * frame_batch +
        4 * D)`` bytes (pairs' geometry plus the chunk's feature sums) besides the maps.
    frame_batch : int, default=8
        Frames projected at once.
    device : str or torch.device, optional
        Where to compute; defaults to the device of ``feature_maps`` (or of ``xyz``) when
        they are tensors, else the CPU. Maps on another device are moved one frame batch at
        a time.

    Returns
    -------
    ProjectionResult
        ``features`` (n_points, D) float32, ``n_views`` (n_points,) int32, ``mask``
        (n_points,) bool (True = seen at least once), as tensors on ``device``.

    Raises
    ------
    InputError
        On a wrong shape, NaN/inf coordinates or feature values, a feature map count that
        differs from the frame count, maps of different ``D``, or bad parameters.

    Examples
    --------
    >>> import numpy as np, torch
    >>> from logosp.data import Frame
    >>> k = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    >>> frame = Frame(np.zeros((48, 64, 3), np.uint8), k, np.eye(4))
    >>> xyz = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0]], np.float32)
    >>> res = project_features(xyz, [frame], torch.ones(1, 4, 6, 8))
    >>> res.features.shape, res.n_views.tolist(), res.mask.tolist()
    (torch.Size([2, 4]), [1, 0], [True, False])
    """
    frames = _check_frames(frames)
    _check_common(border, depth_ratio, chunk_size, frame_batch, mode)
    dev = _resolve_device(device, feature_maps, xyz)
    pts = _check_xyz(xyz, dev)
    maps, dim = (None, 0) if feature_maps is None else _check_feature_maps(feature_maps, len(frames))
    n = pts.shape[0]
    out = torch.zeros((n, dim), dtype=torch.float32, device=dev)
    counts = torch.zeros(n, dtype=torch.int32, device=dev)
    step = 1 if (mode == "bicubic" and maps is not None) else int(frame_batch)
    for b0 in range(0, len(frames), step):
        ids = list(range(b0, min(b0 + step, len(frames))))
        fb = _frame_batch([frames[i] for i in ids], dev, depth_ratio is not None)
        if maps is not None:
            flat, msize, moff = _prepare_maps(maps, ids, frames, mode, dev)
        for p0 in range(0, n, int(chunk_size)):
            chunk = pts[p0:p0 + int(chunk_size)]
            _, ui, vi, valid = _project(chunk, fb, border, depth_ratio)
            views = valid.sum(dim=0, dtype=torch.int32)
            counts[p0:p0 + chunk.shape[0]] += views
            if maps is None or not bool(views.any()):
                continue
            # pairs ordered by point, as the bags of embedding_bag must be
            pidx, bidx = valid.T.nonzero(as_tuple=True)
            out[p0:p0 + chunk.shape[0]] += _chunk_features(
                chunk.shape[0], views, flat, moff[bidx], msize[bidx], fb.size[bidx],
                ui[bidx, pidx], vi[bidx, pidx], "nearest" if mode == "bicubic" else mode)
    mask = counts > 0
    if dim:
        out[mask] /= counts[mask, None].to(torch.float32)
    return ProjectionResult(features=out, n_views=counts, mask=mask)


def project_colors(xyz, frames: Sequence[Frame], *, border: int = 10,
                   depth_ratio: float | None = 0.25, mode: str = "nearest",
                   chunk_size: int = 65536, frame_batch: int = 8,
                   device=None) -> ProjectionResult:
    """Average the frames' own RGB pixels over each point's kept views.

    The feature map of each frame is its image, so this checks calibration and visibility
    against the point colours: a well-calibrated scene gives colours close to the points'.

    Parameters
    ----------
    xyz, frames, border, depth_ratio, chunk_size, frame_batch, device
        As in :func:`project_features`.
    mode : {"nearest", "bilinear", "bicubic"}, default="nearest"
        ``"nearest"`` reads the rounded pixel exactly.

    Returns
    -------
    ProjectionResult
        ``features`` (n_points, 3) float32 mean RGB in [0, 255].
    """
    frames = _check_frames(frames)
    dev = _resolve_device(device, xyz)     # the maps made here live on the CPU: follow xyz
    maps = [torch.from_numpy(np.ascontiguousarray(f.image.transpose(2, 0, 1))) for f in frames]
    return project_features(xyz, frames, maps, border=border, depth_ratio=depth_ratio,
                            mode=mode, chunk_size=chunk_size, frame_batch=frame_batch,
                            device=dev)


def visibility(xyz, frame: Frame, *, border: int = 10, depth_ratio: float | None = 0.25,
               device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Project points into one frame and tell which of them it sees.

    Parameters
    ----------
    xyz : array-like or Tensor of shape (n_points, 3), dtype float32
        World coordinates.
    frame : Frame
        The posed frame.
    border, depth_ratio, device
        As in :func:`project_features`.

    Returns
    -------
    uv : Tensor of shape (n_points, 2), dtype float32
        Continuous pixel coordinates ``(u, v)`` = (column, row), pixel centres at integers;
        NaN for points behind the camera. Features and depth are read at ``round(uv)``.
    valid : Tensor of shape (n_points,), dtype bool
        In front of the camera, inside the image minus ``border``, and passing the depth
        test when the frame has depth and ``depth_ratio`` is not None.
    """
    if not isinstance(frame, Frame):
        raise InputError(f"frame: expected a logosp.data.Frame, got {type(frame).__name__}")
    _check_common(border, depth_ratio, 1, 1, "nearest")
    dev = _resolve_device(device, xyz)
    pts = _check_xyz(xyz, dev)
    fb = _frame_batch([frame], dev, depth_ratio is not None)
    uv, _, _, valid = _project(pts, fb, border, depth_ratio)
    return uv[0], valid[0]
