"""Pixel encoders: images (and optionally depth) in, dense feature maps out.

Every encoder follows one protocol, :class:`PixelEncoder`: ``encode(images, depths=None,
intrinsics=None) -> Tensor (B, D, h, w)`` plus the attributes ``dim`` (D), ``name`` and
``stride`` (pixels per output cell). The maps feed
:func:`logosp.features.projection.project_features`, which reads a map of any ``(h, w)``
with ``F.interpolate(align_corners=False)`` geometry, so encoders must lay their cells out
the same way: cell ``j`` of ``w`` covers pixels ``[j * W / w, (j + 1) * W / w)``.

:class:`HandcraftedEncoder` is a weight-free stand-in that needs no download: fixed
multi-scale colour, texture and depth-geometry descriptors. It is **not** DINOv2 and carries
no learned semantics; it exists so the pipeline runs end to end offline.
"""

from __future__ import annotations

import abc
import numbers
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from logosp.exceptions import InputError

__all__ = ["HandcraftedEncoder", "PixelEncoder", "to_image_tensor"]


def to_image_tensor(images, device=None) -> torch.Tensor:
    """Bring a batch of images to a float32 tensor of shape (B, 3, H, W) in [0, 1].

    Parameters
    ----------
    images : ndarray or Tensor
        Either uint8 of shape (B, H, W, 3) (numpy or torch; channels last, as
        :class:`logosp.data.Frame` stores them), or a float tensor of shape (B, 3, H, W)
        with values in [0, 1] (channels first, as torch models take them).
    device : str or torch.device, optional
        Target device; defaults to the input tensor's device (CPU for numpy).

    Raises
    ------
    InputError
        On any other layout, dtype, an empty batch, or floats outside [0, 1].
    """
    if isinstance(images, np.ndarray):
        if images.dtype != np.uint8:
            raise InputError(f"images: numpy images must be uint8 of shape (B, H, W, 3), got "
                             f"dtype {images.dtype}; pass (img * 255).round().astype(np.uint8) "
                             "or a float tensor of shape (B, 3, H, W) in [0, 1]")
        t = torch.from_numpy(np.ascontiguousarray(images))
    elif isinstance(images, torch.Tensor):
        t = images.detach()
    else:
        raise InputError(f"images: expected an ndarray or a tensor, got {type(images).__name__}")
    dev = torch.device(device) if device is not None else t.device
    if t.dtype == torch.uint8:
        if t.ndim != 4 or t.shape[-1] != 3:
            hint = "; add a batch axis with images[None]" if t.ndim == 3 else ""
            raise InputError(f"images: uint8 images must have shape (B, H, W, 3), got "
                             f"{tuple(t.shape)}{hint}")
        t = t.to(dev).permute(0, 3, 1, 2).to(torch.float32) / 255.0
    elif t.is_floating_point():
        if t.ndim != 4 or t.shape[1] != 3:
            hint = "; add a batch axis with images[None]" if t.ndim == 3 else ""
            raise InputError(f"images: float images must have shape (B, 3, H, W), got "
                             f"{tuple(t.shape)}{hint}")
        t = t.to(device=dev, dtype=torch.float32)
        if t.numel() and not bool(torch.isfinite(t).all()):
            raise InputError("images: float images contain NaN/inf values")
        if t.numel() and (float(t.min()) < -1e-6 or float(t.max()) > 1 + 1e-6):
            raise InputError(f"images: float images must lie in [0, 1], got range "
                             f"[{float(t.min()):.3g}, {float(t.max()):.3g}]; divide 0-255 "
                             "values by 255")
    else:
        raise InputError(f"images: expected uint8 (B, H, W, 3) or float (B, 3, H, W), got "
                         f"dtype {t.dtype}")
    if t.shape[0] == 0 or t.shape[2] == 0 or t.shape[3] == 0:
        raise InputError(f"images: empty batch or image, shape {tuple(t.shape)}")
    return t.contiguous()


class PixelEncoder(abc.ABC):
    """The protocol every pixel encoder implements.

    Attributes
    ----------
    name : str
        Identifier stored with the features (e.g. in the store's asset meta).
    dim : int
        Feature dimension D of the output maps.
    stride : int
        Image pixels per output cell along each axis (a ViT's patch size).
    """

    name: str
    dim: int
    stride: int

    @abc.abstractmethod
    def encode(self, images, depths=None, intrinsics=None) -> torch.Tensor:
        """Encode a batch of images.

        Parameters
        ----------
        images : ndarray or Tensor
            uint8 (B, H, W, 3) or float (B, 3, H, W) in [0, 1]; see :func:`to_image_tensor`.
        depths : ndarray or Tensor of shape (B, H_d, W_d), or list of (H_d, W_d) | None, optional
            Depth in metres, 0 or non-finite = no measurement; encoders may ignore it.
        intrinsics : ndarray of shape (3, 3) or (B, 3, 3), optional
            Camera matrices at the image resolution.

        Returns
        -------
        Tensor of shape (B, dim, h, w), dtype float32
            With ``(h, w) == self.output_size(H, W)``.
        """

    def output_size(self, height: int, width: int) -> tuple[int, int]:
        """Spatial size ``(h, w)`` of the map for an ``height x width`` image."""
        return max(1, int(height) // self.stride), max(1, int(width) // self.stride)


# --------------------------------------------------------------------------------------
# the handcrafted encoder
# --------------------------------------------------------------------------------------

_SOBEL = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8.0
_RGB_TO_XYZ = torch.tensor([[0.4124564, 0.3575761, 0.1804375],
                            [0.2126729, 0.7151522, 0.0721750],
                            [0.0193339, 0.1191920, 0.9503041]])
_D65 = torch.tensor([0.95047, 1.0, 1.08883])
# Channels per scale: colour 3 + luminance std 1 + gradient magnitude (fine, coarse) 2 +
# orientation (fine, coarse) 4 = 10 image channels; depth: normal 3 + relative depth std 1.
_IMAGE_CHANNELS = 10
_DEPTH_CHANNELS = 4


def _rgb_to_lab(x: torch.Tensor) -> torch.Tensor:
    """sRGB in [0, 1] (B, 3, H, W) to CIE Lab (D65): L in [0, 100], a, b in about ±100."""
    lin = torch.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    xyz = torch.einsum("ij,bjhw->bihw", _RGB_TO_XYZ.to(x.device), lin)
    xyz = xyz / _D65.to(x.device)[None, :, None, None]
    eps = (6.0 / 29.0) ** 3
    f = torch.where(xyz > eps, xyz.clamp_min(eps) ** (1.0 / 3.0),
                    xyz / (3 * (6.0 / 29.0) ** 2) + 4.0 / 29.0)
    lum = 116.0 * f[:, 1] - 16.0
    a = 500.0 * (f[:, 0] - f[:, 1])
    b = 200.0 * (f[:, 1] - f[:, 2])
    return torch.stack([lum, a, b], dim=1)


def _sobel(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Horizontal and vertical derivatives of a (B, 1, H, W) map (replicate padding)."""
    k = _SOBEL.to(x.device)
    xp = F.pad(x, (1, 1, 1, 1), mode="replicate")
    gx = F.conv2d(xp, k[None, None])
    gy = F.conv2d(xp, k.T.contiguous()[None, None])
    return gx, gy


def _ssqrt(x: torch.Tensor) -> torch.Tensor:
    """Signed square root: compresses the heavy tail of gradient energies."""
    return torch.sign(x) * x.abs().sqrt()


def _box(x: torch.Tensor, k: int) -> torch.Tensor:
    if k == 1:
        return x
    return F.avg_pool2d(x, kernel_size=k, stride=1, padding=k // 2, count_include_pad=False)


class HandcraftedEncoder(PixelEncoder):
    """Weight-free multi-scale colour, texture and depth-geometry descriptors.

    This is **not DINOv2** and has no learned semantics: it describes what a patch looks
    like (colour, texture, local surface shape), not what it is. It lets the pipeline run
    offline without model weights.

    Per output cell (one cell per ``stride x stride`` pixels, laid out with
    ``align_corners=False`` geometry) it computes, at each window width in ``scales``
    (in cells, box averages centred on the cell):

    * colour: mean CIE Lab (L/100 - 0.5, a/100, b/100);
    * texture: standard deviation of L/100, mean Sobel gradient magnitude at full and half
      resolution, and the orientation of the local structure tensor
      ``(gxx - gyy, 2 gxy)`` at both resolutions (signed square roots);
    * depth geometry, when ``depths`` are given: the mean unit surface normal in the camera
      frame (from the depth back-projected with the intrinsics, central differences,
      oriented toward the camera) and the local depth standard deviation relative to the
      mean depth. Without depth these channels are zero. (Height above the floor would
      need the pose, which encoders do not see.)

    The ``len(scales) * 14`` descriptor channels are weighted per block and mapped to
    ``dim`` by a fixed random matrix with orthonormal columns drawn from ``random_state``
    (a distance-preserving embedding when ``dim`` >= the descriptor count).

    Parameters
    ----------
    dim : int, default=384
        Output feature dimension (384 matches DINOv2 ViT-S/14).
    stride : int, default=4
        Pixels per output cell along each axis.
    scales : tuple of int, default=(1, 3, 7)
        Odd window widths, in cells, of the multi-scale box averages.
    block_weights : tuple of 3 floats, default=(1.0, 1.0, 1.0)
        Multipliers of the colour, texture and depth blocks.
    random_state : int, default=0
        Seed of the fixed projection matrix.
    device : str or torch.device, optional
        Compute device; defaults to that of the input.

    Examples
    --------
    >>> import numpy as np
    >>> enc = HandcraftedEncoder(dim=64, stride=4)
    >>> enc.encode(np.zeros((2, 48, 64, 3), np.uint8)).shape
    torch.Size([2, 64, 12, 16])
    """

    def __init__(self, dim: int = 384, stride: int = 4, *, scales: Sequence[int] = (1, 3, 7),
                 block_weights: Sequence[float] = (1.0, 1.0, 1.0), random_state: int = 0,
                 device=None):
        for pname, val in (("dim", dim), ("stride", stride)):
            if isinstance(val, bool) or not isinstance(val, numbers.Integral) or val < 1:
                raise InputError(f"{pname}: HandcraftedEncoder needs a positive int, got {val!r}")
        scales = tuple(scales)
        if not scales or any(isinstance(s, bool) or not isinstance(s, numbers.Integral)
                             or s < 1 or s % 2 == 0 for s in scales):
            raise InputError(f"scales: HandcraftedEncoder needs a non-empty tuple of odd "
                             f"positive ints (window widths in cells), got {scales!r}")
        block_weights = tuple(float(w) for w in block_weights)
        if len(block_weights) != 3 or any(not np.isfinite(w) or w < 0 for w in block_weights):
            raise InputError(f"block_weights: HandcraftedEncoder needs 3 non-negative floats "
                             f"(colour, texture, depth), got {block_weights!r}")
        if isinstance(random_state, bool) or not isinstance(random_state, numbers.Integral):
            raise InputError(f"random_state: HandcraftedEncoder needs an int seed (the "
                             f"projection must be reproducible), got {random_state!r}")
        self.dim = int(dim)
        self.stride = int(stride)
        self.scales = tuple(int(s) for s in scales)
        self.block_weights = block_weights
        self.random_state = int(random_state)
        self.device = None if device is None else torch.device(device)
        self.name = f"handcrafted-d{self.dim}-s{self.stride}"
        n_desc = len(self.scales) * (_IMAGE_CHANNELS + _DEPTH_CHANNELS)
        self.n_descriptors = n_desc
        rng = np.random.default_rng(self.random_state)
        big, small = max(self.dim, n_desc), min(self.dim, n_desc)
        q, r = np.linalg.qr(rng.standard_normal((big, small)))
        q = q * np.sign(np.diag(r))[None, :]       # unique QR: deterministic signs
        proj = q if self.dim >= n_desc else q.T    # (dim, n_desc)
        self._proj = torch.from_numpy(np.ascontiguousarray(proj, dtype=np.float32))
        self._proj_cache: dict = {}

    def __repr__(self) -> str:
        return (f"HandcraftedEncoder(dim={self.dim}, stride={self.stride}, scales={self.scales}, "
                f"block_weights={self.block_weights}, random_state={self.random_state})")

    # -- descriptors ---------------------------------------------------------------------

    def _image_descriptors(self, x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
        lab = _rgb_to_lab(x) / 100.0
        lum = lab[:, :1]
        gx, gy = _sobel(lum)
        coarse = F.avg_pool2d(lum, 2, ceil_mode=True) if min(lum.shape[-2:]) >= 2 else lum
        cgx, cgy = _sobel(coarse)
        pool = lambda t: F.adaptive_avg_pool2d(t, hw)
        fine = pool(torch.cat([lab, lum * lum, (gx * gx + gy * gy).sqrt(),
                               gx * gx - gy * gy, 2 * gx * gy], dim=1))
        crs = pool(torch.cat([(cgx * cgx + cgy * cgy).sqrt(), cgx * cgx - cgy * cgy,
                              2 * cgx * cgy], dim=1))
        base = torch.cat([fine, crs], dim=1)   # L a b L² |g| o1 o2 |g|c o1c o2c
        wc, wt = self.block_weights[0], self.block_weights[1]
        out = []
        for k in self.scales:
            m = _box(base, k)
            col = torch.cat([m[:, :1] - 0.5, m[:, 1:3]], dim=1)
            std = (m[:, 3:4] - m[:, :1] ** 2).clamp_min(0).sqrt()
            # Fixed gains and offsets bring each texture channel to roughly the spread of
            # the colour channels (~0.05-0.25) and near zero mean on indoor images (measured
            # once on the ScanNet and Redwood samples). Fixed, not fitted, so a frame's
            # encoding never depends on the rest of the batch.
            tex = torch.cat([2.0 * std - 0.1, 2.0 * _ssqrt(m[:, 4:5]) - 0.3,
                             2.0 * _ssqrt(m[:, 7:8]) - 0.3,
                             3.0 * _ssqrt(m[:, 5:7]), 3.0 * _ssqrt(m[:, 8:10])], dim=1)
            out += [wc * col, wt * tex]
        return torch.cat(out, dim=1)

    def _depth_descriptors(self, depth: torch.Tensor, kmat: torch.Tensor,
                           img_hw: tuple[int, int], hw: tuple[int, int]) -> torch.Tensor:
        """depth (B, Hd, Wd) metres; kmat (B, 3, 3) at image resolution."""
        _, hd, wd = depth.shape
        img_h, img_w = img_hw
        valid = (torch.isfinite(depth) & (depth > 0)).to(depth.dtype)
        z = torch.where(valid > 0, depth, torch.zeros_like(depth))
        sx, sy = wd / img_w, hd / img_h
        fx = kmat[:, 0, 0] * sx
        fy = kmat[:, 1, 1] * sy
        cx = (kmat[:, 0, 2] + 0.5) * sx - 0.5
        cy = (kmat[:, 1, 2] + 0.5) * sy - 0.5
        us = torch.arange(wd, device=depth.device, dtype=depth.dtype)
        vs = torch.arange(hd, device=depth.device, dtype=depth.dtype)
        px = (us[None, None, :] - cx[:, None, None]) / fx[:, None, None] * z
        py = (vs[None, :, None] - cy[:, None, None]) / fy[:, None, None] * z
        pts = torch.stack([px, py, z], dim=1)                       # (B, 3, Hd, Wd)
        pp = F.pad(pts, (1, 1, 1, 1), mode="replicate")
        vp = F.pad(valid[:, None], (1, 1, 1, 1), mode="replicate")
        du = pp[:, :, 1:-1, 2:] - pp[:, :, 1:-1, :-2]
        dv = pp[:, :, 2:, 1:-1] - pp[:, :, :-2, 1:-1]
        nrm = torch.cross(du, dv, dim=1)
        norm = nrm.norm(dim=1, keepdim=True)
        nrm = nrm / norm.clamp_min(1e-12)
        # Orient toward the camera (a normal facing away is the same surface seen from in front).
        flip = (nrm * pts).sum(dim=1, keepdim=True) > 0
        nrm = torch.where(flip, -nrm, nrm)
        nvalid = (valid[:, None] * vp[:, :, 1:-1, 2:] * vp[:, :, 1:-1, :-2]
                  * vp[:, :, 2:, 1:-1] * vp[:, :, :-2, 1:-1] * (norm > 1e-12))
        pool = lambda t: F.adaptive_avg_pool2d(t, hw)
        vz = valid[:, None]
        cells = pool(torch.cat([nrm * nvalid, nvalid, z[:, None], z[:, None] ** 2, vz], dim=1))
        wd_ = self.block_weights[2]
        out = []
        for k in self.scales:
            nm = _box(cells[:, :3], k)
            nw = _box(cells[:, 3:4], k)
            nmean = torch.where(nw > 1e-6, nm / nw.clamp_min(1e-6), torch.zeros_like(nm))
            zw = _box(cells[:, 6:7], k)
            ez = torch.where(zw > 1e-6, _box(cells[:, 4:5], k) / zw.clamp_min(1e-6),
                             torch.zeros_like(zw))
            ez2 = torch.where(zw > 1e-6, _box(cells[:, 5:6], k) / zw.clamp_min(1e-6),
                              torch.zeros_like(zw))
            rel_std = (ez2 - ez ** 2).clamp_min(0).sqrt() / ez.clamp_min(1e-6)
            out += [wd_ * nmean, wd_ * 4.0 * _ssqrt(rel_std)]
        return torch.cat(out, dim=1)

    # -- public ---------------------------------------------------------------------------

    def encode(self, images, depths=None, intrinsics=None) -> torch.Tensor:
        """Encode a batch of images (and depths) into (B, dim, H // stride, W // stride).

        Parameters
        ----------
        images : ndarray or Tensor
            uint8 (B, H, W, 3) or float (B, 3, H, W) in [0, 1].
        depths : ndarray or Tensor of shape (B, H_d, W_d), or list of (H_d, W_d) | None, optional
            Depth in metres at any resolution; 0 or non-finite = no measurement.
        intrinsics : ndarray of shape (3, 3) or (B, 3, 3), optional
            Camera matrices at the image resolution, used to back-project depth into
            normals. Without them a nominal camera (focal = image width, centred principal
            point) is assumed.

        Returns
        -------
        Tensor of shape (B, dim, H // stride, W // stride), dtype float32
        """
        x = to_image_tensor(images, self.device)
        b, _, h_img, w_img = x.shape
        if h_img < self.stride or w_img < self.stride:
            raise InputError(f"images: {h_img}x{w_img} is smaller than the encoder's stride "
                             f"{self.stride}")
        hw = self.output_size(h_img, w_img)
        dev = x.device
        desc_img = self._image_descriptors(x, hw)
        n_depth = len(self.scales) * _DEPTH_CHANNELS
        desc_depth = torch.zeros((b, n_depth) + hw, dtype=torch.float32, device=dev)
        if depths is not None:
            kmat = self._check_intrinsics(intrinsics, b, h_img, w_img, dev)
            for idx, d in self._check_depths(depths, b, dev):
                desc_depth[idx] = self._depth_descriptors(d, kmat[idx], (h_img, w_img), hw)
        elif intrinsics is not None:
            self._check_intrinsics(intrinsics, b, h_img, w_img, dev)
        desc = torch.cat([desc_img, desc_depth], dim=1)
        proj = self._proj_cache.get(dev)
        if proj is None:
            proj = self._proj_cache[dev] = self._proj.to(dev)
        return torch.einsum("dc,bchw->bdhw", proj, desc).contiguous()

    @staticmethod
    def _check_intrinsics(intrinsics, b, h, w, dev) -> torch.Tensor:
        if intrinsics is None:
            k = np.array([[w, 0.0, (w - 1) / 2.0], [0.0, w, (h - 1) / 2.0], [0, 0, 1]])
            k = np.broadcast_to(k, (b, 3, 3))
        else:
            k = np.asarray(intrinsics.detach().cpu() if isinstance(intrinsics, torch.Tensor)
                           else intrinsics, dtype=np.float64)
            if k.shape[-2:] == (4, 4):
                k = k[..., :3, :3]
            if k.shape == (3, 3):
                k = np.broadcast_to(k, (b, 3, 3))
            if k.shape != (b, 3, 3):
                raise InputError(f"intrinsics: expected shape (3, 3) or ({b}, 3, 3), got "
                                 f"{np.shape(intrinsics)}")
            if not np.all(np.isfinite(k)) or np.any(k[:, 0, 0] <= 0) or np.any(k[:, 1, 1] <= 0):
                raise InputError("intrinsics: need finite camera matrices with positive focal "
                                 "lengths")
        return torch.as_tensor(np.array(k, dtype=np.float32), device=dev)

    @staticmethod
    def _check_depths(depths, b, dev):
        """Yield (batch index or slice, (n, Hd, Wd) float32 tensor) groups."""
        if isinstance(depths, (np.ndarray, torch.Tensor)):
            if depths.ndim != 3 or depths.shape[0] != b:
                raise InputError(f"depths: expected shape ({b}, H_d, W_d) for {b} images, got "
                                 f"{tuple(depths.shape)}")
            t = depths.detach() if isinstance(depths, torch.Tensor) else torch.as_tensor(
                np.asarray(depths, dtype=np.float32))
            if min(t.shape) == 0:
                raise InputError(f"depths: empty depth maps, shape {tuple(t.shape)}")
            yield slice(None), t.to(device=dev, dtype=torch.float32)
            return
        try:
            items = list(depths)
        except TypeError:
            raise InputError(f"depths: expected an array (B, H_d, W_d) or a list, got "
                             f"{type(depths).__name__}") from None
        if len(items) != b:
            raise InputError(f"depths: {len(items)} depth maps for {b} images")
        for i, d in enumerate(items):
            if d is None:
                continue
            t = d.detach() if isinstance(d, torch.Tensor) else torch.as_tensor(
                np.asarray(d, dtype=np.float32))
            if t.ndim != 2 or min(t.shape) == 0:
                raise InputError(f"depths[{i}]: expected shape (H_d, W_d), got {tuple(t.shape)}")
            yield slice(i, i + 1), t[None].to(device=dev, dtype=torch.float32)
