"""logosp: unsupervised 3D semantic segmentation (LogoSP, CVPR 2025) at dataset scale.

Stages, one subpackage each: :mod:`logosp.data` (scene model, store, readers, the
embedded demo dataset), :mod:`logosp.features` (pixel encoders, 2D->3D projection),
:mod:`logosp.superpoints`, :mod:`logosp.grouping` (the GFT grouper),
:mod:`logosp.models`, :mod:`logosp.training`, :mod:`logosp.evaluation`.
Ray glue lives in :mod:`logosp.distributed` and ``jobs/``.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
