"""Interactive pages of scenes: predictions, ground truth, superpoints and global patterns.

:func:`make_view` gathers one scene's arrays, :func:`write_view` writes its self-contained
HTML page (its own WebGL 2 point renderer; the file opens from disk with no network),
:func:`superpoint_patterns` gives each superpoint's values in the graph's global patterns and
:func:`load_view` builds a view from what a run, a store or a prediction file holds.
"""

from logosp.viewer.data import ViewData, make_view
from logosp.viewer.page import DEFAULT_BUDGET, DEFAULT_MAX_POINTS, render_view, write_view
from logosp.viewer.patterns import superpoint_patterns

__all__ = [
    "ViewData",
    "make_view",
    "render_view",
    "write_view",
    "superpoint_patterns",
    "DEFAULT_BUDGET",
    "DEFAULT_MAX_POINTS",
]
