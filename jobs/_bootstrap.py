"""Puts the checkout these scripts belong to first on ``sys.path``, so ``python jobs/<name>.py``
runs this checkout's logosp (``ray job submit --working-dir . -- python jobs/<name>.py`` on a
cluster whose image has another or no logosp installed). Every job script imports this
first; an installed wheel runs the same jobs as ``logosp run <name>``."""

import sys
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
if (_ROOT / "logosp" / "__init__.py").is_file() and str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))
