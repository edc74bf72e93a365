"""Former home of the checkpoint helpers; they live in :mod:`logosp.models.checkpoint`."""

from logosp.models.checkpoint import config_hash, latest_checkpoint, load_checkpoint, save_checkpoint

__all__ = ["config_hash", "save_checkpoint", "load_checkpoint", "latest_checkpoint"]
