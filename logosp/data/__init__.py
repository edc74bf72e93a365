"""Scene model, class tables, the scene store and dataset readers."""

from logosp.data.classes import class_names
from logosp.data.scene import Frame, Scene

__all__ = ["Scene", "Frame", "class_names"]
