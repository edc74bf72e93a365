"""Former name of :mod:`logosp.data.io` (old imports keep working)."""

from logosp.data.io import (
    read_binary,
    read_image,
    read_json,
    read_matrix_txt,
    read_pickle,
    read_ply,
    read_ply_vertices,
    read_png_uint16,
    require_file,
)

__all__ = [
    "require_file",
    "read_ply",
    "read_ply_vertices",
    "read_image",
    "read_png_uint16",
    "read_binary",
    "read_json",
    "read_matrix_txt",
    "read_pickle",
]
