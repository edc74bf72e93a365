"""logosp: unsupervised 3D semantic segmentation (LogoSP, CVPR 2025) at dataset scale.

Stages, one subpackage each: :mod:`logosp.data` (scene model, store, readers, the
embedded demo dataset), :mod:`logosp.features` (pixel encoders, 2D->3D projection),
:mod:`logosp.superpoints`, :mod:`logosp.grouping` (the GFT grouper),
:mod:`logosp.models`, :mod:`logosp.training`, :mod:`logosp.evaluation`.
Ray glue lives in :mod:`logosp.distributed` and ``jobs/``.
"""

import os as _os
import sys as _sys

# torch's OpenMP (libgomp) reads its wait policy once, when torch loads: threads that sleep
# instead of spinning while they wait let logosp use every core it is given without the
# collapse beside other busy processes (logosp.utils.threads).
if "torch" not in _sys.modules:
    _os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

__all__ = ["__version__"]
