"""Which code runs the sparse convolutions: pure torch, or spconv's kernels.

Both backends run behind the same :class:`~logosp.models.SparseConv3d`: the coordinates,
their order and every kernel map are logosp's own (:mod:`logosp.models.sparse`), and the
weight keeps its one layout, ``(kernel_size**3, C_in, C_out)``; the spconv backend hands
spconv the kernel map as its ``indice_pairs`` and the weight as a differentiable
``(C_out, k, k, k, C_in)`` view (spconv's KRSC layout), so a checkpoint moves between
backends as it is and both compute the same sums per tap.

``auto`` picks spconv where it imports and the network runs on CUDA, torch otherwise.
spconv's CPU wheel runs the forward pass only: its backward calls CUDA-only code (an
``AssertionError: Torch not compiled with CUDA enabled`` with spconv 2.3.8 on torch 2.13+cpu),
so training on the CPU with ``backend="spconv"`` is refused (:func:`resolve_backend`,
:func:`spconv_conv`). The GPU training path is written and tested on the CPU up to the device
(pairs, weight view, calls); its speed is measured when a GPU machine is available.
"""

from __future__ import annotations

import torch

from logosp.exceptions import ConfigError, InputError

__all__ = ["BACKENDS", "SPCONV_EXTRA", "resolve_backend", "set_backend", "spconv_conv", "spconv_missing"]

#: ``models.backend`` values.
BACKENDS = ("torch", "spconv", "auto")
#: How to install spconv (the CPU wheel; on CUDA, spconv-cu1xx matching your CUDA instead).
SPCONV_EXTRA = "pip install 'logosp[spconv]' (on CUDA the spconv-cu1xx wheel of your CUDA version)"


def spconv_missing() -> str | None:
    """Why ``spconv.pytorch`` cannot be imported here (one line), or None when it can."""
    try:
        import spconv.pytorch  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - an import can fail in many ways (missing, ABI)
        return f"{type(exc).__name__}: {exc}".splitlines()[0]
    return None


def resolve_backend(name: str, device, *, training: bool = True) -> str:
    """The backend that runs: ``"torch"`` or ``"spconv"``.

    Parameters
    ----------
    name : {"torch", "spconv", "auto"}
        The ``models.backend`` setting.
    device : torch.device or str
        Where the network runs.
    training : bool, default=True
        The CPU refuses spconv for training (no backward there); inference may use it.

    Raises
    ------
    ConfigError
        ``spconv`` without spconv installed, or for training on a device other than CUDA.
    """
    if name not in BACKENDS:
        raise ConfigError(f"models.backend: expected one of {BACKENDS}, got {name!r}")
    if name == "torch":
        return "torch"
    dev = torch.device(device)
    if name == "auto":
        # Off CUDA without importing spconv: its import takes seconds (cumm, pccm).
        return "spconv" if dev.type == "cuda" and spconv_missing() is None else "torch"
    missing = spconv_missing()
    if missing is not None:
        raise ConfigError(f"models.backend=spconv: spconv does not import ({missing}); install the extra: "
                          f"{SPCONV_EXTRA}, or use models.backend=torch")
    if training and dev.type != "cuda":
        raise ConfigError(f"models.backend=spconv: training on {dev.type} is refused: spconv's CPU build has no "
                          "backward pass (CUDA-only code); train on a CUDA device or use models.backend=torch "
                          "(auto picks spconv on CUDA only)")
    return "spconv"


def set_backend(model: torch.nn.Module, backend: str) -> torch.nn.Module:
    """Run every :class:`~logosp.models.SparseConv3d` of ``model`` on ``backend``
    (``"torch"`` or ``"spconv"``); returns ``model``. Weights are untouched."""
    from logosp.models.conv import SparseConv3d

    if backend not in ("torch", "spconv"):
        raise InputError(f"backend: expected 'torch' or 'spconv' (resolve 'auto' with resolve_backend), got {backend!r}")
    for m in model.modules():
        if isinstance(m, SparseConv3d):
            m.backend = backend
    return model


def _indice_pairs(km) -> tuple[torch.Tensor, torch.Tensor]:
    """spconv's ``(indice_pairs (2, K, max pairs), indice_pair_num (K,))``, int32, of a
    kernel map (cached on it): row 0 the input rows, row 1 the output rows, tap by tap."""
    cached = km.derived.get("spconv")
    if cached is not None:
        return cached
    splits = km.pair_splits
    K, dev = len(splits), km.pair_in.device
    counts = torch.tensor(splits, dtype=torch.int64, device=dev)
    tap = torch.repeat_interleave(torch.arange(K, device=dev), counts)
    starts = torch.cumsum(counts, 0) - counts
    pos = torch.arange(km.n_pairs, device=dev) - starts[tap]
    pairs = torch.full((2, K, max(max(splits), 1)), -1, dtype=torch.int32, device=dev)
    pairs[0, tap, pos] = km.pair_in.to(torch.int32)
    pairs[1, tap, pos] = km.pair_out.to(torch.int32)
    km.derived["spconv"] = (pairs, counts.to(torch.int32))
    return km.derived["spconv"]


def spconv_conv(x: torch.Tensor, weight: torch.Tensor, km, *, kernel_size: int, transposed: bool) -> torch.Tensor:
    """A sparse convolution by spconv's gather-GEMM-scatter on a logosp kernel map.

    Parameters
    ----------
    x : Tensor of shape (n_in, C_in)
        Features (``n_out`` rows of the map when ``transposed``).
    weight : Tensor of shape (kernel_size**3, C_in, C_out)
    km : kernel map of :meth:`CoordinateManager.kernel_map`
    kernel_size : int
    transposed : bool
        Apply the map's adjoint (spconv's inverse convolution).

    Returns
    -------
    Tensor of shape (n_out, C_out) (``n_in`` rows when ``transposed``)
    """
    if not x.is_cuda and torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad):
        raise InputError("backend='spconv': spconv's CPU build has no backward pass; train with backend='torch' "
                         "on the CPU (or run this under torch.no_grad())")
    from spconv.core import ConvAlgo
    from spconv.pytorch import functional as spf

    K, c_in, c_out = weight.shape
    k = kernel_size
    # The one stored layout (K, C_in, C_out) viewed as spconv's (C_out, k, k, k, C_in):
    # differentiable, so gradients land on logosp's own parameter.
    filters = weight.permute(2, 0, 1).reshape(c_out, k, k, k, c_in)
    pairs, num = _indice_pairs(km)
    x = x.contiguous()
    if transposed:
        return spf.SparseInverseConvFunction.apply(x, filters, pairs, num, km.n_in, ConvAlgo.Native)
    # spconv's submanifold path takes the centre tap as the identity and mirrored taps as
    # equally long: true of logosp's odd submanifold maps (the pairs of -d swap those of d).
    if km.identity_tap == K // 2 and km.n_in == km.n_out:
        return spf.SubMConvFunction.apply(x, filters, pairs, num, km.n_out, ConvAlgo.Native)
    return spf.SparseConvFunction.apply(x, filters, pairs, num, km.n_out, ConvAlgo.Native)
