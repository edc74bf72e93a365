"""The one meaning of ``--device auto``: CUDA when it is available, else the CPU."""

from __future__ import annotations

from logosp.exceptions import InputError

__all__ = ["resolve_device"]


def resolve_device(device: str | None = "auto", *, cuda_available: bool | None = None) -> str:
    """The device a stage runs on, as a string torch accepts.

    Parameters
    ----------
    device : str or None, default="auto"
        ``"auto"`` (or None): ``"cuda"`` when CUDA is available, else ``"cpu"``. Anything
        else (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ...) is checked to name a torch device and
        returned as written.
    cuda_available : bool, optional
        Whether the processes that will run the work have CUDA (default: this process,
        ``torch.cuda.is_available()``). A Ray job passes whether its cluster has GPUs, since
        its driver may run on a head node without one.

    Returns
    -------
    str

    Raises
    ------
    InputError
        ``device`` names no torch device.

    Notes
    -----
    An explicit ``"cuda"`` is not checked against this machine: on a Ray cluster the GPUs
    may be on the workers only. The stages that run in this process check it themselves
    (:func:`logosp.evaluation.load_trained` refuses CUDA that is not there).
    """
    import torch

    text = "auto" if device is None else str(device).strip()
    if text.lower() == "auto":
        if cuda_available is None:
            cuda_available = torch.cuda.is_available()
        return "cuda" if cuda_available else "cpu"
    try:
        torch.device(text)
    except (RuntimeError, TypeError, ValueError):
        raise InputError(f"device: expected 'auto', 'cpu', 'cuda' or 'cuda:N', got "
                         f"{device!r}") from None
    return text
