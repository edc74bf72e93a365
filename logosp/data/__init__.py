"""Scene model, class tables, the scene store and dataset readers."""

from logosp.data.classes import class_names
from logosp.data.readers import detect_format, get_reader
from logosp.data.scene import Frame, Scene

__all__ = ["Scene", "Frame", "class_names", "get_reader", "detect_format"]
