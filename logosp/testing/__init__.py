"""Test support, not used by the library: writers of the datasets' published raw layouts.

Tests and benchmarks turn the real samples (shipped in toolkit formats) into the layouts the
owners publish with these, then read them back with the readers in :mod:`logosp.data`. No
shipped module imports this package (``tests/test_layers.py`` checks it), so a reader is
checked against files, not against its own writer's code.
"""

from logosp.testing.layouts import (
    render_depth,
    scannet_sample_to_raw,
    write_2d3ds_frame,
    write_nuscenes_raw,
    write_ply,
    write_png_uint16,
    write_s3dis_room,
    write_scannet_raw_scene,
)

__all__ = [
    "write_scannet_raw_scene",
    "write_s3dis_room",
    "write_2d3ds_frame",
    "write_nuscenes_raw",
    "render_depth",
    "write_ply",
    "write_png_uint16",
    "scannet_sample_to_raw",
]
