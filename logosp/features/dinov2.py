"""DINOv2 vision transformers in plain torch, their pre-processing and checkpoint loaders.

The network follows facebookresearch/dinov2 (``DinoVisionTransformer``): a 14x14 patch
embedding, a CLS token, a learned position embedding for a 37x37 grid (518 px) that is
resampled bicubically to the input grid, optional register tokens, pre-norm blocks with
LayerScale, and a final LayerNorm. Its parameter names *are* the official ones, so an
official ``dinov2_vits14_pretrain.pth`` loads without renaming; Hugging Face checkpoints
(``facebook/dinov2-small`` layout) are mapped key by key.

Nothing here downloads anything: weights come from a local file, a Hugging Face folder, or
the torch hub cache (``$TORCH_HOME/hub/checkpoints``) where ``torch.hub`` keeps them.

Position-embedding resampling is the one place the ecosystems differ numerically:

======================  ===================================  ============================
source                  call                                 ``interpolation`` name
======================  ===================================  ============================
official, no registers  ``scale_factor=(h + 0.1) / 37``      ``"offset"`` (what LogoSP's
                        bicubic, no antialias                authors ran, via torch hub)
official ``_reg4``      ``size=(h, w)``, bicubic, antialias  ``"antialias"``
HF ``Dinov2Model``      ``size=(h, w)``, bicubic             ``"size"``
HF with registers       ``size=(h, w)``, bicubic, antialias  ``"antialias"``
======================  ===================================  ============================

Each loader reproduces the code its checkpoint came with unless ``interpolation`` is given.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from logosp.exceptions import CorruptFileError, InputError, LogospError
from logosp.features.encoders import PixelEncoder, to_image_tensor
from logosp.utils.hashing import file_sha256

__all__ = [
    "ARCHS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "DINOv2Encoder",
    "DINOv2ViT",
    "ViTConfig",
    "WeightsNotFoundError",
    "hub_checkpoint_path",
    "load_dinov2",
    "official_state_dict",
    "preprocess",
]

#: ImageNet statistics DINOv2 was trained with (``transforms.Normalize``).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

_INTERPOLATIONS = {
    # name: (offset, antialias)
    "offset": (0.1, False),
    "antialias": (0.0, True),
    "size": (0.0, False),
}


class WeightsNotFoundError(LogospError, FileNotFoundError):
    """No checkpoint file where one was looked for; the message says where to put it."""


@dataclass(frozen=True)
class ViTConfig:
    """Shape of a DINOv2 vision transformer.

    Parameters
    ----------
    embed_dim : int
        Token width D (ViT-S 384, B 768, L 1024, g 1536).
    depth : int
        Number of transformer blocks.
    num_heads : int
        Attention heads; ``embed_dim`` must be divisible by it.
    patch_size : int, default=14
    img_size : int, default=518
        Training resolution; the position embedding covers ``img_size // patch_size``
        patches per side (37 for the released models).
    mlp_ratio : float, default=4.0
        Hidden width of the feed-forward layer relative to D.
    ffn : {"mlp", "swiglu"}, default="mlp"
        ``"swiglu"`` (ViT-g) uses a fused SwiGLU whose hidden width is two thirds of
        ``mlp_ratio * D`` rounded up to a multiple of 8.
    num_register_tokens : int, default=0
        Extra learned tokens placed after CLS (4 in the ``_reg4`` models).
    layerscale : bool, default=True
        Per-channel scales ``ls1``/``ls2`` on both residual branches.
    qkv_bias : bool, default=True
    norm_eps : float, default=1e-6
    interpolation : {"offset", "antialias", "size"}, default="offset"
        How the position embedding is resampled to the input grid (module docstring).
    name : str, default=""
        Architecture name, e.g. ``"vits14"``.
    """

    embed_dim: int
    depth: int
    num_heads: int
    patch_size: int = 14
    img_size: int = 518
    mlp_ratio: float = 4.0
    ffn: str = "mlp"
    num_register_tokens: int = 0
    layerscale: bool = True
    qkv_bias: bool = True
    norm_eps: float = 1e-6
    interpolation: str = "offset"
    name: str = ""

    def __post_init__(self):
        for field in ("embed_dim", "depth", "num_heads", "patch_size", "img_size"):
            v = getattr(self, field)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise InputError(f"ViTConfig.{field}: expected a positive int, got {v!r}")
        if self.embed_dim % self.num_heads:
            raise InputError(f"ViTConfig: embed_dim={self.embed_dim} is not divisible by "
                             f"num_heads={self.num_heads}")
        if self.ffn not in ("mlp", "swiglu"):
            raise InputError(f"ViTConfig.ffn: expected 'mlp' or 'swiglu', got {self.ffn!r}")
        if self.interpolation not in _INTERPOLATIONS:
            raise InputError(f"ViTConfig.interpolation: expected one of "
                             f"{sorted(_INTERPOLATIONS)}, got {self.interpolation!r}")
        if self.num_register_tokens < 0:
            raise InputError(f"ViTConfig.num_register_tokens: must be >= 0, got "
                             f"{self.num_register_tokens}")

    @property
    def grid(self) -> int:
        """Patches per side covered by the learned position embedding."""
        return self.img_size // self.patch_size

    @property
    def ffn_hidden(self) -> int:
        hidden = int(self.embed_dim * self.mlp_ratio)
        if self.ffn == "swiglu":
            hidden = (int(hidden * 2 / 3) + 7) // 8 * 8
        return hidden


def _arch_table() -> dict:
    base = {
        "vits14": {"embed_dim": 384, "depth": 12, "num_heads": 6},
        "vitb14": {"embed_dim": 768, "depth": 12, "num_heads": 12},
        "vitl14": {"embed_dim": 1024, "depth": 24, "num_heads": 16},
        "vitg14": {"embed_dim": 1536, "depth": 40, "num_heads": 24, "ffn": "swiglu"},
    }
    table = {}
    for name, kw in base.items():
        table[name] = ViTConfig(**kw, name=name)
        # The register models were released with antialiased, offset-free resampling.
        table[f"{name}_reg4"] = ViTConfig(**kw, num_register_tokens=4,
                                          interpolation="antialias", name=f"{name}_reg4")
    return table


#: The released DINOv2 architectures by name (``"vits14"`` ... ``"vitg14_reg4"``).
ARCHS = _arch_table()


def _resolve_arch(arch) -> ViTConfig:
    if isinstance(arch, ViTConfig):
        return arch
    if isinstance(arch, str):
        key = arch.lower().removeprefix("dinov2_")
        if key.endswith("_reg"):
            key += "4"
        if key in ARCHS:
            return ARCHS[key]
    raise InputError(f"arch: expected one of {sorted(ARCHS)} or a ViTConfig, got {arch!r}")


# ----------------------------------------------------------------------------- modules
class _PatchEmbed(nn.Module):
    def __init__(self, cfg: ViTConfig):
        super().__init__()
        self.proj = nn.Conv2d(3, cfg.embed_dim, cfg.patch_size, stride=cfg.patch_size)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)  # (B, h*w, D), row-major patches


class _Attention(nn.Module):
    def __init__(self, cfg: ViTConfig):
        super().__init__()
        self.num_heads = cfg.num_heads
        self.qkv = nn.Linear(cfg.embed_dim, 3 * cfg.embed_dim, bias=cfg.qkv_bias)
        self.proj = nn.Linear(cfg.embed_dim, cfg.embed_dim)

    def forward(self, x):
        b, n, d = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads).unbind(2)
        out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2),
                                             v.transpose(1, 2))
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class _Mlp(nn.Module):
    def __init__(self, cfg: ViTConfig):
        super().__init__()
        self.fc1 = nn.Linear(cfg.embed_dim, cfg.ffn_hidden)
        self.fc2 = nn.Linear(cfg.ffn_hidden, cfg.embed_dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class _SwiGLU(nn.Module):
    def __init__(self, cfg: ViTConfig):
        super().__init__()
        self.w12 = nn.Linear(cfg.embed_dim, 2 * cfg.ffn_hidden)
        self.w3 = nn.Linear(cfg.ffn_hidden, cfg.embed_dim)

    def forward(self, x):
        x1, x2 = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(x1) * x2)


class _LayerScale(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        # The released models were built with init_values=1.0.
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * self.gamma


class _Block(nn.Module):
    def __init__(self, cfg: ViTConfig):
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.embed_dim, eps=cfg.norm_eps)
        self.attn = _Attention(cfg)
        self.ls1 = _LayerScale(cfg.embed_dim) if cfg.layerscale else nn.Identity()
        self.norm2 = nn.LayerNorm(cfg.embed_dim, eps=cfg.norm_eps)
        self.mlp = _SwiGLU(cfg) if cfg.ffn == "swiglu" else _Mlp(cfg)
        self.ls2 = _LayerScale(cfg.embed_dim) if cfg.layerscale else nn.Identity()

    def forward(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DINOv2ViT(nn.Module):
    """A DINOv2 vision transformer returning its last block's patch tokens as a map.

    Parameters
    ----------
    config : ViTConfig or str, default="vits14"
        Architecture (see :data:`ARCHS`). Parameters are randomly initialised; load
        weights with :func:`load_dinov2`.

    Attributes
    ----------
    config : ViTConfig
    embed_dim : int
    patch_size : int
    source : dict
        Where the weights came from (``path``, ``format``, ``sha256``); empty for a
        randomly initialised model.

    Examples
    --------
    >>> import torch
    >>> cfg = ViTConfig(embed_dim=32, depth=1, num_heads=2, img_size=56)
    >>> net = DINOv2ViT(cfg).eval()
    >>> tuple(net(torch.zeros(1, 3, 28, 42)).shape)
    (1, 32, 2, 3)
    """

    def __init__(self, config: ViTConfig | str = "vits14"):
        super().__init__()
        cfg = _resolve_arch(config)
        self.config = cfg
        self.embed_dim = cfg.embed_dim
        self.patch_size = cfg.patch_size
        self.source: dict = {}
        self.patch_embed = _PatchEmbed(cfg)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, cfg.grid ** 2 + 1, cfg.embed_dim))
        self.register_tokens = (nn.Parameter(torch.zeros(1, cfg.num_register_tokens,
                                                         cfg.embed_dim))
                                if cfg.num_register_tokens else None)
        # Unused at inference; kept so that official checkpoints load strictly.
        self.mask_token = nn.Parameter(torch.zeros(1, cfg.embed_dim))
        self.blocks = nn.ModuleList([_Block(cfg) for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(cfg.embed_dim, eps=cfg.norm_eps)
        self._init_random()

    def _init_random(self):
        # Same scheme as the official init, so a random model has sane activations.
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.register_tokens is not None:
            nn.init.normal_(self.register_tokens, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def interpolate_pos_encoding(self, h: int, w: int) -> torch.Tensor:
        """Position embedding (1, 1 + h*w, D) for an ``h`` x ``w`` patch grid.

        The learned grid is resampled bicubically in float32, with the call of the code the
        weights came from (``config.interpolation``); at the training grid it is returned
        as is.
        """
        m = self.config.grid
        if h == m and w == m:
            return self.pos_embed
        pos = self.pos_embed.float()
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
        grid = patch_pos.reshape(1, m, m, -1).permute(0, 3, 1, 2)
        offset, antialias = _INTERPOLATIONS[self.config.interpolation]
        if offset:
            # The historical DINO kludge: a scale factor slightly above h/m so that floating
            # point never rounds the output size down; the kernel then samples with exactly
            # this scale, which is why it is not the same as size=(h, w).
            kw = {"scale_factor": ((h + offset) / m, (w + offset) / m)}
        else:
            kw = {"size": (h, w)}
        grid = F.interpolate(grid, mode="bicubic", align_corners=False, antialias=antialias,
                             **kw)
        if grid.shape[-2:] != (h, w):  # pragma: no cover - guarded by the offset
            raise RuntimeError(f"position embedding resampled to {tuple(grid.shape[-2:])}, "
                               f"expected {(h, w)}")
        patch_pos = grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)
        return torch.cat((cls_pos, patch_pos), dim=1).to(self.pos_embed.dtype)

    def _check_input(self, x) -> None:
        if not isinstance(x, torch.Tensor) or x.ndim != 4 or x.shape[1] != 3:
            got = tuple(x.shape) if hasattr(x, "shape") else type(x).__name__
            raise InputError(f"images: expected a float tensor of shape (B, 3, H, W), got {got}; "
                             "use logosp.features.dinov2.preprocess on uint8 images")
        if not x.is_floating_point():
            raise InputError(f"images: expected a float tensor normalised with ImageNet "
                             f"mean/std, got dtype {x.dtype}; use preprocess()")
        p = self.patch_size
        if x.shape[2] % p or x.shape[3] % p:
            raise InputError(f"images: height and width must be multiples of {p}, got "
                             f"{tuple(x.shape[2:])}; resize with preprocess(images, size=...)")

    def forward_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """All output tokens after the final norm: (B, 1 + registers + h*w, D)."""
        self._check_input(x)
        b, _, hh, ww = x.shape
        h, w = hh // self.patch_size, ww // self.patch_size
        t = self.patch_embed(x)
        t = torch.cat((self.cls_token.expand(b, -1, -1).to(t.dtype), t), dim=1)
        t = t + self.interpolate_pos_encoding(h, w).to(t.dtype)
        if self.register_tokens is not None:
            # Registers carry no position; they sit between CLS and the patches.
            t = torch.cat((t[:, :1], self.register_tokens.expand(b, -1, -1).to(t.dtype),
                           t[:, 1:]), dim=1)
        for blk in self.blocks:
            t = blk(t)
        return self.norm(t)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Patch features of the last block after the final norm.

        Parameters
        ----------
        x : Tensor of shape (B, 3, H, W), float
            Normalised images (:func:`preprocess`); H and W multiples of 14.

        Returns
        -------
        features : Tensor of shape (B, D, H // 14, W // 14)
            CLS and register tokens dropped.
        """
        tokens = self.forward_tokens(x)
        b, h, w = x.shape[0], x.shape[2] // self.patch_size, x.shape[3] // self.patch_size
        patches = tokens[:, 1 + self.config.num_register_tokens:]
        return patches.transpose(1, 2).reshape(b, self.embed_dim, h, w)


# ------------------------------------------------------------------------ preprocessing
def preprocess(images, size=None, *, mean=IMAGENET_MEAN, std=IMAGENET_STD, patch_size: int = 14,
               device=None) -> torch.Tensor:
    """Resize and normalise RGB images for a DINOv2 network.

    Parameters
    ----------
    images : ndarray or Tensor of shape (B, H, W, 3) or (H, W, 3), dtype uint8
        RGB images (all of one size).
    size : tuple of int (height, width), optional
        Network input size; both multiples of ``patch_size``. The authors' values:
        ScanNet ``(952, 1274)``, S3DIS ``(1078, 1078)``, nuScenes ``(448, 798)``.
        By default each side is rounded to the nearest multiple of ``patch_size``.
    mean, std : tuple of 3 float, default=ImageNet statistics
        Per-channel normalisation of ``rgb / 255``. The authors' code used other values
        (ScanNet ``(0.496, 0.467, 0.441)`` / ``(0.278, 0.286, 0.291)``; nuScenes ``0.5`` /
        ``0.5``); DINOv2 itself was trained with ImageNet's.
    patch_size : int, default=14
    device : torch.device or str, optional
        Where the output lives (resizing happens there too).

    Returns
    -------
    pixels : Tensor of shape (B, 3, height, width), dtype float32

    Notes
    -----
    Resizing is bilinear with antialiasing, straight to ``size`` (the aspect ratio may change
    slightly, e.g. 1296x968 -> 1274x952). The authors instead upsampled ScanNet frames 4x with
    cubic splines, then resized with nearest neighbour and centre-cropped; the features are
    mapped back to the frame proportionally either way.

    Examples
    --------
    >>> import numpy as np
    >>> x = preprocess(np.zeros((2, 30, 40, 3), np.uint8), size=(28, 42))
    >>> tuple(x.shape), x.dtype
    ((2, 3, 28, 42), torch.float32)
    """
    if isinstance(images, np.ndarray):
        if images.dtype != np.uint8:
            raise InputError(f"images: expected uint8 RGB in [0, 255], got dtype {images.dtype}")
        t = torch.from_numpy(np.ascontiguousarray(images))
    elif isinstance(images, torch.Tensor):
        if images.dtype != torch.uint8:
            raise InputError(f"images: expected uint8 RGB in [0, 255], got dtype {images.dtype}")
        t = images
    else:
        raise InputError(f"images: expected a uint8 ndarray or tensor, got {type(images).__name__}")
    if t.ndim == 3:
        t = t[None]
    if t.ndim != 4 or t.shape[-1] != 3 or t.shape[1] == 0 or t.shape[2] == 0:
        raise InputError(f"images: expected shape (B, H, W, 3) or (H, W, 3), got "
                         f"{tuple(images.shape)}")
    if size is None:
        size = tuple(max(patch_size, round(s / patch_size) * patch_size)
                     for s in t.shape[1:3])
    size = tuple(int(s) for s in size)
    _check_size(size, patch_size)
    x = t.to(device=device).permute(0, 3, 1, 2).float().div_(255.0)
    return _normalize(x, size, mean, std)


def _check_size(size, patch_size: int) -> None:
    if len(size) != 2 or any(s < patch_size or s % patch_size for s in size):
        raise InputError(f"size: expected (height, width), both positive multiples of "
                         f"{patch_size}, got {size}")


def _check_mean_std(mean, std) -> tuple:
    mean, std = tuple(float(m) for m in mean), tuple(float(s) for s in std)
    if len(mean) != 3 or len(std) != 3 or any(s <= 0 for s in std):
        raise InputError(f"mean/std: expected 3 values each (std > 0), got {mean}, {std}")
    return mean, std


def _normalize(x: torch.Tensor, size, mean, std) -> torch.Tensor:
    """(B, 3, H, W) in [0, 1] -> resized to ``size`` and normalised."""
    mean, std = _check_mean_std(mean, std)
    if tuple(x.shape[2:]) != tuple(size):
        x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False,
                          antialias=True)
    m = torch.tensor(mean, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x - m) / s


# ------------------------------------------------------------------------------ loading
def hub_checkpoint_path(arch: str = "vits14") -> Path:
    """Where ``torch.hub`` caches the official checkpoint of ``arch``.

    ``$TORCH_HOME/hub/checkpoints/dinov2_<arch>_pretrain.pth`` (``TORCH_HOME`` defaults to
    ``$XDG_CACHE_HOME/torch`` or ``~/.cache/torch``). Nothing is downloaded.
    """
    return _hub_file(_resolve_arch(arch).name)


def _hub_file(name: str) -> Path:
    return Path(torch.hub.get_dir()) / "checkpoints" / f"dinov2_{name}_pretrain.pth"


def _read_state_dict(path: Path) -> dict:
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(path))
        else:
            sd = torch.load(path, map_location="cpu", weights_only=True)
    except ImportError as exc:
        raise ImportError(f"{path}: reading .safetensors needs the 'safetensors' package "
                          "(pip install safetensors)") from exc
    except Exception as exc:  # noqa: BLE001 - torch/safetensors raise many kinds for a bad file
        raise CorruptFileError(f"{path}: cannot read checkpoint ({type(exc).__name__}: "
                               f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    # Training checkpoints wrap the weights; hub and HF files are flat.
    for wrapper in ("teacher", "model", "state_dict"):
        if isinstance(sd, dict) and isinstance(sd.get(wrapper), dict) and len(sd) <= 4:
            sd = sd[wrapper]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise CorruptFileError(f"{path}: not a state dict of tensors")
    for prefix in ("module.", "backbone."):
        if sd and all(k.startswith(prefix) for k in sd):
            sd = {k[len(prefix):]: v for k, v in sd.items()}
    return sd


_HF_BLOCK = re.compile(r"^encoder\.layer\.(\d+)\.(.+)$")
_HF_BLOCK_MAP = {
    "norm1.weight": "norm1.weight", "norm1.bias": "norm1.bias",
    "norm2.weight": "norm2.weight", "norm2.bias": "norm2.bias",
    "attention.output.dense.weight": "attn.proj.weight",
    "attention.output.dense.bias": "attn.proj.bias",
    "attention.o_proj.weight": "attn.proj.weight", "attention.o_proj.bias": "attn.proj.bias",
    "layer_scale1.lambda1": "ls1.gamma", "layer_scale2.lambda1": "ls2.gamma",
    "mlp.fc1.weight": "mlp.fc1.weight", "mlp.fc1.bias": "mlp.fc1.bias",
    "mlp.fc2.weight": "mlp.fc2.weight", "mlp.fc2.bias": "mlp.fc2.bias",
    "mlp.weights_in.weight": "mlp.w12.weight", "mlp.weights_in.bias": "mlp.w12.bias",
    "mlp.weights_out.weight": "mlp.w3.weight", "mlp.weights_out.bias": "mlp.w3.bias",
    "mlp.down_proj.weight": "mlp.w3.weight", "mlp.down_proj.bias": "mlp.w3.bias",
}
_HF_TOP_MAP = {
    "embeddings.cls_token": "cls_token",
    "embeddings.mask_token": "mask_token",
    "embeddings.register_tokens": "register_tokens",
    "embeddings.position_embeddings": "pos_embed",
    "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
    "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
    "layernorm.weight": "norm.weight",
    "layernorm.bias": "norm.bias",
}
# Fused in the official layout, separate in HF's (legacy and transformers>=5 names).
_HF_QKV = {"query": ("attention.attention.query", "attention.q_proj"),
           "key": ("attention.attention.key", "attention.k_proj"),
           "value": ("attention.attention.value", "attention.v_proj")}
_HF_GATE = ("mlp.gate_proj", "mlp.up_proj")


def _is_hf_layout(sd: dict) -> bool:
    return any(k.startswith(("embeddings.", "encoder.layer.")) for k in sd)


def _hf_to_official(sd: dict, path: Path) -> dict:
    """Rename Hugging Face keys to the official layout; unknown keys keep their name (and
    are reported as unexpected)."""
    # Backbone inside a task model (Dinov2ForImageClassification: "dinov2." + "classifier.").
    for prefix in ("dinov2.", "dinov2_with_registers."):
        if any(k.startswith(prefix) for k in sd):
            sd = {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
    out, pending = {}, {}
    for key, val in sd.items():
        if key in _HF_TOP_MAP:
            out[_HF_TOP_MAP[key]] = val
            continue
        m = _HF_BLOCK.match(key)
        if not m:
            out[key] = val
            continue
        i, rest = int(m.group(1)), m.group(2)
        if rest in _HF_BLOCK_MAP:
            out[f"blocks.{i}.{_HF_BLOCK_MAP[rest]}"] = val
            continue
        for part, names in list(_HF_QKV.items()) + [("gate", (_HF_GATE[0],)),
                                                    ("up", (_HF_GATE[1],))]:
            hit = next((n for n in names if rest in (f"{n}.weight", f"{n}.bias")), None)
            if hit:
                pending.setdefault((i, "qkv" if part in _HF_QKV else "w12",
                                    rest.rsplit(".", 1)[1]), {})[part] = (key, val)
                break
        else:
            out[key] = val
    for (i, fused, kind), parts in pending.items():
        order = ("query", "key", "value") if fused == "qkv" else ("gate", "up")
        missing = [p for p in order if p not in parts]
        if missing:
            names = ", ".join(f"encoder.layer.{i}.<{p}>.{kind}" for p in missing)
            raise CorruptFileError(f"{path}: checkpoint lacks {names} needed to build "
                                   f"blocks.{i}.{'attn.qkv' if fused == 'qkv' else 'mlp.w12'}."
                                   f"{kind}")
        target = f"blocks.{i}.attn.qkv.{kind}" if fused == "qkv" else f"blocks.{i}.mlp.w12.{kind}"
        out[target] = torch.cat([parts[p][1] for p in order], dim=0)
    return out


def _config_from_hf(cfg: dict, path: Path) -> ViTConfig:
    mtype = cfg.get("model_type", "dinov2")
    if mtype not in ("dinov2", "dinov2_with_registers"):
        raise CorruptFileError(f"{path}: config.json describes a {mtype!r} model, not DINOv2")
    try:
        patch = cfg.get("patch_size", 14)
        image = cfg.get("image_size", 518)
        regs = int(cfg.get("num_register_tokens", 0)) if mtype == "dinov2_with_registers" else 0
        if cfg.get("hidden_act", "gelu") not in ("gelu",) and not cfg.get("use_swiglu_ffn"):
            raise CorruptFileError(f"{path}: hidden_act={cfg.get('hidden_act')!r} is not "
                                   "supported (DINOv2 uses 'gelu')")
        return ViTConfig(
            embed_dim=int(cfg["hidden_size"]), depth=int(cfg["num_hidden_layers"]),
            num_heads=int(cfg["num_attention_heads"]),
            patch_size=int(patch if isinstance(patch, int) else patch[0]),
            img_size=int(image if isinstance(image, int) else image[0]),
            mlp_ratio=float(cfg.get("mlp_ratio", 4)),
            ffn="swiglu" if cfg.get("use_swiglu_ffn") else "mlp",
            num_register_tokens=regs, qkv_bias=bool(cfg.get("qkv_bias", True)),
            norm_eps=float(cfg.get("layer_norm_eps", 1e-6)),
            # What transformers does for this model type (module docstring).
            interpolation="antialias" if mtype == "dinov2_with_registers" else "size",
            name=f"hf-{mtype}")
    except KeyError as exc:
        raise CorruptFileError(f"{path}: config.json lacks {exc.args[0]!r}") from None


def _describe(cfg: ViTConfig) -> str:
    return (f"embed_dim={cfg.embed_dim}, depth={cfg.depth}, num_heads={cfg.num_heads}, "
            f"ffn={cfg.ffn!r}, registers={cfg.num_register_tokens}")


def _same_shape(a: ViTConfig, b: ViTConfig) -> bool:
    keys = ("embed_dim", "depth", "num_heads", "patch_size", "ffn", "num_register_tokens",
            "mlp_ratio")
    return all(getattr(a, k) == getattr(b, k) for k in keys)


def _infer_official(sd: dict) -> str | None:
    """The released architecture whose shapes match an official-layout state dict."""
    if "cls_token" not in sd:
        return None
    dim = sd["cls_token"].shape[-1]
    depth = len({int(m.group(1)) for k in sd if (m := re.match(r"blocks\.(\d+)\.", k))})
    regs = sd["register_tokens"].shape[1] if "register_tokens" in sd else 0
    for name, cfg in ARCHS.items():
        if cfg.embed_dim == dim and cfg.depth == depth and cfg.num_register_tokens == regs:
            return name
    return None


def _flatten_chunks(sd: dict) -> dict:
    # block_chunks > 0 (training checkpoints) nests blocks as blocks.<chunk>.<i>.*, with
    # global block indices; the hub files are flat. Drop the chunk level.
    if any(re.match(r"blocks\.\d+\.\d+\.", k) for k in sd):
        return {re.sub(r"^blocks\.\d+\.(\d+)\.", r"blocks.\1.", k): v for k, v in sd.items()}
    return sd


def _locate(path, cfg_name: str) -> tuple:
    """Return (weights file, HF config.json or None)."""
    where = _hub_file(cfg_name)
    if path is None:
        if not where.is_file():
            raise WeightsNotFoundError(
                f"no DINOv2 weights given and none in the torch hub cache at {where}; nothing "
                "is downloaded: copy dinov2_" f"{cfg_name}_pretrain.pth (from "
                "dl.fbaipublicfiles.com/dinov2) there, or pass the path of a .pth file or a "
                "Hugging Face folder (facebook/dinov2-small)")
        return where, None
    p = Path(path).expanduser()
    if p.is_dir():
        cfg = p / "config.json"
        for name in ("model.safetensors", "pytorch_model.bin"):
            if (p / name).is_file():
                if not cfg.is_file():
                    raise WeightsNotFoundError(f"{p}: has {name} but no config.json next to "
                                               "it; copy the whole Hugging Face folder")
                return p / name, cfg
        official = p / f"dinov2_{cfg_name}_pretrain.pth"
        if official.is_file():
            return official, None
        raise WeightsNotFoundError(
            f"{p}: no DINOv2 weights in this folder; expected model.safetensors or "
            f"pytorch_model.bin with config.json (Hugging Face), or dinov2_{cfg_name}"
            "_pretrain.pth (official)")
    if not p.is_file():
        raise WeightsNotFoundError(
            f"{p}: no such file; nothing is downloaded: put the official "
            f"dinov2_{cfg_name}_pretrain.pth there (or at {where}), or pass a Hugging Face "
            "folder holding model.safetensors/pytorch_model.bin and config.json")
    cfg = p.parent / "config.json"
    return p, (cfg if p.suffix in (".safetensors", ".bin") and cfg.is_file() else None)


def load_dinov2(path=None, arch: str | ViTConfig | None = "vits14", *,
                interpolation: str | None = None, device=None) -> DINOv2ViT:
    """Build a DINOv2 network and load local weights into it (never downloads).

    Parameters
    ----------
    path : str or PathLike, optional
        One of: an official state dict (``dinov2_vits14_pretrain.pth``, facebookresearch key
        names; wrapped ``{"model": ...}``/``{"teacher": ...}`` training checkpoints and
        chunked blocks are accepted); a Hugging Face folder with ``config.json`` and
        ``model.safetensors`` or ``pytorch_model.bin`` (``facebook/dinov2-small`` layout,
        keys mapped); one of those weight files; a folder holding the official file. None:
        the torch hub cache (:func:`hub_checkpoint_path`).
    arch : str, ViTConfig or None, default="vits14"
        The architecture expected (a name of :data:`ARCHS`, e.g. ``"vits14_reg4"``, or a
        config). A checkpoint of another shape raises. None takes the architecture from the
        checkpoint (``config.json``, or the released model whose shapes match).
    interpolation : {"offset", "antialias", "size"}, optional
        Position-embedding resampling; default: what the checkpoint's own code does (module
        docstring). Pass ``"offset"`` to reproduce the authors' torch-hub features from a
        Hugging Face copy of the weights.
    device : torch.device or str, optional

    Returns
    -------
    model : DINOv2ViT
        In eval mode, ``requires_grad`` off; ``model.source`` records the file, its format
        and SHA-256.

    Raises
    ------
    WeightsNotFoundError
        No file at ``path`` (or in the hub cache); the message says where to put it.
    CorruptFileError
        Unreadable file; wrong architecture; missing or unexpected keys (listed by name);
        a tensor of the wrong shape (named, with both shapes).
    """
    if arch is not None:
        want = _resolve_arch(arch)
        name = want.name or "vits14"
    else:
        want, name = None, "vits14"
    file, hf_cfg_path = _locate(path, name)
    sd = _read_state_dict(file)
    hf = _is_hf_layout(sd)
    if hf:
        sd = _hf_to_official(sd, file)
        fmt = "huggingface"
    else:
        sd = _flatten_chunks(sd)
        fmt = "official"
    if hf_cfg_path is not None:
        try:
            got = _config_from_hf(json.loads(Path(hf_cfg_path).read_text()), hf_cfg_path)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CorruptFileError(f"{hf_cfg_path}: not valid JSON ({exc})") from None
        if want is not None and not _same_shape(got, want):
            raise CorruptFileError(
                f"{file}: wrong architecture: the checkpoint is ({_describe(got)}) but "
                f"arch={want.name or 'config'!r} is ({_describe(want)}); pass the matching "
                f"arch or arch=None")
        # A released shape keeps its released name (the encoder is "dinov2-vits14" whichever
        # file format the weights came in).
        released = next((n for n, c in ARCHS.items() if _same_shape(got, c)), None)
        cfg = replace(got, name=released) if released else got
    else:
        inferred = _infer_official(sd)
        if want is None:
            if inferred is None:
                raise CorruptFileError(f"{file}: cannot tell the architecture from the keys; "
                                       f"pass arch= (one of {sorted(ARCHS)} or a ViTConfig)")
            cfg = ARCHS[inferred]
        else:
            cfg = want
            if inferred is not None and inferred != want.name and want.name in ARCHS:
                raise CorruptFileError(
                    f"{file}: wrong architecture: the checkpoint is a {inferred} "
                    f"({_describe(ARCHS[inferred])}) but arch={want.name!r}; pass "
                    f"arch={inferred!r}")
        if hf:
            # Hugging Face weights without their config.json: the shapes came from ``arch``
            # or the keys, the resampling is what transformers does for them.
            cfg = replace(cfg, interpolation="antialias" if cfg.num_register_tokens else "size")
    if interpolation is not None:
        cfg = replace(cfg, interpolation=interpolation)
    model = DINOv2ViT(cfg)
    _load_strict(model, sd, file)
    model.source = {"path": str(file), "format": fmt, "sha256": file_sha256(file),
                    "arch": cfg.name, "interpolation": cfg.interpolation}
    model.eval().requires_grad_(False)
    if device is not None:
        model.to(device)
    return model


def _load_strict(model: nn.Module, sd: dict, file: Path) -> None:
    own = model.state_dict()
    if "mask_token" not in sd:
        # Inference-only exports (e.g. HF with use_mask_token=False) drop it; it is unused.
        sd = dict(sd, mask_token=own["mask_token"])
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    problems = []
    if missing:
        problems.append(f"missing keys: {', '.join(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {', '.join(unexpected)}")
    if problems:
        raise CorruptFileError(f"{file}: checkpoint does not match the {model.config.name or 'configured'} "
                               f"architecture ({_describe(model.config)}); "
                               + "; ".join(problems))
    bad = [f"{k}: checkpoint {tuple(sd[k].shape)} vs model {tuple(v.shape)}"
           for k, v in own.items() if tuple(sd[k].shape) != tuple(v.shape)]
    if bad:
        raise CorruptFileError(f"{file}: shape mismatch: " + "; ".join(bad))
    model.load_state_dict({k: sd[k].to(own[k].dtype) for k in own}, strict=True)


def official_state_dict(model: DINOv2ViT) -> dict:
    """The weights of ``model`` under the official facebookresearch key names (CPU tensors),
    ready for ``torch.save`` as a ``dinov2_*_pretrain.pth``."""
    if not isinstance(model, DINOv2ViT):
        raise InputError(f"model: expected a DINOv2ViT, got {type(model).__name__}")
    return {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}


# ------------------------------------------------------------------------------ encoder
class DINOv2Encoder(PixelEncoder):
    """DINOv2 patch features as a :class:`~logosp.features.encoders.PixelEncoder`.

    Images are resized to ``input_size``, normalised, and run through the network; the
    output is the last block's patch tokens after the final norm, one cell per 14x14 patch
    of the resized image. Since the resize maps the whole frame onto the input, cell ``j``
    of ``w`` covers frame pixels ``[j * W / w, (j + 1) * W / w)``: the layout
    :func:`~logosp.features.projection.project_features` expects.

    Parameters
    ----------
    model : DINOv2ViT
        E.g. from :func:`load_dinov2`.
    input_size : tuple of int (height, width), optional
        Network input, multiples of 14. Authors: ScanNet ``(952, 1274)``, S3DIS
        ``(1078, 1078)``, nuScenes ``(448, 798)``. By default each side of the frame is
        rounded to the nearest multiple of 14.
    mean, std : tuple of 3 float, default=ImageNet statistics
        See :func:`preprocess` for the authors' values.
    device : str or torch.device, optional
        Where the network runs (the model is moved there); default: the model's device.
    half : bool, default=False
        Run in float16 autocast on CUDA (about 2x faster; features differ by ~1e-3).
        Ignored on the CPU.

    Attributes
    ----------
    name : str
        ``"dinov2-<arch>"``, e.g. ``"dinov2-vits14"``.
    dim : int
        384 for ViT-S.
    stride : int
        14 (pixels of the network input per cell).
    weights_sha256 : str
        SHA-256 of the checkpoint file ("" for random weights): stored with the features so
        that a rerun with other weights recomputes them.

    Examples
    --------
    >>> import numpy as np
    >>> net = DINOv2ViT(ViTConfig(embed_dim=32, depth=1, num_heads=2, img_size=56))
    >>> enc = DINOv2Encoder(net, input_size=(28, 42))
    >>> tuple(enc.encode(np.zeros((2, 30, 40, 3), np.uint8)).shape)
    (2, 32, 2, 3)
    """

    def __init__(self, model: DINOv2ViT, *, input_size=None, mean=IMAGENET_MEAN,
                 std=IMAGENET_STD, device=None, half: bool = False):
        if not isinstance(model, DINOv2ViT):
            raise InputError(f"model: expected a DINOv2ViT (see load_dinov2), got "
                             f"{type(model).__name__}")
        self.patch = model.patch_size
        if input_size is not None:
            input_size = tuple(int(s) for s in input_size)
            _check_size(input_size, self.patch)
        self.input_size = input_size
        self.mean, self.std = _check_mean_std(mean, std)
        if device is not None:
            model = model.to(device)
        self.model = model.eval().requires_grad_(False)
        self.device = next(model.parameters()).device
        self.half = bool(half)
        self.dim = model.embed_dim
        self.stride = self.patch
        arch = model.config.name or "custom"
        self.name = f"dinov2-{arch}"
        self.weights_sha256 = model.source.get("sha256", "")

    @classmethod
    def from_weights(cls, weights=None, arch: str | ViTConfig | None = "vits14", *,
                     input_size=None, mean=IMAGENET_MEAN, std=IMAGENET_STD, device=None,
                     half: bool = False, interpolation: str | None = None) -> DINOv2Encoder:
        """Load a checkpoint with :func:`load_dinov2` (``weights`` None: the torch hub
        cache) and wrap it; the other parameters are the constructor's."""
        model = load_dinov2(weights, arch=arch, interpolation=interpolation)
        return cls(model, input_size=input_size, mean=mean, std=std, device=device, half=half)

    def __repr__(self) -> str:
        return (f"DINOv2Encoder({self.name}, input_size={self.input_size}, "
                f"device={self.device}, half={self.half})")

    def _size(self, height: int, width: int) -> tuple:
        if self.input_size is not None:
            return self.input_size
        p = self.patch
        return tuple(max(p, round(s / p) * p) for s in (height, width))

    def output_size(self, height: int, width: int) -> tuple:
        h, w = self._size(height, width)
        return h // self.patch, w // self.patch

    def settings(self) -> dict:
        """What determines the features (for the store's asset meta)."""
        return {"encoder": self.name, "weights_sha256": self.weights_sha256,
                "input_size": list(self.input_size) if self.input_size else None,
                "mean": list(self.mean), "std": list(self.std),
                "interpolation": self.model.config.interpolation, "half": self.half}

    def encode(self, images, depths=None, intrinsics=None) -> torch.Tensor:
        """Patch features of a batch of frames (depth and intrinsics are not used).

        Parameters
        ----------
        images : ndarray or Tensor
            uint8 (B, H, W, 3) or float (B, 3, H, W) in [0, 1].
        depths, intrinsics : ignored
            Accepted for the protocol.

        Returns
        -------
        Tensor of shape (B, dim, h, w), dtype float32, on ``self.device``
            ``(h, w) == self.output_size(H, W)``.
        """
        x = to_image_tensor(images, device=self.device)
        x = _normalize(x, self._size(x.shape[2], x.shape[3]), self.mean, self.std)
        with torch.inference_mode():
            if self.half and self.device.type == "cuda":
                with torch.autocast("cuda", dtype=torch.float16):
                    out = self.model(x)
            else:
                out = self.model(x)
        return out.float()
